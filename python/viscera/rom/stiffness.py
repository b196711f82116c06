"""The paper's reduced solve and the choice of its stiffness matrix.

With the Karhunen-Loeve basis ``B`` (``3n x r``, zero rows at fixed dofs) the reduced model is the
Galerkin projection of one linearised equilibrium ``K u = f``:

.. math::

    K_r = B^T K B, \\qquad K_r \\xi = B^T f, \\qquad u = B \\xi .

``K`` is a single frozen stiffness: the initial (zero-displacement) matrix, or one of the tangents
stored during training. The paper compares them on validation loads and keeps the one with the
least L2 error (22 % with the initial matrix, 17 % with the best tangent); :func:`select_stiffness`
does that and reports every candidate.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sps
from numpy.typing import NDArray

__all__ = ["reduce", "reduced_solve", "StiffnessSelection", "select_stiffness"]


def reduce(K: sps.spmatrix | sps.sparray | NDArray, B: NDArray) -> NDArray[np.float64]:
    """The reduced stiffness ``K_r = B^T K B`` (``r x r``, dense) [N/m].

    ``K`` is ``3n x 3n`` over all dofs (as ``Model.assemble`` returns it, constrained rows included);
    ``B`` must have zero rows at the fixed dofs so that those rows and columns of ``K`` drop out.
    The result is symmetrised, ``(K_r + K_r^T) / 2``: the hyperelastic tangent is symmetric and the
    product only to round-off.
    """
    B = np.asarray(B, dtype=np.float64)
    if B.ndim != 2 or K.shape != (B.shape[0], B.shape[0]):
        raise ValueError(f"K has shape {K.shape} but the basis has shape {B.shape}: K must be (3n, 3n) over the basis' 3n dofs")
    kb = K @ B
    kr = B.T @ np.asarray(kb)
    return 0.5 * (kr + kr.T)


def reduced_solve(k_r: NDArray, B: NDArray, f: NDArray) -> NDArray[np.float64]:
    """``u = B xi`` with ``K_r xi = B^T f`` (one ``r x r`` solve); ``f`` is ``(3n,)`` [N]."""
    xi = sla.solve(k_r, B.T @ np.asarray(f, dtype=np.float64).ravel(), assume_a="sym")
    return B @ xi


@dataclass
class StiffnessSelection:
    """The candidates' errors on the validation cases, and the winner.

    Attributes:
        table: one dict per candidate, sorted by ``l2_error_pct`` (best first), with

            * ``name``: the candidate's name;
            * ``l2_error_pct``: mean over validation cases of ``100 ||B xi - u_full|| / ||u_full||``;
            * ``max_l2_error_pct``: the worst validation case;
            * ``max_error_mm``: the largest nodal displacement error ``|u_r - u_full|`` over all
              cases [mm];
            * ``per_case_pct``: the relative L2 error of every validation case [%].
        best: name of the candidate with the least mean L2 error.
        reduced: ``name -> K_r`` (``r x r``) of every candidate, so the winner need not be
            projected again.
    """

    table: list[dict[str, Any]]
    best: str
    reduced: dict[str, NDArray[np.float64]] = field(default_factory=dict, repr=False)

    def row(self, name: str) -> dict[str, Any]:
        """The table row of the candidate ``name``."""
        for r in self.table:
            if r["name"] == name:
                return r
        raise KeyError(f"no stiffness candidate named {name!r}; candidates: {[r['name'] for r in self.table]}")

    def format(self) -> str:
        """The table as aligned text (for reports and ``viscera info``)."""
        w = max(9, *(len(r["name"]) for r in self.table))
        lines = [f"{'stiffness':<{w}}  mean L2 [%]  worst L2 [%]  max |e| [mm]"]
        for r in self.table:
            mark = "  <- selected" if r["name"] == self.best else ""
            lines.append(f"{r['name']:<{w}}  {r['l2_error_pct']:11.2f}  {r['max_l2_error_pct']:12.2f}  "
                         f"{r['max_error_mm']:12.4f}{mark}")
        return "\n".join(lines)


def select_stiffness(
    B: NDArray,
    candidates: Mapping[str, sps.spmatrix | sps.sparray | NDArray],
    validation: Sequence[tuple[NDArray, NDArray]],
    free: NDArray[np.bool_],
) -> StiffnessSelection:
    """Chooses ``K`` for ``K_r = B^T K B`` by the least L2 error over validation cases.

    For every candidate and validation case ``(f, u_full)``: ``K_r xi = B^T f``, ``u_r = B xi``,
    error ``||u_r - u_full||_2 / ||u_full||_2`` over all dofs; the candidate with the least mean
    error wins.

    Args:
        B: ``(3n, r)`` basis. Its rows at constrained dofs are zeroed here (a fixed dof never
            moves), so a basis from snapshots that are not exactly zero there is still consistent.
        candidates: ``name -> K`` (``3n x 3n``, all dofs), e.g. ``"initial"`` and the training
            tangents.
        validation: ``(f, u_full)`` pairs, ``(3n,)`` each [N], [m], of held-out full solves.
        free: ``(3n,)`` (or ``(n, 3)``) mask of the unconstrained dofs (``~Model.constrained``).

    Raises:
        ValueError: no candidates, no validation cases, shapes that disagree, or a zero
            validation displacement.
    """
    B = np.array(B, dtype=np.float64)
    free = np.asarray(free, dtype=bool).ravel()
    if free.shape[0] != B.shape[0]:
        raise ValueError(f"free has {free.shape[0]} dofs but the basis has {B.shape[0]} rows")
    if not candidates:
        raise ValueError("no stiffness candidates given: pass at least the initial stiffness")
    if not validation:
        raise ValueError("no validation cases given: hold out some training cases to choose the stiffness on")
    B[~free] = 0.0
    cases = []
    for j, (f, u) in enumerate(validation):
        f, u = np.asarray(f, dtype=np.float64).ravel(), np.asarray(u, dtype=np.float64).ravel()
        if f.shape != (B.shape[0],) or u.shape != (B.shape[0],):
            raise ValueError(f"validation case {j}: f has shape {f.shape} and u {u.shape}; both must be ({B.shape[0]},)")
        norm = np.linalg.norm(u)
        if not norm > 0:
            raise ValueError(f"validation case {j} has zero displacement: its error is undefined (was it solved?)")
        cases.append((B.T @ f, u, norm))

    table, reduced = [], {}
    for name, K in candidates.items():
        k_r = reduce(K, B)
        reduced[name] = k_r
        try:
            lu = sla.cho_factor(k_r)
            solve = lambda rhs: sla.cho_solve(lu, rhs)  # noqa: E731
        except np.linalg.LinAlgError:
            # Not positive definite (e.g. a tangent past a limit point): an LU solve still ranks it.
            solve = lambda rhs: sla.solve(k_r, rhs)  # noqa: E731
        per_case, max_err = [], 0.0
        for rhs, u, norm in cases:
            e = B @ solve(rhs) - u
            per_case.append(100.0 * float(np.linalg.norm(e)) / norm)
            max_err = max(max_err, float(np.linalg.norm(e.reshape(-1, 3), axis=1).max()))
        table.append({
            "name": name,
            "l2_error_pct": float(np.mean(per_case)),
            "max_l2_error_pct": float(np.max(per_case)),
            "max_error_mm": 1e3 * max_err,
            "per_case_pct": per_case,
        })
    table.sort(key=lambda r: r["l2_error_pct"])
    return StiffnessSelection(table=table, best=table[0]["name"], reduced=reduced)
