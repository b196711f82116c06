"""Benchmark: the reduced model's online rate against the full model's time per solve, in one run.

Problem
-------
The liver phantom (``viscera.meshing.liver_phantom(level)``, both ends fixed) and its reduced model
(``--model``, a ``.vrom`` file; by default the one ``viscera reproduce`` wrote, else a small one
built here with :func:`viscera.rom.build.build_reduced_model` into ``benchmarks/results/cache``).
A force of ``--force`` N along the inward normal is held at the top surface node (the founding
paper's experiment).

Timed operations (wall clock, ``time.perf_counter_ns``, one step at a time, after a warm-up)
-----------------------------------------------------------------------------------------------
* full FEM: one nonlinear static solve of the force in ``--increments`` load increments
  (``Solver.quasi_static``, Newton), ``--full-repeats`` times on a fresh state; model build excluded;
* reduced, ``api``: ``ReducedModel.solve_nodal(node, f, t=t)``: force vector, ``B^T f``, the K x K
  Cholesky solve, the creep ratio at ``t``, ``u = B xi`` for every node;
* reduced, ``all``: the lean online step, ``xi = rho(t) K_r^{-1} B_a^T f`` (``B_a``: the loaded
  node's three rows of ``B``) and ``u = B xi`` for every node;
* reduced, ``surface``: the same step reconstructing only the surface nodes (what a renderer or a
  haptic device reads);
* reduced, ``solve``: the K x K solve and the creep ratio only.

Step ``i`` of the reduced loop is at ``t = i`` ms (a 1 kHz haptic loop). Medians over ``--steps``
steps; the rate is 1 / median. The founding paper reached 500 Hz (haptics needs 400-1000 Hz). The
machine may be shared: the load average before and after is recorded with the results.

Usage::

    .venv/bin/python benchmarks/rom_rate.py [--model results/reproduce/liver.vrom] [--steps 20000]

Prints a table and writes ``benchmarks/results/rom_rate.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def _problem_of(rom):
    """The ``OrganProblem`` a reduced model belongs to (mesh, material, supports, element)."""
    from viscera.materials import from_dict
    from viscera.meshing.data import MeshData
    from viscera.rom.problem import OrganProblem

    element = rom.provenance.get("fingerprint", {}).get("element") or rom.provenance.get("element") or "tet4anp"
    return OrganProblem(MeshData(rom.points, rom.tets), from_dict(rom.material, "<reduced model>"), rom.fixed, element)


def _model(args) -> tuple[object, str]:
    """The reduced model to time and where it came from."""
    from viscera.rom.build import BuildConfig, build_reduced_model
    from viscera.rom.reduced_model import ReducedModel

    if args.model is not None:
        return ReducedModel.load(args.model), str(args.model)
    default = ROOT / "results" / "reproduce" / "liver.vrom"
    if default.exists():
        rom = ReducedModel.load(default)
        if rom.n_nodes > 0:
            return rom, str(default.relative_to(ROOT))
    cache = HERE / "results" / "cache"
    out = cache / f"rom_rate_level{args.level}.vrom"
    if out.exists():
        return ReducedModel.load(out), str(out.relative_to(ROOT))
    print(f"rom_rate: building a reduced model of level {args.level} into {out} (once)", file=sys.stderr)
    cfg = BuildConfig(level=args.level, n_cases=8, validation_cases=2, n_increments=4, n_modes=args.modes,
                      creep_nodes=1, creep_dt_s=0.5, levels_n=(0.25, 1.0), scheduler="serial")
    rom, _ = build_reduced_model(cfg, cache / f"rom_rate_level{args.level}.zarr", out, progress=True)
    return rom, str(out.relative_to(ROOT))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, default=None, metavar="PATH",
                   help="reduced model (.vrom) [path] (default: results/reproduce/liver.vrom, else built here)")
    p.add_argument("--level", type=int, default=0, metavar="N",
                   help="phantom level of a model built here [dimensionless] (default: %(default)s)")
    p.add_argument("--modes", type=int, default=8, metavar="N",
                   help="modes of a model built here [count] (default: %(default)s, the paper's)")
    p.add_argument("--steps", type=int, default=20000, metavar="N",
                   help="reduced steps per median [count] (default: %(default)s)")
    p.add_argument("--force", type=float, default=1.0, metavar="N", help="held force [N] (default: %(default)s)")
    p.add_argument("--increments", type=int, default=8, metavar="N",
                   help="load increments of the full solve [count] (default: %(default)s)")
    p.add_argument("--full-repeats", type=int, default=3, metavar="N",
                   help="full solves timed [count] (default: %(default)s)")
    p.add_argument("--out", type=Path, default=HERE / "results" / "rom_rate.json", metavar="PATH",
                   help="results JSON [path] (default: benchmarks/results/rom_rate.json)")
    args = p.parse_args(argv)
    if args.steps < 10 or args.full_repeats < 1 or args.increments < 1 or not args.force > 0:
        p.error("need --steps >= 10, --full-repeats >= 1, --increments >= 1 and --force > 0 N")

    import viscera as vc
    from viscera.regions import top_surface_node
    from viscera.report.reproduce import full_static_solve, reduced_step_timings
    from viscera.rom.creep import inward_normals

    load_before = list(os.getloadavg())
    rom, source = _model(args)
    problem = _problem_of(rom)
    rom.check_compatible(problem, source=source)
    node = int(top_surface_node(problem.mesh))
    direction = inward_normals(problem, [node])[0]
    force = args.force * direction

    full = [full_static_solve(problem, node, force, args.increments)[1] for _ in range(args.full_repeats)]
    reduced = reduced_step_timings(rom, node, force, n_steps=args.steps, dt_s=1e-3, progress=True)
    load_after = list(os.getloadavg())

    full_s = float(np.median(full))
    rows = [{"key": "full", "what": f"full FEM static solve ({args.increments} increments, Newton)",
             "median_s": full_s, "p90_s": float(np.percentile(full, 90)), "rate_hz": 1.0 / full_s, "n": len(full)}]
    rows += [{k: r[k] for k in ("key", "what", "median_s", "p10_s", "p90_s", "rate_hz", "n")} for r in reduced]
    print(f"\nReduced model {source}: {rom.n_nodes} nodes ({3 * rom.n_nodes} dofs), {rom.n_modes} modes, "
          f"{rom.surface_nodes.size} surface nodes; element {problem.element}; {args.force:g} N at node {node}")
    print(f"{'operation':<52} {'median':>12} {'p90':>12} {'rate [Hz]':>12} {'speed-up':>10}")
    for r in rows:
        print(f"{r['what']:<52} {r['median_s'] * 1e3:>9.4g} ms {r['p90_s'] * 1e3:>9.4g} ms {r['rate_hz']:>12.4g} "
              f"{full_s / r['median_s']:>9.3g}x")
    all_hz = next(r["rate_hz"] for r in rows if r["key"] == "all")
    print(f"paper: 500 Hz; here {all_hz:.4g} Hz with every node reconstructed "
          f"({'above' if all_hz >= 500 else 'BELOW'} 500 Hz). Load average {load_before[0]:.2f} -> {load_after[0]:.2f}.")

    doc = {
        "benchmark": "rom_rate", "viscera_version": vc.__version__, "model": source,
        "n_nodes": rom.n_nodes, "n_modes": rom.n_modes, "n_surface_nodes": int(rom.surface_nodes.size),
        "element": problem.element, "node": node, "force_n": args.force, "increments": args.increments,
        "steps": args.steps, "dt_s": 1e-3, "rows": rows, "paper_rate_hz": 500.0,
        "machine": {"cpus": os.cpu_count(), "load_average_before": load_before, "load_average_after": load_after,
                    "python": platform.python_version(), "platform": platform.platform()},
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
