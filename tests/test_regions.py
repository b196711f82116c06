"""Node selections on box grids with known answers (node (i, j, k) of ``box_grid`` has index
i + (nx+1) (j + (ny+1) k))."""

from __future__ import annotations

import numpy as np
import pytest

import viscera as vc
from viscera import regions as R
from viscera.meshing import MeshData

N = 4  # 4 x 4 x 4 cubes of 1 cm: nodes 0..4 along each axis, 125 nodes


def nid(i, j, k) -> int:
    return i + (N + 1) * (j + (N + 1) * k)


@pytest.fixture(scope="module")
def cube() -> vc.Mesh:
    return vc.Mesh.box_grid([N, N, N], [0.04, 0.04, 0.04])


@pytest.fixture(params=["core", "meshdata"])
def mesh(request, cube):
    return cube if request.param == "core" else MeshData.from_core(cube)


def test_box_selects_the_corner_cube_nodes(cube):
    got = R.box(cube.points, [0, 0, 0], [0.01, 0.01, 0.01])
    want = sorted(nid(i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1))
    np.testing.assert_array_equal(got, want)
    assert got.dtype == np.int64
    with pytest.raises(ValueError, match="swap"):
        R.box(cube.points, [0.01, 0, 0], [0, 0.01, 0.01])


def test_sphere_selects_centre_and_six_neighbours(cube):
    got = R.sphere(cube.points, [0.02, 0.02, 0.02], 0.01)
    want = sorted([nid(2, 2, 2), nid(1, 2, 2), nid(3, 2, 2), nid(2, 1, 2), nid(2, 3, 2), nid(2, 2, 1), nid(2, 2, 3)])
    np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError, match="positive"):
        R.sphere(cube.points, [0, 0, 0], 0.0)


def test_plane_side_includes_the_plane(cube):
    got = R.plane_side(cube.points, [0.02, 0, 0], [2.0, 0, 0])  # normal need not be unit
    assert len(got) == 3 * 25
    assert (cube.points[got, 0] >= 0.02 - 1e-15).all()
    with pytest.raises(ValueError, match="zero vector"):
        R.plane_side(cube.points, [0, 0, 0], [0, 0, 0])


def test_ids_are_validated_sorted_unique():
    np.testing.assert_array_equal(R.ids(10, [3, 1, 3]), [1, 3])
    with pytest.raises(ValueError, match=r"out of range.*0\.\.9"):
        R.ids(10, [2, 10])
    with pytest.raises(ValueError, match="empty"):
        R.ids(10, [])


def test_ends_follow_the_principal_axis_of_a_rotated_bar():
    bar = vc.Mesh.box_grid([10, 2, 2], [0.10, 0.02, 0.02])
    theta = np.radians(30.0)
    rot = np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0], [0, 0, 1]])
    rot = rot @ np.array([[1, 0, 0], [0, np.cos(0.4), -np.sin(0.4)], [0, np.sin(0.4), np.cos(0.4)]])
    pts = bar.points @ rot.T + np.array([0.3, -0.2, 0.1])
    axis = R.principal_axis(pts)
    assert abs(abs(axis @ rot[:, 0]) - 1) < 1e-12
    low, high = R.ends(pts, 0.1)
    x = bar.points[:, 0]
    first, last = np.flatnonzero(x <= 0.01 + 1e-12), np.flatnonzero(x >= 0.09 - 1e-12)
    assert {tuple(low), tuple(high)} == {tuple(first), tuple(last)}
    both = R.select(MeshData(pts, bar.tets), {"ends": 0.1})
    np.testing.assert_array_equal(both, np.union1d(first, last))
    np.testing.assert_array_equal(R.end(pts, "low", 0.1), low)
    with pytest.raises(ValueError, match=r"\(0, 0.5\)"):
        R.end(pts, "high", 0.6)


def test_roi_neighbours_sorted_by_distance_without_the_node(mesh):
    centre = nid(2, 2, 4)  # middle of the top face
    on_face = R.roi_neighbours(mesh, centre, 0.0101)
    np.testing.assert_array_equal(on_face, sorted([nid(1, 2, 4), nid(3, 2, 4), nid(2, 1, 4), nid(2, 3, 4)]))
    everywhere = R.roi_neighbours(mesh, centre, 0.0101, surface_only=False)
    assert set(everywhere) == set(on_face) | {nid(2, 2, 3)}
    wider = R.roi_neighbours(mesh, centre, 0.015)
    d = np.linalg.norm(np.asarray(mesh.points)[wider] - np.asarray(mesh.points)[centre], axis=1)
    assert (np.diff(d) >= -1e-15).all() and centre not in wider and len(wider) == 8
    with pytest.raises(ValueError, match="out of range"):
        R.roi_neighbours(mesh, 125, 0.01)


def test_nearest_and_top_surface_nodes(mesh):
    assert R.nearest_surface_node(mesh, [0.021, 0.019, 0.05]) == nid(2, 2, 4)
    # the interior node (2, 2, 2) is nearest to the centre, but it is not on the surface
    assert R.nearest_surface_node(mesh, [0.02, 0.02, 0.021]) != nid(2, 2, 2)
    assert R.top_surface_node(mesh) == nid(2, 2, 4)
    assert len(R.surface_nodes(mesh)) == 125 - 27


def test_select_reads_region_tables_in_file_units(mesh):
    np.testing.assert_array_equal(R.select(mesh, {"box": {"min": [0, 0, 0], "max": [10, 10, 10]}}),
                                  R.box(mesh.points, [0, 0, 0], [0.01, 0.01, 0.01]))
    np.testing.assert_array_equal(R.select(mesh, {"sphere": {"centre": [2, 2, 2], "radius": 1}}, units="cm"),
                                  R.sphere(mesh.points, [0.02, 0.02, 0.02], 0.01))
    assert len(R.select(mesh, {"plane": {"point": [0, 0, 40], "normal": [0, 0, 1]}})) == 25
    assert R.select(mesh, {"nearest_surface": "top"}).tolist() == [nid(2, 2, 4)]
    assert R.select(mesh, {"nearest_surface": [0.02, 0.02, 0.05]}, units="m").tolist() == [nid(2, 2, 4)]
    assert len(R.select(mesh, {"surface": True})) == 98
    assert R.select(mesh, {"end": "high", "fraction": 0.2}).tolist() == R.end(mesh.points, "high", 0.2).tolist()
    assert R.select(mesh, {"ids": [5, 0]}).tolist() == [0, 5]
    # surface_only filters: a 1 cm sphere in the middle of the cube holds no surface node
    with pytest.raises(ValueError, match="selects no node"):
        R.select(mesh, {"sphere": {"centre": [20, 20, 20], "radius": 10}, "surface_only": True})


def test_select_refuses_unknown_missing_and_double_keys(mesh):
    with pytest.raises(ValueError, match="the selectors are ends, end, box"):
        R.select(mesh, {"cylinder": 1})
    with pytest.raises(ValueError, match="no selector"):
        R.select(mesh, {"surface_only": True})
    with pytest.raises(ValueError, match="several selectors"):
        R.select(mesh, {"ends": 0.1, "surface": True})
    with pytest.raises(ValueError, match="selects no node"):
        R.select(mesh, {"box": {"min": [100, 100, 100], "max": [200, 200, 200]}})
    with pytest.raises(ValueError, match=r"box must be \{min"):
        R.select(mesh, {"box": [0, 0, 0]})
