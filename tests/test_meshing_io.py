"""Mesh import/export: every format family round-trips with unit conversion, closed surfaces are
tetrahedralised to the right volume, and each kind of bad input is refused with its fix."""

from __future__ import annotations

import math

import meshio
import numpy as np
import pytest

import viscera as vc
from viscera.cli import main
from viscera.meshing import MeshCheckError, MeshData, enclosed_volume, read_mesh, read_surface, tet_volumes, write_mesh
from viscera.meshing.phantom import icosphere

SCALE = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}


def box_mesh(n: int = 2, length: float = 0.02, origin=(0.0, 0.0, 0.0)) -> MeshData:
    m = vc.Mesh.box_grid([n, n, n], [length, length, length])
    return MeshData(m.points + np.asarray(origin), m.tets)


def box_surface(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """The 8 corners and 12 outward triangles of an axis-aligned box."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c = np.array([[i, j, k] for k in (0, 1) for j in (0, 1) for i in (0, 1)], float)
    v = lo + c * (hi - lo)
    f = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                  [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    return v, f


def write_surface(path, v, f) -> None:
    meshio.write(str(path), meshio.Mesh(v, [("triangle", np.asarray(f, dtype=np.int32))]))


@pytest.mark.parametrize("ext", [".vtu", ".vtk", ".msh", ".mesh", ".inp"])
@pytest.mark.parametrize("units", ["mm", "cm", "m"])
def test_volume_formats_round_trip_with_units(tmp_path, ext, units):
    mesh = box_mesh()
    path = tmp_path / f"box{ext}"
    write_mesh(path, mesh, units=units)
    raw = meshio.read(str(path))
    # the file holds coordinates in the requested unit
    assert np.ptp(raw.points[:, 0]) == pytest.approx(0.02 / SCALE[units])
    back = read_mesh(path, units=units)
    np.testing.assert_allclose(back.points, mesh.points, atol=1e-12)
    np.testing.assert_array_equal(back.tets, mesh.tets)
    assert back.info["source_kind"] == "tetrahedra"


def test_reading_in_the_wrong_unit_scales_the_mesh(tmp_path):
    write_mesh(tmp_path / "box.vtu", box_mesh(), units="mm")
    as_cm = read_mesh(tmp_path / "box.vtu", units="cm")
    assert np.ptp(as_cm.points[:, 0]) == pytest.approx(0.2)


@pytest.mark.parametrize("ext", [".stl", ".obj", ".ply", ".vtu"])
def test_closed_box_surfaces_are_tetrahedralised_to_the_exact_volume(tmp_path, ext):
    v, f = box_surface([0, 0, 0], [40, 30, 20])  # mm
    write_surface(tmp_path / f"box{ext}", v, f)
    mesh = read_mesh(tmp_path / f"box{ext}", units="mm", target_size=10.0)
    assert mesh.info["source_kind"] == "surface"
    vol = tet_volumes(mesh.points, mesh.tets)
    assert (vol > 0).all()
    assert vol.sum() == pytest.approx(0.04 * 0.03 * 0.02, rel=1e-9)
    np.testing.assert_allclose(np.ptp(mesh.points, axis=0), [0.04, 0.03, 0.02], rtol=1e-9)


def test_stl_sphere_in_cm_is_tetrahedralised_to_the_sphere_volume(tmp_path):
    u, f = icosphere(3)
    write_surface(tmp_path / "sphere.stl", 3.0 * u, f)  # radius 3 cm
    mesh = read_mesh(tmp_path / "sphere.stl", units="cm", target_size=0.5)
    vol = float(tet_volumes(mesh.points, mesh.tets).sum())
    # the mesher fills the faceted input (1280 facets, 0.9% short of the sphere) and remeshes its
    # surface at 5 mm, whose chords cut a little more off: within 2% of the facets, 3% of the sphere
    exact = 4 / 3 * math.pi * 0.03**3
    assert vol == pytest.approx(enclosed_volume(0.03 * u, f), rel=0.02)
    assert 0.97 * exact < vol < exact
    assert mesh.to_core().n_tets == mesh.n_tets


def test_gmsh_mesher_gives_the_same_volume(tmp_path):
    pytest.importorskip("gmsh")
    v, f = box_surface([0, 0, 0], [40, 30, 20])
    write_surface(tmp_path / "box.stl", v, f)
    mesh = read_mesh(tmp_path / "box.stl", units="mm", target_size=10.0, mesher="gmsh")
    assert mesh.info["mesher"] == "gmsh"
    assert tet_volumes(mesh.points, mesh.tets).sum() == pytest.approx(2.4e-5, rel=1e-9)


def test_default_target_size_is_the_mean_surface_edge(tmp_path):
    u, f = icosphere(2)
    write_surface(tmp_path / "s.ply", 30.0 * u, f)
    mesh = read_mesh(tmp_path / "s.ply")
    p = 0.03 * u[f]
    mean_edge = np.linalg.norm(p[:, [1, 2, 0]] - p, axis=2).mean()
    assert mesh.info["target_size_m"] == pytest.approx(mean_edge)


def test_surface_formats_written_from_a_mesh_hold_its_boundary(tmp_path):
    mesh = box_mesh()
    write_mesh(tmp_path / "b.stl", mesh, units="cm")
    v, f = read_surface(tmp_path / "b.stl", units="cm")
    assert len(f) == 6 * 2 * 2 * 2
    assert np.ptp(v[:, 0]) == pytest.approx(0.02)
    assert enclosed_volume(v, f) == pytest.approx(8e-6, rel=1e-6)  # outward oriented


# ---------------------------------------------------------------------------------------------
# bad input


def write_tets(path, points_m, tets) -> None:
    meshio.write(str(path), meshio.Mesh(np.asarray(points_m) * 1e3, [("tetra", np.asarray(tets))]))


def test_inverted_tetrahedra_are_reported_and_repaired_by_reorient(tmp_path):
    mesh = box_mesh()
    tets = mesh.tets.copy()
    tets[[0, 5, 7]] = tets[[0, 5, 7]][:, [1, 0, 2, 3]]
    write_tets(tmp_path / "inv.vtu", mesh.points, tets)
    with pytest.raises(MeshCheckError, match="reorient") as err:
        read_mesh(tmp_path / "inv.vtu")
    (problem,) = err.value.problems
    assert problem.kind == "inverted" and problem.count == 3 and problem.items == [0, 5, 7]
    fixed = read_mesh(tmp_path / "inv.vtu", repair=["reorient"])
    assert (tet_volumes(fixed.points, fixed.tets) > 0).all()
    assert fixed.info["repairs"] == ["reorient: swapped two nodes of 3 inverted tetrahedra"]


def test_degenerate_tetrahedron_is_refused_with_remesh_advice(tmp_path):
    mesh = box_mesh()
    pts = np.vstack([mesh.points, [[0.05, 0, 0], [0.06, 0, 0], [0.05, 0.01, 0], [0.055, 0.004, 1e-13]]])
    n = mesh.n_nodes
    tets = np.vstack([mesh.tets, [[n, n + 1, n + 2, n + 3]]])
    write_tets(tmp_path / "flat.vtu", pts, tets)
    with pytest.raises(MeshCheckError, match="remesh") as err:
        read_mesh(tmp_path / "flat.vtu", repair=["reorient", "drop-unreferenced"])
    assert "degenerate" in {p.kind for p in err.value.problems}


def test_unreferenced_nodes_are_reported_and_dropped_on_request(tmp_path):
    mesh = box_mesh()
    pts = np.vstack([[[1.0, 1.0, 1.0]], mesh.points])  # an orphan node first: all indices shift
    write_tets(tmp_path / "orphan.msh", pts, mesh.tets + 1)
    with pytest.raises(MeshCheckError, match="drop-unreferenced"):
        read_mesh(tmp_path / "orphan.msh")
    fixed = read_mesh(tmp_path / "orphan.msh", repair=("drop-unreferenced",))
    np.testing.assert_allclose(fixed.points, mesh.points, atol=1e-12)
    np.testing.assert_array_equal(fixed.tets, mesh.tets)


def test_two_pieces_are_reported_and_the_largest_kept_on_request(tmp_path):
    big, small = box_mesh(2, 0.02), box_mesh(1, 0.01, origin=(0.05, 0, 0))
    pts = np.vstack([small.points, big.points])
    tets = np.vstack([small.tets, big.tets + small.n_nodes])
    write_tets(tmp_path / "two.vtk", pts, tets)
    with pytest.raises(MeshCheckError, match="keep-largest") as err:
        read_mesh(tmp_path / "two.vtk")
    assert err.value.problems[0].kind == "disconnected" and err.value.problems[0].count == 2
    fixed = read_mesh(tmp_path / "two.vtk", repair=["keep-largest"])
    assert fixed.n_tets == big.n_tets and fixed.n_nodes == big.n_nodes
    assert tet_volumes(fixed.points, fixed.tets).sum() == pytest.approx(8e-6)


def test_open_surface_is_refused(tmp_path):
    v, f = box_surface([0, 0, 0], [20, 20, 20])
    write_surface(tmp_path / "open.stl", v, f[1:])
    with pytest.raises(MeshCheckError, match="open") as err:
        read_mesh(tmp_path / "open.stl", target_size=5.0)
    assert "open-surface" in {p.kind for p in err.value.problems}


def test_non_manifold_surface_is_refused(tmp_path):
    v, f = box_surface([0, 0, 0], [20, 20, 20])
    v = np.vstack([v, [[10, -10, -10]]])
    f = np.vstack([f, [[0, 1, 8]]])  # a fin on the edge 0-1: three triangles share it
    write_surface(tmp_path / "fin.obj", v, f)
    with pytest.raises(MeshCheckError, match="more than two") as err:
        read_mesh(tmp_path / "fin.obj", target_size=5.0)
    assert "non-manifold" in {p.kind for p in err.value.problems}


def test_interpenetrating_boxes_are_refused_as_self_intersecting(tmp_path):
    v1, f1 = box_surface([0, 0, 0], [20, 20, 20])
    v2, f2 = box_surface([10, 5, 5], [30, 15, 15])
    write_surface(tmp_path / "two.stl", np.vstack([v1, v2]), np.vstack([f1, f2 + 8]))
    with pytest.raises(MeshCheckError, match="boolean union") as err:
        read_mesh(tmp_path / "two.stl", target_size=5.0)
    assert "self-intersecting" in {p.kind for p in err.value.problems}
    # the two boxes are also two pieces: keeping the larger leaves a clean box to mesh
    kept = read_mesh(tmp_path / "two.stl", target_size=10.0, repair=["keep-largest"])
    assert tet_volumes(kept.points, kept.tets).sum() == pytest.approx(8e-6, rel=1e-9)


def test_quadratic_tetrahedra_are_refused_with_a_hint(tmp_path):
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    mid = np.array([(pts[a] + pts[b]) / 2 for a, b in [(0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3)]])
    meshio.write(str(tmp_path / "q.vtu"), meshio.Mesh(np.vstack([pts, mid]), [("tetra10", np.arange(10)[None])]))
    with pytest.raises(vc.MeshError, match="tetra10.*linear"):
        read_mesh(tmp_path / "q.vtu")


def test_file_without_tetrahedra_or_triangles_is_refused(tmp_path):
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    meshio.write(str(tmp_path / "lines.vtu"), meshio.Mesh(pts, [("line", np.array([[0, 1], [1, 2]]))]))
    with pytest.raises(vc.MeshError, match="no tetrahedra and no triangles"):
        read_mesh(tmp_path / "lines.vtu")


def test_missing_file_unknown_units_and_repairs_are_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_mesh(tmp_path / "nope.vtu")
    write_mesh(tmp_path / "b.vtu", box_mesh())
    with pytest.raises(ValueError, match="mm, cm, m"):
        read_mesh(tmp_path / "b.vtu", units="inch")
    with pytest.raises(ValueError, match="the repairs are"):
        read_mesh(tmp_path / "b.vtu", repair=["fix-everything"])
    with pytest.raises(ValueError, match="unknown extension"):
        write_mesh(tmp_path / "b.xyz", box_mesh())


# ---------------------------------------------------------------------------------------------
# command line


def test_cli_import_check_and_convert(tmp_path, capsys):
    mesh = box_mesh()
    tets = mesh.tets.copy()
    tets[0] = tets[0][[1, 0, 2, 3]]
    write_tets(tmp_path / "inv.vtu", mesh.points, tets)
    assert main(["mesh", "check", str(tmp_path / "inv.vtu")]) == 1
    assert "inverted" in capsys.readouterr().out
    assert main(["mesh", "import", str(tmp_path / "inv.vtu"), "-o", str(tmp_path / "bad.vtu")]) == 2
    assert "--reorient" in capsys.readouterr().err
    assert main(["mesh", "import", str(tmp_path / "inv.vtu"), "-o", str(tmp_path / "ok.vtu"), "--reorient"]) == 0
    assert main(["mesh", "check", str(tmp_path / "ok.vtu")]) == 0
    out = capsys.readouterr().out
    assert "dihedral angle" in out and "problems              none" in out
    assert main(["mesh", "convert", str(tmp_path / "ok.vtu"), str(tmp_path / "ok.msh"), "--out-units", "m"]) == 0
    assert np.ptp(meshio.read(str(tmp_path / "ok.msh")).points[:, 0]) == pytest.approx(0.02)


def test_cli_phantom_writes_mm(tmp_path):
    assert main(["mesh", "phantom", "--level", "-1", "-o", str(tmp_path / "liver.vtu")]) == 0
    raw = meshio.read(str(tmp_path / "liver.vtu"))
    assert np.ptp(raw.points[:, 0]) == pytest.approx(200.0, rel=0.02)


def test_every_cli_option_states_its_unit():
    from viscera.cli import build_parser

    parser = build_parser()
    mesh_parser = parser._subparsers._group_actions[0].choices["mesh"]
    actions = mesh_parser._subparsers._group_actions[0].choices
    for name, sub in actions.items():
        for action in sub._actions:
            if action.dest == "help":
                continue
            assert "[" in (action.help or ""), (name, action.dest)
