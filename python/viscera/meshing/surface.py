"""Closed triangle surfaces: the boundary of a tetrahedral mesh, and checks of imported surfaces.

A surface that is to be filled with tetrahedra must bound a solid: every edge shared by exactly two
triangles (closed, edge-manifold), consistently oriented, free of self-intersections, and in one
piece. :func:`check_surface` reports each violation as a :class:`~viscera.meshing.quality.Problem`
naming its fix; nothing is changed silently.

Self-intersections are found with real triangle-triangle tests (an edge of one triangle crossing
the other, with orientation predicates, Shewchuk-style but in floating point with a relative
tolerance) after a uniform-grid culling of bounding boxes, which keeps ~50k triangles in about a
second.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from viscera.meshing.data import MeshData
from viscera.meshing.quality import MAX_ITEMS, Problem

__all__ = [
    "boundary_triangles",
    "check_surface",
    "surface_components",
    "orient_surface",
    "enclosed_volume",
    "self_intersections",
]

#: faces of a tetrahedron (a, b, c, d), each listed so that its normal points away from the
#: opposite node when det[b-a, c-a, d-a] > 0
_TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)


def _mesh_arrays(mesh) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """``(points, tets)`` of a :class:`MeshData` or an engine ``viscera.Mesh``."""
    return np.asarray(mesh.points, dtype=np.float64), np.asarray(mesh.tets, dtype=np.int64)


def boundary_triangles(mesh) -> NDArray[np.int64]:
    """Triangles on the boundary of a tetrahedral mesh, ``(k, 3)`` int64, outward oriented.

    A face is on the boundary when it belongs to exactly one tetrahedron. Its node order follows
    that tetrahedron, flipped for negatively oriented ones, so the normal
    ``(x1 - x0) x (x2 - x0)`` points out of the solid. Accepts a :class:`MeshData` or a
    ``viscera.Mesh``; the result is sorted by (tetrahedron, local face) so it is deterministic.
    """
    x, t = _mesh_arrays(mesh)
    if len(t) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    faces = t[:, _TET_FACES]  # (m, 4, 3)
    d = x[t[:, 1:]] - x[t[:, :1]]
    negative = np.einsum("ij,ij->i", d[:, 0], np.cross(d[:, 1], d[:, 2])) < 0
    faces[negative] = faces[negative][:, :, [0, 2, 1]]
    faces = faces.reshape(-1, 3)
    key = np.sort(faces, axis=1)
    _, inv, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return faces[count[inv.ravel()] == 1]


def _edges(triangles: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Unique undirected edges ``(E, 2)``, each half-edge's edge index ``(3F,)`` (order: edge
    01, 12, 20 of every triangle) and how many triangles use each edge."""
    half = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    half = half.reshape(3, -1, 2).transpose(1, 0, 2).reshape(-1, 2)  # triangle-major
    edges, inv, count = np.unique(np.sort(half, axis=1), axis=0, return_inverse=True, return_counts=True)
    return edges, inv.ravel(), count


def surface_components(n_vertices: int, triangles: ArrayLike) -> tuple[int, NDArray[np.int64]]:
    """Connected pieces of a triangle surface (triangles sharing an edge or a vertex):
    ``(count, label per triangle)``."""
    tri = np.asarray(triangles, dtype=np.int64)
    if len(tri) == 0:
        return 0, np.zeros(0, dtype=np.int64)
    f = len(tri)
    # bipartite graph triangle <-> vertex; components of it are the pieces
    rows = np.repeat(np.arange(f), 3)
    cols = f + tri.ravel()
    g = coo_matrix((np.ones(3 * f), (rows, cols)), shape=(f + n_vertices, f + n_vertices))
    _, labels = connected_components(g, directed=False)
    lab = labels[:f]
    _, lab = np.unique(lab, return_inverse=True)
    return int(lab.max()) + 1, lab.astype(np.int64)


def enclosed_volume(vertices: ArrayLike, triangles: ArrayLike) -> float:
    """Signed volume enclosed by a closed triangle surface (divergence theorem,
    V = sum (x0 . (x1 x x2)) / 6): positive when the normals point outwards."""
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64)
    if len(t) == 0:
        return 0.0
    c = v[t].mean(axis=(0, 1))  # about the centroid, to limit round-off on offset surfaces
    a, b, d = v[t[:, 0]] - c, v[t[:, 1]] - c, v[t[:, 2]] - c
    return float(np.einsum("ij,ij->i", a, np.cross(b, d)).sum() / 6.0)


def _orientation_flips(triangles: NDArray[np.int64]) -> tuple[NDArray[np.bool_], int]:
    """Which triangles to flip to make each edge-connected patch consistently oriented, and how
    many edges are inconsistent as given. Needs an edge-manifold surface (edges in <= 2 triangles)."""
    f = len(triangles)
    _, inv, count = _edges(triangles)
    half = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    half = half.reshape(3, -1, 2).transpose(1, 0, 2).reshape(-1, 2)
    forward = half[:, 0] < half[:, 1]  # direction of each half-edge along its sorted edge
    owner = np.repeat(np.arange(f), 3)
    order = np.argsort(inv, kind="stable")
    inv_s = inv[order]
    pair = inv_s[1:] == inv_s[:-1]
    a, b = order[:-1][pair], order[1:][pair]  # half-edge pairs sharing an edge
    # consistent neighbours traverse their shared edge in opposite directions
    same = forward[a] == forward[b]
    n_bad = int(same.sum())
    # BFS over the dual graph, flipping a neighbour whenever the pair is inconsistent
    ta, tb = owner[a], owner[b]
    adj_rows = np.concatenate([ta, tb])
    adj_cols = np.concatenate([tb, ta])
    adj_flip = np.concatenate([same, same])
    order2 = np.argsort(adj_rows, kind="stable")
    adj_rows, adj_cols, adj_flip = adj_rows[order2], adj_cols[order2], adj_flip[order2]
    start = np.searchsorted(adj_rows, np.arange(f + 1))
    flip = np.zeros(f, dtype=bool)
    seen = np.zeros(f, dtype=bool)
    for root in range(f):
        if seen[root]:
            continue
        seen[root] = True
        stack = [root]
        while stack:
            i = stack.pop()
            for k in range(start[i], start[i + 1]):
                j = adj_cols[k]
                if not seen[j]:
                    seen[j] = True
                    flip[j] = flip[i] ^ adj_flip[k]
                    stack.append(j)
    del count
    return flip, n_bad


def orient_surface(vertices: ArrayLike, triangles: ArrayLike) -> NDArray[np.int64]:
    """Triangles reoriented consistently, each piece with outward normals (positive enclosed
    volume). The surface must be edge-manifold (each edge in at most two triangles)."""
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64).copy()
    flip, _ = _orientation_flips(t)
    t[flip] = t[flip][:, [0, 2, 1]]
    _, lab = surface_components(len(v), t)
    for k in range(int(lab.max()) + 1 if len(t) else 0):
        sel = lab == k
        if enclosed_volume(v, t[sel]) < 0:
            t[sel] = t[sel][:, [0, 2, 1]]
    return t


def _orient3d(a: NDArray, b: NDArray, c: NDArray, d: NDArray) -> NDArray[np.float64]:
    """det[b-a, c-a, d-a] row-wise (six times the signed volume of abcd)."""
    return np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a))


def _segments_cross_triangles(p, q, a, b, c, eps: float) -> NDArray[np.bool_]:
    """Row-wise: does the segment pq properly cross the triangle abc? Both end points strictly on
    opposite sides of the plane of abc, and the line pq strictly inside the three edges
    (orientation predicates with a tolerance ``eps`` on the determinants)."""
    sp = _orient3d(a, b, c, p)
    sq = _orient3d(a, b, c, q)
    opposite = ((sp > eps) & (sq < -eps)) | ((sp < -eps) & (sq > eps))
    e1 = _orient3d(p, q, a, b)
    e2 = _orient3d(p, q, b, c)
    e3 = _orient3d(p, q, c, a)
    inside = ((e1 > eps) & (e2 > eps) & (e3 > eps)) | ((e1 < -eps) & (e2 < -eps) & (e3 < -eps))
    return opposite & inside


def _candidate_pairs(lo: NDArray, hi: NDArray, cell: float) -> NDArray[np.int64]:
    """Pairs (i < j) of boxes [lo, hi] that overlap, found through a uniform grid of ``cell``."""
    origin = lo.min(axis=0)
    ilo = np.floor((lo - origin) / cell).astype(np.int64)
    ihi = np.floor((hi - origin) / cell).astype(np.int64)
    n_cells = ihi.max(axis=0) + 1
    span = ihi - ilo + 1
    # every (box, cell) incidence: boxes are small against the cell, so at most a few cells each
    reps = span.prod(axis=1)
    box = np.repeat(np.arange(len(lo)), reps)
    offset = np.arange(reps.sum()) - np.repeat(np.cumsum(reps) - reps, reps)
    sx, sy = span[box, 0], span[box, 1]
    dx = offset % sx
    dy = (offset // sx) % sy
    dz = offset // (sx * sy)
    cx, cy, cz = ilo[box, 0] + dx, ilo[box, 1] + dy, ilo[box, 2] + dz
    key = (cz * n_cells[1] + cy) * n_cells[0] + cx
    order = np.lexsort((box, key))
    key, box = key[order], box[order]
    pairs = []
    k = 1
    while True:
        same = key[k:] == key[:-k]
        if not same.any():
            break
        pairs.append(np.stack([box[:-k][same], box[k:][same]], axis=1))
        k += 1
    if not pairs:
        return np.zeros((0, 2), dtype=np.int64)
    pr = np.concatenate(pairs)
    pr = np.unique(np.sort(pr, axis=1), axis=0)
    overlap = np.all((lo[pr[:, 0]] <= hi[pr[:, 1]]) & (lo[pr[:, 1]] <= hi[pr[:, 0]]), axis=1)
    return pr[overlap]


def self_intersections(vertices: ArrayLike, triangles: ArrayLike) -> NDArray[np.int64]:
    """Pairs ``(k, 2)`` of triangles that cross each other (an edge of one passes through the
    interior of the other). Triangles sharing a vertex are not tested against each other (they
    meet by construction); coplanar overlaps are not detected."""
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64)
    if len(t) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    p = v[t]  # (F, 3, 3)
    lo, hi = p.min(axis=1), p.max(axis=1)
    edge = np.linalg.norm(p[:, [1, 2, 0]] - p, axis=2)
    scale = float(np.ptp(v[np.unique(t)], axis=0).max()) or 1.0
    mean_edge = float(edge.mean()) or scale
    pad = 1e-9 * scale
    pairs = _candidate_pairs(lo - pad, hi + pad, cell=2.0 * mean_edge)
    if len(pairs) == 0:
        return pairs
    ti, tj = t[pairs[:, 0]], t[pairs[:, 1]]
    shares = (ti[:, :, None] == tj[:, None, :]).any(axis=(1, 2))
    pairs = pairs[~shares]
    if len(pairs) == 0:
        return pairs
    # determinant tolerance: relative to (edge length)^3 of the pair
    eps = 1e-10 * np.maximum(edge[pairs[:, 0]].max(axis=1), edge[pairs[:, 1]].max(axis=1)) ** 3
    hit = np.zeros(len(pairs), dtype=bool)
    for first, second in ((0, 1), (1, 0)):
        seg_tri = p[pairs[:, first]]
        tri = p[pairs[:, second]]
        for k in range(3):
            hit |= _segments_cross_triangles(seg_tri[:, k], seg_tri[:, (k + 1) % 3],
                                             tri[:, 0], tri[:, 1], tri[:, 2], eps)
    return pairs[hit]


def check_surface(vertices: ArrayLike, triangles: ArrayLike) -> list[Problem]:
    """Problems that stop a triangle surface from bounding a solid, each with its fix.

    Kinds: ``"bad-index"``, ``"degenerate-triangles"`` (zero area), ``"open-surface"`` (edges used
    by one triangle), ``"non-manifold"`` (edges used by more than two), ``"inconsistent-orientation"``
    (repair ``"reorient"``), ``"inside-out"`` (normals point inwards; repair ``"reorient"``),
    ``"disconnected"`` (several pieces; repair ``"keep-largest"``) and ``"self-intersecting"``.
    All are errors. An empty list means the surface can be tetrahedralised.
    """
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (n, 3), got {v.shape}")
    if t.ndim != 2 or t.shape[1] != 3:
        raise ValueError(f"triangles must have shape (k, 3), got {t.shape}")
    problems: list[Problem] = []
    if len(t) == 0:
        return [Problem("no-cells", 0, [], "the surface has no triangles; export a closed triangle surface", None)]
    bad = np.flatnonzero((t < 0).any(axis=1) | (t >= len(v)).any(axis=1))
    if len(bad):
        return [Problem("bad-index", len(bad), bad[:MAX_ITEMS].tolist(),
                        f"{len(bad)} triangle(s) refer to vertices outside 0..{len(v) - 1}; the file is corrupt, "
                        "re-export it", None)]
    p = v[t]
    area2 = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    longest = np.linalg.norm(p[:, [1, 2, 0]] - p, axis=2).max(axis=1)
    degenerate = np.flatnonzero((area2 <= 1e-12 * longest**2) | (t[:, 0] == t[:, 1]) | (t[:, 1] == t[:, 2])
                                | (t[:, 0] == t[:, 2]))
    if len(degenerate):
        problems.append(Problem("degenerate-triangles", len(degenerate), degenerate[:MAX_ITEMS].tolist(),
                                f"{len(degenerate)} triangle(s) have zero area (repeated or collinear "
                                "vertices); clean the surface in a mesh editor (merge close vertices, "
                                "remove zero-area faces)", None))
    edges, inv, count = _edges(t)
    open_e = np.flatnonzero(count == 1)
    if len(open_e):
        problems.append(Problem("open-surface", len(open_e), open_e[:MAX_ITEMS].tolist(),
                                f"the surface is open: {len(open_e)} edge(s) belong to a single triangle "
                                f"(first at vertices {edges[open_e[0]].tolist()}); close the holes (fill "
                                "holes in a mesh editor) or merge duplicated vertices before export", None))
    nm_e = np.flatnonzero(count > 2)
    if len(nm_e):
        problems.append(Problem("non-manifold", len(nm_e), nm_e[:MAX_ITEMS].tolist(),
                                f"{len(nm_e)} edge(s) are shared by more than two triangles (first at vertices "
                                f"{edges[nm_e[0]].tolist()}); the surface does not bound a single solid there; "
                                "separate the touching parts or remesh the surface", None))
    if not len(nm_e):
        _, n_bad = _orientation_flips(t)
        if n_bad:
            problems.append(Problem("inconsistent-orientation", n_bad, [],
                                    f"{n_bad} edge(s) join triangles of opposite orientation; the normals do "
                                    "not all point the same way: use the repair 'reorient' (--reorient)",
                                    "reorient"))
        elif not len(open_e) and enclosed_volume(v, t) < 0:
            problems.append(Problem("inside-out", len(t), [],
                                    "the triangle normals point into the solid (negative enclosed volume); "
                                    "use the repair 'reorient' (--reorient)", "reorient"))
    n_comp, lab = surface_components(len(v), t)
    if n_comp > 1:
        sizes = np.bincount(lab)
        problems.append(Problem("disconnected", n_comp, np.argsort(-sizes)[:MAX_ITEMS].tolist(),
                                f"the surface has {n_comp} separate pieces (triangles per piece: "
                                f"{sorted(sizes.tolist(), reverse=True)[:5]}); keep the largest with the repair "
                                "'keep-largest' (--keep-largest), or mesh the pieces separately", "keep-largest"))
    hits = self_intersections(v, t)
    if len(hits):
        tri = np.unique(hits)
        problems.append(Problem("self-intersecting", len(hits), tri[:MAX_ITEMS].tolist(),
                                f"{len(hits)} pair(s) of triangles cross each other (first: triangles "
                                f"{hits[0].tolist()}); the surface intersects itself, e.g. overlapping parts "
                                "exported together; merge them with a boolean union in a CAD or mesh editor", None))
    return problems


def mesh_boundary(mesh: MeshData) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """The boundary surface of a tetrahedral mesh as ``(vertices, triangles)`` on the mesh's own
    node numbering (vertices = all mesh points)."""
    return mesh.points, boundary_triangles(mesh)
