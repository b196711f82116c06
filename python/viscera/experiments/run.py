"""Running an experiment: build the model, step it in time, record, checkpoint, write outputs.

The run is a short list of stages (inputs => outputs):

1. :func:`build` (spec => mesh, material, supports, loaded node(s), recorded nodes, model);
2. ``_prepare`` (output folder => ``inputs.toml`` + ``material.toml`` written, or a checkpoint read);
3. the instantaneous response at t = 0 (``Solver.quasi_static(model, state, 0, dt, ramp_steps)``:
   the load present at t = 0 applied in ``ramp_steps`` increments, no relaxation yet);
4. time steps t_k = k dt carrying the viscoelastic history, each recorded; every
   ``fields_every`` steps a VTU frame, every ``checkpoint_every`` steps a checkpoint;
5. ``_finish`` (history => ``history.csv``, ``history.json``, ``summary.json``, the plot,
   ``fields.pvd``), also after Ctrl-C or a failed step, with ``"complete": false``.

A checkpoint (``checkpoint.npz``) holds the state (``State.to_bytes``) and the history of the
same step, written atomically, so ``resume=True`` continues exactly where the run stopped and
yields the same history as an uninterrupted run.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

import viscera as vc
from viscera.experiments import outputs as out_
from viscera.experiments.spec import ExperimentError, ExperimentSpec, dumps_toml
from viscera.materials import MaterialSpec, load_material, preset
from viscera.meshing.data import MeshData

CHECKPOINT = "checkpoint.npz"
MM = 1e-3  # metres per mm


# ----------------------------------------------------------------------------------------------
# Stage 1: the model


@dataclass
class Setup:
    """Everything built from a spec (SI units). ``loaded`` are the nodes carrying the load
    (the node itself, or the patch's nodes); ``record`` the recorded nodes, the loaded node first;
    ``patch_faces`` the boundary triangles of a probe patch (``None`` for a single node)."""

    spec: ExperimentSpec
    mesh_data: MeshData
    mesh: vc.Mesh
    material_spec: MaterialSpec
    material: vc.Material
    prony: vc.Prony | None
    model: vc.Model
    fixed: NDArray[np.int64]
    node: int
    loaded: NDArray[np.int64]
    patch_faces: NDArray[np.int64] | None
    patch_area_m2: float
    record: NDArray[np.int64]
    roles: list[str]
    direction: NDArray[np.float64]
    time_function: vc.TimeFunction

    def load_magnitude(self, t: float) -> float:
        """Applied force [N] at time ``t`` (creep, ramp; 0 for relaxation)."""
        f = self.spec.load.force_N
        return 0.0 if f is None else float(f * self.time_function(t))


def load_mesh(spec: ExperimentSpec) -> MeshData:
    """The experiment's mesh (phantom, file or box) in metres; checks ``[mesh] sha256`` if given."""
    src = spec.mesh
    if src.phantom is not None:
        try:
            from viscera.meshing import liver_phantom
        except ImportError as e:
            raise ExperimentError(f"the liver phantom is not available in this build ({e}); "
                                  "use [mesh] box = {...} or file = \"...\"") from None
        mesh = liver_phantom(level=src.phantom)
    elif src.file is not None:
        if not src.file.exists():
            raise ExperimentError(f"{spec.source}: [mesh] file {src.file} does not exist")
        try:
            from viscera.meshing import read_mesh
        except ImportError as e:
            if src.file.suffix.lower() != ".vtu":
                raise ExperimentError(f"mesh import (viscera.meshing.read_mesh) is not available in this build "
                                      f"({e}); only .vtu meshes can be read") from None
            mesh = _read_vtu(src.file, src.units)
        else:
            mesh = read_mesh(src.file, units=src.units)
    else:
        core = vc.Mesh.box_grid(list(src.box_cells), [s * MM for s in src.box_size_mm])
        mesh = MeshData.from_core(core, {"generator": "box_grid", "cells": list(src.box_cells),
                                         "size_mm": list(src.box_size_mm)})
    if src.sha256 and mesh.sha256() != src.sha256:
        raise ExperimentError(
            f"{spec.source}: the mesh ({src.describe()}) is not the one this experiment was set up with "
            f"(sha256 {mesh.sha256()[:12]}... instead of {src.sha256[:12]}...); the mesher or its version may "
            "differ. Remove sha256 from [mesh] to accept the new mesh."
        )
    return mesh


def _read_vtu(path: Path, units: str) -> MeshData:
    """The tetrahedra of a VTU file (used only without viscera.meshing)."""
    import meshio

    from viscera.units import length_scale

    m = meshio.read(path)
    blocks = [c.data for c in m.cells if c.type == "tetra"]
    if not blocks:
        raise ExperimentError(f"{path} holds no tetrahedra")
    return MeshData(np.asarray(m.points, dtype=np.float64) * length_scale(units), np.vstack(blocks).astype(np.int64),
                    {"source": str(path)})


def load_material_spec(spec: ExperimentSpec) -> MaterialSpec:
    """The material: a preset or a material file."""
    if spec.material_preset:
        return preset(spec.material_preset)
    return load_material(spec.material_file)


def _select(mesh: MeshData, table: dict[str, Any], what: str) -> NDArray[np.int64]:
    from viscera import regions as _regions

    try:
        nodes = _regions.select(mesh, table, units="mm")
    except (ValueError, LookupError, TypeError) as e:
        raise ExperimentError(f"{what} = {table!r}: {e}") from None
    return np.unique(np.asarray(nodes, dtype=np.int64))


def build(spec: ExperimentSpec, mesh: MeshData | None = None) -> Setup:
    """Builds the model of ``spec`` (``mesh`` overrides the spec's mesh source, e.g. to reuse one).

    Raises :class:`ExperimentError` when a region selects nothing, the load node is ambiguous or
    fixed, or the probe patch is smaller than the mesh spacing."""
    mesh = load_mesh(spec) if mesh is None else mesh
    core = mesh.to_core()
    mat_spec = load_material_spec(spec)
    material, prony = mat_spec.material(), mat_spec.prony()
    points = mesh.points

    fixed = _select(mesh, spec.fixed, f"{spec.source}: [boundary] fixed")
    if fixed.size == 0:
        raise ExperimentError(f"{spec.source}: [boundary] fixed = {spec.fixed!r} selects no node; "
                              "without supports the organ floats away (e.g. fixed = { ends = 0.1 })")
    sel = _select(mesh, spec.load.node, f"{spec.source}: [load] node")
    if sel.size != 1:
        raise ExperimentError(
            f"{spec.source}: [load] node = {spec.load.node!r} selects {sel.size} nodes; it must select exactly "
            "one, e.g. { nearest_surface = [x, y, z] } [mm] or { ids = [k] }"
        )
    node = int(sel[0])
    if node in set(fixed.tolist()):
        raise ExperimentError(
            f"{spec.source}: the loaded node {node} (at {np.round(points[node] / MM, 1).tolist()} mm) is fixed by "
            "[boundary] fixed; choose a node away from the supports"
        )
    direction = np.asarray(spec.load.direction, dtype=np.float64)

    # A probe tip: the boundary triangles whose centroid lies within the radius (docs/paper.md: a
    # single-node load is mesh-dependent; a patch converges under refinement).
    faces, area = None, 0.0
    loaded = np.array([node], dtype=np.int64)
    r = spec.load.patch_radius_mm * MM
    if r > 0:
        bf = core.boundary_faces()
        centroid = points[bf].mean(axis=1)
        faces = bf[np.linalg.norm(centroid - points[node], axis=1) <= r]
        if len(faces) == 0:
            spacing = np.linalg.norm(points[bf[:, 0]] - points[bf[:, 1]], axis=1).mean() / MM
            raise ExperimentError(
                f"{spec.source}: [load] patch_radius_mm = {spec.load.patch_radius_mm:g} contains no surface "
                f"triangle around node {node}; use at least ~{spacing:.2g} mm (the surface spacing) or 0 for the node"
            )
        e1, e2 = points[faces[:, 1]] - points[faces[:, 0]], points[faces[:, 2]] - points[faces[:, 0]]
        area = float(0.5 * np.linalg.norm(np.cross(e1, e2), axis=1).sum())
        loaded = np.unique(np.concatenate([faces.ravel(), loaded]))
        clash = np.intersect1d(loaded, fixed)
        if clash.size:
            raise ExperimentError(f"{spec.source}: the load patch touches {clash.size} fixed nodes; "
                                  "move the load away from the supports or reduce patch_radius_mm")

    kind = spec.kind
    loads, dirichlet = [], []
    if kind == "relaxation":
        tf = vc.TimeFunction.step(0.0)
        d = spec.load.displacement_mm * MM * direction
        # The node (or patch) is moved to d in all three directions and held: a rigid probe.
        dirichlet.append(vc.Dirichlet(loaded.tolist(), "xyz", d.tolist(), tf))
    else:
        tf = vc.TimeFunction.step(0.0) if kind == "creep" else vc.TimeFunction.ramp(0.0, spec.load.ramp_s)
        force = spec.load.force_N * direction
        if faces is None:
            loads.append(vc.Load.nodal_force([node], force.tolist(), tf))
        else:
            # Dead traction force / A on the reference patch: its resultant is exactly the force.
            loads.append(vc.Load.traction(faces, (force / area).tolist(), tf))
    model = vc.Model(core, material, element=spec.element, prony=prony, density=mat_spec.density_kg_m3,
                     fixed=fixed.tolist(), dirichlet=dirichlet, loads=loads)

    record, roles = [node], ["loaded"]
    rr = spec.record.roi_radius_mm * MM
    if rr > 0:
        from viscera import regions as _regions

        near = _regions.roi_neighbours(mesh, node, rr)
        near = near[~np.isin(near, fixed)]  # supports do not move: nothing to record
        if spec.record.roi_max_nodes:
            near = near[: spec.record.roi_max_nodes]
        record += near.tolist()
        roles += ["roi"] * len(near)
    return Setup(spec, mesh, core, mat_spec, material, prony, model, fixed, node, loaded, faces, area,
                 np.asarray(record, dtype=np.int64), roles, direction, tf)


# ----------------------------------------------------------------------------------------------
# The run


@dataclass
class RunResult:
    """What :func:`run_experiment` produced: the output folder, the summary and history."""

    out: Path
    summary: dict[str, Any]
    history: out_.History
    setup: Setup
    files: list[Path] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        """True when the run reached its duration."""
        return bool(self.summary["complete"])


def default_out(spec: ExperimentSpec) -> Path:
    """``results/<name>`` (relative to the current folder)."""
    return Path("results") / spec.name


def run_experiment(
    spec: ExperimentSpec,
    out: str | Path | None = None,
    *,
    resume: bool = False,
    overwrite: bool = False,
    show_progress: bool = True,
    log: Callable[[str], None] | None = None,
    on_step: Callable[[int, float], None] | None = None,
    mesh: MeshData | None = None,
) -> RunResult:
    """Runs ``spec`` and writes its outputs into ``out`` (default ``results/<name>``).

    ``resume`` continues from ``out/checkpoint.npz`` (same experiment; a longer ``duration_s``
    extends a finished run); without it an ``out`` holding a previous run is refused unless
    ``overwrite``. ``log`` receives the header and summary lines; ``on_step(k, t)`` is called
    after each completed step (raising ``KeyboardInterrupt`` there behaves like Ctrl-C: the
    outputs up to the last completed step are written and the exception propagates).
    """
    log = log or (lambda line: None)
    out = default_out(spec) if out is None else Path(out)
    if not (resume or overwrite):
        _refuse_previous_run(out)  # before the (possibly slow) meshing
    t_wall = time.perf_counter()
    setup = build(spec, mesh)
    model, mesh_data = setup.model, setup.mesh_data
    pts_mm = mesh_data.points[setup.node] / MM
    log(f"viscera {vc.__version__}: {spec.kind} experiment {spec.name!r}")
    log(f"  mesh: {spec.mesh.describe()}: {mesh_data.n_nodes} nodes, {mesh_data.n_tets} tetrahedra "
        f"({model.n_free} free dofs), element {model.element}")
    log(f"  material {setup.material_spec.name} ({setup.material_spec.law}), mu = {setup.material.shear_modulus:.4g} Pa, "
        f"g_inf = {setup.prony.g_inf if setup.prony else 1.0:.4f}; {setup.fixed.size} nodes fixed")
    log(f"  load: {_load_line(setup)}; node {setup.node} at {np.round(pts_mm, 1).tolist()} mm; "
        f"recording it and {setup.record.size - 1} neighbours")

    state, hist, k0, frames, previous = _prepare(setup, out, resume, overwrite, log)
    solver = vc.Solver(rtol=spec.solver.rtol, max_iterations=spec.solver.max_iterations,
                       max_cutbacks=spec.solver.max_cutbacks)
    frames_dir = out / "fields"
    width = max(4, len(str(spec.n_steps)))
    last_good = state.copy()
    done_k = k0 if len(hist) else -1
    error: BaseException | None = None

    def record(k: int, iterations: int, fields: dict[str, Any] | None) -> None:
        nonlocal last_good, done_k
        u = state.displacement
        hist.time.append(spec.step_time(k))
        hist.displacement.append(u[setup.record].copy())
        hist.force.append(setup.load_magnitude(spec.step_time(k)))
        if spec.kind == "relaxation":
            react = fields["reactions"][setup.loaded].sum(axis=0)
            hist.reaction.append(react)
            hist.reaction_along.append(float(react @ setup.direction))
        hist.iterations.append(int(iterations))
        fe = spec.record.fields_every
        if fe and (k % fe == 0 or k == spec.n_steps):
            frames_dir.mkdir(exist_ok=True)
            name = f"step_{k:0{width}d}.vtu"
            fields = fields or model.fields(state)
            out_.write_vtu(frames_dir / name, mesh_data.points, mesh_data.tets, u, fields["cauchy"],
                           out_.strain_energy_density(model, setup.material, u), fields["jacobian"],
                           fields["reactions"])
            frames[:] = [f for f in frames if f[1] != f"fields/{name}"] + [(spec.step_time(k), f"fields/{name}")]
        last_good, done_k = state.copy(), k

    try:
        from viscera.progress import progress

        t_start = spec.step_time(max(k0, 0))
        with progress(spec.duration_s, f"{spec.name} ({spec.kind})", "s", enabled=show_progress,
                      initial=t_start) as bar:
            if k0 < 0:
                # Stage 3: the instantaneous (glassy) response, G(0) = 1.
                r = solver.quasi_static(model, state, 0.0, spec.dt_s, ramp_steps=spec.solver.ramp_steps)
                record(0, int(np.sum(r["iterations"])), _fields_if(spec, model, state))
                k0 = 0
                _checkpoint(out, setup, last_good, hist, 0, frames, previous, solver, t_wall)
                if on_step:
                    on_step(0, 0.0)
            for k in range(k0 + 1, spec.n_steps + 1):
                t_prev, t = spec.step_time(k - 1), spec.step_time(k)
                # Stage 4: one step; the solver cuts it back internally if Newton fails.
                r = solver.quasi_static(model, state, t, t - t_prev)
                record(k, int(np.sum(r["iterations"])), _fields_if(spec, model, state))
                if k % spec.record.checkpoint_every == 0:
                    _checkpoint(out, setup, last_good, hist, k, frames, previous, solver, t_wall)
                extra = ({"F_N": hist.reaction_along[-1]} if spec.kind == "relaxation"
                         else {"u_mm": float(np.linalg.norm(hist.displacement[-1][0]) / MM)})
                bar.update(t - t_prev, **extra)
                if on_step:
                    on_step(k, t)
    except BaseException as e:  # Ctrl-C or a failed step: keep everything up to the last good step
        error = e
    if done_k >= 0:
        hist.truncate(done_k + 1)
        _checkpoint(out, setup, last_good, hist, done_k, frames, previous, solver, t_wall)
    result = _finish(out, setup, hist, frames, previous, solver, t_wall, complete=error is None and done_k == spec.n_steps,
                     error=error)
    if error is not None:
        raise error
    log(_result_line(result.summary))
    log(f"  wrote {out}/ (inputs.toml, history.csv, history.json, summary.json, {result.summary['files']['plot']}"
        + (", fields.pvd" if frames else "") + ")")
    return result


def _fields_if(spec: ExperimentSpec, model: vc.Model, state: vc.State) -> dict[str, Any] | None:
    # Relaxation needs the reactions at every step; the other kinds only when writing a frame.
    return model.fields(state) if spec.kind == "relaxation" else None


def _load_line(s: Setup) -> str:
    sp = s.spec.load
    where = f"a patch of radius {sp.patch_radius_mm:g} mm ({s.loaded.size} nodes)" if s.patch_faces is not None else "one node"
    d = np.round(s.direction, 3).tolist()
    if s.spec.kind == "relaxation":
        return f"displacement {sp.displacement_mm:g} mm along {d} on {where}, held {s.spec.duration_s:g} s"
    if s.spec.kind == "ramp":
        return f"force ramped to {sp.force_N:g} N in {sp.ramp_s:g} s along {d} on {where}, to t = {s.spec.duration_s:g} s"
    return f"force {sp.force_N:g} N along {d} on {where}, held {s.spec.duration_s:g} s"


# ----------------------------------------------------------------------------------------------
# Stage 2: the output folder, inputs and checkpoints


def resolved_inputs(setup: Setup) -> dict[str, Any]:
    """The experiment as written to ``inputs.toml``: the material as the file ``material.toml``
    beside it, the element actually used, the mesh hash (and a file mesh as ``mesh.vtu``)."""
    d = setup.spec.to_dict()
    d["material"] = {"file": "material.toml", "element": setup.model.element}
    mesh = d["mesh"]
    if setup.spec.mesh.file is not None:
        mesh = {"file": "mesh.vtu", "units": "m"}
    mesh["sha256"] = setup.mesh_data.sha256()
    d["mesh"] = mesh
    return d


def inputs_digest(setup: Setup) -> str:
    """A hash of everything that determines the history (not the duration, which a resumed run
    may extend, nor the name, description or output intervals)."""
    d = resolved_inputs(setup)
    for key in ("duration_s", "name", "description"):
        d["experiment"].pop(key, None)
    d["record"].pop("fields_every"), d["record"].pop("checkpoint_every")
    d["material"] = {"content": setup.material_spec.to_dict(), "element": setup.model.element}
    d["mesh"] = {"sha256": setup.mesh_data.sha256()}
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


def _write_inputs(setup: Setup, out: Path) -> None:
    setup.material_spec.save(out / "material.toml")
    if setup.spec.mesh.file is not None and setup.spec.mesh.file.resolve() != (out / "mesh.vtu").resolve():
        import meshio

        tmp = out / ".mesh.tmp.vtu"
        meshio.write(tmp, meshio.Mesh(setup.mesh_data.points, [("tetra", setup.mesh_data.tets)]), file_format="vtu")
        shutil.move(tmp, out / "mesh.vtu")
    head = (f"# The resolved inputs of a viscera {vc.__version__} run. Rerun with\n"
            f"#   viscera simulate {out / 'inputs.toml'} --out OTHER_FOLDER\n"
            "# (paths are relative to this file; lengths in mm, times in s, forces in N).\n\n")
    out_.write_atomic(out / "inputs.toml", head + dumps_toml(resolved_inputs(setup)))


@dataclass
class _Previous:
    """What earlier sessions of a resumed run accumulated."""

    digest: str
    wall_s: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)


def _refuse_previous_run(out: Path) -> None:
    previous_run = [p for p in ("inputs.toml", CHECKPOINT, "summary.json") if (out / p).exists()]
    if previous_run:
        raise ExperimentError(
            f"{out} already holds a run ({', '.join(previous_run)})",
            hint="continue it with --resume, start again with --overwrite, or choose another --out",
        )


def _prepare(setup: Setup, out: Path, resume: bool, overwrite: bool, log: Callable[[str], None]):
    spec = setup.spec
    digest = inputs_digest(setup)
    ck = out / CHECKPOINT
    hist = out_.History(setup.record, setup.roles)
    if resume and ck.exists():
        data, meta = read_checkpoint(ck)
        if meta["digest"] != digest:
            raise ExperimentError(
                f"{ck} belongs to a different experiment (other mesh, material, load, time step or solver)",
                hint=f"resume with the same inputs ({out / 'inputs.toml'}) or start again with --overwrite",
            )
        k = int(meta["step"])
        try:
            state = setup.model.state_from_bytes(data["state"].tobytes())
        except vc.StateMismatchError as e:
            raise ExperimentError(f"{ck}: {e}", hint=f"start again with --overwrite (or restore an earlier copy of {ck})") from None
        if k > spec.n_steps:
            raise ExperimentError(f"the checkpoint is at t = {state.time:g} s, beyond duration_s = {spec.duration_s:g} s; "
                                  "resume with at least the original duration")
        if abs(state.time - spec.step_time(k)) > 1e-9 * max(1.0, spec.duration_s):
            raise ExperimentError(f"the checkpoint at t = {state.time:g} s is not on this run's time grid "
                                  f"(k dt = {spec.step_time(k):g} s); a run whose last step was shortened cannot be extended")
        hist = out_.History.from_arrays(data["nodes"], meta["roles"], data)
        frames = [(float(t), str(f)) for t, f in meta["frames"]]
        log(f"  resuming from {ck} at t = {state.time:g} s (step {k} of {spec.n_steps})")
        _write_inputs(setup, out)
        return state, hist, k, frames, _Previous(digest, meta["wall_s"], meta["timings"])
    if resume:
        log(f"  nothing to resume in {out} (no {CHECKPOINT}); starting from t = 0")
    if not (overwrite or resume):
        _refuse_previous_run(out)
    out.mkdir(parents=True, exist_ok=True)
    if overwrite:
        for p in (ck, out / "fields.pvd"):
            p.unlink(missing_ok=True)
        if (out / "fields").is_dir():
            for f in (out / "fields").glob("step_*.vtu"):
                f.unlink()
    _write_inputs(setup, out)
    return setup.model.new_state(), hist, -1, [], _Previous(digest)


def read_checkpoint(ck: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """The arrays and metadata of a checkpoint, or an ExperimentError naming the file and the fix
    (a truncated file, random bytes, or an archive that is not a viscera checkpoint)."""
    import zipfile

    fix = f"start again with --overwrite, or restore an earlier copy of {ck}"
    try:
        # From bytes: numpy leaves the file open when the archive is damaged.
        loaded = np.load(io.BytesIO(ck.read_bytes()), allow_pickle=False)
        if not hasattr(loaded, "files"):
            raise ValueError("a bare .npy array, not an archive")
        with loaded as z:
            data = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as e:
        # numpy's own messages ("File is not a zip file", "...allow_pickle=False...") say nothing
        # about checkpoints; name the file and what to do.
        why = "truncated or damaged" if isinstance(e, (zipfile.BadZipFile, EOFError)) else "not a viscera checkpoint"
        raise ExperimentError(f"{ck} is {why} ({type(e).__name__})", hint=fix) from None
    missing = {"state", "meta", "nodes"} - set(data)
    if missing:
        raise ExperimentError(f"{ck} is not a viscera checkpoint (missing {sorted(missing)})", hint=fix)
    try:
        meta = json.loads(str(data["meta"]))
        int(meta["step"]), meta["digest"], meta["roles"], meta["frames"]
    except (ValueError, TypeError, KeyError) as e:
        raise ExperimentError(f"{ck}: damaged metadata ({type(e).__name__}: {e})", hint=fix) from None
    # The state bytes are checksummed and checked by the engine; the recorded history is checked
    # here, so an edited or damaged file never resumes into NaN results.
    bad = sorted(k for k, v in data.items() if v.dtype.kind == "f" and not np.isfinite(v).all())
    if bad:
        raise ExperimentError(f"{ck}: the recorded {', '.join(bad)} hold non-finite values (NaN or inf)", hint=fix)
    return data, meta


def _timings(solver: vc.Solver, previous: _Previous) -> dict[str, float]:
    now = dict(solver.timings)
    return {k: now.get(k, 0) + previous.timings.get(k, 0) for k in set(now) | set(previous.timings)}


def _checkpoint(out: Path, setup: Setup, state: vc.State, hist: out_.History, k: int,
                frames: list[tuple[float, str]], previous: _Previous, solver: vc.Solver, t_wall: float) -> None:
    meta = {"digest": previous.digest, "step": k, "roles": hist.roles, "frames": frames,
            "wall_s": previous.wall_s + time.perf_counter() - t_wall, "timings": _timings(solver, previous)}
    buf = io.BytesIO()
    np.savez(buf, state=np.frombuffer(state.to_bytes(), dtype=np.uint8), nodes=hist.nodes,
             meta=np.array(json.dumps(meta)), **hist.arrays())
    out_.write_atomic(out / CHECKPOINT, buf.getvalue())
    kind = setup.spec.kind
    out_.write_atomic(out / "history.csv", out_.history_csv(hist, kind))


# ----------------------------------------------------------------------------------------------
# Stage 5: outputs


def _finish(out: Path, setup: Setup, hist: out_.History, frames: list[tuple[float, str]], previous: _Previous,
            solver: vc.Solver, t_wall: float, *, complete: bool, error: BaseException | None) -> RunResult:
    from viscera.experiments.plots import plot_history

    spec, kind = setup.spec, setup.spec.kind
    files = [out / "inputs.toml", out / "material.toml"]
    if len(hist):
        files.append(out_.write_atomic(out / "history.csv", out_.history_csv(hist, kind)))
        files.append(out_.write_json(out / "history.json",
                                     out_.history_json(hist, kind, setup.mesh_data.points[setup.record] / MM)))
    if frames:
        files.append(out_.write_pvd(out / "fields.pvd", sorted(frames)))
    summary = make_summary(setup, hist, frames, solver, previous, time.perf_counter() - t_wall, complete, error)
    if len(hist):
        files.append(plot_history(hist, kind, out / summary["files"]["plot"], setup=setup))
    files.append(out_.write_json(out / "summary.json", summary))
    return RunResult(out, summary, hist, setup, files)


def make_summary(setup: Setup, hist: out_.History, frames: list[tuple[float, str]], solver: vc.Solver,
                 previous: _Previous, wall_s: float, complete: bool, error: BaseException | None) -> dict[str, Any]:
    """The ``summary.json`` document: mesh, load, key results, timings (units in key names)."""
    spec, model, kind = setup.spec, setup.model, setup.spec.kind
    g_inf = setup.prony.g_inf if setup.prony is not None else 1.0
    res: dict[str, Any] = {}
    if len(hist):
        u = hist.magnitude_mm(0)
        if kind == "creep":
            ratio = u[-1] / u[0] if len(u) > 1 and u[0] > 0 else math.nan
            res = {"instantaneous_mm": u[0], "final_mm": u[-1], "creep_ratio": ratio,
                   "creep_ratio_limit_1_over_g_inf": 1.0 / g_inf,
                   "creep_ratio_over_limit": ratio * g_inf}
        elif kind == "relaxation":
            f = np.asarray(hist.reaction_along)
            ratio = f[-1] / f[0] if len(f) > 1 and f[0] != 0 else math.nan
            res = {"displacement_mm": spec.load.displacement_mm, "reaction_instantaneous_N": f[0],
                   "reaction_final_N": f[-1], "relaxation_ratio": ratio, "relaxation_ratio_limit_g_inf": g_inf,
                   "relaxation_ratio_over_limit": ratio / g_inf}
        else:
            t = np.asarray(hist.time)
            at_ramp = int(np.argmin(np.abs(t - spec.load.ramp_s)))
            res = {"force_final_N": hist.force[-1], "displacement_at_ramp_end_mm": u[at_ramp],
                   "ramp_end_s": t[at_ramp], "final_mm": u[-1],
                   "secant_stiffness_N_per_mm": hist.force[at_ramp] / u[at_ramp] if u[at_ramp] > 0 else math.nan}
    load: dict[str, Any] = {"node": setup.node, "position_mm": setup.mesh_data.points[setup.node] / MM,
                            "direction": setup.direction, "patch_radius_mm": spec.load.patch_radius_mm,
                            "loaded_nodes": int(setup.loaded.size)}
    if setup.patch_faces is not None:
        load["patch_area_mm2"] = setup.patch_area_m2 / MM**2
    for key in ("force_N", "displacement_mm", "ramp_s"):
        if getattr(spec.load, key) is not None:
            load[key] = getattr(spec.load, key)
    iters = hist.iterations[1:]
    ms = setup.material_spec
    return {
        "format": out_.SUMMARY_FORMAT,
        "version": out_.FORMAT_VERSION,
        "viscera_version": vc.__version__,
        "name": spec.name,
        "kind": kind,
        "description": spec.description,
        "complete": complete,
        "stopped_by": None if error is None else ("interrupt" if isinstance(error, KeyboardInterrupt)
                                                  else f"{type(error).__name__}: {' '.join(str(error).split())}"),
        "mesh": {"source": spec.mesh.describe(), "nodes": setup.mesh_data.n_nodes, "tets": setup.mesh_data.n_tets,
                 "free_dofs": model.n_free, "sha256": setup.mesh_data.sha256(), "element": model.element},
        "material": {"name": ms.name, "law": ms.law, "shear_modulus_Pa": setup.material.shear_modulus,
                     "bulk_modulus_Pa": setup.material.bulk_modulus, "g_inf": g_inf,
                     "prony": [{"g": g, "tau_s": tau} for g, tau in zip(ms.g, ms.tau_s)]},
        "fixed_nodes": int(setup.fixed.size),
        "load": load,
        "recorded_nodes": {"ids": setup.record, "roles": setup.roles,
                           "positions_mm": setup.mesh_data.points[setup.record] / MM},
        "time": {"duration_s": spec.duration_s, "dt_s": spec.dt_s, "steps": spec.n_steps,
                 "steps_done": max(len(hist) - 1, 0), "final_time_s": hist.time[-1] if len(hist) else None},
        "results": res,
        "wall_time_s": previous.wall_s + wall_s,
        "solver_timings_s": _timings(solver, previous),
        "newton_iterations": {"instantaneous": hist.iterations[0] if len(hist) else None,
                              "total": int(sum(hist.iterations)), "max_per_step": max(iters) if iters else None,
                              "mean_per_step": float(np.mean(iters)) if iters else None},
        "files": {"inputs": "inputs.toml", "material": "material.toml", "history_csv": "history.csv",
                  "history_json": "history.json", "plot": f"{kind}.png",
                  "fields_pvd": "fields.pvd" if frames else None, "frames": len(frames)},
    }


def _result_line(s: dict[str, Any]) -> str:
    r, kind, g = s["results"], s["kind"], s["material"]["g_inf"]
    if not r:
        return "no step completed"
    t = s["time"]["final_time_s"]
    if kind == "creep":
        return (f"instantaneous {r['instantaneous_mm']:.4g} mm -> {r['final_mm']:.4g} mm at t = {t:g} s "
                f"(creep ratio {r['creep_ratio']:.4f}; small-load, fully relaxed limit 1/g_inf = {1 / g:.4f}); "
                f"wall time {s['wall_time_s']:.1f} s")
    if kind == "relaxation":
        return (f"reaction {r['reaction_instantaneous_N']:.4g} N -> {r['reaction_final_N']:.4g} N at t = {t:g} s "
                f"(ratio {r['relaxation_ratio']:.4f}; small-strain limit g_inf = {g:.4f}); wall time {s['wall_time_s']:.1f} s")
    return (f"force {r['force_final_N']:.4g} N: {r['displacement_at_ramp_end_mm']:.4g} mm at the end of the ramp, "
            f"{r['final_mm']:.4g} mm at t = {t:g} s; wall time {s['wall_time_s']:.1f} s")
