"""What an experiment writes: histories (CSV, JSON), the summary, and the field as a VTU series.

Every file is written atomically (to a temporary name, then renamed), so an interrupted run leaves
each file either as it was or complete. Units in files: lengths in mm, forces in N, stresses in
Pa, energy densities in J/m^3, times in s; every column or array name carries its unit.

Per-element strain energy density
---------------------------------
:func:`strain_energy_density` returns the hyperelastic energy density W [J/m^3 = Pa] per unit
reference volume of each element's current deformation, evaluated with ``Material.evaluate``
(the instantaneous elastic law; the *relaxed* stress of a viscoelastic state is in the Cauchy
field). Every law is an element part plus a volumetric part, W(F) = W_e(C) + U(J) (see
``crates/viscera-core/src/material/mod.rs``):

* ``tet4``: w_e = W(F_e) with the element's own deformation gradient F_e.
* ``tet4anp``: the engine evaluates U at the *nodal* volume ratios J_a = v_a / V_a (v_a, V_a: a
  quarter of the current and reference volumes of the elements around node a). We use
  w_e = W_e(F_e) + (1/4) sum_{a in e} U(J_a): each node's volumetric energy V_a U(J_a) is shared
  among its elements in proportion to V_e / 4, so sum_e V_e w_e equals the model's strain energy
  exactly. (Evaluating U with the element's own J_e instead
  would show the volumetric locking the element exists to avoid, several times the true energy.)

W_e and U are recovered from ``Material.evaluate`` alone: for the isochoric laws (reduced
polynomial, Mooney-Rivlin) W_e(J^{1/3} I) = 0, so U(J) = W(J^{1/3} I); the compressible
neo-Hookean law has U(J) = lambda/2 (ln J)^2 with lambda = kappa - 2 mu / 3. Then
W_e(F) = W(F) - U(det F).
"""

from __future__ import annotations

import csv
import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from xml.sax.saxutils import quoteattr

import numpy as np
from numpy.typing import NDArray

from viscera.jsonvalue import to_json_value

HISTORY_FORMAT = "viscera-experiment-history"
SUMMARY_FORMAT = "viscera-experiment-summary"
FORMAT_VERSION = 1


def write_atomic(path: str | Path, data: bytes | str) -> Path:
    """Writes ``data`` to ``path`` so that a crash leaves the old file or the new one, never half."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data.encode() if isinstance(data, str) else data)
    os.replace(tmp, path)
    return path


def write_npz_atomic(path: str | Path, **arrays: Any) -> Path:
    """``np.savez`` of ``arrays`` to ``path`` through :func:`write_atomic` (a checkpoint read back
    after an interrupt is the old one or the new one, never half)."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return write_atomic(path, buf.getvalue())


# ----------------------------------------------------------------------------------------------
# Histories


@dataclass
class History:
    """Time histories of an experiment, one entry per recorded time (SI units).

    ``displacement[k]`` is ``(len(nodes), 3)`` [m]; ``force`` [N] is the applied force magnitude
    (creep, ramp) and ``reaction`` [N] the support force on the prescribed node(s) (relaxation;
    the force the probe exerts on the organ, positive along the load direction is
    ``reaction_along``); ``iterations`` counts Newton iterations of each step.
    """

    nodes: NDArray[np.int64]
    roles: list[str]
    time: list[float] = field(default_factory=list)
    displacement: list[NDArray[np.float64]] = field(default_factory=list)
    force: list[float] = field(default_factory=list)
    reaction: list[NDArray[np.float64]] = field(default_factory=list)
    reaction_along: list[float] = field(default_factory=list)
    iterations: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.time)

    def truncate(self, n: int) -> None:
        """Keeps the first ``n`` records."""
        for name in ("time", "displacement", "force", "reaction", "reaction_along", "iterations"):
            del getattr(self, name)[n:]

    def magnitude_mm(self, i: int = 0) -> NDArray[np.float64]:
        """|u| [mm] of recorded node ``i`` (0: the loaded node) over time."""
        return np.array([np.linalg.norm(d[i]) * 1e3 for d in self.displacement])

    def arrays(self) -> dict[str, NDArray[Any]]:
        """The history as arrays (for checkpoints)."""
        k, m = len(self.time), len(self.nodes)
        return {
            "time": np.asarray(self.time, dtype=np.float64),
            "displacement": np.asarray(self.displacement, dtype=np.float64).reshape(k, m, 3),
            "force": np.asarray(self.force, dtype=np.float64),
            "reaction": np.asarray(self.reaction, dtype=np.float64).reshape(-1, 3),
            "reaction_along": np.asarray(self.reaction_along, dtype=np.float64),
            "iterations": np.asarray(self.iterations, dtype=np.int64),
        }

    @classmethod
    def from_arrays(cls, nodes: NDArray[np.int64], roles: list[str], a: dict[str, NDArray[Any]]) -> History:
        """The inverse of :meth:`arrays`."""
        return cls(
            nodes=np.asarray(nodes, dtype=np.int64), roles=list(roles),
            time=[float(x) for x in a["time"]], displacement=[np.array(d) for d in a["displacement"]],
            force=[float(x) for x in a["force"]], reaction=[np.array(r) for r in a["reaction"]],
            reaction_along=[float(x) for x in a["reaction_along"]],
            iterations=[int(x) for x in a["iterations"]],
        )


def history_csv(h: History, kind: str) -> str:
    """CSV text: ``time_s``, the load (``force_N``, or ``reaction_N`` and its x, y, z components
    for relaxation), then ``ux_mm, uy_mm, uz_mm, u_mm`` (u_mm = |u|) per recorded node, named
    ``n<id>_...`` (the loaded node first), and ``newton_iterations``."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    head = ["time_s"]
    head += ["reaction_N", "reaction_x_N", "reaction_y_N", "reaction_z_N"] if kind == "relaxation" else ["force_N"]
    for n in h.nodes:
        head += [f"n{n}_ux_mm", f"n{n}_uy_mm", f"n{n}_uz_mm", f"n{n}_u_mm"]
    head.append("newton_iterations")
    w.writerow(head)
    for k, t in enumerate(h.time):
        row = [f"{t:.9g}"]
        if kind == "relaxation":
            row += [f"{h.reaction_along[k]:.9g}", *(f"{x:.9g}" for x in h.reaction[k])]
        else:
            row.append(f"{h.force[k]:.9g}")
        for d in h.displacement[k] * 1e3:
            row += [f"{x:.9g}" for x in d] + [f"{np.linalg.norm(d):.9g}"]
        row.append(str(h.iterations[k]))
        w.writerow(row)
    return buf.getvalue()


def history_json(h: History, kind: str, positions_mm: NDArray[np.float64]) -> dict[str, Any]:
    """The history as a JSON-ready dict (units in the key names)."""
    d: dict[str, Any] = {
        "format": HISTORY_FORMAT,
        "version": FORMAT_VERSION,
        "kind": kind,
        "nodes": [int(n) for n in h.nodes],
        "roles": h.roles,
        "positions_mm": np.round(positions_mm, 6).tolist(),
        "time_s": h.time,
        "displacement_mm": (np.asarray(h.displacement).reshape(len(h), len(h.nodes), 3) * 1e3).tolist(),
        "newton_iterations": h.iterations,
    }
    if kind == "relaxation":
        d["reaction_N"] = h.reaction_along
        d["reaction_xyz_N"] = np.asarray(h.reaction).reshape(-1, 3).tolist()
    else:
        d["force_N"] = h.force
    return d


def write_json(path: str | Path, data: dict[str, Any]) -> Path:
    """Atomic, indented JSON (NaN written as null)."""
    return write_atomic(path, json.dumps(to_json_value(data), indent=2) + "\n")


# ----------------------------------------------------------------------------------------------
# Per-element fields


def deformation_gradients(points: NDArray[np.float64], tets: NDArray[np.int64],
                          u: NDArray[np.float64]) -> NDArray[np.float64]:
    """F = Ds Dm^{-1} (m, 3, 3) of every linear tetrahedron, with Dm, Ds the reference and current
    edge matrices [x1 - x0, x2 - x0, x3 - x0]."""
    x = points[tets]
    y = x + u[tets]
    dm = np.transpose(x[:, 1:] - x[:, :1], (0, 2, 1))
    ds = np.transpose(y[:, 1:] - y[:, :1], (0, 2, 1))
    return ds @ np.linalg.inv(dm)


def _volumetric_energy(material: Any, j: NDArray[np.float64]) -> NDArray[np.float64]:
    """U(J) [Pa] of the material's volumetric part (see the module docstring)."""
    if material.name == "compressible_neo_hookean":
        lam = material.bulk_modulus - 2.0 * material.shear_modulus / 3.0
        return 0.5 * lam * np.log(j) ** 2
    eye = np.eye(3)
    return np.array([material.evaluate(np.cbrt(ji) * eye)[0] for ji in j])


def strain_energy_density(model: Any, material: Any, u: NDArray[np.float64]) -> NDArray[np.float64]:
    """Hyperelastic strain energy density [J/m^3] of each element at displacements ``u`` (n, 3)
    [m]; ``sum(volumes * w)`` equals ``model.assemble(u, tangent=False)["energy"]`` for both
    elements (module docstring: how ``tet4anp``'s nodal volumetric energy is shared)."""
    mesh = model.mesh
    points, tets = mesh.points, mesh.tets
    f = deformation_gradients(points, tets, u)
    w = np.array([material.evaluate(fe)[0] for fe in f])  # one native call per element (~4 us)
    if model.element == "tet4":
        return w
    j_e = np.linalg.det(f)
    vol0 = mesh.volumes
    # Nodal volume ratios J_a = sum_e v_e / 4 over sum_e V_e / 4.
    v_nodal = np.zeros(mesh.n_nodes)
    v0_nodal = np.zeros(mesh.n_nodes)
    np.add.at(v_nodal, tets.ravel(), np.repeat(vol0 * j_e / 4.0, 4))
    np.add.at(v0_nodal, tets.ravel(), np.repeat(vol0 / 4.0, 4))
    u_nodal = _volumetric_energy(material, v_nodal / v0_nodal)
    return w - _volumetric_energy(material, j_e) + u_nodal[tets].mean(axis=1)


def von_mises(cauchy: NDArray[np.float64]) -> NDArray[np.float64]:
    """Von Mises stress [Pa] from Voigt Cauchy stresses (m, 6) [xx, yy, zz, xy, yz, xz]:
    sqrt(((s11-s22)^2 + (s22-s33)^2 + (s33-s11)^2) / 2 + 3 (s12^2 + s23^2 + s13^2))."""
    s = np.asarray(cauchy)
    return np.sqrt(0.5 * ((s[:, 0] - s[:, 1]) ** 2 + (s[:, 1] - s[:, 2]) ** 2 + (s[:, 2] - s[:, 0]) ** 2)
                   + 3.0 * (s[:, 3] ** 2 + s[:, 4] ** 2 + s[:, 5] ** 2))


# ----------------------------------------------------------------------------------------------
# VTU time series with a PVD index

#: names of the arrays in each VTU file (point data, cell data)
POINT_FIELDS = ("displacement_mm", "reaction_N")
CELL_FIELDS = ("cauchy_stress_Pa", "von_mises_Pa", "strain_energy_density_J_m3", "volume_ratio")


def write_vtu(path: str | Path, points_m: NDArray[np.float64], tets: NDArray[np.int64],
              u_m: NDArray[np.float64], cauchy_pa: NDArray[np.float64], energy_density: NDArray[np.float64],
              volume_ratio: NDArray[np.float64], reactions_n: NDArray[np.float64] | None = None) -> Path:
    """One frame as a VTU file (zlib-compressed binary XML): points [mm]; point data
    ``displacement_mm`` (n, 3) and ``reaction_N`` (n, 3); cell data ``cauchy_stress_Pa`` (m, 6,
    Voigt [xx, yy, zz, xy, yz, xz], the order ParaView reads as a symmetric tensor),
    ``von_mises_Pa``, ``strain_energy_density_J_m3`` and ``volume_ratio`` (J). Atomic."""
    import meshio

    path = Path(path)
    point_data = {"displacement_mm": np.asarray(u_m) * 1e3}
    if reactions_n is not None:
        point_data["reaction_N"] = np.asarray(reactions_n)
    mesh = meshio.Mesh(
        np.asarray(points_m) * 1e3,
        [("tetra", np.asarray(tets, dtype=np.int64))],
        point_data=point_data,
        cell_data={
            "cauchy_stress_Pa": [np.asarray(cauchy_pa)],
            "von_mises_Pa": [von_mises(cauchy_pa)],
            "strain_energy_density_J_m3": [np.asarray(energy_density)],
            "volume_ratio": [np.asarray(volume_ratio)],
        },
    )
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.vtu")
    meshio.write(tmp, mesh, file_format="vtu")
    os.replace(tmp, path)
    return path


def write_pvd(path: str | Path, frames: list[tuple[float, str]]) -> Path:
    """The ParaView collection index: one ``DataSet`` per ``(time [s], file relative to the
    PVD)``, so ParaView's time axis shows physical time. Atomic."""
    lines = ['<?xml version="1.0"?>',
             '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">',
             "  <Collection>"]
    for t, file in frames:
        lines.append(f'    <DataSet timestep="{t:.9g}" group="" part="0" file={quoteattr(file)}/>')
    lines += ["  </Collection>", "</VTKFile>", ""]
    return write_atomic(path, "\n".join(lines))


def read_pvd(path: str | Path) -> list[tuple[float, str]]:
    """``(time [s], file)`` entries of a PVD index."""
    import xml.etree.ElementTree as ET

    root = ET.parse(path).getroot()
    return [(float(d.get("timestep", "nan")), str(d.get("file"))) for d in root.iter("DataSet")]
