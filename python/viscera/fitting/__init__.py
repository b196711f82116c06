"""Material fitting: reduced-polynomial and Prony parameters from uniaxial, relaxation and creep tests.

The models are the engine's laws in closed form for a homogeneous, incompressible bar
(:mod:`viscera.fitting.homogeneous`); the fits are scipy least squares with confidence intervals
and a physical-validity check (:mod:`viscera.fitting.fit`); measured data and their CSV files are
in :mod:`viscera.fitting.data`. ``viscera fit`` is the command-line front end; docs/fitting.md
explains the method.

>>> import numpy as np
>>> from viscera.fitting import fit_hyperelastic, homogeneous
>>> lam = np.linspace(0.8, 1.3, 30)
>>> result = fit_hyperelastic(lam, homogeneous.uniaxial_nominal_stress(lam, [900.0, 1500.0]), 2)
>>> [round(c) for c in result.coefficients_pa]
[900, 1500]
"""

from __future__ import annotations

from viscera.fitting import homogeneous
from viscera.fitting.data import (
    CreepData,
    DataError,
    RelaxationData,
    UniaxialData,
    read_creep_csv,
    read_relaxation_csv,
    read_uniaxial_csv,
)
from viscera.fitting.fit import (
    DatasetFit,
    FitError,
    FitResult,
    ParameterEstimate,
    UnstableFitError,
    check_stability,
    fit,
    fit_creep,
    fit_hyperelastic,
    fit_prony,
    predict,
)

__all__ = [
    "CreepData",
    "DataError",
    "DatasetFit",
    "FitError",
    "FitResult",
    "ParameterEstimate",
    "RelaxationData",
    "UniaxialData",
    "UnstableFitError",
    "check_stability",
    "fit",
    "fit_creep",
    "fit_hyperelastic",
    "fit_prony",
    "homogeneous",
    "predict",
    "read_creep_csv",
    "read_relaxation_csv",
    "read_uniaxial_csv",
]
