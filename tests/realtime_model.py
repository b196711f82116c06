"""A small reduced organ for the real-time tests (tests/test_realtime.py, tests/test_haptics.py).

A 6 cm x 6 cm x 3 cm block of a soft compressible solid (E = 5 kPa, nu = 0.3) fixed at its base.
The snapshots are linear static responses to unit forces at top nodes around the centre; the
project's one reductor (``viscera.rom.reductor.reduce(..., hyper="linear")``) makes the basis (POD,
r = 8 modes) and K_r = B^T K B; every surface node gets the creep terms (0.6, 0.6 s), (0.4, 7 s).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sps
import scipy.sparse.linalg as spla

import viscera as vc
from viscera.realtime import ReducedRuntime
from viscera.rom.reductor import reduce

LX, LZ = 0.06, 0.03


def build_runtime(r: int = 8) -> ReducedRuntime:
    """The reduced block with creep (see the module docstring)."""
    return build_model_and_runtime(r)[1]


def build_model_and_runtime(r: int = 8, creep: bool = True) -> tuple[vc.Model, ReducedRuntime]:
    """The block's full model and its reduced runtime; ``creep=False`` gives every surface node
    zero creep amplitudes (a purely elastic reduced model, as the error check's elastic law)."""
    mesh = vc.Mesh.box_grid([6, 6, 3], [LX, LX, LZ])
    x = mesh.points
    n = len(x)
    fixed = np.flatnonzero(np.abs(x[:, 2]) < 1e-12)
    model = vc.Model(mesh, vc.Material.neo_hookean_from_young_poisson(5000.0, 0.3), element="tet4", fixed=fixed.tolist())
    a = model.assemble(np.zeros((n, 3)))
    k = sps.csc_matrix((a["data"], a["indices"], a["indptr"]), shape=a["shape"])
    free = np.ones(3 * n, bool)
    free[(3 * fixed[:, None] + np.arange(3)).ravel()] = False
    lu = spla.splu(k[free][:, free].tocsc())
    top = np.flatnonzero((np.abs(x[:, 2] - LZ) < 1e-12) & (np.abs(x[:, 0] - LX / 2) <= 0.011) & (np.abs(x[:, 1] - LX / 2) <= 0.011))
    dofs_free = np.flatnonzero(free)
    where = {d: i for i, d in enumerate(dofs_free)}
    rhs = np.zeros((int(free.sum()), 3 * len(top)))
    for c, node in enumerate(top):
        for d in range(3):
            rhs[where[3 * node + d], 3 * c + d] = 1.0
    responses = np.zeros((3 * n, rhs.shape[1]))
    responses[free] = lu.solve(rhs)
    red = reduce(model, responses.T, n_modes=r, hyper="linear")
    basis, k_r = red.basis, red.k_r
    faces = mesh.boundary_faces()
    surface = np.unique(faces)
    terms = [[0.6, 0.6], [0.4, 7.0]] if creep else [[0.0, 0.6], [0.0, 7.0]]
    creep_terms = np.tile(np.array(terms), (len(surface), 1, 1))
    return model, ReducedRuntime(basis, k_r, x, surface, faces, creep_terms, fixed)


def probe_above_centre(depth: float, radius: float = 0.006) -> list[float]:
    """Probe centre whose lowest point is ``depth`` [m] below the undeformed top face centre."""
    return [LX / 2, LX / 2, LZ + radius - depth]
