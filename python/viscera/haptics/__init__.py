"""Haptic devices and simulators talk to a running :class:`viscera.realtime.RealtimeLoop` over UDP
with protocol v1 (docs/haptics-protocol.md): a fixed-size pose datagram in (probe position,
optional orientation and radius, sequence number, client timestamp), a force datagram out for
every valid pose.

>>> from viscera.haptics import pack_pose, unpack_pose
>>> len(pack_pose(1, [0.0, 0.0, 0.05]))
88
>>> unpack_pose(pack_pose(7, [0.0, 0.0, 0.05], radius=0.004))["seq"]
7
"""

from viscera.haptics.client import HapticClient
from viscera.haptics.protocol import (
    FORCE_SIZE,
    POSE_SIZE,
    VERSION,
    ForceMessage,
    pack_pose,
    unpack_force,
    unpack_pose,
)

__all__ = [
    "FORCE_SIZE",
    "POSE_SIZE",
    "VERSION",
    "ForceMessage",
    "HapticClient",
    "pack_pose",
    "unpack_force",
    "unpack_pose",
]
