"""The `viscera simulate` and `viscera info` commands: units in --help, one-line errors with exit
code 2, outputs, Ctrl-C and --resume, and `info` on every file type it knows."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from viscera.cli import build_parser, main

ROOT = Path(__file__).resolve().parent.parent
BOX = str(ROOT / "examples" / "experiments" / "box_creep.toml")
FAST = ["--duration", "4", "--no-progress"]


def _subparser(name: str) -> argparse.ArgumentParser:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


@pytest.mark.parametrize("command", ["simulate", "info"])
def test_every_option_states_its_unit(command: str) -> None:
    for action in _subparser(command)._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        assert action.help and action.help.startswith("["), (action.dest, action.help)


def test_simulate_help_lists_the_units(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main(["simulate", "--help"])
    assert e.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for unit in ("[N] force", "[mm] prescribed displacement", "[s] simulated time", "[s] time step", "[steps]"):
        assert unit in text


def _one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str], *needles: str) -> str:
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    first, *rest = err.strip().splitlines()
    assert first.startswith(f"viscera {argv[0]}: error:")
    assert all(line.startswith("  hint:") for line in rest) and len(rest) <= 1
    for n in needles:
        assert n in err, err
    return err


def test_simulate_errors_are_one_line_with_exit_code_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(Path(BOX).read_text().replace("force_N = 0.02", "forceN = 0.02"))
    _one_line_error(capsys, ["simulate", str(bad)], "[load] needs 'force_N'", "'forceN' a misspelling")
    bad.write_text(Path(BOX).read_text().replace("[record]", "[record]\nfield_every = 2"))
    _one_line_error(capsys, ["simulate", str(bad)], "unknown key 'field_every' in [record]", "'fields_every'")
    _one_line_error(capsys, ["simulate", str(tmp_path / "missing.toml")], "does not exist", "paper-creep")
    _one_line_error(capsys, ["simulate", BOX, "--dt", "-1"], "dt_s must be positive")
    _one_line_error(capsys, ["simulate", BOX, "--displacement", "2"], "--displacement does not apply to a creep")
    _one_line_error(capsys, ["simulate"], "give an experiment", "hint:")


def test_simulate_writes_its_outputs_and_refuses_to_overwrite(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert main(["simulate", BOX, "--out", str(out), *FAST, "--force", "0.01"]) == 0
    text = capsys.readouterr().out
    assert "creep experiment 'box-creep'" in text and "creep ratio" in text
    for name in ("inputs.toml", "material.toml", "history.csv", "history.json", "summary.json", "creep.png",
                 "fields.pvd", "checkpoint.npz"):
        assert (out / name).is_file(), name
    assert tomllib.loads((out / "inputs.toml").read_text())["load"]["force_N"] == 0.01  # the override is recorded
    _one_line_error(capsys, ["simulate", BOX, "--out", str(out), *FAST], "already holds a run", "--resume")
    # The rerun of inputs.toml elsewhere gives the same history.
    assert main(["simulate", str(out / "inputs.toml"), "--out", str(tmp_path / "again"), "--no-progress"]) == 0
    a, b = (np.loadtxt(d / "history.csv", delimiter=",", skiprows=1) for d in (out, tmp_path / "again"))
    # the same inputs (not bitwise: thread scheduling may reorder a solver's sums)
    assert a.shape == b.shape
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12 * np.abs(a).max())


def test_ctrl_c_saves_and_resume_finishes_the_run(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    import viscera.experiments as ex

    real = ex.run_experiment

    def interrupted(*args, on_step=None, **kw):
        def stop(k: int, t: float) -> None:
            on_step(k, t)
            if k == 2:
                raise KeyboardInterrupt  # as Ctrl-C between two steps

        return real(*args, on_step=stop, **kw)

    out = tmp_path / "run"
    monkeypatch.setattr(ex, "run_experiment", interrupted)
    assert main(["simulate", BOX, "--out", str(out), *FAST]) == 130
    err = capsys.readouterr().err
    assert "interrupted at t = 2 s" in err and "--resume" in err
    assert np.loadtxt(out / "history.csv", delimiter=",", skiprows=1).shape[0] == 3  # t = 0, 1, 2
    monkeypatch.setattr(ex, "run_experiment", real)
    assert main(["simulate", str(out / "inputs.toml"), "--out", str(out), "--resume", "--no-progress"]) == 0
    assert "resuming from" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and summary["time"]["final_time_s"] == 4.0


def test_simulate_list_and_dry_run(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--list"]) == 0
    out = capsys.readouterr().out
    assert "paper-creep" in out and "paper-relaxation" in out
    assert main(["simulate", "paper-creep", "--dry-run", "--force", "0.5", "--level", "-1"]) == 0
    doc = tomllib.loads(capsys.readouterr().out)
    assert doc["load"]["force_N"] == 0.5 and doc["mesh"]["phantom"] == -1 and doc["experiment"]["duration_s"] == 20.0


# ----------------------------------------------------------------------------------------------
# info


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("results") / "box"
    assert main(["simulate", BOX, "--out", str(out), *FAST]) == 0
    return out


def _info(capsys: pytest.CaptureFixture[str], target: str | Path) -> str:
    assert main(["info", str(target)]) == 0
    return capsys.readouterr().out


def test_info_describes_a_material(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from viscera.materials import preset

    path = preset("liver").save(tmp_path / "liver.toml")
    text = _info(capsys, path)
    assert "883.8, 1707.9, 1449.9, 2691.8, 1757.5 Pa" in text
    assert "mu = 1767.6 Pa" in text and "kappa = 1.7676e+06 Pa" in text
    assert "g_inf = 0.3461" in text and "1/g_inf = 2.8893" in text
    assert "g_inf = 0.3461" in _info(capsys, "liver")


def test_info_describes_experiments(capsys: pytest.CaptureFixture[str]) -> None:
    text = _info(capsys, BOX)
    assert "experiment box-creep" in text and "force 0.02 N" in text and "40 steps of 1 s" in text
    assert "liver phantom, level 0" in _info(capsys, "paper-creep")


def test_info_describes_results(results: Path, capsys: pytest.CaptureFixture[str]) -> None:
    s = json.loads((results / "summary.json").read_text())
    for target in (results, results / "summary.json"):
        text = _info(capsys, target)
        assert "results box-creep" in text and "complete" in text
        assert f"{s['results']['instantaneous_mm']:.4g} mm instantaneous" in text
        assert f"creep ratio {s['results']['creep_ratio']:.4f}" in text
    text = _info(capsys, results / "fields.pvd")
    assert "field series" in text and "frames at t = 0" in text
    assert "history" in _info(capsys, results / "history.json")


def test_info_on_an_unfinished_run_says_how_to_resume(results: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "unfinished"
    shutil.copytree(results, run)
    (run / "summary.json").unlink()
    assert "--resume" in _info(capsys, run)


def test_info_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _one_line_error(capsys, ["info", str(tmp_path / "nothing.vtu")], "does not exist", "hint:")
    (tmp_path / "x.toml").write_text("a = 1\n")
    _one_line_error(capsys, ["info", str(tmp_path / "x.toml")], "neither a viscera material nor an experiment")
    (tmp_path / "x.json").write_text('{"a": 1}')
    _one_line_error(capsys, ["info", str(tmp_path / "x.json")], "JSON of unknown type")
    (tmp_path / "folder").mkdir()
    _one_line_error(capsys, ["info", str(tmp_path / "folder")], "neither a results folder nor a snapshot store")


def test_info_on_a_mesh_file_reports_its_quality(results: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("viscera.meshing", reason="needs viscera.meshing.read_mesh")
    import viscera.meshing as vm

    if not hasattr(vm, "quality_report"):
        pytest.skip("viscera.meshing.quality_report not available yet")
    text = _info(capsys, results / "fields" / "step_0000.vtu")
    assert "81 nodes, 192 tetrahedra" in text


def test_info_hands_stores_and_reduced_models_to_the_rom_package(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    # The dispatch only: viscera.rom's own tests check what its describe functions say.
    store = pytest.importorskip("viscera.rom.store")
    reduced = pytest.importorskip("viscera.rom.reduced_model")
    monkeypatch.setattr(store, "describe", lambda p: f"store at {Path(p).name}")
    monkeypatch.setattr(reduced, "describe", lambda p: f"reduced model {Path(p).name}")
    (tmp_path / "s.zarr").mkdir()
    (tmp_path / "s.zarr" / "zarr.json").write_text("{}")
    (tmp_path / "m.vrom").write_bytes(b"")
    assert _info(capsys, tmp_path / "s.zarr").strip() == "store at s.zarr"
    assert _info(capsys, tmp_path / "m.vrom").strip() == "reduced model m.vrom"
