"""Peer solver: compressible neo-Hookean, total Lagrangian, in scikit-fem.

Problem (reference configuration :math:`\\Omega_0`, displacement
:math:`\\mathbf u`, :math:`\\mathbf F = \\mathbf I + \\nabla_0 \\mathbf u`,
:math:`J = \\det \\mathbf F`):

.. math::

    W(\\mathbf F) = \\frac{\\mu}{2}(I_1 - 3) - \\mu \\ln J
                    + \\frac{\\lambda}{2} (\\ln J)^2,
    \\qquad I_1 = \\mathbf F : \\mathbf F,

    \\mathbf P = \\partial W / \\partial \\mathbf F
               = \\mu (\\mathbf F - \\mathbf F^{-T})
                 + \\lambda \\ln J \\, \\mathbf F^{-T},

    \\mathbb A[\\delta\\mathbf F] = \\frac{\\partial \\mathbf P}{\\partial \\mathbf F}
        [\\delta\\mathbf F]
      = \\mu\\, \\delta\\mathbf F
        + (\\mu - \\lambda \\ln J)\\, \\mathbf F^{-T} \\delta\\mathbf F^{T}
          \\mathbf F^{-T}
        + \\lambda\\, (\\mathbf F^{-T} : \\delta\\mathbf F)\\, \\mathbf F^{-T}.

Quasi-static equilibrium for load factor :math:`t \\in (0, 1]`:

.. math::

    R(\\mathbf u; \\mathbf v) = \\int_{\\Omega_0} \\mathbf P(\\mathbf F) :
        \\nabla_0 \\mathbf v \\, dX
      - t \\Big(\\int_{\\Omega_0} \\mathbf b \\cdot \\mathbf v \\, dX
      + \\sum_a \\mathbf f_a \\cdot \\mathbf v(\\mathbf X_a)\\Big) = 0
    \\quad \\forall \\mathbf v, \\qquad \\mathbf u = 0 \\text{ on fixed nodes},

with :math:`\\mathbf b` a body force per unit *reference* volume (N/m^3,
e.g. :math:`\\rho_0 \\mathbf g`, dead load) and :math:`\\mathbf f_a` optional
dead nodal forces (N).  Newton's tangent is
:math:`K(\\mathbf u)[\\delta\\mathbf u, \\mathbf v] = \\int \\mathbb A[\\nabla_0
\\delta\\mathbf u] : \\nabla_0 \\mathbf v\\, dX`.

Discretisation: P1 vector tetrahedra (``ElementVector(ElementTetP1())``).
:math:`\\mathbf F` is constant per element, so the one-point rule
(``intorder=1``) integrates the internal force and the tangent exactly, and
integrates :math:`\\mathbf b \\cdot \\mathbf v` exactly too (each node of a
tetrahedron receives :math:`V_e \\mathbf b / 4`, the consistent load).

Solution: ``n_steps`` equal increments of the load factor; in each step full
Newton (tangent reassembled every iteration, no line search).  Convergence
test (relative residual norm): stop when

.. math::

    \\lVert R_{\\text{free}}(\\mathbf u_k) \\rVert_2 \\le
    \\text{tol} \\cdot \\lVert F^{\\text{ext}}_{\\text{free}}(t=1) \\rVert_2,

i.e. relative to the *full* external load (the same reference in every
step).  The only safeguard is a step halving when an update would make some
:math:`J \\le 0` (where :math:`\\ln J` is undefined); the number of such
halvings is reported.  Linear systems are solved with ``skfem.solve``'s
default, :func:`scipy.sparse.linalg.spsolve`, i.e. SuperLU (COLAMD ordering)
unless ``scikit-umfpack`` is installed, in which case SciPy uses UMFPACK;
the backend actually used is reported in the result.

scikit-fem is BSD-3-Clause licensed.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["solve_skfem", "first_piola", "linear_solver_backend"]


def first_piola(F: NDArray[np.float64], mu: float, lam: float) -> NDArray[np.float64]:
    """First Piola stress for F of shape [3, 3, ...] (skfem layout)."""
    Finv = _inv3(F)
    FinvT = np.swapaxes(Finv, 0, 1)
    lnJ = np.log(_det3(F))
    return mu * (F - FinvT) + lam * lnJ * FinvT


def _det3(A: NDArray) -> NDArray:
    return (A[0, 0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1])
            - A[0, 1] * (A[1, 0] * A[2, 2] - A[1, 2] * A[2, 0])
            + A[0, 2] * (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]))


def _inv3(A: NDArray) -> NDArray:
    """Inverse of 3x3 matrices stored as [3, 3, ...]."""
    cof = np.empty_like(A)
    cof[0, 0] = A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]
    cof[0, 1] = A[0, 2] * A[2, 1] - A[0, 1] * A[2, 2]
    cof[0, 2] = A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1]
    cof[1, 0] = A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2]
    cof[1, 1] = A[0, 0] * A[2, 2] - A[0, 2] * A[2, 0]
    cof[1, 2] = A[0, 2] * A[1, 0] - A[0, 0] * A[1, 2]
    cof[2, 0] = A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]
    cof[2, 1] = A[0, 1] * A[2, 0] - A[0, 0] * A[2, 1]
    cof[2, 2] = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    return cof / _det3(A)


def linear_solver_backend() -> str:
    """Name of the sparse direct solver behind ``scipy.sparse.linalg.spsolve``.

    SciPy uses UMFPACK when ``scikit-umfpack`` is importable (``use_umfpack``
    defaults to True), otherwise SuperLU with its default COLAMD ordering.
    """
    try:
        import scikits.umfpack  # noqa: F401
    except ImportError:
        return "scipy.sparse.linalg.spsolve -> SuperLU (permc_spec=COLAMD)"
    return "scipy.sparse.linalg.spsolve -> UMFPACK (scikit-umfpack)"


def solve_skfem(points: NDArray[np.float64],
                tets: NDArray[np.int64],
                mu: float,
                lam: float,
                fixed_nodes: NDArray[np.int64],
                body_force: NDArray[np.float64],
                nodal_forces: dict[int, Any] | None = None,
                n_steps: int = 10,
                tol: float = 1e-10,
                max_iter: int = 30) -> dict[str, Any]:
    """Solve the compressible neo-Hookean problem (see module doc) with scikit-fem.

    Parameters
    ----------
    points : [n, 3] reference node coordinates (m).
    tets : [m, 4] node indices of the P1 tetrahedra.
    mu, lam : Lame parameters (Pa).
    fixed_nodes : indices of nodes with all three displacements fixed to 0
        (a boolean mask of length n is accepted too).
    body_force : [3] dead body force per reference volume (N/m^3), e.g.
        ``rho * g`` = ``[0, 0, -9810]``.
    nodal_forces : optional ``{node: [fx, fy, fz]}`` dead nodal loads (N),
        scaled by the same load factor as the body force.
    n_steps : number of equal load increments.
    tol : relative residual tolerance (see module doc).
    max_iter : maximum Newton iterations per step; ``RuntimeError`` if exceeded.

    Returns
    -------
    dict with
        ``u`` [n, 3] displacement, ``iterations`` list (Newton iterations =
        linear solves per step), ``residuals`` list of per-step lists of
        relative residuals (iteration 0 first), ``halvings`` total number of
        J<=0 step halvings, ``timings`` {'setup', 'assembly', 'solve',
        'total'} wall seconds ('assembly' = internal force + tangent,
        'solve' = condense + sparse direct solve; the J > 0 check is only in
        'total') plus 'cpu_total' (process CPU seconds, all threads),
        ``criterion`` and
        ``linear_solver`` descriptions, ``n_dofs``.
    """
    from skfem import (Basis, BilinearForm, ElementTetP1, ElementVector,
                       LinearForm, MeshTet, condense, solve)
    from skfem.helpers import ddot, dot, grad

    t_total = time.perf_counter()
    c_total = time.process_time()
    points = np.asarray(points, dtype=np.float64)
    tets = np.asarray(tets, dtype=np.int64)
    b_vec = np.asarray(body_force, dtype=np.float64).reshape(3)
    fixed_nodes = np.asarray(fixed_nodes)
    if fixed_nodes.dtype == bool:
        fixed_nodes = np.flatnonzero(fixed_nodes)

    mesh = MeshTet(points.T.copy(), tets.T.copy())
    basis = Basis(mesh, ElementVector(ElementTetP1()), intorder=1)

    @LinearForm
    def body(v, w):
        return dot(w["b"].value, v)  # w["b"] is [3, nel, nqp]

    @LinearForm
    def internal_force(v, w):
        return ddot(w["P"].value, grad(v))

    # The state enters the forms through ``w``: F^-1, (mu - lam ln J) and P are
    # computed once per Newton iterate from ``basis.interpolate(u)`` and passed
    # as extra keyword arguments of ``assemble`` (arrays [3, 3, nel, nqp] /
    # [nel, nqp]), instead of being recomputed for each of the 144 local pairs.
    @BilinearForm
    def tangent(du, v, w):
        # A[G] : H = mu G:H + (mu - lam lnJ) (F^-1 G):(F^-1 H)^T
        #            + lam tr(F^-1 G) tr(F^-1 H)
        Finv = w["Finv"].value
        c1 = w["c1"].value
        G, H = grad(du), grad(v)
        A = np.einsum("ik...,kj...->ij...", Finv, G)  # F^-1 dF
        B = np.einsum("ik...,kj...->ij...", Finv, H)  # F^-1 grad v
        return (mu * ddot(G, H)
                + c1 * np.einsum("ij...,ji...->...", A, B)
                + lam * np.einsum("ii...", A) * np.einsum("ii...", B))

    nel, nqp = mesh.t.shape[1], basis.X.shape[-1]
    b_field = np.broadcast_to(b_vec[:, None, None], (3, nel, nqp)).copy()
    f_ext = body.assemble(basis, b=b_field)
    if nodal_forces:
        for node, f in nodal_forces.items():
            f_ext[basis.nodal_dofs[:, int(node)]] += np.asarray(f, dtype=np.float64)

    D = basis.nodal_dofs[:, fixed_nodes].ravel()
    free = np.setdiff1d(np.arange(basis.N), D)
    f_ref = float(np.linalg.norm(f_ext[free]))
    if f_ref == 0.0:
        f_ref = 1.0
    t_setup = time.perf_counter() - t_total

    def kinematics(u: NDArray[np.float64]):
        F = np.eye(3)[:, :, None, None] + grad(basis.interpolate(u))
        J = _det3(F)
        return F, J

    t_asm = 0.0
    t_sol = 0.0
    u = np.zeros(basis.N)
    iterations: list[int] = []
    residuals: list[list[float]] = []
    halvings = 0

    for step in range(1, n_steps + 1):
        lf = step / n_steps
        hist: list[float] = []
        it = 0
        while True:
            t0 = time.perf_counter()
            F, J = kinematics(u)
            Finv = _inv3(F)
            FinvT = np.swapaxes(Finv, 0, 1)
            lnJ = np.log(J)
            P = mu * (F - FinvT) + lam * lnJ * FinvT
            R = internal_force.assemble(basis, P=P) - lf * f_ext
            t_asm += time.perf_counter() - t0
            rel = float(np.linalg.norm(R[free])) / f_ref
            hist.append(rel)
            if rel <= tol:
                break
            if it >= max_iter:
                raise RuntimeError(
                    f"skfem Newton did not converge in step {step}: residuals {hist}")
            t0 = time.perf_counter()
            K = tangent.assemble(basis, Finv=Finv, c1=mu - lam * lnJ)
            t_asm += time.perf_counter() - t0
            t0 = time.perf_counter()
            du = solve(*condense(K, -R, D=D))
            t_sol += time.perf_counter() - t0
            it += 1
            # safeguard only: keep J > 0 so that ln J is defined
            alpha = 1.0
            while np.min(kinematics(u + alpha * du)[1]) <= 0.0:
                alpha *= 0.5
                halvings += 1
                if alpha < 1e-8:
                    raise RuntimeError(f"skfem: cannot keep J > 0 in step {step}")
            u = u + alpha * du
        iterations.append(it)
        residuals.append(hist)

    t_total = time.perf_counter() - t_total
    c_total = time.process_time() - c_total
    return {
        "u": u[basis.nodal_dofs].T.copy(),
        "iterations": iterations,
        "residuals": residuals,
        "halvings": halvings,
        "timings": {"setup": t_setup, "assembly": t_asm, "solve": t_sol,
                    "total": t_total, "cpu_total": c_total},
        "criterion": "||R_free||_2 <= tol * ||F_ext_free(load factor 1)||_2",
        "linear_solver": linear_solver_backend(),
        "n_dofs": int(basis.N),
        "same_energy": True,
    }
