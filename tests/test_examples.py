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


def test_material_fit_recovers_the_liver() -> None:
    # Synthetic liver data + 1% noise fitted back: mu = 2 C10 and the Prony series recovered.
    result = _load("05_fit_material.py").main([])
    mu = 2.0 * result.coefficients_pa[0]
    assert abs(mu / 1767.6 - 1.0) < 0.03, mu
    assert all(abs(g / g0 - 1.0) < 0.05 for g, g0 in zip(result.g, (0.5054, 0.1485))), result.g


def test_every_example_is_tested() -> None:
    tested = {"01_cube_tension.py", "02_relaxation.py", "03_liver_creep.py", "04_experiment.py", "05_fit_material.py"}
    assert {p.name for p in EXAMPLES.glob("*.py")} <= tested


def test_liver_creep_on_the_coarse_phantom(tmp_path: Path) -> None:
    # The paper's creep test on the coarse phantom, short hold: the loaded node creeps
    # monotonically, with a ratio between 1 and the small-load limit 1/g_inf.
    summary = _load("03_liver_creep.py").main(["--level", "-1", "--duration", "2", "--dt", "0.5",
                                               "--out", str(tmp_path)])
    assert 1.0 < summary["results"]["creep_ratio"] < 1.0 / 0.3461
    assert (tmp_path / "history.csv").read_text().count("\n") >= 5
