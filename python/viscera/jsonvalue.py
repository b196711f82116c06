"""Plain JSON values from the numbers and containers viscera computes.

Result files, store attributes and model metadata all pass through :func:`to_json_value`, so
numpy scalars and arrays, tuples, sets and paths are written the same way everywhere, and a
non-finite float becomes ``null`` (strict JSON has no NaN or infinity).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np


def to_json_value(x: Any) -> Any:
    """``x`` with dict keys as strings, tuples/sets/arrays as lists, numpy scalars as Python
    numbers, paths as strings and NaN/inf as ``None``; raises ``TypeError`` naming any other
    type (store numbers, strings, lists and dicts)."""
    if isinstance(x, dict):
        return {str(k): to_json_value(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, set, frozenset)):
        return [to_json_value(v) for v in x]
    if isinstance(x, np.ndarray):
        return to_json_value(x.tolist())
    if isinstance(x, np.generic):
        return to_json_value(x.item())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, Path):
        return str(x)
    if x is None or isinstance(x, (str, int, bool)):
        return x
    raise TypeError(f"{type(x).__name__} is not JSON-serialisable; store numbers, strings, lists and dicts")
