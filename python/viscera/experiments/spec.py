"""Experiment files: a creep, relaxation or load-ramp test described in TOML, validated once.

An experiment file names every input of a run, with the unit in each key (SI inside viscera;
lengths in files are in mm)::

    [experiment]
    kind = "creep"                  # "creep" | "relaxation" | "ramp"
    name = "paper-creep"            # default output folder: results/<name>
    description = "..."             # optional, free text
    duration_s = 20.0               # simulated time [s]
    dt_s = 0.25                     # time step [s]

    [mesh]                          # exactly one of phantom / file / box
    phantom = 0                     # liver phantom refinement level (0: 3711 nodes; -1: 930, coarse)
    # file = "liver.vtu"            # a mesh file (relative paths: from this file's folder)
    # units = "mm"                  # length unit of that file: mm | cm | m
    # box = { cells = [8, 2, 2], size_mm = [40, 10, 10] }
    # sha256 = "..."                # optional: refuse to run on any other mesh

    [material]
    preset = "liver"                # or: file = "fitted.toml" (a viscera material file)
    element = "tet4anp"             # "tet4anp" | "tet4"; omitted: the engine's default

    [boundary]
    fixed = { ends = 0.1 }          # nodes fixed in all directions: any viscera.regions table [mm]

    [load]
    node = { nearest_surface = "top" }  # a region table that selects exactly one node [mm]
    direction = [0, 0, -1]          # unit vector (normalised here) of the force / displacement
    force_N = 1.0                   # creep: constant force from t = 0; ramp: final force [N]
    # displacement_mm = 5.0         # relaxation: prescribed at t = 0 along direction, held [mm]
    # ramp_s = 2.0                  # ramp: time to reach force_N, held afterwards [s]
    patch_radius_mm = 0.0           # 0: the single node (as the paper); > 0: a probe tip [mm]

    [record]
    roi_radius_mm = 15.0            # radius of influence: neighbours recorded with the node [mm]
    roi_max_nodes = 3               # keep the nearest N of them (0: all within the radius)
    fields_every = 4                # write the whole field every N steps (VTU); 0: never
    checkpoint_every = 10           # save a resumable checkpoint every N steps

    [solver]                        # optional; defaults shown
    rtol = 1e-9                     # Newton tolerance, relative residual [-]
    max_iterations = 25
    max_cutbacks = 10
    ramp_steps = 4                  # load increments of the instantaneous response at t = 0

Unknown sections or keys, keys that do not apply to the kind (``displacement_mm`` in a creep
test), missing required keys and out-of-range values are all :class:`ExperimentError`\\ s naming
the file, the key and the fix. Region tables are checked when the mesh is built
(:func:`viscera.experiments.run.build`).
"""

from __future__ import annotations

import copy
import difflib
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

import viscera as vc
from viscera.exceptions import ExperimentError

KINDS = ("creep", "relaxation", "ramp")
ELEMENTS = ("tet4anp", "tet4")


# ----------------------------------------------------------------------------------------------
# The parsed experiment


@dataclass(frozen=True)
class MeshSource:
    """Where the mesh comes from: exactly one of ``phantom`` (level), ``file`` or ``box``."""

    phantom: int | None = None
    file: Path | None = None
    units: str = "mm"
    box_cells: tuple[int, int, int] | None = None
    box_size_mm: tuple[float, float, float] | None = None
    sha256: str | None = None

    @property
    def kind(self) -> str:
        """``"phantom"``, ``"file"`` or ``"box"``."""
        if self.phantom is not None:
            return "phantom"
        return "file" if self.file is not None else "box"

    def describe(self) -> str:
        """One line for logs and ``viscera info``."""
        if self.phantom is not None:
            return f"liver phantom, level {self.phantom}"
        if self.file is not None:
            return f"file {self.file} ({self.units})"
        c, s = self.box_cells, self.box_size_mm
        return f"box {c[0]}x{c[1]}x{c[2]} cells, {s[0]:g} x {s[1]:g} x {s[2]:g} mm"

    def to_dict(self) -> dict[str, Any]:
        """The ``[mesh]`` table."""
        d: dict[str, Any]
        if self.phantom is not None:
            d = {"phantom": self.phantom}
        elif self.file is not None:
            d = {"file": str(self.file), "units": self.units}
        else:
            d = {"box": {"cells": list(self.box_cells), "size_mm": list(self.box_size_mm)}}
        if self.sha256:
            d["sha256"] = self.sha256
        return d


@dataclass(frozen=True)
class LoadSpec:
    """The loaded node (a region table), the direction and the kind's magnitude."""

    node: dict[str, Any]
    direction: tuple[float, float, float]
    force_N: float | None = None
    displacement_mm: float | None = None
    ramp_s: float | None = None
    patch_radius_mm: float = 0.0


@dataclass(frozen=True)
class RecordSpec:
    """What is recorded: ROI neighbours of the loaded node, field and checkpoint intervals."""

    roi_radius_mm: float = 15.0
    roi_max_nodes: int = 3
    fields_every: int = 4
    checkpoint_every: int = 10


@dataclass(frozen=True)
class SolverSpec:
    """Newton settings passed to ``viscera.Solver`` and the number of t = 0 load increments."""

    rtol: float = 1e-9
    max_iterations: int = 25
    max_cutbacks: int = 10
    ramp_steps: int = 4


@dataclass(frozen=True)
class ExperimentSpec:
    """A validated experiment (build it with :func:`load_experiment`, :func:`builtin` or
    :meth:`from_dict`). Lengths are kept in the file's mm; :mod:`viscera.experiments.run`
    converts them to metres when it builds the model."""

    kind: str
    name: str
    duration_s: float
    dt_s: float
    mesh: MeshSource
    fixed: dict[str, Any]
    load: LoadSpec
    material_preset: str | None = None
    material_file: Path | None = None
    element: str | None = None
    record: RecordSpec = field(default_factory=RecordSpec)
    solver: SolverSpec = field(default_factory=SolverSpec)
    description: str = ""
    source: str = "<dict>"

    @property
    def n_steps(self) -> int:
        """Number of time steps after the instantaneous response (the last may be shorter)."""
        return max(1, math.ceil(self.duration_s / self.dt_s - 1e-9))

    def step_time(self, k: int) -> float:
        """Time [s] at the end of step ``k`` (0: the instantaneous response at t = 0).

        Computed as ``k * dt`` rather than by summation, so that a resumed run lands on the same
        times as an uninterrupted one."""
        if k <= 0:
            return 0.0
        return self.duration_s if k >= self.n_steps else k * self.dt_s

    def to_dict(self) -> dict[str, Any]:
        """The experiment as a TOML document (the inverse of :meth:`from_dict`)."""
        exp: dict[str, Any] = {"kind": self.kind, "name": self.name}
        if self.description:
            exp["description"] = self.description
        exp.update(duration_s=self.duration_s, dt_s=self.dt_s)
        mat: dict[str, Any] = (
            {"preset": self.material_preset} if self.material_preset else {"file": str(self.material_file)}
        )
        if self.element:
            mat["element"] = self.element
        ld = self.load
        load: dict[str, Any] = {"node": copy.deepcopy(ld.node), "direction": list(ld.direction)}
        for key in ("force_N", "displacement_mm", "ramp_s"):
            if getattr(ld, key) is not None:
                load[key] = getattr(ld, key)
        load["patch_radius_mm"] = ld.patch_radius_mm
        r, s = self.record, self.solver
        return {
            "experiment": exp,
            "mesh": self.mesh.to_dict(),
            "material": mat,
            "boundary": {"fixed": copy.deepcopy(self.fixed)},
            "load": load,
            "record": {
                "roi_radius_mm": r.roi_radius_mm,
                "roi_max_nodes": r.roi_max_nodes,
                "fields_every": r.fields_every,
                "checkpoint_every": r.checkpoint_every,
            },
            "solver": {
                "rtol": s.rtol,
                "max_iterations": s.max_iterations,
                "max_cutbacks": s.max_cutbacks,
                "ramp_steps": s.ramp_steps,
            },
        }

    def to_toml(self) -> str:
        """The experiment as TOML text (one line per key, region tables inline)."""
        return dumps_toml(self.to_dict())

    @classmethod
    def from_dict(cls, doc: dict[str, Any], source: str = "<dict>", base_dir: Path | None = None) -> ExperimentSpec:
        """Validates a parsed experiment document. Relative file paths are taken from
        ``base_dir`` (the experiment file's folder; default: the current folder)."""
        return _parse(doc, source, Path.cwd() if base_dir is None else Path(base_dir))

    def with_overrides(self, **overrides: Any) -> ExperimentSpec:
        """A copy with command-line style overrides applied and validated again.

        Keys: ``force_N``, ``displacement_mm``, ``ramp_s``, ``duration_s``, ``dt_s``,
        ``phantom_level``, ``element``, ``material`` (preset name or file path),
        ``roi_radius_mm``, ``fields_every``, ``checkpoint_every``, ``name``, ``patch_radius_mm``.
        ``None`` values are ignored. An override that does not apply (``force_N`` on a
        relaxation test, ``phantom_level`` on a file mesh) is an :class:`ExperimentError`.
        """
        doc = self.to_dict()
        flag = {"force_N": "--force", "displacement_mm": "--displacement", "ramp_s": "--ramp",
                "phantom_level": "--level"}
        for key, value in overrides.items():
            if value is None:
                continue
            if key in ("force_N", "displacement_mm", "ramp_s", "patch_radius_mm"):
                need = {"force_N": ("creep", "ramp"), "displacement_mm": ("relaxation",), "ramp_s": ("ramp",)}
                if key in need and self.kind not in need[key]:
                    raise ExperimentError(f"{flag[key]} does not apply to a {self.kind} experiment")
                doc["load"][key] = value
            elif key in ("duration_s", "dt_s", "name"):
                doc["experiment"][key] = value
            elif key == "phantom_level":
                if self.mesh.phantom is None:
                    raise ExperimentError(
                        f"--level applies to the liver phantom, but this experiment's mesh is a {self.mesh.kind}"
                    )
                doc["mesh"] = {"phantom": value}  # another mesh: its hash no longer applies
            elif key == "element":
                doc["material"]["element"] = value
            elif key == "material":
                from viscera.materials import PRESETS

                element = doc["material"].get("element")
                doc["material"] = {"preset": value} if value in PRESETS else {"file": str(Path(value).resolve())}
                if element:
                    doc["material"]["element"] = element
            elif key in ("roi_radius_mm", "fields_every", "checkpoint_every"):
                doc["record"][key] = value
            else:
                raise ExperimentError(f"unknown override {key!r}")
        # Paths in to_dict() are already absolute, so the folder no longer matters.
        return _parse(doc, self.source + " (with overrides)", Path.cwd())


def _toml_key(k: str) -> str:
    import json
    import re

    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def _toml_value(v: Any) -> str:
    import json

    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ExperimentError(f"cannot write the non-finite number {v} to TOML")
        return repr(v)  # shortest round-trip form; always has "." or "e"
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        items = ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items())
        return "{ " + items + " }" if items else "{}"
    raise ExperimentError(f"cannot write {type(v).__name__} {v!r} to TOML")


def dumps_toml(doc: dict[str, dict[str, Any]]) -> str:
    """TOML text of a document of sections holding scalars, arrays and inline tables: the
    compact form experiment files use (``fixed = { ends = 0.1 }``, ``direction = [0, 0, -1]``)."""
    blocks = []
    for name, table in doc.items():
        lines = [f"[{_toml_key(name)}]"] + [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in table.items()]
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks) + "\n"


# ----------------------------------------------------------------------------------------------
# Built-in experiments (usable by name instead of a path)

# The paper's set-up, shared by the built-ins: both ends of the default liver fixed, the top
# surface node loaded, the liver law and Prony series on T4ANP elements, held 20 s.
_PAPER_SETUP = """
[experiment]
kind = "{kind}"
name = "{name}"
description = "{description}"
duration_s = 20.0
dt_s = 0.25
[mesh]
phantom = 0
[material]
preset = "liver"
element = "tet4anp"
[boundary]
fixed = {{ ends = 0.1 }}
[load]
node = {{ nearest_surface = "top" }}
direction = [0.0, 0.0, -1.0]
{load}
[record]
roi_radius_mm = 15.0
roi_max_nodes = 3
fields_every = 4
checkpoint_every = 10
"""

BUILTINS: dict[str, str] = {
    "paper-creep": _PAPER_SETUP.format(
        kind="creep", name="paper-creep", load="force_N = 1.0",
        description="The founding paper's creep test (its Figure 2): both ends of the liver fixed, "
                    "1 N at a top surface node, held 20 s"),
    "paper-relaxation": _PAPER_SETUP.format(
        kind="relaxation", name="paper-relaxation", load="displacement_mm = 5.0",
        description="Relaxation on the paper's set-up: both ends of the liver fixed, a top surface node "
                    "pushed 5 mm down at t = 0 and held 20 s"),
}


def builtin(name: str) -> ExperimentSpec:
    """A built-in experiment by name (see :data:`BUILTINS`)."""
    if name not in BUILTINS:
        raise ExperimentError(f"unknown built-in experiment {name!r}; built-in: {', '.join(BUILTINS)}")
    return _parse(tomllib.loads(BUILTINS[name]), f"built-in experiment {name!r}", Path.cwd())


def load_experiment(path_or_name: str | Path) -> ExperimentSpec:
    """An experiment from a TOML file, or a built-in one by name (``"paper-creep"``)."""
    if str(path_or_name) in BUILTINS:
        return builtin(str(path_or_name))
    path = Path(path_or_name)
    if path.is_dir() and (path / "inputs.toml").is_file():
        path = path / "inputs.toml"  # a results folder: rerun its inputs
    from viscera.tomlfile import read_toml

    if not path.exists():
        raise ExperimentError(
            f"experiment file {path} does not exist (built-in experiments: {', '.join(BUILTINS)})"
        )
    if path.is_dir():
        raise ExperimentError(f"{path} is a folder without an inputs.toml; give an experiment .toml file")
    doc = read_toml(path, "experiment file", ExperimentError)
    return _parse(doc, str(path), path.resolve().parent)


# ----------------------------------------------------------------------------------------------
# Validation


class _Table:
    """One TOML table being read: typed getters, then :meth:`done` rejects whatever is left."""

    def __init__(self, doc: dict[str, Any], name: str, source: str, required: bool = True):
        raw = doc.get(name)
        if raw is None and required:
            raise ExperimentError(f"{source}: missing section [{name}]")
        if raw is not None and not isinstance(raw, dict):
            raise ExperimentError(f"{source}: {name} must be a table [{name}], got {type(raw).__name__}")
        self.d: dict[str, Any] = dict(raw or {})
        self.name, self.source = name, source
        self.known: list[str] = []

    def where(self, key: str) -> str:
        """``file: [section] key`` for messages."""
        return f"{self.source}: [{self.name}] {key}"

    def _get(self, key: str, required: bool) -> Any:
        self.known.append(key)
        if key not in self.d:
            if required:
                near = difflib.get_close_matches(key, list(self.d), n=1)
                typo = f" (is {near[0]!r} a misspelling of it?)" if near else ""
                raise ExperimentError(f"{self.source}: [{self.name}] needs {key!r}{typo}")
            return None
        return self.d.pop(key)

    def number(self, key: str, default: float | None = None, *, required: bool = False,
               positive: bool = False, nonnegative: bool = False) -> float | None:
        """A finite float (ints accepted)."""
        v = self._get(key, required)
        if v is None:
            return default
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ExperimentError(f"{self.where(key)} must be a finite number, got {v!r}")
        if positive and not v > 0:
            raise ExperimentError(f"{self.where(key)} must be positive, got {v!r}")
        if nonnegative and not v >= 0:
            raise ExperimentError(f"{self.where(key)} must be zero or positive, got {v!r}")
        return float(v)

    def integer(self, key: str, default: int | None = None, *, minimum: int | None = None,
                required: bool = False) -> int | None:
        """An integer, optionally at least ``minimum``."""
        v = self._get(key, required)
        if v is None:
            return default
        if isinstance(v, bool) or not isinstance(v, int):
            raise ExperimentError(f"{self.where(key)} must be an integer, got {v!r}")
        if minimum is not None and v < minimum:
            raise ExperimentError(f"{self.where(key)} must be at least {minimum}, got {v}")
        return int(v)

    def string(self, key: str, default: str | None = None, *, choices: tuple[str, ...] | None = None,
               required: bool = False) -> str | None:
        """A string, optionally one of ``choices``."""
        v = self._get(key, required)
        if v is None:
            return default
        if not isinstance(v, str):
            raise ExperimentError(f"{self.where(key)} must be a string, got {v!r}")
        if choices and v not in choices:
            raise ExperimentError(f"{self.where(key)} = {v!r} is not one of: {', '.join(choices)}")
        return v

    def table(self, key: str, *, required: bool = False) -> dict[str, Any] | None:
        """An inline table (a region table, the box)."""
        v = self._get(key, required)
        if v is None:
            return None
        if not isinstance(v, dict) or not v:
            raise ExperimentError(f"{self.where(key)} must be a non-empty table such as {{ ends = 0.1 }}, got {v!r}")
        return v

    def vector(self, key: str, n: int, *, required: bool = False) -> list[float] | None:
        """A list of ``n`` finite numbers."""
        v = self._get(key, required)
        if v is None:
            return None
        if (not isinstance(v, list) or len(v) != n
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)):
            raise ExperimentError(f"{self.where(key)} must be a list of {n} numbers, got {v!r}")
        return [float(x) for x in v]

    def reject(self, key: str, why: str) -> None:
        """Refuses ``key`` if present (it does not apply here)."""
        if key in self.d:
            raise ExperimentError(f"{self.where(key)} {why}")

    def done(self) -> None:
        """Every key left over is unknown: name it and suggest the nearest known key."""
        for key in self.d:
            near = difflib.get_close_matches(key, self.known, n=1)
            hint = f"; did you mean {near[0]!r}?" if near else f"; known keys: {', '.join(self.known)}"
            raise ExperimentError(f"{self.source}: unknown key {key!r} in [{self.name}]{hint}")


_SECTIONS = ("experiment", "mesh", "material", "boundary", "load", "record", "solver")


def _parse(doc: dict[str, Any], source: str, base_dir: Path) -> ExperimentSpec:
    for key in doc:
        if key not in _SECTIONS:
            near = difflib.get_close_matches(key, _SECTIONS, n=1)
            hint = f"; did you mean [{near[0]}]?" if near else f"; sections: {', '.join(_SECTIONS)}"
            raise ExperimentError(f"{source}: unknown section [{key}]{hint}")

    t = _Table(doc, "experiment", source)
    kind = t.string("kind", required=True, choices=KINDS)
    name = t.string("name", required=True)
    if not name or any(c in name for c in "/\\") or name.startswith("."):
        raise ExperimentError(f"{t.where('name')} = {name!r} must be a plain folder name (no slashes)")
    description = t.string("description", "")
    duration = t.number("duration_s", required=True, positive=True)
    dt = t.number("dt_s", required=True, positive=True)
    if dt > duration:
        raise ExperimentError(f"{t.where('dt_s')} = {dt:g} s is longer than duration_s = {duration:g} s; "
                              "use a smaller step")
    if duration / dt > vc.MAX_TIME_STEPS:
        raise ExperimentError(f"{t.where('dt_s')} = {dt:g} s over duration_s = {duration:g} s would take "
                              f"{duration / dt:.3g} steps, more than the {vc.MAX_TIME_STEPS:.0e} a run may take; "
                              "use a larger dt_s (e.g. 0.25 s for creep)")
    t.done()

    mesh = _parse_mesh(_Table(doc, "mesh", source), base_dir)

    t = _Table(doc, "material", source)
    preset = t.string("preset")
    mfile = t.string("file")
    element = t.string("element", choices=ELEMENTS)
    if (preset is None) == (mfile is None):
        raise ExperimentError(f"{source}: [material] needs exactly one of preset = \"liver\" or file = \"....toml\"")
    if preset is not None:
        from viscera.materials import PRESETS

        if preset not in PRESETS:
            raise ExperimentError(f"{t.where('preset')} = {preset!r} is unknown; presets: {', '.join(PRESETS)}")
    t.done()

    t = _Table(doc, "boundary", source)
    fixed = t.table("fixed", required=True)
    t.done()

    load = _parse_load(_Table(doc, "load", source), kind, duration)

    t = _Table(doc, "record", source, required=False)
    rd = RecordSpec()
    record = RecordSpec(
        roi_radius_mm=t.number("roi_radius_mm", rd.roi_radius_mm, nonnegative=True),
        roi_max_nodes=t.integer("roi_max_nodes", rd.roi_max_nodes, minimum=0),
        fields_every=t.integer("fields_every", rd.fields_every, minimum=0),
        checkpoint_every=t.integer("checkpoint_every", rd.checkpoint_every, minimum=1),
    )
    t.done()

    t = _Table(doc, "solver", source, required=False)
    sd = SolverSpec()
    solver = SolverSpec(
        rtol=t.number("rtol", sd.rtol, positive=True),
        max_iterations=t.integer("max_iterations", sd.max_iterations, minimum=1),
        max_cutbacks=t.integer("max_cutbacks", sd.max_cutbacks, minimum=0),
        ramp_steps=t.integer("ramp_steps", sd.ramp_steps, minimum=1),
    )
    t.done()

    return ExperimentSpec(
        kind=kind, name=name, duration_s=duration, dt_s=dt, mesh=mesh, fixed=fixed, load=load,
        material_preset=preset, material_file=None if mfile is None else _path(base_dir, mfile),
        element=element, record=record, solver=solver, description=description, source=source,
    )


def _path(base: Path, p: str) -> Path:
    q = Path(p).expanduser()
    return q if q.is_absolute() else (base / q).resolve()


def _parse_mesh(t: _Table, base_dir: Path) -> MeshSource:
    phantom = t.integer("phantom")
    file = t.string("file")
    units = t.string("units", None, choices=("mm", "cm", "m"))
    box = t.table("box")
    sha = t.string("sha256")
    t.done()
    given = [k for k, v in (("phantom", phantom), ("file", file), ("box", box)) if v is not None]
    if len(given) != 1:
        raise ExperimentError(
            f"{t.source}: [mesh] needs exactly one of phantom = <level>, file = \"...\" or "
            f"box = {{ cells = [..], size_mm = [..] }}" + (f" (got {', '.join(given)})" if given else "")
        )
    if units is not None and file is None:
        raise ExperimentError(f"{t.where('units')} applies to file meshes only")
    if phantom is not None and not -3 <= phantom <= 3:
        raise ExperimentError(f"{t.where('phantom')} = {phantom}: the phantom's levels run from -3 (coarse) to 3 (fine)")
    if box is not None:
        b = _Table({"box": box}, "box", t.source)
        b.name = "mesh.box"
        cells = b._get("cells", True)
        size = b.vector("size_mm", 3, required=True)
        b.done()
        if (not isinstance(cells, list) or len(cells) != 3
                or not all(isinstance(c, int) and not isinstance(c, bool) and c >= 1 for c in cells)):
            raise ExperimentError(f"{t.source}: [mesh] box.cells must be 3 positive integers, got {cells!r}")
        if not all(s > 0 for s in size):
            raise ExperimentError(f"{t.source}: [mesh] box.size_mm must be 3 positive lengths [mm], got {size!r}")
        return MeshSource(box_cells=tuple(cells), box_size_mm=tuple(size), sha256=sha)
    if file is not None:
        return MeshSource(file=_path(base_dir, file), units=units or "mm", sha256=sha)
    return MeshSource(phantom=phantom, sha256=sha)


def _parse_load(t: _Table, kind: str, duration: float) -> LoadSpec:
    node = t.table("node", required=True)
    d = t.vector("direction", 3, required=True)
    norm = math.sqrt(sum(x * x for x in d))
    if not norm > 0:
        raise ExperimentError(f"{t.where('direction')} = {d} has zero length; give e.g. [0, 0, -1]")
    # Normalise, but leave an already-unit vector untouched, so that writing the resolved
    # experiment and reading it back gives bit-identical loads (and histories).
    direction = tuple(d) if abs(norm - 1.0) <= 1e-12 else tuple(x / norm for x in d)
    patch = t.number("patch_radius_mm", 0.0, nonnegative=True)
    force = disp = ramp = None
    if kind in ("creep", "ramp"):
        t.reject("displacement_mm", f"applies to relaxation experiments, not {kind}; give force_N")
        force = t.number("force_N", required=True, positive=True)
    else:
        t.reject("force_N", "applies to creep and ramp experiments; a relaxation test prescribes displacement_mm")
        disp = t.number("displacement_mm", required=True, positive=True)
    if kind == "ramp":
        ramp = t.number("ramp_s", required=True, positive=True)
        if ramp > duration:
            raise ExperimentError(f"{t.where('ramp_s')} = {ramp:g} s is longer than duration_s = {duration:g} s")
    else:
        t.reject("ramp_s", f"applies to ramp experiments only, not {kind}")
    t.done()
    return LoadSpec(node=node, direction=direction, force_N=force, displacement_mm=disp, ramp_s=ramp,
                    patch_radius_mm=patch)
