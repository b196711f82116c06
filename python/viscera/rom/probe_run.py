"""A native online model stepped through one probe case of a design (``probe_design.ProbeCase``).

The one owner of "replay a probe case on a runtime": the error check's calibration at build time
(:mod:`viscera.rom.error_calibration`) and ``benchmarks/rom_anywhere.py`` both step their models
through the case records with :func:`run_probe_case`, so what the build calibrates on is exactly
what the benchmark measures.

A depth-controlled case presses the sphere along the case's inward normal to each recorded depth
(``ProbeCase.probe_centre``) with penalty stiffness ``k``; a force-controlled case spreads its
force over the free surface nodes of its patch (``probe_design.patch_weights``, the same spread as
the full-model reference) as a surface force, with no probe.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from viscera.rom import probe_design as pd

__all__ = ["ProbeRecord", "run_probe_case", "case_loads"]


@dataclass
class ProbeRecord:
    """One recorded step of a case: its time ``t`` [s], load value ``value`` (depth [m] or force
    [N]), the field ``u`` ``(n, 3)`` [m] and the runtime's step output ``out``."""

    t: float
    value: float
    u: NDArray[np.float64]
    out: dict[str, Any] = field(repr=False)


def case_loads(problem: Any, case: pd.ProbeCase, protocol: pd.ProbeProtocol, value: float, k: float,
               u_shape: tuple[int, int]) -> dict[str, Any]:
    """The loads of ``case`` at load value ``value`` as keyword arguments of
    ``viscera._core.ErrorCheck.estimate``: the probe (centre, radius, stiffness ``k`` [N/m]) of a
    depth-controlled case, or the nodal forces ``(n, 3)`` [N] of a force-controlled one."""
    if case.control == "depth":
        return {"probe": case.probe_centre(float(value), protocol.radius_m).tolist(), "radius": protocol.radius_m,
                "stiffness": k}
    nodes, w = pd.patch_weights(problem, np.asarray(case.point), protocol.radius_m)
    f = np.zeros(u_shape)
    f[nodes] = -np.asarray(w)[:, None] * float(value) * np.asarray(case.normal)
    return {"nodal_forces": f}


def run_probe_case(runtime: Any, problem: Any, case: pd.ProbeCase, protocol: pd.ProbeProtocol, k: float, *,
                   on_record: Callable[[ProbeRecord], None] | None = None) -> tuple[dict[str, NDArray], list[float]]:
    """Steps ``runtime`` (the ``ReducedRuntime`` step API: ``new_state``, ``step``,
    ``displacement``, ``surface_nodes``) from rest through every step of ``case``.

    Args:
        runtime: the online model.
        problem: the ``OrganProblem`` it belongs to (mesh, surface: the force-controlled spread).
        case: the probe case.
        protocol: its ramp and hold schedule and probe radius.
        k: the probe's penalty stiffness [N/m] (depth control).
        on_record: called at every recorded step (e.g. the error check of that state).

    Returns:
        ``(records, step_seconds)``: ``displacements`` ``(R, 3n)`` [m], ``probe_force`` ``(R, 3)``
        [N] (the contact force, or the applied force under force control), ``probe_displacement``
        ``(R, 3)`` [m] (the patch-weighted displacement of the case's nodes), and where the
        runtime's indicator estimated a step in contact, ``error_estimate`` and ``error_flag``;
        and the wall time of every step [s] (the step call alone).
    """
    nodes, w = pd.patch_weights(problem, np.asarray(case.point), protocol.radius_m)
    rows = np.asarray(runtime.surface_nodes, dtype=np.int64)
    pos = {int(a): i for i, a in enumerate(rows)}
    state = runtime.new_state()
    U, F, W, E, FL, dts = [], [], [], [], [], []
    t_prev = 0.0
    for t, v, recorded in zip(*protocol.steps(case)):
        if case.control == "depth":
            c = time.perf_counter()
            out = runtime.step(state, case.probe_centre(float(v), protocol.radius_m).tolist(), float(t - t_prev),
                               radius=protocol.radius_m, stiffness=k)
            dts.append(time.perf_counter() - c)
            force = np.asarray(out["probe_force"])
        else:
            sf = np.zeros((rows.size, 3))
            for a, wa in zip(nodes, w):
                sf[pos[int(a)]] = -wa * v * np.asarray(case.normal)
            c = time.perf_counter()
            out = runtime.step(state, None, float(t - t_prev), surface_force=sf)
            dts.append(time.perf_counter() - c)
            force = v * np.asarray(case.normal)
        t_prev = float(t)
        if recorded:
            u = np.asarray(runtime.displacement(state)).reshape(-1, 3)
            U.append(u.ravel())
            F.append(force)
            W.append(w @ u[nodes])
            # None without an indicator; the runtime estimates only a step with probe contacts
            # (a force-controlled push has no probe: its 0 is no estimate)
            est = out.get("error_estimate")
            E.append(np.nan if est is None or not out.get("contacts", 0) else float(est))
            FL.append(bool(out.get("error_flag", False)))
            if on_record is not None:
                on_record(ProbeRecord(float(t), float(v), u, out))
    res: dict[str, NDArray] = {"displacements": np.array(U), "probe_force": np.array(F),
                               "probe_displacement": np.array(W)}
    if np.isfinite(E).any():
        res["error_estimate"] = np.array(E)
        res["error_flag"] = np.array(FL)
    return res, dts
