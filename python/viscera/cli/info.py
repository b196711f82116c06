"""`viscera info`: describe a mesh, material, experiment or result file.

What it recognises, in this order:

* a built-in experiment name (``paper-creep``) or material preset (``liver``);
* a folder: a results folder (``summary.json`` or a checkpoint of an unfinished run), or a
  snapshot store (Zarr: ``zarr.json`` / ``.zgroup``, described by ``viscera.rom.store``);
* ``*.vrom``: a reduced model (``viscera.rom.reduced_model``);
* ``*.toml``: a material file (``format = "viscera-material"``) or an experiment file;
* ``*.json``: an experiment summary or history;
* ``*.pvd``: a field time series (its frames and times);
* anything else meshio reads (``.vtu``, ``.vtk``, ``.msh``, ``.mesh``, ``.inp``, ``.stl``, ...):
  a mesh, described by its quality report (``viscera.meshing.quality_report``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

_KINDS_HINT = ("give a mesh file, a material or experiment .toml, a results folder or summary.json, "
               "a snapshot store folder or a .vrom reduced model")


def register(sub: argparse._SubParsersAction) -> None:
    """Adds the `info` subcommand."""
    p = sub.add_parser("info", help="describe a mesh, material, experiment or result file",
                       description="Describe a mesh (quality report), a material (parameters, moduli, g_inf), an "
                                   "experiment (what it does), a results folder or summary.json (key numbers), a "
                                   "snapshot store or a reduced model (.vrom).")
    p.add_argument("file", metavar="FILE", help="[path or name] the file or folder to describe")
    p.add_argument("--units", choices=["mm", "cm", "m"], default="mm",
                   help="[mm|cm|m] length unit of a mesh file's coordinates, also used for the report (default mm)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs `viscera info`: prints the description of ``args.file``."""
    print(describe(args.file, units=args.units))
    return 0


def describe(name: str | Path, units: str = "mm") -> str:
    """The description ``viscera info`` prints for ``name`` (a path or a built-in name)."""
    from viscera.cli import CliError
    from viscera.experiments import BUILTINS, builtin
    from viscera.materials import PRESETS, preset

    text = str(name)
    if text in BUILTINS:
        return describe_experiment(builtin(text).to_dict(), f"built-in experiment {text}")
    if text in PRESETS:
        return describe_material(preset(text).to_dict(), f"material preset {text}")
    path = Path(name)
    if not path.exists():
        raise CliError(f"{path} does not exist", hint=_KINDS_HINT)
    if path.is_dir():
        if (path / "summary.json").is_file() or (path / "checkpoint.npz").is_file():
            return describe_results(path)
        if (path / "zarr.json").is_file() or (path / ".zgroup").is_file():
            return _rom("viscera.rom.store", path, "snapshot store")
        raise CliError(f"{path} is a folder but neither a results folder nor a snapshot store", hint=_KINDS_HINT)
    suffix = path.suffix.lower()
    if suffix == ".vrom":
        return _rom("viscera.rom.reduced_model", path, "reduced model")
    if suffix == ".toml":
        from viscera.tomlfile import read_toml

        doc = read_toml(path, "TOML file", CliError)
        if doc.get("format") == "viscera-material":
            from viscera.materials import from_dict

            return describe_material(from_dict(doc, str(path)).to_dict(), str(path))
        if "experiment" in doc:
            from viscera.experiments import load_experiment

            return describe_experiment(load_experiment(path).to_dict(), str(path))
        raise CliError(f"{path}: a TOML file but neither a viscera material nor an experiment", hint=_KINDS_HINT)
    if suffix == ".json":
        from viscera.experiments.outputs import HISTORY_FORMAT, SUMMARY_FORMAT

        try:
            doc = json.loads(path.read_bytes().decode("utf-8"))
        except UnicodeDecodeError:
            raise CliError(f"{path}: not a text file (not UTF-8), so not a viscera JSON file", hint=_KINDS_HINT) from None
        except (json.JSONDecodeError, RecursionError) as e:
            raise CliError(f"{path}: not valid JSON ({type(e).__name__}: {e})", hint=_KINDS_HINT) from None
        fmt = doc.get("format") if isinstance(doc, dict) else None
        if fmt == SUMMARY_FORMAT:
            return describe_summary(doc, str(path))
        if fmt == HISTORY_FORMAT:
            return _describe_history(doc, str(path))
        raise CliError(f"{path}: JSON of unknown type (format = {fmt!r})", hint=_KINDS_HINT)
    if suffix == ".pvd":
        return _describe_pvd(path)
    return describe_mesh(path, units)


# ----------------------------------------------------------------------------------------------


def _rom(module: str, path: Path, what: str) -> str:
    import importlib

    from viscera.cli import CliError

    try:
        mod = importlib.import_module(module)
        fn = mod.describe
    except (ImportError, AttributeError):
        raise CliError(f"{path} looks like a {what}, but {module}.describe is not available in this build") from None
    return str(fn(path))


def describe_mesh(path: Path, units: str = "mm") -> str:
    """Quality report of a mesh file (``viscera.meshing.read_mesh`` + ``quality_report``)."""
    from viscera.cli import CliError

    try:
        from viscera.meshing import quality_report, read_mesh
    except ImportError:
        raise CliError(f"{path}: mesh reports need viscera.meshing (read_mesh, quality_report), "
                       "which is not available in this build") from None
    try:
        mesh = read_mesh(path, units=units)
    except (ValueError, OSError, KeyError) as e:
        # meshio raises ReadError (an Exception) or KeyError for unknown formats
        raise CliError(f"{path}: unknown file type or unreadable mesh ({' '.join(str(e).split())})",
                       hint=_KINDS_HINT) from None
    except Exception as e:
        if type(e).__name__ == "ReadError":
            raise CliError(f"{path}: unknown file type ({e})", hint=_KINDS_HINT) from None
        raise
    head = f"mesh {path}: {mesh.n_nodes} nodes, {mesh.n_tets} tetrahedra, sha256 {mesh.sha256()[:16]}"
    return head + "\n" + quality_report(mesh).format(units=units)


def describe_material(doc: dict[str, Any], source: str) -> str:
    """Parameters, initial shear and bulk moduli, Prony series and g_inf of a material document."""
    from viscera.materials import from_dict

    spec = from_dict(doc, source)
    m, prony = spec.material(), spec.prony()
    lines = [f"material {spec.name} ({source}): {spec.law}, volumetric {spec.volumetric}, "
             f"density {spec.density_kg_m3:g} kg/m^3"]
    p = spec.parameters
    if spec.law == "reduced_polynomial":
        c = p["coefficients_pa"]
        names = ", ".join(f"C{i + 1}0" for i in range(len(c)))
        lines.append(f"  {names} = {', '.join(f'{x:g}' for x in c)} Pa")
    else:
        lines.append("  " + ", ".join(f"{k} = {v:g}" for k, v in p.items() if isinstance(v, (int, float))))
    mu, kappa = m.shear_modulus, m.bulk_modulus
    nu = (3 * kappa - 2 * mu) / (2 * (3 * kappa + mu))
    lines.append(f"  initial shear modulus mu = {mu:.6g} Pa, bulk modulus kappa = {kappa:.6g} Pa "
                 f"(kappa/mu = {kappa / mu:.4g}, Poisson ratio {nu:.5f})")
    lines.append("  nearly incompressible: the default element is tet4anp (locking-free)" if m.nearly_incompressible
                 else "  compressible: the default element is tet4")
    if prony is None:
        lines.append("  no viscoelasticity (purely hyperelastic)")
    else:
        terms = " + ".join(f"{g:.4g} exp(-t/{tau:.4g} s)" for g, tau in prony.terms)
        lines.append(f"  QLV relaxation G(t) = {prony.g_inf:.4f} + {terms}")
        lines.append(f"  g_inf = {prony.g_inf:.4f}: long-term moduli = g_inf x instantaneous; "
                     f"small-load creep ratio limit 1/g_inf = {1 / prony.g_inf:.4f}")
    if spec.fit:
        lines.append("  fit: " + ", ".join(f"{k} = {v}" for k, v in spec.fit.items() if not isinstance(v, (dict, list))))
    return "\n".join(lines)


def describe_experiment(doc: dict[str, Any], source: str) -> str:
    """What an experiment does: kind, mesh, material, supports, load, times, records."""
    from viscera.experiments import ExperimentSpec

    spec = ExperimentSpec.from_dict(doc, source, Path(source).parent if Path(source).exists() else None)
    ld, rec = spec.load, spec.record
    lines = [f"experiment {spec.name} ({source}): {spec.kind}"]
    if spec.description:
        lines.append(f"  {spec.description}")
    lines.append(f"  mesh: {spec.mesh.describe()}" + (f" (sha256 {spec.mesh.sha256[:16]})" if spec.mesh.sha256 else ""))
    mat = f"preset {spec.material_preset}" if spec.material_preset else f"file {spec.material_file}"
    lines.append(f"  material: {mat}; element {spec.element or 'engine default'}")
    lines.append(f"  fixed: {_table(spec.fixed)}")
    where = f"node {_table(ld.node)}" + (f", patch radius {ld.patch_radius_mm:g} mm" if ld.patch_radius_mm else "")
    d = [round(x, 4) for x in ld.direction]
    if spec.kind == "relaxation":
        lines.append(f"  load: displacement {ld.displacement_mm:g} mm along {d} at t = 0, held; {where}")
    elif spec.kind == "ramp":
        lines.append(f"  load: force ramped 0 -> {ld.force_N:g} N in {ld.ramp_s:g} s along {d}, then held; {where}")
    else:
        lines.append(f"  load: force {ld.force_N:g} N along {d} from t = 0, held; {where}")
    lines.append(f"  time: {spec.duration_s:g} s in {spec.n_steps} steps of {spec.dt_s:g} s")
    roi = f"the nearest {rec.roi_max_nodes}" if rec.roi_max_nodes else "all"
    lines.append(f"  records: the loaded node and {roi} neighbours within {rec.roi_radius_mm:g} mm; "
                 + (f"fields every {rec.fields_every} steps" if rec.fields_every else "no fields")
                 + f"; checkpoint every {rec.checkpoint_every} steps")
    return "\n".join(lines)


def _table(t: dict[str, Any]) -> str:
    return "{ " + ", ".join(f"{k} = {v}" for k, v in t.items()) + " }"


def describe_results(path: Path) -> str:
    """A results folder: its summary, or the state of an unfinished run from its checkpoint."""
    if (path / "summary.json").is_file():
        return describe_summary(json.loads((path / "summary.json").read_text()), str(path))
    import numpy as np

    from viscera.experiments.run import CHECKPOINT, read_checkpoint

    data, meta = read_checkpoint(path / CHECKPOINT)
    t = float(data["time"][-1]) if "time" in data and data["time"].size else 0.0
    return (f"results {path}: an unfinished run, checkpoint at step {meta['step']} (t = {t:g} s); "
            f"continue with: viscera simulate {path / 'inputs.toml'} --out {path} --resume")


def describe_summary(s: dict[str, Any], source: str) -> str:
    """Key numbers of an experiment's ``summary.json``."""
    m, ld, tm, r = s["mesh"], s["load"], s["time"], s["results"]
    state = "complete" if s["complete"] else f"incomplete, stopped by {s.get('stopped_by')}"
    lines = [f"results {s['name']} ({source}): {s['kind']}, {state}"]
    lines.append(f"  mesh {m['source']}: {m['nodes']} nodes, {m['tets']} tetrahedra, {m['free_dofs']} free dofs, "
                 f"element {m['element']} (sha256 {m['sha256'][:16]})")
    mat = s["material"]
    lines.append(f"  material {mat['name']} ({mat['law']}): mu = {mat['shear_modulus_Pa']:.4g} Pa, "
                 f"kappa = {mat['bulk_modulus_Pa']:.4g} Pa, g_inf = {mat['g_inf']:.4f}")
    amount = (f"{ld['displacement_mm']:g} mm" if "displacement_mm" in ld else f"{ld['force_N']:g} N"
              + (f" (ramp {ld['ramp_s']:g} s)" if "ramp_s" in ld else ""))
    pos = ", ".join(f"{x:.1f}" for x in ld["position_mm"])
    lines.append(f"  load {amount} at node {ld['node']} ([{pos}] mm) on {ld['loaded_nodes']} node(s); "
                 f"{s['fixed_nodes']} nodes fixed")
    reached = "none" if tm["final_time_s"] is None else f"{tm['final_time_s']:g}"
    lines.append(f"  time {reached} of {tm['duration_s']:g} s, {tm['steps_done']} of {tm['steps']} steps "
                 f"of {tm['dt_s']:g} s")
    g = mat["g_inf"]
    if s["kind"] == "creep" and r:
        lines.append(f"  loaded node |u|: {r['instantaneous_mm']:.4g} mm instantaneous -> {r['final_mm']:.4g} mm; "
                     f"creep ratio {_f(r['creep_ratio'])} (1/g_inf = {1 / g:.4f}; {_pct(r['creep_ratio_over_limit'])} of it)")
    elif s["kind"] == "relaxation" and r:
        lines.append(f"  reaction: {r['reaction_instantaneous_N']:.4g} N instantaneous -> {r['reaction_final_N']:.4g} N; "
                     f"ratio {_f(r['relaxation_ratio'])} (g_inf = {g:.4f})")
    elif r:
        lines.append(f"  {r['force_final_N']:.4g} N: |u| = {r['displacement_at_ramp_end_mm']:.4g} mm at the end of the "
                     f"ramp, {r['final_mm']:.4g} mm at the end; secant stiffness {_f(r['secant_stiffness_N_per_mm'])} N/mm")
    it, ti = s["newton_iterations"], s["solver_timings_s"]
    lines.append(f"  Newton iterations: {it['total']} in all, {it['max_per_step']} at most per step; wall time "
                 f"{s['wall_time_s']:.2f} s (assembly {ti.get('assembly', 0):.2f} s, factorisation "
                 f"{ti.get('factorisation', 0):.2f} s, solve {ti.get('solve', 0):.2f} s)")
    f = s["files"]
    lines.append(f"  files: {', '.join(str(v) for k, v in f.items() if isinstance(v, str))}"
                 + (f" ({f['frames']} frames)" if f.get("frames") else ""))
    return "\n".join(lines)


def _f(x: Any) -> str:
    return "n/a" if x is None else f"{x:.4f}"


def _pct(x: Any) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def _describe_history(h: dict[str, Any], source: str) -> str:
    t = h["time_s"]
    roles = ", ".join(f"{n} ({r})" for n, r in zip(h["nodes"], h["roles"]))
    return (f"history {source}: {h['kind']}, {len(t)} records from t = {t[0]:g} to {t[-1]:g} s; nodes {roles}"
            if t else f"history {source}: {h['kind']}, empty")


def _describe_pvd(path: Path) -> str:
    from viscera.cli import CliError
    from viscera.experiments.outputs import read_pvd

    try:
        frames = read_pvd(path)
    except Exception as e:  # noqa: BLE001 - any XML problem is "not a PVD index"
        raise CliError(f"{path}: not a readable PVD index ({e})") from None
    missing = [f for _, f in frames if not (path.parent / f).is_file()]
    times = ", ".join(f"{t:g}" for t, _ in frames[:8]) + (", ..." if len(frames) > 8 else "")
    text = f"field series {path}: {len(frames)} frames at t = {times} s"
    return text + (f"; {len(missing)} frame files missing" if missing else "")
