"""``python -m viscera``: the founding paper's creep experiment on the built-in liver phantom.

A constant force (default 1 N, downward) is applied at once to the surface node nearest the top
of the organ and held for 20 s; both ends of the liver (the extreme 10% along its longest
principal axis) are fixed in all directions, as in the paper. The material is the human-liver
reduced polynomial (C10..C50 = 0.8838, 1.7079, 1.4499, 2.6918, 1.7575 kPa, kappa = 1000 mu) with
the paper's Prony series (g = 0.5054, 0.1485; tau = 0.5784, 6.8863 s), on the locking-free
average-nodal-pressure tetrahedron. It prints one line per time step and a summary, and writes
the creep curve (CSV) and a summary (JSON) to ``--out``.

Units: the options say theirs; everything inside is SI.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

import viscera as vc
from viscera import regions
from viscera.phantom import liver_like_mesh


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m viscera", description=__doc__.split("\n\n")[0])
    p.add_argument("--h", type=float, default=9.5, help="phantom grid spacing [mm] (default 9.5: ~2000 nodes; 7.23: ~4400)")
    p.add_argument("--force", type=float, default=1.0, help="force magnitude [N], pushing down (default 1)")
    p.add_argument("--duration", type=float, default=20.0, help="how long the force is held [s] (default 20)")
    p.add_argument("--dt", type=float, default=0.25, help="time step [s] (default 0.25)")
    p.add_argument("--element", choices=["tet4anp", "tet4"], default="tet4anp", help="element (default tet4anp, locking-free)")
    p.add_argument("--out", type=Path, default=Path("results/creep"), help="output folder (default results/creep)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Runs the creep experiment; returns the process exit code."""
    args = _parser().parse_args(argv)
    if not (args.h > 0 and args.dt > 0 and args.duration > 0):
        print("error: --h, --dt and --duration must be positive", file=sys.stderr)
        return 2
    t_start = time.perf_counter()
    points, tets = liver_like_mesh(h=args.h * 1e-3)
    mesh = vc.Mesh(points, tets)
    low, high = regions.ends(points, 0.1)
    centre = points.mean(axis=0)
    node = regions.nearest_surface_node(mesh, [centre[0], centre[1], points[:, 2].max()])
    model = vc.Model(
        mesh,
        vc.Material.liver(),
        element=args.element,
        prony=vc.Prony.liver(),
        fixed=np.concatenate([low, high]).tolist(),
        loads=[vc.Load.nodal_force([node], [0.0, 0.0, -args.force], vc.TimeFunction.step(0.0))],
    )
    print(f"viscera {vc.__version__}: creep of the liver phantom under {args.force:g} N held {args.duration:g} s")
    print(
        f"  mesh {mesh.n_nodes} nodes, {mesh.n_tets} tetrahedra ({model.n_free} free dofs), element {model.element}; "
        f"ends fixed: {len(low)} + {len(high)} nodes; loaded node {node} at {np.round(points[node] * 1e3, 1).tolist()} mm"
    )
    state = model.new_state()
    solver = vc.Solver()

    def progress(t: float, iterations: int) -> bool:
        print(f"  t = {t:7.3f} s  Newton iterations {iterations:2d}", flush=True)
        return True

    interrupted = False
    try:
        r = solver.quasi_static(
            model, state, args.duration, args.dt, ramp_steps=4, record_nodes=[node], callback=progress
        )
        times = r["time"].tolist()
        disp = np.linalg.norm(r["displacement"][:, 0, :], axis=1).tolist()
    except KeyboardInterrupt:
        interrupted = True
        times, disp = [state.time], [float(np.linalg.norm(state.displacement[node]))]
        print(f"  interrupted at t = {state.time:g} s: writing the last converged state", file=sys.stderr)
    # The instantaneous response is the last sample at t = 0 (after the load ramp).
    k0 = max(i for i, t in enumerate(times) if t == times[0])
    times, disp = times[k0:], disp[k0:]
    wall = time.perf_counter() - t_start

    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "creep.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time_s", "displacement_mm"])
        for t, u in zip(times, disp):
            w.writerow([f"{t:.6g}", f"{u * 1e3:.9g}"])
    g_inf = vc.Prony.liver().g_inf
    summary = {
        "mesh": {"nodes": mesh.n_nodes, "tets": mesh.n_tets, "h_mm": args.h},
        "element": model.element,
        "force_N": args.force,
        "loaded_node": node,
        "instantaneous_mm": disp[0] * 1e3 if disp else None,
        "final_mm": disp[-1] * 1e3 if disp else None,
        "final_time_s": times[-1] if times else None,
        "creep_ratio": disp[-1] / disp[0] if len(disp) > 1 and disp[0] > 0 else None,
        "linear_limit_ratio_1_over_g_inf": 1.0 / g_inf,
        "wall_time_s": wall,
        "solver_timings_s": solver.timings,
        "interrupted": interrupted,
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    if disp:
        print(
            f"instantaneous {disp[0] * 1e3:.3f} mm -> {disp[-1] * 1e3:.3f} mm at t = {times[-1]:g} s "
            f"(ratio {disp[-1] / disp[0]:.3f}; the small-load, fully relaxed limit is 1/g_inf = {1 / g_inf:.3f})"
        )
    print(f"wall time {wall:.1f} s; wrote {args.out / 'creep.csv'} and {args.out / 'summary.json'}")
    return 130 if interrupted else 0


if __name__ == "__main__":
    raise SystemExit(main())
