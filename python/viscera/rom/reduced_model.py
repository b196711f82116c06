"""The reduced model: everything the online loop needs, in one versioned file.

A :class:`ReducedModel` holds the Karhunen-Loeve basis ``B`` (``3n x r``), the reduced stiffness
``K_r = B^T K B``, the creep table, the load-level table, the organ's reference mesh and surface,
its material and the provenance of every number. Online, one force costs an ``r x r`` solve:

.. math::

    K_r \\xi = B^T f, \\qquad u(t) = \\rho(t - t_0)\\, B \\xi

(``rho`` the creep ratio of the nearest recorded node, :mod:`viscera.rom.creep`; optionally
``xi`` corrected for the load level, :mod:`viscera.rom.levels`).

File format (``.vrom``): a NumPy ``.npz`` archive (no pickles) with the arrays under their names
(``basis``, ``k_r``, ..., ``creep/ratio``, ``levels/factors``) and one ``meta`` entry holding UTF-8
JSON: ``format = "viscera-rom"``, ``version``, the stiffness name, material, provenance (mesh
sha256, problem fingerprint, store, cases, errors table, viscera version). It is written to a
temporary file and renamed, so a crash leaves the old file or the new one. Loading checks the
format and version, the mesh stored in the file against its recorded hash, and, when a mesh or
problem is given, that the model belongs to it.
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg as sla
from numpy.typing import NDArray

import viscera as vc
from viscera.exceptions import ParameterError, ReducedModelFileError, ReducedModelMismatchError
from viscera.jsonvalue import to_json_value
from viscera.meshing.data import MeshData
from viscera.rom.creep import CreepTable
from viscera.rom.levels import LoadLevels

__all__ = ["FORMAT", "VERSION", "ReducedModel", "ReducedModelMismatchError", "ReducedModelFileError", "describe",
           "read_header", "error_calibration_of", "DEFAULT_CACHE_DIR", "prime_columns_cache", "PUSHES_ENCODING"]

FORMAT = "viscera-rom"
#: Newest version (written for a compact patched model). History: 2 adds ``meta["operator"]``: ``"linear"`` (the paper
#: way, ``K_r`` and the creep table) or ``"hyper"`` (the ECSW hyper-reduced nonlinear viscoelastic
#: operator, arrays ``hyper/elements``, ``hyper/element_weights``, ``hyper/nodes``,
#: ``hyper/node_weights``). 3 adds ``"patched"`` (node-patch local bases, :mod:`viscera.rom.patched`):
#: every patch's basis side by side in ``basis`` (columns ``patched/mode_offsets``), an empty
#: ``k_r``, and the arrays ``patched/centres``, ``patched/neighbour_offsets`` / ``_ids``,
#: ``patched/element_offsets``, ``patched/elements``, ``patched/element_weights``,
#: ``patched/node_offsets``, ``patched/nodes``, ``patched/node_weights``. 4 stores a patched model
#: compactly: no ``basis``, but the arrays of :class:`viscera.rom.patched.PatchColumns` under
#: ``patched/columns/`` (each used node's columns once, on the free dofs, and each patch's nodes),
#: from which loading forms every basis (:func:`viscera.rom.patched.patch_bases`, the build's own
#: call). Only patched models are written as version 3 or 4, so readers of versions 1-2 still read
#: every other file and refuse a patched one by its version; a patched model without its columns
#: (loaded from a version 3 file) is written as version 3 again. 5 stores a patched model without
#: its columns' values: the same ``patched/columns/`` arrays except ``responses`` and
#: ``derivatives``, plus ``patched/columns/fingerprint`` (per column its norm and inner products
#: with fixed pseudo-random vectors, :func:`viscera.rom.patched.column_fingerprint`) and
#: ``meta["patched"]["columns_recipe"]`` (what they are computed with); loading solves the columns
#: again for the problem the file records (:func:`viscera.rom.patched.recompute_columns`, the build's
#: own function), checks them against the fingerprint and caches them. 6 is version 5 for a patched
#: model whose columns include full-model push states (``PatchColumns.pushes``, 700 nonlinear
#: solves at level -1: not recomputed at load): the same arrays plus ``patched/columns/pushes``,
#: those columns stored as float32 (:data:`PUSHES_ENCODING`; relative change of every column at most
#: 6e-8, docs/reduction.md "The `.vrom` file"); the fingerprint covers the recomputed columns only.
VERSION = 6
#: Version of a patched model whose columns are all recomputed at load (no push columns).
VERSION_COLUMNS_RECOMPUTED = 5
#: Versions whose static columns are recomputed at load (checked by their fingerprint).
RECOMPUTED_VERSIONS = (VERSION_COLUMNS_RECOMPUTED, VERSION)
#: How a version 6 file stores its push columns: float32 values (half of float64, within 6e-8 of
#: each column; zlib and a global POD measured no smaller at the accuracy kept, docs/reduction.md).
PUSHES_ENCODING = "float32"
#: Version of a patched model that stores its columns (compact; :class:`viscera.rom.patched.PatchColumns`).
VERSION_PATCHED_COLUMNS = 4
#: Version of a patched model that keeps its bases whole (no columns: read from a version 3 file).
VERSION_PATCHED_BASES = 3
#: Version of the files of the linear and hyper operators.
VERSION_SINGLE = 2
#: Versions read: version 1 files are paper-way (linear) models.
READABLE_VERSIONS = (1, 2, 3, 4, 5, 6)
#: Versions of patched models.
PATCHED_VERSIONS = (VERSION_PATCHED_BASES, VERSION_PATCHED_COLUMNS, VERSION_COLUMNS_RECOMPUTED, VERSION)
#: Where reduced models are built and cached, and a version 5 file's recomputed columns kept
#: (relative to the working directory; `viscera demo --cache-dir` and the builds take another).
DEFAULT_CACHE_DIR = Path("results/cache")
#: The reduced operators a file may hold.
OPERATORS = ("linear", "hyper", "patched")
#: Arrays of a patched model (under ``patched/``).
PATCHED_ARRAYS = ("centres", "centre_nodes", "mode_offsets", "neighbour_offsets", "neighbour_ids", "element_offsets",
                  "elements", "element_weights", "node_offsets", "nodes", "node_weights")
#: Prefix of the :class:`viscera.rom.patched.PatchColumns` arrays of a version 4 or 5 file.
COLUMNS_PREFIX = "patched/columns/"
#: The :class:`viscera.rom.patched.PatchColumns` arrays a version 5 file stores (not the columns).
SKELETON_ARRAYS = ("nodes", "free_dofs", "centre_nodes", "patch_offsets", "patch_nodes")


@dataclass(eq=False)
class ReducedModel:
    """A reduced organ model (see the module docstring).

    Attributes:
        basis: ``(3n, r)`` orthonormal modes over all dofs (dof ``3a + i``), zero rows at fixed dofs.
        k_r: ``(r, r)`` reduced stiffness ``B^T K B`` [N/m], symmetric positive definite.
        stiffness_name: which ``K`` was projected (``"initial"`` or a training tangent).
        eigenvalues: Karhunen-Loeve eigenvalues of all non-null modes [m^2] (Figure 3).
        points: ``(n, 3)`` reference node coordinates [m]; ``tets``: ``(m, 4)`` connectivity.
        surface_triangles: ``(k, 3)`` outward boundary triangles (rendering, picking).
        surface_nodes: ``(s,)`` free boundary nodes (where a tool may push), sorted.
        fixed: ``(f,)`` nodes fixed in all directions.
        creep: creep table, or ``None`` for a purely elastic model.
        levels: load-level table, or ``None``.
        material: the material document (``MaterialSpec.to_dict()``).
        provenance: mesh sha256, problem fingerprint, store, cases, errors table, versions.
        operator: ``"linear"`` (paper way) or ``"hyper"`` (ECSW nonlinear; ``k_r`` is then its
            tangent at rest).
        patched: for ``"patched"``: the arrays of :data:`PATCHED_ARRAYS` (per-patch sampled
            entities concatenated, split by their offsets), ``spacing_m``, ``hysteresis``,
            ``element`` and the build's ``parameters`` / ``patches`` / timings
            (:func:`viscera.rom.patched.build_patched`).
        hyper: for ``"hyper"``: ``elements``, ``element_weights``, ``nodes``, ``node_weights``
            arrays and the ``element`` name (``"tet4"``/``"tet4anp"``); optionally the training
            design's coverage for the online error indicator: ``coverage_points`` ``(k, 3)`` [m]
            (the trained probe positions) and ``coverage`` ``{"radius_m", "max_depth_m",
            "max_force_n"}`` and optionally ``"base_error"`` (:meth:`runtime` hands them to
            ``ReducedRuntime.with_coverage``); optionally ``error_check``, the online error
            check's threshold calibrated on the selection cases
            (:func:`viscera.rom.error_calibration.calibrate_error_check`).
        columns_recomputed: a patched model with its columns is saved with only their
            fingerprint, the columns solved again at load (version 5; default for a model read
            from a version 5 file), else with the columns (version 4).
    """

    basis: NDArray[np.float64]
    k_r: NDArray[np.float64]
    stiffness_name: str
    eigenvalues: NDArray[np.float64]
    points: NDArray[np.float64]
    tets: NDArray[np.int64]
    surface_triangles: NDArray[np.int64]
    surface_nodes: NDArray[np.int64]
    fixed: NDArray[np.int64]
    creep: CreepTable | None = None
    levels: LoadLevels | None = None
    material: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    operator: str = "linear"
    hyper: dict[str, Any] | None = None
    patched: dict[str, Any] | None = None
    columns_recomputed: bool = False
    _cho: Any = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.basis = np.ascontiguousarray(self.basis, dtype=np.float64)
        self.k_r = np.ascontiguousarray(self.k_r, dtype=np.float64)
        self.points = np.ascontiguousarray(self.points, dtype=np.float64)
        for name in ("tets", "surface_triangles", "surface_nodes", "fixed"):
            setattr(self, name, np.ascontiguousarray(getattr(self, name), dtype=np.int64))
        if self.operator not in OPERATORS:
            raise ValueError(f"operator {self.operator!r} is not one of {OPERATORS}")
        if self.operator == "hyper" and not self.hyper:
            raise ValueError("a hyper-reduced model needs its sampled entities (hyper=...)")
        n, r = self.points.shape[0], self.basis.shape[1]
        if self.basis.shape[0] != 3 * n:
            raise ValueError(f"the basis has {self.basis.shape[0]} rows but the mesh has {n} nodes ({3 * n} dofs)")
        if self.operator == "patched":
            p = self.patched or {}
            lacking = [k for k in PATCHED_ARRAYS if k not in p]
            if lacking:
                raise ValueError(f"a patched model needs patched={{...}} with {', '.join(lacking)}")
            off = np.asarray(p["mode_offsets"])
            if off[0] != 0 or off[-1] != r or np.any(np.diff(off) <= 0) or off.size != len(p["centres"]) + 1:
                raise ValueError(f"patched mode_offsets {off.tolist()} do not split the {r} basis columns into "
                                 f"{len(p['centres'])} patches")
            return
        if self.k_r.shape != (r, r):
            raise ValueError(f"k_r has shape {self.k_r.shape} but the basis has {r} modes")
        try:
            self._cho = sla.cho_factor(self.k_r)
        except np.linalg.LinAlgError:
            raise ValueError(f"the reduced stiffness ({self.stiffness_name}) is not positive definite: the "
                             "chosen K or basis is wrong (are the fixed dofs zero in the basis?)") from None

    # -- construction -------------------------------------------------------------------------

    @classmethod
    def create(cls, problem, basis: NDArray, k_r: NDArray, *, stiffness_name: str, eigenvalues: NDArray,
               creep: CreepTable | None = None, levels: LoadLevels | None = None,
               provenance: dict[str, Any] | None = None) -> ReducedModel:
        """A reduced model of the ``OrganProblem`` ``problem``: takes the mesh, surface, supports
        and material from it, zeroes the basis rows at the fixed dofs, and records the problem's
        fingerprint in the provenance."""
        B = np.array(basis, dtype=np.float64)
        fixed = np.asarray(problem.fixed, dtype=np.int64)
        dof = (3 * fixed[:, None] + np.arange(3)).ravel()
        B[dof] = 0.0
        fp = problem.fingerprint()
        prov = {"mesh_sha256": fp["mesh_sha256"], "fingerprint": fp, "viscera_version": vc.__version__,
                **(provenance or {})}
        return cls(basis=B, k_r=k_r, stiffness_name=stiffness_name, eigenvalues=np.asarray(eigenvalues, dtype=np.float64),
                   points=problem.mesh.points, tets=problem.mesh.tets, surface_triangles=problem.boundary_faces(),
                   surface_nodes=problem.surface_nodes(), fixed=fixed, creep=creep, levels=levels,
                   material=problem.material.to_dict(), provenance=prov)

    @classmethod
    def from_reduction(cls, problem, reduction, *, provenance: dict[str, Any] | None = None,
                       coverage: dict[str, Any] | None = None) -> ReducedModel:
        """A reduced model of ``problem`` from a :class:`viscera.rom.reductor.Reduction`: the
        hyper-reduced operator (``reduction.operator == "hyper"``) with its sampled entities and
        weights, or the paper way's ``K_r`` (``"linear"``, no creep table: add one with
        :meth:`create`). ``coverage`` (``{"points", "radius_m", "max_depth_m", "max_force_n"}``,
        SI) is the training design's reach, kept for the online error indicator; the reduction's
        diagnostics go into ``provenance["reduction"]``."""
        prov = dict(provenance or {})
        prov.setdefault("reduction", to_json_value(reduction.diagnostics))
        name = "initial" if reduction.operator == "linear" else "hyper tangent at rest"
        model = cls.create(problem, reduction.basis, reduction.k_r, stiffness_name=name,
                           eigenvalues=reduction.eigenvalues, provenance=prov)
        if reduction.operator == "hyper":
            hyper: dict[str, Any] = {"elements": reduction.elements, "element_weights": reduction.element_weights,
                                     "nodes": reduction.nodes, "node_weights": reduction.node_weights,
                                     "element": problem.element}
            if coverage is not None:
                hyper["coverage_points"] = np.asarray(coverage["points"], dtype=np.float64).reshape(-1, 3)
                hyper["coverage"] = {k: float(coverage[k]) for k in ("radius_m", "max_depth_m", "max_force_n")}
                if coverage.get("base_error") is not None:
                    hyper["coverage"]["base_error"] = float(coverage["base_error"])
            model.operator, model.hyper = "hyper", hyper
        return model

    @classmethod
    def patched_from(cls, problem, bases: NDArray, patched: dict[str, Any], *,
                     provenance: dict[str, Any] | None = None) -> ReducedModel:
        """A patched model of ``problem`` (:func:`viscera.rom.patched.build_patched`): ``bases``
        ``(3n, sum r_p)`` every patch's orthonormal basis side by side, ``patched`` the table."""
        fp = problem.fingerprint()
        prov = {"mesh_sha256": fp["mesh_sha256"], "fingerprint": fp, "viscera_version": vc.__version__,
                **(provenance or {})}
        return cls(basis=np.asarray(bases, dtype=np.float64), k_r=np.zeros((0, 0)), stiffness_name="per patch",
                   eigenvalues=np.empty(0), points=problem.mesh.points, tets=problem.mesh.tets,
                   surface_triangles=problem.boundary_faces(), surface_nodes=problem.surface_nodes(),
                   fixed=np.asarray(problem.fixed, dtype=np.int64), material=problem.material.to_dict(),
                   provenance=prov, operator="patched", patched=dict(patched))

    @property
    def n_patches(self) -> int:
        """Number of patches (1 for the single-basis operators)."""
        return len(self.patched["centres"]) if self.operator == "patched" and self.patched else 1

    def patch_basis(self, p: int) -> NDArray[np.float64]:
        """The basis ``(3n, r_p)`` of patch ``p`` of a patched model."""
        off = np.asarray(self.patched["mode_offsets"]) if self.patched else np.array([0, self.n_modes])
        return self.basis[:, int(off[p]):int(off[p + 1])]

    @property
    def error_calibration(self) -> dict[str, Any] | None:
        """The online error check's calibration on the selection cases this file records
        (:func:`viscera.rom.error_calibration.calibrate_error_check`: ``threshold``, its rule and
        counts), or ``None``: ``hyper["error_check"]``, or ``patched["error_check"]`` for a patched
        model; the paper-way model carries none."""
        return error_calibration_of(self.operator, self.hyper, self.patched)

    def record_error_calibration(self, calibration: dict[str, Any]) -> None:
        """Records ``calibration`` (:func:`viscera.rom.error_calibration.calibrate_error_check`)
        as the model's :attr:`error_calibration`; a hyper-reduced model's coverage indicator also
        takes its ``base_error`` (the measured selection error) as e_0. Raises ``ValueError`` for
        the paper-way model, which has no error check."""
        if self.operator not in ("hyper", "patched"):
            raise ValueError(f"a {self.operator!r} model carries no error check to calibrate")
        table = self.patched if self.operator == "patched" else self.hyper
        table["error_check"] = calibration
        coverage = table.get("coverage") if self.operator == "hyper" else None
        if coverage and calibration.get("base_error") is not None:
            coverage["base_error"] = calibration["base_error"]

    @property
    def n_nodes(self) -> int:
        """Number of mesh nodes ``n``."""
        return int(self.points.shape[0])

    @property
    def n_modes(self) -> int:
        """Number of modes ``r``."""
        return int(self.basis.shape[1])

    def mesh(self) -> MeshData:
        """The reference mesh as :class:`MeshData`."""
        return MeshData(self.points, self.tets)

    # -- online solve ---------------------------------------------------------------------------

    def coordinates(self, forces: NDArray) -> NDArray[np.float64]:
        """Reduced coordinates ``xi = K_r^{-1} B^T f`` (``(r,)``) of nodal forces ``(n, 3)`` or
        ``(3n,)`` [N]; forces on fixed nodes are carried by the supports and drop out."""
        f = self._forces(forces)
        return sla.cho_solve(self._cho, self.basis.T @ f)

    def _forces(self, forces: NDArray) -> NDArray[np.float64]:
        f = np.asarray(forces, dtype=np.float64)
        if f.shape not in ((self.n_nodes, 3), (3 * self.n_nodes,)):
            raise ValueError(f"forces must have shape ({self.n_nodes}, 3) or ({3 * self.n_nodes},) for this "
                             f"{self.n_nodes}-node model, got {f.shape}")
        return f.ravel()

    def solve(self, forces: NDArray, *, t: float | None = None, t0: float = 0.0,
              interpolate_levels: bool = False) -> NDArray[np.float64]:
        """The displacement ``(n, 3)`` [m] under nodal forces ``(n, 3)`` or ``(3n,)`` [N].

        ``u = B xi`` with ``K_r xi = B^T f``: the elastic (instantaneous) response. The loaded node
        is the one with the largest force, and the magnitude is that of the resultant.

        Args:
            t: if given, the time [s] at which the displacement is wanted for forces applied as a
                step at ``t0``: ``u`` is scaled by the creep ratio ``rho(t - t0)`` of the recorded
                node nearest the loaded node (zero before ``t0``; held after the recorded 20 s).
            t0: the time the forces were applied [s].
            interpolate_levels: correct ``xi`` for the force magnitude with the load-level table
                instead of scaling linearly (Figure 7).
        """
        f = self._forces(forces)
        xi = sla.cho_solve(self._cho, self.basis.T @ f)
        if interpolate_levels or t is not None:
            fn = f.reshape(-1, 3)
            node = int(np.argmax(np.linalg.norm(fn, axis=1)))
            if interpolate_levels:
                if self.levels is None:
                    raise ValueError("this reduced model has no load-level table; rebuild it with levels_n or "
                                     "call solve(..., interpolate_levels=False)")
                magnitude = float(np.linalg.norm(fn.sum(axis=0)))
                if magnitude > 0:
                    xi = self.levels.scale(node, magnitude, xi / magnitude, self.points)
            if t is not None:
                if self.creep is None:
                    raise ValueError("this reduced model has no creep table (built without viscoelasticity); "
                                     "call solve(...) without t, or rebuild it with creep nodes")
                xi = xi * self.creep.ratio_at(node, float(t) - float(t0), self.points)
        return (self.basis @ xi).reshape(-1, 3)

    def solve_nodal(self, node: int, force: NDArray, **kw: Any) -> NDArray[np.float64]:
        """:meth:`solve` for a single force ``(3,)`` [N] on ``node``."""
        if not 0 <= int(node) < self.n_nodes:
            raise ValueError(f"node {node} is outside this {self.n_nodes}-node mesh")
        f = np.zeros((self.n_nodes, 3))
        f[int(node)] = np.asarray(force, dtype=np.float64).reshape(3)
        return self.solve(f, **kw)

    def surface_displacement(self, xi: NDArray) -> NDArray[np.float64]:
        """Displacements ``(s, 3)`` [m] of :attr:`surface_nodes` for reduced coordinates ``xi``."""
        rows = (3 * self.surface_nodes[:, None] + np.arange(3)).ravel()
        return (self.basis[rows] @ np.asarray(xi, dtype=np.float64)).reshape(-1, 3)

    def runtime_nodes(self) -> NDArray[np.int64]:
        """Every node of the surface triangles, free and fixed, sorted: the surface rows of the
        native runtime (:meth:`runtime`) and of its loop's ``snapshot()``.

        The runtime needs every triangle corner among its surface nodes; the fixed ones have zero
        basis rows, so they never move (a probe pressed on them meets the rigid support).
        """
        return np.unique(np.asarray(self.surface_triangles, dtype=np.int64))

    def runtime(self, progress: bool = False):
        """The native real-time loop, ``viscera._core.ReducedRuntime``, built from this model on
        :meth:`runtime_nodes`; ``progress``: a bar with time left on stderr while a patched
        model's patch operators are built (about a minute for the shipped level -1 model).

        The per-surface-node creep terms ``(s, K, 2)`` come from the nearest recorded creep node
        (all zero, i.e. no creep, without a creep table).
        """
        try:
            from viscera._core import ReducedRuntime
        except ImportError:
            raise RuntimeError("this build of viscera._core has no ReducedRuntime (the native real-time loop); "
                               "rebuild the extension from a source tree that has it, or use "
                               "ReducedModel.solve from Python") from None
        nodes = self.runtime_nodes()
        if self.operator == "hyper":
            return self._hyper_runtime(nodes)
        if self.operator == "patched":
            return self._patched_runtime(nodes, progress=progress)
        if self.creep is not None:
            terms = self.creep.terms_for(nodes, self.points)
        else:
            terms = np.zeros((nodes.size, 1, 2))
            terms[:, :, 1] = 1.0  # a = 0: no creep; theta only has to be positive
        return ReducedRuntime(self.basis, self.k_r, self.points, nodes, self.surface_triangles,
                              np.ascontiguousarray(terms, dtype=np.float64), self.fixed)

    def full_model(self) -> vc.Model:
        """The full model this reduced model was built from (mesh, material, supports, element),
        rebuilt from the file: the hyper-reduced operator evaluates its element kernels."""
        from viscera.materials import from_dict

        spec = from_dict(self.material, source="reduced model")
        element = (self.hyper or self.patched or {}).get("element")
        return vc.Model(self.mesh().to_core(),
                        spec.material(), element=element, prony=spec.prony(), density=spec.density_kg_m3,
                        fixed=self.fixed.tolist())

    def _hyper_runtime(self, nodes: NDArray[np.int64]):
        from viscera._core import ReducedRuntime

        h = self.hyper or {}
        rt = ReducedRuntime.hyper(self.full_model(), self.basis, nodes, self.surface_triangles, self.fixed,
                                  np.asarray(h["elements"], np.int64), np.asarray(h["element_weights"], np.float64),
                                  np.asarray(h["nodes"], np.int64), np.asarray(h["node_weights"], np.float64))
        cov = h.get("coverage")
        if cov and "coverage_points" in h:  # the error indicator's distance to the training design
            # base_error: the model's median field error on its selection cases, where the build
            # measured it (error_calibration); older files take the runtime's default
            extra = {} if cov.get("base_error") is None else {"base_error": float(cov["base_error"])}
            rt = rt.with_coverage(np.ascontiguousarray(h["coverage_points"], dtype=np.float64), float(cov["radius_m"]),
                                  float(cov["max_depth_m"]), float(cov["max_force_n"]), **extra)
        return rt

    def _patch_runtime(self, model: vc.Model, nodes: NDArray[np.int64], k: int):
        """Patch ``k``'s hyper-reduced ``ReducedRuntime`` (its basis and its ECSW entities)."""
        from viscera._core import ReducedRuntime

        p = self.patched or {}
        eo, no = (np.asarray(p[key], np.int64) for key in ("element_offsets", "node_offsets"))
        return ReducedRuntime.hyper(model, np.ascontiguousarray(self.patch_basis(k)), nodes, self.surface_triangles,
                                    self.fixed, np.asarray(p["elements"][eo[k]:eo[k + 1]], np.int64),
                                    np.asarray(p["element_weights"][eo[k]:eo[k + 1]], np.float64),
                                    np.asarray(p["nodes"][no[k]:no[k + 1]], np.int64),
                                    np.asarray(p["node_weights"][no[k]:no[k + 1]], np.float64))

    def _patched_runtime(self, nodes: NDArray[np.int64], only: int | None = None, progress: bool = False):
        from viscera._core import PatchedRuntime
        from viscera.progress import progress as bar_of

        p = self.patched or {}
        model = self.full_model()
        ks = range(self.n_patches) if only is None else [only]
        patches = []
        with bar_of(len(ks), "patched: real-time patch operators", "patch", enabled=progress) as bar:
            for k in ks:
                patches.append(self._patch_runtime(model, nodes, k))
                bar.update(1)
        if only is not None:
            return PatchedRuntime(patches, np.asarray(p["centres"], np.float64)[[only]], float(p["spacing_m"]), [[]],
                                  float(p.get("hysteresis", 0.25)))
        bo = np.asarray(p["neighbour_offsets"], np.int64)
        ids = np.asarray(p["neighbour_ids"], np.int64)
        neighbours = [ids[bo[k]:bo[k + 1]].tolist() for k in range(self.n_patches)]
        return PatchedRuntime(patches, np.asarray(p["centres"], np.float64), float(p["spacing_m"]), neighbours,
                              float(p.get("hysteresis", 0.25)))

    def single_patch_runtime(self, k: int):
        """A one-patch ``PatchedRuntime`` of patch ``k`` alone (no switch ever): the reference a
        switch to ``k`` should land on (``benchmarks/rom_patched_slide.py``). Errors
        (``ParameterError``): not a patched model, or ``k`` out of range."""
        if self.operator != "patched":
            raise ParameterError(f"single_patch_runtime needs a patched model, this one is {self.operator!r}: "
                                 "load a .vrom built by build_patched")
        if not 0 <= k < self.n_patches:
            raise ParameterError(f"patch {k} out of range: the model has {self.n_patches} patches (0..{self.n_patches - 1})")
        return self._patched_runtime(self.runtime_nodes(), only=k)

    # -- file -----------------------------------------------------------------------------------

    def file_version(self, recompute_columns: bool | None = None) -> int:
        """The ``.vrom`` version :meth:`save` writes: for a patched model with its columns 5 (only
        their fingerprint, ``recompute_columns``; default :attr:`columns_recomputed`), 6 (the same
        with the push columns stored) or 4 (the columns), 3 for one with whole bases only; 2 for
        the single-basis operators."""
        if self.operator != "patched":
            return VERSION_SINGLE
        if (self.patched or {}).get("columns") is None:
            return VERSION_PATCHED_BASES
        recompute = self.columns_recomputed if recompute_columns is None else recompute_columns
        if not recompute:
            return VERSION_PATCHED_COLUMNS
        return VERSION if self.patched["columns"].push_records else VERSION_COLUMNS_RECOMPUTED

    def organ_problem(self):
        """The :class:`~viscera.rom.problem.OrganProblem` this model was built for, rebuilt from
        the file (mesh, material, supports, element)."""
        from viscera.materials import from_dict
        from viscera.rom.problem import OrganProblem

        element = (self.hyper or self.patched or {}).get("element") or "tet4anp"
        return OrganProblem(self.mesh(), from_dict(self.material, source="reduced model"), self.fixed, element)

    def _columns_recipe(self) -> dict[str, Any]:
        """What a patched model's columns are computed with (:func:`viscera.rom.patched.solve_patch_columns`),
        and its fingerprint's probes: kept in a version 5 file."""
        from viscera.rom import patched as pt

        p = self.patched or {}
        old = dict(p.get("columns_recipe") or {})  # read from a version 5 file: keep what it was made with
        params = dict(p.get("parameters") or {})
        cols = p["columns"]
        return {"radius_m": float(old.get("radius_m", params.get("radius_m", pt.PatchParameters().radius_m))),
                "derivatives": bool(cols.has_derivatives),
                "derivative_amplitude_m": float(old.get("derivative_amplitude_m", pt.DERIVATIVE_AMPLITUDE_M)),
                # None: made before the volume-ratio limit of the derivatives' amplitude (local_bases)
                "derivative_min_j": old.get("derivative_min_j", p.get("derivative_min_j")),
                "probes": int(old.get("probes", pt.FINGERPRINT_PROBES)),
                "seed": int(old.get("seed", pt.FINGERPRINT_SEED)),
                "tolerance": pt.COLUMN_MATCH_TOL}

    def save(self, path: str | Path, *, recompute_columns: bool | None = None,
             columns_cache_dir: str | Path | None = None) -> Path:
        """Writes the model to ``path`` (one ``.npz`` file, conventionally ``.vrom``), atomically.

        ``recompute_columns`` (patched models with columns; default :attr:`columns_recomputed`):
        write version 5, the columns' fingerprint instead of the columns (a few hundred kB instead
        of tens of MB; loading solves them again once, then reads them from its cache), or 6 when
        the columns include full-model push states (stored as float32, :data:`PUSHES_ENCODING`);
        ``columns_cache_dir``: also put the columns in that cache now, so the first load of the
        file reads them instead of solving."""
        path = Path(path)
        columns = (self.patched or {}).get("columns") if self.operator == "patched" else None
        version = self.file_version(recompute_columns)
        arrays: dict[str, NDArray] = {
            # version 4 keeps the columns instead of the bases (formed again at load)
            "basis": self.basis if columns is None else np.empty((0, 0)), "k_r": self.k_r,
            "eigenvalues": self.eigenvalues, "points": self.points,
            "tets": self.tets, "surface_triangles": self.surface_triangles, "surface_nodes": self.surface_nodes,
            "fixed": self.fixed,
        }
        meta: dict[str, Any] = {
            "format": FORMAT, "version": version,
            "stiffness_name": self.stiffness_name,
            "material": self.material, "provenance": self.provenance, "operator": self.operator,
        }
        if self.operator == "hyper":
            h = self.hyper or {}
            for k in ("elements", "element_weights", "nodes", "node_weights"):
                arrays[f"hyper/{k}"] = np.asarray(h[k])
            meta["hyper"] = {"element": h.get("element")}
            if h.get("coverage") and "coverage_points" in h:  # optional: version 2 files without it still load
                arrays["hyper/coverage_points"] = np.asarray(h["coverage_points"], dtype=np.float64)
                meta["hyper"]["coverage"] = dict(h["coverage"])
            if h.get("error_check"):  # the calibrated error check threshold (rom/error_calibration.py)
                meta["hyper"]["error_check"] = to_json_value(h["error_check"])
        if self.operator == "patched":
            p = self.patched or {}
            for k in PATCHED_ARRAYS:
                arrays[f"patched/{k}"] = np.asarray(p[k])
            meta["patched"] = {k: v for k, v in p.items() if k not in PATCHED_ARRAYS and k != "columns"}
            if columns is not None and version in RECOMPUTED_VERSIONS:
                from viscera.rom import patched as pt

                for k in SKELETON_ARRAYS:
                    arrays[COLUMNS_PREFIX + k] = getattr(columns, k)
                recipe = self._columns_recipe()
                fp = pt.column_fingerprint(columns.responses, columns.derivatives, k=int(recipe["probes"]),
                                           seed=int(recipe["seed"]))
                arrays[COLUMNS_PREFIX + "fingerprint"] = fp
                meta["patched"]["columns_recipe"] = recipe
                if version == VERSION:  # the push columns cannot be recomputed cheaply: stored
                    arrays[COLUMNS_PREFIX + "pushes"] = columns.pushes.astype(np.float32)
                    meta["patched"]["pushes_encoding"] = PUSHES_ENCODING
                if columns_cache_dir is not None:
                    problem = self.organ_problem()
                    key = pt.columns_cache_key(fp, recipe, problem.fingerprint(), columns.nodes, columns.free_dofs)
                    pt._write_columns_cache(Path(columns_cache_dir) / f"{pt.COLUMNS_CACHE_PREFIX}{key[:24]}.npz",
                                            columns.responses, columns.derivatives)
            elif columns is not None:
                for k, v in columns.arrays().items():
                    arrays[COLUMNS_PREFIX + k] = v
                meta["patched"].pop("columns_recipe", None)
        if self.creep is not None:
            c = self.creep
            ids = [np.asarray(c.neighbours.get(int(a), (np.empty(0, np.int64),))[0], dtype=np.int64) for a in c.nodes]
            rat = [np.asarray(c.neighbours[int(a)][1]).reshape(-1, c.times_s.size) if int(a) in c.neighbours
                   else np.empty((0, c.times_s.size)) for a in c.nodes]
            arrays.update({
                "creep/nodes": c.nodes, "creep/times_s": c.times_s, "creep/ratio": c.ratio,
                "creep/directions": c.directions, "creep/prony": c.prony, "creep/positions": c.positions,
                "creep/displacement_m": c.displacement_m,
                "creep/neighbour_offsets": np.r_[0, np.cumsum([len(i) for i in ids])].astype(np.int64),
                "creep/neighbour_ids": np.concatenate(ids) if ids else np.empty(0, np.int64),
                "creep/neighbour_ratio": np.concatenate(rat) if rat else np.empty((0, c.times_s.size)),
            })
            meta["creep"] = {"force_n": c.force_n, "info": c.info}
        if self.levels is not None:
            lv = self.levels
            arrays.update({
                "levels/nodes": lv.nodes, "levels/levels_n": lv.levels_n, "levels/directions": lv.directions,
                "levels/xi": lv.xi, "levels/node_displacement_m": lv.node_displacement_m,
                "levels/xi_unit": lv.xi_unit, "levels/factors": lv.factors, "levels/positions": lv.positions,
            })
            meta["levels"] = {"info": lv.info}
        arrays["meta"] = np.frombuffer(json.dumps(to_json_value(meta)).encode(), dtype=np.uint8)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | Path, mesh: MeshData | vc.Mesh | Any | None = None, *,
             progress: bool = False, cache_dir: str | Path | None = DEFAULT_CACHE_DIR) -> ReducedModel:
        """Reads a model written by :meth:`save`.

        Args:
            path: the ``.vrom`` file.
            mesh: optional :class:`MeshData`, ``viscera.Mesh`` or ``OrganProblem`` the model will
                be used with. Its mesh hash must equal the model's (and, for a problem, its
                supports, material and element too).
            progress: a bar with time left on stderr while a compact patched model's columns are
                recomputed (version 5, first load only) and its bases formed (seconds).
            cache_dir: where a version 5 file's recomputed columns are cached
                (:func:`viscera.rom.patched.recompute_columns`; ``None``: solved at every load).

        Raises:
            ReducedModelFileError: not a reduced-model file, another version, or damaged;
                ``PatchColumnsMismatchError`` (a subclass) when a version 5 file's recomputed
                columns do not match its fingerprint.
            ReducedModelMismatchError: the model belongs to another mesh or problem.
        """
        path = Path(path)
        arrays, meta = _read(path)
        c = None
        if "creep" in meta:
            off = arrays["creep/neighbour_offsets"]
            nodes = arrays["creep/nodes"]
            nbr = {int(a): (arrays["creep/neighbour_ids"][off[j]:off[j + 1]], arrays["creep/neighbour_ratio"][off[j]:off[j + 1]])
                   for j, a in enumerate(nodes)}
            c = CreepTable(nodes=nodes, times_s=arrays["creep/times_s"], ratio=arrays["creep/ratio"], neighbours=nbr,
                           force_n=float(meta["creep"]["force_n"]), directions=arrays["creep/directions"],
                           prony=arrays["creep/prony"], positions=arrays["creep/positions"],
                           displacement_m=arrays["creep/displacement_m"], info=meta["creep"].get("info", {}))
        lv = None
        if "levels" in meta:
            lv = LoadLevels(**{k: arrays[f"levels/{k}"] for k in ("nodes", "levels_n", "directions", "xi",
                                                                  "node_displacement_m", "xi_unit", "factors",
                                                                  "positions")},
                            info=meta["levels"].get("info", {}))
        basis = arrays["basis"]
        patched = None
        if meta.get("operator") == "patched":
            patched = {k: arrays[f"patched/{k}"] for k in PATCHED_ARRAYS} | dict(meta.get("patched") or {})
            if meta["version"] in RECOMPUTED_VERSIONS:  # the columns solved again (or cached), then checked
                _check_mesh(path, meta.get("provenance", {}), arrays["points"], arrays["tets"], mesh)
                arrays.update(_recomputed_columns(path, arrays, meta, patched, cache_dir, progress))
                patched.pop("pushes_encoding", None)
            if meta["version"] >= VERSION_PATCHED_COLUMNS:
                patched["columns"], basis = _patched_bases(path, arrays, patched, progress)
        model = cls(basis=basis, k_r=arrays["k_r"], stiffness_name=meta["stiffness_name"],
                    eigenvalues=arrays["eigenvalues"], points=arrays["points"], tets=arrays["tets"],
                    surface_triangles=arrays["surface_triangles"], surface_nodes=arrays["surface_nodes"],
                    fixed=arrays["fixed"], creep=c, levels=lv, material=meta.get("material", {}),
                    provenance=meta.get("provenance", {}), operator=meta.get("operator", "linear"),
                    hyper=({k: arrays[f"hyper/{k}"] for k in ("elements", "element_weights", "nodes", "node_weights",
                                                              "coverage_points") if f"hyper/{k}" in arrays}
                           | dict(meta.get("hyper") or {})) if meta.get("operator") == "hyper" else None,
                    patched=patched, columns_recomputed=meta["version"] in RECOMPUTED_VERSIONS and patched is not None)
        _check_mesh(path, model.provenance, model.points, model.tets, mesh)
        return model

    def check_compatible(self, mesh: MeshData | vc.Mesh | Any, *, source: str = "reduced model") -> None:
        """Raises :class:`ReducedModelMismatchError` unless ``mesh`` (a :class:`MeshData`,
        ``viscera.Mesh`` or ``OrganProblem``) is the one this model was built from."""
        _check_compatible(self.provenance, self.points.shape[0], self.tets.shape[0], mesh, source)


def _check_mesh(path: Path, provenance: dict[str, Any], points: NDArray, tets: NDArray, mesh: Any) -> None:
    """The mesh inside a file against the hash it was saved with (else the file is damaged), then,
    when ``mesh`` is given, :func:`_check_compatible`."""
    stored = provenance.get("mesh_sha256")
    own = MeshData(points, tets).sha256()
    if stored != own:
        raise ReducedModelFileError(f"{path}: the mesh inside the file (sha256 {own[:12]}...) does not match the "
                                    f"hash it was saved with ({str(stored)[:12]}...): the file is damaged; rebuild it")
    if mesh is not None:
        _check_compatible(provenance, np.asarray(points).shape[0], np.asarray(tets).shape[0], mesh, str(path))


def _check_compatible(provenance: dict[str, Any], n_nodes: int, n_tets: int, mesh: Any, source: str) -> None:
    """Raises :class:`ReducedModelMismatchError` unless ``mesh`` (a :class:`MeshData`,
    ``viscera.Mesh`` or ``OrganProblem``) is the one a model of ``provenance`` was built from."""
    problem = mesh if hasattr(mesh, "fingerprint") else None
    data = problem.mesh if problem is not None else (mesh if isinstance(mesh, MeshData) else MeshData.from_core(mesh))
    own = provenance.get("mesh_sha256")
    given = data.sha256()
    if given != own:
        raise ReducedModelMismatchError(
            f"{source} was built for another mesh: it has {n_nodes} nodes and {n_tets} "
            f"tetrahedra (sha256 {str(own)[:12]}...), the given mesh {data.n_nodes} nodes and {data.n_tets} "
            f"tetrahedra (sha256 {given[:12]}...). Build a reduced model for this mesh "
            "(viscera train / build_reduced_model) or load the one that belongs to it."
        )
    stored_fp = provenance.get("fingerprint")
    if problem is not None and stored_fp:
        from viscera.rom.problem import identity_differences

        diffs = identity_differences(stored_fp, problem.fingerprint())
        if diffs:
            raise ReducedModelMismatchError(f"{source} was built for another problem on this mesh: "
                                            f"{'; '.join(diffs)}. Rebuild it for this problem.")


def error_calibration_of(operator: str | None, hyper: dict[str, Any] | None,
                         patched: dict[str, Any] | None) -> dict[str, Any] | None:
    """The error check calibration a model of ``operator`` records in its ``hyper`` or ``patched``
    table (:attr:`ReducedModel.error_calibration`; also from a file's :func:`read_header`,
    ``error_calibration_of(h.get("operator"), h.get("hyper"), h.get("patched"))``), or ``None``."""
    table = patched if operator == "patched" else hyper
    return (table or {}).get("error_check") or None


def read_header(path: str | Path) -> dict[str, Any]:
    """The metadata of a ``.vrom`` file (format, version, operator, material, provenance, the
    patched table's settings) without reading its arrays or forming a basis: the cheap check of a
    cached or shipped model before the one full :meth:`ReducedModel.load`.

    Raises:
        ReducedModelFileError: not a reduced-model file, of an unreadable version, or damaged.
    """
    import zipfile

    path = Path(path)
    try:
        with zipfile.ZipFile(path) as z, z.open("meta.npy") as fh:
            raw = np.lib.format.read_array(fh, allow_pickle=False)
        meta = json.loads(raw.tobytes().decode())
    except FileNotFoundError:
        raise ReducedModelFileError(f"reduced model file {path} does not exist") from None
    except (zipfile.BadZipFile, KeyError, ValueError, OSError, EOFError, UnicodeDecodeError) as e:
        raise ReducedModelFileError(f"{path} is not a viscera reduced model (.vrom) or is damaged "
                                    f"({type(e).__name__}); rebuild it or give another file") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or meta.get("version") not in READABLE_VERSIONS:
        raise ReducedModelFileError(f"{path}: not a {FORMAT} file of a version this viscera reads "
                                    f"({', '.join(map(str, READABLE_VERSIONS))}); rebuild it with this viscera")
    meta.setdefault("operator", "linear")
    return meta


def prime_columns_cache(path: str | Path, cache_dir: str | Path | None = DEFAULT_CACHE_DIR, *,
                        progress: bool = True) -> bool:
    """Puts the recomputed columns of the version 5 or 6 patched file ``path`` into ``cache_dir``
    (the cache :meth:`ReducedModel.load` reads) if they are not there yet, with progress and time
    left, without forming the bases: a first `viscera demo` or `viscera serve` then shows the one
    step that takes a minute. Returns whether the file has recomputed columns (nothing to do for
    other files).

    Raises:
        ReducedModelFileError: not a reduced-model file, damaged, or (``PatchColumnsMismatchError``)
            its recomputed columns do not match its fingerprint.
    """
    path = Path(path)
    meta = read_header(path)
    if meta.get("operator") != "patched" or meta.get("version") not in RECOMPUTED_VERSIONS:
        return False
    arrays, meta = _read(path)
    patched = {k: arrays[f"patched/{k}"] for k in PATCHED_ARRAYS} | dict(meta.get("patched") or {})
    _recomputed_columns(path, arrays, meta, patched, cache_dir, progress)
    return True


def _recomputed_columns(path: Path, arrays: dict[str, NDArray], meta: dict[str, Any], patched: dict[str, Any],
                        cache_dir: str | Path | None, progress: bool) -> dict[str, NDArray]:
    """The ``patched/columns/responses`` and ``derivatives`` arrays of a version 5 or 6 file, solved
    again for the problem it records (:func:`viscera.rom.patched.recompute_columns`: checked
    against its fingerprint, cached in ``cache_dir``)."""
    from viscera.materials import from_dict
    from viscera.rom.patched import recompute_columns
    from viscera.rom.problem import OrganProblem

    try:
        problem = OrganProblem(MeshData(arrays["points"], arrays["tets"]),
                               from_dict(dict(meta.get("material") or {}), source=str(path)), arrays["fixed"],
                               str(patched.get("element") or "tet4anp"))
        recipe = dict(patched["columns_recipe"])
        skeleton = {k: arrays[COLUMNS_PREFIX + k] for k in SKELETON_ARRAYS}
        fingerprint = np.asarray(arrays[COLUMNS_PREFIX + "fingerprint"], dtype=np.float64)
        n_cols = skeleton["nodes"].size * (4 if recipe["derivatives"] else 3)
        if fingerprint.ndim != 2 or fingerprint.shape[0] != n_cols or fingerprint.shape[1] < 2:
            raise ParameterError(f"fingerprint {fingerprint.shape} is not ({n_cols} columns, 1 + probes)")
    except (ParameterError, KeyError, ValueError, TypeError, vc.VisceraError) as e:
        if isinstance(e, ReducedModelFileError):
            raise
        raise ReducedModelFileError(f"{path}: the version 5 patch table cannot be read ({e}); the file is damaged, "
                                    "rebuild it") from None
    cols = recompute_columns(problem, skeleton, fingerprint, recipe, cache_dir=cache_dir, source=str(path),
                             progress=progress)
    return {COLUMNS_PREFIX + "responses": cols.responses, COLUMNS_PREFIX + "derivatives": cols.derivatives}


def _read(path: Path) -> tuple[dict[str, NDArray], dict[str, Any]]:
    """Arrays and metadata of a ``.vrom`` file, with format and version checked."""
    import zipfile

    try:
        # From bytes: numpy leaves the file open when the archive is damaged.
        loaded = np.load(io.BytesIO(Path(path).read_bytes()), allow_pickle=False)
        if not hasattr(loaded, "files"):
            raise ValueError("a bare .npy array, not an archive")
        with loaded as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise ReducedModelFileError(f"reduced model file {path} does not exist") from None
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as e:
        # numpy's messages ("File is not a zip file", "...pickled data... load it unsafely") would
        # mislead: name the file and what to do instead.
        why = "truncated or damaged" if isinstance(e, (zipfile.BadZipFile, EOFError)) else "not an .npz archive"
        raise ReducedModelFileError(f"{path} is not a viscera reduced model (.vrom): the file is {why} "
                                    f"({type(e).__name__}); rebuild it with `viscera train` or give another "
                                    "file") from None
    if "meta" not in arrays:
        raise ReducedModelFileError(f"{path} is an .npz archive without reduced-model metadata; not a {FORMAT} file")
    try:
        meta = json.loads(arrays.pop("meta").tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ReducedModelFileError(f"{path}: damaged metadata ({e}); rebuild the reduced model") from None
    if meta.get("format") != FORMAT:
        raise ReducedModelFileError(f"{path}: format {meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("version") not in READABLE_VERSIONS:
        raise ReducedModelFileError(f"{path}: reduced-model file version {meta.get('version')!r}; this viscera "
                                    f"reads versions {', '.join(map(str, READABLE_VERSIONS))}. Rebuild the model "
                                    "with this viscera (or open it with the viscera that wrote it).")
    operator = meta.setdefault("operator", "linear")
    if operator not in OPERATORS:
        raise ReducedModelFileError(f"{path}: unknown reduced operator {operator!r} (this viscera knows "
                                    f"{', '.join(OPERATORS)}); rebuild the model with this viscera")
    if operator == "hyper":
        lacking = {f"hyper/{k}" for k in ("elements", "element_weights", "nodes", "node_weights")} - set(arrays)
        if lacking:
            raise ReducedModelFileError(f"{path}: hyper-reduced model without {sorted(lacking)}; the file is damaged, "
                                        "rebuild it")
    if operator == "patched":
        if meta.get("version") not in PATCHED_VERSIONS:
            raise ReducedModelFileError(f"{path}: a patched model in a version {meta.get('version')} file (patched "
                                        f"models are version {', '.join(map(str, PATCHED_VERSIONS))}); the file is "
                                        "damaged, rebuild it")
        from viscera.rom.patched import PatchColumns

        lacking = {f"patched/{k}" for k in PATCHED_ARRAYS} - set(arrays)
        if meta["version"] == VERSION_PATCHED_COLUMNS:
            lacking |= {COLUMNS_PREFIX + k for k in PatchColumns.ARRAYS} - set(arrays)
        if meta["version"] in RECOMPUTED_VERSIONS:
            lacking |= {COLUMNS_PREFIX + k for k in (*SKELETON_ARRAYS, "fingerprint")} - set(arrays)
        if meta["version"] == VERSION:
            lacking |= {COLUMNS_PREFIX + "pushes"} - set(arrays)
            encoding = (meta.get("patched") or {}).get("pushes_encoding")
            if encoding != PUSHES_ENCODING:
                raise ReducedModelFileError(f"{path}: push columns encoded as {encoding!r}; this viscera reads "
                                            f"{PUSHES_ENCODING!r}. Rebuild the model with this viscera")
        if lacking:
            raise ReducedModelFileError(f"{path}: patched model without {sorted(lacking)}; the file is damaged, "
                                        "rebuild it")
    missing = {"basis", "k_r", "eigenvalues", "points", "tets", "surface_triangles", "surface_nodes", "fixed"} - set(arrays)
    if missing:
        raise ReducedModelFileError(f"{path}: missing arrays {sorted(missing)}; the file is damaged, rebuild it")
    bad = sorted(k for k, v in arrays.items() if v.dtype.kind == "f" and not np.isfinite(v).all())
    if bad:
        raise ReducedModelFileError(f"{path}: the arrays {', '.join(bad)} hold NaN or infinite values; the file is "
                                    "damaged: rebuild it with `viscera train`")
    return arrays, meta


def _patched_bases(path: Path, arrays: dict[str, NDArray], patched: dict[str, Any], progress: bool = False):
    """``(columns, bases (3n, sum r_p))`` of a version 4 (or 5, columns recomputed) patched file:
    every patch basis formed from the columns by the build's own call
    (:func:`viscera.rom.patched.patch_bases`)."""
    from viscera.rom.patched import PatchColumns, patch_bases

    try:
        pushes = arrays.get(COLUMNS_PREFIX + "pushes")  # optional: columns without push states have none
        columns = PatchColumns(**{k: arrays[COLUMNS_PREFIX + k] for k in PatchColumns.ARRAYS},
                               pushes=None if pushes is None else np.asarray(pushes, dtype=np.float64))
        points = arrays["points"]
        if columns.free_dofs.size and (columns.free_dofs[0] < 0 or columns.free_dofs[-1] >= 3 * points.shape[0]):
            raise ParameterError("free dofs outside the mesh")
        if not np.array_equal(columns.centre_nodes, patched["centre_nodes"]):
            raise ParameterError("the columns' patch centres are not the model's")
        bases = patch_bases(columns, points, progress=progress)
    except (ParameterError, IndexError, KeyError, ValueError, np.linalg.LinAlgError) as e:
        raise ReducedModelFileError(f"{path}: the patch columns do not form the patch bases ({e}); the file is "
                                    "damaged, rebuild it") from None
    if not np.array_equal(np.r_[0, np.cumsum([b.shape[1] for b in bases])], patched["mode_offsets"]):
        raise ReducedModelFileError(f"{path}: the patch columns form bases of other sizes than mode_offsets "
                                    "records; the file is damaged, rebuild it")
    return columns, np.hstack(bases)


def describe(path: str | Path) -> str:
    """A human-readable summary of a ``.vrom`` file (``viscera info``)."""
    path = Path(path)
    m = ReducedModel.load(path)
    p = m.provenance
    lam = m.eigenvalues
    if m.operator == "patched":
        pt = m.patched or {}
        r = np.diff(np.asarray(pt["mode_offsets"]))
        return "\n".join([
            f"{path}: {FORMAT} version {m.file_version()}, operator patched"
            + ((f" (columns of {pt['columns'].nodes.size} nodes recomputed at load from the problem and checked "
                "against their fingerprint, bases formed at load)" if m.columns_recomputed else
                f" (compact: columns of {pt['columns'].nodes.size} nodes, bases formed at load)")
               if pt.get("columns") is not None else "") + f"; {path.stat().st_size / 1e6:.2f} MB",
            f"  mesh: {m.n_nodes} nodes, {m.tets.shape[0]} tetrahedra (sha256 {str(p.get('mesh_sha256'))[:12]}...)",
            f"  patches: {m.n_patches} centres at {1e3 * float(pt['spacing_m']):.3g} mm spacing, {int(r.min())}-"
            f"{int(r.max())} modes each; sampled per patch (median) "
            f"{int(np.median(np.diff(pt['element_offsets'])))} elements + {int(np.median(np.diff(pt['node_offsets'])))}"
            f" nodes; {np.mean(np.diff(pt['neighbour_offsets'])):.1f} neighbours on average",
            f"  element: {p.get('fingerprint', {}).get('element', '?')}; material: {m.material.get('name', '?')}",
        ])
    lines = [
        f"{path}: {FORMAT} version {VERSION_SINGLE}, operator {m.operator}"
        + (f" ({m.hyper['elements'].size} sampled elements, {m.hyper['nodes'].size} sampled nodes)"
           if m.hyper else "") + f"; {path.stat().st_size / 1e6:.2f} MB",
        f"  mesh: {m.n_nodes} nodes, {m.tets.shape[0]} tetrahedra, {m.surface_triangles.shape[0]} surface "
        f"triangles, {m.fixed.size} fixed nodes (sha256 {str(p.get('mesh_sha256'))[:12]}...)",
        f"  element: {p.get('fingerprint', {}).get('element', '?')}; material: {m.material.get('name', '?')}",
        f"  basis: {m.n_modes} modes of {lam.size} non-null; eigenvalues [m^2] "
        + ", ".join(f"{v:.3g}" for v in lam[: min(lam.size, max(m.n_modes, 3))]),
        f"  energy captured by {m.n_modes} modes: {100 * lam[: m.n_modes].sum() / lam.sum():.6f} %",
        f"  stiffness: {m.stiffness_name}",
    ]
    table = p.get("stiffness_table")
    if table:
        for r in table:
            mark = "  <- selected" if r["name"] == m.stiffness_name else ""
            lines.append(f"    {r['name']:<24} mean L2 {r['l2_error_pct']:7.2f} %   max |e| {r['max_error_mm']:8.4f} mm{mark}")
    if m.creep is not None:
        c = m.creep
        lines.append(f"  creep: {c.nodes.size} recorded nodes, {c.times_s[-1]:g} s at dt {c.info.get('dt_s', '?')} s, "
                     f"{c.force_n:g} N; ratio at the end {c.ratio[:, -1].min():.3f}..{c.ratio[:, -1].max():.3f}; "
                     f"{c.n_terms} Prony terms")
    else:
        lines.append("  creep: none (elastic only)")
    if m.levels is not None:
        lines.append(f"  load levels [N]: {', '.join(f'{v:g}' for v in m.levels.levels_n)} at {m.levels.nodes.size} nodes")
    for key in ("store", "created", "n_train_cases", "n_validation_cases", "viscera_version"):
        if key in p:
            lines.append(f"  {key}: {p[key]}")
    return "\n".join(lines)
