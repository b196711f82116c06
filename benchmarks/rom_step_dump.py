"""Writes a reduced model's haptic-step inputs as plain text for the Rust example
``crates/viscera-core/examples/rom_step_count.rs`` (instruction counts under callgrind and wall
medians of the step, without Python in the measured process).

Usage::

    python benchmarks/rom_step_dump.py MODEL.vrom OUT.txt [--patch K]

A global hyper-reduced model (operator "hyper") is written with its basis, sampled entities and
coverage. A patched model (operator "patched") is written as the patch ``K`` (default: the patch
whose centre is highest, z largest, where the example presses) and its neighbours, with the
neighbour table restricted to them: the steps of the example never leave patch ``K``, so it steps
exactly what the whole patched model steps there, and it loads in a second instead of a minute.

Format: one ``key values...`` line each (floats written with ``repr``, exact round trip): the
mesh (``points``, ``tets``, ``fixed``), the runtime's surface (``surface_nodes``,
``surface_triangles``), then per patch a ``patch`` line followed by its ``basis`` (3n x r,
row-major), ``elements``, ``element_weights``, ``nodes``, ``node_weights`` and ``neighbours``;
a patched file ends with ``centres``, ``spacing`` and ``hysteresis``, a hyper file with
``coverage`` when the model has one. The material is the default liver (the example checks the
file's law name).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from viscera.rom.reduced_model import ReducedModel


def _line(fh, key: str, values) -> None:
    """One ``key v1 v2 ...`` line (floats by repr, so they read back bit for bit)."""
    flat = np.asarray(values).ravel()
    fmt = repr if flat.dtype.kind == "f" else str
    fh.write(key + " " + " ".join(fmt(v.item()) for v in flat) + "\n")


def main() -> None:
    """Parses the command line and writes the dump."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", type=Path, help="a .vrom file (operator hyper or patched)")
    ap.add_argument("out", type=Path, help="text file to write")
    ap.add_argument("--patch", type=int, default=None, help="patched model: the patch to press (default: highest centre)")
    a = ap.parse_args()
    m = ReducedModel.load(a.model)
    if m.material.get("name") != "liver":
        raise SystemExit(f"{a.model}: material {m.material.get('name')!r}; the example builds the default liver only")
    nodes = m.runtime_nodes()
    with open(a.out, "w") as fh:
        _line(fh, "operator", np.array([0 if m.operator == "hyper" else 1]))
        _line(fh, "points", np.asarray(m.points, np.float64))
        _line(fh, "tets", np.asarray(m.tets, np.int64))
        _line(fh, "fixed", np.asarray(m.fixed, np.int64))
        _line(fh, "surface_nodes", nodes)
        _line(fh, "surface_triangles", np.asarray(m.surface_triangles, np.int64))
        if m.operator == "hyper":
            h = m.hyper
            _line(fh, "patch", np.array([m.basis.shape[1]]))
            _line(fh, "basis", np.asarray(m.basis, np.float64))
            for k in ("elements", "element_weights", "nodes", "node_weights"):
                _line(fh, k, np.asarray(h[k]))
            _line(fh, "neighbours", np.array([], np.int64))
            cov = h.get("coverage")
            if cov and "coverage_points" in h:
                _line(fh, "coverage_points", np.asarray(h["coverage_points"], np.float64))
                _line(fh, "coverage", np.array([cov["radius_m"], cov["max_depth_m"], cov["max_force_n"],
                                                cov.get("base_error", 0.01)], np.float64))
        elif m.operator == "patched":
            p = m.patched
            centres = np.asarray(p["centres"], np.float64)
            bo, ids = np.asarray(p["neighbour_offsets"]), np.asarray(p["neighbour_ids"])
            k0 = int(np.argmax(centres[:, 2])) if a.patch is None else a.patch
            keep = [k0] + [int(j) for j in ids[bo[k0]:bo[k0 + 1]]]
            where = {k: i for i, k in enumerate(keep)}
            eo, no = np.asarray(p["element_offsets"]), np.asarray(p["node_offsets"])
            for k in keep:
                basis = np.asarray(m.patch_basis(k), np.float64)
                _line(fh, "patch", np.array([basis.shape[1], k]))
                _line(fh, "basis", basis)
                _line(fh, "elements", np.asarray(p["elements"][eo[k]:eo[k + 1]]))
                _line(fh, "element_weights", np.asarray(p["element_weights"][eo[k]:eo[k + 1]]))
                _line(fh, "nodes", np.asarray(p["nodes"][no[k]:no[k + 1]]))
                _line(fh, "node_weights", np.asarray(p["node_weights"][no[k]:no[k + 1]]))
                _line(fh, "neighbours", np.array([where[int(j)] for j in ids[bo[k]:bo[k + 1]] if int(j) in where], np.int64))
            _line(fh, "centres", centres[keep])
            _line(fh, "spacing", np.array([float(p["spacing_m"])]))
            _line(fh, "hysteresis", np.array([float(p.get("hysteresis", 0.25))]))
        else:
            raise SystemExit(f"{a.model}: operator {m.operator!r}; the example steps hyper or patched models")
    print(f"wrote {a.out} ({m.operator}, {len(m.points)} nodes)")


if __name__ == "__main__":
    main()
