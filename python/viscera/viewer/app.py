"""The browser viewer: a viser server that shows a running physics loop and lets the mouse push it.

Threads:

* the physics loop steps at haptic rate on its own thread (inside ``RealtimeLoop``);
* :meth:`ViewerApp._update_thread` reads ``snapshot()`` and ``stats()`` at ``gui_hz`` (30 Hz by
  default), recolours and reshapes the surface, runs the force hold and refreshes the plots; it
  only reads the loop and sets the probe, so it never blocks the physics;
* viser's event loop and thread pool run the mouse and GUI callbacks, which pick on the latest
  deformed surface and move the probe.

Units: everything held here is SI; the scene is drawn in millimetres (``MM`` per metre) because
that is what the user reads, and converted back at every callback.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser
import viser.uplot
from numpy.typing import NDArray

from viscera.viewer.colormap import DisplacementColors
from viscera.viewer.picking import Hit, pick, vertex_normals
from viscera.viewer.probe import ForceHold, ProbePlacement, depth_from_drag, place
from viscera.viewer.sources import Catalog, Scenario
from viscera.viewer.timing import RollingHistory, Ticker

#: scene units (mm) per metre
MM = 1000.0
#: how the probe is held after the mouse is released
HOLD_MODES = ("force", "position")
#: plots are refreshed at this rate [Hz] (less often than the surface: they are for reading)
PLOT_HZ = 10.0
#: loop statistics are read at this rate [Hz]
STATS_HZ = 4.0
#: fastest probe motion the viewer commands [m/s]; per frame it also moves at most half the
#: probe's radius, so a penalty contact cannot jump past surface nodes (tunnelling)
PROBE_SPEED = 0.1


@dataclass(frozen=True)
class Readout:
    """What the viewer last displayed (SI): loop ``time`` [s], probe ``force`` magnitude [N], the
    loaded node's ``node_displacement`` [m], the largest surface displacement ``max_displacement``
    [m], push ``depth`` [m] (``None`` without a probe), the force being held ``hold_force`` [N]
    (``None`` unless a force hold runs), and the loop's ``stats()``."""

    time: float
    force: float
    node_displacement: float
    max_displacement: float
    depth: float | None
    hold_force: float | None
    stats: dict[str, Any]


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
        kinds, presets = catalog.available(catalog.kinds), catalog.available(catalog.presets)
        if not kinds or not presets:
            raise ValueError("the catalog offers no model that can be opened: "
                             + "; ".join(w for w in [*catalog.kinds.values(), *catalog.presets.values()] if w))
        self.catalog = catalog
        self._kind = kind or kinds[0]
        self._preset = preset or presets[0]
        for name, options, what in ((self._kind, kinds, "model kind"), (self._preset, presets, "material preset")):
            if name not in options:
                raise ValueError(f"{what} {name!r} is not available; available: {', '.join(options)}")
        self.host, self._port, self.gui_hz = host, port, float(gui_hz)
        self.max_depth, self.push_depth = float(max_depth), float(push_depth)
        self.colors = DisplacementColors(n_bands=n_bands)
        self.history = RollingHistory(2, window_s=history_s)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.server: viser.ViserServer | None = None
        self._scenario: Scenario | None = None
        self._placement: ProbePlacement | None = None
        self._probe_radius = 0.006
        self._hold: ForceHold | None = None
        self._hold_pending = False
        self._commanded: NDArray[np.float64] | None = None  # the probe centre last sent to the loop [m]
        self._commanded_anchor: NDArray[np.float64] | None = None  # the anchor it was started from
        self._last_frame = 0.0
        self._settled = 0  # frames since the commanded probe reached its target
        self._dragging = False
        self._drag_start_mm: NDArray[np.float64] | None = None
        self._positions: NDArray[np.float64] | None = None
        self._normals: NDArray[np.float64] | None = None
        self._last_drawn: NDArray[np.float64] | None = None
        self._last_bands: NDArray[np.int64] | None = None
        self._band_handles: list[Any] = []
        self._readout: Readout | None = None
        self._stats: dict[str, Any] = {}
        self._haptic: str | None = None  # the current loop's haptic UDP address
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

    def start(self) -> None:
        """Opens the first scenario, starts its loop, the web server and the update thread."""
        if self.server is not None:
            raise RuntimeError("the viewer is already running")
        self.server = viser.ViserServer(host=self.host, port=self._port, label="Viscera", verbose=False)
        self.server.scene.set_up_direction("+z")
        self.server.gui.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        self._build_gui()
        self._open(self._kind, self._preset)
        self.server.scene.on_click()(self._on_click)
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
            self._close_scenario()
            if self.catalog.close is not None:
                self.catalog.close()
        if self.server is not None:
            self.server.stop()
            self.server = None

    def readout(self) -> Readout | None:
        """The values of the last frame (``None`` before the first)."""
        return self._readout

    # ---------------------------------------------------------------- scenarios

    def _open(self, kind: str, preset: str) -> None:
        """Replaces the current scenario by ``catalog.open(kind, preset)`` and starts its loop from
        rest (a loop the catalog kept from an earlier visit is reset first)."""
        scenario = self.catalog.open(kind, preset)
        with self._lock:
            self._close_scenario()
            self._scenario, self._kind, self._preset = scenario, kind, preset
            loop = scenario.loop
            loop.set_probe(None)
            loop.reset()
            loop.set_probe_radius(self._probe_radius)
            loop.set_force_scale(float(self._gui["force_scale"].value))
            loop.start()
            haptic = getattr(loop, "udp_address", None)
            self._gui["force_scale"].disabled = haptic is None
            self._haptic = haptic
            self._stats = {}
            self._positions = scenario.geometry.reference.copy()
            self._normals = vertex_normals(self._positions, scenario.geometry.triangles)
            self._placement, self._hold, self._hold_pending, self._dragging = None, None, False, False
            self._commanded = self._commanded_anchor = None
            self.colors.reset()
            self.history.clear()
            self._build_scene(scenario)
            self._gui["title"].content = f"**Viscera** · {scenario.label} · material `{scenario.material}`"

    def _close_scenario(self) -> None:
        if self._scenario is None:
            return
        scenario, self._scenario = self._scenario, None
        try:
            scenario.loop.stop()
        finally:
            if scenario.close is not None:
                scenario.close()

    # ---------------------------------------------------------------- scene

    def _build_scene(self, scenario: Scenario) -> None:
        """(Re)creates the organ's band meshes, the fixed-node markers, the probe and the camera."""
        assert self.server is not None
        scene = self.server.scene
        for h in self._band_handles:
            h.remove()
        self._band_handles = []
        g = scenario.geometry
        x_mm = g.reference * MM
        for b in range(self.colors.n_bands):
            h = scene.add_mesh_simple(
                f"/organ/band_{b:02d}", vertices=x_mm[:3], faces=np.array([[0, 1, 2]]),
                # flat: each band is its own mesh, so smooth normals would break at band edges
                color=tuple(int(c) for c in self.colors.band_colors[b]), side="double", visible=False,
                flat_shading=True,
                cast_shadow=False, receive_shadow=False,
            )
            h.on_drag("left")(self._on_drag)
            self._band_handles.append(h)
        self._last_drawn, self._last_bands = None, None
        size_mm = g.size * MM
        if len(g.fixed):
            scene.add_point_cloud("/fixed", points=(g.fixed * MM).astype(np.float32), colors=(220, 40, 40),
                                  point_size=max(0.004 * size_mm, 0.5), point_shape="circle")
        else:
            scene.add_point_cloud("/fixed", points=np.zeros((1, 3), np.float32), colors=(220, 40, 40),
                                  point_size=0.1, visible=False)
        if len(g.trained):
            scene.add_point_cloud("/trained", points=(g.trained * MM).astype(np.float32), colors=(255, 255, 255),
                                  point_size=max(0.003 * size_mm, 0.4), point_shape="circle")
        else:
            scene.add_point_cloud("/trained", points=np.zeros((1, 3), np.float32), colors=(255, 255, 255),
                                  point_size=0.1, visible=False)
        self._probe = scene.add_icosphere("/probe", radius=self._probe_radius * MM, color=(240, 240, 245),
                                          subdivisions=3, visible=False, cast_shadow=False)
        centre = 0.5 * (g.reference.min(axis=0) + g.reference.max(axis=0)) * MM
        cam = self.server.initial_camera
        cam.look_at = tuple(centre)
        cam.position = tuple(centre + np.array([0.2, -0.75, 0.55]) * size_mm)
        cam.near, cam.far = max(size_mm * 1e-3, 0.1), size_mm * 50.0
        for client in self.server.get_clients().values():
            client.camera.look_at = tuple(centre)
            client.camera.position = tuple(centre + np.array([0.2, -0.75, 0.55]) * size_mm)
        self._draw(g.reference, np.zeros(len(g.reference)))

    def _draw(self, x: NDArray[np.float64], u_mm: NDArray[np.float64]) -> None:
        """Sends the surface at positions ``x`` [m] coloured by nodal |u| ``u_mm`` [mm]: one mesh per
        colour band, each with only the vertices its triangles use."""
        assert self._scenario is not None and self.server is not None
        tri = self._scenario.geometry.triangles
        face_bands = self.colors.bands(u_mm[tri].mean(axis=1))
        moved = self._last_drawn is None or float(np.max(np.abs(x - self._last_drawn))) > 1e-7
        if not moved and self._last_bands is not None and np.array_equal(face_bands, self._last_bands):
            return
        x_mm = (x * MM).astype(np.float32)
        with self.server.atomic():
            for b, h in enumerate(self._band_handles):
                faces = tri[face_bands == b]
                if len(faces) == 0:
                    if h.visible:
                        h.visible = False
                    continue
                nodes, local = np.unique(faces, return_inverse=True)
                h.vertices = x_mm[nodes]
                h.faces = local.reshape(-1, 3).astype(np.uint32)
                if not h.visible:
                    h.visible = True
        self._last_drawn, self._last_bands = x.copy(), face_bands

    # ---------------------------------------------------------------- GUI

    def _build_gui(self) -> None:
        assert self.server is not None
        gui = self.server.gui
        c = self.catalog
        g: dict[str, Any] = {}
        g["title"] = gui.add_markdown("**Viscera**")
        # the loop's rate and the colour scale first: they must be on screen without scrolling
        g["stats"] = gui.add_markdown("Loop: starting")
        g["help"] = gui.add_markdown(
            "Press on the organ and drag to push (further is deeper). On release the probe holds "
            "its force (creep) or its position (relaxation). Red dots: the fixed ends; white dots "
            "(where shown): the region the reduced model was trained on; push there, elsewhere "
            "its error is large.")
        g["colorbar"] = gui.add_html(self.colors.colorbar_html())
        with gui.add_folder("Probe"):
            g["probe_text"] = gui.add_markdown(self._probe_markdown(None, 0.0, 0.0))
            g["depth"] = gui.add_slider("Push depth [mm]", 0.0, self.max_depth * MM, 0.1, self.push_depth * MM,
                                        hint="How far the probe is pushed in along the inverse surface normal.")
            g["radius"] = gui.add_slider("Probe radius [mm]", 1.0, 20.0, 0.5, self._probe_radius * MM)
            g["hold"] = gui.add_dropdown("Hold after release", HOLD_MODES, initial_value=HOLD_MODES[0],
                                         hint="force: keep the force of the release (the tissue creeps); "
                                              "position: keep the probe still (the force relaxes).")
            g["lift"] = gui.add_button("Lift probe")
        with gui.add_folder("Model"):
            kinds = list(c.kinds)
            kind_reasons = [w for w in c.kinds.values() if w]
            g["kind"] = gui.add_dropdown("Model", kinds, initial_value=self._kind,
                                         disabled=len(c.available(c.kinds)) < 2,
                                         hint=" ".join(kind_reasons) or "Reduced (real-time) or full model.")
            presets = c.available(c.presets)
            missing = [f"{k}: {w}" for k, w in c.presets.items() if w]
            g["preset"] = gui.add_dropdown("Material", presets, initial_value=self._preset,
                                           disabled=len(presets) < 2,
                                           hint="Presets with a reduced model. " + " ".join(missing))
            if missing:
                g["missing"] = gui.add_markdown("Other presets: " + "; ".join(missing))
            g["force_scale"] = gui.add_slider("Haptic force scale [x]", 0.1, 5.0, 0.1, 1.0, disabled=True,
                                              hint="Factor on the force sent to a haptic device over UDP "
                                                   "(serve --udp); the physics and the readout are unaffected.")
            g["reset"] = gui.add_button("Reset")
        series_t = viser.uplot.Series(label="t [s]")
        empty = (np.zeros(1), np.zeros(1))
        g["force_plot"] = gui.add_uplot(
            empty, (series_t, viser.uplot.Series(label="|F| [N]", stroke="#d62728", width=2)),
            title="Probe force [N]", scales={"x": viser.uplot.Scale(time=False, auto=True)}, aspect=2.2)
        g["disp_plot"] = gui.add_uplot(
            empty, (series_t, viser.uplot.Series(label="|u| [mm]", stroke="#1f77b4", width=2)),
            title="Loaded node |u| [mm]", scales={"x": viser.uplot.Scale(time=False, auto=True)}, aspect=2.2)
        self._gui = g

        g["depth"].on_update(self._on_depth)
        g["radius"].on_update(self._on_radius)
        g["hold"].on_update(self._on_hold_mode)
        g["lift"].on_click(lambda _: self.lift())
        g["force_scale"].on_update(self._on_force_scale)
        g["reset"].on_click(lambda _: self.reset())
        g["preset"].on_update(self._on_preset)
        g["kind"].on_update(self._on_kind)

    @staticmethod
    def _probe_markdown(depth: float | None, force: float, u_node: float, hold: float | None = None) -> str:
        where = "lifted" if depth is None else f"depth {depth * MM:.1f} mm"
        if hold is not None:
            where += f", holding {hold:.3f} N"
        return (f"Probe force: {force:.3f} N  \n"
                f"Loaded node |u|: {u_node * MM:.2f} mm  \n"
                f"Probe: {where}")

    @staticmethod
    def _stats_markdown(stats: dict[str, Any], viewer_hz: float, haptic: str | None = None) -> str:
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

    # ---------------------------------------------------------------- actions

    def place_probe(self, hit: Hit, depth: float) -> None:
        """Places the probe on the surface node nearest to ``hit`` (the loaded node; on the current
        surface, metres), along that node's inverse normal, pushed to ``depth`` [m].

        The loop's contact acts on surface nodes, so a probe put down between nodes that are
        further apart than its radius would sink in without touching any; snapping to the node
        makes every push load at least that node (the paper's single-node load at a small radius).
        """
        with self._lock:
            self._hold, self._hold_pending = None, False
            point, normal = hit.point, hit.normal
            if self._positions is not None and self._normals is not None and 0 <= hit.node < len(self._positions):
                point, normal = self._positions[hit.node], self._normals[hit.node]
            self._placement = place(point, normal, self._probe_radius, 0.0, hit.node).with_depth(depth, self.max_depth)
            self._send_probe()

    def push_to(self, depth: float) -> None:
        """Sets the current probe's push depth [m] (no effect without a probe)."""
        with self._lock:
            if self._placement is None:
                return
            self._placement = self._placement.with_depth(depth, self.max_depth)
            self._send_probe()

    def lift(self) -> None:
        """Removes the probe from the tissue."""
        with self._lock:
            self._placement, self._hold, self._hold_pending = None, None, False
            self._commanded = None
            if self._scenario is not None:
                self._scenario.loop.set_probe(None)

    def reset(self) -> None:
        """Lifts the probe, resets the loop's state and time, clears the plots and the colour range."""
        with self._lock:
            self.lift()
            if self._scenario is not None:
                self._scenario.loop.reset()
            self.colors.reset()
            self.history.clear()
            self._gui["colorbar"].content = self.colors.colorbar_html()

    def _send_probe(self) -> None:
        """A new target for the probe: a new anchor starts touching the surface there; the update
        thread then slews the probe to the target (see :data:`PROBE_SPEED`)."""
        assert self._placement is not None and self._scenario is not None
        p = self._placement
        touching = p.anchor + p.normal * p.radius
        if self._commanded is None or self._commanded_anchor is not p.anchor:
            self._commanded, self._commanded_anchor = touching, p.anchor
            self._scenario.loop.set_probe(_vec(touching))

    def _slew_probe(self, dt: float) -> None:
        """Moves the commanded probe towards its target by at most PROBE_SPEED dt and r / 2."""
        p = self._placement
        if p is None or self._commanded is None or self._scenario is None:
            return
        step = p.center - self._commanded
        dist = float(np.linalg.norm(step))
        if dist == 0.0:
            return
        limit = min(PROBE_SPEED * dt, 0.5 * p.radius)
        self._commanded = p.center.copy() if dist <= limit else self._commanded + step * (limit / dist)
        self._scenario.loop.set_probe(_vec(self._commanded))

    def _release(self) -> None:
        """End of a push (drag released, click, slider): the chosen hold starts with the next frame
        that measures a force (the loop needs a step or two to answer a new probe position)."""
        with self._lock:
            self._dragging = False
            self._hold = None
            self._hold_pending = self._placement is not None and self._gui["hold"].value == "force"

    # ---------------------------------------------------------------- callbacks

    def _pick_ray(self, origin_mm: Any, direction: Any) -> Hit | None:
        with self._lock:
            if self._positions is None or self._scenario is None:
                return None
            x, normals, tri = self._positions, self._normals, self._scenario.geometry.triangles
        return pick(np.asarray(origin_mm) / MM, direction, x, tri, normals)

    def _on_click(self, event: viser.SceneClickEvent) -> None:
        hit = self._pick_ray(event.ray_origin, event.ray_direction)
        if hit is None or self._dragging:
            return
        self.place_probe(hit, float(self._gui["depth"].value) / MM)
        self._release()

    async def _on_drag(self, event: Any) -> None:
        # async: viser awaits these on its event loop, so start/update/end arrive in order
        start_mm = np.asarray(event.start_position, dtype=np.float64)
        if event.phase == "start":
            cam = np.asarray(event.client.camera.position, dtype=np.float64)
            hit = self._pick_ray(cam, start_mm - cam)
            if hit is None:  # the grab point is on the mesh, so only round-off gets here
                hit = self._nearest(start_mm / MM)
            with self._lock:
                self._dragging = True
                self._drag_start_mm = start_mm
            self.place_probe(hit, 0.0)
        elif event.phase == "update" and self._drag_start_mm is not None:
            depth = depth_from_drag(self._drag_start_mm, event.end_position) / MM
            self.push_to(depth)
            with self._lock:
                if self._placement is not None:
                    self._gui["depth"].value = round(self._placement.depth * MM, 1)
        elif event.phase == "end":
            self._drag_start_mm = None
            self._release()

    def _nearest(self, point: NDArray[np.float64]) -> Hit:
        with self._lock:
            assert self._positions is not None and self._normals is not None
            k = int(np.argmin(np.linalg.norm(self._positions - point, axis=1)))
            return Hit(point=self._positions[k].copy(), triangle=-1, node=k, normal=self._normals[k].copy(),
                       distance=0.0)

    def _on_depth(self, event: Any) -> None:
        if event.client is None:  # set by the viewer itself while dragging
            return
        self.push_to(float(event.target.value) / MM)
        self._release()

    def _on_radius(self, event: Any) -> None:
        with self._lock:
            self._probe_radius = float(event.target.value) / MM
            if self._scenario is not None:
                self._scenario.loop.set_probe_radius(self._probe_radius)
            self._probe.radius = self._probe_radius * MM
            if self._placement is not None:
                self._placement = place(self._placement.anchor, self._placement.normal, self._probe_radius,
                                        self._placement.depth, self._placement.node)
                self._send_probe()

    def _on_hold_mode(self, _: Any) -> None:
        self._release()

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

    def _switch(self, kind: str, preset: str, client: viser.ClientHandle | None) -> None:
        try:
            self._open(kind, preset)
        except Exception as e:  # noqa: BLE001 - shown to the user; the old scenario keeps running
            if client is not None:
                client.add_notification("Cannot open that model", str(e), color="red", auto_close_seconds=8.0)
            self._gui["preset"].value, self._gui["kind"].value = self._preset, self._kind

    def _set_text(self, key: str, content: str) -> None:
        """Updates a markdown element only when its text changed (each update re-renders the panel
        in every browser)."""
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
            if scenario is None:
                return
            snap = scenario.loop.snapshot()
            if stats:
                self._stats = dict(scenario.loop.stats())
            g = scenario.geometry
            x = g.full_field(snap["surface_positions"], g.reference)
            u = g.full_field(snap["displacement"])
            force = float(np.linalg.norm(np.asarray(snap["probe_force"], dtype=np.float64)))
            u_mm = np.linalg.norm(u, axis=1) * MM
            self._positions = x
            self._normals = vertex_normals(x, g.triangles)
            p = self._placement
            now = time.monotonic()
            # the real frame time (a late frame may move further), but never a big jump
            self._slew_probe(min(now - self._last_frame, 0.1) if self._last_frame else 1.0 / self.gui_hz)
            self._last_frame = now
            arrived = p is not None and self._commanded is not None and bool(np.allclose(self._commanded, p.center))
            self._settled = self._settled + 1 if arrived else 0
            # the hold's target is the force once the probe has reached its depth and the loop has
            # answered it (two frames later), not a force measured on the way in
            if (self._hold_pending and p is not None and not self._dragging and self._settled >= 3
                    and force > 0.0 and p.depth > 0.0):
                self._hold, self._hold_pending = ForceHold(force, p.depth), False
            elif p is not None and self._hold is not None and not self._dragging:
                self._placement = p = p.with_depth(self._hold.step(p.depth, force), self.max_depth)
                self._send_probe()
            if self.colors.expand(u_mm):
                self._gui["colorbar"].content = self.colors.colorbar_html()
            self._draw(x, u_mm)
            if p is not None and self._commanded is not None:
                self._probe.position = tuple(self._commanded * MM)
                if not self._probe.visible:
                    self._probe.visible = True
            elif self._probe.visible:
                self._probe.visible = False
            u_node = float(np.linalg.norm(u[p.node])) if p is not None else 0.0
            t = float(snap["time"])
            self.history.append(t, force, u_node * MM)
            self._readout = Readout(time=t, force=force, node_displacement=u_node,
                                    max_displacement=float(u_mm.max()) / MM if u_mm.size else 0.0,
                                    depth=None if p is None else p.depth,
                                    hold_force=None if self._hold is None else self._hold.target_n, stats=self._stats)
            self._set_text("probe_text", self._probe_markdown(None if p is None else p.depth, force, u_node,
                                                              self._readout.hold_force))
            if stats:
                self._set_text("stats", self._stats_markdown(self._stats, viewer_hz, self._haptic))
            if plots and len(self.history) >= 2:
                t_s, f_n, u_hist = self.history.arrays()
                self._gui["force_plot"].data = (t_s, f_n)
                self._gui["disp_plot"].data = (t_s, u_hist)
            self.frames += 1


def _vec(x: NDArray[np.float64]) -> list[float]:
    """A probe position as the loops take it (the native loop wants a sequence of 3 floats)."""
    return [float(v) for v in np.asarray(x, dtype=np.float64).reshape(3)]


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
