"""The error check beside the real-time loop, end to end over UDP on 127.0.0.1 (the small
reduced block of tests/realtime_model.py, elastic): a 4 mm press at x = 15 mm, outside the
training forces (top nodes within 11 mm of the centre), sets MODEL_UNCERTAIN in the datagram once the
companion thread has checked it; lifting the probe clears it; the loop never misses a slot for
it (counts, not times). Also the snapshot fields and bad arguments."""

from __future__ import annotations

import time

import numpy as np
import pytest

from realtime_model import LX, LZ, build_model_and_runtime
from viscera._core import ErrorCheck
from viscera.haptics import HapticClient
from viscera.haptics import protocol
from viscera.realtime import RealtimeLoop

RADIUS = 0.006
#: a press outside the training patch: x = LX / 4 = 15 mm, 4 mm below the top face (deeper or
#: nearer the edge, the reduced block's contact does not settle: its state alternates)
DEEP = np.array([LX / 4, LX / 2, LZ + RADIUS - 0.004])


@pytest.fixture(scope="module")
def block():
    model, runtime = build_model_and_runtime(creep=False)
    return model, runtime, ErrorCheck(model, runtime.surface_nodes)


def offline_estimate(runtime, check, probe) -> float:
    """The check of the reduced block's equilibrium under ``probe``, ramped from touching."""
    st = runtime.new_state()
    for i in range(1, 201):
        p = np.array(probe, dtype=float)
        p[2] += 0.02 * (1.0 - min(i, 100) / 100.0)
        runtime.step(st, p, 1e-3, radius=RADIUS)
    u = runtime.displacement(st)
    return check.estimate(u, probe, radius=RADIUS, stiffness=runtime.default_contact_stiffness)["relative"]


def exchange_until(client: HapticClient, position, done, guard_s: float = 120.0):
    """Sends poses every 2 ms until ``done(reply)``; returns that reply (a hang guard only)."""
    t0 = time.monotonic()
    while True:
        client.send_pose(None if position is None else list(position))
        f = client.recv_force(timeout=2.0)
        if f is not None and done(f):
            return f
        assert time.monotonic() - t0 < guard_s, f"condition never met; last reply {f}"
        time.sleep(0.002)


def test_model_uncertain_reaches_the_datagram_and_clears_on_lift(block):
    model, runtime, check = block
    offline = offline_estimate(runtime, check, DEEP)
    assert offline > 0.05, offline
    threshold = 0.5 * offline
    loop = RealtimeLoop(runtime, rate_hz=100, udp_bind="127.0.0.1:0", log_overruns=False,
                        error_check=check, error_threshold=threshold, error_check_rate_hz=50)
    assert loop.error_indicator == "newton_check"
    with loop, HapticClient(loop.udp_address) as client:
        exchange_until(client, None, lambda f: loop.stats()["error_checks"] > 0)
        skipped0 = loop.stats()["skipped_slots"]
        above = DEEP.copy()
        above[2] = LZ + RADIUS + 1e-3
        exchange_until(client, above, lambda f: f.flags & protocol.FORCE_PROBE_ACTIVE)
        f = exchange_until(client, DEEP, lambda f: f.flags & protocol.FORCE_CONTACT
                           and f.flags & protocol.FORCE_MODEL_UNCERTAIN and not f.flags & protocol.FORCE_UNCHECKED)
        assert np.asarray(f.force)[2] > 0.0
        snap = loop.snapshot()
        c = snap["error_check"]
        assert snap["error_flag"] and snap["error_indicator"] == "newton_check"
        assert c["contact"] and c["over"] and not c["pending"] and c["threshold"] == pytest.approx(threshold)
        assert c["estimate"] > threshold and c["age_s"] >= 0.0 and c["state_seq"] <= snap["seq"]
        assert snap["xi"].shape == (runtime.n_modes,) and np.any(snap["xi"] != 0.0)
        f = exchange_until(client, None, lambda f: not f.flags & protocol.FORCE_MODEL_UNCERTAIN)
        assert not f.flags & protocol.FORCE_CONTACT
        stats = loop.stats()
    assert loop.snapshot()["error_check"]["contact"] is False
    # the companion never made the loop wait: no slot skipped while it checked (10 ms period)
    assert stats["skipped_slots"] == skipped0, stats
    assert stats["error_checks"] >= 2 and stats["steps"] > stats["error_checks"], stats


def test_without_a_check_the_snapshot_says_which_indicator(block):
    _, runtime, check = block
    loop = RealtimeLoop(runtime, rate_hz=200, log_overruns=False)
    assert loop.error_indicator == "none"
    snap = loop.snapshot()
    assert snap["error_check"] is None and snap["error_estimate"] is None
    assert snap["force_source"] == "model" and snap["haptic_force"].shape == (3,)


@pytest.mark.parametrize("kwargs, words", [
    ({"error_threshold": -1.0}, "error_threshold"),
    ({"error_check_rate_hz": 0.0}, "error_check_rate_hz"),
    ({"error_check_rate_hz": 1e6}, "error_check_rate_hz"),
])
def test_bad_check_settings_are_errors_naming_them(block, kwargs, words):
    _, runtime, check = block
    with pytest.raises(ValueError, match=words):
        RealtimeLoop(runtime, error_check=check, **kwargs)


def test_a_check_of_another_model_is_refused(block):
    import viscera as vc

    _, runtime, _ = block
    mesh = vc.Mesh.box_grid([2, 2, 2], [0.02, 0.02, 0.02])
    fixed = np.flatnonzero(np.abs(mesh.points[:, 2]) < 1e-12)
    other = vc.Model(mesh, vc.Material.neo_hookean_from_young_poisson(5000.0, 0.3), element="tet4",
                     fixed=fixed.tolist())
    wrong = ErrorCheck(other, np.unique(mesh.boundary_faces()))
    with pytest.raises(ValueError, match="nodes"):
        RealtimeLoop(runtime, error_check=wrong)


def test_the_full_model_loop_takes_the_reduced_model_beside_it(block):
    """``fallback=``: a reduced runtime of the same surface beside a full model's loop; the
    snapshot says where a device's force comes from. (The Rust test
    realtime::full_model_busy_sends_the_reduced_force_or_holds counts the datagrams.)"""
    from viscera.realtime import FullRuntime

    model, runtime, _ = block
    full = FullRuntime(model, runtime.surface_nodes)
    loop = RealtimeLoop(full, fallback=runtime, log_overruns=False)
    assert loop.has_fallback and loop.kind == "full"
    with loop:
        loop.set_probe([LX / 2, LX / 2, LZ + RADIUS - 0.002])
        t0 = time.monotonic()
        while loop.snapshot()["contacts"] == 0:
            assert time.monotonic() - t0 < 120.0
            time.sleep(0.01)
        snap = loop.snapshot()
        assert snap["force_source"] in ("model", "reduced", "held") and snap["haptic_force"].shape == (3,)
    with pytest.raises(ValueError, match="full model"):
        RealtimeLoop(runtime, fallback=runtime)
    with pytest.raises(ValueError, match="rate_hz"):
        RealtimeLoop(full, fallback=runtime, fallback_rate_hz=0.0)
