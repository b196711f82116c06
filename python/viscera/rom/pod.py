"""Karhunen-Loeve reduction by the method of snapshots (Sirovich 1987; Niroomandi et al. 2008).

Given ``N`` full-model displacement snapshots as the columns of ``Q`` (``3n x N``, dof ``3a + i``,
metres), the method of snapshots works with the small ``N x N`` correlation matrix

.. math::

    C = \\frac{1}{N} Q^T Q, \\qquad C v_k = \\lambda_k v_k, \\qquad
    \\varphi_k = \\frac{Q v_k}{\\sqrt{N \\lambda_k}},

instead of the ``3n x 3n`` covariance ``Q Q^T / N``. Both have the same non-zero eigenvalues, and
the ``phi_k`` are orthonormal (``phi_j^T phi_k = v_j^T Q^T Q v_k / (N sqrt(lambda_j lambda_k)) =
delta_jk``). They are the left singular vectors of ``Q``: with ``Q = U S V^T``,
``lambda_k = s_k^2 / N`` and ``phi_k = u_k`` (up to sign). The first ``r`` of them maximise the mean
squared projection of the snapshots, and ``lambda_k`` is the mean squared snapshot component along
``phi_k`` [m^2], so ``sum_{k<=r} lambda_k / sum_k lambda_k`` is the captured "energy".

Symbols (docs/reduction.md has the full table):

======  ===========  ====================================================
symbol  size         field
======  ===========  ====================================================
Q       (3n, N)      snapshot matrix (argument of :func:`method_of_snapshots`)
C       (N, N)       correlation matrix (not kept)
lambda  (N',)        :attr:`POD.eigenvalues`, descending [m^2]
phi     (3n, N')     :attr:`POD.basis`, orthonormal columns
energy  (N',)        :attr:`POD.energy`, cumulative fraction
======  ===========  ====================================================
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = ["POD", "method_of_snapshots", "modes_for_energy", "plot_spectrum"]

#: Eigenvalues of C below this multiple of the largest are dropped as numerically null.
#: ``eigh`` computes them to an absolute error of about N * eps * lambda_1 (~1e-14 lambda_1 for a
#: hundred snapshots), so anything under 1e-12 lambda_1 is round-off, not a deformation mode.
DEFAULT_RTOL = 1e-12

#: Largest tolerated |B^T B - I| entry before the basis is re-orthonormalised. Forming
#: phi_k = Q v_k / sqrt(N lambda_k) amplifies the error of v_k by sqrt(lambda_1 / lambda_k), so
#: modes far down the spectrum lose orthogonality to about eps * lambda_1 / lambda_k.
ORTHONORMALITY_TOL = 1e-10


@dataclass(frozen=True)
class POD:
    """The result of :func:`method_of_snapshots`.

    Attributes:
        eigenvalues: ``(N',)`` eigenvalues ``lambda_k`` of ``C = Q^T Q / N``, descending [m^2];
            ``N' <= N`` after dropping numerically null modes.
        basis: ``(3n, N')`` orthonormal modes ``phi_k`` (columns), ``B = basis[:, :r]``.
        energy: ``(N',)`` cumulative energy fraction ``sum_{j<=k} lambda_j / sum_j lambda_j``.
        mean: ``(3n,)`` mean snapshot subtracted before the decomposition (``center=True``), or
            ``None``.
        n_snapshots: ``N``, the number of columns of ``Q``.
        rtol: the relative eigenvalue tolerance used to drop null modes.
        n_dropped: how many eigenpairs were dropped as numerically null.
        reorthonormalised: whether the basis needed the QR pass (see
            :data:`ORTHONORMALITY_TOL`).
    """

    eigenvalues: NDArray[np.float64]
    basis: NDArray[np.float64]
    energy: NDArray[np.float64]
    mean: NDArray[np.float64] | None = None
    n_snapshots: int = 0
    rtol: float = DEFAULT_RTOL
    n_dropped: int = 0
    reorthonormalised: bool = False

    @property
    def n_modes(self) -> int:
        """Number of retained modes ``N'``."""
        return int(self.eigenvalues.shape[0])

    def modes(self, r: int) -> NDArray[np.float64]:
        """The reduced basis ``B = [phi_1 .. phi_r]`` (``(3n, r)``, a copy)."""
        if not 1 <= r <= self.n_modes:
            raise ValueError(
                f"asked for {r} modes but the POD has {self.n_modes} non-null modes "
                f"(from {self.n_snapshots} snapshots); use 1 <= r <= {self.n_modes} or add snapshots"
            )
        return np.array(self.basis[:, :r])


def method_of_snapshots(Q: NDArray, *, center: bool = False, rtol: float = DEFAULT_RTOL) -> POD:
    """Karhunen-Loeve modes of the snapshots ``Q`` (``(3n, N)``) by the method of snapshots.

    Solves ``C v_k = lambda_k v_k`` with ``C = Q^T Q / N`` (``N x N``; ``numpy.linalg.eigh``) and
    builds ``phi_k = Q v_k / sqrt(N lambda_k)``. Eigenpairs with ``lambda_k <= rtol * lambda_1``
    (default ``1e-12``, the round-off level of ``eigh`` for ``C``, see :data:`DEFAULT_RTOL`) are
    dropped: they carry no deformation and their ``phi_k`` would be noise. If the resulting basis
    departs from orthonormality by more than :data:`ORTHONORMALITY_TOL`, it is re-orthonormalised
    by a QR factorisation, which keeps the span of every leading group of modes.

    Args:
        Q: snapshot matrix, one displacement field (``3n`` dofs) per column.
        center: subtract the mean snapshot first (classical POD of fluctuations). The paper's
            reduction does not (``u = B xi`` must reproduce the displacement itself), hence the
            default ``False``.
        rtol: relative eigenvalue tolerance for null modes, in ``[0, 1)``.

    Raises:
        ValueError: ``Q`` is not a finite 2-D array with at least one column, or it is all zero.
    """
    Q = np.asarray(Q, dtype=np.float64)
    if Q.ndim != 2 or Q.shape[1] < 1:
        raise ValueError(f"the snapshot matrix must be 2-D (3n dofs x N snapshots) with N >= 1, got shape {Q.shape}")
    if not np.all(np.isfinite(Q)):
        raise ValueError("the snapshot matrix has non-finite entries: a training solve diverged; rerun those cases")
    if not 0.0 <= rtol < 1.0:
        raise ValueError(f"rtol = {rtol} must be in [0, 1): it is the fraction of the largest eigenvalue below which modes are dropped")
    n_snap = Q.shape[1]
    mean = None
    if center:
        mean = Q.mean(axis=1)
        Q = Q - mean[:, None]

    C = (Q.T @ Q) / n_snap
    C = 0.5 * (C + C.T)  # exact symmetry for eigh (the product is symmetric only to round-off)
    lam, V = np.linalg.eigh(C)
    order = np.argsort(lam)[::-1]
    lam, V = lam[order], V[:, order]
    if not lam[0] > 0.0:
        raise ValueError("all snapshots are zero: nothing to reduce (were the training loads applied?)")
    keep = lam > rtol * lam[0]
    n_dropped = int((~keep).sum())
    lam, V = lam[keep], V[:, keep]

    phi = (Q @ V) / np.sqrt(n_snap * lam)[None, :]
    # Sign convention: the largest-magnitude entry of each mode is positive (reproducible output).
    pivot = np.argmax(np.abs(phi), axis=0)
    phi *= np.sign(phi[pivot, np.arange(phi.shape[1])])[None, :]

    reorth = False
    gram = phi.T @ phi
    if np.abs(gram - np.eye(gram.shape[0])).max() > ORTHONORMALITY_TOL:
        # Q R with R upper triangular: span(q_1..q_k) = span(phi_1..phi_k) for every k.
        q, r = np.linalg.qr(phi)
        phi = q * np.sign(np.diag(r))[None, :]
        reorth = True

    total = lam.sum()
    return POD(
        eigenvalues=lam,
        basis=phi,
        energy=np.cumsum(lam) / total,
        mean=mean,
        n_snapshots=n_snap,
        rtol=rtol,
        n_dropped=n_dropped,
        reorthonormalised=reorth,
    )


def modes_for_energy(pod: POD, fraction: float) -> int:
    """The smallest number of modes ``r`` whose cumulative energy reaches ``fraction``.

    ``fraction`` is in ``(0, 1]``; ``1`` returns every non-null mode.
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"energy fraction = {fraction} must be in (0, 1], e.g. 0.9999")
    # energy[-1] is 1 up to round-off; the clip keeps fraction = 1 from overrunning.
    r = int(np.searchsorted(pod.energy, fraction * (1.0 - 1e-14))) + 1
    return min(r, pod.n_modes)


def plot_spectrum(eigenvalues: NDArray, path: str | Path | None = None, *, n_modes: int | None = None,
                  title: str = "Karhunen-Loeve eigenvalues"):
    """The eigenvalue spectrum on a log scale (the paper's Figure 3).

    Args:
        eigenvalues: ``lambda_k`` [m^2], descending (``POD.eigenvalues`` or the saved ones).
        path: if given, the figure is written there (format from the suffix, e.g. ``.png``).
        n_modes: if given, the retained modes are marked.

    Returns:
        The ``matplotlib.figure.Figure`` (built without pyplot, so no display is needed).
    """
    from matplotlib.figure import Figure

    lam = np.asarray(eigenvalues, dtype=np.float64)
    fig = Figure(figsize=(5.0, 3.5), layout="constrained")
    ax = fig.add_subplot()
    k = np.arange(1, lam.size + 1)
    ax.semilogy(k, lam, "o-", ms=4, color="0.4", label="eigenvalue of $C = Q^TQ/N$")
    if n_modes is not None:
        ax.semilogy(k[:n_modes], lam[:n_modes], "o", ms=6, color="C3", label=f"retained ({n_modes})")
    ax.set_xlabel("mode k")
    ax.set_ylabel(r"$\lambda_k$ [m$^2$]")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    if path is not None:
        fig.savefig(path, dpi=150)
    return fig
