"""The real-time runtime: a reduced organ model stepped at a fixed rate (default 1 kHz) in a native
thread, with a spherical probe in contact with its surface; or, for side-by-side comparison, the
full nonlinear model (:class:`FullRuntime`) stepped in the same loop as fast as it goes.

The loop never holds or waits for the GIL: :meth:`RealtimeLoop.set_probe` writes a command and
:meth:`RealtimeLoop.snapshot` reads the latest published step through lock-free buffers, so a
slow Python viewer or a busy interpreter cannot make the loop miss its deadlines. The loop
measures itself (:meth:`RealtimeLoop.stats`): achieved rate over the last second, median and
99.9th-percentile step time, deadline misses. An overrun is counted and logged (at most once per
second) and the schedule is kept: missed slots are skipped, and the next step covers them, so the
simulated time stays equal to the wall time. With ``udp_bind`` the loop also serves haptic
devices over UDP (:mod:`viscera.haptics`, docs/haptics-protocol.md).

Example (``runtime`` is a :class:`ReducedRuntime`, e.g. from the reduction pipeline)::

    with RealtimeLoop(runtime, rate_hz=1000) as loop:
        loop.set_probe([0.02, 0.02, 0.045])     # probe centre [m]
        time.sleep(1.0)
        print(loop.snapshot()["probe_force"], loop.stats()["rate_hz"])

The full model with the same probe and the same surface rows (``model`` a viscoelastic
:class:`viscera.Model`, ``surface`` the reduced runtime's ``surface_nodes``)::

    full = FullRuntime(model, surface)
    with RealtimeLoop(full) as loop:             # rate_hz=0: free-running, no deadlines
        loop.set_probe([0.02, 0.02, 0.045])
        time.sleep(2.0)
        print(loop.snapshot()["probe_force"], loop.stats()["rate_hz"])   # a few to ~100 Hz

Free-running, each full step covers the wall time since the previous one (capped at
``FullRuntime.max_dt``), so creep runs in real time while the steps are shorter than that cap.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from viscera._core import RealtimeLoop as _NativeLoop
from viscera._core import FullRuntime, FullState, PatchedRuntime, ReducedRuntime, RomState


class RealtimeLoop:
    """A loop over a :class:`ReducedRuntime` or a :class:`PatchedRuntime` (fixed rate) or a
    :class:`FullRuntime` (as fast as it goes); a context manager that starts the loop on entry and
    stops it on exit.

    Parameters
    ----------
    runtime : ReducedRuntime, PatchedRuntime or FullRuntime
        The model to step. A PatchedRuntime (one reduced model per surface patch, e.g.
        ``ReducedModel.load(path).runtime()`` of a patched ``.vrom``) steps its patch nearest to
        the probe; its force sent to haptic devices is blended across patch switches (time
        constant 30 ms, snapshot ``blending``, datagram flag PATCH_BLEND) so a device never feels
        a switch as a step.
    rate_hz : float, optional
        Step rate [Hz], at most 100000, in practice what the machine holds (see
        benchmarks/realtime_rate.py); 0 steps as fast as the model goes, without deadlines.
        Default: 1000 for a reduced or patched runtime, 0 for a FullRuntime (whose steps take milliseconds
        to seconds; give it a rate it reaches, e.g. 20, to count its misses against that).
    probe_radius : float
        Probe sphere radius [m] (default 0.006).
    contact_stiffness : float, optional
        Penalty stiffness [N/m]; default ``runtime.default_contact_stiffness`` (50 x the median
        surface point stiffness).
    udp_bind : str, optional
        "host:port" for the haptic UDP server, e.g. "127.0.0.1:0" (any free loopback port; see
        :attr:`udp_address`). Default None: no server. Bind a non-loopback address only on a
        trusted network: the protocol has no authentication.
    **options
        ``force_scale`` (1.0), ``spin_s`` (200e-6), ``realtime_priority`` (True),
        ``log_overruns`` (True), ``max_force`` [N], ``max_speed`` [m/s], ``error_check`` (a
        :class:`viscera._core.ErrorCheck` run beside the loop), ``error_threshold``,
        ``error_check_rate_hz`` [Hz], ``fallback`` (a :class:`ReducedRuntime` stepped beside a
        full model, whose force is sent while a full step is busy), ``fallback_rate_hz`` [Hz]: see
        :class:`viscera._core.RealtimeLoop`.
    """

    def __init__(
        self,
        runtime: ReducedRuntime | PatchedRuntime | FullRuntime,
        rate_hz: float | None = None,
        probe_radius: float = 0.006,
        contact_stiffness: float | None = None,
        udp_bind: str | None = None,
        **options: Any,
    ) -> None:
        if not isinstance(runtime, (ReducedRuntime, PatchedRuntime, FullRuntime)):
            raise TypeError(
                "runtime must be a viscera.realtime.ReducedRuntime, PatchedRuntime or FullRuntime, "
                f"got {type(runtime).__name__}"
            )
        self._loop = _NativeLoop(runtime, rate_hz, probe_radius, contact_stiffness, udp_bind, **options)

    def __enter__(self) -> RealtimeLoop:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        """Starts the loop thread (no-op if running)."""
        self._loop.start()

    def stop(self) -> None:
        """Stops the loop thread (no-op if stopped); the state is kept for a later start."""
        self._loop.stop()

    def reset(self) -> None:
        """Puts the organ at rest at t = 0 and clears the loop statistics."""
        self._loop.reset()

    def set_probe(
        self, position: Sequence[float] | np.ndarray | None, *, tail: Sequence[float] | np.ndarray | None = None
    ) -> None:
        """Moves the probe centre to ``position`` (3,) [m]; None removes the probe. With ``tail``
        (3,) [m] the tool is the capsule ``position``-``tail`` of the probe radius (axis at most
        0.1 m long; both ends move at most at the loop's speed limit)."""
        self._loop.set_probe(None if position is None else [float(v) for v in np.asarray(position, dtype=float).reshape(3)],
                             tail=tail)

    def set_probe_radius(self, radius: float) -> None:
        """Sets the probe radius [m], in (0, 1]."""
        self._loop.set_probe_radius(float(radius))

    def set_force_scale(self, scale: float) -> None:
        """Sets the factor on forces sent to haptic devices (the physics is unaffected)."""
        self._loop.set_force_scale(float(scale))

    def snapshot(self) -> dict:
        """The latest step: ``time``, ``seq``, ``surface_positions`` (s, 3), ``displacement``
        (s, 3), ``probe_force`` (3,) [N], ``contacts``, ``iterations``, ``probe``,
        ``probe_radius``, ``probe_tail`` (None for a sphere), the error indicator
        (``error_estimate``, ``error_flag``, ``error_indicator``, ``error_check``), ``force_source``,
        ``haptic_force``, ``xi``, and for a patched model ``patch`` (the active one),
        ``patch_switches`` and ``blending`` (see :class:`viscera._core.RealtimeLoop`). Rows follow
        ``runtime.surface_nodes``; arrays are copies."""
        return self._loop.snapshot()

    def stats(self) -> dict:
        """``rate_hz``, ``target_hz``, ``step_median_s``, ``step_p999_s``, ``step_max_s``,
        ``deadline_misses``, ``skipped_slots``, ``steps``, ``newton_limit_hits``,
        ``recoveries``, ``patch_switches``, ``blended_steps``, ``running``, ``realtime_priority``
        and ``udp`` (haptic counters)."""
        return self._loop.stats()

    @property
    def udp_address(self) -> str | None:
        """The haptic server's "host:port", or None."""
        return self._loop.udp_address

    @property
    def running(self) -> bool:
        """True while the loop thread runs."""
        return self._loop.running

    @property
    def contact_stiffness(self) -> float:
        """The penalty stiffness in use [N/m]."""
        return self._loop.contact_stiffness

    @property
    def runtime(self) -> ReducedRuntime | PatchedRuntime | FullRuntime:
        """The model being stepped."""
        return self._loop.runtime

    @property
    def kind(self) -> str:
        """``"reduced"``, ``"patched"`` or ``"full"``."""
        return self._loop.kind

    @property
    def error_indicator(self) -> str:
        """Which error indicator the snapshots report: ``"newton_check"`` (the asynchronous
        Newton-step check on the full model), ``"coverage"`` (the runtime's distance to its
        training design) or ``"none"``."""
        return self._loop.error_indicator

    @property
    def has_fallback(self) -> bool:
        """True if a reduced model steps beside this loop's full model (``fallback=``)."""
        return self._loop.has_fallback

    def __repr__(self) -> str:
        return repr(self._loop)


__all__ = ["FullRuntime", "FullState", "PatchedRuntime", "RealtimeLoop", "ReducedRuntime", "RomState"]
