"""Haptic UDP protocol v2: pack and unpack datagrams exactly as docs/haptics-protocol.md specifies.

All fields are little-endian; both messages start with the same 16-byte header. Offsets in bytes:

Pose (client -> server), 88 bytes in v1 (a sphere), 112 bytes in v2 (the v1 fields and a
capsule tail)::

    0  4s  magic b"VHAP"        16 Q   client_time_ns
    4  B   version = 1 or 2     24 3d  position [m] (a capsule's tip)
    5  B   type = 1 (pose)      48 4d  orientation quaternion (w, x, y, z)
    6  H   flags                80 d   radius [m]
    8  I   sequence             88 3d  tail [m] (v2 only; valid with flag TAIL)
    12 I   reserved (0)

:func:`pack_pose` writes a v1 datagram unless a tail is given, so a client that never sends a
tail also talks to servers that only speak v1. The server answers each pose with a force
datagram of the pose's version (the same 80 bytes in v1 and v2).

Force (server -> client), 80 bytes::

    0  4s  magic b"VHAP"        24 Q   server_time_ns
    4  B   version = 1          32 3d  force [N] (scaled by the loop's force scale)
    5  B   type = 2 (force)     56 I   contacts
    6  H   flags                60 I   deadline_misses
    8  I   sequence (echo)      64 d   sim_time [s]
    12 I   applied_seq          72 f   loop_rate_hz
    16 Q   client_time_ns (echo) 76 I  loop_step
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Sequence

MAGIC = b"VHAP"
#: Newest protocol version spoken (the server also answers version 1 poses, in version 1).
VERSION = 2
TYPE_POSE = 1
TYPE_FORCE = 2

POSE_FORMAT = "<4sBBHII Q 3d 4d d"
POSE_V2_FORMAT = POSE_FORMAT + " 3d"
FORCE_FORMAT = "<4sBBHII QQ 3d II d f I"
POSE_SIZE = struct.calcsize(POSE_FORMAT)
POSE_V2_SIZE = struct.calcsize(POSE_V2_FORMAT)
FORCE_SIZE = struct.calcsize(FORCE_FORMAT)
assert POSE_SIZE == 88 and POSE_V2_SIZE == 112 and FORCE_SIZE == 80

#: Pose flag: the probe is present (clear: remove it from the organ).
POSE_ACTIVE = 1 << 0
#: Pose flag: the orientation quaternion is valid.
POSE_ORIENTATION = 1 << 1
#: Pose flag: the radius field is valid and replaces the loop's probe radius.
POSE_RADIUS = 1 << 2
#: Pose flag (v2 only): the tail field is valid; the tool is the capsule position-tail.
POSE_TAIL = 1 << 3

#: Force flag: at least one surface node touches the probe.
FORCE_CONTACT = 1 << 0
#: Force flag: the loop thread is running (clear: the force is stale).
FORCE_RUNNING = 1 << 1
#: Force flag: the loop missed a deadline within the last second.
FORCE_OVERRUN = 1 << 2
#: Force flag: the probe was present in the step that produced the force.
FORCE_PROBE_ACTIVE = 1 << 3
#: Force flag: that step's Newton iteration stopped at its limit.
FORCE_NOT_CONVERGED = 1 << 4
#: Force flag: the force reached the loop's maximum force and was scaled down to it.
FORCE_LIMITED = 1 << 5
#: Force flag: the model could not follow the tool (tool centre inside the deformed surface, or
#: Newton failed): the force is the bounded, continuous fallback.
FORCE_FALLBACK = 1 << 6
#: Force flag: the applied pose differs from the one sent (radius/position clamped, speed limited).
FORCE_POSE_LIMITED = 1 << 7
#: Force flag: the last valid force, held (no step finished within the last 2 ms).
FORCE_HELD = 1 << 8
#: Force flag: the model's online error indicator flagged the step (estimated error above the
#: model's threshold, e.g. a contact outside the trained region, or the step failed).
FORCE_MODEL_UNCERTAIN = 1 << 9
#: Force flag: the probe is in contact and the loop's asynchronous error check has not yet
#: finished a check of this contact (MODEL_UNCERTAIN cannot be trusted to be clear yet).
FORCE_UNCHECKED = 1 << 10
#: Force flag: the reduced model's force, stepped beside the full model at the haptic rate and
#: corrected toward the full model's last force (continuous); with FORCE_FALLBACK while the full
#: model's step is busy.
FORCE_FROM_REDUCED = 1 << 11
#: Force flag: a patched model switched its active patch lately and the force is blended from
#: the force sent before the switch to the new patch's (time constant 30 ms; continuous, never
#: against the model's force, within the force bound); it differs from the model's by > 1 mN.
FORCE_PATCH_BLEND = 1 << 12

#: Largest probe radius the loop applies [m]; a larger pose radius is clamped (counted).
MAX_PROBE_RADIUS = 0.025
#: Longest capsule axis |tail - position| [m]; a longer one is shortened towards the tip (counted).
MAX_TOOL_LENGTH = 0.1
#: Largest force magnitude the server ever sends [N]; a loop may be configured lower.
MAX_FORCE = 20.0
#: Default largest probe speed the loop follows [m/s].
MAX_PROBE_SPEED = 1.0
#: Probe positions are clamped into the model's box grown by this margin [m].
POSITION_MARGIN = 0.5


@dataclass(frozen=True)
class ForceMessage:
    """A decoded force datagram (fields as in the module table)."""

    flags: int
    seq: int
    applied_seq: int
    client_time_ns: int
    server_time_ns: int
    force: tuple[float, float, float]
    contacts: int
    deadline_misses: int
    sim_time: float
    loop_rate_hz: float
    loop_step: int


def pack_pose(
    seq: int,
    position: Sequence[float],
    *,
    client_time_ns: int = 0,
    active: bool = True,
    orientation: Sequence[float] | None = None,
    radius: float | None = None,
    tail: Sequence[float] | None = None,
) -> bytes:
    """A pose datagram. ``seq`` is taken modulo 2**32; ``orientation`` (w, x, y, z) and
    ``radius`` [m] set their flags when given. Without ``tail`` it is a v1 datagram (88 bytes,
    a sphere at ``position``); with ``tail`` (3,) [m] a v2 datagram (112 bytes, flag TAIL: the
    capsule ``position``-``tail``)."""
    flags = POSE_ACTIVE if active else 0
    if orientation is not None:
        flags |= POSE_ORIENTATION
    if radius is not None:
        flags |= POSE_RADIUS
    q = tuple(orientation) if orientation is not None else (1.0, 0.0, 0.0, 0.0)
    x, y, z = (float(v) for v in position)
    fields = (seq & 0xFFFFFFFF, 0, client_time_ns & 0xFFFFFFFFFFFFFFFF, x, y, z, *(float(v) for v in q),
              float(radius) if radius is not None else 0.0)
    if tail is None:
        return struct.pack(POSE_FORMAT, MAGIC, 1, TYPE_POSE, flags, *fields)
    t = [float(v) for v in tail]
    if len(t) != 3:
        raise ValueError(f"tail must be 3 coordinates (x, y, z) in metres, got {len(t)}")
    return struct.pack(POSE_V2_FORMAT, MAGIC, 2, TYPE_POSE, flags | POSE_TAIL, *fields, *t)


def unpack_force(data: bytes) -> ForceMessage:
    """Decodes a force datagram (v1 or v2: one layout); raises ValueError if it is not a force of
    a version spoken or not 80 bytes."""
    if len(data) != FORCE_SIZE:
        raise ValueError(f"force datagram must be {FORCE_SIZE} bytes, got {len(data)}")
    (magic, version, kind, flags, seq, applied, t_client, t_server, fx, fy, fz, contacts, misses,
     sim_time, rate, step) = struct.unpack(FORCE_FORMAT, data)
    if magic != MAGIC or not 1 <= version <= VERSION or kind != TYPE_FORCE:
        raise ValueError(f"not a v1-v{VERSION} force datagram (magic {magic!r}, version {version}, type {kind})")
    return ForceMessage(flags, seq, applied, t_client, t_server, (fx, fy, fz), contacts, misses,
                        sim_time, rate, step)


def unpack_pose(data: bytes) -> dict:
    """Decodes a v1 or v2 pose datagram into a dict (for simulators acting as servers, and tests);
    ``tail`` is the capsule's tail for a v2 pose with flag TAIL, else None. Raises ValueError on
    anything the server would drop except sequence order."""
    version = data[4] if len(data) > 4 else None
    size = {1: POSE_SIZE, 2: POSE_V2_SIZE}.get(version) if data[:4] == MAGIC else None
    if size is None or len(data) != size:
        raise ValueError(f"pose datagram must be {POSE_SIZE} bytes (v1) or {POSE_V2_SIZE} bytes (v2) with magic "
                         f"{MAGIC!r}, got {len(data)} bytes, version {version}")
    fmt = POSE_FORMAT if version == 1 else POSE_V2_FORMAT
    magic, version, kind, flags, seq, _reserved, t_client, *rest = struct.unpack(fmt, data)
    if kind != TYPE_POSE:
        raise ValueError(f"not a pose datagram (type {kind})")
    position, orientation, radius = tuple(rest[0:3]), tuple(rest[3:7]), rest[7]
    tail = tuple(rest[8:11]) if version >= 2 and flags & POSE_TAIL else None
    if not all(math.isfinite(v) for v in position + (tail or ())):
        raise ValueError("non-finite position or tail")
    return {"flags": flags, "seq": seq, "client_time_ns": t_client, "position": position,
            "orientation": orientation, "radius": radius, "version": version, "tail": tail}


__all__ = [
    "FORCE_CONTACT", "FORCE_FALLBACK", "FORCE_FORMAT", "FORCE_FROM_REDUCED", "FORCE_HELD", "FORCE_LIMITED",
    "FORCE_MODEL_UNCERTAIN", "FORCE_NOT_CONVERGED", "FORCE_OVERRUN", "FORCE_PATCH_BLEND", "FORCE_POSE_LIMITED", "FORCE_PROBE_ACTIVE",
    "FORCE_RUNNING", "FORCE_SIZE", "FORCE_UNCHECKED",
    "ForceMessage", "MAGIC", "MAX_FORCE", "MAX_PROBE_RADIUS", "MAX_PROBE_SPEED", "MAX_TOOL_LENGTH", "POSITION_MARGIN",
    "POSE_ACTIVE", "POSE_FORMAT", "POSE_ORIENTATION", "POSE_RADIUS", "POSE_SIZE", "POSE_TAIL", "POSE_V2_FORMAT",
    "POSE_V2_SIZE", "TYPE_FORCE", "TYPE_POSE", "VERSION",
    "pack_pose", "unpack_force", "unpack_pose",
]
