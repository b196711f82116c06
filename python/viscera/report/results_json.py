"""The results document of ``viscera reproduce`` (``results.json``) and its provenance.

:data:`SCHEMA` names the document's layout (docs/reproduce.md lists its keys); :func:`write_results`
writes it as strict JSON; :func:`provenance` records what produced the numbers: the mesh's hash
and size, the code's commit and the machine.

The mesh hash (:func:`mesh_sha256`) is computed here from the arrays, in one canonical form:
SHA-256 over the node coordinates in metres rounded to 1 nm as little-endian int64 (``(n, 3)``,
C order), followed by the tetrahedra's node indices as little-endian int64 (``(m, 4)``, C order).
Rounding makes the hash independent of the last bits of floating-point arithmetic; the form equals
``viscera.meshing.MeshData.sha256``.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import subprocess
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from viscera.jsonvalue import to_json_value

__all__ = ["SCHEMA", "write_results", "mesh_sha256", "git_commit", "provenance"]

#: Identifier of the results document; bump when a key changes meaning.
SCHEMA = "viscera.reproduce/2"


def mesh_sha256(points_m: np.ndarray, tets: np.ndarray) -> str:
    """SHA-256 (hex) of a tetrahedral mesh in the canonical form of the module docstring."""
    p = np.asarray(points_m, dtype=np.float64)
    t = np.asarray(tets)
    if p.ndim != 2 or p.shape[1] != 3 or t.ndim != 2 or t.shape[1] != 4:
        raise ValueError(f"points must be (n, 3) and tets (m, 4); got {p.shape} and {t.shape}")
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(np.round(p * 1e9).astype("<i8")).tobytes())
    h.update(np.ascontiguousarray(t.astype("<i8")).tobytes())
    return h.hexdigest()


def git_commit(path: str | Path | None = None) -> dict[str, Any]:
    """The git commit of the checkout holding ``path`` (default: this package), and whether it has
    uncommitted changes: ``{"commit": sha or None, "dirty": bool or None}`` (None outside git)."""
    where = Path(path) if path is not None else Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "-C", str(where), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        status = subprocess.run(["git", "-C", str(where), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=10, check=True).stdout
        return {"commit": sha or None, "dirty": bool(status.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


def provenance(mesh, *, level: int, default_sha256: str | None) -> dict[str, Any]:
    """What produced the numbers: the mesh (hash, counts, whether it is the shipped default of
    ``level``, a warning when not), the code (version, commit) and the machine.

    Args:
        mesh: the run's mesh (``points`` [m], ``tets``).
        level: the phantom level the run asked for.
        default_sha256: :func:`mesh_sha256` of the shipped default liver at ``level`` (None if it
            could not be made: then no claim is made either way).
    """
    import viscera as vc

    sha = mesh_sha256(mesh.points, mesh.tets)
    is_default = None if default_sha256 is None else sha == default_sha256
    warning = None
    if is_default is False:
        warning = (f"the mesh (sha256 {sha[:12]}...) is not the shipped default liver of level {level} "
                   f"(sha256 {default_sha256[:12]}...): numbers are not comparable with the published table")
    return {
        "mesh": {"sha256": sha, "sha256_form": "sha256(round(points_m * 1e9) as <i8, tets as <i8)",
                 "n_nodes": int(mesh.points.shape[0]), "n_tets": int(np.asarray(mesh.tets).shape[0]),
                 "level": int(level), "default_sha256": default_sha256, "is_default": is_default,
                 "warning": warning},
        "code": {"viscera_version": vc.__version__, **git_commit()},
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform(),
                    "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else []},
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }


def write_results(path: str | Path, results: dict[str, Any]) -> dict[str, Any]:
    """Writes the results document as JSON (atomically) and returns the cleaned document: numpy
    types as plain ones, non-finite numbers as ``null`` with their paths listed under
    ``non_finite`` (a failed measurement stays visible instead of breaking the file)."""
    bad: list[str] = []
    doc = to_json_value(results, non_finite=bad)
    doc["non_finite"] = bad
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1, allow_nan=False), encoding="utf-8")
    tmp.replace(path)
    return doc
