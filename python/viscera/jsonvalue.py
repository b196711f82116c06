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


def to_json_value(x: Any, *, non_finite: list[str] | None = None, drop_none: bool = False,
                  path: str = "$") -> Any:
    """``x`` with dict keys as strings, tuples/sets/arrays as lists, numpy scalars as Python
    numbers, paths as strings and NaN/inf as ``None``; raises ``TypeError`` naming any other
    type (store numbers, strings, lists and dicts).

    ``non_finite``, when given, collects the JSON paths (``$.a[2].b``) of the NaN/inf values
    replaced by ``None``; ``drop_none`` leaves out dict entries whose value is ``None`` (for TOML,
    which has no null).
    """
    def inner(v: Any, where: str) -> Any:
        return to_json_value(v, non_finite=non_finite, drop_none=drop_none, path=where)

    if isinstance(x, dict):
        return {str(k): inner(v, f"{path}.{k}") for k, v in x.items() if not (drop_none and v is None)}
    if isinstance(x, (list, tuple, set, frozenset)):
        return [inner(v, f"{path}[{i}]") for i, v in enumerate(x)]
    if isinstance(x, np.ndarray):
        return inner(x.tolist(), path)
    if isinstance(x, np.generic):
        return inner(x.item(), path)
    if isinstance(x, float):
        if math.isfinite(x):
            return x
        if non_finite is not None:
            non_finite.append(path)
        return None
    if isinstance(x, Path):
        return str(x)
    if x is None or isinstance(x, (str, int, bool)):
        return x
    raise TypeError(f"{type(x).__name__} is not JSON-serialisable; store numbers, strings, lists and dicts")


def to_json_value_or_empty(d: dict[str, Any]) -> dict[str, Any]:
    """``to_json_value(d)``, or an empty dict when ``d`` holds something that is not JSON (for
    provenance that is nice to keep but must never stop a run)."""
    try:
        return to_json_value(d)
    except (TypeError, ValueError):
        return {}
