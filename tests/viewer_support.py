"""A small saved reduced model for the viewer tests (tests/test_viewer.py, test_viewer_browser.py).

An 8 cm x 4 cm x 4 cm block of 8 x 4 x 4 cubes (225 nodes, linear tetrahedra, ``tet4anp``) of the
preset "liver" (the paper's hyperelastic law with its Prony series), fixed at both ends x = 0 and
x = 8 cm like the paper's liver, reduced by the real pipeline (``build_reduced_model``: 8 training
cases, 8 modes, creep recorded at 2 nodes) and saved as a ``.vrom``. About 10-15 s, built once per
test session into pytest's session temporary directory and reused by both modules.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

LENGTHS = (0.08, 0.04, 0.04)
CELLS = (8, 4, 4)
#: the top face's centre [m] (a mesh node), far from both fixed ends
TOP_CENTRE = (0.04, 0.02, 0.04)


def box_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The block's reduced model file, built on first use in this session."""
    out = tmp_path_factory.getbasetemp() / "viewer-box" / "box.vrom"
    if out.exists():
        return out
    import viscera as vc
    from viscera.materials import resolve
    from viscera.meshing.data import MeshData
    from viscera.rom.build import BuildConfig, build_reduced_model
    from viscera.rom.problem import OrganProblem

    mesh = vc.Mesh.box_grid(list(CELLS), list(LENGTHS))
    x = mesh.points
    ends = np.flatnonzero((x[:, 0] < 1e-9) | (x[:, 0] > LENGTHS[0] - 1e-9))
    problem = OrganProblem(MeshData(x, mesh.tets), resolve("liver"), ends)
    config = BuildConfig(level=-1, n_cases=8, validation_cases=1, n_increments=2, n_modes=8, creep_nodes=2,
                         creep_duration_s=4.0, creep_dt_s=0.5, levels_n=(), scheduler="serial")
    build_reduced_model(config, out.parent / "box.store", out, progress=False, problem=problem)
    return out
