"""The tetrahedral mesh as plain arrays, before (and beside) the engine's validated ``viscera.Mesh``.

Meshing, import, quality checks and repairs work on :class:`MeshData` so that a bad mesh can be
reported and repaired before the engine refuses it.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class MeshData:
    """Nodes (``(n, 3)`` float64, metres) and linear tetrahedra (``(m, 4)`` int64, 0-based).

    ``info`` carries provenance (source file, generator and its parameters); it is not part of the
    mesh identity (:meth:`sha256`).
    """

    points: NDArray[np.float64]
    tets: NDArray[np.int64]
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        p = np.ascontiguousarray(self.points, dtype=np.float64)
        t = np.ascontiguousarray(self.tets, dtype=np.int64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points must have shape (n, 3), got {p.shape}")
        if t.ndim != 2 or t.shape[1] != 4:
            raise ValueError(f"tets must have shape (m, 4), got {t.shape}")
        object.__setattr__(self, "points", p)
        object.__setattr__(self, "tets", t)

    @property
    def n_nodes(self) -> int:
        """Number of nodes."""
        return int(self.points.shape[0])

    @property
    def n_tets(self) -> int:
        """Number of tetrahedra."""
        return int(self.tets.shape[0])

    def sha256(self) -> str:
        """A hash of the mesh (coordinates rounded to 1 nm, and connectivity), stable across runs
        and machines; used to tie snapshot stores and reduced models to their mesh."""
        h = hashlib.sha256()
        h.update(np.round(self.points * 1e9).astype("<i8").tobytes())
        h.update(self.tets.astype("<i8").tobytes())
        return h.hexdigest()

    def to_core(self):  # -> viscera.Mesh
        """The engine's validated mesh (raises ``viscera.MeshError`` / ``BadElementsError``)."""
        from viscera import Mesh

        return Mesh(self.points, self.tets)

    @classmethod
    def from_core(cls, mesh, info: dict[str, Any] | None = None) -> MeshData:
        """Arrays of an engine ``viscera.Mesh``."""
        return cls(mesh.points, mesh.tets, dict(info or {}))
