"""Real-time loop rate on a reduced liver phantom (r = 8).

Model: ``viscera.phantom.liver_like_mesh()`` (about 4400 nodes, the paper's size), the paper's
liver law with plain linear tetrahedra (tet4), the right-lobe cap fixed. The basis spans the
linear static responses (K from ``Model.assemble`` at u = 0) to unit forces at 12 surface nodes
of the upper side; r = 8 POD modes of them, K_r = B^T K B, the paper's creep terms on every
surface node. (A real reduced basis of the right size, not a synthetic one; if building it fails,
the script falls back to a random orthonormal basis and says so.)

Measures, with a 6 mm probe pressed 3 mm into the top of the liver: achieved rate, step-time
median and 99.9th percentile and deadline misses at 1 kHz (median of 3 runs of 2 s), then the
highest rate of 1, 2, 5, 10, 20, 50 kHz that the loop holds (rate within 2% of the target and
fewer than 1% misses over 1.5 s). Table to stdout, JSON to benchmarks/results/realtime_rate.json.
"""

from __future__ import annotations

import json
import os
import pathlib
import platform
import time

import numpy as np
import scipy.sparse as sps
import scipy.sparse.linalg as spla

import viscera as vc
from viscera.phantom import fixed_region, liver_like_mesh
from viscera.realtime import RealtimeLoop, ReducedRuntime

OUT = pathlib.Path(__file__).resolve().parent / "results" / "realtime_rate.json"
R = 8


def liver_runtime() -> tuple[ReducedRuntime, str]:
    points, tets = liver_like_mesh()
    mesh = vc.Mesh(points, tets)
    n = mesh.n_nodes
    fixed = np.flatnonzero(fixed_region(points))
    faces = mesh.boundary_faces()
    surface = np.unique(faces)
    creep = np.tile(np.array([[0.5054 / 0.3461, 0.5784], [0.1485 / 0.3461, 6.8863]]), (len(surface), 1, 1))
    try:
        model = vc.Model(mesh, vc.Material.liver(), element="tet4", fixed=fixed.tolist())
        a = model.assemble(np.zeros((n, 3)))
        k = sps.csc_matrix((a["data"], a["indices"], a["indptr"]), shape=a["shape"])
        free = np.ones(3 * n, bool)
        free[(3 * fixed[:, None] + np.arange(3)).ravel()] = False
        kf = k[free][:, free].tocsc()
        lu = spla.splu(kf)
        upper = surface[np.argsort(points[surface, 2])[-400:]]
        loaded = upper[np.linspace(0, len(upper) - 1, 12).astype(int)]
        where = np.full(3 * n, -1)
        where[free] = np.arange(free.sum())
        rhs = np.zeros((kf.shape[0], 3 * len(loaded)))
        for c, node in enumerate(loaded):
            for d in range(3):
                rhs[where[3 * node + d], 3 * c + d] = 1.0
        modes = np.linalg.svd(lu.solve(rhs), full_matrices=False)[0][:, :R]
        basis = np.zeros((3 * n, R))
        basis[free] = modes
        k_r = modes.T @ (kf @ modes)
        kind = f"reduced liver phantom: {n} nodes, {mesh.n_tets} tet4, r = {R} POD modes of static responses"
    except Exception as e:  # noqa: BLE001 - fall back, and say so in the results
        rng = np.random.default_rng(0)
        basis = np.linalg.qr(rng.standard_normal((3 * n, R)))[0]
        basis[(3 * fixed[:, None] + np.arange(3)).ravel()] = 0.0
        k_r = np.diag(np.linspace(1.0, 10.0, R))
        kind = f"SYNTHETIC random orthonormal basis ({n} nodes, r = {R}) because building the reduced liver failed: {e}"
    k_r = 0.5 * (k_r + k_r.T)
    return ReducedRuntime(basis, k_r, points, surface, faces, creep, fixed), kind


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


def main() -> None:
    t0 = time.perf_counter()
    runtime, kind = liver_runtime()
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
        "build_s": build_s,
        "realtime_priority": at_1k[0]["realtime_priority"],
        "at_1khz_median_of_3": med,
        "sweep": sweep,
        "max_rate_held_hz": best,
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
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
