"""Progress reporting for long jobs: a bar with time left on a terminal, dated lines otherwise.

Every long job (simulations, training, creep recording) reports through :func:`progress`, so a
user sees it move and a CI log stays readable (no carriage returns when stderr is not a terminal).
A job whose units each take long (one creep run: minutes) is never silent: a heartbeat redraws
the bar every second, or writes a line every :data:`HEARTBEAT_S` seconds to a log, with the time
spent and the time left: from the rate once a unit has finished, before that from the job's
``expected_s`` when the caller has an estimate, else "estimating".
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, TextIO


#: in a log (stderr not a terminal), a line at least this often [s], even when no unit finished
HEARTBEAT_S = 5.0


class Progress:
    """A running task of ``total`` units; :meth:`update` advances it and shows extra fields.

    ``expected_s`` [s], if given, is the caller's estimate of the whole task, shown as the time
    left until the first unit finishes (then the measured rate takes over); ``heartbeat_s`` the
    longest a log stays silent.
    """

    def __init__(self, total: float, desc: str, unit: str, stream: TextIO, enabled: bool, initial: float = 0.0,
                 expected_s: float | None = None, heartbeat_s: float = HEARTBEAT_S):
        self.total, self.desc, self.unit, self.n = float(total), desc, unit, float(initial)
        self._stream, self._enabled = stream, enabled
        self.expected_s = None if expected_s is None or not expected_s > 0 else float(expected_s)
        self.heartbeat_s = float(heartbeat_s)
        self._bar = None
        self._t0 = time.monotonic()
        self._n0 = self.n
        self._last_line = -1e9
        self._fields: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._beat: threading.Thread | None = None
        if enabled and stream.isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=initial, desc=desc, unit=unit, file=stream, dynamic_ncols=True,
                             bar_format="{l_bar}{bar}| {n:.4g}/{total:.4g} {unit} [{elapsed}<{remaining}{postfix}]")
        if enabled:
            self._beat = threading.Thread(target=self._heartbeat, name=f"progress-{desc}", daemon=True)
            self._beat.start()

    def time_left(self, now: float | None = None) -> tuple[float, str]:
        """``(seconds, how)``: the time left from the measured rate (``how`` = "measured"), from
        ``expected_s`` before a unit has finished ("estimate"), or NaN ("estimating")."""
        now = time.monotonic() if now is None else now
        elapsed = max(now - self._t0, 1e-9)
        done = self.n - self._n0
        if done > 0:
            return (self.total - self.n) * elapsed / done, "measured"
        if self.expected_s is not None:
            return max(self.expected_s * (1.0 - self.n / max(self.total, 1e-300)) - elapsed, 0.0), "estimate"
        return math.nan, "estimating"

    def update(self, n: float = 1.0, **fields: Any) -> None:
        """Advances by ``n`` units; ``fields`` (e.g. ``t_s=1.5``) are shown beside the bar."""
        with self._lock:
            self.n += n
            self._fields = fields or self._fields
            if not self._enabled:
                return
            if self._bar is not None:
                if fields:
                    self._bar.set_postfix(fields, refresh=False)
                self._bar.update(n)
                return
            now = time.monotonic()
            if now - self._last_line < 2.0 and self.n < self.total:
                return  # at most one line every 2 s in a log
            self._line(now)

    def _line(self, now: float) -> None:
        """Writes the log line (under the lock)."""
        self._last_line = now
        left, how = self.time_left(now)
        left_text = "time left: estimating" if how == "estimating" else (
            f"~{left:.0f} s left" + (" (estimate)" if how == "estimate" else ""))
        extra = "".join(f" {k}={_fmt(v)}" for k, v in self._fields.items())
        self._stream.write(f"{self.desc}: {self.n:.4g}/{self.total:.4g} {self.unit} "
                           f"({100 * self.n / max(self.total, 1e-300):.0f}%, {now - self._t0:.0f} s, {left_text}){extra}\n")
        self._stream.flush()

    def _heartbeat(self) -> None:
        """Keeps the display alive while no unit finishes: redraws the bar every second (its
        elapsed time moves; with an estimate, the time left too), or writes a log line when the
        last one is ``heartbeat_s`` old."""
        period = 1.0 if self._bar is not None else min(1.0, self.heartbeat_s)
        while not self._closed.wait(period):
            with self._lock:
                if self._closed.is_set():
                    return
                now = time.monotonic()
                if self._bar is not None:
                    left, how = self.time_left(now)
                    if how == "estimate":
                        self._bar.set_postfix({**self._fields, "est_left_s": round(left)}, refresh=False)
                    self._bar.refresh()
                elif now - self._last_line >= self.heartbeat_s:
                    self._line(now)

    def write(self, line: str) -> None:
        """Prints a line without breaking the bar."""
        with self._lock:
            if self._bar is not None:
                self._bar.write(line, file=self._stream)
            elif self._enabled:
                self._stream.write(line + "\n")
                self._stream.flush()

    def close(self) -> None:
        """Ends the bar (and its heartbeat)."""
        self._closed.set()
        if self._beat is not None and self._beat is not threading.current_thread():
            self._beat.join(timeout=2.0)
        if self._bar is not None:
            self._bar.close()


def _fmt(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


@contextmanager
def progress(total: float, desc: str, unit: str = "it", *, enabled: bool = True, initial: float = 0.0,
             stream: TextIO | None = None, expected_s: float | None = None,
             heartbeat_s: float = HEARTBEAT_S) -> Iterator[Progress]:
    """A :class:`Progress` for a ``with`` block (closed on exit, also on Ctrl-C); ``expected_s``
    [s] an estimate of the whole task, shown as time left until a unit has finished."""
    p = Progress(total, desc, unit, stream or sys.stderr, enabled, initial, expected_s, heartbeat_s)
    try:
        yield p
    finally:
        p.close()
