"""Held-out accuracy and speed of the real-time liver wherever the probe touches it.

    python benchmarks/rom_anywhere.py [--level 0] [--n-positions 40] [--out benchmarks/results/rom_anywhere.json]

Test set: ``--n-positions`` random points on the free surface away from the fixed ends (seed
``--seed``, independent of the training design's seed, each point at least 1 mm from every training
and selection position of the default probe design), each pushed by a 6 mm sphere along the inward
normal to 2, 5 and 10 mm (depth control) and with 0.1, 0.5 and 1 N (force control, the force spread
over the sphere's footprint); at 4 positions the 5 mm and 0.5 N pushes are held 20 s (relaxation at
a held depth, creep under a held force), 8 held cases in all. Protocol: a 0.1 s ramp in 5 records,
then holds recorded at 0.5, 1, 2, 5, 10 and 20 s, stepped in substeps of at most 0.5 s
(``viscera.rom.probe_design.ProbeProtocol``; every model steps the same times).

Reference: the full nonlinear viscoelastic model (same mesh, material, element, supports and
penalty contact; ``probe_design.solve_probe_case``), solved on Dask and cached on disk under
``--cache`` keyed by the problem's identity, the case and the protocol, so a rerun is cheap.

Models, each stepped through the same records and timed in the same run (medians of one call):

* ``paper-linear``: today's default reduced liver (``rom.build.default_reduced_liver``: linear
  Karhunen-Loeve basis, the paper's way) in its native runtime; time = one ``ReducedRuntime.step``
  (reduced solve, contact, force, creep update) with the probe or the patch force;
* ``precomputed-linear``: the initial-tangent linear FE response to a unit patch force at the case's
  position, ``G = K_0^{-1} e`` (precomputed offline, not timed), scaled online by the force; for
  depth control the force is ``d / (c + 1/k)`` (``c`` the probe-point compliance, ``k`` the penalty
  stiffness); viscoelasticity by the scalar QLV recurrence of the material's Prony series; time =
  the online scalar update and probe-point evaluation (not the full field);
* ``hyper``: the hyper-reduced nonlinear viscoelastic model, when this tree has it
  (``viscera.rom.reductor``); skipped with a note otherwise.

Metrics (``viscera.rom.probe_metrics``) per case, summarised as median / worst per region
(top, bottom, side, near-end) and per load; targets: field L2 <= 2 % median and 5 % worst, probe
force or probe-point displacement <= 3 % / 8 %, creep and relaxation <= 3 % at every recorded time.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from viscera.rom import build
from viscera.rom import probe_design as pd
from viscera.rom import probe_metrics as pm
from viscera.rom.error_calibration import calibrate_threshold, selection_readings
from viscera.rom.probe_run import ProbeRecord, case_loads, run_probe_case
from viscera.rom.problem import OrganProblem

DEPTHS_M = (0.002, 0.005, 0.010)
FORCES_N = (0.1, 0.5, 1.0)
HELD_DEPTH_M, HELD_FORCE_N, HELD_POSITIONS, HOLD_S = 0.005, 0.5, 4, 20.0
#: substeps of the holds [s] (ProbeProtocol.max_hold_step_s: the creep ratio to about 0.3 %)
HOLD_STEP_S = 0.5
TARGETS = {"field_l2": (0.02, 0.05), "probe": (0.03, 0.08), "curve_max": (0.03, 0.03)}


# ----------------------------------------------------------------------------------------------
# cases and reference


def test_cases(problem: OrganProblem, n_positions: int, seed: int, exclude: np.ndarray) -> list[pd.ProbeCase]:
    """The held-out cases (module docstring)."""
    P, N, nearest = pd.test_positions(problem, n_positions, seed, exclude=exclude)
    held = set(np.random.default_rng(seed + 1).choice(n_positions, size=min(HELD_POSITIONS, n_positions),
                                                      replace=False).tolist())
    cases = []
    for i in range(n_positions):
        for control, targets, held_target in (("depth", DEPTHS_M, HELD_DEPTH_M), ("force", FORCES_N, HELD_FORCE_N)):
            for t in targets:
                hold = HOLD_S if (i in held and t == held_target) else 0.0
                cases.append(pd.ProbeCase(len(cases), int(nearest[i]), tuple(P[i]), tuple(N[i]), control, t, hold,
                                          "test"))
    return cases


def case_key(problem: OrganProblem, case: pd.ProbeCase, protocol: pd.ProbeProtocol) -> str:
    """Cache key of a reference solution: problem identity + case (without index and role) + protocol
    (with the full model's contact and its rounds for a depth-controlled case, so references of an
    older contact are not reused; a force-controlled push has no contact, its key leaves it out)."""
    fp = problem.fingerprint()
    ident = {k: fp[k] for k in ("mesh_sha256", "material", "fixed_sha256", "element")}
    c = case.to_dict()
    for k in ("index", "role"):
        c.pop(k)
    prot = protocol.to_dict()
    if case.hold_s == 0 or prot["max_hold_step_s"] is None:
        prot.pop("max_hold_step_s")  # no effect on a case without a hold
    if case.control == "force":
        prot.pop("contact")
    else:  # references solved before the rounds ran to consistency are not reused
        prot["reference_contact_rounds"] = pd.REFERENCE_CONTACT_ROUNDS
    text = json.dumps({"problem": ident, "case": c, "protocol": prot}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def _reference_task(item: tuple) -> dict[str, Any]:
    """Dask task: the full-model solution of one case, written to the cache as .npz (atomically)."""
    problem, case, protocol, path = item
    out = pd.solve_probe_case(problem, case, protocol)
    tmp = f"{path}.{os.getpid()}.partial.npz"
    np.savez(tmp, times=out["times"], displacements=out["displacements"], probe_force=out["probe_force"],
             probe_displacement=out["probe_displacement"], seconds=out["stats"]["seconds"])
    os.replace(tmp, path)
    return out["stats"]


def references(problem, cases, protocol, cache: Path, scheduler, n_workers) -> dict[int, dict[str, np.ndarray]]:
    """Reference solutions of ``cases``: from the cache, the missing ones solved on Dask."""
    from viscera.rom.train import map_tasks

    cache.mkdir(parents=True, exist_ok=True)
    paths = {c.index: cache / f"{case_key(problem, c, protocol)}.npz" for c in cases}
    todo = [(problem, c, protocol, str(paths[c.index])) for c in cases if not paths[c.index].exists()]
    print(f"reference: {len(cases) - len(todo)} of {len(cases)} cases cached in {cache}, {len(todo)} to solve",
          file=sys.stderr, flush=True)
    if todo:
        if scheduler is None:
            from dask.system import CPU_COUNT

            n_workers = min(int(n_workers or CPU_COUNT), len(todo))
        _, failures = map_tasks(_reference_task, todo, scheduler=scheduler, n_workers=n_workers,
                                desc="reference (full model)", unit="case")
        for i, reason in failures.items():
            print(f"reference: case {todo[i][1].index} ({todo[i][1].label()}) failed: {reason}", file=sys.stderr)
    out = {}
    for i, p in paths.items():
        if p.exists():
            with np.load(p) as z:
                out[i] = {k: z[k] for k in z.files}
    return out


# ----------------------------------------------------------------------------------------------
# models


class RuntimeModel:
    """A native online model with the ``ReducedRuntime`` step API (probe or surface force, ``dt``;
    ``displacement(state)``), stepped through a case's records. Steps that report
    ``error_estimate`` / ``error_flag`` have them recorded at every record."""

    def __init__(self, name: str, runtime: Any, problem: OrganProblem, timing: str) -> None:
        self.name, self.rt, self.problem, self.timing = name, runtime, problem, timing
        self.rows = np.asarray(runtime.surface_nodes, dtype=np.int64)
        self.pos = {int(a): i for i, a in enumerate(self.rows)}
        #: ``--newton-check``: a ``viscera._core.ErrorCheck`` evaluated at every record (not timed
        #: in the step), with ``check_tangents`` the tangents tried ("initial", "state")
        self.check, self.check_tangents, self.check_s = None, ("initial",), []

    def run(self, case: pd.ProbeCase, protocol: pd.ProbeProtocol, k: float) -> tuple[dict[str, np.ndarray], list[float]]:
        NC: list[dict[str, float]] = []

        def check(rec: ProbeRecord) -> None:
            NC.append(self._newton_check(rec.u, case, rec.value, protocol, k))

        res, dts = run_probe_case(self.rt, self.problem, case, protocol, k,
                                  on_record=check if self.check is not None else None)
        if NC:
            for tg in self.check_tangents:
                res[f"newton_{tg}"] = np.array([x[tg] for x in NC])
            if {"initial", "state"} <= set(self.check_tangents):  # K(u), or K_0 where K(u) is indefinite
                res["newton_state_or_initial"] = np.where(np.isfinite(res["newton_state"]), res["newton_state"],
                                                          res["newton_initial"])
        return res, dts

    def _newton_check(self, u, case, v, protocol, k) -> dict[str, float]:
        """The Newton-step estimate |delta| / |u + delta| of the state ``u`` (n, 3) under the case's
        load at this record (probe at depth ``v``, or the patch force ``v`` [N]), per tangent."""
        kw = case_loads(self.problem, case, protocol, v, k, u.shape)
        out = {}
        for tg in self.check_tangents:
            c = time.perf_counter()
            try:
                out[tg] = float(self.check.estimate(u, tangent=tg, **kw)["relative"])
            except Exception:  # an inverted element or an indefinite K(u): no estimate
                out[tg] = float("nan")
            if tg == "initial":
                self.check_s.append(time.perf_counter() - c)
        return out


def paper_linear(problem: OrganProblem, level: int, cache_dir: str) -> RuntimeModel:
    """Today's default reduced liver (the paper's linear Karhunen-Loeve model) in its native runtime."""
    from viscera.rom.build import default_reduced_liver
    from viscera.rom.reduced_model import ReducedModel

    model = ReducedModel.load(default_reduced_liver(cache_dir, level), problem.mesh)
    return RuntimeModel("paper-linear", model.runtime(), problem,
                        "one ReducedRuntime.step (reduced solve, contact, probe force, creep update)")


class PrecomputedLinear:
    """The initial-tangent linear FE response, precomputed per position (module docstring)."""

    name = "precomputed-linear"
    timing = "online scalar QLV update and probe-point evaluation (the field G F is not formed)"

    def __init__(self, problem: OrganProblem) -> None:
        import scipy.sparse as sps
        import scipy.sparse.linalg as spla

        self.problem = problem
        model = problem.model()
        a0 = model.assemble(np.zeros((problem.mesh.n_nodes, 3)), tangent=True)
        k0 = sps.csc_matrix((a0["data"], a0["indices"], a0["indptr"]), shape=a0["shape"])
        self.free = ~model.constrained.ravel()
        self.lu = spla.splu(k0[self.free][:, self.free].tocsc())
        terms = problem.material.prony().terms
        self.g = np.array([g for g, _ in terms])
        self.tau = np.array([tau for _, tau in terms])
        self.g_inf = 1.0 - self.g.sum()
        self._green: dict[tuple, tuple] = {}

    def _response(self, case: pd.ProbeCase, radius: float):
        key = case.point
        if key not in self._green:
            nodes, w = pd.patch_weights(self.problem, np.asarray(case.point), radius)
            f = np.zeros(3 * self.problem.mesh.n_nodes)
            for a, wa in zip(nodes, w):
                f[3 * a: 3 * a + 3] = -wa * np.asarray(case.normal)
            G = np.zeros_like(f)
            G[self.free] = self.lu.solve(f[self.free])
            g_probe = w @ G.reshape(-1, 3)[nodes]
            self._green[key] = (G, g_probe, float(-np.asarray(case.normal) @ g_probe))
        return self._green[key]

    def run(self, case: pd.ProbeCase, protocol: pd.ProbeProtocol, k: float) -> tuple[dict[str, np.ndarray], list[float]]:
        G, g_probe, compliance = self._response(case, protocol.radius_m)
        h = np.zeros_like(self.g)
        s_prev, t_prev = 0.0, 0.0
        U, F, W, dts = [], [], [], []
        for t, v, recorded in zip(*protocol.steps(case)):
            c = time.perf_counter()
            dt = float(t - t_prev)
            e = np.exp(-dt / self.tau)
            beta = self.tau / dt * (1.0 - e)  # exact for an elastic force linear over the step
            hist = e * h - self.g * beta * s_prev
            if case.control == "depth":
                s = float(v) / (compliance + 1.0 / k)  # elastic force of the held depth
                f = self.g_inf * s + float(np.sum(hist + self.g * beta * s))
            else:
                f = float(v)
                s = (f - float(np.sum(hist))) / (self.g_inf + float(np.sum(self.g * beta)))
            h = hist + self.g * beta * s
            w_probe = s * g_probe
            dts.append(time.perf_counter() - c)
            s_prev, t_prev = s, float(t)
            if recorded:
                U.append(s * G)
                F.append(f * np.asarray(case.normal))  # reaction on the probe, outward (as the full model)
                W.append(w_probe)
        return {"displacements": np.array(U), "probe_force": np.array(F), "probe_displacement": np.array(W)}, dts


def design_store_path(problem: OrganProblem, design: pd.ProbeDesign, level: int, cache_dir: str) -> Path:
    """Where the default probe design's snapshot store of ``problem`` is cached: the path
    ``rom.build.default_liver_model`` uses (keyed by the problem's identity and the design)."""
    return Path(cache_dir) / f"probe-l{level}-{build.probe_store_key(problem, design)}.zarr"


def patched_model(problem: OrganProblem, level: int, cache_dir: str, spacing_m: float, m_nodes: int, tau: float,
                  scheduler=None, n_workers=None, push_force_n: float | None = None):
    """The patched model (``viscera.rom.patched.build_patched``: node-patch bases at farthest-point
    centres ``spacing_m`` apart, m nearest nodes with static derivatives, one ECSW reduction per
    patch trained on the default probe design's training pushes near it plus pseudo-states), built
    once into ``cache_dir`` by ``viscera.rom.build.default_patched_liver`` (the default probe
    design's store, per-patch parts: resumable) and loaded from its ``.vrom``; ``push_force_n`` [N]:
    each patch node's columns gain the full model's states of a push of that force
    (``patch_training.ForcePushes``)."""
    from viscera.rom.build import HyperConfig, default_patched_liver
    from viscera.rom.reduced_model import ReducedModel

    config = HyperConfig(level=level, tau=tau, scheduler=scheduler, n_workers=n_workers, patched=True,
                         patch_spacing_m=spacing_m, patch_nodes=m_nodes, patch_push_force_n=push_force_n)
    params = config.patch_parameters()
    print(f"models: patched ({json.dumps(dataclasses.asdict(params))}) ...", file=sys.stderr, flush=True)
    vrom, _ = default_patched_liver(level, cache_dir, config=config)
    m = ReducedModel.load(vrom, problem, progress=True)
    pt = m.patched or {}
    info = {"parameters": dataclasses.asdict(params), "n_patches": m.n_patches,
            "modes": [int(v) for v in np.diff(pt["mode_offsets"])],
            "elements_median": float(np.median(np.diff(pt["element_offsets"]))),
            "nodes_median": float(np.median(np.diff(pt["node_offsets"]))),
            "neighbours_mean": float(np.mean(np.diff(pt["neighbour_offsets"]))),
            "offline_s": float(pt.get("build_s", float("nan"))),
            "static_responses_s": float(pt.get("static_responses_s", float("nan"))),
            "push_columns_s": float(pt.get("push_columns_s", 0.0)),
            "reduce_s_total": float(sum(p["reduce_s"] for p in pt.get("patches", []))),
            "vrom_mb": vrom.stat().st_size / 1e6, "vrom": str(vrom),
            "offline_note": "offline_s is the last build call's wall time (a resumed build counts only its remaining "
                            "patches); reduce_s_total sums every patch's ECSW reduction"}
    return RuntimeModel("patched", m.runtime(), problem, "one PatchedRuntime.step (patch selection, the patch's "
                        "hyper-reduced step, the neighbours' QLV histories; a transfer at a switch)"), info


def hyper_model(problem: OrganProblem, level: int, cache_dir: str, n_modes: int, scheduler, n_workers,
                tau: float = 1e-3):
    """The hyper-reduced model as a user gets it (``rom.build.default_liver_model`` with these
    settings: the default whole-surface probe design's training cases solved once into a snapshot
    store under ``cache_dir``, POD + ECSW with tolerance ``tau``, the error check calibrated on the
    design's SELECTION cases, cached as a ``.vrom``), loaded from its file into its native runtime
    with its coverage indicator; ``(None, reason)`` if this tree has no reductor."""
    try:
        from viscera.rom.reductor import reduce  # noqa: F401 - only whether this tree has it
    except ImportError as e:
        return None, f"not in this tree ({e})"
    from viscera.rom.reduced_model import ReducedModel

    config = build.HyperConfig(level=level, n_modes=n_modes, tau=tau, scheduler=scheduler, n_workers=n_workers)
    design = config.probe_design()
    print(f"models: hyper (probe design {design.n_train} + {design.n_select} cases, then POD + ECSW) ...",
          file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    path, results = build.default_liver_model(level, cache_dir, config=config)
    rom = ReducedModel.load(path, problem)
    store = pd.probe_store(design_store_path(problem, design, level, cache_dir), problem, design)
    done = set(store.completed())
    prov = rom.provenance
    info = {"vrom": str(path), "train_cases": prov.get("design", {}).get("n_train_cases"),
            "failed_cases": len(store.failed()), "snapshots": prov.get("n_snapshots"), "n_modes": rom.n_modes,
            "tau": tau, "build_s": time.perf_counter() - t0, "cached": results is None,
            "coverage": rom.hyper.get("coverage"), "error_check": rom.hyper.get("error_check"),
            "diagnostics": {k: v for k, v in (prov.get("reduction") or {}).items()
                            if isinstance(v, (int, float, str, dict))}}
    m = RuntimeModel("hyper", rom.runtime(), problem, "one hyper-reduced ReducedRuntime.step (reduced Newton on the "
                     "ECSW elements, contact, probe force, QLV update)")
    # the selection cases and their references (``--newton-check`` calibrates on them, as the build)
    m.select = [c for c in pd.store_cases(store) if c.role == "select" and c.index in done]
    m.select_refs = {c.index: store.case(c.index).displacements for c in m.select}
    m.select_protocol = design.protocol
    m.select_k = pd.probe_stiffness(problem, design.protocol)
    return m, info


# ----------------------------------------------------------------------------------------------
# run


def evaluate(model, cases, refs, protocol, k) -> tuple[list[dict[str, Any]], list[float]]:
    """Error rows of ``model`` on the cases with a reference, and the wall time of every step [s]."""
    from viscera.progress import progress

    rows, steps = [], []
    todo = [c for c in cases if c.index in refs]
    with progress(len(todo), f"evaluate {model.name}", "case") as bar:
        for c in todo:
            out, dts = model.run(c, protocol, k)
            steps += dts
            err = pm.case_errors(c.control, protocol.n_ramp, out, refs[c.index])
            if "error_estimate" in out and np.isfinite(out["error_estimate"][protocol.n_ramp - 1]):
                err["error_estimate"] = float(out["error_estimate"][protocol.n_ramp - 1])
                err["error_flag"] = bool(out["error_flag"][protocol.n_ramp - 1])
            for key in [x for x in out if x.startswith("newton_")]:
                err[key] = [float(x) for x in out[key]]
                err["field_l2_records"] = [float(pm.field_l2_error(a, b))
                                           for a, b in zip(out["displacements"], refs[c.index]["displacements"])]
            rows.append({"case": c.index, **err})
            bar.update(1)
    return rows, steps


def newton_check_summary(m, rows, cases, refs, protocol) -> dict[str, Any]:
    """Spearman of the Newton-step estimate against the true field error (ramp-end records of every
    test case; held records of the held cases apart), and the cases above 5 % it flags with, per
    tangent, the threshold calibrated on the SELECTION cases by the build's own rule
    (``viscera.rom.error_calibration``: the smaller of 0.05 x the median estimate / truth and the
    smallest estimate of a selection record above 5 %)."""
    from scipy.stats import spearmanr

    held = {c.index for c in cases if c.hold_s > 0}
    nr = protocol.n_ramp
    res: dict[str, Any] = {"check_build_s": getattr(m, "check_build_s", None),
                           "estimate_median_s": float(np.median(m.check_s)) if m.check_s else None,
                           "n_select": len(m.select)}
    tangents = list(m.check_tangents) + (["state_or_initial"] if {"initial", "state"} <= set(m.check_tangents) else [])
    for tg in tangents:
        key = f"newton_{tg}"
        r = [x for x in rows if key in x]
        e_end = np.array([x[key][nr - 1] for x in r])
        t_end = np.array([x["field_l2_records"][nr - 1] for x in r])
        ok = np.isfinite(e_end) & np.isfinite(t_end)
        e_h = np.array([v for x in r if x["case"] in held for v in x[key][nr:]])
        t_h = np.array([v for x in r if x["case"] in held for v in x["field_l2_records"][nr:]])
        okh = np.isfinite(e_h) & np.isfinite(t_h)
        cal = None
        if m.select and tg in ("initial", "state"):
            s_e, s_t = selection_readings(m.check, m.rt, m.problem, m.select, m.select_refs, m.select_protocol,
                                          m.select_k, tangent=tg)
            cal = calibrate_threshold(s_e, s_t)
        thr = cal["threshold"] if cal is not None else 0.05
        above = ok & (t_end > 0.05)
        flag = ok & (e_end > thr)
        ctrl = np.array([next(c.control for c in cases if c.index == x["case"]) for x in r])
        by = {}
        for cname in ("depth", "force"):
            sel_c = ok & (ctrl == cname)
            if sel_c.sum() >= 3:
                by[cname] = {"spearman": float(spearmanr(e_end[sel_c], t_end[sel_c]).statistic), "n": int(sel_c.sum())}
        res[tg] = {
            "spearman_ramp_end": float(spearmanr(e_end[ok], t_end[ok]).statistic) if ok.sum() >= 3 else None,
            "n_ramp_end": int(ok.sum()), "n_without_estimate": int((~ok).sum()), "by_control": by,
            "spearman_held": float(spearmanr(e_h[okh], t_h[okh]).statistic) if okh.sum() >= 3 else None,
            "n_held_records": int(okh.sum()), "calibration": cal,
            "threshold": thr, "cases_above_5pct": int(above.sum()), "flagged_above_5pct": int((above & flag).sum()),
            "flagged_below_5pct": int((ok & ~above & flag).sum()),
            "missed": [int(x["case"]) for x, a, f in zip(r, above, flag) if a and not f],
            "estimate_over_truth_median": float(np.median(e_end[ok] / t_end[ok])) if ok.any() else None}
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--level", type=int, default=0, help="[integer] liver phantom level (-1 for a quick run)")
    ap.add_argument("--n-positions", type=int, default=40, help="[count] held-out probe positions (default 40)")
    ap.add_argument("--seed", type=int, default=20260, help="[integer] seed of the test positions (default 20260)")
    ap.add_argument("--out", default="benchmarks/results/rom_anywhere.json", help="[file] JSON results")
    ap.add_argument("--cache", default="benchmarks/results/cache/rom_anywhere",
                    help="[folder] cache of the reference solutions")
    ap.add_argument("--model-cache", default="results/cache", help="[folder] cache of the reduced models")
    ap.add_argument("--scheduler", default=None, help="[URL] running Dask scheduler; default a local cluster")
    ap.add_argument("--hyper-modes", type=int, default=24, help="[count] modes of the hyper-reduced model (default 24)")
    ap.add_argument("--hyper-tau", type=float, default=1e-3,
                    help="[relative] ECSW tolerance of the hyper-reduced model (default 1e-3)")
    ap.add_argument("--workers", type=int, default=None, help="[count] local cluster size (default: all cores)")
    ap.add_argument("--newton-check", action="store_true",
                    help="also evaluate the Newton-step error estimate (viscera._core.ErrorCheck) of the hyper "
                         "model's state at every record, against the true field error")
    ap.add_argument("--newton-tangents", default="initial",
                    help="[list] tangents of the Newton check, comma-separated: initial (K_0), state (K(u))")
    ap.add_argument("--models", default=",".join(MODELS),
                    help=f"[list] rows to run, comma-separated, of {', '.join(MODELS)} (default all); with a subset, "
                         "the rows are merged into an existing --out JSON of the same cases")
    ap.add_argument("--patch-spacing-mm", type=float, default=12.0,
                    help="[mm] patched model: spacing of the patch centres (default 12 mm)")
    ap.add_argument("--patch-nodes", type=int, default=6,
                    help="[count] patched model: nearest surface nodes per patch basis (r = 4 x this; default 6)")
    ap.add_argument("--patch-push-n", type=float, default=None,
                    help="[N] patched model: add to every patch node's columns the full model's 0.4 and 1.0 ramp "
                         "records of a force push of this force (e.g. 1.2; default: none)")
    ap.add_argument("--patch-tau", type=float, default=1e-2,
                    help="[relative] patched model: ECSW tolerance of each patch (default 1e-2, the basis study's)")
    args = ap.parse_args()
    wanted = [m.strip() for m in args.models.split(",") if m.strip()]
    unknown = sorted(set(wanted) - set(MODELS))
    if unknown:
        ap.error(f"unknown --models {', '.join(unknown)}; choose from {', '.join(MODELS)}")
    t_start = time.perf_counter()
    load0 = os.getloadavg()

    print(f"liver phantom level {args.level} (meshing, about a minute at level 0) ...", file=sys.stderr, flush=True)
    problem = OrganProblem.default_liver(args.level)
    protocol = pd.ProbeProtocol()
    design = pd.default_probe_design(args.level)
    train_cases = pd.design_probe_cases(problem, design)
    exclude = np.array([c.point for c in train_cases])
    cases = test_cases(problem, args.n_positions, args.seed, exclude)
    k = pd.probe_stiffness(problem, protocol)  # the full model's default, as the references use
    protocol = pd.ProbeProtocol(stiffness_n_m=k, max_hold_step_s=HOLD_STEP_S)
    refs = references(problem, cases, protocol, Path(args.cache), args.scheduler, args.workers)
    full_step = [float(refs[c.index]["seconds"]) / protocol.steps(c)[0].size for c in cases if c.index in refs]
    missing = [c.index for c in cases if c.index not in refs]
    # depth-controlled cases whose reference probe touches no node (a shallow push between the nodes
    # of a coarse mesh): their relative errors are undefined (NaN) and left out of the medians
    no_contact = [c.index for c in cases if c.index in refs and c.control == "depth"
                  and not np.linalg.norm(refs[c.index]["probe_force"][protocol.n_ramp - 1]) > 0]

    fixed_pts = problem.mesh.points[problem.fixed]
    region = {c.index: pm.region_of(c.point, c.normal, fixed_pts) for c in cases}
    load_label = {c.index: c.label().replace(f" held {HOLD_S:.3g} s", "") for c in cases}

    models, notes = [], {}
    if "precomputed-linear" in wanted:
        print("models: precomputed-linear ...", file=sys.stderr, flush=True)
        models.append(PrecomputedLinear(problem))
    if "paper-linear" in wanted:
        print("models: paper-linear (default reduced liver; built once, then cached) ...", file=sys.stderr, flush=True)
        models.append(paper_linear(problem, args.level, args.model_cache))
    if "patched" in wanted:
        patched, info = patched_model(problem, args.level, args.model_cache, 1e-3 * args.patch_spacing_mm,
                                      args.patch_nodes, args.patch_tau, args.scheduler, args.workers,
                                      args.patch_push_n)
        models.append(patched)
        notes["patched"] = json.dumps(vc_json(info))
    hyper, why = (hyper_model(problem, args.level, args.model_cache, args.hyper_modes, args.scheduler, args.workers,
                              args.hyper_tau) if "hyper" in wanted else (None, None))
    if hyper is None:
        if why is not None:
            notes["hyper"] = why
    else:
        models.append(hyper)
        notes["hyper"] = json.dumps(vc_json(why))
        if args.newton_check:
            from viscera._core import ErrorCheck

            c0 = time.perf_counter()
            hyper.check = ErrorCheck(problem.model(viscoelastic=True), np.unique(problem.boundary_faces()))
            hyper.check_tangents = tuple(args.newton_tangents.split(","))
            hyper.check_build_s = time.perf_counter() - c0

    results: dict[str, Any] = {}
    for m in models:
        rows, steps = evaluate(m, cases, refs, protocol, k)
        summ = {}
        for metric in ("field_l2", "probe", "max_nodal_m", "curve_max", "ratio_max"):
            vals = [r.get(metric, np.nan) for r in rows]
            summ[metric] = {"by_region": pm.summarise(vals, [region[r["case"]] for r in rows]),
                            "by_load": pm.summarise(vals, [load_label[r["case"]] for r in rows])}
        est = [(r["error_estimate"], r["field_l2"], r["error_flag"]) for r in rows
               if "error_estimate" in r and np.isfinite(r["error_estimate"]) and np.isfinite(r["field_l2"])]
        if len(est) >= 3:  # the online error indicator against the true field error
            from scipy.stats import spearmanr

            e, t, flag = (np.array(x) for x in zip(*est))
            above = t > 0.05
            summ["error_indicator"] = {
                "spearman": float(spearmanr(e, t).statistic), "n": len(est),
                "n_without_estimate": sum("error_estimate" not in r or not np.isfinite(r["error_estimate"])
                                          for r in rows),
                "cases_above_5pct": int(above.sum()), "flagged_above_5pct": int((above & flag.astype(bool)).sum()),
                "missed": [int(r["case"]) for r in rows if "error_estimate" in r and np.isfinite(r["error_estimate"])
                           and r["field_l2"] > 0.05 and not r["error_flag"]],
                "flagged_below_5pct": int((~above & flag.astype(bool)).sum()),
                # a case without an estimate is not flagged either: every case above 5 % counts
                "all_above_5pct": sum(r["field_l2"] > 0.05 for r in rows if np.isfinite(r["field_l2"])),
                "all_above_5pct_flagged": int((above & flag.astype(bool)).sum())}
        if getattr(m, "check", None) is not None:
            summ["newton_check"] = newton_check_summary(m, rows, cases, refs, protocol)
        med = float(np.median(steps)) if steps else float("nan")
        results[m.name] = {"rows": rows, "summary": summ, "step_median_s": med, "rate_hz": 1.0 / med,
                           "timing_includes": m.timing}

    _print_table(results, notes, full_step)
    print(f"cases: {len(cases)}; reference failed (not converged) {len(missing)}; depth pushes touching no node "
          f"in the reference {len(no_contact)} (left out); load average {os.getloadavg()[0]:.1f} on "
          f"{os.cpu_count()} cores")
    doc = {
        "benchmark": "rom_anywhere", "level": args.level, "n_nodes": problem.mesh.n_nodes,
        "n_positions": args.n_positions, "seed": args.seed,
        "sets": {"train": {"seed": design.seed, "n": design.n_train, "what": "default ProbeDesign, role train"},
                 "select": {"seed": design.seed, "n": design.n_select, "what": "default ProbeDesign, role select"},
                 "test": {"seed": args.seed, "n": args.n_positions,
                          "what": "random surface points >= 1 mm from every train/select position"}},
        "protocol": protocol.to_dict(), "targets": TARGETS,
        "cases": [{**c.to_dict(), "region": region[c.index]} for c in cases],
        "n_reference": len(refs), "reference_failed": missing, "reference_no_contact": no_contact,
        "full_model_step_median_s": float(np.median(full_step)) if full_step else None,
        "models": results, "notes": notes, "seconds": time.perf_counter() - t_start,
        "load_average_start": load0, "load_average_end": os.getloadavg(), "cpu_count": os.cpu_count(),
    }
    if set(wanted) != set(MODELS) and Path(args.out).exists():
        # a subset of the rows: merged into the earlier run of the same cases (its other rows kept)
        old = json.loads(Path(args.out).read_text())
        same = [c["index"] for c in old.get("cases", [])] == [c.index for c in cases] and old.get("seed") == args.seed
        if not same:
            raise SystemExit(f"{args.out} holds other cases than this run: run all --models or give another --out")
        doc["models"] = {**old.get("models", {}), **results}
        doc["notes"] = {**old.get("notes", {}), **notes}
        doc["runs"] = old.get("runs", []) + [{"models": wanted, "seconds": doc["seconds"], "load_average_start": load0,
                                              "load_average_end": os.getloadavg()}]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(vc_json(doc), indent=1))
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


#: The rows of the table (``--models``).
MODELS = ("precomputed-linear", "paper-linear", "hyper", "patched")


def vc_json(doc: Any) -> Any:
    """NaN -> None for strict JSON."""
    if isinstance(doc, dict):
        return {k: vc_json(v) for k, v in doc.items()}
    if isinstance(doc, (list, tuple)):
        return [vc_json(v) for v in doc]
    if isinstance(doc, float) and not np.isfinite(doc):
        return None
    return doc


def _print_table(results: dict[str, Any], notes: dict[str, str], full_step: list[float]) -> None:
    def pct(x: float) -> str:
        return "    -" if not np.isfinite(x) else f"{100 * x:5.1f}"

    print(f"{'model':20s} {'group':22s} {'n':>3s}  field L2 % med/worst  probe % med/worst  curve % med/worst  "
          f"ratio % med/worst  max nodal mm med/worst")
    for name, r in results.items():
        s = r["summary"]
        groups = list(s["field_l2"]["by_region"]) + [g for g in s["field_l2"]["by_load"] if g != "all"]
        for g in groups:
            src = "by_region" if g in s["field_l2"]["by_region"] else "by_load"
            f, p, c, q, mx = (s[m][src][g] for m in ("field_l2", "probe", "curve_max", "ratio_max", "max_nodal_m"))
            print(f"{name:20s} {g:22s} {f['n']:3d}  {pct(f['median'])} / {pct(f['worst'])}      "
                  f"{pct(p['median'])} / {pct(p['worst'])}    {pct(c['median'])} / {pct(c['worst'])}    "
                  f"{pct(q['median'])} / {pct(q['worst'])}    {1e3 * mx['median']:6.2f} / {1e3 * mx['worst']:6.2f}")
        if "error_indicator" in s:
            ind = s["error_indicator"]
            print(f"{name:20s} error indicator: Spearman {ind['spearman']:.2f} against the field error over {ind['n']} "
                  f"cases with an estimate ({ind['cases_above_5pct']} above 5 %, {ind['flagged_above_5pct']} of them "
                  f"flagged; of all cases {ind['all_above_5pct_flagged']} of {ind['all_above_5pct']} above 5 % flagged; "
                  f"{ind['flagged_below_5pct']} flagged below 5 %; {ind['n_without_estimate']} cases without an "
                  "estimate)")
        print(f"{name:20s} step median {1e6 * r['step_median_s']:.1f} us ({r['rate_hz']:.0f} Hz): {r['timing_includes']}")
    if full_step:
        print(f"{'full (reference)':20s} step median {1e3 * np.median(full_step):.0f} ms per step "
              "(Newton with contact; wall time on this machine)")
    for k, v in notes.items():
        print(f"{k}: {v}")


if __name__ == "__main__":
    sys.exit(main())
