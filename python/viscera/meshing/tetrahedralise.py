"""Fill a closed triangle surface with linear tetrahedra, with netgen (default) or gmsh.

Both meshers remesh the surface at the target size first (so a coarse CAD export or a very fine
scan both give well-shaped elements), then fill the volume:

* **netgen** (``netgen-mesher`` on PyPI, LGPL; the default): the surface is read as an STL
  geometry (edges detected above 30 deg), remeshed with ``maxh = target_size``, and the volume is
  meshed by netgen's Delaunay/advancing-front mesher from that surface with a size grading. Netgen
  runs serially here (no ``TaskManager``), which makes its output repeatable.
* **gmsh** (``gmsh`` on PyPI, GPL, optional): the surface is classified into patches (40 deg),
  reparametrised, remeshed and filled (``Mesh.MeshSizeMax = target_size``), with one thread.

Inputs and outputs are in metres; the returned tetrahedra are positively oriented.
"""

from __future__ import annotations

import math
import os
import tempfile
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from viscera.meshing.data import MeshData

__all__ = ["tetrahedralise", "MESHERS"]

#: the supported meshers
MESHERS: tuple[str, ...] = ("netgen", "gmsh")


def _write_ascii_stl(path: str, vertices: NDArray[np.float64], triangles: NDArray[np.int64]) -> None:
    """An ASCII STL with full double precision (binary STL would round to float32)."""
    p = vertices[triangles]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    ln = np.linalg.norm(n, axis=1)
    n /= np.where(ln > 0, ln, 1.0)[:, None]
    lines = ["solid viscera"]
    for k in range(len(triangles)):
        lines.append("facet normal {:.17g} {:.17g} {:.17g}".format(*n[k]))
        lines.append("outer loop")
        lines.extend("vertex {:.17g} {:.17g} {:.17g}".format(*p[k, j]) for j in range(3))
        lines.append("endloop")
        lines.append("endfacet")
    lines.append("endsolid viscera")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def _positive(points: NDArray[np.float64], tets: NDArray[np.int64]) -> NDArray[np.int64]:
    """Tetrahedra reordered (nodes 1 and 2 swapped where needed) to det[x1-x0, x2-x0, x3-x0] > 0."""
    d = points[tets[:, 1:]] - points[tets[:, :1]]
    neg = np.einsum("ij,ij->i", d[:, 0], np.cross(d[:, 1], d[:, 2])) < 0
    t = tets.copy()
    t[neg] = t[neg][:, [0, 2, 1, 3]]
    return t


def _compact(points: NDArray[np.float64], tets: NDArray[np.int64]) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Drops mesher points used by no tetrahedron (order kept)."""
    used = np.zeros(len(points), dtype=bool)
    used[tets.ravel()] = True
    if used.all():
        return points, tets
    new = np.cumsum(used) - 1
    return points[used], new[tets]


def netgen_surface(vertices: NDArray[np.float64], triangles: NDArray[np.int64], size: float) -> tuple[
        NDArray[np.float64], NDArray[np.int64]]:
    """Remeshes a closed surface with netgen's STL mesher at edge length ``size`` [m] (curvature
    refinement on); returns the new ``(vertices, triangles)``."""
    import netgen.meshing as nm
    from netgen.stl import STLGeometry

    nm.SetMessageImportance(0)
    with tempfile.TemporaryDirectory(prefix="viscera-") as tmp:
        path = os.path.join(tmp, "surface.stl")
        _write_ascii_stl(path, vertices, triangles)
        geo = STLGeometry(path)
        mp = nm.MeshingParameters(maxh=float(size), perfstepsend=nm.MeshingStep.MESHSURFACE)
        mesh = geo.GenerateMesh(mp=mp)
    pts = np.array(mesh.Coordinates(), dtype=np.float64)
    tris = np.array([[v.nr for v in el.vertices] for el in mesh.Elements2D()], dtype=np.int64) - 1
    if len(tris) == 0:
        from viscera.exceptions import MeshError

        raise MeshError("netgen produced no surface triangles; check that the surface is closed and that the "
                        f"target size {size:g} m is well below the size of the object")
    return pts, tris


def netgen_volume(vertices: NDArray[np.float64], triangles: NDArray[np.int64], *, maxh: float,
                  grading: float = 0.3, optimize3d: str = "cmdmustm", optsteps3d: int = 3) -> tuple[
                      NDArray[np.float64], NDArray[np.int64]]:
    """Fills a closed, outward-oriented triangle surface with netgen's volume mesher, keeping the
    surface triangles as they are. ``maxh`` [m] bounds the element size, ``grading`` is how fast
    the size may grow away from the surface (netgen's parameter; larger = coarser interior);
    ``optimize3d``/``optsteps3d`` are netgen's optimisation strategy and passes. Returns
    ``(points, tets)`` with positively oriented tetrahedra."""
    import netgen.meshing as nm

    nm.SetMessageImportance(0)
    mesh = nm.Mesh(dim=3)
    mesh.AddPoints(np.ascontiguousarray(vertices, dtype=np.float64))
    # netgen's convention: the face normal points from domin to domout
    fd = mesh.Add(nm.FaceDescriptor(surfnr=1, domin=1, domout=0, bc=1))
    mesh.AddElements(dim=2, index=fd, data=np.ascontiguousarray(triangles, dtype=np.int32), base=0)
    try:
        mesh.GenerateVolumeMesh(maxh=float(maxh), grading=float(grading), optimize3d=optimize3d,
                                optsteps3d=int(optsteps3d))
    except Exception as e:  # netgen raises its own NgException
        from viscera.exceptions import MeshError

        raise MeshError(f"netgen could not fill the surface with tetrahedra ({e}); check the surface with "
                        "`viscera mesh check` and try another --size or --mesher gmsh") from e
    pts = np.array(mesh.Coordinates(), dtype=np.float64)
    tets = np.array([[v.nr for v in el.vertices] for el in mesh.Elements3D()], dtype=np.int64) - 1
    if len(tets) == 0:
        from viscera.exceptions import MeshError

        raise MeshError("netgen produced no tetrahedra; the surface is probably not closed or is inside out "
                        "(check it with `viscera mesh check`)")
    pts, tets = _compact(pts, tets)
    return pts, _positive(pts, tets)


def _gmsh(vertices: NDArray[np.float64], triangles: NDArray[np.int64], size: float) -> tuple[
        NDArray[np.float64], NDArray[np.int64]]:
    try:
        import gmsh
    except ImportError as e:  # pragma: no cover - gmsh is an optional dependency
        raise ImportError("the gmsh mesher needs the gmsh Python package (GPL): pip install gmsh; "
                          "or use mesher='netgen'") from e
    gmsh.initialize(readConfigFiles=False, interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("General.Verbosity", 0)
        gmsh.option.setNumber("General.NumThreads", 1)
        gmsh.model.add("viscera")
        with tempfile.TemporaryDirectory(prefix="viscera-") as tmp:
            path = os.path.join(tmp, "surface.stl")
            _write_ascii_stl(path, vertices, triangles)
            gmsh.merge(path)
        # split the surface into smooth patches at creases above 40 deg and give each a
        # parametrisation, so that gmsh can remesh it at the target size (gmsh tutorial t13)
        gmsh.model.mesh.classifySurfaces(40 * math.pi / 180, True, True, math.pi)
        gmsh.model.mesh.createGeometry()
        surfaces = [s[1] for s in gmsh.model.getEntities(2)]
        loop = gmsh.model.geo.addSurfaceLoop(surfaces)
        gmsh.model.geo.addVolume([loop])
        gmsh.model.geo.synchronize()
        gmsh.option.setNumber("Mesh.MeshSizeMax", float(size))
        gmsh.option.setNumber("Mesh.MeshSizeMin", float(size) / 10)
        gmsh.option.setNumber("Mesh.Optimize", 1)
        gmsh.model.mesh.generate(3)
        tags, coords, _ = gmsh.model.mesh.getNodes()
        _, elem_nodes = gmsh.model.mesh.getElementsByType(4)  # 4 = 4-node tetrahedron
    except Exception as e:
        from viscera.exceptions import MeshError

        raise MeshError(f"gmsh could not tetrahedralise the surface ({e}); check it with `viscera mesh check` "
                        "or try --mesher netgen") from e
    finally:
        gmsh.finalize()
    pts = np.asarray(coords, dtype=np.float64).reshape(-1, 3)
    index = np.full(int(np.max(tags)) + 1, -1, dtype=np.int64)
    index[np.asarray(tags, dtype=np.int64)] = np.arange(len(tags))
    tets = index[np.asarray(elem_nodes, dtype=np.int64).reshape(-1, 4)]
    if len(tets) == 0:
        from viscera.exceptions import MeshError

        raise MeshError("gmsh produced no tetrahedra; check that the surface is closed")
    pts, tets = _compact(pts, tets)
    return pts, _positive(pts, tets)


def tetrahedralise(vertices_m: ArrayLike, triangles: ArrayLike, target_size_m: float, mesher: str = "netgen",
                   *, grading: float = 0.3) -> MeshData:
    """Tetrahedra filling the closed surface ``(vertices_m [m], triangles)`` at edge length about
    ``target_size_m`` [m], with ``mesher`` ``"netgen"`` (default) or ``"gmsh"``.

    The surface should have passed :func:`viscera.meshing.check_surface` (closed, manifold,
    outward oriented, not self-intersecting). ``grading`` (netgen only, 0..1) is how fast elements
    may grow away from the surface. ``info`` records the mesher and its parameters.
    """
    v = np.asarray(vertices_m, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64)
    if mesher not in MESHERS:
        raise ValueError(f"unknown mesher {mesher!r}; use one of {', '.join(MESHERS)}")
    size = float(target_size_m)
    extent = float(np.ptp(v, axis=0).max()) if len(v) else 0.0
    if not math.isfinite(size) or size <= 0:
        raise ValueError(f"target size {target_size_m!r} must be a positive length [m]")
    if size > extent:
        raise ValueError(f"target size {size:g} m is larger than the object ({extent:g} m across); "
                         "give a size a few times smaller than the object")
    if extent / size > 400:
        raise ValueError(f"target size {size:g} m is {extent / size:.0f} times smaller than the object "
                         f"({extent:g} m across): that would be hundreds of millions of elements; check the units")
    info: dict[str, Any] = {"generator": f"viscera.meshing.tetrahedralise ({mesher})", "mesher": mesher,
                            "target_size_m": size}
    if mesher == "netgen":
        import netgen

        sp, st = netgen_surface(v, t, size)
        pts, tets = netgen_volume(sp, st, maxh=size, grading=grading)
        info.update(grading=grading, netgen_version=getattr(netgen, "__version__", "unknown"))
    else:
        pts, tets = _gmsh(v, t, size)
    return MeshData(pts, tets, info)
