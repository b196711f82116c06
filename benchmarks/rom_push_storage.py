"""How to store a patched model's full-model push columns, measured: size against accuracy.

The push columns (``viscera.rom.patch_training.ForcePushes``: 2 records of a 1.2 N push per used
node, 700 nodes at level -1) cannot be recomputed at load like the static columns (700 nonlinear
solves), so the ``.vrom`` stores them. Options measured on a built patched model with push columns
(a version 4 file, float64):

* ``float64``: the columns as they are;
* ``float32``: rounded to single precision (what version 6 stores);
* ``float32+zlib``: the same bytes compressed (zlib level 9);
* ``pod <tol>``: a global POD of all push columns truncated at relative singular value ``tol``,
  modes and coefficients in float32 (``f x q + q x 2u`` values).

Cost of each: the size, the largest relative column error, the span error of the patch bases
formed from them against the float64 ones (``||V - W W^T V||_F``, median / worst over the patches),
the best approximation of the reference fields of the first ``--positions`` held-out positions of
``rom_anywhere`` (end of the ramp; the active patch is the nearest centre), and the patched hyper
model's steps through those cases (field L2 and probe error against the reference, and the largest
field difference to the float64 model's).

    python benchmarks/rom_push_storage.py results/cache/liver-patched-l-1-<hash>.vrom --positions 4
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import zlib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import rom_anywhere as ra  # noqa: E402

from viscera.rom import probe_design as pd  # noqa: E402
from viscera.rom import probe_metrics as pm  # noqa: E402
from viscera.rom.patched import patch_bases  # noqa: E402
from viscera.rom.problem import OrganProblem  # noqa: E402
from viscera.rom.reduced_model import ReducedModel  # noqa: E402


def pod_round_trip(P: np.ndarray, tol: float) -> tuple[np.ndarray, int, int]:
    """``P`` through a global POD truncated at relative singular value ``tol``, modes and
    coefficients rounded to float32: ``(P approximated, modes q, bytes)``."""
    U, s, Vt = np.linalg.svd(P, full_matrices=False)
    q = int(np.sum(s > tol * s[0]))
    modes = U[:, :q].astype(np.float32)
    coef = (s[:q, None] * Vt[:q]).astype(np.float32)
    return modes.astype(np.float64) @ coef.astype(np.float64), q, int(modes.nbytes + coef.nbytes)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", type=Path, help="[file] a built patched .vrom with push columns (version 4, float64)")
    ap.add_argument("--level", type=int, default=-1, help="[integer] liver phantom level (default -1)")
    ap.add_argument("--positions", type=int, default=4, help="[count] first held-out positions stepped (default 4)")
    ap.add_argument("--pod-tol", type=float, nargs="*", default=[1e-3, 1e-4, 1e-5],
                    help="[relative] POD truncation tolerances (default 1e-3 1e-4 1e-5)")
    ap.add_argument("--cache", default="benchmarks/results/cache/rom_anywhere", help="[folder] reference cache")
    ap.add_argument("--out", default="benchmarks/results/rom_push_storage_level-1.json", help="[file] JSON")
    args = ap.parse_args()
    t0 = time.perf_counter()
    problem = OrganProblem.default_liver(args.level)
    model = ReducedModel.load(args.model, problem)
    cols = model.patched["columns"]
    if not cols.push_records:
        ap.error(f"{args.model} has no push columns")
    P = cols.pushes
    x = problem.mesh.points
    base = patch_bases(cols, x)
    options: dict[str, tuple[np.ndarray, int, dict]] = {
        "float64": (P, P.nbytes, {}),
        "float32": (P.astype(np.float32).astype(np.float64), P.astype(np.float32).nbytes, {}),
        "float32+zlib": (P.astype(np.float32).astype(np.float64),
                         len(zlib.compress(P.astype(np.float32).tobytes(), 9)), {}),
    }
    for tol in args.pod_tol:
        A, q, nb = pod_round_trip(P, tol)
        options[f"pod {tol:g}"] = (A, nb, {"modes": q})

    protocol0 = pd.ProbeProtocol()
    design = pd.default_probe_design(args.level)
    exclude = np.array([c.point for c in pd.design_probe_cases(problem, design)])
    test = ra.test_cases(problem, 40, 20260, exclude)
    k = pd.probe_stiffness(problem, protocol0)
    protocol = pd.ProbeProtocol(stiffness_n_m=k, max_hold_step_s=ra.HOLD_STEP_S)
    points = list(dict.fromkeys(c.point for c in test))[:args.positions]
    cases = [c for c in test if c.point in points]
    refs = ra.references(problem, cases, protocol, Path(args.cache), "serial", 1)
    centres = x[model.patched["centre_nodes"]]
    rows, out = [], {}
    runs: dict[str, dict[int, np.ndarray]] = {}
    for name, (A, nbytes, extra) in options.items():
        cols.pushes = A
        bases = patch_bases(cols, x)
        span = [float(np.linalg.norm(V - W @ (W.T @ V))) for V, W in zip(base, bases)]
        best = []
        for c in cases:
            u = np.asarray(refs[c.index]["displacements"])[protocol.n_ramp - 1]
            V = bases[int(np.argmin(np.linalg.norm(centres - np.asarray(c.point), axis=1)))]
            best.append(pm.field_l2_error(V @ (V.T @ u), u))
        m = ReducedModel(**{**model.__dict__, "basis": np.hstack(bases)})
        rt = ra.RuntimeModel(name, m.runtime(), problem, "")
        errs, runs[name] = [], {}
        for c in cases:
            res, _ = rt.run(c, protocol, k)
            e = pm.case_errors(c.control, protocol.n_ramp, res, refs[c.index])
            errs.append(e)
            runs[name][c.index] = np.asarray(res["displacements"])
        diff = max(float(np.abs(runs[name][i] - runs["float64"][i]).max() / np.abs(runs["float64"][i]).max())
                   for i in runs[name]) if "float64" in runs else 0.0
        out[name] = {"bytes": int(nbytes), "mb": nbytes / 1e6, **extra,
                     "column_error_max": float((np.abs(A - P).max(axis=0) / np.abs(P).max(axis=0)).max()),
                     "span_error_median": float(np.median(span)), "span_error_max": float(np.max(span)),
                     "best_field_l2_median": float(np.median(best)),
                     "field_l2_median": float(np.nanmedian([e["field_l2"] for e in errs])),
                     "probe_median": float(np.nanmedian([e.get("probe", np.nan) for e in errs])),
                     "field_difference_to_float64_max": diff}
        r = out[name]
        rows.append(f"{name:14s} {r['mb']:7.2f} MB  column {r['column_error_max']:.1e}  span {r['span_error_median']:.1e}"
                    f" / {r['span_error_max']:.1e}  best {100 * r['best_field_l2_median']:.2f} %  hyper field "
                    f"{100 * r['field_l2_median']:.2f} % probe {100 * r['probe_median']:.2f} %  vs float64 {diff:.1e}")
        print(rows[-1], flush=True)
    cols.pushes = P
    doc = {"benchmark": "rom_push_storage", "model": str(args.model), "level": args.level,
           "positions": args.positions, "cases": len(cases), "push_columns": list(P.shape),
           "options": out, "seconds": time.perf_counter() - t0}
    Path(args.out).write_text(json.dumps(ra.vc_json(doc), indent=1))
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
