"""The viewer in a real browser: Debian's chromium, headless, driven by Playwright.

The viewer runs the real loop on a small saved reduced model (tests/viewer_support.py). The page
must load and show the organ (a canvas screenshot that is not blank) and the loop's rate, and a
mouse drag on the organ must place and push the probe: the force readout in the GUI and the drawn
shape change.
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

from viewer_support import box_model

CHROMIUM = next((p for p in (os.environ.get("VISCERA_CHROMIUM"), "/usr/bin/chromium", shutil.which("chromium"))
                 if p and os.path.exists(p)), None)
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", "--no-first-run"]
VIEWPORT = {"width": 1024, "height": 600}
FORCE = re.compile(r"Probe force: ([0-9.]+) N")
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

    png = page.screenshot()
    return imread(io.BytesIO(png), format="png")[:, 320:620, :3]


def force_readout(page) -> float:
    m = FORCE.search(page.inner_text("body"))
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


def test_page_shows_the_organ_and_the_loop_rate(page, first_view):
    # The organ is drawn: the view is not blank (pixel variance) and much of it has organ colours.
    assert float(first_view.std(axis=(0, 1)).max()) > 0.05, "the 3-D view is blank"
    assert organ_fraction(first_view) > 0.02, "the organ is not in the 3-D view"
    assert wait_until(lambda: RATE.search(page.inner_text("body")) is not None), "the loop's rate is not shown"
    assert float(RATE.search(page.inner_text("body")).group(1)) > 0.0
    assert "[mm]" in page.inner_text("body"), "the colour bar has no unit"
    assert force_readout(page) == 0.0


def test_drag_on_the_organ_pushes_it(page, viewer, first_view):
    app = viewer
    box = page.locator("canvas").first.bounding_box()
    # The camera looks at the organ's centre, so the canvas centre is on the organ.
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(x, y)
    page.mouse.down()
    for k in range(1, 7):
        page.mouse.move(x, y + 20 * k)
        page.wait_for_timeout(50)
    page.wait_for_timeout(300)
    page.mouse.up()
    assert app._scenario.loop.snapshot()["probe"] is not None, "the drag did not reach the loop"
    assert wait_until(lambda: force_readout(page) > 0.0), "the force readout did not change"
    assert app.readout().depth > 0.0 and app.readout().max_displacement > 0.0
    after = view_pixels(page)
    changed = np.abs(after - first_view).max(axis=2) > 0.05
    assert changed.mean() > 0.002, "the displayed shape did not change"
