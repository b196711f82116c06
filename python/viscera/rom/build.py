"""The offline pipeline: training snapshots to a saved reduced model.

Stages (each resumable: training cases, creep runs and load-level solves live in the snapshot
store and are not recomputed when the build is run again):

1. **train**: full nonlinear elastic solves of ``n_cases + validation_cases`` designed loads
   (:func:`viscera.rom.train.train`) => snapshots and final tangents in the store;
2. **pod**: method of snapshots on the training cases' increments => ``B`` (``n_modes`` modes, or
   as many as reach ``energy``);
3. **stiffness**: ``K_r = B^T K B`` for the initial stiffness and every stored tangent; the one with
   the least mean L2 error on the held-out validation cases wins (every candidate reported);
4. **creep**: unit-force creep runs of the full viscoelastic model at sampled surface nodes;
5. **levels**: full elastic solves at the load levels at the same nodes;
6. **save**: one ``.vrom`` file with basis, operators, tables, surface, material, provenance.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

import viscera as vc
from viscera.rom.reduced_model import ReducedModel, ReducedModelFileError, ReducedModelMismatchError

__all__ = ["BuildConfig", "build_reduced_model", "default_reduced_liver"]


@dataclass(frozen=True)
class BuildConfig:
    """Settings of :func:`build_reduced_model` (SI units).

    Attributes:
        level: liver phantom refinement level (0: about 4055 nodes, the paper's size; -1 for tests).
        n_cases: training load cases (default 24), ``>= 1``.
        n_increments: load increments per case (each one snapshot; default 5).
        n_modes: modes kept (default 8, the paper's); ``None`` to use ``energy``.
        energy: cumulative energy fraction in ``(0, 1]`` that sets the number of modes when
            ``n_modes`` is ``None``.
        validation_cases: held-out cases the stiffness is chosen on (default 6), ``>= 1``.
        magnitude_n: force range of the training and validation cases [N] (default 0.2-1 N).
        creep_nodes: creep-recorded surface nodes (default 6, farthest-point sampled), ``"all"``
            for every free surface node (one full viscoelastic run each), or 0 for no creep.
        creep_duration_s: hold time of each creep run [s] (default 20, the paper's).
        creep_dt_s: time step of the creep runs [s] (default 0.25).
        creep_force_n: creep force [N] (default 1, the paper's unit force).
        roi_radius_m: radius of influence whose nodes are recorded with each creep run [m]
            (default 0.015).
        levels_n: load levels [N] for the magnitude correction (default 0.25, 0.5, 1); empty for none.
        seed: seed of the load design and of the creep-node sampling.
        scheduler: Dask scheduler (``None``: local cluster; an address; ``"serial"``).
        n_workers: local cluster size (default: all cores).
    """

    level: int = 0
    n_cases: int = 24
    n_increments: int = 5
    n_modes: int | None = 8
    energy: float | None = None
    validation_cases: int = 6
    magnitude_n: tuple[float, float] = (0.2, 1.0)
    creep_nodes: int | str = 6
    creep_duration_s: float = 20.0
    creep_dt_s: float = 0.25
    creep_force_n: float = 1.0
    roi_radius_m: float = 0.015
    levels_n: tuple[float, ...] = (0.25, 0.5, 1.0)
    seed: int = 0
    scheduler: str | None = None
    n_workers: int | None = None

    def __post_init__(self) -> None:
        if (self.n_modes is None) == (self.energy is None):
            raise vc.ParameterError("give exactly one of n_modes (e.g. 8) and energy (e.g. 0.9999) in BuildConfig")
        if self.n_modes is not None and self.n_modes < 1:
            raise vc.ParameterError(f"n_modes = {self.n_modes} must be at least 1")
        if self.n_cases < 1 or self.validation_cases < 1 or self.n_increments < 1:
            raise vc.ParameterError(f"n_cases = {self.n_cases}, validation_cases = {self.validation_cases} and "
                                    f"n_increments = {self.n_increments} must all be at least 1")
        if not (self.creep_nodes == "all" or (isinstance(self.creep_nodes, int) and self.creep_nodes >= 0)):
            raise vc.ParameterError(f"creep_nodes = {self.creep_nodes!r}: use a count >= 0 or 'all'")

    def physics(self) -> dict[str, Any]:
        """The settings that change the result (not where or how fast it is computed)."""
        d = asdict(self)
        d.pop("scheduler")
        d.pop("n_workers")
        return json.loads(json.dumps(d))


def build_reduced_model(config: BuildConfig, store_path: str | Path, out_path: str | Path, *,
                        progress: bool = True, problem=None) -> tuple[ReducedModel, dict[str, Any]]:
    """Builds (or resumes building) a reduced model and saves it to ``out_path``.

    Args:
        config: the settings.
        store_path: the snapshot store (created, or reopened and resumed; it must hold the same
            problem and design).
        out_path: the ``.vrom`` file to write.
        progress: show progress bars.
        problem: the ``OrganProblem``; default ``OrganProblem.default_liver(config.level)``.

    Returns:
        ``(model, results)``; ``results`` has ``stiffness_table`` (every candidate's errors),
        ``stiffness`` (the chosen one), ``n_modes``, ``eigenvalues``, ``energy``, the case split,
        ``creep_failed``, ``training`` (the train summary) and ``timings_s`` per stage.
    """
    from viscera.rom.creep import record_creep, sample_creep_nodes
    from viscera.rom.design import design_cases
    from viscera.rom.levels import record_levels
    from viscera.rom.pod import method_of_snapshots, modes_for_energy
    from viscera.rom.problem import OrganProblem
    from viscera.rom.stiffness import select_stiffness
    from viscera.rom.store import SnapshotStore
    from viscera.rom.train import train

    timings: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[name] = now - clock
        clock = now

    if problem is None:
        problem = OrganProblem.default_liver(level=config.level)
    n_total = config.n_cases + config.validation_cases
    cases = design_cases(problem, n_total, magnitude_n=config.magnitude_n, seed=config.seed)
    store = SnapshotStore.open_or_create(store_path, problem, cases, n_increments=config.n_increments,
                                         tangents="final")
    lap("setup")

    # 1. train => snapshots and tangents in the store
    summary = train(store, scheduler=config.scheduler, n_workers=config.n_workers, progress=progress)
    done = set(store.completed())
    train_idx = [i for i in range(config.n_cases) if i in done]
    val_idx = [i for i in range(config.n_cases, n_total) if i in done]
    if not train_idx or not val_idx:
        raise vc.VisceraError(
            f"{len(train_idx)} training and {len(val_idx)} validation cases completed (failures: "
            f"{store.failed()}); at least one of each is needed: lower magnitude_n or add cases"
        )
    lap("train")

    # 2. pod => B
    pod = method_of_snapshots(store.snapshot_matrix(train_idx))
    r = config.n_modes if config.n_modes is not None else modes_for_energy(pod, config.energy)  # type: ignore[arg-type]
    if r > pod.n_modes:
        raise vc.VisceraError(f"{r} modes asked for but the {pod.n_snapshots} snapshots have only {pod.n_modes} "
                              "non-null modes; add training cases or ask for fewer modes")
    free = ~problem.model().constrained.ravel()
    B = pod.modes(r) * free[:, None]
    lap("pod")

    # 3. stiffness => K_r, chosen on the validation cases
    k0 = store.initial_stiffness()
    candidates = {"initial": k0}
    for i in train_idx:
        case = store.case(i)
        for k in case.tangent_increments.tolist():
            lf = case.load_factors[k]
            candidates[f"tangent case {i} at {lf * case.case.magnitude_n:.3g} N"] = case.tangent(k)
    validation = []
    for i in val_idx:
        case = store.case(i)
        validation.append((case.load_factors[-1] * case.force, case.displacements[-1]))
    sel = select_stiffness(B, candidates, validation, free)
    k_r = sel.reduced[sel.best]
    lap("stiffness")

    # 4. creep tables (only for a viscoelastic material)
    creep, creep_nodes = None, None
    if config.creep_nodes and problem.material.prony() is not None:
        creep_nodes = (np.asarray(problem.surface_nodes()) if config.creep_nodes == "all"
                       else sample_creep_nodes(problem, int(config.creep_nodes), seed=config.seed))
        creep = record_creep(problem, creep_nodes, duration_s=config.creep_duration_s, dt_s=config.creep_dt_s,
                             force_n=config.creep_force_n, roi_radius_m=config.roi_radius_m, store=store,
                             scheduler=config.scheduler, n_workers=config.n_workers, progress=progress)
    lap("creep")

    # 5. load levels at the creep nodes (or a fresh sample)
    levels = None
    if config.levels_n:
        if creep is not None:
            nodes = creep.nodes
        elif config.creep_nodes == "all":
            nodes = np.asarray(problem.surface_nodes())
        else:
            nodes = sample_creep_nodes(problem, int(config.creep_nodes) or 6, seed=config.seed)
        levels = record_levels(problem, nodes, config.levels_n, B, k_r, initial_stiffness=k0, store=store,
                               scheduler=config.scheduler, n_workers=config.n_workers, progress=progress)
    lap("levels")

    # 6. save
    table = [{k: v for k, v in row.items()} for row in sel.table]
    provenance = {
        "store": str(Path(store_path).resolve()),
        "store_uuid": getattr(store, "uuid", None),
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "config": config.physics(),
        "config_key": config_key(problem, config),
        "train_cases": train_idx,
        "validation_cases": val_idx,
        "n_train_cases": len(train_idx),
        "n_validation_cases": len(val_idx),
        "n_snapshots": pod.n_snapshots,
        "energy_captured": float(pod.energy[r - 1]),
        "stiffness_table": table,
        "design": [c.to_dict() for c in cases],
        "element": problem.element,
    }
    model = ReducedModel.create(problem, B, k_r, stiffness_name=sel.best, eigenvalues=pod.eigenvalues,
                                creep=creep, levels=levels, provenance=provenance)
    model.save(out_path)
    lap("save")
    results = {
        "out": str(out_path),
        "stiffness": sel.best,
        "stiffness_table": table,
        "stiffness_report": sel.format(),
        "n_modes": r,
        "eigenvalues": pod.eigenvalues.tolist(),
        "energy": pod.energy.tolist(),
        "train_cases": train_idx,
        "validation_cases": val_idx,
        "creep_nodes": [] if creep is None else creep.nodes.tolist(),
        "creep_failed": {} if creep is None else creep.info.get("failed", {}),
        "training": {"done": summary.done, "failed": summary.failed, "skipped": summary.skipped,
                     "seconds": summary.seconds},
        "element": problem.element,
        "timings_s": timings,
    }
    return model, results


def config_key(problem, config: BuildConfig) -> str:
    """Hash of what determines the model: the problem's identity and the physical settings."""
    fp = problem.fingerprint()
    ident = {k: fp[k] for k in ("mesh_sha256", "material", "fixed_sha256", "element")}
    text = json.dumps({"problem": ident, "config": config.physics()}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def default_reduced_liver(cache_dir: str | Path = "results/cache", level: int = 0, *,
                          config: BuildConfig | None = None, progress: bool = True) -> Path:
    """The reduced model of the paper's liver (``OrganProblem.default_liver(level)``, default
    :class:`BuildConfig`), built once into ``cache_dir`` and reused afterwards.

    The file name carries a hash of the mesh, material, supports, element and settings; a cached
    file is reused only if it loads, belongs to this problem and records the same hash. An
    interrupted build resumes from its snapshot store next to it.
    """
    from viscera.rom.problem import OrganProblem

    config = config or BuildConfig(level=level)
    if config.level != level:
        config = BuildConfig(**{**asdict(config), "level": level})
    problem = OrganProblem.default_liver(level=level)
    key = config_key(problem, config)
    cache = Path(cache_dir)
    out = cache / f"liver-l{level}-{key[:16]}.vrom"
    if out.exists():
        try:
            model = ReducedModel.load(out, problem)
            if model.provenance.get("config_key") == key:
                return out
        except (ReducedModelFileError, ReducedModelMismatchError):
            pass  # damaged or stale: rebuilt below
    build_reduced_model(config, cache / f"liver-l{level}-{key[:16]}.store", out, progress=progress, problem=problem)
    return out

