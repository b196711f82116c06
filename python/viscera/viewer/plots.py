"""The live plots: the probe force [N] and the loaded node's |u| [mm] over the last seconds."""

from __future__ import annotations

from typing import Any

import numpy as np
import viser
import viser.uplot

from viscera.viewer.timing import RollingHistory

#: plots are refreshed at this rate [Hz] (less often than the surface: they are for reading)
PLOT_HZ = 10.0
#: width / height of each plot: short enough that both fit beside the view at 1280 x 760
PLOT_ASPECT = 3.2


class Plots:
    """Two uPlot charts in ``gui`` fed from a :class:`RollingHistory` of ``window_s`` seconds."""

    def __init__(self, gui: viser.GuiApi, window_s: float = 10.0):
        self.history = RollingHistory(2, window_s=window_s)
        series_t = viser.uplot.Series(label="t [s]")
        empty = (np.zeros(1), np.zeros(1))
        x_scale = {"x": viser.uplot.Scale(time=False, auto=True)}
        self.force: Any = gui.add_uplot(
            empty, (series_t, viser.uplot.Series(label="|F| [N]", stroke="#d62728", width=2)),
            title="Probe force [N]", scales=x_scale, aspect=PLOT_ASPECT)
        self.displacement: Any = gui.add_uplot(
            empty, (series_t, viser.uplot.Series(label="|u| [mm]", stroke="#1f77b4", width=2)),
            title="Loaded node |u| [mm]", scales=x_scale, aspect=PLOT_ASPECT)

    def append(self, t: float, force_n: float, u_node_mm: float) -> None:
        """Records one frame's values (time [s], force [N], |u| [mm])."""
        self.history.append(t, force_n, u_node_mm)

    def refresh(self) -> None:
        """Sends the history to the browser (call at :data:`PLOT_HZ`)."""
        if len(self.history) >= 2:
            t_s, f_n, u_mm = self.history.arrays()
            self.force.data = (t_s, f_n)
            self.displacement.data = (t_s, u_mm)

    def clear(self) -> None:
        """Forgets the history (a reset or another model)."""
        self.history.clear()
