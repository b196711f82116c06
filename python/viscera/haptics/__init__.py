"""Haptic devices and simulators talk to a running :class:`viscera.realtime.RealtimeLoop` over UDP
with protocol v2 (docs/haptics-protocol.md): a fixed-size pose datagram in (probe position,
optional orientation and radius, sequence number, client timestamp; in v2 an optional capsule
tail), a force datagram out for every valid pose. Version 1 poses (88 bytes, a sphere) stay
valid and are answered in version 1.

>>> from viscera.haptics import pack_pose, unpack_pose
>>> len(pack_pose(1, [0.0, 0.0, 0.05]))
88
>>> unpack_pose(pack_pose(7, [0.0, 0.0, 0.05], radius=0.004))["seq"]
7
>>> len(pack_pose(8, [0.0, 0.0, 0.05], tail=[0.03, 0.0, 0.05]))
112
"""

from viscera.haptics.client import HapticClient
from viscera.haptics.protocol import (
    FORCE_SIZE,
    POSE_SIZE,
    POSE_V2_SIZE,
    VERSION,
    ForceMessage,
    pack_pose,
    unpack_force,
    unpack_pose,
)

__all__ = [
    "FORCE_SIZE",
    "POSE_SIZE",
    "POSE_V2_SIZE",
    "VERSION",
    "ForceMessage",
    "HapticClient",
    "pack_pose",
    "unpack_force",
    "unpack_pose",
]
