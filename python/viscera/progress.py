"""Progress reporting for long jobs: a bar with time left on a terminal, dated lines otherwise.

Every long job (simulations, training, creep recording) reports through :func:`progress`, so a
user sees it move and a CI log stays readable (no carriage returns when stderr is not a terminal).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, TextIO


class Progress:
    """A running task of ``total`` units; :meth:`update` advances it and shows extra fields."""

    def __init__(self, total: float, desc: str, unit: str, stream: TextIO, enabled: bool, initial: float = 0.0):
        self.total, self.desc, self.unit, self.n = float(total), desc, unit, float(initial)
        self._stream, self._enabled = stream, enabled
        self._bar = None
        self._t0 = time.monotonic()
        self._n0 = self.n
        self._last_line = -1e9
        if enabled and stream.isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=initial, desc=desc, unit=unit, file=stream, dynamic_ncols=True,
                             bar_format="{l_bar}{bar}| {n:.4g}/{total:.4g} {unit} [{elapsed}<{remaining}{postfix}]")

    def update(self, n: float = 1.0, **fields: Any) -> None:
        """Advances by ``n`` units; ``fields`` (e.g. ``t_s=1.5``) are shown beside the bar."""
        self.n += n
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
        self._last_line = now
        rate = (self.n - self._n0) / max(now - self._t0, 1e-9)
        left = (self.total - self.n) / rate if rate > 0 else float("nan")
        extra = "".join(f" {k}={_fmt(v)}" for k, v in fields.items())
        self._stream.write(f"{self.desc}: {self.n:.4g}/{self.total:.4g} {self.unit} "
                           f"({100 * self.n / max(self.total, 1e-300):.0f}%, {now - self._t0:.0f} s, ~{left:.0f} s left){extra}\n")
        self._stream.flush()

    def write(self, line: str) -> None:
        """Prints a line without breaking the bar."""
        if self._bar is not None:
            self._bar.write(line, file=self._stream)
        elif self._enabled:
            self._stream.write(line + "\n")
            self._stream.flush()

    def close(self) -> None:
        """Ends the bar."""
        if self._bar is not None:
            self._bar.close()


def _fmt(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


@contextmanager
def progress(total: float, desc: str, unit: str = "it", *, enabled: bool = True, initial: float = 0.0,
             stream: TextIO | None = None) -> Iterator[Progress]:
    """A :class:`Progress` for a ``with`` block (closed on exit, also on Ctrl-C)."""
    p = Progress(total, desc, unit, stream or sys.stderr, enabled, initial)
    try:
        yield p
    finally:
        p.close()
