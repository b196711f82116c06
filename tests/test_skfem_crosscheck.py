"""Same-energy cross-check against scikit-fem.

Both codes minimise the same discrete energy: compressible neo-Hookean
W = mu/2 (I1 - 3) - mu ln J + lam/2 (ln J)^2 on the same linear tetrahedra (one-point rule, exact
for P1), with the same dead loads and supports. So they must agree to solver round-off, not to
discretisation error: any difference is a bug in one of them (kinematics, stress, tangent, load
vector, boundary conditions or convergence test).

The mesh is deliberately irregular (Delaunay of the box's surface grid plus random interior
points, with the flat tetrahedra Qhull makes on coplanar faces dropped and every tetrahedron
oriented positively), and the load (body force plus an end pull) bends and stretches it to
principal stretches of about 0.79 and 1.24. The scikit-fem solution is a compact total-Lagrangian
Newton written here, independent of viscera and of benchmarks/peers.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as spl
from scipy.spatial import Delaunay
from skfem import Basis, BilinearForm, ElementTetP1, ElementVector, Functional, LinearForm, MeshTet
from skfem.helpers import ddot, dot, grad

import viscera as vc
from conftest import csc, nodes_at

MU, LAM = 3.0e3, 12.0e3  # Pa (nu = 0.4)
LENGTHS = np.array([0.04, 0.02, 0.02])  # m
BODY = np.array([0.0, 0.0, -1.5e4])  # N/m^3
END_PULL = 1.5e-2  # N, spread equally over the nodes of the face x = L


def _signed_volumes(p, t):
    a, b, c, d = (p[t[:, k]] for k in range(4))
    return np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a)) / 6.0


def irregular_box_mesh(seed: int = 7) -> vc.Mesh:
    """Delaunay tetrahedra of the box's 4 x 4 surface grid plus 30 random interior points."""
    rng = np.random.default_rng(seed)
    g = np.linspace(0.0, 1.0, 4)
    grid = np.array([[x, y, z] for x in g for y in g for z in g])
    surface = grid[(np.isclose(grid, 0.0) | np.isclose(grid, 1.0)).any(axis=1)]
    points = np.vstack([surface, 0.1 + 0.8 * rng.random((30, 3))]) * LENGTHS
    tets = Delaunay(points).simplices.astype(np.int64)
    vol = _signed_volumes(points, tets)
    flip = vol < 0
    tets[flip, 2], tets[flip, 3] = tets[flip, 3].copy(), tets[flip, 2].copy()
    vol = np.abs(vol)
    edges = [(i, j) for i in range(4) for j in range(i + 1, 4)]
    h = np.max([np.linalg.norm(points[tets[:, i]] - points[tets[:, j]], axis=1) for i, j in edges], axis=0)
    # Qhull returns zero-volume tetrahedra spanning coplanar points of the box faces.
    return vc.Mesh(points, tets[vol > 1e-6 * h**3])


# ----------------------------------------------------------------------------------------------
# scikit-fem: total-Lagrangian neo-Hookean, state passed to the forms as precomputed fields.


def _kinematics(basis, u):
    F = np.eye(3)[:, :, None, None] + grad(basis.interpolate(u))
    Fm = np.moveaxis(F, (0, 1), (-2, -1))  # (nel, nqp, 3, 3)
    Finv = np.moveaxis(np.linalg.inv(Fm), (-2, -1), (0, 1))
    J = np.linalg.det(Fm)
    return F, Finv, J


@LinearForm
def _internal_force(v, w):
    return ddot(w["P"], grad(v))


@LinearForm
def _body_force(v, w):
    return dot(w["b"], v)


@BilinearForm
def _tangent(du, v, w):
    # dP[G] : H = mu G:H + (mu - lam ln J) (F^-1 G):(F^-1 H)^T + lam tr(F^-1 G) tr(F^-1 H)
    G, H = grad(du), grad(v)
    A = (w["Finv"][:, :, None] * G[None]).sum(axis=1)  # F^-1 G
    B = (w["Finv"][:, :, None] * H[None]).sum(axis=1)  # F^-1 H
    return (
        MU * ddot(G, H)
        + w["c1"] * ddot(A, np.swapaxes(B, 0, 1))
        + LAM * (A[0, 0] + A[1, 1] + A[2, 2]) * (B[0, 0] + B[1, 1] + B[2, 2])
    )


@Functional
def _energy(w):
    F = w["F"]
    return 0.5 * MU * (ddot(F, F) - 3.0) - MU * np.log(w["J"]) + 0.5 * LAM * np.log(w["J"]) ** 2


class SkfemNeoHookean:
    def __init__(self, mesh: vc.Mesh):
        self.basis = Basis(
            MeshTet(mesh.points.T.copy(), mesh.tets.T.copy()),
            ElementVector(ElementTetP1()),
            intorder=1,
        )
        assert np.array_equal(self.basis.nodal_dofs, np.arange(3 * mesh.n_nodes).reshape(-1, 3).T)

    def _fields(self, u):
        F, Finv, J = _kinematics(self.basis, u)
        FinvT = np.swapaxes(Finv, 0, 1)
        P = MU * (F - FinvT) + LAM * np.log(J) * FinvT
        return F, Finv, J, P

    def internal_force(self, u):
        return _internal_force.assemble(self.basis, P=self._fields(u)[3])

    def tangent(self, u):
        _, Finv, J, _ = self._fields(u)
        return _tangent.assemble(self.basis, Finv=Finv, c1=MU - LAM * np.log(J))

    def energy(self, u):
        F, _, J, _ = self._fields(u)
        return _energy.assemble(self.basis, F=F, J=J)

    def body_load(self, b):
        """Consistent load of a constant body force b [N/m^3]."""
        shape = (3, self.basis.mesh.t.shape[1], self.basis.X.shape[-1])  # (3, nel, nqp)
        return _body_force.assemble(self.basis, b=np.broadcast_to(b[:, None, None], shape).copy())

    def solve(self, f_ext, fixed_dofs, n_steps=4, tol=1e-13, max_iter=30):
        free = np.setdiff1d(np.arange(self.basis.N), fixed_dofs)
        u = np.zeros(self.basis.N)
        ref = np.linalg.norm(f_ext[free])
        for step in range(1, n_steps + 1):
            load = step / n_steps * f_ext
            for _ in range(max_iter):
                r = self.internal_force(u) - load
                if np.linalg.norm(r[free]) <= tol * ref:
                    break
                K = self.tangent(u)
                u[free] -= spl.spsolve(K[free][:, free].tocsc(), r[free])
            else:
                raise RuntimeError(f"scikit-fem Newton did not converge in load step {step}")
        return u.reshape(-1, 3)


@pytest.fixture(scope="module")
def crosscheck():
    mesh = irregular_box_mesh()
    fixed = nodes_at(mesh, 0, 0.0)
    end = nodes_at(mesh, 0, LENGTHS[0])
    pull = [END_PULL / len(end), 0.0, 0.0]

    model = vc.Model(
        mesh,
        vc.Material.neo_hookean(MU, LAM),
        element="tet4",
        fixed=fixed,
        loads=[vc.Load.body_force(BODY.tolist()), vc.Load.nodal_force(end, pull)],
    )
    state = model.new_state()
    vc.Solver(rtol=1e-12).static(model, state, n_steps=10)

    sk = SkfemNeoHookean(mesh)
    f_ext = sk.body_load(BODY)
    f_ext[sk.basis.nodal_dofs[:, end].T.ravel()] += np.tile(pull, len(end))
    fixed_dofs = sk.basis.nodal_dofs[:, fixed].ravel()
    u_sk = sk.solve(f_ext, fixed_dofs)
    return {"mesh": mesh, "model": model, "state": state, "sk": sk, "u_sk": u_sk, "f_ext": f_ext}


def test_mesh_is_irregular_and_valid(crosscheck):
    mesh = crosscheck["mesh"]
    assert mesh.n_tets > 300
    assert mesh.volume == pytest.approx(np.prod(LENGTHS), rel=1e-12)
    # Irregular: element volumes spread over two orders of magnitude.
    assert mesh.volumes.max() / mesh.volumes.min() > 100


def test_deformation_is_large(crosscheck):
    """Guard: the comparison below is in the nonlinear regime (20-25 % strains)."""
    mesh, u = crosscheck["mesh"], crosscheck["state"].displacement
    X, x = mesh.points[mesh.tets], (mesh.points + u)[mesh.tets]
    dX = np.swapaxes(X[:, 1:] - X[:, :1], 1, 2)
    dx = np.swapaxes(x[:, 1:] - x[:, :1], 1, 2)
    F = dx @ np.linalg.inv(dX)
    stretch = np.sqrt(np.linalg.eigvalsh(np.swapaxes(F, 1, 2) @ F))
    assert stretch.max() > 1.2 and stretch.min() < 0.85
    assert np.abs(u[:, 2]).max() > 0.25 * LENGTHS[0]  # the end sags by about a third of L


def test_displacements_agree(crosscheck):
    u, u_sk = crosscheck["state"].displacement, crosscheck["u_sk"]
    # Measured: 4e-16 (both solvers converge to round-off).
    assert np.abs(u - u_sk).max() <= 1e-8 * np.abs(u_sk).max()


def test_internal_force_and_energy_agree(crosscheck):
    model, sk, u = crosscheck["model"], crosscheck["sk"], crosscheck["state"].displacement
    a = model.assemble(u, tangent=False)
    f_sk = sk.internal_force(u.ravel())
    # Measured: 4e-14 and 1e-15.
    assert np.linalg.norm(a["internal_force"].ravel() - f_sk) <= 1e-11 * np.linalg.norm(f_sk)
    assert a["energy"] == pytest.approx(sk.energy(u.ravel()), rel=1e-12)
    # At equilibrium the free part of the internal force is the applied load.
    free = ~model.constrained.ravel()
    f_ext = crosscheck["f_ext"]
    assert np.linalg.norm(a["internal_force"].ravel()[free] - f_ext[free]) <= 1e-10 * np.linalg.norm(f_ext)


@pytest.mark.parametrize("where", ["deformed", "undeformed"])
def test_tangent_agrees(crosscheck, where):
    model, sk = crosscheck["model"], crosscheck["sk"]
    u = crosscheck["state"].displacement if where == "deformed" else np.zeros((model.n_nodes, 3))
    K = csc(model.assemble(u))
    K_sk = sk.tangent(u.ravel())
    assert K.shape == K_sk.shape == (model.n_dofs, model.n_dofs)
    # Measured: 4e-15 (Frobenius norm of the difference relative to scikit-fem's).
    assert spl.norm(K - K_sk) <= 1e-10 * spl.norm(K_sk)
    # The stored pattern is exactly the 3 x 3 blocks of the node pairs sharing a tetrahedron.
    tets = crosscheck["mesh"].tets
    pairs = {(a, b) for t in tets.tolist() for a in t for b in t}
    assert K.nnz == model.nnz == 9 * len(pairs)
