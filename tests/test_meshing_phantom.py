"""The built-in liver phantom: size against the founding paper, shape, quality, determinism."""

from __future__ import annotations

import numpy as np
import pytest

import viscera as vc
from viscera.meshing import (
    MeshData,
    boundary_triangles,
    check_mesh,
    check_surface,
    enclosed_volume,
    liver_inside,
    liver_phantom,
    liver_surface,
    quality_report,
    tet_volumes,
)
from viscera.meshing.phantom import PINNED_SHA256, PINNED_SHA256_COARSE, LiverShape

PAPER_NODES, PAPER_TETS = 4055, 9126


@pytest.fixture(scope="module")
def level0():
    return liver_phantom(0)


@pytest.fixture(scope="module")
def coarse():
    return liver_phantom(-1)


def test_default_level_has_the_papers_size_within_15_percent(level0):
    assert abs(level0.n_nodes / PAPER_NODES - 1) < 0.15, level0.n_nodes
    assert abs(level0.n_tets / PAPER_TETS - 1) < 0.15, level0.n_tets


def test_coarse_level_is_small_and_coarser_than_default(coarse, level0):
    assert 800 <= coarse.n_nodes <= 1500
    assert coarse.n_nodes < level0.n_nodes and coarse.n_tets < level0.n_tets


@pytest.mark.slow
def test_finer_level_has_about_twice_the_nodes(level0):
    fine = liver_phantom(1)
    assert 1.6 < fine.n_nodes / level0.n_nodes < 2.6
    assert fine.n_tets > level0.n_tets


def test_bounding_box_is_adult_liver_sized_with_x_longest(level0):
    ext = np.ptp(level0.points, axis=0)
    np.testing.assert_allclose(ext, [0.20, 0.15, 0.10], rtol=0.06)
    assert ext[0] > ext[1] > ext[2]


def test_volume_is_that_of_an_adult_liver_and_matches_the_analytic_shape(level0):
    vol = float(tet_volumes(level0.points, level0.tets).sum())
    assert 1.2e-3 < vol < 1.9e-3
    v, f = liver_surface(6)  # a much finer triangulation of the same analytic surface
    assert vol == pytest.approx(enclosed_volume(v, f), rel=0.01)


def test_right_lobe_is_thick_and_left_lobe_tapers_to_a_thin_edge(level0):
    x = level0.points
    def thickness(x0: float) -> float:
        sl = np.abs(x[:, 0] - x0) < 0.01
        return float(np.ptp(x[sl, 2]))
    assert thickness(-0.04) > 0.08
    assert thickness(0.08) < 0.35 * thickness(-0.04)


def test_all_tetrahedra_positive_with_good_dihedral_angles(level0, coarse):
    for mesh in (level0, coarse):
        assert (tet_volumes(mesh.points, mesh.tets) > 0).all()
        report = quality_report(mesh)
        assert report.min_dihedral_deg > 5.0, report.min_dihedral_deg
        assert report.max_dihedral_deg < 175.0
        assert report.ok
        assert not [p for p in check_mesh(mesh) if p.severity == "error"]


def test_boundary_is_one_closed_manifold_surface_on_the_analytic_shape(level0):
    tri = boundary_triangles(level0)
    assert check_surface(level0.points, tri) == []
    nodes = np.unique(tri)
    u = LiverShape().inverse(level0.points[nodes])
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), 1.0, atol=1e-9)
    interior = np.setdiff1d(np.arange(level0.n_nodes), nodes)
    assert liver_inside(level0.points[interior]).all()


def test_engine_accepts_the_phantom(coarse):
    mesh = coarse.to_core()
    assert isinstance(mesh, vc.Mesh)
    assert mesh.volume == pytest.approx(float(tet_volumes(coarse.points, coarse.tets).sum()))


def test_generation_is_deterministic_and_hash_is_pinned(coarse, level0):
    from viscera.meshing.phantom import _build

    points, tets, _ = _build.__wrapped__(-1)  # a second generation, bypassing the in-memory cache
    again = MeshData(points, tets)
    assert again.sha256() == coarse.sha256()
    np.testing.assert_array_equal(again.tets, coarse.tets)
    assert coarse.sha256() == PINNED_SHA256_COARSE
    assert level0.sha256() == PINNED_SHA256


def test_info_records_generator_level_and_parameters(level0):
    assert level0.info["generator"] == "viscera.meshing.liver_phantom"
    assert level0.info["level"] == 0
    assert level0.info["mesher"] == "netgen"
    assert level0.info["shape"]["a"] == 0.1


@pytest.mark.parametrize("bad", [3, -2, 0.5, "0", True])
def test_unknown_level_is_refused_naming_the_levels(bad):
    with pytest.raises(ValueError, match="use one of"):
        liver_phantom(bad)
