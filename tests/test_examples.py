"""Runs every script in examples/ and checks the number it exists to show."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _load(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name.removesuffix(".py"), EXAMPLES / name)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_cube_tension_matches_closed_form() -> None:
    rows = _load("01_cube_tension.py").main()
    for stretch, fe, exact in rows:
        assert abs(fe / exact - 1.0) < 5e-3, (stretch, fe, exact)


def test_relaxation_follows_prony_series() -> None:
    assert _load("02_relaxation.py").main() < 5e-3


def test_every_example_is_tested() -> None:
    tested = {"01_cube_tension.py", "02_relaxation.py", "03_liver_creep.py"}
    assert {p.name for p in EXAMPLES.glob("*.py")} <= tested


def test_liver_creep_main_job(tmp_path: Path) -> None:
    # The README's main command on a coarse phantom and a short hold: the loaded node creeps
    # monotonically and the summary is written.
    module = _load("03_liver_creep.py")
    summary = module.main(["--h", "16", "--duration", "3", "--dt", "0.5", "--out", str(tmp_path)])
    assert summary["final_mm"] > summary["instantaneous_mm"] > 0
    assert (tmp_path / "creep.csv").read_text().count("\n") >= 7


def test_main_job_resumes_from_its_checkpoint(tmp_path: Path) -> None:
    # A run cut at 1.5 s and resumed to 3 s gives the same curve as an uninterrupted 3 s run.
    from viscera.__main__ import main

    common = ["--h", "16", "--dt", "0.5", "--checkpoint-every", "1"]
    assert main([*common, "--duration", "3", "--out", str(tmp_path / "straight")]) == 0
    assert main([*common, "--duration", "1.5", "--out", str(tmp_path / "cut")]) == 0
    assert main([*common, "--duration", "3", "--out", str(tmp_path / "cut"), "--resume"]) == 0
    straight = (tmp_path / "straight" / "creep.csv").read_text().splitlines()
    resumed = (tmp_path / "cut" / "creep.csv").read_text().splitlines()
    assert len(straight) == len(resumed) == 8
    for a, b in zip(straight[1:], resumed[1:]):
        (ta, ua), (tb, ub) = map(float, a.split(",")), map(float, b.split(","))
        assert ta == tb and abs(ua - ub) <= 1e-9 * abs(ua)
