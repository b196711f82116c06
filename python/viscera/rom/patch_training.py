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

**Full-model force pushes** (:class:`ForcePushes`, :func:`full_push_states`,
:func:`solve_push_columns`, :func:`extend_basis`): what the same study measured to remove that gap.
The node-patch basis is volumetrically locked at finite strain (its combinations change the volume
at second order, which the nearly incompressible liver law penalises 1000 times its shear); the
full model's states of a force-controlled push at each patch node are finite-strain equilibria,
volume-conserving, and adding them to the basis takes the Galerkin model to its basis (1.5 %
median field error against 5.7 % at level -1). One owner for the study
(``benchmarks/rom_ecsw_training.py --basis patch+d+nl``) and the build
(:func:`viscera.rom.patched.build_patched` with ``PatchParameters(push_columns=ForcePushes())``):
the pushes of the build run as Dask tasks with progress and time left, the finished nodes kept in a
checkpoint every :data:`PUSHES_CHECKPOINT_S` (an interrupted build solves only those it lacks).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

import viscera as vc

if TYPE_CHECKING:
    from viscera.rom.problem import OrganProblem

__all__ = ["ReducedPushes", "unit_weight_runtime", "push_cases", "reduced_training_states", "patch_states",
           "ForcePushes", "force_push_case", "full_push_states", "extend_basis", "solve_push_columns",
           "PUSHES_CHECKPOINT_S", "PUSH_NODES_PER_TASK"]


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


# ----------------------------------------------------------------------------------------------
# full-model force pushes: basis columns that are finite-strain equilibria


@dataclass(frozen=True)
class ForcePushes:
    """The full-model push columns of a patched model (module docstring, "Full-model force pushes").

    Attributes:
        force_n: final force [N] of the force-controlled push at each node (spread over the probe
            footprint, along the inward vertex normal; the probe protocol's ramp, no hold).
        record_fractions: the ramp records kept as columns, as fractions of ``force_n`` (each a
            record of the protocol's ramp, ``k / n_ramp``); the study's (0.4, 1.0) are the 0.48 and
            1.2 N records of a 1.2 N push.
    """

    force_n: float = 1.2
    record_fractions: tuple[float, ...] = (0.4, 1.0)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.force_n) and self.force_n > 0):
            raise vc.ParameterError(f"force pushes: force_n = {self.force_n!r} must be a positive force [N]")
        f = tuple(float(v) for v in self.record_fractions)
        if not f or any(not 0.0 < v <= 1.0 for v in f) or len(set(f)) != len(f):
            raise vc.ParameterError(f"force pushes: record_fractions = {self.record_fractions!r} must be distinct "
                                    "fractions in (0, 1] of the push force (ramp records)")

    @property
    def n_records(self) -> int:
        """Columns per node."""
        return len(self.record_fractions)

    def record_indices(self, n_ramp: int) -> list[int]:
        """The ramp records (0-based, of ``n_ramp``) of :attr:`record_fractions`.

        Raises:
            ParameterError: a fraction is not a record of the ramp (``k / n_ramp``).
        """
        out = []
        for v in self.record_fractions:
            k = round(v * n_ramp)
            if k < 1 or abs(k - v * n_ramp) > 1e-9:
                raise vc.ParameterError(f"force pushes: record fraction {v:g} is not a record of a ramp of "
                                        f"{n_ramp} increments (use multiples of 1/{n_ramp})")
            out.append(k - 1)
        return out

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types."""
        return {"force_n": float(self.force_n), "record_fractions": [float(v) for v in self.record_fractions]}


def force_push_case(problem: OrganProblem, node: int, force_n: float) -> Any:
    """The probe case (``probe_design.ProbeCase``, role ``"train"``) of a force-controlled push of
    ``force_n`` [N] at surface ``node`` along its inward vertex normal, no hold."""
    from viscera.rom import probe_design as pd
    from viscera.rom.design import vertex_normals

    x = problem.mesh.points
    nrm = vertex_normals(x, problem.boundary_faces())[int(node)]
    if not np.linalg.norm(nrm) > 0.5:
        raise vc.ParameterError(f"node {int(node)} is not on the boundary surface (no outward normal): force "
                                "pushes act at surface nodes only")
    return pd.ProbeCase(0, int(node), tuple(float(v) for v in x[int(node)]), tuple(float(v) for v in nrm), "force",
                        float(force_n), 0.0, "train")


def full_push_states(problem: OrganProblem, node: int, pushes: ForcePushes, protocol: Any
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The full nonlinear viscoelastic model's push of ``pushes`` at ``node``
    (``probe_design.solve_probe_case`` under ``protocol``, the references' solver).

    Returns:
        ``(columns (3n, k), displacements (R, 3n), times (R,))``: the displacements [m] of the
        records :attr:`ForcePushes.record_fractions` as columns, and the whole recorded series
        with its times [s] (ECSW training states).
    """
    from viscera.rom import probe_design as pd

    sol = pd.solve_probe_case(problem, force_push_case(problem, node, pushes.force_n), protocol)
    U = np.asarray(sol["displacements"], dtype=np.float64)
    return np.ascontiguousarray(U[pushes.record_indices(protocol.n_ramp)].T), U, np.asarray(sol["times"])


def extend_basis(V: NDArray[np.float64], A: NDArray[np.float64],
                 constrained: NDArray[np.bool_] | None = None) -> NDArray[np.float64]:
    """The orthonormal basis ``(3n, r + k)`` of ``V`` ``(3n, r)`` (orthonormal) extended by the
    columns ``A`` ``(3n, k)``: their parts orthogonal to ``V`` unit-normalised, then a QR of both
    (``V``'s span kept; ``constrained`` dofs zero). The study's and the build's one call."""
    A = np.array(A, dtype=np.float64, copy=True)
    if constrained is not None:
        A[np.asarray(constrained, dtype=bool).reshape(-1)] = 0.0
    A -= V @ (V.T @ A)
    norms = np.linalg.norm(A, axis=0)
    if not np.all(norms > 0):
        raise vc.ParameterError("a basis extension column lies in the span of the basis (nothing to add)")
    W, _ = np.linalg.qr(np.hstack([V, A / norms]))
    return np.ascontiguousarray(W)


#: Wall time [s] between two saves of the push columns solved so far.
PUSHES_CHECKPOINT_S = 30.0
#: Nodes per Dask task of :func:`solve_push_columns` (a task returns their columns: 2 x 2790
#: doubles per node at level -1; several per task spread the problem's transfer).
PUSH_NODES_PER_TASK = 4


def _push_task(item: tuple[Any, tuple[int, ...], dict[str, Any], dict[str, Any]]) -> dict[str, Any]:
    """Dask task: the push columns of ``item = (problem, nodes, pushes, protocol)`` (dicts of
    :class:`ForcePushes` and ``probe_design.ProbeProtocol``), ``{"nodes", "columns" (3n, k u),
    "seconds"}``; a push the full model does not solve fails the task (reported, not fatal)."""
    from viscera.rom import probe_design as pd

    problem, nodes, pd_, pr = item
    pushes = ForcePushes(float(pd_["force_n"]), tuple(pd_["record_fractions"]))
    protocol = pd.ProbeProtocol.from_dict(pr)
    t0 = time.perf_counter()
    cols = [full_push_states(problem, int(a), pushes, protocol)[0] for a in nodes]
    return {"nodes": list(nodes), "columns": np.hstack(cols), "seconds": time.perf_counter() - t0}


def solve_push_columns(problem: OrganProblem, nodes: NDArray[np.int64], pushes: ForcePushes, protocol: Any, *,
                       checkpoint_dir: str | Path | None = None, scheduler: str | None = None,
                       n_workers: int | None = None, progress: bool = True) -> NDArray[np.float64]:
    """The push columns of ``nodes`` on ``problem``'s free dofs, ``(f, k u)`` [m] (node ``j``'s
    ``k`` records in columns ``k j .. k j + k - 1``), solved by :func:`full_push_states` as Dask
    tasks (:func:`viscera.rom.train.map_tasks`: a local cluster, ``scheduler`` an address or
    ``"serial"``; progress with time left).

    ``checkpoint_dir``: the nodes solved so far with their columns are kept there in
    ``push-columns-<tag>.npz`` (``tag``: a hash of the problem's fingerprint, its free dofs, the
    pushes and the protocol, so models of other ECSW or patch settings on the same problem share
    it), read first (a node there is not solved again) and rewritten atomically every
    :data:`PUSHES_CHECKPOINT_S` and at the end.

    Raises:
        VisceraError: a push failed (the full model did not converge; named with its node).
    """
    from viscera.rom.train import map_tasks

    nodes = np.asarray(nodes, dtype=np.int64)
    constrained = np.asarray(problem.model().constrained, dtype=bool).reshape(-1)
    free = np.flatnonzero(~constrained)
    k = pushes.n_records
    tag = _checkpoint_tag(problem.fingerprint(), pushes.to_dict(), protocol.to_dict(), free)
    done: dict[int, NDArray[np.float64]] = {}
    path = None if checkpoint_dir is None else Path(checkpoint_dir) / f"push-columns-{tag}.npz"
    if path is not None and path.exists():
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["tag"]) == tag:
                    C = z["columns"]
                    done = {int(a): C[:, k * j:k * (j + 1)] for j, a in enumerate(z["nodes"])}
        except (OSError, ValueError, KeyError, EOFError):
            done = {}  # a damaged checkpoint: solved again

    def save() -> None:
        if path is None or not done:
            return
        from viscera.experiments.outputs import write_npz_atomic

        have = np.array(sorted(done), dtype=np.int64)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_npz_atomic(path, nodes=have, columns=np.hstack([done[int(a)] for a in have]), tag=np.str_(tag))

    todo = [int(a) for a in nodes if int(a) not in done]
    if todo:
        per = PUSH_NODES_PER_TASK
        items = [(problem, tuple(todo[i:i + per]), pushes.to_dict(), protocol.to_dict())
                 for i in range(0, len(todo), per)]
        last = [time.perf_counter()]

        def on_result(_item: Any, res: dict[str, Any]) -> None:
            C = np.asarray(res["columns"])[free]
            for j, a in enumerate(res["nodes"]):
                done[int(a)] = C[:, k * j:k * (j + 1)]
            if time.perf_counter() - last[0] >= PUSHES_CHECKPOINT_S:
                save()
                last[0] = time.perf_counter()

        try:
            _, failures = map_tasks(_push_task, items, scheduler=scheduler, n_workers=n_workers,
                                    desc=f"patched: full-model {pushes.force_n:g} N pushes ({per} nodes per task)",
                                    on_result=on_result, progress=progress, unit="task",
                                    expected_s=1.5 * len(todo) / max(1, n_workers or 2))
        finally:
            save()
        if failures:
            i, why = next(iter(failures.items()))
            raise vc.VisceraError(f"{len(failures)} of {len(items)} push tasks failed, e.g. nodes {list(items[i][1])}: "
                                  f"{why}; lower the push force (ForcePushes.force_n) or check the mesh there")
    return np.hstack([done[int(a)] for a in nodes]) if nodes.size else np.zeros((free.size, 0))


def _checkpoint_tag(*parts: Any) -> str:
    """A short hash of JSON values and arrays (what a checkpoint was made with)."""
    import hashlib
    import json

    h = hashlib.sha256()
    for p in parts:
        h.update(np.ascontiguousarray(p).tobytes() if isinstance(p, np.ndarray) else
                 json.dumps(p, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]
