"""The default real-time liver end to end on the coarse liver: the probe design trained into a
store, reduced by the one reductor, saved as a .vrom and loaded back; which model `viscera demo`
and `viscera serve` pick; the shipped model's hash check; the viewer's trained-region overlay."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from viscera.exceptions import ReducedModelFileError
from viscera.rom import build
from viscera.rom import probe_design as pd
from viscera.rom.reduced_model import ReducedModel
from viscera.rom.reductor import reduce


@pytest.fixture(scope="module")
def liver():
    from viscera.rom.problem import OrganProblem

    return OrganProblem.default_liver(level=-1)


@pytest.fixture(scope="module")
def built(tmp_path_factory, liver):
    """A small hyper-reduced liver: 6 whole-surface probe pushes (one held), 4 modes."""
    d = tmp_path_factory.mktemp("hyper")
    design = pd.ProbeDesign(n_train=6, n_select=1, hold_fraction=0.25, hold_s=2.0)
    config = build.HyperConfig(level=-1, n_modes=4, tau=1e-2, design=design, scheduler="serial")
    model, results = build.build_hyper_model(config, d / "s.zarr", d / "m.vrom", problem=liver, progress=False)
    return d, config, model, results


def _press(rt, point, normal, depth=0.004, steps=4):
    """Probe force [N] after pushing a 6 mm sphere ``depth`` into the surface at ``point``."""
    state = rt.new_state()
    out = None
    for k in range(1, steps + 1):
        centre = np.asarray(point) + (0.006 - depth * k / steps) * np.asarray(normal)
        out = rt.step(state, centre.tolist(), 1e-3)
    return np.asarray(out["probe_force"]), out


def test_saved_model_steps_like_the_in_memory_reduction(built, liver):
    d, config, model, results = built
    store = pd.probe_store(d / "s.zarr", liver, config.design)
    done = set(store.completed())
    train = [c for c in pd.store_cases(store) if c.role == "train" and c.index in done]
    assert len(train) >= 4
    Q = np.vstack([store.case(c.index).displacements for c in train])
    T = np.concatenate([store.case(c.index).stats["times_s"] for c in train])
    red = reduce(liver.model(viscoelastic=True), Q, n_modes=4, times=T, hyper="ecsw", tau=1e-2)
    faces = liver.boundary_faces()
    in_memory = red.runtime(liver.model(viscoelastic=True), np.unique(faces), faces, liver.fixed)
    loaded = ReducedModel.load(d / "m.vrom", liver)
    assert loaded.operator == "hyper" and loaded.n_modes == 4
    assert np.array_equal(loaded.hyper["elements"], red.elements) and np.array_equal(loaded.hyper["nodes"], red.nodes)
    c = train[0]
    f_mem, _ = _press(in_memory, c.point, c.normal)
    f_file, out = _press(loaded.runtime(), c.point, c.normal)
    assert np.linalg.norm(f_mem) > 0.05  # the press loads the organ
    assert np.linalg.norm(f_file - f_mem) <= 1e-9 * np.linalg.norm(f_mem)
    # at a trained position and depth the coverage indicator says the model's own error: its
    # measured e_0 (the median field error on the selection case), so this 4-mode model is
    # flagged even where it was trained, as it should be (e_0 is far above 5 %)
    e0 = loaded.hyper["coverage"]["base_error"]
    assert e0 <= out["error_estimate"] <= 1.1 * e0 and out["error_flag"] == (out["error_estimate"] > 0.05)


def test_build_reports_solves_basis_samples_and_file_size(built, liver):
    d, _, model, r = built
    assert r["solves"]["done"] + r["solves"]["failed"] == 7 and r["n_modes"] == 4
    assert r["solves"]["complete"] == r["solves"]["done"] and r["solves"]["case_seconds"] > 0
    assert 0 < r["sampled_elements"]["sampled"] < r["sampled_elements"]["of"] == liver.mesh.n_tets
    assert 0 < r["sampled_nodes"]["sampled"] < r["sampled_nodes"]["of"] == liver.mesh.n_nodes
    assert r["vrom_bytes"] == (d / "m.vrom").stat().st_size
    text = build.format_hyper_results(r)
    assert "4 modes" in text and "elements" in text and "MB" in text
    for phase in ("train", "reduce", "save"):
        assert phase in r["timings_s"]


def test_a_second_build_resumes_from_the_store(built, liver):
    d, config, _, _ = built
    _, again = build.build_hyper_model(config, d / "s.zarr", d / "m2.vrom", problem=liver, progress=False)
    assert again["solves"]["done"] == 0 and again["solves"]["complete"] + again["solves"]["failed"] == 7


def test_indicator_flags_a_press_far_outside_the_training_range(built, liver):
    d, _, _, _ = built
    rt = ReducedModel.load(d / "m.vrom").runtime()
    cov = ReducedModel.load(d / "m.vrom").hyper["coverage"]
    x = liver.mesh.points
    node = int(np.argmax(x[:, 2]))
    normals = pd.vertex_normals(x, liver.boundary_faces())
    # twice the deepest trained push: outside the design whatever the position
    _, out = _press(rt, x[node], normals[node], depth=2.0 * cov["max_depth_m"], steps=12)
    assert out["error_flag"]


def test_demo_and_serve_pick_the_hyper_model_by_default(monkeypatch, tmp_path):
    from viscera.cli import build_parser
    from viscera.cli.demo import default_model

    calls = []
    monkeypatch.setattr(build, "real_time_liver",
                        lambda level, cache, **kw: calls.append(("hyper", level, kw)) or (tmp_path / "h.vrom", None))
    monkeypatch.setattr(build, "default_reduced_liver",
                        lambda **kw: calls.append(("paper", kw["level"], kw)) or tmp_path / "p.vrom")
    parser = build_parser()
    assert default_model(parser.parse_args(["demo"])) == tmp_path / "h.vrom"
    assert default_model(parser.parse_args(["serve", "--level", "-1"])) == tmp_path / "h.vrom"
    assert default_model(parser.parse_args(["demo", "--paper-model"])) == tmp_path / "p.vrom"
    assert default_model(parser.parse_args(["serve", "--paper-model"])) == tmp_path / "p.vrom"
    # without --level: the level of the shipped patched liver (the most accurate), else 0
    shipped = build.shipped_levels(operator="patched")
    first = max(shipped) if shipped else 0
    assert [(k, lv) for k, lv, _ in calls] == [("hyper", first), ("hyper", -1), ("paper", 0), ("paper", 0)]
    default_model(parser.parse_args(["demo", "--modes", "8", "--scheduler", "tcp://127.0.0.1:8786"]))
    cfg = calls[-1][2]["config"]
    assert cfg.n_modes == 8 and cfg.scheduler == "tcp://127.0.0.1:8786" and calls[-1][1] == 0
    default_model(parser.parse_args(["demo", "--global-model"]))
    assert calls[-1][1] == 0  # another model asked for: the default level 0


def test_demo_and_serve_build_the_patched_model_on_request(monkeypatch, tmp_path):
    from viscera.cli import CliError, build_parser
    from viscera.cli.demo import default_model

    calls = []
    monkeypatch.setattr(build, "default_patched_liver",
                        lambda level, cache, **kw: calls.append((level, kw["config"])) or (tmp_path / "pt.vrom", None))
    parser = build_parser()
    assert default_model(parser.parse_args(["demo", "--patched", "--level", "-1"])) == tmp_path / "pt.vrom"
    assert default_model(parser.parse_args(["serve", "--patched", "--patch-spacing-mm", "20"])) == tmp_path / "pt.vrom"
    (lv0, c0), (lv1, c1) = calls
    assert (lv0, lv1) == (-1, 0) and c0.patched and c1.patched
    assert c1.patch_spacing_m == pytest.approx(0.020)  # mm at the edge, m inside
    for argv, what in ((["demo", "--patch-spacing-mm", "20"], "add --patched"),
                       (["demo", "--patched", "--paper-model"], "choose one"),
                       (["demo", "--patched", "--patch-spacing-mm", "-5"], "patch-spacing-mm")):
        with pytest.raises(CliError) as e:
            default_model(parser.parse_args(argv))
        assert what in (str(e.value) + " " + str(getattr(e.value, "hint", ""))), (argv, e.value)
    assert "[mm]" in parser._subparsers._group_actions[0].choices["demo"].format_help()


def test_shipped_model_is_hash_checked_and_a_damaged_file_names_the_fix(built, tmp_path):
    d, _, _, results = built
    entry = build.write_shipped_model(d / "m.vrom", -1, results, directory=tmp_path)
    assert entry["sha256"] == hashlib.sha256((tmp_path / entry["file"]).read_bytes()).hexdigest()
    assert entry["built_with"]["n_modes"] == 4 and entry["built_with"]["tau"] == 1e-2
    assert build.shipped_liver_model(-1, tmp_path) == tmp_path / entry["file"]
    assert build.shipped_liver_model(0, tmp_path) is None  # not shipped for that level
    raw = bytearray((tmp_path / entry["file"]).read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (tmp_path / entry["file"]).write_bytes(bytes(raw))
    with pytest.raises(ReducedModelFileError, match="damaged or was changed") as e:
        build.shipped_liver_model(-1, tmp_path)
    assert "--rebuild" in str(e.value) and "reinstall" in str(e.value)


def test_every_shipped_model_matches_its_manifest_and_is_package_data():
    manifest = json.loads((build.SHIPPED_DIR / "manifest.json").read_text())
    assert manifest["models"], "no real-time liver is shipped"
    for level, entry in manifest["models"].items():
        path = build.shipped_liver_model(int(level))
        assert path is not None and path.stat().st_size == entry["bytes"] <= build.SHIPPED_MAX_BYTES
        model = ReducedModel.load(path)
        assert model.operator == "hyper" and model.hyper.get("coverage")
        assert entry["mesh_sha256"] == model.provenance["mesh_sha256"]
    import subprocess

    names = ["manifest.json"] + [e["file"] for section in build.SHIPPED_SECTIONS.values()
                                 for e in manifest.get(section, {}).values()]
    root = Path(__file__).resolve().parent.parent
    tracked = subprocess.run(["git", "ls-files", "python/viscera/rom/shipped"], cwd=root, capture_output=True,
                             text=True, check=False)
    if tracked.returncode == 0 and tracked.stdout:  # inside a git checkout: every shipped file is committed
        assert sorted(Path(p).name for p in tracked.stdout.split()) == sorted(names)


def test_viewer_shows_no_trained_region_for_the_whole_surface_model(built):
    from viscera.viewer import reduced_model_catalog

    d, _, _, _ = built
    catalog = reduced_model_catalog({"liver": d / "m.vrom"})
    try:
        scenario = catalog.open("reduced", "liver")
        assert len(scenario.geometry.trained) == 0
    finally:
        catalog.close()


def test_viewer_runs_the_error_check_beside_the_hyper_model(built):
    """The hyper-reduced file holds its full model, so the viewer's reduced loop runs the
    Newton-step error check beside it (and says so); without it the coverage indicator."""
    from viscera.viewer import reduced_model_catalog

    d, _, _, _ = built
    catalog = reduced_model_catalog({"liver": d / "m.vrom"})
    try:
        scenario = catalog.open("reduced", "liver")
        assert scenario.loop.error_indicator == "newton_check" and "Newton step" in scenario.label
        assert scenario.loop.snapshot()["error_check"]["pending"] is False
    finally:
        catalog.close()
    catalog = reduced_model_catalog({"liver": d / "m.vrom"}, error_check=False)
    try:
        scenario = catalog.open("reduced", "liver")
        assert scenario.loop.error_indicator == "coverage" and "coverage" in scenario.label
        assert scenario.loop.snapshot()["error_check"] is None
    finally:
        catalog.close()


def test_a_version_2_hyper_file_without_coverage_still_loads(built, tmp_path):
    d, _, _, _ = built
    model = ReducedModel.load(d / "m.vrom")
    model.hyper = {k: v for k, v in model.hyper.items() if k not in ("coverage", "coverage_points")}
    model.save(tmp_path / "old.vrom")
    again = ReducedModel.load(tmp_path / "old.vrom")
    assert "coverage" not in again.hyper
    assert again.runtime().operator == "hyper"


def test_hyper_config_refuses_bad_settings():
    import viscera as vc

    for bad in ({"n_modes": 0}, {"tau": 0.0}, {"tau": 1.5}, {"n_workers": 0}):
        with pytest.raises(vc.ParameterError):
            build.HyperConfig(**bad)


def test_paper_region_model_keeps_its_trained_dots(tmp_path_factory):
    """The paper-way model records its training region: the viewer keeps the white dots for it."""
    from viewer_support import box_model

    from viscera.viewer import reduced_model_catalog

    catalog = reduced_model_catalog({"liver": box_model(tmp_path_factory)})
    try:
        assert len(catalog.open("reduced", "liver").geometry.trained) > 0
    finally:
        catalog.close()


def test_build_calibrates_the_error_check_on_its_selection_case(built, liver):
    """The build steps the model through its selection case, checks each ramp record on the full
    model and writes the threshold that flags every record above 5 % into the file; the viewer's
    loop then compares with that threshold. Recomputed here from the store: the same readings."""
    import viscera._core as core
    from viscera.rom.error_calibration import selection_readings
    from viscera.viewer.sources import error_check_for

    d, config, model, results = built
    c = results["error_check"]
    assert c is not None and c["n_cases"] == 1 and c["tangent"] == "initial"
    assert c["n_records"] == config.design.protocol.n_ramp
    assert c["flagged_above_target"] == c["n_above_target"]  # no selection record above 5 % missed
    assert 0 < c["threshold"] <= c["threshold_ratio_rule"] and c["base_error"] > 0
    loaded = ReducedModel.load(d / "m.vrom", liver)
    assert loaded.hyper["error_check"]["threshold"] == pytest.approx(c["threshold"], rel=1e-15)
    assert loaded.hyper["coverage"]["base_error"] == pytest.approx(c["base_error"], rel=1e-15)
    rt = loaded.runtime()
    check, threshold, _ = error_check_for(loaded, rt)
    assert threshold == pytest.approx(c["threshold"], rel=1e-15)
    store = pd.probe_store(d / "s.zarr", liver, config.design)
    sel = [x for x in pd.store_cases(store) if x.role == "select"]
    refs = {x.index: store.case(x.index).displacements for x in sel}
    est, truth = selection_readings(check, rt, liver, sel, refs, config.design.protocol,
                                    pd.probe_stiffness(liver, config.design.protocol))
    assert np.all(truth > 0) and np.all(np.isfinite(est))
    assert np.sum(truth > c["target"]) == c["n_above_target"]
    assert np.all(est[truth > c["target"]] > c["threshold"])
    assert isinstance(core.DEFAULT_ERROR_THRESHOLD, float)


def test_the_patched_model_is_built_and_cached_like_the_default_one(built, liver):
    """`HyperConfig(patched=True)` runs the same pipeline (store resumed, no solve) into a compact
    patched .vrom; `default_patched_liver` caches it and a second call reuses the file."""
    import shutil
    from dataclasses import replace

    from viscera.rom.patched import PatchColumns

    d, config, _, _ = built
    cfg = replace(config, patched=True, patch_spacing_m=0.09, patch_nodes=2)
    assert build.hyper_config_key(liver, cfg) != build.hyper_config_key(liver, config)
    cache = d / "cache"
    store = cache / f"probe-l-1-{build.probe_store_key(liver, config.probe_design())}.zarr"
    shutil.copytree(d / "s.zarr", store)  # the trained store, where default_liver_model looks for it
    path, r = build.default_patched_liver(-1, cache, config=cfg, progress=False)
    assert path.name.startswith("liver-patched-l-1-") and r["solves"]["done"] == 0
    model = ReducedModel.load(path, liver)
    assert model.operator == "patched" and model.n_patches == r["n_patches"] >= 3
    assert r["n_modes"] == 8 and isinstance(model.patched["columns"], PatchColumns)
    assert model.provenance["config_key"] == build.hyper_config_key(liver, cfg)
    assert r["vrom_bytes"] == path.stat().st_size
    text = build.format_hyper_results(r)
    assert "patches of 8 modes" in text and "per patch" in text and "MB" in text
    # the error check calibrated on the selection case as for the single-basis model, and read back
    c = r["error_check"]
    assert c is not None and c["n_cases"] == 1 and c["flagged_above_target"] == c["n_above_target"]
    assert model.patched["error_check"]["threshold"] == pytest.approx(c["threshold"], rel=1e-15)
    from viscera.viewer.sources import error_check_for

    _, threshold, _ = error_check_for(model, model.runtime())
    assert threshold == pytest.approx(c["threshold"], rel=1e-15)
    assert "error check: threshold" in text
    assert build.patched_parts_dir(path).is_dir() and any(build.patched_parts_dir(path).glob("responses-*.npz"))
    again, none = build.default_patched_liver(-1, cache, config=cfg, progress=False)
    assert again == path and none is None
    import viscera as vc

    with pytest.raises(vc.ParameterError, match="spacing_m"):
        build.HyperConfig(level=-1, patched=True, patch_spacing_m=0.0)


def test_the_patched_model_is_shipped_small_hash_checked_calibrated_and_recomputed_at_load():
    from viscera.rom.reduced_model import RECOMPUTED_VERSIONS, read_header

    manifest = json.loads((build.SHIPPED_DIR / "manifest.json").read_text())
    assert manifest["patched_models"], "no patched liver is shipped"
    for level, entry in manifest["patched_models"].items():
        path = build.shipped_liver_model(int(level), operator="patched")
        assert path is not None and path.name == entry["file"]
        assert path.stat().st_size == entry["bytes"] <= build.SHIPPED_MAX_BYTES
        assert entry["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
        meta = read_header(path)
        assert meta["operator"] == "patched" and meta["version"] == entry["file_version"]
        assert meta["version"] in RECOMPUTED_VERSIONS  # 5, or 6 with its push columns stored
        assert meta["provenance"]["mesh_sha256"] == entry["mesh_sha256"]
        check = meta["patched"]["error_check"]  # the build's calibration, in the shipped file itself
        assert check["threshold"] > 0 and entry["error_check"]["threshold"] == check["threshold"]
        assert meta["patched"]["columns_recipe"]["tolerance"] > 0
    assert build.shipped_levels(operator="patched") == sorted(int(k) for k in manifest["patched_models"])


def test_the_default_real_time_liver_is_the_shipped_patched_model(monkeypatch, tmp_path):
    if -1 not in build.shipped_levels(operator="patched"):
        pytest.skip("no patched liver of level -1 is shipped")
    primed = []
    monkeypatch.setattr(build, "prime_columns_cache", lambda path, cache, **kw: primed.append((path, cache)))
    monkeypatch.setattr(build, "default_liver_model", lambda *a, **kw: pytest.fail("nothing should be built"))
    path, results = build.real_time_liver(-1, tmp_path, progress=False)
    assert results is None and path == build.shipped_liver_model(-1, operator="patched")
    assert primed == [(path, tmp_path)]  # the columns solved once into the cache, before the viewer's load
    path, _ = build.real_time_liver(-1, tmp_path, global_model=True, progress=False)
    assert path == build.shipped_liver_model(-1) and len(primed) == 1


def test_demo_and_serve_take_the_global_model_on_request(monkeypatch, tmp_path, capsys):
    from viscera.cli import CliError, build_parser
    from viscera.cli.demo import default_model

    calls = []
    monkeypatch.setattr(build, "real_time_liver",
                        lambda level, cache, **kw: calls.append((level, kw["global_model"])) or (tmp_path / "m", None))
    parser = build_parser()
    default_model(parser.parse_args(["demo", "--level", "-1"]))
    shipped_patched = -1 in build.shipped_levels(operator="patched")
    assert ("patched, node-patch local bases" in capsys.readouterr().out) == shipped_patched
    default_model(parser.parse_args(["serve", "--level", "-1", "--global-model"]))
    assert "one global basis" in capsys.readouterr().out
    assert calls == [(-1, False), (-1, True)]
    for argv in (["demo", "--global-model", "--patched"], ["serve", "--global-model", "--paper-model"]):
        with pytest.raises(CliError, match="name different models"):
            default_model(parser.parse_args(argv))
    assert "--global-model" in parser._subparsers._group_actions[0].choices["demo"].format_help()
