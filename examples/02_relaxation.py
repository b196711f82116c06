"""Step-stretch relaxation of liver tissue: the stress follows the Prony series.

Fung's quasi-linear viscoelasticity with the paper's liver series G(t) = 0.3461 +
0.5054 exp(-t/0.5784) + 0.1485 exp(-t/6.8863): a cube held at 20% stretch from t = 0 relaxes
its axial stress as sigma(t) = G(t) sigma(0+), whatever the time step, because the internal
variables are updated with the exact exponential recurrence.
"""

from __future__ import annotations

import numpy as np

import viscera as vc


def relax(dt: float, t_end: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """Times [s] and sigma_xx(t)/sigma_xx(0+) for a relaxation test with time step ``dt`` [s]."""
    mesh = vc.Mesh.box_grid([2, 2, 2], [1.0, 1.0, 1.0])
    x = mesh.points
    on = lambda axis, value: np.flatnonzero(np.isclose(x[:, axis], value)).tolist()  # noqa: E731
    model = vc.Model(
        mesh,
        vc.Material.liver(),
        prony=vc.Prony.liver(),
        dirichlet=[
            vc.Dirichlet(on(0, 0.0), "x"),
            vc.Dirichlet(on(1, 0.0), "y"),
            vc.Dirichlet(on(2, 0.0), "z"),
            vc.Dirichlet(on(0, 1.0), "x", [0.2, 0.0, 0.0], vc.TimeFunction.step(0.0)),
        ],
    )
    state = model.new_state()
    solver = vc.Solver()
    solver.quasi_static(model, state, 0.0, dt)  # instantaneous response at t = 0+
    sigma0 = model.fields(state)["cauchy"][:, 0].mean()
    times, ratios = [0.0], [1.0]
    while state.time < t_end - 1e-9:
        solver.quasi_static(model, state, min(t_end, state.time + dt), dt)
        times.append(state.time)
        ratios.append(model.fields(state)["cauchy"][:, 0].mean() / sigma0)
    return np.array(times), np.array(ratios)


def main() -> float:
    """Prints sigma/sigma0 against G(t) for two step sizes; returns the largest relative error."""
    g = vc.Prony.liver()
    worst = 0.0
    for dt in (0.1, 2.0):
        t, r = relax(dt)
        exact = np.array([g.relaxation(ti) for ti in t])
        err = float(np.max(np.abs(r / exact - 1.0)))
        worst = max(worst, err)
        samples = [k for k in range(len(t)) if np.isclose(t[k], [0.0, 1.0, 2.0, 10.0, 30.0]).any()]
        print(f"dt = {dt:g} s: max |sigma/sigma0 / G(t) - 1| = {100 * err:.3f}%")
        for k in samples:
            print(f"   t = {t[k]:5.1f} s   sigma/sigma0 = {r[k]:.4f}   G(t) = {exact[k]:.4f}")
    return worst


if __name__ == "__main__":
    main()
