"""The offline pipeline: training snapshots to a saved reduced model.

Stages (each resumable: training cases, creep runs and load-level solves live in the snapshot
store and are not recomputed when the build is run again):

1. **train**: full nonlinear elastic solves of ``n_cases + validation_cases`` designed loads
   (:func:`viscera.rom.train.train`) => snapshots and final tangents in the store. The loads act
   on the free surface nodes of ``region`` (default: a 30 mm sphere around the top surface node,
   the paper's loaded place), the validation cases too; single-node forces, or spread over a
   probe of ``probe_radius_m`` (solved here, kept in store groups ``probe/...``);
2. **pod**: the reductor (:func:`viscera.rom.reductor.reduce`, ``hyper="linear"``): method of
   snapshots on the training cases' increments, plus (``enrich_nodes``) the
   linear responses ``K_0^{-1} e`` to unit loads at region nodes (one sparse factorisation, many
   solves) => ``B`` (``n_modes`` modes, or as many as reach ``energy``);
3. **stiffness**: ``K_r = B^T K B`` for the initial stiffness and every stored tangent; the one with
   the least mean L2 error on the held-out validation cases wins (every candidate reported);
4. **creep**: unit-force creep runs of the full viscoelastic model at sampled surface nodes;
5. **levels**: full elastic solves at the load levels at the same nodes;
6. **save**: one ``.vrom`` file with basis, operators, tables, surface, material, provenance.

That is the founding paper's linear model (``build_reduced_model``, ``default_reduced_liver``).
The default real-time liver is the hyper-reduced nonlinear viscoelastic model
(``build_hyper_model``, ``default_liver_model``): the whole-surface probe design
(:mod:`viscera.rom.probe_design`) solved into a snapshot store, then the same reductor with
``hyper="ecsw"``. With ``HyperConfig(patched=True)`` the same pipeline reduces the store's
training pushes into the patched model instead (node-patch local bases over the whole free surface,
:func:`viscera.rom.patched.build_patched`; ``default_patched_liver``). Both pipelines resume from
their store (the patched one also from its part files) and show progress with time left in every
phase.
"""

from __future__ import annotations

import functools
import hashlib
import json
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

import viscera as vc
from viscera.rom.patched import DEFAULT_M_NODES, DEFAULT_SPACING_M
from viscera.rom.reduced_model import (DEFAULT_CACHE_DIR, ReducedModel, ReducedModelFileError,
                                       ReducedModelMismatchError, error_calibration_of, prime_columns_cache,
                                       read_header)

__all__ = ["BuildConfig", "build_reduced_model", "default_reduced_liver", "DEFAULT_REGION", "linear_enrichment",
           "HyperConfig", "build_hyper_model", "default_liver_model", "default_patched_liver", "format_hyper_results",
           "probe_store_key",
           "DEFAULT_HYPER_MODES", "DEFAULT_HYPER_TAU", "real_time_liver", "shipped_liver_model", "shipped_levels",
           "write_shipped_model", "SHIPPED_DIR"]

#: The default training region (a ``viscera.regions.select`` table, mm): the upper surface within
#: 30 mm of the top surface node, where the paper loads the liver; a 6 mm probe has room to push
#: anywhere in a patch of about 6 cm across.
DEFAULT_REGION: dict[str, Any] = {"sphere": {"centre": "top", "radius": 30.0}}


def _default_region() -> dict[str, Any]:
    return json.loads(json.dumps(DEFAULT_REGION))


@dataclass(frozen=True)
class BuildConfig:
    """Settings of :func:`build_reduced_model` (SI units).

    Attributes:
        level: liver phantom refinement level (0: 3711 nodes, the paper's size; -1 for tests).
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
        region: where the training and validation loads act: a ``viscera.regions.select`` table
            in mm (a sphere's ``centre`` may be ``"top"`` or ``{"node": i}``; see
            :func:`viscera.rom.design.region_nodes`), restricted to free surface nodes; default
            :data:`DEFAULT_REGION`; ``None`` for the whole free surface (the former design).
            Recorded in the model's provenance (``provenance["region"]``, with its node list).
        probe_radius_m: 0 (default) for single-node forces; a radius [m] to spread each training
            and validation force over the surface nodes within it like a probe
            (:func:`viscera.rom.design.probe_patch`).
        enrich_nodes: region nodes (farthest-point sampled; ``"all"`` for every one) whose
            linear unit-load responses ``K_0^{-1} e_x, e_y, e_z`` (spread like the training loads)
            are added to the snapshots (default 48; 0 for none).
        enrich_weight: each linear snapshot is scaled to ``enrich_weight`` times the mean norm of
            the training cases' full-load snapshots (default 1).
        holdout_nodes: nodes that carry no training or validation load and no linear enrichment
            (default none): the load nodes of test cases kept apart for an honest test.
        disjoint_validation: draw the validation cases at nodes that carry no training load
            (default False: both from one design, so a node may carry both).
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
    region: dict[str, Any] | None = field(default_factory=_default_region)
    probe_radius_m: float = 0.0
    enrich_nodes: int | str = 48
    enrich_weight: float = 1.0
    holdout_nodes: tuple[int, ...] = ()
    disjoint_validation: bool = False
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
        if not (self.enrich_nodes == "all" or (isinstance(self.enrich_nodes, int) and self.enrich_nodes >= 0)):
            raise vc.ParameterError(f"enrich_nodes = {self.enrich_nodes!r}: use a count >= 0 or 'all'")
        if not (self.probe_radius_m >= 0 and self.enrich_weight > 0):
            raise vc.ParameterError(f"probe_radius_m = {self.probe_radius_m} must be >= 0 [m] and enrich_weight = "
                                    f"{self.enrich_weight} positive")
        if self.region is not None and not isinstance(self.region, dict):
            raise vc.ParameterError(f"region = {self.region!r}: a regions.select table (dict, mm) or None")

    def physics(self) -> dict[str, Any]:
        """The settings that change the result (not where or how fast it is computed)."""
        d = asdict(self)
        d.pop("scheduler")
        d.pop("n_workers")
        for key in ("holdout_nodes", "disjoint_validation"):
            if not d[key]:
                d.pop(key)  # models built before these settings existed keep their key
        return json.loads(json.dumps(d))


def _closes_phases(fn):
    """Ends the phases :func:`_open_phase` left open when ``fn`` leaves by an exception."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        depth = len(_OPEN_PHASES)
        try:
            return fn(*args, **kwargs)
        finally:
            while len(_OPEN_PHASES) > depth:
                _OPEN_PHASES.pop().close()
    return wrapper


@_closes_phases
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
    from viscera.rom.design import LoadCase, design_cases, region_nodes
    from viscera.rom.levels import record_levels
    from viscera.rom.problem import OrganProblem
    from viscera.rom.reductor import reduce
    from viscera.rom.stiffness import select_stiffness
    from viscera.rom.store import SnapshotStore
    from viscera.rom.train import train

    timings: dict[str, float] = {}
    lap = _lap_timer(timings)

    if problem is None:
        with _phase("liver phantom", progress):
            problem = OrganProblem.default_liver(level=config.level)
    _open_phase("setup: load cases and snapshot store", progress)
    n_total = config.n_cases + config.validation_cases
    roi, region = region_nodes(problem, config.region)
    if config.holdout_nodes:
        roi = np.setdiff1d(roi, np.asarray(config.holdout_nodes, dtype=np.int64))
        if roi.size == 0:
            raise vc.ParameterError(f"holdout_nodes {list(config.holdout_nodes)[:10]} cover the whole training "
                                    "region: hold out fewer nodes or enlarge the region")
    candidates = None if config.region is None and not config.holdout_nodes else roi
    if config.disjoint_validation:
        cases = design_cases(problem, config.n_cases, magnitude_n=config.magnitude_n, seed=config.seed,
                             nodes=candidates, probe_radius_m=config.probe_radius_m)
        rest = np.setdiff1d(roi, [c.node for c in cases])
        if rest.size == 0:
            raise vc.ParameterError("every node of the training region carries a training load: no node is left "
                                    "for disjoint validation cases; use fewer cases or a larger region")
        cases += [replace(c, index=config.n_cases + c.index)
                  for c in design_cases(problem, config.validation_cases, magnitude_n=config.magnitude_n,
                                        seed=config.seed + 1, nodes=rest, probe_radius_m=config.probe_radius_m)]
    else:
        cases = design_cases(problem, n_total, magnitude_n=config.magnitude_n, seed=config.seed,
                             nodes=candidates, probe_radius_m=config.probe_radius_m)
    # The store's design is the single-node form of the cases (its format has no patch); probe
    # cases are solved here and kept in the store's groups.
    plain = [LoadCase(c.index, c.node, c.direction, c.magnitude_n) for c in cases]
    store = SnapshotStore.open_or_create(store_path, problem, plain, n_increments=config.n_increments,
                                         tangents="none" if config.probe_radius_m > 0 else "final",
                                         meta={"probe_radius_m": config.probe_radius_m} if config.probe_radius_m > 0 else None)
    _close_phase()
    lap("setup")

    # 1. train => snapshots and tangents in the store
    if config.probe_radius_m > 0:
        summary, data = _train_probe(store, cases, config, progress)
    else:
        summary = train(store, scheduler=config.scheduler, n_workers=config.n_workers, progress=progress)
        data = _StoreCases(store)
    done = set(data.completed())
    train_idx = [i for i in range(config.n_cases) if i in done]
    val_idx = [i for i in range(config.n_cases, n_total) if i in done]
    if not train_idx or not val_idx:
        raise vc.VisceraError(
            f"{len(train_idx)} training and {len(val_idx)} validation cases completed (failures: "
            f"{store.failed()}); at least one of each is needed: lower magnitude_n or add cases"
        )
    lap("train")

    # 2. pod => B (snapshots of the training cases, and the linear enrichment)
    _open_phase("POD: reduced basis", progress)
    k0 = store.initial_stiffness()
    Q = np.hstack([data.displacements(i).T for i in train_idx])
    enrich = None
    if config.enrich_nodes:
        pool = roi
        if config.disjoint_validation:  # the validation nodes stay unseen by the basis, too
            pool = np.setdiff1d(roi, [cases[i].node for i in val_idx])
        nodes_e = pool if config.enrich_nodes == "all" else _farthest_points(problem.mesh.points, pool,
                                                                                 int(config.enrich_nodes))
        ref = float(np.mean([np.linalg.norm(data.displacements(i)[-1]) for i in train_idx]))
        L = linear_enrichment(problem, k0, nodes_e, probe_radius_m=config.probe_radius_m)
        L *= (config.enrich_weight * ref / np.linalg.norm(L, axis=0))[None, :]
        Q = np.hstack([Q, L])
        enrich = {"nodes": nodes_e.tolist(), "n_snapshots": int(L.shape[1]), "directions": "x, y, z",
                  "weight": config.enrich_weight, "snapshot_norm_m": config.enrich_weight * ref}
    # The one reductor (viscera.rom.reductor.reduce) makes the basis: POD of Q (method of
    # snapshots), zero rows at the fixed dofs; its K_r is the paper way's V^T K_0 V ("initial").
    try:
        red = reduce(problem.model(), Q.T, n_modes=config.n_modes, energy=config.energy or 0.999999, hyper="linear")
    except ValueError as e:
        raise vc.VisceraError(f"{config.n_modes} modes asked for but the {Q.shape[1]} snapshots have fewer "
                              f"non-null modes ({e}); add training cases or ask for fewer modes") from None
    r, B = red.n_modes, red.basis
    free = ~problem.model().constrained.ravel()
    eigenvalues = red.eigenvalues
    energy = np.cumsum(eigenvalues) / eigenvalues.sum()
    _close_phase()
    lap("pod")

    # 3. stiffness => K_r, chosen on the validation cases
    candidates = {"initial": k0}
    for i in train_idx:
        for name, K in data.tangents(i):
            candidates[name] = K
    validation = [data.validation(i) for i in val_idx]
    with _phase(f"reduced stiffness: {len(candidates)} candidates", progress):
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
                             scheduler=config.scheduler, n_workers=config.n_workers, progress=progress,
                             expected_s_per_node=_creep_estimate(summary, config))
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
        "n_snapshots": int(Q.shape[1]),
        "energy_captured": float(energy[r - 1]),
        "stiffness_table": table,
        "design": [c.to_dict() for c in cases],
        "region": {**region, "nodes": roi.tolist(), "n_nodes": int(roi.size),
                   "probe_radius_m": config.probe_radius_m},
        "enrichment": enrich,
        "element": problem.element,
    }
    model = ReducedModel.create(problem, B, k_r, stiffness_name=sel.best, eigenvalues=eigenvalues,
                                creep=creep, levels=levels, provenance=provenance)
    with _phase("save", progress):
        model.save(out_path)
    lap("save")
    results = {
        "out": str(out_path),
        "stiffness": sel.best,
        "stiffness_table": table,
        "stiffness_report": sel.format(),
        "n_modes": r,
        "eigenvalues": eigenvalues.tolist(),
        "energy": energy.tolist(),
        "train_cases": train_idx,
        "validation_cases": val_idx,
        "region": provenance["region"],
        "enrichment": enrich,
        "creep_nodes": [] if creep is None else creep.nodes.tolist(),
        "creep_failed": {} if creep is None else creep.info.get("failed", {}),
        "training": {"done": summary.done, "failed": summary.failed, "skipped": summary.skipped,
                     "seconds": summary.seconds},
        "element": problem.element,
        "timings_s": timings,
    }
    return model, results


class _StoreCases:
    """The training data as the store's cases hold them (single-node loads)."""

    def __init__(self, store) -> None:
        self.store = store

    def completed(self) -> list[int]:
        return self.store.completed()

    def displacements(self, i: int) -> np.ndarray:
        return self.store.case(i).displacements

    def tangents(self, i: int):
        case = self.store.case(i)
        for k in case.tangent_increments.tolist():
            lf = case.load_factors[k]
            yield f"tangent case {i} at {lf * case.case.magnitude_n:.3g} N", case.tangent(k)

    def validation(self, i: int):
        case = self.store.case(i)
        return case.load_factors[-1] * case.force, case.displacements[-1]


class _ProbeCases:
    """The training data of probe cases, from the store's groups ``probe/<key>/<index>``."""

    def __init__(self, store, cases, prefix: str) -> None:
        self.store, self.cases, self.prefix = store, cases, prefix

    def completed(self) -> list[int]:
        return sorted(int(g.rsplit("/", 1)[1]) for g in self.store.list_groups(self.prefix + "/"))

    def _read(self, i: int):
        return self.store.read_group(f"{self.prefix}/{i:06d}")[0]

    def displacements(self, i: int) -> np.ndarray:
        return np.asarray(self._read(i)["displacements"])

    def tangents(self, i: int):
        import scipy.sparse as sps

        a = self._read(i)
        if "tangent_data" in a:
            k0 = self.store.initial_stiffness()
            K = sps.csc_matrix((np.asarray(a["tangent_data"]), k0.indices, k0.indptr), shape=k0.shape)
            yield f"tangent case {i} at {self.cases[i].magnitude_n:.3g} N", K

    def validation(self, i: int):
        a = self._read(i)
        n = self.store.problem.mesh.n_nodes
        return float(a["load_factors"][-1]) * self.cases[i].force_vector(n), np.asarray(a["displacements"][-1])


def _probe_run(item):
    """Task: one probe case, the full nonlinear elastic solve (as ``train.solve_case``)."""
    problem, case, n_increments, tangent = item
    n = problem.mesh.n_nodes
    model = problem.model(case.loads())
    history = vc.Solver().quasi_static(model, model.new_state(), 1.0, 1.0 / n_increments,
                                       record_nodes=np.arange(n))
    times = np.asarray(history["time"], dtype=np.float64)
    keep = times > 0.0
    lf = times[keep]
    if lf.size == 0 or abs(lf[-1] - 1.0) > 1e-9:
        raise vc.NotConvergedError(f"probe case {case.index}: the solve stopped before the full load")
    u = np.asarray(history["displacement"], dtype=np.float64)[keep].reshape(lf.size, 3 * n)
    out = {"load_factors": lf, "displacements": u}
    if tangent:
        out["tangent_data"] = np.asarray(model.assemble(u[-1].reshape(n, 3), tangent=True)["data"])
    return out


def _train_probe(store, cases, config: BuildConfig, progress: bool):
    """Solves the probe cases not yet in the store's groups (resumable), like ``train``."""
    from viscera.rom.train import TrainSummary, map_tasks

    key = hashlib.sha256(json.dumps([c.to_dict() for c in cases] + [config.n_increments],
                                    sort_keys=True).encode()).hexdigest()[:12]
    data = _ProbeCases(store, cases, f"probe/{key}")
    done = set(data.completed())
    todo = [(store.problem, c, config.n_increments, c.index < config.n_cases) for c in cases if c.index not in done]
    t0 = time.perf_counter()

    def keep(item, run):
        store.write_group(f"{data.prefix}/{item[1].index:06d}", run, {"case": item[1].to_dict()})

    failures: dict[int, str] = {}
    n_workers = config.n_workers
    if todo:
        if config.scheduler is None:
            from dask.system import CPU_COUNT

            n_workers = min(int(n_workers or CPU_COUNT), len(todo))
        _, failures = map_tasks(_probe_run, todo, scheduler=config.scheduler, n_workers=n_workers,
                                desc="probe cases", unit="case", on_result=keep, progress=progress)
    summary = TrainSummary(done=len(todo) - len(failures), failed={todo[i][1].index: r for i, r in failures.items()},
                           skipped=len(done), seconds=time.perf_counter() - t0,
                           scheduler=config.scheduler or "local", n_workers=int(n_workers or 1) if todo else 0)
    return summary, data


def linear_enrichment(problem, k0, nodes, *, probe_radius_m: float = 0.0):
    """Linear responses ``u = K_0^{-1} f`` ``(3n, 3 m)`` [m/N] to unit forces along x, y and z at
    each of ``nodes`` (spread over a probe of ``probe_radius_m`` if positive): one sparse LU
    factorisation of ``K_0`` over the free dofs (``scipy.sparse.linalg.splu``), then two
    triangular solves per column."""
    import scipy.sparse as sps
    import scipy.sparse.linalg as spla

    from viscera.rom.design import probe_patch

    n = problem.mesh.n_nodes
    free = ~problem.model().constrained.ravel()
    lu = spla.splu(sps.csc_matrix(k0)[free][:, free].tocsc())
    nodes = np.asarray(nodes, dtype=np.int64).ravel()
    F = np.zeros((int(free.sum()), 3 * nodes.size))
    for j, a in enumerate(nodes.tolist()):
        patch = probe_patch(problem, a, probe_radius_m) if probe_radius_m > 0 else ((a, 1.0),)
        for b, w in patch:
            f = np.zeros((3 * n, 3))
            f[3 * b: 3 * b + 3, :] = w * np.eye(3)
            F[:, 3 * j: 3 * j + 3] += f[free]
    U = np.zeros((3 * n, F.shape[1]))
    U[free] = lu.solve(F)
    return U


def _farthest_points(points, nodes, m: int):
    """``m`` of ``nodes`` spread by farthest-point sampling (starting at the first), sorted."""
    nodes = np.asarray(nodes, dtype=np.int64)
    if m >= nodes.size:
        return nodes
    x = points[nodes]
    chosen = [0]
    d = np.linalg.norm(x - x[0], axis=1)
    for _ in range(m - 1):
        k = int(np.argmax(d))
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(x - x[k], axis=1))
    return np.sort(nodes[chosen])


def _creep_estimate(summary, config: BuildConfig) -> float | None:
    """A rough time of one creep run [s] for its progress bar, before a run has finished: one
    training case's time per load increment (each a Newton solve on the full model) times the
    creep run's time steps (each one too). ``None`` when training solved nothing here (resumed)."""
    done = int(getattr(summary, "done", 0) or 0)
    seconds = float(getattr(summary, "seconds", 0.0) or 0.0)
    if done <= 0 or not seconds > 0:
        return None
    from dask.system import CPU_COUNT

    workers = 1 if config.scheduler == "serial" else int(config.n_workers or CPU_COUNT)
    per_increment = seconds * min(workers, done) / done / max(config.n_increments, 1)
    return per_increment * config.creep_duration_s / config.creep_dt_s


_OPEN_PHASES: list[Any] = []  # the one-unit bars of :func:`_open_phase`, innermost last


def _open_phase(name: str, enabled: bool) -> None:
    """Starts a one-step build phase's bar (see :func:`_phase`); :func:`_close_phase` ends it."""
    from viscera.progress import Progress

    _OPEN_PHASES.append(Progress(1, name, "phase", sys.stderr, enabled))


def _close_phase() -> None:
    """Ends the innermost phase of :func:`_open_phase`, done."""
    bar = _OPEN_PHASES.pop()
    bar.update(1)
    bar.close()


def _cached_model_is_current(path: Path, problem, key: str | None = None) -> bool:
    """True if ``path`` holds a reduced model (its header: :func:`read_header`, no arrays read and
    no basis formed, so the caller's one load is the only one) that belongs to ``problem`` (mesh,
    material, supports, element) and records the settings hash ``key`` (``None``: any); a damaged
    or stale header is False (the caller rebuilds). A file whose arrays are damaged behind a sound
    header fails at that load, with the file named."""
    from viscera.rom.problem import identity_differences

    if not path.exists():
        return False
    try:
        prov = read_header(path).get("provenance") or {}
    except ReducedModelFileError:
        return False
    if key is not None and prov.get("config_key") != key:
        return False
    fp = prov.get("fingerprint")
    return bool(fp) and prov.get("mesh_sha256") == problem.mesh.sha256() and not identity_differences(
        fp, problem.fingerprint())


def _lap_timer(timings: dict[str, float]) -> Callable[[str], None]:
    """A ``lap(name)`` function that stores in ``timings[name]`` the wall time [s] since the last
    lap (or since this call)."""
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[name] = now - clock
        clock = now

    return lap


@contextmanager
def _phase(name: str, enabled: bool, expected_s: float | None = None) -> Iterator[None]:
    """A build phase that is one step (no units to count) shown as a one-unit progress bar, so
    its elapsed time keeps moving (the bar's heartbeat) instead of a silent pause; ``expected_s``
    [s], an estimate of the phase, is shown as its time left."""
    from viscera.progress import progress as progress_bar

    with progress_bar(1, name, "phase", enabled=enabled, expected_s=expected_s) as bar:
        yield
        bar.update(1)


def config_key(problem, config: BuildConfig) -> str:
    """Hash of what determines the model: the problem's identity and the physical settings."""
    fp = problem.fingerprint()
    ident = {k: fp[k] for k in ("mesh_sha256", "material", "fixed_sha256", "element")}
    text = json.dumps({"problem": ident, "config": config.physics()}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def default_reduced_liver(cache_dir: str | Path = DEFAULT_CACHE_DIR, level: int = 0, *,
                          config: BuildConfig | None = None, progress: bool = True) -> Path:
    """The reduced model of the paper's liver (``OrganProblem.default_liver(level)``), built once
    into ``cache_dir`` and reused afterwards. Without ``config``: the default :class:`BuildConfig`
    (the top region, 48 enrichment nodes) with the viewer's 6 mm probe loads and 16 modes, the
    interactive model (docs/reduction.md, "Training region").

    The file name carries a hash of the mesh, material, supports, element and settings; a cached
    file is reused only if it loads, belongs to this problem and records the same hash. An
    interrupted build resumes from its snapshot store next to it.
    """
    from viscera.rom.problem import OrganProblem

    config = config or BuildConfig(level=level, probe_radius_m=0.006, n_modes=16)
    if config.level != level:
        config = BuildConfig(**{**asdict(config), "level": level})
    with _phase(f"liver phantom (level {level})", progress):
        problem = OrganProblem.default_liver(level=level)
    key = config_key(problem, config)
    cache = Path(cache_dir)
    out = cache / f"liver-l{level}-{key[:16]}.vrom"
    if _cached_model_is_current(out, problem, key):
        return out
    build_reduced_model(config, cache / f"liver-l{level}-{key[:16]}.store", out, progress=progress, problem=problem)
    return out



# ----------------------------------------------------------------------------------------------
# the hyper-reduced real-time liver: whole-surface probe design -> reductor -> .vrom

#: Modes of the default real-time liver. 12 keeps the offline ECSW fit to seconds (level -1) or
#: minutes (level 0) and the online step near the haptic budget (docs/reduction.md, measured rates).
DEFAULT_HYPER_MODES = 12
#: ECSW tolerance of the default real-time liver (``reductor.reduce(tau=...)``): 1e-2 samples
#: 75 elements + 89 nodes at level -1 with 12 modes (1e-3 many more, and a slower step).
DEFAULT_HYPER_TAU = 1e-2


@dataclass(frozen=True)
class HyperConfig:
    """Settings of :func:`build_hyper_model` (SI units).

    Attributes:
        level: liver phantom refinement level (0: the default liver; -1 coarse, for tests).
        n_modes: POD modes r of the reductor, ``>= 1``.
        tau: ECSW tolerance in (0, 1) (``viscera.rom.reductor.reduce``).
        design: the whole-surface probe design; ``None`` for
            :func:`viscera.rom.probe_design.default_probe_design` at ``level``.
        qlv: train the ECSW weights on the snapshots as time series, so the viscous (QLV) force is
            fitted too (default True); False fits the elastic force only.
        scheduler: Dask scheduler for the training solves (``None``: a local cluster; an address of
            a running one; ``"serial"``).
        n_workers: local cluster size (default: all cores).
        patched: build the patched model (one node-patch basis and ECSW reduction per patch centre,
            :func:`viscera.rom.patched.build_patched`) instead of one POD basis; ``n_modes`` is then
            unused (each patch has ``4 patch_nodes`` modes) and ``tau`` is each patch's tolerance.
        patch_spacing_m: spacing of the patch centres [m] (``patched`` only).
        patch_nodes: nearest free surface nodes per patch basis (``patched`` only).
        patch_push_force_n: force [N] of the full-model force push at every patch node whose
            0.4 and 1.0 ramp records join the node's columns (``patched`` only; None: none;
            :class:`viscera.rom.patch_training.ForcePushes`).
    """

    level: int = 0
    n_modes: int = DEFAULT_HYPER_MODES
    tau: float = DEFAULT_HYPER_TAU
    design: Any = None
    qlv: bool = True
    scheduler: str | None = None
    n_workers: int | None = None
    patched: bool = False
    patch_spacing_m: float = DEFAULT_SPACING_M
    patch_nodes: int = DEFAULT_M_NODES
    patch_push_force_n: float | None = None

    def __post_init__(self) -> None:
        if int(self.n_modes) != self.n_modes or self.n_modes < 1:
            raise vc.ParameterError(f"n_modes = {self.n_modes} must be a whole number of modes >= 1")
        if not 0.0 < self.tau < 1.0:
            raise vc.ParameterError(f"tau = {self.tau} must lie in (0, 1): it is the relative ECSW residual")
        if self.n_workers is not None and self.n_workers < 1:
            raise vc.ParameterError(f"n_workers = {self.n_workers}: need at least one worker")
        if self.patched:
            self.patch_parameters()  # its own checks: spacing a positive length, nodes >= 1

    @property
    def operator(self) -> str:
        """The reduced operator built: ``"patched"`` or ``"hyper"``."""
        return "patched" if self.patched else "hyper"

    def probe_design(self):
        """The design used (``design`` or the level's default)."""
        from viscera.rom.probe_design import default_probe_design

        return self.design if self.design is not None else default_probe_design(self.level)

    def patch_parameters(self):
        """The :class:`viscera.rom.patched.PatchParameters` of a patched build: the spacing, nodes
        and ``tau`` given here, the probe radius and ramp time of the design's protocol."""
        from viscera.rom.patched import PatchParameters

        from viscera.rom.patch_training import ForcePushes

        protocol = self.probe_design().protocol
        pushes = None if self.patch_push_force_n is None else ForcePushes(float(self.patch_push_force_n))
        return PatchParameters(spacing_m=float(self.patch_spacing_m), m_nodes=self.patch_nodes, tau=float(self.tau),
                               radius_m=protocol.radius_m, pseudo_time_s=protocol.ramp_s, push_columns=pushes)

    def physics(self) -> dict[str, Any]:
        """The settings that change the model (not where or how fast it is computed)."""
        out = {"level": self.level, "tau": float(self.tau), "qlv": bool(self.qlv),
               "design": self.probe_design().to_dict()}
        if self.patched:
            return {**out, "patch": self.patch_parameters().to_dict()}
        return {**out, "n_modes": int(self.n_modes)}


def _problem_identity(problem) -> dict[str, Any]:
    fp = problem.fingerprint()
    return {k: fp[k] for k in ("mesh_sha256", "material", "fixed_sha256", "element")}


def probe_store_key(problem, design) -> str:
    """16 hex digits naming the snapshot store of ``design`` on ``problem`` (mesh, material,
    supports, element and the design), so a build and a benchmark on the same data share it."""
    text = json.dumps({"problem": _problem_identity(problem), "design": design.to_dict()}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def hyper_config_key(problem, config: HyperConfig) -> str:
    """Hash of what determines a hyper-reduced model: the problem's identity and the physics settings."""
    text = json.dumps({"problem": _problem_identity(problem), "config": config.physics(),
                       "operator": config.operator}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def reduce_expected_s(n_snapshots: int, n_modes: int, n_entities: int, tau: float) -> float:
    """A rough time [s] of ``reductor.reduce`` for the progress bar before it has run: projected
    contributions ``O(m r E)`` and the NNLS passes, calibrated on the level -1 liver (312 snapshots,
    12 modes, 3142 entities, tau 1e-2: 2.7 s on a shared 2-core machine)."""
    import math

    return 1.0e-7 * n_snapshots * n_modes * n_entities * max(1.0, math.log10(1.0 / tau)) ** 2


def _training_snapshots(store, roles: tuple[str, ...] = ("train",), *, points: bool = False):
    """``(Q (m, 3n) [m], times (m,) [s], cases)`` of the completed probe cases with ``roles``; with
    ``points``, also ``(m, 3)`` each snapshot's probe position [m] (last)."""
    from viscera.rom.probe_design import store_cases

    done = set(store.completed())
    cases = [c for c in store_cases(store) if c.role in roles and c.index in done]
    if not cases:
        raise vc.VisceraError(f"no {'/'.join(roles)} probe case of the store {store.path} completed (failures: "
                              f"{store.failed()}); nothing to reduce: lower the design's depths or forces")
    Q, T, P = [], [], []
    for c in cases:
        data = store.case(c.index)
        Q.append(np.asarray(data.displacements, dtype=np.float64))
        T.append(np.asarray(data.stats["times_s"], dtype=np.float64)[: data.displacements.shape[0]])
        P.append(np.repeat(np.asarray(c.point, dtype=np.float64).reshape(1, 3), Q[-1].shape[0], axis=0))
    if points:
        return np.vstack(Q), np.concatenate(T), cases, np.vstack(P)
    return np.vstack(Q), np.concatenate(T), cases


def _reduce_task(item: tuple[str, str, int, float, bool]):
    """Dask task: the reductor on the training snapshots of the probe store at ``item[0]``."""
    from viscera.rom.reductor import reduce
    from viscera.rom.store import SnapshotStore, StoreError

    path, store_uuid, n_modes, tau, qlv = item
    store = SnapshotStore.open(path, clean=False)
    if store.uuid != store_uuid:
        raise StoreError(f"the snapshot store at {path} was replaced during the build; rerun it")
    Q, T, _ = _training_snapshots(store)
    return reduce(store.problem.model(viscoelastic=True), Q, n_modes=n_modes, times=T if qlv else None,
                  hyper="ecsw", tau=tau)


def _reduce_on_worker(store, config: HyperConfig, expected_s: float, progress: bool):
    """The reduce phase as one task on a worker process (a local one-worker cluster, or the
    ``--scheduler`` cluster; ``"serial"``: in this process). A worker runs BLAS single-threaded
    (``train.WORKER_ENV``): the NNLS's many small least-squares solves were 10 times slower with
    BLAS threads competing for a loaded machine (level -1: 9.9 s against 99-138 s at load 22)."""
    from viscera.rom.train import map_tasks

    item = (str(Path(store.path).resolve()), store.uuid, int(config.n_modes), float(config.tau), bool(config.qlv))
    results, failures = map_tasks(_reduce_task, [item], scheduler=config.scheduler,
                                  n_workers=1 if config.scheduler is None else None,
                                  desc=f"reduce: POD ({config.n_modes} modes) + ECSW (tau {config.tau:g})",
                                  unit="reduction", progress=progress, expected_s=expected_s)
    if failures:
        raise vc.VisceraError(f"the reduction failed: {failures[0]}")
    return results[0]


def _calibrate_error_check(rom: ReducedModel, problem, store, design, progress: bool) -> dict[str, Any] | None:
    """The online error check's threshold calibrated on the design's SELECTION cases
    (:mod:`viscera.rom.error_calibration`; never its test cases), or ``None`` when the design has
    none or no check can be built for the model (the loop then uses its default threshold)."""
    import viscera._core as core
    from viscera.rom import probe_design as pd
    from viscera.rom.error_calibration import calibrate_error_check

    done = set(store.completed())
    cases = [c for c in pd.store_cases(store) if c.role == "select" and c.index in done]
    if not cases or not hasattr(core, "ErrorCheck"):
        return None
    runtime = rom.runtime()
    try:
        check = core.ErrorCheck(rom.full_model(), runtime.surface_nodes)
    except (vc.VisceraError, ValueError) as e:  # e.g. supports that leave a rigid motion (singular K_0)
        print(f"calibrate: no error check can be built for this model ({e}); the loop's default threshold "
              f"applies", file=sys.stderr, flush=True)
        return None
    refs = {c.index: np.asarray(store.case(c.index).displacements) for c in cases}
    k = pd.probe_stiffness(problem, design.protocol)
    return calibrate_error_check(check, runtime, problem, cases, refs, design.protocol, k, progress=progress)


def calibrate_saved_model(model_path: str | Path, store_path: str | Path | None = None, *,
                          progress: bool = True) -> dict[str, Any] | None:
    """Calibrates the error check of the hyper-reduced model saved at ``model_path`` on the
    selection cases of the snapshot store it was trained from (``store_path``, default the store
    its provenance names) and rewrites the file (atomically) with ``hyper["error_check"]`` and the
    coverage's ``base_error``: what :func:`build_hyper_model` does for a new model, for a file
    built before it did. Returns the calibration (``None`` when the store has no selection case).

    Raises ``viscera.VisceraError`` if the model is not hyper-reduced, or the store is not the
    one it was trained from (another store's selection cases may be its training cases)."""
    from viscera.rom import probe_design as pd
    from viscera.rom.store import SnapshotStore

    rom = ReducedModel.load(model_path)
    if rom.operator not in ("hyper", "patched"):
        raise vc.VisceraError(f"{model_path} holds a {rom.operator!r} model; only a hyper-reduced or patched model "
                              "carries the Newton-step error check")
    prov = rom.provenance
    path = Path(store_path or prov.get("store") or "")
    if not str(path) or not path.exists():
        raise vc.VisceraError(f"{model_path}: its snapshot store {str(path)!r} does not exist; pass store_path, "
                              "or rebuild the model (`viscera train --design probe --reduce`)")
    store = SnapshotStore.open(path, clean=False)
    if prov.get("store_uuid") is not None and store.uuid != prov["store_uuid"]:
        raise vc.VisceraError(f"{model_path} was trained from the store {prov['store_uuid']}, not {path} "
                              f"({store.uuid}): its selection cases might be the model's training cases")
    design = pd.ProbeDesign.from_dict(store.meta["probe_design"])
    rom.check_compatible(store.problem, source=str(model_path))
    calibration = _calibrate_error_check(rom, store.problem, store, design, progress)
    if calibration is None:
        return None
    rom.record_error_calibration(calibration)
    rom.save(model_path)
    return calibration


@_closes_phases
def build_hyper_model(config: HyperConfig, store_path: str | Path, out_path: str | Path, *, problem=None,
                      cases=None, progress: bool = True) -> tuple[ReducedModel, dict[str, Any]]:
    """Builds (or resumes) the hyper-reduced nonlinear viscoelastic model and saves it to ``out_path``.

    Phases, each with a progress bar and time left: the liver phantom; **train** (the probe
    design's full nonlinear viscoelastic solves on Dask into the snapshot store at ``store_path``:
    resumable, finished cases are kept); **snapshots** (the training cases' records and times);
    **reduce** (:func:`viscera.rom.reductor.reduce`: POD + ECSW on the training snapshots,
    ``hyper="ecsw"``); **calibrate** (the online error check's threshold on the design's
    selection cases, :mod:`viscera.rom.error_calibration`); **save** (one ``.vrom``, operator
    ``"hyper"``, with the design's coverage for the online error indicator). Selection and test
    cases of the design stay out of the snapshots.
    With ``config.patched`` the reduce phase is :func:`viscera.rom.patched.build_patched` on the
    same snapshots (static responses, one ECSW reduction per patch, each with its bar; part files
    in :func:`patched_parts_dir`, resumable) and the file holds operator ``"patched"``.

    Args:
        config: the settings.
        store_path: the probe design's snapshot store (created, or reopened and resumed).
        out_path: the ``.vrom`` file to write.
        problem: the ``OrganProblem``; default ``OrganProblem.default_liver(config.level)``.
        cases: the probe cases to solve instead of the design's own (e.g. with some positions left
            out for a disjoint test); their indices must run 0, 1, ...
        progress: show progress bars.

    Returns:
        ``(model, results)``; ``results`` has ``solves`` (done in this call, complete, failed,
        ``seconds`` of this call, ``case_seconds`` summed over every case, scheduler, workers),
        ``n_snapshots``, ``n_modes``, ``sampled_elements``, ``sampled_nodes`` (each
        ``{"sampled", "of"}``), ``ecsw`` (achieved residuals),
        ``vrom_bytes``, ``error_check`` (the calibration, or ``None``), ``timings_s`` per phase
        and ``out``.
    """
    from viscera.rom import probe_design as pd
    from viscera.rom.problem import OrganProblem
    from viscera.rom.train import train

    timings: dict[str, float] = {}
    lap = _lap_timer(timings)

    if problem is None:
        with _phase(f"liver phantom (level {config.level})", progress):
            problem = OrganProblem.default_liver(level=config.level)
    design = config.probe_design()
    with _phase("setup: probe design and snapshot store", progress):
        store = pd.probe_store(store_path, problem, design, cases=cases)
    lap("setup")
    summary = train(store, scheduler=config.scheduler, n_workers=config.n_workers, progress=progress)
    lap("train")
    with _phase("snapshots: training cases from the store", progress):
        Q, T, used, QP = _training_snapshots(store, points=True)
    lap("snapshots")
    if config.patched:
        return _build_patched_model(config, problem, store, store_path, out_path, Q, T, QP, used, summary, timings,
                                    lap, progress)
    n_entities = problem.mesh.n_tets + problem.mesh.n_nodes
    expected = reduce_expected_s(Q.shape[0], config.n_modes, n_entities, config.tau)
    red = _reduce_on_worker(store, config, expected, progress)
    lap("reduce")
    positions = np.array([c.point for c in used], dtype=np.float64)
    eligible = pd.eligible_nodes(problem, design.end_clearance_m if design.end_clearance_m is not None
                                 else design.protocol.radius_m)
    # The indicator's force limit is the largest probe force the training saw: the reactions of the
    # depth-controlled pushes (up to max_depth_m) exceed the force-controlled targets.
    trained_force = max([design.max_force_n] + [float(np.linalg.norm(np.asarray(store.case(c.index).stats.get(
        "probe_force_n", [[0.0, 0.0, 0.0]])), axis=-1).max()) for c in used])
    coverage = {"points": positions, "radius_m": pd.coverage_radius(problem.mesh.points, eligible, positions),
                "max_depth_m": design.max_depth_m, "max_force_n": trained_force}
    solves = _solves(store, summary)
    provenance = _provenance(config, problem, store, store_path, used, Q)
    provenance["design"]["coverage_radius_m"] = coverage["radius_m"]
    rom = ReducedModel.from_reduction(problem, red, provenance=provenance, coverage=coverage)
    calibration = _calibrate_error_check(rom, problem, store, design, progress)
    if calibration is not None:
        rom.record_error_calibration(calibration)
    lap("calibrate")
    with _phase("save", progress):
        rom.save(out_path)
    lap("save")
    d = red.diagnostics
    results = {
        "out": str(out_path),
        "solves": solves,
        "n_snapshots": int(Q.shape[0]),
        "n_modes": red.n_modes,
        "sampled_elements": {"sampled": int(red.elements.size), "of": int(problem.mesh.n_tets)},
        "sampled_nodes": {"sampled": int(red.nodes.size), "of": int(problem.mesh.n_nodes)},
        "ecsw": {k: d[k] for k in ("ecsw_elements", "ecsw_nodes") if k in d},
        "pod_energy": d.get("pod_energy"),
        "vrom_bytes": Path(out_path).stat().st_size,
        "error_check": calibration,
        "timings_s": {**timings, **{k: v for k, v in d.items() if k.startswith("time_")}},
    }
    return rom, results


def _solves(store, summary) -> dict[str, Any]:
    """The training solves' summary of a build's results (this call's and the whole store's)."""
    complete = store.completed()
    # what the whole training cost, also when this call resumed it: each case's own wall time
    case_seconds = float(sum(float(store.case(i).stats.get("seconds", 0.0)) for i in complete))
    return {"done": summary.done, "complete": len(complete), "failed": len(store.failed()),
            "seconds": summary.seconds, "case_seconds": case_seconds, "scheduler": summary.scheduler,
            "n_workers": summary.n_workers}


def _provenance(config: HyperConfig, problem, store, store_path, used, Q) -> dict[str, Any]:
    """The provenance of a model built from the probe store: store, settings and their hash, design."""
    return {
        "store": str(Path(store_path).resolve()),
        "store_uuid": getattr(store, "uuid", None),
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "config": config.physics(),
        "config_key": hyper_config_key(problem, config),
        "design": {"kind": "probe, whole free surface", "n_train_cases": len(used),
                   "train_cases": [c.index for c in used], "failed_cases": sorted(store.failed())},
        "n_snapshots": int(Q.shape[0]),
        "element": problem.element,
    }


def patched_parts_dir(out_path: str | Path) -> Path:
    """The folder of a patched model's part files (per patch, and the static responses) next to
    its ``.vrom``: ``<model>.parts``."""
    return Path(out_path).with_suffix(".parts")


def _build_patched_model(config: HyperConfig, problem, store, store_path, out_path, Q, T, QP, used, summary,
                         timings: dict[str, float], lap, progress: bool) -> tuple[ReducedModel, dict[str, Any]]:
    """The reduce and save phases of :func:`build_hyper_model` for ``config.patched``:
    :func:`viscera.rom.patched.build_patched` on the training pushes (its own bars: static
    responses, one ECSW reduction per patch, the parts checked), parts in :func:`patched_parts_dir`."""
    from viscera.rom.patched import build_patched

    provenance = _provenance(config, problem, store, store_path, used, Q)
    rom = build_patched(problem, Q, T, QP, config.patch_parameters(), parts_dir=patched_parts_dir(out_path),
                        provenance=provenance, progress=progress, scheduler=config.scheduler,
                        n_workers=config.n_workers)
    lap("reduce")
    # the same calibration as the single-basis model, on the same selection cases
    calibration = _calibrate_error_check(rom, problem, store, config.probe_design(), progress)
    if calibration is not None:
        rom.record_error_calibration(calibration)
    lap("calibrate")
    with _phase("save", progress):
        rom.save(out_path)
    lap("save")
    pt = rom.patched or {}
    results = {
        "out": str(out_path),
        "operator": "patched",
        "solves": _solves(store, summary),
        "n_snapshots": int(Q.shape[0]),
        "n_patches": rom.n_patches,
        "n_modes": int(np.max(np.diff(pt["mode_offsets"]))),
        "sampled_elements": {"sampled": int(np.median(np.diff(pt["element_offsets"]))),
                             "of": int(problem.mesh.n_tets), "per": "patch (median)"},
        "sampled_nodes": {"sampled": int(np.median(np.diff(pt["node_offsets"]))),
                          "of": int(problem.mesh.n_nodes), "per": "patch (median)"},
        "column_nodes": int(pt["columns"].nodes.size),
        "vrom_bytes": Path(out_path).stat().st_size,
        "error_check": calibration,
        "timings_s": {**timings, "static_responses": float(pt.get("static_responses_s", 0.0))},
    }
    return rom, results


def format_hyper_results(results: dict[str, Any]) -> str:
    """The report lines of :func:`build_hyper_model`'s results: solves, basis, samples, size, times."""
    s, e, n = results["solves"], results["sampled_elements"], results["sampled_nodes"]
    t = results["timings_s"]
    if results.get("operator") == "patched":
        basis = (f"basis: {results['n_patches']} patches of {results['n_modes']} modes (columns of "
                 f"{results['column_nodes']} surface nodes), ECSW on {results['n_snapshots']} snapshots + "
                 "pseudo-states")
        ecsw = (f"ECSW per patch (median): {e['sampled']} of {e['of']} elements, {n['sampled']} of {n['of']} nodes "
                "sampled")
    else:
        basis = f"basis: {results['n_modes']} modes from {results['n_snapshots']} snapshots"
        ecsw = f"ECSW: {e['sampled']} of {e['of']} elements, {n['sampled']} of {n['of']} nodes sampled"
    return "\n".join([
        f"solves: {s['complete']} complete ({s['done']} in this run, {s['seconds']:.1f} s, {s['scheduler']}, "
        f"{s['n_workers']} workers), {s['failed']} failed; {s['case_seconds']:.0f} s of case solves in all",
        basis,
        ecsw,
        f"model file: {results['out']} ({results['vrom_bytes'] / 1e6:.2f} MB)",
        *([] if not results.get("error_check") else [_format_calibration(results["error_check"])]),
        "phases [s]: " + ", ".join(f"{k} {v:.1f}" for k, v in t.items()),
    ])


def _format_calibration(c: dict[str, Any]) -> str:
    """One report line of an error check calibration (:mod:`viscera.rom.error_calibration`)."""
    rho = "n/a" if c.get("spearman") is None else f"{c['spearman']:.2f}"
    return (f"error check: threshold {c['threshold']:.3g} ({c['rule']} rule, target {c['target']:.3g}) on "
            f"{c['n_records']} ramp records of {c['n_cases']} selection cases: {c['flagged_above_target']} of "
            f"{c['n_above_target']} above the target flagged, {c['flagged_below_target']} false alarms, "
            f"Spearman {rho}, estimate / truth {c['ratio_median']:.2f} (median)")


def default_liver_model(level: int = 0, cache_dir: str | Path = DEFAULT_CACHE_DIR, *,
                        config: HyperConfig | None = None, progress: bool = True) -> tuple[Path, dict[str, Any] | None]:
    """The default real-time liver of phantom ``level``: the hyper-reduced model trained on the
    whole-surface probe design (:func:`build_hyper_model` with :class:`HyperConfig`'s defaults),
    built once into ``cache_dir`` and reused afterwards.

    The snapshot store is ``cache_dir/probe-l{level}-<design key>.zarr`` (shared with
    ``benchmarks/rom_anywhere.py``; an interrupted build resumes from it), the model
    ``cache_dir/liver-{operator}-l{level}-<settings hash>.vrom`` (``hyper``, or ``patched`` for a
    ``config`` with ``patched=True``: :func:`default_patched_liver`, parts in
    ``<model>.parts``); a cached file is reused only if it loads, belongs to this problem and
    records the same settings hash.

    Returns ``(path, results)``: ``results`` of the build, or ``None`` when the cached file was reused.
    """
    from viscera.rom.problem import OrganProblem

    config = config or HyperConfig(level=level)
    if config.level != level:
        config = replace(config, level=level)
    with _phase(f"liver phantom (level {level})", progress):
        problem = OrganProblem.default_liver(level=level)
    key = hyper_config_key(problem, config)
    cache = Path(cache_dir)
    out = cache / f"liver-{config.operator}-l{level}-{key[:16]}.vrom"
    if _cached_model_is_current(out, problem, key):
        return out, None
    store = cache / f"probe-l{level}-{probe_store_key(problem, config.probe_design())}.zarr"
    _, results = build_hyper_model(config, store, out, problem=problem, progress=progress)
    return out, results


def default_patched_liver(level: int = 0, cache_dir: str | Path = DEFAULT_CACHE_DIR, *,
                          spacing_m: float = DEFAULT_SPACING_M, m_nodes: int = DEFAULT_M_NODES,
                          config: HyperConfig | None = None,
                          progress: bool = True) -> tuple[Path, dict[str, Any] | None]:
    """The patched liver of phantom ``level`` (node-patch local bases over the whole free surface,
    docs/local-bases.md "The patched model"): :func:`default_liver_model` with
    ``HyperConfig(patched=True, patch_spacing_m=spacing_m [m], patch_nodes=m_nodes)`` (or
    ``config``, made patched), trained on the same probe store, built once into ``cache_dir``
    (``liver-patched-l{level}-<settings hash>.vrom``, resumable from its part files) and reused
    afterwards. Returns ``(path, results or None)`` as :func:`default_liver_model`."""
    if config is None:
        config = HyperConfig(level=level, patched=True, patch_spacing_m=spacing_m, patch_nodes=m_nodes)
    elif not config.patched:
        config = replace(config, patched=True)
    return default_liver_model(level, cache_dir, config=config, progress=progress)


# ----------------------------------------------------------------------------------------------
# the shipped real-time liver (package data, like the phantom meshes)

#: folder of the shipped real-time liver models and their manifest (package data)
SHIPPED_DIR: Path = Path(__file__).resolve().parent / "shipped"
#: manifest of the shipped models: per operator and phantom level the file, its sha256, size, calibration
#: and what it was built with (``models``: the global hyper-reduced ones; ``patched_models``: the patched ones)
SHIPPED_MANIFEST: Path = SHIPPED_DIR / "manifest.json"
#: largest model file worth shipping in the package [bytes]
SHIPPED_MAX_BYTES = 20_000_000
#: the manifest's section of each shipped operator
SHIPPED_SECTIONS = {"hyper": "models", "patched": "patched_models"}


def _shipped_manifest(directory: Path = SHIPPED_DIR) -> dict[str, Any]:
    path = directory / "manifest.json"
    if not path.exists():
        return {"format": 1, "models": {}}
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise ReducedModelFileError(f"cannot read the shipped models' manifest {path}: {e}; the viscera "
                                    "installation is incomplete: reinstall viscera") from None


def _shipped_section(operator: str) -> str:
    if operator not in SHIPPED_SECTIONS:
        raise vc.ParameterError(f"no shipped model of operator {operator!r}; shipped are "
                                f"{', '.join(SHIPPED_SECTIONS)}")
    return SHIPPED_SECTIONS[operator]


def shipped_levels(directory: Path = SHIPPED_DIR, operator: str = "hyper") -> list[int]:
    """Phantom levels whose real-time liver of ``operator`` (``"hyper"``: the global basis;
    ``"patched"``) is shipped in the package."""
    return sorted(int(k) for k in _shipped_manifest(directory).get(_shipped_section(operator), {}))


def shipped_liver_model(level: int = 0, directory: Path = SHIPPED_DIR, operator: str = "hyper") -> Path | None:
    """The shipped real-time liver of phantom ``level`` and ``operator`` (``"hyper"`` or
    ``"patched"``; ``rom/shipped/``), after checking its sha256 against ``rom/shipped/manifest.json``;
    ``None`` if no such model is shipped.

    Raises:
        ReducedModelFileError: the file is missing, damaged or was changed (the message says how to
            restore or rebuild it).
    """
    entry = _shipped_manifest(directory).get(_shipped_section(operator), {}).get(str(int(level)))
    if entry is None:
        return None
    path = directory / entry["file"]
    patched = " --patched" if operator == "patched" else ""
    fix = (f"reinstall viscera to restore it, or build the model on this machine with `viscera demo --level "
           f"{level}{patched or ' --rebuild'}` (regenerate the shipped file with `viscera train --design probe "
           f"--level {level} --reduce{patched} --ship`)")
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise ReducedModelFileError(f"the shipped real-time liver {path} cannot be read ({e.strerror or e}); "
                                    f"{fix}") from None
    digest = hashlib.sha256(raw).hexdigest()
    if digest != entry["sha256"]:
        raise ReducedModelFileError(f"the shipped real-time liver {path} is damaged or was changed: sha256 "
                                    f"{digest[:16]}... instead of {entry['sha256'][:16]}... (shipped/manifest.json); "
                                    f"{fix}")
    return path


def write_shipped_model(model_path: str | Path, level: int, results: dict[str, Any] | None = None, *,
                        directory: Path = SHIPPED_DIR, columns_cache_dir: str | Path | None = None) -> dict[str, Any]:
    """Writes the built real-time liver ``model_path`` of phantom ``level`` into the package and
    records its sha256, size, error check calibration and build settings in the manifest (how the
    shipped file is regenerated; run on purpose only). A hyper-reduced model is copied as
    ``directory/liver_l{level}.vrom`` (section ``models``); a patched one is written as version 5
    (columns recomputed at load, :meth:`ReducedModel.save`; version 6 with its full-model push
    columns stored) to ``liver_patched_l{level}.vrom``
    (section ``patched_models``), its columns also cached in ``columns_cache_dir`` if given.
    Refuses a file above :data:`SHIPPED_MAX_BYTES` and a hyper or patched model without its
    error check calibration (:func:`calibrate_saved_model` adds it). Returns the manifest entry."""
    import shutil

    from viscera.jsonvalue import to_json_value

    src = Path(model_path)
    model = ReducedModel.load(src)
    section = _shipped_section(model.operator)
    if model.error_calibration is None:
        raise vc.ParameterError(f"{src} carries no error check calibration: the shipped model must; add it with "
                                f"`python -m viscera.rom.build --write-shipped {src} --level {level} --store STORE` "
                                "(STORE: the probe store it was trained from) or rebuild it")
    directory.mkdir(parents=True, exist_ok=True)
    name = f"liver_patched_l{int(level)}.vrom" if model.operator == "patched" else f"liver_l{int(level)}.vrom"
    tmp = directory / (name + ".tmp")
    if model.operator == "patched":
        model.save(tmp, recompute_columns=True, columns_cache_dir=columns_cache_dir)
    else:
        shutil.copyfile(src, tmp)
    size = tmp.stat().st_size
    if size > SHIPPED_MAX_BYTES:
        tmp.unlink()
        raise vc.ParameterError(f"{src} gives a {size / 1e6:.1f} MB shipped file, more than the "
                                f"{SHIPPED_MAX_BYTES / 1e6:.0f} MB worth shipping; build it with fewer modes (or "
                                "patches) or leave it to be built on first run")
    tmp.replace(directory / name)
    prov = model.provenance
    patched = " --patched" if model.operator == "patched" else ""
    push = ((model.patched or {}).get("parameters") or {}).get("push_columns") if model.operator == "patched" else None
    if push:  # the options of the push columns and the per-patch tolerance they are measured with
        patched += f" --patch-push-n {push['force_n']:g} --tau {float((prov.get('config') or {}).get('tau', 0.01)):g}"
    entry = {
        "file": name,
        "sha256": hashlib.sha256((directory / name).read_bytes()).hexdigest(),
        "bytes": size,
        "mesh_sha256": prov.get("mesh_sha256"),
        "config_key": prov.get("config_key"),
        "operator": model.operator,
        "built_with": {**(prov.get("config") or {}), "viscera_version": prov.get("viscera_version"),
                       "created": prov.get("created"),
                       "note": "built with the reductor's defaults of its time; rebuild with `viscera train "
                               f"--design probe --level {level} --reduce{patched} --ship`"},
        "n_modes": model.n_modes if model.operator != "patched"
        else int(np.max(np.diff(model.patched["mode_offsets"]))),
        "sampled_elements": int(model.hyper["elements"].size) if model.hyper else 0,
        "sampled_nodes": int(model.hyper["nodes"].size) if model.hyper else 0,
        # the error check's calibration on the selection cases (rom/error_calibration.py)
        "error_check": {k: v for k, v in (model.error_calibration or {}).items()
                        if k in ("threshold", "rule", "n_cases", "n_records", "n_above_target",
                                 "flagged_above_target", "flagged_below_target", "spearman", "ratio_median",
                                 "base_error")} or None,
    }
    if model.operator == "patched":
        pt = model.patched or {}
        entry |= {"n_patches": model.n_patches, "column_nodes": int(pt["columns"].nodes.size),
                  "file_version": model.file_version(True),
                  "sampled_elements": int(np.median(np.diff(pt["element_offsets"]))),
                  "sampled_nodes": int(np.median(np.diff(pt["node_offsets"]))), "sampled_per": "patch (median)"}
    if results is not None:
        entry["build"] = {k: results[k] for k in ("solves", "n_snapshots", "timings_s") if k in results}
    doc = _shipped_manifest(directory)
    doc.setdefault(section, {})[str(int(level))] = to_json_value(entry)
    (directory / "manifest.json").write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return entry


def real_time_liver(level: int = 0, cache_dir: str | Path = DEFAULT_CACHE_DIR, *, rebuild: bool = False,
                    config: HyperConfig | None = None, global_model: bool = False,
                    progress: bool = True) -> tuple[Path, dict[str, Any] | None]:
    """The real-time liver ``viscera demo`` and ``viscera serve`` use by default: the shipped
    patched model of ``level`` when there is one (docs/local-bases.md, the most accurate reduced
    model), else (or with ``global_model``) the shipped global hyper-reduced model of ``level``,
    each hash checked and used only if it belongs to this viscera's default liver; without a
    shipped model, :func:`default_liver_model` (built once into ``cache_dir``, then reused).
    ``rebuild`` or a ``config`` skip the shipped files. Only the files' headers are read here
    (:func:`read_header`): the caller's load is the one that forms the bases. A shipped patched
    model's columns are recomputed and cached in ``cache_dir`` here (once, with progress; later
    runs read the cache). Returns ``(path, build results or None)``."""
    if not rebuild and config is None:
        from viscera.rom.problem import OrganProblem

        problem = None
        for operator in (("hyper",) if global_model else ("patched", "hyper")):
            path = shipped_liver_model(level, operator=operator)
            if path is None:
                continue
            if problem is None:
                with _phase(f"liver phantom (level {level})", progress):
                    problem = OrganProblem.default_liver(level=level)
            if not _cached_model_is_current(path, problem):
                print(f"the shipped real-time liver {path.name} does not fit this viscera's liver of level {level}; "
                      + ("trying the next one" if operator == "patched" and not global_model else "building it"),
                      file=sys.stderr)
                continue
            if operator == "patched":
                prime_columns_cache(path, cache_dir, progress=progress)
            return path, None
    return default_liver_model(level, cache_dir, config=config, progress=progress)


def _main(argv: list[str] | None = None) -> int:
    """``python -m viscera.rom.build --write-shipped MODEL --level L [--store STORE]``: ship a
    built model (docstring of :func:`write_shipped_model`), calibrating its error check first on
    the selection cases of ``STORE`` (default: the store its provenance names) when it has none."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m viscera.rom.build",
                                 description="Write a built real-time liver into the package as its shipped model "
                                             "(patched models as version 5 files, columns recomputed at load).")
    ap.add_argument("--write-shipped", metavar="MODEL", type=Path, required=True,
                    help="[file] the built .vrom (hyper-reduced or patched), e.g. "
                         "results/cache/liver-patched-l0-<hash>.vrom")
    ap.add_argument("--level", type=int, required=True, help="[integer] its liver phantom level")
    ap.add_argument("--store", type=Path, default=None,
                    help="[folder] the probe snapshot store it was trained from, to calibrate its error check if it "
                         "has none (default: the store its provenance names)")
    ap.add_argument("--cache-dir", type=Path, default=DEFAULT_CACHE_DIR,
                    help="[folder] where the shipped patched file's recomputed columns are cached (default "
                         f"{DEFAULT_CACHE_DIR})")
    args = ap.parse_args(argv)
    try:
        header = read_header(args.write_shipped)
        if error_calibration_of(header.get("operator"), header.get("hyper"), header.get("patched")) is None:
            print(f"calibrating the error check of {args.write_shipped} on its selection cases", file=sys.stderr)
            if calibrate_saved_model(args.write_shipped, args.store) is None:
                raise vc.VisceraError("the store has no selection case to calibrate the error check on")
        entry = write_shipped_model(args.write_shipped, args.level, directory=SHIPPED_DIR,
                                    columns_cache_dir=args.cache_dir)
    except vc.VisceraError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"shipped as {SHIPPED_DIR / entry['file']} ({entry['bytes'] / 1e6:.2f} MB, sha256 {entry['sha256'][:16]}...)")
    return 0


if __name__ == "__main__":
    sys.exit(_main())
