"""`viscera mesh`: make the liver phantom, import, check and convert meshes.

    viscera mesh phantom [--level N] [--regenerate] -o OUT [--units mm]
    viscera mesh import IN -o OUT [--units mm] [--size S] [--mesher netgen|gmsh]
                        [--reorient] [--drop-unreferenced] [--keep-largest]
    viscera mesh check IN [--units mm]          (exit code 1 when the mesh has errors)
    viscera mesh convert IN OUT [--units mm] [--out-units mm]

Files are in mm unless ``--units``/``--out-units`` say otherwise; inside, everything is SI.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

_UNITS = ("mm", "cm", "m")


def register(sub: argparse._SubParsersAction) -> None:
    """Adds the `mesh` subcommand and its actions."""
    p = sub.add_parser("mesh", help="make the liver phantom, import, check and convert tetrahedral meshes",
                       description="Organ meshes: the built-in liver phantom, import of volume meshes and closed "
                       "surfaces (tetrahedralised), quality checks with explicit repairs, format conversion.")
    acts = p.add_subparsers(dest="action", metavar="ACTION", required=True)

    ph = acts.add_parser("phantom", help="write the built-in liver phantom (the shipped mesh, or --regenerate)")
    ph.add_argument("--level", type=int, default=0,
                    help="resolution [-]: -1 coarse (~1000 nodes), 0 paper size (default, ~3700 nodes), 1 and 2 finer")
    ph.add_argument("--regenerate", action="store_true",
                    help="run the netgen generator instead of writing the shipped mesh [-] (seconds to a minute; "
                    "the result can differ slightly between machines)")
    ph.add_argument("-o", "--output", required=True, help="output mesh file [path]; format from the extension "
                    "(.vtu, .msh, .vtk, .mesh, .inp; .stl/.obj/.ply write the surface)")
    ph.add_argument("--units", default="mm", choices=_UNITS, help="length unit of the output file [mm|cm|m]")
    ph.set_defaults(func=run)

    im = acts.add_parser("import", help="import a tetrahedral mesh or tetrahedralise a closed surface")
    im.add_argument("input", help="input file [path]: any volume mesh meshio reads, or a closed triangle surface "
                    "(STL, OBJ, PLY, VTK polydata)")
    im.add_argument("-o", "--output", required=True, help="output mesh file [path] (written in --units)")
    im.add_argument("--units", default="mm", choices=_UNITS, help="length unit of the input and output files [mm|cm|m]")
    im.add_argument("--size", type=float, default=None,
                    help="target element size for surfaces [in --units]; default: the mean surface edge length")
    im.add_argument("--mesher", default="netgen", choices=("netgen", "gmsh"),
                    help="tetrahedral mesher for surfaces [-]: netgen (default, LGPL) or gmsh (GPL, optional)")
    im.add_argument("--reorient", action="store_true",
                    help="repair [-]: swap two nodes of inverted tetrahedra / reorient surface triangles")
    im.add_argument("--drop-unreferenced", action="store_true",
                    help="repair [-]: remove nodes that belong to no tetrahedron and renumber")
    im.add_argument("--keep-largest", action="store_true",
                    help="repair [-]: keep only the largest connected piece")
    im.set_defaults(func=run)

    ck = acts.add_parser("check", help="print the quality report; exit code 1 if the mesh has errors")
    ck.add_argument("input", help="mesh file [path]")
    ck.add_argument("--units", default="mm", choices=_UNITS, help="length unit of the file and the report [mm|cm|m]")
    ck.set_defaults(func=run)

    cv = acts.add_parser("convert", help="convert between mesh formats and units")
    cv.add_argument("input", help="input mesh file [path]")
    cv.add_argument("output", help="output mesh file [path]; format from the extension")
    cv.add_argument("--units", default="mm", choices=_UNITS, help="length unit of the input file [mm|cm|m]")
    cv.add_argument("--out-units", default=None, choices=_UNITS,
                    help="length unit of the output file [mm|cm|m]; default: the same as --units")
    cv.set_defaults(func=run)


#: rough duration [s] of generating each phantom level on one idle core, for the progress bar
_EXPECTED_S = {-1: 4.0, 0: 10.0, 1: 25.0, 2: 60.0}


def _with_progress(desc: str, expected_s: float, job, *args, **kwargs):
    """Runs ``job`` in a thread while a progress bar ticks once a second. Meshers report no
    progress, so the bar counts elapsed seconds against ``expected_s`` [s], a rough estimate
    (it stops just short of the end until the job is done)."""
    from viscera.progress import progress

    result: dict = {}

    def target() -> None:
        try:
            result["value"] = job(*args, **kwargs)
        except BaseException as e:  # noqa: BLE001 - re-raised in the caller's thread
            result["error"] = e

    worker = threading.Thread(target=target, daemon=True)
    t0 = time.monotonic()
    worker.start()
    total = max(float(expected_s), 2.0)
    with progress(total=total, desc=desc, unit="s") as p:
        while worker.is_alive():
            worker.join(timeout=1.0)
            shown = min(time.monotonic() - t0, 0.95 * total)
            if shown - p.n >= 1.0:
                p.update(shown - p.n)
        p.write(f"{desc}: done in {time.monotonic() - t0:.1f} s")
    if "error" in result:
        raise result["error"]
    return result["value"]


def _summary(mesh, units: str) -> str:
    import numpy as np

    from viscera.units import length_scale

    s = length_scale(units)
    ext = " x ".join(f"{v / s:.4g}" for v in np.ptp(mesh.points, axis=0))
    return f"{mesh.n_nodes} nodes, {mesh.n_tets} tetrahedra, {ext} {units}"


def run(args: argparse.Namespace) -> int:
    """Runs `viscera mesh ACTION`."""
    from viscera.cli import CliError
    from viscera.meshing import MeshCheckError, liver_phantom, quality_report, read_mesh, write_mesh

    if args.action == "phantom":
        if args.level not in _EXPECTED_S:
            raise CliError(f"phantom level {args.level} does not exist; use one of {sorted(_EXPECTED_S)}",
                           hint="-1 coarse (fast tests), 0 the paper's size, 1 and 2 finer")
        if args.regenerate:
            mesh = _with_progress(f"generating liver phantom level {args.level}", _EXPECTED_S[args.level],
                                  liver_phantom, args.level, regenerate=True)
        else:
            mesh = liver_phantom(args.level)  # the shipped mesh: read, no meshing
        write_mesh(args.output, mesh, units=args.units)
        print(f"wrote {args.output}: {_summary(mesh, args.units)} (sha256 {mesh.sha256()[:16]})")
        return 0

    if args.action == "import":
        if not Path(args.input).exists():
            raise CliError(f"input file {args.input!r} does not exist")
        repairs = [name for name, on in (("reorient", args.reorient), ("drop-unreferenced", args.drop_unreferenced),
                                         ("keep-largest", args.keep_largest)) if on]
        try:
            mesh = _with_progress(f"importing {Path(args.input).name}", 30.0, read_mesh, args.input, args.units,
                                  target_size=args.size, mesher=args.mesher, repair=repairs)
        except MeshCheckError as e:
            fixes = sorted({f"--{p.repair}" for p in e.problems if p.repair})
            hint = (f"rerun with {' '.join(fixes)} to repair what can be repaired" if fixes
                    else "these cannot be repaired automatically; fix or remesh the input")
            raise CliError(str(e), hint=hint) from None
        for line in mesh.info.get("repairs", []):
            print(f"repaired: {line}")
        for line in mesh.info.get("warnings", []):
            print(line, file=sys.stderr)
        write_mesh(args.output, mesh, units=args.units)
        print(f"wrote {args.output}: {_summary(mesh, args.units)}")
        return 0

    if args.action == "check":
        from viscera.meshing.data import MeshData
        from viscera.meshing.io import _cells, _points3, _read_meshio
        from viscera.units import length_scale

        path = Path(args.input)
        m = _read_meshio(path)
        tets = _cells(m, "tetra")
        if len(tets) == 0:
            from viscera.meshing import check_surface

            tri = _cells(m, "triangle")
            if len(tri) == 0:
                raise CliError(f"{args.input!r} has no tetrahedra and no triangles",
                               hint="check a volume mesh or a closed triangle surface")
            problems = check_surface(_points3(m, path) * length_scale(args.units), tri)
            print(f"surface {args.input}: {len(m.points)} vertices, {len(tri)} triangles")
            for p in problems:
                print(f"  {p}" + (f" [repair: {p.repair}]" if p.repair else ""))
            print("  no problems: ready to be tetrahedralised (viscera mesh import)" if not problems else "")
            return 1 if problems else 0
        mesh = MeshData(_points3(m, path) * length_scale(args.units), tets, {"source": str(path)})
        try:
            report = quality_report(mesh)
        except MeshCheckError as e:
            print(str(e))
            return 1
        print(f"mesh {args.input}")
        print(report.format(args.units))
        return 0 if report.ok else 1

    if args.action == "convert":
        out_units = args.out_units or args.units
        try:
            mesh = read_mesh(args.input, args.units)
        except MeshCheckError as e:
            raise CliError(str(e), hint="use `viscera mesh import` with the repair options") from None
        write_mesh(args.output, mesh, units=out_units)
        print(f"wrote {args.output}: {_summary(mesh, out_units)}")
        return 0

    raise CliError(f"unknown action {args.action!r}")  # argparse prevents this
