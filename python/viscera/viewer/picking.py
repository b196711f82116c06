"""Picking on the deformed organ surface: rays against triangles, vertex normals.

The viewer receives a ray (origin, direction) from the browser when the user presses on the organ
and intersects it, here, with the *current* (deformed) surface, so the probe lands where the user
sees the tissue and not where it was before it moved. Everything is vectorised over the triangles
(Möller & Trumbore 1997, "Fast, minimum storage ray/triangle intersection"); a surface of 10^4
triangles is picked in well under a millisecond.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray


@dataclass(frozen=True)
class Hit:
    """The first intersection of a ray with a triangulated surface.

    ``point`` is in the units of the vertices; ``triangle`` indexes the triangle array; ``node`` is
    the corner of that triangle nearest to ``point`` (a row of the vertex array); ``normal`` is the
    unit normal interpolated from the vertex normals at the hit (outward for outward-oriented
    triangles); ``distance`` is the ray parameter (in units of the direction's length).
    """

    point: NDArray[np.float64]
    triangle: int
    node: int
    normal: NDArray[np.float64]
    distance: float


def ray_triangle_distances(
    origin: ArrayLike, direction: ArrayLike, vertices: ArrayLike, triangles: ArrayLike, eps: float = 1e-12
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Möller-Trumbore for one ray against every triangle.

    Returns ``(t, u, v)``, each ``(k,)``: the ray parameter of the hit (``inf`` where the ray misses
    the triangle, is parallel to it, or hits behind the origin) and the barycentric coordinates of
    the hit point ``(1 - u - v) a + u b + v c``. Both faces of a triangle count as hits, because a
    user may click a surface seen from inside (e.g. through a cut or with the camera inside).
    ``eps`` is relative to the triangle's size: rays closer to parallel than that are misses.
    """
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    d = np.asarray(direction, dtype=np.float64).reshape(3)
    x = np.asarray(vertices, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.int64)
    a, b, c = x[tri[:, 0]], x[tri[:, 1]], x[tri[:, 2]]
    e1, e2 = b - a, c - a
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    scale = np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1) * np.linalg.norm(d)
    ok = np.abs(det) > eps * np.maximum(scale, np.finfo(float).tiny)
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=ok)
    s = o[None, :] - a
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ d) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    inside = ok & (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0) & (t > 0.0)
    return np.where(inside, t, np.inf), u, v


def vertex_normals(vertices: ArrayLike, triangles: ArrayLike) -> NDArray[np.float64]:
    """Area-weighted unit vertex normals ``(n, 3)`` (zero for vertices on no triangle).

    Outward for outward-oriented (counter-clockwise seen from outside) triangles.
    """
    x = np.asarray(vertices, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.int64)
    face_n = np.cross(x[tri[:, 1]] - x[tri[:, 0]], x[tri[:, 2]] - x[tri[:, 0]])  # |.| = 2 area
    n = np.zeros_like(x)
    for k in range(3):
        np.add.at(n, tri[:, k], face_n)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def pick(
    origin: ArrayLike,
    direction: ArrayLike,
    vertices: ArrayLike,
    triangles: ArrayLike,
    normals: ArrayLike | None = None,
) -> Hit | None:
    """The nearest intersection of the ray with the surface, or ``None`` if it misses.

    ``normals`` (``(n, 3)``, e.g. from :func:`vertex_normals`) may be passed to avoid recomputing
    them; they are interpolated at the hit with its barycentric coordinates.
    """
    t, u, v = ray_triangle_distances(origin, direction, vertices, triangles)
    if t.size == 0:
        return None
    k = int(np.argmin(t))
    if not np.isfinite(t[k]):
        return None
    x = np.asarray(vertices, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.int64)
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    d = np.asarray(direction, dtype=np.float64).reshape(3)
    point = o + t[k] * d
    w = np.array([1.0 - u[k] - v[k], u[k], v[k]])
    corners = tri[k]
    nrm = vertex_normals(x, tri) if normals is None else np.asarray(normals, dtype=np.float64)
    n = w @ nrm[corners]
    if np.linalg.norm(n) == 0.0:  # degenerate neighbourhood: fall back on the face normal
        n = np.cross(x[corners[1]] - x[corners[0]], x[corners[2]] - x[corners[0]])
    n = n / np.linalg.norm(n)
    nearest = int(corners[int(np.argmin(np.linalg.norm(x[corners] - point, axis=1)))])
    return Hit(point=point, triangle=k, node=nearest, normal=n, distance=float(t[k]))
