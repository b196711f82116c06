"""The built-in liver phantom: an analytic liver-shaped solid meshed by netgen once and shipped as data.

Shape
-----
The surface is the image of the unit sphere ``u = (s, v, w)``, ``s^2 + v^2 + w^2 = 1``, under the
smooth map (lengths in metres)

.. math::

    x = a\\,s, \\qquad
    y = b(s)\\,v + y_c\\,s, \\qquad
    z = z_c\\,s + h(s)\\,w\\,(1 + \\beta w),

    b(s) = b_0 (1 - b_t s), \\qquad h(s) = h_0 e^{-h_d (s + 1)} + h_{min},

an ellipsoid whose height decays exponentially from the **right lobe** (x < 0: large, rounded,
about 10 cm thick) to the **left lobe** (x > 0: narrower, rising slightly and tapering to a thin
edge), with a domed top (diaphragmatic surface, w > 0) and a flatter underside (beta = 0.3 makes
the lower half 0.54 times as high as the upper). For fixed x the cross-section is a closed convex
curve, so the surface is embedded and smooth (C-infinity) everywhere. Axes: x left-right (the
longest principal axis, 0.200 m), y antero-posterior (0.155 m), z up (0.101 m; gravity is -z);
volume 1.32 L, in the range of adult livers (1.2-1.9 L).

Mesh
----
1. A reference triangulation: the icosahedron subdivided 5 times (20480 triangles) and mapped.
2. Netgen remeshes it as an STL geometry at the level's surface size ``h_s`` (curvature refined).
3. Every surface node is moved back onto the analytic surface (the map inverted in closed form).
4. Netgen fills the volume from that surface with a strong size grading (``grading = 2``: the
   interior is much coarser than the surface) and a combine/swap/smooth optimisation without
   element division. This reproduces the founding paper's mesh statistics, a fine surface and a
   coarse interior: 4055 nodes and 9126 tetrahedra there (1.8 surface nodes per interior node);
   level 0 has 3711 nodes and 9829 tetrahedra (-8.5%, +7.7%), min dihedral angle 8.0 deg.

Shipped data
------------
Netgen runs serially and gives the same mesh from run to run on one machine, but not on every
machine: its floating-point results depend on the CPU (another x86-64 gave 9853 tetrahedra for
level 0 instead of 9829). So the levels are data: they were generated once with
``liver_phantom(level, regenerate=True)`` and are shipped in ``viscera/meshing/phantoms/``
(``level_<n>.npz``: points float64 [m], tets int32; about 1.2 MB for the four levels), listed with
their sha256 in ``manifest.json``. :func:`liver_phantom` loads them and checks the hash, so every
machine simulates the same mesh. ``regenerate=True`` (``viscera mesh phantom --regenerate``) runs
the generator instead; its result is tested by its properties (size, quality, closed surface,
volume), never by a hash.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from viscera.meshing.data import MeshData

__all__ = ["LiverShape", "LEVELS", "liver_phantom", "liver_surface", "liver_inside", "icosphere"]


@dataclass(frozen=True)
class LiverShape:
    """Parameters of the analytic liver surface (module docstring), all lengths in metres."""

    a: float = 0.100  #: half-length along x [m]
    b0: float = 0.075  #: half-width (y) scale [m]
    bt: float = 0.22  #: narrowing of the width towards the left lobe (x > 0) [-]
    h0: float = 0.080  #: height scale of the right lobe [m]
    hd: float = 0.85  #: exponential decay of the height along s [-]
    hmin: float = 0.004  #: height floor, the thin edge of the left lobe [m]
    zc: float = 0.012  #: rise of the centre line towards the left lobe [m]
    yc: float = 0.010  #: forward shift of the left lobe [m]
    beta: float = 0.3  #: top/bottom asymmetry, in [0, 0.5) [-]

    def width(self, s: NDArray[np.float64]) -> NDArray[np.float64]:
        """b(s) [m]."""
        return self.b0 * (1.0 - self.bt * s)

    def height(self, s: NDArray[np.float64]) -> NDArray[np.float64]:
        """h(s) [m]."""
        return self.h0 * np.exp(-self.hd * (s + 1.0)) + self.hmin

    def map(self, u: ArrayLike) -> NDArray[np.float64]:
        """Points [m] of the surface (or, for |u| < 1, of the solid) for parameters ``u`` (k, 3)."""
        u = np.asarray(u, dtype=np.float64)
        s, v, w = u[:, 0], u[:, 1], u[:, 2]
        return np.stack([self.a * s, self.width(s) * v + self.yc * s,
                         self.zc * s + self.height(s) * w * (1.0 + self.beta * w)], axis=1)

    def inverse(self, x: ArrayLike) -> NDArray[np.float64]:
        """Parameters ``u`` with ``map(u) = x`` (exact inverse; |u| < 1 inside, > 1 outside)."""
        x = np.asarray(x, dtype=np.float64)
        s = x[:, 0] / self.a
        v = (x[:, 1] - self.yc * s) / self.width(s)
        c = (x[:, 2] - self.zc * s) / self.height(s)
        # w (1 + beta w) = c, the root on the monotone branch w > -1 / (2 beta)
        disc = np.maximum(1.0 + 4.0 * self.beta * c, 0.0)
        w = 2.0 * c / (1.0 + np.sqrt(disc))
        return np.stack([s, v, w], axis=1)


#: level -> (surface size h_s [m], volume grading, netgen optimisation, passes). Measured (netgen
#: 6.2.2608): -1: 930 nodes / 2212 tets, min dihedral 6.8 deg; 0: 3711 / 9829, 8.0 deg;
#: 1: 6977 nodes, 11.8 deg; 2: 11809 nodes, 14.7 deg. Levels 1 and 2 use a milder grading, so the
#: interior is refined too (what a convergence study needs); grading 2 gives slivers there.
LEVELS: dict[int, tuple[float, float, str, int]] = {
    -1: (0.0085, 2.0, "cscscsmsm", 6),
    0: (0.0045, 2.0, "cscscsmsm", 6),
    1: (0.0034, 1.0, "cscscsmsm", 6),
    2: (0.0030, 0.5, "cscscsmsm", 6),
}

#: folder of the shipped phantom levels and their manifest (package data)
PHANTOM_DIR: Path = Path(__file__).resolve().parent / "phantoms"
#: manifest of the shipped levels: file name, sha256 of the file, node and tet counts, generator info
MANIFEST: Path = PHANTOM_DIR / "manifest.json"


def icosphere(subdivisions: int) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Unit-sphere triangulation: the icosahedron with each triangle split in four
    ``subdivisions`` times (new vertices pushed to the sphere). Outward oriented, deterministic."""
    t = (1.0 + math.sqrt(5.0)) / 2.0
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t],
                  [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], dtype=np.float64)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
                  [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    v /= np.linalg.norm(v, axis=1)[:, None]
    for _ in range(subdivisions):
        half = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        edges, inv = np.unique(np.sort(half, axis=1), axis=0, return_inverse=True)
        mid = v[edges].mean(axis=1)
        mid /= np.linalg.norm(mid, axis=1)[:, None]
        m = len(v) + inv.ravel().reshape(3, -1).T  # midpoints of edges 01, 12, 20 of each triangle
        v = np.vstack([v, mid])
        a, b, c = f.T
        ab, bc, ca = m.T
        f = np.concatenate([np.stack([a, ab, ca], 1), np.stack([b, bc, ab], 1), np.stack([c, ca, bc], 1),
                            np.stack([ab, bc, ca], 1)])
    return v, f


def liver_surface(subdivisions: int = 5, shape: LiverShape | None = None) -> tuple[
        NDArray[np.float64], NDArray[np.int64]]:
    """The analytic liver surface triangulated by a mapped icosphere: ``(vertices [m], triangles)``,
    outward oriented (20 * 4^subdivisions triangles)."""
    u, f = icosphere(subdivisions)
    return (shape or LiverShape()).map(u), f


def liver_inside(points: ArrayLike, shape: LiverShape | None = None) -> NDArray[np.bool_]:
    """True for points [m] strictly inside the analytic liver (|u| < 1 for the inverse map)."""
    shape = shape or LiverShape()
    x = np.atleast_2d(np.asarray(points, dtype=np.float64))
    u = shape.inverse(x)
    inside = np.abs(u[:, 0]) < 1.0
    return inside & (np.einsum("ij,ij->i", u, u) < 1.0)


def _project(points: NDArray[np.float64], shape: LiverShape) -> NDArray[np.float64]:
    """Moves points near the surface onto it: invert the map, normalise u, map back."""
    u = shape.inverse(points)
    return shape.map(u / np.linalg.norm(u, axis=1)[:, None])


def liver_phantom(level: int = 0, *, regenerate: bool = False) -> MeshData:
    """The liver phantom at resolution ``level`` (coordinates in metres, x the long axis, z up).

    * ``-1``: coarse (930 nodes, 2212 tetrahedra), for fast tests;
    * ``0``: the default, the founding paper's size (3711 nodes, 9829 tetrahedra vs 4055 / 9126);
    * ``1``, ``2``: successively finer (6977 and 11809 nodes) for convergence studies.

    By default the shipped mesh of the level is loaded (the same on every machine; its sha256 is
    checked against ``phantoms/manifest.json``). ``regenerate=True`` runs the netgen generator
    instead (a few seconds, level 2 about half a minute); its result can differ slightly from
    machine to machine (CPU-dependent floating point in netgen). ``info`` records the generator,
    level, shape and mesher parameters, and ``source`` ("shipped" or "regenerated").
    """
    if not isinstance(level, (int, np.integer)) or isinstance(level, bool) or int(level) not in LEVELS:
        raise ValueError(f"phantom level {level!r} does not exist; use one of {sorted(LEVELS)} "
                         "(-1 coarse, 0 paper size, 1 and 2 finer)")
    points, tets, info = _build(int(level)) if regenerate else _load_shipped(int(level))
    # fresh copies: the cached arrays must not be changed through a returned mesh
    return MeshData(points.copy(), tets.copy(), copy.deepcopy(info))


def _manifest() -> dict[str, Any]:
    """The shipped levels' manifest (``phantoms/manifest.json``)."""
    from viscera.exceptions import MeshError

    try:
        return json.loads(MANIFEST.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise MeshError(f"cannot read the phantom manifest {MANIFEST}: {e}; the viscera installation is "
                        "incomplete: reinstall viscera") from None


@functools.lru_cache(maxsize=4)
def _load_shipped(level: int) -> tuple[NDArray[np.float64], NDArray[np.int64], dict[str, Any]]:
    """Reads the shipped level after checking its sha256 against the manifest (cached per process)."""
    from viscera.exceptions import MeshError

    entry = _manifest()["levels"][str(level)]
    path = PHANTOM_DIR / entry["file"]
    fix = (f"reinstall viscera to restore it, or generate the level on this machine with "
           f"`viscera mesh phantom --level {level} --regenerate` / liver_phantom({level}, regenerate=True)")
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise MeshError(f"the shipped phantom file {path} cannot be read ({e.strerror or e}); {fix}") from None
    digest = hashlib.sha256(raw).hexdigest()
    if digest != entry["sha256"]:
        raise MeshError(f"the shipped phantom file {path} is damaged or was changed: sha256 {digest[:16]}... "
                        f"instead of {entry['sha256'][:16]}... (phantoms/manifest.json); {fix}")
    import io

    with np.load(io.BytesIO(raw), allow_pickle=False) as data:
        points = np.ascontiguousarray(data["points"], dtype=np.float64)
        tets = np.ascontiguousarray(data["tets"], dtype=np.int64)
    info = dict(entry["info"], source="shipped", file=entry["file"])
    return points, tets, info


def _write_shipped(levels: tuple[int, ...] = tuple(LEVELS), directory: Path = PHANTOM_DIR) -> dict[str, Any]:
    """Regenerates ``levels`` and writes them, with ``manifest.json``, into ``directory`` (how the
    shipped data were made; run it only to replace them on purpose)."""
    directory.mkdir(parents=True, exist_ok=True)
    levels_doc: dict[str, Any] = {}
    for level in levels:
        points, tets, info = _build.__wrapped__(int(level))
        name = f"level_{level}.npz"
        np.savez_compressed(directory / name, points=points, tets=tets.astype("<i4"))
        levels_doc[str(level)] = {
            "file": name,
            "sha256": hashlib.sha256((directory / name).read_bytes()).hexdigest(),
            "nodes": int(points.shape[0]),
            "tets": int(tets.shape[0]),
            "mesh_sha256": MeshData(points, tets).sha256(),
            "info": {k: v for k, v in info.items() if k != "source"},
        }
    doc = {"format": 1, "levels": levels_doc}
    (directory / "manifest.json").write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    return doc


@functools.lru_cache(maxsize=4)
def _build(level: int) -> tuple[NDArray[np.float64], NDArray[np.int64], dict[str, Any]]:
    """Generates the phantom's arrays with netgen (cached in memory for the process)."""
    import netgen

    from viscera.meshing.tetrahedralise import netgen_surface, netgen_volume

    level = int(level)
    shape = LiverShape()
    h_s, grading, strategy, passes = LEVELS[level]
    v, f = liver_surface(5, shape)
    sp, st = netgen_surface(v, f, h_s)
    sp = _project(sp, shape)
    pts, tets = netgen_volume(sp, st, maxh=0.2, grading=grading, optimize3d=strategy, optsteps3d=passes)
    info: dict[str, Any] = {
        "generator": "viscera.meshing.liver_phantom",
        "level": level,
        "shape": asdict(shape),
        "surface_size_m": h_s,
        "mesher": "netgen",
        "netgen_version": getattr(netgen, "__version__", "unknown"),
        "grading": grading,
        "optimize3d": strategy,
        "optsteps3d": passes,
        "reference_triangulation": "icosphere(5) mapped",
        "source": "regenerated",
    }
    return pts, tets, info
