"""Real-time loop rate on the reduced liver, the model `viscera demo` runs, and on the full model.

Model: the default reduced liver (``viscera.rom.build.default_reduced_liver()``: the liver phantom
of ``viscera.meshing.liver_phantom(0)``, both ends fixed, the paper's liver law and Prony series,
Karhunen-Loeve modes of training solves around the top of the liver, creep tables), built into
``results/cache`` on the first run and reused afterwards; ``--model PATH`` takes any ``.vrom``.

Measures, with a 6 mm probe pressed 3 mm into the top of the liver: achieved rate, step-time
median and 99.9th percentile and deadline misses at 1 kHz (median of 3 runs of 2 s), then the
highest rate of 1, 2, 5, 10, 20, 50 kHz that the loop holds (rate within 2% of the target and
fewer than 1% misses over 1.5 s). Table to stdout, JSON to ``--out`` (default
benchmarks/results/realtime_rate.json).

Full-model rows: ``FullRuntime`` on ``OrganProblem.default_liver(level)`` for level -1 (coarse,
about 1000 nodes) and 0 (default, 3711 nodes): the liver law with the paper's Prony series
(QLV), the problem's element (tet4anp), both ends fixed, the same 6 mm probe pressed 3 mm into the
top, in the same loop free-running (``rate_hz=0``: as fast as it goes, each step covering the
elapsed wall time capped at max_dt = 0.05 s). Reports the achieved rate, step times, Newton
iterations per step and the simulated/wall time ratio (below 1 once steps exceed max_dt; the
level-0 row is repeated with max_dt = 1 s, where creep keeps up with the wall clock).
``--full`` runs only these rows.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import time

import numpy as np

from viscera.realtime import FullRuntime, RealtimeLoop, ReducedRuntime
from viscera.rom.build import default_reduced_liver
from viscera.rom.reduced_model import ReducedModel

OUT = pathlib.Path(__file__).resolve().parent / "results" / "realtime_rate.json"


def liver_runtime(path: pathlib.Path | None) -> tuple[ReducedRuntime, str]:
    """The runtime of the reduced model at ``path`` (default: the cached default reduced liver)."""
    path = path or default_reduced_liver()
    model = ReducedModel.load(path)
    kind = (f"reduced liver {path.name}: {len(model.points)} nodes, r = {model.basis.shape[1]} modes, "
            f"stiffness {model.stiffness_name}")
    return model.runtime(), kind


def run(runtime: ReducedRuntime, rate: float, seconds: float, probe) -> dict:
    with RealtimeLoop(runtime, rate_hz=rate, log_overruns=False) as loop:
        loop.set_probe(probe)
        time.sleep(0.2)
        loop.reset()  # measure the steady part only
        time.sleep(seconds)
        s = loop.stats()
        s["probe_force_z"] = float(loop.snapshot()["probe_force"][2])
        s["contacts"] = int(loop.snapshot()["contacts"])
    s.pop("udp")
    s["achieved_over_target"] = s["steps"] / (seconds * rate)
    return s


def full_rate(level: int, seconds: float, max_dt: float = 0.05) -> dict:
    """The full viscoelastic liver of ``default_liver(level)`` free-running in the loop."""
    from viscera.rom.problem import OrganProblem

    t0 = time.perf_counter()
    problem = OrganProblem.default_liver(level=level)
    model = problem.model(viscoelastic=True)
    surface = problem.surface_nodes()
    runtime = FullRuntime(model, surface, max_dt=max_dt)
    build_s = time.perf_counter() - t0
    top = runtime.reference_surface[np.argmax(runtime.reference_surface[:, 2])]
    probe = [top[0], top[1], top[2] + 0.006 - 0.003]
    with RealtimeLoop(runtime, rate_hz=0.0, log_overruns=False) as loop:
        loop.set_probe(probe)
        # Warm up past the first steps (symbolic factorisation, initial contact).
        while loop.snapshot()["seq"] < 2:
            time.sleep(0.01)
        loop.reset()
        loop.set_probe(probe)
        wall0 = time.perf_counter()
        time.sleep(seconds)
        snap = loop.snapshot()
        s = loop.stats()
        wall = time.perf_counter() - wall0
    s.pop("udp")
    return {
        "model": f"full liver level {level}: {model.n_nodes} nodes, {problem.mesh.n_tets} {model.element}, max_dt {max_dt:g} s",
        "n_surface": runtime.n_surface, "build_s": build_s, "contact_stiffness_N_per_m": runtime.default_contact_stiffness,
        "rate_hz": s["rate_hz"], "steps": s["steps"], "step_median_s": s["step_median_s"], "step_max_s": s["step_max_s"],
        "newton_limit_hits": s["newton_limit_hits"], "recoveries": s["recoveries"], "deadline_misses": s["deadline_misses"],
        "iterations_last_step": snap["iterations"], "probe_force_z": float(snap["probe_force"][2]),
        "contacts": int(snap["contacts"]), "sim_over_wall": snap["time"] / wall,
    }


def print_full(rows: list[dict]) -> None:
    print(f"{'full model':<62} {'rate Hz':>8} {'median ms':>10} {'max ms':>8} {'steps':>6} {'Newton':>6} {'F_z N':>7} {'sim/wall':>8}")
    for r in rows:
        print(f"{r['model']:<62} {r['rate_hz']:>8.1f} {r['step_median_s']*1e3:>10.1f} {r['step_max_s']*1e3:>8.1f} "
              f"{r['steps']:>6d} {r['iterations_last_step']:>6d} {r['probe_force_z']:>7.3f} {r['sim_over_wall']:>8.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=pathlib.Path, default=None,
                    help="reduced model file (.vrom) [path] (default: the cached default reduced liver)")
    ap.add_argument("--full", action="store_true", help="run only the full-model rows")
    ap.add_argument("--out", type=pathlib.Path, default=OUT, metavar="PATH",
                    help="results JSON [path] (default: benchmarks/results/realtime_rate.json)")
    args = ap.parse_args()
    out: pathlib.Path = args.out
    full_rows = [full_rate(-1, 4.0), full_rate(0, 8.0), full_rate(0, 8.0, max_dt=1.0)]
    if args.full:
        print_full(full_rows)
        out.parent.mkdir(parents=True, exist_ok=True)
        old = json.loads(out.read_text()) if out.exists() else {}
        old["full_model"] = full_rows
        out.write_text(json.dumps(old, indent=2))
        return
    t0 = time.perf_counter()
    runtime, kind = liver_runtime(args.model)
    build_s = time.perf_counter() - t0
    top = runtime.reference_surface[np.argmax(runtime.reference_surface[:, 2])]
    probe = [top[0], top[1], top[2] + 0.006 - 0.003]
    at_1k = [run(runtime, 1000.0, 2.0, probe) for _ in range(3)]
    med = {k: float(np.median([r[k] for r in at_1k])) for k in
           ("rate_hz", "step_median_s", "step_p999_s", "step_max_s", "deadline_misses", "steps", "probe_force_z", "contacts")}
    sweep = []
    best = None
    for rate in (1000.0, 2000.0, 5000.0, 10000.0, 20000.0, 50000.0):
        r = run(runtime, rate, 1.5, probe)
        held = abs(r["rate_hz"] / rate - 1) < 0.02 and r["deadline_misses"] < 0.01 * max(r["steps"], 1)
        sweep.append({"target_hz": rate, "rate_hz": r["rate_hz"], "step_median_s": r["step_median_s"],
                      "step_p999_s": r["step_p999_s"], "deadline_misses": r["deadline_misses"],
                      "steps": r["steps"], "held": held})
        if held:
            best = rate
        else:
            break
    result = {
        "model": kind,
        "n_surface": runtime.n_surface,
        "contact_stiffness_N_per_m": runtime.default_contact_stiffness,
        "load_s": build_s,
        "realtime_priority": at_1k[0]["realtime_priority"],
        "at_1khz_median_of_3": med,
        "sweep": sweep,
        "max_rate_held_hz": best,
        "full_model": full_rows,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "load_avg": os.getloadavg()},
    }
    print(f"model: {kind}; s = {runtime.n_surface} surface nodes; SCHED_FIFO: {result['realtime_priority']}")
    print(f"1 kHz (median of 3 x 2 s): rate {med['rate_hz']:.1f} Hz, step median {med['step_median_s']*1e6:.1f} us, "
          f"p99.9 {med['step_p999_s']*1e6:.1f} us, max {med['step_max_s']*1e6:.1f} us, misses {med['deadline_misses']:.0f} "
          f"of {med['steps']:.0f}, probe force {med['probe_force_z']:.3f} N on {med['contacts']:.0f} nodes")
    print(f"{'target Hz':>10} {'rate Hz':>10} {'median us':>10} {'p99.9 us':>10} {'misses':>8} {'steps':>8} held")
    for r in sweep:
        print(f"{r['target_hz']:>10.0f} {r['rate_hz']:>10.1f} {r['step_median_s']*1e6:>10.1f} {r['step_p999_s']*1e6:>10.1f} "
              f"{r['deadline_misses']:>8d} {r['steps']:>8d} {r['held']}")
    print(f"max rate held: {best} Hz (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    print_full(full_rows)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
