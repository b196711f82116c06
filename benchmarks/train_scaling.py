"""Speed-up of training from one to two Dask workers on this machine.

Problem
-------
The liver phantom (``OrganProblem.default_liver(level)``, both ends fixed, the paper's liver law,
element tet4anp) if ``viscera.meshing.liver_phantom`` is available, else a 12 cm x 4 cm x 4 cm bar
of 12 x 4 x 4 cubes (325 nodes) fixed at both ends; the JSON names which one ran. The same design of
``--cases`` nodal forces (Sobol, seed 0, 0.2..1.0 N on the phantom, 0.02..0.1 N on the bar) is solved
with ``--increments`` load increments per case and the final tangent kept.

Method
------
For each worker count a local cluster of single-threaded worker processes (``RAYON_NUM_THREADS=1``,
as ``viscera train`` starts it) is started once and warmed up (one case per worker, so imports and
first-use costs are not timed). Each repeat then trains a fresh store (creation not timed) through
the cluster's address; the time is the wall time of ``train``. Reported: the median over
``--repeats`` and the speed-up t(1 worker) / t(n workers) of the medians. An in-process serial run
(engine threads: rayon's default, all cores) is given for reference. The machine's load average is
recorded: other jobs on a shared machine lower the speed-up.

Reported per row: the median wall time, full nonlinear solves per minute (a case is one complete solve
of the organ over its load increments) and, for the Dask rows, the efficiency speed-up / workers.

Usage: ``python benchmarks/train_scaling.py [--level 0] [--cases 8] [--repeats 3] [--out FILE]``; prints a
table and writes ``benchmarks/results/train_scaling.json`` (or ``--out``).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

import viscera as vc
from viscera.materials import preset
from viscera.meshing.data import MeshData
from viscera.rom.design import design_cases
from viscera.rom.problem import OrganProblem
from viscera.rom.store import SnapshotStore
from viscera.rom.train import WORKER_ENV, train

RESULTS = Path(__file__).resolve().parent / "results" / "train_scaling.json"


def build_problem(level: int) -> tuple[OrganProblem, str, tuple[float, float]]:
    """The phantom if available, else the bar; with its name and force range [N]."""
    try:
        return OrganProblem.default_liver(level), f"liver phantom level {level}", (0.2, 1.0)
    except vc.VisceraError as e:
        print(f"(liver phantom unavailable: {e}; using the bar)")
    length = 0.12
    mesh = vc.Mesh.box_grid([12, 4, 4], [length, 0.04, 0.04])
    x = mesh.points[:, 0]
    fixed = np.flatnonzero((x <= 1e-12) | (x >= length - 1e-12))
    return OrganProblem(MeshData.from_core(mesh), preset("liver"), fixed), "bar 12x4x4 cubes", (0.02, 0.1)


def time_train(workdir: Path, problem: OrganProblem, cases, increments: int, scheduler: str) -> float:
    """Wall time [s] of training a fresh store of ``cases``."""
    path = workdir / f"s-{time.monotonic_ns()}.zarr"
    store = SnapshotStore.create(path, problem, cases, n_increments=increments)
    t0 = time.perf_counter()
    summary = train(store, scheduler=scheduler, progress=False)
    seconds = time.perf_counter() - t0
    if summary.failed:
        raise RuntimeError(f"cases failed in the benchmark: {summary.failed}")
    shutil.rmtree(path)
    return seconds


def main() -> None:
    from distributed import Client, LocalCluster

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--level", type=int, default=0, help="phantom level [dimensionless] (default 0, the default liver)")
    ap.add_argument("--cases", type=int, default=8, help="load cases per run [count] (default 8)")
    ap.add_argument("--increments", type=int, default=3, help="load increments per case [count] (default 3)")
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats per worker count [count] (default 3)")
    ap.add_argument("--workers", default="1,2", help="worker counts to compare [count, comma-separated] (default 1,2)")
    ap.add_argument("--out", type=Path, default=RESULTS, help=f"JSON output file (default {RESULTS})")
    args = ap.parse_args()

    problem, name, magnitude = build_problem(args.level)
    cases = design_cases(problem, args.cases, magnitude_n=magnitude, seed=0)
    counts = [int(w) for w in args.workers.split(",")]
    load_before = os.getloadavg()
    rows = []
    with tempfile.TemporaryDirectory(prefix="viscera-train-bench-") as tmp:
        work = Path(tmp)
        serial = [time_train(work, problem, cases, args.increments, "serial") for _ in range(args.repeats)]
        rows.append({"run": "serial, in process", "workers": 1, "seconds": serial})
        for w in counts:
            with LocalCluster(n_workers=w, threads_per_worker=1, processes=True, env=dict(WORKER_ENV),
                              dashboard_address=":0", silence_logs=logging.ERROR) as cluster, Client(cluster):
                address = cluster.scheduler_address
                time_train(work, problem, cases[:w], args.increments, address)  # warm-up
                times = [time_train(work, problem, cases, args.increments, address) for _ in range(args.repeats)]
            rows.append({"run": f"dask, {w} worker{'s' if w > 1 else ''}", "workers": w, "seconds": times})
    load_after = os.getloadavg()
    for r in rows:
        r["median_s"] = statistics.median(r["seconds"])
    base = next(r["median_s"] for r in rows if r["run"].startswith("dask") and r["workers"] == counts[0])
    for r in rows:
        r["speedup_vs_1_worker"] = base / r["median_s"]
        # A case is one full nonlinear solve of the organ (all its load increments).
        r["solves_per_minute"] = 60.0 * args.cases / r["median_s"]
        r["dask_efficiency"] = r["speedup_vs_1_worker"] / r["workers"]

    print(f"training {args.cases} cases x {args.increments} increments, {name} "
          f"({problem.mesh.n_nodes} nodes, {problem.mesh.n_tets} tets); {os.cpu_count()} cores; "
          f"load average {load_before[0]:.1f} before, {load_after[0]:.1f} after")
    print(f"{'run':<22} {'median [s]':>11} {'per case [s]':>13} {'solves/min':>11} {'speed-up':>9} "
          f"{'efficiency':>10}   repeats [s]")
    for r in rows:
        print(f"{r['run']:<22} {r['median_s']:>11.2f} {r['median_s'] / args.cases:>13.3f} "
              f"{r['solves_per_minute']:>11.1f} {r['speedup_vs_1_worker']:>9.2f} {r['dask_efficiency']:>10.2f}   "
              + ", ".join(f"{s:.2f}" for s in r["seconds"]))

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({
        "benchmark": "train_scaling",
        "problem": name, "n_nodes": problem.mesh.n_nodes, "n_tets": problem.mesh.n_tets,
        "element": problem.element, "cases": args.cases, "increments": args.increments,
        "magnitude_n": list(magnitude), "repeats": args.repeats,
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                    "loadavg_before": load_before, "loadavg_after": load_after},
        "viscera_version": vc.__version__,
        "rows": rows,
    }, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
