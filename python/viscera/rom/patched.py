"""The patched reduced model: node-patch local bases over the whole free surface, offline.

docs/local-bases.md measured that what spans a probe's dent anywhere is the static footprint
responses of the few surface nodes nearest to the contact plus their static derivatives
(:func:`viscera.rom.local_bases.patch_basis`). This module builds one such model per **patch
centre** and the table the online model (``viscera._core.PatchedRuntime``) switches with:

* **Centres** (:func:`patch_centres`): free surface nodes chosen by farthest-point sampling until
  every candidate node lies within ``spacing`` of a centre (a spacing of 25-35 mm gives 40-80
  centres on the level -1 liver).
* **Per centre**: the node-patch basis of the ``m`` nearest free surface nodes (normal + two
  tangential footprint responses and the normal response's static derivative: ``r = 4 m``, the
  docs' choice m = 6, r = 24) and its own ECSW hyper-reduction by the same reductor call as the
  basis study (:func:`viscera.rom.reductor.reduce` on the training pushes within
  ``train_radius_m`` plus second-order pseudo-states of the patch's nodes, inadmissible series
  dropped: :func:`pseudo_snapshots`, :func:`admissible`; ``PatchParameters.ecsw_states`` selects
  these sources or the patch's own reduced pushes, :mod:`viscera.rom.patch_training`).
* **Neighbour table** (:func:`neighbour_table`): the patches whose centres lie within
  ``neighbour_spacings`` spacings; online, their QLV histories are advanced alongside the active
  patch so that a switch carries the creep over.

:func:`build_patched` runs it with progress and time left, one part file per patch in
``parts_dir`` (a patch done is not redone after an interrupt), and returns a
:class:`~viscera.rom.reduced_model.ReducedModel` with ``operator = "patched"``.

**Compact storage** (:class:`PatchColumns`, :func:`patch_bases`): a patch basis is only the QR of
its ``m`` nodes' unit-normalised columns (three footprint responses and one static derivative per
node), and neighbouring patches share nodes. The model keeps each used node's columns once, on
the free dofs (the fixed dofs' rows are exactly zero), and every patch's node list; the ``.vrom``
(version 4) stores these, and loading forms each basis by the same :func:`patch_bases` call the
build used for its ECSW reduction, so the loaded bases equal the build's to round-off.

**Recomputed columns** (version 5; :func:`solve_patch_columns`, :func:`recompute_columns`): the
columns are a deterministic function of the problem (one LU of ``K_0``, back-solves, two
internal-force assemblies per node), so the file may keep only per column a fingerprint
(:func:`column_fingerprint`: its norm and inner products with fixed pseudo-random vectors);
loading solves them again with the build's own :func:`solve_patch_columns`, checks them against
the fingerprint within :data:`COLUMN_MATCH_TOL` and caches them (the ECSW weights depend only on
each basis's span, so round-off in the columns leaves them valid).

**Push columns** (``PatchParameters.push_columns``, :class:`~viscera.rom.patch_training.ForcePushes`):
each used node's columns may also hold the full model's states of a force-controlled push at the
node (the 0.4 and 1.0 ramp records of a 1.2 N push: finite-strain equilibria, which free the
basis of its volumetric locking; docs/local-bases.md). They are solved on Dask with progress and
a checkpoint in the cache folder next to the parts
(:func:`~viscera.rom.patch_training.solve_push_columns`), appended to each patch basis after its
static columns (:func:`~viscera.rom.patch_training.extend_basis`), and, being 700 nonlinear
solves at level -1, stored in the file (version 6: float32) rather than recomputed at load.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

import viscera as vc
from viscera.rom.patch_training import ForcePushes, ReducedPushes

if TYPE_CHECKING:
    from viscera.rom.problem import OrganProblem
    from viscera.rom.reduced_model import ReducedModel

__all__ = ["PatchParameters", "PatchColumns", "patch_centres", "neighbour_table", "pseudo_snapshots", "admissible",
           "patch_bases", "build_patched", "solve_patch_columns", "column_fingerprint", "fingerprint_gap",
           "probe_vectors", "recompute_columns", "columns_cache_key", "one_blas_thread", "DEFAULT_SPACING_M",
           "DEFAULT_M_NODES", "DERIVATIVE_AMPLITUDE_M", "PSEUDO_PEAKS_M", "BASIS_MATCH_TOL", "COLUMN_MATCH_TOL",
           "FINGERPRINT_PROBES", "FINGERPRINT_SEED", "COLUMNS_CACHE_PREFIX", "ECSW_STATE_SOURCES",
           "DEFAULT_ECSW_STATES"]

#: Default spacing of the patch centres [m] (165 patches at level -1; docs/local-bases.md, "The patched model").
DEFAULT_SPACING_M = 0.012
#: Default nearest free surface nodes per patch basis (r = 4 x 6 = 24 with derivatives).
DEFAULT_M_NODES = 6
#: Largest nodal displacement [m] of the static derivatives' central difference (a mid probe depth).
DERIVATIVE_AMPLITUDE_M = 0.005
#: Peak displacements [m] of the second-order pseudo-states that train a patch's ECSW weights.
PSEUDO_PEAKS_M = (0.002, 0.006, 0.010)
#: Sources of a patch's ECSW training states (:attr:`PatchParameters.ecsw_states`).
ECSW_STATE_SOURCES = ("pushes", "pseudo", "reduced")
#: The default ECSW training states: training pushes near the centre and second-order pseudo-states.
DEFAULT_ECSW_STATES = "pushes+pseudo"
#: Largest entry-wise difference [1] allowed between a part file's basis (the one its ECSW weights
#: were fitted with) and the basis formed from the stored columns. Formed from the same columns the
#: two are equal to round-off (1e-16); static responses solved again in another run (parts written
#: before their responses were kept) differ at round-off, which the QR amplifies by the condition
#: number of the patch's columns: measured on the level -1 liver at 12 mm, median 7e-12 and at most
#: 3.9e-9 (condition 7e4). Parts fitted with other responses differ by O(1).
BASIS_MATCH_TOL = 1e-6


@dataclass(frozen=True)
class PatchParameters:
    """What defines a patched model (all lengths in metres).

    Attributes:
        spacing_m: farthest-point sampling spacing of the centres [m].
        m_nodes: nearest free surface nodes per patch basis.
        derivatives: add each node's static derivative (``r = 4 m``; without: ``3 m``).
        tau: ECSW tolerance of each patch's reduction.
        train_radius_m: training pushes within this distance of a centre train its ECSW weights [m].
        neighbour_spacings: neighbours are the centres within this many spacings.
        hysteresis: online switch when another centre is nearer by this fraction of the spacing.
        radius_m: probe radius of the footprint loads [m].
        ecsw_states: the states that train each patch's ECSW weights, ``+``-joined sources:
            ``pushes`` (the training pushes within ``train_radius_m``), ``pseudo`` (second-order
            pseudo-states of the patch's nodes), ``reduced`` (the recorded equilibria of the patch's
            unit-weight Galerkin model under ``reduced_pushes`` at its nodes:
            :mod:`viscera.rom.patch_training`). Default ``pushes+pseudo``.
        reduced_pushes: the reduced pushes of the ``reduced`` source.
        push_columns: full-model force pushes whose recorded states join every patch node's
            columns (:class:`~viscera.rom.patch_training.ForcePushes`: ``r = 4 m + k m``, ``k``
            records per node; docs/local-bases.md "Where the node-patch hyper model loses against
            its basis"), or None (default: the columns of the responses and derivatives only).
    """

    spacing_m: float = DEFAULT_SPACING_M
    m_nodes: int = DEFAULT_M_NODES
    derivatives: bool = True
    tau: float = 1e-2
    train_radius_m: float = 0.03
    neighbour_spacings: float = 2.0
    hysteresis: float = 0.25
    radius_m: float = 0.006
    #: record time [s] of the one-record pseudo-state series (the probe protocol's ramp)
    pseudo_time_s: float = 0.1
    ecsw_states: str = DEFAULT_ECSW_STATES
    reduced_pushes: ReducedPushes = ReducedPushes()
    push_columns: ForcePushes | None = None

    def __post_init__(self) -> None:
        for name in ("spacing_m", "tau", "train_radius_m", "neighbour_spacings", "radius_m", "pseudo_time_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise vc.ParameterError(f"patch parameter {name} = {v!r} must be a positive finite number")
        if not (isinstance(self.m_nodes, (int, np.integer)) and self.m_nodes >= 1):
            raise vc.ParameterError(f"m_nodes = {self.m_nodes!r} must be an integer >= 1 (nodes per patch)")
        if not 0.0 <= self.hysteresis <= 1.0:
            raise vc.ParameterError(f"hysteresis = {self.hysteresis!r} must be a fraction of the spacing in [0, 1]")
        parts = self.ecsw_states.split("+")
        if not parts or len(set(parts)) != len(parts) or not set(parts) <= set(ECSW_STATE_SOURCES):
            raise vc.ParameterError(f"ecsw_states = {self.ecsw_states!r}: join distinct sources of "
                                    f"{', '.join(ECSW_STATE_SOURCES)} with '+' (e.g. 'pushes+pseudo' or 'reduced')")

    @property
    def ecsw_sources(self) -> frozenset[str]:
        """The sources of :attr:`ecsw_states`."""
        return frozenset(self.ecsw_states.split("+"))

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types; the ECSW training-state fields only when they differ from the default
        (so the hash of a model trained the default way is the one it had before they existed)."""
        d = asdict(self)
        if self.ecsw_states == DEFAULT_ECSW_STATES:
            d.pop("ecsw_states")
        if self.push_columns is None:  # the hash of the models built before push columns existed
            d.pop("push_columns")
        else:
            d["push_columns"] = self.push_columns.to_dict()
        if "reduced" not in self.ecsw_sources:
            d.pop("reduced_pushes")
        else:
            d["reduced_pushes"] = {k: list(v) if isinstance(v, tuple) else v for k, v in d["reduced_pushes"].items()}
        return d

    def key(self) -> str:
        """A short hash of the parameters (part files of other parameters are not reused)."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


def patch_centres(points: NDArray[np.float64], nodes: NDArray[np.int64], spacing_m: float) -> NDArray[np.int64]:
    """Farthest-point sampling of ``nodes`` (indices into ``points`` (n, 3) [m]): the first centre
    is the node nearest to their centroid, each next one the node farthest from the centres so far,
    until every node lies within ``spacing_m`` of a centre. Returns the centre nodes, in order."""
    nodes = np.asarray(nodes, dtype=np.int64)
    if nodes.size == 0:
        raise vc.ParameterError("no candidate nodes for patch centres")
    if not (np.isfinite(spacing_m) and spacing_m > 0):
        raise vc.ParameterError(f"patch spacing {spacing_m!r} m must be a positive length")
    x = np.asarray(points, dtype=np.float64)[nodes]
    first = int(np.argmin(np.linalg.norm(x - x.mean(axis=0), axis=1)))
    chosen = [first]
    dist = np.linalg.norm(x - x[first], axis=1)
    while dist.max() > spacing_m:
        j = int(np.argmax(dist))
        chosen.append(j)
        dist = np.minimum(dist, np.linalg.norm(x - x[j], axis=1))
    return nodes[chosen]


def neighbour_table(centres: NDArray[np.float64], radius_m: float) -> list[list[int]]:
    """Per centre (P, 3) [m], the other centres within ``radius_m``, sorted."""
    c = np.asarray(centres, dtype=np.float64)
    d = np.linalg.norm(c[:, None, :] - c[None, :, :], axis=2)
    return [[int(j) for j in np.flatnonzero(d[i] <= radius_m) if j != i] for i in range(c.shape[0])]


def pseudo_snapshots(G: NDArray[np.float64], D: NDArray[np.float64] | None,
                     peaks_m: tuple[float, ...] = PSEUDO_PEAKS_M) -> NDArray[np.float64]:
    """Second-order static states ``s g + s^2 d / 2`` of the static responses ``G`` (columns) and
    their derivatives ``D`` (None: first order), ``s`` scaling each response to the largest nodal
    displacements ``peaks_m`` [m]: ECSW training states for positions no training push reached,
    ``(len(peaks) * k, 3n)``."""
    out = []
    for j in range(G.shape[1]):
        g = G[:, j]
        for peak in peaks_m:
            s_ = peak / np.abs(g).max()
            out.append(s_ * g + (0.5 * s_**2 * D[:, j] if D is not None else 0.0))
    return np.array(out)


def admissible(model: vc.Model, V: NDArray[np.float64], Q: NDArray[np.float64],
               T: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The ECSW training snapshots whose projection ``V V^T u`` (where ECSW evaluates the force)
    inverts no element, dropping a whole time series (a push) when one of its records does (its QLV
    history would be broken otherwise); a second-order pseudo-state far beyond its expansion can
    invert the coarse mesh."""
    starts = [0] + [i for i in range(1, T.size) if not T[i] > T[i - 1]] + [T.size]
    keep = np.zeros(T.size, dtype=bool)
    n = Q.shape[1] // 3
    for a, b in zip(starts[:-1], starts[1:]):
        try:
            for i in range(a, b):
                model.assemble(((V @ (V.T @ Q[i])).reshape(n, 3)), tangent=False)
            keep[a:b] = True
        except vc.VisceraError:
            pass
    return Q[keep], T[keep]


def _nearest(x: NDArray[np.float64], nodes: NDArray[np.int64], point: NDArray[np.float64], m: int) -> NDArray[np.int64]:
    """The ``m`` entries of ``nodes`` nearest to ``point`` (positions ``x``), nearest first."""
    return nodes[np.argsort(np.linalg.norm(x[nodes] - point, axis=1), kind="stable")[:m]]


@dataclass
class PatchColumns:
    """What every patch basis of a patched model is formed from (module docstring, "Compact storage").

    Attributes:
        nodes: ``(u,)`` the surface nodes some patch uses, sorted.
        free_dofs: ``(f,)`` the unconstrained dofs (rows of the columns), sorted; every other row
            of a response is exactly zero.
        responses: ``(f, 3u)`` per node of ``nodes`` its three unit footprint responses [m/N]
            (inward normal, two tangential: :meth:`~viscera.rom.local_bases.StaticResponses.footprint_responses`).
        derivatives: ``(f, u)`` per node the normal response's static derivative [m], or
            ``(f, 0)`` for patches without derivatives.
        centre_nodes: ``(P,)`` the patch centres.
        patch_offsets: ``(P + 1,)`` split ``patch_nodes`` per patch.
        patch_nodes: the patches' nodes, nearest to their centre first, concatenated.
        pushes: ``(f, k u)`` per node ``k`` full-model push states [m] (columns ``k j .. k j + k - 1``
            of node ``j``; :func:`viscera.rom.patch_training.solve_push_columns`), or ``(f, 0)``
            (default) for patches without them. A patch basis appends them after its responses and
            derivatives (:func:`viscera.rom.patch_training.extend_basis`).
    """

    nodes: NDArray[np.int64]
    free_dofs: NDArray[np.int64]
    responses: NDArray[np.float64]
    derivatives: NDArray[np.float64]
    centre_nodes: NDArray[np.int64]
    patch_offsets: NDArray[np.int64]
    patch_nodes: NDArray[np.int64]
    pushes: NDArray[np.float64] | None = None

    #: names of the arrays, as in the ``.vrom`` (under ``patched/columns/``; ``pushes`` optional)
    ARRAYS = ("nodes", "free_dofs", "responses", "derivatives", "centre_nodes", "patch_offsets", "patch_nodes")

    def __post_init__(self) -> None:
        for name in ("nodes", "free_dofs", "centre_nodes", "patch_offsets", "patch_nodes"):
            setattr(self, name, np.ascontiguousarray(getattr(self, name), dtype=np.int64))
        self.responses = np.ascontiguousarray(self.responses, dtype=np.float64)
        self.derivatives = np.ascontiguousarray(self.derivatives, dtype=np.float64)
        u, f = self.nodes.size, self.free_dofs.size
        self.pushes = np.ascontiguousarray(np.zeros((f, 0)) if self.pushes is None else self.pushes, dtype=np.float64)
        off = self.patch_offsets
        problems = []
        if self.responses.shape != (f, 3 * u):
            problems.append(f"responses {self.responses.shape} is not (free dofs, 3 x nodes) = ({f}, {3 * u})")
        if self.derivatives.shape not in ((f, u), (f, 0)):
            problems.append(f"derivatives {self.derivatives.shape} is not ({f}, {u}) or ({f}, 0)")
        if self.pushes.ndim != 2 or self.pushes.shape[0] != f or (u and self.pushes.shape[1] % u):
            problems.append(f"pushes {self.pushes.shape} is not ({f}, k x {u}) for k push records per node")
        if off.size != self.centre_nodes.size + 1 or off[0] != 0 or off[-1] != self.patch_nodes.size \
                or np.any(np.diff(off) <= 0):
            problems.append(f"patch_offsets do not split {self.patch_nodes.size} patch nodes into "
                            f"{self.centre_nodes.size} patches")
        if not np.isin(self.patch_nodes, self.nodes).all():
            problems.append("a patch uses a node without stored columns")
        if problems:
            raise vc.ParameterError("inconsistent patch columns: " + "; ".join(problems))

    @property
    def has_derivatives(self) -> bool:
        """Whether each node brings its static derivative (``r = 4 m``; else ``3 m``)."""
        return self.derivatives.shape[1] > 0

    @property
    def push_records(self) -> int:
        """Full-model push columns per node (0: none)."""
        return self.pushes.shape[1] // self.nodes.size if self.nodes.size else 0

    def arrays(self) -> dict[str, NDArray]:
        """The arrays by name (:attr:`ARRAYS`, and ``pushes`` when the columns have them)."""
        out = {k: getattr(self, k) for k in self.ARRAYS}
        if self.push_records:
            out["pushes"] = self.pushes
        return out

    def patch(self, k: int) -> NDArray[np.int64]:
        """The nodes of patch ``k``, nearest to its centre first."""
        return self.patch_nodes[self.patch_offsets[k]:self.patch_offsets[k + 1]]


def patch_bases(columns: PatchColumns, points: NDArray[np.float64], patches: list[int] | range | None = None, *,
                progress: bool = False) -> list[NDArray[np.float64]]:
    """The orthonormal basis ``(3n, r_k)`` of each patch in ``patches`` (default: all) formed from
    ``columns`` by :func:`viscera.rom.local_bases.patch_basis` (QR of the unit-normalised columns
    of the patch's nodes, fixed dofs zero), deterministically: the build fits each patch's ECSW
    weights with this basis and loading a ``.vrom`` forms it again with this same call.
    ``points`` ``(n, 3)`` [m] are the mesh's nodes; ``progress``: a bar with time left on stderr
    (165 QRs of 2790 x 24 take seconds on a loaded machine)."""
    from viscera.progress import progress as bar_of
    from viscera.rom import local_bases as lb
    from viscera.rom.patch_training import extend_basis

    x = np.asarray(points, dtype=np.float64)
    ndof = 3 * x.shape[0]
    constrained = np.ones(ndof, dtype=bool)
    constrained[columns.free_dofs] = False
    where = {int(a): j for j, a in enumerate(columns.nodes)}
    out: list[NDArray[np.float64]] = []
    ks = range(columns.centre_nodes.size) if patches is None else patches
    with bar_of(len(ks), "patched: patch bases from the columns", "patch", enabled=progress) as bar, \
            one_blas_thread():
        for k in ks:
            near = columns.patch(k)
            js = np.array([where[int(a)] for a in near], dtype=np.int64)
            G = np.zeros((ndof, 3 * js.size))
            G[columns.free_dofs] = columns.responses[:, (3 * js[:, None] + np.arange(3)).ravel()]
            D = None
            if columns.has_derivatives:
                D = np.zeros((ndof, js.size))
                D[columns.free_dofs] = columns.derivatives[:, js]
            c = int(columns.centre_nodes[k])
            V = lb.patch_basis(x[c], near.size, x, near, G, D, None, constrained)
            kp = columns.push_records
            if kp:  # the full-model push states, after the responses and derivatives (their span kept)
                A = np.zeros((ndof, kp * js.size))
                A[columns.free_dofs] = columns.pushes[:, (kp * js[:, None] + np.arange(kp)).ravel()]
                V = extend_basis(V, A, constrained)
            out.append(V)
            bar.update(1)
    return out


def build_patched(problem: OrganProblem, snapshots: NDArray[np.float64], times: NDArray[np.float64],
                  snapshot_points: NDArray[np.float64], params: PatchParameters = PatchParameters(), *,
                  parts_dir: str | Path, candidates: NDArray[np.int64] | None = None,
                  provenance: dict[str, Any] | None = None, progress: bool = True,
                  scheduler: str | None = None, n_workers: int | None = None) -> ReducedModel:
    """The patched model of ``problem`` (module docstring).

    Args:
        problem: the organ problem (mesh, supports, material, element).
        snapshots: ``(m, 3n)`` training displacements [m] (time series of the training pushes).
        times: ``(m,)`` their record times [s] (a new series wherever the time does not increase).
        snapshot_points: ``(m, 3)`` the probe position of each snapshot's push [m].
        params: the patch parameters.
        parts_dir: folder of the per-patch part files (resume: a part with the same parameters is
            read, not recomputed).
        candidates: nodes the centres are sampled from (default: the free surface nodes).
        provenance: extra provenance entries of the model.
        progress: progress with time left on stderr.
        scheduler: Dask scheduler of the full-model push columns (``params.push_columns``;
            ``None``: a local cluster of ``n_workers``; an address; ``"serial"``).
        n_workers: local cluster size (default: all cores).
    """
    from viscera.progress import progress as bar_of
    from viscera.rom import local_bases as lb
    from viscera.rom.patch_training import patch_states
    from viscera.rom.reduced_model import ReducedModel
    from viscera.rom.reductor import reduce

    t_start = time.perf_counter()
    Q = np.asarray(snapshots, dtype=np.float64)
    T = np.asarray(times, dtype=np.float64)
    QP = np.asarray(snapshot_points, dtype=np.float64)
    if Q.ndim != 2 or Q.shape[1] != 3 * problem.mesh.n_nodes or T.shape != (Q.shape[0],) or QP.shape != (Q.shape[0], 3):
        raise vc.ParameterError(f"snapshots must be (m, 3n) with 3n = {3 * problem.mesh.n_nodes}, times (m,) and "
                                f"snapshot_points (m, 3); got {Q.shape}, {T.shape}, {QP.shape}")
    x = problem.mesh.points
    free = problem.surface_nodes()
    cand = free if candidates is None else np.asarray(candidates, dtype=np.int64)
    centres = patch_centres(x, cand, params.spacing_m)
    patch_nodes = [_nearest(x, free, x[c], params.m_nodes) for c in centres]
    parts = Path(parts_dir)
    parts.mkdir(parents=True, exist_ok=True)
    key = params.key()

    def part_path(k: int) -> Path:
        return parts / f"patch-{key}-{int(centres[k])}.npz"

    todo = [k for k in range(centres.size) if not part_path(k).exists()]
    model = problem.model(viscoelastic=True)
    constrained = np.asarray(model.constrained, dtype=bool).reshape(-1)
    t0 = time.perf_counter()
    columns = _patch_columns(problem, centres, patch_nodes, params, constrained, parts / f"responses-{key}.npz",
                             progress)
    t_responses = time.perf_counter() - t0
    t_pushes = 0.0
    if params.push_columns is not None:
        from viscera.rom import probe_design as pd
        from viscera.rom.patch_training import solve_push_columns

        t0 = time.perf_counter()
        protocol = pd.ProbeProtocol(radius_m=params.radius_m, ramp_s=params.pseudo_time_s)
        columns.pushes = solve_push_columns(problem, columns.nodes, params.push_columns, protocol,
                                            checkpoint_dir=parts.parent, scheduler=scheduler,
                                            n_workers=n_workers, progress=progress)
        columns.__post_init__()  # shape checks
        t_pushes = time.perf_counter() - t0
    if todo:
        with bar_of(len(todo), "patched: ECSW reduction per patch", "patch", enabled=progress) as bar:
            for k in todo:
                c = int(centres[k])
                (V,) = patch_bases(columns, x, [k])
                js = np.searchsorted(columns.nodes, patch_nodes[k])
                G0 = np.zeros((constrained.size, js.size))  # the normal responses, for the pseudo-states
                G0[columns.free_dofs] = columns.responses[:, 3 * js]
                Dk = None
                if columns.has_derivatives:
                    Dk = np.zeros((constrained.size, js.size))
                    Dk[columns.free_dofs] = columns.derivatives[:, js]
                src = params.ecsw_sources
                sel = np.linalg.norm(QP - x[c], axis=1) <= params.train_radius_m
                if "pushes" not in src:
                    sel[:] = False
                P = pseudo_snapshots(G0, Dk) if "pseudo" in src else np.zeros((0, constrained.size))
                Qk, Tk = admissible(model, V, np.vstack([Q[sel], P]),
                                    np.concatenate([T[sel], np.full(P.shape[0], params.pseudo_time_s)]))
                if "reduced" in src:  # equilibria of the patch's own Galerkin model: admissible by construction
                    Qr, Tr, _ = patch_states(problem, model, V, patch_nodes[k], params.reduced_pushes,
                                             params.radius_m, params.pseudo_time_s)
                    Qk, Tk = np.vstack([Qk, Qr]), np.concatenate([Tk, Tr])
                scale = 1.0
                while Qk.shape[0] == 0 and scale > 1.0 / 16:
                    # no push near the patch and every pseudo-state inverts its projection (a fine
                    # mesh under a concentrated response): train on smaller pseudo-states
                    scale *= 0.5
                    P = pseudo_snapshots(G0, Dk, tuple(scale * p for p in PSEUDO_PEAKS_M))
                    Qk, Tk = admissible(model, V, P, np.full(P.shape[0], params.pseudo_time_s))
                if Qk.shape[0] == 0:
                    raise vc.VisceraError(f"patch {k} (centre node {c}) has no admissible ECSW training state: no "
                                          f"training push within {1e3 * params.train_radius_m:g} mm projects without "
                                          "inverting an element, nor any pseudo-state down to 1/16 of "
                                          f"{1e3 * PSEUDO_PEAKS_M[0]:g} mm; raise train_radius_m or check the mesh "
                                          "near that node")
                t0 = time.perf_counter()
                red = reduce(model, Qk, basis=V, times=Tk, tau=params.tau, progress=False)
                tmp = part_path(k).with_suffix(".tmp.npz")
                np.savez(tmp, basis=red.basis, elements=red.elements, element_weights=red.element_weights,
                         nodes=red.nodes, node_weights=red.node_weights, snapshots=np.int64(Qk.shape[0]),
                         pseudo_scale=np.float64(scale),
                         seconds=np.float64(time.perf_counter() - t0))
                os.replace(tmp, part_path(k))  # atomic: a part on disk is complete
                bar.update(1)
    bases, elements, ew, nodes, nw, info = [], [], [], [], [], []
    small_pseudo = 0  # patches trained on pseudo-states below PSEUDO_PEAKS_M (none admissible there)
    with bar_of(centres.size, "patched: patch parts, bases checked against the columns", "patch",
                enabled=progress) as bar:
        for k in range(centres.size):
            with np.load(part_path(k)) as z:
                bases.append(z["basis"])
                elements.append(z["elements"])
                ew.append(z["element_weights"])
                nodes.append(z["nodes"])
                nw.append(z["node_weights"])
                small_pseudo += int("pseudo_scale" in z.files and float(z["pseudo_scale"]) < 1.0)
                info.append({"centre": int(centres[k]), "snapshots": int(z["snapshots"]),
                             "reduce_s": float(z["seconds"]), "elements": int(z["elements"].size),
                             "nodes": int(z["nodes"].size)})
            # The ECSW weights were fitted with the part's basis; the file keeps only the columns,
            # so the basis formed from them must be that basis (to round-off) or the weights are stale.
            (V,) = patch_bases(columns, x, [k])
            gap = float(np.abs(V - bases[-1]).max()) if V.shape == bases[-1].shape else np.inf
            if not gap <= BASIS_MATCH_TOL:
                raise vc.VisceraError(f"patch part {part_path(k)} was reduced with another basis than its stored "
                                      f"columns form (largest difference {gap:.3g}, allowed {BASIS_MATCH_TOL:g}): "
                                      f"the parts come from other static responses; delete {parts} and rebuild")
            bar.update(1)
    if progress and small_pseudo:
        print(f"patched: {small_pseudo} of {centres.size} patches trained on pseudo-states smaller than "
              f"{1e3 * PSEUDO_PEAKS_M[0]:g}-{1e3 * PSEUDO_PEAKS_M[-1]:g} mm (no push near them, every one of those "
              "inverted an element)", file=sys.stderr, flush=True)
    cpts = x[centres]
    nbr = neighbour_table(cpts, params.neighbour_spacings * params.spacing_m)
    patched = {
        "centres": cpts, "centre_nodes": centres, "spacing_m": params.spacing_m, "hysteresis": params.hysteresis,
        "mode_offsets": np.r_[0, np.cumsum([b.shape[1] for b in bases])].astype(np.int64),
        "neighbour_offsets": np.r_[0, np.cumsum([len(v) for v in nbr])].astype(np.int64),
        "neighbour_ids": np.array([j for v in nbr for j in v], dtype=np.int64),
        "element_offsets": np.r_[0, np.cumsum([e.size for e in elements])].astype(np.int64),
        "elements": np.concatenate(elements).astype(np.int64), "element_weights": np.concatenate(ew),
        "node_offsets": np.r_[0, np.cumsum([a.size for a in nodes])].astype(np.int64),
        "nodes": np.concatenate(nodes).astype(np.int64), "node_weights": np.concatenate(nw),
        "columns": columns,
        "element": problem.element, "parameters": params.to_dict(),
        # the static derivatives' amplitude rule, recorded so a version 5 file recomputes its columns by it
        "derivative_min_j": lb.DERIVATIVE_MIN_J,
        "patches": info, "static_responses_s": t_responses, "push_columns_s": t_pushes,
        "build_s": time.perf_counter() - t_start,
    }
    return ReducedModel.patched_from(problem, np.hstack(bases), patched, provenance=provenance)


def _patch_columns(problem: OrganProblem, centres: NDArray[np.int64], patch_nodes: list[NDArray[np.int64]],
                   params: PatchParameters, constrained: NDArray[np.bool_], path: Path,
                   progress: bool) -> PatchColumns:
    """The :class:`PatchColumns` of the patches: the static responses (and derivatives) of every
    node a patch uses, read from the part file ``path`` for the nodes it holds and solved for the
    others (one LU, back-solves; progress with time left), the part file rewritten atomically every
    :data:`RESPONSES_CHECKPOINT_S` while solving and at the end (a resumed build solves only the
    nodes it lacks)."""
    from viscera.rom import local_bases as lb

    free = np.flatnonzero(~constrained).astype(np.int64)
    needed = np.unique(np.concatenate(patch_nodes)).astype(np.int64)
    have = np.empty(0, np.int64)
    R = np.zeros((free.size, 0))
    Dr = np.zeros((free.size, 0))
    if path.exists():
        with np.load(path) as z:
            # responses of other dofs, or derivatives of another amplitude rule, are solved again
            rule = float(z["derivative_min_j"]) if "derivative_min_j" in z.files else None
            if np.array_equal(z["free_dofs"], free) and rule == lb.DERIVATIVE_MIN_J:
                have, R, Dr = z["nodes"], z["responses"], z["derivatives"]
    missing = np.setdiff1d(needed, have)

    def merged(nodes: NDArray[np.int64], G: NDArray[np.float64], D: NDArray[np.float64]):
        """The part file's nodes and columns with those of ``nodes`` added, sorted by node."""
        all_nodes = np.concatenate([have, nodes])
        order = np.argsort(all_nodes, kind="stable")
        R2 = np.hstack([R, G]).reshape(free.size, -1, 3)[:, order].reshape(free.size, -1)
        D2 = np.hstack([Dr, D])[:, order] if params.derivatives else np.zeros((free.size, 0))
        return all_nodes[order], R2, D2

    def write(nodes: NDArray[np.int64], R2: NDArray[np.float64], D2: NDArray[np.float64]) -> None:
        from viscera.experiments.outputs import write_npz_atomic

        write_npz_atomic(path, nodes=nodes, free_dofs=free, responses=R2, derivatives=D2,
                         derivative_min_j=np.float64(lb.DERIVATIVE_MIN_J))

    if missing.size:
        # what is solved is kept every RESPONSES_CHECKPOINT_S: an interrupted build resumes there
        G, D = solve_patch_columns(problem, missing, radius_m=params.radius_m, derivatives=params.derivatives,
                                   derivative_min_j=lb.DERIVATIVE_MIN_J, progress=progress,
                                   checkpoint=lambda k, Gk, Dk: write(*merged(missing[:k], Gk, Dk)))
        have, R, Dr = merged(missing, G, D)
        write(have, R, Dr)
    keep = np.searchsorted(have, needed)
    R = R.reshape(free.size, -1, 3)[:, keep].reshape(free.size, -1)
    Dr = Dr[:, keep] if params.derivatives else np.zeros((free.size, 0))
    lens = [len(v) for v in patch_nodes]
    return PatchColumns(nodes=needed, free_dofs=free, responses=R, derivatives=Dr, centre_nodes=centres,
                        patch_offsets=np.r_[0, np.cumsum(lens)].astype(np.int64),
                        patch_nodes=np.concatenate(patch_nodes).astype(np.int64))


#: Wall time [s] between two saves of the static responses solved so far (a level 0 build solves
#: them for about 12 minutes on a loaded machine).
RESPONSES_CHECKPOINT_S = 30.0


def solve_patch_columns(problem: OrganProblem, nodes: NDArray[np.int64], *, radius_m: float, derivatives: bool,
                        amplitude_m: float = DERIVATIVE_AMPLITUDE_M, derivative_min_j: float | None = None,
                        progress: bool = False, desc: str = "patched: static responses and derivatives",
                        checkpoint: Callable[[int, NDArray[np.float64], NDArray[np.float64]], None] | None = None,
                        ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The columns of :class:`PatchColumns` for ``nodes`` (sorted surface nodes) of ``problem``, on
    its free dofs: ``(responses (f, 3u) [m/N], derivatives (f, u) [m] or (f, 0))``. One LU of
    ``K_0`` (:class:`~viscera.rom.local_bases.StaticResponses`), then per node the three unit
    footprint responses of radius ``radius_m`` [m] (inward normal, two tangential) and, with
    ``derivatives``, the normal response's static derivative at ``amplitude_m`` [m], lowered where an
    element would be compressed below the volume ratio ``derivative_min_j`` (the build's rule,
    :data:`~viscera.rom.local_bases.DERIVATIVE_MIN_J`; ``None`` the rule of files that do not record
    one, see :meth:`~viscera.rom.local_bases.StaticResponses.static_derivative`); progress with
    time left. ``checkpoint(k, G[:, :3k], D[:, :k])``, if given, is called with the first ``k``
    nodes' finished columns at most every :data:`RESPONSES_CHECKPOINT_S` (the build keeps them, so
    an interrupt loses at most that much). The one function that computes them: the build
    (:func:`build_patched`) and the loader of a version 5 file (:func:`recompute_columns`) both
    call it."""
    from viscera.progress import progress as bar_of
    from viscera.rom import local_bases as lb

    nodes = np.asarray(nodes, dtype=np.int64)
    sr = lb.StaticResponses(problem, problem.model())
    free = np.flatnonzero(sr.free).astype(np.int64)
    n_work = nodes.size * (2 if derivatives else 1)
    G = np.zeros((free.size, 3 * nodes.size))
    D = np.zeros((free.size, nodes.size if derivatives else 0))
    last = time.perf_counter()
    with bar_of(n_work, desc, "solve", enabled=progress) as bar:
        chunk = 16  # back-solves in blocks, so the bar moves
        for a in range(0, nodes.size, chunk):
            block = nodes[a:a + chunk]
            Gb, _ = sr.footprint_responses(block, radius_m, tangential=True)
            G[:, 3 * a:3 * (a + block.size)] = Gb[free]
            bar.update(block.size)
            if derivatives:
                for j in range(block.size):
                    D[:, a + j] = sr.static_derivative(Gb[:, 3 * j], amplitude_m, min_j=derivative_min_j)[free]
                    bar.update(1)
            done = a + block.size
            if checkpoint is not None and done < nodes.size and time.perf_counter() - last >= RESPONSES_CHECKPOINT_S:
                checkpoint(done, G[:, :3 * done], D[:, :done])
                last = time.perf_counter()
    if progress and sr.amplitude_reduced:
        print(f"patched: {sr.amplitude_reduced} of {nodes.size} static derivatives taken at a lower amplitude than "
              f"{1e3 * amplitude_m:g} mm (an element "
              + ("inverted" if derivative_min_j is None else f"compressed below J = {derivative_min_j:g}") + " there)",
              file=sys.stderr, flush=True)
    return G, D


# ----------------------------------------------------------------------------------------------
# version 5 files: the columns recomputed at load, checked against a fingerprint, cached

#: Pseudo-random probe vectors per column fingerprint (:func:`column_fingerprint`).
FINGERPRINT_PROBES = 4
#: Seed of the probe vectors: PCG64 raw bits, the same on every platform and numpy version.
FINGERPRINT_SEED = 20261218
#: Largest relative difference [1] between a column's stored fingerprint and that of the column
#: recomputed at load: each entry compared relative to ``||c||`` (the norm) or ``||c|| ||z_k||``
#: (the inner product with probe ``k``, its Cauchy-Schwarz bound). The responses are solved again
#: by the same LU and assemblies, so they differ from the build's at round-off (measured at level
#: -1: at most 2e-13 relative, the derivatives' central difference amplifying ``eps`` about 20x);
#: another material, support or mesh changes them by O(1). The ECSW weights depend only on the
#: bases' span (docs/local-bases.md), which round-off moves by far less than 1e-8.
COLUMN_MATCH_TOL = 1e-8
#: Name prefix of the recomputed-columns cache files (in the reduced models' cache folder).
COLUMNS_CACHE_PREFIX = "patch-columns-"


def probe_vectors(n_rows: int, k: int = FINGERPRINT_PROBES, seed: int = FINGERPRINT_SEED) -> NDArray[np.float64]:
    """``(n_rows, k)`` probe vectors uniform in [-1, 1), from PCG64's raw 64-bit stream (stable
    across numpy versions, unlike its distributions): the fingerprint's fixed test vectors."""
    raw = np.random.PCG64(seed).random_raw(int(n_rows) * int(k)).reshape(int(n_rows), int(k))
    return (raw >> np.uint64(11)).astype(np.float64) * 2.0**-52 - 1.0


def column_fingerprint(responses: NDArray[np.float64], derivatives: NDArray[np.float64], *,
                       k: int = FINGERPRINT_PROBES, seed: int = FINGERPRINT_SEED) -> NDArray[np.float64]:
    """Per column of ``[responses, derivatives]`` (``(f, c)`` in all) its norm and its inner
    products with :func:`probe_vectors` ``(f, k)``: ``(c, 1 + k)`` float64, a few numbers per
    column that change with any change of the column beyond round-off."""
    C = np.hstack([np.asarray(responses, dtype=np.float64), np.asarray(derivatives, dtype=np.float64)])
    Z = probe_vectors(C.shape[0], k, seed)
    return np.ascontiguousarray(np.column_stack([np.linalg.norm(C, axis=0), C.T @ Z]))


def fingerprint_gap(stored: NDArray[np.float64], fresh: NDArray[np.float64], *, seed: int = FINGERPRINT_SEED,
                    n_rows: int) -> tuple[float, int]:
    """``(largest relative difference, its column)`` of two :func:`column_fingerprint` s of columns
    with ``n_rows`` rows (entries scaled as :data:`COLUMN_MATCH_TOL` says); ``inf`` when the
    shapes differ or a value is not finite."""
    a, b = np.asarray(stored, dtype=np.float64), np.asarray(fresh, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] < 1 or not (np.isfinite(a).all() and np.isfinite(b).all()):
        return np.inf, -1
    zn = np.linalg.norm(probe_vectors(n_rows, a.shape[1] - 1, seed), axis=0)
    scale = np.maximum(a[:, :1], np.finfo(float).tiny) * np.r_[1.0, zn][None, :]
    rel = (np.abs(a - b) / scale).max(axis=1)
    j = int(np.argmax(rel)) if rel.size else -1
    return (float(rel[j]) if rel.size else 0.0), j


def one_blas_thread():
    """A context in which numpy's BLAS runs on one thread (``threadpoolctl``): the patch QRs are
    small (``3n x 24``), and BLAS threads competing for a loaded machine made forming the level -1
    bases 27 s instead of 5 s. Without ``threadpoolctl`` installed it does nothing; then set
    ``OPENBLAS_NUM_THREADS=1`` (or ``OMP_NUM_THREADS=1``) in the environment before starting Python."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def columns_cache_key(fingerprint: NDArray[np.float64], recipe: dict[str, Any], problem_fingerprint: dict[str, Any],
                      nodes: NDArray[np.int64], free_dofs: NDArray[np.int64]) -> str:
    """The cache key of a version 5 file's recomputed columns: a hash of the file's column
    fingerprint, the recipe they are computed with, the nodes, the free dofs and the problem's
    fingerprint (mesh, material, supports, element)."""
    h = hashlib.sha256(json.dumps({"recipe": recipe, "problem": problem_fingerprint}, sort_keys=True,
                                  default=str).encode())
    for a in (np.ascontiguousarray(fingerprint, dtype=np.float64), np.ascontiguousarray(nodes, dtype=np.int64),
              np.ascontiguousarray(free_dofs, dtype=np.int64)):
        h.update(a.tobytes())
    return h.hexdigest()


def recompute_columns(problem: OrganProblem, skeleton: dict[str, NDArray], fingerprint: NDArray[np.float64],
                      recipe: dict[str, Any], *, cache_dir: str | Path | None, source: str = "patched model",
                      progress: bool = False) -> PatchColumns:
    """The :class:`PatchColumns` of a version 5 file: ``skeleton`` its arrays without the columns
    (``nodes``, ``free_dofs``, ``centre_nodes``, ``patch_offsets``, ``patch_nodes``), the columns
    solved again for ``problem`` by :func:`solve_patch_columns` with ``recipe`` (``radius_m`` [m],
    ``derivatives``, ``derivative_amplitude_m`` [m], ``seed``) and checked against the file's
    ``fingerprint`` within :data:`COLUMN_MATCH_TOL`.

    ``cache_dir`` (None: no cache) keeps them in ``patch-columns-<key>.npz``
    (:func:`columns_cache_key`, written atomically); a later load reads that file (its
    fingerprint checked again: a damaged cache is recomputed) instead of solving.

    Raises:
        PatchColumnsMismatchError: the recomputed columns do not match the fingerprint.
    """
    from viscera.exceptions import PatchColumnsMismatchError

    nodes = np.asarray(skeleton["nodes"], dtype=np.int64)
    free = np.asarray(skeleton["free_dofs"], dtype=np.int64)
    own_free = np.flatnonzero(~np.asarray(problem.model().constrained, dtype=bool).reshape(-1))
    derivatives, seed = bool(recipe["derivatives"]), int(recipe.get("seed", FINGERPRINT_SEED))
    if not np.array_equal(own_free, free):
        raise PatchColumnsMismatchError(
            f"{source}: its free dofs ({free.size}) are not those of the problem it records ({own_free.size}): "
            "the file's supports were changed; rebuild the model (viscera train --design probe --reduce --patched)")
    key = columns_cache_key(fingerprint, recipe, problem.fingerprint(), nodes, free)
    cache = None if cache_dir is None else Path(cache_dir) / f"{COLUMNS_CACHE_PREFIX}{key[:24]}.npz"

    def gap_to_file(R: NDArray[np.float64], D: NDArray[np.float64]) -> tuple[float, int]:
        """How far columns are from the file's fingerprint: (largest relative difference, column)."""
        return fingerprint_gap(fingerprint, column_fingerprint(R, D, k=fingerprint.shape[1] - 1, seed=seed),
                               seed=seed, n_rows=free.size)

    R = D = None
    if cache is not None and cache.exists():
        try:
            with np.load(cache, allow_pickle=False) as z:
                R, D = z["responses"], z["derivatives"]
            if not gap_to_file(R, D)[0] <= COLUMN_MATCH_TOL:
                R = D = None  # damaged or foreign: solved again below and rewritten
        except (OSError, ValueError, KeyError, EOFError):
            R = D = None
    if R is None:
        R, D = solve_patch_columns(problem, nodes, radius_m=float(recipe["radius_m"]), derivatives=derivatives,
                                   amplitude_m=float(recipe["derivative_amplitude_m"]),
                                   derivative_min_j=recipe.get("derivative_min_j"), progress=progress,
                                   desc="patched: patch columns recomputed (once; then cached)")
        gap, j = gap_to_file(R, D)
        if not gap <= COLUMN_MATCH_TOL:
            kind = "derivative" if j >= 3 * nodes.size else "footprint response"
            node = int(nodes[j - 3 * nodes.size] if j >= 3 * nodes.size else nodes[j // 3]) if j >= 0 else -1
            raise PatchColumnsMismatchError(
                f"{source}: the patch columns recomputed from the problem the file records differ from the "
                f"fingerprint its build stored (largest relative difference {gap:.3g} at the {kind} of node {node}, "
                f"allowed {COLUMN_MATCH_TOL:g}): the file's mesh, material or supports, or its fingerprint, were "
                "changed, or this viscera computes static responses otherwise than the one that wrote it. Rebuild "
                "the model with this viscera (viscera train --design probe --reduce --patched), or use a version 4 "
                "copy that stores the columns")
        if cache is not None:
            _write_columns_cache(cache, R, D)
    return PatchColumns(nodes=nodes, free_dofs=free, responses=R, derivatives=D, centre_nodes=skeleton["centre_nodes"],
                        patch_offsets=skeleton["patch_offsets"], patch_nodes=skeleton["patch_nodes"])


def _write_columns_cache(path: Path, responses: NDArray[np.float64], derivatives: NDArray[np.float64]) -> None:
    """Writes the recomputed columns to ``path`` atomically (temporary file, then rename); a cache
    folder that cannot be written only costs the recompute next time (said on stderr)."""
    import sys

    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as fh:
            np.savez(fh, responses=responses, derivatives=derivatives)
        os.replace(tmp, path)
    except OSError as e:
        print(f"patched: cannot cache the recomputed patch columns in {path.parent} ({e.strerror or e}); they "
              "are recomputed at the next load (pass a writable cache folder)", file=sys.stderr, flush=True)
        with contextlib.suppress(OSError):
            tmp.unlink()
