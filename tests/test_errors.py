"""Bad input raises the one exception class meant for it, with a message that says what is wrong
and how to fix it; failed solves leave the state finite and usable.

The exception classes and their attributes are documented in python/viscera/exceptions.py.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

import viscera as vc
from conftest import faces_at, nodes_at
from viscera import _core

# ----------------------------------------------------------------------------------------------
# Fixtures


@pytest.fixture(scope="module")
def grid():
    """2 x 1 x 1 unit cubes: 12 nodes, 12 tetrahedra, an interior face plane at x = 1."""
    m = vc.Mesh.box_grid([2, 1, 1], [2.0, 1.0, 1.0])
    return m.points, m.tets


@pytest.fixture(scope="module")
def soft():
    return vc.Material.neo_hookean_from_young_poisson(1.0e4, 0.3)


@pytest.fixture(scope="module")
def cantilever(bar, soft):
    """The 4 cm bar clamped at x = 0, a 0.1 mN tip load (small deflection)."""
    tip = nodes_at(bar, 0, 0.04)
    return vc.Model(
        bar, soft, fixed=nodes_at(bar, 0, 0.0), loads=[vc.Load.nodal_force(tip, [0.0, 0.0, -1e-4 / len(tip)])]
    )


def assert_untouched(state):
    """The state of a failed solve: finite, still undeformed and at t = 0."""
    assert np.isfinite(state.displacement).all()
    assert np.isfinite(state.velocity).all() and np.isfinite(state.acceleration).all()
    assert not state.displacement.any()
    assert state.time == 0.0


# ----------------------------------------------------------------------------------------------
# Meshes


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_coordinate_names_the_node(grid, bad):
    points, tets = grid
    points = points.copy()
    points[7, 1] = bad
    with pytest.raises(vc.MeshError, match=r"node 7 has a non-finite coordinate") as err:
        vc.Mesh(points, tets)
    assert isinstance(err.value, ValueError) and isinstance(err.value, vc.VisceraError)


def test_inverted_tets_are_listed_with_the_fix(grid):
    points, tets = grid
    flipped = tets.copy()
    flipped[[1, 4], 2], flipped[[1, 4], 3] = tets[[1, 4], 3], tets[[1, 4], 2]
    with pytest.raises(vc.BadElementsError) as err:
        vc.Mesh(points, flipped)
    e = err.value
    assert (e.kind, e.count, e.elements) == ("inverted", 2, [1, 4])
    assert "swap two nodes" in str(e) and "[1, 4]" in str(e)
    # Following the advice (swap the last two nodes back) gives a valid mesh again.
    fixed = flipped.copy()
    fixed[e.elements, 2], fixed[e.elements, 3] = flipped[e.elements, 3], flipped[e.elements, 2]
    assert vc.Mesh(points, fixed).volume == pytest.approx(2.0)


def test_many_inverted_tets_quote_the_first_twenty():
    m = vc.Mesh.box_grid([3, 3, 3], [1.0, 1.0, 1.0])
    with pytest.raises(vc.BadElementsError) as err:
        vc.Mesh(m.points, m.tets[:, [0, 1, 3, 2]])
    assert err.value.count == m.n_tets == 162
    assert err.value.elements == list(range(20))
    assert "162 element(s)" in str(err.value)


def test_degenerate_tet(grid):
    points = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 1e-12]], dtype=np.float64)
    with pytest.raises(vc.BadElementsError, match="coplanar") as err:
        vc.Mesh(points, np.array([[0, 1, 2, 3]]))
    assert (err.value.kind, err.value.count, err.value.elements) == ("degenerate", 1, [0])


def test_unreferenced_node(grid):
    points, tets = grid
    with pytest.raises(vc.MeshError, match=r"1 node\(s\) belong to no tetrahedron \(first: \[12\]\)"):
        vc.Mesh(np.vstack([points, [[5.0, 5.0, 5.0]]]), tets)


def test_index_out_of_range(grid):
    points, tets = grid
    tets = tets.copy()
    tets[3, 2] = 12
    with pytest.raises(vc.MeshError, match=r"tetrahedron 3 refers to node 12, but there are only 12 nodes \(indices are 0-based\)"):
        vc.Mesh(points, tets)


def test_repeated_node(grid):
    points, tets = grid
    tets = tets.copy()
    tets[2, 1] = tets[2, 0]
    with pytest.raises(vc.MeshError, match="tetrahedron 2 repeats node"):
        vc.Mesh(points, tets)


def test_negative_index_is_a_value_error(grid):
    points, tets = grid
    tets = tets.copy()
    tets[2, 3] = -1
    with pytest.raises(ValueError, match="non-negative node indices, got -1 in row 2"):
        vc.Mesh(points, tets)


def test_empty_mesh():
    with pytest.raises(vc.MeshError, match="at least 4 nodes and 1 tetrahedron"):
        vc.Mesh(np.zeros((0, 3)), np.zeros((0, 4), dtype=np.int64))


@pytest.mark.parametrize(
    ("points", "tets", "message"),
    [
        (lambda p: p[:, :2], lambda t: t, r"points must have shape \(n, 3\), got \(12, 2\)"),
        (lambda p: p.ravel(), lambda t: t, r"points must have shape \(n, 3\), got \(36,\)"),
        (lambda p: p, lambda t: t[:, :3], r"tets must have shape \(m, 4\), got \(12, 3\)"),
        (lambda p: p.astype(np.float32), lambda t: t, "points must have dtype float64, got float32"),
        (lambda p: p, lambda t: t.astype(np.float64), "tets must have an integer dtype"),
        (lambda p: p, lambda t: t.astype(np.uint32), "tets must have an integer dtype"),
    ],
)
def test_wrong_shape_or_dtype_is_a_value_error(grid, points, tets, message):
    p, t = grid
    with pytest.raises(ValueError, match=message) as err:
        vc.Mesh(points(p), tets(t))
    assert not isinstance(err.value, vc.VisceraError)  # rejected before the engine sees it


def test_non_array_is_a_type_error(grid):
    points, tets = grid
    with pytest.raises(TypeError, match=r"points must be a numpy.ndarray of shape \(n, 3\), got list"):
        _core.Mesh(points.tolist(), tets)
    with pytest.raises(TypeError, match="tets must be a numpy.ndarray"):
        _core.Mesh(points, tets.tolist())


def test_any_memory_layout_and_int32_are_accepted(grid):
    points, tets = grid
    reference = vc.Mesh(points, tets)
    strided_points = np.repeat(points, 2, axis=1)[:, ::2]  # column stride 16 bytes
    strided_tets = np.repeat(tets, 2, axis=0)[::2]  # row stride 64 bytes
    assert not strided_points.flags.c_contiguous and not strided_tets.flags.c_contiguous
    for p, t in [
        (np.asfortranarray(points), np.asfortranarray(tets)),
        (strided_points, strided_tets),
        (points, tets.astype(np.int32)),
        (strided_points, np.asfortranarray(tets, dtype=np.int32)),
    ]:
        m = vc.Mesh(p, t)
        assert np.array_equal(m.points, reference.points) and np.array_equal(m.tets, reference.tets)
    # Negative strides: the nodes in reverse order, the tets renumbered accordingly.
    n = len(points)
    m = vc.Mesh(points[::-1], (n - 1) - tets)
    assert np.array_equal(m.points, points[::-1])
    assert np.allclose(m.volumes, reference.volumes, rtol=1e-15)


@pytest.mark.parametrize(("cells", "lengths"), [([0, 1, 1], [1.0, 1.0, 1.0]), ([1, 1, 1], [1.0, -1.0, 1.0]), ([1, 1, 1], [1.0, np.nan, 1.0])])
def test_bad_box_grid(cells, lengths):
    with pytest.raises(vc.MeshError, match="box_grid needs at least one cell per direction and positive lengths"):
        vc.Mesh.box_grid(cells, lengths)


# ----------------------------------------------------------------------------------------------
# Materials


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: vc.Material.neo_hookean(0.0, 1.0), r"mu = 0 Pa must be positive"),
        (lambda: vc.Material.neo_hookean(-1e3, 1.0), r"mu = -1000 Pa must be positive"),
        (lambda: vc.Material.neo_hookean(1e3, -1e3), r"lambda = -1000 Pa must exceed -2 mu / 3"),
        (lambda: vc.Material.neo_hookean(1e3, np.nan), r"lambda = NaN Pa is not a finite number"),
        (lambda: vc.Material.neo_hookean_from_young_poisson(1e4, 0.5), r"Poisson's ratio nu = 0.5 must lie in \(-1, 0.5\)"),
        (lambda: vc.Material.neo_hookean_from_young_poisson(1e4, 0.7), r"Poisson's ratio nu = 0.7"),
        (lambda: vc.Material.neo_hookean_from_young_poisson(1e4, -1.0), r"Poisson's ratio nu = -1"),
        (lambda: vc.Material.neo_hookean_from_young_poisson(0.0, 0.3), r"Young's modulus E = 0 Pa must be positive"),
        (lambda: vc.Material.neo_hookean_from_young_poisson(-1e4, 0.3), r"Young's modulus E = -10000 Pa"),
        (lambda: vc.Material.reduced_polynomial([0.0]), r"C10 = 0 Pa must be positive"),
        (lambda: vc.Material.reduced_polynomial([-500.0]), r"C10 = -500 Pa must be positive"),
        (lambda: vc.Material.reduced_polynomial([500.0], kappa=0.0), r"kappa = 0 Pa must be positive"),
        (lambda: vc.Material.reduced_polynomial([500.0], kappa=-1.0), r"kappa = -1 Pa must be positive"),
        (lambda: vc.Material.reduced_polynomial([]), r"needs 1 to 6 coefficients C10 .. C60, got 0"),
        (lambda: vc.Material.reduced_polynomial([1.0] * 7), r"needs 1 to 6 coefficients C10 .. C60, got 7"),
        (lambda: vc.Material.reduced_polynomial([500.0, -5000.0]), r"unstable reduced polynomial.*negative coefficient\(s\) C20"),
        (lambda: vc.Material.reduced_polynomial([500.0, np.inf]), r"C20 = inf Pa is not a finite number"),
        (lambda: vc.Material.mooney_rivlin(-1.0, 1.0, 1e5), r"C10 = -1 Pa must not be negative"),
        (lambda: vc.Material.mooney_rivlin(1.0, -1.0, 1e5), r"C01 = -1 Pa must not be negative"),
        (lambda: vc.Material.mooney_rivlin(0.0, 0.0, 1e5), r"C10 \+ C01 = 0 Pa must be positive"),
        (lambda: vc.Material.mooney_rivlin(1.0, 1.0, 0.0), r"kappa = 0 Pa must be positive"),
        (lambda: vc.Prony([(0.6, 1.0), (0.4, 2.0)]), r"Prony coefficients sum to 1.000000; they must sum to less than 1"),
        (lambda: vc.Prony([(0.7, 1.0), (0.5, 2.0)]), r"sum to 1.200000"),
        (lambda: vc.Prony([(0.3, 1.0), (0.2, -2.0)]), r"Prony term 1: tau = -2 s must be a positive time constant"),
        (lambda: vc.Prony([(0.3, 0.0)]), r"Prony term 0: tau = 0 s must be a positive"),
        (lambda: vc.Prony([(-0.3, 1.0)]), r"Prony term 0: g = -0.3 must be a finite non-negative fraction"),
    ],
)
def test_material_parameter_out_of_range(make, message):
    with pytest.raises(vc.MaterialError, match=message) as err:
        make()
    assert isinstance(err.value, ValueError)
    assert str(err.value).startswith("invalid material: ")


def test_unknown_volumetric_law_lists_the_choices():
    with pytest.raises(ValueError, match="unknown volumetric law \"ogden\"; use .*'simo_taylor'.*'quadratic'.*'log_squared'"):
        vc.Material.reduced_polynomial([500.0], volumetric="ogden")


@pytest.mark.parametrize("rho", [0.0, -1000.0, np.nan, np.inf])
def test_model_density_must_be_positive(bar, soft, rho):
    with pytest.raises(vc.MaterialError, match="density .* kg/m\\^3 must be positive and finite"):
        vc.Model(bar, soft, density=rho, fixed=nodes_at(bar, 0, 0.0))


def test_unknown_element_name(bar, soft):
    with pytest.raises(ValueError, match="unknown element \"tet10\": use 'tet4' .* or 'tet4anp'"):
        vc.Model(bar, soft, element="tet10", fixed=nodes_at(bar, 0, 0.0))


def test_evaluate_rejects_bad_deformation_gradients():
    liver = vc.Material.liver()
    with pytest.raises(ValueError, match="det F = -1 must be positive"):
        liver.evaluate(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match=r"F must have shape \(3, 3\)"):
        liver.evaluate(np.eye(2))


# ----------------------------------------------------------------------------------------------
# Supports, loads, time functions


def test_unconstrained_model_is_singular_at_build(bar, soft):
    with pytest.raises(vc.SingularError, match="only 0 displacement component.*fix at least three non-collinear nodes"):
        vc.Model(bar, soft, loads=[vc.Load.gravity(1000.0)])
    with pytest.raises(vc.SingularError, match="only 3 displacement component"):
        vc.Model(bar, soft, fixed=[0])


def test_rotation_about_an_axis_free_is_singular_in_the_solve(bar, soft):
    """All nodes of the edge y = z = 0 fixed: 15 constraints, but the bar can still spin about
    that edge, so the first linear solve fails; the state is left as it was."""
    edge = sorted(set(nodes_at(bar, 1, 0.0)) & set(nodes_at(bar, 2, 0.0)))
    tip = nodes_at(bar, 0, 0.04)
    model = vc.Model(bar, soft, fixed=edge, loads=[vc.Load.nodal_force(tip, [0.0, 0.0, -1e-5])])
    assert model.n_free == model.n_dofs - 3 * len(edge)
    state = model.new_state()
    with pytest.raises(vc.SingularError, match="singular.*prevent rigid-body motion"):
        vc.Solver().static(model, state)
    assert_untouched(state)
    with pytest.raises(vc.SingularError):
        vc.Solver().quasi_static(model, state, 1.0, 0.5)
    assert_untouched(state)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"fixed": [0, 1, 2, 81]}, r"displacement constraint 0 names node 81, but the mesh has 81 nodes"),
        ({"dirichlet": [vc.Dirichlet([100], "x")]}, r"displacement constraint 1 names node 100"),
        ({"dirichlet": [vc.Dirichlet([], "x")]}, r"displacement constraint 1 has no nodes"),
        ({"dirichlet": [vc.Dirichlet([40], "x", [np.nan, 0.0, 0.0])]}, r"displacement constraint 1 has a non-finite value"),
        ({"loads": [vc.Load.nodal_force([3, 81], [1.0, 0.0, 0.0])]}, r"load 0 names node 81, but the mesh has 81 nodes"),
        ({"loads": [vc.Load.gravity(1e3), vc.Load.nodal_force([3], [np.inf, 0.0, 0.0])]}, r"load 1: non-finite force"),
        ({"loads": [vc.Load.traction([[0, 1, 90]], [1.0, 0.0, 0.0])]}, r"load 0: face \[0, 1, 90\] names a node beyond the mesh's 81"),
        ({"loads": [vc.Load.body_force([0.0, np.nan, 0.0])]}, r"load 0: non-finite body force"),
    ],
)
def test_bad_boundary_conditions_and_loads(bar, soft, kwargs, message):
    kwargs = dict(kwargs)
    if "fixed" not in kwargs:
        kwargs["dirichlet"] = [vc.Dirichlet(nodes_at(bar, 0, 0.0))] + kwargs.get("dirichlet", [])
    with pytest.raises(vc.BoundaryConditionError, match=message) as err:
        vc.Model(bar, soft, **kwargs)
    assert isinstance(err.value, ValueError)


def _interior_faces(mesh):
    """Triangles shared by two tetrahedra."""
    boundary = {tuple(sorted(f)) for f in mesh.boundary_faces().tolist()}
    faces = {tuple(sorted(t[k] for k in range(4) if k != skip)) for t in mesh.tets.tolist() for skip in range(4)}
    return sorted(faces - boundary)


@pytest.mark.parametrize("kind", ["traction", "pressure"])
def test_surface_load_on_an_interior_face(bar, soft, kind):
    inner = _interior_faces(bar)
    assert len(inner) > 0
    face = [list(inner[len(inner) // 2])]
    load = vc.Load.traction(face, [0.0, 0.0, 1.0]) if kind == "traction" else vc.Load.pressure(face, 1.0)
    with pytest.raises(vc.BoundaryConditionError, match=r"is not on the boundary of the mesh; surface loads act on boundary triangles"):
        vc.Model(bar, soft, fixed=nodes_at(bar, 0, 0.0), loads=[load])
    # The same load on boundary faces (numpy array or list of lists) is fine.
    end = faces_at(bar, 0, 0.04)
    for faces in (end, end.tolist()):
        vc.Model(bar, soft, fixed=nodes_at(bar, 0, 0.0), loads=[vc.Load.pressure(faces, 1.0)])


def test_non_finite_surface_loads(bar, soft):
    end = faces_at(bar, 0, 0.04)
    fixed = nodes_at(bar, 0, 0.0)
    with pytest.raises(vc.BoundaryConditionError, match="load 0: non-finite traction"):
        vc.Model(bar, soft, fixed=fixed, loads=[vc.Load.traction(end, [0.0, np.inf, 0.0])])
    with pytest.raises(vc.BoundaryConditionError, match="load 0: non-finite pressure"):
        vc.Model(bar, soft, fixed=fixed, loads=[vc.Load.pressure(end, np.nan)])


def test_plain_value_errors_of_loads_and_supports():
    with pytest.raises(ValueError, match="dofs must be made of 'x', 'y', 'z', got 'w' in \"xw\""):
        vc.Dirichlet([0], "xw")
    with pytest.raises(ValueError, match="face index -4 is negative"):
        vc.Load.traction([[0, 1, -4]], [1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="density rho = -1 kg/m\\^3 must be positive"):
        vc.Load.gravity(-1.0)


def test_negative_node_index_in_a_support_names_it():
    with pytest.raises(ValueError, match="-1"):
        vc.Dirichlet([0, -1])


@pytest.mark.parametrize(
    "make",
    [
        lambda: vc.TimeFunction.ramp(1.0, 1.0),
        lambda: vc.TimeFunction.ramp(2.0, 1.0),
        lambda: vc.TimeFunction.ramp(0.0, np.inf),
        lambda: vc.TimeFunction.step(np.nan),
        lambda: vc.TimeFunction.table([0.0, 1.0, 1.0], [0.0, 1.0, 2.0]),
        lambda: vc.TimeFunction.table([1.0, 0.0], [0.0, 1.0]),
        lambda: vc.TimeFunction.table([], []),
        lambda: vc.TimeFunction.table([0.0, 1.0], [0.0, np.nan]),
    ],
)
def test_bad_time_function(make):
    with pytest.raises(vc.BoundaryConditionError, match="a ramp needs t1 > t0, a table needs strictly increasing finite times"):
        make()


def test_table_needs_as_many_values_as_times():
    with pytest.raises(ValueError, match="table needs as many values as times, got 3 and 2"):
        vc.TimeFunction.table([0.0, 1.0], [0.0, 1.0, 2.0])


# ----------------------------------------------------------------------------------------------
# Solver settings


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"rtol": 0.0}, r"rtol = 0 is outside \[1e-14, 1e-2\]"),
        ({"rtol": 1e-15}, r"rtol = .* is outside \[1e-14, 1e-2\]: below 1e-14 round-off prevents convergence"),
        ({"rtol": 0.5}, r"rtol = 0.5 is outside"),
        ({"rtol": np.nan}, r"rtol = NaN is outside"),
        ({"atol": -1.0}, r"atol = -1 N must be a finite non-negative force"),
        ({"max_iterations": 0}, r"max_iterations must be at least 1"),
    ],
)
def test_bad_solver_settings(kwargs, message):
    with pytest.raises(vc.ParameterError, match=message) as err:
        vc.Solver(**kwargs)
    assert isinstance(err.value, ValueError)


def test_bad_analysis_settings(cantilever):
    s, state = vc.Solver(), cantilever.new_state()
    with pytest.raises(vc.ParameterError, match="n_steps = 0 must be between 1 and"):
        s.static(cantilever, state, n_steps=0)
    with pytest.raises(ValueError, match="limit must be 'instantaneous' or 'long_term', got \"relaxed\""):
        s.static(cantilever, state, limit="relaxed")
    for dt in (0.0, -0.1, np.nan):
        with pytest.raises(vc.ParameterError, match="time step dt = .* s must be positive"):
            s.quasi_static(cantilever, state, 1.0, dt)
    for t_end in (-1.0, np.nan):
        with pytest.raises(vc.ParameterError, match="end time .* s must not be before the state's time 0 s"):
            s.dynamic(cantilever, state, t_end, 0.1)
    with pytest.raises(vc.ParameterError, match=r"Newmark beta = 0.6 must be in \(0, 0.5\]"):
        s.dynamic(cantilever, state, 1.0, 0.1, beta=0.6)
    with pytest.raises(vc.ParameterError, match=r"Newmark gamma = 0.4 must be in \[0.5, 1\]"):
        s.dynamic(cantilever, state, 1.0, 0.1, gamma=0.4)
    with pytest.raises(vc.ParameterError, match="Rayleigh damping coefficients must be non-negative"):
        s.dynamic(cantilever, state, 1.0, 0.1, beta_stiffness=-1e-3)
    with pytest.raises(ValueError, match="record_nodes names node 81, but the mesh has 81 nodes"):
        s.quasi_static(cantilever, state, 1.0, 0.5, record_nodes=[0, 81])
    assert_untouched(state)


# ----------------------------------------------------------------------------------------------
# Failed solves


def test_newton_failure_after_all_cutbacks(cantilever):
    """One Newton iteration is never enough for this nonlinear problem, whatever the step."""
    state = cantilever.new_state()
    with pytest.raises(vc.NotConvergedError) as err:
        vc.Solver(max_iterations=1, max_cutbacks=3).static(cantilever, state, n_steps=2)
    e = err.value
    assert e.cutbacks == 3
    assert e.dt == pytest.approx(0.5 / 2**3)  # the nominal increment halved three times
    assert e.time == pytest.approx(e.dt)  # the first increment never converged
    assert e.reason.startswith("1 iterations, residual")
    assert "after 3 cut-back(s)" in str(e) and "Try more load steps" in str(e)
    assert_untouched(state)


@pytest.mark.parametrize("analysis", ["quasi_static", "dynamic"])
def test_time_analysis_failure_after_all_cutbacks(cantilever, analysis):
    state = cantilever.new_state()
    with pytest.raises(vc.NotConvergedError) as err:
        getattr(vc.Solver(max_iterations=1, max_cutbacks=2), analysis)(cantilever, state, 1.0, 0.5)
    assert err.value.cutbacks == 2
    assert np.isfinite(state.displacement).all() and np.isfinite(state.velocity).all()
    assert state.time == 0.0


def test_failed_time_step_keeps_the_last_converged_state(bar, soft):
    """The load jumps 10^4-fold just after t = 0.5: every step up to 0.5 converges, the next one
    cannot, and the state stays at t = 0.5, in equilibrium, finite."""
    jump = vc.TimeFunction.table([0.0, 0.5, 0.5 + 1e-9], [1.0, 1.0, 1e4])
    tip = nodes_at(bar, 0, 0.04)
    model = vc.Model(bar, soft, fixed=nodes_at(bar, 0, 0.0), loads=[vc.Load.nodal_force(tip, [0.0, 0.0, -1e-4], time=jump)])
    state = model.new_state()
    with pytest.raises(vc.NotConvergedError, match=r"Newton did not converge at t = 0.5125 after 3 cut-back\(s\)") as err:
        vc.Solver(max_cutbacks=3).quasi_static(model, state, 1.0, 0.1)
    assert err.value.cutbacks == 3 and err.value.reason  # inversion or too many iterations
    assert err.value.dt == pytest.approx(0.1 / 8)
    assert err.value.time == pytest.approx(0.5 + 0.1 / 8)
    assert state.time == pytest.approx(0.5)
    u = state.displacement
    assert np.isfinite(u).all() and np.abs(u).max() > 1e-4
    fields = model.fields(state)
    free = ~model.constrained
    assert np.abs(fields["reactions"][free]).max() < 1e-9 * 1e-4 * len(tip)
    assert (fields["jacobian"] > 0).all()


def test_state_is_reusable_after_a_failure(cantilever):
    state = cantilever.new_state()
    with pytest.raises(vc.NotConvergedError):
        vc.Solver(max_iterations=1, max_cutbacks=0).static(cantilever, state, n_steps=1)
    vc.Solver(rtol=1e-12).static(cantilever, state, n_steps=1)
    fresh = cantilever.new_state()
    vc.Solver(rtol=1e-12).static(cantilever, fresh, n_steps=1)
    assert np.allclose(state.displacement, fresh.displacement, rtol=0, atol=1e-12 * np.abs(fresh.displacement).max())


def test_callback_exception_propagates_and_keeps_the_state(cantilever):
    def callback(t, iterations):
        if t > 0.25:
            raise KeyError("stop here")
        return True

    state = cantilever.new_state()
    with pytest.raises(KeyError, match="stop here"):
        vc.Solver().quasi_static(cantilever, state, 1.0, 0.1, callback=callback)
    assert state.time == pytest.approx(0.3)  # the step after which the callback raised
    assert np.isfinite(state.displacement).all()


# ----------------------------------------------------------------------------------------------
# State and arrays


def test_state_from_another_model(bar, soft, cantilever):
    other = vc.Model(bar, soft, fixed=nodes_at(bar, 0, 0.0))
    state = other.new_state()
    s = vc.Solver()
    for run in (
        lambda: s.static(cantilever, state),
        lambda: s.quasi_static(cantilever, state, 1.0, 0.1),
        lambda: s.dynamic(cantilever, state, 1.0, 0.1),
    ):
        with pytest.raises(vc.StateMismatchError, match="this state was created by another model; use model.new_state()"):
            run()
    assert_untouched(state)
    small = vc.Mesh.box_grid([2, 1, 1], [0.04, 0.01, 0.01])
    small_state = vc.Model(small, soft, fixed=nodes_at(small, 0, 0.0)).new_state()
    with pytest.raises(vc.StateMismatchError, match="created by another model"):
        cantilever.fields(small_state)


def test_fields_rejects_a_state_of_another_model_of_the_same_mesh(bar, soft, cantilever):
    state = vc.Model(bar, soft, fixed=nodes_at(bar, 0, 0.0)).new_state()
    with pytest.raises(vc.StateMismatchError):
        cantilever.fields(state)


def test_bad_arrays_for_state_and_assemble(cantilever):
    state = cantilever.new_state()
    n = cantilever.n_nodes
    with pytest.raises(ValueError, match=r"displacement must have shape \(81, 3\), got \(3, 3\)"):
        state.displacement = np.zeros((3, 3))
    with pytest.raises(ValueError, match="displacement must have dtype float64, got float32"):
        state.displacement = np.zeros((n, 3), dtype=np.float32)
    with pytest.raises(TypeError, match="numpy.ndarray"):
        state.displacement = np.zeros((n, 3)).tolist()
    assert_untouched(state)
    with pytest.raises(ValueError, match=r"u must have shape \(81, 3\), got \(80, 3\)"):
        cantilever.assemble(np.zeros((n - 1, 3)))
    u = np.zeros((n, 3))
    u[5, 1] = np.nan
    with pytest.raises(vc.ParameterError, match="the displacement field contains NaN or infinite values"):
        cantilever.assemble(u)


def test_inverted_element_in_assemble(cantilever):
    """Squashing the free end through the clamped one inverts elements: InvertedError reports
    the first one with its (negative) volume ratio."""
    x = cantilever.mesh.points
    u = np.zeros_like(x)
    u[:, 0] = -1.5 * x[:, 0]  # x -> -x / 2: every element turned inside out, J = -1/2
    with pytest.raises(vc.InvertedError) as err:
        cantilever.assemble(u)
    e = err.value
    assert 0 <= e.element < cantilever.mesh.n_tets
    assert e.jacobian == pytest.approx(-0.5)
    assert e.time == 0.0
    assert re.search(rf"element {e.element} inverted \(J = -5.000e-1\)", str(e))
