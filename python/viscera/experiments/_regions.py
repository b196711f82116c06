"""Region selection for experiments: ``viscera.regions.select`` and ``roi_neighbours``.

The experiments call :func:`select` and :func:`roi_neighbours` here. They delegate to
``viscera.regions`` when it provides them (the region tables are that module's to define); until
then a minimal implementation of the same tables serves: ``ends``, ``end``/``fraction``, ``box``,
``sphere``, ``ids``, ``surface``, ``nearest_surface`` (a point [units] or ``"top"``) and
``surface_only``. Coordinates in tables are in ``units`` (default mm).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from viscera import regions as _regions
from viscera.units import length_scale


def _points_and_surface(mesh: Any) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    from viscera._core import Mesh

    core = mesh if isinstance(mesh, Mesh) else Mesh(mesh.points, mesh.tets)
    return core.points, np.unique(core.boundary_faces())


def select(mesh: Any, spec: dict[str, Any], units: str = "mm") -> NDArray[np.int64]:
    """Node indices (sorted) selected by a region table; see the module docstring."""
    if hasattr(_regions, "select"):
        return np.asarray(_regions.select(mesh, spec, units=units), dtype=np.int64)
    s = length_scale(units)
    spec = dict(spec)
    surface_only = bool(spec.pop("surface_only", False))
    x, surf = _points_and_surface(mesh)
    if len(spec) == 1 and "ends" in spec:
        lo, hi = _regions.ends(x, float(spec["ends"]))
        nodes = np.concatenate([lo, hi])
    elif "end" in spec and set(spec) <= {"end", "fraction"}:
        lo, hi = _regions.ends(x, float(spec.get("fraction", 0.1)))
        if spec["end"] not in ("low", "high"):
            raise ValueError(f"end = {spec['end']!r} must be 'low' or 'high'")
        nodes = lo if spec["end"] == "low" else hi
    elif len(spec) == 1 and "box" in spec:
        lo, hi = np.asarray(spec["box"]["min"], float) * s, np.asarray(spec["box"]["max"], float) * s
        tol = 1e-9 * max(float(np.abs(x).max()), 1.0)
        nodes = np.flatnonzero(np.all((x >= lo - tol) & (x <= hi + tol), axis=1))
    elif len(spec) == 1 and "sphere" in spec:
        c, r = np.asarray(spec["sphere"]["centre"], float) * s, float(spec["sphere"]["radius"]) * s
        nodes = _regions.within(x, c, r)
    elif len(spec) == 1 and "ids" in spec:
        nodes = np.asarray(spec["ids"], dtype=np.int64)
        if nodes.size and (nodes.min() < 0 or nodes.max() >= len(x)):
            raise ValueError(f"ids must lie in 0..{len(x) - 1}")
    elif len(spec) == 1 and "surface" in spec:
        nodes = surf if spec["surface"] else np.setdiff1d(np.arange(len(x)), surf)
    elif len(spec) == 1 and "nearest_surface" in spec:
        target = spec["nearest_surface"]
        if target == "top":
            c = x.mean(axis=0)
            p = np.array([c[0], c[1], x[:, 2].max()])
        elif isinstance(target, (list, tuple)) and len(target) == 3:
            p = np.asarray(target, float) * s
        else:
            raise ValueError(f"nearest_surface = {target!r} must be [x, y, z] or 'top'")
        nodes = np.array([surf[np.argmin(np.linalg.norm(x[surf] - p, axis=1))]])
    else:
        raise ValueError(f"unknown region table {spec!r}; use ends, end, box, sphere, ids, surface or nearest_surface")
    nodes = np.unique(nodes.astype(np.int64))
    return np.intersect1d(nodes, surf) if surface_only else nodes


def roi_neighbours(mesh: Any, node: int, radius_m: float) -> NDArray[np.int64]:
    """Nodes within ``radius_m`` [m] of ``node``, nearest first, without the node itself."""
    if hasattr(_regions, "roi_neighbours"):
        return np.asarray(_regions.roi_neighbours(mesh, node, radius_m), dtype=np.int64)
    x, _ = _points_and_surface(mesh)
    d = np.linalg.norm(x - x[node], axis=1)
    near = np.flatnonzero(d <= radius_m)
    near = near[near != node]
    return near[np.argsort(d[near], kind="stable")]
