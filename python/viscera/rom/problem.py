"""The organ problem that training data belong to: mesh, material, supports and element.

An :class:`OrganProblem` is plain data (arrays and a :class:`~viscera.materials.MaterialSpec`); it
builds the engine's :class:`viscera.Model` on demand and has a :meth:`~OrganProblem.fingerprint`
that ties snapshot stores and reduced models to exactly this problem. Loads are *not* part of the
problem: every training case adds its own (:mod:`viscera.rom.design`).

The founding paper's problem is :meth:`OrganProblem.default_liver`: the liver phantom with both
ends fixed in all directions.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

import viscera as vc
from viscera.jsonvalue import to_json_value, to_json_value_or_empty
from viscera.materials import MaterialSpec
from viscera.materials import from_dict as material_from_dict
from viscera.meshing.data import MeshData

__all__ = ["OrganProblem", "ELEMENTS"]

#: the engine's element formulations (``viscera.Model(element=...)``)
ELEMENTS = ("tet4", "tet4anp")

#: fingerprint entries that must agree for stored data to belong to a problem (the version is
#: recorded but not compared: a new release solves the same equations)
IDENTITY_KEYS = ("mesh_sha256", "material", "fixed_sha256", "element")


@dataclass(frozen=True, eq=False)
class OrganProblem:
    """Mesh, material and supports of an organ, without loads.

    Attributes:
        mesh: nodes [m] and linear tetrahedra.
        material: the constitutive law; its Prony series is used only by
            ``model(viscoelastic=True)`` (training solves the elastic law).
        fixed: nodes fixed in x, y and z (sorted, unique, int64).
        element: ``"tet4"`` or ``"tet4anp"`` (locking-free; the default, see docs/paper.md's caution
            about volumetric locking).

    Equality is identity (arrays have no single truth value); compare :meth:`fingerprint` s.
    """

    mesh: MeshData
    material: MaterialSpec
    fixed: NDArray[np.int64]
    element: str = "tet4anp"

    def __post_init__(self) -> None:
        fixed = np.unique(np.asarray(self.fixed, dtype=np.int64).ravel())
        if fixed.size == 0:
            raise vc.BoundaryConditionError(
                "an OrganProblem needs fixed nodes: without supports the body can move rigidly and "
                "every static solve is singular; pass the nodes to fix (e.g. viscera.regions.ends)"
            )
        if fixed[0] < 0 or fixed[-1] >= self.mesh.n_nodes:
            raise vc.BoundaryConditionError(
                f"fixed node indices must lie in [0, {self.mesh.n_nodes}) for this mesh, "
                f"got range [{fixed[0]}, {fixed[-1]}]"
            )
        if self.element not in ELEMENTS:
            raise vc.ParameterError(f"unknown element {self.element!r}; use one of {', '.join(ELEMENTS)}")
        fixed.setflags(write=False)
        object.__setattr__(self, "fixed", fixed)

    # -- engine objects ------------------------------------------------------------------------

    def core_mesh(self) -> vc.Mesh:
        """The engine's validated mesh (built once per problem object, then cached)."""
        mesh = self.__dict__.get("_core_mesh")
        if mesh is None:
            mesh = self.mesh.to_core()
            self.__dict__["_core_mesh"] = mesh  # frozen dataclass: a cache, not a field
        return mesh

    def model(self, loads: Sequence[vc.Load] = (), *, viscoelastic: bool = False) -> vc.Model:
        """The engine's model of this problem with ``loads``.

        ``viscoelastic=True`` adds the material's Prony series (quasi-linear viscoelasticity);
        the default is the purely elastic law that training solves.
        """
        prony = None
        if viscoelastic:
            prony = self.material.prony()
            if prony is None:
                raise vc.MaterialError(
                    f"material {self.material.name!r} has no Prony series, so there is no viscoelastic "
                    "model; use a material with a [viscoelastic] section (e.g. the preset 'liver')"
                )
        return vc.Model(
            self.core_mesh(),
            self.material.material(),
            element=self.element,
            prony=prony,
            density=self.material.density_kg_m3,
            fixed=self.fixed,
            loads=list(loads),
        )

    # -- selections ----------------------------------------------------------------------------

    def boundary_faces(self) -> NDArray[np.int64]:
        """Boundary triangles ``(k, 3)``, outward oriented (cached)."""
        faces = self.__dict__.get("_boundary_faces")
        if faces is None:
            faces = np.asarray(self.core_mesh().boundary_faces(), dtype=np.int64)
            faces.setflags(write=False)
            self.__dict__["_boundary_faces"] = faces
        return faces

    def surface_nodes(self) -> NDArray[np.int64]:
        """Boundary nodes that are not fixed (where training loads may act), sorted."""
        return np.setdiff1d(np.unique(self.boundary_faces()), self.fixed, assume_unique=True)

    # -- identity and serialisation ------------------------------------------------------------

    def fingerprint(self) -> dict[str, Any]:
        """What identifies the problem: mesh hash and size, material parameters, fixed nodes,
        element, and the viscera version that computed the data (informational).

        ``material`` holds the physical parameters only (law, coefficients, density, Prony
        series): the name and fit provenance do not change the solutions.
        """
        return {
            "mesh_sha256": self.mesh.sha256(),
            "n_nodes": self.mesh.n_nodes,
            "n_tets": self.mesh.n_tets,
            "material": _material_physics(self.material),
            "material_name": self.material.name,
            "fixed_sha256": hashlib.sha256(self.fixed.astype("<i8").tobytes()).hexdigest(),
            "n_fixed": int(self.fixed.size),
            "element": self.element,
            "viscera_version": vc.__version__,
        }

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict with the full mesh as nested lists (inverse: :meth:`from_dict`).

        Floats survive the round trip exactly (Python's float repr is exact)."""
        return {
            "format": "viscera-organ-problem",
            "version": 1,
            "mesh": {
                "points": self.mesh.points.tolist(),
                "tets": self.mesh.tets.tolist(),
                "info": to_json_value_or_empty(self.mesh.info),
            },
            "material": self.material.to_dict(),
            "fixed": self.fixed.tolist(),
            "element": self.element,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> OrganProblem:
        """The problem from :meth:`to_dict` output (lists or arrays)."""
        if d.get("format", "viscera-organ-problem") != "viscera-organ-problem":
            raise ValueError(f"not an organ problem document (format = {d.get('format')!r})")
        m = d["mesh"]
        mesh = MeshData(np.asarray(m["points"], dtype=np.float64), np.asarray(m["tets"], dtype=np.int64),
                        dict(m.get("info") or {}))
        return cls(mesh, material_from_dict(d["material"], "<organ problem>"),
                   np.asarray(d["fixed"], dtype=np.int64), str(d.get("element", "tet4anp")))

    @classmethod
    def default_liver(cls, level: int = 0, end_fraction: float = 0.1, material: str = "liver") -> OrganProblem:
        """The founding paper's problem: the liver phantom (``viscera.meshing.liver_phantom``;
        level 0 has 3711 nodes, level -1 930 for tests) with the nodes within
        ``end_fraction`` of its length at both ends of its long axis fixed in all directions.

        ``material`` is a preset name or a material file path (``viscera.materials.resolve``).
        """
        try:
            from viscera.meshing import liver_phantom
        except ImportError as e:  # the phantom generator is a separate work package
            raise vc.VisceraError(
                f"the liver phantom is not available in this build ({e}); build an OrganProblem "
                "from your own MeshData instead"
            ) from None
        from viscera.materials import resolve
        from viscera.regions import ends

        mesh = liver_phantom(level)
        low, high = ends(mesh.points, end_fraction)
        return cls(mesh, resolve(material), np.union1d(low, high).astype(np.int64))

    def __getstate__(self) -> dict[str, Any]:
        # Engine objects are not picklable: drop the caches, they are rebuilt on demand.
        return {k: v for k, v in self.__dict__.items() if not k.startswith("_")}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)

    def __repr__(self) -> str:
        return (f"OrganProblem({self.mesh.n_nodes} nodes, {self.mesh.n_tets} tets, material "
                f"{self.material.name!r}, {self.fixed.size} fixed nodes, element {self.element!r})")


def _material_physics(spec: MaterialSpec) -> dict[str, Any]:
    """The material document without its name and fit provenance."""
    d = spec.to_dict()
    d.pop("name", None)
    d.pop("fit", None)
    return to_json_value(d)  # plain JSON types, so that comparisons with stored copies hold


def identity_differences(stored: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """Human-readable differences between two fingerprints on the :data:`IDENTITY_KEYS`."""
    out = []
    for key in IDENTITY_KEYS:
        a, b = stored.get(key), current.get(key)
        if a == b:
            continue
        if key == "mesh_sha256":
            out.append(f"mesh (store: sha256 {str(a)[:12]}..., {stored.get('n_nodes')} nodes, "
                       f"{stored.get('n_tets')} tets; given: sha256 {str(b)[:12]}..., "
                       f"{current.get('n_nodes')} nodes, {current.get('n_tets')} tets)")
        elif key == "material":
            out.append(f"material (store: {stored.get('material_name')!r} {_diff_dict(a or {}, b or {})}; "
                       f"given: {current.get('material_name')!r})")
        elif key == "fixed_sha256":
            out.append(f"boundary conditions (store: {stored.get('n_fixed')} fixed nodes; given: "
                       f"{current.get('n_fixed')} fixed nodes, or the same number of different nodes)")
        else:
            out.append(f"{key} (store: {a!r}; given: {b!r})")
    return out


def _diff_dict(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> str:
    """The first few keys where two nested dicts differ, as ``key: a != b``."""
    diffs = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            sub = _diff_dict(va, vb, f"{prefix}{k}.")
            if sub:
                diffs.append(sub)
        elif va != vb:
            diffs.append(f"{prefix}{k}: {va!r} != {vb!r}")
    return ", ".join(diffs[:3])
