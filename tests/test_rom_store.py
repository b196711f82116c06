"""The training problem, load-case design and snapshot store (python/viscera/rom/{problem,design,store}.py).

All on a 6 x 2 x 2-cube bar (63 nodes, both ends fixed, the paper's liver law) with forces of a few
centinewtons, so a case solves in milliseconds. The "simulated kill" tests run training in a
subprocess, SIGKILL it at a chosen point of a case's write, and check that the reopened store shows
only complete cases and that resuming gives the snapshots of an uninterrupted run.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import scipy.sparse as sps

import viscera as vc
from viscera.materials import MaterialSpec, preset
from viscera.meshing.data import MeshData
from viscera.rom.design import LoadCase, design_cases, vertex_normals
from viscera.rom.problem import OrganProblem
from viscera.rom.store import SnapshotStore, StoreBusyError, StoreError, StoreMismatchError, describe
from viscera.rom.train import solve_case, train

N_CASES, N_INC = 6, 3
MAGNITUDE_N = (0.01, 0.05)


def bar_problem(material: MaterialSpec | None = None, cells=(6, 2, 2), fix_both_ends: bool = True) -> OrganProblem:
    """A 6 cm x 2 cm x 2 cm bar, fixed at x = 0 (and x = L)."""
    length = 0.06
    mesh = vc.Mesh.box_grid(list(cells), [length, 0.02, 0.02])
    x = mesh.points[:, 0]
    fixed = np.flatnonzero((x <= 1e-12) | ((x >= length - 1e-12) & fix_both_ends))
    return OrganProblem(MeshData.from_core(mesh), material or preset("liver"), fixed)


@pytest.fixture(scope="module")
def problem() -> OrganProblem:
    return bar_problem()


@pytest.fixture(scope="module")
def cases(problem) -> list[LoadCase]:
    return design_cases(problem, N_CASES, magnitude_n=MAGNITUDE_N, seed=3)


@pytest.fixture(scope="module")
def reference(problem, cases, tmp_path_factory) -> SnapshotStore:
    """An uninterrupted serial training run."""
    store = SnapshotStore.create(tmp_path_factory.mktemp("ref") / "ref.zarr", problem, cases, n_increments=N_INC)
    summary = train(store, scheduler="serial", progress=False)
    assert summary.done == N_CASES and not summary.failed
    return store


# -- problem and design --------------------------------------------------------------------------


def test_problem_round_trips_through_dict_and_keeps_its_fingerprint(problem):
    back = OrganProblem.from_dict(json.loads(json.dumps(problem.to_dict())))
    assert back.fingerprint() == problem.fingerprint()
    assert np.array_equal(back.mesh.points, problem.mesh.points)
    surface = problem.surface_nodes()
    assert surface.size and not np.isin(surface, problem.fixed).any()
    assert np.isin(surface, problem.boundary_faces()).all()


def test_problem_without_supports_is_refused():
    mesh = MeshData.from_core(vc.Mesh.box_grid([1, 1, 1], [0.01, 0.01, 0.01]))
    with pytest.raises(vc.BoundaryConditionError, match="fixed nodes"):
        OrganProblem(mesh, preset("liver"), np.zeros(0, dtype=np.int64))


def test_design_is_reproducible_from_its_seed(problem):
    a = design_cases(problem, 8, seed=11)
    assert a == design_cases(problem, 8, seed=11)
    assert a != design_cases(problem, 8, seed=12)
    assert [c.index for c in a] == list(range(8))


def test_design_pushes_inward_within_the_cone_on_free_surface_nodes(problem):
    cases = design_cases(problem, 64, magnitude_n=(0.2, 1.0), max_angle_deg=30.0, seed=0)
    inward = -vertex_normals(problem.mesh.points, problem.boundary_faces())
    d = np.array([c.direction for c in cases])
    nodes = np.array([c.node for c in cases])
    mags = np.array([c.magnitude_n for c in cases])
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    cos = np.einsum("ij,ij->i", d, inward[nodes])
    assert cos.min() >= np.cos(np.radians(30.0)) - 1e-12
    assert np.isin(nodes, problem.surface_nodes()).all()
    assert mags.min() >= 0.2 and mags.max() <= 1.0
    # space filling: the magnitudes of a Sobol design cover each fifth of the range
    assert len(np.unique(np.floor((mags - 0.2) / 0.8 * 5))) == 5
    assert len(set(nodes.tolist())) > 20


def test_design_refuses_fixed_candidate_nodes(problem):
    with pytest.raises(vc.BoundaryConditionError, match="free surface"):
        design_cases(problem, 4, nodes=problem.fixed[:3])


# -- store contents ------------------------------------------------------------------------------


def test_store_keeps_every_increment_the_tangent_and_the_initial_stiffness(problem, cases, reference):
    model = problem.model([cases[0].load()])
    k0 = model.assemble(np.zeros((problem.mesh.n_nodes, 3)), tangent=True)
    assert abs(reference.initial_stiffness() - sps.csc_matrix((k0["data"], k0["indices"], k0["indptr"]),
                                                              shape=k0["shape"])).max() == 0.0
    data = reference.case(0)
    solved = solve_case(problem, cases[0], n_increments=N_INC)
    assert np.array_equal(data.load_factors, solved["load_factors"])
    assert np.array_equal(data.displacements, solved["displacements"])
    assert data.load_factors[-1] == 1.0 and data.n_increments >= N_INC
    assert np.all(np.diff(data.load_factors) > 0)
    kt = data.tangent(-1)
    u = data.displacements[-1].reshape(-1, 3)
    ref = model.assemble(u, tangent=True)
    assert np.array_equal(kt.data, ref["data"])
    assert data.tangent(0) is None  # tangents="final" keeps only the full-load one
    f = data.force
    assert f.shape == (3 * problem.mesh.n_nodes,) and np.isclose(np.linalg.norm(f), cases[0].magnitude_n)
    # equilibrium at the full load: free rows of the internal force balance the applied force
    r = model.assemble(u, tangent=False)["internal_force"].ravel() - f
    free = ~np.repeat(np.isin(np.arange(problem.mesh.n_nodes), problem.fixed), 3)
    assert np.abs(r[free]).max() < 1e-6 * np.abs(f).max()
    q = reference.snapshot_matrix()
    idx = reference.snapshot_index()
    assert q.shape == (3 * problem.mesh.n_nodes, idx.shape[0])
    assert idx.shape[0] == sum(reference.case(i).n_increments for i in range(N_CASES))
    assert np.array_equal(q[:, : data.n_increments], data.displacements.T)
    assert "6 complete" in describe(reference.path)


def test_write_case_is_one_chunk_per_array_and_all_tangents_on_request(problem, cases, tmp_path):
    store = SnapshotStore.create(tmp_path / "s.zarr", problem, cases, n_increments=2, tangents="all")
    train(store, scheduler="serial", progress=False)
    data = store.case(1)
    assert all(data.tangent(k) is not None for k in range(data.n_increments))
    chunks = sorted(p.relative_to(store.path / "cases" / "000001").as_posix()
                    for p in (store.path / "cases" / "000001").rglob("c/*/*"))
    assert chunks == ["displacements/c/0/0", "tangent_data/c/0/0"], chunks


def test_generic_groups_are_atomic_listed_and_replaced(problem, cases, tmp_path):
    store = SnapshotStore.create(tmp_path / "s.zarr", problem, cases)
    assert not store.has_group("creep/000012")
    store.write_group("creep/000012", {"t": np.linspace(0, 20, 5), "u": np.ones((5, 3))}, {"node": np.int64(12)})
    store.write_group("creep/000013", {"t": np.zeros(2)}, {"node": 13})
    store.write_group("validation/a", {"x": np.arange(3)}, {})
    assert store.has_group("creep/000012")
    assert store.list_groups("creep/") == ["creep/000012", "creep/000013"]
    arrays, attrs = store.read_group("creep/000012")
    assert attrs == {"node": 12} and arrays["u"].shape == (5, 3)
    store.write_group("creep/000012", {"t": np.arange(2.0)}, {"node": 12, "v": 2})
    arrays, attrs = store.read_group("creep/000012")
    assert attrs["v"] == 2 and list(arrays) == ["t"]
    with pytest.raises(StoreError, match="no complete group"):
        store.read_group("creep/999")
    with pytest.raises(ValueError, match="group name"):
        store.write_group("../evil", {}, {})


# -- refusal -------------------------------------------------------------------------------------


def _other_material() -> MaterialSpec:
    liver = preset("liver")
    coefficients = list(liver.parameters["coefficients_pa"])
    coefficients[0] *= 1.1
    return MaterialSpec("liver", liver.law, {"coefficients_pa": coefficients}, liver.g, liver.tau_s)


@pytest.mark.parametrize(
    ("other", "named"),
    [
        (lambda: bar_problem(cells=(6, 2, 3)), "mesh"),
        (lambda: bar_problem(material=_other_material()), "material"),
        (lambda: bar_problem(fix_both_ends=False), "boundary conditions"),
    ],
    ids=["mesh", "material", "fixed-nodes"],
)
def test_store_refuses_another_problem_naming_the_difference(reference, other, named):
    with pytest.raises(StoreMismatchError, match=named) as e:
        SnapshotStore.open(reference.path, other())
    assert "new store path" in str(e.value)


def test_store_accepts_the_same_problem_built_again(reference):
    assert SnapshotStore.open(reference.path, bar_problem()).completed() == list(range(N_CASES))


def test_open_or_create_refuses_another_design(problem, cases, reference):
    with pytest.raises(StoreMismatchError, match="load cases"):
        SnapshotStore.open_or_create(reference.path, problem, design_cases(problem, N_CASES, seed=4),
                                     n_increments=N_INC)
    with pytest.raises(StoreMismatchError, match="increments"):
        SnapshotStore.open_or_create(reference.path, problem, cases, n_increments=N_INC + 1)


def test_open_refuses_a_directory_that_is_no_store(tmp_path):
    with pytest.raises(StoreError, match="no snapshot store"):
        SnapshotStore.open(tmp_path)


# -- atomicity and resume ------------------------------------------------------------------------

KILLER = r"""
import os, sys, time
from pathlib import Path
import viscera.rom.store as store_mod
from viscera.rom.store import SnapshotStore
from viscera.rom.train import train

path, point, signal = sys.argv[1], sys.argv[2], Path(sys.argv[3])
calls = {"n": 0}

def hang():
    calls["n"] += 1
    if calls["n"] == 3:          # the third case: two are complete by now
        signal.write_text("now")
        time.sleep(120)          # killed here by the test

if point == "before-move":       # arrays written into tmp/, not yet moved into cases/
    fsync_tree = store_mod._fsync_tree
    def patched(d):
        fsync_tree(d)
        hang()
    store_mod._fsync_tree = patched
else:                            # moved into cases/, completion marker not yet written
    fsync_dir = store_mod._fsync_dir
    def patched(d):
        fsync_dir(d)
        if Path(d).name == "cases":
            hang()
    store_mod._fsync_dir = patched

train(SnapshotStore.open(path), scheduler="serial", progress=False)
"""


@pytest.mark.parametrize("point", ["before-move", "before-marker"])
def test_training_killed_mid_write_resumes_to_the_uninterrupted_result(problem, cases, reference, tmp_path, point):
    path = tmp_path / "s.zarr"
    store = SnapshotStore.create(path, problem, cases, n_increments=N_INC)
    script, signal = tmp_path / "killer.py", tmp_path / "signal"
    script.write_text(KILLER)
    proc = subprocess.Popen([sys.executable, str(script), str(path), point, str(signal)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 600  # only a hang guard: a loaded machine may take minutes
        while not signal.exists():
            if proc.poll() is not None:
                pytest.fail(f"the training subprocess ended early: {proc.communicate()[1].decode()[-2000:]}")
            assert time.monotonic() < deadline, "the training subprocess never reached the kill point"
            time.sleep(0.02)
        proc.kill()  # SIGKILL: no clean-up of any kind
    finally:
        proc.kill()
        proc.communicate()
    assert proc.returncode == -9

    # The leftover is on disk, but a reader sees only the two complete cases.
    if point == "before-move":
        assert len([p for p in (path / "tmp").iterdir() if p.is_dir()]) == 1
    else:
        assert json.loads((path / "cases" / "000002" / "zarr.json").read_text())["attributes"]["status"] == "writing"
    reader = SnapshotStore.open(path, clean=False)
    assert reader.completed() == [0, 1]
    assert reader.pending() == [2, 3, 4, 5]
    with pytest.raises(StoreError, match="not complete"):
        reader.case(2)
    assert reader.snapshot_matrix().shape[1] == sum(reference.case(i).n_increments for i in (0, 1))

    reopened = SnapshotStore.open(path, problem)  # removes the leftovers
    assert not [p for p in (path / "tmp").iterdir() if p.is_dir()]
    assert not (path / "cases" / "000002").exists()
    summary = train(reopened, scheduler="serial", progress=False)
    assert (summary.done, summary.skipped) == (4, 2)
    assert reopened.completed() == list(range(N_CASES))
    assert np.array_equal(reopened.snapshot_matrix(), reference.snapshot_matrix())


def test_a_second_training_run_on_a_locked_store_is_refused(reference):
    with reference.lock():
        with pytest.raises(StoreBusyError, match="another training run"):
            train(SnapshotStore.open(reference.path), scheduler="serial", progress=False)
    # unlocked again: nothing to do
    assert train(reference, scheduler="serial", progress=False).skipped == N_CASES


def test_create_refuses_an_existing_path_and_builds_out_of_sight(problem, cases, tmp_path):
    path = tmp_path / "s.zarr"
    SnapshotStore.create(path, problem, cases)
    with pytest.raises(StoreError, match="already exists"):
        SnapshotStore.create(path, problem, cases)
    assert sorted(os.listdir(tmp_path)) == ["s.zarr"]  # no half-built sibling left
