//! Generic stress and tangent machinery for isotropic laws written in invariants of C.
//!
//! A law supplies the derivatives of its energy with respect to the invariants; this module turns
//! them into S = 2 dW/dC and D = dS/dE = 4 d^2W/dC dC (Holzapfel, *Nonlinear Solid Mechanics*,
//! 2000, ch. 6: isotropic hyperelastic materials and the elasticity tensor). Isochoric laws W(Ibar1, Ibar2) go through [`isochoric_to_invariant`]
//! first, so each law only writes a scalar function of two variables and its derivatives.
//!
//! Fourth-order tensors are stored as 6 x 6 Voigt matrices in the order [11, 22, 33, 12, 23, 13]
//! with D[(a, b)] = D_IJKL for a = (I, J), b = (K, L): the tensor component, no factors of 2
//! (the factor for engineering shear strain goes with the strain vector, not the matrix).
//! Everything here is fixed-size and allocation-free.

use super::{ElasticResponse, Mat3, Mat6};
use nalgebra::Vector6;

/// The (I, J) index pair of each Voigt slot, order [11, 22, 33, 12, 23, 13].
pub const VOIGT: [(usize, usize); 6] = [(0, 0), (1, 1), (2, 2), (0, 1), (1, 2), (0, 2)];

/// Tensor components of a symmetric 3 x 3 matrix in Voigt order, no factors:
/// [A11, A22, A33, A12, A23, A13].
#[inline]
pub fn to_voigt(a: &Mat3) -> Vector6<f64> {
    Vector6::new(a[(0, 0)], a[(1, 1)], a[(2, 2)], a[(0, 1)], a[(1, 2)], a[(0, 2)])
}

/// Dyadic product (A ⊗ B)_IJKL = A_IJ B_KL of two symmetric tensors, in Voigt form.
#[inline]
pub fn outer(a: &Mat3, b: &Mat3) -> Mat6 {
    to_voigt(a) * to_voigt(b).transpose()
}

/// Symmetrised product (A ⊙ A)_IJKL = (A_IK A_JL + A_IL A_JK) / 2 of a symmetric tensor, in Voigt
/// form. With A = C^-1 it is the derivative of the inverse: dC^-1/dC = -C^-1 ⊙ C^-1
/// (Holzapfel 2000, ch. 6).
///
/// The symmetrisation gives the result both minor symmetries; A ⊙ A also has the major one.
/// With A = I it is the fourth-order symmetric identity II = diag(1, 1, 1, 1/2, 1/2, 1/2).
#[inline]
pub fn sym_product(a: &Mat3) -> Mat6 {
    let mut d = Mat6::zeros();
    for (p, &(i, j)) in VOIGT.iter().enumerate() {
        for (q, &(k, l)) in VOIGT.iter().enumerate().skip(p) {
            let v = 0.5 * (a[(i, k)] * a[(j, l)] + a[(i, l)] * a[(j, k)]);
            d[(p, q)] = v;
            d[(q, p)] = v;
        }
    }
    d
}

/// Principal invariants of C and its inverse, computed once per evaluation.
///
/// I1 = tr C, I2 = [(tr C)^2 - tr C^2]/2 = tr cof C, I3 = det C = J^2 (Holzapfel 2000, ch. 6).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Invariants {
    /// The right Cauchy-Green tensor C (symmetric).
    pub c: Mat3,
    /// C^-1.
    pub c_inv: Mat3,
    /// I1 = tr C.
    pub i1: f64,
    /// I2 = tr cof C.
    pub i2: f64,
    /// I3 = det C.
    pub i3: f64,
}

impl Invariants {
    /// Invariants of a symmetric C with det C > 0. C^-1 = cof(C)^T / det C is formed from the
    /// cofactors directly, which also gives I2 = tr cof C without cancellation. For a singular C the
    /// inverse holds infinities or NaN; there is no panic.
    #[inline]
    pub fn new(c: &Mat3) -> Self {
        let cof = Mat3::new(
            c[(1, 1)] * c[(2, 2)] - c[(1, 2)] * c[(2, 1)],
            c[(1, 2)] * c[(2, 0)] - c[(1, 0)] * c[(2, 2)],
            c[(1, 0)] * c[(2, 1)] - c[(1, 1)] * c[(2, 0)],
            c[(0, 2)] * c[(2, 1)] - c[(0, 1)] * c[(2, 2)],
            c[(0, 0)] * c[(2, 2)] - c[(0, 2)] * c[(2, 0)],
            c[(0, 1)] * c[(2, 0)] - c[(0, 0)] * c[(2, 1)],
            c[(0, 1)] * c[(1, 2)] - c[(0, 2)] * c[(1, 1)],
            c[(0, 2)] * c[(1, 0)] - c[(0, 0)] * c[(1, 2)],
            c[(0, 0)] * c[(1, 1)] - c[(0, 1)] * c[(1, 0)],
        );
        let i3 = c[(0, 0)] * cof[(0, 0)] + c[(0, 1)] * cof[(0, 1)] + c[(0, 2)] * cof[(0, 2)];
        Invariants {
            c: *c,
            c_inv: cof.transpose() / i3,
            i1: c.trace(),
            i2: cof.trace(),
            i3,
        }
    }

    /// Isochoric invariants (Ibar1, Ibar2) = (I3^-1/3 I1, I3^-2/3 I2) (Holzapfel 2000, ch. 6:
    /// the multiplicative split F = J^1/3 Fbar).
    #[inline]
    pub fn isochoric(&self) -> (f64, f64) {
        let s = self.i3.cbrt().recip();
        (s * self.i1, s * s * self.i2)
    }
}

/// Value, gradient and Hessian of an energy with respect to N scalar arguments.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnergyDerivatives<const N: usize> {
    /// The energy \[Pa\].
    pub value: f64,
    /// First derivatives dW/dx_i.
    pub first: [f64; N],
    /// Second derivatives d^2W/dx_i dx_j (symmetric).
    pub second: [[f64; N]; N],
}

/// Derivatives of Psi(I1, I2, I3).
pub type InvariantDerivatives = EnergyDerivatives<3>;
/// Derivatives of Wbar(Ibar1, Ibar2).
pub type IsochoricDerivatives = EnergyDerivatives<2>;

/// Volumetric stress and tangent from U'(J) and U''(J) (Holzapfel 2000, ch. 6,
/// decoupled volumetric response):
///
/// S_vol = J U' C^-1,
/// D_vol = (J U' + J^2 U'') C^-1 ⊗ C^-1 - 2 J U' C^-1 ⊙ C^-1.
///
/// `j` is passed separately from `c` so a mixed element can supply its own (e.g. node-averaged)
/// volume ratio; C^-1 is always that of `c`. With j = sqrt(det c) this is exactly 2 dU/dC and its
/// derivative.
#[inline]
pub fn volumetric_stress_tangent(c: &Mat3, j: f64, du: f64, ddu: f64) -> (Mat3, Mat6) {
    let c_inv = Invariants::new(c).c_inv;
    let p = j * du;
    let stress = c_inv * p;
    let tangent = outer(&c_inv, &c_inv) * (p + j * j * ddu) - sym_product(&c_inv) * (2.0 * p);
    (stress, tangent)
}

/// S and D from the derivatives Psi_i, Psi_ij of an energy Psi(I1, I2, I3) (Holzapfel 2000,
/// ch. 6, stress and elasticity tensor in terms of invariants):
///
/// S = 2 sum_i Psi_i dI_i/dC,
/// D = 4 (sum_ij Psi_ij dI_i/dC ⊗ dI_j/dC + sum_i Psi_i d^2I_i/dC^2),
///
/// with dI1/dC = I, dI2/dC = I1 I - C, dI3/dC = I3 C^-1, d^2I1/dC^2 = 0,
/// d^2I2/dC^2 = I ⊗ I - II, d^2I3/dC^2 = I3 (C^-1 ⊗ C^-1 - C^-1 ⊙ C^-1).
#[inline]
pub fn invariant_stress_tangent(inv: &Invariants, psi: &InvariantDerivatives) -> (Mat3, Mat6) {
    let id = Mat3::identity();
    let g = [id, id * inv.i1 - inv.c, inv.c_inv * inv.i3];
    let gv = [to_voigt(&g[0]), to_voigt(&g[1]), to_voigt(&g[2])];
    let [p1, p2, p3] = psi.first;

    let stress = (g[0] * p1 + g[1] * p2 + g[2] * p3) * 2.0;

    // sum_ij Psi_ij g_i g_j^T, symmetric because Psi_ij is: add the upper triangle once, mirrored.
    let h = &psi.second;
    let mut tangent = Mat6::zeros();
    for i in 0..3 {
        tangent += gv[i] * gv[i].transpose() * h[i][i];
        for j in (i + 1)..3 {
            let x = gv[i] * gv[j].transpose() * (0.5 * (h[i][j] + h[j][i]));
            tangent += x + x.transpose();
        }
    }
    if p2 != 0.0 {
        // I ⊗ I - II: normal block 1 - delta_ab (zero diagonal), -1/2 on the shear diagonal.
        let mut d2 = Mat6::zeros();
        for a in 0..3 {
            for b in 0..3 {
                d2[(a, b)] = if a == b { 0.0 } else { 1.0 };
            }
            d2[(a + 3, a + 3)] = -0.5;
        }
        tangent += d2 * p2;
    }
    if p3 != 0.0 {
        tangent += (outer(&inv.c_inv, &inv.c_inv) - sym_product(&inv.c_inv)) * (p3 * inv.i3);
    }
    (stress, tangent * 4.0)
}

/// Chain rule from an isochoric energy Wbar(Ibar1, Ibar2) to Psi(I1, I2, I3) = Wbar(Ibar1(I1, I3),
/// Ibar2(I2, I3)), with Ibar1 = I3^-1/3 I1 and Ibar2 = I3^-2/3 I2 (Holzapfel 2000, ch. 6):
///
/// dIbar1/dI1 = I3^-1/3,          dIbar1/dI3 = -Ibar1 / (3 I3),
/// dIbar2/dI2 = I3^-2/3,          dIbar2/dI3 = -2 Ibar2 / (3 I3),
/// d^2Ibar1/dI1 dI3 = -I3^-4/3 / 3,   d^2Ibar1/dI3^2 = 4 Ibar1 / (9 I3^2),
/// d^2Ibar2/dI2 dI3 = -2 I3^-5/3 / 3, d^2Ibar2/dI3^2 = 10 Ibar2 / (9 I3^2),
///
/// Psi_i = sum_a Wbar_a dIbar_a/dI_i,
/// Psi_ij = sum_ab Wbar_ab dIbar_a/dI_i dIbar_b/dI_j + sum_a Wbar_a d^2Ibar_a/dI_i dI_j.
///
/// `wbar` must be evaluated at `inv.isochoric()`.
#[inline]
pub fn isochoric_to_invariant(inv: &Invariants, wbar: &IsochoricDerivatives) -> InvariantDerivatives {
    let s1 = inv.i3.cbrt().recip(); // I3^-1/3
    let s2 = s1 * s1; // I3^-2/3
    let (ib1, ib2) = (s1 * inv.i1, s2 * inv.i2);
    let r3 = inv.i3.recip();

    // a[k][i] = dIbar_k / dI_i
    let a = [[s1, 0.0, -ib1 * r3 / 3.0], [0.0, s2, -2.0 * ib2 * r3 / 3.0]];
    // Second derivatives of Ibar1 (nonzero: 13, 33) and Ibar2 (nonzero: 23, 33).
    let b1_13 = -s1 * r3 / 3.0;
    let b1_33 = 4.0 * ib1 * r3 * r3 / 9.0;
    let b2_23 = -2.0 * s2 * r3 / 3.0;
    let b2_33 = 10.0 * ib2 * r3 * r3 / 9.0;

    let [w1, w2] = wbar.first;
    let w = &wbar.second;
    let mut first = [0.0; 3];
    let mut second = [[0.0; 3]; 3];
    for i in 0..3 {
        first[i] = w1 * a[0][i] + w2 * a[1][i];
        for j in 0..3 {
            let mut v = 0.0;
            for (k, ak) in a.iter().enumerate() {
                for (l, al) in a.iter().enumerate() {
                    v += w[k][l] * ak[i] * al[j];
                }
            }
            second[i][j] = v;
        }
    }
    second[0][2] += w1 * b1_13;
    second[2][0] += w1 * b1_13;
    second[1][2] += w2 * b2_23;
    second[2][1] += w2 * b2_23;
    second[2][2] += w1 * b1_33 + w2 * b2_33;
    InvariantDerivatives {
        value: wbar.value,
        first,
        second,
    }
}

/// Full response of an energy Psi(I1, I2, I3): `psi` receives the invariants of `c` and returns the
/// energy with its derivatives; stress and tangent follow from [`invariant_stress_tangent`].
#[inline]
pub fn invariant_response(c: &Mat3, psi: impl FnOnce(&Invariants) -> InvariantDerivatives) -> ElasticResponse {
    let inv = Invariants::new(c);
    let d = psi(&inv);
    let (stress, tangent) = invariant_stress_tangent(&inv, &d);
    ElasticResponse {
        energy: d.value,
        stress,
        tangent,
    }
}

/// Full response of an isochoric energy Wbar(Ibar1, Ibar2): `wbar` receives (Ibar1, Ibar2) and
/// returns the energy with its derivatives; the chain rule [`isochoric_to_invariant`] and
/// [`invariant_stress_tangent`] do the rest.
#[inline]
pub fn isochoric_response(c: &Mat3, wbar: impl FnOnce(f64, f64) -> IsochoricDerivatives) -> ElasticResponse {
    let inv = Invariants::new(c);
    let (ib1, ib2) = inv.isochoric();
    let d = isochoric_to_invariant(&inv, &wbar(ib1, ib2));
    let (stress, tangent) = invariant_stress_tangent(&inv, &d);
    ElasticResponse {
        energy: d.value,
        stress,
        tangent,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spd() -> Mat3 {
        let f = Mat3::new(1.3, 0.2, -0.1, 0.05, 0.9, 0.3, -0.15, 0.1, 1.1);
        f.transpose() * f
    }

    #[test]
    fn sym_product_matches_index_formula_for_all_index_orders() {
        let a = spd();
        let d = sym_product(&a);
        // Voigt slot of an arbitrary (I, J) pair.
        let slot = |i: usize, j: usize| VOIGT.iter().position(|&(p, q)| (p, q) == (i.min(j), i.max(j))).unwrap();
        for i in 0..3 {
            for j in 0..3 {
                for k in 0..3 {
                    for l in 0..3 {
                        let exact = 0.5 * (a[(i, k)] * a[(j, l)] + a[(i, l)] * a[(j, k)]);
                        assert!((d[(slot(i, j), slot(k, l))] - exact).abs() < 1e-14);
                    }
                }
            }
        }
        let ii = sym_product(&Mat3::identity());
        assert_eq!(ii, Mat6::from_diagonal(&Vector6::new(1.0, 1.0, 1.0, 0.5, 0.5, 0.5)));
    }

    #[test]
    fn invariants_match_definitions() {
        let c = spd();
        let inv = Invariants::new(&c);
        assert!((inv.i3 - c.determinant()).abs() < 1e-13);
        assert!((inv.i2 - 0.5 * (c.trace().powi(2) - (c * c).trace())).abs() < 1e-13);
        assert!((inv.c_inv * c - Mat3::identity()).norm() < 1e-13);
    }

    #[test]
    fn chain_rule_matches_finite_differences() {
        // Wbar = Ibar1^2 Ibar2 + Ibar2^3 exercises every term of the chain rule.
        let wbar = |x: f64, y: f64| IsochoricDerivatives {
            value: x * x * y + y * y * y,
            first: [2.0 * x * y, x * x + 3.0 * y * y],
            second: [[2.0 * y, 2.0 * x], [2.0 * x, 6.0 * y]],
        };
        // Psi derivatives at arbitrary (I1, I2, I3); c and c_inv are not used by the chain rule.
        let base = Invariants::new(&spd());
        let psi = |x: [f64; 3]| {
            let inv = Invariants {
                i1: x[0],
                i2: x[1],
                i3: x[2],
                ..base
            };
            let (b1, b2) = inv.isochoric();
            isochoric_to_invariant(&inv, &wbar(b1, b2))
        };
        let x = [base.i1, base.i2, base.i3];
        let d = psi(x);
        let h = 1e-5;
        for i in 0..3 {
            let (mut xp, mut xm) = (x, x);
            xp[i] += h;
            xm[i] -= h;
            let (dp, dm) = (psi(xp), psi(xm));
            let fd = (dp.value - dm.value) / (2.0 * h);
            assert!((fd - d.first[i]).abs() < 1e-7 * fd.abs().max(1.0), "first {i}");
            for j in 0..3 {
                let fd2 = (dp.first[j] - dm.first[j]) / (2.0 * h);
                assert!(
                    (fd2 - d.second[i][j]).abs() < 1e-6 * fd2.abs().max(1.0),
                    "second {i}{j}"
                );
            }
        }
    }
}
