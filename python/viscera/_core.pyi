"""Type stubs for the compiled module ``viscera._core`` (crates/viscera-py).

Docstrings live in the extension (``help(viscera.Model)``); these stubs carry the signatures
only. Parameter names, defaults and keyword-only markers mirror the ``#[pyo3(signature = ...)]``
of each binding (tests/test_model.py checks them against the runtime signatures). Classes are
final: the extension does not allow subclassing. Arrays returned are fresh copies.
"""

from collections.abc import Callable, Sequence
from typing import Literal, final

import numpy as np
import numpy.typing as npt
from typing_extensions import NotRequired, TypedDict

__all__ = [
    "__version__",
    "VisceraError",
    "MeshError",
    "BadElementsError",
    "MaterialError",
    "BoundaryConditionError",
    "ParameterError",
    "SingularError",
    "InvertedError",
    "NotConvergedError",
    "StateMismatchError",
    "Mesh",
    "Material",
    "Prony",
    "TimeFunction",
    "Load",
    "Dirichlet",
    "Model",
    "State",
    "Solver",
    "ReducedModelError",
    "ReducedRuntime",
    "RomState",
    "PatchedRuntime",
    "PatchedState",
    "FullRuntime",
    "FullState",
    "RealtimeLoop",
    "_selftest_sum",
    "_selftest_roundtrip",
    "_selftest_raise",
    "LIVER_COEFFICIENTS_PA",
    "LIVER_PRONY_TERMS",
    "DEFAULT_BULK_PER_SHEAR",
    "DEFAULT_ERROR_THRESHOLD",
    "MAX_TETS",
    "MAX_NODES",
    "MAX_TIME_STEPS",
    "MAX_LOAD_STEPS",
]

__version__: str
#: Human liver C10 .. C50 [Pa] (the founding paper).
LIVER_COEFFICIENTS_PA: list[float]
#: Human liver Prony terms (g_k, tau_k [s]).
LIVER_PRONY_TERMS: list[tuple[float, float]]
#: Default bulk modulus per initial shear modulus (kappa = 1000 mu).
DEFAULT_BULK_PER_SHEAR: float
#: Default threshold on a relative error estimate (0.05): the error a user is told about.
DEFAULT_ERROR_THRESHOLD: float
#: Most tetrahedra / nodes a mesh may have.
MAX_TETS: int
MAX_NODES: int
#: Most time steps one quasi_static / dynamic call may take.
MAX_TIME_STEPS: float
#: Most load increments one static solve (n_steps) or ramp (ramp_steps) may take.
MAX_LOAD_STEPS: int

_Float64Array = npt.NDArray[np.float64]
_Int64Array = npt.NDArray[np.int64]
_IndexArray = npt.NDArray[np.int32] | npt.NDArray[np.int64]
_Vec3 = Sequence[float] | _Float64Array
_Nodes = Sequence[int] | npt.NDArray[np.integer]
_Faces = Sequence[Sequence[int]] | npt.NDArray[np.integer]

_Element = Literal["tet4", "tet4anp"]
_Volumetric = Literal["simo_taylor", "quadratic", "log_squared"]
_Limit = Literal["instantaneous", "long_term"]

# ----------------------------------------------------------------------------------------------
# Exceptions (python/viscera/exceptions.py documents when each is raised)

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
class ReducedModelError(VisceraError, ValueError): ...

# ----------------------------------------------------------------------------------------------
# Mesh

@final
class Mesh:
    def __new__(cls, points: _Float64Array, tets: _IndexArray) -> Mesh: ...
    @staticmethod
    def box_grid(cells: Sequence[int], lengths: Sequence[float]) -> Mesh: ...
    @property
    def points(self) -> _Float64Array: ...
    @property
    def tets(self) -> _Int64Array: ...
    @property
    def volumes(self) -> _Float64Array: ...
    @property
    def n_nodes(self) -> int: ...
    @property
    def n_tets(self) -> int: ...
    @property
    def volume(self) -> float: ...
    def boundary_faces(self) -> _Int64Array: ...

# ----------------------------------------------------------------------------------------------
# Materials and viscoelasticity

@final
class Material:
    @staticmethod
    def reduced_polynomial(
        coefficients: Sequence[float],
        kappa: float | None = None,
        volumetric: _Volumetric = "simo_taylor",
    ) -> Material: ...
    @staticmethod
    def liver() -> Material: ...
    @staticmethod
    def mooney_rivlin(c10: float, c01: float, kappa: float, volumetric: _Volumetric = "simo_taylor") -> Material: ...
    @staticmethod
    def neo_hookean(mu: float, lam: float) -> Material: ...
    @staticmethod
    def neo_hookean_from_young_poisson(young: float, poisson: float) -> Material: ...
    @property
    def name(self) -> Literal["reduced_polynomial", "mooney_rivlin", "compressible_neo_hookean"]: ...
    @property
    def shear_modulus(self) -> float: ...
    @property
    def bulk_modulus(self) -> float: ...
    @property
    def nearly_incompressible(self) -> bool: ...
    def evaluate(self, f: _Float64Array) -> tuple[float, _Float64Array, _Float64Array]: ...

@final
class Prony:
    def __new__(cls, terms: Sequence[tuple[float, float]]) -> Prony: ...
    @staticmethod
    def liver() -> Prony: ...
    @property
    def terms(self) -> list[tuple[float, float]]: ...
    @property
    def g_inf(self) -> float: ...
    def relaxation(self, t: float) -> float: ...

# ----------------------------------------------------------------------------------------------
# Time functions, loads, supports

@final
class TimeFunction:
    @staticmethod
    def constant() -> TimeFunction: ...
    @staticmethod
    def step(t0: float = 0.0) -> TimeFunction: ...
    @staticmethod
    def ramp(t0: float, t1: float) -> TimeFunction: ...
    @staticmethod
    def table(times: Sequence[float], values: Sequence[float]) -> TimeFunction: ...
    def __call__(self, t: float) -> float: ...

@final
class Load:
    @staticmethod
    def nodal_force(nodes: _Nodes, force: _Vec3, time: TimeFunction | None = None) -> Load: ...
    @staticmethod
    def traction(faces: _Faces, traction: _Vec3, time: TimeFunction | None = None) -> Load: ...
    @staticmethod
    def pressure(faces: _Faces, pressure: float, time: TimeFunction | None = None) -> Load: ...
    @staticmethod
    def body_force(density: _Vec3, time: TimeFunction | None = None) -> Load: ...
    @staticmethod
    def gravity(rho: float, g: _Vec3 = ..., time: TimeFunction | None = None) -> Load: ...

@final
class Dirichlet:
    def __new__(
        cls,
        nodes: _Nodes,
        dofs: str = "xyz",
        value: _Vec3 = ...,
        time: TimeFunction | None = None,
    ) -> Dirichlet: ...

# ----------------------------------------------------------------------------------------------
# Model and state

class _Assembled(TypedDict):
    energy: float
    internal_force: _Float64Array
    # CSC arrays of the 3n x 3n tangent (dof 3a + i); present only when tangent=True.
    data: NotRequired[_Float64Array]
    indices: NotRequired[_Int64Array]
    indptr: NotRequired[_Int64Array]
    shape: NotRequired[tuple[int, int]]

class _Fields(TypedDict):
    cauchy: _Float64Array
    jacobian: _Float64Array
    strain_energy: float
    reactions: _Float64Array

@final
class Model:
    def __new__(
        cls,
        mesh: Mesh,
        material: Material,
        *,
        element: _Element | None = None,
        prony: Prony | None = None,
        density: float = 1000.0,
        fixed: _Nodes | None = None,
        dirichlet: Sequence[Dirichlet] = ...,
        loads: Sequence[Load] = ...,
    ) -> Model: ...
    @property
    def element(self) -> _Element: ...
    @property
    def n_dofs(self) -> int: ...
    @property
    def n_free(self) -> int: ...
    @property
    def nnz(self) -> int: ...
    @property
    def n_nodes(self) -> int: ...
    @property
    def mesh(self) -> Mesh: ...
    @property
    def constrained(self) -> npt.NDArray[np.bool_]: ...
    def new_state(self) -> State: ...
    def state_from_bytes(self, data: bytes) -> State: ...
    def assemble(self, u: _Float64Array, tangent: bool = True) -> _Assembled: ...
    def fields(self, state: State) -> _Fields: ...

@final
class State:
    @property
    def displacement(self) -> _Float64Array: ...
    @displacement.setter
    def displacement(self, u: _Float64Array) -> None: ...
    @property
    def velocity(self) -> _Float64Array: ...
    @property
    def acceleration(self) -> _Float64Array: ...
    @property
    def time(self) -> float: ...
    def to_bytes(self) -> bytes: ...
    def copy(self) -> State: ...

# ----------------------------------------------------------------------------------------------
# Solver

class _StaticStep(TypedDict):
    iterations: int
    residuals: list[float]

class _History(TypedDict):
    time: _Float64Array
    iterations: _Int64Array
    nodes: _Int64Array
    displacement: _Float64Array
    fields: NotRequired[_Float64Array]

class _Timings(TypedDict):
    assembly: float
    factorisation: float
    solve: float
    factorisations: int
    lblt_fallbacks: int
    lu_fallbacks: int

# callback(t, iterations) after each converged step; returning False stops the run.
_Callback = Callable[[float, int], object]

@final
class Solver:
    def __new__(
        cls,
        *,
        rtol: float = 1e-9,
        atol: float = 0.0,
        max_iterations: int = 25,
        line_search: bool = True,
        max_cutbacks: int = 10,
        reuse_factor: bool = True,
    ) -> Solver: ...
    def static(self, model: Model, state: State, n_steps: int = 10, limit: _Limit = "instantaneous") -> list[_StaticStep]: ...
    def quasi_static(
        self,
        model: Model,
        state: State,
        t_end: float,
        dt: float,
        *,
        ramp_steps: int = 4,
        record_nodes: _Nodes | None = None,
        record_fields: bool = False,
        callback: _Callback | None = None,
    ) -> _History: ...
    def dynamic(
        self,
        model: Model,
        state: State,
        t_end: float,
        dt: float,
        *,
        beta: float = 0.25,
        gamma: float = 0.5,
        alpha_mass: float = 0.0,
        beta_stiffness: float = 0.0,
        record_nodes: _Nodes | None = None,
        record_fields: bool = False,
        callback: _Callback | None = None,
    ) -> _History: ...
    @property
    def timings(self) -> _Timings: ...
    @property
    def factor_info(self) -> dict[str, str | int | float]: ...
    def reset_timings(self) -> None: ...

# ----------------------------------------------------------------------------------------------
# Real-time runtime (crates/viscera-py/src/realtime.rs)

class _RomStep(TypedDict):
    probe_force: _Float64Array
    contacts: int
    iterations: int
    rounds: int  # contact rounds of the step
    contact_mismatch: float  # step reaction vs the contact frozen at the step's end (relative)
    converged: bool
    residual: float
    error_estimate: float | None  # None without a training design (no indicator)
    error_flag: bool | None
    penetration: float
    tool_inside: bool
    force_limited: bool
    fallback: bool

class _Snapshot(TypedDict):
    time: float
    seq: int
    surface_positions: _Float64Array
    displacement: _Float64Array
    probe_force: _Float64Array
    contacts: int
    iterations: int
    error_estimate: float | None
    error_flag: bool | None
    probe: _Float64Array | None
    probe_radius: float
    error_indicator: Literal["newton_check", "coverage", "none"]
    error_check: _ErrorCheckStatus | None
    force_source: Literal["model", "reduced", "held"]
    haptic_force: _Float64Array
    xi: _Float64Array
    probe_tail: _Float64Array | None  # the capsule's tail [m]; None for a sphere

class _ErrorCheckStatus(TypedDict):
    pending: bool
    estimate: float | None
    threshold: float | None
    over: bool | None
    failed: bool | None
    contact: bool | None
    state_seq: int | None
    state_time: float | None
    age_s: float | None

class _UdpCounters(TypedDict):
    received: int
    accepted: int
    replied: int
    dropped: int
    too_short: int
    oversized: int
    bad_magic: int
    bad_version: int
    bad_type: int
    invalid_value: int
    out_of_order: int
    send_errors: int
    recv_errors: int
    radius_clamped: int
    position_clamped: int
    force_clamped: int
    length_clamped: int
    speed_limited: int

class _LoopStats(TypedDict):
    rate_hz: float
    target_hz: float
    step_median_s: float
    step_p999_s: float
    step_max_s: float
    deadline_misses: int
    skipped_slots: int
    steps: int
    newton_limit_hits: int
    recoveries: int
    running: bool
    realtime_priority: bool
    error_checks: int
    error_check_failures: int
    udp: _UdpCounters

@final
class RomState:
    @property
    def time(self) -> float: ...
    @property
    def xi(self) -> _Float64Array: ...
    @property
    def xi_elastic(self) -> _Float64Array: ...

@final
class ReducedRuntime:
    def __new__(
        cls,
        basis: _Float64Array,
        k_r: _Float64Array,
        points: _Float64Array,
        surface_nodes: _IndexArray,
        surface_triangles: _IndexArray,
        creep_terms: _Float64Array,
        fixed: _IndexArray,
    ) -> ReducedRuntime: ...
    @staticmethod
    def hyper(
        model: Model,
        basis: _Float64Array,
        surface_nodes: _IndexArray,
        surface_triangles: _IndexArray,
        fixed: _IndexArray,
        elements: _IndexArray,
        element_weights: _Float64Array,
        nodes: _IndexArray,
        node_weights: _Float64Array,
    ) -> ReducedRuntime: ...
    def with_coverage(
        self,
        points: _Float64Array,
        radius: float,
        max_depth: float,
        max_force: float,
        base_error: float = 0.01,
        threshold: float = 0.05,
    ) -> ReducedRuntime: ...
    @property
    def operator(self) -> Literal["linear", "hyper"]: ...
    @property
    def sampled_elements(self) -> _Int64Array: ...
    @property
    def sampled_nodes(self) -> _Int64Array: ...
    def reduced_force(self, xi: Sequence[float]) -> tuple[_Float64Array, _Float64Array]: ...
    @property
    def n_nodes(self) -> int: ...
    @property
    def n_modes(self) -> int: ...
    @property
    def n_surface(self) -> int: ...
    @property
    def n_creep_terms(self) -> int: ...
    @property
    def surface_nodes(self) -> _Int64Array: ...
    @property
    def surface_triangles(self) -> _Int64Array: ...
    @property
    def reference_surface(self) -> _Float64Array: ...
    @property
    def default_contact_stiffness(self) -> float: ...
    def new_state(self) -> RomState: ...
    def step(
        self,
        state: RomState,
        probe: _Vec3 | None = None,
        dt: float = 1e-3,
        *,
        radius: float = 0.006,
        stiffness: float | None = None,
        surface_force: _Float64Array | None = None,
        tail: _Vec3 | None = None,
    ) -> _RomStep: ...
    def surface_positions(self, state: RomState) -> _Float64Array: ...
    def displacement(self, state: RomState) -> _Float64Array: ...

class _PatchedStep(_RomStep):
    patch: int
    switched: bool
    transfer_error: float
    history_restarted: bool
    switch_refused: bool

@final
class PatchedState:
    @property
    def time(self) -> float: ...
    @property
    def active_patch(self) -> int: ...
    @property
    def switches(self) -> int: ...
    @property
    def xi(self) -> _Float64Array: ...

@final
class PatchedRuntime:
    def __new__(
        cls,
        patches: Sequence[ReducedRuntime],
        centres: _Float64Array,
        spacing: float,
        neighbours: Sequence[Sequence[int]],
        hysteresis: float = 0.25,
    ) -> PatchedRuntime: ...
    @property
    def operator(self) -> Literal["patched"]: ...
    @property
    def n_patches(self) -> int: ...
    @property
    def centres(self) -> _Float64Array: ...
    @property
    def spacing(self) -> float: ...
    @property
    def hysteresis(self) -> float: ...
    def neighbours(self, p: int) -> list[int]: ...
    def n_modes_of(self, p: int) -> int: ...
    @property
    def n_nodes(self) -> int: ...
    @property
    def n_surface(self) -> int: ...
    @property
    def surface_nodes(self) -> _Int64Array: ...
    @property
    def surface_triangles(self) -> _Int64Array: ...
    @property
    def reference_surface(self) -> _Float64Array: ...
    @property
    def default_contact_stiffness(self) -> float: ...
    def select(self, active: int, point: _Vec3) -> int: ...
    def transfer(self, from_patch: int, xi: Sequence[float], to: int) -> tuple[_Float64Array, float]: ...
    def new_state(self) -> PatchedState: ...
    def reset(self, state: PatchedState) -> None: ...
    def step(
        self,
        state: PatchedState,
        probe: _Vec3 | None = None,
        dt: float = 1e-3,
        *,
        radius: float = 0.006,
        stiffness: float | None = None,
        surface_force: _Float64Array | None = None,
    ) -> _PatchedStep: ...
    def surface_positions(self, state: PatchedState) -> _Float64Array: ...
    def displacement(self, state: PatchedState) -> _Float64Array: ...

@final
class FullState:
    @property
    def time(self) -> float: ...

@final
class FullRuntime:
    def __new__(
        cls,
        model: Model,
        surface_nodes: _IndexArray,
        *,
        max_dt: float = 0.05,
        rtol: float = 1e-6,
        max_iterations: int = 15,
        time_budget_s: float = 0.2,
        contact_rounds: int = 5,
    ) -> FullRuntime: ...
    @property
    def model(self) -> Model: ...
    @property
    def n_nodes(self) -> int: ...
    @property
    def n_surface(self) -> int: ...
    @property
    def surface_nodes(self) -> _Int64Array: ...
    @property
    def surface_triangles(self) -> _Int64Array: ...
    @property
    def reference_surface(self) -> _Float64Array: ...
    @property
    def default_contact_stiffness(self) -> float: ...
    @property
    def max_dt(self) -> float: ...
    def new_state(self) -> FullState: ...
    def step(
        self,
        state: FullState,
        probe: _Vec3 | None = None,
        dt: float = 1e-3,
        *,
        radius: float = 0.006,
        stiffness: float | None = None,
        tail: _Vec3 | None = None,
    ) -> _RomStep: ...
    def surface_positions(self, state: FullState) -> _Float64Array: ...
    def displacement(self, state: FullState) -> _Float64Array: ...

@final
class SwitchBlend:
    """The force sent across a patched model's patch switch, as the real-time loop computes it."""

    TIME_CONSTANT: float
    def __init__(self) -> None: ...
    def update(
        self, model: Sequence[float] | _Float64Array, switched: bool, dt: float
    ) -> tuple[_Float64Array, bool, bool]: ...
    def reset(self) -> None: ...

class RealtimeLoop:
    def __new__(
        cls,
        runtime: ReducedRuntime | PatchedRuntime | FullRuntime,
        rate_hz: float | None = None,
        probe_radius: float = 0.006,
        contact_stiffness: float | None = None,
        udp_bind: str | None = None,
        *,
        force_scale: float = 1.0,
        spin_s: float = 200e-6,
        realtime_priority: bool = True,
        log_overruns: bool = True,
        max_force: float = 20.0,
        max_speed: float = 1.0,
        error_check: ErrorCheck | None = None,
        error_threshold: float | None = None,
        error_check_rate_hz: float = 10.0,
        fallback: ReducedRuntime | PatchedRuntime | None = None,
        fallback_rate_hz: float = 1000.0,
    ) -> RealtimeLoop: ...
    def start(self) -> None: ...
    def stop(self) -> None: ...
    def reset(self) -> None: ...
    def set_probe(self, position: _Vec3 | None = None, *, tail: _Vec3 | None = None) -> None: ...
    def set_probe_radius(self, radius: float) -> None: ...
    def set_force_scale(self, scale: float) -> None: ...
    def snapshot(self) -> _Snapshot: ...
    def stats(self) -> _LoopStats: ...
    @property
    def udp_address(self) -> str | None: ...
    @property
    def running(self) -> bool: ...
    @property
    def contact_stiffness(self) -> float: ...
    @property
    def kind(self) -> Literal["reduced", "patched", "full"]: ...
    @property
    def rate_hz(self) -> float: ...
    @property
    def force_scale(self) -> float: ...
    @property
    def runtime(self) -> ReducedRuntime | PatchedRuntime | FullRuntime: ...
    @property
    def error_indicator(self) -> Literal["newton_check", "coverage", "none"]: ...
    @property
    def has_fallback(self) -> bool: ...

class ErrorEstimateDict(TypedDict):
    relative: float
    correction_norm: float
    displacement_norm: float
    residual_norm: float
    load_norm: float
    contacts: int
    indefinite_tangent: bool
    probe_point_displacement: _Float64Array | None
    probe_point_correction: _Float64Array | None
    probe_point_relative: float | None
    probe_force: _Float64Array | None
    probe_force_correction: _Float64Array | None

@final
class ErrorCheck:
    def __new__(cls, model: Model, surface_nodes: Sequence[int] | _IndexArray) -> ErrorCheck: ...
    @property
    def n_free(self) -> int: ...
    def estimate(
        self,
        u: _Float64Array,
        probe: Sequence[float] | None = None,
        *,
        radius: float = 0.006,
        stiffness: float | None = None,
        nodal_forces: _Float64Array | None = None,
        time: float = 0.0,
        tangent: Literal["initial", "state"] = "initial",
    ) -> ErrorEstimateDict: ...

# ----------------------------------------------------------------------------------------------
# Internal: used by tests/test_packaging.py only.

def ecsw_contributions(
    model: Model,
    basis: _Float64Array,
    snapshots: _Float64Array,
    times: _Float64Array | None = None,
) -> tuple[_Float64Array, _Float64Array]: ...
def _selftest_sum(points: _Float64Array) -> float: ...
def _selftest_roundtrip(nodes: _Float64Array, tets: _IndexArray) -> tuple[_Float64Array, _Float64Array]: ...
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
        "ReducedModel",
        "Io",
    ],
) -> None: ...
