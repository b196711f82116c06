"""Viscera: nonlinear visco-hyperelastic finite elements for soft tissue.

The engine is written in Rust (``viscera._core``); this package is its Python interface. Units are
SI throughout (m, kg, s, N, Pa).
"""

from __future__ import annotations

from viscera._core import __version__
from viscera.exceptions import (
    BadElementsError,
    BoundaryConditionError,
    InvertedError,
    MaterialError,
    MeshError,
    NotConvergedError,
    ParameterError,
    SingularError,
    StateMismatchError,
    VisceraError,
)

__all__ = [
    "BadElementsError",
    "BoundaryConditionError",
    "InvertedError",
    "MaterialError",
    "MeshError",
    "NotConvergedError",
    "ParameterError",
    "SingularError",
    "StateMismatchError",
    "VisceraError",
    "__version__",
]
