"""Reading and writing meshes: any tetrahedral mesh meshio reads, and closed triangle surfaces
tetrahedralised on import.

Files are in ``units`` (mm by default, as most medical and CAD exports); inside, everything is in
metres. Formats are chosen by meshio from the file extension: VTU, VTK (legacy), Gmsh ``.msh``,
MEDIT ``.mesh``, Abaqus ``.inp``, XDMF, ... for volume meshes; STL, OBJ, PLY, OFF, VTK/VTU polydata
(or any file with triangles and no tetrahedra) for surfaces.

An imported mesh is checked (:func:`~viscera.meshing.quality.check_mesh`); errors raise
:class:`~viscera.meshing.quality.MeshCheckError` listing each problem with its fix, unless the
matching repair is requested (``repair=("reorient", ...)``); applied repairs are recorded in
``info["repairs"]``.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from viscera.exceptions import MeshError
from viscera.meshing.data import MeshData
from viscera.meshing.quality import REPAIRS, MeshCheckError, check_mesh
from viscera.meshing.repair import repair_mesh
from viscera.meshing.surface import boundary_triangles, check_surface, orient_surface, surface_components
from viscera.units import length_scale

__all__ = ["read_mesh", "write_mesh", "read_surface", "SURFACE_EXTENSIONS"]

#: extensions written as the boundary surface only (formats for triangle surfaces)
SURFACE_EXTENSIONS: tuple[str, ...] = (".stl", ".obj", ".ply", ".off")

_HIGHER_ORDER = ("tetra10", "tetra20", "tetra35")
_OTHER_SOLIDS = ("hexahedron", "wedge", "pyramid", "hexahedron20", "hexahedron27", "wedge15", "pyramid13")


def _read_meshio(path: Path):
    import meshio

    if not path.exists():
        raise FileNotFoundError(f"mesh file {str(path)!r} does not exist")
    fmt = path.suffix.lower() or "(no extension)"
    if path.is_file() and path.stat().st_size == 0:
        raise MeshError(f"cannot read {str(path)!r}: the file is empty; re-export the mesh (format {fmt})")
    try:
        with warnings.catch_warnings():
            # meshio's STL reader tests "is it binary?" with a uint32 product that overflows
            # harmlessly on ASCII files (then reads them as ASCII); silence only that warning
            warnings.filterwarnings("ignore", message="overflow encountered", category=RuntimeWarning)
            return meshio.read(str(path))
    except meshio.ReadError as e:
        raise MeshError(f"cannot read {str(path)!r} as {fmt}: {e}; supported are the formats meshio reads (VTU, VTK, "
                        "Gmsh .msh, MEDIT .mesh, Abaqus .inp, STL, OBJ, PLY, ...), chosen by the extension") from e
    # meshio calls sys.exit(1) on some truncated files (e.g. a short binary VTU), which escapes
    # `except Exception`: a bad file must not end the interpreter.
    except (Exception, SystemExit) as e:  # noqa: BLE001 - meshio raises many kinds for malformed files
        detail = f"{type(e).__name__}: {e}" if not isinstance(e, SystemExit) else "the reader gave up"
        err = MeshError(f"cannot read {str(path)!r}: the file is truncated or malformed for its format {fmt} "
                        f"({detail}); re-export it, or rename it if the extension does not match its content")
        err.hint = "check the file with `viscera mesh check FILE --units mm` after re-exporting it"
        raise err from None


def _cells(m: Any, kind: str) -> np.ndarray:
    blocks = [np.asarray(c.data, dtype=np.int64) for c in m.cells if c.type == kind]
    return np.concatenate(blocks) if blocks else np.zeros((0, {"tetra": 4, "triangle": 3}[kind]), dtype=np.int64)


def _points3(m: Any, path: Path) -> np.ndarray:
    p = np.asarray(m.points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] not in (2, 3):
        raise MeshError(f"{str(path)!r}: points have shape {p.shape}; expected (n, 3) coordinates")
    if p.shape[1] == 2:
        raise MeshError(f"{str(path)!r} is a 2D mesh (points have 2 coordinates); viscera needs a 3D solid")
    return p


def read_surface(path: str | os.PathLike[str], units: str = "mm") -> tuple[np.ndarray, np.ndarray]:
    """The triangles of a surface file: ``(vertices [m], triangles)`` (no checks)."""
    scale = length_scale(units)
    path = Path(path)
    m = _read_meshio(path)
    tri = _cells(m, "triangle")
    if len(tri) == 0:
        types = sorted({c.type for c in m.cells}) or ["none"]
        raise MeshError(f"{str(path)!r} has no triangles (cell types: {', '.join(types)})")
    return _points3(m, path) * scale, tri


def _unknown_repairs(repair: Iterable[str]) -> list[str]:
    opts = list(repair)
    bad = [r for r in opts if r not in REPAIRS]
    if bad:
        raise ValueError(f"unknown repair option(s) {bad}; the repairs are {', '.join(REPAIRS)}")
    return opts


def _surface_to_mesh(vertices: np.ndarray, tri: np.ndarray, path: Path, units: str, target_size: float | None,
                     mesher: str, repairs: list[str]) -> tuple[MeshData, list[str]]:
    """Checks (and, where asked, repairs) a triangle surface, then tetrahedralises it."""
    from viscera.meshing.tetrahedralise import tetrahedralise

    scale = length_scale(units)
    done: list[str] = []
    # unreferenced vertices do not change the surface; meshers ignore them
    used = np.unique(tri)
    if len(used) < len(vertices) and (tri.min() >= 0 and tri.max() < len(vertices)):
        new = np.full(len(vertices), -1, dtype=np.int64)
        new[used] = np.arange(len(used))
        vertices, tri = vertices[used], new[tri]
    problems = check_surface(vertices, tri)
    kinds = {p.kind for p in problems}
    if "keep-largest" in repairs and "disconnected" in kinds and not kinds & {"open-surface", "non-manifold"}:
        n_comp, lab = surface_components(len(vertices), tri)
        oriented = orient_surface(vertices, tri)
        from viscera.meshing.surface import enclosed_volume

        vols = [abs(enclosed_volume(vertices, oriented[lab == k])) for k in range(n_comp)]
        keep = int(np.argmax(vols))
        tri = tri[lab == keep]
        done.append(f"keep-largest: kept the largest of {n_comp} surface pieces ({len(tri)} triangles)")
        problems = check_surface(vertices, tri)
        kinds = {p.kind for p in problems}
    if "reorient" in repairs and kinds & {"inconsistent-orientation", "inside-out"}:
        tri = orient_surface(vertices, tri)
        done.append("reorient: made the surface triangles consistently outward oriented")
        problems = check_surface(vertices, tri)
    if problems:
        raise MeshCheckError(problems, source=f"the surface {str(path)!r}")
    p = vertices[tri]
    mean_edge = float(np.linalg.norm(p[:, [1, 2, 0]] - p, axis=2).mean())
    size_m = mean_edge if target_size is None else float(target_size) * scale
    if target_size is not None and not (np.isfinite(size_m) and size_m > 0):
        raise ValueError(f"target size {target_size!r} {units} must be a positive length")
    mesh = tetrahedralise(vertices, tri, size_m, mesher)
    return mesh, done


def read_mesh(path: str | os.PathLike[str], units: str = "mm", *, target_size: float | None = None,
              mesher: str = "netgen", repair: Iterable[str] = ()) -> MeshData:
    """Reads a tetrahedral mesh, or a closed triangle surface that is then tetrahedralised.

    ``units`` (mm, cm, m) are those of the file's coordinates. Volume meshes: the ``tetra`` cells
    are taken, lower-dimensional cells ignored; quadratic tetrahedra (``tetra10``) are refused
    with a hint. Surfaces (no tetrahedra but triangles): checked with
    :func:`~viscera.meshing.surface.check_surface`, then meshed by ``mesher`` (netgen or gmsh) at
    ``target_size`` (in ``units``; default: the mean surface edge length). The mesh is then
    checked with :func:`~viscera.meshing.quality.check_mesh`.

    ``repair`` names repairs that may be applied where needed (``"reorient"``,
    ``"drop-unreferenced"``, ``"keep-largest"``); each applied one is listed in
    ``info["repairs"]``. Remaining errors raise :class:`MeshCheckError` (a ``viscera.MeshError``)
    listing each problem and its fix; warnings (slivers) go to ``info["warnings"]``.
    """
    scale = length_scale(units)
    repairs = _unknown_repairs(repair)
    path = Path(path)
    m = _read_meshio(path)
    types = sorted({c.type for c in m.cells})
    tets = _cells(m, "tetra")
    info: dict[str, Any] = {"source": str(path), "units": units}
    done: list[str] = []
    if len(tets) == 0:
        higher = [t for t in types if t in _HIGHER_ORDER]
        if higher:
            raise MeshError(f"{str(path)!r} has quadratic tetrahedra ({', '.join(higher)}); viscera uses linear "
                            "tetrahedra: export tet4 elements (e.g. gmsh -order 1, or 'Mesh.ElementOrder = 1')")
        tri = _cells(m, "triangle")
        if len(tri) == 0:
            solids = [t for t in types if t in _OTHER_SOLIDS]
            hint = (f"it has {', '.join(solids)} cells: split them into tetrahedra with your mesher" if solids else
                    "export a tetrahedral mesh or a closed triangle surface")
            raise MeshError(f"{str(path)!r} has no tetrahedra and no triangles (cell types: "
                            f"{', '.join(types) or 'none'}); {hint}")
        mesh, done = _surface_to_mesh(_points3(m, path) * scale, tri, path, units, target_size, mesher, repairs)
        info.update(mesh.info)
        info["source_kind"] = "surface"
    else:
        if target_size is not None:
            raise ValueError(f"{str(path)!r} is already a tetrahedral mesh; target_size (--size) applies only to "
                             "surfaces, drop it (or import the boundary surface to remesh)")
        mesh = MeshData(_points3(m, path) * scale, tets)
        info["source_kind"] = "tetrahedra"
        ignored = [t for t in types if t != "tetra"]
        if ignored:
            info["ignored_cells"] = ignored
    problems = check_mesh(mesh)
    wanted = {p.repair for p in problems if p.severity == "error" and p.repair in repairs}
    if wanted:
        mesh, more = repair_mesh(mesh, [r for r in REPAIRS if r in wanted])
        done += more
        problems = check_mesh(mesh)
    errors = [p for p in problems if p.severity == "error"]
    if errors:
        raise MeshCheckError(errors, source=f"the mesh {str(path)!r}")
    if done:
        info["repairs"] = done
    warnings = [str(p) for p in problems if p.severity == "warning"]
    if warnings:
        info["warnings"] = warnings
    return MeshData(mesh.points, mesh.tets, info)


def write_mesh(path: str | os.PathLike[str], mesh: MeshData, units: str = "mm") -> None:
    """Writes ``mesh`` with meshio in the format given by the extension, coordinates in ``units``.

    Surface formats (``.stl``, ``.obj``, ``.ply``, ``.off``) get the outward-oriented boundary
    triangles; all others the tetrahedra.
    """
    import meshio

    scale = length_scale(units)
    path = Path(path)
    ext = "".join(path.suffixes[-2:]) if path.suffix == ".gz" else path.suffix
    ext = ext.lower()
    if ext not in meshio.extension_to_filetypes:
        known = ", ".join(sorted(e for e in meshio.extension_to_filetypes if e != ".svg"))
        raise ValueError(f"cannot write {str(path)!r}: unknown extension {ext or '(none)'!r}; use one of {known}")
    if not path.parent.exists():
        raise FileNotFoundError(f"the folder {str(path.parent)!r} does not exist; create it first")
    pts = mesh.points / scale
    if ext in SURFACE_EXTENSIONS:
        tri = boundary_triangles(mesh)
        used = np.unique(tri)
        new = np.full(mesh.n_nodes, -1, dtype=np.int64)
        new[used] = np.arange(len(used))
        # PLY stores 32-bit indices (meshio would warn and cast)
        out = meshio.Mesh(pts[used], [("triangle", new[tri].astype(np.int32))])
    else:
        out = meshio.Mesh(pts, [("tetra", mesh.tets)])
    try:
        if ext == ".stl":
            meshio.write(str(path), out, binary=True)  # compact; float32 is ample for a surface
        else:
            meshio.write(str(path), out)
    except Exception as e:  # noqa: BLE001 - meshio raises format-specific errors
        raise ValueError(f"cannot write {str(path)!r} ({type(e).__name__}: {e}); try .vtu or .msh") from e
