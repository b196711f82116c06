"""The haptic UDP protocol (v1 and v2 poses) against the server of a running loop.

Datagrams are built from the byte tables of docs/haptics-protocol.md (parsed here), so the spec,
the Rust server and the Python client (viscera.haptics) must agree.
"""

from __future__ import annotations

import pathlib
import re
import socket
import struct
import time

import numpy as np
import pytest

from realtime_model import build_runtime, probe_above_centre
from viscera.haptics import HapticClient, pack_pose, unpack_force
from viscera.haptics import protocol
from viscera.realtime import RealtimeLoop

DOC = pathlib.Path(__file__).resolve().parent.parent / "docs" / "haptics-protocol.md"
CODES = {"bytes": "4s", "u8": "B", "u16": "H", "u32": "I", "u64": "Q", "f32": "f", "f64": "d"}


def doc_table(heading: str) -> list[tuple[int, int, str, str]]:
    """(offset, size, type, field) rows of the table under ``### heading`` in the spec."""
    text = DOC.read_text()
    section = text.split(f"### {heading}", 1)[1].split("\n#", 1)[0]
    rows = re.findall(r"^\|\s*(\d+)\s*\|\s*(\d+)\s*\|\s*(\w+)\s*\|\s*(\w+)\s*\|", section, flags=re.M)
    return [(int(o), int(s), t, f) for o, s, t, f in rows]


def pack_by_doc(values: dict, *, tail: bool = False) -> bytes:
    """A pose from the spec's tables: the v1 fields, and with ``tail`` the version 2 tail."""
    table = doc_table("Pose message") + (doc_table("Pose tail (version 2)") if tail else [])
    buf = bytearray(table[-1][0] + table[-1][1])
    for offset, size, kind, field in table:
        assert struct.calcsize("<" + CODES[kind]) == size, field
        struct.pack_into("<" + CODES[kind], buf, offset, values.get(field, 0))
    return bytes(buf)


def unpack_by_doc(data: bytes) -> dict:
    table = doc_table("Force message")
    assert len(data) == table[-1][0] + table[-1][1]
    return {field: struct.unpack_from("<" + CODES[kind], data, offset)[0] for offset, _, kind, field in table}


@pytest.fixture(scope="module")
def loop():
    lp = RealtimeLoop(build_runtime(), rate_hz=1000.0, udp_bind="127.0.0.1:0", log_overruns=False)
    lp.start()
    yield lp
    lp.stop()


def test_doc_tables_are_contiguous_and_match_the_python_formats():
    pose, tail = doc_table("Pose message"), doc_table("Pose tail (version 2)")
    for name, table, size in (("pose v1", pose, protocol.POSE_SIZE), ("pose v2", pose + tail, protocol.POSE_V2_SIZE),
                              ("force", doc_table("Force message"), protocol.FORCE_SIZE)):
        ends = [o + s for o, s, _, _ in table]
        assert [o for o, _, _, _ in table[1:]] == ends[:-1], name
        assert ends[-1] == size, name
    example = pack_pose(1, [0.02, 0.02, 0.045], client_time_ns=1_000_000, radius=0.005)
    assert example == pack_by_doc({"magic": b"VHAP", "version": 1, "type": 1, "flags": 5, "seq": 1,
                                   "client_time_ns": 1_000_000, "position_x": 0.02, "position_y": 0.02,
                                   "position_z": 0.045, "orientation_w": 1.0, "radius": 0.005})
    assert example[:16].hex(" ") == "56 48 41 50 01 01 05 00 01 00 00 00 00 00 00 00"  # the doc's example
    # The capsule: version 2, flag TAIL (bit 3), the tail appended at offset 88.
    capsule = pack_pose(1, [0.02, 0.02, 0.045], client_time_ns=1_000_000, radius=0.005, tail=[0.05, 0.02, 0.045])
    assert capsule == pack_by_doc({"magic": b"VHAP", "version": 2, "type": 1, "flags": 5 | 8, "seq": 1,
                                   "client_time_ns": 1_000_000, "position_x": 0.02, "position_y": 0.02,
                                   "position_z": 0.045, "orientation_w": 1.0, "radius": 0.005,
                                   "tail_x": 0.05, "tail_y": 0.02, "tail_z": 0.045}, tail=True)
    assert capsule[4] == 2 and capsule[6:8].hex(" ") == "0d 00"  # as the doc says
    assert capsule[:88] == example[:4] + b"\x02" + example[5:6] + b"\x0d" + example[7:]
    decoded = protocol.unpack_pose(capsule)
    assert decoded["version"] == 2 and decoded["tail"] == (0.05, 0.02, 0.045)
    assert protocol.unpack_pose(example)["tail"] is None


def test_a_datagram_packed_by_the_spec_gets_a_force_by_the_spec(loop):
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(1.0)
    host, port = loop.udp_address.rsplit(":", 1)
    position = probe_above_centre(2e-3)
    try:
        for seq in range(1, 40):
            data = pack_by_doc({"magic": b"VHAP", "version": 1, "type": 1, "flags": 1, "seq": seq,
                                "client_time_ns": 42 + seq, "position_x": position[0],
                                "position_y": position[1], "position_z": position[2], "orientation_w": 1.0})
            sock.sendto(data, (host, int(port)))
            reply = unpack_by_doc(sock.recvfrom(2048)[0])
            time.sleep(0.002)
    finally:
        sock.close()
    assert (reply["magic"], reply["version"], reply["type"]) == (b"VHAP", 1, 2)
    assert reply["seq"] == 39 and reply["client_time_ns"] == 42 + 39
    assert reply["flags"] & protocol.FORCE_RUNNING and reply["flags"] & protocol.FORCE_CONTACT
    assert reply["force_z"] > 0 and reply["contacts"] > 0
    assert 0 < reply["applied_seq"] <= 39


def test_a_1khz_client_gets_a_force_for_every_datagram(loop):
    before = loop.stats()["udp"]
    with HapticClient(loop.udp_address) as client:
        # Press in over the first half second, then hold.
        result = client.run_fixed_rate(1000.0, 1.0, lambda t: probe_above_centre(min(t, 0.5) * 4e-3))
    print({k: v for k, v in result.items() if k not in ("forces", "seqs")})
    assert result["sent"] == 1000
    # The server answers every datagram it accepts (on any machine); how many replies the client
    # sees before its deadline depends on the machine's load, so that is only bounded loosely
    # (benchmarks/haptics_latency.py measures the loss).
    after = loop.stats()["udp"]
    accepted = after["accepted"] - before["accepted"]
    assert accepted > 0 and after["replied"] - before["replied"] == accepted, (before, after)
    assert after["send_errors"] == before["send_errors"]
    assert result["loss"] < 0.5, result
    assert result["duplicates"] == 0
    assert result["rtt_median_s"] > 0  # its size depends on the machine: benchmarks/haptics_latency.py
    forces = result["forces"]
    assert forces[-1][2] > 0 and np.all(np.isfinite(forces))


def test_garbage_and_out_of_order_datagrams_are_counted_and_ignored(loop):
    before = loop.stats()["udp"]
    good = pack_pose(10_000, probe_above_centre(1e-3))
    bad_version = bytearray(good)
    bad_version[4] = 3  # versions 1 and 2 are spoken
    bad_type = bytearray(good)
    bad_type[5] = 2
    nan = pack_pose(10_001, [float("nan"), 0.0, 0.0])
    bad_radius = pack_pose(10_002, probe_above_centre(1e-3), radius=-0.01)
    with HapticClient(loop.udp_address) as client:
        client.send_raw(good)
        assert client.recv_force(timeout=1.0).seq == 10_000
        for garbage in (b"", b"x" * 10, good + b"\0", b"y" * 4000, b"NOPE" + good[4:], bytes(bad_version),
                        bytes(bad_type), nan, bad_radius, good, pack_pose(9_999, probe_above_centre(1e-3))):
            client.send_raw(garbage)
        assert client.recv_force(timeout=0.3) is None, "dropped datagrams get no answer"
        client.send_raw(pack_pose(10_003, probe_above_centre(1e-3)))
        assert client.recv_force(timeout=1.0).seq == 10_003, "the server still answers"
    after = loop.stats()["udp"]
    delta = {k: after[k] - before[k] for k in after}
    assert delta["too_short"] == 2 and delta["oversized"] == 2
    assert delta["bad_magic"] == 1 and delta["bad_version"] == 1 and delta["bad_type"] == 1
    assert delta["invalid_value"] == 2 and delta["out_of_order"] == 2
    assert delta["accepted"] == delta["replied"] == 2
    assert delta["received"] == 13 and delta["dropped"] == 11
    with pytest.raises(ValueError):
        unpack_force(b"short")


def test_limits_are_enforced_counted_and_flagged_in_the_datagram():
    """A pose radius above MAX_PROBE_RADIUS is clamped (counted, POSE_LIMITED), a position far
    outside the model's box is clamped into it (counted, POSE_LIMITED), and a force above the
    loop's configured max_force is scaled to it, direction kept (counted, LIMITED)."""
    rt = build_runtime()
    max_force = 0.05  # [N], below the ~0.3 N a 6 mm probe 4 mm deep gives on the block
    lp = RealtimeLoop(rt, rate_hz=1000.0, udp_bind="127.0.0.1:0", log_overruns=False, max_force=max_force)
    lp.start()
    try:
        with HapticClient(lp.udp_address) as client:
            seq = 1
            for _ in range(300):  # press in over 0.3 s (within max_speed), then read
                client.send_raw(pack_pose(seq, probe_above_centre(min(seq / 100.0, 1.0) * 4e-3)))
                reply = client.recv_force(timeout=1.0)
                seq += 1
                time.sleep(0.001)
            assert reply is not None and reply.contacts > 0, reply
            f = np.asarray(reply.force)
            assert np.linalg.norm(f) == pytest.approx(max_force, rel=1e-5), f
            assert f[2] > 0.99 * max_force  # bounded along the force's own (upward) direction
            assert reply.flags & protocol.FORCE_LIMITED and not reply.flags & protocol.FORCE_POSE_LIMITED
            counters = lp.stats()["udp"]
            assert counters["force_clamped"] > 0 and counters["radius_clamped"] == 0, counters

            # A 1 m radius (the protocol's field admits it) is applied as MAX_PROBE_RADIUS.
            before = lp.stats()["udp"]["radius_clamped"]
            for _ in range(20):
                client.send_raw(pack_pose(seq, probe_above_centre(4e-3), radius=1.0))
                reply = client.recv_force(timeout=1.0)
                seq += 1
                time.sleep(0.001)
            assert reply is not None and reply.flags & protocol.FORCE_POSE_LIMITED, reply
            assert np.linalg.norm(reply.force) <= max_force * (1 + 1e-9)
            assert lp.stats()["udp"]["radius_clamped"] - before >= 20

            # A position 10 m away is clamped into the box grown by POSITION_MARGIN.
            before = lp.stats()["udp"]["position_clamped"]
            client.send_raw(pack_pose(seq, [10.0, 0.0, 0.0]))
            reply = client.recv_force(timeout=1.0)
            assert reply is not None and reply.flags & protocol.FORCE_POSE_LIMITED, reply
            assert lp.stats()["udp"]["position_clamped"] - before == 1
    finally:
        lp.stop()


def test_runtime_rejects_out_of_range_poses_and_flags_what_it_cannot_follow():
    """The API rejects what the protocol clamps: a radius above MAX_PROBE_RADIUS (or a position far
    outside the model) is a ParameterError naming the range; a step Newton cannot finish is flagged."""
    import viscera as vc

    rt = build_runtime()
    with pytest.raises(vc.ParameterError, match=r"radius .* must lie in \(0, 0.025\]"):
        rt.step(rt.new_state(), probe_above_centre(2e-3), 1e-3, radius=protocol.MAX_PROBE_RADIUS * 1.01)
    with pytest.raises(vc.ParameterError, match="outside the model's box"):
        rt.step(rt.new_state(), [10.0, 0.0, 0.0], 1e-3)
    ok = rt.step(rt.new_state(), probe_above_centre(2e-3), 1e-3)
    assert not ok["force_limited"] and 0 < np.linalg.norm(ok["probe_force"]) < protocol.MAX_FORCE
    # Pressed 2 cm into the 3 cm block at once with a 1000 x stiffer penalty: whatever Newton
    # manages, the force is finite, bounded, pushes the probe out, and is flagged as a fallback if
    # not converged. Newton fails here, so the force is the reaction of the last converged round's
    # state, where the per-triangle penalty normals lean the force up to ~37 degrees off the face
    # normal (a known defect of the contact law near phi = 0, not asserted away).
    deep = rt.step(rt.new_state(), probe_above_centre(2e-2, radius=0.02), 1e-3, radius=0.02,
                   stiffness=1e3 * rt.default_contact_stiffness)
    f = deep["probe_force"]
    assert np.all(np.isfinite(f)) and 0 < np.linalg.norm(f) <= protocol.MAX_FORCE and f[2] > 0.5 * np.linalg.norm(f)
    # 2.5 cm at once, same penalty: with the fixed base in the contact surface the reaction pointed
    # through it, into the organ (f_z = -20 N); the base is not touchable (it cannot move), so the
    # force pushes out of the top, bounded, and is flagged whenever it is not a converged reaction.
    folded = rt.step(rt.new_state(), probe_above_centre(2.5e-2, radius=0.02), 1e-3, radius=0.02,
                     stiffness=1e3 * rt.default_contact_stiffness)
    f = np.asarray(folded["probe_force"])
    assert f[2] > 0.5 * np.linalg.norm(f) and np.linalg.norm(f) <= protocol.MAX_FORCE, folded
    assert folded["fallback"] or (folded["converged"] and not folded["tool_inside"]), folded
    assert deep["converged"] or deep["fallback"], deep
