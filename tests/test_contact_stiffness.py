"""The default penalty stiffness, k = 20 k_patch with k_patch the organ's stiffness under a 6 mm
footprint, measured on the shipped liver model (reduced and full): at 1 N the penetration of the
tool into the deformed surface is a small fraction of its radius, and the force agrees with the
previous default (50 x one node's stiffness in its softest direction) within the penalty error,
the difference of the two penetrations over the indentation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sps
import scipy.sparse.linalg as spla

import viscera.rom
from viscera.realtime import FullRuntime
from viscera.rom.reduced_model import ReducedModel
from viscera.viewer.sources import full_problem

R = 0.006
SHIPPED = Path(viscera.rom.__file__).parent / "shipped" / "liver_l-1.vrom"
#: Largest penetration at 1 N as a fraction of the tool radius.
MAX_PENETRATION = 0.1


@pytest.fixture(scope="module")
def liver():
    model = ReducedModel.load(SHIPPED)
    rt = model.runtime()
    full = FullRuntime(full_problem(model).model(viscoelastic=True), rt.surface_nodes)
    return model, rt, full


def press_point(rt) -> tuple[np.ndarray, np.ndarray]:
    """The highest surface node of the organ and its outward (area-weighted) normal."""
    x = rt.reference_surface
    tris = rt.surface_triangles
    i = int(np.argmax(x[:, 2]))
    n = np.zeros(3)
    for t in tris[np.any(tris == i, axis=1)]:
        n += np.cross(x[t[1]] - x[t[0]], x[t[2]] - x[t[0]])
    return x[i], n / np.linalg.norm(n)


def push(runtime, depth: float, stiffness: float) -> dict:
    """The sphere pressed ``depth`` [m] into the undeformed surface at the press point, from rest
    in steps of at most 0.5 mm (1 ms each: the instantaneous response), so Newton follows it."""
    x, n = press_point(runtime)
    state = runtime.new_state()
    steps = max(1, int(np.ceil(depth / 0.5e-3)))
    for k in range(1, steps + 1):
        out = runtime.step(state, x + (R - depth * k / steps) * n, 1e-3, radius=R, stiffness=stiffness)
    return out


def depth_for(runtime, stiffness: float, force: float = 1.0) -> float:
    """The depth [m] at which the push gives about ``force`` [N] (two secant steps)."""
    d = 2e-3
    for _ in range(3):
        f = np.linalg.norm(push(runtime, d, stiffness)["probe_force"])
        d = min(d * (force / max(f, 1e-9)) ** 0.8, 0.02)  # damped: the organ stiffens with depth
    return d


def old_reduced_default(model, rt) -> float:
    """The previous default of a reduced model: 50 x the median surface node stiffness in its
    softest direction, 1 / max_d (B_i K_r^-1 B_i^T)_dd (K_r the tangent at rest)."""
    _, k_r = rt.reduced_force(np.zeros(rt.n_modes))
    basis = np.asarray(model.basis).reshape(3 * rt.n_nodes, rt.n_modes)
    kinv = np.linalg.inv(k_r)
    ks = []
    for a in rt.surface_nodes:
        b = basis[3 * a:3 * a + 3]
        if np.abs(b).max() > 0:
            ks.append(1.0 / np.max(np.diag(b @ kinv @ b.T)))
    return 50.0 * float(np.sort(ks)[len(ks) // 2])


def old_full_default(full, fixed) -> float:
    """The previous default of the full model: 50 x the median over 12 surface nodes spread
    over the list of 1 / max_d C_dd, C the compliance of the initial tangent."""
    model = full.model
    n = full.n_nodes
    a = model.assemble(np.zeros((n, 3)))
    k = sps.csc_matrix((a["data"], a["indices"], a["indptr"]), shape=a["shape"])
    free = np.ones(3 * n, bool)
    free[(3 * np.asarray(fixed, dtype=np.int64)[:, None] + np.arange(3)).ravel()] = False
    lu = spla.splu(k[free][:, free].tocsc())
    where = -np.ones(3 * n, int)
    where[free] = np.arange(free.sum())
    movable = [s for s in full.surface_nodes if (where[3 * s:3 * s + 3] >= 0).any()]
    ks = []
    for j in range(12):
        node = movable[j * len(movable) // 12]
        worst = 0.0
        for d in range(3):
            f = where[3 * node + d]
            if f < 0:
                continue
            e = np.zeros(free.sum())
            e[f] = 1.0
            worst = max(worst, lu.solve(e)[f])
        ks.append(1.0 / worst)
    return 50.0 * float(np.sort(ks)[len(ks) // 2])


@pytest.mark.parametrize("which", ["reduced", "full"])
def test_penetration_at_1_newton_is_a_small_fraction_of_the_radius(liver, which):
    model, rt, full = liver
    runtime = rt if which == "reduced" else full
    k_new = runtime.default_contact_stiffness
    k_old = old_reduced_default(model, rt) if which == "reduced" else old_full_default(full, model.fixed)
    d = depth_for(runtime, k_new)
    new = push(runtime, d, k_new)
    old = push(runtime, d, k_old)
    f_new, f_old = np.linalg.norm(new["probe_force"]), np.linalg.norm(old["probe_force"])
    print(f"{which}: k_new {k_new:.4g} N/m (old {k_old:.4g}), depth {d * 1e3:.3f} mm, |F| {f_new:.4f} N "
          f"(old {f_old:.4f}), penetration {new['penetration'] * 1e3:.4f} mm = {new['penetration'] / R:.2%} of R "
          f"(old {old['penetration'] * 1e3:.4f} mm)")
    assert new["converged"] and old["converged"] and not new["tool_inside"]
    assert 0.8 < f_new < 1.25
    assert 0 < new["penetration"] <= MAX_PENETRATION * R
    # The penalty in series with the organ: F = k_org (depth - penetration) for either penalty,
    # so the two forces differ by the difference of the penetrations over the indentation.
    predicted = (d - old["penetration"]) / (d - new["penetration"])
    assert f_old / f_new == pytest.approx(predicted, rel=0.03)
    assert abs(f_old - f_new) / f_new <= 1.5 * abs(old["penetration"] - new["penetration"]) / d + 0.02
