"""Node and face selections on a mesh: the organ's ends, the surface, nearest surface nodes.

All coordinates in metres.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from viscera._core import Mesh

__all__ = ["principal_axis", "ends", "surface_nodes", "nearest_surface_node", "within"]


def principal_axis(points: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unit vector along the longest principal axis of the node cloud (largest eigenvalue of
    the covariance of the coordinates), oriented with a non-negative largest component."""
    x = np.asarray(points, dtype=np.float64)
    w, v = np.linalg.eigh(np.cov((x - x.mean(axis=0)).T))
    axis = v[:, np.argmax(w)]
    return axis if axis[np.argmax(np.abs(axis))] >= 0 else -axis


def ends(points: NDArray[np.float64], fraction: float = 0.1) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Nodes at the two extreme ends of the organ along its longest principal axis: those whose
    projection lies within ``fraction`` of the extent from either extreme (the founding paper
    fixes both ends of the liver in all directions). Returns (low_end, high_end) node indices."""
    if not 0.0 < fraction < 0.5:
        raise ValueError(f"fraction = {fraction} must be in (0, 0.5): it is the share of the length at each end")
    x = np.asarray(points, dtype=np.float64)
    s = x @ principal_axis(x)
    lo, hi = s.min(), s.max()
    span = hi - lo
    return np.flatnonzero(s <= lo + fraction * span), np.flatnonzero(s >= hi - fraction * span)


def surface_nodes(mesh: Mesh) -> NDArray[np.int64]:
    """Indices of the nodes on the boundary surface, sorted."""
    return np.unique(mesh.boundary_faces())


def nearest_surface_node(mesh: Mesh, point: NDArray[np.float64] | list[float]) -> int:
    """The surface node nearest to ``point`` [m]."""
    nodes = surface_nodes(mesh)
    d = np.linalg.norm(mesh.points[nodes] - np.asarray(point, dtype=np.float64), axis=1)
    return int(nodes[np.argmin(d)])


def within(points: NDArray[np.float64], centre: NDArray[np.float64] | list[float], radius: float) -> NDArray[np.int64]:
    """Nodes within ``radius`` [m] of ``centre`` (the paper's radius of influence, ROI)."""
    d = np.linalg.norm(np.asarray(points, dtype=np.float64) - np.asarray(centre, dtype=np.float64), axis=1)
    return np.flatnonzero(d <= radius)
