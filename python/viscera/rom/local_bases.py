"""Local reduced bases per surface region, chosen online by the probe position.

One global POD basis of a whole-surface probe design cannot dent the organ locally between its
training positions (docs/local-bases.md). This module builds what replaces it:

* **Static responses** (:class:`StaticResponses`): the initial-tangent linear FE responses
  ``G_j = K_0^{-1} f_j`` (one sparse LU of ``K_0`` on the free dofs, then one back-solve per load)
  of footprint loads ``f_j``: a unit force spread over a probe sphere's footprint at a surface node,
  in the normal direction and optionally the two tangential ones (:func:`footprint_load`, the
  weights of :func:`viscera.rom.probe_design.patch_weights`). They are "Green's functions" of the
  surface: any linear response to a combination of these loads lies in their span exactly.
* **Static derivatives** (:meth:`StaticResponses.static_derivative`): the second-order term of the
  static response to a load ``s f_j``, ``u = s G_j + s^2 D_j / 2 + ...``, with
  ``K_0 D_j = -H(G_j, G_j)`` and ``H`` the second derivative of the internal force, taken by a
  central difference of the internal force along ``G_j``. They carry the liver law's stiffening
  the way modal derivatives carry it for vibration modes (Idelsohn & Cardona 1985; Barbic & James
  2005), but for the static footprint responses a probe excites.
* **Partition** (:class:`SurfacePartition`): the eligible free surface split into ``R`` regions by
  k-means on the reference node positions (Amsallem, Zahr & Farhat 2012 cluster the snapshots; here
  the probe position selects the basis, so the clustering is of positions); a point's region is
  the one of the nearest centre (the Voronoi cell of the centres), so the online lookup is ``R``
  distances.
* **Local bases** (:func:`local_bases`): per region, the POD (SVD) of the unit-normalised columns
  of [the training snapshots whose push lies in the region or within ``margin`` of it, the static
  responses (and derivatives) of the surface nodes in or near the region], truncated to ``r``
  modes, orthonormal, zero at the fixed dofs.

* **Node-patch bases** (:func:`patch_basis`): the limit of one region per surface node, with
  overlapping regions: at a probe position, the static responses (normal, tangential) and static
  derivatives of the ``m`` nearest surface nodes, optionally with a few global modes.

Everything is in SI units (m, N); displacements are flat ``3n`` vectors (dof ``3a + i``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

import viscera as vc

if TYPE_CHECKING:
    from viscera.rom.problem import OrganProblem

__all__ = ["SurfacePartition", "StaticResponses", "footprint_load", "tangent_frame", "pod_columns", "local_bases",
           "LocalBases", "patch_basis", "DERIVATIVE_HALVINGS", "DERIVATIVE_MIN_J"]

#: Smallest tetrahedron volume ratio J of the states +-s g of a static derivative's central
#: difference (its amplitude is lowered to keep it): measured on the level 0 liver, the derivative's
#: second-order term stays of the order of the first one (ratio 0.14 median at a 1 mm peak) where
#: J >= 0.7 at 5 mm, and explodes below 0.5 (the volumetric stress of a nearly flattened element).
DERIVATIVE_MIN_J = 0.7
#: Halvings of a static derivative's amplitude tried when the element law still inverts.
DERIVATIVE_HALVINGS = 5


def footprint_load(problem: OrganProblem, point: NDArray[np.float64], direction: NDArray[np.float64],
                   radius_m: float) -> NDArray[np.float64]:
    """A unit total force along ``direction`` spread over a probe sphere's footprint at ``point``
    with the weights of :func:`viscera.rom.probe_design.patch_weights` (the force-controlled push
    of the probe design): a flat ``(3n,)`` load vector [N] summing to ``direction``."""
    from viscera.rom.probe_design import patch_weights

    nodes, w = patch_weights(problem, np.asarray(point, dtype=np.float64), radius_m)
    d = np.asarray(direction, dtype=np.float64)
    f = np.zeros(3 * problem.mesh.n_nodes)
    for a, wa in zip(nodes, w):
        f[3 * a: 3 * a + 3] = wa * d
    return f


def tangent_frame(normal: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Two unit vectors orthogonal to ``normal`` and to each other."""
    n = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    a = np.eye(3)[int(np.argmin(np.abs(n)))]
    t1 = np.cross(n, a)
    t1 /= np.linalg.norm(t1)
    return t1, np.cross(n, t1)


class StaticResponses:
    """Initial-tangent linear responses ``K_0^{-1} f`` of ``problem`` (with its supports) and their
    static derivatives (module docstring). The tangent is factorised once (``scipy.sparse.linalg.splu``
    on the free dofs); each response is then one back-solve."""

    def __init__(self, problem: OrganProblem, model: vc.Model | None = None) -> None:
        import scipy.sparse as sps
        import scipy.sparse.linalg as spla

        self.problem = problem
        self.model = model if model is not None else problem.model()
        n = problem.mesh.n_nodes
        a0 = self.model.assemble(np.zeros((n, 3)), tangent=True)
        k0 = sps.csc_matrix((a0["data"], a0["indices"], a0["indptr"]), shape=a0["shape"])
        self.free = ~np.asarray(self.model.constrained, dtype=bool).reshape(-1)
        self.k0 = k0
        self.lu = spla.splu(k0[self.free][:, self.free].tocsc())
        #: static derivatives taken at a lower amplitude than asked (:meth:`static_derivative`)
        self.amplitude_reduced = 0
        #: the amplitude [m] of the last static derivative
        self.last_amplitude_m = float("nan")
        self._tets = np.asarray(problem.mesh.tets, dtype=np.int64)
        x = problem.mesh.points
        self._det0 = np.linalg.det(x[self._tets[:, 1:]] - x[self._tets[:, :1]])

    def solve(self, f: NDArray[np.float64]) -> NDArray[np.float64]:
        """``u`` with ``K_0 u = f`` on the free dofs and ``u = 0`` on the fixed ones; ``f`` is
        ``(3n,)`` or ``(3n, k)`` [N]."""
        f = np.asarray(f, dtype=np.float64)
        u = np.zeros_like(f)
        u[self.free] = self.lu.solve(np.ascontiguousarray(f[self.free]))
        return u

    def footprint_responses(self, nodes: Sequence[int], radius_m: float, *,
                            tangential: bool = False) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """Responses to unit footprint loads at surface ``nodes``, inward normal (and, with
        ``tangential``, the two tangential directions): ``(G (3n, k) [m/N], owner node per column)``."""
        from viscera.rom.design import vertex_normals

        x = self.problem.mesh.points
        normals = vertex_normals(x, self.problem.boundary_faces())
        cols, owner = [], []
        for a in np.asarray(nodes, dtype=np.int64):
            dirs = [-normals[a]]
            if tangential:
                dirs += list(tangent_frame(normals[a]))
            for d in dirs:
                cols.append(footprint_load(self.problem, x[a], d, radius_m))
                owner.append(a)
        if not cols:
            return np.zeros((3 * self.problem.mesh.n_nodes, 0)), np.empty(0, np.int64)
        return self.solve(np.column_stack(cols)), np.asarray(owner, dtype=np.int64)

    def min_volume_ratio(self, u: NDArray[np.float64]) -> float:
        """The smallest tetrahedron volume ratio ``J = det(I + grad u)`` of the displacement ``u``
        ``(3n,)`` [m] (exact for the linear tetrahedra: the deformed over the reference volume)."""
        y = self.problem.mesh.points + np.asarray(u, dtype=np.float64).reshape(-1, 3)
        return float((np.linalg.det(y[self._tets[:, 1:]] - y[self._tets[:, :1]]) / self._det0).min())

    def static_derivative(self, g: NDArray[np.float64], amplitude_m: float, *,
                          min_j: float | None = DERIVATIVE_MIN_J) -> NDArray[np.float64]:
        """``D`` with ``K_0 D = -H(g, g)``: the second-order term of the static response along the
        linear response ``g`` (module docstring), ``H(g, g)`` taken as the central difference
        ``(f(s g) + f(-s g) - 2 f(0)) / s^2`` of the internal force with ``s`` scaling ``g`` to a
        largest nodal displacement of ``amplitude_m`` [m] (the order of the probe depths: the
        difference then also holds the higher even orders at that amplitude).

        The amplitude is lowered where ``+-s g`` compresses a tetrahedron below the volume ratio
        ``min_j``: a footprint response is concentrated under its load, and on a fine mesh a 5 mm
        peak squeezes the small surface elements there towards inversion, where the liver law's
        volumetric stress grows without bound and the difference measures that element instead of
        the organ's stiffening (level 0 liver at 5 mm: second-order term at a 1 mm peak 0.14x the
        first-order one, median, where J >= 0.7; 70x at J in [0.4, 0.5); up to 2e9 below 0.2).
        ``min_j=None`` is the rule of the models built before that limit (the full amplitude where
        no element inverts), so their columns are computed again as they were made.
        If the element law still inverts, the amplitude is halved, at most
        :data:`DERIVATIVE_HALVINGS` times. The amplitude used is :attr:`last_amplitude_m`; each
        lowered one is counted in :attr:`amplitude_reduced`.

        Raises:
            viscera.ParameterError: the amplitude is not a positive length or ``min_j`` not in
                (0, 1), or ``g`` still inverts an element after the halvings.
        """
        if not (np.isfinite(amplitude_m) and amplitude_m > 0):
            raise vc.ParameterError(f"static derivative amplitude {amplitude_m!r} m must be a positive length")
        if min_j is not None and not 0.0 < min_j < 1.0:
            raise vc.ParameterError(f"min_j = {min_j!r} must be a volume ratio in (0, 1)")
        n = self.problem.mesh.n_nodes
        g = np.asarray(g, dtype=np.float64).reshape(-1)
        peak = float(np.abs(g).max())
        if not peak > 0.0:
            return np.zeros_like(g)
        amp = float(amplitude_m)

        def worst_j(a: float) -> float:
            return min(self.min_volume_ratio(a / peak * g), self.min_volume_ratio(-a / peak * g))

        if min_j is not None and worst_j(amp) < min_j:  # bisection (J = 1 at rest): the largest amplitude keeping min_j
            lo, hi = 0.0, amp
            for _ in range(24):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if worst_j(mid) >= min_j else (lo, mid)
            amp = lo
        for _ in range(DERIVATIVE_HALVINGS + 1):
            s = amp / peak
            try:
                fp = np.asarray(self.model.assemble((s * g).reshape(n, 3), tangent=False)["internal_force"])
                fm = np.asarray(self.model.assemble((-s * g).reshape(n, 3), tangent=False)["internal_force"])
            except vc.InvertedError:
                amp *= 0.5
                continue
            if amp < amplitude_m:
                self.amplitude_reduced += 1
            self.last_amplitude_m = amp
            h = (fp.reshape(-1) + fm.reshape(-1)) / s**2  # f(0) = 0 at rest
            return self.solve(-h)
        raise vc.ParameterError(f"the static derivative along this response inverts an element even at a "
                                f"{1e3 * amp * 2:.3g} mm peak displacement: the mesh is too distorted under this "
                                "load; check the mesh quality near the loaded node")


@dataclass
class SurfacePartition:
    """The eligible free surface split into regions (module docstring).

    Attributes:
        centres: ``(R, 3)`` region centres [m] (k-means centroids of the node positions).
        nodes: ``(m,)`` the partitioned surface nodes.
        labels: ``(m,)`` region of each node (the nearest centre).
    """

    centres: NDArray[np.float64]
    nodes: NDArray[np.int64]
    labels: NDArray[np.int64]

    @classmethod
    def kmeans(cls, points: NDArray[np.float64], nodes: NDArray[np.int64], n_regions: int, *, seed: int = 0,
               iterations: int = 100) -> SurfacePartition:
        """k-means (Lloyd, k-means++ start drawn with ``seed``) on ``points[nodes]``; every region
        keeps at least one node (an emptied region restarts at the node farthest from its centre).

        Raises:
            viscera.ParameterError: ``n_regions`` < 1 or more regions than nodes.
        """
        nodes = np.asarray(nodes, dtype=np.int64)
        x = np.asarray(points, dtype=np.float64)[nodes]
        k = int(n_regions)
        if not 1 <= k <= nodes.size:
            raise vc.ParameterError(f"n_regions = {n_regions} must lie in [1, {nodes.size}] (the surface nodes)")
        rng = np.random.default_rng(seed)
        c = [x[int(rng.integers(nodes.size))]]
        for _ in range(k - 1):  # k-means++: next centre with probability ~ squared distance
            d2 = np.min(((x[:, None, :] - np.array(c)[None]) ** 2).sum(axis=2), axis=1)
            pick = rng.choice(nodes.size, p=d2 / d2.sum()) if d2.sum() > 0 else rng.integers(nodes.size)
            c.append(x[int(pick)])
        centres = np.array(c)
        labels = np.zeros(nodes.size, dtype=np.int64)
        for _ in range(iterations):
            labels_new = np.argmin(((x[:, None, :] - centres[None]) ** 2).sum(axis=2), axis=1)
            for j in range(k):
                members = labels_new == j
                if not members.any():
                    far = int(np.argmax(((x - centres[labels_new]) ** 2).sum(axis=1)))
                    labels_new[far] = j
                    members = labels_new == j
                centres[j] = x[members].mean(axis=0)
            if np.array_equal(labels_new, labels):
                break
            labels = labels_new
        labels = np.argmin(((x[:, None, :] - centres[None]) ** 2).sum(axis=2), axis=1)
        return cls(centres, nodes, labels.astype(np.int64))

    @property
    def n_regions(self) -> int:
        """Number of regions R."""
        return int(self.centres.shape[0])

    def region_of(self, points: NDArray[np.float64]) -> NDArray[np.int64] | int:
        """Region of one point ``(3,)`` (an int) or of points ``(k, 3)``: the nearest centre."""
        p = np.asarray(points, dtype=np.float64)
        one = p.ndim == 1
        p = p.reshape(-1, 3)
        r = np.argmin(((p[:, None, :] - self.centres[None]) ** 2).sum(axis=2), axis=1).astype(np.int64)
        return int(r[0]) if one else r

    def near(self, region: int, points: NDArray[np.float64], node_points: NDArray[np.float64],
             margin_m: float) -> NDArray[np.bool_]:
        """Which of ``points`` ``(k, 3)`` lie in ``region`` or within ``margin_m`` [m] of one of its
        nodes (``node_points`` = the mesh's points)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        own = np.asarray(node_points)[self.nodes[self.labels == region]]
        inside = self.region_of(p) == region
        if margin_m <= 0.0 or p.shape[0] == 0:
            return inside
        d = np.linalg.norm(p[:, None, :] - own[None], axis=2).min(axis=1)
        return inside | (d <= margin_m)


def pod_columns(columns: NDArray[np.float64], r: int, *, constrained: NDArray[np.bool_] | None = None,
                randomized: bool = False, seed: int = 0) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The ``r`` leading left singular vectors of the unit-normalised columns ``(3n, k)`` (each
    column counts alike, whatever its load or amplitude): ``(V (3n, r) orthonormal, singular values)``;
    ``constrained`` dofs are zeroed first. ``r`` is capped at the rank of the columns.

    ``randomized`` uses the randomized range finder with 3 power iterations and 20 oversampling
    columns (Halko, Martinsson & Tropp 2011, algorithms 4.4 and 5.1), ``O(3n k r)`` instead of the
    ``O(3n k^2)`` of the full SVD, for ``r`` much smaller than ``k``; its singular values are then the
    leading ``r + 20`` only."""
    A = np.array(columns, dtype=np.float64, copy=True)
    if constrained is not None:
        A[np.asarray(constrained, dtype=bool).reshape(-1)] = 0.0
    nrm = np.linalg.norm(A, axis=0)
    A = A[:, nrm > 0] / nrm[nrm > 0]
    if A.shape[1] == 0:
        raise vc.ParameterError("no non-zero column to build a basis from")
    p = int(r) + 20
    if randomized and p < min(A.shape):
        Y = A @ np.random.default_rng(seed).standard_normal((A.shape[1], p))
        for _ in range(3):  # power iterations, re-orthonormalised: the spectrum decays slowly here
            Y, _ = np.linalg.qr(Y)
            Y, _ = np.linalg.qr(A @ (A.T @ Y))
        Ub, s, _ = np.linalg.svd(Y.T @ A, full_matrices=False)
        U = Y @ Ub
    else:
        U, s, _ = np.linalg.svd(A, full_matrices=False)
    rank = int((s > 1e-10 * s[0]).sum())
    V = np.ascontiguousarray(U[:, :min(int(r), rank)])
    if constrained is not None:
        V[np.asarray(constrained, dtype=bool).reshape(-1)] = 0.0  # exactly: the SVD leaves round-off there
    return V, s


@dataclass
class LocalBases:
    """One orthonormal basis per region of ``partition``; :meth:`basis_for` picks the region of a
    probe position.

    Attributes:
        partition: the surface regions.
        bases: ``R`` arrays ``(3n, r_k)``.
        n_snapshots: training snapshots in each region's POD.
        n_responses: static responses (and derivatives) in each region's POD.
    """

    partition: SurfacePartition
    bases: list[NDArray[np.float64]]
    n_snapshots: list[int] = field(default_factory=list)
    n_responses: list[int] = field(default_factory=list)

    def basis_for(self, point: NDArray[np.float64]) -> tuple[int, NDArray[np.float64]]:
        """``(region, basis)`` for a probe at ``point`` [m]."""
        k = int(self.partition.region_of(np.asarray(point, dtype=np.float64).reshape(3)))
        return k, self.bases[k]


def local_bases(partition: SurfacePartition, node_points: NDArray[np.float64], r: int, *,
                snapshots: NDArray[np.float64] | None = None, snapshot_points: NDArray[np.float64] | None = None,
                responses: NDArray[np.float64] | None = None, response_points: NDArray[np.float64] | None = None,
                margin_m: float = 0.0, constrained: NDArray[np.bool_] | None = None,
                randomized: bool = False) -> LocalBases:
    """Per region, :func:`pod_columns` of the training ``snapshots`` ``(m, 3n)`` whose push point
    (``snapshot_points`` ``(m, 3)``) lies in or within ``margin_m`` of the region, and of the static
    ``responses`` ``(3n, k)`` whose load point (``response_points`` ``(k, 3)``) does, truncated to
    ``r`` modes (``randomized``: see :func:`pod_columns`).

    Raises:
        viscera.ParameterError: a region with no snapshot and no response (raise ``margin_m``).
    """
    bases, ns, nr = [], [], []
    for k in range(partition.n_regions):
        cols = []
        n_s = n_r = 0
        if snapshots is not None:
            sel = partition.near(k, snapshot_points, node_points, margin_m)
            cols.append(np.asarray(snapshots)[sel].T)
            n_s = int(sel.sum())
        if responses is not None:
            sel = partition.near(k, response_points, node_points, margin_m)
            cols.append(np.asarray(responses)[:, sel])
            n_r = int(sel.sum())
        A = np.hstack(cols) if cols else np.zeros((node_points.size, 0))
        if A.shape[1] == 0:
            raise vc.ParameterError(f"region {k} has no snapshot and no static response within "
                                    f"{margin_m * 1e3:.3g} mm; raise the margin or use fewer regions")
        V, _ = pod_columns(A, r, constrained=constrained, randomized=randomized)
        bases.append(V)
        ns.append(n_s)
        nr.append(n_r)
    return LocalBases(partition, bases, ns, nr)


def patch_basis(point: NDArray[np.float64], m_nodes: int, node_points: NDArray[np.float64],
                surface_nodes: NDArray[np.int64], responses: NDArray[np.float64],
                derivatives: NDArray[np.float64] | None = None, global_modes: NDArray[np.float64] | None = None,
                constrained: NDArray[np.bool_] | None = None) -> NDArray[np.float64]:
    """The node-patch basis at ``point`` [m] (module docstring): the ``m_nodes`` surface nodes
    nearest to it; ``responses`` ``(3n, 3 k)`` holds three responses per node of ``surface_nodes``
    (``k`` nodes, in that order: normal and two tangential, :meth:`StaticResponses.footprint_responses`
    with ``tangential=True``), ``derivatives`` ``(3n, k)`` one static derivative per node; the
    unit-normalised columns, after the ``global_modes`` ``(3n, q)``, are orthonormalised by QR
    (``r = q + 3 m (+ m)``). ``constrained`` dofs are zero."""
    x = np.asarray(node_points, dtype=np.float64)
    surf = np.asarray(surface_nodes, dtype=np.int64)
    near = np.argsort(np.linalg.norm(x[surf] - np.asarray(point, dtype=np.float64), axis=1))[:int(m_nodes)]
    cols = [responses[:, 3 * j + i] for j in near for i in range(3)]
    if derivatives is not None:
        cols += [derivatives[:, j] for j in near]
    A = np.column_stack(cols)
    A = A / np.linalg.norm(A, axis=0)
    if global_modes is not None and global_modes.shape[1]:
        A = np.hstack([np.asarray(global_modes, dtype=np.float64), A])
    if constrained is not None:
        A[np.asarray(constrained, dtype=bool).reshape(-1)] = 0.0
    V, _ = np.linalg.qr(A)
    return np.ascontiguousarray(V)
