"""Colouring the surface by displacement magnitude |u| [mm], with a colour bar.

The colour scale runs from 0 to a "nice" maximum (1, 2, 2.5 or 5 times a power of ten, in mm) that
only grows: a fixed range makes colours comparable from frame to frame, and expanding it when the
tissue moves further keeps the picture from saturating. :meth:`DisplacementColors.reset` shrinks
it again (the viewer's Reset button).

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


class DisplacementColors:
    """A banded colour scale for |u| in mm, from 0 to :attr:`vmax_mm` (auto-expanding).

    ``n_bands`` colour bands of the colormap ``name``; ``initial_max_mm`` is the range shown before
    anything moves (and after :meth:`reset`).
    """

    def __init__(self, n_bands: int = 12, initial_max_mm: float = 1.0, name: str = "viridis"):
        if n_bands < 2:
            raise ValueError(f"n_bands must be >= 2, got {n_bands}")
        self.n_bands = int(n_bands)
        self.initial_max_mm = nice_ceiling(initial_max_mm)
        self.vmax_mm = self.initial_max_mm
        self.name = name
        self.band_colors: NDArray[np.uint8] = colormap_rgb(name, self.n_bands)

    def reset(self) -> None:
        """Back to the initial range."""
        self.vmax_mm = self.initial_max_mm

    def expand(self, values_mm: ArrayLike) -> bool:
        """Grows the range to cover ``values_mm`` (never shrinks it); returns whether it changed."""
        v = np.asarray(values_mm, dtype=np.float64)
        top = float(np.max(v)) if v.size else 0.0
        if not math.isfinite(top) or top <= self.vmax_mm:
            return False
        self.vmax_mm = nice_ceiling(top)
        return True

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

    def colorbar_html(self, title: str = "|u| [mm]") -> str:
        """The colour bar as HTML: the bands as hard-stop CSS gradient stops, with labelled ticks.

        Rendered by viser's ``gui.add_html``; it is regenerated whenever the range changes.
        """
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


def _fmt(x: float) -> str:
    """A tick label: at most three significant digits, no trailing zeros."""
    return f"{x:.3g}"
