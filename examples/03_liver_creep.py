"""The founding paper's creep experiment (its Figure 2) on the built-in liver phantom.

Both ends of the liver fixed, a 1 N force applied at once on the top surface node and held for
20 s, the human-liver reduced polynomial with the paper's Prony series, locking-free T4ANP
elements: the built-in experiment ``paper-creep``, run here through the Python API. The same from
the shell: ``viscera simulate paper-creep``.

Run: ``python examples/03_liver_creep.py [--level N] [--duration s] [--dt s] [--out DIR]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from viscera.experiments import builtin, run_experiment


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Runs the experiment; prints the header, per-step progress and summary; returns the summary."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--level", type=int, default=0, help="phantom level (0: the paper's size; -1: coarse)")
    ap.add_argument("--duration", type=float, default=20.0, help="[s] how long the force is held")
    ap.add_argument("--dt", type=float, default=0.25, help="[s] time step")
    ap.add_argument("--out", type=Path, default=Path("results/paper-creep"), help="output folder")
    args = ap.parse_args(argv)
    spec = builtin("paper-creep").with_overrides(phantom_level=args.level, duration_s=args.duration, dt_s=args.dt)
    result = run_experiment(spec, args.out, overwrite=True, log=print)
    s = result.summary
    print(f"creep ratio {s['results']['creep_ratio']:.3f} after {args.duration:g} s (small-load limit 1/g_inf = 2.889)")
    return s


if __name__ == "__main__":
    main()
