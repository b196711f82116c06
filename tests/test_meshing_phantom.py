"""The built-in liver phantom: size against the founding paper, shape, quality; the shipped levels
(checked by their sha256 on load) and the generator (tested by its properties, never by a hash:
netgen's output depends on the CPU)."""

from __future__ import annotations

import json
import shutil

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
from viscera.meshing import phantom
from viscera.meshing.phantom import LiverShape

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
    assert quality_report(level0).min_dihedral_deg >= 8.0  # the shipped mesh keeps what docs/meshing.md says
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


def test_every_level_is_shipped_with_its_manifest_entry():
    manifest = json.loads(phantom.MANIFEST.read_text())
    assert sorted(int(k) for k in manifest["levels"]) == sorted(phantom.LEVELS)
    for level in phantom.LEVELS:
        entry = manifest["levels"][str(level)]
        mesh = liver_phantom(level)
        assert (mesh.n_nodes, mesh.n_tets) == (entry["nodes"], entry["tets"])
        assert mesh.info["source"] == "shipped" and mesh.info["level"] == level
    # the reference this machine produced: level 0 keeps exactly the counts everything is keyed to
    assert (manifest["levels"]["0"]["nodes"], manifest["levels"]["0"]["tets"]) == (3711, 9829)
    total = sum((phantom.PHANTOM_DIR / e["file"]).stat().st_size for e in manifest["levels"].values())
    assert total < 2_000_000, total


def test_returned_meshes_are_copies_of_the_cached_data(coarse):
    mesh = liver_phantom(-1)
    mesh.points[0] += 1.0
    assert np.array_equal(liver_phantom(-1).points, coarse.points)


@pytest.fixture()
def shipped_copy(tmp_path, monkeypatch):
    """The shipped phantom folder copied to tmp_path and used instead of the package's."""
    folder = tmp_path / "phantoms"
    shutil.copytree(phantom.PHANTOM_DIR, folder)
    monkeypatch.setattr(phantom, "PHANTOM_DIR", folder)
    monkeypatch.setattr(phantom, "MANIFEST", folder / "manifest.json")
    phantom._load_shipped.cache_clear()
    yield folder
    phantom._load_shipped.cache_clear()


def test_a_damaged_shipped_file_is_refused_naming_the_file_and_the_fix(shipped_copy):
    path = shipped_copy / "level_-1.npz"
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    path.write_bytes(bytes(raw))
    with pytest.raises(vc.MeshError, match=r"level_-1\.npz is damaged.*reinstall viscera.*--regenerate"):
        liver_phantom(-1)
    path.unlink()
    with pytest.raises(vc.MeshError, match=r"level_-1\.npz cannot be read.*reinstall viscera"):
        liver_phantom(-1)
    (shipped_copy / "manifest.json").write_text("{not json")
    with pytest.raises(vc.MeshError, match="manifest.*reinstall viscera"):
        liver_phantom(0)


@pytest.fixture(scope="module")
def regenerated():
    """Level -1 generated on this machine (not the shipped data)."""
    return liver_phantom(-1, regenerate=True)


def _generator_properties(mesh: MeshData, shipped: MeshData, min_dihedral_deg: float) -> None:
    """What the generator must give on any machine: the shipped mesh's size within a few percent,
    quality bounds, a closed manifold surface on the analytic shape and the analytic volume."""
    assert mesh.info["source"] == "regenerated"
    assert abs(mesh.n_nodes / shipped.n_nodes - 1) < 0.03, (mesh.n_nodes, shipped.n_nodes)
    assert abs(mesh.n_tets / shipped.n_tets - 1) < 0.03, (mesh.n_tets, shipped.n_tets)
    report = quality_report(mesh)
    assert report.ok, report.problems
    assert report.min_dihedral_deg > min_dihedral_deg and report.max_dihedral_deg < 175.0
    # shipped: min 0.074 / 0.045, 1st percentile 0.16 / 0.15, median 0.41 / 0.48 (levels -1 / 0)
    rr = report.radius_ratio_percentiles
    assert rr[0] > 0.02 and rr[1] > 0.1 and rr[50] > 0.35, rr
    tri = boundary_triangles(mesh)
    assert check_surface(mesh.points, tri) == []
    u = LiverShape().inverse(mesh.points[np.unique(tri)])
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), 1.0, atol=1e-9)
    v, f = liver_surface(6)
    vol = float(tet_volumes(mesh.points, mesh.tets).sum())
    assert vol == pytest.approx(enclosed_volume(v, f), rel=0.01)


def test_generator_gives_the_shipped_size_and_quality_on_this_machine(regenerated, coarse):
    _generator_properties(regenerated, coarse, min_dihedral_deg=5.0)


@pytest.mark.slow
def test_generator_level0_properties(level0):
    # another x86-64 machine gave 6.9 deg here (8.0 deg on the shipped mesh)
    _generator_properties(liver_phantom(0, regenerate=True), level0, min_dihedral_deg=6.0)


def test_info_records_generator_level_and_parameters(level0):
    assert level0.info["generator"] == "viscera.meshing.liver_phantom"
    assert level0.info["level"] == 0
    assert level0.info["mesher"] == "netgen"
    assert level0.info["shape"]["a"] == 0.1
    assert level0.info["source"] == "shipped" and level0.info["file"] == "level_0.npz"


@pytest.mark.parametrize("bad", [3, -2, 0.5, "0", True])
def test_unknown_level_is_refused_naming_the_levels(bad):
    with pytest.raises(ValueError, match="use one of"):
        liver_phantom(bad)


def test_cli_writes_the_shipped_mesh_or_regenerates_it(tmp_path, capsys, coarse):
    from viscera.cli import main
    from viscera.meshing import read_mesh

    assert main(["mesh", "phantom", "--level", "-1", "-o", str(tmp_path / "shipped.vtu"), "--units", "m"]) == 0
    assert "930 nodes, 2212 tetrahedra" in capsys.readouterr().out
    np.testing.assert_allclose(read_mesh(tmp_path / "shipped.vtu", units="m").points, coarse.points, atol=1e-12)
    assert main(["mesh", "phantom", "--level", "-1", "--regenerate", "-o", str(tmp_path / "new.vtu")]) == 0
    again = read_mesh(tmp_path / "new.vtu", units="mm")
    assert abs(again.n_nodes / coarse.n_nodes - 1) < 0.03
