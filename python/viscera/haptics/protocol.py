"""Haptic UDP protocol v1: pack and unpack datagrams exactly as docs/haptics-protocol.md specifies.

All fields are little-endian; both messages start with the same 16-byte header. Offsets in bytes:

Pose (client -> server), 88 bytes::

    0  4s  magic b"VHAP"        16 Q   client_time_ns
    4  B   version = 1          24 3d  position [m]
    5  B   type = 1 (pose)      48 4d  orientation quaternion (w, x, y, z)
    6  H   flags                80 d   radius [m]
    8  I   sequence
    12 I   reserved (0)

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
VERSION = 1
TYPE_POSE = 1
TYPE_FORCE = 2

POSE_FORMAT = "<4sBBHII Q 3d 4d d"
FORCE_FORMAT = "<4sBBHII QQ 3d II d f I"
POSE_SIZE = struct.calcsize(POSE_FORMAT)
FORCE_SIZE = struct.calcsize(FORCE_FORMAT)
assert POSE_SIZE == 88 and FORCE_SIZE == 80

#: Pose flag: the probe is present (clear: remove it from the organ).
POSE_ACTIVE = 1 << 0
#: Pose flag: the orientation quaternion is valid.
POSE_ORIENTATION = 1 << 1
#: Pose flag: the radius field is valid and replaces the loop's probe radius.
POSE_RADIUS = 1 << 2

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

#: Largest probe radius the loop applies [m]; a larger pose radius is clamped (counted).
MAX_PROBE_RADIUS = 0.025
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
) -> bytes:
    """A pose datagram. ``seq`` is taken modulo 2**32; ``orientation`` (w, x, y, z) and
    ``radius`` [m] set their flags when given."""
    flags = POSE_ACTIVE if active else 0
    if orientation is not None:
        flags |= POSE_ORIENTATION
    if radius is not None:
        flags |= POSE_RADIUS
    q = tuple(orientation) if orientation is not None else (1.0, 0.0, 0.0, 0.0)
    x, y, z = (float(v) for v in position)
    return struct.pack(
        POSE_FORMAT, MAGIC, VERSION, TYPE_POSE, flags, seq & 0xFFFFFFFF, 0,
        client_time_ns & 0xFFFFFFFFFFFFFFFF, x, y, z, *(float(v) for v in q),
        float(radius) if radius is not None else 0.0,
    )


def unpack_force(data: bytes) -> ForceMessage:
    """Decodes a force datagram; raises ValueError if it is not a v1 force of the right size."""
    if len(data) != FORCE_SIZE:
        raise ValueError(f"force datagram must be {FORCE_SIZE} bytes, got {len(data)}")
    (magic, version, kind, flags, seq, applied, t_client, t_server, fx, fy, fz, contacts, misses,
     sim_time, rate, step) = struct.unpack(FORCE_FORMAT, data)
    if magic != MAGIC or version != VERSION or kind != TYPE_FORCE:
        raise ValueError(f"not a v{VERSION} force datagram (magic {magic!r}, version {version}, type {kind})")
    return ForceMessage(flags, seq, applied, t_client, t_server, (fx, fy, fz), contacts, misses,
                        sim_time, rate, step)


def unpack_pose(data: bytes) -> dict:
    """Decodes a pose datagram into a dict (for simulators acting as servers, and tests); raises
    ValueError on anything the server would drop except sequence order."""
    if len(data) != POSE_SIZE:
        raise ValueError(f"pose datagram must be {POSE_SIZE} bytes, got {len(data)}")
    magic, version, kind, flags, seq, _reserved, t_client, *rest = struct.unpack(POSE_FORMAT, data)
    if magic != MAGIC or version != VERSION or kind != TYPE_POSE:
        raise ValueError(f"not a v{VERSION} pose datagram (magic {magic!r}, version {version}, type {kind})")
    position, orientation, radius = tuple(rest[0:3]), tuple(rest[3:7]), rest[7]
    if not all(math.isfinite(v) for v in position):
        raise ValueError("non-finite position")
    return {"flags": flags, "seq": seq, "client_time_ns": t_client, "position": position,
            "orientation": orientation, "radius": radius}


__all__ = [
    "FORCE_CONTACT", "FORCE_FALLBACK", "FORCE_FORMAT", "FORCE_FROM_REDUCED", "FORCE_HELD", "FORCE_LIMITED", "FORCE_MODEL_UNCERTAIN",
    "FORCE_NOT_CONVERGED", "FORCE_OVERRUN", "FORCE_POSE_LIMITED", "FORCE_PROBE_ACTIVE", "FORCE_RUNNING", "FORCE_SIZE", "FORCE_UNCHECKED", "ForceMessage", "MAGIC", "POSE_ACTIVE", "POSE_FORMAT",
    "POSE_ORIENTATION", "POSE_RADIUS", "POSE_SIZE", "TYPE_FORCE", "TYPE_POSE", "VERSION",
    "pack_pose", "unpack_force", "unpack_pose",
]
