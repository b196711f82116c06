"""Where the probe is: a sphere pushed into the surface along the inverse normal.

A press on the organ anchors the probe at the point the user sees (``anchor``, on the deformed
surface) with the outward normal ``normal`` there. The probe's centre is kept on that normal line,

    c = anchor + normal (r - depth),

so at ``depth = 0`` the sphere of radius ``r`` just touches the surface and ``depth > 0`` pushes it
in. Dragging sets the depth from the drag length (any direction: further is deeper), which is
predictable from every camera angle; the "push depth" slider sets it directly.

After the mouse is released the probe is held either in *position* (the tissue relaxes: the force
decays) or at the *force* it had at release (the tissue creeps: the probe sinks in), by
:class:`ForceHold`, an integral controller on the stiffness measured during the push, run at the
viewer's rate (30 Hz is fast next to the creep times of liver, 0.58 s and 6.9 s).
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


def push_stiffness(depths: ArrayLike, forces: ArrayLike, depth: float, force: float) -> float:
    """The tissue's stiffness under the probe [N/m] for a force hold, from the push that led to
    (``depth`` [m], ``force`` [N]): the least-squares slope dF/dd of the samples (``depths``,
    ``forces``) taken on the way in over the deeper half of the push, and never less than the
    secant ``force / depth``.

    Both are measured within a fraction of a second, before the tissue creeps, so they are its
    instantaneous (unrelaxed) stiffness: the largest it will show under the hold. A controller
    dividing by it can only be slower than planned, never unstable (see :class:`ForceHold`).
    """
    if not (force > 0.0 and depth > 0.0):
        raise ValueError("a push stiffness needs a positive force and depth")
    secant = force / depth
    d = np.asarray(depths, dtype=np.float64).ravel()
    f = np.asarray(forces, dtype=np.float64).ravel()
    keep = np.isfinite(d) & np.isfinite(f) & (f > 0.0) & (d >= 0.5 * depth)
    if int(keep.sum()) >= 3 and float(np.ptp(d[keep])) > 0.05 * depth:
        slope = float(np.polyfit(d[keep], f[keep], 1)[0])
        if math.isfinite(slope):
            return max(slope, secant)
    return secant


class ForceHold:
    """Keeps the probe force at ``target_n`` [N] by moving the probe along its normal.

    Integral control on the depth with a *fixed* stiffness ``k`` [N/m] measured during the push
    (:func:`push_stiffness`): each call moves the depth by ``gain (F* - |F|) / k``, at most
    ``max_step`` [m]; errors within ``deadband`` x F* move nothing (default 0: under creep a
    deadband turns into a saw-tooth of its own width).

    On a tissue of tangent stiffness ``k_t`` the error shrinks by ``1 - gain k_t / k`` per call:
    monotone (no overshoot) while ``gain k_t / k < 1``. ``k`` is the instantaneous stiffness and
    creep only lowers what the tissue shows afterwards, so with ``gain = 0.3`` the hold stays
    monotone even if the contact stiffens three-fold. (An earlier controller divided by the
    secant compliance ``depth / |F|``, which grows as the tissue creeps: its loop gain rose past 2
    and the force oscillated around the target.) At the viewer's 30 Hz the error falls by 0.7 per
    frame at worst, a time constant of 0.1 s, fast next to liver's creep times (0.58 s, 6.9 s).
    """

    def __init__(self, target_n: float, stiffness_n_per_m: float, gain: float = 0.3, max_step: float = 2e-4,
                 deadband: float = 0.0):
        if not (target_n > 0.0 and stiffness_n_per_m > 0.0):
            raise ValueError("a force hold needs a positive force and stiffness to start from")
        if not 0.0 < gain < 1.0:
            raise ValueError(f"gain must be in (0, 1) for a monotone hold, got {gain}")
        self.target_n = float(target_n)
        self.stiffness = float(stiffness_n_per_m)
        self.gain, self.max_step, self.deadband = float(gain), float(max_step), float(deadband)

    def step(self, depth: float, force_n: float) -> float:
        """The next depth [m] given the current ``depth`` [m] and measured force magnitude [N]."""
        if not math.isfinite(force_n):
            return depth
        error = self.target_n - force_n
        if abs(error) <= self.deadband * self.target_n:
            return depth
        delta = self.gain * error / self.stiffness
        return depth + float(np.clip(delta, -self.max_step, self.max_step))
