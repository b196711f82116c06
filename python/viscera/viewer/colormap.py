"""Colouring the surface: by displacement magnitude |u| [mm] or by the reduced model's estimated
error, with a colour bar.

The |u| scale runs from 0 to a "nice" maximum (1, 2, 2.5 or 5 times a power of ten, in mm) that
follows the current field: it rises at once to cover the largest |u| on screen and, once the
tissue has come back, falls again with a time constant of :data:`SCALE_DECAY_S` (a peak follower),
so a later, smaller push is not drawn in the bottom band of a range set by an earlier deep one.
Rounding to nice values keeps it from changing every frame. :meth:`DisplacementColors.lock`
freezes the range (to compare pushes), :meth:`DisplacementColors.reset` goes back to the initial
one (the viewer's Reset button).

viser 1.1 meshes take one colour each, so the viewer draws the surface as ``n_bands`` meshes, one
per colour band (a banded contour plot, the classic finite-element picture); the colour bar shows
the same bands, so what is on screen is exactly what the bar says.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray


def nice_ceiling(x: float) -> float:
    """The smallest of 1, 2, 2.5, 5 times a power of ten that is >= ``x`` (``x`` > 0)."""
    if not (x > 0.0 and math.isfinite(x)):
        raise ValueError(f"nice_ceiling needs a positive finite number, got {x!r}")
    exponent = math.floor(math.log10(x))
    for mantissa in (1.0, 2.0, 2.5, 5.0, 10.0):
        value = mantissa * 10.0**exponent
        if value >= x * (1.0 - 1e-12):
            return value
    return 10.0 ** (exponent + 1)  # pragma: no cover - the loop always returns


def colormap_rgb(name: str, n: int) -> NDArray[np.uint8]:
    """``n`` colours (``(n, 3)`` uint8) sampled at the centres of ``n`` equal bands of the matplotlib
    colormap ``name`` (perceptually uniform ones: viridis, cividis, magma, ...)."""
    import matplotlib

    try:
        cmap = matplotlib.colormaps[name]
    except KeyError:
        raise ValueError(f"unknown colormap {name!r}; try viridis, cividis, magma, plasma or inferno") from None
    rgba = cmap((np.arange(n) + 0.5) / n)
    return np.round(rgba[:, :3] * 255.0).astype(np.uint8)


#: time constant [s] with which the |u| range falls back after the field has shrunk
SCALE_DECAY_S = 1.5
#: the smallest |u| range [mm]: below it the colours would show round-off, not motion
MIN_RANGE_MM = 0.1


class BandScale:
    """A banded colour scale from 0 to :attr:`vmax_mm` (in the scale's own unit, here called mm for
    |u|): ``n_bands`` colour bands of the colormap ``name``, a colour bar titled ``title``."""

    def __init__(self, n_bands: int, vmax: float, name: str, title: str):
        if n_bands < 2:
            raise ValueError(f"n_bands must be >= 2, got {n_bands}")
        if not (vmax > 0.0 and math.isfinite(vmax)):
            raise ValueError(f"the colour range must be positive and finite, got {vmax!r}")
        self.n_bands = int(n_bands)
        self.vmax_mm = float(vmax)
        self.name, self.title = name, title
        self.band_colors: NDArray[np.uint8] = colormap_rgb(name, self.n_bands)

    def bands(self, values_mm: ArrayLike) -> NDArray[np.int64]:
        """The band (0 .. n_bands-1) of each value; values outside [0, vmax] go to the end bands."""
        v = np.asarray(values_mm, dtype=np.float64)
        b = np.floor(v / self.vmax_mm * self.n_bands)
        return np.clip(np.nan_to_num(b, nan=0.0), 0, self.n_bands - 1).astype(np.int64)

    def colors(self, values_mm: ArrayLike) -> NDArray[np.uint8]:
        """RGB (``(..., 3)`` uint8) of each value."""
        return self.band_colors[self.bands(values_mm)]

    def ticks_mm(self, n: int = 5) -> NDArray[np.float64]:
        """``n`` evenly spaced tick values from 0 to vmax [mm]."""
        return np.linspace(0.0, self.vmax_mm, n)

    def colorbar_html(self, title: str | None = None) -> str:
        """The colour bar as HTML: the bands as hard-stop CSS gradient stops, with labelled ticks
        (``title`` defaults to the scale's own).

        Rendered by viser's ``gui.add_html``; it is regenerated whenever the range changes.
        """
        title = self.title if title is None else title
        stops = []
        for i, (r, g, b) in enumerate(self.band_colors.tolist()):
            lo, hi = 100.0 * i / self.n_bands, 100.0 * (i + 1) / self.n_bands
            stops.append(f"rgb({r},{g},{b}) {lo:.3f}%, rgb({r},{g},{b}) {hi:.3f}%")
        labels = "".join(
            f'<span style="position:absolute;left:{100.0 * k / 4:.1f}%;transform:translateX(-50%)">'
            f"{_fmt(t)}</span>"
            for k, t in enumerate(self.ticks_mm(5))
        )
        return (
            '<div style="padding:0 12px 4px 12px;font-size:0.8em">'
            f'<div style="margin-bottom:2px">{title}</div>'
            f'<div style="height:14px;border-radius:2px;background:linear-gradient(to right,{",".join(stops)})"></div>'
            f'<div style="position:relative;height:1.2em">{labels}</div></div>'
        )


class DisplacementColors(BandScale):
    """The banded colour scale for |u| in mm, from 0 to :attr:`vmax_mm`, following the field.

    ``n_bands`` colour bands of the colormap ``name``; ``initial_max_mm`` is the range shown before
    anything moves (and after :meth:`reset`); ``decay_s`` the time constant of the fall-back.
    """

    def __init__(self, n_bands: int = 12, initial_max_mm: float = 1.0, name: str = "viridis",
                 decay_s: float = SCALE_DECAY_S):
        super().__init__(n_bands, nice_ceiling(initial_max_mm), name, "|u| [mm]")
        if not decay_s > 0.0:
            raise ValueError(f"decay_s must be > 0 s, got {decay_s}")
        self.initial_max_mm = self.vmax_mm
        self.decay_s = float(decay_s)
        self.locked = False
        """While True, :meth:`follow` and :meth:`expand` leave the range alone."""
        self._peak_mm = 0.0  # the smoothed maximum the range follows

    def reset(self) -> None:
        """Back to the initial range (a lock is kept: the user set it)."""
        self.vmax_mm = self.initial_max_mm
        self._peak_mm = 0.0

    def lock(self, locked: bool = True) -> None:
        """Freezes (or releases) the current range."""
        self.locked = bool(locked)

    def expand(self, values_mm: ArrayLike) -> bool:
        """Grows the range to cover ``values_mm`` (never shrinks it); returns whether it changed."""
        top = _top(values_mm)
        if self.locked or not math.isfinite(top) or top <= self.vmax_mm:
            return False
        self.vmax_mm = nice_ceiling(top)
        return True

    def follow(self, values_mm: ArrayLike, dt_s: float) -> bool:
        """Lets the range follow the field ``values_mm`` seen ``dt_s`` [s] after the previous call:
        a peak follower (up at once, down as ``exp(-dt/decay_s)``), rounded up to a nice value,
        never below :data:`MIN_RANGE_MM`. Returns whether the range changed."""
        top = _top(values_mm)
        if self.locked or not math.isfinite(top):
            return False
        self._peak_mm = max(top, self._peak_mm * math.exp(-max(float(dt_s), 0.0) / self.decay_s))
        vmax = nice_ceiling(max(self._peak_mm, MIN_RANGE_MM))
        if vmax == self.vmax_mm:
            return False
        self.vmax_mm = vmax
        return True


#: the error-indicator colour range: 0 to this estimated relative error [%]
ERROR_RANGE_PERCENT = 20.0


class ErrorColors(BandScale):
    """A fixed banded scale for the reduced model's estimated relative error, 0 to
    :data:`ERROR_RANGE_PERCENT` % (larger errors take the top band)."""

    def __init__(self, n_bands: int = 10, name: str = "magma"):
        super().__init__(n_bands, ERROR_RANGE_PERCENT, name, "estimated relative error [%]")


def _top(values: ArrayLike) -> float:
    v = np.asarray(values, dtype=np.float64)
    return float(np.max(v)) if v.size else 0.0


def _fmt(x: float) -> str:
    """A tick label: at most three significant digits, no trailing zeros."""
    return f"{x:.3g}"
