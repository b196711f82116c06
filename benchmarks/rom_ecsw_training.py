"""Where the node-patch hyper model loses against its basis: best approximation, Galerkin without
hyper-reduction, and ECSW on two kinds of training states, per test position.

    python benchmarks/rom_ecsw_training.py [--level -1] [--positions 10] [--out FILE]

For each of the first ``--positions`` test positions of ``benchmarks/rom_anywhere.py`` (its cases,
references and protocol; references read from ``--cache``) and the node-patch basis at that position
(``local_bases.patch_basis``: ``--patch-nodes`` nearest free surface nodes, three footprint
responses and one static derivative each, r = 4 m, as in ``benchmarks/rom_basis_study.py``):

* ``best``: the best approximation ``V V^T u`` of the reference field at the end of the ramp (field
  error) and its probe-point error (force-controlled cases; a depth case's force has no projection);
* ``galerkin``: the Galerkin model without hyper-reduction, the hyper runtime with every element and
  node at weight 1 (``patch_training.unit_weight_runtime``: reduced force ``V^T f_int`` to round-off);
* ``ecsw-pushes+pseudo``: ECSW (tau) on today's states, the training pushes within 30 mm plus the
  second-order pseudo-states of the patch's nodes, inadmissible series dropped (``patched.build_patched``);
* ``ecsw-reduced``: ECSW (tau) on the recorded equilibria of the Galerkin model itself pushed at the
  patch's nodes (``patch_training.reduced_training_states``, ``--train-depth-mm``, ``--train-force-n``);
* ``ecsw-reduced+pseudo``: both sets;
* ``ecsw-nl+pushes+pseudo`` (``--basis patch+d+nl``): the full model's pushes at the patch nodes
  that enrich the basis, with today's states.

``--basis`` measures a remedy of the Galerkin model's error (docs/local-bases.md): the basis
enriched by higher-amplitude static derivatives or by the full model's nonlinear push states.

Every model is stepped through the position's 6 cases (``rom_anywhere.RuntimeModel``, the same
protocol, contact stiffness and references as ``rom_anywhere``); errors by ``probe_metrics.case_errors``.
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

from viscera.rom import local_bases as lb  # noqa: E402
from viscera.rom import probe_design as pd  # noqa: E402
from viscera.rom import probe_metrics as pm  # noqa: E402
from viscera.rom.patch_training import (ForcePushes, ReducedPushes, extend_basis, force_push_case,  # noqa: E402
                                        full_push_states, reduced_training_states, unit_weight_runtime)
from viscera.rom.patched import DERIVATIVE_AMPLITUDE_M, admissible, pseudo_snapshots  # noqa: E402
from viscera.rom.problem import OrganProblem  # noqa: E402

BASES = ("patch+d", "patch+d+d10", "patch+d+nl", "patch+d+nl+depth")
MODELS = ("best", "galerkin", "ecsw-pushes+pseudo", "ecsw-reduced", "ecsw-reduced+pseudo", "ecsw-nl+pushes+pseudo")


def enriched_basis(kind, problem, protocol, near, G, V, sr, constrained) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``V`` with, per patch node, its normal response's static derivative at a 10 mm amplitude
    (``+d10``) or the full model's displacements at 0.48 and 1.2 N of a force-controlled push at the
    node (``+nl``: two records of one full solve per node; ``+nl+depth``: also at 4.8 and 12 mm of
    a sphere pushed to 12 mm at the node), unit-normalised and orthonormalised
    after ``V`` (its span is kept); with the full pushes' record series and times (``+nl``; empty
    otherwise), the ECSW training states of ``ecsw-nl+pushes+pseudo``."""
    cols, QS, TS = [], [], []
    if kind == "patch+d+d10":
        cols = [sr.static_derivative(G[:, 3 * j], 0.010) for j in range(near.size)]
    else:
        # the full pushes and the basis extension are the patched build's own (patch_training)
        force = ForcePushes(1.2, (0.4, 1.0))
        for a in near:
            A, U, times = full_push_states(problem, int(a), force, protocol)
            cols += list(A.T)
            QS.append(U)
            TS.append(times)
            if kind == "patch+d+nl+depth":
                case = pd.ProbeCase(0, int(a), tuple(problem.mesh.points[a]),
                                    tuple(force_push_case(problem, int(a), 1.0).normal), "depth", 0.012, 0.0, "train")
                sol = pd.solve_probe_case(problem, case, protocol)
                cols += [sol["displacements"][1], sol["displacements"][-1]]  # the 4.8 and 12 mm records
                QS.append(sol["displacements"])
                TS.append(sol["times"])
    W = extend_basis(V, np.column_stack(cols), constrained)
    n3 = V.shape[0]
    return (W, np.vstack(QS) if QS else np.zeros((0, n3)), np.concatenate(TS) if TS else np.zeros(0))


def model_name(name: str, tau: float, taus: list[float]) -> str:
    """The label of an ECSW model: ``name``, with ``@tau`` when several tolerances are run."""
    return name if len(taus) == 1 else f"{name}@{tau:g}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--level", type=int, default=-1, help="[integer] liver phantom level (default -1)")
    ap.add_argument("--positions", type=int, default=10, help="[count] first test positions studied (default 10)")
    ap.add_argument("--first-position", type=int, default=0, help="[index] first test position studied (default 0)")
    ap.add_argument("--n-positions", type=int, default=40, help="[count] rom_anywhere's test positions (default 40)")
    ap.add_argument("--seed", type=int, default=20260, help="[integer] rom_anywhere's test seed")
    ap.add_argument("--cache", default="benchmarks/results/cache/rom_anywhere", help="[folder] reference cache")
    ap.add_argument("--model-cache", default="results/cache", help="[folder] probe-design store cache")
    ap.add_argument("--patch-nodes", type=int, default=6, help="[count] nearest surface nodes (default 6)")
    ap.add_argument("--tau", type=float, nargs="+", default=[1e-2],
                    help="[relative] ECSW tolerances (default 1e-2; several: one model per tolerance, named @tau)")
    ap.add_argument("--train-radius-mm", type=float, default=30.0, help="[mm] training pushes for ECSW today")
    ap.add_argument("--train-depth-mm", type=float, nargs="*", default=[12.0],
                    help="[mm] depths of the reduced training pushes (default 12)")
    ap.add_argument("--train-force-n", type=float, nargs="*", default=[1.2],
                    help="[N] forces of the reduced training pushes (default 1.2)")
    ap.add_argument("--train-hold-s", type=float, default=0.0, help="[s] hold of the centre node's pushes")
    ap.add_argument("--train-nodes", type=int, default=None, help="[count] patch nodes pushed (default all)")
    ap.add_argument("--basis", default="patch+d", choices=BASES,
                    help="patch+d: today's node-patch basis; +d10: also each node's static derivative at a 10 mm "
                         "amplitude; +nl: also the full model's states of a 1.2 N push at each patch node (0.48 and "
                         "1.2 N records; full solves, the remedy measurement); +nl+depth: also those of a 12 mm "
                         "sphere push (4.8 and 12 mm records)")
    ap.add_argument("--models", nargs="*", default=list(MODELS), choices=MODELS, help="models to run")
    ap.add_argument("--out", default=None,
                    help="[file] JSON (default benchmarks/results/rom_ecsw_training_level<L>.json)")
    args = ap.parse_args()
    t_start, load0 = time.perf_counter(), os.getloadavg()

    problem = OrganProblem.default_liver(args.level)
    design, store = open_store(problem, args.level, args.model_cache)
    from viscera.rom.reductor import reduce

    model = problem.model(viscoelastic=True)
    k = pd.probe_stiffness(problem, pd.ProbeProtocol())  # the full model's default, as the references use
    protocol = pd.ProbeProtocol(stiffness_n_m=k, max_hold_step_s=ra.HOLD_STEP_S)
    exclude = np.array([c.point for c in pd.design_probe_cases(problem, design)])
    test = ra.test_cases(problem, args.n_positions, args.seed, exclude)
    positions: dict[tuple, list] = {}
    for c in test:
        positions.setdefault(c.point, []).append(c)
    chosen = list(positions.items())[args.first_position:args.first_position + args.positions]
    cases = [c for _, cs in chosen for c in cs]
    refs = ra.references(problem, cases, protocol, Path(args.cache), "serial", 1)
    train = [c for c in pd.store_cases(store) if c.index in set(store.completed()) and c.role == "train"]
    Q = np.vstack([store.case(c.index).displacements for c in train])
    T = np.concatenate([np.asarray(store.case(c.index).stats["times_s"], dtype=np.float64) for c in train])
    QP = np.vstack([np.repeat(np.asarray(c.point)[None], store.case(c.index).displacements.shape[0], axis=0)
                    for c in train])
    x, surf = problem.mesh.points, problem.surface_nodes()
    constrained = np.asarray(model.constrained, dtype=bool).reshape(-1)
    sr = lb.StaticResponses(problem, problem.model())
    pushes = ReducedPushes(depths_m=tuple(1e-3 * d for d in args.train_depth_mm), forces_n=tuple(args.train_force_n),
                           hold_s=args.train_hold_s, n_nodes=args.train_nodes)
    faces = problem.boundary_faces()
    n_ramp = protocol.n_ramp
    rows: list[dict[str, Any]] = []
    groups: list[dict[str, Any]] = []
    for ip, (point, pcases) in enumerate(chosen, start=args.first_position):
        p = np.asarray(point)
        near = surf[np.argsort(np.linalg.norm(x[surf] - p, axis=1), kind="stable")[:args.patch_nodes]]
        G, _ = sr.footprint_responses(near, protocol.radius_m, tangential=True)
        D = np.column_stack([sr.static_derivative(G[:, 3 * j], DERIVATIVE_AMPLITUDE_M) for j in range(near.size)])
        V = lb.patch_basis(p, near.size, x, near, G, D, None, constrained)
        Qn, Tn = np.zeros((0, V.shape[0])), np.zeros(0)
        if args.basis != "patch+d":
            t0 = time.perf_counter()
            V, Qn, Tn = enriched_basis(args.basis, problem, protocol, near, G, V, sr, constrained)
            enrich_s = time.perf_counter() - t0
        info: dict[str, Any] = {"position": ip, "node": int(near[0]), "r": int(V.shape[1])}
        if args.basis != "patch+d":
            info["enrichment_s"] = enrich_s
        t0 = time.perf_counter()
        uw = unit_weight_runtime(problem, model, V)
        info["unit_weight_build_s"] = time.perf_counter() - t0
        runtimes: dict[str, Any] = {"galerkin": uw} if "galerkin" in args.models else {}
        need_red = any(m.startswith("ecsw-reduced") for m in args.models)
        if need_red:
            t0 = time.perf_counter()
            Qr, Tr, rinfo = reduced_training_states(problem, model, V, near, pushes, protocol, k, runtime=uw)
            info["reduced_states"] = {**rinfo, "seconds": time.perf_counter() - t0}
        P = pseudo_snapshots(G[:, ::3], D)
        sel = np.linalg.norm(QP - p, axis=1) <= 1e-3 * args.train_radius_mm
        training = {"ecsw-pushes+pseudo": lambda: admissible(model, V, np.vstack([Q[sel], P]), np.concatenate(
                        [T[sel], np.full(P.shape[0], protocol.ramp_s)])),
                    "ecsw-reduced": lambda: (Qr, Tr),
                    "ecsw-nl+pushes+pseudo": lambda: admissible(model, V, np.vstack([Qn, Q[sel], P]), np.concatenate(
                        [Tn, T[sel], np.full(P.shape[0], protocol.ramp_s)])),
                    "ecsw-reduced+pseudo": lambda: admissible(model, V, np.vstack([Qr, P]), np.concatenate(
                        [Tr, np.full(P.shape[0], protocol.ramp_s)]))}
        for name in args.models:
            if name not in training:
                continue
            Qk, Tk = training[name]()
            for tau in args.tau:
                label = model_name(name, tau, args.tau)
                t0 = time.perf_counter()
                try:
                    red = reduce(model, Qk, basis=V, times=Tk, tau=tau, progress=False)
                except Exception as e:  # a reduction that fails is a result
                    info[label] = {"failed": f"{type(e).__name__}: {e}"}
                    continue
                info[label] = {"snapshots": int(Qk.shape[0]), "elements": int(red.elements.size),
                               "nodes": int(red.nodes.size), "reduce_s": time.perf_counter() - t0}
                runtimes[label] = red.runtime(model, np.unique(faces), faces, problem.fixed)
        for c in pcases:
            ref = refs[c.index]
            base = {"case": c.index, "position": ip, "control": c.control, "target": c.target, "hold_s": c.hold_s}
            if "best" in args.models:
                u = np.asarray(ref["displacements"])[n_ramp - 1]
                up = V @ (V.T @ u)
                e: dict[str, Any] = {"field_l2": pm.field_l2_error(up, u)}
                if c.control == "force":
                    nodes, w = pd.patch_weights(problem, p, protocol.radius_m)
                    e["probe"] = pm.relative_error(w @ up.reshape(-1, 3)[nodes], w @ u.reshape(-1, 3)[nodes])
                rows.append({**base, "model": "best", **e})
            for name, rt in runtimes.items():
                try:
                    out, _ = ra.RuntimeModel(name, rt, problem, "").run(c, protocol, k)
                    e = pm.case_errors(c.control, n_ramp, out, ref)
                except Exception as ex:
                    e = {"failed": f"{type(ex).__name__}: {ex}"}
                rows.append({**base, "model": name, **e})
        groups.append(info)
        here = [r for r in rows if r["position"] == ip and "field_l2" in r]
        line = "  ".join(f"{m} {100 * np.median([r['field_l2'] for r in here if r['model'] == m]):.1f}"
                         for m in dict.fromkeys(r["model"] for r in here))
        print(f"position {ip} (node {info['node']}): field median % {line}", file=sys.stderr, flush=True)

    labels = {c.index: c.label().replace(f" held {ra.HOLD_S:.3g} s", "") for c in cases}
    summary: dict[str, Any] = {}
    names = list(dict.fromkeys(r["model"] for r in rows))
    for name in names:
        rs = [r for r in rows if r["model"] == name]
        summary[name] = {m: pm.summarise([r.get(m, np.nan) for r in rs], [labels[r["case"]] for r in rs])
                         for m in ("field_l2", "probe", "curve_max")}
        summary[name]["failed"] = sum("failed" in r for r in rs)
    order = ["all"] + sorted({labels[c.index] for c in cases}, key=lambda s: (s.split()[0], float(s.split()[1])))
    print("model                       " + " ".join(f"{lab:>16s}" for lab in order))
    for name in names:
        f, pr = summary[name]["field_l2"], summary[name]["probe"]
        print(f"{name:27s} " + " ".join(f"{100 * f[lab]['median']:6.1f}/{100 * pr[lab]['median']:6.1f} %" if lab in f
                                        else f"{'':>16s}" for lab in order) + f"  failed {summary[name]['failed']}")
    doc = {"benchmark": "rom_ecsw_training", "level": args.level, "positions": args.positions,
           "patch_nodes": args.patch_nodes, "basis": args.basis, "tau": args.tau,
           "train_radius_mm": args.train_radius_mm,
           "reduced_pushes": {"depths_m": list(pushes.depths_m), "forces_n": list(pushes.forces_n),
                              "hold_s": pushes.hold_s, "n_nodes": pushes.n_nodes},
           "cells": "field L2 / probe error at the end of the ramp (probe: force for depth control, probe-point "
                    "displacement for force control; best: force cases only)",
           "summary": summary, "groups": groups, "rows": rows, "seconds": time.perf_counter() - t_start,
           "load_average_start": load0, "load_average_end": os.getloadavg(), "cpu_count": os.cpu_count()}
    out = Path(args.out or f"benchmarks/results/rom_ecsw_training_level{args.level}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(ra.vc_json(doc), indent=1))
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
