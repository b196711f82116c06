"""The reduced model (python/viscera/rom/stiffness.py, creep.py, levels.py, reduced_model.py,
build.py) on a small clamped liver block solved with the full engine.

The block is 6 cm x 2 cm x 2 cm (6 x 2 x 2 cubes, 63 nodes), fixed at both ends like the paper's
liver, pushed on its top face. Training uses the real training code (``train.solve_case``).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sps

import viscera as vc
from viscera.materials import preset
from viscera.meshing.data import MeshData
from viscera.rom.creep import CreepTable, creep_model_ratio, fit_creep_prony, record_creep, sample_creep_nodes
from viscera.rom.design import LoadCase, design_cases
from viscera.rom.levels import record_levels
from viscera.rom.pod import method_of_snapshots
from viscera.rom.problem import OrganProblem
from viscera.rom.reduced_model import (
    ReducedModel,
    ReducedModelFileError,
    ReducedModelMismatchError,
    describe,
)
from viscera.rom.stiffness import reduce, reduced_solve, select_stiffness
from viscera.rom.train import SERIAL, solve_case

LENGTH = 0.06


def _csc(a: dict) -> sps.csc_matrix:
    return sps.csc_matrix((a["data"], a["indices"], a["indptr"]), shape=a.get("shape"))


def _block(cells=(6, 2, 2)) -> OrganProblem:
    mesh = vc.Mesh.box_grid(list(cells), [LENGTH, 0.02, 0.02])
    x = mesh.points
    fixed = np.flatnonzero(np.isclose(x[:, 0], 0.0) | np.isclose(x[:, 0], LENGTH))
    return OrganProblem(MeshData.from_core(mesh), preset("liver"), fixed)


@pytest.fixture(scope="module")
def problem() -> OrganProblem:
    return _block()


@pytest.fixture(scope="module")
def top(problem) -> np.ndarray:
    """Three free nodes on the top face, along the block."""
    x = problem.mesh.points
    on_top = [a for a in problem.surface_nodes() if np.isclose(x[a, 2], 0.02) and np.isclose(x[a, 1], 0.01)]
    return np.array(on_top[1:4] if len(on_top) > 3 else on_top)


@pytest.fixture(scope="module")
def training(problem, top):
    """Ten cases on the three top nodes, 0.02-0.1 N, within 45 degrees of the inward normal:
    seven for training, three for validation."""
    cases = design_cases(problem, 10, magnitude_n=(0.02, 0.1), nodes=top, seed=1)
    return cases, [solve_case(problem, c) for c in cases]


@pytest.fixture(scope="module")
def reduction(problem, training, top):
    """Eight modes from the seven training cases plus a push along the inward normal at each top
    node (the direction of the creep and load-level records)."""
    from viscera.rom.creep import inward_normals

    cases, sols = training
    normal = [LoadCase(100 + j, int(a), tuple(d), 0.05) for j, (a, d) in enumerate(zip(top, inward_normals(problem, top)))]
    extra = [solve_case(problem, c) for c in normal]
    Q = np.concatenate([s["displacements"] for s in sols[:7] + extra]).T
    pod = method_of_snapshots(Q)
    return pod, pod.modes(8)


@pytest.fixture(scope="module")
def k0(problem) -> sps.csc_matrix:
    model = problem.model()
    a = model.assemble(np.zeros((model.n_nodes, 3)), tangent=True)
    return _csc(a)


def _free(problem) -> np.ndarray:
    return ~problem.model().constrained.ravel()


# -- stiffness selection ---------------------------------------------------------------------


def test_reduce_is_the_galerkin_projection(problem, reduction, k0):
    _, B = reduction
    k_r = reduce(k0, B)
    np.testing.assert_allclose(k_r, B.T @ (k0.toarray() @ B), rtol=1e-12, atol=1e-12 * np.abs(k_r).max())
    np.testing.assert_array_equal(k_r, k_r.T)
    assert np.all(np.linalg.eigvalsh(k_r) > 0)
    with pytest.raises(ValueError, match="must be \\(3n, 3n\\)"):
        reduce(k0, B[:-3])


def test_tangent_at_the_validation_level_beats_a_bad_stiffness(problem, training, reduction, k0):
    cases, sols = training
    _, B = reduction
    n = problem.mesh.n_nodes
    validation = [(c.force_vector(n), s["displacements"][-1]) for c, s in zip(cases[7:], sols[7:])]
    # The tangent at the validation solution itself, and a deliberately stiff one: the tangent
    # under five times the largest validation load.
    u_val = sols[7]["displacements"][-1].reshape(n, 3)
    strong = LoadCase(99, cases[7].node, cases[7].direction, 5 * max(c.magnitude_n for c in cases[7:]))
    u_strong = solve_case(problem, strong, n_increments=10)["displacements"][-1].reshape(n, 3)
    model = problem.model()
    candidates = {
        "initial": k0,
        "tangent/validation": _csc(model.assemble(u_val, tangent=True) | {"shape": k0.shape}),
        "tangent/5x load": _csc(model.assemble(u_strong, tangent=True) | {"shape": k0.shape}),
    }
    sel = select_stiffness(B, candidates, validation, _free(problem))
    assert [r["name"] for r in sel.table] != [] and {r["name"] for r in sel.table} == set(candidates)
    assert sel.best == sel.table[0]["name"]
    good, bad = sel.row("tangent/validation"), sel.row("tangent/5x load")
    assert good["l2_error_pct"] < bad["l2_error_pct"]
    assert sel.best != "tangent/5x load"
    # The table's numbers are the definition: mean of ||B xi - u|| / ||u|| with K_r xi = B^T f.
    Bf = B * _free(problem)[:, None]
    k_r = reduce(candidates["initial"], Bf)
    per_case = [100 * np.linalg.norm(reduced_solve(k_r, Bf, f) - u) / np.linalg.norm(u) for f, u in validation]
    np.testing.assert_allclose(sel.row("initial")["per_case_pct"], per_case, rtol=1e-10)
    np.testing.assert_allclose(sel.row("initial")["l2_error_pct"], np.mean(per_case), rtol=1e-10)
    assert "<- selected" in sel.format()
    # This block hardens strongly under the node (the polynomial's C20..C50), so here the
    # initial stiffness is the best of the three; its error is that of 8 modes for 3 nodes x 3
    # directions (projection error alone: 5-13 %).
    assert sel.row("initial")["l2_error_pct"] < 25.0


def test_selection_refuses_empty_inputs(problem, reduction, k0):
    _, B = reduction
    with pytest.raises(ValueError, match="no stiffness candidates"):
        select_stiffness(B, {}, [(np.zeros(B.shape[0]), np.ones(B.shape[0]))], _free(problem))
    with pytest.raises(ValueError, match="no validation cases"):
        select_stiffness(B, {"initial": k0}, [], _free(problem))


# -- creep -----------------------------------------------------------------------------------

DURATION_S, DT_S, CREEP_FORCE_N = 20.0, 0.5, 0.05


@pytest.fixture(scope="module")
def creep(problem, top) -> CreepTable:
    return record_creep(problem, [int(top[1])], duration_s=DURATION_S, dt_s=DT_S, force_n=CREEP_FORCE_N,
                        roi_radius_m=0.011, scheduler=SERIAL, progress=False)


def test_creep_table_records_the_loaded_node_and_its_neighbours(problem, top, creep):
    node = int(top[1])
    assert creep.nodes.tolist() == [node]
    np.testing.assert_allclose(creep.times_s, np.arange(0, DURATION_S + 1e-9, DT_S), atol=1e-12)
    r = creep.ratio[0]
    assert r[0] == 1.0 and np.all(np.diff(r) > 0)
    # Creep grows towards (at most) the long-term limit 1 / g_inf of the material.
    assert 1.5 < r[-1] < 1 / vc.Prony.liver().g_inf
    ids, rn = creep.neighbours[node]
    assert ids.size > 0 and node not in ids.tolist() and rn.shape == (ids.size, r.size)
    d = np.linalg.norm(problem.mesh.points[ids] - problem.mesh.points[node], axis=1)
    assert d.max() <= 0.011
    np.testing.assert_allclose(rn[:, 0], 1.0)
    # The force pushes inward: the top node moves down.
    assert creep.directions[0][2] < -0.5 and creep.displacement_m[0, 0, 2] < 0


def test_prony_fit_reproduces_the_creep_curve(creep):
    fitted = creep_model_ratio(creep.prony[0], creep.times_s)
    assert np.abs(fitted / creep.ratio[0] - 1).max() < 0.01
    assert np.all(creep.prony[0, :, 0] >= 0) and np.all(np.diff(creep.prony[0, :, 1]) >= 0)
    # A known two-term curve is recovered.
    t = np.linspace(0, 20, 81)
    truth = np.array([[0.4, 0.8], [0.9, 7.0]])
    np.testing.assert_allclose(fit_creep_prony(t, creep_model_ratio(truth, t), 2), truth, rtol=1e-5)


def test_ratio_lookup_nearest_and_interpolated(problem, creep, top):
    node = int(top[1])
    np.testing.assert_allclose(creep.ratio_at(node, creep.times_s), creep.ratio[0])
    assert creep.ratio_at(node, -1.0) == 0.0
    assert creep.ratio_at(node, 100.0) == pytest.approx(creep.ratio[0, -1])
    other = int(top[0])
    with pytest.raises(ValueError, match="pass the mesh points"):
        creep.ratio_at(other, 1.0)
    assert creep.ratio_at(other, 3.0, problem.mesh.points) == creep.ratio_at(node, 3.0)
    # Inverse-distance weights of two recorded nodes lie between their curves.
    two = CreepTable(
        nodes=np.array([node, other]), times_s=creep.times_s, ratio=np.stack([creep.ratio[0], 1 + 0.5 * (creep.ratio[0] - 1)]),
        neighbours={}, force_n=creep.force_n, directions=np.repeat(creep.directions, 2, 0),
        prony=np.repeat(creep.prony, 2, 0), positions=problem.mesh.points[[node, other]],
        displacement_m=np.repeat(creep.displacement_m, 2, 0),
    )
    mid = int(top[2])
    r = two.ratio_at(mid, 10.0, problem.mesh.points, neighbours=2)
    assert two.ratio_at(other, 10.0) < r < two.ratio_at(node, 10.0)


def test_sampled_creep_nodes_are_spread_over_the_free_surface(problem):
    nodes = sample_creep_nodes(problem, 5, seed=3)
    assert len(set(nodes.tolist())) == 5 and set(nodes.tolist()) <= set(problem.surface_nodes().tolist())
    np.testing.assert_array_equal(nodes, sample_creep_nodes(problem, 5, seed=3))
    x = problem.mesh.points[nodes]
    gaps = np.linalg.norm(x[:, None] - x[None], axis=2) + np.eye(5)
    assert gaps.min() > 0.01  # farther apart than neighbouring grid nodes (1 cm)
    with pytest.raises(ValueError, match="not free surface nodes"):
        record_creep(problem, [int(problem.fixed[0])], scheduler=SERIAL, progress=False)


@pytest.fixture(scope="module")
def model(problem, reduction, creep, k0) -> ReducedModel:
    pod, B = reduction
    Bf = B * _free(problem)[:, None]
    return ReducedModel.create(problem, Bf, reduce(k0, Bf), stiffness_name="initial", eigenvalues=pod.eigenvalues,
                               creep=creep, provenance={"cases": 7})


@pytest.mark.parametrize("t0", [0.0, 2.0])
def test_creep_replay_matches_the_full_model(problem, top, creep, model, t0):
    """Another force (0.8 x the recording force) held from t0 on the full viscoelastic model,
    against the reduced model scaled by the recorded creep ratio.

    A step in mid-run (t0 = 2 s) is smeared over the solver's step before it (Simo's recursion
    takes the elastic stress as linear across a step: at t0 the full model is already 20 %
    past the elastic response with dt = 0.5 s), so the discrete full model is loaded, on
    average, at t0 - dt/2; that is the onset given to the reduced model, and the curves are
    compared from t0 + 1 s on. (A step at t = 0 is applied in ramp increments: exact.)
    """
    node = int(top[1])
    force = 0.8 * CREEP_FORCE_N * creep.directions[0]
    load = vc.Load.nodal_force([node], force.tolist(), time=vc.TimeFunction.step(t0))
    full = problem.model([load], viscoelastic=True)
    rec = vc.Solver().quasi_static(full, full.new_state(), t0 + 12.0, DT_S, record_nodes=[node])
    times, u_full = rec["time"], rec["displacement"][:, 0]
    onset = t0 - DT_S / 2 if t0 > 0 else 0.0
    after = times >= t0 + (1.0 if t0 > 0 else 0.0)
    if t0 == 0.0:
        after[: int(np.flatnonzero(times == 0.0)[-1])] = False  # the ramp at t = 0: keep u(0+)
    # The instantaneous response is the elastic one (G(0) = 1).
    elastic = problem.model([vc.Load.nodal_force([node], force.tolist())])
    state = elastic.new_state()
    vc.Solver().static(elastic, state, n_steps=4)
    u0_full = np.linalg.norm(state.displacement[node])
    u0_red = np.linalg.norm(model.solve_nodal(node, force)[node])
    reduction_error = abs(u0_red / u0_full - 1)
    assert reduction_error < 0.15  # 8 modes and the initial K on a hardening material: ~11 %

    u_red = np.stack([model.solve_nodal(node, force, t=t, t0=onset)[node] for t in times[after]])
    mag_full, mag_red = np.linalg.norm(u_full[after], axis=1), np.linalg.norm(u_red, axis=1)
    assert mag_full[-1] / u0_full > 2.0  # it did creep
    np.testing.assert_allclose(mag_red / u0_red, mag_full / u0_full, rtol=0.02)  # the ratio: a few %
    np.testing.assert_allclose(mag_red, mag_full, rtol=reduction_error + 0.03)
    # The reduced displacement keeps the shape B xi and only scales in time; nothing before t0.
    np.testing.assert_allclose(model.solve_nodal(node, force, t=t0 + 4.0, t0=t0),
                               creep.ratio_at(node, 4.0) * model.solve_nodal(node, force), rtol=1e-12)
    assert not model.solve_nodal(node, force, t=t0 - 0.25, t0=t0).any()


# -- load levels -----------------------------------------------------------------------------


def test_level_interpolation_beats_linear_scaling(problem, top, reduction, k0):
    """Responses at 0.1 N and 0.4 N on a stiffening material: interpolating them at 0.25 N is
    closer to the full model than scaling the reduced response linearly (Figure 7)."""
    _, B = reduction
    Bf = B * _free(problem)[:, None]
    k_r = reduce(k0, Bf)
    node = int(top[1])
    levels = record_levels(problem, [node], [0.1, 0.4], Bf, k_r, initial_stiffness=k0, scheduler=SERIAL,
                           progress=False)
    assert levels.xi.shape == (1, 2, 8) and levels.factors.shape == (1, 3)
    d = levels.directions[0]
    reduced = ReducedModel.create(problem, Bf, k_r, stiffness_name="initial", eigenvalues=np.ones(8), levels=levels)
    # At a recorded level the loaded node moves exactly as much as in the full model.
    u_at = reduced.solve_nodal(node, 0.4 * d, interpolate_levels=True)[node]
    assert np.linalg.norm(u_at) == pytest.approx(np.linalg.norm(levels.node_displacement_m[0, 1]), rel=1e-10)
    # The material stiffens: the secant factor falls with the force.
    assert levels.factors[0, 2] < levels.factors[0, 1] < levels.factors[0, 0]
    full = solve_case(problem, LoadCase(0, node, tuple(d), 0.25))["displacements"][-1][3 * node: 3 * node + 3]
    lin = reduced.solve_nodal(node, 0.25 * d)[node]
    interp = reduced.solve_nodal(node, 0.25 * d, interpolate_levels=True)[node]
    err_lin = abs(np.linalg.norm(lin) - np.linalg.norm(full))
    err_int = abs(np.linalg.norm(interp) - np.linalg.norm(full))
    assert err_int < 0.5 * err_lin


# -- the file --------------------------------------------------------------------------------


def test_file_round_trip(tmp_path, problem, model, top):
    path = model.save(tmp_path / "block.vrom")
    assert path.exists() and not (tmp_path / "block.vrom.tmp").exists()
    back = ReducedModel.load(path, problem.mesh)
    np.testing.assert_array_equal(back.basis, model.basis)
    np.testing.assert_array_equal(back.k_r, model.k_r)
    np.testing.assert_array_equal(back.creep.ratio, model.creep.ratio)
    np.testing.assert_array_equal(back.creep.prony, model.creep.prony)
    node = int(top[1])
    ids, r = back.creep.neighbours[node]
    np.testing.assert_array_equal(ids, model.creep.neighbours[node][0])
    np.testing.assert_array_equal(r, model.creep.neighbours[node][1])
    f = np.zeros((problem.mesh.n_nodes, 3))
    f[node] = [0, 0, -0.03]
    np.testing.assert_array_equal(back.solve(f, t=5.0), model.solve(f, t=5.0))
    assert back.provenance["cases"] == 7 and back.stiffness_name == "initial"
    # Fixed dofs carry zero rows; the basis is orthonormal.
    np.testing.assert_array_equal(back.basis.reshape(-1, 3, 8)[problem.fixed], 0.0)
    np.testing.assert_allclose(back.basis.T @ back.basis, np.eye(8), atol=1e-12)
    xi = back.coordinates(f)
    np.testing.assert_allclose(back.surface_displacement(xi), back.solve(f)[back.surface_nodes])
    text = describe(path)
    assert "8 modes" in text and "creep: 1 recorded nodes" in text and "initial" in text


def test_loading_with_another_mesh_is_refused(tmp_path, problem, model):
    path = model.save(tmp_path / "block.vrom")
    other = _block((6, 2, 3))
    with pytest.raises(ReducedModelMismatchError, match="built for another mesh.*63 nodes"):
        ReducedModel.load(path, other.mesh)
    with pytest.raises(ReducedModelMismatchError, match="another mesh"):
        ReducedModel.load(path, other.core_mesh())
    # Same mesh, other supports: the problem does not match either.
    loose = OrganProblem(problem.mesh, problem.material, problem.fixed[: problem.fixed.size // 2])
    with pytest.raises(ReducedModelMismatchError, match="another problem"):
        ReducedModel.load(path, loose)
    ReducedModel.load(path, problem)  # its own problem is accepted


def test_damaged_or_foreign_files_are_refused(tmp_path, model):
    path = model.save(tmp_path / "block.vrom")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    import json

    meta = json.loads(arrays["meta"].tobytes())
    meta["version"] = 99
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    with open(tmp_path / "future.vrom", "wb") as fh:
        np.savez(fh, **arrays)
    with pytest.raises(ReducedModelFileError, match="version 99"):
        ReducedModel.load(tmp_path / "future.vrom")
    meta["version"] = 1
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    arrays["points"] = arrays["points"] + 1e-3
    with open(tmp_path / "tampered.vrom", "wb") as fh:
        np.savez(fh, **arrays)
    with pytest.raises(ReducedModelFileError, match="damaged"):
        ReducedModel.load(tmp_path / "tampered.vrom")
    (tmp_path / "text.vrom").write_text("not a model")
    with pytest.raises(ReducedModelFileError, match="not a viscera reduced model"):
        ReducedModel.load(tmp_path / "text.vrom")
    with pytest.raises(ReducedModelFileError, match="does not exist"):
        ReducedModel.load(tmp_path / "missing.vrom")


def test_solve_checks_its_inputs(model):
    with pytest.raises(ValueError, match=r"forces must have shape \(63, 3\)"):
        model.solve(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="no load-level table"):
        model.solve_nodal(int(model.surface_nodes[0]), [0, 0, -0.01], interpolate_levels=True)


# -- the pipeline ----------------------------------------------------------------------------


def test_build_pipeline_resumes_and_saves(tmp_path, problem):
    from viscera.rom.build import BuildConfig, build_reduced_model
    from viscera.rom.store import SnapshotStore

    config = BuildConfig(n_cases=6, validation_cases=2, n_increments=3, n_modes=6, magnitude_n=(0.02, 0.06),
                         creep_nodes=2, creep_duration_s=4.0, creep_dt_s=0.5, creep_force_n=0.05,
                         roi_radius_m=0.011, levels_n=(0.02, 0.05), scheduler=SERIAL)
    store_path, out = tmp_path / "block.store", tmp_path / "block.vrom"
    model, results = build_reduced_model(config, store_path, out, progress=False, problem=problem)
    assert results["n_modes"] == model.n_modes == 6
    assert results["train_cases"] == list(range(6)) and results["validation_cases"] == [6, 7]
    names = [r["name"] for r in results["stiffness_table"]]
    assert "initial" in names and sum(n.startswith("tangent case") for n in names) == 6
    assert results["stiffness"] == model.stiffness_name == names[0]
    assert set(results["timings_s"]) == {"setup", "train", "pod", "stiffness", "creep", "levels", "save"}
    assert model.creep.nodes.size == 2 and model.levels.nodes.tolist() == model.creep.nodes.tolist()
    store = SnapshotStore.open(store_path, problem)
    assert len(store.list_groups("creep")) == 2 and len(store.list_groups("levels")) == 2
    # A second build reuses every stored solve and writes the same model.
    again, results2 = build_reduced_model(config, store_path, out, progress=False, problem=problem)
    assert results2["training"]["done"] == 0 and results2["training"]["skipped"] == 8
    np.testing.assert_array_equal(again.basis, model.basis)
    np.testing.assert_array_equal(again.creep.ratio, model.creep.ratio)
    back = ReducedModel.load(out, problem)
    assert back.provenance["stiffness_table"][0]["name"] == model.stiffness_name
    assert back.provenance["config"]["n_modes"] == 6


def test_runtime_gets_the_arrays_or_a_clear_error(model):
    from viscera import _core

    # One set of creep terms per surface node, from the nearest recorded node.
    terms = model.creep.terms_for(model.surface_nodes, model.points)
    assert terms.shape == (model.surface_nodes.size, model.creep.n_terms, 2)
    np.testing.assert_array_equal(terms[0], model.creep.prony[0])  # one recorded node here
    # The native runtime runs on every corner of the surface triangles (fixed ones included).
    runtime = model.runtime()
    assert isinstance(runtime, _core.ReducedRuntime)
    np.testing.assert_array_equal(runtime.surface_nodes, model.runtime_nodes())
    assert set(model.surface_nodes.tolist()) <= set(model.runtime_nodes().tolist())


# -- training region, probe loads, linear enrichment -------------------------------------------


def test_probe_patch_spreads_the_force_and_round_trips(problem, top):
    from viscera.rom.design import LoadCase, design_cases, probe_patch

    a = int(top[1])
    patch = probe_patch(problem, a, 0.015)
    nodes = [b for b, _ in patch]
    assert a in nodes and len(nodes) > 1 and abs(sum(w for _, w in patch) - 1.0) < 1e-12
    assert all(w > 0 for _, w in patch) and set(nodes) <= set(problem.surface_nodes().tolist())
    assert probe_patch(problem, a, 1e-4) == ((a, 1.0),)  # below the mesh spacing: the single node
    case = LoadCase(0, a, (0.0, 0.0, -1.0), 0.5, patch)
    f = case.force_vector(problem.mesh.n_nodes).reshape(-1, 3)
    np.testing.assert_allclose(f.sum(axis=0), [0.0, 0.0, -0.5], atol=1e-15)
    assert np.count_nonzero(np.linalg.norm(f, axis=1)) == len(nodes) == len(case.loads())
    assert LoadCase.from_dict(case.to_dict()) == case
    plain = LoadCase(1, a, (0.0, 0.0, -1.0), 0.5)
    assert "patch" not in plain.to_dict() and LoadCase.from_dict(plain.to_dict()) == plain
    with pytest.raises(vc.ParameterError, match="loads"):
        case.load()
    spread = design_cases(problem, 4, magnitude_n=(0.02, 0.06), nodes=top, probe_radius_m=0.015)
    assert all(c.patch == probe_patch(problem, c.node, 0.015) for c in spread)


def test_region_nodes_resolve_top_and_refuse_empty(problem):
    from viscera.regions import top_surface_node
    from viscera.rom.design import region_nodes

    nodes, info = region_nodes(problem, {"sphere": {"centre": "top", "radius": 8.0}})
    t = top_surface_node(problem.mesh)
    assert info["centre_node"] == t and t in nodes.tolist()
    assert np.all(np.linalg.norm(problem.mesh.points[nodes] - problem.mesh.points[t], axis=1) <= 0.008 + 1e-12)
    assert set(nodes.tolist()) <= set(problem.surface_nodes().tolist())
    whole, _ = region_nodes(problem, None)
    np.testing.assert_array_equal(whole, problem.surface_nodes())
    with pytest.raises(vc.ParameterError, match="selects no node"):
        region_nodes(problem, {"sphere": {"centre": [0.0, 0.0, -500.0], "radius": 1.0}})


def test_region_and_enrichment_beat_the_whole_surface_design(tmp_path):
    """Coarse phantom, same budget (4 + 3 cases x 2 increments, 6 modes): the default region with
    its linear enrichment has a much lower held-out error than the whole-surface design (measured
    about 15-20 % against about 80 %), and the region is recorded in the model file."""
    from viscera.regions import top_surface_node
    from viscera.rom.build import DEFAULT_REGION, BuildConfig, build_reduced_model
    from viscera.rom.design import region_nodes
    from viscera.rom.problem import OrganProblem

    liver = OrganProblem.default_liver(level=-1)
    base = dict(level=-1, n_cases=4, validation_cases=3, n_increments=2, n_modes=6, creep_nodes=0, levels_n=(),
                scheduler=SERIAL)
    whole = BuildConfig(**base, region=None, enrich_nodes=0)
    roi = BuildConfig(**base)
    assert roi.region == DEFAULT_REGION and roi.enrich_nodes > 0
    _, r_whole = build_reduced_model(whole, tmp_path / "w.zarr", tmp_path / "w.vrom", progress=False, problem=liver)
    model, r_roi = build_reduced_model(roi, tmp_path / "r.zarr", tmp_path / "r.vrom", progress=False, problem=liver)
    e_whole, e_roi = r_whole["stiffness_table"][0]["l2_error_pct"], r_roi["stiffness_table"][0]["l2_error_pct"]
    assert e_roi < 35.0 and e_whole > 50.0 and e_roi < 0.6 * e_whole, (e_roi, e_whole)
    assert r_whole["region"]["spec"] is None and r_whole["enrichment"] is None
    back = ReducedModel.load(tmp_path / "r.vrom", liver).provenance["region"]
    nodes, _ = region_nodes(liver, DEFAULT_REGION)
    assert back["spec"] == DEFAULT_REGION and back["units"] == "mm"
    assert back["nodes"] == nodes.tolist() and back["centre_node"] == top_surface_node(liver.mesh)
    assert {c["node"] for c in model.provenance["design"]} <= set(back["nodes"])
