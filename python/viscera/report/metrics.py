"""Error measures of a reduced displacement field against the full model's, per case and per set.

A haptic device feels the loaded point, not the field's L2 norm, so every case is measured four
ways (all against the full nonlinear model on the same load):

==================  ======================================================================  =====
key                 definition                                                              unit
==================  ======================================================================  =====
``l2_pct``          ``100 ||u_r - u_f||_2 / ||u_f||_2`` over all dofs                        %
``loaded_pct``      ``100 (d_r - d_f) / d_f``, ``d = sum_a w_a u_a . e``: the loaded          %
                    point's displacement along the force direction ``e`` (signed: negative
                    = the reduced model is too stiff there)
``max_nodal_mm``    ``max_a |u_r(a) - u_f(a)|``                                              mm
``force_pct``       ``100 (d_f / d_r - 1)``: the force the reduced model needs to push the   %
                    loaded point (a probe) to the full model's indentation ``d_f``, relative
                    to the true force (the reduced operator is linear in the force, so that
                    force is ``F d_f / d_r``); what a position-controlled haptic device renders
==================  ======================================================================  =====

``w_a`` are the load's node weights (one node with weight 1 for a single-node force, the probe's
patch weights for a probe). Set summaries (:func:`summarise`) give the mean of ``l2_pct``, the
worst (largest magnitude, signed) ``loaded_pct`` and ``force_pct``, and the largest
``max_nodal_mm``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["case_errors", "summarise", "METRIC_KEYS"]

#: Keys of every set summary (all finite numbers in a good run).
METRIC_KEYS = ("l2_pct", "loaded_pct", "max_nodal_mm", "force_pct")

_MM = 1e3


def _indentation(u: NDArray, patch: Sequence[tuple[int, float]], direction: NDArray) -> float:
    """``sum_a w_a u_a . e`` [m]: the loaded point's displacement along the force."""
    return float(sum(w * float(u[a] @ direction) for a, w in patch))


def case_errors(u_reduced: NDArray, u_full: NDArray, patch: Sequence[tuple[int, float]],
                direction: NDArray) -> dict[str, float]:
    """The four error measures of one case (module docstring).

    Args:
        u_reduced: ``(n, 3)`` (or ``(3n,)``) reduced displacement [m].
        u_full: the full model's displacement, same shape [m].
        patch: ``((node, weight), ...)`` of the load, weights summing to 1.
        direction: ``(3,)`` the force direction (normalised here).

    Raises:
        ValueError: shapes differ, the full field is zero, or the full model's loaded point does
            not move along the force (the relative errors would be undefined).
    """
    ur = np.asarray(u_reduced, dtype=np.float64).reshape(-1, 3)
    uf = np.asarray(u_full, dtype=np.float64).reshape(-1, 3)
    if ur.shape != uf.shape:
        raise ValueError(f"reduced field {ur.shape} and full field {uf.shape} differ in shape")
    e = np.asarray(direction, dtype=np.float64).reshape(3)
    if not np.linalg.norm(e) > 0:
        raise ValueError("the force direction is zero")
    e = e / np.linalg.norm(e)
    norm = float(np.linalg.norm(uf))
    if not norm > 0:
        raise ValueError("the full displacement is zero: the relative error is undefined (was the case solved?)")
    d_f, d_r = _indentation(uf, patch, e), _indentation(ur, patch, e)
    if not d_f > 0:
        raise ValueError(f"the full model's loaded point moves {d_f:.3g} m along the force: not a push")
    force = 100.0 * (d_f / d_r - 1.0) if d_r > 0 else float("inf")
    return {"l2_pct": 100.0 * float(np.linalg.norm(ur - uf)) / norm,
            "loaded_pct": 100.0 * (d_r - d_f) / d_f,
            "max_nodal_mm": _MM * float(np.linalg.norm(ur - uf, axis=1).max()),
            "force_pct": force,
            "loaded_full_mm": _MM * d_f, "loaded_reduced_mm": _MM * d_r}


def _worst(values: Sequence[float]) -> float:
    """The value of largest magnitude, with its sign."""
    v = np.asarray(values, dtype=np.float64)
    return float(v[int(np.argmax(np.abs(v)))])


def summarise(cases: Sequence[dict[str, float]]) -> dict[str, Any]:
    """One set's summary of :func:`case_errors` rows: mean ``l2_pct`` (and its worst case), worst
    signed ``loaded_pct`` and ``force_pct``, largest ``max_nodal_mm``, the case count."""
    if not cases:
        raise ValueError("a set summary needs at least one case")
    l2 = [c["l2_pct"] for c in cases]
    return {"l2_pct": float(np.mean(l2)), "l2_worst_pct": float(np.max(l2)),
            "loaded_pct": _worst([c["loaded_pct"] for c in cases]),
            "max_nodal_mm": float(max(c["max_nodal_mm"] for c in cases)),
            "force_pct": _worst([c["force_pct"] for c in cases]), "n_cases": len(cases)}
