"""A slow slide of the probe across patch boundaries on the level -1 liver with the patched model
of ``rom_anywhere.py --models patched`` (cached ``.vrom``): at a fixed depth along a line over the
free top surface, the force per step, the active patch, the switch count and the transfer errors;
JSON to ``--out``. At every switch a -> b the same slide is also run from its start with patch b
alone (a one-patch model, no switch): the force b gives at that step is what the switch should
land on, so ``switch_error`` = |F_after - F_b alone| / max |F| measures the switch (transfer and
history) and ``patch_gap`` = |F_before - F_b alone| / max |F| the two patches' disagreement there.
``blended_*``: the same force sequence as a haptic device gets it from the real-time loop
(``viscera._core.SwitchBlend``, the loop's blend across switches; ``--replay`` recomputes them
from a JSON written earlier without stepping the model again).

    python benchmarks/rom_patched_slide.py --level -1
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import rom_anywhere as ra  # noqa: E402

from viscera.rom import probe_design as pd  # noqa: E402
from viscera.rom.design import vertex_normals  # noqa: E402
from viscera.rom.problem import OrganProblem  # noqa: E402
from viscera.rom.reduced_model import ReducedModel  # noqa: E402


def blended_summary(rows: list[dict], dt: float) -> dict:
    """The force steps |F_i - F_{i-1}| / max |F| of the forces the real-time loop sends for the
    slide's model forces (``rows``, steps of ``dt`` [s]): blended across each switch by the loop's
    own ``SwitchBlend``."""
    from viscera._core import SwitchBlend

    blend = SwitchBlend()
    f = np.array([r["force_n"] for r in rows], dtype=np.float64)
    sent = np.array([blend.update(v.tolist(), bool(r["switched"]), dt)[0] for v, r in zip(f, rows)])
    fmax = float(np.linalg.norm(f, axis=1).max())
    sw = np.array([r["switched"] for r in rows])[1:]
    model_steps = np.linalg.norm(np.diff(f, axis=0), axis=1) / fmax
    sent_steps = np.linalg.norm(np.diff(sent, axis=0), axis=1) / fmax
    # within 5 tau after each switch (where the blend acts): the largest sent step, and its largest
    # excess over the model's own step of the same slot (the blend's share, <= |d| dt / tau)
    window = int(np.ceil(5 * SwitchBlend.TIME_CONSTANT / dt))
    after = [float(sent_steps[i:i + window].max()) for i in np.flatnonzero(sw)]
    excess = [float((sent_steps[i + 1:i + window] - model_steps[i + 1:i + window]).max()) for i in np.flatnonzero(sw)]
    return {"blend_time_constant_s": SwitchBlend.TIME_CONSTANT,
            "blended_vector_jump_at_switch_model": [float(v) for v in model_steps[sw]],
            "blended_vector_jump_at_switch_sent": [float(v) for v in sent_steps[sw]],
            "blended_vector_step_max_after_switch_sent": after,
            "blended_vector_step_excess_after_switch": excess,
            "blended_vector_step_plain_max_model": float(model_steps[~sw].max()),
            "blended_vector_step_p99_model": float(np.quantile(model_steps[~sw], 0.99)),
            "blended_steps_note": "|F_i - F_{i-1}| / max |F| of the force vectors: the model's, and the loop's "
                                  "sent force (blended across switches); after: the largest sent step within 5 tau"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--level", type=int, default=-1, help="[integer] liver phantom level (default -1)")
    ap.add_argument("--model-cache", default="results/cache", help="[folder] cache of the reduced models")
    ap.add_argument("--patch-spacing-mm", type=float, default=12.0, help="[mm] spacing of the patch centres")
    ap.add_argument("--patch-nodes", type=int, default=6, help="[count] nearest surface nodes per patch")
    ap.add_argument("--depth-mm", type=float, default=3.0, help="[mm] indentation of the slide (default 3)")
    ap.add_argument("--length-mm", type=float, default=60.0, help="[mm] length of the slide (default 60)")
    ap.add_argument("--step-mm", type=float, default=0.1, help="[mm] probe travel per step (default 0.1)")
    ap.add_argument("--dt", type=float, default=1e-3, help="[s] time step (default 1e-3)")
    ap.add_argument("--replay", default=None,
                    help="[file] a JSON of this benchmark: only recompute its blended_* numbers from its rows")
    ap.add_argument("--out", default=None, help="[file] JSON (default benchmarks/results/rom_patched_slide_level<L>.json)")
    args = ap.parse_args()
    if args.replay is not None:
        doc = json.loads(Path(args.replay).read_text())
        doc["summary"].update(blended_summary(doc["rows"], float(doc["dt_s"])))
        print(json.dumps({k: v for k, v in doc["summary"].items() if k.startswith("blended") or "jump" in k}, indent=1))
        Path(args.out or args.replay).write_text(json.dumps(doc, indent=1))
        return 0
    load0 = os.getloadavg()
    problem = OrganProblem.default_liver(args.level)
    m, info = ra.patched_model(problem, args.level, args.model_cache, 1e-3 * args.patch_spacing_mm, args.patch_nodes,
                               1e-2)
    rt = m.rt
    model = ReducedModel.load(info["vrom"], problem)
    x = problem.mesh.points
    free = problem.surface_nodes()
    normals = vertex_normals(x, problem.boundary_faces())
    # the top: free surface nodes whose normal points up; the slide runs along x through their middle
    top = free[normals[free, 2] > 0.9]
    mid = x[top].mean(axis=0)
    start = top[np.argmin(np.linalg.norm(x[top] - (mid - [0.5e-3 * args.length_mm, 0, 0]), axis=1))]
    n_steps = int(round(args.length_mm / args.step_mm))
    radius, depth = pd.PROBE_RADIUS_M, 1e-3 * args.depth_mm
    k = rt.default_contact_stiffness

    def surface_point(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The nearest top node's position and normal below the line point ``p`` (x, y)."""
        a = top[np.argmin(np.linalg.norm(x[top, :2] - p[:2], axis=1))]
        return x[a], normals[a]

    p0 = x[start].copy()

    def run(rt, n: int) -> tuple[list[dict], list[float]]:
        """The press at the start (20 steps) and the first ``n`` + 1 slide steps of ``rt``."""
        st = rt.new_state()
        rows, dts = [], []
        for i in range(20):  # press at the start
            point, nrm = surface_point(p0)
            rt.step(st, (point + (radius - depth * (i + 1) / 20) * nrm).tolist(), args.dt, radius=radius,
                    stiffness=k)
        for i in range(n + 1):
            rows.append(slide_step(rt, st, i, dts))
        return rows, dts

    def slide_step(rt, st, i: int, dts: list[float]) -> dict:
        """Slide step ``i``: the probe ``i`` steps along x at the depth below the interpolated surface."""
        p = p0 + [1e-3 * args.step_mm * i, 0, 0]
        # the surface height under the line: interpolated between the nearest top nodes (inverse distance)
        d = np.linalg.norm(x[top, :2] - p[:2], axis=1)
        near = np.argsort(d)[:3]
        w = 1.0 / np.maximum(d[near], 1e-6)
        point = np.array([p[0], p[1], float(w @ x[top[near], 2] / w.sum())])
        nrm = (w @ normals[top[near]]) / w.sum()
        nrm /= np.linalg.norm(nrm)
        c = time.perf_counter()
        out = rt.step(st, (point + (radius - depth) * nrm).tolist(), args.dt, radius=radius, stiffness=k)
        dts.append(time.perf_counter() - c)
        return {"x_m": float(p[0]), "force_n": [float(v) for v in out["probe_force"]], "patch": out["patch"],
                "switched": out["switched"], "switch_refused": out["switch_refused"],
                "transfer_error": out["transfer_error"], "converged": out["converged"],
                "iterations": out["iterations"]}

    rows, dts = run(rt, n_steps)
    f = np.array([np.linalg.norm(r["force_n"]) for r in rows])
    # At each switch a -> b: the same slide with patch b alone (one-patch model, no switch).
    switch_checks = []
    for i in [i for i, r in enumerate(rows) if r["switched"]]:
        b, a = rows[i]["patch"], rows[i - 1]["patch"]
        alone, _ = run(model.single_patch_runtime(b), i)
        f_alone = float(np.linalg.norm(alone[i]["force_n"]))
        switch_checks.append({"step": i, "from": a, "to": b, "force_before_n": float(f[i - 1]),
                              "force_after_n": float(f[i]), "force_patch_alone_n": f_alone,
                              "patch_alone_converged": bool(alone[i]["converged"]),
                              "switch_error": abs(float(f[i]) - f_alone) / float(f.max()),
                              "patch_gap": abs(float(f[i - 1]) - f_alone) / float(f.max())})
    sw = np.array([r["switched"] for r in rows])
    jumps = np.abs(np.diff(f)) / f.max()
    summary = {"steps": len(rows), "switches": int(sw.sum()), "patches_visited": len({r["patch"] for r in rows}),
               "force_max_n": float(f.max()), "force_min_n": float(f.min()),
               "jump_at_switch_max": float(jumps[sw[1:]].max()) if sw[1:].any() else 0.0,
               "jump_at_switch_median": float(np.median(jumps[sw[1:]])) if sw[1:].any() else 0.0,
               "jump_plain_max": float(jumps[~sw[1:]].max()), "jump_plain_p99": float(np.quantile(jumps[~sw[1:]], 0.99)),
               "transfer_error": [r["transfer_error"] for r in rows if r["switched"]],
               "switches_refused": int(sum(r["switch_refused"] for r in rows)),
               "not_converged": int(sum(not r["converged"] for r in rows)), "step_median_s": float(np.median(dts)),
               "iterations_median": float(np.median([r["iterations"] for r in rows])),
               "switch_error_max": max((c["switch_error"] for c in switch_checks), default=0.0),
               "patch_gap_max": max((c["patch_gap"] for c in switch_checks), default=0.0),
               "switch_checks": switch_checks, **blended_summary(rows, args.dt)}
    print(json.dumps(summary, indent=1))
    doc = {"benchmark": "rom_patched_slide", "level": args.level, "depth_m": depth, "length_m": 1e-3 * args.length_mm,
           "step_m": 1e-3 * args.step_mm, "dt_s": args.dt, "model": info, "summary": summary, "rows": rows,
           "jumps": "|F_i - F_{i-1}| / max |F| over the slide", "load_average_start": load0,
           "load_average_end": os.getloadavg(), "cpu_count": os.cpu_count()}
    out = Path(args.out or f"benchmarks/results/rom_patched_slide_level{args.level}.json")
    out.write_text(json.dumps(ra.vc_json(doc), indent=1))
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
