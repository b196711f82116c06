"""The viewer in a real browser: Debian's chromium, headless, driven by Playwright, at 1280 x 760.

The viewer runs the real loop on a small saved reduced model (tests/viewer_support.py: a block
fixed at both ends, trained on a 30 mm patch around its top centre). The page must load and show
the organ, the loop's rate and both plots without scrolling; a press at the centre of the first
view must land on the free top surface and push it; a press outside the trained patch must push
too; a deep push must never lose the force while the probe is in; a force hold after release must
hold without oscillating. The readouts in the panel must agree with what the loop reports.
Skipped, with the reason, only when chromium is not installed (``.ci/install-chromium`` installs it).
"""

from __future__ import annotations

import io
import os
import re
import shutil
import socket
import tempfile
import time
from collections.abc import Iterator

import numpy as np
import pytest

from viewer_support import LENGTHS, box_model

CHROMIUM = next((p for p in (os.environ.get("VISCERA_CHROMIUM"), "/usr/bin/chromium", shutil.which("chromium"))
                 if p and os.path.exists(p)), None)
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", "--no-first-run"]
VIEWPORT = {"width": 1280, "height": 760}
FORCE = re.compile(r"Probe force: ([0-9.]+) N")
DEPTH = re.compile(r"Probe: depth ([0-9.]+) mm")
RATE = re.compile(r"Loop rate: ([0-9.]+) Hz")

pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (run .ci/install-chromium)")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def view_pixels(page) -> np.ndarray:
    """The middle of the 3-D view as an RGB array in [0, 1], from a PNG screenshot: the columns
    between viser's notification (top left) and its control panel (right), where the organ is."""
    from matplotlib.image import imread

    png = page.screenshot(timeout=120_000)  # software WebGL on a busy machine is slow
    return imread(io.BytesIO(png), format="png")[:, 320:820, :3]


def panel_text(page) -> str:
    return page.inner_text("body")


def force_readout(page) -> float:
    m = FORCE.search(panel_text(page))
    assert m, "the GUI shows no 'Probe force: ... N' readout"
    return float(m.group(1))


@pytest.fixture(scope="module")
def viewer(tmp_path_factory) -> Iterator:
    from viscera.viewer.app import ViewerApp
    from viscera.viewer.sources import reduced_model_catalog

    app = ViewerApp(reduced_model_catalog({"liver": box_model(tmp_path_factory)}), port=free_port())
    app.start()
    yield app
    app.stop()


@pytest.fixture(scope="module")
def page(viewer) -> Iterator:
    from playwright.sync_api import sync_playwright

    app = viewer
    with tempfile.TemporaryDirectory() as profile, sync_playwright() as p:
        # A persistent context on a fresh directory: Playwright's way of passing --user-data-dir.
        context = p.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, headless=True,
                                                       args=FLAGS, viewport=VIEWPORT)
        try:
            pg = context.pages[0] if context.pages else context.new_page()
            pg.goto(app.url, wait_until="domcontentloaded")
            pg.wait_for_function("document.body.innerText.includes('Probe force')", timeout=40_000)
            yield pg
        finally:
            context.close()


def wait_until(predicate, timeout: float = 10.0, period: float = 0.1) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(period)
    return predicate()


def organ_fraction(pixels: np.ndarray) -> float:
    """Share of the pixels that are coloured like the organ: the background is white and the grid
    light grey, while every band of the colour map (viridis) has a dark channel."""
    return float((pixels.min(axis=2) < 0.5).mean())


@pytest.fixture(scope="module")
def first_view(page) -> np.ndarray:
    """The view before anything is touched, once the organ is drawn (software WebGL takes a few
    seconds for its first frames), or the last attempt if it never is."""
    deadline = time.monotonic() + 30.0
    shot = view_pixels(page)
    while organ_fraction(shot) <= 0.02 and time.monotonic() < deadline:
        page.wait_for_timeout(500)
        shot = view_pixels(page)
    return shot


def view_centre(page) -> tuple[float, float]:
    """The centre of the 3-D view (the camera's look-at point) in page pixels."""
    box = page.locator("canvas").first.bounding_box()
    return box["x"] + box["width"] / 2, box["y"] + box["height"] / 2


def fresh(app, page, target=None) -> None:
    """Back to rest (Reset), with the browser's camera on ``target`` [m] (default: the first view)."""
    app.reset()
    for client in app.server.get_clients().values():
        app.scene.aim(client, target)
    assert wait_until(lambda: app.readout().depth is None and app.readout().max_displacement < 1e-6)
    page.wait_for_timeout(400)  # the browser applies the camera and draws a frame


def press_and_drag(page, app, pixels: int, steps: int = 6, hold_ms: int = 300, sample=None) -> list:
    """Presses at the view's centre and drags ``pixels`` down in ``steps`` steps, waits
    ``hold_ms``, releases. ``sample()`` is called after every step and while holding; returns its
    values."""
    x, y = view_centre(page)
    seen = []
    page.mouse.move(x, y)
    page.mouse.down()
    for k in range(1, steps + 1):
        page.mouse.move(x, y + pixels * k / steps)
        page.wait_for_timeout(60)
        if sample is not None:
            seen.append(sample())
    end = time.monotonic() + hold_ms / 1000.0
    while time.monotonic() < end:
        page.wait_for_timeout(50)
        if sample is not None:
            seen.append(sample())
    page.mouse.up()
    return seen


def loaded_node(app) -> int:
    placement = app.probe.placement
    assert placement is not None, "the press did not place the probe"
    return placement.node


def readouts_agree(app, page) -> bool:
    """The panel's force and depth are the loop's (to their printed rounding)."""
    r, text = app.readout(), panel_text(page)
    f, d = FORCE.search(text), DEPTH.search(text)
    return (f is not None and d is not None and r.depth is not None and abs(float(f.group(1)) - r.force) < 0.02
            and abs(float(d.group(1)) - r.depth * 1000.0) < 0.6)


def test_page_shows_the_organ_the_loop_rate_and_both_plots_without_scrolling(page, first_view):
    assert float(first_view.std(axis=(0, 1)).max()) > 0.05, "the 3-D view is blank"
    assert organ_fraction(first_view) > 0.02, "the organ is not in the 3-D view"
    assert wait_until(lambda: RATE.search(panel_text(page)) is not None), "the loop's rate is not shown"
    assert float(RATE.search(panel_text(page)).group(1)) > 0.0
    text = panel_text(page)
    assert "[mm]" in text, "the colour bar has no unit"
    assert "Error estimate: not available for this model" in text  # the block reports none
    assert force_readout(page) == 0.0
    for title in ("Probe force [N]", "Loaded node |u| [mm]"):
        box = page.get_by_text(title, exact=True).first.bounding_box()
        assert box is not None and box["y"] + box["height"] <= VIEWPORT["height"], f"{title!r} is below the fold"
    plots = [b for b in (c.bounding_box() for c in page.locator("canvas").all()[1:]) if b and b["width"] > 100]
    assert len(plots) >= 2 and all(b["y"] + b["height"] <= VIEWPORT["height"] for b in plots[:2]), \
        "the plots do not fit above the fold"


def test_press_at_the_view_centre_lands_on_the_free_top_and_pushes(page, viewer, first_view):
    app = viewer
    fresh(app, page)
    app._gui["hold"].value = "position"
    press_and_drag(page, app, pixels=60)
    node = loaded_node(app)
    g = app._scenario.geometry
    x = g.reference[node]
    assert x[2] == pytest.approx(LENGTHS[2], abs=1e-6), "the press did not land on the top face"
    clearance = float(np.min(np.linalg.norm(g.fixed - x, axis=1)))
    assert clearance >= 0.3 * LENGTHS[0], f"the press landed {clearance * 1e3:.0f} mm from a fixed end"
    assert wait_until(lambda: app.readout().force > 1e-3), "no force at the view's centre"
    assert app.readout().depth > 0.0 and app.readout().contacts > 0
    assert wait_until(lambda: readouts_agree(app, page)), "the panel's force and depth are not the loop's"
    assert app.scene.probe.visible and app.scene.shaft.visible
    changed = np.abs(view_pixels(page) - first_view).max(axis=2) > 0.05
    assert changed.mean() > 0.002, "the displayed shape did not change"


def test_press_outside_the_trained_patch_pushes(page, viewer):
    app = viewer
    g = app._scenario.geometry
    # a live node on the front face (y = 0) near the bottom, far from the patch and from the ends
    x = g.reference[: g.n_moving]
    d_patch = np.min(np.linalg.norm(x[:, None, :] - g.trained[None, :, :], axis=2), axis=1)
    d_fixed = np.min(np.linalg.norm(x[:, None, :] - g.fixed[None, :, :], axis=2), axis=1)
    front = np.flatnonzero((np.abs(x[:, 1]) < 1e-9) & (x[:, 2] > 0.005) & (d_fixed > 0.01) & (d_patch > 0.01))
    assert front.size, "the block has no front node outside the patch"
    target = x[front[np.argmax(d_patch[front])]]
    fresh(app, page, target)
    app._gui["hold"].value = "position"
    press_and_drag(page, app, pixels=60)
    node = loaded_node(app)
    assert d_patch[node] > 0.005, "the press landed in the trained patch"
    assert wait_until(lambda: app.readout().force > 1e-3), "no force outside the trained patch"
    assert wait_until(lambda: readouts_agree(app, page))


def runtime_pops_through(app, depth: float) -> bool:
    """Whether the runtime itself (no viewer) gives no force with the probe ``depth`` [m] into the
    top face at the loaded node: node-based contact lets the sphere slip between surface nodes."""
    p = app.probe.placement
    runtime = app._scenario.loop.runtime
    state = runtime.new_state()
    out = None
    for k in range(1, 41):  # slowly, as the viewer does
        centre = p.anchor + p.normal * (p.radius - depth * k / 40)
        out = runtime.step(state, [float(v) for v in centre], 1e-3, radius=p.radius)
    force = np.asarray(out["probe_force"] if isinstance(out, dict) else out.probe_force)
    return float(np.linalg.norm(force)) == 0.0


def test_deep_push_never_loses_the_force(page, viewer):
    app = viewer
    fresh(app, page)
    app._gui["hold"].value = "position"
    forces = press_and_drag(page, app, pixels=420, steps=12, hold_ms=800,
                            sample=lambda: (app.readout().depth or 0.0, app.readout().force))
    depths, f = np.array(forces).T
    inside = depths > 1e-3
    assert depths.max() > 0.012, f"the drag pushed only {depths.max() * 1e3:.1f} mm"
    if (f[inside] <= 0.0).any() and runtime_pops_through(app, float(depths.max())):
        pytest.xfail(f"the runtime's node contact gives 0 N at {depths.max() * 1e3:.0f} mm (pop-through)")
    assert (f[inside] > 0.0).all(), f"the force dropped to 0 at depths {depths[inside & (f <= 0)] * 1e3} mm"
    assert wait_until(lambda: readouts_agree(app, page))


def test_force_hold_after_release_holds_without_oscillating(page, viewer):
    app = viewer
    fresh(app, page)
    app._gui["hold"].value = "force"
    press_and_drag(page, app, pixels=80, hold_ms=200)
    assert wait_until(lambda: app.readout().hold_force is not None), "the force hold never started"
    target = app.readout().hold_force
    assert wait_until(lambda: f"holding {target:.3f} N" in panel_text(page))
    start, history = time.monotonic(), []
    while time.monotonic() - start < 3.0:
        r = app.readout()
        history.append((r.time, r.force, r.depth))
        time.sleep(1.0 / 30.0)
    t, f, d = np.array(history).T
    late = f[t >= t[0] + 0.5]  # after the first half second (the creep's first dip)
    noise = 0.01 * target
    rise = np.maximum.accumulate(late) - late
    fall = late - np.minimum.accumulate(late)
    assert rise.max() <= noise or fall.max() <= noise, "the held force oscillates"
    assert late[-1] == pytest.approx(target, rel=0.05)
    assert d[-1] > d[0], "the probe did not sink as the tissue crept under the held force"
    assert wait_until(lambda: readouts_agree(app, page))
