"""Full-model push columns of the patched model (viscera.rom.patch_training.ForcePushes), on the level -1 liver.

The columns are the full model's states of a force-controlled push at each patch node: they must be
equilibria of the full model at their load; a patch basis extended by them must hold them exactly;
the enriched hyper model's reduced force must equal the unit-weight Galerkin force on its training
states within the ECSW tolerance; the ``.vrom`` (version 6: push columns stored as float32) must
round-trip within float32's precision, and older versions must still load.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import viscera as vc
from viscera.rom import patch_training as ptr
from viscera.rom import patched as pt
from viscera.rom import probe_design as pd
from viscera.rom import reduced_model as rm
from viscera.rom.problem import OrganProblem

PUSHES = ptr.ForcePushes(force_n=0.6)


@pytest.fixture(scope="module")
def enriched(tmp_path_factory):
    """conftest's small patched liver (a few large patches, 2 nodes each) with push columns and
    ECSW tau 1e-3: ``(problem, model, vrom path, parts folder)``; the pushes solved in this process."""
    from conftest import SMALL_PATCH_NODES, SMALL_PATCH_SPACING_M

    problem = OrganProblem.default_liver(-1)
    params = pt.PatchParameters(spacing_m=SMALL_PATCH_SPACING_M, m_nodes=SMALL_PATCH_NODES, tau=1e-3,
                                push_columns=PUSHES)
    parts = tmp_path_factory.mktemp("enriched") / "model.parts"
    n = problem.mesh.n_nodes
    model = pt.build_patched(problem, np.zeros((0, 3 * n)), np.zeros(0), np.zeros((0, 3)), params, parts_dir=parts,
                             progress=False, scheduler="serial")
    return problem, model, model.save(parts.parent / "enriched.vrom", recompute_columns=True), parts


def test_push_columns_are_full_model_equilibria_at_their_load():
    """With a Prony series of negligible weight the full model's stress is the elastic one, so the
    push states must balance the applied nodal forces in the elastic internal force (the free dofs),
    to the Newton tolerance relative to the load."""
    base = OrganProblem.default_liver(-1)
    material = dataclasses.replace(base.material, g=(1e-9,), tau_s=(1.0,))
    problem = OrganProblem(base.mesh, material, base.fixed, base.element)
    model = problem.model()
    free = ~np.asarray(model.constrained, dtype=bool).reshape(-1)
    protocol = pd.ProbeProtocol()
    node = int(problem.surface_nodes()[5])
    cols, U, times = ptr.full_push_states(problem, node, PUSHES, protocol)
    assert cols.shape == (3 * problem.mesh.n_nodes, 2) and U.shape[0] == times.size == protocol.n_ramp
    case = ptr.force_push_case(problem, node, PUSHES.force_n)
    pn, w = pd.patch_weights(problem, np.asarray(case.point), protocol.radius_m)
    n = problem.mesh.n_nodes
    for frac, u in zip(PUSHES.record_fractions, cols.T):
        f_ext = np.zeros((n, 3))
        f_ext[pn] = -np.asarray(w)[:, None] * frac * PUSHES.force_n * np.asarray(case.normal)
        fi = np.asarray(model.assemble(u.reshape(n, 3), tangent=False)["internal_force"]).reshape(-1)
        res = np.linalg.norm((fi - f_ext.ravel())[free])
        assert res <= 1e-5 * np.linalg.norm(f_ext), (frac, res)
        # a finite-strain state (mm under the load), not a linear corner
        assert np.linalg.norm(u.reshape(n, 3), axis=1).max() > 1e-3
    assert np.linalg.norm(cols[:, 1]) > 2 * np.linalg.norm(cols[:, 0])  # the later record is deeper


def test_the_enriched_bases_hold_their_nodes_push_columns(enriched):
    _, model, _, _ = enriched
    cols = model.patched["columns"]
    assert cols.push_records == 2 and cols.pushes.shape == (cols.free_dofs.size, 2 * cols.nodes.size)
    for k in range(model.n_patches):
        V = model.patch_basis(k)
        assert V.shape[1] == 4 * 2 + 2 * 2  # responses + derivatives + push records per node
        assert np.abs(V.T @ V - np.eye(V.shape[1])).max() < 1e-10
        for a in cols.patch(k):
            j = int(np.searchsorted(cols.nodes, a))
            A = np.zeros((V.shape[0], 2))
            A[cols.free_dofs] = cols.pushes[:, 2 * j:2 * j + 2]
            assert np.linalg.norm(A - V @ (V.T @ A)) <= 1e-10 * np.linalg.norm(A)
    assert model.patched["parameters"]["push_columns"] == PUSHES.to_dict()


def test_the_enriched_hyper_force_is_the_galerkin_force_on_its_training_states(enriched):
    """ECSW (tau 1e-3) on a patch's training states (its pseudo-states, here) reproduces the
    unit-weight Galerkin force in the enriched basis there: the elements' and the nodes' parts
    (fitted separately) each to an rms relative error <= tau."""
    from viscera.rom.reductor import reduce

    problem, model, _, _ = enriched
    fm = problem.model(viscoelastic=False)  # the elastic force: what the NNLS fits without times
    cols = model.patched["columns"]
    k = 0
    V = model.patch_basis(k)
    js = np.searchsorted(cols.nodes, cols.patch(k))
    G0 = np.zeros((V.shape[0], js.size))
    G0[cols.free_dofs] = cols.responses[:, 3 * js]
    D = np.zeros((V.shape[0], js.size))
    D[cols.free_dofs] = cols.derivatives[:, js]
    P = pt.pseudo_snapshots(G0, D)
    Q, T = pt.admissible(fm, V, P, np.full(P.shape[0], 0.1))
    tau = 1e-3
    red = reduce(fm, Q, basis=V, tau=tau, progress=False)  # elastic states: no times
    assert 0 < red.elements.size < problem.mesh.n_tets
    from viscera._core import ReducedRuntime

    faces = np.asarray(problem.boundary_faces(), dtype=np.int64)
    n_el, n_no = int(problem.mesh.n_tets), int(problem.mesh.n_nodes)
    Vc = np.ascontiguousarray(V)

    def runtime(elements, ew, nodes, nw):
        return ReducedRuntime.hyper(fm, Vc, np.unique(faces), faces, np.asarray(problem.fixed, dtype=np.int64),
                                    np.asarray(elements, dtype=np.int64), np.asarray(ew, dtype=np.float64),
                                    np.asarray(nodes, dtype=np.int64), np.asarray(nw, dtype=np.float64))

    # the NNLS fits the elements' (isochoric) and the nodes' (volumetric) parts each to tau
    galerkin_el = runtime(np.arange(n_el), np.ones(n_el), [], [])
    galerkin = ptr.unit_weight_runtime(problem, fm, V)
    hyper_el = runtime(red.elements, red.element_weights, [], [])
    hyper = red.runtime(fm, np.unique(faces), faces, problem.fixed)
    rel_el, rel_no = [], []
    for u in Q:
        xi = V.T @ u
        ge, g = np.asarray(galerkin_el.reduced_force(xi)[0]), np.asarray(galerkin.reduced_force(xi)[0])
        he, h = np.asarray(hyper_el.reduced_force(xi)[0]), np.asarray(hyper.reduced_force(xi)[0])
        rel_el.append(np.linalg.norm(he - ge) / np.linalg.norm(ge))
        rel_no.append(np.linalg.norm((h - he) - (g - ge)) / np.linalg.norm(g - ge))
    # snapshots scaled to unit norm: ||G w - b|| <= tau ||b|| is an rms relative error <= tau
    assert float(np.sqrt(np.mean(np.square(rel_el)))) <= tau * (1 + 1e-6)
    assert float(np.sqrt(np.mean(np.square(rel_no)))) <= tau * (1 + 1e-6)


def test_version_6_round_trips_the_push_columns_within_float32(enriched, tmp_path):
    problem, model, path, _ = enriched
    arrays, meta = rm._read(path)
    assert meta["version"] == rm.VERSION == 6 and arrays["patched/columns/pushes"].dtype == np.float32
    assert "patched/columns/responses" not in arrays  # the static columns are recomputed at load
    back = rm.ReducedModel.load(path, problem, cache_dir=tmp_path)
    a, b = model.patched["columns"].pushes, back.patched["columns"].pushes
    assert np.abs(a - b).max() <= 2 ** -23 * np.abs(a).max(axis=0).max()  # float32 rounding
    assert back.file_version() == 6 and back.columns_recomputed
    for k in range(model.n_patches):  # nearly the same spans (the ECSW weights depend only on the span):
        V, W = model.patch_basis(k), back.patch_basis(k)  # the float32 rounding (6e-8) of a push column is
        # amplified by the inverse of its part outside the static columns' span (measured here 2.3e-5)
        assert np.linalg.norm(V - W @ (W.T @ V)) <= 1e-4
    # version 4 keeps the push columns exactly (float64)
    v4 = rm.ReducedModel.load(model.save(tmp_path / "v4.vrom", recompute_columns=False), problem)
    assert v4.file_version() == 4 and np.array_equal(v4.patched["columns"].pushes, a)
    assert np.abs(v4.basis - model.basis).max() <= 1e-12  # formed from the same float64 columns


def test_the_enriched_model_steps_as_loaded(enriched, tmp_path):
    problem, model, path, _ = enriched
    back = rm.ReducedModel.load(path, problem, cache_dir=tmp_path)
    from viscera.rom.design import vertex_normals

    c = int(model.patched["centre_nodes"][0])
    centre = problem.mesh.points[c]
    normal = vertex_normals(problem.mesh.points, problem.boundary_faces())[c]
    forces = []
    for m in (model, back):
        rt = m.runtime()
        state = rt.new_state()
        for d in (1e-3, 2e-3, 3e-3):
            out = rt.step(state, (centre + (0.006 - d) * normal).tolist(), 0.02, radius=0.006)
        forces.append(np.asarray(out["probe_force"]))
    assert np.linalg.norm(forces[0]) > 0.01  # in contact, pressed
    assert np.linalg.norm(forces[0] - forces[1]) <= 1e-4 * max(np.linalg.norm(forces[0]), 1e-12)


def test_older_versions_still_load_and_the_old_recipe_keeps_its_hash(small_patched, tmp_path):
    problem, model, path, _ = small_patched
    assert rm._read(path)[1]["version"] == 4
    v5 = model.save(tmp_path / "v5.vrom", recompute_columns=True)
    assert rm._read(v5)[1]["version"] == 5  # no push columns: version 5 as before
    back = rm.ReducedModel.load(v5, problem, cache_dir=tmp_path)
    assert back.patched["columns"].push_records == 0 and np.allclose(back.basis, model.basis, atol=1e-8)
    assert "push_columns" not in pt.PatchParameters().to_dict()
    assert pt.PatchParameters().key() != pt.PatchParameters(push_columns=ptr.ForcePushes()).key()
    assert rm.prime_columns_cache(v5, tmp_path) and not rm.prime_columns_cache(path, tmp_path)


def test_push_parameters_are_checked():
    with pytest.raises(vc.ParameterError, match="force_n"):
        ptr.ForcePushes(force_n=0.0)
    with pytest.raises(vc.ParameterError, match="record_fractions"):
        ptr.ForcePushes(record_fractions=(0.4, 0.4))
    with pytest.raises(vc.ParameterError, match="not a record"):
        ptr.ForcePushes(record_fractions=(0.3,)).record_indices(5)
    assert ptr.ForcePushes().record_indices(5) == [1, 4]


def test_push_columns_resume_from_their_checkpoint(tmp_path, monkeypatch):
    problem = OrganProblem.default_liver(-1)
    nodes = problem.surface_nodes()[:2]
    protocol = pd.ProbeProtocol()
    C = ptr.solve_push_columns(problem, nodes, PUSHES, protocol, checkpoint_dir=tmp_path, scheduler="serial",
                               progress=False)
    assert len(list(tmp_path.glob("push-columns-*.npz"))) == 1
    monkeypatch.setattr(ptr, "full_push_states", lambda *a, **k: pytest.fail("a checkpointed push was solved again"))
    again = ptr.solve_push_columns(problem, nodes[::-1], PUSHES, protocol, checkpoint_dir=tmp_path, scheduler="serial",
                                   progress=False)
    assert np.array_equal(again[:, :2], C[:, 2:]) and np.array_equal(again[:, 2:], C[:, :2])
