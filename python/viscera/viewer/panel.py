"""The control panel: what is shown where, and the text of each readout.

Laid out for a 1280 x 760 browser window: the title and a one-line hint, the error badge, the
probe readout, the colour bar and both plots come first (they fit without scrolling); the
controls follow in folders (probe, view, model) and the loop's statistics last.
"""

from __future__ import annotations

import math
from typing import Any

import viser

from viscera.viewer.colormap import BandScale
from viscera.viewer.indicator import badge_html
from viscera.viewer.plots import Plots
from viscera.viewer.sources import Catalog

#: how the probe is held after the mouse is released
HOLD_MODES = ("force", "position")
#: what the surface colours show
COLOUR_BY = ("|u|", "error estimate")
#: scene units (mm) per metre
MM = 1000.0

HINT = ("Press on the organ and drag to push it (further is deeper). Red dots: the fixed ends"
        "{trained}.")
TRAINED_HINT = "; white dots: the region the reduced model was trained on (outside it its error is larger)"


def build_panel(server: viser.ViserServer, catalog: Catalog, *, kind: str, preset: str, max_depth: float,
                push_depth: float, probe_radius: float, scale: BandScale, history_s: float
                ) -> tuple[dict[str, Any], Plots]:
    """Creates every GUI element on ``server``; returns the handles by name and the plots."""
    gui = server.gui
    c = catalog
    g: dict[str, Any] = {}
    g["title"] = gui.add_markdown("**Viscera**")
    g["hint"] = gui.add_markdown(HINT.format(trained=""))
    g["badge"] = gui.add_html(badge_html(None))
    g["probe_text"] = gui.add_markdown(probe_markdown(None, 0.0, 0.0))
    g["colorbar"] = gui.add_html(scale.colorbar_html())
    plots = Plots(gui, window_s=history_s)
    with gui.add_folder("Probe"):
        g["depth"] = gui.add_slider("Push depth [mm]", 0.0, max_depth * MM, 0.1, push_depth * MM,
                                    hint="How far the probe is pushed in along the inverse surface normal.")
        g["radius"] = gui.add_slider("Probe radius [mm]", 1.0, 20.0, 0.5, probe_radius * MM)
        g["hold"] = gui.add_dropdown("Hold after release", HOLD_MODES, initial_value=HOLD_MODES[0],
                                     hint="force: keep the force of the release (the tissue creeps); "
                                          "position: keep the probe still (the force relaxes).")
        g["lift"] = gui.add_button("Lift probe")
        g["reset"] = gui.add_button("Reset", hint="Lift the probe, put the organ back at rest, clear the plots.")
    with gui.add_folder("View"):
        g["colour_by"] = gui.add_dropdown("Colour by", COLOUR_BY, initial_value=COLOUR_BY[0],
                                          hint="|u|: displacement magnitude; error estimate: the reduced "
                                               "model's estimated relative error (where the model reports one).")
        g["lock_scale"] = gui.add_checkbox("Lock colour scale", False,
                                           hint="Keep the current |u| range (to compare pushes); unlocked it "
                                                "follows the field.")
    with gui.add_folder("Model"):
        kind_reasons = [w for w in c.kinds.values() if w]
        g["kind"] = gui.add_dropdown("Model", list(c.kinds), initial_value=kind,
                                     disabled=len(c.available(c.kinds)) < 2,
                                     hint=" ".join(kind_reasons) or "Reduced (real-time) or full model.")
        presets = c.available(c.presets)
        missing = [f"{k}: {w}" for k, w in c.presets.items() if w]
        g["preset"] = gui.add_dropdown("Material", presets, initial_value=preset, disabled=len(presets) < 2,
                                       hint="Presets with a reduced model. " + " ".join(missing))
        if missing:
            g["missing"] = gui.add_markdown("Other presets: " + "; ".join(missing))
        g["force_scale"] = gui.add_slider("Haptic force scale [x]", 0.1, 5.0, 0.1, 1.0, disabled=True,
                                          hint="Factor on the force sent to a haptic device over UDP "
                                               "(serve --udp); the physics and the readout are unaffected.")
    with gui.add_folder("Loop"):
        g["stats"] = gui.add_markdown("Loop: starting")
    return g, plots


def hint_markdown(has_trained_region: bool) -> str:
    """The one-line hint under the title (the white dots are named only where they are drawn)."""
    return HINT.format(trained=TRAINED_HINT if has_trained_region else "")


def probe_markdown(depth: float | None, force: float, u_node: float, hold: float | None = None,
                   contacts: int | None = None, target: float | None = None) -> str:
    """The probe readout: force [N] (and contact count), the loaded node's |u| [mm], the probe's
    depth [mm] (where it is now, and where it is going while it moves) and a held force [N]."""
    if depth is None:
        where = "lifted"
    else:
        where = f"depth {depth * MM:.1f} mm"
        if target is not None and abs(target - depth) > 5e-5:
            where += f" (moving to {target * MM:.1f} mm)"
    if hold is not None:
        where += f", holding {hold:.3f} N"
    if depth is not None and depth > 0.0 and contacts == 0:
        where += " · no surface contact: the model's contact found no surface inside the probe"
    touching = ("" if contacts is None or depth is None
                else f" ({contacts} surface contact{'' if contacts == 1 else 's'})")
    return (f"Probe force: {force:.3f} N{touching}  \n"
            f"Loaded node |u|: {u_node * MM:.2f} mm  \n"
            f"Probe: {where}")


def patch_markdown(snapshot: dict[str, Any]) -> str | None:
    """The patched model's active patch and switch count, and whether the force is blended across
    a switch (snapshot ``patch``, ``patch_switches``, ``blending``); None for the other models."""
    patch = snapshot.get("patch")
    if patch is None:
        return None
    switches = int(snapshot.get("patch_switches") or 0)
    text = f"Active patch {int(patch)} ({switches} switch{'' if switches == 1 else 'es'})"
    if snapshot.get("blending"):
        text += " · force blended across the switch"
    return text


def stats_markdown(stats: dict[str, Any], viewer_hz: float, haptic: str | None = None) -> str:
    """The loop's statistics: achieved and target rate [Hz], step times [µs], deadline misses,
    real-time priority, the haptic UDP address and the viewer's frame rate."""
    if not stats:
        return "Loop: starting"
    med = float(stats.get("step_median_s", math.nan)) * 1e6
    p999 = float(stats.get("step_p999_s", math.nan)) * 1e6
    text = (f"**Loop rate: {float(stats.get('rate_hz', math.nan)):.0f} Hz** "
            f"(target {float(stats.get('target_hz', math.nan)):.0f} Hz)  \n"
            f"Step median {med:.0f} µs, p99.9 {p999:.0f} µs  \n"
            f"Deadline misses {int(stats.get('deadline_misses', 0))} of {int(stats.get('steps', 0))} steps")
    if "realtime_priority" in stats:
        text += f"  \nReal-time priority: {'SCHED_FIFO' if stats['realtime_priority'] else 'no (normal)'}"
    if haptic is not None:
        udp = stats.get("udp") or {}
        count = udp.get("accepted") if isinstance(udp, dict) else None
        text += f"  \nHaptic UDP: {haptic}" + (f", {int(count)} poses accepted" if count is not None else "")
    return text + f"  \nViewer {viewer_hz:.0f} Hz"
