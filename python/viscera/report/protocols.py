"""Which loads a reduced model is trained on, selected on and tested on.

In-sample is not validation. ``viscera reproduce`` keeps three disjoint sets of load cases:

* **train**: the snapshots of the basis (the design's first ``n_cases`` cases, in the training
  patch) and the linear enrichment nodes;
* **select**: the cases the stiffness K is chosen on (the design's held-out cases, same patch);
* **test**: cases no choice has seen, at nodes that carry no training or selection load and no
  enrichment (:func:`choose_test_nodes`, passed to the build as ``BuildConfig.holdout_nodes``), drawn both
  from the training patch (``test_patch``) and from the rest of the free surface
  (``test_surface``: where a patch model is not meant to work, shown so that its domain is
  visible). The paper's own case (1 N at the top node) is held out the same way: for a design model
  it is a test case, for the paper-protocol model (trained and selected on its own increments, as
  the paper did) it is **in-sample**.

:func:`check_disjoint` states the overlaps of the sets' load nodes, so that every number can be
labelled with the set it was measured on and the label can be checked.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["EvalCase", "EvalSet", "choose_test_nodes", "design_test_cases", "check_disjoint", "solve_cases", "SET_ROLES"]

#: What a set is to a model: the role names used in every label of the report.
SET_ROLES = ("in-sample", "select", "test")


@dataclass(frozen=True)
class EvalCase:
    """One evaluation load with the full model's answer.

    Attributes:
        name: a short label (``"test_patch 2"``).
        node: the loaded node (the probe's centre for a probe load).
        patch: ``((node, weight), ...)`` over which the force is spread (weights sum to 1).
        force: ``(3,)`` the force vector [N] at full load.
        u_full: ``(n, 3)`` the full nonlinear model's displacement [m].
    """

    name: str
    node: int
    patch: tuple[tuple[int, float], ...]
    force: NDArray[np.float64]
    u_full: NDArray[np.float64]

    def force_vector(self, n_nodes: int) -> NDArray[np.float64]:
        """The external force over all dofs ``(3 n_nodes,)`` [N]."""
        f = np.zeros(3 * n_nodes)
        for a, w in self.patch:
            f[3 * a: 3 * a + 3] += w * self.force
        return f


@dataclass(frozen=True)
class EvalSet:
    """A named set of evaluation cases and where its loads act.

    Attributes:
        key: identifier (``"paper"``, ``"select"``, ``"test_patch"``, ``"test_surface"``, ``"probe"``).
        label: what the report prints.
        cases: the cases.
        where: the region of its loads (``"patch"``, ``"surface"``, ``"top node"``).
    """

    key: str
    label: str
    cases: tuple[EvalCase, ...]
    where: str
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def nodes(self) -> list[int]:
        """The load nodes (every patch node of probe loads)."""
        return sorted({a for c in self.cases for a, _ in c.patch})


def _farthest(points: NDArray, nodes: NDArray, m: int, start: int) -> NDArray[np.int64]:
    """``m`` of ``nodes`` by farthest-point sampling from ``nodes[start]`` (deterministic)."""
    nodes = np.asarray(nodes, dtype=np.int64)
    if m >= nodes.size:
        return np.sort(nodes)
    x = points[nodes]
    chosen = [int(start) % nodes.size]
    d = np.linalg.norm(x - x[chosen[0]], axis=1)
    for _ in range(m - 1):
        k = int(np.argmax(d))
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(x - x[k], axis=1))
    return np.sort(nodes[chosen])


def choose_test_nodes(points: NDArray, patch_nodes: NDArray, surface_nodes: NDArray, top: int, *, n_patch: int,
               n_surface: int, seed: int = 0) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The test sets' load nodes, chosen before the design so that it can avoid them.

    ``n_patch`` nodes of the training patch (without the paper's ``top`` node) and ``n_surface``
    nodes of the free surface outside the patch, each spread by farthest-point sampling from a
    seeded start.

    Raises:
        ValueError: the patch or the rest of the surface has too few nodes (the patch keeps at
            least as many nodes for training as it gives to the test).
    """
    rng = np.random.default_rng(seed)
    patch = np.setdiff1d(np.asarray(patch_nodes, dtype=np.int64), [int(top)])
    rest = np.setdiff1d(np.asarray(surface_nodes, dtype=np.int64), np.asarray(patch_nodes, dtype=np.int64))
    if patch.size < 2 * n_patch:
        raise ValueError(f"the training patch has {patch.size} free surface nodes besides the top node: too few "
                         f"to hold out {n_patch} test nodes and train on the rest; enlarge the region")
    if rest.size < n_surface:
        raise ValueError(f"only {rest.size} free surface nodes lie outside the patch; ask for fewer surface tests")
    tp = _farthest(points, patch, n_patch, int(rng.integers(patch.size))) if n_patch else np.empty(0, np.int64)
    ts = _farthest(points, rest, n_surface, int(rng.integers(rest.size))) if n_surface else np.empty(0, np.int64)
    return tp, ts


def design_test_cases(problem, nodes: Iterable[int], *, magnitude_n: tuple[float, float], seed: int, first_index: int = 0):
    """One designed load (``viscera.rom.design.design_cases``: a direction in the 45 degree cone
    about the inward normal, a Sobol-drawn magnitude) at each of ``nodes``."""
    from viscera.rom.design import LoadCase, design_cases

    out = []
    for j, a in enumerate(int(v) for v in nodes):
        c = design_cases(problem, 1, magnitude_n=magnitude_n, nodes=[a], seed=seed + 7919 * (j + 1))[0]
        out.append(LoadCase(first_index + j, a, c.direction, c.magnitude_n))
    return out


def solve_cases(problem, store, group: str, cases: Sequence, *, n_increments: int, progress: bool = False):
    """Full nonlinear elastic solutions of ``cases`` (``viscera.rom.train.solve_case``), cached in the
    store groups ``<group>/<index>`` (reused when the case is the same): ``[(case, u (n, 3) [m])]``."""
    from viscera.progress import progress as bar
    from viscera.rom.train import solve_case

    n = problem.mesh.n_nodes
    out = []
    with bar(len(cases), f"full solves ({group})", "case", enabled=progress) as p:
        for c in cases:
            name = f"{group}/{c.index:04d}"
            attrs = {"case": c.to_dict(), "increments": int(n_increments)}
            u = None
            if store.has_group(name):
                arrays, got = store.read_group(name)
                if got == attrs:
                    u = np.asarray(arrays["u"])
            if u is None:
                u = solve_case(problem, c, n_increments=n_increments, tangents="none")["displacements"][-1]
                store.write_group(name, {"u": u}, attrs)
            out.append((c, np.asarray(u, dtype=np.float64).reshape(n, 3)))
            p.update(1, case=c.index)
    return out


def check_disjoint(node_sets: Mapping[str, Iterable[int]]) -> dict[str, Any]:
    """Pairwise overlaps of named node sets: ``{"a & b": [shared nodes], ...}`` for every pair and
    ``disjoint`` (no pair shares a node)."""
    keys = list(node_sets)
    sets = {k: {int(v) for v in node_sets[k]} for k in keys}
    pairs = {}
    for i, a in enumerate(keys):
        for b in keys[i + 1:]:
            pairs[f"{a} & {b}"] = sorted(sets[a] & sets[b])
    return {"overlaps": pairs, "disjoint": all(not v for v in pairs.values()),
            "sizes": {k: len(v) for k, v in sets.items()}}
