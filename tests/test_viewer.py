"""Unit tests of the viewer: colour scale, picking, pacing, probe control, surface bookkeeping,
and the app itself (server side, without a browser) on the real loop over a small saved reduced
model (tests/viewer_support.py). The app tests assert physics, not timing: the machine may be
loaded, so every wait is generous and no rate or delay is checked."""

from __future__ import annotations

import asyncio
import socket
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from viewer_support import TOP_CENTRE, box_model
from viscera.viewer.colormap import DisplacementColors, colormap_rgb, nice_ceiling
from viscera.viewer.picking import pick, ray_triangle_distances, vertex_normals
from viscera.viewer.probe import ForceHold, depth_from_drag, place, push_stiffness
from viscera.viewer.sources import SurfaceGeometry
from viscera.viewer.timing import RollingHistory, Ticker


# ----------------------------------------------------------------------------- colour map

@pytest.mark.parametrize("x, expected", [(0.3, 0.5), (1.0, 1.0), (1.01, 2.0), (2.2, 2.5), (3.0, 5.0), (7.0, 10.0),
                                         (0.012, 0.02), (1234.0, 2000.0)])
def test_nice_ceiling_is_the_next_1_2_2p5_5_step(x, expected):
    assert nice_ceiling(x) == pytest.approx(expected)


def test_nice_ceiling_rejects_non_positive():
    with pytest.raises(ValueError, match="positive"):
        nice_ceiling(0.0)


def test_colour_range_follows_the_field_up_at_once_and_down_smoothly():
    c = DisplacementColors(n_bands=10, initial_max_mm=1.0, decay_s=1.0)
    assert not c.follow([0.2, 0.9], dt_s=0.03) and c.vmax_mm == 1.0
    assert c.follow([3.1], dt_s=0.03) and c.vmax_mm == 5.0  # up at once
    assert not c.follow([0.1], dt_s=0.03) and c.vmax_mm == 5.0  # not every frame
    for _ in range(300):  # 9 s at a tenth of the deep push: the range comes down to that
        c.follow([0.3], dt_s=0.03)
    assert c.vmax_mm == 0.5
    c.lock()
    assert not c.follow([40.0], dt_s=0.03) and not c.expand([40.0]) and c.vmax_mm == 0.5
    c.lock(False)
    assert c.follow([40.0], dt_s=0.03) and c.vmax_mm == 50.0
    for _ in range(2000):  # at rest the range stops at its floor, it does not show round-off
        c.follow([0.0], dt_s=0.03)
    assert c.vmax_mm == pytest.approx(0.1)
    c.reset()
    assert c.vmax_mm == 1.0


def test_expand_only_grows_the_range():
    c = DisplacementColors(n_bands=10, initial_max_mm=1.0)
    assert not c.expand([0.2, 0.9])
    assert c.expand([3.1]) and c.vmax_mm == 5.0
    assert not c.expand([0.1]) and c.vmax_mm == 5.0


def test_bands_split_the_range_evenly_and_clip():
    c = DisplacementColors(n_bands=4, initial_max_mm=2.0)
    np.testing.assert_array_equal(c.bands([0.0, 0.49, 0.5, 1.99, 2.0, 50.0, -1.0, np.nan]), [0, 0, 1, 3, 3, 3, 0, 0])


def test_band_colours_follow_viridis_dark_to_bright():
    rgb = colormap_rgb("viridis", 8)
    luminance = rgb @ np.array([0.2126, 0.7152, 0.0722])
    assert np.all(np.diff(luminance) > 0)  # perceptual map: monotone lightness
    with pytest.raises(ValueError, match="unknown colormap"):
        colormap_rgb("no-such-map", 4)


def test_colorbar_labels_the_range_in_mm():
    c = DisplacementColors(n_bands=5, initial_max_mm=2.0)
    html = c.colorbar_html()
    assert "[mm]" in html and ">0<" in html and ">2<" in html and ">1<" in html
    assert html.count("rgb(") == 2 * 5


# ----------------------------------------------------------------------------- picking

def unit_cube() -> tuple[np.ndarray, np.ndarray]:
    """The unit cube's 8 corners and 12 outward triangles."""
    x = np.array([[i, j, k] for k in (0, 1) for j in (0, 1) for i in (0, 1)], dtype=float)
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    tri = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    return x, tri


def test_ray_hits_the_nearest_face_of_a_cube():
    x, tri = unit_cube()
    hit = pick([0.3, 0.6, 5.0], [0, 0, -1], x, tri)
    assert hit is not None
    np.testing.assert_allclose(hit.point, [0.3, 0.6, 1.0], atol=1e-12)
    # the top, not the bottom face; interpolated from the (diagonal) corner normals of a cube
    assert hit.normal[2] > 0.5 and np.linalg.norm(hit.normal) == pytest.approx(1.0)
    assert hit.distance == pytest.approx(4.0)
    assert x[hit.node].tolist() == [0.0, 1.0, 1.0]  # nearest corner of the hit triangle


def test_ray_that_misses_or_points_away_gives_none():
    x, tri = unit_cube()
    assert pick([2.0, 2.0, 5.0], [0, 0, -1], x, tri) is None
    assert pick([0.5, 0.5, 5.0], [0, 0, 1], x, tri) is None  # the cube is behind the origin


def test_ray_parallel_to_a_triangle_is_a_miss():
    x = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    t, _, _ = ray_triangle_distances([0.1, 0.1, 0.0], [1.0, 0.0, 0.0], x, [[0, 1, 2]])
    assert np.isinf(t[0])


def test_picking_matches_brute_force_on_a_sphere():
    # An icosphere-like mesh: every hit lies on the polyhedron, at the smallest positive t.
    rng = np.random.default_rng(1)
    from scipy.spatial import ConvexHull

    pts = rng.normal(size=(400, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    tri = ConvexHull(pts).simplices
    for _ in range(20):
        origin = rng.normal(size=3) * 3 + np.array([0, 0, 4.0])
        target = rng.normal(size=3) * 0.3
        d = target - origin
        t, u, v = ray_triangle_distances(origin, d, pts, tri)
        k = int(np.argmin(t))
        assert np.isfinite(t[k])
        p = origin + t[k] * d
        a, b, c = pts[tri[k]]
        np.testing.assert_allclose(p, (1 - u[k] - v[k]) * a + u[k] * b + v[k] * c, atol=1e-12)
        assert 0.9 < np.linalg.norm(p) <= 1.0 + 1e-12
        # brute force: no other triangle's hit is closer
        assert (t[np.isfinite(t)] >= t[k]).all()


def test_vertex_normals_of_an_outward_cube_point_out():
    x, tri = unit_cube()
    n = vertex_normals(x, tri)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)
    assert (np.einsum("ij,ij->i", n, x - 0.5) > 0).all()


# ----------------------------------------------------------------------------- pacing, history

class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


def test_ticker_keeps_its_rate_and_drops_overrun_frames_instead_of_bursting():
    clock = FakeClock()
    ticker = Ticker(30.0, clock=clock, sleep=clock.sleep)
    for _ in range(30):
        ticker.wait()
    assert clock.t == pytest.approx(1.0)
    clock.t += 0.5  # a frame that took half a second
    t_before = clock.t
    ticker.wait()  # returns at once: late
    assert clock.t == t_before and ticker.dropped == 14  # 15 ticks passed; this call serves one
    ticker.wait()  # and the next tick is a full period later, not a catch-up burst
    assert clock.t == pytest.approx(t_before + 1 / 30)


def test_ticker_stops_when_told():
    import threading

    stop = threading.Event()
    stop.set()
    assert not Ticker(1.0).wait(stop)


def test_history_keeps_the_window_and_restarts_after_a_reset():
    h = RollingHistory(2, window_s=10.0, capacity=1000)
    for k in range(300):
        h.append(0.1 * k, k, -k)
    t, a, b = h.arrays()
    assert t[0] >= 29.9 - 10.0 - 1e-9 and t[-1] == pytest.approx(29.9)
    np.testing.assert_array_equal(a, -b)
    h.append(0.0, 1.0, 2.0)  # time went back: the simulation was reset
    assert len(h) == 1
    small = RollingHistory(1, window_s=1e9, capacity=5)
    for k in range(20):
        small.append(float(k), k)
    assert small.arrays()[0].tolist() == [15.0, 16.0, 17.0, 18.0, 19.0]
    with pytest.raises(ValueError, match="expected 1 values"):
        small.append(21.0, 1.0, 2.0)


# ----------------------------------------------------------------------------- probe

def test_probe_touches_at_zero_depth_and_pushes_along_the_inverse_normal():
    p = place([0, 0, 1.0], [0, 0, 2.0], radius=0.1, depth=0.0, node=3)
    np.testing.assert_allclose(p.center, [0, 0, 1.1])
    q = p.with_depth(0.04, max_depth=0.03)
    np.testing.assert_allclose(q.center, [0, 0, 1.07])  # clipped at max_depth
    assert p.with_depth(-1.0, 0.03).depth == 0.0
    assert depth_from_drag([0, 0, 0], [3.0, 4.0, 0]) == pytest.approx(1.25)
    with pytest.raises(ValueError, match="normal"):
        place([0, 0, 0], [0, 0, 0], 0.1, 0.0, 0)


def test_force_hold_converges_monotonically_on_a_spring_and_sinks_as_the_spring_creeps():
    k = 100.0  # N/m
    depth = 0.01
    hold = ForceHold(target_n=0.5, stiffness_n_per_m=k)
    forces = []
    for _ in range(60):
        depth = hold.step(depth, k * depth)
        forces.append(k * depth)
    assert forces[-1] == pytest.approx(0.5, rel=1e-6)
    assert np.all(np.diff(forces) <= 1e-12)  # from above, never past the target
    k_relaxed = 40.0  # the tissue has crept: the secant stiffness fell to 40 %
    forces = []
    for _ in range(200):
        depth = hold.step(depth, k_relaxed * depth)
        forces.append(k_relaxed * depth)
    assert depth == pytest.approx(0.5 / k_relaxed, rel=1e-6)
    assert np.all(np.diff(forces) >= -1e-12)  # climbs back to the target without overshoot


def monotone_within(f: np.ndarray, tol: float) -> bool:
    """Whether ``f`` only rises or only falls, allowing back-steps of at most ``tol``."""
    rise = np.maximum.accumulate(f) - f  # how far below its running maximum
    fall = f - np.minimum.accumulate(f)  # how far above its running minimum
    return bool(rise.max() <= tol or fall.max() <= tol)


def test_force_hold_is_monotone_on_a_creeping_stiffening_tissue_where_a_secant_controller_rings():
    """A probe on a tissue that stiffens (F grows as d^2: tangent = 2 x secant) and creeps (two
    Maxwell branches with liver's times, 0.58 s and 6.9 s, relaxing to 30 % of the instantaneous
    stiffness), read once per 30 Hz frame. The hold on the push's stiffness brings the force back
    to the target monotonically; the earlier controller on the secant compliance ``d / F`` (gain
    0.5) sees its loop gain grow to 0.5 x 2 / 0.3 = 3.3 as the tissue creeps and oscillates."""
    a, d0, dt = 2e4, 0.005, 1.0 / 30.0  # N/m^2, m, s
    w_inf, branches = 0.3, ((0.5, 0.58), (0.2, 6.9))  # (weight, tau [s])
    target = a * d0 * d0  # 0.5 N at the release, before any creep

    def run(step, seconds: float = 8.0) -> np.ndarray:
        d, q = d0, [d0 * d0 for _ in branches]  # at release: pushed quickly, nothing relaxed yet
        out = []
        for _ in range(int(seconds / dt)):
            e = d * d
            f = a * (w_inf * e + sum(w * (e - qi) for (w, _), qi in zip(branches, q)))
            out.append(f)
            d = step(d, f)
            e = d * d  # the Maxwell branches relax towards the new strain measure over the frame
            q = [e + (qi - e) * np.exp(-dt / tau) for (_, tau), qi in zip(branches, q)]
        return np.array(out)

    depths = np.linspace(0.5 * d0, d0, 8)  # the push, fast next to the creep: instantaneous
    hold = ForceHold(target, push_stiffness(depths, a * depths**2, d0, target))
    f = run(hold.step)
    assert f[-1] == pytest.approx(target, rel=0.02)
    settled = f[int(1.0 / dt):]  # after the first second (the dip as the tissue starts to creep)
    assert monotone_within(settled, 0.002 * target)
    assert (np.diff(np.sign(settled - target)) != 0).sum() <= 1

    def secant(d: float, force: float) -> float:
        return d + float(np.clip(0.5 * d / force * (target - force), -5e-4, 5e-4))

    g = run(secant)[int(1.0 / dt):]
    assert not monotone_within(g, 0.05 * target)
    assert (np.diff(np.sign(g - target)) != 0).sum() > 5  # keeps crossing the target


def test_push_stiffness_is_the_tangent_and_never_below_the_secant():
    d = np.linspace(0.001, 0.004, 10)
    assert push_stiffness(d, 3.0 * d - 0.002, 0.004, 0.010) == pytest.approx(3.0)
    assert push_stiffness([], [], 0.004, 0.4) == pytest.approx(100.0)  # a click: only the end point
    assert push_stiffness(d, np.full_like(d, 0.4), 0.004, 0.4) == pytest.approx(100.0)  # flat: secant
    with pytest.raises(ValueError, match="positive"):
        push_stiffness(d, d, 0.0, 1.0)


# ----------------------------------------------------------------------------- surface bookkeeping

def test_surface_geometry_orders_live_rows_first_and_flips_inward_triangles():
    x, tri = unit_cube()
    fixed = np.array([0, 2, 4, 6])  # the face x = 0
    free = np.array([1, 3, 5, 7])
    g = SurfaceGeometry.from_nodes(x, free, tri[:, [0, 2, 1]], fixed)  # given inward
    assert g.n_moving == 4
    np.testing.assert_array_equal(g.reference[:4], x[free])
    n = vertex_normals(g.reference, g.triangles)
    assert (np.einsum("ij,ij->i", n, g.reference - 0.5) > 0).all()  # flipped back outward
    u = g.full_field(np.ones((4, 3)))
    assert u[:4].sum() == 12 and u[4:].sum() == 0
    with pytest.raises(ValueError, match="surface rows"):
        g.full_field(np.ones((5, 3)))
    with pytest.raises(ValueError, match="neither surface nodes nor fixed"):
        SurfaceGeometry.from_nodes(x, free, tri, fixed[:2])


# ----------------------------------------------------------------------------- the catalog

@pytest.fixture(scope="module")
def model_file(tmp_path_factory) -> Path:
    return box_model(tmp_path_factory)


def test_catalog_serves_every_boundary_node_and_marks_the_fixed_ones(model_file):
    import viscera._core as core
    from viscera.rom.reduced_model import ReducedModel
    from viscera.viewer.sources import reduced_model_catalog

    model = ReducedModel.load(model_file)
    catalog = reduced_model_catalog({"liver": model_file})
    try:
        scenario = catalog.open("reduced", "liver")
        g = scenario.geometry
        boundary = np.unique(model.surface_triangles)
        assert g.n_moving == len(g.reference) == boundary.size  # free and fixed boundary nodes
        np.testing.assert_array_equal(g.reference, model.points[boundary])
        assert len(g.fixed) == model.fixed.size and (np.isin(g.fixed[:, 0], [0.0, 0.08])).all()
        assert catalog.open("reduced", "liver") is scenario  # kept, not reloaded
        if not hasattr(core, "FullRuntime"):
            assert "no FullRuntime" in catalog.kinds["full"]
            with pytest.raises(ValueError, match="no FullRuntime"):
                catalog.open("full", "liver")
        with pytest.raises(ValueError, match="no reduced model"):
            catalog.open("reduced", "soft")
    finally:
        catalog.close()


def test_full_model_path_runs_the_real_full_runtime_on_the_same_surface(model_file):
    """The "full" kind runs ``viscera._core.FullRuntime`` on the viscoelastic model rebuilt from
    the .vrom (here the 225-node block): same surface rows as the reduced loop, and a push on the
    top face's centre gives an upward force, no larger than the reduced model's at the same depth
    (Rayleigh-Ritz: restricting the displacement to a subspace can only stiffen the body under a
    prescribed push)."""
    import viscera._core as core
    from viscera.rom.reduced_model import ReducedModel
    from viscera.viewer.app import ViewerApp
    from viscera.viewer.sources import reduced_model_catalog

    assert hasattr(core, "FullRuntime"), "this build has no FullRuntime"
    model = ReducedModel.load(model_file)
    catalog = reduced_model_catalog({"liver": model_file})
    assert catalog.kinds["full"] is None
    with ViewerApp(catalog, port=free_port()) as a:
        reduced_loop = a._scenario.loop
        a._gui["hold"].value = "position"
        click_top(a, 2.0)
        f_reduced, _ = settled_push(a, 0.002)
        a._switch("full", "liver", None)
        assert a._kind == "full" and a._scenario.loop is not reduced_loop
        full_loop = a._scenario.loop
        assert full_loop.kind == "full" and isinstance(full_loop.runtime, core.FullRuntime)
        np.testing.assert_array_equal(full_loop.runtime.surface_nodes, np.unique(model.surface_triangles))
        assert wait_for(lambda: full_loop.running) and not reduced_loop.running
        assert wait_for(lambda: a.readout().depth is None and a.readout().force == 0.0)  # from rest
        click_top(a, 2.0)
        f_full, u_full = settled_push(a, 0.002)
        assert f_full[2] > 0.5 * np.linalg.norm(f_full) and u_full > 1e-3  # pushed down, pushes back up
        # 10 % for the readings' different moments of relaxation
        assert np.linalg.norm(f_full) <= 1.1 * np.linalg.norm(f_reduced)
        a._switch("reduced", "liver", None)
        assert a._scenario.loop is reduced_loop and reduced_loop.running and not full_loop.running


# ----------------------------------------------------------------------------- the app, server side

def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture()
def app(model_file):
    from viscera.viewer.app import ViewerApp
    from viscera.viewer.sources import reduced_model_catalog

    a = ViewerApp(reduced_model_catalog({"liver": model_file, "soft": model_file}), port=free_port(), gui_hz=30.0)
    a.start()
    yield a
    a.stop()


def wait_for(predicate, timeout: float = 20.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def click_top(app, depth_mm: float) -> None:
    """A click from straight above onto the top face's centre, pushed ``depth_mm`` in."""
    app._gui["depth"].value = depth_mm
    x, y, z = (v * 1000.0 for v in TOP_CENTRE)
    app._on_click(SimpleNamespace(ray_origin=(x, y, z + 200.0), ray_direction=(0.0, 0.0, -1.0)))


def settled_push(app, depth: float) -> tuple[np.ndarray, float]:
    """Waits until the probe is at ``depth`` and the loop answers it with a force; returns the
    force on the probe (3,) [N] and the loaded node's |u| [m] of that moment."""
    assert wait_for(lambda: app.probe.settled >= 3 and app.readout().depth == pytest.approx(depth)
                    and app.readout().force > 1e-3), "the push never reached the loop"
    return np.asarray(app._scenario.loop.snapshot()["probe_force"]), app.readout().node_displacement


def test_force_opposes_the_push_and_grows_with_depth(app):
    assert app.url.startswith("http://127.0.0.1:")
    assert wait_for(lambda: app.readout() is not None)
    assert app.readout().force == 0.0 and app.readout().depth is None
    app._gui["hold"].value = "position"
    click_top(app, 2.0)
    f2, u2 = settled_push(app, 0.002)
    assert f2[2] > 0.5 * np.linalg.norm(f2)  # pushed down (-z): the tissue pushes the probe up
    assert u2 > 1e-3  # the loaded node follows the probe (penalty contact: nearly all the depth)
    app.reset()
    assert wait_for(lambda: app.readout().depth is None and app.readout().force == 0.0)
    assert app.readout().max_displacement < 1e-6  # back at rest
    click_top(app, 5.0)
    f5, u5 = settled_push(app, 0.005)
    # both are read soon after arrival; relaxation over a (loaded machine's) delay is much less
    # than the factor 2.5 in depth
    assert np.linalg.norm(f5) > 1.3 * np.linalg.norm(f2) and u5 > u2 + 2e-3
    assert f5[2] > 0.5 * np.linalg.norm(f5)


def held_force_reference(model_file, centre, radius: float, duration: float) -> np.ndarray:
    """|F|(t) of the same reduced model with the probe set at ``centre`` from rest and held, stepped
    at 1 ms like the loop, at t = 1, 2, ... ms up to ``duration`` [s]."""
    from viscera.rom.reduced_model import ReducedModel
    from viscera.viewer.sources import reduced_runtime

    rt = reduced_runtime(ReducedModel.load(model_file))
    state = rt.new_state()
    return np.array([np.linalg.norm(rt.step(state, centre, 1e-3, radius=radius)["probe_force"])
                     for _ in range(int(round(duration / 1e-3)))])


def test_position_hold_relaxes_the_force_and_force_hold_lets_the_tissue_creep(app, model_file):
    assert wait_for(lambda: app.readout() is not None)
    app._gui["hold"].value = "position"
    app.reset()  # from rest: an earlier test may have left the organ pushed and creeping
    assert wait_for(lambda: app.readout().depth is None and app.readout().force == 0.0)
    click_top(app, 4.0)
    settled_push(app, 0.004)
    loop = app._scenario.loop
    first = loop.snapshot()
    t1, f1 = float(first["time"]), float(np.linalg.norm(first["probe_force"]))
    assert wait_for(lambda: loop.snapshot()["time"] > t1 + 1.5), "the loop's time did not advance"
    later = loop.snapshot()
    t2, f2 = float(later["time"]), float(np.linalg.norm(later["probe_force"]))
    assert app.readout().depth == pytest.approx(0.004) and app.readout().hold_force is None
    # The force at a fixed depth follows the model's relaxation (the liver's Prony series, g1 = 0.51
    # at tau1 = 0.58 s): the held press of the same model stepped offline, its time origin matched
    # to the first reading (the slew to 4 mm takes about 40 ms of loop time), predicts the second.
    ref = held_force_reference(model_file, app.probe.placement.center, app.probe.radius, t2 - t1 + 1.0)
    t_ref = 1e-3 * np.arange(1, ref.size + 1)
    after = int(np.argmax(ref <= f1)) if np.any(ref <= f1) else 0
    predicted = float(np.interp(t_ref[after] + (t2 - t1), t_ref, ref))
    assert f2 < 0.9 * f1, (f1, f2)
    assert f2 == pytest.approx(predicted, rel=0.02), (t1, f1, t2, f2, predicted, ref[[0, after, -1]])
    app.reset()
    assert wait_for(lambda: app.readout().depth is None and app.readout().force == 0.0)
    app._gui["hold"].value = "force"
    click_top(app, 4.0)
    assert wait_for(lambda: app.readout().hold_force is not None), "the force hold never started"
    target = app.readout().hold_force
    # the tissue creeps under the held force, so the probe sinks deeper at about that force
    assert wait_for(lambda: app.readout().depth > 0.0044), "the probe did not sink under a held force"
    assert app.readout().hold_force == target
    assert app.readout().force == pytest.approx(target, rel=0.5)


def test_drag_sets_depth_from_the_drag_length(app):
    assert wait_for(lambda: app.readout() is not None)
    x, y, z = (v * 1000.0 for v in TOP_CENTRE)
    client = SimpleNamespace(camera=SimpleNamespace(position=(x, y, z + 300.0)))

    def drag(phase, end):
        return SimpleNamespace(phase=phase, start_position=(x, y, z), end_position=end, client=client)

    async def gesture():
        await app._on_drag(drag("start", (x, y, z)))
        await app._on_drag(drag("update", (x, y - 20.0, z)))  # dragged 20 mm: 5 mm deep
        await app._on_drag(drag("end", (x, y - 20.0, z)))

    asyncio.run(gesture())
    assert float(app._gui["depth"].value) == pytest.approx(5.0)
    assert wait_for(lambda: (app.readout().depth or 0.0) >= 0.004 and app.readout().force > 1e-3
                    and app.readout().max_displacement > 1e-3)


def test_app_switches_material_and_refuses_unavailable_ones(app, model_file):
    from viscera.viewer.app import ViewerApp
    from viscera.viewer.sources import reduced_model_catalog

    with pytest.raises(ValueError, match="not available"):
        ViewerApp(reduced_model_catalog({"liver": model_file}, missing={"soft": "no model"}), preset="soft")
    first = app._scenario.loop
    assert wait_for(lambda: app.readout() is not None)
    click_top(app, 3.0)
    assert wait_for(lambda: app.readout().force > 1e-3)
    app._switch("reduced", "soft", None)
    assert app._preset == "soft" and app._scenario.loop is not first
    assert not first.running and app._scenario.loop.running  # only the shown loop runs
    app._switch("full", "soft", None)  # refused without FullRuntime: the scenario keeps running
    import viscera._core as core

    if not hasattr(core, "FullRuntime"):
        assert app._kind == "reduced" and app._scenario.loop.running
    app._switch("reduced", "liver", None)  # back to the kept loop, from rest
    assert app._scenario.loop is first and first.running
    assert wait_for(lambda: app.readout().depth is None and app.readout().force == 0.0
                    and app.readout().max_displacement < 1e-6)


def test_serve_with_udp_lets_a_haptic_client_push(model_file):
    from viscera.haptics import HapticClient
    from viscera.viewer.app import ViewerApp
    from viscera.viewer.sources import reduced_model_catalog

    catalog = reduced_model_catalog({"liver": model_file}, udp_bind="127.0.0.1:0")
    with ViewerApp(catalog, port=free_port()) as a:
        assert wait_for(lambda: a.readout() is not None)
        address = a._scenario.loop.udp_address
        assert address and address.startswith("127.0.0.1:") and not a._gui["force_scale"].disabled
        x, y, z = TOP_CENTRE
        with HapticClient(address) as client:
            def pushed() -> bool:
                client.send_pose([x, y, z + 0.006 - 0.003])  # 3 mm in
                m = client.recv_force(timeout=0.2)
                return m is not None and m.force[2] > 0.0
            assert wait_for(pushed), "no force came back for a pose 3 mm into the top face"
            assert wait_for(lambda: a.readout().max_displacement > 1e-3)  # the viewer shows it
            client.send_pose(None)


def test_run_viewer_prints_the_url_and_the_loop_rate_then_stops(model_file):
    import io
    import threading

    from viscera.viewer.app import ViewerApp, run_viewer
    from viscera.viewer.sources import reduced_model_catalog

    app = ViewerApp(reduced_model_catalog({"liver": model_file}, rate_hz=500.0, udp_bind="127.0.0.1:0"),
                    port=free_port())
    loops = []
    out, stop = io.StringIO(), threading.Event()

    def watch():
        assert wait_for(lambda: app._scenario is not None)
        loops.append(app._scenario.loop)
        wait_for(lambda: out.getvalue().count(" Hz (target 500)") >= 1, timeout=30.0)
        stop.set()

    threading.Thread(target=watch, daemon=True).start()
    assert run_viewer(app, open_browser=False, report_every_s=0.5, stream=out, stop=stop) == 0
    text = out.getvalue()
    assert "Viscera viewer: http://127.0.0.1:" in text
    assert f"haptic UDP server: {loops[0].udp_address}" in text and loops[0].udp_address.startswith("127.0.0.1:")
    assert " Hz (target 500)" in text and "probe force 0.000 N" in text
    assert app.server is None and not loops[0].running  # everything stopped


def test_cli_checks_its_options_before_doing_anything_slow(capsys):
    from viscera.cli import main

    assert main(["serve", "/no/such/model.vrom", "--no-browser"]) == 2
    err = capsys.readouterr().err
    assert "no reduced model at" in err and "viscera demo" in err and "viscera train" not in err
    assert main(["serve", "x.vrom", "--host", "999.1.1.1"]) == 2  # at once, not after minutes of retries
    assert "--host '999.1.1.1'" in capsys.readouterr().err
    assert main(["serve", "x.vrom", "--host", "192.0.2.7"]) == 2  # TEST-NET-1: not this machine's
    assert "not an address of this machine" in capsys.readouterr().err
    assert main(["serve", "x.vrom", "--udp", "nohostport"]) == 2
    assert "HOST:PORT" in capsys.readouterr().err
    assert main(["demo", "--port", "0"]) == 2
    assert "--port 0" in capsys.readouterr().err


def test_udp_and_host_accept_names_that_resolve_and_say_when_they_leave_loopback(capsys):
    from viscera.cli.serve import parse_udp, resolve_host

    assert parse_udp("localhost:9870") == "127.0.0.1:9870"
    assert parse_udp("127.0.0.1:9870") == "127.0.0.1:9870"
    assert resolve_host("localhost", "--host") == "127.0.0.1" and capsys.readouterr().err == ""
    assert resolve_host("0.0.0.0", "--host") == "0.0.0.0"
    assert "reachable from other machines" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["serve", "demo"])
def test_help_is_plain_text(command, capsys):
    from viscera.cli import main

    with pytest.raises(SystemExit):
        main([command, "--help"])
    out = capsys.readouterr().out
    assert "``" not in out and "--rate-hz" in out


# ----------------------------------------------------------------------------- error indicator

def test_error_indicator_is_read_from_the_step_output_and_never_invented():
    from viscera.viewer.indicator import NOT_AVAILABLE, badge_html, read_error

    assert read_error({"time": 0.0}, 4) is None
    assert NOT_AVAILABLE in badge_html(None)
    r = read_error({"error_estimate": 0.07, "error_flag": False}, 4)
    assert r.estimate == 0.07 and r.per_row is None and r.flag is False
    assert "7.0 %" in badge_html(r) and "flagged" not in badge_html(r)
    r = read_error({"error_estimate": [0.01, 0.3, 0.0, 0.02], "error_flag": True}, 4)
    assert r.estimate == 0.3 and r.per_row.tolist() == [0.01, 0.3, 0.0, 0.02] and r.flag
    assert "30.0 %" in badge_html(r) and "flagged" in badge_html(r)
    for bad in (-0.1, float("nan"), [0.1, 0.2]):
        with pytest.raises(ValueError, match="error_estimate"):
            read_error({"error_estimate": bad}, 4)


def test_the_error_check_reading_is_shown_with_its_threshold_age_and_indicator():
    from viscera.viewer.indicator import badge_html, read_error

    check = {"pending": False, "estimate": 0.12, "threshold": 0.05, "over": True, "failed": False,
             "contact": True, "state_seq": 10, "state_time": 0.01, "age_s": 0.25}
    r = read_error({"error_estimate": 0.12, "error_flag": True, "error_check": check,
                    "error_indicator": "newton_check"}, 4)
    assert r.indicator == "newton_check" and r.threshold == 0.05 and r.age_s == 0.25 and r.flag
    html = badge_html(r)
    assert "12.0 %" in html and "threshold 5.0 %" in html and "0.25 s old" in html and "flagged" in html
    assert "Newton check" in html
    pending = read_error({"error_flag": False, "error_check": {**check, "estimate": None, "pending": True}}, 4)
    assert pending.estimate is None and "checking this contact" in badge_html(pending)
    failed = read_error({"error_flag": True, "error_check": {**check, "estimate": None, "failed": True}}, 4)
    assert "failed" in badge_html(failed) and "flagged" in badge_html(failed)
    coverage = read_error({"error_estimate": 0.02, "error_flag": False, "error_indicator": "coverage"}, 4)
    assert "coverage of the training design" in badge_html(coverage)
    with pytest.raises(ValueError, match="error_check"):
        read_error({"error_check": {**check, "estimate": float("nan")}}, 4)


def test_flagged_faces_are_the_contact_region_or_the_whole_organ():
    from viscera.viewer.app import flagged_faces

    x = np.array([[0.0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0.1, 0, 0], [0.11, 0, 0], [0.1, 0.01, 0]])
    tri = np.array([[0, 1, 2], [3, 4, 5]])
    assert flagged_faces(x, tri, None, 0.006).tolist() == [True, True]
    assert flagged_faces(x, tri, [0.0, 0.0, 0.006], 0.006).tolist() == [True, False]


class ErrorReportingLoop:
    """A real loop whose snapshots also carry an error estimate, as a runtime with an error
    indicator reports it (``error_estimate``, ``error_flag``)."""

    def __init__(self, loop, estimate: float, flag: bool):
        self._loop, self.estimate, self.flag = loop, estimate, flag

    def __getattr__(self, name):
        return getattr(self._loop, name)

    def snapshot(self):
        return {**self._loop.snapshot(), "error_estimate": self.estimate, "error_flag": self.flag}


def test_app_shows_the_error_badge_and_colours_by_the_error_when_the_model_reports_it(model_file):
    from dataclasses import replace

    from viscera.viewer.app import ViewerApp
    from viscera.viewer.sources import Catalog, reduced_model_catalog

    inner = reduced_model_catalog({"liver": model_file})

    def open_with_error(kind: str, preset: str):
        s = inner.open(kind, preset)
        return s if isinstance(s.loop, ErrorReportingLoop) else replace(s, loop=ErrorReportingLoop(s.loop, 0.12, True))

    opened = {}

    def cached(kind, preset):
        if (kind, preset) not in opened:
            opened[(kind, preset)] = open_with_error(kind, preset)
        return opened[(kind, preset)]

    catalog = Catalog(open=cached, kinds={"reduced": None}, presets={"liver": None}, close=inner.close)
    with ViewerApp(catalog, port=free_port()) as a:
        assert wait_for(lambda: a.readout() is not None and a.readout().error_estimate is not None)
        assert a.readout().error_estimate == pytest.approx(0.12) and a.readout().error_flag is True
        assert "12.0 %" in a._gui["badge"].content and "flagged" in a._gui["badge"].content
        # flagged without a probe: the whole organ in the flag colour
        assert wait_for(lambda: a.scene._bands[-1].visible and not any(h.visible for h in a.scene._bands[:-1]))
        a._gui["colour_by"].value = "error estimate"
        assert wait_for(lambda: "estimated relative error" in a._gui["colorbar"].content)
        a._gui["colour_by"].value = "|u|"
        assert wait_for(lambda: "|u| [mm]" in a._gui["colorbar"].content)


def test_app_without_an_error_estimate_says_so_and_keeps_colouring_by_displacement(app):
    assert wait_for(lambda: app.readout() is not None)
    assert app.readout().error_estimate is None and app.readout().error_flag is None
    assert "not available for this model" in app._gui["badge"].content
    app._gui["colour_by"].value = "error estimate"  # no estimate: drawn by |u|, said in the badge
    time.sleep(0.3)
    assert "|u| [mm]" in app._gui["colorbar"].content


def test_the_last_browser_leaving_lifts_the_probe(app):
    assert wait_for(lambda: app.readout() is not None)
    app._gui["hold"].value = "force"
    click_top(app, 3.0)
    assert wait_for(lambda: app.readout().force > 1e-3)
    app._on_disconnect(SimpleNamespace(client_id=-1))  # no browser is connected in this test
    assert wait_for(lambda: app.readout().depth is None and app.readout().hold_force is None)
    assert app._scenario.loop.snapshot()["probe"] is None
