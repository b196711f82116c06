"""Exceptions raised by viscera.

Every error from the engine is an instance of :class:`VisceraError`, and each kind of problem has
exactly one class, so ``except viscera.MeshError:`` catches precisely the mesh problems. The four
classes for bad *input* (:class:`MeshError`, :class:`MaterialError`,
:class:`BoundaryConditionError`, :class:`ParameterError`) are also :class:`ValueError`\\ s, so code
that validates arguments generically keeps working. The message always says what is wrong and how
to fix it.

The classes are defined in the compiled module :mod:`viscera._core` (their ``__module__``); this
module re-exports them and documents when each one is raised.
"""

from __future__ import annotations

from typing import Any

from viscera import _core

VisceraError = _core.VisceraError
VisceraError.__doc__ = """Base class of every error raised by viscera.

Catch this to handle any failure of the engine; it is never raised itself.
"""

MeshError = _core.MeshError
MeshError.__doc__ = """The mesh is unusable as given (also a ValueError).

Raised when building a model from nodes and tetrahedra that cannot form a valid mesh: fewer than
4 nodes or no tetrahedron, more than ``viscera.MAX_TETS`` tetrahedra or ``viscera.MAX_NODES``
nodes (checked before allocating, also by ``Mesh.box_grid``), a non-finite coordinate,
coordinates outside a plausible range for metres (beyond 1 km from the origin or a mesh under
1 um across: usually millimetres given as metres), a node index out of range (indices are
0-based), a tetrahedron repeating a node, nodes that belong to no tetrahedron, two tetrahedra on
the same nodes or two coincident nodes (a duplicated element or a mesh listed twice), or a file
that cannot be read. Fix the input mesh. (Arrays of the wrong shape or dtype are rejected earlier with a plain ValueError.)
"""

BadElementsError = _core.BadElementsError
BadElementsError.__doc__ = """The reference mesh has inverted or degenerate tetrahedra.

Raised when building a model whose reference configuration contains tetrahedra with negative
(``kind == "inverted"``) or near-zero (``kind == "degenerate"``) volume. Attributes:

* ``kind`` (str): ``"inverted"`` or ``"degenerate"``;
* ``count`` (int): how many elements are affected in total;
* ``elements`` (list[int]): the first affected element indices (at most 20).

Inverted elements usually mean the node order of some tetrahedra is flipped; degenerate ones
need remeshing.
"""

MaterialError = _core.MaterialError
MaterialError.__doc__ = """A material parameter is out of its physical range (also a ValueError).

Raised when a material law or model is created with, e.g., a non-positive shear or bulk modulus,
a non-positive or non-finite density, or a Prony series whose terms are negative, have
non-positive time constants, or sum to 1 or more.
"""

BoundaryConditionError = _core.BoundaryConditionError
BoundaryConditionError.__doc__ = """A boundary condition or load is inconsistent (also a ValueError).

Raised when a displacement constraint or load refers to nodes or faces that do not exist, has no
nodes, has a non-finite value, when a nodal force names a node twice, when two displacement
constraints prescribe different values for the same direction of a node, or when a surface load
is put on a face that is not on the boundary of the mesh.
"""

ParameterError = _core.ParameterError
ParameterError.__doc__ = """Solver or analysis settings are out of range (also a ValueError).

Raised when, e.g., the number of load steps, the time step, tolerances or iteration limits are
non-positive or otherwise invalid; when a run would take more than ``viscera.MAX_TIME_STEPS``
time steps or ``viscera.MAX_LOAD_STEPS`` load increments; when a displacement set on a state is
not finite; or when a relaxation function or time function is evaluated at a negative or
non-finite time.
"""

SingularError = _core.SingularError
SingularError.__doc__ = """The stiffness matrix is singular.

Raised during a solve when the linear system cannot be factorised, usually because rigid-body
motion is not prevented: add enough Dirichlet boundary conditions to fix the body in space.
"""

InvertedError = _core.InvertedError
InvertedError.__doc__ = """An element turned inside out (J <= 0) during the solve.

Raised when an element's volume ratio becomes non-positive and no step cut-back could avoid it:
the load step is too large, or the load is beyond what the mesh can carry. Attributes:

* ``element`` (int): the element index;
* ``jacobian`` (float): its volume ratio J;
* ``time`` (float): the time (or load factor) at which it happened.
"""

NotConvergedError = _core.NotConvergedError
NotConvergedError.__doc__ = """Newton did not converge even after all step cut-backs.

Raised by quasi-static and dynamic solves. Try more load steps, a smaller time step, more
iterations, or check that the load is not beyond the structure's limit. Attributes:

* ``time`` (float): the time (or load factor) that could not be reached;
* ``cutbacks`` (int): the number of cut-backs tried;
* ``dt`` (float): the smallest step tried;
* ``reason`` (str): what failed last.
"""

StateMismatchError = _core.StateMismatchError
StateMismatchError.__doc__ = """A state was used with a model it does not belong to.

Raised when a state (displacements, velocities, internal variables) is passed to a solver or
model other than the one that created it, so its sizes or layout do not match, and when saved
state bytes (``Model.state_from_bytes``) are truncated, fail their checksum, come from an older
format or hold non-finite values.
"""

ReducedModelError = _core.ReducedModelError
ReducedModelError.__doc__ = """The arrays of a reduced model are inconsistent (also a ValueError).

Raised when a :class:`viscera.realtime.ReducedRuntime` is built from a basis, reduced stiffness,
surface or creep terms that do not fit together: wrong sizes, non-finite values, indices out of
range or repeated, a reduced stiffness that is not symmetric positive definite, basis rows of fixed
nodes that are not zero, negative creep amplitudes or non-positive creep time constants. The
message names the array and the fix.
"""

# ----------------------------------------------------------------------------------------------
# Errors of the Python layer (files, stores, fitting, the command line). Each module that raises
# one imports it from here; the old import paths (e.g. ``viscera.materials.MaterialFileError``)
# keep working because those modules import the names.


class _WithHint:
    """Mixin: ``hint`` (optional) says what to do next; the CLI prints it under the message."""

    hint: str | None

    def __init__(self, message: str, hint: str | None = None):
        super().__init__(message)  # type: ignore[call-arg]
        self.hint = hint


class CliError(_WithHint, Exception):
    """A user-facing error of the command line: ``message`` says what is wrong, ``hint`` how to fix it."""


class ExperimentError(_WithHint, VisceraError, ValueError):
    """An experiment file or its overrides are invalid, a checkpoint is damaged, or an output
    folder is in the way; the message names the key or file and the fix, ``hint`` (optional)
    says what to do next."""


class MaterialFileError(MaterialError):
    """A material file is unreadable, of another format or version, or has invalid values."""


class MeshCheckError(MeshError):
    """A mesh failed :func:`viscera.meshing.quality.check_mesh` (also a ``viscera.MeshError`` and a
    ``ValueError``).

    ``problems`` lists each error found, with its message and repair option; the message lists
    them all.
    """

    def __init__(self, problems: list[Any], source: str = "the mesh"):
        self.problems = list(problems)
        lines = [f"{source} has {len(self.problems)} problem(s):"]
        for p in self.problems:
            fix = f" [repair: {p.repair}]" if p.repair else ""
            lines.append(f"  - {p.kind} ({p.count}): {p.message}{fix}")
        super().__init__("\n".join(lines))


class ReducedModelMismatchError(VisceraError):
    """A reduced model was used with a mesh (or problem) other than the one it was built from."""


class ReducedModelFileError(VisceraError, ValueError):
    """A file is not a reduced model, is of an unsupported version, or is damaged."""


class PatchColumnsMismatchError(ReducedModelFileError):
    """The patch columns a version 5 patched ``.vrom`` recomputes at load (static responses of its
    own problem) do not match the fingerprint its build stored: the file's problem or fingerprint
    was changed, or this viscera computes the responses otherwise than the one that wrote it."""


class StoreError(VisceraError):
    """A snapshot store is missing, unreadable, of another format, or does not hold what was asked."""


class StoreMismatchError(StoreError):
    """The store was made for another problem or design (mesh, material, boundary conditions,
    load cases); its message names what differs. Use a new store path for the new problem."""


class StoreDamagedError(StoreError):
    """A complete case of a snapshot store no longer matches the checksums written with it (a
    deleted or edited chunk); ``viscera train`` solves such cases again."""


class StoreBusyError(StoreError):
    """Another training run holds the store's lock."""


class FitError(_WithHint, ValueError):
    """A fit cannot be done or did not succeed; ``hint`` says what to change."""


class UnstableFitError(FitError, MaterialError):
    """The fitted parameters are physically invalid (unstable energy or an invalid Prony series).

    ``reason`` says which condition failed; ``result`` is the rejected fit result (for
    inspection and plotting, never to be used as a material).
    """

    def __init__(self, reason: str, hint: str, result: Any = None):
        super().__init__(f"the fitted material is physically invalid: {reason}", hint)
        self.reason = reason
        self.result = result


class CreepSolveError(ArithmeticError):
    """The creep equation P(lambda) = P_target has no positive root: the material is unstable there."""


class DataError(_WithHint, ValueError):
    """Measured data are unusable: the message names the file, row and column; ``hint`` the fix."""


__all__ = [
    "BadElementsError",
    "CliError",
    "CreepSolveError",
    "DataError",
    "ExperimentError",
    "FitError",
    "MaterialFileError",
    "MeshCheckError",
    "ReducedModelFileError",
    "PatchColumnsMismatchError",
    "ReducedModelMismatchError",
    "StoreBusyError",
    "StoreDamagedError",
    "StoreError",
    "StoreMismatchError",
    "UnstableFitError",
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
]
