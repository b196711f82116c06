"""The patched reduced model in the real-time loop: a patched ``.vrom`` (the level -1 liver with a
few large patches, as tests/test_rom_patched.py, offline in seconds) loads into
``viscera.realtime.RealtimeLoop`` through ``ReducedModel.runtime()``, steps as kind "patched", pushes
back at a patch centre, and runs the asynchronous error check on the active patch's state.

Waits poll for steps taken after the probe was set (a free-running loop steps many times
before); nothing depends on speed."""

from __future__ import annotations

import time

import numpy as np
import pytest

from viscera.realtime import PatchedRuntime, RealtimeLoop
from viscera.rom import reduced_model as rm
from viscera.rom.design import vertex_normals
from viscera.rom.problem import OrganProblem

RADIUS = 0.006


@pytest.fixture(scope="module")
def problem(small_patched) -> OrganProblem:
    return small_patched[0]


@pytest.fixture(scope="module")
def vrom(small_patched):
    """conftest's small patched liver, saved."""
    return small_patched[2]


def until(what: str, cond, timeout: float = 30.0) -> None:
    """Polls ``cond`` every 2 ms until it holds (fails after ``timeout`` s)."""
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout, f"timed out waiting for {what}"
        time.sleep(0.002)


def centre_press(problem, rt, p: int, depth: float) -> np.ndarray:
    """The probe centre pressed ``depth`` [m] along the outward normal at the surface node nearest
    to patch ``p``'s centre."""
    x = problem.mesh.points
    nodes = np.asarray(rt.surface_nodes)
    c = int(nodes[np.argmin(np.linalg.norm(x[nodes] - rt.centres[p], axis=1))])
    normal = vertex_normals(x, problem.boundary_faces())[c]
    return x[c] + (RADIUS - depth) * normal, normal


def test_a_patched_vrom_steps_in_the_loop_and_pushes_back_at_a_centre(vrom, problem):
    model = rm.ReducedModel.load(vrom, problem)
    rt = model.runtime()
    assert isinstance(rt, PatchedRuntime)
    p = 1
    above, normal = centre_press(problem, rt, p, -0.002)
    pressed, _ = centre_press(problem, rt, p, 0.003)
    with RealtimeLoop(rt, probe_radius=RADIUS, realtime_priority=False, log_overruns=False) as loop:
        assert loop.kind == "patched" and loop.stats()["target_hz"] == 1000.0
        loop.set_probe(above)
        until("a step above the surface", lambda: loop.snapshot()["probe"] is not None)
        loop.set_probe(pressed)
        seq0 = loop.snapshot()["seq"]
        until("the press in contact", lambda: (s := loop.snapshot())["seq"] > seq0 + 20 and s["contacts"] > 0)
        s = loop.snapshot()
        stats = loop.stats()
    # from rest the first load picks its patch: the one of this centre, without a switch
    assert s["patch"] == p and s["patch_switches"] == 0 and stats["patch_switches"] == 0
    assert s["xi"].shape == (rt.n_modes_of(p),)
    f = s["probe_force"]
    assert np.dot(f, normal) > 0.5 * np.linalg.norm(f) > 0, f  # pushes the probe out of the organ
    np.testing.assert_array_equal(s["haptic_force"], f)  # no switch: nothing blended
    assert s["blending"] is False and stats["blended_steps"] == 0


def test_the_error_check_judges_the_active_patch_of_a_patched_loop(vrom, problem):
    from viscera.viewer.sources import error_check_for

    model = rm.ReducedModel.load(vrom, problem)
    rt = model.runtime()
    check, threshold, why = error_check_for(model, rt)
    assert check is not None, why
    p = 2
    above, _ = centre_press(problem, rt, p, -0.002)
    pressed, _ = centre_press(problem, rt, p, 0.003)
    with RealtimeLoop(rt, probe_radius=RADIUS, realtime_priority=False, log_overruns=False, error_check=check,
                      error_threshold=threshold, error_check_rate_hz=50.0) as loop:
        assert loop.error_indicator == "newton_check"
        loop.set_probe(above)
        until("a step above the surface", lambda: loop.snapshot()["probe"] is not None)
        loop.set_probe(pressed)
        seq0 = loop.snapshot()["seq"]

        def checked() -> bool:
            c = loop.snapshot()["error_check"]
            return c["contact"] is True and c["state_seq"] > seq0 and not c["pending"]

        until("a check of the press", checked)
        s = loop.snapshot()
    c = s["error_check"]
    assert s["patch"] == p
    assert not c["failed"] and c["estimate"] is not None and 0 < c["estimate"] < np.inf, c
    assert s["error_estimate"] == c["estimate"]


def test_the_viewer_names_the_active_patch_of_a_patched_model():
    from viscera.viewer.panel import patch_markdown

    assert patch_markdown({"patch": None}) is None
    assert patch_markdown({}) is None
    assert patch_markdown({"patch": 3, "patch_switches": 1, "blending": False}) == "Active patch 3 (1 switch)"
    text = patch_markdown({"patch": 0, "patch_switches": 2, "blending": True})
    assert text.startswith("Active patch 0 (2 switches)") and "blended" in text


def test_a_patched_runtime_steps_beside_the_full_model_and_a_full_one_cannot(vrom, problem):
    from viscera.viewer.sources import full_runtime

    model = rm.ReducedModel.load(vrom, problem)
    rt = model.runtime()
    full = full_runtime(model, np.asarray(rt.surface_nodes, dtype=np.int64))
    loop = RealtimeLoop(full, fallback=rt)
    assert loop.kind == "full" and loop.has_fallback
    with pytest.raises(TypeError, match="ReducedRuntime or a PatchedRuntime"):
        RealtimeLoop(full, fallback=full)


def test_the_switch_blend_binding_keeps_the_force_at_a_switch_and_approaches_the_new_one():
    from viscera._core import SwitchBlend

    tau, dt = SwitchBlend.TIME_CONSTANT, 1e-3
    assert 0.02 <= tau <= 0.05
    b = SwitchBlend()
    old, new = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.5])
    np.testing.assert_array_equal(b.update(old, False, dt)[0], old)
    f, blending, limited = b.update(new, True, dt)
    np.testing.assert_allclose(f, old, atol=1e-15)
    assert blending and not limited
    for k in range(1, 200):
        f, blending, _ = b.update(new, False, dt)
        # F_new - d exp(-t / tau), d = F_new - F_old at the switch
        np.testing.assert_allclose(f, new - (new - old) * np.exp(-k * dt / tau), rtol=1e-12)
    assert not blending
    with pytest.raises(ValueError, match="finite"):
        b.update([np.nan, 0.0, 0.0], False, dt)
