"""Median wall time of one ``PatchedRuntime.step`` of patched models, side by side.

Each model presses a 6 mm sphere along the inward normal at the same random free surface nodes
(``--nodes``, seed 0): 50 steps ramping to ``--depth-mm``, then ``--hold`` held steps of 1 ms; the
models alternate node by node, so a machine's changing load hits them alike. Reported per model:
the median step time over the held steps [us], the median Newton iterations, and the active
patch's sampled elements + nodes (median over the nodes).

    python benchmarks/rom_patched_step.py OLD.vrom NEW.vrom --nodes 12
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from viscera.rom.design import vertex_normals
from viscera.rom.reduced_model import ReducedModel


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+", type=Path, help="[files] patched .vrom models")
    ap.add_argument("--nodes", type=int, default=12, help="[count] pressed surface nodes (default 12)")
    ap.add_argument("--depth-mm", type=float, default=3.0, help="[mm] press depth (default 3)")
    ap.add_argument("--hold", type=int, default=200, help="[count] held steps timed per node (default 200)")
    ap.add_argument("--out", type=Path, default=None, help="[file] JSON of the medians (default: none)")
    args = ap.parse_args()
    load0 = os.getloadavg()
    models = [ReducedModel.load(p, progress=True) for p in args.models]
    problem = models[0].organ_problem()
    rts = [m.runtime() for m in models]
    x = problem.mesh.points
    normals = vertex_normals(x, problem.boundary_faces())
    nodes = np.random.default_rng(0).choice(problem.surface_nodes(), size=args.nodes, replace=False)
    R, depth = 0.006, 1e-3 * args.depth_mm
    times: list[list[float]] = [[] for _ in models]
    iters: list[list[int]] = [[] for _ in models]
    sampled: list[list[int]] = [[] for _ in models]
    for a in nodes:
        for j, (m, rt) in enumerate(zip(models, rts)):
            st = rt.new_state()
            for i in range(50 + args.hold):
                d = depth * min(1.0, (i + 1) / 50)
                q = (x[a] + (R - d) * normals[a]).tolist()
                c = time.perf_counter()
                out = rt.step(st, q, 1e-3, radius=R)
                dt = time.perf_counter() - c
                if i >= 50:
                    times[j].append(dt)
                    iters[j].append(int(out["iterations"]))
            p = int(out["patch"])
            pt = m.patched
            sampled[j].append(int(pt["element_offsets"][p + 1] - pt["element_offsets"][p]
                                  + pt["node_offsets"][p + 1] - pt["node_offsets"][p]))
    doc = {"benchmark": "rom_patched_step", "nodes": nodes.tolist(), "depth_m": depth, "hold_steps": args.hold,
           "load_average_start": load0, "load_average_end": os.getloadavg(), "models": {}}
    for p, m, t, it, s in zip(args.models, models, times, iters, sampled):
        r = int(np.median(np.diff(m.patched["mode_offsets"])))
        doc["models"][str(p)] = {"modes_median": r, "step_us_median": 1e6 * float(np.median(t)),
                                 "iterations_median": float(np.median(it)), "sampled_median": float(np.median(s))}
        print(f"{p.name}: r = {r}, step {1e6 * np.median(t):.0f} us median, {np.median(it):g} iterations, "
              f"{np.median(s):g} sampled entities (active patch, median)")
    print(f"load average {load0[0]:.1f} -> {os.getloadavg()[0]:.1f}", file=sys.stderr)
    if args.out is not None:
        args.out.write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
