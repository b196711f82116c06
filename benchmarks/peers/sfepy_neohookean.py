"""Peer solver: the same compressible neo-Hookean problem in SfePy.

Energy, stress and loads are exactly those of
:mod:`skfem_neohookean` (see there):

.. math::

    W = \\frac{\\mu}{2}(I_1 - 3) - \\mu \\ln J + \\frac{\\lambda}{2} (\\ln J)^2 .

SfePy's built-in ``dw_tl_he_neohook`` is the *isochoric* neo-Hookean
:math:`\\frac{\\mu}{2}(J^{-2/3} I_1 - 3)`, and no combination of its built-in
total-Lagrangian terms (``dw_tl_he_*``, ``dw_tl_bulk_penalty`` =
:math:`\\frac{K}{2}(J-1)^2`, ...) gives the energy above.  SfePy does however
offer ``dw_ul_he_by_fun``, an *updated-Lagrangian* hyperelastic term whose
Kirchhoff stress and spatial tangent modulus are supplied by a user
function.  We give it the exact push-forward of the energy above
(Bonet & Wood):

.. math::

    \\boldsymbol\\tau = \\mu (\\mathbf b - \\mathbf I) + \\lambda \\ln J\\, \\mathbf I,
    \\qquad \\mathbf b = \\mathbf F \\mathbf F^T,

    \\mathsf c_{ijkl} = \\lambda\\, \\delta_{ij}\\delta_{kl}
      + (\\mu - \\lambda \\ln J)(\\delta_{ik}\\delta_{jl} + \\delta_{il}\\delta_{jk}),

    a_{ijkl} = \\mathsf c_{ijkl} + \\delta_{ik} \\tau_{jl}
    \\quad(\\text{material + geometric part}).

SfePy evaluates :math:`\\mathbf F = \\mathbf I + \\nabla_0 \\mathbf u` with
the saved reference mapping and integrates
:math:`\\int_{\\Omega} \\boldsymbol\\tau/J : \\nabla_x \\mathbf v \\, dv` and
:math:`\\int_{\\Omega} a/J\\, \\nabla_x \\delta\\mathbf u\\, \\nabla_x \\mathbf v\\,
dv` on the current mesh (options ``ulf=True``,
``mesh_update_variables=['u']``; the unknown is the *total* displacement).
For P1 tetrahedra with the one-point rule this is algebraically identical
to the total-Lagrangian residual and tangent of the scikit-fem peer
(:math:`\\boldsymbol\\tau : \\nabla_x \\mathbf v = \\mathbf P : \\nabla_0
\\mathbf v`), hence ``same_energy: True`` in the result — but the *formulation*
is UL, reported as ``formulation``.

Loads: the dead body force is applied as the consistent P1 nodal loads
:math:`V_e^0 \\mathbf b / 4` computed on the *reference* mesh, through the
``dw_point_load`` term (plus optional dead nodal forces).  (In the UL setting
``dw_volume_lvf`` would integrate over the *current* volume, i.e. a load
scaled by J — a different problem.)  The load factor is the SfePy time
``t``, ``ts.simple`` with ``n_step = n_steps + 1`` (t = 0 is not solved).

Nonlinear solver: SfePy ``nls.newton`` with ``eps_a = tol *
||F_ext_free(t=1)||_2``, ``eps_r = 1`` and the back-tracking line search
disabled (``ls_on = 1e100``), i.e. full Newton and the same
relative-residual criterion as the scikit-fem peer.  The line search still
reduces the step on a "warp violation" (some J <= 0).  Linear solver:
``ls.scipy_direct`` (``method='auto'``: UMFPACK if scikit-umfpack is
installed, else ``scipy.sparse.linalg.spsolve`` = SuperLU/COLAMD).

SfePy is BSD-3-Clause licensed.  Raises ``ImportError`` when SfePy is absent.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["solve_sfepy", "sfepy_available"]


def sfepy_available() -> bool:
    """True if ``import sfepy`` works."""
    try:
        import sfepy  # noqa: F401
    except ImportError:
        return False
    return True


def _consistent_body_load(points: NDArray, tets: NDArray, b: NDArray) -> NDArray:
    """Nodal loads [n, 3]: each node of a tet receives V_e b / 4 (exact for P1)."""
    p = points[tets]
    vol = np.abs(np.linalg.det(p[:, 1:] - p[:, :1])) / 6.0
    f = np.zeros((len(points), 3))
    for k in range(4):
        np.add.at(f, tets[:, k], (vol / 4.0)[:, None] * b[None, :])
    return f


def _make_material_fun(mu: float, lam: float):
    """Return the ``fun`` argument of ``dw_ul_he_by_fun`` for the energy above."""
    from sfepy.terms.extmods.terms import sym2nonsym

    def get_mat(family_data, mode: str) -> NDArray:
        fd = family_data
        n_el, n_qp = fd.det_f.shape[:2]
        lnJ = np.log(fd.det_f[..., 0, 0])  # [n_el, n_qp]
        ident = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
        # Kirchhoff stress, sym. storage [11, 22, 33, 12, 13, 23]
        tau = mu * (fd.sym_b[..., 0] - ident) + (lam * lnJ)[..., None] * ident
        tau = tau[..., None]  # [n_el, n_qp, 6, 1]
        if mode == "stress":
            return tau
        if mode != "tan_mod":
            raise ValueError(mode)
        c1 = mu - lam * lnJ
        D = np.zeros((n_el, n_qp, 6, 6))
        D[..., :3, :3] = lam
        for i in range(3):
            D[..., i, i] += 2.0 * c1
            D[..., 3 + i, 3 + i] = c1  # engineering-shear convention of SfePy
        tan_ns = np.zeros((n_el, n_qp, 9, 9))
        sym2nonsym(tan_ns, D)
        geo_ns = np.zeros((n_el, n_qp, 9, 9))
        sym2nonsym(geo_ns, tau)  # delta_ik tau_jl
        return tan_ns + geo_ns

    return get_mat


def solve_sfepy(points: NDArray[np.float64],
                tets: NDArray[np.int64],
                mu: float,
                lam: float,
                fixed_nodes: NDArray[np.int64],
                body_force: NDArray[np.float64],
                nodal_forces: dict[int, Any] | None = None,
                n_steps: int = 10,
                tol: float = 1e-10,
                max_iter: int = 30,
                quiet: bool = True) -> dict[str, Any]:
    """Solve the compressible neo-Hookean problem (see module doc) with SfePy.

    Parameters and the returned dict are as in
    :func:`skfem_neohookean.solve_skfem`; additionally ``quiet`` silences
    SfePy's console output for the duration of the call.  ``timings`` are
    {'setup', 'assembly' (SfePy Newton timers 'residual' + 'matrix'),
    'solve' (timer 'solve'), 'total' (wall time of the whole call),
    'cpu_total' (process CPU seconds)}; the UL mesh update (mapping
    recomputation) is counted in 'assembly'.
    ``iterations`` counts linear solves per load step.  Raises
    ``RuntimeError`` if a step does not converge within ``max_iter``.
    """
    try:
        import sfepy  # noqa: F401
    except ImportError as exc:  # pragma: no cover - depends on environment
        raise ImportError("solve_sfepy needs SfePy (pip install sfepy)") from exc

    from sfepy.base.base import IndexedStruct, output
    from sfepy.discrete import (Equation, Equations, FieldVariable, Function,
                                Integral, Material, Problem)
    from sfepy.discrete.conditions import Conditions, EssentialBC
    from sfepy.discrete.evaluate import Evaluator
    from sfepy.discrete.fem import FEDomain, Field, Mesh
    from sfepy.solvers.ls import ScipyDirect
    from sfepy.solvers.nls import Newton
    from sfepy.solvers.ts_solvers import SimpleTimeSteppingSolver
    from sfepy.terms import Term

    t_total = time.perf_counter()
    c_total = time.process_time()
    points = np.asarray(points, dtype=np.float64)
    tets = np.asarray(tets, dtype=np.int64)
    b_vec = np.asarray(body_force, dtype=np.float64).reshape(3)
    fixed_nodes = np.asarray(fixed_nodes)
    if fixed_nodes.dtype == bool:
        fixed_nodes = np.flatnonzero(fixed_nodes)
    fixed_nodes = np.unique(fixed_nodes.astype(np.int64))
    n = len(points)

    f_nodal = _consistent_body_load(points, tets, b_vec)
    if nodal_forces:
        for node, f in nodal_forces.items():
            f_nodal[int(node)] += np.asarray(f, dtype=np.float64)
    free = np.ones(n, dtype=bool)
    free[fixed_nodes] = False
    f_ref = float(np.linalg.norm(f_nodal[free]))
    if f_ref == 0.0:
        f_ref = 1.0

    saved_output = output.output_function  # restored on exit (no global side effect)
    if quiet:
        output.set_output(quiet=True)
    try:
        mesh = Mesh.from_data("liver", points, None,
                              [tets.astype(np.int32)],
                              [np.zeros(len(tets), dtype=np.int32)], ["3_4"])
        domain = FEDomain("domain", mesh)
        omega = domain.create_region("Omega", "all")
        all_v = domain.create_region("AllVertices", "all", "vertex")
        fixed = domain.create_region(
            "Fixed", "vertex " + ", ".join(str(int(i)) for i in fixed_nodes), "vertex")

        field = Field.from_args("displacement", np.float64, 3, omega, approx_order=1)
        u = FieldVariable("u", "unknown", field)
        v = FieldVariable("v", "test", field, primary_var_name="u")
        integral = Integral("i", order=1)

        def get_load(ts, coors, mode=None, **kwargs):
            # 'special' (not per-qp) data: SfePy cannot reshape per-vertex
            # function values for point terms; the AllVertices region lists
            # the vertices 0..n-1 in mesh order, so the array is used as is.
            if mode != "special":
                return None
            return {"val": ts.time * f_nodal}

        load = Material("load", function=Function("get_load", get_load))
        t_he = Term.new("dw_ul_he_by_fun(fun, v, u)", integral, omega,
                        fun=_make_material_fun(float(mu), float(lam)), v=v, u=u)
        t_ld = Term.new("dw_point_load(load.val, v)", integral, all_v, load=load, v=v)
        eqs = Equations([Equation("balance", t_he - t_ld)])

        pb = Problem("neohookean_ul", equations=eqs)
        pb.conf.options["ulf"] = True
        pb.conf.options["mesh_update_variables"] = ["u"]
        # Mesh update of the UL formulation.  SfePy's own ``ulf`` hook
        # (Evaluator.new_ulf_iteration as nls_iter_hook) runs at the start of
        # a Newton iteration with the *previous* iterate, so residual and
        # tangent would see a mesh lagging one iteration behind (Newton then
        # converges only linearly).  We call the same routine right before
        # every residual / tangent evaluation instead.
        ev = pb.get_evaluator()
        hist: list[float] = []

        def fun(vec):
            Evaluator.new_ulf_iteration(pb, None, vec, 0, 0.0, 0.0)
            r = ev.eval_residual(vec)
            hist.append(float(np.linalg.norm(r)) / f_ref)
            return r

        def fun_grad(vec):
            Evaluator.new_ulf_iteration(pb, None, vec, 0, 0.0, 0.0)
            return ev.eval_tangent_matrix(vec)

        pb.set_bcs(ebcs=Conditions([EssentialBC("fix", fixed, {"u.all": 0.0})]))

        # save the reference mapping before any mesh update (F = I + grad_0 u)
        field.clear_mappings(clear_all=True)
        field.get_mapping(omega, integral, "cell")
        field.save_mappings()

        ls = ScipyDirect({"method": "auto"})
        nls_status = IndexedStruct()
        nls = Newton({"i_max": max_iter, "eps_a": tol * f_ref, "eps_r": 1.0,
                      "eps_mode": "and", "macheps": 1e-300, "lin_red": None,
                      "ls_on": 1e100, "ls_red": 0.5, "ls_red_warp": 0.5,
                      "ls_min": 1e-8, "give_up_warp": False, "check": 0},
                     fun=fun, fun_grad=fun_grad, lin_solver=ls,
                     status=nls_status, context=pb)
        tss = SimpleTimeSteppingSolver({"t0": 0.0, "t1": 1.0, "n_step": n_steps + 1,
                                        "quasistatic": False, "verbose": False},
                                       nls=nls, context=pb, verbose=False)
        pb.set_solver(tss)
        t_setup = time.perf_counter() - t_total

        iterations: list[int] = []
        residuals: list[list[float]] = []
        tim = {"assembly": 0.0, "solve": 0.0}
        failures: list[str] = []

        def step_hook(problem, ts, variables):
            if ts.step == 0:  # t = 0 is the unloaded initial state, not solved
                hist.clear()
                return
            st = nls_status
            iterations.append(int(st.n_iter))
            residuals.append(list(hist))
            hist.clear()
            ts_ = st.time_stats
            tim["assembly"] += ts_.get("residual", 0.0) + ts_.get("matrix", 0.0)
            tim["solve"] += ts_.get("solve", 0.0)
            if st.condition != 0:
                failures.append(f"step {ts.step}: condition {st.condition}, "
                                f"err {st.err:.3e}")

        state = pb.solve(save_results=False, step_hook=step_hook,
                         update_bcs=True, update_materials=True)
        if failures:
            raise RuntimeError("SfePy Newton did not converge: " + "; ".join(failures))
        uu = state["u"]().reshape(n, 3).copy()
        backend = ("UMFPACK (scikit-umfpack)" if "umfpack" in str(ls.sls).lower()
                   else "scipy.sparse.linalg.spsolve -> SuperLU (COLAMD)")
    finally:
        output.output_function = saved_output

    t_total = time.perf_counter() - t_total
    c_total = time.process_time() - c_total
    return {
        "u": uu,
        "iterations": iterations,
        "residuals": residuals,
        "timings": {"setup": t_setup, "assembly": tim["assembly"],
                    "solve": tim["solve"], "total": t_total, "cpu_total": c_total},
        "criterion": "||R_free||_2 <= tol * ||F_ext_free(load factor 1)||_2",
        "linear_solver": "SfePy ls.scipy_direct: " + backend,
        "formulation": "updated Lagrangian (dw_ul_he_by_fun, exact push-forward)",
        "same_energy": True,
        "n_dofs": 3 * n,
    }
