"""The browser viewer: a viser server that shows a running physics loop and lets the mouse push it.

This module puts the parts together; each concern has its own module: the panel's layout and
texts (:mod:`~viscera.viewer.panel`), the probe's handling (:mod:`~viscera.viewer.interaction`),
the scene and camera (:mod:`~viscera.viewer.scene`), colouring (:mod:`~viscera.viewer.colormap`,
:mod:`~viscera.viewer.indicator`), the plots (:mod:`~viscera.viewer.plots`) and model switching
(:mod:`~viscera.viewer.switching`).

Threads:

* the physics loop steps at haptic rate on its own thread (inside ``RealtimeLoop``);
* :meth:`ViewerApp._update_thread` reads ``snapshot()`` and ``stats()`` at ``gui_hz`` (30 Hz by
  default), recolours and reshapes the surface, runs the force hold and refreshes the plots; it
  only reads the loop and sets the probe, so it never blocks the physics;
* viser's event loop and thread pool run the mouse and GUI callbacks, which pick on the latest
  deformed surface and move the probe.

When the last browser disconnects the probe is lifted (a hold must not keep pushing an organ
nobody watches). Units: everything held here is SI; the scene is drawn in millimetres (``MM`` per
metre) because that is what the user reads, and converted back at every callback.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser
from numpy.typing import NDArray

from viscera.viewer.colormap import DisplacementColors, ErrorColors
from viscera.viewer.indicator import NOT_AVAILABLE, ErrorReading, badge_html, read_error
from viscera.viewer.interaction import ProbeControl
from viscera.viewer.panel import COLOUR_BY, build_panel, hint_markdown, patch_markdown, probe_markdown, stats_markdown
from viscera.viewer.picking import Hit, vertex_normals
from viscera.viewer.plots import PLOT_HZ
from viscera.viewer.scene import MM, OrganScene
from viscera.viewer.sources import Catalog, Scenario
from viscera.viewer.switching import ModelSwitcher
from viscera.viewer.timing import Ticker

#: loop statistics are read at this rate [Hz]
STATS_HZ = 4.0


@dataclass(frozen=True)
class Readout:
    """What the viewer last displayed (SI): loop ``time`` [s], probe ``force`` magnitude [N], the
    loaded node's ``node_displacement`` [m], the largest surface displacement ``max_displacement``
    [m], the probe's ``depth`` [m] where it is now (``None`` without a probe) and
    ``target_depth`` [m] where it is going, the surface nodes in ``contacts``, the force being held
    ``hold_force`` [N] (``None`` unless a force hold runs), the model's ``error_estimate`` and
    ``error_flag`` (``None`` when the model reports none), and the loop's ``stats()``."""

    time: float
    force: float
    node_displacement: float
    max_displacement: float
    depth: float | None
    hold_force: float | None
    stats: dict[str, Any]
    target_depth: float | None = None
    contacts: int = 0
    error_estimate: float | None = None
    error_flag: bool | None = None


class ViewerApp:
    """Serves the viewer for the scenarios of ``catalog`` at ``http://host:port``.

    ``kind`` and ``preset`` choose the first scenario (default: the first available of each);
    ``gui_hz`` is the update rate [Hz]; ``max_depth`` the deepest push [m]; ``push_depth`` the depth
    of a plain click [m]; ``n_bands`` the colour bands of |u|. Use as a context manager, or call
    :meth:`start` and :meth:`stop`.
    """

    def __init__(
        self,
        catalog: Catalog,
        *,
        kind: str | None = None,
        preset: str | None = None,
        host: str = "127.0.0.1",
        port: int = 8080,
        gui_hz: float = 30.0,
        max_depth: float = 0.03,
        push_depth: float = 0.005,
        n_bands: int = 12,
        history_s: float = 10.0,
    ):
        self.models = ModelSwitcher(catalog, kind, preset)
        self.catalog = catalog
        self.host, self._port, self.gui_hz = host, port, float(gui_hz)
        self.max_depth, self.push_depth, self.history_s = float(max_depth), float(push_depth), float(history_s)
        self.colors = DisplacementColors(n_bands=n_bands)
        self.error_colors = ErrorColors(n_bands=n_bands)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.server: viser.ViserServer | None = None
        self._gui: dict[str, Any] = {}
        self.probe = ProbeControl(self._gui, self._lock, self.max_depth, radius=0.006)
        self.scene: OrganScene | None = None
        self.plots: Any = None
        self._readout: Readout | None = None
        self._stats: dict[str, Any] = {}
        self._haptic: str | None = None  # the current loop's haptic UDP address
        self._colorbar_key: tuple[Any, ...] | None = None
        self._last_frame = 0.0
        self.frames = 0
        """Number of viewer frames drawn so far."""

    # ---------------------------------------------------------------- lifecycle

    def __enter__(self) -> ViewerApp:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def url(self) -> str:
        """The address to open in a browser."""
        if self.server is None:
            raise RuntimeError("the viewer is not running; call start() first")
        return f"http://{self.host}:{self.server.get_port()}"

    @property
    def haptic_address(self) -> str | None:
        """The "host:port" the shown loop serves haptic devices on over UDP, or ``None``."""
        return self._haptic

    @property
    def _scenario(self) -> Scenario | None:
        return self.models.scenario

    @property
    def _kind(self) -> str:
        return self.models.kind

    @property
    def _preset(self) -> str:
        return self.models.preset

    def start(self) -> None:
        """Opens the first scenario, starts its loop, the web server and the update thread."""
        if self.server is not None:
            raise RuntimeError("the viewer is already running")
        self.server = viser.ViserServer(host=self.host, port=self._port, label="Viscera", verbose=False)
        self.server.scene.set_up_direction("+z")
        self.server.gui.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        self.scene = OrganScene(self.server, self.colors.n_bands)
        self._build_gui()
        self._open(self.models.kind, self.models.preset)
        self.server.scene.on_click()(self.probe.on_click)
        self.server.on_client_disconnect(self._on_disconnect)
        self._stop.clear()
        self._thread = threading.Thread(target=self._update_thread, name="viscera-viewer", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stops the update thread, the loop and the web server (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        with self._lock:
            self.models.close()
        if self.server is not None:
            self.server.stop()
            self.server = None

    def readout(self) -> Readout | None:
        """The values of the last frame (``None`` before the first)."""
        return self._readout

    # ---------------------------------------------------------------- scenarios

    def _open(self, kind: str, preset: str) -> None:
        """Shows ``(kind, preset)``: its loop from rest, its surface, a fresh panel state."""
        assert self.scene is not None
        with self._lock:
            scenario = self.models.open(kind, preset, probe_radius=self.probe.radius,
                                        force_scale=float(self._gui["force_scale"].value))
            haptic = getattr(scenario.loop, "udp_address", None)
            self._gui["force_scale"].disabled = haptic is None
            self._haptic = haptic
            self._stats = {}
            g = scenario.geometry
            positions = g.reference.copy()
            self.probe.attach(scenario.loop, positions, vertex_normals(positions, g.triangles), g.triangles)
            self.colors.reset()
            self.plots.clear()
            self._colorbar_key = None
            self.scene.build(g, self.colors, self.probe.radius, self.probe.on_drag)
            self.scene.draw(g.reference, g.triangles, np.zeros(len(g.triangles), np.int64), self.colors.band_colors)
            self._gui["title"].content = f"**Viscera** · {scenario.label} · material `{scenario.material}`"
            self._gui["hint"].content = hint_markdown(len(g.trained) > 0)

    def _switch(self, kind: str, preset: str, client: viser.ClientHandle | None) -> None:
        try:
            self._open(kind, preset)
        except Exception as e:  # noqa: BLE001 - shown to the user; the old scenario keeps running
            if client is not None:
                client.add_notification("Cannot open that model", str(e), color="red", auto_close_seconds=8.0)
            self._gui["preset"].value, self._gui["kind"].value = self._preset, self._kind

    # ---------------------------------------------------------------- GUI

    def _build_gui(self) -> None:
        assert self.server is not None
        g, self.plots = build_panel(self.server, self.catalog, kind=self.models.kind, preset=self.models.preset,
                                    max_depth=self.max_depth, push_depth=self.push_depth,
                                    probe_radius=self.probe.radius, scale=self.colors, history_s=self.history_s)
        self._gui.update(g)
        g["depth"].on_update(self.probe.on_depth)
        g["radius"].on_update(self._on_radius)
        g["hold"].on_update(lambda _: self.probe.release())
        g["lift"].on_click(lambda _: self.lift())
        g["reset"].on_click(lambda _: self.reset())
        g["force_scale"].on_update(self._on_force_scale)
        g["preset"].on_update(self._on_preset)
        g["kind"].on_update(self._on_kind)
        g["lock_scale"].on_update(lambda e: self.colors.lock(bool(e.target.value)))
        g["colour_by"].on_update(self._on_colour_by)

    # ---------------------------------------------------------------- actions

    def place_probe(self, hit: Hit, depth: float) -> None:
        """Places the probe at ``hit`` (on the current surface, metres), pushed to ``depth`` [m]
        (see :meth:`ProbeControl.place_probe`)."""
        self.probe.place_probe(hit, depth)

    def push_to(self, depth: float) -> None:
        """Sets the current probe's push depth [m] (no effect without a probe)."""
        self.probe.push_to(depth)

    def lift(self) -> None:
        """Removes the probe from the tissue."""
        self.probe.lift()

    def reset(self) -> None:
        """Lifts the probe, resets the loop's state and time, clears the plots and the colour range."""
        with self._lock:
            self.probe.lift()
            if self._scenario is not None:
                self._scenario.loop.reset()
            self.colors.reset()
            self.plots.clear()
            self._colorbar_key = None

    # ---------------------------------------------------------------- callbacks

    def _on_click(self, event: viser.SceneClickEvent) -> None:
        self.probe.on_click(event)

    async def _on_drag(self, event: Any) -> None:
        await self.probe.on_drag(event)

    def _on_radius(self, event: Any) -> None:
        with self._lock:
            self.probe.set_radius(float(event.target.value) / MM)
            if self.scene is not None:
                self.scene.set_probe_radius(self.probe.radius)

    def _on_force_scale(self, event: Any) -> None:
        with self._lock:
            if self._scenario is not None:
                self._scenario.loop.set_force_scale(float(event.target.value))

    def _on_preset(self, event: Any) -> None:
        if event.target.value != self._preset:
            self._switch(self._kind, str(event.target.value), event.client)

    def _on_kind(self, event: Any) -> None:
        if event.target.value != self._kind:
            self._switch(str(event.target.value), self._preset, event.client)

    def _on_colour_by(self, event: Any) -> None:
        r = self._readout
        if event.target.value != COLOUR_BY[0] and (r is None or r.error_estimate is None):
            if event.client is not None:
                event.client.add_notification("Error estimate", f"The error estimate is {NOT_AVAILABLE}.",
                                              color="yellow", auto_close_seconds=6.0)
            event.target.value = COLOUR_BY[0]

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        """The last browser went away: lift the probe, so no hold keeps pushing."""
        if self.server is None:
            return
        others = [cid for cid in self.server.get_clients() if cid != client.client_id]
        if not others:
            self.probe.lift()

    def _set_text(self, key: str, content: str) -> None:
        """Updates a markdown or HTML element only when its text changed (each update re-renders
        the panel in every browser)."""
        handle = self._gui[key]
        if handle.content != content:
            handle.content = content

    # ---------------------------------------------------------------- update thread

    def _update_thread(self) -> None:
        ticker = Ticker(self.gui_hz)
        last_plot = last_stats = -math.inf
        rate_t0, rate_frames, viewer_hz = time.monotonic(), 0, 0.0
        while ticker.wait(self._stop):
            try:
                now = time.monotonic()
                self._frame(plots=now - last_plot >= 1.0 / PLOT_HZ, stats=now - last_stats >= 1.0 / STATS_HZ,
                            viewer_hz=viewer_hz)
                if now - last_plot >= 1.0 / PLOT_HZ:
                    last_plot = now
                if now - last_stats >= 1.0 / STATS_HZ:
                    last_stats = now
                rate_frames += 1
                if now - rate_t0 >= 1.0:
                    viewer_hz, rate_t0, rate_frames = rate_frames / (now - rate_t0), now, 0
            except Exception as e:  # noqa: BLE001 - keep the viewer alive, say what went wrong
                if self.server is not None:
                    self._gui["stats"].content = f"Viewer error: {type(e).__name__}: {e}"
                self._stop.wait(1.0)

    def _frame(self, plots: bool, stats: bool, viewer_hz: float) -> None:
        """One viewer frame: read the loop, hold the force, draw, refresh text and plots."""
        with self._lock:
            scenario = self._scenario
            if scenario is None or self.scene is None:
                return
            snap = scenario.loop.snapshot()
            if stats:
                self._stats = dict(scenario.loop.stats())
            g = scenario.geometry
            x = g.full_field(snap["surface_positions"], g.reference)
            u = g.full_field(snap["displacement"])
            force = float(np.linalg.norm(np.asarray(snap["probe_force"], dtype=np.float64)))
            contacts = int(snap.get("contacts", 0) or 0)
            u_mm = np.linalg.norm(u, axis=1) * MM
            try:
                error = read_error(snap, g.n_moving)
            except ValueError as e:  # malformed: say so, draw nothing made up
                error = None
                self._set_text("badge", f'<div style="padding:2px 12px;color:#c62828">Error estimate: {e}</div>')
            else:
                self._set_text("badge", badge_html(error))
            p = self.probe
            p.positions, p.normals = x, vertex_normals(x, g.triangles)
            now = time.monotonic()
            # the real frame time (a late frame may move further), but never a big jump
            dt = min(now - self._last_frame, 0.1) if self._last_frame else 1.0 / self.gui_hz
            self._last_frame = now
            p.frame(force, dt)
            self._colour(x, u_mm, error, dt, snap)
            placement = p.placement
            self.scene.show_probe(p.commanded if placement is not None else None,
                                  None if placement is None else placement.normal, p.radius)
            u_node = float(np.linalg.norm(u[placement.node])) if placement is not None else 0.0
            t = float(snap["time"])
            self.plots.append(t, force, u_node * MM)
            depth = p.commanded_depth
            self._readout = Readout(
                time=t, force=force, node_displacement=u_node,
                max_displacement=float(u_mm.max()) / MM if u_mm.size else 0.0, depth=depth,
                hold_force=None if p.hold is None else p.hold.target_n, stats=self._stats,
                target_depth=None if placement is None else placement.depth, contacts=contacts,
                error_estimate=None if error is None else error.estimate, error_flag=None if error is None else error.flag)
            text = probe_markdown(depth, force, u_node, self._readout.hold_force, contacts, self._readout.target_depth)
            source = snap.get("force_source")
            if self._kind == "full" and source in FORCE_SOURCE_TEXT:  # busy: what a device gets meanwhile
                text += "  \n" + FORCE_SOURCE_TEXT[source]
            if (patch := patch_markdown(snap)) is not None:  # a patched model: where it is
                text += "  \n" + patch
            self._set_text("probe_text", text)
            if stats:
                self._set_text("stats", stats_markdown(self._stats, viewer_hz, self._haptic))
            if plots:
                self.plots.refresh()
            self.frames += 1

    def _colour(self, x: NDArray[np.float64], u_mm: NDArray[np.float64], error: ErrorReading | None,
                dt: float, snap: dict[str, Any] | None = None) -> None:
        """Colours the surface by |u| (range following the field) or by the error estimate; when
        the step is flagged, the contact region (faces within 2.5 probe radii of the probe
        centre) or, without a probe, the whole organ is drawn in the flag colour."""
        assert self._scenario is not None and self.scene is not None
        tri = self._scenario.geometry.triangles
        by_error = (self._gui["colour_by"].value != COLOUR_BY[0] and error is not None
                    and error.estimate is not None)
        if by_error:
            assert error is not None
            scale = self.error_colors
            per_row = (np.full(len(x), error.estimate) if error.per_row is None
                       else self._scenario.geometry.full_field(np.repeat(error.per_row[:, None], 3, axis=1))[:, 0])
            face_values = 100.0 * per_row[tri].mean(axis=1)
        else:
            scale = self.colors
            self.colors.follow(u_mm, dt)
            face_values = u_mm[tri].mean(axis=1)
        key = (scale.title, scale.vmax_mm)
        if key != self._colorbar_key:
            self._gui["colorbar"].content = scale.colorbar_html()
            self._colorbar_key = key
        bands = np.asarray(scale.bands(face_values), dtype=np.int64)
        if error is not None and error.flag:
            bands = bands.copy()
            bands[flagged_faces(x, tri, (snap or {}).get("probe"), float((snap or {}).get("probe_radius") or 0.0))] \
                = self.scene.n_bands
        self.scene.draw(x, tri, bands, scale.band_colors)


#: the probe readout's line when a haptic device does not get the loop's latest step
FORCE_SOURCE_TEXT = {
    "reduced": "Haptic force: the reduced model's (the full step is busy)",
    "held": "Haptic force: the last one, held (the step is busy)",
}


def flagged_faces(x: NDArray[np.float64], triangles: NDArray[np.int64], probe: Any, radius: float
                  ) -> NDArray[np.bool_]:
    """The faces drawn as flagged: those whose centroid lies within 2.5 ``radius`` [m] of the
    ``probe`` centre (the contact region), or every face without a probe."""
    if probe is None or radius <= 0.0:
        return np.ones(len(triangles), dtype=bool)
    centroids = x[triangles].mean(axis=1)
    return np.linalg.norm(centroids - np.asarray(probe, dtype=np.float64), axis=1) <= 2.5 * radius


def run_viewer(app: ViewerApp, *, open_browser: bool = True, report_every_s: float = 5.0,
               stream: Any = None, stop: threading.Event | None = None) -> int:
    """Starts ``app``, prints its URL and, every ``report_every_s`` seconds, the loop's achieved
    rate; runs until Ctrl-C (or until ``stop`` is set), then stops everything cleanly. Returns 0."""
    import sys
    import webbrowser

    out = stream or sys.stdout
    stop = stop or threading.Event()
    app.start()
    try:
        print(f"Viscera viewer: {app.url}", file=out, flush=True)
        if app.haptic_address is not None:
            print(f"  haptic UDP server: {app.haptic_address} (docs/haptics-protocol.md)", file=out, flush=True)
        print("  press on the organ and drag to push it; Ctrl-C stops", file=out, flush=True)
        if open_browser:
            threading.Thread(target=webbrowser.open, args=(app.url,), daemon=True).start()
        while not stop.wait(report_every_s):
            r = app.readout()
            if r is not None and r.stats:
                s = r.stats
                print(f"  loop {float(s.get('rate_hz', math.nan)):.0f} Hz (target {float(s.get('target_hz', math.nan)):.0f}), "
                      f"step median {float(s.get('step_median_s', math.nan)) * 1e6:.0f} us, "
                      f"p99.9 {float(s.get('step_p999_s', math.nan)) * 1e6:.0f} us, "
                      f"misses {int(s.get('deadline_misses', 0))}; probe force {r.force:.3f} N",
                      file=out, flush=True)
    except KeyboardInterrupt:
        print("stopping the viewer", file=out, flush=True)
    finally:
        app.stop()
    return 0
