"""Why the reduced model with sphere contact is off at depth where its basis is not: the contact
rounds of the full model and of the Galerkin model, step by step.

    python benchmarks/rom_contact_decomposition.py [--positions 0 3 8] [--depths-mm 5 10]
        [--full-rounds 5] [--full-budget-s 0.2] [--out FILE]

For each chosen test position of ``benchmarks/rom_anywhere.py`` and each depth-controlled case at
the chosen depths, in the enriched node-patch basis of ``benchmarks/rom_ecsw_training.py``
(``--basis patch+d+nl``, r = 36), without hyper-reduction (every element at weight 1): the full
model (``FullRuntime`` with ``--full-rounds`` contact rounds and a ``--full-budget-s`` time budget
per step) and the Galerkin runtime stepped through the ramp; per step the Newton iterations, the
contact rounds and the mismatch of the step's reaction with the reaction of the contact frozen at
its end (``contact_mismatch``: above 1 % the rounds stopped short); at the end of the ramp the
probe force, the touching triangles, the penetration and the largest displacement, the field
errors against the cached reference, and the Galerkin model against this full run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import rom_anywhere as ra  # noqa: E402
from rom_basis_study import open_store  # noqa: E402
from rom_ecsw_training import enriched_basis  # noqa: E402

from viscera.rom import local_bases as lb  # noqa: E402
from viscera.rom import probe_design as pd  # noqa: E402
from viscera.rom import probe_metrics as pm  # noqa: E402
from viscera.rom.patch_training import unit_weight_runtime  # noqa: E402
from viscera.rom.patched import DERIVATIVE_AMPLITUDE_M  # noqa: E402
from viscera.rom.problem import OrganProblem  # noqa: E402


def run_steps(rt, case, protocol, k, displacement) -> tuple[list[dict[str, Any]], np.ndarray]:
    """Steps ``rt`` through the ramp of ``case``; per step its output (iterations, rounds,
    mismatch, contacts, penetration, force); and the end field (3n)."""
    state = rt.new_state()
    t_prev, rows = 0.0, []
    times, values = protocol.schedule(case)
    for t, v in zip(times[:protocol.n_ramp], values[:protocol.n_ramp]):
        out = rt.step(state, case.probe_centre(float(v), protocol.radius_m).tolist(), float(t - t_prev),
                      radius=protocol.radius_m, stiffness=k)
        t_prev = float(t)
        rows.append({key: (np.asarray(out[key]).tolist() if key == "probe_force" else out[key])
                     for key in ("iterations", "rounds", "contact_mismatch", "contacts", "penetration", "probe_force",
                                 "converged", "fallback")})
    return rows, np.asarray(displacement(state)).ravel()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--level", type=int, default=-1, help="[integer] liver phantom level (default -1)")
    ap.add_argument("--positions", type=int, nargs="+", default=[0, 3, 8], help="[index] test positions")
    ap.add_argument("--depths-mm", type=float, nargs="+", default=[5.0, 10.0], help="[mm] depth cases studied")
    ap.add_argument("--n-positions", type=int, default=40, help="[count] rom_anywhere's test positions")
    ap.add_argument("--seed", type=int, default=20260, help="[integer] rom_anywhere's test seed")
    ap.add_argument("--cache", default="benchmarks/results/cache/rom_anywhere", help="[folder] reference cache")
    ap.add_argument("--model-cache", default="results/cache", help="[folder] probe-design store cache")
    ap.add_argument("--basis", default="patch+d+nl", help="[name] basis of rom_ecsw_training (default patch+d+nl)")
    ap.add_argument("--full-rounds", type=int, default=5, help="[count] contact rounds of the full model (default 5)")
    ap.add_argument("--full-budget-s", type=float, default=0.2, help="[s] the full model's time budget per step")
    ap.add_argument("--out", default="benchmarks/results/rom_contact_decomposition_level-1.json", help="[file] JSON")
    args = ap.parse_args()
    t_start, load0 = time.perf_counter(), os.getloadavg()
    from viscera.realtime import FullRuntime

    problem = OrganProblem.default_liver(args.level)
    design, _ = open_store(problem, args.level, args.model_cache)
    model = problem.model(viscoelastic=True)
    k = pd.probe_stiffness(problem, pd.ProbeProtocol())
    protocol = pd.ProbeProtocol(stiffness_n_m=k, max_hold_step_s=ra.HOLD_STEP_S)
    exclude = np.array([c.point for c in pd.design_probe_cases(problem, design)])
    test = ra.test_cases(problem, args.n_positions, args.seed, exclude)
    positions: dict[tuple, list] = {}
    for c in test:
        positions.setdefault(c.point, []).append(c)
    plist = list(positions.items())
    x, surf = problem.mesh.points, problem.surface_nodes()
    faces = np.asarray(problem.boundary_faces(), dtype=np.int64)
    rows_s = np.unique(faces)
    constrained = np.asarray(model.constrained, dtype=bool).reshape(-1)
    sr = lb.StaticResponses(problem, problem.model())
    out_rows = []
    for ip in args.positions:
        point, pcases = plist[ip]
        cases = [c for c in pcases if c.control == "depth" and any(abs(c.target - 1e-3 * d) < 1e-9
                                                                   for d in args.depths_mm)]
        refs = ra.references(problem, cases, protocol, Path(args.cache), "serial", 1)
        p = np.asarray(point)
        near = surf[np.argsort(np.linalg.norm(x[surf] - p, axis=1), kind="stable")[:6]]
        G, _ = sr.footprint_responses(near, protocol.radius_m, tangential=True)
        D = np.column_stack([sr.static_derivative(G[:, 3 * j], DERIVATIVE_AMPLITUDE_M) for j in range(near.size)])
        V = lb.patch_basis(p, near.size, x, near, G, D, None, constrained)
        if args.basis != "patch+d":
            V, _, _ = enriched_basis(args.basis, problem, protocol, near, G, V, sr, constrained)
        gal = unit_weight_runtime(problem, model, V)
        full = FullRuntime(model, rows_s, time_budget_s=args.full_budget_s, contact_rounds=args.full_rounds)
        for c in cases:
            ref = np.asarray(refs[c.index]["displacements"])[protocol.n_ramp - 1]
            row: dict[str, Any] = {"position": ip, "node": int(near[0]), "depth_mm": 1e3 * c.target, "r": V.shape[1],
                                   "best_field_l2": pm.field_l2_error(V @ (V.T @ ref), ref)}
            ends = {}
            for name, rt in (("full", full), ("galerkin", gal)):
                steps, u = run_steps(rt, c, protocol, k, rt.displacement)
                ends[name] = u
                row[name] = {"steps": steps, "field_l2": pm.field_l2_error(u, ref),
                             "max_displacement_m": float(np.linalg.norm(u.reshape(-1, 3), axis=1).max())}
                print(f"  {name}: {[(s['iterations'], s['rounds'], round(s['contact_mismatch'], 4)) for s in steps]}",
                      file=sys.stderr, flush=True)
            row["galerkin"]["vs_full_l2"] = pm.field_l2_error(ends["galerkin"], ends["full"])
            row["galerkin"]["vs_full_force"] = pm.relative_error(np.asarray(row["galerkin"]["steps"][-1]["probe_force"]),
                                                                 np.asarray(row["full"]["steps"][-1]["probe_force"]))
            row["best_vs_full_l2"] = pm.field_l2_error(V @ (V.T @ ends["full"]), ends["full"])
            out_rows.append(row)
            f, g = row["full"], row["galerkin"]
            line = (f"position {ip} depth {row['depth_mm']:.0f} mm: best {100 * row['best_field_l2']:.1f} % "
                    f"galerkin {100 * g['field_l2']:.1f} % full {100 * f['field_l2']:.1f} % (vs ref); galerkin vs "
                    f"this full {100 * g['vs_full_l2']:.1f} % force {100 * g['vs_full_force']:.1f} % (best "
                    f"{100 * row['best_vs_full_l2']:.1f} %); rounds full {[s['rounds'] for s in f['steps']]} "
                    f"gal {[s['rounds'] for s in g['steps']]}; mismatch full "
                    f"{max(s['contact_mismatch'] for s in f['steps']):.2g} gal "
                    f"{max(s['contact_mismatch'] for s in g['steps']):.2g}; F full "
                    f"{np.round(f['steps'][-1]['probe_force'], 3).tolist()} gal "
                    f"{np.round(g['steps'][-1]['probe_force'], 3).tolist()}")
            print(line, file=sys.stderr, flush=True)
    doc = {"benchmark": "rom_contact_decomposition", "level": args.level, "basis": args.basis,
           "contact_stiffness_n_m": k, "rows": out_rows, "seconds": time.perf_counter() - t_start,
           "load_average_start": load0, "load_average_end": os.getloadavg(), "cpu_count": os.cpu_count()}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(ra.vc_json(doc), indent=1))
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
