"""The full nonlinear model stepped online (FullRuntime) and in the real-time loop, side by side with
the reduced model of tests/realtime_model.py on the same block (6 x 6 x 3 cm, E = 5 kPa, nu = 0.3,
tet4, base fixed) with the same surface rows.

The full block is viscoelastic (Prony g = 0.3, 0.2 at tau = 0.5 s, 5 s; g_inf = 0.5, i.e. the long-term
compliance is twice the instantaneous one, as the reduced block's creep terms 0.6 + 0.4 say).
No test depends on the machine's speed (the loops are polled until they have stepped); the rates
are measured by benchmarks/realtime_rate.py.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

import viscera as vc
from realtime_model import LX, LZ, build_runtime, probe_above_centre
from viscera.realtime import FullRuntime, RealtimeLoop, ReducedRuntime

PRONY = [(0.3, 0.5), (0.2, 5.0)]
E, NU = 5000.0, 0.3
MU, LAM = E / (2 * (1 + NU)), E * NU / ((1 + NU) * (1 - 2 * NU))


def _block_model(material: vc.Material, prony: vc.Prony | None) -> vc.Model:
    mesh = vc.Mesh.box_grid([6, 6, 3], [LX, LX, LZ])
    fixed = np.flatnonzero(np.abs(mesh.points[:, 2]) < 1e-12)
    return vc.Model(mesh, material, element="tet4", prony=prony, fixed=fixed.tolist())


def _wait_for_steps(loop: RealtimeLoop, steps: int, timeout_s: float = 120.0) -> None:
    """Polls until the loop has done ``steps`` more steps than when called (the timeout only guards
    against a hang). Counted from the call, not from the loop's start: a free-running loop may have
    stepped many times before the probe was set, and the step running during the call may have
    read the old input, so callers ask for at least 2."""
    target = loop.stats()["steps"] + steps
    end = time.monotonic() + timeout_s
    while loop.stats()["steps"] < target:
        assert time.monotonic() < end, f"the loop did not reach {steps} steps in {timeout_s} s"
        time.sleep(0.05)


@pytest.fixture(scope="module")
def reduced() -> ReducedRuntime:
    return build_runtime()


@pytest.fixture(scope="module")
def full(reduced) -> FullRuntime:
    model = _block_model(vc.Material.neo_hookean_from_young_poisson(E, NU), vc.Prony(PRONY))
    return FullRuntime(model, reduced.surface_nodes)


def test_surface_rows_match_the_reduced_runtime(reduced, full):
    assert np.array_equal(full.surface_nodes, reduced.surface_nodes)
    assert np.array_equal(full.reference_surface, reduced.reference_surface)
    assert full.surface_triangles.shape[1] == 3 and full.surface_triangles.max() < full.n_surface
    assert full.default_contact_stiffness > 0


def test_pushed_probe_gives_an_opposing_force_growing_with_depth(full):
    fz = []
    for depth in (0.5e-3, 1e-3, 2e-3, 4e-3):
        state = full.new_state()
        out = full.step(state, probe_above_centre(depth), 1e-3)
        assert out["converged"] and out["contacts"] >= 1, out
        f = out["probe_force"]
        assert np.hypot(f[0], f[1]) < 0.1 * f[2], f
        fz.append(f[2])
    assert fz[0] > 0 and np.all(np.diff(fz) > 0), fz
    away = full.step(full.new_state(), probe_above_centre(-1e-3), 1e-3)
    assert away["contacts"] == 0 and np.all(away["probe_force"] == 0)


def indentation_modulus_ratio(t: np.ndarray) -> np.ndarray:
    """M(t) / M(0) of the block: the indentation modulus M = E / (1 - nu^2) = 4 G (3 K + G) / (3 K + 4 G)
    that sets the force of any axisymmetric indenter on a linear half-space at a held depth (Sneddon 1965),
    with the shear modulus relaxing as G(t) = G_0 (g_inf + sum_k g_k exp(-t / tau_k)) and the bulk modulus
    K elastic (the QLV of the compressible neo-Hookean acts on its shear part, docs/theory.md)."""
    e, nu = 5000.0, 0.3
    g0, k = e / (2 * (1 + nu)), e / (3 * (1 - 2 * nu))
    g_inf = 1 - sum(g for g, _ in PRONY)

    def m(t):
        g = g0 * (g_inf + sum(gk * np.exp(-t / tau) for gk, tau in PRONY))
        return 4 * g * (3 * k + g) / (3 * k + 4 * g)

    return m(np.asarray(t)) / m(0.0)


def test_held_probe_force_relaxes(full):
    state = full.new_state()
    p = probe_above_centre(2e-3, radius=0.012)
    first = full.step(state, p, 1e-3, radius=0.012)["probe_force"][2]
    forces = np.array([full.step(state, p, 0.5, radius=0.012)["probe_force"][2] for _ in range(12)])
    assert state.time == pytest.approx(6.001)
    assert np.all(np.diff(forces) <= 1e-9 * first), forces
    # At a held small depth the force follows the indentation modulus of the relaxing material:
    # M(6 s) / M(0) = 0.633 here (g_inf = 0.5 on the shear modulus only). The penalty (about 20 x
    # the patch's stiffness) and the finite block move it by about 2%.
    t = 1e-3 + 0.5 * np.arange(1, 13)
    ratio = forces / first / (indentation_modulus_ratio(t) / indentation_modulus_ratio(1e-3))
    assert np.all(np.abs(ratio - 1) < 0.04), (first, forces, ratio)


def test_held_probe_force_relaxes_to_the_long_term_elastic_force(full, reduced):
    state = full.new_state()
    k = full.default_contact_stiffness  # the same penalty for the relaxed model below
    p = probe_above_centre(2e-3, radius=0.012)
    first = full.step(state, p, 1e-3, radius=0.012, stiffness=k)["probe_force"][2]
    forces = [full.step(state, p, 0.5, radius=0.012, stiffness=k)["probe_force"][2] for _ in range(12)]
    assert state.time == pytest.approx(6.001)
    assert np.all(np.diff(forces) <= 1e-9 * first), forces
    # Held for 11 tau_2 more, the history has died out (e^-11 = 2e-5): the force is that of the
    # fully relaxed material, here a neo-Hookean with mu g_inf and the same lambda (the law's
    # element part W_e relaxes, its volumetric part lambda/2 (ln J)^2 does not).
    for _ in range(11):
        forces.append(full.step(state, p, 5.0, radius=0.012, stiffness=k)["probe_force"][2])
    g_inf = 1.0 - sum(g for g, _ in PRONY)
    relaxed = FullRuntime(_block_model(vc.Material.neo_hookean(g_inf * MU, LAM), None), reduced.surface_nodes)
    # The contact normals are frozen at each step's start, so the held elastic probe too needs a few
    # steps to settle (1% in the first, 4e-6 after six).
    held = relaxed.new_state()
    for _ in range(12):
        long_term = relaxed.step(held, p, 1.0, radius=0.012, stiffness=k)["probe_force"][2]
    assert forces[-1] == pytest.approx(long_term, rel=1e-4), (first, forces[-1], long_term)
    assert long_term < 0.9 * first


def test_reduced_runtime_matches_the_full_model_when_its_basis_spans_the_contact(full):
    """The reduced model is the Galerkin projection of the linearised full model. With a basis
    holding every static response to forces at the top nodes near the centre (r = 27, the single
    contact node among them), it is exact for the linear problem, so it differs from the full
    nonlinear model only by the nonlinearity, which vanishes with the depth (0.8% at 0.5 mm, 2.9%
    at 2 mm measured). A truncated basis (r = 8) is stiffer (a Ritz subspace), never softer."""
    complete = build_runtime(r=27)
    k = complete.default_contact_stiffness
    ratios = []
    for depth in (0.5e-3, 2e-3):
        p = probe_above_centre(depth)
        fr = complete.step(complete.new_state(), p, 1e-3, stiffness=k)["probe_force"]
        ff = full.step(full.new_state(), p, 1e-3, stiffness=k)["probe_force"]
        assert fr @ ff / (np.linalg.norm(fr) * np.linalg.norm(ff)) > 0.999, (fr, ff)
        ratios.append(np.linalg.norm(ff) / np.linalg.norm(fr))
    assert abs(ratios[0] - 1) < 0.015, ratios
    assert abs(ratios[1] - 1) < 0.05 and abs(ratios[1] - 1) > abs(ratios[0] - 1), ratios
    truncated = build_runtime(r=8)
    p = probe_above_centre(0.5e-3)
    f8 = truncated.step(truncated.new_state(), p, 1e-3, stiffness=k)["probe_force"][2]
    f27 = complete.step(complete.new_state(), p, 1e-3, stiffness=k)["probe_force"][2]
    assert f8 > f27, (f8, f27)


def test_full_loop_runs_free_and_reports_its_own_rate(reduced, full):
    with RealtimeLoop(full, log_overruns=False) as loop:
        assert loop.kind == "full" and loop._loop.rate_hz == 0.0
        loop.set_probe(probe_above_centre(2e-3))
        _wait_for_steps(loop, 5)
        snap = loop.snapshot()
        stats = loop.stats()
    assert not loop.running
    print(stats)
    assert stats["steps"] >= 5 and stats["rate_hz"] > 0, stats
    assert (stats["target_hz"], stats["deadline_misses"], stats["skipped_slots"]) == (0.0, 0, 0)
    assert not stats["realtime_priority"]
    assert snap["surface_positions"].shape == (reduced.n_surface, 3)
    assert snap["probe_force"][2] > 0 and snap["contacts"] > 0, snap
    # Each step covers the wall time since the last one, capped at max_dt.
    assert 0 < snap["time"] <= snap["seq"] * full.max_dt + 1e-9
    # The same loop API with the reduced model and the same rows.
    with RealtimeLoop(reduced, log_overruns=False) as loop:
        assert loop.kind == "reduced" and loop._loop.rate_hz == 1000.0
        loop.set_probe(probe_above_centre(2e-3))
        _wait_for_steps(loop, 2)
        rsnap = loop.snapshot()
    assert rsnap["surface_positions"].shape == snap["surface_positions"].shape


def test_full_loop_at_a_target_rate_steps_by_its_capped_period(full):
    with RealtimeLoop(full, rate_hz=5.0, log_overruns=False) as loop:
        loop.set_probe(probe_above_centre(1e-3))
        _wait_for_steps(loop, 3)
        snap = loop.snapshot()
        stats = loop.stats()
    assert stats["target_hz"] == 5.0 and stats["steps"] >= 3
    # Missed or not (that depends on the machine), each step covers its slots (0.2 s, more after a
    # miss) capped at the runtime's max_dt, so the simulated time is exact whatever the speed.
    assert snap["time"] == pytest.approx(snap["seq"] * min(0.2, full.max_dt), rel=1e-12), snap
    assert 0 <= stats["deadline_misses"] <= stats["steps"], stats


def test_bad_inputs_raise_named_errors(full):
    model = full.model
    with pytest.raises(vc.ParameterError, match="surface_nodes is empty"):
        FullRuntime(model, np.zeros(0, np.int64))
    with pytest.raises(vc.ParameterError, match="listed twice"):
        FullRuntime(model, np.array([3, 3]))
    with pytest.raises(vc.ParameterError, match="max_dt"):
        FullRuntime(model, full.surface_nodes, max_dt=0.0)
    with pytest.raises(vc.ParameterError, match="rtol"):
        FullRuntime(model, full.surface_nodes, rtol=1.0)
    # Counts too large or negative name the argument (not a bare OverflowError from the binding).
    for bad in (2**64, -1):
        with pytest.raises(ValueError, match="max_iterations"):
            FullRuntime(model, full.surface_nodes, max_iterations=bad)
    with pytest.raises(TypeError, match="max_iterations must be an integer"):
        FullRuntime(model, full.surface_nodes, max_iterations=2.5)
    with pytest.raises(vc.ParameterError, match="dt"):
        full.step(full.new_state(), None, 0.0)
    other = FullRuntime(model, full.surface_nodes)
    with pytest.raises(vc.StateMismatchError):
        other.step(full.new_state(), None, 1e-3)
    with pytest.raises(TypeError, match="ReducedRuntime, PatchedRuntime or FullRuntime"):
        RealtimeLoop(model)
