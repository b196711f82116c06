"""Type stubs for the compiled module ``viscera._core`` (crates/viscera-py)."""

from typing import Literal

import numpy as np
import numpy.typing as npt

__version__: str

class VisceraError(Exception): ...
class MeshError(VisceraError, ValueError): ...

class BadElementsError(VisceraError):
    kind: Literal["inverted", "degenerate"]
    count: int
    elements: list[int]

class MaterialError(VisceraError, ValueError): ...
class BoundaryConditionError(VisceraError, ValueError): ...
class ParameterError(VisceraError, ValueError): ...
class SingularError(VisceraError): ...

class InvertedError(VisceraError):
    element: int
    jacobian: float
    time: float

class NotConvergedError(VisceraError):
    time: float
    cutbacks: int
    dt: float
    reason: str

class StateMismatchError(VisceraError): ...

# Internal: used by tests/test_packaging.py only.
def _selftest_sum(points: npt.NDArray[np.float64]) -> float: ...
def _selftest_roundtrip(
    nodes: npt.NDArray[np.float64],
    tets: npt.NDArray[np.int32] | npt.NDArray[np.int64],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]: ...
def _selftest_raise(
    variant: Literal[
        "Mesh",
        "BadElements",
        "Material",
        "BoundaryCondition",
        "Parameter",
        "Singular",
        "Inverted",
        "NotConverged",
        "StateMismatch",
    ],
) -> None: ...
