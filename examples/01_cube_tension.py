"""Uniaxial stretch of a cube of liver tissue against the incompressible closed form.

The founding paper's liver law W = sum_i C_i0 (I1 - 3)^i (Nava et al. 2008) under incompressible
uniaxial stress has the Cauchy stress sigma = 2 (l^2 - 1/l) sum_i i C_i0 (I1 - 3)^(i-1),
I1 = l^2 + 2/l. A unit cube with symmetry planes on three faces is stretched to l with the
locking-free tetrahedron; with kappa = 1e4 mu the finite-element stress is within 0.3% of the
formula (the remaining difference is the material's slight compressibility).
"""

from __future__ import annotations

import numpy as np

import viscera as vc

LIVER = np.array(vc.LIVER_COEFFICIENTS_PA)  # C10..C50 [Pa], the founding paper's liver


def closed_form(stretch: float) -> float:
    """Incompressible uniaxial Cauchy stress [Pa] of the liver law at ``stretch``."""
    i1 = stretch**2 + 2.0 / stretch
    return 2.0 * (stretch**2 - 1.0 / stretch) * sum((i + 1) * c * (i1 - 3.0) ** i for i, c in enumerate(LIVER))


def simulate(stretch: float, kappa_over_mu: float = 1e4) -> float:
    """Mean Cauchy sigma_xx [Pa] of the cube stretched to ``stretch``."""
    mesh = vc.Mesh.box_grid([3, 3, 3], [1.0, 1.0, 1.0])
    x = mesh.points
    on = lambda axis, value: np.flatnonzero(np.isclose(x[:, axis], value)).tolist()  # noqa: E731
    material = vc.Material.reduced_polynomial(LIVER.tolist(), kappa=kappa_over_mu * 2 * LIVER[0])
    model = vc.Model(
        mesh,
        material,
        element="tet4anp",
        dirichlet=[
            vc.Dirichlet(on(0, 0.0), "x"),
            vc.Dirichlet(on(1, 0.0), "y"),
            vc.Dirichlet(on(2, 0.0), "z"),
            vc.Dirichlet(on(0, 1.0), "x", [stretch - 1.0, 0.0, 0.0]),
        ],
    )
    state = model.new_state()
    vc.Solver(rtol=1e-11).static(model, state, n_steps=8)
    return float(model.fields(state)["cauchy"][:, 0].mean())


def main() -> list[tuple[float, float, float]]:
    """Prints and returns (stretch, FE stress, closed form) rows [Pa]."""
    rows = []
    print(f"{'stretch':>8} {'viscera [kPa]':>14} {'closed form [kPa]':>18} {'diff':>8}")
    for stretch in (0.8, 1.2, 1.5):
        fe, exact = simulate(stretch), closed_form(stretch)
        rows.append((stretch, fe, exact))
        print(f"{stretch:8.2f} {fe / 1e3:14.4f} {exact / 1e3:18.4f} {100 * (fe / exact - 1):7.3f}%")
    return rows


if __name__ == "__main__":
    main()
