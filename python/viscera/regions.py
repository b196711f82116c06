"""Node selections on a mesh: boxes, spheres, half-spaces, ids, the organ's ends, the surface,
nearest surface nodes and a loaded node's neighbours within a radius of influence (ROI).

All coordinates are in metres, except in :func:`select`, which reads a TOML-style region table in
the file's ``units``. Functions taking a ``mesh`` accept a ``viscera.Mesh`` or a
:class:`viscera.meshing.MeshData`; functions taking ``points`` accept any ``(n, 3)`` array. All
selections are sorted unique ``int64`` node indices, except :func:`roi_neighbours` (by distance).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "principal_axis",
    "ends",
    "end",
    "surface_nodes",
    "nearest_surface_node",
    "top_surface_node",
    "within",
    "box",
    "sphere",
    "plane_side",
    "ids",
    "roi_neighbours",
    "select",
    "SELECTORS",
]

#: the selector keys of a region table (see :func:`select`)
SELECTORS: tuple[str, ...] = ("ends", "end", "box", "sphere", "plane", "ids", "surface", "nearest_surface")


def _points(points: ArrayLike) -> NDArray[np.float64]:
    x = np.asarray(points, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or len(x) == 0:
        raise ValueError(f"points must have shape (n, 3) with n > 0, got {x.shape}")
    return x


def _vec3(v: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise ValueError(f"{name} must be three finite numbers [x, y, z], got {v!r}")
    return a


def principal_axis(points: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unit vector along the longest principal axis of the node cloud (largest eigenvalue of
    the covariance of the coordinates), oriented with a non-negative largest component."""
    x = np.asarray(points, dtype=np.float64)
    w, v = np.linalg.eigh(np.cov((x - x.mean(axis=0)).T))
    axis = v[:, np.argmax(w)]
    return axis if axis[np.argmax(np.abs(axis))] >= 0 else -axis


def _check_fraction(fraction: float) -> float:
    f = float(fraction)
    if not 0.0 < f < 0.5:
        raise ValueError(f"fraction = {fraction} must be in (0, 0.5): it is the share of the length at each end")
    return f


def ends(points: NDArray[np.float64], fraction: float = 0.1) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Nodes at the two extreme ends of the organ along its longest principal axis: those whose
    projection lies within ``fraction`` of the extent from either extreme (the founding paper
    fixes both ends of the liver in all directions). Returns (low_end, high_end) node indices."""
    f = _check_fraction(fraction)
    x = np.asarray(points, dtype=np.float64)
    s = x @ principal_axis(x)
    lo, hi = s.min(), s.max()
    span = hi - lo
    tol = 1e-9 * span  # nodes exactly at the cut (grids) stay in, whatever the round-off
    return np.flatnonzero(s <= lo + f * span + tol), np.flatnonzero(s >= hi - f * span - tol)


def end(points: ArrayLike, which: str = "low", fraction: float = 0.1) -> NDArray[np.int64]:
    """One end of the organ along its longest principal axis (``which`` = ``"low"`` or
    ``"high"`` along :func:`principal_axis`), ``fraction`` of the length deep."""
    if which not in ("low", "high"):
        raise ValueError(f"which = {which!r} must be 'low' or 'high' (the end along the principal axis)")
    low, high = ends(_points(points), fraction)
    return (low if which == "low" else high).astype(np.int64)


def _mesh_points_faces(mesh: Any) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Points and outward boundary triangles of a ``viscera.Mesh`` or a ``MeshData``."""
    if hasattr(mesh, "boundary_faces"):
        return np.asarray(mesh.points, dtype=np.float64), np.asarray(mesh.boundary_faces(), dtype=np.int64)
    from viscera.meshing.surface import boundary_triangles

    return np.asarray(mesh.points, dtype=np.float64), boundary_triangles(mesh)


def surface_nodes(mesh: Any) -> NDArray[np.int64]:
    """Indices of the nodes on the boundary surface, sorted."""
    return np.unique(_mesh_points_faces(mesh)[1]).astype(np.int64)


def nearest_surface_node(mesh: Any, point: NDArray[np.float64] | list[float]) -> int:
    """The surface node nearest to ``point`` [m] (lowest index on ties)."""
    x = np.asarray(mesh.points, dtype=np.float64)
    nodes = surface_nodes(mesh)
    d = np.linalg.norm(x[nodes] - _vec3(point, "point"), axis=1)
    return int(nodes[np.argmin(d)])


def top_surface_node(mesh: Any) -> int:
    """The surface node nearest to the point above the centroid of the nodes at the mesh's
    maximum height (x, y of the centroid, z = max z): "the top" of the organ, z being up."""
    x = np.asarray(mesh.points, dtype=np.float64)
    c = x.mean(axis=0)
    return nearest_surface_node(mesh, [c[0], c[1], x[:, 2].max()])


def within(points: NDArray[np.float64], centre: NDArray[np.float64] | list[float], radius: float) -> NDArray[np.int64]:
    """Nodes within ``radius`` [m] of ``centre`` (the paper's radius of influence, ROI)."""
    d = np.linalg.norm(np.asarray(points, dtype=np.float64) - np.asarray(centre, dtype=np.float64), axis=1)
    return np.flatnonzero(d <= radius)


def box(points: ArrayLike, lo: ArrayLike, hi: ArrayLike) -> NDArray[np.int64]:
    """Nodes inside the axis-aligned box ``lo <= x <= hi`` [m] (bounds included, with a relative
    tolerance of 1e-12 of the mesh size so that nodes exactly on a face are kept)."""
    x = _points(points)
    lo_, hi_ = _vec3(lo, "box min"), _vec3(hi, "box max")
    if (lo_ > hi_).any():
        raise ValueError(f"box min {lo_.tolist()} exceeds max {hi_.tolist()} in some coordinate; swap them")
    tol = 1e-12 * max(float(np.ptp(x, axis=0).max()), 1e-300)
    return np.flatnonzero(((x >= lo_ - tol) & (x <= hi_ + tol)).all(axis=1)).astype(np.int64)


def sphere(points: ArrayLike, centre: ArrayLike, radius: float) -> NDArray[np.int64]:
    """Nodes within ``radius`` [m] of ``centre`` [m] (boundary included)."""
    x = _points(points)
    c = _vec3(centre, "sphere centre")
    r = float(radius)
    if not np.isfinite(r) or r <= 0:
        raise ValueError(f"sphere radius {radius!r} must be a positive length")
    d = np.linalg.norm(x - c, axis=1)
    return np.flatnonzero(d <= r * (1 + 1e-12)).astype(np.int64)


def plane_side(points: ArrayLike, point: ArrayLike, normal: ArrayLike, tol: float | None = None) -> NDArray[np.int64]:
    """Nodes on the side of the plane through ``point`` [m] that ``normal`` points to:
    ``(x - point) . n >= -tol`` with n the unit normal; ``tol`` [m] defaults to 1e-9 of the mesh
    size, so nodes on the plane are included."""
    x = _points(points)
    p = _vec3(point, "plane point")
    n = _vec3(normal, "plane normal")
    ln = float(np.linalg.norm(n))
    if ln == 0:
        raise ValueError("plane normal is the zero vector; give a direction such as [0, 0, 1]")
    t = 1e-9 * float(np.ptp(x, axis=0).max()) if tol is None else float(tol)
    return np.flatnonzero((x - p) @ (n / ln) >= -t).astype(np.int64)


def ids(n_nodes: int, ids: ArrayLike) -> NDArray[np.int64]:
    """The given node indices (0-based), validated against ``n_nodes``, sorted and unique."""
    a = np.asarray(ids)
    if a.size == 0:
        raise ValueError("the node id list is empty; give at least one 0-based node index")
    if not np.issubdtype(a.dtype, np.integer):
        if not (np.issubdtype(a.dtype, np.floating) and np.all(a == np.round(a))):
            raise ValueError(f"node ids must be integers, got {a.ravel()[:5].tolist()}")
    a = a.astype(np.int64).ravel()
    bad = a[(a < 0) | (a >= n_nodes)]
    if len(bad):
        raise ValueError(f"node id(s) {bad[:10].tolist()} out of range: the mesh has {n_nodes} nodes "
                         f"(0-based indices 0..{n_nodes - 1})")
    return np.unique(a)


def roi_neighbours(mesh: Any, node: int, radius: float, surface_only: bool = True) -> NDArray[np.int64]:
    """Nodes within ``radius`` [m] of node ``node`` (the paper's radius of influence), the node
    itself excluded, sorted by distance (ties by index). ``surface_only`` keeps surface nodes only."""
    x = np.asarray(mesh.points, dtype=np.float64)
    n = len(x)
    if not 0 <= int(node) < n:
        raise ValueError(f"node {node} out of range: the mesh has {n} nodes (0-based)")
    r = float(radius)
    if not np.isfinite(r) or r <= 0:
        raise ValueError(f"ROI radius {radius!r} must be a positive length [m]")
    cand = surface_nodes(mesh) if surface_only else np.arange(n, dtype=np.int64)
    d = np.linalg.norm(x[cand] - x[int(node)], axis=1)
    keep = (d <= r) & (cand != int(node))
    cand, d = cand[keep], d[keep]
    # distances equal to round-off (1e-12 r) count as ties, broken by node index
    key = np.round(d / (1e-12 * r))
    return cand[np.lexsort((cand, key))].astype(np.int64)


def _length(value: Any, scale: float, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{what} must be a number, got {value!r}")
    return float(value) * scale


def _vec(value: Any, scale: float, what: str) -> NDArray[np.float64]:
    if not isinstance(value, Sequence) or isinstance(value, str) or len(value) != 3:
        raise ValueError(f"{what} must be a list of three numbers [x, y, z], got {value!r}")
    return _vec3([_length(v, 1.0, what) for v in value], what) * scale


def select(mesh: Any, spec: Mapping[str, Any], units: str = "mm") -> NDArray[np.int64]:
    """Nodes of a region table (as in a TOML scenario file; lengths in ``units``). Exactly one
    selector key:

    * ``{ends = 0.1}``: both ends, that fraction of the length along the principal axis;
    * ``{end = "low" | "high", fraction = 0.1}``: one end;
    * ``{box = {min = [x, y, z], max = [x, y, z]}}``;
    * ``{sphere = {centre = [x, y, z], radius = r}}``;
    * ``{plane = {point = [x, y, z], normal = [nx, ny, nz]}}``: the side the normal points to;
    * ``{ids = [i, j, ...]}``: 0-based node indices;
    * ``{surface = true}``: all surface nodes;
    * ``{nearest_surface = [x, y, z]}`` or ``{nearest_surface = "top"}``: one surface node.

    Optional ``surface_only = true`` keeps the surface nodes of the selection. An unknown key, a
    missing or second selector, or an empty selection raise ``ValueError`` saying what exists.
    """
    from viscera.units import length_scale

    if not isinstance(spec, Mapping):
        raise ValueError(f"a region must be a table such as {{ends = 0.1}}, got {spec!r}")
    scale = length_scale(units)
    allowed = set(SELECTORS) | {"fraction", "surface_only"}
    unknown = sorted(set(spec) - allowed)
    if unknown:
        raise ValueError(f"unknown region key(s) {unknown}; the selectors are {', '.join(SELECTORS)} "
                         "(plus 'fraction' with 'end', and 'surface_only')")
    chosen = [k for k in SELECTORS if k in spec]
    if len(chosen) != 1:
        what = "no selector" if not chosen else f"several selectors {chosen}"
        raise ValueError(f"region {dict(spec)} has {what}; give exactly one of {', '.join(SELECTORS)}")
    key = chosen[0]
    if "fraction" in spec and key != "end":
        raise ValueError("'fraction' belongs with 'end' (for both ends write {ends = 0.1})")
    x = np.asarray(mesh.points, dtype=np.float64)
    val = spec[key]
    if key == "ends":
        lo, hi = ends(x, _length(val, 1.0, "ends (a fraction)"))
        nodes = np.union1d(lo, hi)
    elif key == "end":
        nodes = end(x, val, _length(spec.get("fraction", 0.1), 1.0, "fraction"))
    elif key == "box":
        if not isinstance(val, Mapping) or set(val) != {"min", "max"}:
            raise ValueError(f"box must be {{min = [x, y, z], max = [x, y, z]}} in {units}, got {val!r}")
        nodes = box(x, _vec(val["min"], scale, "box min"), _vec(val["max"], scale, "box max"))
    elif key == "sphere":
        if not isinstance(val, Mapping) or set(val) != {"centre", "radius"}:
            raise ValueError(f"sphere must be {{centre = [x, y, z], radius = r}} in {units}, got {val!r}")
        nodes = sphere(x, _vec(val["centre"], scale, "sphere centre"), _length(val["radius"], scale, "sphere radius"))
    elif key == "plane":
        if not isinstance(val, Mapping) or set(val) != {"point", "normal"}:
            raise ValueError(f"plane must be {{point = [x, y, z], normal = [nx, ny, nz]}} (point in {units}), "
                             f"got {val!r}")
        nodes = plane_side(x, _vec(val["point"], scale, "plane point"), _vec(val["normal"], 1.0, "plane normal"))
    elif key == "ids":
        if not isinstance(val, Sequence) or isinstance(val, str):
            raise ValueError(f"ids must be a list of 0-based node indices, got {val!r}")
        nodes = ids(len(x), list(val))
    elif key == "surface":
        if val is not True:
            raise ValueError(f"surface must be true (it selects all surface nodes), got {val!r}")
        nodes = surface_nodes(mesh)
    else:  # nearest_surface
        if val == "top":
            nodes = np.array([top_surface_node(mesh)])
        elif isinstance(val, str):
            raise ValueError(f"nearest_surface must be [x, y, z] (in {units}) or \"top\", got {val!r}")
        else:
            nodes = np.array([nearest_surface_node(mesh, _vec(val, scale, "nearest_surface point"))])
    surface_only = spec.get("surface_only", False)
    if not isinstance(surface_only, bool):
        raise ValueError(f"surface_only must be true or false, got {surface_only!r}")
    if surface_only:
        nodes = np.intersect1d(nodes, surface_nodes(mesh))
    nodes = np.unique(np.asarray(nodes, dtype=np.int64))
    if len(nodes) == 0:
        lo, hi = x.min(axis=0) / scale, x.max(axis=0) / scale
        raise ValueError(f"region {dict(spec)} selects no node; the mesh spans "
                         f"[{', '.join(f'{v:.4g}' for v in lo)}] to [{', '.join(f'{v:.4g}' for v in hi)}] {units}")
    return nodes
