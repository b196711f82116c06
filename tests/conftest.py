"""Shared helpers for the physics tests (tests/test_model.py, test_errors.py, test_dynamics.py,
test_skfem_crosscheck.py).

Everything here is independent of viscera's internals: meshes come from ``Mesh.box_grid`` (node
(i, j, k) has index i + (nx+1) (j + (ny+1) k)), matrices are rebuilt with scipy from the arrays the
bindings return, and the consistent mass matrix is written out from its textbook formula so the
dynamics tests can check the engine against it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import pytest
import scipy.sparse as sps

import viscera as vc


def csc(assembled: dict) -> sps.csc_matrix:
    """The tangent returned by ``Model.assemble`` as a scipy CSC matrix (3n x 3n, dof 3a + i)."""
    return sps.csc_matrix(
        (assembled["data"], assembled["indices"], assembled["indptr"]), shape=assembled["shape"]
    )


def consistent_mass(mesh: vc.Mesh, rho: float) -> sps.csr_matrix:
    """Consistent mass of linear tetrahedra, M_ab = rho V_e (1 + delta_ab) / 20 per direction
    (Zienkiewicz & Taylor), assembled over all 3n dofs (dof 3a + i)."""
    tets, vol = mesh.tets, mesh.volumes
    rows, cols, vals = [], [], []
    for a in range(4):
        for b in range(4):
            rows.append(tets[:, a])
            cols.append(tets[:, b])
            vals.append(rho * vol / 20.0 * (2.0 if a == b else 1.0))
    scalar = sps.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(mesh.n_nodes, mesh.n_nodes),
    )
    return sps.kron(scalar, sps.identity(3), format="csr")


def nodes_at(mesh: vc.Mesh, axis: int, value: float) -> list[int]:
    """Indices of the nodes whose coordinate ``axis`` equals ``value`` (to 1e-12 relative)."""
    x = mesh.points[:, axis]
    scale = max(float(np.abs(mesh.points).max()), 1.0)
    return np.flatnonzero(np.abs(x - value) <= 1e-12 * scale).tolist()


def faces_at(mesh: vc.Mesh, axis: int, value: float) -> npt.NDArray[np.int64]:
    """Boundary triangles (outward oriented) lying in the plane x_axis = value."""
    faces = mesh.boundary_faces()
    on = np.isin(faces, nodes_at(mesh, axis, value)).all(axis=1)
    return faces[on]


def face_nodal_forces(
    mesh: vc.Mesh, faces: npt.NDArray[np.int64], traction: Sequence[float]
) -> npt.NDArray[np.float64]:
    """Nodal forces (n, 3) of a constant dead traction on triangles: a third of each
    triangle's resultant (traction times reference area) on each of its corners."""
    x = mesh.points
    f = np.zeros((mesh.n_nodes, 3))
    area = 0.5 * np.linalg.norm(
        np.cross(x[faces[:, 1]] - x[faces[:, 0]], x[faces[:, 2]] - x[faces[:, 0]]), axis=1
    )
    for k in range(3):
        np.add.at(f, faces[:, k], area[:, None] * np.asarray(traction)[None, :] / 3.0)
    return f


def body_nodal_forces(mesh: vc.Mesh, density: Sequence[float]) -> npt.NDArray[np.float64]:
    """Consistent nodal forces (n, 3) of a constant body force [N/m^3]: V_e / 4 per corner."""
    f = np.zeros((mesh.n_nodes, 3))
    for k in range(4):
        np.add.at(f, mesh.tets[:, k], mesh.volumes[:, None] * np.asarray(density)[None, :] / 4.0)
    return f


def mirrored_box_grid(cells: Sequence[int], lengths: Sequence[float]) -> vc.Mesh:
    """``box_grid(cells, lengths)`` joined to its mirror image about the plane y = ly: a box of
    width 2 ly whose mesh is symmetric about its mid-plane (the Kuhn split of ``box_grid`` alone
    is not, which couples bending in z to sideways bending of a narrow strip)."""
    m = vc.Mesh.box_grid(list(cells), list(lengths))
    p, t = m.points, m.tets
    ly = lengths[1]
    on_plane = np.abs(p[:, 1] - ly) <= 1e-12 * ly
    image = np.where(on_plane, np.arange(len(p)), len(p) + np.cumsum(~on_plane) - 1)
    mirror = p[~on_plane].copy()
    mirror[:, 1] = 2.0 * ly - mirror[:, 1]
    # A reflection turns every tetrahedron inside out: swap two nodes to restore det > 0.
    return vc.Mesh(np.vstack([p, mirror]), np.vstack([t, image[t][:, [0, 1, 3, 2]]]))


@pytest.fixture(scope="session")
def bar() -> vc.Mesh:
    """A 4 cm x 1 cm x 1 cm bar of 8 x 2 x 2 cubes (81 nodes, 192 tetrahedra)."""
    return vc.Mesh.box_grid([8, 2, 2], [0.04, 0.01, 0.01])


#: the small patched liver of :func:`small_patched`: a few large patches, 2 nodes (8 modes) each
SMALL_PATCH_SPACING_M = 0.09
SMALL_PATCH_NODES = 2


@pytest.fixture(scope="session")
def small_patched(tmp_path_factory):
    """A patched model of the level -1 liver with a few large patches (centres 9 cm apart, 2
    nodes each), built in seconds with no training push (the pseudo-states of the patch nodes alone
    train the ECSW weights), and saved: ``(problem, model, vrom path, parts folder)``. Shared by
    tests/test_rom_patched.py and tests/test_realtime_patched.py; tests must not change its files."""
    from viscera.rom import patched as pt
    from viscera.rom.problem import OrganProblem

    problem = OrganProblem.default_liver(-1)
    params = pt.PatchParameters(spacing_m=SMALL_PATCH_SPACING_M, m_nodes=SMALL_PATCH_NODES)
    parts = tmp_path_factory.mktemp("small_patched")
    n = problem.mesh.n_nodes
    model = pt.build_patched(problem, np.zeros((0, 3 * n)), np.zeros(0), np.zeros((0, 3)), params, parts_dir=parts,
                             progress=False)
    return problem, model, model.save(parts / "patched.vrom"), parts
