"""Karhunen-Loeve reduction by the method of snapshots (python/viscera/rom/pod.py).

The method of snapshots must give the SVD of the snapshot matrix, Q = U S V^T: eigenvalues
lambda_k = s_k^2 / N and modes spanning the same subspaces as the left singular vectors, with an
orthonormal basis, also far down a steep spectrum.
"""

from __future__ import annotations

import numpy as np
import pytest

import viscera as vc
from viscera.rom.pod import POD, method_of_snapshots, modes_for_energy, plot_spectrum


def _synthetic(n_dofs: int, singular_values: np.ndarray, seed: int = 0) -> np.ndarray:
    """Q = U diag(s) V^T with random orthonormal U (n_dofs x N) and V (N x N)."""
    rng = np.random.default_rng(seed)
    n = singular_values.size
    u, _ = np.linalg.qr(rng.standard_normal((n_dofs, n)))
    v, _ = np.linalg.qr(rng.standard_normal((n, n)))
    return (u * singular_values) @ v.T


def _projector_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Spectral norm of P_a - P_b for orthonormal bases a, b: the sine of the largest principal
    angle between their spans (0 = same subspace)."""
    return float(np.linalg.norm(a @ a.T - b @ b.T, 2))


@pytest.fixture(scope="module")
def engine_snapshots() -> np.ndarray:
    """Snapshots of a clamped liver cantilever (4 cm bar, 81 nodes) under four tip loads, five
    ramp increments each: a real, steeply decaying spectrum."""
    mesh = vc.Mesh.box_grid([8, 2, 2], [0.04, 0.01, 0.01])
    x = mesh.points
    fixed = np.flatnonzero(x[:, 0] == 0.0).tolist()
    tip = np.flatnonzero(x[:, 0] == 0.04).tolist()
    cols = []
    for force in ([0, 0, -2e-4], [0, 2e-4, 0], [1e-4, 0, -1e-4], [0, -1e-4, 2e-4]):
        load = vc.Load.nodal_force(tip, force, time=vc.TimeFunction.ramp(0.0, 1.0))
        model = vc.Model(mesh, vc.Material.liver(), fixed=fixed, loads=[load])
        rec = vc.Solver().quasi_static(model, model.new_state(), 1.0, 0.2, ramp_steps=1, record_fields=True)
        cols.append(rec["fields"][1:].reshape(5, -1))
    return np.concatenate(cols).T  # (3n, 20)


def test_eigenvalues_are_squared_singular_values_over_n():
    s = np.geomspace(1.0, 1e-4, 12)
    Q = _synthetic(300, s)
    pod = method_of_snapshots(Q)
    sv = np.linalg.svd(Q, compute_uv=False)
    assert pod.n_modes == 12 and pod.n_snapshots == 12
    # eigh of the Gram matrix errs by about eps * lambda_1 in absolute terms (BLAS rounding varies by
    # CPU): 1e-13 lambda_1 holds everywhere (3e-17 lambda_1 measured), a wrong formula (N - 1, no
    # square) is off by percents.
    lam = sv**2 / Q.shape[1]
    np.testing.assert_allclose(pod.eigenvalues, lam, rtol=1e-9, atol=1e-13 * lam[0])
    assert np.all(np.diff(pod.eigenvalues) < 0)


def test_modes_span_the_left_singular_subspaces():
    s = np.geomspace(1.0, 1e-3, 10)
    Q = _synthetic(200, s, seed=1)
    pod = method_of_snapshots(Q)
    U = np.linalg.svd(Q, full_matrices=False)[0]
    lam = np.append(s**2, 0.0)
    for r in (1, 3, 6, 10):
        # A subspace computed from the Gram matrix is perturbed by about eps lambda_1 / gap_r
        # (Davis-Kahan); 100 times that holds on any BLAS (measured 4e-11 for r = 10, bound 2e-8).
        bound = 100 * np.finfo(float).eps * lam[0] / (lam[r - 1] - lam[r])
        assert _projector_distance(pod.modes(r), U[:, :r]) < bound, r
    # Distinct singular values: each mode is the singular vector itself, up to sign.
    np.testing.assert_allclose(np.abs(np.sum(pod.basis * U, axis=0)), 1.0, atol=1e-9)


def test_engine_snapshots_match_svd(engine_snapshots):
    Q = engine_snapshots
    pod = method_of_snapshots(Q)
    U, sv, _ = np.linalg.svd(Q, full_matrices=False)
    lam_svd = sv**2 / Q.shape[1]
    # Eigenvalues above the round-off level agree with the SVD; the rest were dropped.
    big = lam_svd > 1e-10 * lam_svd[0]
    np.testing.assert_allclose(pod.eigenvalues[: big.sum()], lam_svd[big], rtol=1e-6)
    assert pod.n_modes < Q.shape[1] or pod.eigenvalues[-1] > 1e-12 * pod.eigenvalues[0]
    for r in (1, 2, 4):
        assert _projector_distance(pod.modes(r), U[:, :r]) < 1e-6
    # Eight modes reproduce every snapshot (the paper keeps eight).
    B = pod.modes(8)
    err = np.linalg.norm(Q - B @ (B.T @ Q), axis=0) / np.linalg.norm(Q, axis=0)
    assert err.max() < 1e-3


@pytest.mark.parametrize("smallest", [1e-2, 1e-5, 1e-7])
def test_basis_is_orthonormal(smallest):
    """Also down a steep spectrum, where Q v_k / sqrt(N lambda_k) alone loses orthogonality to
    about eps lambda_1 / lambda_k: the QR pass restores it without changing the spans."""
    Q = _synthetic(400, np.geomspace(1.0, smallest, 16), seed=2)
    pod = method_of_snapshots(Q)
    gram = pod.basis.T @ pod.basis
    np.testing.assert_allclose(gram, np.eye(pod.n_modes), atol=1e-12)
    U = np.linalg.svd(Q, full_matrices=False)[0]
    assert _projector_distance(pod.modes(4), U[:, :4]) < 1e-8


def test_engine_basis_is_orthonormal(engine_snapshots):
    pod = method_of_snapshots(engine_snapshots)
    np.testing.assert_allclose(pod.basis.T @ pod.basis, np.eye(pod.n_modes), atol=1e-12)


def test_numerically_null_modes_are_dropped():
    rng = np.random.default_rng(3)
    Q = rng.standard_normal((90, 3)) @ rng.standard_normal((3, 10))  # rank 3, ten snapshots
    pod = method_of_snapshots(Q)
    assert pod.n_modes == 3 and pod.n_dropped == 7
    assert pod.eigenvalues[-1] > pod.rtol * pod.eigenvalues[0]
    np.testing.assert_allclose(pod.basis @ (pod.basis.T @ Q), Q, atol=1e-12 * np.abs(Q).max())
    with pytest.raises(ValueError, match="3 non-null modes"):
        pod.modes(4)


def test_energy_and_mode_count():
    lam_target = np.array([8e5, 352.0, 0.21, 1e-3])  # the paper's Figure 3, plus a small one
    Q = _synthetic(50, np.sqrt(lam_target * 4), seed=4)
    pod = method_of_snapshots(Q)
    # eigh's error is absolute, about eps * lambda_1.
    np.testing.assert_allclose(pod.eigenvalues, lam_target, rtol=1e-9, atol=1e-14 * lam_target[0])
    np.testing.assert_allclose(pod.energy, np.cumsum(lam_target) / lam_target.sum(), rtol=1e-12)
    assert modes_for_energy(pod, 0.99) == 1
    assert modes_for_energy(pod, 0.9999) == 2
    assert modes_for_energy(pod, 1 - 2e-9) == 3  # the fourth holds 1.25e-9
    assert modes_for_energy(pod, 1.0) == 4
    with pytest.raises(ValueError, match=r"in \(0, 1\]"):
        modes_for_energy(pod, 0.0)


def test_centering_decomposes_the_fluctuations():
    rng = np.random.default_rng(5)
    Q = rng.standard_normal((60, 8)) + 3.0
    pod = method_of_snapshots(Q, center=True)
    np.testing.assert_allclose(pod.mean, Q.mean(axis=1))
    sv = np.linalg.svd(Q - Q.mean(axis=1, keepdims=True), compute_uv=False)
    # Centering removes one dimension: seven non-null modes from eight snapshots.
    assert pod.n_modes == 7
    lam = sv[:7] ** 2 / 8
    np.testing.assert_allclose(pod.eigenvalues, lam, rtol=1e-9, atol=1e-13 * lam[0])


@pytest.mark.parametrize(
    ("Q", "message"),
    [
        (np.zeros(5), "must be 2-D"),
        (np.zeros((6, 0)), "N >= 1"),
        (np.zeros((6, 2)), "all snapshots are zero"),
        (np.array([[1.0, np.nan], [0.0, 1.0]]), "non-finite"),
    ],
)
def test_bad_snapshot_matrices_are_refused(Q, message):
    with pytest.raises(ValueError, match=message):
        method_of_snapshots(Q)


def test_spectrum_plot_is_written(tmp_path, engine_snapshots):
    pod = method_of_snapshots(engine_snapshots)
    fig = plot_spectrum(pod.eigenvalues, tmp_path / "spectrum.png", n_modes=8)
    assert (tmp_path / "spectrum.png").stat().st_size > 1000
    line = fig.axes[0].lines[0]
    np.testing.assert_allclose(line.get_ydata(), pod.eigenvalues)
    assert isinstance(pod, POD)
