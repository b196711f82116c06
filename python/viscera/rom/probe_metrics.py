"""Error measures of a probe case against its reference, and their summaries (benchmarks/rom_anywhere.py).

For records ``k`` of one case (displacements ``u_k`` ``(3n,)`` [m], probe force ``F_k`` ``(3,)`` [N],
probe-point displacement ``w_k`` ``(3,)`` [m]; a hat marks the reference, the full model):

.. math::

    e_{L2} = \\frac{\\lVert u - \\hat u \\rVert_2}{\\lVert \\hat u \\rVert_2}, \\qquad
    e_F = \\frac{\\lVert F - \\hat F \\rVert}{\\lVert \\hat F \\rVert}, \\qquad
    e_w = \\frac{\\lVert w - \\hat w \\rVert}{\\lVert \\hat w \\rVert}, \\qquad
    e_{max} = \\max_a \\lVert u_a - \\hat u_a \\rVert \\; [m],

taken at the end of the ramp (the full depth or force), and for a held case the curve error at
every hold record, ``e_c(t) = |q(t) - \\hat q(t)| / |\\hat q(t)|`` with ``q = ||F||`` (relaxation at a
held depth) or ``q = ||w||`` (creep under a held force), and the same error of the ratio
``q(t) / q(t_0)`` to the end of the ramp ``t_0`` (the creep or relaxation shape alone). A reference
of zero norm makes the relative error undefined: NaN, never a silent 0.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["relative_error", "field_l2_error", "max_nodal_error", "curve_error", "case_errors", "summarise",
           "region_of", "REGIONS"]

#: surface regions of a probe position (:func:`region_of`)
REGIONS = ("top", "bottom", "side", "near-end")


def relative_error(value: ArrayLike, reference: ArrayLike) -> float:
    """``||value - reference|| / ||reference||`` (2-norm over all entries); NaN for a zero reference."""
    a, b = np.asarray(value, dtype=np.float64).ravel(), np.asarray(reference, dtype=np.float64).ravel()
    if a.shape != b.shape:
        raise ValueError(f"value and reference differ in size ({a.size} != {b.size})")
    den = float(np.linalg.norm(b))
    return float(np.linalg.norm(a - b) / den) if den > 0 else float("nan")


def field_l2_error(u: ArrayLike, u_ref: ArrayLike) -> float:
    """Relative L2 error of a displacement field ``(n, 3)`` or ``(3n,)`` (module docstring)."""
    return relative_error(u, u_ref)


def max_nodal_error(u: ArrayLike, u_ref: ArrayLike) -> float:
    """Largest nodal displacement error ``max_a ||u_a - u_ref_a||`` [m]."""
    d = np.asarray(u, dtype=np.float64).reshape(-1, 3) - np.asarray(u_ref, dtype=np.float64).reshape(-1, 3)
    return float(np.linalg.norm(d, axis=1).max())


def curve_error(q: ArrayLike, q_ref: ArrayLike) -> NDArray[np.float64]:
    """``|q_k - q_ref_k| / |q_ref_k|`` at every record ``k`` of two scalar curves (NaN where the
    reference is 0)."""
    a, b = np.asarray(q, dtype=np.float64).ravel(), np.asarray(q_ref, dtype=np.float64).ravel()
    if a.shape != b.shape:
        raise ValueError(f"curves differ in length ({a.size} != {b.size})")
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(b != 0, np.abs(a - b) / np.abs(b), np.nan)


def case_errors(control: str, n_ramp: int, model: Mapping[str, NDArray],
                reference: Mapping[str, NDArray]) -> dict[str, Any]:
    """All error measures of one case (module docstring).

    ``model`` and ``reference`` hold ``displacements (k, 3n)`` [m], ``probe_force (k, 3)`` [N] and
    ``probe_displacement (k, 3)`` [m] at the same ``k`` records, of which the first ``n_ramp`` are the
    ramp. Returns ``field_l2``, ``probe`` (force error for depth control, probe-point displacement
    error for force control), ``max_nodal_m`` and, for a held case, ``curve`` (list over the hold
    records), ``curve_max`` and ``ratio_max`` (the largest error of the creep or relaxation ratio).
    """
    j = n_ramp - 1
    u, ur = np.asarray(model["displacements"]), np.asarray(reference["displacements"])
    key = "probe_force" if control == "depth" else "probe_displacement"
    out: dict[str, Any] = {
        "field_l2": field_l2_error(u[j], ur[j]),
        "probe": relative_error(np.asarray(model[key])[j], np.asarray(reference[key])[j]),
        "max_nodal_m": max_nodal_error(u[j], ur[j]),
    }
    if u.shape[0] > n_ramp:
        q = np.linalg.norm(np.asarray(model[key])[n_ramp:], axis=1)
        qr = np.linalg.norm(np.asarray(reference[key])[n_ramp:], axis=1)
        c = curve_error(q, qr)
        out["curve"] = c.tolist()
        out["curve_max"] = float(np.nanmax(c)) if np.isfinite(c).any() else float("nan")
        # the shape alone: each curve over its own value at the end of the ramp (creep or
        # relaxation ratio), so an error of the instantaneous response does not count twice
        q0 = float(np.linalg.norm(np.asarray(model[key])[j]))
        qr0 = float(np.linalg.norm(np.asarray(reference[key])[j]))
        if q0 > 0 and qr0 > 0:
            cs = curve_error(q / q0, qr / qr0)
            out["ratio_max"] = float(np.nanmax(cs)) if np.isfinite(cs).any() else float("nan")
        else:
            out["ratio_max"] = float("nan")
    return out


def summarise(values: Iterable[float], groups: Sequence[str] | None = None) -> dict[str, dict[str, float]]:
    """``{group: {"median", "worst", "n"}}`` of ``values`` (NaNs dropped; ``"all"`` for every value;
    with ``groups``, one entry per distinct label too). An empty group has NaN median and worst."""
    v = np.asarray(list(values), dtype=np.float64)
    labels = np.asarray(["all"] * v.size if groups is None else list(groups), dtype=object)
    if labels.size != v.size:
        raise ValueError(f"{v.size} values but {labels.size} group labels")
    out: dict[str, dict[str, float]] = {}
    keys = ["all"] + ([] if groups is None else sorted(set(labels.tolist())))
    for g in keys:
        sel = v if g == "all" else v[labels == g]
        sel = sel[np.isfinite(sel)]
        out[g] = {"median": float(np.median(sel)) if sel.size else float("nan"),
                  "worst": float(sel.max()) if sel.size else float("nan"), "n": int(sel.size)}
    return out


def region_of(point: ArrayLike, normal: ArrayLike, fixed_points: ArrayLike, *, end_distance_m: float = 0.025) -> str:
    """The surface region of a probe position: ``"near-end"`` within ``end_distance_m`` [m] of a
    fixed node, else ``"top"`` / ``"bottom"`` where the outward normal points up / down (|n_z| >
    0.5), else ``"side"``."""
    p = np.asarray(point, dtype=np.float64)
    fx = np.asarray(fixed_points, dtype=np.float64).reshape(-1, 3)
    if fx.size and float(np.linalg.norm(fx - p, axis=1).min()) < end_distance_m:
        return "near-end"
    nz = float(np.asarray(normal, dtype=np.float64)[2])
    return "top" if nz > 0.5 else "bottom" if nz < -0.5 else "side"
