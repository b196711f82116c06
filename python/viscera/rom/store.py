"""The snapshot store: training solutions on disk, in Zarr (v3, directory layout), resumable.

Layout (every node is a Zarr group or array; lengths in m, forces in N, stiffness in N/m)::

    <store>/                     attrs: format, version, uuid, created, viscera_version,
                                        fingerprint, n_increments, tangents, meta
      problem/                   points (n, 3) [m], tets (m, 4), fixed (f,);
                                 attrs: material (document), element, mesh_info
      design/                    node (N,), direction (N, 3), magnitude_n (N,) [N]
      stiffness/                 data (nnz,), indices (nnz,), indptr (3n + 1,): K(u = 0) [N/m]
                                 over all 3n dofs (dof 3a + i), supports not applied;
                                 the sparsity pattern of every stored tangent
      cases/<index:06d>/         attrs: status ("writing" | "complete" | "failed"), case,
                                        reason (failed), stats, checksums (sha256 of
                                        each array's bytes, verified on read);
                                 load_factors (k,), displacements (k, 3n) [m],
                                 tangent_increments (kt,), tangent_data (kt, nnz) [N/m]
      groups/<name>/             other offline products (creep runs, validation solves):
                                 any arrays, attrs: status, attrs (the caller's)
      tmp/                       groups being written

Each array of a case is a single chunk, so a case is a handful of files.

Atomicity. A case (or group) is written into ``tmp/<unique>`` with status ``"writing"``, its files
flushed to disk, then the directory is moved into place with ``os.replace`` (atomic on a local
POSIX file system), and only then is its status set to ``"complete"`` (Zarr's ``LocalStore``
rewrites ``zarr.json`` by write-and-rename, so this too is atomic). Readers trust only
``"complete"``; a process killed at any moment leaves a temporary directory or an entry still
``"writing"``, never a case that looks complete, and :meth:`SnapshotStore.open` removes such
leftovers (only when no training run holds the store's lock). The store itself is built in a
hidden sibling directory and moved into place when complete.

A store belongs to one problem: opening it with another mesh, material or set of fixed nodes
raises :class:`StoreMismatchError`, which names what differs.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
import uuid
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sps
from numpy.typing import NDArray

import viscera as vc
from viscera.exceptions import StoreBusyError, StoreDamagedError, StoreError, StoreMismatchError
from viscera.jsonvalue import to_json_value, to_json_value_or_empty
from viscera.rom.design import LoadCase
from viscera.rom.problem import OrganProblem, identity_differences

__all__ = ["SnapshotStore", "CaseData", "StoreError", "StoreMismatchError", "StoreBusyError", "StoreDamagedError",
           "describe",
           "FORMAT", "VERSION", "TANGENTS"]

FORMAT = "viscera-snapshots"
VERSION = 1
#: which tangent stiffness matrices a store keeps: at the final increment, none, or every increment
TANGENTS = ("final", "none", "all")

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


@dataclass
class CaseData:
    """One completed training case as read from the store.

    Attributes:
        index: the case number.
        case: its load.
        load_factors: ``(k,)`` load factor of each converged increment (1 = full load).
        displacements: ``(k, 3n)`` nodal displacements [m] (dof 3a + i), one row per increment.
        force: ``(3n,)`` external force at full load [N]; at increment j it is
            ``load_factors[j] * force``.
        stats: solver statistics (iterations, increments, seconds, ...).
        tangent_increments: increments whose tangent stiffness is stored.
    """

    index: int
    case: LoadCase
    load_factors: NDArray[np.float64]
    displacements: NDArray[np.float64]
    force: NDArray[np.float64]
    stats: dict[str, Any]
    tangent_increments: NDArray[np.int64]
    _tangent_data: Any = field(default=None, repr=False)  # zarr array (kt, nnz), read lazily
    _pattern: tuple[NDArray[np.int64], NDArray[np.int64], tuple[int, int]] | None = field(default=None, repr=False)

    @property
    def n_increments(self) -> int:
        """Number of converged increments ``k``."""
        return int(self.load_factors.shape[0])

    def tangent(self, k: int) -> sps.csc_matrix | None:
        """The tangent stiffness [N/m] at increment ``k`` (negative counts from the end: -1 is the
        full load) as a ``3n x 3n`` CSC matrix over all dofs, supports not applied; ``None`` if
        the store did not keep that increment's tangent."""
        if not -self.n_increments <= k < self.n_increments:
            raise IndexError(f"increment {k} out of range for case {self.index} with {self.n_increments} increments")
        k %= self.n_increments
        hit = np.flatnonzero(self.tangent_increments == k)
        if hit.size == 0 or self._tangent_data is None or self._pattern is None:
            return None
        indices, indptr, shape = self._pattern
        data = np.asarray(self._tangent_data[int(hit[0])], dtype=np.float64)
        return sps.csc_matrix((data, indices, indptr), shape=shape)


class SnapshotStore:
    """Training snapshots of one :class:`~viscera.rom.problem.OrganProblem` over a fixed design of
    load cases (see the module docstring for the layout and the atomicity rules).

    Build with :meth:`create`, :meth:`open` or :meth:`open_or_create`. Safe for many writer
    processes at once (each case is written by one task); the Zarr groups are read through
    ``zarr.open_group`` on the store's directory.

    Attributes:
        path: the store directory.
        problem: the problem the store belongs to.
        cases: the design, ``cases[i].index == i``.
        n_increments: designed number of equal load increments per case.
        tangents: ``"final"``, ``"none"`` or ``"all"``.
        meta: the caller's metadata (e.g. the design parameters).
        uuid: identity of this store (a store recreated at the same path gets another one).
    """

    def __init__(self, path: Path, attrs: dict[str, Any], problem: OrganProblem, cases: list[LoadCase],
                 pattern: tuple[NDArray[np.int64], NDArray[np.int64], tuple[int, int]]):
        # Private: use create / open / open_or_create.
        self.path = path
        self.attrs = attrs
        self.problem = problem
        self.cases = cases
        self.n_increments = int(attrs["n_increments"])
        self.tangents = str(attrs["tangents"])
        self.meta = dict(attrs.get("meta") or {})
        self.uuid = str(attrs["uuid"])
        self._pattern = pattern

    def __repr__(self) -> str:
        return f"SnapshotStore({str(self.path)!r}, {len(self.cases)} cases, {self.problem!r})"

    # -- construction --------------------------------------------------------------------------

    @classmethod
    def create(cls, path: str | os.PathLike, problem: OrganProblem, cases: Sequence[LoadCase], *,
               n_increments: int = 5, tangents: str = "final", meta: Mapping[str, Any] | None = None) -> SnapshotStore:
        """A new, empty store at ``path`` for ``problem`` and the design ``cases``.

        Computes and stores the initial stiffness K(u = 0). The store appears at ``path`` only when
        complete. Raises :class:`StoreError` if ``path`` exists.
        """
        path = Path(path)
        cases = list(cases)
        _check_design(problem, cases, n_increments, tangents)
        if path.exists():
            raise StoreError(f"{path} already exists; open it with SnapshotStore.open (or open_or_create), "
                             "or choose a new store path")
        path.parent.mkdir(parents=True, exist_ok=True)
        _remove_dead_builds(path)
        build = path.parent / f".{path.name}.creating-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        try:
            _write_new_store(build, problem, cases, n_increments, tangents, dict(meta or {}))
            _fsync_tree(build)
            try:
                os.replace(build, path)
            except OSError:
                if path.exists():  # another process created it first: use theirs if it matches
                    shutil.rmtree(build, ignore_errors=True)
                    return cls.open_or_create(path, problem, cases, n_increments=n_increments,
                                              tangents=tangents, meta=meta)
                raise
            _fsync_dir(path.parent)
        finally:
            if build.exists():
                shutil.rmtree(build, ignore_errors=True)
        return cls.open(path, problem, clean=False)

    @classmethod
    def open(cls, path: str | os.PathLike, problem: OrganProblem | None = None, *, clean: bool = True) -> SnapshotStore:
        """The store at ``path``.

        With ``problem``, refuses a store made for another mesh, material or set of fixed nodes
        (:class:`StoreMismatchError`). With ``clean`` (default), removes what killed writers left
        behind, unless a training run holds the store's lock; workers and readers pass
        ``clean=False`` so that they never touch another process's writes.
        """
        path = Path(path)
        attrs = _read_attrs(path)
        if attrs is None:
            hint = ""
            if path.exists():
                hint = " (the directory exists but holds no viscera snapshot store: choose another path)"
            raise StoreError(f"no snapshot store at {path}{hint}; create one with `viscera train --store {path}`")
        if attrs.get("format") != FORMAT:
            raise StoreError(f"{path} is a Zarr group but not a viscera snapshot store "
                             f"(format = {attrs.get('format')!r}); choose another store path")
        if attrs.get("version") != VERSION:
            raise StoreError(f"{path}: snapshot store version {attrs.get('version')!r}; this viscera "
                             f"({vc.__version__}) reads version {VERSION}; retrain into a new store path")
        import zarr

        root = zarr.open_group(str(path), mode="r")
        stored_problem = _read_problem(root)
        if problem is not None:
            diffs = identity_differences(attrs["fingerprint"], problem.fingerprint())
            if diffs:
                raise StoreMismatchError(
                    f"the snapshot store {path} was made for another problem; it differs in: "
                    + "; ".join(diffs) + f". Use a new store path (e.g. --store {path.with_name(path.stem + '-2' + path.suffix)}) "
                    "or the problem the store was made for"
                )
        d = root["design"]
        nodes, dirs, mags = d["node"][:], d["direction"][:], d["magnitude_n"][:]
        cases = [LoadCase(i, int(nodes[i]), (float(dirs[i, 0]), float(dirs[i, 1]), float(dirs[i, 2])), float(mags[i]))
                 for i in range(nodes.shape[0])]
        s = root["stiffness"]
        pattern = (s["indices"][:].astype(np.int64), s["indptr"][:].astype(np.int64),
                   tuple(int(x) for x in s.attrs["shape"]))
        store = cls(path, attrs, stored_problem if problem is None else problem, cases, pattern)  # type: ignore[arg-type]
        if clean:
            with contextlib.suppress(StoreBusyError), store.lock():
                store._clean()
        return store

    @classmethod
    def open_or_create(cls, path: str | os.PathLike, problem: OrganProblem, cases: Sequence[LoadCase], *,
                       n_increments: int = 5, tangents: str = "final", meta: Mapping[str, Any] | None = None) -> SnapshotStore:
        """Opens the store at ``path`` if it exists (checking that it holds the same problem and
        design: :class:`StoreMismatchError` otherwise), else creates it. Rerunning the same
        training command therefore resumes it."""
        path = Path(path)
        if _read_attrs(path) is None and not path.exists():
            return cls.create(path, problem, cases, n_increments=n_increments, tangents=tangents, meta=meta)
        store = cls.open(path, problem)
        diffs = store._design_differences(list(cases), n_increments, tangents)
        if diffs:
            raise StoreMismatchError(
                f"the snapshot store {path} holds another training design; it differs in: " + "; ".join(diffs)
                + ". Rerun with the store's settings to resume it, or use a new store path for the new design"
            )
        return store

    def _design_differences(self, cases: list[LoadCase], n_increments: int, tangents: str) -> list[str]:
        out = []
        if len(cases) != len(self.cases):
            out.append(f"number of cases (store: {len(self.cases)}; given: {len(cases)})")
        else:
            differ = [c.index for c, s in zip(cases, self.cases) if c != s]
            if differ:
                out.append(f"load cases ({len(differ)} differ, first: case {differ[0]}; another seed, "
                           "magnitude range or cone angle?)")
        if int(n_increments) != self.n_increments:
            out.append(f"increments per case (store: {self.n_increments}; given: {n_increments})")
        if tangents != self.tangents:
            out.append(f"tangents (store: {self.tangents!r}; given: {tangents!r})")
        return out

    # -- status --------------------------------------------------------------------------------

    def _statuses(self) -> dict[int, dict[str, Any]]:
        """{case index: attributes} of every case entry present (any status)."""
        out = {}
        cases_dir = self.path / "cases"
        with os.scandir(cases_dir) as it:
            for entry in it:
                if entry.is_dir() and entry.name.isdigit():
                    a = _read_attrs(Path(entry.path))
                    if a is not None:
                        out[int(entry.name)] = a
        return out

    def completed(self) -> list[int]:
        """Indices of the cases whose data are completely written, sorted."""
        return sorted(i for i, a in self._statuses().items() if a.get("status") == "complete")

    def failed(self) -> dict[int, str]:
        """{index: reason} of the cases whose solve failed (e.g. Newton did not converge)."""
        return {i: str(a.get("reason", "")) for i, a in sorted(self._statuses().items()) if a.get("status") == "failed"}

    def pending(self) -> list[int]:
        """Indices of the cases neither complete nor failed, sorted."""
        done = {i for i, a in self._statuses().items() if a.get("status") in ("complete", "failed")}
        return [c.index for c in self.cases if c.index not in done]

    # -- writing -------------------------------------------------------------------------------

    def write_case(self, index: int, load_factors: NDArray[np.floating], displacements: NDArray[np.floating],
                   tangents: Mapping[int, Any] | None = None, stats: Mapping[str, Any] | None = None) -> None:
        """Stores case ``index`` atomically (a reader never sees half a case).

        Args:
            load_factors: ``(k,)`` load factor of each converged increment.
            displacements: ``(k, 3n)`` (or ``(k, n, 3)``) nodal displacements [m].
            tangents: {increment: tangent} with each tangent given as ``Model.assemble`` returns it
                (dict of CSC arrays ``data``, ``indices``, ``indptr``) or a scipy sparse matrix; it
                must have the model's sparsity pattern (that of :meth:`initial_stiffness`).
            stats: JSON-able solver statistics.

        If the case is already complete (a duplicate task), the new data are discarded.
        """
        case = self._case(index)
        n3 = 3 * self.problem.mesh.n_nodes
        lf = np.asarray(load_factors, dtype=np.float64).ravel()
        u = np.asarray(displacements, dtype=np.float64)
        u = u.reshape(u.shape[0], -1) if u.ndim == 3 else u
        if u.ndim != 2 or u.shape != (lf.size, n3) or lf.size == 0:
            raise ValueError(f"case {index}: displacements must have shape (k, {n3}) with k = len(load_factors) "
                             f"= {lf.size} >= 1, got {np.shape(displacements)}")
        if not (np.isfinite(u).all() and np.isfinite(lf).all()):
            raise ValueError(f"case {index}: displacements or load factors are not finite; not stored")
        arrays: dict[str, NDArray] = {"load_factors": lf, "displacements": u}
        if tangents:
            incs = sorted(int(k) % lf.size for k in tangents)
            data = np.stack([self._tangent_values(tangents[k] if k in tangents else tangents[k - lf.size], index)
                             for k in incs])
            arrays["tangent_increments"] = np.asarray(incs, dtype=np.int64)
            arrays["tangent_data"] = data
        attrs = {"index": int(index), "case": case.to_dict(), "stats": to_json_value(dict(stats or {})),
                 "checksums": {name: _checksum(a) for name, a in arrays.items()}}
        self._commit(self.path / "cases" / f"{index:06d}", arrays, attrs, "complete", overwrite_complete=False)

    def mark_failed(self, index: int, reason: str) -> None:
        """Records that case ``index`` failed, with ``reason``; it is excluded from the snapshots and
        not retried by :func:`viscera.rom.train.train` (unless ``retry_failed``). A complete case
        is left as it is."""
        case = self._case(index)
        self._commit(self.path / "cases" / f"{index:06d}", {}, {"index": int(index), "case": case.to_dict()},
                     "failed", overwrite_complete=False, reason=str(reason))

    def damaged(self) -> dict[int, str]:
        """{index: what is wrong} of the complete cases whose arrays no longer match the
        checksums written with them (every array is read). Cases of stores written before
        checksums existed cannot be checked and count as intact."""
        import zarr

        out: dict[int, str] = {}
        for i in self.completed():
            where = self.path / "cases" / f"{i:06d}"
            sums = dict((_read_attrs(where) or {}).get("checksums") or {})
            try:
                g = zarr.open_group(str(where), mode="r")
                bad = [name for name, want in sums.items() if name not in g or _checksum(g[name][:]) != want]
            except (OSError, ValueError, KeyError) as e:
                bad = [f"unreadable ({type(e).__name__})"]
            if bad:
                out[i] = f"{', '.join(bad)} do not match their checksums"
        return out

    def reset_damaged(self) -> list[int]:
        """Marks every damaged case (see :meth:`damaged`) as pending again, so that
        :func:`viscera.rom.train.train` solves it anew; returns their indices."""
        import zarr

        bad = sorted(self.damaged())
        for i in bad:
            zarr.open_group(str(self.path / "cases" / f"{i:06d}"), mode="r+").attrs.update({"status": "damaged"})
        return bad

    def _tangent_values(self, t: Any, index: int) -> NDArray[np.float64]:
        """The nonzero values of a tangent in the store's CSC pattern."""
        if isinstance(t, Mapping):
            data, indices, indptr = (np.asarray(t[k]) for k in ("data", "indices", "indptr"))
        else:
            m = sps.csc_matrix(t)
            data, indices, indptr = m.data, m.indices, m.indptr
        p_indices, p_indptr, _ = self._pattern
        if not (np.array_equal(indptr, p_indptr) and np.array_equal(indices, p_indices)):
            raise ValueError(f"case {index}: a tangent's sparsity pattern differs from the model's "
                             "(pass the arrays Model.assemble(u, tangent=True) returns)")
        return np.asarray(data, dtype=np.float64)

    def _case(self, index: int) -> LoadCase:
        if not 0 <= int(index) < len(self.cases):
            raise StoreError(f"case {index} is not in this store's design (cases 0..{len(self.cases) - 1})")
        return self.cases[int(index)]

    def _commit(self, final: Path, arrays: Mapping[str, NDArray], attrs: dict[str, Any], status: str, *,
                overwrite_complete: bool, reason: str | None = None) -> bool:
        """Writes ``arrays`` and ``attrs`` as the group ``final`` by build-move-mark (module
        docstring); returns False if a complete entry was kept instead."""
        import zarr

        if not overwrite_complete and _status(final) == "complete":
            return False
        build = self.path / "tmp" / f"{final.name}-{os.getpid()}-{uuid.uuid4().hex[:12]}"
        try:
            g = zarr.open_group(str(build), mode="w", attributes={**attrs, "status": "writing"})
            for name, a in arrays.items():
                a = np.ascontiguousarray(a)
                g.create_array(name, data=a, chunks=a.shape if a.size else "auto")
            _fsync_tree(build)
            _ensure_groups(self.path, final.parent)
            trash = None
            current = _status(final)
            if current is not None or final.exists():
                if current == "complete" and not overwrite_complete:
                    return False
                # Move the old entry aside (atomically) so that the new one can be moved in.
                trash = self.path / "tmp" / f"old-{final.name}-{uuid.uuid4().hex[:12]}"
                with contextlib.suppress(FileNotFoundError):
                    os.replace(final, trash)
            try:
                os.replace(build, final)
            except OSError:
                if _status(final) == "complete" and not overwrite_complete:
                    return False  # a concurrent duplicate won the race: keep its data
                raise
            _fsync_dir(final.parent)
            marker = {"status": status} if reason is None else {"status": status, "reason": reason}
            zarr.open_group(str(final), mode="r+").attrs.update(marker)  # the completion marker, last
            if trash is not None:
                shutil.rmtree(trash, ignore_errors=True)
            return True
        finally:
            if build.exists():
                shutil.rmtree(build, ignore_errors=True)

    # -- reading -------------------------------------------------------------------------------

    def case(self, index: int) -> CaseData:
        """The data of a completed case (:class:`StoreError` if it is not complete)."""
        import zarr

        case = self._case(index)
        where = self.path / "cases" / f"{index:06d}"
        a = _read_attrs(where)
        status = None if a is None else a.get("status")
        if status != "complete":
            why = f": {a.get('reason')}" if status == "failed" and a else ""
            raise StoreError(f"case {index} is not complete in {self.path} (status: {status or 'pending'}{why}); "
                             "run `viscera train` on this store to compute the pending cases")
        g = zarr.open_group(str(where), mode="r")
        has_t = "tangent_data" in g
        sums = dict(a.get("checksums") or {})  # type: ignore[union-attr]
        eager = {name: g[name][:] for name in ("load_factors", "displacements", "tangent_increments") if name in g}
        bad = [name for name, v in eager.items() if name in sums and _checksum(v) != sums[name]]
        if bad:
            raise StoreDamagedError(f"case {index} in {self.path} is damaged: {', '.join(bad)} no longer match "
                                    "the checksum written with them (a deleted or changed chunk reads back as "
                                    "zeros); run `viscera train` on this store to solve the case again")
        return CaseData(
            index=int(index),
            case=case,
            load_factors=eager["load_factors"],
            displacements=eager["displacements"],
            force=case.force_vector(self.problem.mesh.n_nodes),
            stats=dict(a.get("stats") or {}),  # type: ignore[union-attr]
            tangent_increments=eager["tangent_increments"] if has_t else np.zeros(0, dtype=np.int64),
            _tangent_data=g["tangent_data"] if has_t else None,
            _pattern=self._pattern,
        )

    def snapshot_matrix(self, cases: Sequence[int] | None = None) -> NDArray[np.float64]:
        """The snapshot matrix ``Q`` ``(3n, N)`` [m]: every converged increment of every completed
        case (or of ``cases``), in case order then increment order (see :meth:`snapshot_index`)."""
        idx = self.completed() if cases is None else list(cases)
        n3 = 3 * self.problem.mesh.n_nodes
        if not idx:
            return np.zeros((n3, 0))
        return np.ascontiguousarray(np.concatenate([self.case(i).displacements for i in idx], axis=0).T)

    def snapshot_index(self, cases: Sequence[int] | None = None) -> NDArray[np.float64]:
        """``(N, 3)`` rows (case index, increment, load factor) of the columns of
        :meth:`snapshot_matrix` with the same ``cases``."""
        idx = self.completed() if cases is None else list(cases)
        rows = []
        for i in idx:
            lf = self.case(i).load_factors
            rows.append(np.column_stack([np.full(lf.size, i), np.arange(lf.size), lf]))
        return np.concatenate(rows) if rows else np.zeros((0, 3))

    def initial_stiffness(self) -> sps.csc_matrix:
        """K at u = 0 [N/m], ``3n x 3n`` over all dofs (dof 3a + i), supports not applied
        (computed when the store was created)."""
        import zarr

        s = zarr.open_group(str(self.path / "stiffness"), mode="r")
        indices, indptr, shape = self._pattern
        return sps.csc_matrix((s["data"][:], indices, indptr), shape=shape)

    # -- generic groups ------------------------------------------------------------------------

    def has_group(self, name: str) -> bool:
        """Whether the group ``name`` is completely written."""
        return _status(self._group_path(name)) == "complete"

    def write_group(self, name: str, arrays: Mapping[str, NDArray], attrs: Mapping[str, Any] | None = None) -> None:
        """Writes (or replaces) the group ``name`` (``/``-separated, e.g. ``"creep/000123"``) with
        ``arrays`` (each one chunk) and JSON-able ``attrs``, atomically: readers see the old group,
        no group, or the new one, never a half-written one. Do not nest a group under another
        group's name."""
        self._commit(self._group_path(name), {k: np.asarray(v) for k, v in arrays.items()},
                     {"attrs": to_json_value(dict(attrs or {}))}, "complete", overwrite_complete=True)

    def read_group(self, name: str) -> tuple[dict[str, NDArray], dict[str, Any]]:
        """(arrays, attrs) of a complete group (:class:`StoreError` if absent or incomplete)."""
        import zarr

        where = self._group_path(name)
        a = _read_attrs(where)
        if a is None or a.get("status") != "complete":
            raise StoreError(f"the store {self.path} has no complete group {name!r}")
        g = zarr.open_group(str(where), mode="r")
        return {k: v[:] for k, v in g.arrays()}, dict(a.get("attrs") or {})

    def list_groups(self, prefix: str = "") -> list[str]:
        """Names of the complete groups starting with ``prefix``, sorted."""
        base = self.path / "groups"
        out = []
        for dirpath, dirnames, _ in os.walk(base):
            rel = Path(dirpath).relative_to(base).as_posix()
            if rel != "." and _status(Path(dirpath)) == "complete":
                if rel.startswith(prefix):
                    out.append(rel)
                dirnames[:] = []  # a complete group's subdirectories are its arrays
        return sorted(out)

    def _group_path(self, name: str) -> Path:
        parts = str(name).split("/")
        if not name or any(not _NAME.match(p) or p.startswith("__") for p in parts):
            raise ValueError(f"group name {name!r}: use '/'-separated parts of letters, digits, '_', '-', '.', "
                             "each starting with a letter or digit")
        return self.path.joinpath("groups", *parts)

    # -- maintenance ---------------------------------------------------------------------------

    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Holds the store's exclusive lock (an ``flock`` on its directory) for the block; raises
        :class:`StoreBusyError` at once if another process holds it. A training run holds it, so
        that a second run and the clean-up on :meth:`open` keep off its temporary files."""
        fd = os.open(self.path, os.O_RDONLY)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise StoreBusyError(
                    f"another training run is using the snapshot store {self.path}; wait for it to finish "
                    "(or stop it), or use another store path"
                ) from None
            yield
        finally:
            os.close(fd)  # closing the descriptor releases the lock

    def _clean(self) -> None:
        """Removes what killed writers left: temporary groups and entries still ``"writing"``.
        Call only while holding :meth:`lock`."""
        tmp = self.path / "tmp"
        with os.scandir(tmp) as it:
            for entry in it:
                if entry.name != "zarr.json" and not entry.name.startswith("zarr."):
                    shutil.rmtree(entry.path, ignore_errors=True) if entry.is_dir() else os.unlink(entry.path)
        for base in (self.path / "cases", self.path / "groups"):
            for dirpath, dirnames, filenames in os.walk(base):
                d = Path(dirpath)
                if d == base:
                    continue
                status = _status(d)
                if status == "writing" or (status is None and not any(True for _ in d.iterdir())):
                    shutil.rmtree(d, ignore_errors=True)
                    dirnames[:] = []
                elif status in ("complete", "failed"):
                    for f in filenames:  # a marker write killed half-way leaves its temporary file
                        if f.endswith(".partial"):
                            with contextlib.suppress(FileNotFoundError):
                                os.unlink(d / f)
                    dirnames[:] = []


# ----------------------------------------------------------------------------------------------
# helpers


def _check_design(problem: OrganProblem, cases: list[LoadCase], n_increments: int, tangents: str) -> None:
    if tangents not in TANGENTS:
        raise vc.ParameterError(f"tangents = {tangents!r}; use one of {', '.join(TANGENTS)}")
    if int(n_increments) != n_increments or n_increments < 1:
        raise vc.ParameterError(f"n_increments = {n_increments} must be a positive integer")
    if not cases:
        raise vc.ParameterError("a snapshot store needs at least one load case")
    if [c.index for c in cases] != list(range(len(cases))):
        raise vc.ParameterError("load cases must be numbered 0, 1, ..., N-1 in order (as design_cases makes them)")
    nodes = np.array([c.node for c in cases])
    if nodes.min() < 0 or nodes.max() >= problem.mesh.n_nodes:
        raise vc.BoundaryConditionError(f"a load case's node is outside the mesh (0..{problem.mesh.n_nodes - 1})")
    on_fixed = np.intersect1d(nodes, problem.fixed)
    if on_fixed.size:
        raise vc.BoundaryConditionError(f"load cases act on fixed nodes {on_fixed[:5].tolist()}: a force there "
                                        "does nothing; design the cases over problem.surface_nodes()")


def _write_new_store(build: Path, problem: OrganProblem, cases: list[LoadCase], n_increments: int,
                     tangents: str, meta: dict[str, Any]) -> None:
    import zarr

    n = problem.mesh.n_nodes
    k0 = problem.model().assemble(np.zeros((n, 3)), tangent=True)
    root = zarr.open_group(str(build), mode="w", attributes={
        "format": FORMAT,
        "version": VERSION,
        "uuid": uuid.uuid4().hex,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "viscera_version": vc.__version__,
        "fingerprint": problem.fingerprint(),
        "n_cases": len(cases),
        "n_increments": int(n_increments),
        "tangents": tangents,
        "meta": to_json_value(meta),
    })
    p = root.create_group("problem", attributes={"material": problem.material.to_dict(), "element": problem.element,
                                                 "mesh_info": to_json_value_or_empty(problem.mesh.info)})
    for name, a in (("points", problem.mesh.points), ("tets", problem.mesh.tets), ("fixed", problem.fixed)):
        p.create_array(name, data=np.ascontiguousarray(a), chunks=a.shape)
    d = root.create_group("design")
    for name, a in (("node", np.array([c.node for c in cases], dtype=np.int64)),
                    ("direction", np.array([c.direction for c in cases], dtype=np.float64)),
                    ("magnitude_n", np.array([c.magnitude_n for c in cases], dtype=np.float64))):
        d.create_array(name, data=a, chunks=a.shape)
    s = root.create_group("stiffness", attributes={"shape": [int(x) for x in k0["shape"]], "at": "u = 0"})
    for name in ("data", "indices", "indptr"):
        a = np.ascontiguousarray(k0[name])
        s.create_array(name, data=a, chunks=a.shape)
    for name in ("cases", "groups", "tmp"):
        root.create_group(name)


def _read_problem(root: Any) -> OrganProblem:
    from viscera.materials import from_dict as material_from_dict
    from viscera.meshing.data import MeshData

    p = root["problem"]
    mesh = MeshData(p["points"][:], p["tets"][:], dict(p.attrs.get("mesh_info") or {}))
    return OrganProblem(mesh, material_from_dict(dict(p.attrs["material"]), "<snapshot store>"), p["fixed"][:],
                        str(p.attrs["element"]))


def _read_attrs(group_dir: Path) -> dict[str, Any] | None:
    """The attributes in a Zarr v3 group's ``zarr.json``, or None if there is no readable group
    (read directly: status checks over many cases must be cheap)."""
    try:
        with open(group_dir / "zarr.json", "rb") as f:
            meta = json.load(f)
    except (FileNotFoundError, NotADirectoryError, json.JSONDecodeError):
        return None
    if meta.get("node_type") != "group":
        return None
    return dict(meta.get("attributes") or {})


def _array_shape(array_dir: Path) -> tuple[int, ...]:
    """The shape in a Zarr v3 array's ``zarr.json`` (no data read)."""
    with open(array_dir / "zarr.json", "rb") as f:
        return tuple(int(x) for x in json.load(f)["shape"])


def _checksum(a: NDArray) -> str:
    """sha256 of an array's dtype, shape and bytes (C order), as hex."""
    import hashlib

    a = np.ascontiguousarray(a)
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    return h.hexdigest()


def _status(group_dir: Path) -> str | None:
    a = _read_attrs(group_dir)
    return None if a is None else a.get("status")


def _ensure_groups(root: Path, target: Path) -> None:
    """Creates the (empty) Zarr groups from ``root`` down to ``target`` that do not exist."""
    import zarr

    rel = target.relative_to(root).parts
    for i in range(1, len(rel) + 1):
        d = root.joinpath(*rel[:i])
        if _read_attrs(d) is None:
            zarr.open_group(str(d), mode="a")


def _fsync_tree(d: Path) -> None:
    """Flushes every file and directory under ``d`` to disk, so that the rename that publishes
    ``d`` never exposes data still in flight after a power loss (a killed process is safe anyway)."""
    for dirpath, _, filenames in os.walk(d):
        for f in filenames:
            fd = os.open(os.path.join(dirpath, f), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        _fsync_dir(Path(dirpath))


def _fsync_dir(d: Path) -> None:
    fd = os.open(d, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _remove_dead_builds(path: Path) -> None:
    """Removes hidden half-built stores next to ``path`` whose creating process is gone."""
    for entry in path.parent.glob(f".{path.name}.creating-*"):
        try:
            pid = int(entry.name.rsplit("creating-", 1)[1].split("-")[0])
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(entry, ignore_errors=True)
        except (ValueError, PermissionError):
            continue


# ----------------------------------------------------------------------------------------------
# summary for `viscera info`


def describe(path: str | os.PathLike) -> str:
    """A few lines on the store at ``path``: problem, design, solve settings and status (counts of
    complete, failed and pending cases, snapshots, other groups). Reads only; changes nothing."""
    store = SnapshotStore.open(path, clean=False)
    a, fp, pr = store.attrs, store.attrs["fingerprint"], store.problem
    statuses = store._statuses()
    done = sorted(i for i, s in statuses.items() if s.get("status") == "complete")
    failed = {i: s.get("reason", "") for i, s in sorted(statuses.items()) if s.get("status") == "failed"}
    damaged = store.damaged()
    done = [i for i in done if i not in damaged]
    n_snap = sum(_array_shape(store.path / "cases" / f"{i:06d}" / "load_factors")[0] for i in done)
    mags = np.array([c.magnitude_n for c in store.cases])
    lines = [
        f"snapshot store {store.path} (format {a['version']}, written by viscera {a.get('viscera_version')}, "
        f"created {a.get('created')})",
        f"problem: {fp['n_nodes']} nodes, {fp['n_tets']} tets, element {fp['element']}, material "
        f"{fp.get('material_name')!r} ({pr.material.law}), {fp['n_fixed']} fixed nodes, mesh sha256 {fp['mesh_sha256'][:16]}",
        f"design: {len(store.cases)} cases on {len({c.node for c in store.cases})} nodes, force "
        f"{mags.min():.4g}..{mags.max():.4g} N" + "".join(f", {k} {v}" for k, v in sorted(store.meta.items())
                                                              if not isinstance(v, (dict, list))),
        f"solve: {store.n_increments} load increments per case (plus cut-backs), tangents: {store.tangents}",
        f"status: {len(done)} complete ({n_snap} snapshots), {len(failed)} failed, "
        f"{len(store.cases) - len(done) - len(failed) - len(damaged)} pending"
        + (f", {len(damaged)} damaged (re-solved by `viscera train`)" if damaged else ""),
    ]
    for i, reason in list(damaged.items())[:5]:
        lines.append(f"  damaged case {i}: {reason}")
    for i, reason in list(failed.items())[:5]:
        lines.append(f"  failed case {i}: {reason}")
    if len(failed) > 5:
        lines.append(f"  ... and {len(failed) - 5} more failed cases")
    groups = store.list_groups()
    if groups:
        tops: dict[str, int] = {}
        for g in groups:
            tops[g.split("/")[0]] = tops.get(g.split("/")[0], 0) + 1
        lines.append("groups: " + ", ".join(f"{k} ({v})" for k, v in sorted(tops.items())))
    return "\n".join(lines)
