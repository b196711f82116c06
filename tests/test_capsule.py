"""The capsule tool tip (a segment swept by a sphere) through the Python API and the haptic
protocol: the degenerate capsule is exactly the sphere, a capsule lying on the block presses a
longer footprint, bad tails are clear errors, and a v2 pose with a tail reaches the loop while
v1 poses stay spheres."""

from __future__ import annotations

import time

import numpy as np
import pytest

import viscera as vc
from realtime_model import LX, LZ, build_runtime, probe_above_centre
from viscera.haptics import HapticClient, protocol
from viscera.realtime import RealtimeLoop

R = 0.006


@pytest.fixture(scope="module")
def rt():
    return build_runtime()


def lying(depth: float, half: float = 0.012) -> tuple[list[float], list[float]]:
    """(tip, tail) of a capsule along x over the top centre, its lowest line ``depth`` deep."""
    z = LZ + R - depth
    return [LX / 2 - half, LX / 2, z], [LX / 2 + half, LX / 2, z]


def test_degenerate_capsule_is_exactly_the_sphere_and_a_capsule_pushes_harder(rt):
    centre = probe_above_centre(2e-3)
    sphere = rt.step(rt.new_state(), centre, 1e-3)
    same = rt.step(rt.new_state(), centre, 1e-3, tail=np.array(centre))
    assert np.array_equal(sphere["probe_force"], same["probe_force"])
    assert sphere["contacts"] == same["contacts"] and sphere["penetration"] == same["penetration"]
    tip, tail = lying(2e-3)
    capsule = rt.step(rt.new_state(), tip, 1e-3, tail=tail)
    f = capsule["probe_force"]
    assert capsule["converged"] and not capsule["tool_inside"]
    # Opposes the penetration (+z, the top's outward normal), symmetric along its axis, bounded,
    # and larger than the sphere's: the 2.4 cm line presses more of the organ.
    assert f[2] > 0.95 * np.linalg.norm(f) and abs(f[0]) < 0.05 * f[2]
    assert f[2] > 1.05 * sphere["probe_force"][2]
    assert np.linalg.norm(f) <= protocol.MAX_FORCE


def test_bad_tails_are_clear_errors(rt):
    tip = probe_above_centre(1e-3)
    with pytest.raises(vc.ParameterError, match="axis length"):
        rt.step(rt.new_state(), tip, 1e-3, tail=[tip[0] + 0.2, tip[1], tip[2]])
    with pytest.raises(vc.ParameterError, match="tail"):
        rt.step(rt.new_state(), tip, 1e-3, tail=[float("nan"), 0.0, 0.0])
    with pytest.raises(ValueError, match="3 coordinates"):
        rt.step(rt.new_state(), tip, 1e-3, tail=[0.0, 0.0])
    with pytest.raises(ValueError, match="3 coordinates"):
        rt.step(rt.new_state(), tip, 1e-3, tail="abc")
    with pytest.raises(ValueError, match="without a probe position"):
        rt.step(rt.new_state(), None, 1e-3, tail=tip)
    lp = RealtimeLoop(rt, log_overruns=False)
    with pytest.raises(vc.ParameterError, match="axis length"):
        lp.set_probe(tip, tail=[tip[0], tip[1], tip[2] + 0.5])
    with pytest.raises(ValueError, match="without a probe position"):
        lp.set_probe(None, tail=tip)


def test_full_runtime_takes_the_capsule_too():
    mesh = vc.Mesh.box_grid([6, 6, 3], [LX, LX, LZ])
    x = mesh.points
    fixed = np.flatnonzero(np.abs(x[:, 2]) < 1e-12)
    model = vc.Model(mesh, vc.Material.neo_hookean_from_young_poisson(5000.0, 0.3), element="tet4",
                     fixed=fixed.tolist())
    surface = np.setdiff1d(np.unique(mesh.boundary_faces()), fixed)
    full = vc.realtime.FullRuntime(model, surface)
    centre = probe_above_centre(2e-3)
    sphere = full.step(full.new_state(), centre, 1e-3)
    same = full.step(full.new_state(), centre, 1e-3, tail=centre)
    assert np.array_equal(sphere["probe_force"], same["probe_force"])
    tip, tail = lying(2e-3)
    capsule = full.step(full.new_state(), tip, 1e-3, tail=tail)
    f = capsule["probe_force"]
    assert capsule["converged"] and f[2] > 0.95 * np.linalg.norm(f) > 0
    assert f[2] > 1.05 * sphere["probe_force"][2]


def test_a_v2_pose_with_a_tail_reaches_the_loop_and_v1_poses_stay_spheres(rt):
    lp = RealtimeLoop(rt, rate_hz=1000.0, udp_bind="127.0.0.1:0", log_overruns=False)
    lp.start()
    tip, tail = lying(2e-3)
    try:
        with HapticClient(lp.udp_address) as client:
            for _ in range(100):  # the tail grows out of the tip at 1 m/s: 24 mm in 24 ms
                client.send_pose(tip, tail=tail)
                reply = client.recv_force(timeout=1.0)
                time.sleep(0.001)
            assert reply is not None and reply.contacts > 0 and reply.force[2] > 0
            capsule = reply.force[2]
            snap = lp.snapshot()
            assert snap["probe_tail"] == pytest.approx(tail) and snap["probe"] == pytest.approx(tip)
            # A v1 pose (an old client): the sphere at the tip; the tail shrinks back into it.
            for _ in range(100):
                client.send_raw(protocol.pack_pose(client.seq + 1, tip, client_time_ns=time.perf_counter_ns()))
                client.seq += 1
                reply = client.recv_force(timeout=1.0)
                time.sleep(0.001)
            assert reply is not None and reply.force[2] > 0
            assert lp.snapshot()["probe_tail"] is None
            assert capsule > 1.05 * reply.force[2], (capsule, reply.force)
            # The API: set_probe with a tail, then without.
            lp.set_probe(tip, tail=tail)
            time.sleep(0.1)
            assert lp.snapshot()["probe_tail"] == pytest.approx(tail)
            lp.set_probe(tip)
            time.sleep(0.1)
            assert lp.snapshot()["probe_tail"] is None
    finally:
        lp.stop()
    assert lp.stats()["udp"]["length_clamped"] == 0
