"""Training through Dask and the `viscera train` command (python/viscera/rom/train.py, cli/train.py).

One Dask LocalCluster of 2 worker processes is started for the module and reached by its address,
as `--scheduler ADDRESS` would; it is started *without* RAYON_NUM_THREADS so that the worker
plugin that sets it is tested too. The problem is the 63-node bar of tests/test_rom_store.py.
"""

from __future__ import annotations

import logging
import math
import os

import numpy as np
import pytest

from viscera.rom.design import LoadCase, design_cases
from viscera.rom.store import SnapshotStore
from viscera.rom.train import Failure, map_tasks, train

from test_rom_store import MAGNITUDE_N, bar_problem

N_CASES, N_INC = 6, 3


@pytest.fixture(scope="module")
def cluster():
    """(client, scheduler address) of a 2-process local cluster, closed cleanly after the module."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                      silence_logs=logging.ERROR) as c, Client(c) as client:
        yield client, c.scheduler_address


@pytest.fixture(scope="module")
def problem():
    return bar_problem()


@pytest.fixture(scope="module")
def serial(problem, tmp_path_factory) -> SnapshotStore:
    """The reference: the same design trained serially in this process."""
    cases = design_cases(problem, N_CASES, magnitude_n=MAGNITUDE_N, seed=5)
    store = SnapshotStore.create(tmp_path_factory.mktemp("serial") / "s.zarr", problem, cases, n_increments=N_INC)
    assert train(store, scheduler="serial", progress=False).done == N_CASES
    return store


def _same_to_round_off(a: np.ndarray, b: np.ndarray) -> None:
    """Snapshots solved by single-threaded Dask workers against the serial run in this process: the
    same solves, equal up to the summation order a different thread count may give."""
    assert a.shape == b.shape
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-10 * np.abs(b).max())


def test_dask_cluster_computes_the_serial_snapshots(cluster, problem, serial, tmp_path):
    client, address = cluster
    store = SnapshotStore.create(tmp_path / "d.zarr", problem, serial.cases, n_increments=N_INC)
    summary = train(store, scheduler=address, progress=False)
    assert (summary.done, summary.failed, summary.n_workers) == (N_CASES, {}, 2)
    assert summary.scheduler == address
    np.testing.assert_allclose(store.snapshot_matrix(), serial.snapshot_matrix(), rtol=0, atol=1e-12)
    for i in range(N_CASES):
        a, b = store.case(i), serial.case(i)
        assert np.array_equal(a.load_factors, b.load_factors)
        np.testing.assert_allclose(a.tangent(-1).toarray(), b.tangent(-1).toarray(), rtol=1e-12, atol=0)
    # the workers, not the client, wrote the cases: both worker processes took part
    pids = {s["pid"] for s in summary.case_stats.values()}
    assert len(pids) == 2 and os.getpid() not in pids
    # the plugin gave each worker one engine thread
    assert set(client.run(os.getenv, "RAYON_NUM_THREADS").values()) == {"1"}


def test_unsolvable_cases_are_recorded_with_their_reason_and_excluded(cluster, problem, serial, tmp_path):
    _, address = cluster
    cases = list(serial.cases[:3])
    # 1 kN on a 2 cm bar: Newton cannot follow it even with ten cut-backs
    cases[1] = LoadCase(1, cases[1].node, cases[1].direction, 1000.0)
    store = SnapshotStore.create(tmp_path / "f.zarr", problem, cases, n_increments=N_INC)
    summary = train(store, scheduler=address, progress=False)
    assert summary.done == 2 and list(summary.failed) == [1]
    assert list(store.failed()) == [1] and "NotConvergedError" in store.failed()[1]
    assert store.completed() == [0, 2] and store.pending() == []
    _same_to_round_off(store.snapshot_matrix(), serial.snapshot_matrix([0, 2]))
    # a rerun leaves the failed case alone
    assert train(store, scheduler=address, progress=False).skipped == 3


def test_map_tasks_records_failures_without_stopping(cluster):
    _, address = cluster
    seen = []
    results, failures = map_tasks(math.sqrt, [4.0, -1.0, 9.0], scheduler=address, desc="sqrt", progress=False,
                                  on_result=lambda item, r: seen.append(item))
    assert results == [2.0, None, 3.0]
    assert list(failures) == [1] and failures[1].startswith("ValueError")
    assert sorted(seen) == [4.0, 9.0]
    results, failures = map_tasks(Failure, ["quiet"], scheduler="serial", desc="f", progress=False)
    assert results == [None] and failures == {0: "quiet"}


def test_default_local_cluster_runs_the_pending_cases(problem, serial, tmp_path):
    cases = serial.cases[:2]
    store = SnapshotStore.create(tmp_path / "l.zarr", problem, cases, n_increments=N_INC)
    store.write_case(0, *[getattr(serial.case(0), k) for k in ("load_factors", "displacements")])
    summary = train(store, n_workers=2, progress=False)
    # one case pending: the local cluster is sized to it
    assert (summary.done, summary.skipped, summary.scheduler, summary.n_workers) == (1, 1, "local", 1)
    _same_to_round_off(store.snapshot_matrix(), serial.snapshot_matrix([0, 1]))


def test_cli_trains_resumes_and_refuses_another_design(monkeypatch, problem, tmp_path, capsys):
    from viscera.cli import main
    from viscera.rom.problem import OrganProblem

    monkeypatch.setattr(OrganProblem, "default_liver", classmethod(lambda cls, level, end_fraction, material: problem))
    argv = ["train", "--cases", "3", "--increments", "2", "--magnitude-min", "0.01", "--magnitude-max", "0.03",
            "--store", str(tmp_path / "t.zarr"), "--scheduler", "serial", "--no-progress"]
    assert main(argv) == 0
    assert "3 cases solved" in capsys.readouterr().err
    store = SnapshotStore.open(tmp_path / "t.zarr", problem)
    assert store.completed() == [0, 1, 2] and store.meta["seed"] == 0
    assert main(argv) == 0
    assert "0 cases solved" in capsys.readouterr().err
    assert main([*argv, "--seed", "1"]) == 2
    err = capsys.readouterr().err
    assert "another training design" in err and "hint: pass a new --store path" in err
    assert main([*argv, "--magnitude-min", "0"]) == 2
