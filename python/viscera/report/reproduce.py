"""``viscera reproduce``: the founding paper's experiments, end to end, as an HTML report.

Phases (each timed and listed in the report; the expensive ones resume from ``OUT``):

1. **problem**: the liver phantom, both ends fixed; the paper's load node (the top surface node)
   and its inward normal.
2. **training**: ``n_cases`` training and ``validation_cases`` held-out load cases, full nonlinear
   elastic solves, in the resumable snapshot store ``OUT/train.zarr``.
3. **reduction**: Karhunen-Loeve basis of the training snapshots (method of snapshots, Figure 3).
4. **validation**: the stiffness candidates (initial K and every stored tangent) ranked by their
   relative L2 error on the held-out cases; the best is kept.
5. **creep**: the full viscoelastic model under a step force held ``creep_duration_s`` at the top
   node (and at ``creep_nodes - 1`` more nodes spread over the surface), with the ROI neighbours
   recorded (Figures 2 and 6); the same at a small force, where linear viscoelasticity predicts
   the creep ratio ``J(T) / J(0)`` (-> ``1 / g_inf``).
6. **load levels**: full elastic solves at ``levels_n`` for the level-interpolated reduced model.
7. **paper case**: the full model under 1 N at the top node (static) against the reduced model with
   initial and best K (Figures 4 and 5, the results table).
8. **half load**: 0.5 N, full viscoelastic against the reduced model scaled linearly and
   interpolated between load levels (Figure 7).
9. **timing**: the full model's time per solve, the reduced model's median time per step.
10. **report**: ``OUT/report.html``, ``OUT/figures/*.png``, ``OUT/results.json``
    (schema :data:`SCHEMA`), and the reduced model ``OUT/liver.vrom``.

Everything inside is SI; the report shows mm, N, s, Hz.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

import viscera as vc
from viscera.jsonvalue import to_json_value

__all__ = [
    "SCHEMA",
    "ReproduceConfig",
    "reproduce",
    "linear_creep_ratio",
    "assess_phenomena",
    "time_calls",
    "reduced_step_timings",
    "full_static_solve",
    "write_results",
    "TABLE_KEYS",
]

#: Identifier of the results document (``results.json``); bump when a key changes meaning.
SCHEMA = "viscera.reproduce/1"

#: Keys of every row of ``results["table"]`` (the report's full-versus-reduced table); all are
#: finite numbers in a successful run.
TABLE_KEYS = ("rel_l2_pct", "max_nodal_error_mm", "max_displacement_mm", "loaded_node_mm", "time_per_solve_s",
              "rate_hz", "validation_l2_pct")

#: The paper's numbers, restated for the phenomena table (PAPER.md).
PAPER = {
    "eigenvalues": (8e5, 352.0, 0.21),
    "l2_initial_pct": 22.0,
    "l2_best_pct": 17.0,
    "full_mm": 4.5,
    "reduced_mm": 5.28,
    "half_linear_mm": 2.7,
    "half_interp_mm": 2.25,
    "half_full_mm": 2.1,
    "rate_hz": 500.0,
}

#: Verdict thresholds (stated in the report next to each verdict).
#: eigenvalue decay: each of lambda_1/lambda_2 and lambda_2/lambda_3 at least this factor
EIGEN_DECAY_MIN = 10.0
#: small-load creep: the ratio within this relative distance of linear viscoelasticity's J(T)/J(0)
SMALL_LOAD_TOL = 0.10
#: neighbours: every neighbour's creep growth rho_j(T) - 1 within this fraction of the loaded node's
NEIGHBOUR_TOL = 0.25
#: creep scaling: the creep ratio at the half load within this relative distance of the unit-force ratio
SCALE_TOL = 0.10
#: creep over by the end of the hold: growth over the last 10 % of the hold below this share of the total
CREEP_OVER_TOL = 0.05

_MM = 1e3


# ----------------------------------------------------------------------------------------------
# configuration


@dataclass(frozen=True)
class ReproduceConfig:
    """Settings of a reproduction run (SI units; defaults chosen to finish in a few minutes on a
    2-core machine, see docs/reproduce.md for the measured phase times).

    Attributes:
        level: liver phantom refinement level (0: paper size, about 4000 nodes; -1: about 1000).
        n_cases: training load cases (snapshots: ``n_cases x n_increments``), >= 1.
        validation_cases: held-out cases the stiffness is chosen on (and validated on), >= 1.
        n_increments: load increments per case (one snapshot each), >= 1.
        n_modes: reduced basis size K, >= 1 (capped by the number of non-null modes).
        creep_nodes: surface nodes sampled over the organ for the design model's creep table
            (``BuildConfig.creep_nodes``), >= 0; the top node is always recorded as well.
        creep_duration_s: how long the creep force is held [s] (paper: 20 s), > 0.
        creep_dt_s: time step of the creep runs [s], > 0.
        force_n: the paper's force at the top node [N] (1 N).
        half_force_n: the half-load case [N] (0.5 N); should not be one of ``levels_n``, or the
            level interpolation is exact by construction.
        small_force_n: the small load whose creep ratio is compared with linear viscoelasticity [N].
        roi_radius_m: radius of influence around a loaded node [m].
        levels_n: force magnitudes of the load-level table [N].
        magnitude_n: (min, max) force magnitude of the training design [N].
        paper_increments: load increments of the paper's own experiment (``force_n`` at the top
            node), whose solutions are the snapshots of the paper-protocol basis (the paper sampled
            its experiment's solution into Q and computed eight eigenvalues), >= 2.
        timing_steps: reduced-model steps timed for the medians (>= 10).
        full_repeats: full static solves timed for the full model's time per solve (>= 1).
        seed: seed of the design and the creep-node sampling.
        scheduler: Dask scheduler address, ``"serial"`` (in this process) or ``None`` (a local
            cluster of ``n_workers`` processes).
        n_workers: local cluster size (``None``: all cores).
    """

    level: int = 0
    n_cases: int = 12
    validation_cases: int = 3
    n_increments: int = 4
    n_modes: int = 8
    creep_nodes: int = 1
    creep_duration_s: float = 20.0
    creep_dt_s: float = 0.5
    force_n: float = 1.0
    half_force_n: float = 0.5
    small_force_n: float = 0.02
    roi_radius_m: float = 0.015
    levels_n: tuple[float, ...] = (0.25, 1.0)
    magnitude_n: tuple[float, float] = (0.2, 1.0)
    paper_increments: int = 8
    timing_steps: int = 2000
    full_repeats: int = 1
    seed: int = 0
    scheduler: str | None = None
    n_workers: int | None = None

    @classmethod
    def quick(cls, **overrides: Any) -> ReproduceConfig:
        """A coarse, small study (level -1, 8 + 2 cases, 4 modes, 1 creep node, 10 s of creep):
        about a minute; the phenomena are weaker but all of them are computed."""
        base = dict(level=-1, n_cases=8, validation_cases=2, n_increments=3, n_modes=4, creep_nodes=1,
                    creep_duration_s=10.0, creep_dt_s=0.5, timing_steps=500)
        base.update(overrides)
        return cls(**base)

    def validate(self) -> None:
        """Raises ``ValueError`` naming the first setting out of range and what is allowed."""
        checks = [
            (self.n_cases >= 1, f"n_cases = {self.n_cases}: need at least one training case"),
            (self.validation_cases >= 1, f"validation_cases = {self.validation_cases}: need at least one held-out case"),
            (self.n_increments >= 1, f"n_increments = {self.n_increments}: need at least one load increment"),
            (self.n_modes >= 1, f"n_modes = {self.n_modes}: need at least one mode"),
            (self.creep_nodes >= 0, f"creep_nodes = {self.creep_nodes}: a count of sampled creep nodes (>= 0)"),
            (self.paper_increments >= 2, f"paper_increments = {self.paper_increments}: need >= 2 snapshots of the paper case"),
            (self.creep_duration_s > 0, f"creep_duration_s = {self.creep_duration_s} s must be positive"),
            (0 < self.creep_dt_s <= self.creep_duration_s / 7,
             f"creep_dt_s = {self.creep_dt_s} s must be positive and give at least 7 steps over "
             f"{self.creep_duration_s} s (the creep fit needs them)"),
            (self.force_n > 0 and self.half_force_n > 0 and self.small_force_n > 0,
             "force_n, half_force_n and small_force_n must be positive forces [N]"),
            (self.small_force_n < self.force_n, f"small_force_n = {self.small_force_n} N must be below force_n = {self.force_n} N"),
            (self.roi_radius_m > 0, f"roi_radius_m = {self.roi_radius_m} m must be positive"),
            (len(self.levels_n) >= 1 and all(v > 0 for v in self.levels_n), f"levels_n = {self.levels_n}: need positive forces [N]"),
            (0 < self.magnitude_n[0] <= self.magnitude_n[1], f"magnitude_n = {self.magnitude_n}: need 0 < min <= max [N]"),
            (self.timing_steps >= 10, f"timing_steps = {self.timing_steps}: time at least 10 steps for a median"),
            (self.full_repeats >= 1, f"full_repeats = {self.full_repeats}: time at least one full solve"),
            (self.n_workers is None or self.n_workers >= 1, f"n_workers = {self.n_workers}: need at least one worker"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types (tuples as lists)."""
        return json.loads(json.dumps(asdict(self)))


# ----------------------------------------------------------------------------------------------
# pure helpers (tested on synthetic data)


def linear_creep_ratio(terms: Sequence[tuple[float, float]], times_s: NDArray | float) -> NDArray[np.float64]:
    """Creep ratio ``J(t) / J(0)`` of a linear viscoelastic solid with the normalised relaxation
    function ``G(t) = g_inf + sum_k g_k exp(-t / tau_k)`` (``G(0) = 1``) under a stress step.

    ``J`` solves ``int_0^t G(t - s) dJ(s) = 1``; in Laplace space ``J(s) = 1 / (s^2 G(s))``. With
    ``a_k = 1 / tau_k`` and ``P(s) = g_inf prod_k (s + a_k) + sum_k g_k s prod_{m != k} (s + a_m)``,
    ``J(s) = prod_k (s + a_k) / (s P(s))``: partial fractions over the roots ``-b_j`` of ``P``
    (the retardation rates) give ``J(t) = 1 / g_inf + sum_j c_j exp(-b_j t)``, ``J(0) = 1`` and
    ``J(inf) = 1 / g_inf``. A small load on a nonlinear material creeps by this ratio; a stiffening
    material creeps less at larger loads.

    Args:
        terms: ``(g_k, tau_k [s])`` pairs (``viscera.Prony.terms``), ``g_k > 0``, ``sum g_k < 1``.
        times_s: time(s) after the step [s], ``>= 0``.
    """
    g = np.array([float(a) for a, _ in terms])
    tau = np.array([float(b) for _, b in terms])
    if g.size == 0:
        return np.ones_like(np.asarray(times_s, dtype=np.float64))
    if np.any(g <= 0) or np.any(tau <= 0) or g.sum() >= 1.0:
        raise ValueError(f"Prony terms {list(terms)} must have g_k > 0, tau_k > 0 and sum g_k < 1")
    g_inf = 1.0 - g.sum()
    a = 1.0 / tau
    P = np.polynomial.Polynomial
    num = P([1.0])
    for ak in a:
        num = num * P([ak, 1.0])
    poly = g_inf * num
    for k in range(a.size):
        term = P([0.0, g[k]])
        for m in range(a.size):
            if m != k:
                term = term * P([a[m], 1.0])
        poly = poly + term
    roots = poly.roots()  # -b_j: real and negative for a positive Prony series
    dpoly = poly.deriv()
    t = np.asarray(times_s, dtype=np.float64)
    j = np.full(t.shape, 1.0 / g_inf)
    for s in roots:
        s = float(np.real(s))
        c = num(s) / (s * dpoly(s))
        j = j + c * np.exp(s * t)
    return j


def time_calls(fn: Callable[[int], Any], n: int, *, warmup: int = 20) -> dict[str, float]:
    """Times ``fn(i)`` for ``i = 0..n-1`` one call at a time (``perf_counter_ns``), after ``warmup``
    untimed calls. Returns median, 10th and 90th percentile and mean [s], rate = 1 / median [Hz]."""
    if n < 1:
        raise ValueError(f"time at least one call (n = {n})")
    for i in range(warmup):
        fn(i)
    dt = np.empty(n)
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        fn(i)
        dt[i] = clock() - t0
    dt *= 1e-9
    med = float(np.median(dt))
    return {"median_s": med, "p10_s": float(np.percentile(dt, 10)), "p90_s": float(np.percentile(dt, 90)),
            "mean_s": float(dt.mean()), "rate_hz": 1.0 / med if med > 0 else float("inf"), "n": int(n)}


def reduced_step_timings(rom, node: int, force_n: NDArray, *, n_steps: int, dt_s: float = 1e-3,
                         progress: bool = False) -> list[dict[str, Any]]:
    """The reduced model's online step, timed: median over ``n_steps`` steps of each variant.

    The force ``force_n`` [N] ``(3,)`` on ``node`` is held from ``t = 0``; step ``i`` is at
    ``t = i dt_s`` (a haptic loop at ``1 / dt_s`` Hz), so every step evaluates the creep ratio.

    Variants (rows, with ``what``, ``median_s``, ``p90_s``, ``rate_hz``, ``n``):

    * ``api``: ``ReducedModel.solve_nodal(node, f, t=t)``: assembles ``f`` over all dofs, ``B^T f``,
      the ``K x K`` Cholesky solve, creep ratio, ``u = B xi`` for every node;
    * ``all``: the lean online step: ``xi = rho(t) K_r^{-1} (B_a^T f)`` with ``B_a`` the loaded
      node's 3 rows of ``B``, then ``u = B xi`` for every node;
    * ``surface``: the same, reconstructing only the surface nodes (what a renderer or haptic
      device needs);
    * ``solve``: the ``K x K`` solve and the creep ratio only.
    """
    import scipy.linalg as sla

    node = int(node)
    f = np.asarray(force_n, dtype=np.float64).reshape(3)
    B = rom.basis
    cho = sla.cho_factor(rom.k_r)
    rows_a = B[3 * node: 3 * node + 3]
    surf = np.asarray(rom.surface_nodes, dtype=np.int64)
    B_s = np.ascontiguousarray(B[(3 * surf[:, None] + np.arange(3)).ravel()])
    creep = rom.creep

    def rho(t: float) -> float:
        return 1.0 if creep is None else float(creep.ratio_at(node, t, rom.points))

    def api(i: int):
        return rom.solve_nodal(node, f, t=i * dt_s if creep is not None else None)

    def lean_all(i: int):
        xi = sla.cho_solve(cho, rows_a.T @ f) * rho(i * dt_s)
        return B @ xi

    def lean_surface(i: int):
        xi = sla.cho_solve(cho, rows_a.T @ f) * rho(i * dt_s)
        return B_s @ xi

    def solve_only(i: int):
        return sla.cho_solve(cho, rows_a.T @ f) * rho(i * dt_s)

    # The lean step must give the API's answer (same basis, same stiffness, same creep ratio).
    u_api = api(7)
    u_lean = lean_all(7).reshape(-1, 3)
    scale = max(float(np.abs(u_api).max()), 1e-300)
    if float(np.abs(u_api - u_lean).max()) > 1e-9 * scale:
        raise vc.VisceraError("the lean online step disagrees with ReducedModel.solve_nodal; the timing would "
                              "measure a different computation")
    variants = [
        ("api", "ReducedModel.solve_nodal (+ creep, all nodes)", api),
        ("all", "online step: solve + creep + all nodes", lean_all),
        ("surface", "online step: solve + creep + surface nodes", lean_surface),
        ("solve", f"{rom.n_modes} x {rom.n_modes} solve + creep only", solve_only),
    ]
    from viscera.progress import progress as bar

    rows = []
    with bar(len(variants), "timing reduced steps", "variant", enabled=progress) as p:
        for key, what, fn in variants:
            rows.append({"key": key, "what": what, **time_calls(fn, n_steps)})
            p.update(1, variant=key)
    return rows


def _growth(ratio: NDArray) -> float:
    return float(ratio[-1] - 1.0)


def assess_phenomena(r: dict[str, Any]) -> list[dict[str, Any]]:
    """For each claim of the paper: the paper's numbers, ours, and whether our run shows it.

    Reads the results document ``r`` (keys ``pod``, ``stiffness``, ``table``, ``creep``,
    ``half_load``, ``benchmark``); a claim whose inputs are missing is listed with
    ``shown = None``. Every entry: ``id``, ``claim``, ``paper``, ``ours``, ``shown`` and
    ``criterion`` (the test applied).
    """
    out: list[dict[str, Any]] = []

    def add(pid: str, claim: str, paper: str, ours: str, shown: bool | None, criterion: str) -> None:
        out.append({"id": pid, "claim": claim, "paper": paper, "ours": ours, "shown": shown, "criterion": criterion})

    # Figure 3's claim is about the paper's own snapshots: the paper-protocol spectrum.
    lam = [v * _MM**2 for v in r.get("pod", {}).get("eigenvalues_m2", [])]
    if len(lam) >= 3 and lam[1] > 0 and lam[2] > 0:
        q1, q2 = lam[0] / lam[1], lam[1] / lam[2]
        add("eigen_decay", "The Karhunen-Loeve eigenvalues fall off steeply",
            "8e5, 352, 0.21 (ratios 2.3e3 and 1.7e3)",
            f"{lam[0]:.3g}, {lam[1]:.3g}, {lam[2]:.3g} mm^2 (ratios {q1:.3g} and {q2:.3g})",
            bool(q1 >= EIGEN_DECAY_MIN and q2 >= EIGEN_DECAY_MIN),
            f"lambda_1/lambda_2 and lambda_2/lambda_3 both >= {EIGEN_DECAY_MIN:g}")
    else:
        add("eigen_decay", "The Karhunen-Loeve eigenvalues fall off steeply", "8e5, 352, 0.21",
            "fewer than 3 non-null eigenvalues", None, "needs 3 eigenvalues")

    st = r.get("stiffness", {})
    for pid, doc, where in (("best_k", st, "paper protocol, chosen on the experiment itself as in the paper"),
                            ("best_k_design", st.get("design", {}), "design protocol, chosen on held-out cases")):
        cands = {c["name"]: c for c in doc.get("candidates", [])}
        if "initial" in cands and doc.get("best") in cands:
            e0, eb = cands["initial"]["l2_error_pct"], cands[doc["best"]]["l2_error_pct"]
            add(pid, f"A tangent stiffness from the solution steps beats the initial stiffness ({where})",
                f"L2 error {PAPER['l2_initial_pct']:g} % (initial K) -> {PAPER['l2_best_pct']:g} % (best K)",
                f"mean L2 error {e0:.3g} % (initial K) -> {eb:.3g} % (best K: {doc['best']}; "
                f"{len(cands)} candidates)",
                bool(doc["best"] != "initial" and eb < e0), "the best candidate is a tangent with a lower mean L2 error")

    rows = {row.get("key"): row for row in r.get("table", [])}
    if "full" in rows and "p_best" in rows:
        uf, ub = rows["full"]["loaded_node_mm"], rows["p_best"]["loaded_node_mm"]
        add("reduced_softer", "Under the constant force the improved reduced model moves more than the full model",
            f"full {PAPER['full_mm']:g} mm, reduced {PAPER['reduced_mm']:g} mm",
            f"loaded node: full {uf:.3g} mm, reduced (paper protocol, best K) {ub:.3g} mm", bool(ub > uf),
            "reduced > full")

    c = r.get("creep", {})
    inv_g = c.get("inv_g_inf")
    small = c.get("small_load", {})
    if small and c.get("linear_ratio_end") is not None:
        jt, rs = c["linear_ratio_end"], small["ratio"]
        add("creep_small_load", "For small loads the creep ratio approaches 1/g_inf (linear viscoelasticity)",
            f"1/g_inf = {inv_g:.3g} (g_inf = 0.3461); creep assumed over after 20 s",
            f"{small['force_n']:g} N: u(T)/u(0+) = {rs:.3g}; linear theory at T = {c['duration_s']:g} s: {jt:.3g} "
            f"(-> {inv_g:.3g} as t -> inf)",
            bool(abs(rs - jt) <= SMALL_LOAD_TOL * jt), f"within {100 * SMALL_LOAD_TOL:g} % of J(T)/J(0)")
        rl = c.get("ratio_loaded_full")
        if rl is not None:
            add("creep_nonlinear", f"At the paper's {c.get('force_n', 1):g} N the nonlinear material creeps less",
                "PAPER.md caution: about 1.6 on a locked mesh, below 1/g_inf = 2.89",
                f"{c.get('force_n', 1):g} N: {rl:.3g}; {small['force_n']:g} N: {rs:.3g}", bool(rl < rs),
                "ratio at the paper's force < ratio at the small force")
    nodes = c.get("nodes", [])
    loaded = [n for n in nodes if n.get("label") == "N"]
    nbrs = [n for n in nodes if n.get("label") != "N"]
    if loaded and nbrs:
        gN = loaded[0]["ratio_full"] - 1.0
        dev = max(abs((n["ratio_full"] - 1.0) - gN) / gN for n in nbrs) if gN > 0 else float("inf")
        add("neighbours_creep", "The ROI neighbours creep with the loaded node",
            "Figure 6: N, N1, N2, N3 creep alike",
            f"creep growth u(T)/u(0+) - 1: N {gN:.3g}, neighbours "
            + ", ".join(f"{n['label']} {n['ratio_full'] - 1:.3g}" for n in nbrs) + f" (largest deviation {100 * dev:.3g} %)",
            bool(dev <= NEIGHBOUR_TOL), f"every neighbour's growth within {100 * NEIGHBOUR_TOL:g} % of N's")
    if loaded and c.get("late_growth_share") is not None:
        share = c["late_growth_share"]
        add("creep_over", f"Creep is over by the end of the {c.get('duration_s', 20):g} s hold",
            "assumed (creep over after 20 s)",
            f"{100 * share:.3g} % of the creep happens in the last 10 % of the hold",
            bool(share <= CREEP_OVER_TOL), f"below {100 * CREEP_OVER_TOL:g} %")

    h = r.get("half_load", {})
    fi, ff = h.get("instant_mm", {}), h.get("final_mm", {})
    if {"full", "linear", "interpolated"} <= set(fi):
        # The paper's 5.28 / 2.7 / 2.25 / 2.1 mm are elastic values: compare at t = 0+.
        full, lin, itp = fi["full"], fi["linear"], fi["interpolated"]
        add("half_interp", "At half load, interpolating stored load levels beats linear scaling",
            f"full {PAPER['half_full_mm']:g} mm, interpolated {PAPER['half_interp_mm']:g} mm, "
            f"linear {PAPER['half_linear_mm']:g} mm",
            f"at t = 0+: full {full:.3g} mm, interpolated {itp:.3g} mm, linear {lin:.3g} mm",
            bool(abs(itp - full) < abs(lin - full)), "|interpolated - full| < |linear - full| (elastic, t = 0+)")
        add("half_linear_over", "Linear scaling over-predicts the half-load displacement (the tissue stiffens)",
            "2.7 mm > 2.1 mm", f"{lin:.3g} mm vs {full:.3g} mm at t = 0+", bool(lin > full), "linear > full")
    if {"full", "interpolated"} <= set(ff) and fi.get("full"):
        rh = ff["full"] / fi["full"]
        ru = h.get("unit_ratio")
        if ru:
            add("creep_scales", "The unit-force creep curve scales the reduced response at other loads",
                "the method's assumption (online: reduced displacement x stored unit-force creep)",
                f"creep ratio at {h.get('force_n'):g} N {rh:.3g} vs {ru:.3g} at {h.get('unit_force_n'):g} N; "
                f"end of hold: full {ff['full']:.3g} mm, interpolated + replay {ff['interpolated']:.3g} mm "
                f"({h.get('error_vs_full_pct', {}).get('interpolated', float('nan')):.3g} % off)",
                bool(abs(rh - ru) <= SCALE_TOL * ru), f"ratios within {100 * SCALE_TOL:g} %")

    b = {row.get("key"): row for row in r.get("benchmark", {}).get("rows", [])}
    if "all" in b and "full" in b:
        ra, rs_, rf = b["all"]["rate_hz"], b.get("surface", b["all"])["rate_hz"], b["full"]["rate_hz"]
        add("rate", "The reduced model runs at haptic rates",
            f"{PAPER['rate_hz']:g} Hz (haptics needs 400-1000 Hz)",
            f"{ra:.3g} Hz with every node, {rs_:.3g} Hz with the surface only; full model {rf:.3g} Hz "
            f"(speed-up {ra / rf:.3g}x)", bool(ra >= PAPER["rate_hz"]), f"rate with every node >= {PAPER['rate_hz']:g} Hz")
    return out


# ----------------------------------------------------------------------------------------------
# JSON


def write_results(path: str | Path, results: dict[str, Any]) -> dict[str, Any]:
    """Writes the results document as JSON (atomically) and returns the cleaned document: numpy
    types as plain ones, non-finite numbers as ``null`` with their paths listed under
    ``non_finite`` (a failed measurement stays visible instead of breaking the file)."""
    bad: list[str] = []
    doc = to_json_value(results, non_finite=bad)
    doc["non_finite"] = bad
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1, allow_nan=False), encoding="utf-8")
    tmp.replace(path)
    return doc


# ----------------------------------------------------------------------------------------------
# the run


@dataclass
class _Phases:
    """Wall times of the phases, printed as they finish."""

    progress: bool
    rows: list[dict[str, Any]] = field(default_factory=list)

    @contextmanager
    def __call__(self, name: str) -> Iterator[dict[str, Any]]:
        row: dict[str, Any] = {"name": name, "cached": False}
        if self.progress:
            print(f"viscera reproduce: {name} ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        yield row
        row["wall_s"] = time.perf_counter() - t0
        self.rows.append(row)
        if self.progress:
            extra = " (from cache)" if row["cached"] else ""
            print(f"viscera reproduce: {name} done in {row['wall_s']:.1f} s{extra}", file=sys.stderr, flush=True)


def _free_dofs(problem) -> NDArray[np.bool_]:
    return ~np.asarray(problem.model().constrained, dtype=bool).ravel()


def _top_load(problem) -> tuple[int, NDArray[np.float64]]:
    """The paper's load node (the top surface node) and its unit inward normal."""
    from viscera.regions import top_surface_node
    from viscera.rom.creep import inward_normals

    node = int(top_surface_node(problem.mesh))
    if node not in set(problem.surface_nodes().tolist()):
        raise vc.BoundaryConditionError(f"the top surface node {node} is fixed or not on the surface; "
                                        "use a smaller end_fraction")
    return node, inward_normals(problem, [node])[0]


def full_static_solve(problem, node: int, force: NDArray, n_increments: int) -> tuple[NDArray[np.float64], float]:
    """The full elastic model under ``force`` [N] at ``node`` (ramped over ``n_increments``):
    displacement ``(n, 3)`` [m] and wall time [s] of the solve (model build excluded)."""
    load = vc.Load.nodal_force([int(node)], np.asarray(force, dtype=float).tolist(), vc.TimeFunction.ramp(0.0, 1.0))
    model = problem.model([load])
    state = model.new_state()
    solver = vc.Solver()
    t0 = time.perf_counter()
    solver.quasi_static(model, state, 1.0, 1.0 / n_increments)
    return np.asarray(state.displacement, dtype=np.float64), time.perf_counter() - t0


def _creep_cached(problem, store, name: str, node: int, force_n: float, cfg: ReproduceConfig, progress: bool):
    """One full viscoelastic creep run at ``node`` (``record_creep`` without the store's creep
    table, whose group per node holds the table's force only), cached in the store group ``name``.

    Returns (times [s], loaded-node displacement (T, 3) [m], ratio (T,), cached?)."""
    from viscera.rom.creep import record_creep

    settings = {"node": int(node), "force_n": float(force_n), "duration_s": float(cfg.creep_duration_s),
                "dt_s": float(cfg.creep_dt_s)}
    if store.has_group(name):
        arrays, attrs = store.read_group(name)
        if all(attrs.get(k) == v for k, v in settings.items()):
            return arrays["times_s"], arrays["displacement_m"], arrays["ratio"], True
    # one run: in this process (a cluster would only add its start-up time)
    t = record_creep(problem, [node], duration_s=cfg.creep_duration_s, dt_s=cfg.creep_dt_s, force_n=force_n,
                     roi_radius_m=cfg.roi_radius_m, scheduler="serial", progress=progress)
    store.write_group(name, {"times_s": t.times_s, "displacement_m": t.displacement_m[0], "ratio": t.ratio[0]},
                      settings)
    return t.times_s, t.displacement_m[0], t.ratio[0], False


def _spread_neighbours(ids: NDArray, points: NDArray, node: int, k: int = 3) -> list[int]:
    """Up to ``k`` ROI neighbours at spread distances (nearest, middle, farthest): the paper's
    N1, N2, N3 of Figure 6."""
    ids = np.asarray(ids, dtype=np.int64)
    if ids.size <= k:
        return ids.tolist()
    d = np.linalg.norm(points[ids] - points[node], axis=1)
    order = np.argsort(d, kind="stable")
    picks = np.unique(np.round(np.linspace(0, ids.size - 1, k)).astype(int))
    return ids[order[picks]].tolist()


def _paper_case(problem, store, top: int, direction: NDArray, cfg: ReproduceConfig, progress: bool):
    """The paper's own experiment, elastic: ``force_n`` along the inward normal at the top node,
    ramped in ``paper_increments`` increments (``viscera.rom.train.solve_case``). Cached in the
    store group ``reproduce/paper_case``.

    Returns (load factors (k,), displacements (k, 3n) [m], cached?)."""
    from viscera.rom.design import LoadCase
    from viscera.rom.train import solve_case

    name = "reproduce/paper_case"
    settings = {"node": int(top), "force_n": float(cfg.force_n), "increments": int(cfg.paper_increments),
                "direction": [float(v) for v in direction]}
    if store.has_group(name):
        arrays, attrs = store.read_group(name)
        if attrs == settings:
            return arrays["load_factors"], arrays["displacements"], True
    if progress:
        print(f"viscera reproduce: full elastic solve of the paper case ({cfg.paper_increments} increments)",
              file=sys.stderr, flush=True)
    case = LoadCase(0, int(top), tuple(float(v) for v in direction), float(cfg.force_n))  # type: ignore[arg-type]
    out = solve_case(problem, case, n_increments=cfg.paper_increments, tangents="none")
    store.write_group(name, {"load_factors": out["load_factors"], "displacements": out["displacements"]}, settings)
    return out["load_factors"], out["displacements"], False


def _tangent(problem, u: NDArray):
    """The tangent stiffness [N/m] at the displacement ``u`` (``(3n,)``), all dofs, as CSC."""
    import scipy.sparse as sps

    a = problem.model().assemble(np.asarray(u, dtype=np.float64).reshape(-1, 3), tangent=True)
    return sps.csc_matrix((a["data"], a["indices"], a["indptr"]), shape=a["shape"])


def reproduce(config: ReproduceConfig, out_dir: str | Path, *, problem=None, progress: bool = True) -> dict[str, Any]:
    """Runs the paper's experiments and writes the report into ``out_dir`` (see the module
    docstring). Returns the results document as written to ``out_dir/results.json``.

    Two reduced models are built, and both are reported:

    * the **paper protocol** (``liver_paper.vrom``): the snapshots are the solution of the paper's
      own experiment (1 N at the top node, ``paper_increments`` increments), the stiffness is
      chosen among the initial matrix and the tangents of those solution steps on the same
      experiment, as in the paper; it carries the creep table and the load levels of Figures 2, 6, 7;
    * the **design protocol** (``liver.vrom``, :func:`viscera.rom.build.build_reduced_model`):
      snapshots of a space-filling design of loads over the whole surface, the stiffness chosen on
      held-out cases: the model for arbitrary loads, validated on loads it has not seen.

    Args:
        config: the settings.
        out_dir: output directory; ``train.zarr`` in it (snapshots, creep and level runs, the paper
            case) makes a rerun resume.
        problem: an ``OrganProblem`` to use instead of the default liver at ``config.level``.
        progress: progress bars and phase lines on stderr.

    Raises:
        ValueError: a setting out of range (the message names it).
        viscera.rom.store.StoreMismatchError: ``out_dir/train.zarr`` holds other settings.
    """
    import scipy.linalg as sla

    from viscera.report import figures as F
    from viscera.report.html import write_html
    from viscera.rom.build import BuildConfig, build_reduced_model
    from viscera.rom.creep import record_creep
    from viscera.rom.levels import record_levels
    from viscera.rom.pod import method_of_snapshots
    from viscera.rom.problem import OrganProblem
    from viscera.rom.reduced_model import ReducedModel
    from viscera.rom.stiffness import reduce, select_stiffness
    from viscera.rom.store import SnapshotStore

    config.validate()
    cfg = config
    out = Path(out_dir)
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    load_before = list(os.getloadavg()) if hasattr(os, "getloadavg") else []
    t_start = time.perf_counter()
    phase = _Phases(progress)
    figures: list[dict[str, Any]] = []

    # -- problem: mesh, supports, the paper's load node ------------------------------------------
    with phase("problem"):
        if problem is None:
            problem = OrganProblem.default_liver(cfg.level)
        top, direction = _top_load(problem)
        points = problem.mesh.points
        n = problem.mesh.n_nodes
        free = _free_dofs(problem)
        force = cfg.force_n * direction
        f_vec = np.zeros(3 * n)
        f_vec[3 * top: 3 * top + 3] = force

    # -- design protocol: training, reduction, validation, creep, levels (resumable) -------------
    with phase("design model (build_reduced_model)") as row:
        bcfg = BuildConfig(level=cfg.level, n_cases=cfg.n_cases, n_increments=cfg.n_increments, n_modes=cfg.n_modes,
                           validation_cases=cfg.validation_cases, magnitude_n=cfg.magnitude_n,
                           creep_nodes=cfg.creep_nodes, creep_duration_s=cfg.creep_duration_s,
                           creep_dt_s=cfg.creep_dt_s, creep_force_n=cfg.force_n, roi_radius_m=cfg.roi_radius_m,
                           levels_n=tuple(cfg.levels_n), seed=cfg.seed, scheduler=cfg.scheduler,
                           n_workers=cfg.n_workers)
        rom_d, built = build_reduced_model(bcfg, out / "train.zarr", out / "liver.vrom", progress=progress,
                                           problem=problem)
        row["stages_s"] = built["timings_s"]
        row["cached"] = built["training"]["done"] == 0
        store = SnapshotStore.open(out / "train.zarr", problem)
        train_idx, val_idx = built["train_cases"], built["validation_cases"]
        K0 = store.initial_stiffness()
        k_d_init = reduce(K0, rom_d.basis)
        table_d = {r["name"]: r for r in built["stiffness_table"]}

    # -- the paper's experiment: full elastic solution, paper-protocol basis and stiffness --------
    with phase("paper protocol model") as row:
        lf, U, row["cached"] = _paper_case(problem, store, top, direction, cfg, progress)
        u_full = U[-1].reshape(n, 3)
        pod_p = method_of_snapshots(U.T)
        k_p = min(cfg.n_modes, pod_p.n_modes)
        B_p = pod_p.modes(k_p) * free[:, None]
        cand_p: dict[str, Any] = {"initial": K0}
        for k in range(lf.size):
            cand_p[f"tangent at {lf[k] * cfg.force_n:.3g} N"] = _tangent(problem, U[k])
        val_p = [(lf[k] * f_vec, U[k]) for k in range(lf.size)]
        sel_p = select_stiffness(B_p, cand_p, val_p, free)

    # -- creep: full viscoelastic runs at the top node (and the design model's nodes), small load ---
    with phase("creep") as row:
        nodes_c = [top, *[int(a) for a in (rom_d.creep.nodes if rom_d.creep is not None else []) if int(a) != top]]
        row["cached"] = all(store.has_group(f"creep/{a}") for a in nodes_c)
        creep = record_creep(problem, nodes_c, duration_s=cfg.creep_duration_s, dt_s=cfg.creep_dt_s,
                             force_n=cfg.force_n, roi_radius_m=cfg.roi_radius_m, store=store,
                             scheduler="serial" if len(nodes_c) == 1 else cfg.scheduler, n_workers=cfg.n_workers,
                             progress=progress)
        if top not in creep.nodes.tolist():
            raise vc.VisceraError(f"the creep run at the top node {top} failed: {creep.info.get('failed')}")
        t_small, u_small, r_small, c_small = _creep_cached(problem, store, f"reproduce/creep_small_{top}", top,
                                                           cfg.small_force_n, cfg, progress)
        row["cached"] = row["cached"] and c_small

    # -- load levels of the paper model; the model file ------------------------------------------
    with phase("load levels") as row:
        row["cached"] = all(store.has_group(f"levels/{a}") for a in creep.nodes.tolist())
        levels_p = record_levels(problem, creep.nodes, cfg.levels_n, B_p, sel_p.reduced[sel_p.best],
                                 directions=creep.directions, initial_stiffness=K0, store=store,
                                 scheduler="serial" if creep.nodes.size == 1 else cfg.scheduler,
                                 n_workers=cfg.n_workers, progress=progress)
        rom_p = ReducedModel.create(
            problem, B_p, sel_p.reduced[sel_p.best], stiffness_name=sel_p.best, eigenvalues=pod_p.eigenvalues,
            creep=creep, levels=levels_p,
            provenance={"store": str(store.path.resolve()), "protocol": "paper: snapshots of the paper case",
                        "paper_case": {"node": top, "force_n": cfg.force_n, "increments": int(lf.size)},
                        "stiffness_table": [{k: v for k, v in r.items()} for r in sel_p.table],
                        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                        "element": problem.element, "by": "viscera reproduce"})
        rom_p_path = rom_p.save(out / "liver_paper.vrom")

    # -- the paper case: full vs reduced ------------------------------------------------------------
    with phase("paper case"):
        def red(B: NDArray, k_r: NDArray) -> NDArray:
            return (B @ sla.solve(k_r, B.T @ f_vec, assume_a="sym")).reshape(n, 3)

        fields = {"p_init": red(B_p, sel_p.reduced["initial"]), "p_best": red(B_p, sel_p.reduced[sel_p.best]),
                  "d_init": red(rom_d.basis, k_d_init), "d_best": rom_d.solve(f_vec)}
        norm_full = float(np.linalg.norm(u_full))

        def errs(u: NDArray) -> dict[str, float]:
            e = u - u_full
            return {"rel_l2_pct": 100.0 * float(np.linalg.norm(e)) / norm_full,
                    "max_nodal_error_mm": _MM * float(np.linalg.norm(e, axis=1).max()),
                    "max_displacement_mm": _MM * float(np.linalg.norm(u, axis=1).max()),
                    "loaded_node_mm": _MM * float(np.linalg.norm(u[top]))}

    # -- half load: full viscoelastic vs reduced linear / interpolated ------------------------------
    with phase("half load") as row:
        t_half, u_half, _, row["cached"] = _creep_cached(problem, store, f"reproduce/creep_half_{top}", top,
                                                         cfg.half_force_n, cfg, progress)
        f_half = cfg.half_force_n * direction
        lin = np.array([np.linalg.norm(rom_p.solve_nodal(top, f_half, t=float(t))[top]) for t in t_half])
        itp = np.array([np.linalg.norm(rom_p.solve_nodal(top, f_half, t=float(t), interpolate_levels=True)[top])
                        for t in t_half])
        full_half = np.linalg.norm(u_half, axis=1)

    # -- timing -------------------------------------------------------------------------------------
    with phase("timing"):
        full_times = [full_static_solve(problem, top, force, cfg.paper_increments)[1] for _ in range(cfg.full_repeats)]
        full_s = float(np.median(full_times))
        roms = {"p_init": replace(rom_p, k_r=sel_p.reduced["initial"], stiffness_name="initial"), "p_best": rom_p,
                "d_init": replace(rom_d, k_r=k_d_init, stiffness_name="initial"), "d_best": rom_d}
        timing = {}
        for key, m in roms.items():
            timing[key] = {r["key"]: r for r in reduced_step_timings(m, top, force, n_steps=cfg.timing_steps,
                                                                     progress=progress and key == "d_best")}

    # -- figures, JSON, HTML --------------------------------------------------------------------------
    with phase("report"):
        full_top_mm = _MM * float(np.linalg.norm(u_full[top]))
        labels = {"p_init": ("reduced, paper protocol, initial K", sel_p, "initial", k_p),
                  "p_best": ("reduced, paper protocol, best K", sel_p, sel_p.best, k_p),
                  "d_init": ("reduced, design protocol, initial K", None, "initial", rom_d.n_modes),
                  "d_best": ("reduced, design protocol, best K", None, rom_d.stiffness_name, rom_d.n_modes)}
        table = [{"key": "full", "model": f"full FEM ({problem.element}, {n} nodes)", "stiffness": "Newton",
                  "modes": 3 * n, "rel_l2_pct": 0.0, "max_nodal_error_mm": 0.0,
                  "max_displacement_mm": _MM * float(np.linalg.norm(u_full, axis=1).max()),
                  "loaded_node_mm": full_top_mm, "time_per_solve_s": full_s, "rate_hz": 1.0 / full_s,
                  "validation_l2_pct": 0.0}]
        for key, (label, sel, kname, modes) in labels.items():
            vrow = (sel.row(kname) if sel is not None else table_d[kname])
            table.append({"key": key, "model": f"{label} ({modes} modes)", "stiffness": kname, "modes": modes,
                          **errs(fields[key]), "time_per_solve_s": timing[key]["api"]["median_s"],
                          "rate_hz": timing[key]["api"]["rate_hz"], "validation_l2_pct": vrow["l2_error_pct"]})

        # creep of N and of spread neighbours; the replay is N's ratio for every node
        row_top = int(np.flatnonzero(creep.nodes == top)[0])
        times = creep.times_s
        full_top = np.linalg.norm(creep.displacement_m[row_top], axis=1)
        replay_top = np.array([np.linalg.norm(rom_p.solve_nodal(top, force, t=float(t))[top]) for t in times])
        replay_ratio = replay_top / replay_top[0]
        ids, nratio = creep.neighbours.get(top, (np.empty(0, np.int64), np.empty((0, times.size))))
        picks = _spread_neighbours(ids, points, top)
        nodes_rows = [{"label": "N", "node": top, "distance_mm": 0.0, "instant_mm": _MM * full_top[0],
                       "final_mm": _MM * full_top[-1], "ratio_full": float(creep.ratio[row_top][-1]),
                       "ratio_reduced": float(replay_ratio[-1]), "final_reduced_mm": _MM * replay_top[-1]}]
        for j, a in enumerate(picks, start=1):
            k = int(np.flatnonzero(ids == a)[0])
            nodes_rows.append({"label": f"N{j}", "node": int(a),
                               "distance_mm": _MM * float(np.linalg.norm(points[a] - points[top])),
                               "ratio_full": float(nratio[k][-1]), "ratio_reduced": float(replay_ratio[-1])})
        prony = problem.material.prony()
        terms = prony.terms if prony is not None else []
        g_inf = float(prony.g_inf) if prony is not None else 1.0
        r_top = creep.ratio[row_top]
        late = times >= 0.9 * times[-1]
        creep_doc = {
            "node": top, "force_n": cfg.force_n, "duration_s": cfg.creep_duration_s, "dt_s": cfg.creep_dt_s,
            "g_inf": g_inf, "inv_g_inf": 1.0 / g_inf,
            "linear_ratio_end": float(linear_creep_ratio(terms, cfg.creep_duration_s)),
            "ratio_loaded_full": float(r_top[-1]),
            "late_growth_share": float((r_top[-1] - r_top[late][0]) / max(r_top[-1] - 1.0, 1e-300)),
            "recorded_nodes": creep.nodes.tolist(), "roi_radius_mm": _MM * cfg.roi_radius_m,
            "n_neighbours": int(ids.size), "nodes": nodes_rows,
            "small_load": {"force_n": cfg.small_force_n, "ratio": float(r_small[-1]),
                           "instant_mm": _MM * float(np.linalg.norm(u_small[0]))},
            "curves": {"times_s": times, "full_mm": _MM * full_top, "reduced_mm": _MM * replay_top,
                       "small_ratio": r_small, "linear_theory_ratio": linear_creep_ratio(terms, times)},
        }
        half_final = {"full": _MM * full_half[-1], "linear": _MM * lin[-1], "interpolated": _MM * itp[-1]}
        half_doc = {
            "force_n": cfg.half_force_n, "unit_force_n": cfg.force_n, "levels_n": list(cfg.levels_n),
            "half_is_a_level": bool(np.any(np.isclose(cfg.levels_n, cfg.half_force_n))),
            "model": "paper protocol, best K, creep replay",
            "final_mm": half_final,
            "instant_mm": {"full": _MM * full_half[0], "linear": _MM * lin[0], "interpolated": _MM * itp[0]},
            "unit_final_mm": {"full": _MM * full_top[-1], "reduced": _MM * replay_top[-1]},
            "unit_ratio": float(r_top[-1]),
            "error_vs_full_pct": {k: 100.0 * abs(half_final[k] - half_final["full"]) / half_final["full"]
                                  for k in ("linear", "interpolated")},
            "curves": {"times_s": t_half, "full_mm": _MM * full_half, "linear_mm": _MM * lin,
                       "interpolated_mm": _MM * itp},
        }
        bench_rows = [{"key": "full", "what": f"full FEM static solve ({cfg.paper_increments} increments, {n} nodes)",
                       "median_s": full_s, "p90_s": float(np.percentile(full_times, 90)), "rate_hz": 1.0 / full_s,
                       "n": len(full_times)}]
        bench_rows += [{k: r[k] for k in ("key", "what", "median_s", "p90_s", "rate_hz", "n")}
                       for r in timing["d_best"].values()]

        # Figures ---------------------------------------------------------------------------------
        tri = problem.boundary_faces()
        F.creep_curve(fig_dir / "fig2_creep.png", times, full_top, force_n=cfg.force_n, node=top,
                      reduced_m=replay_top, hold_s=cfg.creep_duration_s, g_inf=g_inf)
        figures.append({"id": "fig2", "file": "figures/fig2_creep.png", "title": "Figure 2: creep of the loaded node",
                        "caption": f"{cfg.force_n:g} N step at the top node {top}, held {cfg.creep_duration_s:g} s: the "
                                   f"full viscoelastic model (dt {cfg.creep_dt_s:g} s) and the reduced model (paper "
                                   f"protocol, best K) with its creep replay. Creep ratio {r_top[-1]:.3g}; linear "
                                   f"viscoelasticity gives {creep_doc['linear_ratio_end']:.3g} at the end of the hold."})
        F.eigenvalue_spectrum(fig_dir / "fig3_eigenvalues.png",
                              [("paper protocol (the experiment's increments)", pod_p.eigenvalues, k_p),
                               ("design protocol (loads over the surface)", np.asarray(built["eigenvalues"]),
                                rom_d.n_modes)])
        figures.append({"id": "fig3", "file": "figures/fig3_eigenvalues.png", "title": "Figure 3: eigenvalue spectrum",
                        "caption": f"Eigenvalues of C = Q^T Q / N: paper protocol from the {lf.size} increments of the "
                                   f"paper case; design protocol from {len(train_idx)} training cases x "
                                   f"{cfg.n_increments} increments. Filled markers: the retained modes."})
        vmax = _MM * max(float(np.linalg.norm(u, axis=1).max()) for u in (u_full, fields["p_init"], fields["p_best"]))
        F.surface_fields(fig_dir / "fig4_fields_paper_case.png", points, tri,
                         [F.SurfacePanel("full FEM", u_full), F.SurfacePanel("reduced, initial K", fields["p_init"]),
                          F.SurfacePanel("reduced, best K", fields["p_best"])],
                         title=f"{cfg.force_n:g} N at the top node {top}: paper protocol (deformed, true scale)",
                         loaded_node=top, force_m=force, vmax_mm=vmax)
        figures.append({"id": "fig4", "file": "figures/fig4_fields_paper_case.png",
                        "title": "Figure 4: displacement fields of the paper case",
                        "caption": f"|u| on the surface, one colour scale. Relative L2 error: initial K "
                                   f"{table[1]['rel_l2_pct']:.3g} %, best K ({sel_p.best}) {table[2]['rel_l2_pct']:.3g} %."})
        per_case = table_d[rom_d.stiffness_name]["per_case_pct"]
        worst = int(np.argmax(per_case))
        wcase = store.case(val_idx[worst])
        f_w = wcase.force * wcase.load_factors[-1]
        u_w = wcase.displacements[-1].reshape(n, 3)
        u_wr = rom_d.solve(f_w)
        F.surface_fields(fig_dir / "fig5_fields_validation.png", points, tri,
                         [F.SurfacePanel("full FEM", u_w), F.SurfacePanel("reduced, best K", u_wr),
                          F.SurfacePanel("|reduced - full|", u_wr - u_w)],
                         title=f"held-out case {val_idx[worst]}: design protocol (deformed, true scale)",
                         loaded_node=wcase.case.node, force_m=f_w.reshape(n, 3)[wcase.case.node])
        figures.append({"id": "fig5", "file": "figures/fig5_fields_validation.png",
                        "title": "Figure 5: displacement fields of a held-out case",
                        "caption": f"The design-protocol model ({rom_d.n_modes} modes, {rom_d.stiffness_name}) on the "
                                   f"held-out case with its largest error ({per_case[worst]:.3g} % relative L2; "
                                   f"{wcase.case.magnitude_n:.3g} N at node {wcase.case.node}); right: the error."})
        curves6 = [F.Curve("N (full)", times, r_top)]
        for j, a in enumerate(picks, start=1):
            k = int(np.flatnonzero(ids == a)[0])
            curves6.append(F.Curve(f"N{j} (full, {nodes_rows[j]['distance_mm']:.3g} mm)", times, nratio[k]))
        curves6.append(F.Curve("reduced replay (N and neighbours)", times, replay_ratio, "--"))
        curves6.append(F.Curve(f"N at {cfg.small_force_n:g} N (full)", t_small, r_small, "-."))
        curves6.append(F.Curve("linear viscoelasticity J(t)/J(0)", times, linear_creep_ratio(terms, times), ":"))
        F.neighbour_creep(fig_dir / "fig6_neighbours.png", curves6, reference=1.0 / g_inf,
                          reference_label=f"1/g_inf = {1 / g_inf:.3g}")
        figures.append({"id": "fig6", "file": "figures/fig6_neighbours.png",
                        "title": "Figure 6: creep of the loaded node and its neighbours",
                        "caption": f"Creep ratio u(t)/u(0+) of N = {top} and of neighbours within "
                                   f"{_MM * cfg.roi_radius_m:g} mm ({ids.size} in the ROI, three at spread distances "
                                   f"shown) under {cfg.force_n:g} N, and of N under {cfg.small_force_n:g} N."})
        F.half_load(fig_dir / "fig7_half_load.png",
                    [F.Curve("full FEM (viscoelastic)", t_half, full_half),
                     F.Curve("reduced, linear scaling", t_half, lin, "--"),
                     F.Curve("reduced, level interpolation", t_half, itp, "-.")],
                    force_n=cfg.half_force_n, unit_force_n=cfg.force_n,
                    bars={f"full {cfg.force_n:g} N": full_top[0], f"reduced {cfg.force_n:g} N": replay_top[0],
                          f"full {cfg.half_force_n:g} N": full_half[0], "linear": lin[0], "interpolated": itp[0]},
                    bars_label="|u| at t = 0+ [mm]")
        figures.append({"id": "fig7", "file": "figures/fig7_half_load.png", "title": "Figure 7: half load",
                        "caption": f"{cfg.half_force_n:g} N at the top node: the full viscoelastic model, and the "
                                   f"reduced model (paper protocol, creep replay) scaled linearly from its "
                                   f"{cfg.force_n:g} N response or interpolated between the load levels "
                                   f"{', '.join(f'{v:g}' for v in cfg.levels_n)} N."})

        mesh_doc = {"level": cfg.level, "n_nodes": n, "n_tets": problem.mesh.n_tets, "n_dofs": 3 * n,
                    "n_free_dofs": int(free.sum()), "n_fixed": int(problem.fixed.size),
                    "n_surface_nodes": int(problem.surface_nodes().size), "n_surface_triangles": int(tri.shape[0]),
                    "element": problem.element, "material": problem.material.name, "sha256": problem.mesh.sha256()}
        results: dict[str, Any] = {
            "schema": SCHEMA,
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "viscera_version": vc.__version__,
            "config": cfg.to_dict(),
            "machine": {"cpus": os.cpu_count(), "load_average": load_before, "python": platform.python_version(),
                        "platform": platform.platform()},
            "mesh": mesh_doc,
            "load": {"node": top, "force_n": cfg.force_n, "direction": direction, "hold_s": cfg.creep_duration_s,
                     "roi_radius_mm": _MM * cfg.roi_radius_m},
            "pod": {"eigenvalues_m2": pod_p.eigenvalues, "energy": pod_p.energy, "n_snapshots": pod_p.n_snapshots,
                    "n_modes": k_p, "protocol": "paper",
                    "design": {"eigenvalues_m2": built["eigenvalues"], "energy": built["energy"],
                               "n_modes": rom_d.n_modes, "n_train_cases": len(train_idx),
                               "n_validation_cases": len(val_idx)}},
            "stiffness": {"best": sel_p.best, "candidates": sel_p.table, "protocol": "paper (in-sample, as the paper)",
                          "design": {"best": rom_d.stiffness_name, "candidates": built["stiffness_table"],
                                     "validated_on": "held-out cases"}},
            "table": table,
            "creep": creep_doc,
            "half_load": half_doc,
            "benchmark": {"rows": bench_rows, "dt_s": 1e-3, "model": "design protocol, best K",
                          "note": "Median over many steps, force held at the top node, creep ratio evaluated "
                                  "each step; the full model's time is one nonlinear static solve."},
            "figures": figures,
            "files": {"report": "report.html", "results": "results.json", "reduced_model": "liver.vrom",
                      "paper_model": rom_p_path.name, "store": "train.zarr"},
        }
        results["phenomena"] = assess_phenomena(results)
        results["phases"] = phase.rows  # the report phase's own row is appended when it ends
    results["wall_s"] = time.perf_counter() - t_start
    doc = write_results(out / "results.json", results)
    write_html(out / "report.html", doc)
    return doc
