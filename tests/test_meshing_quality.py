"""Element measures against closed-form values, mesh and surface checks, repairs, the report."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import viscera as vc
from viscera.meshing import (
    MeshData,
    boundary_triangles,
    check_mesh,
    check_surface,
    dihedral_angles,
    enclosed_volume,
    orient_surface,
    quality_report,
    radius_ratios,
    repair_mesh,
    tet_volumes,
)
from viscera.meshing.phantom import icosphere

REGULAR = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
CORNER = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
ONE = np.array([[0, 1, 2, 3]])


def grid(n: int = 2) -> MeshData:
    return MeshData.from_core(vc.Mesh.box_grid([n, n, n], [0.02, 0.02, 0.02]))


def test_regular_tetrahedron_has_equal_dihedral_angles_and_unit_radius_ratio():
    np.testing.assert_allclose(dihedral_angles(REGULAR, ONE), math.degrees(math.acos(1 / 3)), rtol=1e-12)
    np.testing.assert_allclose(radius_ratios(REGULAR, ONE), 1.0, rtol=1e-12)


def test_corner_tetrahedron_matches_closed_form_measures():
    ang = np.sort(dihedral_angles(CORNER, ONE)[0])
    np.testing.assert_allclose(ang, [math.degrees(math.acos(1 / math.sqrt(3)))] * 3 + [90.0] * 3, rtol=1e-12)
    r_in = 3 * (1 / 6) / (1.5 + math.sqrt(3) / 2)
    r_circ = math.sqrt(3) / 2
    np.testing.assert_allclose(radius_ratios(CORNER, ONE), 3 * r_in / r_circ, rtol=1e-12)
    assert tet_volumes(CORNER, ONE)[0] == pytest.approx(1 / 6)
    assert tet_volumes(CORNER, ONE[:, [1, 0, 2, 3]])[0] == pytest.approx(-1 / 6)


def test_sliver_is_a_warning_below_the_threshold_only():
    # a square with two opposite corners lifted by eps: all four nodes nearly coplanar
    eps = 0.02
    p = np.array([[0, 0, 0], [1, 0, eps], [1, 1, 0], [0, 1, eps]], float)
    t = ONE if tet_volumes(p, ONE)[0] > 0 else ONE[:, [1, 0, 2, 3]]
    theta = dihedral_angles(p, t).min()
    problems = check_mesh(MeshData(p, t), sliver_deg=theta + 0.1)
    assert [(q.kind, q.severity) for q in problems] == [("sliver", "warning")]
    assert check_mesh(MeshData(p, t), sliver_deg=theta - 0.1) == []
    assert radius_ratios(p, t)[0] < 0.1


def test_clean_grid_has_no_problems_and_a_consistent_report():
    mesh = grid()
    assert check_mesh(mesh) == []
    r = quality_report(mesh)
    assert (r.n_nodes, r.n_tets, r.n_boundary_triangles, r.n_boundary_nodes) == (27, 48, 48, 26)
    assert r.volume_m3 == pytest.approx(8e-6)
    assert r.min_dihedral_deg == pytest.approx(45.0) and r.max_dihedral_deg == pytest.approx(90.0)
    assert sum(r.radius_ratio_histogram[1]) == 48
    assert r.ok
    text = r.format("mm")
    assert "bounding box [mm]" in text and "(20, 20, 20)" in text and "8 cm^3" in text
    json.dumps(r.to_dict())


def test_boundary_triangles_are_outward_and_match_the_engine():
    core = vc.Mesh.box_grid([2, 3, 2], [0.02, 0.03, 0.02])
    tri = boundary_triangles(MeshData.from_core(core))
    assert enclosed_volume(core.points, tri) == pytest.approx(core.volume)
    ours = {tuple(np.roll(t, -np.argmin(t))) for t in tri.tolist()}
    engine = {tuple(np.roll(t, -np.argmin(t))) for t in core.boundary_faces().tolist()}
    assert ours == engine  # same triangles with the same orientation
    flipped = MeshData(core.points, core.tets[:, [1, 0, 2, 3]])
    assert enclosed_volume(core.points, boundary_triangles(flipped)) == pytest.approx(core.volume)


def test_check_mesh_reports_each_defect_with_its_repair():
    mesh = grid()
    tets = mesh.tets.copy()
    tets[3] = tets[3][[0, 2, 1, 3]]
    pts = np.vstack([mesh.points, [[1.0, 0, 0]]])
    bad = MeshData(pts, tets)
    kinds = {p.kind: p for p in check_mesh(bad)}
    assert set(kinds) == {"inverted", "unreferenced-nodes"}
    assert kinds["inverted"].repair == "reorient" and kinds["inverted"].items == [3]
    assert kinds["unreferenced-nodes"].repair == "drop-unreferenced" and kinds["unreferenced-nodes"].items == [27]
    fixed, done = repair_mesh(bad, ["drop-unreferenced", "reorient"])
    assert check_mesh(fixed) == [] and len(done) == 2
    assert done[0].startswith("reorient")  # canonical order
    assert fixed.info["repairs"] == done


def test_out_of_range_and_repeated_nodes_are_errors_without_repair():
    mesh = grid()
    assert check_mesh(MeshData(mesh.points, mesh.tets + 1))[0].kind == "bad-index"
    tets = mesh.tets.copy()
    tets[0, 1] = tets[0, 0]
    (p,) = [q for q in check_mesh(MeshData(mesh.points, tets)) if q.kind == "repeated-node"]
    assert p.repair is None and p.items == [0]


def test_touching_pieces_along_an_edge_are_non_manifold():
    a = CORNER
    b = CORNER * np.array([-1, -1, 1]) + np.array([0, 0, 0])  # shares the z edge (0-3) only
    pts = np.vstack([a, b[1:3]])
    t1 = [0, 1, 2, 3]
    t2 = [0, 4, 5, 3]
    tets = np.array([t1, t2])
    tets[tet_volumes(pts, tets) < 0] = tets[tet_volumes(pts, tets) < 0][:, [1, 0, 2, 3]]
    kinds = {p.kind for p in check_mesh(MeshData(pts, tets))}
    assert "non-manifold" in kinds


def test_repair_options_are_validated():
    with pytest.raises(ValueError, match="the repairs are reorient, drop-unreferenced, keep-largest"):
        repair_mesh(grid(), ["flip"])
    same, done = repair_mesh(grid(), ["reorient", "keep-largest"])
    assert done == [] and "repairs" not in same.info


def test_surface_orientation_is_detected_and_repaired():
    u, f = icosphere(2)
    assert check_surface(u, f) == []
    g = f.copy()
    g[:7] = g[:7][:, [0, 2, 1]]
    (p,) = check_surface(u, g)
    assert p.kind == "inconsistent-orientation" and p.repair == "reorient"
    (q,) = check_surface(u, f[:, [0, 2, 1]])
    assert q.kind == "inside-out"
    fixed = orient_surface(u, g)
    assert check_surface(u, fixed) == []
    assert enclosed_volume(u, fixed) > 4.0


def test_self_intersection_check_is_exact_on_a_large_surface():
    u, f = icosphere(5)  # 20480 triangles
    assert check_surface(u, f) == []
    # push one vertex through the opposite side: its triangles now cross others
    v = u.copy()
    v[0] = -1.3 * u[0]
    kinds = {p.kind for p in check_surface(v, f)}
    assert "self-intersecting" in kinds
