"""The reduced model's error indicator, as the runtime reports it in each step's output.

A runtime that estimates its own error adds ``error_estimate`` (float >= 0: the estimated
relative error of the step, or one such value per surface row) and ``error_flag`` (bool: the
estimate is over the model's threshold) to its step output, which the loop's ``snapshot()``
carries. With the asynchronous error check beside the loop (``RealtimeLoop(error_check=...)``)
the snapshot also carries ``error_check`` (its latest reading: estimate, threshold, age, pending,
failed) and ``error_indicator`` says which indicator is in use. Models without an estimator
report neither; the viewer then says so and never invents a value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: what the panel says when the model reports no error estimate
NOT_AVAILABLE = "not available for this model"


#: what the badge says of each indicator
INDICATOR_NAMES = {
    "newton_check": "Newton check on the full model",
    "coverage": "coverage of the training design (no error check for this model)",
}


@dataclass(frozen=True)
class ErrorReading:
    """One step's error indicator: ``estimate`` the largest estimated relative error (>= 0;
    ``None`` while no check has finished, or when it failed), ``per_row`` the estimate on each
    surface row (``None`` when the runtime gives one value for the whole step), ``flag`` whether
    the step is flagged (``None`` if it reports no flag). For the asynchronous error check
    (``indicator`` ``"newton_check"``): its ``threshold``, the ``age_s`` [s] of the state it
    refers to, ``pending`` (the probe touches and this contact is not checked yet) and
    ``failed`` (the check could not be evaluated: counted as over the threshold)."""

    estimate: float | None
    per_row: NDArray[np.float64] | None
    flag: bool | None
    indicator: str | None = None
    threshold: float | None = None
    age_s: float | None = None
    pending: bool = False
    failed: bool = False


def read_error(snapshot: dict[str, Any], n_rows: int) -> ErrorReading | None:
    """The error indicator in ``snapshot`` (a loop snapshot or a runtime's step output), or
    ``None`` if the model reports none. ``n_rows`` is the number of surface rows a per-row
    estimate must have. Raises ``ValueError`` on a malformed estimate (negative, NaN, wrong shape):
    a wrong value must not be drawn as a plausible one."""
    check = snapshot.get("error_check")
    flag = snapshot.get("error_flag")
    if check is not None:  # the asynchronous Newton check beside the loop
        value = check.get("estimate")
        if value is not None and not (math.isfinite(float(value)) and float(value) >= 0.0):
            raise ValueError(f"error_check estimate must be finite and >= 0, got {value!r}")
        return ErrorReading(estimate=None if value is None else float(value), per_row=None,
                            flag=None if flag is None else bool(flag), indicator="newton_check",
                            threshold=check.get("threshold"), age_s=check.get("age_s"),
                            pending=bool(check.get("pending")), failed=bool(check.get("failed")))
    raw = snapshot.get("error_estimate")
    if raw is None:
        return None
    e = np.asarray(raw, dtype=np.float64)
    if e.ndim == 0:
        value, per_row = float(e), None
    elif e.shape == (n_rows,):
        value, per_row = (float(e.max()) if e.size else 0.0), e.copy()
    else:
        raise ValueError(f"error_estimate has shape {e.shape}; expected a number or ({n_rows},) per surface row")
    if not (math.isfinite(value) and float(np.min(e)) >= 0.0):
        raise ValueError(f"error_estimate must be finite and >= 0, got {raw!r}")
    return ErrorReading(estimate=value, per_row=per_row, flag=None if flag is None else bool(flag),
                        indicator=snapshot.get("error_indicator"))


def badge_html(reading: ErrorReading | None) -> str:
    """The panel's badge: the estimated error in %, green under 5 %, amber under 20 %, red
    above or when the step is flagged; for the error check also its threshold and the age of
    the state it refers to, and "checking" while a new contact is not checked yet; grey "not
    available" without an estimate. A second line names the indicator in use."""
    which = ""
    if reading is None:
        colour, text = "#888888", f"Error estimate: {NOT_AVAILABLE}"
    else:
        flagged = bool(reading.flag)
        if reading.failed:
            colour, text = "#c62828", "Error check failed on this state (far outside what the model represents)"
        elif reading.estimate is None:
            colour, text = "#888888", "Error estimate: checking this contact" if reading.pending else \
                "Error estimate: waiting for the first check"
        else:
            percent = 100.0 * reading.estimate
            colour = "#c62828" if flagged or percent >= 20.0 else "#ef8f00" if percent >= 5.0 else "#2e7d32"
            text = f"Error estimate: {percent:.1f} %"
            if reading.threshold is not None:
                text += f" (threshold {100.0 * float(reading.threshold):.1f} %"
                text += f", {float(reading.age_s):.2f} s old)" if reading.age_s is not None else ")"
            if reading.pending:
                text += " · checking this contact"
        if flagged:
            text += " · flagged: over the model's threshold"
        if reading.indicator in INDICATOR_NAMES:
            which = (f'<div style="font-size:0.8em;color:#666;padding-top:1px">Indicator: '
                     f'{INDICATOR_NAMES[reading.indicator]}</div>')
    return (f'<div style="padding:2px 12px;font-size:0.85em"><span style="display:inline-block;padding:1px 8px;'
            f'border-radius:9px;color:white;background:{colour}">{text}</span>{which}</div>')
