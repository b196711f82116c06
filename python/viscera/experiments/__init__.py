"""Experiments: creep, relaxation and load-ramp tests described in TOML, run and recorded.

>>> from viscera.experiments import builtin
>>> spec = builtin("paper-creep")              # the founding paper's creep test (Figure 2)
>>> spec.kind, spec.load.force_N, spec.duration_s
('creep', 1.0, 20.0)
>>> small = spec.with_overrides(force_N=0.5, duration_s=5.0)

``run_experiment(spec, out)`` builds the model, runs it with a progress bar, checkpoints it and
writes ``inputs.toml``, ``history.csv``, ``history.json``, ``summary.json``, a PNG plot and the
field as a VTU series indexed by ``fields.pvd`` (see ``docs/experiments.md``). The command
``viscera simulate`` does the same from the shell.
"""

from __future__ import annotations

from viscera.experiments.outputs import History, strain_energy_density, von_mises, write_pvd, write_vtu
from viscera.experiments.run import RunResult, Setup, build, default_out, run_experiment
from viscera.experiments.spec import (
    BUILTINS,
    KINDS,
    ExperimentError,
    ExperimentSpec,
    LoadSpec,
    MeshSource,
    RecordSpec,
    SolverSpec,
    builtin,
    load_experiment,
)

__all__ = [
    "BUILTINS",
    "KINDS",
    "ExperimentError",
    "ExperimentSpec",
    "History",
    "LoadSpec",
    "MeshSource",
    "RecordSpec",
    "RunResult",
    "Setup",
    "SolverSpec",
    "build",
    "builtin",
    "default_out",
    "load_experiment",
    "run_experiment",
    "strain_energy_density",
    "von_mises",
    "write_pvd",
    "write_vtu",
]
