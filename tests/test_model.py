"""API behaviour of Mesh, Material, Prony, TimeFunction, Model, State and Solver, each checked
against physics: beam theory, global equilibrium, Clapeyron's theorem, path independence of
hyperelasticity, QLV's relaxed limit, material-law identities, finite differences."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as spl

import viscera as vc
from conftest import body_nodal_forces, csc, face_nodal_forces, faces_at, mirrored_box_grid, nodes_at

LIVER = vc.Material.liver()


def youngs_modulus(material: vc.Material) -> float:
    mu, kappa = material.shear_modulus, material.bulk_modulus
    return 9.0 * kappa * mu / (3.0 * kappa + mu)


def poisson_ratio(material: vc.Material) -> float:
    mu, kappa = material.shear_modulus, material.bulk_modulus
    return (3.0 * kappa - 2.0 * mu) / (2.0 * (3.0 * kappa + mu))


# ----------------------------------------------------------------------------------------------
# Static analyses


@pytest.mark.parametrize(
    ("material", "tolerance"),
    [(vc.Material.neo_hookean_from_young_poisson(5e3, 0.45), 0.03), (LIVER, 0.07)],
    ids=["nu=0.45", "liver"],
)
def test_gravity_sag_of_a_cantilever_matches_beam_theory(material, tolerance):
    """Cantilever (L = 10 cm, h = 1 cm, width 2 h / k) clamped at x = 0, sagging under
    (scaled-down) gravity, with the locking-free tet4anp: tip deflection against Euler-Bernoulli
    plus Timoshenko shear, w = q L^4 / (8 E I) + q L^2 / (2 k G A), k = 10 (1 + nu) / (12 + 11 nu)
    (Cowper). The mesh is symmetric about the mid-plane y = h / k (see mirrored_box_grid).

    Linear tetrahedra are stiff in bending and converge from below, so the h^2 Richardson
    extrapolation of k = 4 and 8 cells through the depth is compared. Measured w / w_beam:
    nu = 0.45: 0.817, 0.937 -> 0.977; liver (nu = 0.4995): 0.673, 0.873 -> 0.940. The full clamp
    (no Poisson contraction at the root) stiffens the 3-D bar by about 2 %, and tet4anp keeps
    some volumetric stiffening in bending as nu -> 1/2 that vanishes only slowly with h (the
    liver's end-section rotation reaches 0.95 of beam theory at k = 16, 0.97 at k = 24).
    """
    L, h, rho, g = 0.1, 0.01, 1000.0, 1e-3
    E, nu, G = youngs_modulus(material), poisson_ratio(material), material.shear_modulus
    deflection = {}
    for k in (4, 8):
        b = 2.0 * h / k
        mesh = mirrored_box_grid([10 * k, 1, k], [L, b / 2.0, h])
        model = vc.Model(mesh, material, element="tet4anp", fixed=nodes_at(mesh, 0, 0.0),
                         loads=[vc.Load.gravity(rho, [0.0, 0.0, -g])])
        state = model.new_state()
        vc.Solver().static(model, state, n_steps=1)
        tip = state.displacement[nodes_at(mesh, 0, L)]
        assert np.abs(tip[:, 2]).max() < 1e-2 * L  # small deflection: the linear regime
        assert np.abs(tip[:, 1]).max() < 1e-4 * np.abs(tip[:, 2]).max()  # no sideways bending
        q, I, A = rho * g * b * h, b * h**3 / 12.0, b * h
        shear = 10.0 * (1.0 + nu) / (12.0 + 11.0 * nu)
        beam = q * L**4 / (8.0 * E * I) + q * L**2 / (2.0 * shear * G * A)
        deflection[k] = -tip[:, 2].mean() / beam
    assert deflection[4] < deflection[8] < 1.0
    richardson = (4.0 * deflection[8] - deflection[4]) / 3.0
    assert richardson == pytest.approx(1.0, abs=tolerance)


@pytest.fixture(scope="module")
def large_bend(bar):
    """The bar under a skewed body force and a tip force: the end moves by 0.37 L, principal
    stretches 0.86 to 1.20."""
    body = [900.0, -1500.0, -6000.0]  # N/m^3
    tip = nodes_at(bar, 0, 0.04)
    force = [3e-4, 6e-4, -9e-4]  # N per tip node
    model = vc.Model(
        bar,
        vc.Material.neo_hookean_from_young_poisson(1e4, 0.45),
        fixed=nodes_at(bar, 0, 0.0),
        loads=[vc.Load.body_force(body), vc.Load.nodal_force(tip, force)],
    )
    state = model.new_state()
    steps = vc.Solver(rtol=1e-12).static(model, state, n_steps=4)
    f_ext = body_nodal_forces(bar, body)
    f_ext[tip] += force
    return model, state, steps, f_ext


def test_static_returns_one_record_per_increment(large_bend):
    _, _, steps, _ = large_bend
    assert len(steps) == 4
    for step in steps:
        assert set(step) == {"iterations", "residuals"}
        assert step["iterations"] >= 2 and len(step["residuals"]) == step["iterations"] + 1
        assert step["residuals"][-1] < 1e-8 * step["residuals"][0]


def test_reactions_balance_the_applied_load(large_bend):
    """Global equilibrium of the deformed body: free dofs carry no reaction; the support reactions
    sum to minus the applied load (all three components) and cancel its moment about the origin,
    taken in the deformed configuration (dead loads, objective internal forces)."""
    model, state, _, f_ext = large_bend
    u = state.displacement
    assert np.abs(u).max() > 0.3 * 0.04  # large deflection
    r = model.fields(state)["reactions"]
    total = f_ext.sum(axis=0)
    assert np.all(np.abs(total) > 0)
    scale = np.linalg.norm(total)
    assert np.abs(r[~model.constrained]).max() < 1e-10 * scale
    fixed = model.constrained.all(axis=1)
    np.testing.assert_allclose(r[fixed].sum(axis=0), -total, rtol=1e-10, atol=1e-12 * scale)
    x = model.mesh.points + u
    moment = np.cross(x, r).sum(axis=0) + np.cross(x, f_ext).sum(axis=0)
    assert np.linalg.norm(moment) < 1e-10 * scale * 0.04
    # The same holds for the engine's own load vector: f_ext = f_int - reactions.
    f_int = model.assemble(u, tangent=False)["internal_force"]
    np.testing.assert_allclose(f_int - r, f_ext, rtol=0, atol=1e-12 * scale)


def test_strain_energy_is_half_the_external_work_in_the_linear_regime():
    """Clapeyron: U = f.u / 2 for a linear response (tip deflection 1.6e-4 L; measured 1e-5)."""
    mesh = vc.Mesh.box_grid([10, 2, 2], [0.05, 0.01, 0.01])
    body = [0.0, 0.0, -1.0]
    model = vc.Model(mesh, LIVER, fixed=nodes_at(mesh, 0, 0.0), loads=[vc.Load.body_force(body)])
    state = model.new_state()
    vc.Solver(rtol=1e-12).static(model, state, n_steps=1)
    u = state.displacement
    work = np.sum(body_nodal_forces(mesh, body) * u)
    assert work > 0
    assert model.fields(state)["strain_energy"] == pytest.approx(0.5 * work, rel=1e-3)


def _ramped_stretch_and_bend(bar, time=None):
    tip = nodes_at(bar, 0, 0.04)
    return vc.Model(
        bar,
        LIVER,
        fixed=nodes_at(bar, 0, 0.0),
        dirichlet=[vc.Dirichlet(tip, "x", [0.006, 0.0, 0.0], time=time)],  # 15 % stretch
        loads=[vc.Load.nodal_force(tip, [0.0, 1e-5, -1e-4], time=time)],
    )


def test_quasi_static_ramp_reaches_the_static_solution(bar):
    """Hyperelasticity is path independent: ramping the prescribed stretch and the load in time
    ends where one static solve does."""
    ramped = _ramped_stretch_and_bend(bar, vc.TimeFunction.ramp(0.0, 1.0))
    state = ramped.new_state()
    solver = vc.Solver(rtol=1e-12)
    rec = solver.quasi_static(ramped, state, 1.0, 0.125)
    np.testing.assert_allclose(rec["time"][4:], np.arange(1, 9) * 0.125, rtol=1e-14)
    assert state.time == 1.0

    held = _ramped_stretch_and_bend(bar)
    reference = held.new_state()
    vc.Solver(rtol=1e-12).static(held, reference, n_steps=8)
    u, u_ref = state.displacement, reference.displacement
    tip = nodes_at(bar, 0, 0.04)
    np.testing.assert_array_equal(u[tip, 0], 0.006)  # the prescribed stretch is exact
    assert np.abs(u_ref[:, 2]).max() > 1e-4  # and the end is pushed sideways
    assert np.abs(u - u_ref).max() <= 1e-8 * np.abs(u_ref).max()

    # Static analysis uses the loads at the state's time (t = 1): already in equilibrium.
    steps = solver.static(ramped, state, n_steps=1)
    assert steps[0]["iterations"] == 0
    assert np.abs(state.displacement - u).max() == 0.0
    # And a fresh state at t = 0 sees no load at all.
    zero = ramped.new_state()
    solver.static(ramped, zero, n_steps=1)
    assert not zero.displacement.any()


@pytest.fixture(scope="module")
def viscous_bar(bar):
    """QLV liver bar, clamped, with a small step tip load (no cut-backs anywhere)."""
    tip = nodes_at(bar, 0, 0.04)
    return vc.Model(
        bar, LIVER, prony=vc.Prony.liver(), fixed=nodes_at(bar, 0, 0.0),
        loads=[vc.Load.nodal_force(tip, [0.0, 0.0, -2e-5])],
    )


def test_quasi_static_records(viscous_bar):
    model = viscous_bar
    tip = nodes_at(model.mesh, 0, 0.04)
    state = model.new_state()
    calls = []
    rec = vc.Solver().quasi_static(
        model, state, 1.0, 0.25, ramp_steps=3, record_nodes=tip[:2], record_fields=True,
        callback=lambda t, it: calls.append((t, it)),  # returns None: keeps going
    )
    k = 3 + 4  # ramp increments at t = 0, then four time steps
    assert set(rec) == {"time", "iterations", "nodes", "displacement", "fields"}
    assert rec["time"].shape == rec["iterations"].shape == (k,)
    assert rec["iterations"].dtype == np.int64 and rec["nodes"].dtype == np.int64
    np.testing.assert_allclose(rec["time"], [0, 0, 0, 0.25, 0.5, 0.75, 1.0], rtol=1e-14)
    assert rec["nodes"].tolist() == tip[:2]
    assert rec["displacement"].shape == (k, 2, 3)
    assert rec["fields"].shape == (k, model.n_nodes, 3)
    np.testing.assert_array_equal(rec["displacement"], rec["fields"][:, tip[:2]])
    np.testing.assert_array_equal(rec["fields"][-1], state.displacement)
    assert calls == list(zip(rec["time"].tolist(), rec["iterations"].tolist()))
    # The ramp applies the step load in three equal parts (linear regime: thirds of the tip
    # deflection), then the tissue creeps: the deflection grows monotonically in time.
    w = -rec["displacement"][:, 0, 2]
    np.testing.assert_allclose(w[:3] / w[2], [1 / 3, 2 / 3, 1], rtol=2e-3)
    assert np.all(np.diff(w[2:]) > 0)

    plain = vc.Solver().quasi_static(model, model.new_state(), 0.5, 0.25)
    assert set(plain) == {"time", "iterations", "nodes", "displacement"}
    assert plain["displacement"].shape == (4 + 2, 0, 3)


def test_creep_under_a_step_load_ends_at_the_long_term_response(viscous_bar):
    """Linear QLV under a constant load creeps from the instantaneous to the long-term
    deflection; the end points are the two static limits."""
    model = viscous_bar
    tip = nodes_at(model.mesh, 0, 0.04)
    s = vc.Solver(rtol=1e-11)
    limits = {}
    for limit in ("instantaneous", "long_term"):
        st = model.new_state()
        s.static(model, st, n_steps=1, limit=limit)
        limits[limit] = -st.displacement[tip, 2].mean()
    state = model.new_state()
    rec = s.quasi_static(model, state, 80.0, 2.0, record_nodes=tip)
    w = -rec["displacement"][:, :, 2].mean(axis=1)
    assert np.all(np.diff(w[3:]) > 0)
    assert w[3] == pytest.approx(limits["instantaneous"], rel=1e-6)  # after the ramp at t = 0
    # Creep is slower than relaxation: its slow retardation time is about 9 s here (measured
    # 0.4 % short of the long-term limit at 45 s), so the hold lasts 80 s.
    assert w[-1] == pytest.approx(limits["long_term"], rel=2e-3)
    # Only the shear part relaxes (K_long = g_inf K_dev + K_vol >= g_inf K), so the compliance
    # f.u under this tip load grows by at most 1 / g_inf (measured 2.70, 1 / g_inf = 2.89).
    ratio = limits["long_term"] / limits["instantaneous"]
    assert 2.0 < ratio <= 1 / vc.Prony.liver().g_inf


def _liver_block(force: float, both_ends: bool, time: vc.TimeFunction | None = None) -> tuple[vc.Model, list[int]]:
    """A 40 x 10 x 10 mm QLV liver block (tet4anp) fixed at x = 0 (and x = 40 mm if ``both_ends``),
    ``force`` [N] down on the nodes of the free end (mid-span if both ends are fixed)."""
    bar = vc.Mesh.box_grid([8, 2, 2], [0.04, 0.01, 0.01])
    fixed = nodes_at(bar, 0, 0.0) + (nodes_at(bar, 0, 0.04) if both_ends else [])
    loaded = nodes_at(bar, 0, 0.02 if both_ends else 0.04)
    load = vc.Load.nodal_force(loaded, [0.0, 0.0, -force / len(loaded)], time or vc.TimeFunction.step(0.0))
    return vc.Model(bar, LIVER, prony=vc.Prony.liver(), fixed=fixed, loads=[load]), loaded


@pytest.mark.parametrize(("force", "both_ends"), [(1.0, True), (0.1, False), (0.02, False)])
def test_static_then_quasi_static_continues_as_the_step_load(force, both_ends):
    """The most natural use: a static (instantaneous) solve, then a viscous hold on the same state.
    The static solve leaves the QLV history of a step load (h_k = g_k S_e), so the hold creeps
    exactly as quasi_static alone does after its instantaneous ramp (these cases used to raise
    NotConvergedError at t = 0)."""
    model, loaded = _liver_block(force, both_ends)
    alone = vc.Solver(rtol=1e-10).quasi_static(model, model.new_state(), 4.0, 0.5, record_nodes=loaded)
    state = model.new_state()
    solver = vc.Solver(rtol=1e-10)
    solver.static(model, state, n_steps=10)
    u_static = state.displacement[loaded, 2].mean()
    after = solver.quasi_static(model, state, 4.0, 0.5, record_nodes=loaded)
    on = alone["time"] > 0  # quasi_static alone also records its ramp at t = 0; after a static solve: none
    np.testing.assert_allclose(after["time"], alone["time"][on], rtol=1e-14)
    w, w_ref = after["displacement"][:, :, 2].mean(axis=1), alone["displacement"][on][:, :, 2].mean(axis=1)
    np.testing.assert_allclose(w, w_ref, rtol=1e-6)
    assert np.all(np.diff(w) < 0) and w[0] < u_static < 0  # it creeps downwards from the static deflection


def test_long_term_static_then_quasi_static_does_not_creep():
    model, loaded = _liver_block(0.02, False)
    state = model.new_state()
    solver = vc.Solver(rtol=1e-10)
    solver.static(model, state, n_steps=10, limit="long_term")
    relaxed = state.displacement.copy()
    solver.quasi_static(model, state, 10.0, 1.0)
    assert np.abs(state.displacement - relaxed).max() < 1e-6 * np.abs(relaxed).max()


def test_records_land_on_multiples_of_dt_after_a_first_step_cut_back():
    # A load ramped over the first step, few Newton iterations allowed: the first 0.2 s step is
    # cut back into sub-steps; the records stay on 0.2, 0.4, ... (they came out at 0.1, 0.3, ...).
    model, loaded = _liver_block(0.05, False, vc.TimeFunction.ramp(0.0, 0.2))
    rec = vc.Solver(max_iterations=4).quasi_static(model, model.new_state(), 1.0, 0.2, record_nodes=loaded)
    t = rec["time"][rec["time"] > 0]
    np.testing.assert_allclose(t, 0.2 * np.arange(1, 6), rtol=1e-12)
    assert rec["iterations"][rec["time"] > 0][0] > 4  # the first record sums its cut-back sub-steps


def test_stopping_and_resuming_matches_an_uninterrupted_run(viscous_bar):
    model = viscous_bar
    solver = vc.Solver()
    straight = model.new_state()
    solver.quasi_static(model, straight, 2.0, 0.1)

    stopped = model.new_state()
    rec = solver.quasi_static(model, stopped, 2.0, 0.1, callback=lambda t, it: t < 0.7 - 1e-9)
    assert stopped.time == pytest.approx(0.7)
    assert rec["time"][-1] == stopped.time and len(rec["time"]) == 4 + 7
    assert np.abs(stopped.displacement - straight.displacement).max() > 0  # it did stop early
    rest = solver.quasi_static(model, stopped, 2.0, 0.1)
    assert rest["time"][0] == pytest.approx(0.8)  # no second ramp when resuming at t > 0
    assert stopped.time == straight.time == 2.0
    scale = np.abs(straight.displacement).max()
    assert np.abs(stopped.displacement - straight.displacement).max() <= 1e-10 * scale


def test_stopping_inside_the_ramp_and_resuming(viscous_bar):
    model = viscous_bar
    solver = vc.Solver()
    straight = model.new_state()
    solver.quasi_static(model, straight, 1.0, 0.25)
    stopped = model.new_state()
    calls = []
    rec = solver.quasi_static(model, stopped, 1.0, 0.25, callback=lambda t, it: calls.append(t) or len(calls) < 2)
    assert len(rec["time"]) == 2 and stopped.time == 0.0
    solver.quasi_static(model, stopped, 1.0, 0.25)
    scale = np.abs(straight.displacement).max()
    assert np.abs(stopped.displacement - straight.displacement).max() <= 1e-10 * scale


def test_callback_returning_numpy_false_stops(viscous_bar):
    state = viscous_bar.new_state()
    vc.Solver().quasi_static(viscous_bar, state, 1.0, 0.25, callback=lambda t, it: np.bool_(t < 0.5))
    assert state.time == pytest.approx(0.5)


def test_state_copy_is_independent(viscous_bar):
    model = viscous_bar
    solver = vc.Solver()
    original = model.new_state()
    solver.quasi_static(model, original, 0.5, 0.25)
    u0, t0 = original.displacement, original.time
    branch = original.copy()
    assert branch.time == t0 and np.array_equal(branch.displacement, u0)
    solver.quasi_static(model, branch, 1.5, 0.25)  # a copy belongs to the same model
    assert branch.time == 1.5 and np.abs(branch.displacement - u0).max() > 0
    assert original.time == t0 and np.array_equal(original.displacement, u0)
    original.displacement = np.zeros_like(u0)
    assert np.abs(branch.displacement).max() > 0
    # The copy carried the viscous history: a second run through the same checkpoint ends
    # where the branch does (to round-off of the threaded assembly and factorisation).
    again = model.new_state()
    solver.quasi_static(model, again, 0.5, 0.25)
    solver.quasi_static(model, again, 1.5, 0.25)
    np.testing.assert_allclose(again.displacement, branch.displacement, rtol=0, atol=1e-12 * np.abs(u0).max())


def test_displacement_setter_and_getters_return_copies(viscous_bar):
    state = viscous_bar.new_state()
    u = state.displacement
    u[:] = 1.0
    assert not state.displacement.any()
    target = np.arange(3.0 * viscous_bar.n_nodes).reshape(-1, 3) * 1e-6
    state.displacement = target
    np.testing.assert_array_equal(state.displacement, target)
    target[:] = 0.0
    assert state.displacement.any()
    assert not state.velocity.any() and not state.acceleration.any() and state.time == 0.0


@pytest.fixture(scope="module")
def uniaxial():
    """Homogeneous uniaxial tension of a liver block: symmetry supports on x = 0, y = 0, z = 0
    and a dead traction of 1e-4 mu on x = L, so linear tetrahedra are exact."""
    L = [0.02, 0.01, 0.01]
    mesh = vc.Mesh.box_grid([4, 2, 2], L)
    supports = [vc.Dirichlet(nodes_at(mesh, i, 0.0), "xyz"[i]) for i in range(3)]
    end = faces_at(mesh, 0, L[0])
    t = 1e-4 * LIVER.shear_modulus
    model = vc.Model(mesh, LIVER, prony=vc.Prony.liver(), dirichlet=supports, loads=[vc.Load.traction(end, [t, 0.0, 0.0])])
    states = {}
    for limit in ("instantaneous", "long_term"):
        states[limit] = model.new_state()
        vc.Solver(rtol=1e-12).static(model, states[limit], n_steps=1, limit=limit)
    return model, states, t, L, face_nodal_forces(mesh, end, [t, 0.0, 0.0])


def test_uniaxial_tension_is_homogeneous_and_hookean(uniaxial):
    model, states, t, L, f_ext = uniaxial
    x = model.mesh.points
    u = states["instantaneous"].displacement
    strain = t / youngs_modulus(LIVER)
    np.testing.assert_allclose(u[:, 0], strain * x[:, 0], rtol=1e-3, atol=1e-12 * L[0])
    lateral = -poisson_ratio(LIVER) * strain
    np.testing.assert_allclose(u[:, 1:], lateral * x[:, 1:], rtol=2e-3, atol=1e-12 * L[0])
    fields = model.fields(states["instantaneous"])
    # Cauchy stress of a dead load: t times current length over current area, 1 + eps at nu = 1/2.
    np.testing.assert_allclose(fields["cauchy"][:, 0], t * (1 + strain), rtol=1e-6)
    assert np.abs(fields["cauchy"][:, 1:]).max() < 1e-6 * t
    np.testing.assert_allclose(fields["jacobian"], 1 + strain * (1 - 2 * poisson_ratio(LIVER)), rtol=1e-9)
    assert fields["strain_energy"] == pytest.approx(0.5 * np.sum(f_ext * u), rel=1e-3)


def test_long_term_static_is_the_g_inf_scaled_response(uniaxial):
    """'long_term' scales the shear (element) part by g_inf and keeps the bulk modulus, so the
    stretch grows by E(mu) / E(g_inf mu), which is 1 / g_inf to 2e-4 for this liver law."""
    model, states, *_ = uniaxial
    g_inf = vc.Prony.liver().g_inf
    ratio = states["long_term"].displacement[:, 0].max() / states["instantaneous"].displacement[:, 0].max()
    relaxed = vc.Material.reduced_polynomial([g_inf * LIVER.shear_modulus / 2.0], kappa=LIVER.bulk_modulus)
    assert ratio == pytest.approx(youngs_modulus(LIVER) / youngs_modulus(relaxed), rel=1e-3)
    assert ratio == pytest.approx(1.0 / g_inf, rel=0.01)
    # Without a Prony series the limit changes nothing.
    elastic = vc.Model(model.mesh, LIVER, dirichlet=[vc.Dirichlet(nodes_at(model.mesh, 0, 0.0))], loads=[vc.Load.gravity(1000.0, [0, 0, -1e-3])])
    a, b = elastic.new_state(), elastic.new_state()
    vc.Solver().static(elastic, a, n_steps=1)
    vc.Solver().static(elastic, b, n_steps=1, limit="long_term")
    np.testing.assert_allclose(a.displacement, b.displacement, rtol=0, atol=1e-13 * np.abs(a.displacement).max())


def test_long_term_strain_energy_is_half_the_external_work(uniaxial):
    model, states, _, _, f_ext = uniaxial
    state = states["long_term"]
    assert model.fields(state)["strain_energy"] == pytest.approx(0.5 * np.sum(f_ext * state.displacement), rel=1e-3)


# ----------------------------------------------------------------------------------------------
# Solver object


def test_solver_timings_accumulate_and_reset(viscous_bar):
    s = vc.Solver()
    assert s.timings == {"assembly": 0.0, "factorisation": 0.0, "solve": 0.0, "factorisations": 0, "lblt_fallbacks": 0,
                         "lu_fallbacks": 0, "assembly_passes": 0, "assembly_parallel_passes": 0}
    steps = s.static(viscous_bar, viscous_bar.new_state(), n_steps=2)
    t = s.timings
    assert 1 <= t["factorisations"] <= sum(step["iterations"] for step in steps)
    # One element pass per Newton iteration (line search may add some), some on several threads or none.
    assert t["assembly_passes"] >= sum(step["iterations"] for step in steps)
    assert 0 <= t["assembly_parallel_passes"] <= t["assembly_passes"]
    assert t["assembly"] > 0 and t["factorisation"] > 0 and t["solve"] > 0
    assert 0 <= t["lu_fallbacks"] + t["lblt_fallbacks"] <= t["factorisations"]
    # The fill-reducing ordering of the condensed tangent's Cholesky factor, its size and predicted
    # cost ("" and 0 when every system went through T4ANP's augmented solve instead).
    f = s.factor_info
    assert f["ordering"] in ("", "AMD", "nested dissection")
    assert (f["ordering"] == "") == (f["factor_entries"] == 0)
    assert f["factor_flops"] >= f["factor_entries"]
    s.reset_timings()
    assert s.timings["factorisations"] == 0 and s.timings["assembly"] == 0.0


def test_factor_per_iteration_gives_the_same_answer(viscous_bar):
    """reuse_factor=False factorises every tangent; the Newton iterates are those of the default."""
    a, b = vc.Solver(), vc.Solver(reuse_factor=False)
    sa, sb = viscous_bar.new_state(), viscous_bar.new_state()
    steps_a = a.static(viscous_bar, sa, n_steps=2)
    steps_b = b.static(viscous_bar, sb, n_steps=2)
    assert [s["iterations"] for s in steps_a] == [s["iterations"] for s in steps_b]
    assert b.timings["factorisations"] == sum(s["iterations"] for s in steps_b)
    ua, ub = np.asarray(sa.displacement), np.asarray(sb.displacement)
    assert np.abs(ua - ub).max() <= 1e-9 * np.abs(ua).max()


def test_solver_reused_on_a_model_with_other_supports(bar):
    material = vc.Material.neo_hookean_from_young_poisson(1e4, 0.4)
    left = nodes_at(bar, 0, 0.0)
    a = vc.Model(bar, material, fixed=left, loads=[vc.Load.gravity(1000.0)])
    b = vc.Model(bar, material, fixed=left[:6], loads=[vc.Load.gravity(1000.0)])
    assert (a.n_dofs, a.nnz) == (b.n_dofs, b.nnz) and a.n_free != b.n_free
    fresh = b.new_state()
    vc.Solver().static(b, fresh, n_steps=2)
    shared = vc.Solver()
    shared.static(a, a.new_state(), n_steps=2)
    reused = b.new_state()
    shared.static(b, reused, n_steps=2)
    np.testing.assert_allclose(reused.displacement, fresh.displacement, rtol=1e-10)


# ----------------------------------------------------------------------------------------------
# Model.assemble


MATERIALS = {
    "liver": LIVER,
    "neo_hookean": vc.Material.neo_hookean(1e3, 3e3),
    "mooney_rivlin": vc.Material.mooney_rivlin(400.0, 300.0, 7e4, volumetric="quadratic"),
}


@pytest.fixture(scope="module")
def small_block():
    return vc.Mesh.box_grid([4, 2, 2], [0.02, 0.01, 0.01])


@pytest.mark.parametrize("element", ["tet4", "tet4anp"])
@pytest.mark.parametrize("name", sorted(MATERIALS))
def test_tangent_is_symmetric_and_the_derivative_of_the_internal_force(small_block, name, element):
    model = vc.Model(small_block, MATERIALS[name], element=element, fixed=nodes_at(small_block, 0, 0.0))
    assert model.element == element
    rng = np.random.default_rng(1)
    u = 3e-4 * rng.standard_normal((model.n_nodes, 3))  # strains of order 10 %
    a = model.assemble(u)
    K = csc(a)
    assert K.shape == (model.n_dofs, model.n_dofs) and K.nnz == model.nnz
    assert spl.norm(K - K.T) <= 1e-13 * spl.norm(K)
    # Central differences, error O(h^2): measured 4e-11 relative.
    v = rng.standard_normal((model.n_nodes, 3))
    h = 1e-8
    f = lambda w: model.assemble(w, tangent=False)  # noqa: E731
    plus, minus = f(u + h * v), f(u - h * v)
    Kv = (K @ v.ravel()).reshape(-1, 3)
    fd = (plus["internal_force"] - minus["internal_force"]) / (2 * h)
    assert np.linalg.norm(fd - Kv) <= 1e-8 * np.linalg.norm(Kv)
    # The internal force is the derivative of the energy.
    dE = (plus["energy"] - minus["energy"]) / (2 * h)
    assert dE == pytest.approx(np.sum(a["internal_force"] * v), rel=1e-7)


@pytest.mark.parametrize("element", ["tet4", "tet4anp"])
def test_reference_state_is_stress_free_and_rotations_cost_nothing(small_block, element):
    model = vc.Model(small_block, LIVER, element=element, fixed=nodes_at(small_block, 0, 0.0))
    x = small_block.points
    zero = model.assemble(np.zeros_like(x))
    # Zero up to round-off of the volumetric stress, eps kappa, on element faces of ~0.005 m.
    assert abs(zero["energy"]) <= 1e-15 * LIVER.shear_modulus * small_block.volume
    assert np.abs(zero["internal_force"]).max() <= 1e-14 * LIVER.bulk_modulus * 0.005**2
    K0 = csc(zero)
    for i in range(3):  # rigid translations are in the null space of the full tangent
        t = np.zeros_like(x)
        t[:, i] = 1.0
        assert np.abs(K0 @ t.ravel()).max() <= 1e-12 * spl.norm(K0)
    # A finite rigid rotation: no energy, no internal force (objectivity).
    c, s = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])
    rotated = model.assemble(x @ R.T - x, tangent=False)
    assert set(rotated) == {"energy", "internal_force"}
    assert abs(rotated["energy"]) <= 1e-12 * LIVER.shear_modulus * small_block.volume
    assert np.abs(rotated["internal_force"]).max() <= 1e-10 * LIVER.shear_modulus * 0.01**2


# ----------------------------------------------------------------------------------------------
# Materials, Prony series, time functions


LAWS = {
    "liver": LIVER,
    "yeoh_log_squared": vc.Material.reduced_polynomial([500.0, 80.0, 30.0], kappa=5e5, volumetric="log_squared"),
    "neo_hookean_quadratic": vc.Material.reduced_polynomial([500.0], kappa=5e4, volumetric="quadratic"),
    "mooney_rivlin": vc.Material.mooney_rivlin(400.0, 300.0, 7e4),
    "compressible_neo_hookean": vc.Material.neo_hookean(1e3, 3e3),
    "from_young_poisson": vc.Material.neo_hookean_from_young_poisson(3e3, 0.45),
}
F_SAMPLE = np.array([[1.15, 0.10, -0.05], [0.02, 0.92, 0.08], [-0.06, 0.04, 1.03]])


def _voigt(A):
    return np.array([A[0, 0], A[1, 1], A[2, 2], A[0, 1], A[1, 2], A[0, 2]])


@pytest.mark.parametrize("name", sorted(LAWS))
def test_evaluate_at_the_identity_gives_hookes_law(name):
    law = LAWS[name]
    W, S, D = law.evaluate(np.eye(3))
    assert S.shape == (3, 3) and D.shape == (6, 6)
    assert W == pytest.approx(0.0, abs=1e-12 * law.shear_modulus)
    assert np.abs(S).max() <= 1e-12 * law.bulk_modulus
    np.testing.assert_array_equal(D, D.T)
    mu, lam = law.shear_modulus, law.bulk_modulus - 2.0 * law.shear_modulus / 3.0
    hooke = np.zeros((6, 6))
    hooke[:3, :3] = lam
    hooke[np.arange(3), np.arange(3)] += 2.0 * mu
    hooke[np.arange(3, 6), np.arange(3, 6)] = mu  # engineering shear strains
    np.testing.assert_allclose(D, hooke, rtol=1e-10, atol=1e-10 * law.bulk_modulus)


@pytest.mark.parametrize("name", sorted(LAWS))
def test_evaluate_stress_and_tangent_are_derivatives(name):
    """S = 2 dW/dC (checked as P = F S = dW/dF) and D = dS/dE at a general F, by central
    differences; D symmetric; W and S unchanged by a rotation of the deformed configuration."""
    law = LAWS[name]
    W, S, D = law.evaluate(F_SAMPLE)
    np.testing.assert_allclose(D, D.T, rtol=0, atol=1e-12 * np.abs(D).max())
    h = 1e-6
    P = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            dF = np.zeros((3, 3))
            dF[i, j] = h
            P[i, j] = (law.evaluate(F_SAMPLE + dF)[0] - law.evaluate(F_SAMPLE - dF)[0]) / (2 * h)
    np.testing.assert_allclose(F_SAMPLE @ S, P, rtol=0, atol=1e-6 * np.abs(P).max())
    dF = np.array([[0.3, -0.2, 0.1], [0.5, 0.1, -0.4], [0.2, 0.3, -0.1]]) * h
    dS = (law.evaluate(F_SAMPLE + dF)[1] - law.evaluate(F_SAMPLE - dF)[1]) / 2
    dE = 0.5 * (F_SAMPLE.T @ dF + dF.T @ F_SAMPLE)
    dE_voigt = _voigt(dE) * np.array([1, 1, 1, 2, 2, 2])
    np.testing.assert_allclose(D @ dE_voigt, _voigt(dS), rtol=0, atol=1e-6 * np.abs(_voigt(dS)).max())
    c, s = np.cos(0.4), np.sin(0.4)
    Q = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    W_rot, S_rot, _ = law.evaluate(Q @ F_SAMPLE)
    assert W_rot == pytest.approx(W, rel=1e-12)
    np.testing.assert_allclose(S_rot, S, rtol=0, atol=1e-11 * np.abs(S).max())


def test_material_properties():
    assert LIVER.name == "reduced_polynomial"
    assert LIVER.shear_modulus == pytest.approx(2 * 883.8)
    assert LIVER.bulk_modulus == pytest.approx(1000 * 2 * 883.8)
    assert LIVER.nearly_incompressible
    nh = vc.Material.neo_hookean(1e3, 3e3)
    assert (nh.name, nh.shear_modulus, nh.bulk_modulus) == ("compressible_neo_hookean", 1e3, pytest.approx(3e3 + 2e3 / 3))
    assert not nh.nearly_incompressible
    yp = vc.Material.neo_hookean_from_young_poisson(3e3, 0.25)
    assert yp.shear_modulus == pytest.approx(3e3 / 2.5)
    assert youngs_modulus(yp) == pytest.approx(3e3) and poisson_ratio(yp) == pytest.approx(0.25)
    mr = vc.Material.mooney_rivlin(400.0, 300.0, 7e4)
    assert (mr.name, mr.shear_modulus, mr.bulk_modulus) == ("mooney_rivlin", pytest.approx(1400.0), 7e4)
    assert vc.Material.reduced_polynomial([500.0]).bulk_modulus == pytest.approx(1e6)  # 2000 C10
    for law in (LIVER, nh, mr):
        assert law.name in repr(law)


def test_prony_series():
    liver = vc.Prony.liver()
    assert liver.terms == [(0.5054, 0.5784), (0.1485, 6.8863)]
    assert liver.g_inf == pytest.approx(1 - 0.5054 - 0.1485)
    assert liver.relaxation(0.0) == pytest.approx(1.0)
    assert liver.relaxation(1e4) == pytest.approx(liver.g_inf)
    t = 2.0
    assert liver.relaxation(t) == pytest.approx(liver.g_inf + 0.5054 * np.exp(-t / 0.5784) + 0.1485 * np.exp(-t / 6.8863))
    assert vc.Prony([]).g_inf == 1.0
    assert vc.Prony([(0.2, 1.0)]).terms == [(0.2, 1.0)]


def test_time_functions():
    assert vc.TimeFunction.constant()(-5.0) == vc.TimeFunction.constant()(1e9) == 1.0
    step = vc.TimeFunction.step(0.5)
    assert (step(0.49), step(0.5), step(7.0)) == (0.0, 1.0, 1.0)
    assert vc.TimeFunction.step()(0.0) == 1.0
    ramp = vc.TimeFunction.ramp(1.0, 3.0)
    assert [ramp(t) for t in (0.0, 1.0, 2.0, 2.5, 3.0, 9.0)] == [0.0, 0.0, 0.5, 0.75, 1.0, 1.0]
    table = vc.TimeFunction.table([0.0, 1.0, 3.0], [2.0, 4.0, 0.0])
    assert [table(t) for t in (-1.0, 0.0, 0.5, 1.0, 2.0, 3.0, 5.0)] == [2.0, 2.0, 3.0, 4.0, 2.0, 0.0, 0.0]


def test_mesh_accessors_and_box_grid_numbering():
    mesh = vc.Mesh.box_grid([3, 2, 1], [3.0, 2.0, 0.5])
    assert (mesh.n_nodes, mesh.n_tets) == (4 * 3 * 2, 6 * 3 * 2 * 1)
    assert mesh.volume == pytest.approx(3.0) and np.allclose(mesh.volumes, 0.5 / 6)
    i, j, k = 2, 1, 1
    np.testing.assert_allclose(mesh.points[i + 4 * (j + 3 * k)], [2.0, 1.0, 0.5])
    assert mesh.tets.dtype == np.int64 and mesh.points.dtype == np.float64
    faces = mesh.boundary_faces()
    assert faces.shape == (2 * 2 * (3 * 2 + 2 * 1 + 3 * 1), 3) and faces.dtype == np.int64
    # Outward orientation: the signed face areas add up to zero and their normals point away
    # from the centroid.
    x = mesh.points
    n = 0.5 * np.cross(x[faces[:, 1]] - x[faces[:, 0]], x[faces[:, 2]] - x[faces[:, 0]])
    assert np.abs(n.sum(axis=0)).max() < 1e-12
    centre = x[faces].mean(axis=1) - x.mean(axis=0)
    assert np.all(np.einsum("ij,ij->i", n, centre) > 0)
    assert "n_nodes=24" in repr(mesh)
    points = mesh.points
    points[:] = 0.0
    assert mesh.points.any()  # accessors return copies


def test_model_accessors(viscous_bar):
    m = viscous_bar
    assert (m.n_nodes, m.n_dofs) == (81, 243)
    assert m.constrained.shape == (81, 3) and m.constrained.dtype == np.bool_
    assert m.n_free == m.n_dofs - m.constrained.sum() == 3 * (81 - 9)
    assert m.mesh.n_tets == 192
    assert "viscoelastic=true" in repr(m) and "tet4anp" in repr(m)
    partial = vc.Model(m.mesh, LIVER, dirichlet=[vc.Dirichlet(nodes_at(m.mesh, 0, 0.0), "xz"), vc.Dirichlet([0], "y")])
    assert partial.constrained.sum() == 2 * 9 + 1
    assert partial.constrained[nodes_at(m.mesh, 0, 0.0)][:, [0, 2]].all()


# ----------------------------------------------------------------------------------------------
# Type stubs (python/viscera/_core.pyi) against the extension


def _stub_classes():
    import ast
    import pathlib

    path = pathlib.Path(vc.__file__).with_name("_core.pyi")
    tree = ast.parse(path.read_text())
    classes = {node.name: node for node in tree.body if isinstance(node, ast.ClassDef)}
    functions = {node.name: node for node in tree.body if isinstance(node, ast.FunctionDef)}
    return classes, functions


def _stub_params(fn, drop_first):
    """[(name, kind, default)] of a stub function; default is a literal, ..., or None if absent."""
    import ast
    import inspect

    a = fn.args
    params = [(p, inspect.Parameter.POSITIONAL_ONLY) for p in a.posonlyargs]
    params += [(p, inspect.Parameter.POSITIONAL_OR_KEYWORD) for p in a.args]
    defaults = [None] * (len(params) - len(a.defaults)) + list(a.defaults)
    params += [(p, inspect.Parameter.KEYWORD_ONLY) for p in a.kwonlyargs]
    defaults += list(a.kw_defaults)
    out = []
    for (p, kind), d in zip(params, defaults):
        value = None if d is None else (d.value if isinstance(d, ast.Constant) else ...)
        if isinstance(d, ast.UnaryOp) and isinstance(d.operand, ast.Constant):
            value = -d.operand.value
        out.append((p.arg, kind, value))
    return out[1:] if drop_first else out


def _runtime_params(obj):
    import inspect

    out = []
    for p in inspect.signature(obj).parameters.values():
        if p.name == "self":
            continue
        kind = inspect.Parameter.POSITIONAL_OR_KEYWORD if p.kind is inspect.Parameter.POSITIONAL_ONLY else p.kind
        default = None if p.default is inspect.Parameter.empty else p.default
        out.append((p.name, kind, default))
    return out


def _same_params(stub, runtime):
    assert [(n, k) for n, k, _ in stub] == [(n, k) for n, k, _ in runtime]
    for (name, _, s), (_, _, r) in zip(stub, runtime):
        assert (s is None) == (r is None), name
        if s is not None and s is not ... and r is not ...:
            assert s == r, name


@pytest.mark.parametrize(
    "name", ["Mesh", "Material", "Prony", "TimeFunction", "Load", "Dirichlet", "Model", "State", "Solver", "ReducedRuntime", "RomState", "RealtimeLoop"]
)
def test_type_stubs_match_the_extension(name):
    """Every public method, static method and property of the compiled class is in the stub,
    with the same parameter names, kinds and defaults (what mypy's stubtest checks)."""
    import ast
    import inspect

    from viscera import _core

    classes, _ = _stub_classes()
    cls, stub = getattr(_core, name), classes[name]
    members = {}
    for node in stub.body:
        if isinstance(node, ast.FunctionDef):
            decorators = {ast.unparse(d) for d in node.decorator_list}
            if not any(d.endswith(".setter") for d in decorators):
                members[node.name] = (node, decorators)
    if cls.__text_signature__ is None:
        assert "__new__" not in members and "__init__" not in members
    else:
        _same_params(_stub_params(members.pop("__new__")[0], drop_first=True), _runtime_params(cls))
    runtime = {k: v for k, v in vars(cls).items() if not k.startswith("_") or k == "__call__"}
    assert set(members) == set(runtime)
    for attr, value in runtime.items():
        node, decorators = members[attr]
        if inspect.isdatadescriptor(value):
            assert decorators == {"property"}, attr
            continue
        is_static = isinstance(inspect.getattr_static(cls, attr), staticmethod) or "self" not in str(inspect.signature(getattr(cls, attr)))
        assert ("staticmethod" in decorators) == is_static, attr
        if attr == "__call__":  # pyo3 gives __call__ no text signature
            assert [p.arg for p in node.args.args] == ["self", "t"]
            continue
        _same_params(_stub_params(node, drop_first=not is_static), _runtime_params(getattr(cls, attr)))
    # A settable property has a setter in the stub.
    setters = {d.split(".")[0] for n in stub.body if isinstance(n, ast.FunctionDef) for d in map(ast.unparse, n.decorator_list) if d.endswith(".setter")}
    assert setters == ({"displacement"} if name == "State" else set())


def test_type_stubs_list_every_module_attribute():
    from viscera import _core

    import ast
    import pathlib

    classes, functions = _stub_classes()
    tree = ast.parse(pathlib.Path(vc.__file__).with_name("_core.pyi").read_text())
    constants = {n.target.id for n in tree.body if isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name)}
    public = set(_core.__all__)
    stubbed = set(classes) | set(functions) | constants
    assert public - stubbed == set()
    for name in constants - {"__version__"}:  # the constants owned by the core have the stubbed type
        assert isinstance(getattr(_core, name), {"int": int, "float": float}.get(
            ast.unparse(next(n.annotation for n in tree.body if isinstance(n, ast.AnnAssign) and n.target.id == name)),
            list)), name
    for fn in ("_selftest_sum", "_selftest_roundtrip", "_selftest_raise"):
        _same_params(_stub_params(functions[fn], drop_first=False), _runtime_params(getattr(_core, fn)))
