"""The founding paper's claims, each tested against this run's numbers.

:func:`assess_phenomena` reads the results document and returns one entry per claim: the claim,
the paper's numbers, ours, the criterion and the verdict (``shown``: True, False, or None when the
inputs are missing). The verdict follows from the numbers printed beside it and from the criterion
stated with it; the thresholds are the module constants below. Claims about validation use the
**test** sets only (loads no choice has seen); in-sample evidence is labelled so.

The creep theory (:func:`linear_creep_ratio`, :func:`remaining_creep_fraction`) is exact for a
linear viscoelastic solid with the paper's Prony series; a small load on the nonlinear model must
follow it (checked end to end).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["PAPER", "linear_creep_ratio", "remaining_creep_fraction", "assess_phenomena", "EIGEN_RATIO_DECADES",
           "BEST_K_MIN_GAIN", "SMALL_LOAD_TOL", "NEIGHBOUR_TOL", "SCALE_TOL", "CREEP_REMAINING_TOL"]

#: The paper's numbers (docs/paper.md), shown beside ours.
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

#: eigenvalue decay: each of our ratios lambda_1/lambda_2, lambda_2/lambda_3 within this many decades
#: of the paper's (8e5/352 = 2.3e3, 352/0.21 = 1.7e3)
EIGEN_RATIO_DECADES = 1.0
#: a better stiffness: the L2 error must fall by at least this fraction (the paper: 22 % -> 17 %, 0.23)
BEST_K_MIN_GAIN = 0.10
#: small-load creep: the ratio within this relative distance of linear viscoelasticity's J(T)/J(0)
SMALL_LOAD_TOL = 0.10
#: neighbours: every neighbour's creep growth rho_j(T) - 1 within this fraction of the loaded node's
NEIGHBOUR_TOL = 0.25
#: creep scaling: the creep ratio at the half load within this relative distance of the unit-force ratio
SCALE_TOL = 0.10
#: creep over: at most this fraction of the t -> infinity creep still to come at the end of the hold
CREEP_REMAINING_TOL = 0.02

_MM = 1e3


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


def remaining_creep_fraction(terms: Sequence[tuple[float, float]], t_s: float) -> float:
    """The fraction of the total creep still to come at ``t_s`` [s] for linear viscoelasticity:
    ``(J(inf) - J(t)) / (J(inf) - J(0))`` with ``J(inf) = 1 / g_inf`` (:func:`linear_creep_ratio`).
    The paper's series at 20 s: about 0.07, i.e. creep is not over. 0 for an elastic material."""
    g = [float(a) for a, _ in terms]
    if not g:
        return 0.0
    j_inf = 1.0 / (1.0 - sum(g))
    return float((j_inf - float(linear_creep_ratio(terms, t_s))) / (j_inf - 1.0))


def _rows(r: dict[str, Any]) -> dict[tuple[str, str], dict[str, Any]]:
    return {(e.get("model"), e.get("set")): e for e in r.get("evaluation", [])}


def assess_phenomena(r: dict[str, Any]) -> list[dict[str, Any]]:
    """For each claim of the paper: the paper's numbers, ours, and whether our run shows it.

    Reads the results document ``r`` (keys ``pod``, ``stiffness``, ``evaluation``, ``paper_case``,
    ``creep``, ``half_load``, ``models``, ``benchmark``); a claim whose inputs are missing is
    listed with ``shown = None``. Every entry: ``id``, ``claim``, ``paper``, ``ours``, ``shown``,
    ``criterion`` and ``evidence`` (the set or measurement the verdict rests on).
    """
    out: list[dict[str, Any]] = []

    def add(pid: str, claim: str, paper: str, ours: str, shown: bool | None, criterion: str, evidence: str) -> None:
        out.append({"id": pid, "claim": claim, "paper": paper, "ours": ours, "shown": shown,
                    "criterion": criterion, "evidence": evidence})

    # Figure 3: the paper quotes the spectrum of its experiment's snapshots: compare like with like.
    p1, p2, p3 = PAPER["eigenvalues"]
    q1p, q2p = p1 / p2, p2 / p3
    paper_txt = f"{p1:.3g}, {p2:.3g}, {p3:.3g} (ratios {q1p:.2g} and {q2p:.2g})"
    lam = [v * _MM**2 for v in r.get("pod", {}).get("eigenvalues_m2", [])]
    if len(lam) >= 3 and lam[1] > 0 and lam[2] > 0:
        q1, q2 = lam[0] / lam[1], lam[1] / lam[2]
        d1, d2 = math.log10(q1 / q1p), math.log10(q2 / q2p)
        add("eigen_decay", "The Karhunen-Loeve eigenvalues fall off as steeply as the paper's", paper_txt,
            f"{lam[0]:.3g}, {lam[1]:.3g}, {lam[2]:.3g} mm^2 (ratios {q1:.2g} and {q2:.2g}: {10 ** d1:.2g}x and "
            f"{10 ** d2:.2g}x the paper's)",
            bool(abs(d1) <= EIGEN_RATIO_DECADES and abs(d2) <= EIGEN_RATIO_DECADES),
            f"each ratio within {EIGEN_RATIO_DECADES:g} decade of the paper's", "paper protocol snapshots")
    else:
        add("eigen_decay", "The Karhunen-Loeve eigenvalues fall off as steeply as the paper's", paper_txt,
            "fewer than 3 non-null eigenvalues", None, "needs 3 eigenvalues", "paper protocol snapshots")

    st = r.get("stiffness", {})
    cands = {c["name"]: c for c in st.get("candidates", [])}
    if "initial" in cands and st.get("best") in cands:
        e0, eb = cands["initial"]["l2_error_pct"], cands[st["best"]]["l2_error_pct"]
        add("best_k", "A tangent stiffness from the solution steps beats the initial stiffness (in-sample, as the paper)",
            f"L2 error {PAPER['l2_initial_pct']:g} % (initial K) -> {PAPER['l2_best_pct']:g} % (best K)",
            f"mean L2 error {e0:.3g} % -> {eb:.3g} % (best: {st['best']}; {len(cands)} candidates)",
            bool(st["best"] != "initial" and eb <= (1 - BEST_K_MIN_GAIN) * e0),
            f"the best candidate is a tangent with a mean L2 error at least {100 * BEST_K_MIN_GAIN:g} % below the "
            "initial K's",
            "in-sample: the paper case's own increments (trained and selected on them)")

    ev = _rows(r)
    d = st.get("design", {})
    tests = [s for s in ("test_patch", "paper") if ("d_init", s) in ev and ("d_best", s) in ev]
    if d.get("best") == "initial":
        add("best_k_design", "A tangent stiffness beats the initial stiffness on loads no choice has seen",
            f"{PAPER['l2_initial_pct']:g} % -> {PAPER['l2_best_pct']:g} % (in-sample)",
            f"the select set chose the initial K over {len(d.get('candidates', [])) - 1} tangents", False,
            "the selected K is a tangent and beats the initial K on every test set", "select set")
    elif d.get("best") and tests:
        e0 = [ev[("d_init", s)]["l2_pct"] for s in tests]
        eb = [ev[("d_best", s)]["l2_pct"] for s in tests]
        add("best_k_design", "A tangent stiffness beats the initial stiffness on loads no choice has seen",
            f"{PAPER['l2_initial_pct']:g} % -> {PAPER['l2_best_pct']:g} % (in-sample)",
            f"selected on the select set: {d['best']}; test L2 " + ", ".join(
                f"{s}: {a:.3g} % (initial) vs {b:.3g} % (selected)" for s, a, b in zip(tests, e0, eb)),
            bool(d["best"] != "initial" and all(b <= (1 - BEST_K_MIN_GAIN) * a for a, b in zip(e0, eb))),
            f"the selected K is a tangent whose L2 error is at least {100 * BEST_K_MIN_GAIN:g} % below the initial "
            "K's on every test set", "test sets")

    pc = r.get("paper_case", {})
    if pc.get("full_loaded_mm") and pc.get("reduced_loaded_mm", {}).get("p_best") is not None:
        uf, ub = pc["full_loaded_mm"], pc["reduced_loaded_mm"]["p_best"]
        add("reduced_softer", "Under the constant force the improved reduced model moves more than the full model",
            f"full {PAPER['full_mm']:g} mm, reduced {PAPER['reduced_mm']:g} mm",
            f"loaded node along the force: full {uf:.3g} mm, reduced (paper protocol, best K) {ub:.3g} mm",
            bool(ub > uf), "reduced > full", "paper case (in-sample for this model)")

    c = r.get("creep", {})
    inv_g = c.get("inv_g_inf")
    small = c.get("small_load", {})
    if small and c.get("linear_ratio_end") is not None:
        jt, rs = c["linear_ratio_end"], small["ratio"]
        add("creep_small_load", "For small loads the creep ratio follows linear viscoelasticity (-> 1/g_inf)",
            f"1/g_inf = {inv_g:.3g} (g_inf = 0.3461)",
            f"{small['force_n']:g} N: u(T)/u(0+) = {rs:.3g}; linear theory at T = {c['duration_s']:g} s: {jt:.3g} "
            f"(-> {inv_g:.3g} as t -> inf)",
            bool(abs(rs - jt) <= SMALL_LOAD_TOL * jt), f"within {100 * SMALL_LOAD_TOL:g} % of J(T)/J(0)",
            "full viscoelastic run at the small load")
        rl = c.get("ratio_loaded_full")
        if rl is not None:
            add("creep_nonlinear", f"At the paper's {c.get('force_n', 1):g} N the nonlinear material creeps less",
                "docs/paper.md caution: about 1.6 on a locked mesh, below 1/g_inf = 2.89",
                f"{c.get('force_n', 1):g} N: {rl:.3g}; {small['force_n']:g} N: {rs:.3g}", bool(rl < rs),
                "ratio at the paper's force < ratio at the small force", "full viscoelastic runs")
    nodes = c.get("nodes", [])
    loaded = [n for n in nodes if n.get("label") == "N"]
    nbrs = [n for n in nodes if n.get("label") != "N"]
    if loaded and nbrs:
        gN = loaded[0]["ratio_full"] - 1.0
        dev = max(abs((n["ratio_full"] - 1.0) - gN) / gN for n in nbrs) if gN > 0 else float("inf")
        add("neighbours_creep", "The ROI neighbours creep with the loaded node",
            "Figure 6: N, N1, N2, N3 creep alike",
            f"creep growth u(T)/u(0+) - 1: N {gN:.3g}, "
            + ", ".join(f"{n['label']} {n['ratio_full'] - 1:.3g}" for n in nbrs) + f" (largest deviation {100 * dev:.3g} %)",
            bool(dev <= NEIGHBOUR_TOL), f"every neighbour's growth within {100 * NEIGHBOUR_TOL:g} % of N's",
            "full viscoelastic run")
    if c.get("remaining_linear") is not None:
        rem = c["remaining_linear"]
        late = c.get("late_growth_share")
        add("creep_over", f"Creep is over by the end of the {c.get('duration_s', 20):g} s hold",
            "assumed: creep over after 20 s",
            f"linear theory (the Prony series): {100 * rem:.3g} % of the t -> inf creep is still to come at "
            f"{c.get('duration_s', 20):g} s" + (f"; measured at {c.get('force_n', 1):g} N: {100 * late:.3g} % of the "
                                                  "creep so far came in the last 10 % of the hold" if late is not None else ""),
            bool(rem <= CREEP_REMAINING_TOL), f"at most {100 * CREEP_REMAINING_TOL:g} % of the creep still to come",
            "Prony series (exact linear theory)")

    h = r.get("half_load", {})
    fi, ff = h.get("instant_mm", {}), h.get("final_mm", {})
    if {"full", "linear", "interpolated"} <= set(fi):
        # The paper's 5.28 / 2.7 / 2.25 / 2.1 mm are elastic values: compare at t = 0+.
        full, lin, itp = fi["full"], fi["linear"], fi["interpolated"]
        levels = ", ".join(f"{v:g}" for v in h.get("levels_n", []))
        if h.get("half_is_a_level"):
            add("half_interp", "At half load, interpolating stored load levels beats linear scaling",
                f"full {PAPER['half_full_mm']:g}, interpolated {PAPER['half_interp_mm']:g}, linear "
                f"{PAPER['half_linear_mm']:g} mm",
                f"{h.get('force_n'):g} N is a fitted level ({levels} N): the interpolation is exact there by "
                "construction", None, "needs a load level that was not fitted", "—")
        else:
            add("half_interp", "At half load, interpolating stored load levels beats linear scaling",
                f"full {PAPER['half_full_mm']:g}, interpolated {PAPER['half_interp_mm']:g}, linear "
                f"{PAPER['half_linear_mm']:g} mm",
                f"{h.get('force_n'):g} N (not a fitted level; levels {levels} N, exact at those by construction), "
                f"t = 0+: full {full:.3g}, interpolated {itp:.3g}, linear {lin:.3g} mm",
                bool(abs(itp - full) < abs(lin - full)), "|interpolated - full| < |linear - full| (elastic, t = 0+)",
                "full model at a load level that was not fitted")
        add("half_linear_over", "Linear scaling of the reduced 1 N response over-predicts the half load",
            f"{PAPER['half_linear_mm']:g} mm > {PAPER['half_full_mm']:g} mm (the reduced 1 N response, "
            f"{PAPER['reduced_mm']:g} mm, was itself {100 * (PAPER['reduced_mm'] / PAPER['full_mm'] - 1):.2g} % above "
            "the full model's)",
            f"{lin:.3g} mm (linear) vs {full:.3g} mm (full) at t = 0+", bool(lin > full), "linear > full",
            "full model at the half load")
        uu = h.get("unit_instant_full_mm")
        if uu:
            ratio = full / (0.5 * uu) if h.get("unit_force_n") else float("nan")
            add("half_stiffening",
                "The liver law stiffens, so the full 1 N response scaled down under-predicts the half load",
                f"full {PAPER['full_mm']:g} mm at 1 N, {PAPER['half_full_mm']:g} mm at 0.5 N: "
                f"{PAPER['half_full_mm'] / (0.5 * PAPER['full_mm']):.3g} x the scaled value (below 1: the paper's "
                "full model responds as a softening one)",
                f"full {uu:.3g} mm at {h.get('unit_force_n'):g} N, {full:.3g} mm at {h.get('force_n'):g} N: "
                f"{ratio:.3g} x the scaled value", bool(ratio > 1.0),
                "u(F/2) > u(F)/2 (secant compliance falls with load)", "full model, elastic (t = 0+)")
    if {"full", "interpolated"} <= set(ff) and fi.get("full"):
        rh = ff["full"] / fi["full"]
        ru = h.get("unit_ratio")
        if ru:
            add("creep_scales", "The unit-force creep curve scales the reduced response at other loads",
                "the method's assumption (online: reduced displacement x stored unit-force creep)",
                f"creep ratio at {h.get('force_n'):g} N {rh:.3g} vs {ru:.3g} at {h.get('unit_force_n'):g} N; "
                f"end of hold: full {ff['full']:.3g} mm, interpolated + replay {ff['interpolated']:.3g} mm",
                bool(abs(rh - ru) <= SCALE_TOL * ru), f"ratios within {100 * SCALE_TOL:g} %", "full viscoelastic runs")

    models = [m for m in r.get("models", []) if m.get("reduced") and m.get("rate_hz")]
    bench = {row.get("key"): row for row in r.get("benchmark", {}).get("rows", [])}
    if models:
        slow = min(models, key=lambda m: m["rate_hz"])
        base = []
        for key, name in (("full_nonlinear", "full nonlinear"), ("full_linear", "pre-factorised full linear"),
                          ("linear_response", "precomputed linear response")):
            if key in bench and bench[key].get("rate_hz"):
                base.append(f"{name} {bench[key]['rate_hz']:.3g} Hz ({slow['rate_hz'] / bench[key]['rate_hz']:.3g}x)")
        add("rate", "The reduced models run at haptic rates",
            f"{PAPER['rate_hz']:g} Hz (haptics needs 400-1000 Hz)",
            "; ".join(f"{m['label']}: {m['rate_hz']:.3g} Hz" for m in models)
            + (f". Slowest reduced model against the baselines: {', '.join(base)}" if base else ""),
            bool(slow["rate_hz"] >= PAPER["rate_hz"]), f"every reduced model's median step rate >= {PAPER['rate_hz']:g} Hz",
            "same-run medians")
    return out
