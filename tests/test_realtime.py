"""The reduced runtime and the real-time loop on a small reduced block (tests/realtime_model.py).

Rates are asserted with generous tolerances because the test machine is shared; exact figures are
in benchmarks/realtime_rate.py.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

import viscera as vc
from realtime_model import build_runtime, probe_above_centre
from viscera.realtime import RealtimeLoop, ReducedRuntime


@pytest.fixture(scope="module")
def runtime() -> ReducedRuntime:
    return build_runtime()


def test_probe_pushed_deeper_gives_a_larger_opposing_force(runtime):
    forces = []
    for depth in (0.5e-3, 1e-3, 2e-3, 4e-3):
        state = runtime.new_state()
        out = runtime.step(state, probe_above_centre(depth), 1e-3)
        assert out["converged"] and out["contacts"] >= 1
        forces.append(out["probe_force"])
    fz = [f[2] for f in forces]
    assert all(f > 0 for f in fz), "pushed down (-z), the reaction points up"
    assert np.all(np.diff(fz) > 0), fz
    # Mostly normal to the surface.
    assert all(np.hypot(f[0], f[1]) < 0.1 * f[2] for f in forces)


def test_probe_away_from_the_surface_gives_no_force(runtime):
    state = runtime.new_state()
    out = runtime.step(state, probe_above_centre(-1e-3), 1e-3)
    assert out["contacts"] == 0 and np.all(out["probe_force"] == 0)


def test_held_probe_creeps_in_and_the_force_relaxes(runtime):
    state = runtime.new_state()
    p = probe_above_centre(2e-3, radius=0.012)
    first = runtime.step(state, p, 1e-3, radius=0.012)["probe_force"][2]
    for _ in range(1500):
        last = runtime.step(state, p, 2e-3, radius=0.012)["probe_force"][2]
    assert 0 < last < 0.85 * first


def test_bad_arrays_raise_named_errors(runtime):
    x = runtime.reference_surface
    with pytest.raises(vc.ReducedModelError, match="not positive definite"):
        ReducedRuntime(np.zeros((3, 1)), -np.ones((1, 1)), np.zeros((1, 3)), np.array([0]), np.zeros((0, 3), np.int64),
                       np.zeros((1, 0, 2)), np.zeros(0, np.int64))
    with pytest.raises(ValueError, match=r"k_r must have shape \(r, r\)"):
        ReducedRuntime(np.zeros((3, 1)), np.ones((2, 2)), np.zeros((1, 3)), np.array([0]), np.zeros((0, 3), np.int64),
                       np.zeros((1, 0, 2)), np.zeros(0, np.int64))
    with pytest.raises(vc.ParameterError, match="probe radius"):
        runtime.step(runtime.new_state(), x[0], 1e-3, radius=-1.0)
    with pytest.raises(vc.ParameterError, match="rate_hz"):
        RealtimeLoop(runtime, rate_hz=-1.0)  # 0 is valid: free-running
    with pytest.raises(vc.ParameterError):
        RealtimeLoop(runtime, udp_bind="not an address")


def test_loop_at_1khz_publishes_the_probe_force(runtime):
    with RealtimeLoop(runtime, rate_hz=1000.0, log_overruns=False) as loop:
        loop.set_probe(probe_above_centre(1e-3))
        time.sleep(0.3)
        shallow = loop.snapshot()["probe_force"][2]
        loop.set_probe(probe_above_centre(3e-3))
        time.sleep(1.2)
        snap = loop.snapshot()
        stats = loop.stats()
    assert not loop.running
    print(stats)
    # The achieved rate depends on the machine and its load: benchmarks/realtime_rate.py measures it.
    assert stats["steps"] > 0 and stats["target_hz"] == 1000.0, stats
    assert snap["probe_force"][2] > shallow > 0.0
    assert snap["contacts"] > 0
    assert snap["surface_positions"].shape == (runtime.n_surface, 3)
    np.testing.assert_allclose(snap["surface_positions"] - snap["displacement"], runtime.reference_surface)
    # Simulated time follows the wall clock: skipped slots are covered, never silently dropped.
    assert snap["time"] >= snap["seq"] * 1e-3 - 1e-9


def test_stop_start_reset_and_probe_removal(runtime):
    loop = RealtimeLoop(runtime, log_overruns=False)
    loop.set_probe(probe_above_centre(2e-3))
    loop.start()
    time.sleep(0.1)
    loop.stop()
    t = loop.snapshot()["time"]
    assert t > 0.05
    loop.start()
    loop.set_probe(None)
    time.sleep(0.1)
    loop.stop()
    snap = loop.snapshot()
    assert snap["time"] > t and snap["contacts"] == 0 and snap["probe"] is None
    loop.reset()
    snap = loop.snapshot()
    assert snap["seq"] == 0 and snap["time"] == 0.0 and np.all(snap["displacement"] == 0)
    assert loop.stats()["steps"] == 0
