"""PNG plots of experiment histories (matplotlib, no display needed).

* creep: |u| [mm] of the loaded node N and its ROI neighbours N1, N2, ... over time, as the
  founding paper's Figures 2 and 6, with the small-load, fully relaxed limit u(0+) / g_inf;
* relaxation: the reaction force [N] over time with its small-strain limit g_inf F(0+);
* ramp: force and |u| over time, and the force-displacement curve.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from viscera.experiments.outputs import History, write_atomic


def _figure(width: float, height: float) -> Any:
    # A bare Figure with the Agg canvas: no pyplot global state, no GUI backend.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=120, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def plot_history(h: History, kind: str, path: str | Path, *, setup: Any | None = None,
                 g_inf: float | None = None, title: str | None = None) -> Path:
    """Writes the plot of ``h`` to ``path`` (PNG, atomically) and returns the path.

    ``setup`` (a :class:`viscera.experiments.run.Setup`) supplies the title, the load and g_inf;
    without it pass ``g_inf`` and ``title``."""
    import io

    if setup is not None:
        g_inf = setup.prony.g_inf if setup.prony is not None else 1.0
        spec = setup.spec
        title = title or (f"{spec.name}: {kind}, {setup.model.element}, "
                          f"{setup.mesh_data.n_nodes} nodes")
    t = np.asarray(h.time)
    if kind == "ramp":
        fig = _figure(10.0, 4.2)
        a, b = fig.subplots(1, 2)
        u = h.magnitude_mm(0)
        a.plot(t, h.force, color="C3", label="force [N]")
        a.set_xlabel("time [s]")
        a.set_ylabel("force [N]", color="C3")
        a2 = a.twinx()
        a2.plot(t, u, color="C0", label=f"|u| node {h.nodes[0]} [mm]")
        a2.set_ylabel("|u| of the loaded node [mm]", color="C0")
        a.set_title("load and displacement")
        b.plot(u, h.force, "o-", ms=3)
        b.set_xlabel("|u| of the loaded node [mm]")
        b.set_ylabel("force [N]")
        b.set_title("force-displacement")
        b.grid(alpha=0.3)
    else:
        fig = _figure(7.0, 4.5)
        ax = fig.subplots()
        if kind == "relaxation":
            f = np.asarray(h.reaction_along)
            ax.plot(t, f, "o-", ms=3, label="reaction on the probe [N]")
            if g_inf is not None and len(f):
                ax.axhline(g_inf * f[0], ls="--", color="grey", label=f"g_inf F(0+) = {g_inf * f[0]:.4g} N")
            ax.set_ylabel("force [N]")
        else:
            for i, node in enumerate(h.nodes):
                label = f"N (node {node})" if i == 0 else f"N{i} (node {node})"
                ax.plot(t, h.magnitude_mm(i), "-" if i else "o-", ms=3, lw=2.0 if i == 0 else 1.0, label=label)
            u0 = h.magnitude_mm(0)[0] if len(h) else 0.0
            if g_inf is not None and u0 > 0:
                ax.axhline(u0 / g_inf, ls="--", color="grey",
                           label=f"u(0+)/g_inf = {u0 / g_inf:.3g} mm (small-load limit)")
            ax.set_ylabel("|u| [mm]")
        ax.set_xlabel("time [s]")
        ax.set_xlim(left=0.0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    if title:
        fig.suptitle(title, fontsize=10)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return write_atomic(path, buf.getvalue())
