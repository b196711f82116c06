"""Experiments (viscera.experiments): the physics of creep, relaxation and ramp runs, reruns from
inputs.toml, checkpoint/resume, and the validation of experiment files.

All runs use the 40 x 10 x 10 mm liver bar of examples/experiments/box_creep.toml (8 x 2 x 2
cubes, 81 nodes, ends fixed, a load at the middle of the top face): each takes well under a second.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from viscera.experiments import (
    ExperimentError,
    ExperimentSpec,
    build,
    builtin,
    load_experiment,
    run_experiment,
)

ROOT = Path(__file__).resolve().parent.parent
BOX = ROOT / "examples" / "experiments" / "box_creep.toml"
G_INF = 1.0 - 0.5054 - 0.1485  # the paper's liver Prony series


def box(kind: str = "creep", **changes: Any) -> ExperimentSpec:
    """The box_creep example turned into ``kind``; ``changes`` maps "section.key" to a value
    (``None`` deletes the key)."""
    doc = tomllib.loads(BOX.read_text())
    doc["experiment"]["kind"] = kind
    if kind == "relaxation":
        del doc["load"]["force_N"]
        doc["load"]["displacement_mm"] = 0.1
    if kind == "ramp":
        doc["load"]["ramp_s"] = 5.0
    for key, value in changes.items():
        section, name = key.split(".")
        if value is None:
            doc[section].pop(name, None)
        else:
            doc.setdefault(section, {})[name] = value
    return ExperimentSpec.from_dict(doc, "test", BOX.parent)


def quiet(spec: ExperimentSpec, out: Path, **kw: Any):
    return run_experiment(spec, out, show_progress=False, **kw)


# ----------------------------------------------------------------------------------------------
# Physics


def test_creep_curve_of_loaded_node_and_neighbours_rises_monotonically(tmp_path: Path) -> None:
    r = quiet(box(**{"experiment.duration_s": 20.0, "experiment.dt_s": 1.0}), tmp_path)
    assert r.complete and len(r.history) == 21
    for i in range(len(r.history.nodes)):
        u = r.history.magnitude_mm(i)
        assert np.all(np.diff(u) > 0), (i, u)
    # The loaded node moves most, and along the force (down).
    u = np.asarray(r.history.displacement)
    assert np.all(r.history.magnitude_mm(0)[-1] >= [r.history.magnitude_mm(i)[-1] for i in range(4)])
    assert u[-1, 0, 2] < 0 and abs(u[-1, 0, 2]) > 0.9 * np.linalg.norm(u[-1, 0])


def test_small_load_creep_ratio_approaches_one_over_g_inf(tmp_path: Path) -> None:
    # 1 mN held 200 s (~ 10 creep-retardation times tau_2 / g_inf): the response is linear, and
    # the nearly incompressible bar's compliance is that of the relaxing deviatoric part, so
    # u(inf)/u(0+) -> G(0)/G(inf) = 1/g_inf = 2.889 (the non-relaxing bulk part lowers it a little).
    spec = box(**{"experiment.duration_s": 200.0, "experiment.dt_s": 5.0, "load.force_N": 1e-3,
                  "record.fields_every": 0})
    r = quiet(spec, tmp_path)
    ratio = r.summary["results"]["creep_ratio"]
    assert ratio == pytest.approx(1.0 / G_INF, rel=0.02)
    assert ratio < 1.0 / G_INF  # approached from below, never overshot
    assert r.summary["results"]["creep_ratio_limit_1_over_g_inf"] == pytest.approx(1.0 / G_INF, rel=1e-9)
    # And a large load (1 N would collapse this bar; 50 mN is several mm) creeps less: the liver law
    # stiffens with strain, so the relaxed state is further from linear scaling.
    big = quiet(spec.with_overrides(force_N=0.05, duration_s=40.0), tmp_path / "big")
    assert big.summary["results"]["creep_ratio"] < 0.95 * ratio


def test_relaxation_force_decays_monotonically_towards_g_inf(tmp_path: Path) -> None:
    r = quiet(box("relaxation", **{"experiment.duration_s": 60.0, "experiment.dt_s": 2.0}), tmp_path)
    f = np.asarray(r.history.reaction_along)
    assert f[0] > 0 and np.all(np.diff(f) < 0)
    ratio = f[-1] / f[0]
    assert ratio == pytest.approx(G_INF, rel=0.03)
    assert ratio > G_INF  # the volumetric (pressure) part does not relax
    # The prescribed node is where it was told to be, throughout.
    u = np.asarray(r.history.displacement)[:, 0]
    np.testing.assert_allclose(u, np.tile([0.0, 0.0, -1e-4], (len(u), 1)), atol=1e-15)


def test_probe_patch_carries_the_force_and_spreads_it(tmp_path: Path) -> None:
    # The same 20 mN as a traction on a 6 mm patch: the resultant is the force (the instantaneous
    # elastic solution is in equilibrium with it) and the loaded node moves less than under a
    # single-node load (the point-load singularity is gone).
    point = quiet(box(**{"experiment.duration_s": 2.0}), tmp_path / "point")
    patch = quiet(box(**{"experiment.duration_s": 2.0, "load.patch_radius_mm": 6.0}), tmp_path / "patch")
    s = patch.setup
    import viscera as vc

    state = s.model.new_state()
    vc.Solver().quasi_static(s.model, state, 0.0, 1.0)
    # Reactions (internal minus external force) are what the supports push with: minus the load.
    reactions = s.model.fields(state)["reactions"][s.fixed].sum(axis=0)
    np.testing.assert_allclose(reactions, [0.0, 0.0, 0.02], atol=1e-9)
    assert patch.summary["load"]["loaded_nodes"] > 3
    assert patch.history.magnitude_mm(0)[0] < 0.8 * point.history.magnitude_mm(0)[0]


def test_ramp_force_displacement_is_monotonic_then_creeps(tmp_path: Path) -> None:
    r = quiet(box("ramp", **{"experiment.duration_s": 10.0, "experiment.dt_s": 0.5, "load.force_N": 0.05}), tmp_path)
    t, f, u = np.asarray(r.history.time), np.asarray(r.history.force), r.history.magnitude_mm(0)
    np.testing.assert_allclose(f, 0.05 * np.minimum(t / 5.0, 1.0), rtol=1e-12)
    assert u[0] == 0.0 and np.all(np.diff(u) > 0)  # rises while loaded, keeps creeping while held
    on = t <= 5.0
    assert np.all(np.diff(f[on]) > 0) and np.all(np.diff(u[on]) > 0)
    assert r.summary["results"]["displacement_at_ramp_end_mm"] == pytest.approx(u[on][-1])


# ----------------------------------------------------------------------------------------------
# Reruns and resume


def test_inputs_toml_reruns_to_the_same_history(tmp_path: Path) -> None:
    spec = box(**{"experiment.duration_s": 6.0, "load.force_N": 0.03, "load.direction": [0.0, 1.0, -2.0]})
    a = quiet(spec, tmp_path / "a")
    rerun = load_experiment(tmp_path / "a" / "inputs.toml")
    assert rerun.load.force_N == 0.03 and rerun.mesh.sha256 == a.summary["mesh"]["sha256"]
    b = quiet(rerun, tmp_path / "b")
    assert (tmp_path / "a" / "history.csv").read_text() == (tmp_path / "b" / "history.csv").read_text()
    # A folder works as well as its inputs.toml.
    assert load_experiment(tmp_path / "b").to_dict() == load_experiment(tmp_path / "b" / "inputs.toml").to_dict()
    assert b.summary["results"] == a.summary["results"]


def _interrupt_at(step: int):
    def on_step(k: int, t: float) -> None:
        if k == step:
            raise KeyboardInterrupt

    return on_step


def test_resume_after_an_interruption_gives_the_uninterrupted_history(tmp_path: Path) -> None:
    spec = box(**{"experiment.duration_s": 12.0, "record.checkpoint_every": 3, "record.fields_every": 2})
    straight = quiet(spec, tmp_path / "straight")
    with pytest.raises(KeyboardInterrupt):
        quiet(spec, tmp_path / "cut", on_step=_interrupt_at(7))
    import json

    partial = json.loads((tmp_path / "cut" / "summary.json").read_text())
    assert partial["complete"] is False and partial["stopped_by"] == "interrupt"
    assert partial["time"]["final_time_s"] == 7.0  # nothing computed before the interruption is lost
    resumed = quiet(spec, tmp_path / "cut", resume=True)
    assert resumed.complete
    # The same rows, equal to round-off (a restarted Newton solve may differ in the last bits).
    a, b = (np.loadtxt(tmp_path / d / "history.csv", delimiter=",", skiprows=1) for d in ("straight", "cut"))
    assert a.shape == b.shape == (13, 19)  # t, F, 4 nodes x 4, Newton
    np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-13)
    pvd = lambda p: (p / "fields.pvd").read_text()  # noqa: E731
    assert pvd(tmp_path / "straight") == pvd(tmp_path / "cut")
    assert resumed.summary["newton_iterations"]["total"] == straight.summary["newton_iterations"]["total"]


def test_a_failing_step_keeps_the_outputs_up_to_it(tmp_path: Path) -> None:
    def fail(k: int, t: float) -> None:
        if k == 3:
            raise RuntimeError("solver exploded")

    with pytest.raises(RuntimeError, match="solver exploded"):
        quiet(box(**{"experiment.duration_s": 8.0, "record.checkpoint_every": 100}), tmp_path, on_step=fail)
    import json

    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["complete"] is False and "solver exploded" in s["stopped_by"]
    assert np.loadtxt(tmp_path / "history.csv", delimiter=",", skiprows=1).shape[0] == 4  # t = 0, 1, 2, 3
    assert (tmp_path / "checkpoint.npz").is_file() and (tmp_path / "creep.png").is_file()


def test_resume_extends_a_finished_run(tmp_path: Path) -> None:
    long = quiet(box(**{"experiment.duration_s": 8.0}), tmp_path / "long")
    quiet(box(**{"experiment.duration_s": 4.0}), tmp_path / "ext")
    ext = quiet(box(**{"experiment.duration_s": 8.0}), tmp_path / "ext", resume=True)
    assert ext.history.time == long.history.time
    # Equal to round-off (the restarted Newton solve may differ in the last bits), far below rtol.
    np.testing.assert_allclose(np.asarray(ext.history.displacement), np.asarray(long.history.displacement),
                               rtol=1e-10, atol=1e-16)
    assert load_experiment(tmp_path / "ext").duration_s == 8.0  # inputs.toml now says what was run


def test_resume_refuses_a_checkpoint_of_another_experiment(tmp_path: Path) -> None:
    quiet(box(**{"experiment.duration_s": 2.0}), tmp_path)
    with pytest.raises(ExperimentError, match="different experiment"):
        quiet(box(**{"experiment.duration_s": 2.0, "load.force_N": 0.01}), tmp_path, resume=True)


def test_a_previous_run_is_not_overwritten_by_accident(tmp_path: Path) -> None:
    spec = box(**{"experiment.duration_s": 2.0})
    quiet(spec, tmp_path)
    before = (tmp_path / "history.csv").read_text()
    with pytest.raises(ExperimentError, match="already holds a run") as e:
        quiet(spec.with_overrides(force_N=0.01), tmp_path)
    assert "--overwrite" in e.value.hint
    assert (tmp_path / "history.csv").read_text() == before
    quiet(spec.with_overrides(force_N=0.01), tmp_path, overwrite=True)
    assert (tmp_path / "history.csv").read_text() != before


# ----------------------------------------------------------------------------------------------
# Experiment files


def test_builtin_paper_creep_is_the_papers_test() -> None:
    s = builtin("paper-creep")
    assert (s.kind, s.load.force_N, s.duration_s, s.mesh.phantom, s.material_preset, s.element) == (
        "creep", 1.0, 20.0, 0, "liver", "tet4anp")
    assert s.fixed == {"ends": 0.1} and s.load.direction == (0.0, 0.0, -1.0)
    assert builtin("paper-relaxation").kind == "relaxation"
    assert load_experiment(ROOT / "examples" / "experiments" / "paper_creep.toml").to_dict() == s.to_dict()


def test_every_example_experiment_file_is_valid() -> None:
    files = sorted((ROOT / "examples" / "experiments").glob("*.toml"))
    assert {f.name for f in files} >= {"paper_creep.toml", "relaxation.toml", "ramp.toml", "box_creep.toml"}
    kinds = {load_experiment(f).kind for f in files}
    assert kinds == {"creep", "relaxation", "ramp"}


def test_spec_round_trips_through_toml() -> None:
    s = box("ramp", **{"load.patch_radius_mm": 3.0})
    assert ExperimentSpec.from_dict(tomllib.loads(s.to_toml()), "again").to_dict() == s.to_dict()


def _doc() -> dict[str, Any]:
    return tomllib.loads(BOX.read_text())


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d["load"].update(forc_N=1.0), r"unknown key 'forc_N' in \[load\]; did you mean 'force_N'"),
        (lambda d: d.update(lod={}), r"unknown section \[lod\]; did you mean \[load\]"),
        (lambda d: d.pop("boundary"), r"missing section \[boundary\]"),
        (lambda d: d["experiment"].update(duration_s=-1.0), r"duration_s must be positive"),
        (lambda d: d["experiment"].update(dt_s=100.0), r"longer than duration_s"),
        (lambda d: d["experiment"].update(kind="crepe"), r"is not one of: creep, relaxation, ramp"),
        (lambda d: d["load"].update(displacement_mm=1.0), r"applies to relaxation experiments"),
        (lambda d: d["load"].update(ramp_s=1.0), r"applies to ramp experiments only"),
        (lambda d: d["load"].pop("force_N"), r"\[load\] needs 'force_N'"),
        (lambda d: d["load"].update(force_N="1 N"), r"force_N must be a finite number"),
        (lambda d: d["load"].update(direction=[0, 0, 0]), r"direction = .* has zero length"),
        (lambda d: d["load"].update(direction=[0, 1]), r"direction must be a list of 3 numbers"),
        (lambda d: d["mesh"].update(phantom=0), r"exactly one of phantom"),
        (lambda d: d["mesh"].update(box={"cells": [8, 2], "size_mm": [1, 1, 1]}), r"box.cells must be 3 positive"),
        (lambda d: d["material"].update(file="x.toml"), r"exactly one of preset"),
        (lambda d: d["material"].update(element="tet10"), r"is not one of: tet4anp, tet4"),
        (lambda d: d["record"].update(checkpoint_every=0), r"checkpoint_every must be at least 1"),
        (lambda d: d["experiment"].update(name="a/b"), r"plain folder name"),
    ],
)
def test_bad_experiment_files_are_refused_with_the_key_named(edit, message: str) -> None:
    doc = _doc()
    edit(doc)
    with pytest.raises(ExperimentError, match=message):
        ExperimentSpec.from_dict(doc, "bad.toml")


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"load.node": {"ids": [0]}}, r"loaded node 0 .* is fixed"),
        ({"load.node": {"ids": [40, 41]}}, r"selects 2 nodes; it must select exactly one"),
        ({"boundary.fixed": {"ids": []}}, r"node id list is empty"),
        ({"load.patch_radius_mm": 0.5}, r"contains no surface triangle"),
        ({"load.patch_radius_mm": 30.0}, r"patch touches .* fixed nodes"),
    ],
)
def test_bad_regions_are_refused_when_the_model_is_built(changes: dict[str, Any], message: str) -> None:
    with pytest.raises(ExperimentError, match=message):
        build(box(**changes))


def test_overrides_apply_and_are_validated() -> None:
    s = box().with_overrides(force_N=0.5, duration_s=3.0, dt_s=0.5, element="tet4", fields_every=0)
    assert (s.load.force_N, s.duration_s, s.dt_s, s.element, s.record.fields_every) == (0.5, 3.0, 0.5, "tet4", 0)
    assert s.n_steps == 6 and s.step_time(6) == 3.0
    with pytest.raises(ExperimentError, match="--force does not apply to a relaxation"):
        box("relaxation").with_overrides(force_N=1.0)
    with pytest.raises(ExperimentError, match="--level applies to the liver phantom"):
        box().with_overrides(phantom_level=-1)
    with pytest.raises(ExperimentError, match="dt_s must be positive"):
        box().with_overrides(dt_s=0.0)
    assert builtin("paper-creep").with_overrides(phantom_level=-1).mesh.phantom == -1


def test_missing_experiment_file_names_the_builtins(tmp_path: Path) -> None:
    with pytest.raises(ExperimentError, match="does not exist.*paper-creep"):
        load_experiment(tmp_path / "nope.toml")
    (tmp_path / "broken.toml").write_text("[experiment\n")
    with pytest.raises(ExperimentError, match="not valid TOML"):
        load_experiment(tmp_path / "broken.toml")


def test_last_step_is_shortened_to_end_at_the_duration(tmp_path: Path) -> None:
    r = quiet(box(**{"experiment.duration_s": 2.5, "experiment.dt_s": 1.0, "record.fields_every": 0}), tmp_path)
    assert r.history.time == [0.0, 1.0, 2.0, 2.5]


def test_example_script_shows_small_load_creep_tending_to_one_over_g_inf(tmp_path: Path) -> None:
    spec = importlib.util.spec_from_file_location("example_04", ROOT / "examples" / "04_experiment.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    summary = module.main(tmp_path)
    assert summary["results"]["creep_ratio"] == pytest.approx(1.0 / G_INF, rel=0.05)
    assert summary["complete"] is True and (tmp_path / "creep.png").is_file()


def test_module_docstring_example_runs() -> None:
    import doctest

    import viscera.experiments

    result = doctest.testmod(viscera.experiments, verbose=False)
    assert result.attempted >= 3 and result.failed == 0


def test_paper_creep_on_the_coarse_phantom(tmp_path: Path) -> None:
    meshing = pytest.importorskip("viscera.meshing")
    if not hasattr(meshing, "liver_phantom"):
        pytest.skip("viscera.meshing.liver_phantom not available yet")
    spec = builtin("paper-creep").with_overrides(phantom_level=-1, duration_s=1.0, dt_s=0.5, fields_every=0)
    r = quiet(spec, tmp_path)
    u = r.history.magnitude_mm(0)
    assert r.summary["mesh"]["nodes"] < 2000 and np.all(np.diff(u) > 0) and u[0] > 0
    assert r.summary["load"]["position_mm"][2] == pytest.approx(r.setup.mesh.points[:, 2].max() * 1e3, abs=15.0)


def test_a_file_mesh_is_copied_beside_the_outputs_and_reruns(tmp_path: Path) -> None:
    import meshio

    import viscera as vc

    m = vc.Mesh.box_grid([8, 2, 2], [0.04, 0.01, 0.01])
    meshio.write(tmp_path / "bar.vtu", meshio.Mesh(m.points * 1e3, [("tetra", m.tets)]))  # in mm
    spec = box(**{"mesh.box": None, "mesh.file": str(tmp_path / "bar.vtu"), "mesh.units": "mm",
                  "experiment.duration_s": 3.0})
    a = quiet(spec, tmp_path / "a")
    ref = quiet(box(**{"experiment.duration_s": 3.0}), tmp_path / "ref")
    assert a.summary["mesh"]["sha256"] == ref.summary["mesh"]["sha256"]  # the same mesh, read in mm
    assert (tmp_path / "a" / "mesh.vtu").is_file()
    (tmp_path / "bar.vtu").unlink()  # the rerun needs only the result folder
    b = quiet(load_experiment(tmp_path / "a"), tmp_path / "b")
    ua, ub = np.asarray(a.history.displacement), np.asarray(b.history.displacement)
    assert ua.shape == ub.shape  # the same run again (to round-off: thread scheduling may reorder sums)
    np.testing.assert_allclose(ub, ua, rtol=1e-9, atol=1e-12 * np.abs(ua).max())
