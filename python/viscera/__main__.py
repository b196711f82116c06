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
import os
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
    p.add_argument("--checkpoint-every", type=int, default=10, help="save the state every N time steps (default 10)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.state if present")
    return p


def _write_atomic(path: Path, data: bytes) -> None:
    """Writes ``data`` so that a crash leaves either the old or the new file, never half of one."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    """Runs the creep experiment; returns the process exit code (130 when interrupted)."""
    args = _parser().parse_args(argv)
    if not (args.h > 0 and args.dt > 0 and args.duration > 0 and args.checkpoint_every > 0):
        print("error: --h, --dt, --duration and --checkpoint-every must be positive", file=sys.stderr)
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
    args.out.mkdir(parents=True, exist_ok=True)
    checkpoint, curve = args.out / "checkpoint.state", args.out / "creep.csv"
    inputs = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k != "resume"}
    rows: list[tuple[float, float]] = []
    if args.resume and checkpoint.exists():
        state = model.state_from_bytes(checkpoint.read_bytes())
        with open(curve, newline="") as f:
            rows = [(float(t), float(u) * 1e-3) for t, u in list(csv.reader(f))[1:] if float(t) <= state.time]
        print(f"  resuming from {checkpoint} at t = {state.time:g} s ({len(rows)} samples kept)")
    else:
        state = model.new_state()
    (args.out / "inputs.json").write_text(json.dumps(inputs, indent=2))

    def save_curve() -> None:
        text = "time_s,displacement_mm\n" + "".join(f"{t:.6g},{u * 1e3:.9g}\n" for t, u in rows)
        _write_atomic(curve, text.encode())

    solver = vc.Solver()
    interrupted = False
    steps = 0
    try:
        if not rows:
            # The instantaneous response: the 1 N applied at t = 0 in four load increments.
            solver.quasi_static(model, state, 0.0, args.dt, ramp_steps=4)
            rows.append((0.0, float(np.linalg.norm(state.displacement[node]))))
            print(f"  t = {0.0:7.3f} s  |u| = {rows[-1][1] * 1e3:8.4f} mm  (instantaneous)", flush=True)
        while state.time < args.duration - 1e-9 * args.dt:
            r = solver.quasi_static(model, state, min(args.duration, state.time + args.dt), args.dt, record_nodes=[node])
            rows.append((state.time, float(np.linalg.norm(r["displacement"][-1, 0]))))
            steps += 1
            print(f"  t = {state.time:7.3f} s  |u| = {rows[-1][1] * 1e3:8.4f} mm  Newton {int(r['iterations'].sum()):2d}", flush=True)
            if steps % args.checkpoint_every == 0:
                save_curve()
                _write_atomic(checkpoint, state.to_bytes())
    except KeyboardInterrupt:
        interrupted = True
        print(f"  interrupted at t = {state.time:g} s; rerun with --resume to continue", file=sys.stderr)
    save_curve()
    _write_atomic(checkpoint, state.to_bytes())
    wall = time.perf_counter() - t_start

    times, disp = [t for t, _ in rows], [u for _, u in rows]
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
    if len(disp) > 1:
        print(
            f"instantaneous {disp[0] * 1e3:.3f} mm -> {disp[-1] * 1e3:.3f} mm at t = {times[-1]:g} s "
            f"(ratio {disp[-1] / disp[0]:.3f}; the small-load, fully relaxed limit is 1/g_inf = {1 / g_inf:.3f})"
        )
    print(f"wall time {wall:.1f} s; wrote {curve}, {args.out / 'summary.json'} and {checkpoint}")
    return 130 if interrupted else 0


if __name__ == "__main__":
    raise SystemExit(main())
