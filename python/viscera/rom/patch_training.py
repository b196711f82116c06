"""ECSW training states that a patch's reduced model itself visits (reduced pushes, no full solve).

A patch of the patched model (:mod:`viscera.rom.patched`) lives in a node-patch basis ``V``
(static responses and static derivatives of its ``m`` nearest surface nodes). Its ECSW weights are
fitted on training states (Farhat, Avery, Chapman & Cortial 2014): the energy-conserving
quadrature must reproduce ``V^T f_int`` on the states the reduced model will reach online. The
first training set of the patched model was the full-model training pushes within 30 mm plus
second-order pseudo-states ``s g + s^2 d / 2`` of the patch's nodes; none of them is a state of a
push at the patch itself, and the pseudo-states are off the equilibrium manifold beyond a few mm.

Here the training states are the equilibria of the patch's **unit-weight Galerkin model** (every
element and node sampled at weight 1: its reduced force is ``V^T f_int`` to round-off) pushed by
the probe protocol at the patch's own nodes: a 6 mm sphere pressed along the inward normal to
``depths_m`` and force-controlled pushes of ``forces_n`` spread over the footprint, each a ramp of
``n_ramp`` records (so one deep push trains every intermediate depth), optionally held. Farhat et
al. (2014) discuss training ECSW on such reduced-order snapshots: the cost is a reduced Newton on
all elements (``r`` unknowns), not a full solve, and the states are exactly those of the Galerkin
model the ECSW model approximates.

Measured (docs/local-bases.md, "Where the node-patch hyper model loses against its basis"): on the
level -1 liver these states do not make the hyper model better than today's (the gap to the basis
is the Galerkin model's volumetric locking, not the training states), and the reduced pushes cost
about as much as full solves there; they stay selectable for the comparison.

:func:`reduced_training_states` returns them as a snapshot series with record times (QLV
training); :class:`ReducedPushes` is what defines them (part of
:class:`viscera.rom.patched.PatchParameters`, so its hash changes the parts' key).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

import viscera as vc

if TYPE_CHECKING:
    from viscera.rom.problem import OrganProblem

__all__ = ["ReducedPushes", "unit_weight_runtime", "push_cases", "reduced_training_states", "patch_states"]


@dataclass(frozen=True)
class ReducedPushes:
    """The reduced pushes that train a patch's ECSW weights (module docstring).

    Attributes:
        depths_m: final depths [m] of the depth-controlled pushes (sphere along the inward normal);
            each ramp records ``n_ramp`` intermediate depths.
        forces_n: final forces [N] of the force-controlled pushes (spread over the footprint).
        hold_s: hold after the ramp [s] of the pushes at the patch's first (centre) node (0: none);
            the QLV relaxation and creep states.
        n_nodes: the pushes act at this many of the patch's nodes, nearest to its centre first
            (None: all of them).
    """

    depths_m: tuple[float, ...] = (0.012,)
    forces_n: tuple[float, ...] = (1.2,)
    hold_s: float = 0.0
    n_nodes: int | None = None

    def __post_init__(self) -> None:
        for name in ("depths_m", "forces_n"):
            v = getattr(self, name)
            if not all(np.isfinite(a) and a > 0 for a in v):
                raise vc.ParameterError(f"reduced pushes: {name} = {v!r} must hold positive finite values "
                                        f"({'m' if name == 'depths_m' else 'N'})")
        if not self.depths_m and not self.forces_n:
            raise vc.ParameterError("reduced pushes: give at least one depth [m] or force [N]")
        if not (np.isfinite(self.hold_s) and self.hold_s >= 0):
            raise vc.ParameterError(f"reduced pushes: hold_s = {self.hold_s!r} must be a duration >= 0 [s]")
        if self.n_nodes is not None and not (isinstance(self.n_nodes, (int, np.integer)) and self.n_nodes >= 1):
            raise vc.ParameterError(f"reduced pushes: n_nodes = {self.n_nodes!r} must be an integer >= 1 or None")


def unit_weight_runtime(problem: OrganProblem, model: vc.Model, V: NDArray[np.float64]) -> Any:
    """The Galerkin model of ``model`` in the basis ``V`` ``(3n, r)`` without hyper-reduction: the
    hyper runtime with every element and (T4ANP) every node at weight 1, whose reduced force is
    ``V^T f_int`` to round-off (docs/reduction.md); a ``viscera._core.ReducedRuntime``."""
    from viscera._core import ReducedRuntime

    faces = np.asarray(problem.boundary_faces(), dtype=np.int64)
    n_el = int(problem.mesh.n_tets)
    n_no = int(problem.mesh.n_nodes) if problem.element == "tet4anp" else 0
    return ReducedRuntime.hyper(model, np.ascontiguousarray(V, dtype=np.float64), np.unique(faces), faces,
                                np.asarray(problem.fixed, dtype=np.int64), np.arange(n_el, dtype=np.int64),
                                np.ones(n_el), np.arange(n_no, dtype=np.int64), np.ones(n_no))


def push_cases(problem: OrganProblem, nodes: NDArray[np.int64], pushes: ReducedPushes) -> list[Any]:
    """The probe cases (``probe_design.ProbeCase``, role ``"train"``) of ``pushes`` at the surface
    ``nodes`` (nearest to the patch centre first): at each node its outward vertex normal, every
    depth and force; the first node's pushes held ``hold_s``."""
    from viscera.rom import probe_design as pd
    from viscera.rom.design import vertex_normals

    x = problem.mesh.points
    normals = vertex_normals(x, problem.boundary_faces())
    use = np.asarray(nodes, dtype=np.int64)[:pushes.n_nodes]
    cases = []
    for i, a in enumerate(use):
        nrm = normals[int(a)]
        if not np.linalg.norm(nrm) > 0.5:
            raise vc.ParameterError(f"node {int(a)} is not on the boundary surface (no outward normal): "
                                    "reduced pushes act at surface nodes only")
        hold = pushes.hold_s if i == 0 else 0.0
        for control, targets in (("depth", pushes.depths_m), ("force", pushes.forces_n)):
            for t in targets:
                cases.append(pd.ProbeCase(len(cases), int(a), tuple(float(v) for v in x[int(a)]),
                                          tuple(float(v) for v in nrm), control, float(t), hold, "train"))
    return cases


def reduced_training_states(problem: OrganProblem, model: vc.Model, V: NDArray[np.float64],
                            nodes: NDArray[np.int64], pushes: ReducedPushes, protocol: Any,
                            stiffness_n_m: float, *, runtime: Any = None
                            ) -> tuple[NDArray[np.float64], NDArray[np.float64], dict[str, Any]]:
    """The ECSW training states of a patch: the recorded equilibria of its unit-weight Galerkin
    model (:func:`unit_weight_runtime`) under ``pushes`` at its ``nodes`` (module docstring).

    Args:
        problem: the organ problem.
        model: its full (viscoelastic) model.
        V: ``(3n, r)`` the patch's orthonormal basis.
        nodes: the patch's surface nodes, nearest to its centre first.
        pushes: what to push (:class:`ReducedPushes`).
        protocol: the probe protocol (``probe_design.ProbeProtocol``: ramp, records, radius).
        stiffness_n_m: the probe's penalty stiffness [N/m] (the online model's).
        runtime: the unit-weight runtime if the caller has it (default: built here).

    Returns:
        ``(Q, T, info)``: ``(k, 3n)`` the recorded displacements ``V xi`` [m], ``(k,)`` their
        record times [s] (a new series at every push), and ``{"pushes", "failed", "records"}``
        (a push whose reduced Newton fails is left out and counted, its states would not be
        equilibria).
    """
    from viscera.rom.probe_run import run_probe_case

    rt = unit_weight_runtime(problem, model, V) if runtime is None else runtime
    Q, T = [], []
    failed = 0
    cases = push_cases(problem, nodes, pushes)
    for case in cases:
        unconverged: list[bool] = []
        try:
            rec, _ = run_probe_case(rt, problem, case, protocol, stiffness_n_m,
                                    on_record=lambda r: unconverged.append(not r.out.get("converged", True)))
        except vc.VisceraError:
            failed += 1
            continue
        if any(unconverged):  # a record that is no equilibrium would train the weights on a wrong state
            failed += 1
            continue
        times, _ = protocol.schedule(case)
        U = np.asarray(rec["displacements"], dtype=np.float64)
        if U.shape[0] != times.size or not np.isfinite(U).all():
            failed += 1
            continue
        Q.append(U)
        T.append(times)
    if not Q:
        raise vc.ReducedModelError(f"every one of the {len(cases)} reduced training pushes failed: the patch's "
                                   "Galerkin model does not converge under them (lower the depths or forces)")
    Qa, Ta = np.vstack(Q), np.concatenate(T)
    return Qa, Ta, {"pushes": len(cases), "failed": failed, "records": int(Qa.shape[0])}


def patch_states(problem: OrganProblem, model: vc.Model, V: NDArray[np.float64], nodes: NDArray[np.int64],
                 pushes: ReducedPushes, radius_m: float, ramp_s: float
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64], dict[str, Any]]:
    """:func:`reduced_training_states` with the probe protocol of the online model: a sphere of
    ``radius_m`` [m], a ramp of ``ramp_s`` [s] in five records, holds substepped by at most 0.5 s,
    and the full model's default penalty stiffness (``probe_design.probe_stiffness``); what
    :func:`viscera.rom.patched.build_patched` calls for the ``reduced`` ECSW source."""
    from viscera.rom import probe_design as pd

    protocol = pd.ProbeProtocol(radius_m=radius_m, ramp_s=ramp_s, max_hold_step_s=0.5)
    k = pd.probe_stiffness(problem, protocol)
    return reduced_training_states(problem, model, V, nodes, pushes, protocol, k)
