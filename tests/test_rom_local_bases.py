"""Local bases per surface region (python/viscera/rom/local_bases.py) on a small block: the region
lookup, orthonormal bases, exact reproduction of linear footprint responses, and the static
derivative as the second-order term of the static response."""

from __future__ import annotations

import numpy as np
import pytest

import viscera as vc
from viscera.materials import preset
from viscera.meshing import MeshData
from viscera.rom import local_bases as lb
from viscera.rom.problem import OrganProblem

#: smaller than the grid spacing (1 cm): each footprint load is a point load at its node
RADIUS_M = 0.004


@pytest.fixture(scope="module")
def block() -> OrganProblem:
    """A 6 cm x 2 cm x 2 cm block on a 1 cm grid, fixed at x = 0."""
    mesh = vc.Mesh.box_grid([6, 2, 2], [0.06, 0.02, 0.02])
    fixed = np.flatnonzero(mesh.points[:, 0] <= 1e-12)
    return OrganProblem(MeshData.from_core(mesh), preset("liver"), fixed)


@pytest.fixture(scope="module")
def responses(block):
    return lb.StaticResponses(block)


def test_region_lookup_is_the_nearest_centre_and_labels_the_nodes(block):
    x, surf = block.mesh.points, block.surface_nodes()
    part = lb.SurfacePartition.kmeans(x, surf, 4, seed=1)
    assert part.n_regions == 4 and sorted(set(part.labels.tolist())) == [0, 1, 2, 3]
    np.testing.assert_array_equal(part.region_of(x[surf]), part.labels)
    for j, c in enumerate(part.centres):
        assert part.region_of(c) == j  # a centre lies in its own region
    # the k-means regions are compact: each node is nearer its own centre than any other
    d = np.linalg.norm(x[surf][:, None] - part.centres[None], axis=2)
    assert (d[np.arange(surf.size), part.labels] <= d.min(axis=1) + 1e-15).all()
    # a margin only adds points; a point far from every node of the region is not near it
    p = x[surf]
    inside = part.near(0, p, x, 0.0)
    widened = part.near(0, p, x, 0.011)
    assert (widened >= inside).all() and widened.sum() > inside.sum()
    with pytest.raises(vc.ParameterError, match="n_regions"):
        lb.SurfacePartition.kmeans(x, surf, surf.size + 1)


def test_local_bases_are_orthonormal_and_zero_at_the_supports(block, responses):
    x, surf = block.mesh.points, block.surface_nodes()
    part = lb.SurfacePartition.kmeans(x, surf, 3, seed=0)
    G, owner = responses.footprint_responses(surf, RADIUS_M)
    constrained = np.asarray(block.model().constrained, dtype=bool).reshape(-1)
    loc = lb.local_bases(part, x, 8, responses=G, response_points=x[owner], constrained=constrained)
    for V in loc.bases:
        assert V.shape == (3 * block.mesh.n_nodes, 8)
        np.testing.assert_allclose(V.T @ V, np.eye(8), atol=1e-12)
        assert np.abs(V[constrained]).max() == 0.0
    k, V = loc.basis_for(part.centres[2])
    assert k == 2 and V is loc.bases[2]
    # the randomized range finder finds the same leading subspace (the responses' spectrum decays fast)
    Ve, se = lb.pod_columns(G, 6, constrained=constrained)
    Vr, _ = lb.pod_columns(G, 6, constrained=constrained, randomized=True)
    np.testing.assert_allclose(Vr.T @ Vr, np.eye(6), atol=1e-12)
    A = G / np.linalg.norm(G, axis=0)
    err_e = np.linalg.norm(A - Ve @ (Ve.T @ A))
    err_r = np.linalg.norm(A - Vr @ (Vr.T @ A))
    assert err_r <= 1.001 * err_e and err_e > 0


def test_enriched_region_basis_reproduces_every_linear_footprint_response_in_the_region(block, responses):
    x, surf = block.mesh.points, block.surface_nodes()
    part = lb.SurfacePartition.kmeans(x, surf, 3, seed=0)
    G, owner = responses.footprint_responses(surf, RADIUS_M, tangential=True)
    assert G.shape[1] == 3 * surf.size
    # the response is the linear FE solution K_0 G = f of a unit footprint force (first column:
    # the inward normal at its node)
    from viscera.rom.design import vertex_normals

    free = responses.free
    k0 = responses.k0[free][:, free]
    n0 = vertex_normals(x, block.boundary_faces())[owner[0]]
    f0 = lb.footprint_load(block, x[owner[0]], -n0, RADIUS_M)
    j = 0
    np.testing.assert_allclose(k0 @ G[free, j], f0[free], atol=1e-10 * np.abs(f0).max())
    assert np.isclose(f0.sum(), -n0.sum())  # a unit force
    loc = lb.local_bases(part, x, 10_000, responses=G, response_points=x[owner])
    rng = np.random.default_rng(4)
    for region in range(part.n_regions):
        V = loc.bases[region]
        own = part.nodes[part.labels == region]
        # any load on the region's nodes (every footprint there is a point load): its response is in the span
        f = np.zeros(3 * block.mesh.n_nodes)
        for a in own:
            f[3 * a: 3 * a + 3] = rng.normal(size=3)
        u = responses.solve(f)
        assert np.linalg.norm(u - V @ (V.T @ u)) <= 1e-9 * np.linalg.norm(u)
        # and a load on another region's nodes is not
        other = part.nodes[part.labels != region][0]
        g = np.zeros_like(f)
        g[3 * other: 3 * other + 3] = [0.0, 0.0, -1.0]
        v = responses.solve(g)
        assert np.linalg.norm(v - V @ (V.T @ v)) > 1e-3 * np.linalg.norm(v)


def test_patch_basis_spans_the_responses_of_its_nodes(block, responses):
    x, surf = block.mesh.points, block.surface_nodes()
    G, owner = responses.footprint_responses(surf, RADIUS_M, tangential=True)
    D = np.column_stack([responses.static_derivative(G[:, 3 * j], 1e-3) for j in range(surf.size)])
    p = x[surf[5]] + 1e-4
    V = lb.patch_basis(p, 3, x, surf, G, D)
    assert V.shape[1] == 12
    np.testing.assert_allclose(V.T @ V, np.eye(12), atol=1e-12)
    near = np.argsort(np.linalg.norm(x[surf] - p, axis=1))[:3]
    assert near[0] == 5
    for j in near:  # the nearest nodes' responses and derivatives lie in the span exactly
        for u in (G[:, 3 * j], G[:, 3 * j + 2], D[:, j]):
            assert np.linalg.norm(u - V @ (V.T @ u)) <= 1e-10 * np.linalg.norm(u)


def test_static_derivative_is_the_second_order_term_of_the_static_response(block, responses):
    """With ``u(s) = s G + s^2 D / 2`` the static residual ``f_int(u) - s f`` falls like s^3 (first
    order alone: s^2), on the liver law's nonlinear elastic model."""
    x = block.mesh.points
    tip = int(np.argmax(x[:, 0] + x[:, 2]))
    f = np.zeros(3 * block.mesh.n_nodes)
    f[3 * tip + 2] = -1.0
    G = responses.solve(f)
    D = responses.static_derivative(G, 1e-5)
    model, free, n = responses.model, responses.free, block.mesh.n_nodes

    def residual(u, s):
        r = np.asarray(model.assemble(u.reshape(n, 3), tangent=False)["internal_force"]).reshape(-1) - s * f
        return float(np.linalg.norm(r[free]))

    s1 = 2e-3 / np.abs(G).max()  # a 2 mm tip displacement, then half of it
    first = [residual(s * G, s) for s in (s1, s1 / 2)]
    second = [residual(s * G + 0.5 * s**2 * D, s) for s in (s1, s1 / 2)]
    assert 3.5 < first[0] / first[1] < 4.5  # O(s^2)
    assert second[0] / second[1] > 6.5  # O(s^3)
    assert second[0] < 0.2 * first[0]


def test_static_derivative_lowers_an_amplitude_that_flattens_an_element(block):
    """A central difference whose states +-s g compress a tetrahedron below the volume ratio
    DERIVATIVE_MIN_J (or invert it) is taken at a lower amplitude where they do not (counted), the
    same derivative as asked there directly; a mild amplitude is kept as asked."""
    responses = lb.StaticResponses(block)
    x, n = block.mesh.points, block.mesh.n_nodes
    tip = int(np.argmax(x[:, 0] + x[:, 2]))
    f = np.zeros(3 * n)
    f[3 * tip + 2] = -1.0
    G = responses.solve(f)
    big = 0.32  # a 32 cm tip displacement of a 6 cm long block: inverts

    def worst_j(amp):
        s = amp / np.abs(G).max()
        return min(responses.min_volume_ratio(s * G), responses.min_volume_ratio(-s * G))

    assert worst_j(big) < 0.0
    D = responses.static_derivative(G, big)
    used = responses.last_amplitude_m
    assert responses.amplitude_reduced == 1
    assert used < big and lb.DERIVATIVE_MIN_J <= worst_j(used) < lb.DERIVATIVE_MIN_J + 0.1
    np.testing.assert_array_equal(D, responses.static_derivative(G, used))
    assert responses.amplitude_reduced == 1  # an amplitude that meets the bound is not lowered
    assert np.isfinite(D).all() and np.abs(D).max() > 0
    mild = 1e-3
    assert worst_j(mild) > lb.DERIVATIVE_MIN_J
    responses.static_derivative(G, mild)
    assert responses.last_amplitude_m == mild and responses.amplitude_reduced == 1
    with pytest.raises(vc.ParameterError, match="min_j"):
        responses.static_derivative(G, mild, min_j=1.0)
