"""Implicit dynamics (Newmark, consistent mass, Rayleigh damping) against the modal solution of
the linearised problem.

A liver cantilever (6 cm x 2 cm x 1 cm, 12 x 2 x 2 cells mirrored about y = 1 cm, tet4anp,
rho = 1000 kg/m^3; coarse, hence stiff, which does not matter here) is released from rest from
its static deflection under a small tip load (7e-5 L) and vibrates freely in its first bending
mode (in z, the thin direction). Reference values come from scipy: the consistent mass matrix
M_ab = rho V (1 + delta_ab) / 20 per direction (tests/conftest.py), the tangent K from
Model.assemble at the undeformed state, and the first eigenpair of (K_ff, M_ff).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as spl

import viscera as vc
from conftest import consistent_mass, csc, mirrored_box_grid, nodes_at

L, B, H = 0.06, 0.02, 0.01
RHO = 1000.0
STEPS_PER_PERIOD = 40


@pytest.fixture(scope="module")
def beam():
    mesh = mirrored_box_grid([12, 1, 2], [L, B / 2, H])  # symmetric about y = B / 2
    clamp = nodes_at(mesh, 0, 0.0)
    tip = nodes_at(mesh, 0, L)
    material = vc.Material.liver()
    model = vc.Model(mesh, material, density=RHO, fixed=clamp)
    free = ~model.constrained.ravel()
    M = consistent_mass(mesh, RHO)
    K = csc(model.assemble(np.zeros((mesh.n_nodes, 3))))
    Kff, Mff = K[free][:, free], M[free][:, free]
    w2, modes = spl.eigsh(Kff.tocsc(), k=2, M=Mff.tocsc(), sigma=0.0, which="LM")
    omega = np.sqrt(w2)
    phi = np.zeros(model.n_dofs)
    phi[free] = modes[:, 0] / np.sqrt(modes[:, 0] @ (Mff @ modes[:, 0]))  # M-normalised

    loaded = vc.Model(mesh, material, density=RHO, fixed=clamp,
                      loads=[vc.Load.nodal_force(tip, [0.0, 0.0, -2e-6 / len(tip)])])
    static = loaded.new_state()
    vc.Solver(rtol=1e-12).static(loaded, static, n_steps=1)
    return {
        "mesh": mesh, "model": model, "tip": tip, "M": M, "K": K, "free": free,
        "omega": omega, "phi": phi, "u0": static.displacement,
    }


def released(beam):
    state = beam["model"].new_state()
    state.displacement = beam["u0"]
    return state


def test_reference_problem(beam):
    """Guards for the set-up: the first mode bends in z (the symmetric mesh keeps it free of
    sideways bending), apart from the second (bending in y, measured 1.22 omega1); the initial
    deflection is small."""
    omega, phi = beam["omega"], beam["phi"].reshape(-1, 3)
    assert omega[1] > 1.15 * omega[0]
    tip = phi[beam["tip"]].mean(axis=0)
    assert abs(tip[1]) < 1e-8 * abs(tip[2])
    w0 = beam["u0"][beam["tip"], 2].mean()
    assert -1e-3 * L < w0 < -1e-5 * L


def test_initial_acceleration_uses_the_consistent_mass(beam):
    """Released from rest at t = 0, the state's acceleration is solved from M a0 = -f_int(u0)
    on the free dofs (zero on the clamp); dynamic() to t_end = t0 does just that."""
    model, free, M = beam["model"], beam["free"], beam["M"]
    state = released(beam)
    rec = vc.Solver(rtol=1e-10).dynamic(model, state, 0.0, 1e-3)
    assert len(rec["time"]) == 0 and state.time == 0.0
    f_int = model.assemble(beam["u0"], tangent=False)["internal_force"].ravel()
    a0 = np.zeros(model.n_dofs)
    a0[free] = spl.spsolve(M[free][:, free].tocsc(), -f_int[free])
    a = state.acceleration.ravel()
    assert np.abs(a - a0).max() <= 1e-9 * np.abs(a0).max()
    assert not a[~free].any() and not state.velocity.any()


@pytest.fixture(scope="module")
def free_vibration(beam):
    """Four periods of undamped average-acceleration Newmark, run in chunks of four steps so
    that the engine's own velocities can be read between chunks."""
    model, M = beam["model"], beam["M"]
    T1 = 2 * np.pi / beam["omega"][0]
    dt = T1 / STEPS_PER_PERIOD
    state = released(beam)
    solver = vc.Solver(rtol=1e-10)
    times, tip_w, energy, kinetic = [0.0], [beam["u0"][beam["tip"], 2].mean()], [], []

    def sample():
        v = state.velocity.ravel()
        ke = 0.5 * v @ (M @ v)
        kinetic.append(ke)
        energy.append(ke + model.fields(state)["strain_energy"])

    sample()
    chunk = 4
    for k in range(chunk, 4 * STEPS_PER_PERIOD + 1, chunk):
        rec = solver.dynamic(model, state, k * dt, dt, record_nodes=beam["tip"])
        times.extend(rec["time"])
        tip_w.extend(rec["displacement"][:, :, 2].mean(axis=1))
        sample()
    return {"T1": T1, "dt": dt, "time": np.array(times), "w": np.array(tip_w),
            "energy": np.array(energy), "kinetic": np.array(kinetic), "state": state}


def test_time_grid(free_vibration):
    t, dt = free_vibration["time"], free_vibration["dt"]
    assert len(t) == 4 * STEPS_PER_PERIOD + 1
    np.testing.assert_allclose(np.diff(t), dt, rtol=1e-9)


def test_total_energy_is_conserved(free_vibration):
    """Average acceleration conserves the energy of a linear system exactly; at this small
    amplitude the drift is measured at 2e-5 over four periods (1 % is the requirement)."""
    E, KE = free_vibration["energy"], free_vibration["kinetic"]
    assert E[0] > 0 and KE[0] == 0.0
    assert KE.max() > 0.9 * E[0]  # the energy really goes back and forth
    assert np.abs(E - E[0]).max() <= 1e-3 * E[0]


def test_period_matches_the_first_eigenfrequency(free_vibration):
    """Upward zero crossings of the tip deflection (linear interpolation) over four periods.
    Newmark's period elongation at dt = T/40 is (omega dt)^2 / 12 = 0.2 % (the first modal
    coordinate shows exactly that); the tip crossings come 0.3 % early, as the static
    deflection also excites higher modes a little."""
    t, w = free_vibration["time"], free_vibration["w"]
    up = np.flatnonzero((w[:-1] < 0) & (w[1:] >= 0))
    crossings = t[up] - w[up] * (t[up + 1] - t[up]) / (w[up + 1] - w[up])
    assert len(crossings) >= 3
    period = (crossings[-1] - crossings[0]) / (len(crossings) - 1)
    assert period == pytest.approx(free_vibration["T1"], rel=0.02)


def test_chunked_run_equals_one_run(beam, free_vibration):
    """Resuming dynamics call after call is the same as one call (state carries u, v, a, t)."""
    state = released(beam)
    n = 12
    vc.Solver(rtol=1e-10).dynamic(beam["model"], state, n * free_vibration["dt"], free_vibration["dt"])
    chunked = released(beam)
    s = vc.Solver(rtol=1e-10)
    for k in range(1, n + 1):
        s.dynamic(beam["model"], chunked, k * free_vibration["dt"], free_vibration["dt"])
    scale = np.abs(beam["u0"]).max()
    assert np.abs(chunked.displacement - state.displacement).max() <= 1e-10 * scale
    assert chunked.time == pytest.approx(state.time, rel=1e-12)


def _modal_peaks(beam, rec, u0):
    """Troughs of the first modal coordinate q1 = phi1^T M u (parabolic interpolation)."""
    q = np.concatenate([[beam["phi"] @ (beam["M"] @ u0.ravel())],
                        rec["fields"].reshape(len(rec["time"]), -1) @ (beam["M"] @ beam["phi"])])
    t = np.concatenate([[0.0], rec["time"]])
    q = q * np.sign(q[0])  # start at a maximum
    k = np.flatnonzero((q[1:-1] > q[:-2]) & (q[1:-1] >= q[2:])) + 1
    y0, y1, y2 = q[k - 1], q[k], q[k + 1]
    d = 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)
    dt = t[1] - t[0]
    return np.concatenate([[0.0], t[k] + d * dt]), np.concatenate([[q[0]], y1 - 0.25 * (y0 - y2) * d])


@pytest.mark.parametrize("kind", ["mass", "stiffness"])
def test_rayleigh_damping_decay_rate(beam, kind):
    """Mass-proportional damping C = alpha M decays every mode at the rate alpha / 2; stiffness-
    proportional damping C = beta K0 decays mode 1 at beta omega1^2 / 2. Either way the log
    decrement of the first modal amplitude is rate * T_d, here set to 0.1 per period."""
    omega = beam["omega"][0]
    T1 = 2 * np.pi / omega
    rate = 0.1 / T1
    damping = {"alpha_mass": 2 * rate} if kind == "mass" else {"beta_stiffness": 2 * rate / omega**2}
    state = released(beam)
    rec = vc.Solver(rtol=1e-10).dynamic(
        beam["model"], state, 4 * T1, T1 / STEPS_PER_PERIOD, record_fields=True, **damping
    )
    t, peaks = _modal_peaks(beam, rec, beam["u0"])
    assert len(peaks) >= 4
    decrement = np.log(peaks[:-1] / peaks[1:])
    assert np.all(np.diff(peaks) < 0)
    np.testing.assert_allclose(decrement, rate * np.diff(t), rtol=0.1)
    # Overall fit of ln(peak) against time (measured 0.6 % below the rate).
    slope = np.polyfit(t, np.log(peaks), 1)[0]
    assert -slope == pytest.approx(rate, rel=0.03)


def test_solver_reused_on_a_model_with_another_density(beam):
    mesh, clamp = beam["mesh"], nodes_at(beam["mesh"], 0, 0.0)
    heavy = vc.Model(mesh, vc.Material.liver(), density=4 * RHO, fixed=clamp, loads=[vc.Load.gravity(4 * RHO)])
    reference = heavy.new_state()
    vc.Solver().dynamic(heavy, reference, 0.0, 1e-3)
    shared = vc.Solver()
    light = vc.Model(mesh, vc.Material.liver(), density=RHO, fixed=clamp, loads=[vc.Load.gravity(RHO)])
    shared.dynamic(light, light.new_state(), 0.0, 1e-3)
    reused = heavy.new_state()
    shared.dynamic(heavy, reused, 0.0, 1e-3)
    np.testing.assert_allclose(reused.acceleration, reference.acceleration, rtol=1e-10, atol=1e-12)
