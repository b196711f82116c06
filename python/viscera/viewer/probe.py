"""Where the probe is: a sphere pushed into the surface along the inverse normal.

A press on the organ anchors the probe at the point the user sees (``anchor``, on the deformed
surface) with the outward normal ``normal`` there. The probe's centre is kept on that normal line,

    c = anchor + normal (r - depth),

so at ``depth = 0`` the sphere of radius ``r`` just touches the surface and ``depth > 0`` pushes it
in. Dragging sets the depth from the drag length (any direction: further is deeper), which is
predictable from every camera angle; the "push depth" slider sets it directly.

After the mouse is released the probe is held either in *position* (the tissue relaxes: the force
decays) or at the *force* it had at release (the tissue creeps: the probe sinks in), by
:class:`ForceHold`, a slow integral controller run at the viewer's rate (30 Hz is fast next to the
creep times of liver, 0.58 s and 6.9 s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: drag length (in the scene's plane through the grab point) -> push depth
DRAG_GAIN = 0.25


@dataclass(frozen=True)
class ProbePlacement:
    """A probe on the surface: ``anchor`` [m] and unit outward ``normal`` at the picked point,
    radius ``radius`` [m], push ``depth`` [m] (>= 0), and ``node``, the surface row nearest to the
    anchor (the "loaded node" whose displacement the viewer plots)."""

    anchor: NDArray[np.float64]
    normal: NDArray[np.float64]
    radius: float
    depth: float
    node: int

    @property
    def center(self) -> NDArray[np.float64]:
        """The sphere's centre [m]."""
        return self.anchor + self.normal * (self.radius - self.depth)

    def with_depth(self, depth: float, max_depth: float) -> ProbePlacement:
        """The same placement pushed to ``depth``, clipped to [0, ``max_depth``] [m]."""
        return replace(self, depth=float(np.clip(depth, 0.0, max_depth)))


def place(anchor: ArrayLike, normal: ArrayLike, radius: float, depth: float, node: int) -> ProbePlacement:
    """A :class:`ProbePlacement` with the normal normalised; raises ``ValueError`` on a zero normal or
    a non-positive radius."""
    n = np.asarray(normal, dtype=np.float64).reshape(3)
    length = float(np.linalg.norm(n))
    if not length > 0.0:
        raise ValueError("the surface normal at the picked point is zero (degenerate triangles)")
    if not radius > 0.0:
        raise ValueError(f"probe radius must be > 0 m, got {radius}")
    return ProbePlacement(np.asarray(anchor, dtype=np.float64).reshape(3).copy(), n / length, float(radius),
                          max(0.0, float(depth)), int(node))


def depth_from_drag(start: ArrayLike, end: ArrayLike, gain: float = DRAG_GAIN) -> float:
    """Push depth for a drag from ``start`` to ``end`` (same units as the result)."""
    d = np.asarray(end, dtype=np.float64) - np.asarray(start, dtype=np.float64)
    return gain * float(np.linalg.norm(d))


class ForceHold:
    """Keeps the probe force at ``target_n`` [N] by moving the probe along its normal.

    Integral control on the depth with the current secant compliance ``c = depth / |F|`` (it grows
    as the tissue creeps, so the controller keeps up with it): each call moves the depth by
    ``gain c (F* - |F|)``, at most ``max_step`` [m]. On a linear spring this converges by a factor
    ``1 - gain`` per call; ``gain = 0.5`` leaves room for the tissue's stiffening (its tangent
    compliance is below the secant one, which raises the effective gain, stable below 2).
    """

    def __init__(self, target_n: float, depth: float, gain: float = 0.5, max_step: float = 5e-4):
        if not (target_n > 0.0 and depth > 0.0):
            raise ValueError("a force hold needs a positive force and depth to start from")
        self.target_n = float(target_n)
        self.compliance = depth / target_n
        self.gain, self.max_step = float(gain), float(max_step)

    def step(self, depth: float, force_n: float) -> float:
        """The next depth [m] given the current ``depth`` [m] and measured force magnitude [N]."""
        if not math.isfinite(force_n):
            return depth
        if force_n > 0.05 * self.target_n and depth > 0.0:
            self.compliance = depth / force_n
        delta = self.gain * self.compliance * (self.target_n - force_n)
        return depth + float(np.clip(delta, -self.max_step, self.max_step))
