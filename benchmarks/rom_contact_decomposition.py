"""Why the reduced model with sphere contact is off at depth where its basis is not: the contact
rounds of both runtimes, and the reduced equilibrium solved outside the runtime.

    python benchmarks/rom_contact_decomposition.py [--positions 0 3 8] [--depths-mm 5 10] [--out FILE]

For each chosen test position of ``benchmarks/rom_anywhere.py`` and each depth-controlled case at
the chosen depths, in the enriched node-patch basis of ``benchmarks/rom_ecsw_training.py``
(``--basis patch+d+nl``, r = 36), without hyper-reduction (every element at weight 1):

* ``full`` / ``galerkin``: the full model (``FullRuntime``, the reference's protocol) and the
  Galerkin runtime stepped through the ramp; per step the Newton iterations, the contact rounds
  and the mismatch of the step's reaction with the reaction of the contact frozen at its end
  (``contact_mismatch``: above 1 % the rounds stopped short); at the end of the ramp the probe
  force, the touching triangles and the penetration, and the field error against the reference;
* ``elastic``: the same on the elastic law (no QLV history), with the reduced equilibrium also
  solved here in numpy (Newton with the contact frozen and re-frozen at every converged iterate
  until the reaction of the frozen contact equals the re-frozen one to 1e-4): from the ramp's
  previous record (``numpy``) and from the projection ``V V^T u`` of the full elastic end state
  (``from_projection``); the projected state's reduced residual relative to its contact force.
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


def closest_points(p: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Barycentrics ``(m, 3)`` of the points of the triangles ``A, B, C`` ``(m, 3)`` closest to
    ``p`` (3,) (Ericson, Real-Time Collision Detection, 5.1.5, vectorised)."""
    ab, ac, ap = B - A, C - A, p - A
    d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
    bp = p - B
    d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
    cp = p - C
    d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
    va, vb, vc_ = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    bary = np.zeros((A.shape[0], 3))
    done = np.zeros(A.shape[0], dtype=bool)

    def put(mask, u, v, w):
        m = mask & ~done
        bary[m, 0], bary[m, 1], bary[m, 2] = u[m], v[m], w[m]
        done[m] = True

    one, zero = np.ones(A.shape[0]), np.zeros(A.shape[0])
    with np.errstate(divide="ignore", invalid="ignore"):
        put((d1 <= 0) & (d2 <= 0), one, zero, zero)
        put((d3 >= 0) & (d4 <= d3), zero, one, zero)
        put((d6 >= 0) & (d5 <= d6), zero, zero, one)
        t = d1 / (d1 - d3)
        put((vc_ <= 0) & (d1 >= 0) & (d3 <= 0), 1 - t, t, zero)
        t = d2 / (d2 - d6)
        put((vb <= 0) & (d2 >= 0) & (d6 <= 0), 1 - t, zero, t)
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        put((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), zero, 1 - t, t)
        den = va + vb + vc_
        put(np.ones(A.shape[0], dtype=bool), va / den, vb / den, vc_ / den)
    return bary


class FrozenContact:
    """The triangle penalty law of ``viscera`` (crates/viscera-core/src/contact) for a sphere whose
    centre is outside the surface, frozen at the node positions ``x`` ``(n, 3)``: per touching
    triangle its nodes, barycentrics, normal, offset and weight g^2 / sum g^2."""

    def __init__(self, faces: np.ndarray, x: np.ndarray, centre: np.ndarray, radius: float, k: float) -> None:
        A, B, C = x[faces[:, 0]], x[faces[:, 1]], x[faces[:, 2]]
        bary = closest_points(centre, A, B, C)
        c = bary[:, :1] * A + bary[:, 1:2] * B + bary[:, 2:] * C
        d = np.linalg.norm(centre - c, axis=1)
        g = radius - d
        on = g > 0
        self.faces, self.bary = faces[on], bary[on]
        self.normal = (centre - c[on]) / d[on, None]
        # g(x) = R - n . (p - c(x)) = (R - n . p) + n . sum_i b_i x_i
        self.offset = radius - self.normal @ centre
        g = g[on]
        self.weight = g * g / max((g * g).sum(), 1e-300)
        self.k = k

    def gaps(self, x: np.ndarray) -> np.ndarray:
        """Frozen gaps g_T(x) [m]."""
        c = np.einsum("tj,tjk->tk", self.bary, x[self.faces])
        return self.offset + (self.normal * c).sum(1)

    def reaction(self, x: np.ndarray) -> np.ndarray:
        """The reaction on the probe k sum_T w_T max(0, g_T) n_T [N]."""
        g = np.maximum(self.gaps(x), 0.0)
        return self.k * (self.weight * g) @ self.normal if g.size else np.zeros(3)

    def reduced(self, x: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """V^T f_contact (r,) [N] on the organ and the frozen tangent V^T K_c V (r, r) [N/m]."""
        r = V.shape[1]
        g = self.gaps(x)
        f, K = np.zeros(r), np.zeros((r, r))
        Vn = V.reshape(-1, 3, r)
        for t in np.flatnonzero(g > 0):
            bn = sum(self.bary[t, j] * (self.normal[t] @ Vn[self.faces[t, j]]) for j in range(3))
            f -= self.k * self.weight[t] * g[t] * bn
            K += self.k * self.weight[t] * np.outer(bn, bn)
        return f, K


def reduced_equilibrium(rt, V, X, faces, centre, radius, k, xi0, tol=1e-4, rounds=40):
    """The reduced elastic equilibrium with the sphere, solved in numpy from ``xi0``: Newton on
    V^T (f_int - f_contact) = 0 with the contact frozen, re-frozen at every converged state until the
    frozen reaction and the re-frozen one agree to ``tol`` (the midpoint freeze from the third round
    on, if the plain iteration cycles). Returns (xi, info)."""
    xi = np.array(xi0, dtype=np.float64)
    y = X + (V @ xi).reshape(-1, 3)
    iters, mism = 0, np.inf
    for rnd in range(rounds):
        fc = FrozenContact(faces, y, centre, radius, k)
        def residual(z):
            try:
                fi, Ki = rt.reduced_force(z.tolist())
            except Exception:  # an inverted element: not an admissible iterate
                return None, None
            fcr, Kc = fc.reduced(X + (V @ z).reshape(-1, 3), V)
            return np.asarray(fi) + fcr, np.asarray(Ki) + Kc

        R, J = residual(xi)
        for _ in range(25):
            d = np.linalg.solve(J, -R)
            a = 1.0
            for _ in range(30):  # backtracking on |R|
                R1, J1 = residual(xi + a * d)
                if R1 is not None and np.linalg.norm(R1) <= np.linalg.norm(R):
                    break
                a *= 0.5
            xi, R, J = xi + a * d, R1, J1
            iters += 1
            if a == 1.0 and np.linalg.norm(d) <= 1e-8 * max(np.linalg.norm(xi), 1e-6):
                break
        x = X + (V @ xi).reshape(-1, 3)
        f_step = fc.reaction(x)
        f_end = FrozenContact(faces, x, centre, radius, k).reaction(x)
        mism = np.linalg.norm(f_end - f_step) / max(np.linalg.norm(f_end), np.linalg.norm(f_step), 1e-300)
        if mism <= tol:
            break
        y = x if rnd < 2 else 0.5 * (y + x)
        print(f"    numpy round {rnd}: mismatch {mism:.2e}, {iters} iterations", file=sys.stderr, flush=True)
    x = X + (V @ xi).reshape(-1, 3)
    fc = FrozenContact(faces, x, centre, radius, k)
    return xi, {"rounds": rnd + 1, "iterations": iters, "mismatch": float(mism), "force": fc.reaction(x).tolist(),
                "touching": int((fc.gaps(x) > 0).sum()), "max_gap_m": float(fc.gaps(x).max(initial=0.0))}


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
    ap.add_argument("--no-elastic", action="store_true", help="skip the elastic decomposition")
    ap.add_argument("--out", default="benchmarks/results/rom_contact_decomposition_level-1.json", help="[file] JSON")
    args = ap.parse_args()
    t_start, load0 = time.perf_counter(), os.getloadavg()
    from viscera.realtime import FullRuntime

    problem = OrganProblem.default_liver(args.level)
    design, _ = open_store(problem, args.level, args.model_cache)
    model = problem.model(viscoelastic=True)
    elastic = problem.model()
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
        gal_el = unit_weight_runtime(problem, elastic, V)
        full = FullRuntime(model, rows_s, time_budget_s=args.full_budget_s, contact_rounds=args.full_rounds)
        full_el = FullRuntime(elastic, rows_s, time_budget_s=args.full_budget_s, contact_rounds=args.full_rounds)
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
            if not args.no_elastic:
                e_steps, ue = run_steps(full_el, c, protocol, k, full_el.displacement)
                g_steps, ug = run_steps(gal_el, c, protocol, k, gal_el.displacement)
                centre = c.probe_centre(c.target, protocol.radius_m)
                # numpy reduced equilibrium: continuation over the ramp from rest
                xi = np.zeros(V.shape[1])
                for v in np.arange(1, protocol.n_ramp + 1) / protocol.n_ramp * c.target:
                    xi, info = reduced_equilibrium(gal_el, V, x, faces, c.probe_centre(float(v), protocol.radius_m),
                                                   protocol.radius_m, k, xi)
                u_np = V @ xi
                xi_p = V.T @ ue
                xp, info_p = reduced_equilibrium(gal_el, V, x, faces, centre, protocol.radius_m, k, xi_p)
                # the projected state's reduced residual with its own contact, against its contact force
                xproj = x + (V @ xi_p).reshape(-1, 3)
                fc = FrozenContact(faces, xproj, centre, protocol.radius_m, k)
                fcr, _ = fc.reduced(xproj, V)
                fi, _ = gal_el.reduced_force(xi_p.tolist())
                fe = FrozenContact(faces, x + ue.reshape(-1, 3), centre, protocol.radius_m, k)
                row["elastic"] = {
                    "full": {"steps": e_steps, "touching": int((fe.gaps(x + ue.reshape(-1, 3)) > 0).sum()),
                             "max_gap_m": float(fe.gaps(x + ue.reshape(-1, 3)).max(initial=0.0)),
                             "numpy_force": fe.reaction(x + ue.reshape(-1, 3)).tolist()},
                    "galerkin": {"steps": g_steps, "field_l2": pm.field_l2_error(ug, ue)},
                    "best_field_l2": pm.field_l2_error(V @ xi_p, ue),
                    "numpy": {**info, "field_l2": pm.field_l2_error(u_np, ue),
                              "vs_runtime_l2": pm.field_l2_error(ug, u_np)},
                    "from_projection": {**info_p, "field_l2": pm.field_l2_error(V @ xp, ue),
                                        "vs_numpy_l2": pm.field_l2_error(V @ xp, u_np)},
                    "projection": {"force": fc.reaction(xproj).tolist(), "touching": int((fc.gaps(xproj) > 0).sum()),
                                   "max_gap_m": float(fc.gaps(xproj).max(initial=0.0)),
                                   "residual_over_contact": float(np.linalg.norm(np.asarray(fi) + fcr)
                                                                  / max(np.linalg.norm(fcr), 1e-300))}}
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
            if "elastic" in row:
                e = row["elastic"]
                line += (f"\n  elastic: galerkin {100 * e['galerkin']['field_l2']:.1f} % numpy "
                         f"{100 * e['numpy']['field_l2']:.1f} % (rounds {e['numpy']['rounds']}, vs runtime "
                         f"{100 * e['numpy']['vs_runtime_l2']:.1f} %) from projection "
                         f"{100 * e['from_projection']['field_l2']:.1f} % best {100 * e['best_field_l2']:.1f} %; "
                         f"touching full {e['full']['touching']} proj {e['projection']['touching']} numpy "
                         f"{e['numpy']['touching']}; max gap mm full {1e3 * e['full']['max_gap_m']:.3f} proj "
                         f"{1e3 * e['projection']['max_gap_m']:.3f} numpy {1e3 * e['numpy']['max_gap_m']:.3f}; "
                         f"|R_proj|/|f_c| {e['projection']['residual_over_contact']:.2f}; F full "
                         f"{np.round(e['full']['steps'][-1]['probe_force'], 3).tolist()} numpy "
                         f"{np.round(e['numpy']['force'], 3).tolist()} proj "
                         f"{np.round(e['projection']['force'], 3).tolist()}")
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
