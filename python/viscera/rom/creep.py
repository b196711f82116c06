"""Creep tables: the time dependence added to the (elastic) reduced model.

The reduced model ``K_r xi = B^T f`` has no time in it. Following the paper, offline a constant
force ``F`` is applied at ``t = 0`` to a surface node ``N`` of the *full* viscoelastic model (Fung
QLV with the material's Prony series) and held for ``T = 20 s``; the displacements of ``N`` and of
its neighbours within the radius of influence (ROI) are recorded. Online, the reduced displacement
of a force applied at ``t0`` is scaled by the creep ratio of the nearest recorded node:

.. math::

    u(t) = \\rho_N(t - t_0)\\, B \\xi, \\qquad
    \\rho_N(t) = \\frac{\\lVert u_N(t) \\rVert}{\\lVert u_N(0^+) \\rVert}, \\quad \\rho_N(0^+) = 1,

with ``rho = 0`` before the force is applied and ``rho`` held at its last recorded value after
``T`` (the paper assumes creep is over by then). For the real-time loop each ratio is also fitted by
a creep-compliance Prony series (retardation times ``theta_k``)

.. math::

    \\rho(t) \\approx 1 + \\sum_{k=1}^{K} a_k \\left(1 - e^{-t/\\theta_k}\\right),

which a recursion updates in O(K) per step for any load history.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

import viscera as vc

__all__ = ["CreepTable", "record_creep", "sample_creep_nodes", "fit_creep_prony", "inward_normals", "plot_creep"]

#: Default number of terms of the creep-compliance fit (3 fits the full-model curves to ~0.01 %,
#: 2 to ~0.3 % on the test problems; the loop's cost is linear in it).
DEFAULT_TERMS = 3


@dataclass
class CreepTable:
    """Unit-force creep responses of recorded surface nodes (see the module docstring).

    Attributes:
        nodes: ``(m,)`` recorded loaded nodes.
        times_s: ``(T,)`` times after the step [s], ``times_s[0] = 0`` (just after loading).
        ratio: ``(m, T)`` creep ratio ``|u_N(t)| / |u_N(0+)|`` of each loaded node (1 at t = 0).
        neighbours: ``node -> (ids (j,), ratio (j, T))``: the ROI neighbours of each loaded node
            and their own ratios ``|u_j(t)| / |u_j(0+)|`` under the same load (Figure 6).
        force_n: magnitude of the recording force [N].
        directions: ``(m, 3)`` unit direction of the force on each node (the inward normal).
        prony: ``(m, K, 2)`` fitted creep terms ``(a_k, theta_k [s])`` of each ratio, sorted by
            ``theta_k``.
        positions: ``(m, 3)`` reference coordinates of the recorded nodes [m] (for nearest-node
            look-ups).
        displacement_m: ``(m, T, 3)`` the loaded node's displacement [m].
        info: recording settings and provenance (duration, dt, ROI radius, element, failures).
    """

    nodes: NDArray[np.int64]
    times_s: NDArray[np.float64]
    ratio: NDArray[np.float64]
    neighbours: dict[int, tuple[NDArray[np.int64], NDArray[np.float64]]]
    force_n: float
    directions: NDArray[np.float64]
    prony: NDArray[np.float64]
    positions: NDArray[np.float64]
    displacement_m: NDArray[np.float64]
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def n_terms(self) -> int:
        """``K``, the number of creep-compliance terms per node."""
        return int(self.prony.shape[1])

    def _row(self, node: int) -> int | None:
        hit = np.flatnonzero(self.nodes == int(node))
        return int(hit[0]) if hit.size else None

    def _weights(self, node: int, points: NDArray | None, neighbours: int, power: float) -> tuple[NDArray, NDArray]:
        """Rows of the recorded nodes used for ``node`` and their weights (summing to 1)."""
        row = self._row(node)
        if row is not None:
            return np.array([row]), np.array([1.0])
        if points is None:
            raise ValueError(
                f"node {node} is not a recorded creep node ({self.nodes.size} recorded); pass the mesh "
                "points (points=...) to use the nearest recorded node(s)"
            )
        if neighbours < 1:
            raise ValueError(f"neighbours = {neighbours} must be >= 1 (1 = nearest recorded node)")
        d = np.linalg.norm(self.positions - np.asarray(points, dtype=np.float64)[int(node)], axis=1)
        k = min(int(neighbours), d.size)
        rows = np.argsort(d, kind="stable")[:k]
        if k == 1 or d[rows[0]] == 0.0:
            return rows[:1], np.array([1.0])
        # Inverse-distance (Shepard) weights w_j ~ 1 / d_j^p over the k nearest recorded nodes.
        w = 1.0 / d[rows] ** power
        return rows, w / w.sum()

    def ratio_at(self, node: int, t: float | NDArray, points: NDArray | None = None, *,
                 neighbours: int = 1, power: float = 2.0) -> float | NDArray[np.float64]:
        """The creep ratio ``rho(t)`` for a force applied at ``node`` at ``t = 0``.

        A recorded node uses its own curve. Any other node needs ``points`` (``(n, 3)`` mesh
        coordinates [m]) and uses the nearest recorded node (``neighbours=1``) or an
        inverse-distance interpolation ``sum_j w_j rho_j`` over the ``neighbours`` nearest ones
        (``w_j ~ 1 / d_j^power``). Linear in time between table entries; ``0`` for ``t < 0`` (not
        loaded yet) and the last value for ``t > times_s[-1]``.
        """
        rows, w = self._weights(node, points, neighbours, power)
        curve = w @ self.ratio[rows]
        tt = np.asarray(t, dtype=np.float64)
        out = np.where(tt < 0.0, 0.0, np.interp(tt, self.times_s, curve))
        return float(out) if out.ndim == 0 else out

    def prony_at(self, node: int, points: NDArray | None = None, *, neighbours: int = 1,
                 power: float = 2.0) -> NDArray[np.float64]:
        """The ``(K, 2)`` creep terms ``(a_k, theta_k)`` for a force at ``node``: those of the
        recorded node itself or of the nearest one, or (``neighbours > 1``) a fit of the
        inverse-distance interpolated curve (terms themselves are not interpolated: the
        ``theta_k`` of two fits need not correspond)."""
        rows, w = self._weights(node, points, neighbours, power)
        if rows.size == 1:
            return np.array(self.prony[rows[0]])
        return fit_creep_prony(self.times_s, w @ self.ratio[rows], self.n_terms)

    def terms_for(self, nodes: Sequence[int] | NDArray, points: NDArray, *, neighbours: int = 1) -> NDArray[np.float64]:
        """``(s, K, 2)`` creep terms of many nodes (the runtime's per-surface-node table)."""
        return np.stack([self.prony_at(int(a), points, neighbours=neighbours) for a in np.asarray(nodes).ravel()])


def creep_model_ratio(prony: NDArray, t: float | NDArray) -> NDArray[np.float64]:
    """``1 + sum_k a_k (1 - exp(-t / theta_k))`` for ``(K, 2)`` terms, ``0`` for ``t < 0``."""
    p = np.asarray(prony, dtype=np.float64)
    tt = np.asarray(t, dtype=np.float64)
    r = 1.0 + np.sum(p[:, 0] * -np.expm1(-np.maximum(tt, 0.0)[..., None] / p[:, 1]), axis=-1)
    return np.where(tt < 0.0, 0.0, r)


def fit_creep_prony(times_s: NDArray, ratio: NDArray, n_terms: int = DEFAULT_TERMS) -> NDArray[np.float64]:
    """Least-squares creep-compliance terms ``(a_k, theta_k)`` (``(K, 2)``, by ``theta_k``) so that
    ``ratio(t) ~= 1 + sum_k a_k (1 - exp(-t/theta_k))``.

    ``a_k >= 0``; ``theta_k`` is fitted on a log scale within ``[dt/10, 100 T]`` and starts
    log-spaced over the record, which makes the fit deterministic.
    """
    t = np.asarray(times_s, dtype=np.float64)
    r = np.asarray(ratio, dtype=np.float64)
    if t.ndim != 1 or r.shape != t.shape or t.size < 2 * n_terms + 1:
        raise ValueError(
            f"a {n_terms}-term creep fit needs at least {2 * n_terms + 1} samples of one curve; "
            f"got times {t.shape} and ratio {r.shape} (use a shorter dt_s)"
        )
    if not 1 <= n_terms <= 6:
        raise ValueError(f"n_terms = {n_terms} must be between 1 and 6 (2 or 3 are typical)")
    span, dt = float(t[-1] - t[0]), float(np.min(np.diff(t)))
    lo, hi = np.log(dt / 10.0), np.log(100.0 * span)

    def residual(p):
        a, th = p[:n_terms], np.exp(p[n_terms:])
        return 1.0 + (a * -np.expm1(-t[:, None] / th)).sum(axis=1) - r

    growth = max(float(r[-1] - 1.0), 1e-6)
    p0 = np.r_[np.full(n_terms, growth / n_terms), np.linspace(np.log(max(span / 50.0, 2 * dt)), np.log(span), n_terms)]
    fit = least_squares(residual, p0, bounds=(np.r_[np.zeros(n_terms), np.full(n_terms, lo)],
                                              np.r_[np.full(n_terms, np.inf), np.full(n_terms, hi)]),
                        x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12)
    terms = np.stack([fit.x[:n_terms], np.exp(fit.x[n_terms:])], axis=1)
    return terms[np.argsort(terms[:, 1])]


def inward_normals(problem, nodes: Sequence[int] | NDArray) -> NDArray[np.float64]:
    """Unit inward normals ``(m, 3)`` at surface nodes of ``problem`` (minus the area-weighted mean
    of the adjacent outward face normals, ``viscera.rom.design.vertex_normals``)."""
    from viscera.rom.design import vertex_normals

    nodes = np.asarray(nodes, dtype=np.int64).ravel()
    n = -vertex_normals(problem.mesh.points, problem.boundary_faces())[nodes]
    bad = nodes[~(np.linalg.norm(n, axis=1) > 0)]
    if bad.size:
        raise ValueError(f"nodes {bad.tolist()[:10]} are not on the boundary surface: no normal to push along")
    return n


def sample_creep_nodes(problem, n: int, seed: int = 0) -> NDArray[np.int64]:
    """``n`` free surface nodes spread over the organ by farthest-point sampling.

    The first node is drawn with ``seed``; each next one is the surface node farthest (Euclidean,
    reference configuration) from those already chosen. Deterministic for a given seed. ``n``
    at least the number of free surface nodes returns them all (sorted).
    """
    surface = np.asarray(problem.surface_nodes(), dtype=np.int64)
    if n < 1:
        raise ValueError(f"n = {n}: sample at least one creep node")
    if n >= surface.size:
        return np.sort(surface)
    x = problem.mesh.points[surface]
    rng = np.random.default_rng(seed)
    chosen = [int(rng.integers(surface.size))]
    d = np.linalg.norm(x - x[chosen[0]], axis=1)
    for _ in range(n - 1):
        j = int(np.argmax(d))
        chosen.append(j)
        d = np.minimum(d, np.linalg.norm(x - x[j], axis=1))
    return surface[np.array(chosen)]


def _neighbours(problem, node: int, radius_m: float) -> NDArray[np.int64]:
    """ROI neighbours of ``node`` through ``viscera.regions.roi_neighbours``, without the node
    itself and without fixed nodes (they do not move, so they have no creep ratio)."""
    from viscera.regions import roi_neighbours

    ids = np.asarray(roi_neighbours(problem.mesh, node, radius_m), dtype=np.int64)
    return ids[(ids != node) & ~np.isin(ids, problem.fixed)]


def _creep_run(item: tuple) -> dict[str, NDArray]:
    """One full viscoelastic creep run (module level so that Dask can ship it to a worker).

    ``item = (problem, node, neighbours, direction, force_n, duration_s, dt_s)`` => recorded
    times, displacements of the node and of its neighbours.
    """
    problem, node, nbrs, direction, force_n, duration_s, dt_s = item
    load = vc.Load.nodal_force([int(node)], (force_n * np.asarray(direction)).tolist(), time=vc.TimeFunction.step(0.0))
    model = problem.model([load], viscoelastic=True)
    state = model.new_state()
    rec = vc.Solver().quasi_static(model, state, float(duration_s), float(dt_s),
                                   record_nodes=[int(node), *np.asarray(nbrs).tolist()])
    t = rec["time"]
    # The step is applied in ramp increments at t = 0; u(0+) is the last of them.
    first = int(np.flatnonzero(t == 0.0)[-1])
    return {"times_s": t[first:], "displacement": rec["displacement"][first:]}


def _ratios(run: dict[str, NDArray]) -> tuple[NDArray, NDArray]:
    """Creep ratios ``|u(t)| / |u(0+)|`` of the loaded node and of its neighbours."""
    mag = np.linalg.norm(run["displacement"], axis=2)  # (T, 1 + j)
    if not np.all(mag[0] > 0):
        raise vc.VisceraError("a recorded node did not move under the creep force: is it fixed?")
    r = (mag / mag[0]).T
    return r[0], r[1:]


def record_creep(problem, nodes: Sequence[int] | NDArray, *, duration_s: float = 20.0, dt_s: float = 0.25,
                 force_n: float = 1.0, roi_radius_m: float = 0.015, store=None, scheduler=None,
                 n_workers: int | None = None, n_terms: int = DEFAULT_TERMS, progress: bool = True,
                 expected_s_per_node: float | None = None) -> CreepTable:
    """Records the creep of each of ``nodes`` under a step force with the full viscoelastic model.

    For each node: a force of ``force_n`` [N] along the inward surface normal, applied at ``t = 0``
    (``TimeFunction.step``) and held for ``duration_s`` [s], quasi-statically with steps of ``dt_s``
    [s] on ``problem.model([load], viscoelastic=True)``; the node and its ROI neighbours (within
    ``roi_radius_m`` [m]) are recorded. Each node is one full run, so they go through
    ``viscera.rom.train.map_tasks``: ``scheduler=None`` starts a local Dask cluster of ``n_workers``
    processes (default one per core, at most one per node), an address uses a running cluster,
    ``"serial"`` runs them here.

    With a ``store`` (``SnapshotStore``) each finished run is written at once to the group
    ``"creep/<node>"``, and groups recorded with the same settings are reused: an interrupted
    recording resumes where it stopped.

    Nodes whose run fails (e.g. ``NotConvergedError``) are left out and listed in
    ``info["failed"]``; if every run fails the first error is raised. ``expected_s_per_node``
    [s], an estimate of one run, gives the progress bar a time left before the first run ends.
    """
    nodes = np.asarray(nodes, dtype=np.int64).ravel()
    if nodes.size == 0:
        raise ValueError("no creep nodes given; use sample_creep_nodes(problem, n) or problem.surface_nodes()")
    if not (duration_s > 0 and dt_s > 0 and force_n > 0 and roi_radius_m >= 0):
        raise ValueError(f"duration_s = {duration_s}, dt_s = {dt_s}, force_n = {force_n} must be positive and "
                         f"roi_radius_m = {roi_radius_m} non-negative")
    surface = set(np.asarray(problem.surface_nodes()).tolist())
    off = [int(a) for a in nodes if int(a) not in surface]
    if off:
        raise ValueError(f"creep nodes {off[:10]} are not free surface nodes of the problem; "
                         "use problem.surface_nodes() or sample_creep_nodes(problem, n)")
    points = problem.mesh.points
    directions = inward_normals(problem, nodes)
    settings = {"force_n": float(force_n), "duration_s": float(duration_s), "dt_s": float(dt_s),
                "roi_radius_m": float(roi_radius_m)}

    runs: dict[int, dict[str, NDArray]] = {}
    todo = []
    for a, d in zip(nodes.tolist(), directions):
        name = f"creep/{a}"
        if store is not None and store.has_group(name):
            arrays, attrs = store.read_group(name)
            if all(np.isclose(float(attrs.get(k, np.nan)), v) for k, v in settings.items()):
                runs[a] = {k: np.asarray(arrays[k]) for k in ("times_s", "displacement", "neighbours")}
                continue
        todo.append((problem, a, _neighbours(problem, a, roi_radius_m), d, float(force_n),
                     float(duration_s), float(dt_s)))

    def keep(item, run):
        a, nbrs = item[1], item[2]
        run = {**run, "neighbours": np.asarray(nbrs, dtype=np.int64)}
        runs[a] = run
        if store is not None:
            store.write_group(f"creep/{a}", run, {**settings, "node": int(a), "direction": list(map(float, item[3]))})

    failed: dict[int, str] = {}
    if todo:
        failed = _run_all(todo, keep, scheduler=scheduler, n_workers=n_workers, progress=progress,
                          expected_s_per_node=expected_s_per_node)
    ok = [a for a in nodes.tolist() if a in runs]
    if not ok:
        raise vc.VisceraError(f"every creep run failed; first failure: {next(iter(failed.values()))}")

    ratio, nbr = [], {}
    for a in ok:
        r, rn = _ratios(runs[a])
        ratio.append(r)
        nbr[a] = (np.asarray(runs[a]["neighbours"], dtype=np.int64), rn)
    ratio = np.stack(ratio)
    times = np.asarray(runs[ok[0]]["times_s"], dtype=np.float64)
    rows = np.array([int(np.flatnonzero(nodes == a)[0]) for a in ok])
    return CreepTable(
        nodes=np.array(ok, dtype=np.int64),
        times_s=times,
        ratio=ratio,
        neighbours=nbr,
        force_n=float(force_n),
        directions=directions[rows],
        prony=np.stack([fit_creep_prony(times, r, n_terms) for r in ratio]),
        positions=points[np.array(ok)],
        displacement_m=np.stack([np.asarray(runs[a]["displacement"])[:, 0] for a in ok]),
        info={**settings, "element": getattr(problem, "element", None), "n_terms": int(n_terms),
              "failed": {str(k): v for k, v in failed.items()}},
    )


def _run_all(todo: list[tuple], keep, *, scheduler, n_workers, progress: bool,
             expected_s_per_node: float | None = None) -> dict[int, str]:
    """Runs the creep tasks through ``viscera.rom.train.map_tasks`` (``scheduler``: ``None`` a
    local Dask cluster, an address, or ``"serial"``); ``keep(item, run)`` stores each result as it
    arrives. Returns ``node -> reason`` for the failed runs."""
    from viscera.rom.train import map_tasks

    if scheduler is None:
        from dask.system import CPU_COUNT

        n_workers = min(int(n_workers or CPU_COUNT), len(todo))
    parallel = 1 if scheduler == "serial" else max(int(n_workers or 1), 1)
    expected = None if expected_s_per_node is None else expected_s_per_node * -(-len(todo) // parallel)
    _, failures = map_tasks(_creep_task, todo, scheduler=scheduler, n_workers=n_workers, desc="creep runs",
                            unit="node", on_result=keep, progress=progress, expected_s=expected)
    return {int(todo[i][1]): reason for i, reason in failures.items()}


def _creep_task(item: tuple):
    """:func:`_creep_run`, with the engine's expected failures returned as ``train.Failure``."""
    from viscera.rom.train import CASE_FAILURES, Failure, _reason

    try:
        return _creep_run(item)
    except CASE_FAILURES as e:
        return Failure(_reason(e))


def plot_creep(table: CreepTable, node: int, path=None, *, neighbours: bool = True):
    """The creep curve of a recorded node (the paper's Figure 2) and of its ROI neighbours
    (Figure 6), as displacement [mm] against time [s]; written to ``path`` if given."""
    from matplotlib.figure import Figure

    row = table._row(node)
    if row is None:
        raise ValueError(f"node {node} was not recorded; recorded nodes: {table.nodes.tolist()}")
    fig = Figure(figsize=(5.0, 3.5), layout="constrained")
    ax = fig.add_subplot()
    u0 = float(np.linalg.norm(table.displacement_m[row, 0]))
    ax.plot(table.times_s, 1e3 * u0 * table.ratio[row], "k-", label=f"node {node} (loaded)")
    if neighbours:
        ids, r = table.neighbours.get(int(node), (np.empty(0, np.int64), np.empty((0, table.times_s.size))))
        for j in range(min(3, ids.size)):
            ax.plot(table.times_s, r[j] * r[j, 0], "--", lw=1, label=f"neighbour {ids[j]} (ratio)")
    ax.set_xlabel("time after loading [s]")
    ax.set_ylabel("|u| [mm] (neighbours: ratio)")
    ax.set_title(f"creep under {table.force_n:g} N")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    if path is not None:
        fig.savefig(path, dpi=150)
    return fig
