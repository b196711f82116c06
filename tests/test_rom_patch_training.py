"""ECSW training states from reduced pushes (viscera.rom.patch_training), on the level -1 liver.

A node-patch basis of two surface nodes (8 modes) and its unit-weight Galerkin model (every element
and node at weight 1) pushed at the patch's nodes: the recorded states must be equilibria of that
model, and an ECSW model fitted on them must reproduce its reduced force there within the ECSW
tolerance; the patched build takes them as its ``reduced`` source.
"""

from __future__ import annotations

import numpy as np
import pytest

import viscera as vc
from viscera.rom import local_bases as lb
from viscera.rom import patch_training as ptr
from viscera.rom import patched as pt
from viscera.rom import probe_design as pd
from viscera.rom.problem import OrganProblem

FORCE_N = 0.6


@pytest.fixture(scope="module")
def patch():
    """The elastic level -1 liver, a two-node patch basis at a free surface node, its unit-weight
    runtime and the reduced force pushes at both nodes: ``(problem, model, V, nodes, rt, Q, T, info, protocol)``."""
    problem = OrganProblem.default_liver(-1)
    model = problem.model(viscoelastic=False)  # static equilibria: the residual is the whole check
    x, surf = problem.mesh.points, problem.surface_nodes()
    centre = surf[np.argmin(np.linalg.norm(x[surf] - x[surf].mean(axis=0), axis=1))]
    nodes = surf[np.argsort(np.linalg.norm(x[surf] - x[centre], axis=1), kind="stable")[:2]]
    sr = lb.StaticResponses(problem, problem.model())
    G, _ = sr.footprint_responses(nodes, 0.006, tangential=True)
    D = np.column_stack([sr.static_derivative(G[:, 3 * j], pt.DERIVATIVE_AMPLITUDE_M) for j in range(nodes.size)])
    constrained = np.asarray(model.constrained, dtype=bool).reshape(-1)
    V = lb.patch_basis(x[centre], nodes.size, x, nodes, G, D, None, constrained)
    rt = ptr.unit_weight_runtime(problem, model, V)
    protocol = pd.ProbeProtocol(radius_m=0.006)
    pushes = ptr.ReducedPushes(depths_m=(), forces_n=(FORCE_N,))
    Q, T, info = ptr.reduced_training_states(problem, model, V, nodes, pushes, protocol, 1e3, runtime=rt)
    return problem, model, V, nodes, rt, Q, T, info, protocol


def test_unit_weight_force_is_the_galerkin_projection(patch):
    problem, model, V, _, rt, *_ = patch
    xi = np.random.default_rng(3).normal(size=V.shape[1]) * 2e-3
    f, _ = rt.reduced_force(xi)
    fi = np.asarray(model.assemble((V @ xi).reshape(-1, 3), tangent=False)["internal_force"]).reshape(-1)
    assert np.linalg.norm(np.asarray(f) - V.T @ fi) <= 1e-10 * np.linalg.norm(V.T @ fi)


def test_reduced_states_are_equilibria_of_the_unit_weight_model(patch):
    problem, model, V, nodes, rt, Q, T, info, protocol = patch
    n_ramp = protocol.n_ramp
    assert info["failed"] == 0 and Q.shape == (2 * n_ramp, V.shape[0]) and T.shape == (2 * n_ramp,)
    cases = ptr.push_cases(problem, nodes, ptr.ReducedPushes(depths_m=(), forces_n=(FORCE_N,)))
    n = problem.mesh.n_nodes
    for i, case in enumerate(cases):
        pn, w = pd.patch_weights(problem, np.asarray(case.point), protocol.radius_m)
        for j in range(n_ramp):
            u = Q[i * n_ramp + j]
            assert np.allclose(V @ (V.T @ u), u, atol=1e-12 * np.abs(u).max())  # a state of the basis
            f_ext = np.zeros((n, 3))
            f_ext[pn] = -np.asarray(w)[:, None] * FORCE_N * (j + 1) / n_ramp * np.asarray(case.normal)
            fi = np.asarray(model.assemble(u.reshape(n, 3), tangent=False)["internal_force"]).reshape(-1)
            res = np.linalg.norm(V.T @ (fi - f_ext.ravel()))
            assert res <= 1e-5 * np.linalg.norm(V.T @ f_ext.ravel())
        # the pushes reach the stiffening range (a few mm under the load), not a linear corner
        wd = -(np.asarray(w) @ Q[(i + 1) * n_ramp - 1].reshape(n, 3)[pn]) @ np.asarray(case.normal)
        assert wd > 2e-3


def test_ecsw_on_reduced_states_reproduces_the_unit_weight_force(patch):
    from viscera.rom.reductor import reduce

    problem, model, V, _, rt, Q, _, _, _ = patch
    tau = 1e-2
    red = reduce(model, Q, basis=V, tau=tau, progress=False)
    assert 0 < red.elements.size < problem.mesh.n_tets  # hyper-reduced, not every element
    faces = problem.boundary_faces()
    hyper = red.runtime(model, np.unique(faces), faces, problem.fixed)
    rel = []
    for u in Q:
        xi = V.T @ u
        f1 = np.asarray(rt.reduced_force(xi)[0])
        fh = np.asarray(hyper.reduced_force(xi)[0])
        rel.append(np.linalg.norm(fh - f1) / np.linalg.norm(f1))
    # the NNLS criterion: snapshots scaled to unit norm, ||G w - b|| <= tau ||b||, i.e. an rms
    # relative error of at most tau over the training states
    assert float(np.sqrt(np.mean(np.square(rel)))) <= tau * (1 + 1e-6)


def test_reduced_pushes_and_ecsw_states_are_checked():
    with pytest.raises(vc.ParameterError, match="depth"):
        ptr.ReducedPushes(depths_m=(), forces_n=())
    with pytest.raises(vc.ParameterError, match="forces_n"):
        ptr.ReducedPushes(forces_n=(-1.0,))
    with pytest.raises(vc.ParameterError, match="ecsw_states"):
        pt.PatchParameters(ecsw_states="pushes+full")
    with pytest.raises(vc.ParameterError, match="ecsw_states"):
        pt.PatchParameters(ecsw_states="pseudo+pseudo")
    base = pt.PatchParameters()
    assert "ecsw_states" not in base.to_dict() and "reduced_pushes" not in base.to_dict()
    red = pt.PatchParameters(ecsw_states="reduced")
    other = pt.PatchParameters(ecsw_states="reduced", reduced_pushes=ptr.ReducedPushes(depths_m=(0.008,)))
    assert len({base.key(), red.key(), other.key()}) == 3


def test_patched_build_trains_on_reduced_pushes(tmp_path):
    from conftest import SMALL_PATCH_NODES, SMALL_PATCH_SPACING_M

    problem = OrganProblem.default_liver(-1)
    params = pt.PatchParameters(spacing_m=SMALL_PATCH_SPACING_M, m_nodes=SMALL_PATCH_NODES, ecsw_states="reduced",
                                reduced_pushes=ptr.ReducedPushes(depths_m=(), forces_n=(0.5,), n_nodes=1))
    n = problem.mesh.n_nodes
    model = pt.build_patched(problem, np.zeros((0, 3 * n)), np.zeros(0), np.zeros((0, 3)), params,
                             parts_dir=tmp_path, progress=False)
    patches = model.patched["patches"]
    assert patches and all(p["snapshots"] == 5 for p in patches)  # one ramp of five records each
    assert all((tmp_path / f"patch-{params.key()}-{p['centre']}.npz").exists() for p in patches)
    assert model.patched["parameters"]["ecsw_states"] == "reduced"
