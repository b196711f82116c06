"""Probe handling: mouse and panel events to probe commands, the probe's slew, and the holds.

A press on the organ places the probe on the current (deformed) surface; dragging or the depth
slider sets its depth; the update thread slews the commanded probe towards that target (at most
:data:`PROBE_SPEED` and half a radius per frame) and, after release, runs the chosen hold:
*position* (nothing moves, the force relaxes) or *force* (:class:`~viscera.viewer.probe.ForceHold`
on the stiffness measured during the push, the tissue creeps). Everything is SI; the scene's
millimetres are converted at the callbacks.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
from numpy.typing import NDArray

from viscera.viewer.picking import Hit, pick
from viscera.viewer.probe import ForceHold, ProbePlacement, depth_from_drag, place, push_stiffness
from viscera.viewer.sources import PhysicsLoop

#: scene units (mm) per metre
MM = 1000.0
#: fastest probe motion the viewer commands [m/s]; per frame it also moves at most half the
#: probe's radius, so a penalty contact cannot jump past the surface (tunnelling)
PROBE_SPEED = 0.1
#: frames the probe must have been at its target before a force hold takes its force: the loop
#: answers a new position within a step or two, the viewer reads it a frame later
SETTLE_FRAMES = 3


class ProbeControl:
    """The probe of the current scenario: where it is meant to be (:attr:`placement`), where the
    loop has been told it is (:attr:`commanded`), and the hold after release.

    ``gui`` holds the panel's ``depth`` slider and ``hold`` dropdown; ``lock`` is the viewer's
    lock (shared with the update thread); ``max_depth`` [m] bounds every push.
    """

    def __init__(self, gui: dict[str, Any], lock: threading.RLock, max_depth: float, radius: float):
        self._gui, self._lock = gui, lock
        self.max_depth, self.radius = float(max_depth), float(radius)
        self.loop: PhysicsLoop | None = None
        self.triangles: NDArray[np.int64] | None = None
        self.positions: NDArray[np.float64] | None = None  # the current surface [m]
        self.normals: NDArray[np.float64] | None = None
        self.placement: ProbePlacement | None = None
        self.hold: ForceHold | None = None
        self.hold_pending = False
        self.commanded: NDArray[np.float64] | None = None  # the probe centre last sent to the loop [m]
        self._commanded_anchor: NDArray[np.float64] | None = None  # the anchor it was started from
        self.settled = 0  # frames since the commanded probe reached its target
        self.dragging = False
        self._drag_start_mm: NDArray[np.float64] | None = None
        self._push: list[tuple[float, float]] = []  # (commanded depth [m], |F| [N]) on the way in

    # ------------------------------------------------------------------ state

    def attach(self, loop: PhysicsLoop | None, positions: NDArray[np.float64] | None,
               normals: NDArray[np.float64] | None, triangles: NDArray[np.int64] | None) -> None:
        """Starts over on another scenario's loop and surface (no probe)."""
        self.loop, self.positions, self.normals, self.triangles = loop, positions, normals, triangles
        self.placement, self.hold, self.hold_pending, self.dragging = None, None, False, False
        self.commanded = self._commanded_anchor = None
        self.settled, self._push = 0, []

    @property
    def commanded_depth(self) -> float | None:
        """How deep the commanded probe is [m] (along its normal, from touching), or ``None``."""
        p = self.placement
        if p is None or self.commanded is None:
            return None
        return float(np.dot(p.anchor + p.normal * p.radius - self.commanded, p.normal))

    @property
    def arrived(self) -> bool:
        """Whether the commanded probe is at its target."""
        p = self.placement
        return p is not None and self.commanded is not None and bool(np.allclose(self.commanded, p.center))

    # ------------------------------------------------------------------ commands

    def place_probe(self, hit: Hit, depth: float) -> None:
        """Places the probe on the surface node nearest to ``hit`` (the loaded node; on the current
        surface, metres), along that node's inverse normal, pushed to ``depth`` [m].

        Snapping to the node makes every push load at least that node (the paper's single-node
        load at a small radius), whatever the runtime's contact acts on.
        """
        with self._lock:
            self.hold, self.hold_pending = None, False
            point, normal = hit.point, hit.normal
            if self.positions is not None and self.normals is not None and 0 <= hit.node < len(self.positions):
                point, normal = self.positions[hit.node], self.normals[hit.node]
            self.placement = place(point, normal, self.radius, 0.0, hit.node).with_depth(depth, self.max_depth)
            self._push = []
            self._send()

    def push_to(self, depth: float) -> None:
        """Sets the current probe's push depth [m] (no effect without a probe)."""
        with self._lock:
            if self.placement is None:
                return
            self.hold = None
            self.placement = self.placement.with_depth(depth, self.max_depth)
            self._send()

    def lift(self) -> None:
        """Removes the probe from the tissue (and ends any hold)."""
        with self._lock:
            self.placement, self.hold, self.hold_pending, self.dragging = None, None, False, False
            self.commanded = self._commanded_anchor = None
            self._drag_start_mm = None
            if self.loop is not None:
                self.loop.set_probe(None)

    def release(self) -> None:
        """End of a push (drag released, click, slider): the chosen hold starts once the probe has
        arrived and the loop has answered (:meth:`frame`)."""
        with self._lock:
            self.dragging = False
            self.hold = None
            self.hold_pending = self.placement is not None and self._gui["hold"].value == "force"

    def set_radius(self, radius: float) -> None:
        """A new probe radius [m]; a placed probe keeps its anchor and depth."""
        with self._lock:
            self.radius = float(radius)
            if self.loop is not None:
                self.loop.set_probe_radius(self.radius)
            if self.placement is not None:
                p = self.placement
                self.placement = place(p.anchor, p.normal, self.radius, p.depth, p.node)
                self._send()

    def _send(self) -> None:
        """A new target: a new anchor starts touching the surface there; :meth:`frame` then slews
        the probe to the target (see :data:`PROBE_SPEED`)."""
        assert self.placement is not None and self.loop is not None
        p = self.placement
        touching = p.anchor + p.normal * p.radius
        if self.commanded is None or self._commanded_anchor is not p.anchor:
            self.commanded, self._commanded_anchor = touching, p.anchor
            self.loop.set_probe(_vec(touching))

    # ------------------------------------------------------------------ the update thread

    def frame(self, force: float, dt: float) -> None:
        """One viewer frame (under the lock): ``force`` [N] is the magnitude the loop reports for
        the commanded position of the previous frame, ``dt`` [s] the frame time. Records the push,
        starts or runs the force hold, then moves the commanded probe towards its target."""
        p = self.placement
        if p is None or self.commanded is None or self.loop is None:
            return
        depth_now = self.commanded_depth
        if self.hold is None and depth_now is not None and depth_now > 0.0 and force > 0.0:
            self._push.append((depth_now, force))
            del self._push[:-64]
        self.settled = self.settled + 1 if self.arrived else 0
        if (self.hold_pending and not self.dragging and self.settled >= SETTLE_FRAMES
                and force > 0.0 and p.depth > 0.0):
            d, f = np.array(self._push).T if self._push else (np.empty(0), np.empty(0))
            self.hold = ForceHold(force, push_stiffness(d, f, p.depth, force))
            self.hold_pending = False
        elif self.hold is not None and not self.dragging and self.settled >= 1:
            # one hold step per answered position: the force read now is the answer to the depth
            # commanded a frame ago, which has been reached
            self.placement = p = p.with_depth(self.hold.step(p.depth, force), self.max_depth)
        self._slew(dt)

    def _slew(self, dt: float) -> None:
        """Moves the commanded probe towards its target by at most PROBE_SPEED dt and r / 2."""
        p = self.placement
        assert p is not None and self.commanded is not None and self.loop is not None
        step = p.center - self.commanded
        dist = float(np.linalg.norm(step))
        if dist == 0.0:
            return
        limit = min(PROBE_SPEED * dt, 0.5 * p.radius)
        self.commanded = p.center.copy() if dist <= limit else self.commanded + step * (limit / dist)
        self.loop.set_probe(_vec(self.commanded))

    # ------------------------------------------------------------------ callbacks

    def pick_ray(self, origin_mm: Any, direction: Any) -> Hit | None:
        """The first hit of a scene ray (origin in mm) on the current surface, or ``None``."""
        with self._lock:
            if self.positions is None or self.triangles is None:
                return None
            x, normals, tri = self.positions, self.normals, self.triangles
        return pick(np.asarray(origin_mm) / MM, direction, x, tri, normals)

    def nearest(self, point: NDArray[np.float64]) -> Hit:
        """The surface node nearest to ``point`` [m], as a hit."""
        with self._lock:
            assert self.positions is not None and self.normals is not None
            k = int(np.argmin(np.linalg.norm(self.positions - point, axis=1)))
            return Hit(point=self.positions[k].copy(), triangle=-1, node=k, normal=self.normals[k].copy(),
                       distance=0.0)

    def on_click(self, event: Any) -> None:
        """A click on the scene: the probe is placed at the hit and pushed to the slider's depth."""
        hit = self.pick_ray(event.ray_origin, event.ray_direction)
        if hit is None or self.dragging:
            return
        self.place_probe(hit, float(self._gui["depth"].value) / MM)
        self.release()

    async def on_drag(self, event: Any) -> None:
        """A drag on the organ: start places the probe, updates push it (further is deeper)."""
        # async: viser awaits these on its event loop, so start/update/end arrive in order
        start_mm = np.asarray(event.start_position, dtype=np.float64)
        if event.phase == "start":
            cam = np.asarray(event.client.camera.position, dtype=np.float64)
            hit = self.pick_ray(cam, start_mm - cam)
            if hit is None:  # the grab point is on the mesh, so only round-off gets here
                hit = self.nearest(start_mm / MM)
            with self._lock:
                self.dragging = True
                self._drag_start_mm = start_mm
            self.place_probe(hit, 0.0)
        elif event.phase == "update" and self._drag_start_mm is not None:
            self.push_to(depth_from_drag(self._drag_start_mm, event.end_position) / MM)
            with self._lock:
                if self.placement is not None:
                    self._gui["depth"].value = round(self.placement.depth * MM, 1)
        elif event.phase == "end":
            self._drag_start_mm = None
            self.release()

    def on_depth(self, event: Any) -> None:
        """The depth slider moved by the user (not by a drag)."""
        if event.client is None:  # set by the viewer itself while dragging
            return
        self.push_to(float(event.target.value) / MM)
        self.release()


def _vec(x: NDArray[np.float64]) -> list[float]:
    """A probe position as the loops take it (the native loop wants a sequence of 3 floats)."""
    return [float(v) for v in np.asarray(x, dtype=np.float64).reshape(3)]
