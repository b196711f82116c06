"""Analytic homogeneous models of the engine's laws: incompressible uniaxial tension/compression.

Hyperelastic part (reduced polynomial, W = sum_i C_i0 (I1 - 3)^i, docs/theory.md "Materials"):
an incompressible bar stretched by lambda along x has F = diag(lambda, lambda^-1/2, lambda^-1/2),

    I1 = lambda^2 + 2/lambda,    P = 2 (lambda - lambda^-2) dW/dI1,    sigma = lambda P,

with P the nominal (first Piola-Kirchhoff, force per reference area) and sigma the Cauchy stress.

Viscous part (Fung QLV, docs/theory.md "Quasi-linear viscoelasticity", viscous/prony.rs): the engine
convolves the *isochoric* second Piola-Kirchhoff stress S_e with G(t) = g_inf + sum_k g_k exp(-t/tau_k)
and keeps the volumetric (pressure) part elastic. In the incompressible limit the pressure is the
Lagrange multiplier that makes the lateral stress vanish, so with Q = int G dS_e (componentwise)

    S_11 = Q_11 + p / lambda^2,  S_22 = Q_22 + p lambda = 0   =>   P = lambda Q_11 - Q_22 / lambda^2.

For an elastic history (G = 1) this is the formula above. The convolution is integrated with the
engine's exact-exponential recurrence (S_e linear within a step, Puso & Weiss 1998):

    h_k^{n+1} = a_k h_k^n + b_k (S_e^{n+1} - S_e^n),  a_k = exp(-dt/tau_k),  b_k = g_k (1 - a_k)/(dt/tau_k),
    Q^{n+1} = g_inf S_e^{n+1} + sum_k h_k^{n+1},

starting from the reference state (S_e = h = 0) with an instantaneous step (dt = 0, b_k = g_k) to the
first sample. Because G(0) = 1 the C_i0 are the *instantaneous* moduli; the fully relaxed stress is
g_inf times the elastic one. Note that the engine's QLV acts on S_e, not on the nominal stress: during
a finite ramp P(t) differs slightly from int G(t - s) dP_e/ds ds; during a hold (and for an ideal
step) P(t) = G(t) P_e exactly.

All stresses are in Pa, times in s; stretch is dimensionless.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from scipy.signal import lfilter

from viscera.exceptions import CreepSolveError

FloatArray = npt.NDArray[np.float64]
ArrayLike = npt.ArrayLike

__all__ = [
    "CreepSolveError",
    "invariant_i1",
    "dw_di1",
    "uniaxial_nominal_stress",
    "uniaxial_cauchy_stress",
    "uniaxial_nominal_stiffness",
    "uniaxial_cauchy_stiffness",
    "isochoric_pk2",
    "recurrence_coefficients",
    "qlv_nominal_stress",
    "qlv_creep_stretch",
]


def _coeffs(coefficients_pa: Sequence[float] | FloatArray) -> FloatArray:
    c = np.asarray(coefficients_pa, dtype=float).ravel()
    if c.size == 0:
        raise ValueError("the reduced polynomial needs at least one coefficient C10")
    return c


def invariant_i1(stretch: ArrayLike) -> FloatArray:
    """I1 = lambda^2 + 2/lambda of the incompressible uniaxial deformation (dimensionless)."""
    lam = np.asarray(stretch, dtype=float)
    return lam**2 + 2.0 / lam


def dw_di1(coefficients_pa: Sequence[float] | FloatArray, i1: ArrayLike, order: int = 1) -> FloatArray:
    """d^order W / dI1^order of W = sum_i C_i0 (I1 - 3)^i [Pa], for order 1 or 2."""
    c = _coeffs(coefficients_pa)
    x = np.asarray(i1, dtype=float) - 3.0
    out = np.zeros_like(x)
    for i, ci in enumerate(c, start=1):
        if order == 1:
            out = out + i * ci * x ** (i - 1)
        elif order == 2:
            if i >= 2:
                out = out + i * (i - 1) * ci * x ** (i - 2)
        else:
            raise ValueError(f"order must be 1 or 2, got {order}")
    return out


def uniaxial_nominal_stress(stretch: ArrayLike, coefficients_pa: Sequence[float] | FloatArray) -> FloatArray:
    """Elastic nominal stress P = 2 (lambda - lambda^-2) dW/dI1 [Pa] at stretch lambda."""
    lam = np.asarray(stretch, dtype=float)
    return 2.0 * (lam - lam**-2) * dw_di1(coefficients_pa, invariant_i1(lam))


def uniaxial_cauchy_stress(stretch: ArrayLike, coefficients_pa: Sequence[float] | FloatArray) -> FloatArray:
    """Elastic Cauchy (true) stress sigma = lambda P [Pa] at stretch lambda."""
    lam = np.asarray(stretch, dtype=float)
    return lam * uniaxial_nominal_stress(lam, coefficients_pa)


def uniaxial_nominal_stiffness(stretch: ArrayLike, coefficients_pa: Sequence[float] | FloatArray) -> FloatArray:
    """dP/dlambda [Pa] = 2 (1 + 2 lambda^-3) W1 + 2 (lambda - lambda^-2) W11 dI1/dlambda."""
    lam = np.asarray(stretch, dtype=float)
    i1 = invariant_i1(lam)
    di1 = 2.0 * lam - 2.0 * lam**-2
    return 2.0 * (1.0 + 2.0 * lam**-3) * dw_di1(coefficients_pa, i1) + 2.0 * (lam - lam**-2) * dw_di1(
        coefficients_pa, i1, 2
    ) * di1


def uniaxial_cauchy_stiffness(stretch: ArrayLike, coefficients_pa: Sequence[float] | FloatArray) -> FloatArray:
    """dsigma/dlambda = P + lambda dP/dlambda [Pa]; Drucker stability in uniaxial needs it > 0."""
    lam = np.asarray(stretch, dtype=float)
    return uniaxial_nominal_stress(lam, coefficients_pa) + lam * uniaxial_nominal_stiffness(lam, coefficients_pa)


def isochoric_pk2(stretch: ArrayLike, coefficients_pa: Sequence[float] | FloatArray) -> tuple[FloatArray, FloatArray]:
    """Axial and lateral isochoric second Piola-Kirchhoff stress (S_11, S_22) [Pa] at J = 1.

    S_e = 2 W1 (I - I1/3 C^-1) (Holzapfel 2000, eq. 6.104 with J = 1): S_11 = 2 W1 (1 - I1/(3 lambda^2)),
    S_22 = 2 W1 (1 - lambda I1/3). This is the stress the engine's QLV internal variables act on.
    """
    lam = np.asarray(stretch, dtype=float)
    i1 = invariant_i1(lam)
    w1 = dw_di1(coefficients_pa, i1)
    return 2.0 * w1 * (1.0 - i1 / (3.0 * lam**2)), 2.0 * w1 * (1.0 - lam * i1 / 3.0)


def _isochoric_pk2_derivative(lam: float, c: FloatArray) -> tuple[float, float, float, float]:
    """(S_11, S_22, dS_11/dlambda, dS_22/dlambda) at a scalar stretch (the creep Newton's tangent)."""
    i1 = lam * lam + 2.0 / lam
    di1 = 2.0 * lam - 2.0 / (lam * lam)
    x = i1 - 3.0
    w1 = sum((i + 1) * ci * x**i for i, ci in enumerate(c))
    w11 = sum((i + 1) * i * ci * x ** (i - 1) for i, ci in enumerate(c) if i >= 1)
    a11, a22 = 1.0 - i1 / (3.0 * lam * lam), 1.0 - lam * i1 / 3.0
    da11 = -di1 / (3.0 * lam * lam) + 2.0 * i1 / (3.0 * lam**3)
    da22 = -(i1 + lam * di1) / 3.0
    return (2.0 * w1 * a11, 2.0 * w1 * a22, 2.0 * w11 * di1 * a11 + 2.0 * w1 * da11, 2.0 * w11 * di1 * a22 + 2.0 * w1 * da22)


def recurrence_coefficients(dt_s: ArrayLike, g: Sequence[float], tau_s: Sequence[float]) -> tuple[FloatArray, FloatArray]:
    """The engine's (a_k, b_k) for steps dt [s]: a = exp(-dt/tau), b = g (1 - a)/(dt/tau) (b = g at dt = 0).

    Returns arrays of shape (n_steps, K). Same formula and small-x series as ``Prony::coefficients``.
    """
    dt = np.asarray(dt_s, dtype=float).reshape(-1, 1)
    g_ = np.asarray(g, dtype=float).reshape(1, -1)
    tau = np.asarray(tau_s, dtype=float).reshape(1, -1)
    x = dt / tau
    a = np.exp(-x)
    with np.errstate(divide="ignore", invalid="ignore"):
        phi = np.where(x < 1e-6, 1.0 - x / 2.0 + x * x / 6.0, -np.expm1(-x) / np.where(x < 1e-6, 1.0, x))
    return a, g_ * phi


def _refine(time_s: FloatArray, values: FloatArray, substeps: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Grid with every interval whose value changes cut into ``substeps`` (values linear within).

    Returns (grid times, grid values, index of each input sample in the grid). Intervals where the
    value is constant need no cut: the recurrence is exact there for any dt.
    """
    if substeps < 1:
        raise ValueError(f"substeps must be >= 1, got {substeps}")
    if substeps == 1 or time_s.size < 2:
        return time_s, values, np.arange(time_s.size)
    ts, vs, idx = [time_s[:1]], [values[:1]], [0]
    for n in range(time_s.size - 1):
        if values[n + 1] != values[n]:
            f = np.arange(1, substeps + 1) / substeps
            ts.append(time_s[n] + f * (time_s[n + 1] - time_s[n]))
            vs.append(values[n] + f * (values[n + 1] - values[n]))
        else:
            ts.append(time_s[n + 1 : n + 2])
            vs.append(values[n + 1 : n + 2])
        idx.append(idx[-1] + ts[-1].size)
    return np.concatenate(ts), np.concatenate(vs), np.asarray(idx)


def _linear_recurrence(a: FloatArray, u: FloatArray) -> FloatArray:
    """h_n = a_n h_{n-1} + u_n (h_{-1} = 0) for every column; runs of equal a_n are filtered at once.

    a: (N,), u: (N, m). Sampled data has few distinct step lengths, so this is a handful of
    ``lfilter`` calls instead of a Python loop over time.
    """
    n = a.size
    h = np.empty_like(u)
    prev = np.zeros(u.shape[1])
    start = 0
    while start < n:
        stop = start + 1
        while stop < n and abs(a[stop] - a[start]) <= 1e-12 * max(a[start], 1e-300):
            stop += 1
        alpha = a[start]
        zi = (alpha * prev).reshape(1, -1)
        h[start:stop], _ = lfilter([1.0], [1.0, -alpha], u[start:stop], axis=0, zi=zi)
        prev = h[stop - 1]
        start = stop
    return h


def _check_history(time_s: FloatArray, name: str) -> None:
    if time_s.ndim != 1 or time_s.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D array")
    if np.any(np.diff(time_s) < 0):
        raise ValueError(f"{name} must be non-decreasing")


def qlv_nominal_stress(
    time_s: ArrayLike,
    stretch: ArrayLike,
    coefficients_pa: Sequence[float] | FloatArray,
    g: Sequence[float] = (),
    tau_s: Sequence[float] = (),
    *,
    substeps: int = 1,
) -> FloatArray:
    """Nominal stress P(t) [Pa] of the engine's QLV bar for a stretch history lambda(t).

    ``stretch[n]`` is lambda at ``time_s[n]`` (piecewise linear between samples); the bar starts
    undeformed and jumps to ``stretch[0]`` at ``time_s[0]`` (an ideal step, as the engine's dt = 0
    step). ``substeps`` > 1 cuts each interval where the stretch changes into that many steps (the
    engine assumes S_e linear in time within a step; with ``substeps=1`` the result matches an
    engine run stepping exactly at ``time_s``). With no Prony terms this is the elastic response.
    """
    t = np.asarray(time_s, dtype=float).ravel()
    lam = np.asarray(stretch, dtype=float).ravel()
    _check_history(t, "time_s")
    if lam.shape != t.shape:
        raise ValueError(f"stretch has {lam.size} values but time_s has {t.size}")
    c = _coeffs(coefficients_pa)
    if len(g) == 0:
        return uniaxial_nominal_stress(lam, c)
    tg, lg, idx = _refine(t, lam, substeps)
    s11, s22 = isochoric_pk2(lg, c)
    se = np.column_stack([s11, s22])
    dse = np.diff(np.vstack([np.zeros((1, 2)), se]), axis=0)  # first row: the step from the reference
    dt = np.concatenate([[0.0], np.diff(tg)])
    a, b = recurrence_coefficients(dt, g, tau_s)
    g_inf = 1.0 - float(np.sum(g))
    q = g_inf * se
    for k in range(a.shape[1]):
        q = q + _linear_recurrence(a[:, k], b[:, k : k + 1] * dse)
    p = lg * q[:, 0] - q[:, 1] / lg**2
    return p[idx]


def qlv_creep_stretch(
    time_s: ArrayLike,
    nominal_stress_pa: ArrayLike,
    coefficients_pa: Sequence[float] | FloatArray,
    g: Sequence[float] = (),
    tau_s: Sequence[float] = (),
    *,
    substeps: int = 1,
    tol: float = 1e-12,
) -> FloatArray:
    """Stretch lambda(t) of the engine's QLV bar under a nominal stress history P(t) [Pa] (creep).

    ``nominal_stress_pa[n]`` is P at ``time_s[n]`` (piecewise linear between samples, a step from 0
    at ``time_s[0]``). Each step solves lambda Q_11(lambda) - Q_22(lambda)/lambda^2 = P^{n+1} with
    Q = gamma S_e(lambda) + Q_hist (the engine's step, docs/theory.md) by a safeguarded Newton
    iteration on the scalar lambda. Raises :class:`CreepSolveError` when the equation has no root
    (the material softens: the load exceeds its peak stress).
    """
    t = np.asarray(time_s, dtype=float).ravel()
    p_target = np.asarray(nominal_stress_pa, dtype=float).ravel()
    _check_history(t, "time_s")
    if p_target.shape != t.shape:
        raise ValueError(f"nominal_stress_pa has {p_target.size} values but time_s has {t.size}")
    c = _coeffs(coefficients_pa)
    tg, pg, idx = _refine(t, p_target, substeps)
    dt = np.concatenate([[0.0], np.diff(tg)])
    k_terms = len(g)
    if k_terms:
        a_all, b_all = recurrence_coefficients(dt, g, tau_s)
    g_inf = 1.0 - float(np.sum(g)) if k_terms else 1.0
    h = np.zeros((k_terms, 2))
    se_prev = np.zeros(2)
    lam = 1.0
    out = np.empty(tg.size)
    for n in range(tg.size):
        if k_terms:
            a, b = a_all[n], b_all[n]
            gamma = g_inf + float(b.sum())
            hist = (a[:, None] * h).sum(axis=0) - b.sum() * se_prev
        else:
            gamma, hist = 1.0, np.zeros(2)
        lam = _solve_step(float(pg[n]), gamma, float(hist[0]), float(hist[1]), c, lam, tol)
        s11, s22, _, _ = _isochoric_pk2_derivative(lam, c)
        se = np.array([s11, s22])
        if k_terms:
            h = a[:, None] * h + b[:, None] * (se - se_prev)[None, :]
        se_prev = se
        out[n] = lam
    return out[idx]


def _solve_step(target: float, gamma: float, h11: float, h22: float, c: FloatArray, lam0: float, tol: float) -> float:
    """Root of r(lambda) = lambda Q11 - Q22/lambda^2 - target, Q = gamma S_e(lambda) + h (Newton + bisection)."""

    def residual(lam: float) -> tuple[float, float]:
        s11, s22, d11, d22 = _isochoric_pk2_derivative(lam, c)
        q11, q22 = gamma * s11 + h11, gamma * s22 + h22
        r = lam * q11 - q22 / lam**2 - target
        dr = q11 + lam * gamma * d11 + 2.0 * q22 / lam**3 - gamma * d22 / lam**2
        return r, dr

    scale = abs(target) + float(np.abs(c).sum())
    # Bracket the root: r increases with lambda for a stable law (r -> -inf as lambda -> 0).
    lo, hi = lam0, lam0
    r_lo, _ = residual(lo)
    r_hi = r_lo
    for _ in range(200):
        if r_lo <= 0.0:
            break
        lo *= 0.8
        r_lo, _ = residual(lo)
    for _ in range(200):
        if r_hi >= 0.0:
            break
        hi *= 1.25
        r_hi, _ = residual(hi)
        if hi > 1e3:
            break
    if not (r_lo <= 0.0 <= r_hi) or not math.isfinite(r_lo + r_hi):
        raise CreepSolveError(f"no stretch carries the nominal stress {target:.6g} Pa (the law softens)")
    lam = min(max(lam0, lo), hi)
    for _ in range(100):
        r, dr = residual(lam)
        if abs(r) <= tol * scale:
            return lam
        if r < 0.0:
            lo = lam
        else:
            hi = lam
        step = lam - r / dr if dr > 0.0 else 0.5 * (lo + hi)
        lam = step if lo < step < hi else 0.5 * (lo + hi)
        if hi - lo <= 1e-15 * hi:
            return lam
    raise CreepSolveError(f"the creep step did not converge at nominal stress {target:.6g} Pa")
