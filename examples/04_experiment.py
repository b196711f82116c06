"""A creep experiment through the Python API: small-load creep tends to 1/g_inf.

A 40 x 10 x 10 mm bar of liver tissue (the paper's reduced polynomial law and Prony series,
G(t) = 0.3461 + 0.5054 exp(-t/0.5784 s) + 0.1485 exp(-t/6.8863 s)) is fixed at both ends and a
1 mN force is held on the middle of its top face for 120 s. The load is small, so the response is
linear viscoelastic, and the bar is nearly incompressible (kappa = 1000 mu), so its compliance is
that of the relaxing shear part: the displacement creeps from u(0+) towards u(0+) / g_inf, i.e.
by 1/g_inf = 2.89 (Fung's QLV; the paper's creep experiment, its Figure 2, at small load).

The same experiment from the shell:
``viscera simulate examples/experiments/box_creep.toml --force 0.001 --duration 120 --dt 4``.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from viscera.experiments import load_experiment, run_experiment

HERE = Path(__file__).resolve().parent


def main(out: str | Path = "results/example-04") -> dict[str, Any]:
    """Runs the experiment into ``out`` (replacing an earlier run there); returns its summary."""
    spec = load_experiment(HERE / "experiments" / "box_creep.toml")
    spec = spec.with_overrides(force_N=1e-3, duration_s=120.0, dt_s=4.0, fields_every=0, name="example-04")
    result = run_experiment(spec, out, overwrite=True, show_progress=False)
    r = result.summary["results"]
    g_inf = result.summary["material"]["g_inf"]
    print(f"u(0+) = {r['instantaneous_mm']:.5f} mm, u(120 s) = {r['final_mm']:.5f} mm: "
          f"creep ratio {r['creep_ratio']:.4f}, 1/g_inf = {1 / g_inf:.4f} "
          f"({100 * r['creep_ratio_over_limit']:.1f}% of the limit); element {result.summary['mesh']['element']}")
    return result.summary


if __name__ == "__main__":
    main(*sys.argv[1:2])
