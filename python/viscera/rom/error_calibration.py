"""The error check's threshold, calibrated on a model's SELECTION cases when it is built.

The online error check (``viscera._core.ErrorCheck``, crates/viscera-core/src/rom/error_check.rs)
estimates a reduced state's relative field error by one Newton step of the full model,
e = |delta| / |u + delta|. To first order that is the error itself, but its scale is off by a
factor that depends on the model (the modified Newton step with the initial tangent K_0 mis-scales
states where the liver law has stiffened: estimate / truth 1.1-1.8 measured, docs/reduction.md).
A user should be told when the error exceeds ``target`` (5 %, the loop's default threshold), so the
threshold the loop compares the estimate with is chosen on cases the model was not trained on,
the design's selection cases (never its test cases), from the two rules of docs/reduction.md:

* *ratio rule*: ``target x median(estimate / truth)`` over the selection records, the estimate's
  scale corrected;
* *no-miss rule*: the smallest estimate of a selection record whose true error exceeds ``target``
  (every such record is then flagged).

The calibrated threshold is the smaller of the two (a false alarm costs a warning, a missed one
costs a wrong force in a hand), written into the ``.vrom`` (``hyper["error_check"]``) and read by
the viewer, ``demo`` and ``serve`` (``viewer.sources.error_check_for``). Only ramp records are used:
the check's elastic residual does not see the QLV history, so on held records it also counts the
creep (docs/reduction.md), which would bias the scale.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from viscera.rom import probe_design as pd
from viscera.rom.probe_metrics import field_l2_error
from viscera.rom.probe_run import ProbeRecord, case_loads, run_probe_case

__all__ = ["default_target", "selection_readings", "calibrate_threshold", "calibrate_error_check"]


def default_target() -> float:
    """The relative field error a user must be told about: the loop's default threshold
    (``viscera._core.DEFAULT_ERROR_THRESHOLD``, 0.05), one owner in the Rust core."""
    from viscera._core import DEFAULT_ERROR_THRESHOLD

    return float(DEFAULT_ERROR_THRESHOLD)


def selection_readings(check: Any, runtime: Any, problem: Any, cases: Sequence[pd.ProbeCase],
                       references: Mapping[int, NDArray[np.float64]], protocol: pd.ProbeProtocol, k: float, *,
                       tangent: str = "initial", progress: bool = False) -> tuple[NDArray, NDArray]:
    """``(estimates, truths)`` at every ramp record of ``cases``: the check's estimate of the
    reduced state (``runtime`` stepped by :func:`run_probe_case`) under that record's load, and its
    true field L2 error against ``references[case.index]`` ``(R, 3n)`` [m] (the full model). An
    estimate that cannot be evaluated (an inverted element of the reduced field) is ``inf``: it
    counts as over any threshold, as the loop counts a failed check."""
    from viscera.progress import progress as bar

    est, truth = [], []
    with bar(total=len(cases), desc="calibrate: error check on the selection cases", unit="case",
             enabled=progress) as b:
        for c in cases:
            ref = np.asarray(references[c.index], dtype=np.float64)
            seen: list[ProbeRecord] = []
            run_probe_case(runtime, problem, c, protocol, k, on_record=seen.append)
            for j, rec in enumerate(seen[: protocol.n_ramp]):
                try:
                    e = float(check.estimate(rec.u, tangent=tangent,
                                             **case_loads(problem, c, protocol, rec.value, k, rec.u.shape))["relative"])
                except Exception:  # noqa: BLE001 - a failed check is an alarm, as in the loop
                    e = float("inf")
                est.append(e)
                truth.append(field_l2_error(rec.u.ravel(), ref[j]))
            b.update(1)
    return np.asarray(est, dtype=np.float64), np.asarray(truth, dtype=np.float64)


def calibrate_threshold(estimates: NDArray, truths: NDArray, target: float | None = None) -> dict[str, Any]:
    """The calibrated threshold of module docstring's rules from paired ``estimates`` and
    ``truths`` (relative errors), with what it does on them.

    Returns ``threshold``, ``rule`` (which rule gave it), ``target``, ``ratio_median``
    (estimate / truth), the two rules' thresholds (the no-miss one None when no record exceeds the
    target), ``n_records``, ``n_above_target`` and, with the
    threshold, ``flagged_above_target`` and ``flagged_below_target`` (false alarms), and
    ``spearman`` (rank correlation of estimate and truth; None for fewer than 3 records)."""
    from scipy.stats import spearmanr

    target = default_target() if target is None else float(target)
    if not (np.isfinite(target) and target > 0):
        raise ValueError(f"target = {target} must be a positive relative error (e.g. 0.05)")
    e, t = np.asarray(estimates, dtype=np.float64), np.asarray(truths, dtype=np.float64)
    if e.shape != t.shape or e.size == 0:
        raise ValueError(f"need as many estimates as truths, at least one ({e.size} and {t.size})")
    finite = np.isfinite(e) & np.isfinite(t) & (t > 0)
    ratio = float(np.median(e[finite] / t[finite])) if finite.any() else 1.0
    by_ratio = target * ratio
    above = np.isfinite(t) & (t > target)
    # the loop flags estimate > threshold (strictly), so the no-miss threshold sits just below the
    # smallest estimate to be flagged
    no_miss = float(np.nextafter(np.min(e[above]), 0.0)) if above.any() else float("inf")
    threshold = min(by_ratio, no_miss)
    rule = "ratio" if by_ratio <= no_miss else "no-miss"
    if not (np.isfinite(threshold) and threshold > 0):
        # every estimate failed, or a record above the target was estimated at 0: the check
        # cannot separate this model's states, so it flags every state it estimates above 0 (a
        # record estimated at exactly 0 cannot be flagged by any threshold: counted as missed)
        threshold, rule = float(np.finfo(float).tiny), "flag-all"
    flagged = e > threshold  # as the loop compares
    ok = np.isfinite(e) & np.isfinite(t)
    return {
        "threshold": float(threshold), "rule": rule, "target": target, "ratio_median": ratio,
        "threshold_ratio_rule": float(by_ratio), "threshold_no_miss_rule": float(no_miss) if np.isfinite(no_miss) else None,
        "n_records": int(e.size), "n_above_target": int(above.sum()),
        "flagged_above_target": int((above & flagged).sum()), "flagged_below_target": int((~above & flagged).sum()),
        "spearman": float(spearmanr(e[ok], t[ok]).statistic) if ok.sum() >= 3 else None,
    }


def calibrate_error_check(check: Any, runtime: Any, problem: Any, cases: Sequence[pd.ProbeCase],
                          references: Mapping[int, NDArray[np.float64]], protocol: pd.ProbeProtocol, k: float, *,
                          target: float | None = None, tangent: str = "initial",
                          progress: bool = False) -> dict[str, Any]:
    """The error check's calibration on the selection ``cases`` (:func:`selection_readings`, then
    :func:`calibrate_threshold`), with ``tangent``, ``n_cases``, ``cases`` (their indices) and
    ``base_error`` (the median true field error at the cases' ramp ends: the coverage indicator's
    e_0) added: the dictionary a build writes as ``hyper["error_check"]``."""
    if not cases:
        raise ValueError("no selection case to calibrate the error check on: the design needs n_select >= 1")
    e, t = selection_readings(check, runtime, problem, cases, references, protocol, k, tangent=tangent,
                              progress=progress)
    ends = t[protocol.n_ramp - 1::protocol.n_ramp]  # each case's ramp end: the full depth or force
    ends = ends[np.isfinite(ends)]
    return {**calibrate_threshold(e, t, target), "tangent": tangent, "n_cases": len(cases),
            "cases": [int(c.index) for c in cases],
            "base_error": float(np.median(ends)) if ends.size else None}
