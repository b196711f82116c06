"""Tetrahedral mesh quality: element measures, checks with their fixes, and a readable report.

Measures (per tetrahedron):

* signed volume ``V = det[x1 - x0, x2 - x0, x3 - x0] / 6`` (positive = positively oriented);
* the six dihedral angles, from the outward face normals n_i, n_j: ``theta_ij = pi - acos(n_i . n_j)``;
  a regular tetrahedron has 70.53 deg everywhere;
* the radius ratio ``rho = 3 r / R`` (inradius r = 3 V / sum of face areas, circumradius R), 1 for
  the regular tetrahedron and 0 for a flat one (Shewchuk, "What is a good linear finite element?",
  2002, where small dihedral angles are shown to spoil the stiffness conditioning).

Checks (:func:`check_mesh`) and their severities:

========================  ========  ======================================================  ===================
kind                      severity  meaning                                                 repair
========================  ========  ======================================================  ===================
``bad-index``             error     a tetrahedron refers to a missing node                  (re-export)
``non-finite``            error     a coordinate is NaN or infinite                         (re-export)
``repeated-node``         error     a tetrahedron lists a node twice                        (remesh)
``degenerate``            error     ``|V| < 1e-8 h_max^3`` (the engine's own test)          (remesh)
``inverted``              error     ``V < 0``                                               ``reorient``
``unreferenced-nodes``    error     nodes in no tetrahedron (singular stiffness)            ``drop-unreferenced``
``disconnected``          error     several pieces sharing no node (rigid-body modes)       ``keep-largest``
``non-manifold``          error     boundary edges in more than two boundary triangles      (remesh)
``self-intersecting``     error     boundary triangles crossing each other (overlaps)       (remesh)
``sliver``                warning   min dihedral angle below ``sliver_deg`` (default 5 deg) (remesh finer)
========================  ========  ======================================================  ===================
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from viscera.exceptions import MeshCheckError
from viscera.meshing.data import MeshData
from viscera.units import length_scale

__all__ = [
    "Problem",
    "QualityReport",
    "MeshCheckError",
    "check_mesh",
    "quality_report",
    "tet_volumes",
    "dihedral_angles",
    "radius_ratios",
    "SLIVER_DEG",
    "DEGENERATE_TOL",
    "REPAIRS",
]

#: default sliver threshold [deg] on the smallest dihedral angle (a warning, not an error): below
#: about 5 deg the element stiffness condition number grows like 1/theta_min^2 (Shewchuk 2002)
SLIVER_DEG: float = 5.0
#: relative volume under which a tetrahedron is degenerate, |V| < tol * h_max^3 (as in the engine,
#: crates/viscera-core/src/mesh/tet_mesh.rs; a regular tetrahedron has V / h^3 = 0.118)
DEGENERATE_TOL: float = 1e-8
#: the repair option names, as in ``read_mesh(repair=...)`` and the ``--reorient`` etc. CLI flags
REPAIRS: tuple[str, ...] = ("reorient", "drop-unreferenced", "keep-largest")
#: how many element/node indices a problem quotes
MAX_ITEMS: int = 20


@dataclass(frozen=True)
class Problem:
    """One kind of defect found in a mesh or a surface.

    ``kind`` names it (see the module table), ``count`` how many elements/nodes/edges/pieces are
    affected, ``items`` the first indices (at most 20), ``message`` what is wrong and how to fix
    it, ``repair`` the repair option that fixes it (or None) and ``severity`` ``"error"`` (the
    mesh cannot be used as is) or ``"warning"`` (usable, but results may suffer).
    """

    kind: str
    count: int
    items: list[int]
    message: str
    repair: str | None = None
    severity: str = "error"

    def __str__(self) -> str:
        return f"{self.severity}: {self.kind} ({self.count}): {self.message}"


def tet_volumes(points: NDArray[np.float64], tets: NDArray[np.int64]) -> NDArray[np.float64]:
    """Signed volumes ``det[x1 - x0, x2 - x0, x3 - x0] / 6`` [m^3] of all tetrahedra."""
    p = np.asarray(points, dtype=np.float64)[np.asarray(tets, dtype=np.int64)]
    d = p[:, 1:] - p[:, :1]
    return np.einsum("ij,ij->i", d[:, 0], np.cross(d[:, 1], d[:, 2])) / 6.0


def _face_normals(p: NDArray[np.float64]) -> list[NDArray[np.float64]]:
    """Unit normals of the faces opposite each vertex, pointing away from it (``p``: (m, 4, 3))."""
    normals = []
    for k in range(4):
        a, b, c = (i for i in range(4) if i != k)
        n = np.cross(p[:, b] - p[:, a], p[:, c] - p[:, a])
        n *= np.sign(np.einsum("ij,ij->i", n, p[:, a] - p[:, k]))[:, None]
        ln = np.linalg.norm(n, axis=1)
        normals.append(n / np.where(ln > 0, ln, 1.0)[:, None])
    return normals


def dihedral_angles(points: NDArray[np.float64], tets: NDArray[np.int64]) -> NDArray[np.float64]:
    """The six dihedral angles [deg] of every tetrahedron, ``(m, 6)``; independent of orientation.

    The angle along the edge shared by the faces opposite vertices i and j is
    ``180 - acos(n_i . n_j)`` with outward unit normals n.
    """
    p = np.asarray(points, dtype=np.float64)[np.asarray(tets, dtype=np.int64)]
    n = _face_normals(p)
    cols = [180.0 - np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", n[i], n[j]), -1.0, 1.0)))
            for i, j in itertools.combinations(range(4), 2)]
    return np.stack(cols, axis=1) if len(p) else np.zeros((0, 6))


def radius_ratios(points: NDArray[np.float64], tets: NDArray[np.int64]) -> NDArray[np.float64]:
    """Radius ratio ``3 r / R`` of every tetrahedron (1 regular, 0 flat).

    ``r = 3 |V| / A`` (A the total face area); ``R = |a|^2 (b x c) + |b|^2 (c x a) + |c|^2 (a x b)|
    / (12 |V|)`` with a, b, c the edge vectors from vertex 0 (circumcentre formula).
    """
    p = np.asarray(points, dtype=np.float64)[np.asarray(tets, dtype=np.int64)]
    a, b, c = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
    vol6 = np.abs(np.einsum("ij,ij->i", a, np.cross(b, c)))
    area = sum(0.5 * np.linalg.norm(np.cross(p[:, j] - p[:, i], p[:, k] - p[:, i]), axis=1)
               for i, j, k in ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)))
    num = (np.sum(a * a, 1)[:, None] * np.cross(b, c) + np.sum(b * b, 1)[:, None] * np.cross(c, a)
           + np.sum(c * c, 1)[:, None] * np.cross(a, b))
    with np.errstate(divide="ignore", invalid="ignore"):
        r_in = 0.5 * vol6 / area  # 3 V / A with V = vol6 / 6
        r_circ = np.linalg.norm(num, axis=1) / (2.0 * vol6)
        rho = np.where(vol6 > 0, 3.0 * r_in / r_circ, 0.0)
    return rho


def _longest_edges(points: NDArray[np.float64], tets: NDArray[np.int64]) -> NDArray[np.float64]:
    p = points[tets]
    return np.max([np.linalg.norm(p[:, i] - p[:, j], axis=1) for i, j in itertools.combinations(range(4), 2)],
                  axis=0)


def _node_components(n_nodes: int, tets: NDArray[np.int64]) -> tuple[int, NDArray[np.int64]]:
    """Pieces of the mesh (tetrahedra linked through shared nodes): (count, label per tetrahedron).

    Components of the bipartite tetrahedron <-> node graph; unreferenced nodes do not count.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    m = len(tets)
    rows = np.repeat(np.arange(m), 4)
    g = coo_matrix((np.ones(4 * m), (rows, m + tets.ravel())), shape=(m + n_nodes, m + n_nodes))
    _, labels = connected_components(g, directed=False)
    _, lab = np.unique(labels[:m], return_inverse=True)
    return (int(lab.max()) + 1 if m else 0), lab.astype(np.int64)


def check_mesh(mesh: MeshData, *, sliver_deg: float = SLIVER_DEG) -> list[Problem]:
    """All problems of a tetrahedral mesh, errors first, each naming its fix (see the module table).

    ``sliver_deg`` [deg] is the smallest dihedral angle below which a tetrahedron is reported as a
    sliver (a warning). Nothing is changed; use :func:`viscera.meshing.repair_mesh` with the
    ``repair`` names of the problems to fix what can be fixed soundly.
    """
    if not 0.0 < sliver_deg < 70.5:
        raise ValueError(f"sliver_deg = {sliver_deg} must be in (0, 70.5) deg (70.53 deg is the regular tetrahedron)")
    x, t = mesh.points, mesh.tets
    n = mesh.n_nodes
    if mesh.n_tets == 0:
        return [Problem("no-cells", 0, [], "the mesh has no tetrahedra; a solid needs at least one "
                        "(import a closed triangle surface to have it tetrahedralised)", None)]
    bad = np.flatnonzero((t < 0).any(axis=1) | (t >= n).any(axis=1))
    if len(bad):
        return [Problem("bad-index", len(bad), bad[:MAX_ITEMS].tolist(),
                        f"{len(bad)} tetrahedra refer to nodes outside 0..{n - 1} (indices are 0-based); the "
                        "file is corrupt or 1-based: re-export it", None)]
    nonfinite = np.flatnonzero(~np.isfinite(x).all(axis=1))
    if len(nonfinite):
        return [Problem("non-finite", len(nonfinite), nonfinite[:MAX_ITEMS].tolist(),
                        f"{len(nonfinite)} node(s) have NaN or infinite coordinates; re-export the mesh", None)]
    problems: list[Problem] = []
    s = np.sort(t, axis=1)
    repeated = np.flatnonzero((s[:, 1:] == s[:, :-1]).any(axis=1))
    if len(repeated):
        problems.append(Problem("repeated-node", len(repeated), repeated[:MAX_ITEMS].tolist(),
                                f"{len(repeated)} tetrahedra list the same node twice (collapsed elements); "
                                "remove them or remesh", None))
    vol = tet_volumes(x, t)
    h = _longest_edges(x, t)
    degenerate = np.abs(vol) < DEGENERATE_TOL * h**3
    degenerate[repeated] = False
    inverted = (vol < 0) & ~degenerate
    if degenerate.any():
        idx = np.flatnonzero(degenerate)
        problems.append(Problem("degenerate", len(idx), idx[:MAX_ITEMS].tolist(),
                                f"{len(idx)} tetrahedra are flat (|V| < {DEGENERATE_TOL:g} h_max^3: four nearly "
                                "coplanar nodes); they cannot be repaired soundly: remesh (e.g. import the "
                                "boundary surface and let it be tetrahedralised)", None))
    if inverted.any():
        idx = np.flatnonzero(inverted)
        what = "all" if inverted.sum() == len(t) else f"{len(idx)} of {len(t)}"
        problems.append(Problem("inverted", len(idx), idx[:MAX_ITEMS].tolist(),
                                f"{what} tetrahedra have negative volume (node order flipped); use the repair "
                                "'reorient' (--reorient), which swaps two nodes of each", "reorient"))
    used = np.zeros(n, dtype=bool)
    used[t.ravel()] = True
    if not used.all():
        idx = np.flatnonzero(~used)
        problems.append(Problem("unreferenced-nodes", len(idx), idx[:MAX_ITEMS].tolist(),
                                f"{len(idx)} node(s) belong to no tetrahedron (they would make the stiffness "
                                "singular); use the repair 'drop-unreferenced' (--drop-unreferenced), which "
                                "removes them and renumbers", "drop-unreferenced"))
    n_comp, lab = _node_components(n, t)
    if n_comp > 1:
        piece_vol = np.bincount(lab, weights=np.abs(vol))
        order = np.argsort(-piece_vol)
        problems.append(Problem("disconnected", n_comp, order[:MAX_ITEMS].tolist(),
                                f"the mesh has {n_comp} separate pieces (volumes "
                                f"{', '.join(f'{1e6 * v:.4g}' for v in piece_vol[order][:5])} cm^3); each free piece "
                                "is a rigid-body mode; use the repair 'keep-largest' (--keep-largest)",
                                "keep-largest"))
    if not degenerate.any() and not len(repeated):
        from viscera.meshing.surface import _edges, boundary_triangles, self_intersections

        tri = boundary_triangles(mesh)
        _, _, count = _edges(tri)
        nm_e = np.flatnonzero(count > 2)
        if len(nm_e):
            problems.append(Problem("non-manifold", len(nm_e), nm_e[:MAX_ITEMS].tolist(),
                                    f"{len(nm_e)} boundary edge(s) are shared by more than two boundary triangles "
                                    "(parts of the mesh touch along an edge only, a hinge); remesh", None))
        hits = self_intersections(x, tri)
        if len(hits):
            problems.append(Problem("self-intersecting", len(hits), np.unique(hits)[:MAX_ITEMS].tolist(),
                                    f"{len(hits)} pair(s) of boundary triangles cross each other (overlapping "
                                    "parts of the mesh); remesh from a clean surface", None))
    ok = ~degenerate
    ok[repeated] = False
    if ok.any():
        theta = dihedral_angles(x, t[ok]).min(axis=1)
        slivers = np.flatnonzero(ok)[theta < sliver_deg]
        if len(slivers):
            problems.append(Problem("sliver", len(slivers), slivers[np.argsort(theta[theta < sliver_deg])]
                                    [:MAX_ITEMS].tolist(),
                                    f"{len(slivers)} tetrahedra have a dihedral angle below {sliver_deg:g} deg "
                                    f"(smallest {theta.min():.3g} deg); usable, but they degrade conditioning "
                                    "and accuracy; remesh with a smaller size if results look noisy",
                                    None, "warning"))
    return sorted(problems, key=lambda p: p.severity != "error")


@dataclass
class QualityReport:
    """Size and quality figures of a tetrahedral mesh (SI inside; :meth:`format` converts).

    ``radius_ratio_percentiles`` maps percentile (0, 1, 5, 50, 95, 100) to the radius ratio;
    ``radius_ratio_histogram`` is ``(edges, counts)`` over [0, 1] in 10 bins; ``worst`` lists the
    worst elements by smallest dihedral angle as dicts (element, min/max dihedral [deg], radius
    ratio, volume [m^3]); ``problems`` is :func:`check_mesh`'s list.
    """

    n_nodes: int
    n_tets: int
    n_boundary_triangles: int
    n_boundary_nodes: int
    volume_m3: float
    bbox_min_m: list[float]
    bbox_max_m: list[float]
    edge_min_m: float
    edge_mean_m: float
    edge_max_m: float
    min_dihedral_deg: float
    max_dihedral_deg: float
    radius_ratio_percentiles: dict[int, float]
    radius_ratio_histogram: tuple[list[float], list[int]]
    worst: list[dict[str, float]]
    problems: list[Problem] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """True when no problem is an error (warnings allowed)."""
        return not any(p.severity == "error" for p in self.problems)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (SI units, problems as dicts)."""
        d = asdict(self)
        d["radius_ratio_percentiles"] = {str(k): v for k, v in self.radius_ratio_percentiles.items()}
        d["ok"] = self.ok
        return d

    def format(self, units: str = "mm") -> str:
        """A readable text table, lengths in ``units`` (mm, cm or m), volume in cm^3 and litres."""
        s = length_scale(units)
        lo = ", ".join(f"{v / s:.4g}" for v in self.bbox_min_m)
        hi = ", ".join(f"{v / s:.4g}" for v in self.bbox_max_m)
        ext = ", ".join(f"{(b - a) / s:.4g}" for a, b in zip(self.bbox_min_m, self.bbox_max_m))
        pct = "  ".join(f"p{k}={v:.3f}" for k, v in self.radius_ratio_percentiles.items())
        edges, counts = self.radius_ratio_histogram
        rows = [
            f"nodes                 {self.n_nodes}  ({self.n_boundary_nodes} on the surface)",
            f"tetrahedra            {self.n_tets}  ({self.n_boundary_triangles} boundary triangles)",
            f"volume                {self.volume_m3 * 1e6:.6g} cm^3  ({self.volume_m3 * 1e3:.4g} L)",
            f"bounding box [{units}]    min ({lo})  max ({hi})  size ({ext})",
            f"edge length [{units}]     min {self.edge_min_m / s:.4g}  mean {self.edge_mean_m / s:.4g}  "
            f"max {self.edge_max_m / s:.4g}",
            f"dihedral angle [deg]  min {self.min_dihedral_deg:.3f}  max {self.max_dihedral_deg:.3f}",
            f"radius ratio 3r/R     {pct}",
            "radius ratio histogram",
        ]
        top = max(counts) if counts and max(counts) > 0 else 1
        for k, c in enumerate(counts):
            rows.append(f"  [{edges[k]:.1f}, {edges[k + 1]:.1f})  {c:8d}  {'#' * int(round(40 * c / top))}")
        if self.worst:
            rows.append("worst elements (by smallest dihedral angle)")
            rows.append("  element   min dih [deg]  max dih [deg]  radius ratio  volume [" + units + "^3]")
            for w in self.worst:
                rows.append(f"  {int(w['element']):7d}   {w['min_dihedral_deg']:13.3f}  {w['max_dihedral_deg']:13.3f}"
                            f"  {w['radius_ratio']:12.4f}  {w['volume_m3'] / s**3:.4g}")
        if self.problems:
            rows.append("problems")
            rows.extend(f"  {p}" + (f" [repair: {p.repair}]" if p.repair else "") for p in self.problems)
        else:
            rows.append("problems              none")
        return "\n".join(rows)


def quality_report(mesh: MeshData, *, sliver_deg: float = SLIVER_DEG, n_worst: int = 10) -> QualityReport:
    """Counts, volume, edge lengths, dihedral angles, radius-ratio distribution, the ``n_worst``
    worst elements and the problems (:func:`check_mesh`) of a mesh.

    Raises :class:`MeshCheckError` only when the mesh cannot even be measured (bad indices or
    non-finite coordinates); all other defects are listed in ``problems``.
    """
    problems = check_mesh(mesh, sliver_deg=sliver_deg)
    fatal = [p for p in problems if p.kind in ("no-cells", "bad-index", "non-finite")]
    if fatal:
        raise MeshCheckError(fatal)
    from viscera.meshing.surface import boundary_triangles

    x, t = mesh.points, mesh.tets
    vol = tet_volumes(x, t)
    ang = dihedral_angles(x, t)
    rho = radius_ratios(x, t)
    p = x[t]
    el = np.stack([np.linalg.norm(p[:, i] - p[:, j], axis=1) for i, j in itertools.combinations(range(4), 2)])
    tri = boundary_triangles(mesh)
    mins = ang.min(axis=1)
    worst_idx = np.argsort(mins, kind="stable")[:n_worst]
    hist, edges = np.histogram(rho, bins=10, range=(0.0, 1.0))
    return QualityReport(
        n_nodes=mesh.n_nodes,
        n_tets=mesh.n_tets,
        n_boundary_triangles=len(tri),
        n_boundary_nodes=len(np.unique(tri)),
        volume_m3=float(np.abs(vol).sum()),
        bbox_min_m=x.min(axis=0).tolist(),
        bbox_max_m=x.max(axis=0).tolist(),
        edge_min_m=float(el.min()),
        edge_mean_m=float(el.mean()),
        edge_max_m=float(el.max()),
        min_dihedral_deg=float(ang.min()),
        max_dihedral_deg=float(ang.max()),
        radius_ratio_percentiles={q: float(np.percentile(rho, q)) for q in (0, 1, 5, 50, 95, 100)},
        radius_ratio_histogram=(edges.tolist(), hist.tolist()),
        worst=[{"element": int(e), "min_dihedral_deg": float(mins[e]), "max_dihedral_deg": float(ang[e].max()),
                "radius_ratio": float(rho[e]), "volume_m3": float(vol[e])} for e in worst_idx],
        problems=problems,
    )
