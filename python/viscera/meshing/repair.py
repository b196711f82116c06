"""Explicit, sound repairs of a tetrahedral mesh; each returns a description of what it changed.

Nothing here runs unless asked for by name (``read_mesh(repair=...)``, ``viscera mesh import
--reorient`` ...), so a mesh is never changed silently:

* ``"reorient"``: inverted tetrahedra (V < 0) get nodes 1 and 2 swapped, which flips the sign of
  det[x1 - x0, x2 - x0, x3 - x0] and leaves the element itself unchanged;
* ``"drop-unreferenced"``: nodes in no tetrahedron are removed and the rest renumbered in order;
* ``"keep-largest"``: only the piece (tetrahedra linked through shared nodes) of largest volume is
  kept, with its nodes renumbered in order.

Degenerate (flat) elements and self-intersections have no sound automatic repair: remesh.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from viscera.meshing.data import MeshData
from viscera.meshing.quality import DEGENERATE_TOL, REPAIRS, _longest_edges, _node_components, tet_volumes

__all__ = ["repair_mesh", "REPAIRS"]


def _validate(options: Iterable[str]) -> list[str]:
    opts = list(options)
    unknown = [o for o in opts if o not in REPAIRS]
    if unknown:
        raise ValueError(f"unknown repair option(s) {unknown}; the repairs are {', '.join(REPAIRS)}")
    return [o for o in REPAIRS if o in opts]  # canonical order: reorient, drop, keep-largest


def _drop_unreferenced(points: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    used = np.zeros(len(points), dtype=bool)
    used[tets.ravel()] = True
    new = np.cumsum(used) - 1
    return points[used], new[tets], int((~used).sum())


def repair_mesh(mesh: MeshData, options: Iterable[str]) -> tuple[MeshData, list[str]]:
    """Applies the named repairs (any of ``"reorient"``, ``"drop-unreferenced"``,
    ``"keep-largest"``, always in that order) and returns the repaired mesh and one sentence per
    repair that changed something (repairs with nothing to do are not listed).

    The returned mesh's ``info["repairs"]`` extends the input's with those sentences. Raises
    ``ValueError`` for an unknown option name.
    """
    opts = _validate(options)
    x, t = mesh.points, mesh.tets.copy()
    done: list[str] = []
    if "reorient" in opts and len(t):
        vol = tet_volumes(x, t)
        flat = np.abs(vol) < DEGENERATE_TOL * _longest_edges(x, t) ** 3
        neg = (vol < 0) & ~flat
        if neg.any():
            t[neg] = t[neg][:, [0, 2, 1, 3]]
            done.append(f"reorient: swapped two nodes of {int(neg.sum())} inverted tetrahedra")
    if "drop-unreferenced" in opts:
        x, t, dropped = _drop_unreferenced(x, t)
        if dropped:
            done.append(f"drop-unreferenced: removed {dropped} node(s) in no tetrahedron and renumbered")
    if "keep-largest" in opts and len(t):
        n_comp, lab = _node_components(len(x), t)
        if n_comp > 1:
            piece_vol = np.bincount(lab, weights=np.abs(tet_volumes(x, t)))
            keep = int(np.argmax(piece_vol))
            n_before, m_before = len(x), len(t)
            t = t[lab == keep]
            x, t, _ = _drop_unreferenced(x, t)
            done.append(f"keep-largest: kept the largest of {n_comp} pieces ({len(t)} of {m_before} tetrahedra, "
                        f"{len(x)} of {n_before} nodes, {100 * piece_vol[keep] / piece_vol.sum():.1f}% of the volume)")
    info = dict(mesh.info)
    if done:
        info["repairs"] = list(info.get("repairs", [])) + done
    return MeshData(x, t, info), done
