"""Load-case design for training: where, in which direction and how hard to push the organ.

Each :class:`LoadCase` is one force on one free surface node. The cases fill the space of
(node, direction, magnitude) evenly by a scrambled Sobol sequence (``scipy.stats.qmc``) in four
dimensions:

* ``u0`` picks the node among the candidates sorted along the organ's long axis, so the Sobol
  stratification spreads the cases from one end to the other;
* ``u1, u2`` pick the direction uniformly (by solid angle) in the cone of half-angle
  ``max_angle_deg`` about the node's inward surface normal: ``cos(theta) = 1 - u1 (1 - cos(alpha))``,
  ``phi = 2 pi u2``; a probe pushes into the organ, never pulls it;
* ``u3`` picks the magnitude uniformly in ``magnitude_n`` [N].

The same seed gives the same cases (with the same scipy); the store records the cases themselves,
so a store never depends on regenerating them.

Two options bring the training loads closer to what an interactive probe applies:

* a **region of interest** (:func:`region_nodes`): the candidate nodes are the free surface nodes
  inside a ``viscera.regions.select`` table (lengths in mm; a sphere's ``centre`` may be ``"top"``,
  the top surface node), so that a few cases span the responses of the place that is pushed;
* **probe loads** (``probe_radius_m > 0``, :func:`probe_patch`): each case's force is spread over
  the free surface nodes within that radius of the case's node, weighted by their lumped surface
  area times ``1 - (d / R)^2`` (the indentation profile of a sphere of radius ``R``), instead of one
  node: smoother, mesh-independent, like the viewer's penalty probe. ``LoadCase.patch`` holds the
  nodes and weights; an empty patch is the single-node load.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

import viscera as vc

if TYPE_CHECKING:
    from viscera.rom.problem import OrganProblem

__all__ = ["LoadCase", "design_cases", "vertex_normals", "region_nodes", "probe_patch"]


@dataclass(frozen=True)
class LoadCase:
    """One training load: the force ``magnitude_n * direction`` [N] on ``node``, ramped from 0 at
    load factor 0 to full at load factor 1.

    Attributes:
        index: the case number in its design (0-based; a store's key).
        node: the loaded node.
        direction: unit vector of the force.
        magnitude_n: force magnitude [N].
        patch: ``((node, weight), ...)`` with weights summing to 1: the force is spread over these
            nodes (a probe load, :func:`probe_patch`); empty (default) for the single-node load.
    """

    index: int
    node: int
    direction: tuple[float, float, float]
    magnitude_n: float
    patch: tuple[tuple[int, float], ...] = ()

    @property
    def force_n(self) -> NDArray[np.float64]:
        """The force vector ``(3,)`` [N] at full load."""
        return self.magnitude_n * np.asarray(self.direction, dtype=np.float64)

    def load(self) -> vc.Load:
        """The engine's load: this force on this node, ramped linearly over t in [0, 1] (the
        quasi-static time is the load factor). A probe case (non-empty ``patch``) needs several
        loads: use :meth:`loads`."""
        if self.patch:
            raise vc.ParameterError(f"case {self.index} spreads its force over {len(self.patch)} nodes; "
                                    "use LoadCase.loads() (one engine load per node)")
        return vc.Load.nodal_force([self.node], self.force_n, vc.TimeFunction.ramp(0.0, 1.0))

    def loads(self) -> list[vc.Load]:
        """The engine's loads of this case (one per loaded node), ramped over t in [0, 1]."""
        if not self.patch:
            return [self.load()]
        ramp = vc.TimeFunction.ramp(0.0, 1.0)
        return [vc.Load.nodal_force([a], w * self.force_n, ramp) for a, w in self.patch]

    def force_vector(self, n_nodes: int) -> NDArray[np.float64]:
        """The external force over all dofs ``(3 n_nodes,)`` [N] at full load (dof 3a + i)."""
        f = np.zeros(3 * n_nodes)
        for a, w in (self.patch or ((self.node, 1.0),)):
            f[3 * a: 3 * a + 3] += w * self.force_n
        return f

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types (``patch`` only when the force is spread)."""
        d: dict[str, Any] = {"index": self.index, "node": self.node, "direction": list(self.direction),
                             "magnitude_n": self.magnitude_n}
        if self.patch:
            d["patch"] = [[int(a), float(w)] for a, w in self.patch]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LoadCase:
        """Inverse of :meth:`to_dict`."""
        patch = tuple((int(a), float(w)) for a, w in d.get("patch") or ())
        return cls(int(d["index"]), int(d["node"]), tuple(float(x) for x in d["direction"]),  # type: ignore[arg-type]
                   float(d["magnitude_n"]), patch)


def vertex_normals(points: NDArray[np.float64], faces: NDArray[np.int64]) -> NDArray[np.float64]:
    """Outward unit normals ``(n, 3)`` at the nodes of outward-oriented boundary triangles: the
    area-weighted mean of the adjacent face normals; zero rows at nodes not on the boundary."""
    x = np.asarray(points, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    # cross product = 2 x area x unit normal: summing it weights each face by its area
    fn = np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]])
    n = np.zeros_like(x)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    norm = np.linalg.norm(n, axis=1)
    on = norm > 0
    n[on] /= norm[on, None]
    return n


def design_cases(
    problem: OrganProblem,
    n_cases: int,
    *,
    magnitude_n: tuple[float, float] = (0.2, 1.0),
    max_angle_deg: float = 45.0,
    nodes: Sequence[int] | NDArray[np.integer] | None = None,
    seed: int = 0,
    probe_radius_m: float = 0.0,
) -> list[LoadCase]:
    """``n_cases`` load cases over the free surface of ``problem`` (see the module docstring).

    Args:
        problem: the organ; its boundary gives the nodes and normals.
        n_cases: number of cases (>= 1). The Sobol points are the first ``n_cases`` of a
            sequence of ``2^ceil(log2 n_cases)``, so a power of two has the best balance.
        magnitude_n: (min, max) force magnitude [N], 0 < min <= max.
        max_angle_deg: half-angle [deg] of the cone about the inward normal, in [0, 90].
        nodes: candidate nodes (default: ``problem.surface_nodes()``); must be free boundary nodes.
        seed: seed of the Sobol scrambling.
        probe_radius_m: 0 (default) for single-node loads; a radius [m] to spread each force over
            the free surface nodes within it (:func:`probe_patch`).
    """
    from scipy.stats import qmc

    if int(n_cases) != n_cases or n_cases < 1:
        raise vc.ParameterError(f"n_cases = {n_cases} must be a positive integer")
    lo, hi = (float(magnitude_n[0]), float(magnitude_n[1]))
    if not (0.0 < lo <= hi and math.isfinite(hi)):
        raise vc.ParameterError(f"magnitude range {magnitude_n} N must satisfy 0 < min <= max")
    if not 0.0 <= max_angle_deg <= 90.0:
        raise vc.ParameterError(f"max_angle_deg = {max_angle_deg} must lie in [0, 90] degrees")
    if not (probe_radius_m >= 0.0 and math.isfinite(probe_radius_m)):
        raise vc.ParameterError(f"probe_radius_m = {probe_radius_m} must be 0 (single node) or a positive radius [m]")

    points = problem.mesh.points
    normals = -vertex_normals(points, problem.boundary_faces())  # inward
    free_surface = problem.surface_nodes()
    if nodes is None:
        candidates = free_surface
    else:
        candidates = np.unique(np.asarray(nodes, dtype=np.int64).ravel())
        bad = np.setdiff1d(candidates, free_surface)
        if candidates.size == 0 or bad.size:
            raise vc.BoundaryConditionError(
                f"candidate nodes must be free surface nodes of the problem; {bad.size} are not "
                f"(e.g. {bad[:5].tolist()}): use problem.surface_nodes() or a subset of it"
            )
    if candidates.size == 0:
        raise vc.BoundaryConditionError("the problem has no free surface node to load")

    from viscera.regions import principal_axis

    s = points[candidates] @ principal_axis(points)
    candidates = candidates[np.lexsort((candidates, s))]  # along the long axis; ties by index

    m = max(0, math.ceil(math.log2(n_cases)))
    u = qmc.Sobol(d=4, scramble=True, rng=np.random.default_rng(seed)).random_base2(m)[:n_cases]

    cos_alpha = math.cos(math.radians(max_angle_deg))
    cases = []
    for i, (u0, u1, u2, u3) in enumerate(u):
        node = int(candidates[min(int(u0 * candidates.size), candidates.size - 1)])
        axis = normals[node]
        e1, e2 = _frame(axis)
        cos_t = 1.0 - u1 * (1.0 - cos_alpha)
        sin_t = math.sqrt(max(0.0, 1.0 - cos_t * cos_t))
        phi = 2.0 * math.pi * u2
        d = cos_t * axis + sin_t * (math.cos(phi) * e1 + math.sin(phi) * e2)
        d /= np.linalg.norm(d)
        patch = probe_patch(problem, node, probe_radius_m) if probe_radius_m > 0 else ()
        cases.append(LoadCase(i, node, (float(d[0]), float(d[1]), float(d[2])), float(lo + u3 * (hi - lo)), patch))
    return cases


def nodal_areas(points: NDArray[np.float64], faces: NDArray[np.int64]) -> NDArray[np.float64]:
    """Lumped surface area ``(n,)`` [m^2] of every node: a third of each adjacent triangle's."""
    x = np.asarray(points, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    area = 0.5 * np.linalg.norm(np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]]), axis=1)
    out = np.zeros(x.shape[0])
    for k in range(3):
        np.add.at(out, f[:, k], area / 3.0)
    return out


def probe_patch(problem: OrganProblem, node: int, radius_m: float) -> tuple[tuple[int, float], ...]:
    """How a probe of radius ``radius_m`` [m] centred on the surface node ``node`` spreads a force:
    ``((node, weight), ...)`` over the free surface nodes within the radius, weights
    ``A_a (1 - (d_a / R)^2)`` normalised to sum 1 (``A_a`` the lumped surface area, ``d_a`` the
    distance to ``node``). ``node`` itself always carries weight, so a radius below the mesh
    spacing gives the single-node load."""
    if not radius_m > 0:
        raise vc.ParameterError(f"probe radius {radius_m} m must be positive")
    x = problem.mesh.points
    surf = problem.surface_nodes()
    d = np.linalg.norm(x[surf] - x[int(node)], axis=1)
    inside = d < radius_m
    nodes, d = surf[inside], d[inside]
    if int(node) not in nodes.tolist():
        raise vc.BoundaryConditionError(f"probe node {node} is not a free surface node of the problem")
    w = nodal_areas(x, problem.boundary_faces())[nodes] * (1.0 - (d / radius_m) ** 2)
    w /= w.sum()
    order = np.argsort(nodes)
    return tuple((int(a), float(v)) for a, v in zip(nodes[order], w[order]))


def region_nodes(problem: OrganProblem, spec: Any, units: str = "mm") -> tuple[NDArray[np.int64], dict[str, Any]]:
    """The free surface nodes of a region table, and the table as resolved (for provenance).

    ``spec`` is a ``viscera.regions.select`` table in ``units`` (e.g. ``{"sphere": {"centre":
    [x, y, z], "radius": 30}}``), or ``None`` for the whole free surface. Here a sphere's
    ``centre`` may also be ``"top"`` (``viscera.regions.top_surface_node``) or a node index
    ``{"node": i}``; the resolved table has the coordinates. Nodes outside the free surface
    (interior, fixed) are dropped.

    Returns:
        ``(nodes, resolved)``: sorted node indices (at least one, else ``BoundaryConditionError``)
        and ``{"spec": the table as given, "select": the table given to regions.select,
        "units": units, "centre_node": the centre node or None}``.
    """
    from viscera import regions
    from viscera.units import length_scale

    free_surface = problem.surface_nodes()
    if spec is None:
        return free_surface, {"spec": None, "select": {"surface": True}, "units": units, "centre_node": None}
    if not isinstance(spec, dict):
        raise vc.ParameterError(f"a region must be a table such as {{'sphere': {{'centre': 'top', 'radius': 30}}}} "
                                f"(lengths in {units}), got {spec!r}")
    sel = {k: (dict(v) if isinstance(v, dict) else v) for k, v in spec.items()}
    centre_node = None
    sphere = sel.get("sphere")
    if isinstance(sphere, dict):
        c = sphere.get("centre")
        if c == "top":
            centre_node = regions.top_surface_node(problem.mesh)
        elif isinstance(c, dict) and set(c) == {"node"}:
            centre_node = int(c["node"])
        if centre_node is not None:
            sphere["centre"] = [float(v) for v in problem.mesh.points[centre_node] / length_scale(units)]
    try:
        nodes = regions.select(problem.mesh, sel, units=units)
    except ValueError as e:
        raise vc.ParameterError(str(e)) from None
    nodes = np.intersect1d(nodes, free_surface)
    if nodes.size == 0:
        raise vc.BoundaryConditionError(f"region {spec!r} holds no free surface node: enlarge it or move it "
                                        "away from the fixed ends")
    return nodes.astype(np.int64), {"spec": spec, "select": sel, "units": units, "centre_node": centre_node}


def _frame(n: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Two unit vectors completing the unit vector ``n`` to a right-handed orthonormal frame."""
    helper = np.zeros(3)
    helper[int(np.argmin(np.abs(n)))] = 1.0  # the axis least aligned with n: well conditioned
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)
