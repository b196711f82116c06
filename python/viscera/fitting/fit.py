"""Least-squares fits of the reduced polynomial and the Prony series to measured data.

Parameters and their internal (optimiser) coordinates, chosen so that every step is admissible
and the problem is well scaled:

* C_i0 [Pa], optimised in kPa (they may be negative; stability is checked after the fit);
* g_k, optimised as z_k = ln(g_k / g_inf): g_k = e^{z_k} / (1 + sum_j e^{z_j}), so g_k > 0 and
  sum g_k < 1 for every z;
* tau_k [s], optimised as ln tau_k.

Residuals are model minus data, divided by each data set's noise level sigma_d (first 1% of the
data's RMS, then, when several data sets are fitted together, re-estimated once from each set's
residual RMS), so that stress curves [Pa] and creep stretches share one objective. Standard errors
come from the Jacobian at the optimum in the physical parameters: cov = s^2 (J^T J)^-1 with
s^2 = SSR/(n - p); 95% confidence intervals use Student's t with n - p degrees of freedom. These
are local (linearised) intervals: reliable for identifiable parameters, meaningless when the
condition number is large, which the result reports instead of hiding.

Physical validity (checked after every fit; violations raise :class:`UnstableFitError`):
mu = 2 C10 > 0; the uniaxial Cauchy stress and the nominal stress increase with stretch
(Drucker stability in uniaxial tension and compression) on the measured range of logarithmic strain
extended by ``stability_margin`` (default 50%) beyond each end, always including lambda = 1;
g_k >= 0, sum g_k < 1, tau_k > 0.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import optimize, stats

import viscera as vc
from viscera.exceptions import FitError, UnstableFitError
from viscera.fitting.data import CreepData, DataError, RelaxationData, UniaxialData
from viscera.fitting.homogeneous import (
    CreepSolveError,
    qlv_creep_stretch,
    qlv_nominal_stress,
    uniaxial_cauchy_stiffness,
    uniaxial_nominal_stiffness,
    uniaxial_nominal_stress,
)
from viscera.materials import MaterialSpec

FloatArray = npt.NDArray[np.float64]
Dataset = UniaxialData | RelaxationData | CreepData

__all__ = [
    "FitError",
    "UnstableFitError",
    "ParameterEstimate",
    "DatasetFit",
    "FitResult",
    "fit",
    "fit_hyperelastic",
    "fit_prony",
    "fit_creep",
    "check_stability",
    "predict",
    "SUBSTEPS",
    "CONDITION_WARNING",
]

#: Sub-steps per sample interval in which the stretch (or load) changes: the engine's recurrence
#: assumes S_e linear in time within a step; 8 cuts make that error negligible for sampled ramps.
SUBSTEPS = 8
#: Condition number of the column-scaled Jacobian above which parameters are reported as not
#: identifiable (Belsley, Kuh & Welsch 1980: condition indices above 30 signal moderate and above
#: 100 strong collinearity).
CONDITION_WARNING = 100.0


@dataclass(frozen=True)
class ParameterEstimate:
    """One fitted parameter: value, standard error and 95% confidence interval, in ``unit``."""

    name: str
    value: float
    stderr: float
    ci_low: float
    ci_high: float
    unit: str


@dataclass(frozen=True)
class DatasetFit:
    """How well one data set is fitted: RMS residual in its unit and relative to its RMS, and R^2."""

    name: str
    kind: str
    n: int
    rms: float
    unit: str
    rms_relative: float
    r2: float


@dataclass(frozen=True)
class FitResult:
    """A fitted material: parameters with confidence intervals, goodness of fit and identifiability.

    ``coefficients_pa`` always holds the full reduced polynomial (also when it was fixed and not
    fitted); ``g``/``tau_s`` the Prony series (sorted by tau). ``warnings`` lists identifiability
    problems (also issued as :class:`UserWarning` by the fit functions).
    """

    parameters: tuple[ParameterEstimate, ...]
    coefficients_pa: tuple[float, ...]
    g: tuple[float, ...]
    tau_s: tuple[float, ...]
    datasets: tuple[DatasetFit, ...]
    n_points: int
    condition_number: float
    correlation: FloatArray
    warnings: tuple[str, ...]
    stability_range: tuple[float, float]
    data: tuple[Dataset, ...] = field(repr=False)
    substeps: int = SUBSTEPS

    @property
    def names(self) -> list[str]:
        """Fitted parameter names (C10.., g1.., tau1..)."""
        return [p.name for p in self.parameters]

    @property
    def values(self) -> FloatArray:
        """Fitted parameter values (units: :attr:`ParameterEstimate.unit`)."""
        return np.array([p.value for p in self.parameters])

    @property
    def stderr(self) -> FloatArray:
        """Standard errors of the fitted parameters."""
        return np.array([p.stderr for p in self.parameters])

    @property
    def ci95(self) -> FloatArray:
        """95% confidence intervals, shape (n_parameters, 2)."""
        return np.array([[p.ci_low, p.ci_high] for p in self.parameters])

    @property
    def n_parameters(self) -> int:
        """Number of fitted parameters."""
        return len(self.parameters)

    @property
    def shear_modulus_pa(self) -> float:
        """Initial (instantaneous) shear modulus mu = 2 C10 [Pa]."""
        return 2.0 * self.coefficients_pa[0] if self.coefficients_pa else float("nan")

    @property
    def g_inf(self) -> float:
        """Long-term fraction g_inf = 1 - sum g_k."""
        return 1.0 - float(sum(self.g))

    def estimate(self, name: str) -> ParameterEstimate:
        """The estimate of parameter ``name`` (e.g. ``"C10"``, ``"tau1"``)."""
        for p in self.parameters:
            if p.name == name:
                return p
        raise KeyError(f"no fitted parameter {name!r}; fitted: {', '.join(self.names)}")

    def predict(self, data: Dataset) -> FloatArray:
        """The fitted model at the samples of ``data`` (nominal stress [Pa], G(t) or stretch)."""
        return predict(data, self.coefficients_pa, self.g, self.tau_s, substeps=self.substeps)

    def to_material(self, name: str, *, density_kg_m3: float = 1000.0, bulk_modulus_pa: float | None = None,
                    volumetric: str = "simo_taylor", sources: Sequence[str] = ()) -> MaterialSpec:
        """The fitted material as a :class:`viscera.materials.MaterialSpec` (``fit`` holds the provenance).

        ``bulk_modulus_pa`` [Pa] is not fitted (the model is incompressible); ``None`` leaves the
        engine's default of ``viscera.DEFAULT_BULK_PER_SHEAR`` (1000) x mu.
        """
        if not self.coefficients_pa:
            raise FitError("this fit has no hyperelastic coefficients (normalised relaxation data fit only the Prony series)",
                           hint="fit uniaxial data too, or pass coefficients_pa to fit_prony")
        if bulk_modulus_pa is not None and not (math.isfinite(bulk_modulus_pa) and bulk_modulus_pa > 0):
            raise FitError(f"bulk modulus {bulk_modulus_pa!r} Pa must be positive", hint=f"e.g. {vc.DEFAULT_BULK_PER_SHEAR:g} x the shear modulus 2 C10")
        from viscera import __version__

        provenance: dict[str, Any] = {
            "tool": f"viscera fit {__version__}",
            "model": "incompressible uniaxial, engine QLV recurrence (docs/fitting.md)",
            "sources": list(sources) or [d.name for d in self.data],
            "n_points": self.n_points,
            "condition_number": float(self.condition_number),
            "stability_range_stretch": list(self.stability_range),
            "parameters": {p.name: {"value": p.value, "stderr": p.stderr, "ci95": [p.ci_low, p.ci_high], "unit": p.unit}
                           for p in self.parameters},
            "datasets": {d.name: {"kind": d.kind, "n": d.n, "rms": d.rms, "unit": d.unit,
                                  "rms_relative": d.rms_relative, "r2": d.r2} for d in self.datasets},
        }
        if self.warnings:
            provenance["warnings"] = list(self.warnings)
        params: dict[str, Any] = {"coefficients_pa": [float(c) for c in self.coefficients_pa]}
        if bulk_modulus_pa is not None:
            params["bulk_modulus_pa"] = float(bulk_modulus_pa)
        return MaterialSpec(name=name, law="reduced_polynomial", parameters=params, g=tuple(self.g),
                            tau_s=tuple(self.tau_s), density_kg_m3=density_kg_m3, volumetric=volumetric,
                            fit=_finite(provenance))

    def format(self) -> str:
        """A plain-text table: parameters with standard errors and 95% CIs, residuals, warnings."""
        lines = [f"{'parameter':<10} {'value':>12} {'std. error':>11} {'95% confidence interval':>28}  unit"]
        for p in self.parameters:
            lines.append(f"{p.name:<10} {_g(p.value):>12} {_g(p.stderr):>11} "
                         f"{'[' + _g(p.ci_low) + ', ' + _g(p.ci_high) + ']':>28}  {p.unit}")
        fitted = {p.name for p in self.parameters}
        fixed = [f"C{i}0 = {_g(c)} Pa" for i, c in enumerate(self.coefficients_pa, 1) if f"C{i}0" not in fitted]
        if fixed:
            lines.append("fixed: " + ", ".join(fixed))
        derived = []
        if self.coefficients_pa:
            derived.append(f"mu = 2 C10 = {_g(self.shear_modulus_pa)} Pa")
        if self.g:
            derived.append(f"g_inf = {self.g_inf:.4f}")
        if derived:
            lines.append("derived: " + ", ".join(derived))
        lines.append("")
        lines.append(f"{'data set':<28} {'kind':<11} {'n':>5} {'RMS residual':>16} {'relative':>9} {'R^2':>9}")
        for d in self.datasets:
            lines.append(f"{d.name[:28]:<28} {d.kind:<11} {d.n:>5} {_g(d.rms) + ' ' + d.unit:>16} "
                         f"{100 * d.rms_relative:>8.2f}% {d.r2:>9.5f}")
        lines.append(f"{self.n_points} points, {self.n_parameters} parameters; condition number "
                     f"{self.condition_number:.3g}; stable for stretch {self.stability_range[0]:.3g}..{self.stability_range[1]:.3g}")
        lines.extend(f"warning: {w}" for w in self.warnings)
        return "\n".join(lines)

    def plot(self, path: str | Path) -> Path:
        """Writes a PNG of each data set and the fitted model."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        n = len(self.data)
        fig, axes = plt.subplots(1, n, figsize=(5 * n, 4), squeeze=False)
        for ax, d in zip(axes[0], self.data):
            model = self.predict(d)
            if isinstance(d, UniaxialData):
                order = np.argsort(d.stretch) if d.time_s is None else np.arange(d.n)
                ax.plot(d.stretch, d.nominal_stress_pa / 1e3, ".", ms=3, label="data")
                ax.plot(d.stretch[order], model[order] / 1e3, "-", label="fit")
                ax.set_xlabel("stretch [-]")
                ax.set_ylabel("nominal stress [kPa]")
            elif isinstance(d, RelaxationData):
                scale, unit = (1.0, "sigma/sigma(0+) [-]") if d.normalised else (1e-3, "nominal stress [kPa]")
                ax.plot(d.time_s, d.nominal_stress_pa * scale, ".", ms=3, label="data")
                ax.plot(d.time_s, model * scale, "-", label="fit")
                ax.set_xlabel("time [s]")
                ax.set_ylabel(unit)
            else:
                ax.plot(d.time_s, d.stretch, ".", ms=3, label="data")
                ax.plot(d.time_s, model, "-", label="fit")
                ax.set_xlabel("time [s]")
                ax.set_ylabel("stretch [-]")
            ax.set_title(d.name)
            ax.legend()
            ax.grid(alpha=0.3)
        fig.tight_layout()
        path = Path(path)
        fig.savefig(path, dpi=120)
        plt.close(fig)
        return path


def _g(x: float) -> str:
    return f"{x:.5g}" if math.isfinite(x) else "inf" if x > 0 else "-inf" if x < 0 else "nan"


def _finite(d: Any) -> Any:
    """The provenance with non-finite numbers as strings (TOML readers differ on inf/nan)."""
    if isinstance(d, dict):
        return {k: _finite(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_finite(v) for v in d]
    if isinstance(d, float) and not math.isfinite(d):
        return str(d)
    return d


# ----------------------------------------------------------------------------------------------
# The model of each data set


def predict(data: Dataset, coefficients_pa: Sequence[float], g: Sequence[float] = (), tau_s: Sequence[float] = (),
            *, substeps: int = SUBSTEPS) -> FloatArray:
    """The engine's homogeneous response at the samples of ``data``.

    Uniaxial: nominal stress [Pa] (instantaneous: the elastic law; long term: g_inf times it; with
    ``time_s``: QLV along the recorded history). Relaxation: nominal stress [Pa], or G(t - t0) when
    normalised. Creep: stretch.
    """
    c = np.asarray(coefficients_pa, dtype=float)
    if isinstance(data, UniaxialData):
        if data.time_s is not None:
            return qlv_nominal_stress(data.time_s, data.stretch, c, g, tau_s, substeps=substeps)
        p = uniaxial_nominal_stress(data.stretch, c)
        return p * (1.0 - float(np.sum(g))) if data.limit == "long_term" else p
    if isinstance(data, RelaxationData):
        if data.normalised:
            t0 = data.history_time_s[0] if data.history_time_s is not None else data.time_s[0]
            dt = (data.time_s - t0)[:, None]
            return 1.0 - float(np.sum(g)) + (np.asarray(g)[None, :] * np.exp(-dt / np.asarray(tau_s)[None, :])).sum(axis=1) \
                if len(g) else np.ones(data.n)
        t, lam, idx = data.grid()
        return qlv_nominal_stress(t, lam, c, g, tau_s, substeps=substeps)[idx]
    t, p, idx = data.grid()
    return qlv_creep_stretch(t, p, c, g, tau_s, substeps=substeps)[idx]


def _observed(data: Dataset) -> tuple[FloatArray, str, str, FloatArray]:
    """(observations, kind, unit, magnitude used for relative errors) of a data set."""
    if isinstance(data, UniaxialData):
        return data.nominal_stress_pa, "uniaxial", "Pa", data.nominal_stress_pa
    if isinstance(data, RelaxationData):
        return data.nominal_stress_pa, "relaxation", "-" if data.normalised else "Pa", data.nominal_stress_pa
    return data.stretch, "creep", "-", data.stretch - 1.0  # relative to the strain, not the stretch


# ----------------------------------------------------------------------------------------------
# Physical validity


def check_stretch_range(data: Sequence[Dataset], margin: float) -> tuple[float, float]:
    """Stretch range on which stability is checked: the data's ln(lambda) range, extended by
    ``margin`` (fraction) beyond each end and always containing lambda = 1."""
    if not (math.isfinite(margin) and margin >= 0):
        raise FitError(f"stability margin {margin!r} must be a non-negative fraction", hint="e.g. 0.5 (50%)")
    lams = np.concatenate([d.stretch for d in data] + [np.ones(1)])
    lo, hi = math.log(float(lams.min())), math.log(float(lams.max()))
    return math.exp((1.0 + margin) * lo), math.exp((1.0 + margin) * hi)


def check_stability(coefficients_pa: Sequence[float], g: Sequence[float] = (), tau_s: Sequence[float] = (),
                    stretch_range: tuple[float, float] = (0.5, 2.0)) -> None:
    """Raises :class:`UnstableFitError` unless the material is physically valid on ``stretch_range``.

    Conditions: mu = 2 C10 > 0; dsigma/dlambda > 0 and dP/dlambda > 0 in uniaxial tension and
    compression (Drucker) on ``stretch_range``; g_k >= 0, sum g_k < 1, tau_k > 0.
    """
    c = np.asarray(coefficients_pa, dtype=float)
    fewer = "fit fewer reduced-polynomial terms (--terms), or measure a wider stretch range"
    if c.size:
        if not np.all(np.isfinite(c)):
            raise UnstableFitError("a coefficient is not finite", fewer)
        if not c[0] > 0:
            raise UnstableFitError(f"initial shear modulus mu = 2 C10 = {2 * c[0]:.4g} Pa is not positive", fewer)
        lo, hi = stretch_range
        lam = np.unique(np.concatenate([np.geomspace(lo, hi, 801), [1.0]]))
        for label, stiffness in (("Cauchy", uniaxial_cauchy_stiffness), ("nominal", uniaxial_nominal_stiffness)):
            k = stiffness(lam, c)
            bad = np.flatnonzero(~(k > 0))
            if bad.size:
                i = min(bad, key=lambda j: abs(math.log(lam[j])))  # the violation nearest to lambda = 1
                raise UnstableFitError(
                    f"the uniaxial {label} stress decreases with stretch at lambda = {lam[i]:.4g} "
                    f"(d stress/d stretch = {k[i]:.4g} Pa; Drucker stability checked on stretch {lo:.4g}..{hi:.4g})",
                    fewer)
    gg, tt = np.asarray(g, dtype=float), np.asarray(tau_s, dtype=float)
    if gg.size != tt.size:
        raise UnstableFitError(f"{gg.size} g values but {tt.size} tau values", "give one tau per g")
    if gg.size:
        if not np.all(np.isfinite(gg)) or np.any(gg < 0):
            raise UnstableFitError(f"a Prony fraction is negative or not finite (g = {gg.tolist()})", "fit fewer Prony terms (--prony)")
        if not gg.sum() < 1:
            raise UnstableFitError(f"the Prony fractions sum to {gg.sum():.4g} >= 1 (no long-term modulus)", "fit fewer Prony terms (--prony)")
        if not np.all(np.isfinite(tt)) or np.any(tt <= 0):
            raise UnstableFitError(f"a Prony time constant is not positive (tau = {tt.tolist()} s)", "fit fewer Prony terms (--prony)")


# ----------------------------------------------------------------------------------------------
# The least-squares problem


@dataclass
class _Problem:
    """Parameter layout, coordinate maps and the weighted residual of a (joint) fit."""

    data: list[Dataset]
    n_terms: int
    n_prony: int
    fixed_c: FloatArray | None
    sigma: list[float]
    substeps: int
    point_weights: list[FloatArray | None]

    @property
    def n_c(self) -> int:
        return 0 if self.fixed_c is not None else self.n_terms

    @property
    def n_params(self) -> int:
        return self.n_c + 2 * self.n_prony

    def names_units(self) -> list[tuple[str, str]]:
        out = [(f"C{i}0", "Pa") for i in range(1, self.n_c + 1)]
        out += [(f"g{k}", "-") for k in range(1, self.n_prony + 1)]
        out += [(f"tau{k}", "s") for k in range(1, self.n_prony + 1)]
        return out

    def split(self, p: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Physical vector -> (C [Pa], g, tau [s])."""
        c = self.fixed_c if self.fixed_c is not None else p[: self.n_c]
        k = self.n_prony
        return c, p[self.n_c : self.n_c + k], p[self.n_c + k :]

    def to_physical(self, x: FloatArray) -> FloatArray:
        """Optimiser coordinates (kPa, logits, ln tau) -> physical (Pa, g, s)."""
        k = self.n_prony
        c = x[: self.n_c] * 1e3
        z = x[self.n_c : self.n_c + k]
        zmax = max(0.0, float(z.max())) if k else 0.0
        ez = np.exp(z - zmax)  # softmax with the implicit g_inf logit 0, shifted against overflow
        g = ez / (math.exp(-zmax) + ez.sum()) if k else z
        tau = np.exp(x[self.n_c + k :])
        return np.concatenate([c, g, tau])

    def to_optimiser(self, p: FloatArray) -> FloatArray:
        """Physical -> optimiser coordinates (the inverse of :meth:`to_physical`)."""
        c, g, tau = self.split(p)
        c_part = p[: self.n_c] / 1e3
        g_inf = 1.0 - g.sum()
        return np.concatenate([c_part, np.log(g / g_inf), np.log(tau)])

    def residual(self, p: FloatArray) -> FloatArray:
        """Weighted residuals (model - data) / sigma_d of all data sets at physical parameters ``p``."""
        c, g, tau = self.split(p)
        out = []
        for d, s, w in zip(self.data, self.sigma, self.point_weights):
            obs = _observed(d)[0]
            try:
                r = (predict(d, c, g, tau, substeps=self.substeps) - obs) / s
            except CreepSolveError:
                # The trial law cannot carry the creep load: a large, constant penalty sends the
                # optimiser back (only trial points, never a result, can be unstable here).
                r = np.full(obs.size, 1e3)
            out.append(r * w if w is not None else r)
        return np.concatenate(out)

    def dataset_residuals(self, p: FloatArray) -> list[FloatArray]:
        """Unweighted residuals (model - data) per data set."""
        c, g, tau = self.split(p)
        return [predict(d, c, g, tau, substeps=self.substeps) - _observed(d)[0] for d in self.data]


def _as_list(x: Dataset | Sequence[Dataset] | None) -> list[Dataset]:
    if x is None:
        return []
    if isinstance(x, (UniaxialData, RelaxationData, CreepData)):
        return [x]
    return list(x)


def _start_coefficients(prob: _Problem) -> FloatArray:
    """Initial C_i0 [Pa]: linear least squares on the (instantaneous or long-term) uniaxial curves,
    else a neo-Hookean estimate from the first sample of a time-dependent test."""
    n = prob.n_terms
    rows, rhs = [], []
    for d in prob.data:
        if isinstance(d, UniaxialData):
            # P = sum_i C_i0 * 2 (lambda - lambda^-2) i (I1 - 3)^{i-1}: linear in the C_i0.
            lam = d.stretch
            x = lam**2 + 2.0 / lam - 3.0
            a = np.column_stack([2.0 * (lam - lam**-2) * i * x ** (i - 1) for i in range(1, n + 1)])
            factor = 0.6 if d.limit == "long_term" and d.time_s is None else 1.0  # rough g_inf
            rows.append(a * factor)
            rhs.append(d.nominal_stress_pa)
    if rows:
        c, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
        if c[0] > 0:
            return c
    for d in prob.data:
        if isinstance(d, RelaxationData) and not d.normalised:
            lam, p = d.stretch[0], d.nominal_stress_pa[0]
        elif isinstance(d, CreepData):
            lam, p = d.stretch[0], d.nominal_stress_pa[0]
        elif isinstance(d, UniaxialData):
            i = int(np.argmax(np.abs(d.stretch - 1.0)))
            lam, p = d.stretch[i], d.nominal_stress_pa[i]
        else:
            continue
        denom = 2.0 * (lam - lam**-2)
        if abs(denom) > 1e-9 and p / denom > 0:
            return np.concatenate([[p / denom], np.zeros(n - 1)])
    return np.concatenate([[1e3], np.zeros(n - 1)])


def _tau_starts(prob: _Problem) -> list[FloatArray]:
    """Deterministic starting sets of tau [s]: log-spaced over the tests' time span, and shifted."""
    spans, steps = [], []
    for d in prob.data:
        t = getattr(d, "time_s", None)
        if t is not None and t.size > 1:
            spans.append(float(t[-1] - min(t[0], 0.0)))
            steps.append(float(np.diff(t).min()))
    span = max(spans) if spans else 1.0
    lo = max(2.0 * min(steps) if steps else span / 1e3, span / 1e3)
    hi = span / 3.0
    k = prob.n_prony
    base = np.geomspace(lo, hi, k + 2)[1:-1] if k > 1 else np.array([math.sqrt(lo * hi) / 3.0])
    return [base, base * 0.3, base * 3.0]


def _run(prob: _Problem, starts: list[FloatArray], max_nfev: int | None) -> FloatArray:
    """Best optimum (physical parameters) over the deterministic starts."""
    best, best_cost = None, math.inf
    for p0 in starts:
        x0 = prob.to_optimiser(p0)
        sol = optimize.least_squares(lambda x: prob.residual(prob.to_physical(x)), x0, method="trf",
                                     x_scale="jac", max_nfev=max_nfev)
        if np.isfinite(sol.cost) and sol.cost < best_cost:
            best, best_cost = sol.x, sol.cost
    if best is None:
        raise FitError("the least-squares fit failed from every start (non-finite residuals)",
                       hint="check the data units and the stretch of the tests")
    return prob.to_physical(best)


def _jacobian(fun: Callable[[FloatArray], FloatArray], p: FloatArray, scales: FloatArray) -> FloatArray:
    """Central-difference Jacobian of ``fun`` in the physical parameters (relative steps 1e-5)."""
    cols = []
    for j in range(p.size):
        h = 1e-5 * scales[j]
        e = np.zeros_like(p)
        e[j] = h
        cols.append((fun(p + e) - fun(p - e)) / (2.0 * h))
    return np.column_stack(cols)


def _fit(data: list[Dataset], n_terms: int, n_prony: int, *, coefficients_pa: Sequence[float] | None = None,
         stability_margin: float = 0.5, validate: bool = True, substeps: int = SUBSTEPS,
         point_weights: list[FloatArray | None] | None = None, max_nfev: int | None = None) -> FitResult:
    """The common fitting driver (see :func:`fit`)."""
    if not data:
        raise FitError("no data to fit", hint="give uniaxial, relaxation and/or creep data")
    if not isinstance(n_terms, (int, np.integer)) or not 1 <= n_terms <= 6:
        raise FitError(f"n_terms = {n_terms!r}: the reduced polynomial has 1 to 6 terms (the engine's range)",
                       hint="e.g. --terms 5")
    if not isinstance(n_prony, (int, np.integer)) or not 0 <= n_prony <= 6:
        raise FitError(f"n_prony = {n_prony!r}: the Prony series has 0 to 6 terms", hint="e.g. --prony 2")
    timed = [d for d in data if isinstance(d, (RelaxationData, CreepData)) or (isinstance(d, UniaxialData) and d.time_s is not None)]
    if n_prony and not timed:
        raise FitError(f"{n_prony} Prony terms asked for, but no data depend on time",
                       hint="add relaxation or creep data, or fit 0 Prony terms (--prony 0)")
    if not n_prony and any(isinstance(d, UniaxialData) and d.limit == "long_term" and d.time_s is None for d in data):
        raise FitError("a long-term (relaxed) uniaxial curve needs the Prony series to relate it to the instantaneous moduli",
                       hint="add relaxation or creep data and Prony terms, or treat the curve as instantaneous")
    fixed = None
    if coefficients_pa is not None:
        fixed = np.asarray(coefficients_pa, dtype=float).ravel()
        n_terms = fixed.size
        check_stability(fixed, stretch_range=check_stretch_range(data, stability_margin))
    sigma = []
    for d in data:
        _, _, _, mag = _observed(d)
        rms = float(np.sqrt(np.mean(mag**2)))
        if not rms > 0:
            raise DataError(f"{d.name}: the data are all zero (no {'strain' if isinstance(d, CreepData) else 'stress'})")
        sigma.append(0.01 * rms)  # assume 1% noise until the residuals say otherwise
    prob = _Problem(data, n_terms, n_prony, fixed, sigma, substeps, point_weights or [None] * len(data))
    n = sum(d.n for d in data)
    if prob.n_params == 0:
        raise FitError("nothing to fit: the hyperelastic coefficients are fixed and there are no Prony terms",
                       hint="ask for Prony terms (--prony K)")
    if n <= prob.n_params:
        raise DataError(f"{n} data points for {prob.n_params} parameters: at least {prob.n_params + 1} are needed",
                        hint="fit fewer terms (--terms/--prony) or give more data points")

    c0 = _start_coefficients(prob) if fixed is None else np.zeros(0)
    g0 = np.full(n_prony, 0.6 / n_prony) if n_prony else np.zeros(0)
    starts = [np.concatenate([c0[: prob.n_c], g0, tau]) for tau in _tau_starts(prob)] if n_prony else [c0]
    p = _run(prob, starts, max_nfev)
    if len(data) > 1:
        # Re-weight by each data set's own residual RMS (its noise estimate) and refit from there.
        res = prob.dataset_residuals(p)
        prob.sigma = [max(float(np.sqrt(np.mean(r**2))), 1e-9 * s) for r, s in zip(res, sigma)]
        p = _run(prob, [p], max_nfev)
    if n_prony:  # order the Prony terms by time constant
        c, g, tau = prob.split(p)
        order = np.argsort(tau)
        p = np.concatenate([p[: prob.n_c], g[order], tau[order]])
    return _summarise(prob, p, stability_margin, validate)


def _summarise(prob: _Problem, p: FloatArray, stability_margin: float, validate: bool) -> FitResult:
    """Standard errors, confidence intervals, goodness of fit, identifiability and validity."""
    c, g, tau = prob.split(p)
    n, m = sum(d.n for d in prob.data), prob.n_params
    cmax = float(np.max(np.abs(c))) if c.size else 1.0
    scales = np.concatenate([np.maximum(np.abs(p[: prob.n_c]), 1e-3 * cmax), np.maximum(g, 1e-3), tau])
    jac = _jacobian(prob.residual, p, scales)
    r = prob.residual(p)
    dof = n - m
    s2 = float(r @ r) / dof
    # Column scaling makes the condition number a property of the parameters' identifiability,
    # not of their units.
    norms = np.linalg.norm(jac, axis=0)
    norms[norms == 0] = 1.0
    js = jac / norms
    u, sv, vt = np.linalg.svd(js, full_matrices=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    with np.errstate(divide="ignore"):
        inv_s2 = np.where(sv > sv[0] * 1e-14, 1.0 / sv**2, np.inf)
    cov_s = (vt.T * inv_s2) @ vt if np.all(np.isfinite(inv_s2)) else np.full((m, m), np.inf)
    cov = s2 * cov_s / np.outer(norms, norms)
    se = np.sqrt(np.abs(np.diag(cov)))
    tq = float(stats.t.ppf(0.975, dof))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se)
    names_units = prob.names_units()
    params = tuple(ParameterEstimate(nm, float(v), float(e), float(v - tq * e), float(v + tq * e), un)
                   for (nm, un), v, e in zip(names_units, p, se))
    notes = []
    if cond > CONDITION_WARNING:
        pairs = sorted(((abs(corr[i, j]), i, j) for i in range(m) for j in range(i + 1, m) if np.isfinite(corr[i, j])),
                       reverse=True)
        strong = [f"{names_units[i][0]}/{names_units[j][0]} (r = {corr[i, j]:+.3f})" for a, i, j in pairs if a > 0.99][:4]
        notes.append(f"the parameters are not all identifiable from these data (condition number {cond:.3g} > "
                     f"{CONDITION_WARNING:g})" + (f"; strongly correlated: {', '.join(strong)}" if strong else "")
                     + "; the fitted curves are reliable, the individual values and intervals are not: "
                     "fit fewer terms or add data (a wider stretch range, another test)")
    loose = [pe.name for pe in params if not abs(pe.stderr) < abs(pe.value)]
    if loose:
        notes.append(f"the 95% interval of {', '.join(loose)} includes zero (standard error >= value)")
    fits = []
    for d, res in zip(prob.data, prob.dataset_residuals(p)):
        obs, kind, unit, mag = _observed(d)
        rms = float(np.sqrt(np.mean(res**2)))
        sst = float(np.sum((obs - obs.mean()) ** 2))
        fits.append(DatasetFit(d.name, kind, d.n, rms, unit, rms / float(np.sqrt(np.mean(mag**2))),
                               1.0 - float(np.sum(res**2)) / sst if sst > 0 else float("nan")))
    rng = check_stretch_range(prob.data, stability_margin)
    result = FitResult(params, tuple(float(x) for x in c), tuple(float(x) for x in g), tuple(float(x) for x in tau),
                       tuple(fits), n, cond, corr, tuple(notes), rng, tuple(prob.data), prob.substeps)
    if validate:
        try:
            check_stability(c if c.size and not all(isinstance(d, RelaxationData) and d.normalised for d in prob.data)
                            else np.zeros(0), g, tau, rng)
        except UnstableFitError as e:
            raise UnstableFitError(e.reason, e.hint or "", result) from None
    for note in notes:
        warnings.warn(note, UserWarning, stacklevel=4)
    return result


# ----------------------------------------------------------------------------------------------
# Public fitting functions


def fit(uniaxial: UniaxialData | Sequence[UniaxialData] | None = None,
        relaxation: RelaxationData | Sequence[RelaxationData] | None = None,
        creep: CreepData | Sequence[CreepData] | None = None, *, n_terms: int = 5, n_prony: int = 2,
        coefficients_pa: Sequence[float] | None = None, stability_margin: float = 0.5, validate: bool = True,
        substeps: int = SUBSTEPS, max_nfev: int | None = None) -> FitResult:
    """Joint least-squares fit of the reduced polynomial (``n_terms`` C_i0) and the Prony series
    (``n_prony`` pairs g_k, tau_k) to any mix of uniaxial, relaxation and creep data.

    ``coefficients_pa`` [Pa] fixes the hyperelastic part (only the Prony series is fitted).
    ``stability_margin`` is the fraction by which the data's log-strain range is extended for the
    stability check. Raises :class:`UnstableFitError` for a physically invalid optimum (unless
    ``validate=False``), :class:`DataError` for unusable data, :class:`FitError` otherwise; issues
    a :class:`UserWarning` when parameters are not identifiable.
    """
    data = _as_list(uniaxial) + _as_list(relaxation) + _as_list(creep)
    return _fit(data, n_terms, n_prony, coefficients_pa=coefficients_pa, stability_margin=stability_margin,
                validate=validate, substeps=substeps, max_nfev=max_nfev)


def fit_hyperelastic(stretch: npt.ArrayLike, nominal_stress_pa: npt.ArrayLike, n_terms: int, *,
                     weights: npt.ArrayLike | None = None, limit: str = "instantaneous",
                     stability_margin: float = 0.5, validate: bool = True) -> FitResult:
    """Fits C10..C{n_terms}0 [Pa] to a uniaxial curve: stretch (dimensionless) vs nominal stress [Pa].

    ``weights`` (dimensionless, one per point) multiply the residuals (e.g. 1/relative noise).
    """
    data = UniaxialData(stretch, nominal_stress_pa, limit=limit)  # type: ignore[arg-type]
    w = None
    if weights is not None:
        w = np.asarray(weights, dtype=float).ravel()
        if w.shape != data.stretch.shape:
            raise DataError(f"uniaxial: {w.size} weights for {data.n} points")
        bad = np.flatnonzero(~(np.isfinite(w) & (w >= 0)))
        if bad.size:
            raise DataError(f"uniaxial: weight {w[bad[0]]!r} at row {bad[0] + 1} is not a finite non-negative number")
    return _fit([data], n_terms, 0, stability_margin=stability_margin, validate=validate, point_weights=[w])


def fit_prony(time_s: npt.ArrayLike, stress: npt.ArrayLike, n_terms: int, *, stretch: float | npt.ArrayLike,
              ramp_time_s: float = 0.0, coefficients_pa: Sequence[float] | None = None, normalised: bool = False,
              validate: bool = True) -> FitResult:
    """Fits ``n_terms`` Prony pairs (g_k, tau_k [s]) to a relaxation test.

    ``stress`` is the nominal stress [Pa] or, with ``normalised=True``, sigma(t)/sigma(0+) of an
    ideal step (dimensionless). ``stretch`` is the held stretch (a linear ramp from 1 over
    ``ramp_time_s`` [s], 0 for an ideal step at t = 0) or the stretch at each sample.
    ``coefficients_pa`` [Pa] gives the hyperelastic law; without it (and not normalised) the
    instantaneous stress is fitted as a one-term (neo-Hookean) C10 at the tested stretch.
    """
    lam = np.asarray(stretch, dtype=float)
    if lam.ndim == 0:
        data = RelaxationData.ramp_hold(time_s, stress, float(lam), ramp_time_s, normalised=normalised)
    else:
        if ramp_time_s:
            raise FitError("ramp_time_s is for a held stretch; an array of stretches already is the history")
        data = RelaxationData(time_s, stress, lam, normalised=normalised)
    if normalised:
        if coefficients_pa is not None:
            return _fit([data], len(coefficients_pa), n_terms, coefficients_pa=coefficients_pa, validate=validate)
        # G(t) does not depend on the elastic law: fix a placeholder C10 and drop it from the result.
        result = _fit([data], 1, n_terms, coefficients_pa=[1.0], validate=validate)
        return dataclasses.replace(result, coefficients_pa=())
    if coefficients_pa is None:
        return _fit([data], 1, n_terms, validate=validate)
    return _fit([data], len(coefficients_pa), n_terms, coefficients_pa=coefficients_pa, validate=validate)


def fit_creep(time_s: npt.ArrayLike, stretch: npt.ArrayLike, n_terms: int, *, nominal_stress_pa: float | npt.ArrayLike,
              ramp_time_s: float = 0.0, coefficients_pa: Sequence[float] | None = None,
              validate: bool = True) -> FitResult:
    """Fits ``n_terms`` Prony pairs (g_k, tau_k [s]) to a creep test: stretch (dimensionless) vs time [s].

    ``nominal_stress_pa`` [Pa] is the held load (a linear ramp from 0 over ``ramp_time_s`` [s], 0 for
    a step at t = 0) or the load at each sample. ``coefficients_pa`` [Pa] gives the hyperelastic law;
    without it a one-term (neo-Hookean) C10 is fitted too.
    """
    p = np.asarray(nominal_stress_pa, dtype=float)
    if p.ndim == 0:
        data = CreepData.ramp_hold(time_s, stretch, float(p), ramp_time_s)
    else:
        if ramp_time_s:
            raise FitError("ramp_time_s is for a held load; an array of stresses already is the history")
        data = CreepData(time_s, stretch, p)
    if coefficients_pa is None:
        return _fit([data], 1, n_terms, validate=validate)
    return _fit([data], len(coefficients_pa), n_terms, coefficients_pa=coefficients_pa, validate=validate)
