"""The reduced model's error indicator, as the runtime reports it in each step's output.

A runtime that estimates its own error adds ``error_estimate`` (float >= 0: the estimated
relative error of the step, or one such value per surface row) and ``error_flag`` (bool: the
estimate is over the model's threshold) to its step output, which the loop's ``snapshot()``
carries. Models without an estimator report neither; the viewer then says so and never invents a
value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: what the panel says when the model reports no error estimate
NOT_AVAILABLE = "not available for this model"


@dataclass(frozen=True)
class ErrorReading:
    """One step's error indicator: ``estimate`` the largest estimated relative error (>= 0),
    ``per_row`` the estimate on each surface row (``None`` when the runtime gives one value for
    the whole step), ``flag`` whether the runtime flagged it (``None`` if it reports no flag)."""

    estimate: float
    per_row: NDArray[np.float64] | None
    flag: bool | None


def read_error(snapshot: dict[str, Any], n_rows: int) -> ErrorReading | None:
    """The error indicator in ``snapshot`` (a loop snapshot or a runtime's step output), or
    ``None`` if the model reports none. ``n_rows`` is the number of surface rows a per-row
    estimate must have. Raises ``ValueError`` on a malformed estimate (negative, NaN, wrong shape):
    a wrong value must not be drawn as a plausible one."""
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
    flag = snapshot.get("error_flag")
    return ErrorReading(estimate=value, per_row=per_row, flag=None if flag is None else bool(flag))


def badge_html(reading: ErrorReading | None) -> str:
    """The panel's badge: the estimated error in %, green under 5 %, amber under 20 %, red
    above or when the runtime flags it; grey "not available" without an estimate."""
    if reading is None:
        colour, text = "#888888", f"Error estimate: {NOT_AVAILABLE}"
    else:
        percent = 100.0 * reading.estimate
        flagged = bool(reading.flag)
        colour = "#c62828" if flagged or percent >= 20.0 else "#ef8f00" if percent >= 5.0 else "#2e7d32"
        text = f"Error estimate: {percent:.1f} %" + (" · flagged: over the model's threshold" if flagged else "")
    return (f'<div style="padding:2px 12px;font-size:0.85em"><span style="display:inline-block;padding:1px 8px;'
            f'border-radius:9px;color:white;background:{colour}">{text}</span></div>')
