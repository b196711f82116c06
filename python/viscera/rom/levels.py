"""Load-magnitude correction of the reduced model: responses at several load levels, interpolated.

The reduced solve ``K_r xi = B^T f`` is linear in the force, but the tissue stiffens as it is
pushed (the reduced polynomial hardens with ``I1``), so the true displacement grows less than in
proportion to the force. The paper's half-load case (Figure 7): linear scaling of the 1 N result
gives 2.7 mm, interpolating precomputed responses 2.25 mm, the full model 2.1 mm.

Offline, for each recorded node ``N`` the full (elastic) model is solved at the load levels
``F_1 < ... < F_L`` along the node's inward normal. With ``xi_1 = K_r^{-1} B^T e`` the reduced
response to a unit force ``e`` there, the amplitude factor of level ``l`` is

.. math::

    g_l = \\frac{\\lVert u^{full}_N(F_l) \\rVert}{F_l \\lVert (B \\xi_1)_N \\rVert},
    \\qquad g_0 = \\frac{\\lVert (K_0^{-1} e)_N \\rVert}{\\lVert (B \\xi_1)_N \\rVert}
    \\quad (F \\to 0,\\ \\text{initial stiffness } K_0),

so that online ``xi(F) = F g(F) xi_unit`` with ``g`` piecewise linear in ``F`` through
``(0, g_0), (F_1, g_1), ..., (F_L, g_L)`` and held at ``g_L`` above ``F_L``. At a recorded node and
level the loaded node's displacement magnitude is then exactly the full model's; elsewhere the
factor of the nearest recorded node is used. Plain linear scaling is ``g = 1``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sps
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

import viscera as vc

__all__ = ["LoadLevels", "record_levels"]


@dataclass
class LoadLevels:
    """Full-model responses at several load levels and the amplitude factors drawn from them.

    Attributes:
        nodes: ``(m,)`` loaded nodes.
        levels_n: ``(L,)`` force magnitudes [N], ascending.
        directions: ``(m, 3)`` unit force directions (inward normals).
        xi: ``(m, L, r)`` reduced coordinates ``B^T u_full`` of the full solutions.
        node_displacement_m: ``(m, L, 3)`` the loaded node's full-model displacement [m].
        xi_unit: ``(m, r)`` reduced response ``K_r^{-1} B^T e`` to a unit force at each node.
        factors: ``(m, L + 1)`` amplitude factors ``g_0, g_1, ..., g_L`` (module docstring).
        positions: ``(m, 3)`` reference coordinates of the nodes [m].
        info: settings and provenance.
    """

    nodes: NDArray[np.int64]
    levels_n: NDArray[np.float64]
    directions: NDArray[np.float64]
    xi: NDArray[np.float64]
    node_displacement_m: NDArray[np.float64]
    xi_unit: NDArray[np.float64]
    factors: NDArray[np.float64]
    positions: NDArray[np.float64]
    info: dict[str, Any] = field(default_factory=dict)

    def _row(self, node: int, points: NDArray | None) -> int:
        hit = np.flatnonzero(self.nodes == int(node))
        if hit.size:
            return int(hit[0])
        if points is None:
            raise ValueError(f"node {node} has no load-level table ({self.nodes.size} nodes recorded); pass the "
                             "mesh points (points=...) to use the nearest recorded node")
        d = np.linalg.norm(self.positions - np.asarray(points, dtype=np.float64)[int(node)], axis=1)
        return int(np.argmin(d))

    def factor(self, node: int, magnitude_n: float, points: NDArray | None = None) -> float:
        """The amplitude factor ``g(F)`` of the recorded node ``node`` (or the nearest one, given
        ``points``) at force magnitude ``F = magnitude_n`` [N]."""
        if not magnitude_n >= 0:
            raise ValueError(f"magnitude_n = {magnitude_n} must be a non-negative force magnitude [N]")
        g = self.factors[self._row(node, points)]
        return float(np.interp(magnitude_n, np.r_[0.0, self.levels_n], g))

    def scale(self, node: int, magnitude_n: float, xi_unit: NDArray, points: NDArray | None = None) -> NDArray[np.float64]:
        """``xi(F) = F g(F) xi_unit``: the reduced response to a force of ``magnitude_n`` [N] whose
        unit-force reduced response is ``xi_unit`` (``(r,)``), corrected for the load level."""
        return magnitude_n * self.factor(node, magnitude_n, points) * np.asarray(xi_unit, dtype=np.float64)

    @staticmethod
    def linear(magnitude_n: float, xi_unit: NDArray) -> NDArray[np.float64]:
        """Plain linear scaling ``xi(F) = F xi_unit`` (the paper's baseline)."""
        return magnitude_n * np.asarray(xi_unit, dtype=np.float64)


def _level_run(item: tuple) -> dict[str, NDArray]:
    """Elastic full solves of one node at every load level (module level for Dask).

    ``item = (problem, node, direction, levels_n, substeps)``. One quasi-static run in which
    "time" ``t = l`` carries the load ``F_l`` (a piecewise-linear table): hyperelasticity is path
    independent, so each integer time is the static solution at that level.
    """
    problem, node, direction, levels, substeps = item
    levels = np.asarray(levels, dtype=np.float64)
    steps = np.arange(levels.size + 1, dtype=np.float64)
    fmax = float(levels[-1])
    time = vc.TimeFunction.table(steps.tolist(), np.r_[0.0, levels / fmax].tolist())
    load = vc.Load.nodal_force([int(node)], (fmax * np.asarray(direction)).tolist(), time=time)
    model = problem.model([load])
    state = model.new_state()
    rec = vc.Solver().quasi_static(model, state, float(levels.size), 1.0 / substeps, ramp_steps=1,
                                   record_fields=True)
    rows = [int(np.argmin(np.abs(rec["time"] - s))) for s in steps[1:]]
    return {"u": rec["fields"][rows].reshape(levels.size, -1)}


def record_levels(problem, nodes: Sequence[int] | NDArray, levels_n: Sequence[float], basis: NDArray,
                  k_r: NDArray, *, directions: NDArray | None = None, initial_stiffness=None, store=None,
                  scheduler=None, n_workers: int | None = None, substeps: int = 2,
                  progress: bool = True) -> LoadLevels:
    """Full elastic solves of each node at each level and the amplitude factors of the reduced
    model ``(basis, k_r)`` (see the module docstring).

    Args:
        problem: the ``OrganProblem``.
        nodes: loaded nodes (free surface nodes; typically the creep nodes).
        levels_n: force magnitudes [N], positive (sorted here).
        basis: ``(3n, r)`` reduced basis ``B``; ``k_r``: ``(r, r)`` reduced stiffness.
        directions: ``(m, 3)`` force directions; default the inward normals.
        initial_stiffness: ``K_0`` (``3n x 3n``) for the small-load factor ``g_0``; assembled at
            ``u = 0`` when not given.
        store: a ``SnapshotStore``; finished nodes are kept in groups ``"levels/<node>"`` and
            reused when the levels match, so an interrupted run resumes.
        scheduler, n_workers: passed to ``viscera.rom.train.map_tasks`` (``None``: a local Dask
            cluster; an address; ``"serial"``: in this process).
        substeps: quasi-static increments per level (more for large level gaps).
    """
    from viscera.rom.creep import inward_normals

    nodes = np.asarray(nodes, dtype=np.int64).ravel()
    levels = np.sort(np.asarray(levels_n, dtype=np.float64).ravel())
    if nodes.size == 0 or levels.size == 0 or not np.all(levels > 0):
        raise ValueError(f"need at least one node and positive load levels, got {nodes.size} nodes and levels {levels.tolist()}")
    if np.any(np.diff(levels) <= 0):
        raise ValueError(f"load levels {levels.tolist()} N repeat a value; give distinct magnitudes")
    B = np.asarray(basis, dtype=np.float64)
    dirs = inward_normals(problem, nodes) if directions is None else np.asarray(directions, dtype=np.float64)
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)

    runs: dict[int, NDArray] = {}
    todo = []
    for a, d in zip(nodes.tolist(), dirs):
        name = f"levels/{a}"
        if store is not None and store.has_group(name):
            arrays, attrs = store.read_group(name)
            same = np.array_equal(np.asarray(arrays["levels_n"]), levels) and np.allclose(attrs.get("direction", []), d)
            if same:
                runs[a] = np.asarray(arrays["u"])
                continue
        todo.append((problem, a, d, levels, int(substeps)))

    def keep(item, run):
        runs[item[1]] = run["u"]
        if store is not None:
            store.write_group(f"levels/{item[1]}", {"u": run["u"], "levels_n": levels},
                              {"node": int(item[1]), "direction": list(map(float, item[2]))})

    if todo:
        from viscera.rom.train import map_tasks

        if scheduler is None:
            from dask.system import CPU_COUNT

            n_workers = min(int(n_workers or CPU_COUNT), len(todo))
        _, failures = map_tasks(_level_run, todo, scheduler=scheduler, n_workers=n_workers, desc="load levels",
                                unit="node", on_result=keep, progress=progress)
        if failures:
            i, reason = next(iter(failures.items()))
            raise vc.VisceraError(f"{len(failures)} of {len(todo)} load-level runs failed (node {todo[i][1]}: {reason}); "
                                  "lower the largest level or raise substeps")

    # Small-load limit: one factorisation of K_0 over the free dofs, a solve per node.
    free = ~problem.model().constrained.ravel()
    if initial_stiffness is None:
        a0 = problem.model().assemble(np.zeros((problem.mesh.n_nodes, 3)), tangent=True)
        initial_stiffness = sps.csc_matrix((a0["data"], a0["indices"], a0["indptr"]), shape=a0["shape"])
    lu = spla.splu(sps.csc_matrix(initial_stiffness)[free][:, free].tocsc())
    cho = sla.cho_factor(np.asarray(k_r, dtype=np.float64))

    ndof = B.shape[0]
    xi, node_u, xi_unit, factors = [], [], [], []
    for a, d in zip(nodes.tolist(), dirs):
        e = np.zeros(ndof)
        e[3 * a: 3 * a + 3] = d
        x1 = sla.cho_solve(cho, B.T @ e)
        red = np.linalg.norm(B[3 * a: 3 * a + 3] @ x1)
        u_lin = np.zeros(ndof)
        u_lin[free] = lu.solve(e[free])
        u = runs[a]
        un = u[:, 3 * a: 3 * a + 3]
        xi.append(u @ B)
        node_u.append(un)
        xi_unit.append(x1)
        factors.append(np.r_[np.linalg.norm(u_lin[3 * a: 3 * a + 3]), np.linalg.norm(un, axis=1) / levels] / red)
    return LoadLevels(
        nodes=nodes,
        levels_n=levels,
        directions=dirs,
        xi=np.stack(xi),
        node_displacement_m=np.stack(node_u),
        xi_unit=np.stack(xi_unit),
        factors=np.stack(factors),
        positions=problem.mesh.points[nodes],
        info={"substeps": int(substeps), "element": getattr(problem, "element", None)},
    )
