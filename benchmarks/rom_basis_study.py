"""Which reduced basis can be right anywhere on the liver's surface: best-approximation errors of
held-out probe pushes in global and local bases, and the hyper-reduced model on the best local one.

    python benchmarks/rom_basis_study.py [--level -1] [--out benchmarks/results/rom_basis_study_level-1.json]
                                         [--no-hyper]

Data (nothing is solved here): the default whole-surface probe design's snapshot store
(``probe_design.default_probe_design``, 48 training + 8 selection pushes at level -1, under
``--model-cache``) and the full-model references of ``benchmarks/rom_anywhere.py``'s 240 test cases
(its case definitions and cache reader, under ``--cache``). Train / selection / test are disjoint:
bases are built from the training pushes (and from static responses, which use no push at all),
every choice (regions R, modes r, margin) is made on the SELECTION cases, and the TEST cases are
reported.

Best approximation: for a held-out field ``u`` (the end of the ramp and every held record) and a
basis ``V`` (orthonormal), the field error ``||u - V V^T u|| / ||u||`` and the probe-point error
``|w(V V^T u) - w(u)| / |w(u)|`` (``w`` the footprint-weighted mean displacement at the case's
position, ``probe_design.patch_weights``). This is the floor of any Galerkin model in that basis.

Candidates (``viscera.rom.local_bases``):

* ``global-pod``: POD of the training snapshots, r = 12..48;
* ``global-pod+green``: POD of the unit-normalised [training snapshots, static responses
  ``K_0^{-1} f_j`` of footprint loads at every free surface node (normal; ``+t`` also tangential)];
* ``local``: the surface split into R regions (k-means on the free surface node positions), each
  region's basis the POD of [the training snapshots of pushes in or within ``margin`` of the
  region, the static responses of its nodes (and, ``+d``, their static derivatives, the
  second-order terms that carry the stiffening)], r per region; the case uses its position's region.

Hyper (``--no-hyper`` skips it): for the chosen local candidate, one hyper-reduced model per region
(``viscera.rom.reductor.reduce`` with ``basis=``, ECSW with tau on the region's training snapshots
with their record times, plus, with ``--ecsw-responses``, the static responses scaled to the
probe's depths as one-record series), stepped through the test cases of that region
(``rom_anywhere.RuntimeModel``, same protocol and contact stiffness as the references; the region
stays fixed during a case), errors by ``probe_metrics.case_errors``.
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

import rom_anywhere as ra  # noqa: E402  (the test cases, reference cache and model stepping)

from viscera.rom import local_bases as lb  # noqa: E402
from viscera.rom import probe_design as pd  # noqa: E402
from viscera.rom import probe_metrics as pm  # noqa: E402
from viscera.rom.patched import DERIVATIVE_AMPLITUDE_M, admissible, pseudo_snapshots  # noqa: E402
from viscera.rom.problem import OrganProblem  # noqa: E402

GLOBAL_R = (12, 16, 24, 32, 48)
GREEN_R = (12, 16, 24, 32, 48, 96)
LOCAL_R = (12, 16, 24, 32)
LOCAL_REGIONS = (4, 8, 16, 32)
MARGINS_M = (0.0, 0.015)
#: what the local bases hold beside the training snapshots (None: snapshots only)
LOCAL_SOURCES = (None, "green", "green+t", "green+d")
#: node-patch bases (candidate d): nearest surface nodes and leading global POD modes
PATCH_NODES = (3, 4, 6, 8)
PATCH_POD = (0, 8)


def open_store(problem: OrganProblem, level: int, cache_dir: str):
    """The default probe design's solved store (the key of ``rom_anywhere.hyper_model``), opened
    without solving anything."""
    design = pd.default_probe_design(level)
    path = ra.design_store_path(problem, design, level, cache_dir)
    if not path.exists():
        raise SystemExit(f"no probe-design store at {path}: run benchmarks/rom_anywhere.py --level {level} first "
                         "(it solves and caches it)")
    return design, pd.probe_store(path, problem, design)


def held_out_fields(problem, cases, records, n_ramp, radius):
    """Per case: the fields to approximate (end of ramp and hold records) and its footprint."""
    out = []
    for c in cases:
        U = np.asarray(records[c.index]["displacements"])
        nodes, w = pd.patch_weights(problem, np.asarray(c.point), radius)
        out.append({"case": c, "U": U[n_ramp - 1:], "nodes": nodes, "w": w})
    return out


def approx_errors(V: np.ndarray, item: dict[str, Any]) -> tuple[float, float]:
    """Worst over the case's records of the field and probe-point best-approximation errors."""
    U = item["U"]
    P = (U @ V) @ V.T
    fe = np.linalg.norm(U - P, axis=1) / np.linalg.norm(U, axis=1)
    wu = np.einsum("k,rkd->rd", item["w"], U.reshape(U.shape[0], -1, 3)[:, item["nodes"]])
    wp = np.einsum("k,rkd->rd", item["w"], P.reshape(P.shape[0], -1, 3)[:, item["nodes"]])
    pe = np.linalg.norm(wp - wu, axis=1) / np.linalg.norm(wu, axis=1)
    return float(fe.max()), float(pe.max())


def score(items, basis_of) -> dict[str, Any]:
    """Median / worst field and probe-point errors of ``items`` with ``basis_of(case) -> V``."""
    fe, pe = zip(*(approx_errors(basis_of(it["case"]), it) for it in items))
    fe, pe = np.array(fe), np.array(pe)
    return {"field_median": float(np.median(fe)), "field_worst": float(fe.max()),
            "probe_median": float(np.median(pe)), "probe_worst": float(pe.max()), "n": len(items),
            "field": fe.tolist(), "probe": pe.tolist()}


def patch_basis(point, m_nodes, q, deriv, x, surf, Gt, D, pod, constrained) -> np.ndarray:
    """The node-patch basis at ``point`` (candidate (d) in ``main``; ``local_bases.patch_basis``)
    with the ``q`` leading global POD modes."""
    P = None
    if q:
        P = pod.modes(q).copy()
        P[constrained] = 0.0
    return lb.patch_basis(point, m_nodes, x, surf, Gt, D if deriv else None, P, constrained)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--level", type=int, default=-1, help="[integer] liver phantom level (default -1)")
    ap.add_argument("--n-positions", type=int, default=40, help="[count] test positions (rom_anywhere's, default 40)")
    ap.add_argument("--seed", type=int, default=20260, help="[integer] seed of the test positions (rom_anywhere's)")
    ap.add_argument("--cache", default="benchmarks/results/cache/rom_anywhere",
                    help="[folder] rom_anywhere's reference cache")
    ap.add_argument("--model-cache", default="results/cache", help="[folder] cache of the probe-design store")
    ap.add_argument("--out", default=None,
                    help="[file] JSON (default benchmarks/results/rom_basis_study_level<L>[_hyper_<kind>].json)")
    ap.add_argument("--hyper-only", action="store_true",
                    help="skip the basis study; build and step the hyper-reduced models of --hyper-kind")
    ap.add_argument("--hyper-kind", choices=("local", "patch"), default="local",
                    help="region bases (k-means) or node-patch bases")
    ap.add_argument("--hyper-source", default="green", choices=("none", "green", "green+t", "green+d", "green+t+d"),
                    help="what the region bases hold beside the snapshots (local)")
    ap.add_argument("--hyper-margin-mm", type=float, default=15.0, help="[mm] region margin (local)")
    ap.add_argument("--patch-nodes", type=int, default=6, help="[count] nearest surface nodes (patch)")
    ap.add_argument("--patch-pod", type=int, default=8, help="[count] global POD modes (patch)")
    ap.add_argument("--patch-deriv", action="store_true", help="add the static derivatives (patch)")
    ap.add_argument("--max-positions", type=int, default=None,
                    help="[count] step only the first test positions (patch; default all)")
    ap.add_argument("--patch-train-radius-mm", type=float, default=30.0,
                    help="[mm] training pushes within this distance train the patch's ECSW weights")
    ap.add_argument("--hyper-tau", type=float, default=1e-2, help="[relative] ECSW tolerance (default 1e-2)")
    ap.add_argument("--hyper-r", type=int, default=32, help="[count] modes per region (local)")
    ap.add_argument("--hyper-regions", type=int, default=16, help="[count] regions (local)")
    ap.add_argument("--ecsw-responses", action="store_true",
                    help="add second-order static states of the region's responses to its ECSW training (local; "
                         "the patch models always have them)")
    args = ap.parse_args()
    t_start = time.perf_counter()
    load0 = os.getloadavg()

    problem = OrganProblem.default_liver(args.level)
    design, store = open_store(problem, args.level, args.model_cache)
    from viscera.realtime import FullRuntime

    model = problem.model(viscoelastic=True)
    k = FullRuntime(model, np.unique(problem.boundary_faces())).default_contact_stiffness
    protocol = pd.ProbeProtocol(stiffness_n_m=k, max_hold_step_s=ra.HOLD_STEP_S)
    exclude = np.array([c.point for c in pd.design_probe_cases(problem, design)])
    test = ra.test_cases(problem, args.n_positions, args.seed, exclude)
    refs = ra.references(problem, test, protocol, Path(args.cache), "serial", 1)
    missing = [c.index for c in test if c.index not in refs]
    if missing:
        raise SystemExit(f"{len(missing)} test references are not cached in {args.cache}: run "
                         f"benchmarks/rom_anywhere.py --level {args.level} first")
    done = set(store.completed())
    all_cases = [c for c in pd.store_cases(store) if c.index in done]
    train = [c for c in all_cases if c.role == "train"]
    select = [c for c in all_cases if c.role == "select"]
    sel_refs = {c.index: {"displacements": np.asarray(store.case(c.index).displacements),
                          "probe_force": np.asarray(store.case(c.index).stats["probe_force_n"]),
                          "probe_displacement": np.asarray(store.case(c.index).stats["probe_displacement_m"])}
                for c in select}
    Q = np.vstack([store.case(c.index).displacements for c in train])
    T = np.concatenate([np.asarray(store.case(c.index).stats["times_s"], dtype=np.float64) for c in train])
    QP = np.vstack([np.repeat(np.asarray(c.point)[None], store.case(c.index).displacements.shape[0], axis=0)
                    for c in train])
    n_ramp, radius = design.protocol.n_ramp, design.protocol.radius_m
    sel_items = held_out_fields(problem, select, sel_refs, n_ramp, radius)
    test_items = held_out_fields(problem, test, refs, n_ramp, radius)
    constrained = np.asarray(model.constrained, dtype=bool).reshape(-1)
    x = problem.mesh.points
    print(f"{len(train)} training pushes ({Q.shape[0]} snapshots), {len(select)} selection and {len(test)} test "
          "cases", file=sys.stderr, flush=True)

    # static responses of footprint loads at every free surface node (one LU, back-solves)
    t0 = time.perf_counter()
    sr = lb.StaticResponses(problem, problem.model())
    surf = problem.surface_nodes()
    Gt_all, own_t = sr.footprint_responses(surf, radius, tangential=True)
    Gn, own_n = Gt_all[:, ::3], own_t[::3]  # the first of each node's three: the inward normal
    t_green = time.perf_counter() - t0
    t0 = time.perf_counter()
    D = np.column_stack([sr.static_derivative(Gn[:, j], DERIVATIVE_AMPLITUDE_M) for j in range(Gn.shape[1])])
    t_deriv = time.perf_counter() - t0
    print(f"static responses: {Gn.shape[1]} normal, {Gt_all.shape[1]} with tangential in {t_green:.1f} s; "
          f"{D.shape[1]} static derivatives in {t_deriv:.1f} s", file=sys.stderr, flush=True)
    pts_n, pts_t = x[own_n], x[own_t]
    # the derivatives' amplitude relative to their responses: unit-normalised in the POD anyway
    sources = {"green": (Gn, pts_n), "green+t": (Gt_all, pts_t),
               "green+d": (np.hstack([Gn, D]), np.vstack([pts_n, pts_n])),
               "green+t+d": (np.hstack([Gt_all, D]), np.vstack([pts_t, pts_n]))}

    rows: list[dict[str, Any]] = []
    if args.hyper_only:
        return run_hyper(args, problem, model, sources, Q, T, QP, test, refs, protocol, k, constrained, x, surf,
                         Gt_all, D, pod=_pod(Q))

    def add(name: str, params: dict[str, Any], basis_of, extra: dict[str, Any] | None = None) -> None:
        s, t = score(sel_items, basis_of), score(test_items, basis_of)
        rows.append({"candidate": name, **params, "select": s, "test": t, **(extra or {})})
        print(f"{name:22s} {json.dumps(params):48s} select field {100 * s['field_median']:5.1f} / "
              f"{100 * s['field_worst']:5.1f} %  probe {100 * s['probe_median']:5.1f} / {100 * s['probe_worst']:5.1f} %"
              f"  | test field {100 * t['field_median']:5.1f} / {100 * t['field_worst']:5.1f} %  probe "
              f"{100 * t['probe_median']:5.1f} / {100 * t['probe_worst']:5.1f} %", flush=True)

    pod = _pod(Q)
    # (d) node-patch bases: per case, the static responses (normal, tangential) and static
    # derivatives of the m free surface nodes nearest to the probe position, plus the q leading global
    # POD modes (the organ's overall bending), orthonormalised: the limit of the local bases when
    # every surface node has its own region (chosen online by the nearest node)
    for m_nodes in PATCH_NODES:
        for q in PATCH_POD:
            for deriv in (False, True):
                r_p = 3 * m_nodes + (m_nodes if deriv else 0) + q
                if r_p > 40:
                    continue
                add("patch" + ("+d" if deriv else ""), {"m_nodes": m_nodes, "pod": q, "r": r_p},
                    lambda c, m_nodes=m_nodes, q=q, deriv=deriv: patch_basis(
                        np.asarray(c.point), m_nodes, q, deriv, x, surf, Gt_all, D, pod, constrained))

    # (a) global POD of the training snapshots
    for r in GLOBAL_R:
        V = pod.modes(r).copy()
        V[constrained] = 0.0
        V, _ = np.linalg.qr(V)
        add("global-pod", {"r": r}, lambda c, V=V: V)
    # (b) global POD of snapshots + static responses
    for src in ("green", "green+d"):
        G, _ = sources[src]
        Vg, _ = lb.pod_columns(np.hstack([Q.T, G]), max(GREEN_R), constrained=constrained, randomized=True)
        for r in GREEN_R:
            add(f"global-pod+{src}", {"r": r}, lambda c, V=Vg[:, :r]: V)
    # (c, d) local bases
    part_nodes = surf  # every free surface node: the test positions lie on eligible triangles
    for R in LOCAL_REGIONS:
        part = lb.SurfacePartition.kmeans(x, part_nodes, R, seed=0)
        for margin in MARGINS_M:
            for src in LOCAL_SOURCES:
                G, GP = sources[src] if src else (None, None)
                loc = lb.local_bases(part, x, max(LOCAL_R), snapshots=Q, snapshot_points=QP, responses=G,
                                     response_points=GP, margin_m=margin, constrained=constrained,
                                     randomized=True)
                for r in LOCAL_R:
                    add(f"local+{src}" if src else "local-pod", {"R": R, "r": r, "margin_mm": 1e3 * margin},
                        lambda c, loc=loc, r=r: loc.basis_for(np.asarray(c.point))[1][:, :r],
                        {"snapshots_per_region": loc.n_snapshots, "responses_per_region": loc.n_responses})

    # choices on the selection set: the smallest median field error with r <= 32 (worst as tie-break)
    def choose(prefix: str) -> dict[str, Any]:
        cand = [row for row in rows if row["candidate"].startswith(prefix) and row["r"] <= 32]
        return min(cand, key=lambda row: (round(row["select"]["field_median"], 4), row["select"]["field_worst"]))

    chosen = {"local": choose("local"), "patch": choose("patch")}
    for kind, row in chosen.items():
        params = {k_: v for k_, v in row.items() if k_ not in ("select", "test", "snapshots_per_region",
                                                               "responses_per_region")}
        print(f"chosen on the selection set ({kind}): {json.dumps(params)}", flush=True)
    doc = {"benchmark": "rom_basis_study", "level": args.level, "n_nodes": problem.mesh.n_nodes,
           "n_surface_nodes": int(surf.size), "n_train_pushes": len(train), "n_snapshots": int(Q.shape[0]),
           "n_select": len(select), "n_test": len(test), "test_seed": args.seed, "design": design.to_dict(),
           "records": "end of the ramp and every held record; per case the worst record",
           "static_responses": {"normal": int(Gn.shape[1]), "with_tangential": int(Gt_all.shape[1]),
                                "seconds": t_green, "derivatives_seconds": t_deriv,
                                "derivative_amplitude_m": DERIVATIVE_AMPLITUDE_M},
           "rows": rows,
           "chosen": {kind: {k_: v for k_, v in row.items() if k_ not in ("select", "test")}
                      for kind, row in chosen.items()},
           "seconds": time.perf_counter() - t_start, "load_average_start": load0,
           "load_average_end": os.getloadavg(), "cpu_count": os.cpu_count()}
    out = Path(args.out or f"benchmarks/results/rom_basis_study_level{args.level}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(ra.vc_json(doc), indent=1))
    print(f"wrote {out}", file=sys.stderr)
    return 0


def _pod(Q: np.ndarray):
    """POD of the training snapshots (``viscera.rom.pod.method_of_snapshots``)."""
    from viscera.rom.pod import method_of_snapshots

    return method_of_snapshots(Q.T)


def run_hyper(args, problem, model, sources, Q, T, QP, test, refs, protocol, k, constrained, x, surf, Gt, D, pod):
    """The hyper-reduced models of ``--hyper-kind`` (module docstring), JSON to ``--out``."""
    t0 = time.perf_counter()
    groups = []
    if args.hyper_kind == "local":
        R, r, margin = args.hyper_regions, args.hyper_r, args.hyper_margin_mm * 1e-3
        src = None if args.hyper_source == "none" else args.hyper_source
        G, GP = sources[src] if src else (None, None)
        part = lb.SurfacePartition.kmeans(x, surf, R, seed=0)
        loc = lb.local_bases(part, x, r, snapshots=Q, snapshot_points=QP, responses=G, response_points=GP,
                             margin_m=margin, constrained=constrained)
        for j in range(R):
            cases = [c for c in test if part.region_of(np.asarray(c.point)) == j]
            sel = part.near(j, QP, x, margin)
            Qj, Tj = Q[sel], T[sel]
            if args.ecsw_responses:
                near_nodes = np.flatnonzero(part.near(j, x[surf], x, margin))
                P = pseudo_snapshots(Gt[:, ::3][:, near_nodes], D[:, near_nodes])
                Qj, Tj = np.vstack([Qj, P]), np.concatenate([Tj, np.full(P.shape[0], protocol.ramp_s)])
            if cases:
                groups.append({"label": f"region {j}", "basis": loc.bases[j], "cases": cases, "Q": Qj, "T": Tj})
        params = {"R": R, "r": r, "margin_mm": args.hyper_margin_mm, "source": args.hyper_source}
    else:
        m_nodes, q, deriv = args.patch_nodes, args.patch_pod, args.patch_deriv
        positions: dict[tuple, list] = {}
        for c in test:
            positions.setdefault(c.point, []).append(c)
        for point, cases in list(positions.items())[:args.max_positions]:
            p = np.asarray(point)
            V = patch_basis(p, m_nodes, q, deriv, x, surf, Gt, D, pod, constrained)
            near = np.argsort(np.linalg.norm(x[surf] - p, axis=1))[:m_nodes]
            sel = np.linalg.norm(QP - p, axis=1) <= args.patch_train_radius_mm * 1e-3
            P = pseudo_snapshots(Gt[:, ::3][:, near], D[:, near] if deriv else None)
            Qj, Tj = admissible(model, V, np.vstack([Q[sel], P]),
                                np.concatenate([T[sel], np.full(P.shape[0], protocol.ramp_s)]))
            groups.append({"label": f"node {int(surf[near[0]])}", "basis": V, "cases": cases, "Q": Qj, "T": Tj})
        params = {"m_nodes": m_nodes, "pod": q, "deriv": deriv, "r": int(groups[0]["basis"].shape[1]),
                  "train_radius_mm": args.patch_train_radius_mm}
    print(f"hyper ({args.hyper_kind}, {json.dumps(params)}): {len(groups)} reduced models", file=sys.stderr, flush=True)
    res = hyper_study(problem, model, groups, test, refs, protocol, k, args.hyper_tau)
    doc = {"benchmark": "rom_basis_study (hyper)", "level": args.level, "kind": args.hyper_kind, **params,
           "ecsw_responses": bool(args.ecsw_responses), "tau": args.hyper_tau, **res,
           "seconds": time.perf_counter() - t0, "load_average_end": os.getloadavg(), "cpu_count": os.cpu_count()}
    out = Path(args.out or f"benchmarks/results/rom_basis_study_level{args.level}_hyper_{args.hyper_kind}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(ra.vc_json(doc), indent=1))
    print(f"wrote {out}", file=sys.stderr)
    return 0


def hyper_study(problem, model, groups, test, refs, protocol, k, tau) -> dict[str, Any]:
    """One hyper-reduced model per group (a basis, its ECSW training snapshots and record times, its
    test cases), each stepped through its cases with the group fixed (module docstring)."""
    from viscera.progress import progress
    from viscera.rom.reductor import reduce

    faces = problem.boundary_faces()
    rows, infos, steps = [], [], []
    with progress(len(groups), "hyper-reduced models", "model") as bar:
        for g in groups:
            info: dict[str, Any] = {"label": g["label"], "cases": len(g["cases"]), "snapshots": int(g["Q"].shape[0])}
            t0 = time.perf_counter()
            try:
                red = reduce(model, g["Q"], basis=g["basis"], times=g["T"], tau=tau, progress=False)
            except Exception as e:  # a group that does not reduce is a result, not a crash
                info["failed"] = f"{type(e).__name__}: {e}"
                infos.append(info)
                bar.update(1)
                continue
            info.update({"reduce_s": time.perf_counter() - t0, "n_modes": red.n_modes,
                         "elements": int(red.elements.size), "nodes": int(red.nodes.size)})
            rt = red.runtime(model, np.unique(faces), faces, problem.fixed)
            m = ra.RuntimeModel("hyper-local", rt, problem, "")
            for c in g["cases"]:
                try:
                    out, dts = m.run(c, protocol, k)
                    err = pm.case_errors(c.control, protocol.n_ramp, out, refs[c.index])
                    steps += dts
                except Exception as e:
                    err = {"failed": f"{type(e).__name__}: {e}"}
                rows.append({"case": c.index, "group": g["label"], "control": c.control, "target": c.target,
                             "hold_s": c.hold_s, **err})
            infos.append(info)
            bar.update(1)
    load_label = {c.index: c.label().replace(f" held {ra.HOLD_S:.3g} s", "") for c in test}
    summ = {}
    for metric in ("field_l2", "probe", "curve_max", "ratio_max"):
        vals = [row.get(metric, np.nan) for row in rows]
        summ[metric] = {"by_load": pm.summarise(vals, [load_label[row["case"]] for row in rows]),
                        "by_control": pm.summarise(vals, [row["control"] for row in rows])}
    med = float(np.median(steps)) if steps else float("nan")
    f = summ["field_l2"]["by_load"]["all"]
    p = summ["probe"]["by_control"]
    print(f"hyper: {len(rows)} cases, field L2 {100 * f['median']:.1f} / {100 * f['worst']:.1f} %, depth force "
          f"{100 * p['depth']['median']:.1f} / {100 * p['depth']['worst']:.1f} %, force probe point "
          f"{100 * p['force']['median']:.1f} / {100 * p['force']['worst']:.1f} %, step {1e3 * med:.1f} ms", flush=True)
    for lab, v in summ["field_l2"]["by_load"].items():
        pr = summ["probe"]["by_load"][lab]
        print(f"  {lab:24s} n {v['n']:3d}  field {100 * v['median']:6.1f} / {100 * v['worst']:6.1f} %  probe "
              f"{100 * pr['median']:6.1f} / {100 * pr['worst']:6.1f} %", flush=True)
    return {"groups": infos, "rows": rows, "summary": summ, "step_median_s": med,
            "failed": sum("failed" in row for row in rows), "timing": "one hyper ReducedRuntime.step from Python"}


if __name__ == "__main__":
    sys.exit(main())
