"""Pacing and history for the viewer's update thread.

The physics loop runs at haptic rate (about 1 kHz) on its own thread; the viewer only *reads* it,
at about 30 Hz. :class:`Ticker` paces that reader without ever trying to catch up on missed frames
(a slow browser or a busy machine must not turn into a burst of updates that competes with the
physics), and :class:`RollingHistory` keeps the last seconds of the plotted signals.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray


class Ticker:
    """Calls at a steady ``rate_hz`` at most: :meth:`wait` sleeps until the next tick.

    When a frame took longer than a period, the next tick is scheduled one period from *now*
    (frames are dropped, never queued). ``clock`` and ``sleep`` are injectable for tests.
    """

    def __init__(
        self,
        rate_hz: float,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], object] = time.sleep,
    ):
        if not rate_hz > 0.0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.period_s = 1.0 / rate_hz
        self._clock, self._sleep = clock, sleep
        self._next = clock() + self.period_s
        self.dropped = 0
        """Number of ticks skipped because a frame overran (a measure of viewer load)."""

    def wait(self, stop: threading.Event | None = None) -> bool:
        """Sleeps until the next tick; returns ``False`` at once if ``stop`` is (or gets) set."""
        now = self._clock()
        delay = self._next - now
        if delay > 0.0:
            if stop is not None:
                if stop.wait(delay):
                    return False
            else:
                self._sleep(delay)
            self._next += self.period_s
        else:
            missed = int(-delay // self.period_s)
            self.dropped += missed
            self._next = now + self.period_s
        return not (stop is not None and stop.is_set())


class RollingHistory:
    """The last ``window_s`` seconds of ``n_series`` scalar signals sampled at irregular times.

    Samples older than the window are discarded; at most ``capacity`` samples are kept (the oldest
    go first), so memory stays bounded whatever the sampling rate.
    """

    def __init__(self, n_series: int, window_s: float = 10.0, capacity: int = 2048):
        self.n_series, self.window_s, self.capacity = int(n_series), float(window_s), int(capacity)
        self._t = np.empty(0)
        self._y = np.empty((0, self.n_series))

    def clear(self) -> None:
        """Forgets every sample (after a reset, whose time starts again at 0)."""
        self._t = np.empty(0)
        self._y = np.empty((0, self.n_series))

    def append(self, t: float, *values: float) -> None:
        """Adds one sample at time ``t`` [s]; a time earlier than the last sample clears the history
        first (the simulation was reset)."""
        if len(values) != self.n_series:
            raise ValueError(f"expected {self.n_series} values, got {len(values)}")
        if self._t.size and t < self._t[-1]:
            self.clear()
        t_all = np.append(self._t, t)
        y_all = np.vstack([self._y, np.asarray(values, dtype=np.float64)[None, :]])
        keep = t_all >= t - self.window_s
        self._t, self._y = t_all[keep][-self.capacity :], y_all[keep][-self.capacity :]

    def __len__(self) -> int:
        return int(self._t.size)

    def arrays(self) -> tuple[NDArray[np.float64], ...]:
        """``(t, y_0, ..., y_{n-1})`` as 1-D arrays (copies), the layout viser's uPlot wants."""
        return (self._t.copy(), *(self._y[:, i].copy() for i in range(self.n_series)))
