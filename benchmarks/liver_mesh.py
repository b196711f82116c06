"""The issue-2 benchmark mesh: a deterministic liver-shaped cut-cell tetrahedral mesh.

Kept beside the benchmark (``benchmarks/liver_static.py``) so that its recorded results stay
reproducible; the package's liver phantom is :func:`viscera.meshing.liver_phantom` (netgen,
graded, the paper's size).

The solid is the sub-zero level set of a smooth implicit function

.. math::

    \\phi(\\mathbf x) = \\operatorname{smin}_k\\big(\\phi_R(\\mathbf x),
    \\phi_L(\\mathbf x)\\big), \\qquad
    \\operatorname{smin}_k(a, b) = -k \\ln\\big(e^{-a/k} + e^{-b/k}\\big),

the smooth (log-sum-exp, C-infinity) union of

* a big rounded **right lobe**, an ellipsoid
  :math:`\\phi_R = s_R(\\lVert (\\mathbf x - \\mathbf c_R) / \\mathbf a_R \\rVert - 1)`,
* a tapering **left lobe**, an ellipsoid whose vertical semi-axis decays
  exponentially towards the tip, :math:`a_z(x) = a_{z0} e^{-\\beta (x - c_x)/a_x}`,
  and whose centre rises slightly towards the tip.

Here :math:`s` is a length scale so that :math:`\\phi` is roughly a signed
distance in metres near the surface.  The overall bounding box is about
0.20 m (x, left-right, the longest principal axis) x 0.15 m (y,
antero-posterior) x 0.10 m (z, cranio-caudal, gravity along -z), a volume of
roughly 1.2 litres, i.e. an adult liver.

Meshing ("cut-cell Kuhn" method, fully deterministic):

1. a regular grid of cubes of edge ``h`` covering the bounding box, each cube
   split into the 6 Kuhn (Freudenthal) tetrahedra sharing the main diagonal;
   this triangulation is conforming across cubes;
2. keep the tetrahedra whose centroid has :math:`\\phi < 0`;
3. clean-up: repeatedly drop "spike" tetrahedra having three or four faces on
   the boundary, then keep the largest *face*-connected component (so that no
   part of the mesh hangs on an edge or a vertex, which would be a
   zero-energy mechanism of the stiffness matrix);
4. remove unreferenced nodes and renumber (in grid order);
5. move boundary nodes towards their closest-point projection on
   :math:`\\phi = 0`, with a per-node relaxation factor halved for every node
   of a tetrahedron whose volume or mean-ratio quality
   :math:`q = 12 (3V)^{2/3} / \\sum_e \\ell_e^2` would fall below ``q_min``
   (the unmoved Kuhn tetrahedron has q = 0.756, the regular one q = 1).

All returned tetrahedra are positively oriented,
:math:`\\det[\\mathbf x_1-\\mathbf x_0, \\mathbf x_2-\\mathbf x_0,
\\mathbf x_3-\\mathbf x_0] > 0`.
"""

from __future__ import annotations

import itertools

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

__all__ = [
    "liver_sdf",
    "liver_like_mesh",
    "fixed_region",
    "tet_volumes",
    "tet_quality",
    "dihedral_angles",
]

#: default grid spacing (m); gives about 4400 nodes and 21000 tetrahedra
DEFAULT_H: float = 0.00723


def _smin(a: NDArray, b: NDArray, k: float) -> NDArray:
    """Smooth minimum ``-k log(exp(-a/k) + exp(-b/k))`` (numerically stable)."""
    m = np.minimum(a, b)
    return m - k * np.log(np.exp(-(a - m) / k) + np.exp(-(b - m) / k))


def liver_sdf(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """Implicit liver function, negative inside; ``x`` has shape [..., 3] (m).

    Roughly a signed distance (m) close to the surface.
    """
    x = np.asarray(x, dtype=np.float64)
    X, Y, Z = x[..., 0], x[..., 1], x[..., 2]

    # Right lobe: big rounded ellipsoid.
    cR = (-0.035, 0.0, 0.0)
    aR = (0.065, 0.075, 0.050)
    rR = np.sqrt(((X - cR[0]) / aR[0]) ** 2 + ((Y - cR[1]) / aR[1]) ** 2
                 + ((Z - cR[2]) / aR[2]) ** 2)
    phiR = (rR - 1.0) * 0.055

    # Left lobe: flattened ellipsoid, tapering and rising towards +x.
    cL = (0.030, 0.012, 0.012)
    aL = (0.070, 0.048, 0.030)
    beta = 0.55
    s = (X - cL[0]) / aL[0]
    az = aL[2] * np.exp(-beta * s)
    zc = cL[2] + 0.08 * (X - cL[0])
    rL = np.sqrt(s ** 2 + ((Y - cL[1]) / aL[1]) ** 2 + ((Z - zc) / az) ** 2)
    phiL = (rL - 1.0) * 0.030

    return _smin(phiR, phiL, 0.008)


def _sdf_grad(x: NDArray[np.float64], eps: float = 1e-6) -> NDArray[np.float64]:
    """Central-difference gradient of :func:`liver_sdf`, shape like ``x``."""
    g = np.empty_like(x)
    for d in range(3):
        e = np.zeros(3)
        e[d] = eps
        g[..., d] = (liver_sdf(x + e) - liver_sdf(x - e)) / (2.0 * eps)
    return g


def tet_volumes(points: NDArray[np.float64], tets: NDArray[np.int64]) -> NDArray[np.float64]:
    """Signed volumes ``det[x1-x0, x2-x0, x3-x0] / 6`` of all tetrahedra."""
    p = points[tets]
    d = p[:, 1:, :] - p[:, :1, :]
    return np.linalg.det(d) / 6.0


def tet_quality(points: NDArray[np.float64], tets: NDArray[np.int64]) -> NDArray[np.float64]:
    """Mean-ratio quality ``12 (3V)^(2/3) / sum(l_e^2)``; 1 = regular, <= 0 inverted."""
    p = points[tets]
    vol = tet_volumes(points, tets)
    l2 = np.zeros(len(tets))
    for i, j in itertools.combinations(range(4), 2):
        l2 += np.sum((p[:, i] - p[:, j]) ** 2, axis=1)
    return 12.0 * np.sign(vol) * np.abs(3.0 * vol) ** (2.0 / 3.0) / l2


def dihedral_angles(points: NDArray[np.float64], tets: NDArray[np.int64]) -> NDArray[np.float64]:
    """All 6 dihedral angles (degrees) of every tetrahedron, shape [m, 6]."""
    p = points[tets]
    normals = []
    for k in range(4):  # outward-ish normal of the face opposite vertex k
        f = [i for i in range(4) if i != k]
        n = np.cross(p[:, f[1]] - p[:, f[0]], p[:, f[2]] - p[:, f[0]])
        # orient away from vertex k
        sgn = np.sign(np.sum(n * (p[:, f[0]] - p[:, k]), axis=1))
        n *= sgn[:, None]
        normals.append(n / np.linalg.norm(n, axis=1)[:, None])
    out = []
    for k, l in itertools.combinations(range(4), 2):
        c = np.clip(np.sum(normals[k] * normals[l], axis=1), -1.0, 1.0)
        out.append(180.0 - np.degrees(np.arccos(c)))
    return np.stack(out, axis=1)


def _kuhn_tets(nx: int, ny: int, nz: int) -> NDArray[np.int64]:
    """Node indices of the 6 Kuhn tetrahedra of every cube of an nx x ny x nz grid.

    Grid node (i, j, k) has index ``(i*(ny+1) + j)*(nz+1) + k``.  Output shape
    [6*nx*ny*nz, 4], positively oriented on a uniform grid.
    """
    I, J, K = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    I, J, K = I.ravel(), J.ravel(), K.ravel()

    def nid(i, j, k):
        return (i * (ny + 1) + j) * (nz + 1) + k

    tets = []
    unit = np.eye(3, dtype=np.int64)
    for perm in itertools.permutations(range(3)):
        corners = [np.zeros(3, dtype=np.int64)]
        for ax in perm:
            corners.append(corners[-1] + unit[ax])
        c = np.array(corners)
        if np.linalg.det((c[1:] - c[0]).astype(float)) < 0:
            c = c[[0, 2, 1, 3]]
        tets.append(np.stack([nid(I + ci[0], J + ci[1], K + ci[2]) for ci in c], axis=1))
    # order: cube-major, then permutation (deterministic)
    return np.stack(tets, axis=1).reshape(-1, 4).astype(np.int64)


def _face_keys(tets: NDArray[np.int64]) -> NDArray[np.int64]:
    """Sorted node triplets of the 4 faces of each tet, shape [m, 4, 3]."""
    faces = tets[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]]
    return np.sort(faces, axis=2)


def _face_adjacency(tets: NDArray[np.int64]):
    """Return (boundary-face count per tet, pairs [p, 2] of face-adjacent tets)."""
    m = len(tets)
    keys = _face_keys(tets).reshape(-1, 3)
    uniq, inv, cnt = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    owner = np.repeat(np.arange(m), 4)
    nbnd = np.bincount(owner[cnt[inv] == 1], minlength=m)
    order = np.argsort(inv, kind="stable")
    s_inv = inv[order]
    same = s_inv[1:] == s_inv[:-1]
    pairs = np.stack([owner[order][:-1][same], owner[order][1:][same]], axis=1)
    return nbnd, pairs


def _clean(tets: NDArray[np.int64]) -> NDArray[np.int64]:
    """Drop spike tets (>= 3 boundary faces) and keep the largest face-connected part."""
    while True:
        nbnd, pairs = _face_adjacency(tets)
        spikes = nbnd >= 3
        if not spikes.any():
            break
        tets = tets[~spikes]
    m = len(tets)
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(m, m))
    ncomp, lab = connected_components(g, directed=False)
    if ncomp > 1:
        big = np.argmax(np.bincount(lab))
        tets = tets[lab == big]
        return _clean(tets)
    return tets


def _boundary_nodes(tets: NDArray[np.int64]) -> NDArray[np.int64]:
    keys = _face_keys(tets).reshape(-1, 3)
    uniq, cnt = np.unique(keys, axis=0, return_counts=True)
    return np.unique(uniq[cnt == 1])


def _project(x: NDArray[np.float64], n_iter: int = 4) -> NDArray[np.float64]:
    """Closest-point-like projection onto phi = 0 by Newton steps along grad phi."""
    y = x.copy()
    for _ in range(n_iter):
        f = liver_sdf(y)
        g = _sdf_grad(y)
        y = y - (f / np.sum(g * g, axis=1))[:, None] * g
    return y


def _snap_boundary(points: NDArray[np.float64], tets: NDArray[np.int64], h: float,
                   q_min: float, n_halvings: int = 8) -> NDArray[np.float64]:
    bnd = _boundary_nodes(tets)
    target = _project(points[bnd])
    d = target - points[bnd]
    # never move a node by more than one grid spacing
    dn = np.linalg.norm(d, axis=1)
    d *= np.minimum(1.0, h / np.maximum(dn, 1e-300))[:, None]
    alpha = np.ones(len(bnd))
    local = -np.ones(len(points), dtype=np.int64)
    local[bnd] = np.arange(len(bnd))
    touched = np.any(local[tets] >= 0, axis=1)
    tt = tets[touched]
    for it in range(n_halvings + 1):
        p = points.copy()
        p[bnd] += alpha[:, None] * d
        bad = tet_quality(p, tt) < q_min
        if not bad.any():
            return p
        nodes = local[tt[bad]].ravel()
        nodes = np.unique(nodes[nodes >= 0])
        alpha[nodes] = 0.0 if it == n_halvings - 1 else 0.5 * alpha[nodes]
    p = points.copy()
    p[bnd] += alpha[:, None] * d
    return p


def liver_like_mesh(h: float = DEFAULT_H, seed: int = 0,
                    snap: bool = True, q_min: float = 0.3
                    ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Tetrahedral mesh of a smooth, liver-shaped solid.

    Parameters
    ----------
    h
        Grid spacing (m).  The default gives about 4400 nodes and
        21000 tetrahedra.
    seed
        Accepted for API stability; the construction is fully deterministic
        and does not use random numbers (``seed`` has no effect).
    snap
        Move boundary nodes towards the implicit surface (see module doc).
    q_min
        Minimum mean-ratio quality a tetrahedron may reach while snapping.

    Returns
    -------
    points : float64 [n, 3], metres
    tets : int64 [m, 4], positively oriented
    """
    del seed  # deterministic construction
    lo = np.array([-0.11, -0.085, -0.060])
    hi = np.array([0.11, 0.085, 0.060])
    n = np.ceil((hi - lo) / h).astype(int)
    # centre the grid on the box so the result is symmetric w.r.t. h changes
    origin = 0.5 * (lo + hi) - 0.5 * n * h
    nx, ny, nz = (int(v) for v in n)
    gi, gj, gk = np.meshgrid(np.arange(nx + 1), np.arange(ny + 1), np.arange(nz + 1),
                             indexing="ij")
    grid = origin + h * np.stack([gi.ravel(), gj.ravel(), gk.ravel()], axis=1).astype(float)

    tets = _kuhn_tets(nx, ny, nz)
    cent = grid[tets].mean(axis=1)
    tets = tets[liver_sdf(cent) < 0.0]
    tets = _clean(tets)

    used = np.unique(tets)
    renum = -np.ones(len(grid), dtype=np.int64)
    renum[used] = np.arange(len(used))
    points = grid[used].copy()
    tets = renum[tets]

    if snap:
        points = _snap_boundary(points, tets, h, q_min)

    vol = tet_volumes(points, tets)
    if np.any(vol <= 0.0):  # cannot happen with q_min > 0; keep as a hard guard
        raise RuntimeError("liver_like_mesh produced a non-positive tetrahedron")
    return points.astype(np.float64), tets.astype(np.int64)


def fixed_region(points: NDArray[np.float64], fraction: float = 0.1) -> NDArray[np.bool_]:
    """Nodes within ``fraction`` of the x-extent from the right-lobe end (x min).

    By construction of :func:`liver_like_mesh`, x is the longest axis (the
    principal axis of largest spread (PCA of the nodes) is within ~17 deg of
    x) and the right lobe sits at negative x.  For the default mesh this is
    285 nodes in a 2 cm cap of the right lobe.  Returns a boolean mask [n].
    """
    x = points[:, 0]
    xmin, xmax = float(x.min()), float(x.max())
    return x <= xmin + fraction * (xmax - xmin)


def _main() -> None:
    import time

    t0 = time.perf_counter()
    p, t = liver_like_mesh()
    dt = time.perf_counter() - t0
    vol = tet_volumes(p, t)
    q = tet_quality(p, t)
    dih = dihedral_angles(p, t)
    fx = fixed_region(p)
    ext = p.max(axis=0) - p.min(axis=0)
    print(f"nodes        : {len(p)}")
    print(f"tetrahedra   : {len(t)}")
    print(f"extent (m)   : {ext[0]:.4f} x {ext[1]:.4f} x {ext[2]:.4f}")
    print(f"volume (m^3) : {vol.sum():.6e}  ({vol.sum() * 1e3:.3f} L)")
    print(f"min tet vol  : {vol.min():.3e}  (all positive: {bool(np.all(vol > 0))})")
    print(f"quality      : min {q.min():.3f}  mean {q.mean():.3f}")
    print(f"dihedral (deg): min {dih.min():.2f}  max {dih.max():.2f}")
    print(f"fixed nodes  : {int(fx.sum())}")
    print(f"build time   : {dt:.2f} s")


if __name__ == "__main__":
    _main()
