"""The README's Python API snippet runs as written (its own preamble builds a small block mesh)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_api_snippet() -> str:
    text = README.read_text(encoding="utf-8")
    section = text[text.index("## Python API"):]
    match = re.search(r"```python\n(.*?)```", section, re.S)
    assert match, "README.md's Python API section has no ```python block"
    return match.group(1)


def test_the_python_api_snippet_runs_as_written_and_creeps():
    scope: dict = {}
    exec(compile(_python_api_snippet(), str(README), "exec"), scope)  # noqa: S102 - our own README
    history, fields, K, mesh = scope["history"], scope["fields"], scope["K"], scope["mesh"]
    n = mesh.n_nodes
    # records on the user's grid: dt = 0.25 s up to t_end = 20 s (no ramp after the static solve)
    np.testing.assert_allclose(history["time"], 0.25 * np.arange(1, 81), rtol=1e-12)
    w = history["displacement"][:, 0, 2]
    assert np.all(np.diff(w) < 0), "the loaded node creeps downwards"
    assert w[-1] < 1.1 * w[0] < 0, "and by a sizeable amount in 20 s (17% at this large, stiffening deflection)"
    # quasi-static equilibrium: the reactions balance the 1 N and the block's weight (rho g V)
    weight = 1000.0 * 9.81 * mesh.volume
    assert fields["reactions"].shape == (n, 3) and fields["cauchy"].shape == (mesh.n_tets, 6)
    assert fields["reactions"][:, 2].sum() == pytest.approx(1.0 + weight, rel=1e-6)
    assert tuple(K["shape"]) == (3 * n, 3 * n)
