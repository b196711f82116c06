"""Timing of ``viscera reproduce``: the reduced models and the baselines a user would pick instead,
all timed in the same run, each as the median of repeated calls (``perf_counter_ns``).

======================  ===============================================================================
row                     what one timed call includes
======================  ===============================================================================
``full_nonlinear``      the full nonlinear static solve of the paper case (Newton over the load
                        increments, assembly and sparse factorisations included; model build excluded)
``full_linear``         one solve with the pre-factorised initial stiffness (``scipy.sparse.linalg
                        .factorized(K0)`` over the free dofs, factorisation excluded): ``u = K0^-1 f``
``linear_response``     a precomputed linear response of the loaded node: ``u = G f`` with
                        ``G = K0^-1 [e_x e_y e_z]`` at that node (``(3n, 3)``, computed offline)
``reduced:<key>``       a reduced model's online step: ``xi = rho(t) K_r^-1 (B_a^T f)`` (``K x K``
                        Cholesky solve, creep ratio ``rho`` at t), then ``u = B xi`` for every node
======================  ===============================================================================

Every row gives median, 10th and 90th percentile [s], samples and ``rate_hz = 1 / median``; the
report and the phenomena use that one rate per model.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

import viscera as vc

__all__ = ["time_calls", "reduced_step_timings", "lean_step", "linear_baselines", "MEASURED_PHASES_S", "expected_wall_s"]


def time_calls(fn: Callable[[int], Any], n: int, *, warmup: int = 20) -> dict[str, float]:
    """Times ``fn(i)`` for ``i = 0..n-1`` one call at a time (``perf_counter_ns``), after ``warmup``
    untimed calls. Returns median, 10th and 90th percentile and mean [s], rate = 1 / median [Hz]."""
    if n < 1:
        raise ValueError(f"time at least one call (n = {n})")
    for i in range(warmup):
        fn(i)
    dt = np.empty(n)
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        fn(i)
        dt[i] = clock() - t0
    dt *= 1e-9
    med = float(np.median(dt))
    return {"median_s": med, "p10_s": float(np.percentile(dt, 10)), "p90_s": float(np.percentile(dt, 90)),
            "mean_s": float(dt.mean()), "rate_hz": 1.0 / med if med > 0 else float("inf"), "n": int(n)}


def reduced_step_timings(rom, node: int, force_n: NDArray, *, n_steps: int, dt_s: float = 1e-3,
                         progress: bool = False) -> list[dict[str, Any]]:
    """The reduced model's online step, timed: median over ``n_steps`` steps of each variant.

    The force ``force_n`` [N] ``(3,)`` on ``node`` is held from ``t = 0``; step ``i`` is at
    ``t = i dt_s`` (a haptic loop at ``1 / dt_s`` Hz), so every step evaluates the creep ratio.

    Variants (rows, with ``what``, ``median_s``, ``p90_s``, ``rate_hz``, ``n``):

    * ``api``: ``ReducedModel.solve_nodal(node, f, t=t)``: assembles ``f`` over all dofs, ``B^T f``,
      the ``K x K`` Cholesky solve, creep ratio, ``u = B xi`` for every node;
    * ``all``: the lean online step: ``xi = rho(t) K_r^{-1} (B_a^T f)`` with ``B_a`` the loaded
      node's 3 rows of ``B``, then ``u = B xi`` for every node;
    * ``surface``: the same, reconstructing only the surface nodes (what a renderer or haptic
      device needs);
    * ``solve``: the ``K x K`` solve and the creep ratio only.
    """
    import scipy.linalg as sla

    node = int(node)
    f = np.asarray(force_n, dtype=np.float64).reshape(3)
    B = rom.basis
    cho = sla.cho_factor(rom.k_r)
    rows_a = B[3 * node: 3 * node + 3]
    surf = np.asarray(rom.surface_nodes, dtype=np.int64)
    B_s = np.ascontiguousarray(B[(3 * surf[:, None] + np.arange(3)).ravel()])
    creep = rom.creep

    def rho(t: float) -> float:
        return 1.0 if creep is None else float(creep.ratio_at(node, t, rom.points))

    def api(i: int):
        return rom.solve_nodal(node, f, t=i * dt_s if creep is not None else None)

    def lean_all(i: int):
        xi = sla.cho_solve(cho, rows_a.T @ f) * rho(i * dt_s)
        return B @ xi

    def lean_surface(i: int):
        xi = sla.cho_solve(cho, rows_a.T @ f) * rho(i * dt_s)
        return B_s @ xi

    def solve_only(i: int):
        return sla.cho_solve(cho, rows_a.T @ f) * rho(i * dt_s)

    # The lean step must give the API's answer (same basis, same stiffness, same creep ratio).
    u_api = api(7)
    u_lean = lean_all(7).reshape(-1, 3)
    scale = max(float(np.abs(u_api).max()), 1e-300)
    if float(np.abs(u_api - u_lean).max()) > 1e-9 * scale:
        raise vc.VisceraError("the lean online step disagrees with ReducedModel.solve_nodal; the timing would "
                              "measure a different computation")
    variants = [
        ("api", "ReducedModel.solve_nodal (+ creep, all nodes)", api),
        ("all", "online step: solve + creep + all nodes", lean_all),
        ("surface", "online step: solve + creep + surface nodes", lean_surface),
        ("solve", f"{rom.n_modes} x {rom.n_modes} solve + creep only", solve_only),
    ]
    from viscera.progress import progress as bar

    rows = []
    with bar(len(variants), "timing reduced steps", "variant", enabled=progress) as p:
        for key, what, fn in variants:
            rows.append({"key": key, "what": what, **time_calls(fn, n_steps)})
            p.update(1, variant=key)
    return rows


def lean_step(basis: NDArray, k_r: NDArray, node: int, force_n: NDArray, *,
              creep_ratio: Callable[[float], float] | None = None, dt_s: float = 1e-3) -> Callable[[int], NDArray]:
    """The online step of a Galerkin reduced model ``(B, K_r)`` as a timed callable ``step(i)``: the
    force ``force_n`` [N] ``(3,)`` on ``node`` at ``t = i dt_s``, ``xi = rho(t) K_r^-1 (B_a^T f)``,
    ``u = B xi`` over every node (``(3n,)`` [m])."""
    import scipy.linalg as sla

    node = int(node)
    f = np.asarray(force_n, dtype=np.float64).reshape(3)
    B = np.ascontiguousarray(basis)
    cho = sla.cho_factor(np.asarray(k_r, dtype=np.float64))
    rows_a = np.ascontiguousarray(B[3 * node: 3 * node + 3])

    def step(i: int) -> NDArray:
        xi = sla.cho_solve(cho, rows_a.T @ f)
        if creep_ratio is not None:
            xi = xi * creep_ratio(i * dt_s)
        return B @ xi

    return step


def linear_baselines(k0, free: NDArray, node: int, force_n: NDArray, *, n_calls: int) -> list[dict[str, Any]]:
    """The two linear baselines (module docstring): the pre-factorised full linear solve and the
    precomputed linear response of the loaded node, timed (``n_calls`` each; the full solve at
    most 200 times, it takes milliseconds). Returns rows with ``key``, ``what``, ``includes`` and
    the :func:`time_calls` statistics, plus ``u_m`` (the linear answer, for its error)."""
    import scipy.sparse as sps
    import scipy.sparse.linalg as spla

    free = np.asarray(free, dtype=bool).ravel()
    n3 = free.size
    node = int(node)
    f_node = np.asarray(force_n, dtype=np.float64).reshape(3)
    K = sps.csc_matrix(k0)[free][:, free].tocsc()
    solve = spla.factorized(K)
    f = np.zeros(n3)
    f[3 * node: 3 * node + 3] = f_node
    f_free = f[free]
    u = np.zeros(n3)

    def full_linear(i: int) -> NDArray:
        u[free] = solve(f_free)
        return u

    E = np.zeros((n3, 3))
    E[3 * node: 3 * node + 3] = np.eye(3)
    G = np.zeros((n3, 3))
    G[free] = np.column_stack([solve(E[free, j]) for j in range(3)])

    def response(i: int) -> NDArray:
        return G @ f_node

    u_lin = full_linear(0).copy()
    if not np.allclose(response(0), u_lin, rtol=1e-9, atol=1e-12 * max(1.0, float(np.abs(u_lin).max()))):
        raise vc.VisceraError("the precomputed linear response disagrees with the linear solve")
    n_full = max(10, min(int(n_calls), 200))
    return [
        {"key": "full_linear", "what": "full linear FEM, pre-factorised K0 (scipy factorized)",
         "includes": f"forward/back substitution over {int(free.sum())} free dofs; factorisation excluded",
         **time_calls(full_linear, n_full, warmup=3), "u_m": u_lin},
        {"key": "linear_response", "what": "precomputed linear response of the loaded node",
         "includes": "u = G f, G = K0^-1 at the node (3n x 3), every node", **time_calls(response, n_calls),
         "u_m": u_lin},
    ]


#: Wall time [s] of each phase of the default ``viscera reproduce`` (level 0), measured on
#: 2026-12-18 on the 2-core development machine while other jobs shared it (load average 12 at the
#: start, about 25 during the run): 35 min in all. ``--help`` quotes their sum as the expected time;
#: an idle machine takes a fraction of it (training dominates and scales with the free cores).
MEASURED_PHASES_S: dict[str, float] = {
    "problem": 35.0,
    "design model (build_reduced_model)": 1055.0,
    "paper protocol model": 35.0,
    "test sets": 391.0,
    "creep": 299.0,
    "load levels": 88.0,
    "half load": 56.0,
    "evaluation": 21.0,
    "timing": 132.0,
    "report": 15.0,
}


def expected_wall_s() -> float:
    """The expected wall time of the default run [s]: the sum of :data:`MEASURED_PHASES_S`."""
    return float(sum(MEASURED_PHASES_S.values()))
