"""Viscera: nonlinear visco-hyperelastic finite elements for soft tissue.

The engine is written in Rust (``viscera._core``); this package is its Python interface. Units are
SI throughout (m, kg, s, N, Pa).

The objects follow MuJoCo's split between an immutable model and a mutable state:

>>> import numpy as np, viscera as vc
>>> mesh = vc.Mesh.box_grid([4, 1, 1], [0.04, 0.01, 0.01])        # 4 cm bar [m]
>>> x = mesh.points
>>> model = vc.Model(mesh, vc.Material.liver(), fixed=np.flatnonzero(x[:, 0] == 0).tolist(),
...                  loads=[vc.Load.nodal_force(np.flatnonzero(x[:, 0] == 0.04).tolist(), [1e-3, 0, 0])])
>>> model.element                                                # locking-free by default
'tet4anp'
>>> state = model.new_state()
>>> steps = vc.Solver().static(model, state, n_steps=2)
>>> bool(state.displacement[:, 0].max() > 0)
True
"""

from __future__ import annotations

from viscera._core import (
    DEFAULT_BULK_PER_SHEAR,
    LIVER_COEFFICIENTS_PA,
    LIVER_PRONY_TERMS,
    MAX_LOAD_STEPS,
    MAX_NODES,
    MAX_TETS,
    MAX_TIME_STEPS,
    Dirichlet,
    Load,
    Material,
    Mesh,
    Model,
    Prony,
    Solver,
    State,
    TimeFunction,
    __version__,
)
from viscera.exceptions import (
    BadElementsError,
    BoundaryConditionError,
    InvertedError,
    MaterialError,
    MeshError,
    NotConvergedError,
    ParameterError,
    ReducedModelError,
    SingularError,
    StateMismatchError,
    VisceraError,
)

__all__ = [
    "DEFAULT_BULK_PER_SHEAR",
    "LIVER_COEFFICIENTS_PA",
    "LIVER_PRONY_TERMS",
    "MAX_LOAD_STEPS",
    "MAX_NODES",
    "MAX_TETS",
    "MAX_TIME_STEPS",
    "Dirichlet",
    "Load",
    "Material",
    "Mesh",
    "Model",
    "Prony",
    "Solver",
    "State",
    "TimeFunction",
    "BadElementsError",
    "BoundaryConditionError",
    "InvertedError",
    "MaterialError",
    "MeshError",
    "NotConvergedError",
    "ParameterError",
    "ReducedModelError",
    "SingularError",
    "StateMismatchError",
    "VisceraError",
    "__version__",
]
