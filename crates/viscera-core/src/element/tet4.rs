//! Total-Lagrangian linear tetrahedron (one integration point, exact for constant strain).
//!
//! F = sum_a x_a ⊗ dN_a/dX,  C = F^T F,  E = (C - I)/2.
//! Internal force  f_a = V0 F S dN_a/dX.
//! Tangent  K_ab = V0 [ B_a^T D B_b + (dN_a/dX · S dN_b/dX) I ]   (material + geometric part),
//! with B_a the 6 x 3 strain-displacement matrix of node a in Voigt order [11,22,33,12,23,13]
//! (Bathe, Finite Element Procedures, 1996, sec. 6.2.3; Bonet & Wood 2008, ch. 9).

use nalgebra::{SMatrix, SVector};

use crate::material::{Mat3, Mat6};

/// 12 x 12 element matrix (node-major: dof 3a + i).
pub(crate) type Mat12 = SMatrix<f64, 12, 12>;
/// 12-vector (node-major).
pub(crate) type Vec12 = SVector<f64, 12>;

/// Reference gradients of the four shape functions, dN_a/dX [1/m], and the reference volume.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Tet4Geometry {
    pub grad: [[f64; 3]; 4],
    pub vol0: f64,
}

impl Tet4Geometry {
    /// Computes dN_a/dX from the reference nodes: the rows of J^{-1} with J = [X1-X0, X2-X0, X3-X0]
    /// (columns), and dN_0 = -(dN_1 + dN_2 + dN_3).
    pub fn new(x: &[[f64; 3]; 4]) -> Self {
        let j = Mat3::from_fn(|i, k| x[k + 1][i] - x[0][i]);
        let vol0 = j.determinant() / 6.0;
        // The mesh has been validated (vol0 > 0), so J is invertible.
        let jinv = j.try_inverse().unwrap_or_else(Mat3::zeros);
        let mut grad = [[0.0; 3]; 4];
        for a in 1..4 {
            for i in 0..3 {
                grad[a][i] = jinv[(a - 1, i)];
            }
        }
        for i in 0..3 {
            grad[0][i] = -(grad[1][i] + grad[2][i] + grad[3][i]);
        }
        Self { grad, vol0 }
    }

    /// F = sum_a x_a ⊗ dN_a/dX for current nodal positions x.
    #[inline(always)]
    pub fn deformation_gradient(&self, x: &[[f64; 3]; 4]) -> Mat3 {
        let mut f = Mat3::zeros();
        for a in 0..4 {
            for i in 0..3 {
                for k in 0..3 {
                    f[(i, k)] += x[a][i] * self.grad[a][k];
                }
            }
        }
        f
    }

    /// Internal force V0 F S dN_a/dX and, when `d` is given, the tangent
    /// V0 [B^T D B + G] for a stress S and material tangent D at deformation F.
    #[inline]
    pub fn force_and_tangent(&self, f: &Mat3, s: &Mat3, d: Option<&Mat6>) -> (Vec12, Option<Mat12>) {
        let v0 = self.vol0;
        let mut force = Vec12::zeros();
        let fs = f * s;
        for a in 0..4 {
            let g = self.grad[a];
            for i in 0..3 {
                force[3 * a + i] = v0 * (fs[(i, 0)] * g[0] + fs[(i, 1)] * g[1] + fs[(i, 2)] * g[2]);
            }
        }
        let Some(d) = d else { return (force, None) };
        // B_a (6 x 3) per node: variation of the Green-Lagrange strain (engineering shear) with
        // the node's three displacements; then DB_a = D B_a. Plain arrays: the compiler keeps
        // them in registers and vectorises the small products.
        let ff = [
            [f[(0, 0)], f[(0, 1)], f[(0, 2)]],
            [f[(1, 0)], f[(1, 1)], f[(1, 2)]],
            [f[(2, 0)], f[(2, 1)], f[(2, 2)]],
        ];
        let mut dm = [[0.0f64; 6]; 6];
        for p in 0..6 {
            for q in 0..6 {
                dm[p][q] = d[(p, q)];
            }
        }
        let mut b = [[[0.0f64; 3]; 6]; 4];
        let mut db = [[[0.0f64; 3]; 6]; 4];
        for a in 0..4 {
            let g = self.grad[a];
            for k in 0..3 {
                let fk = ff[k];
                b[a][0][k] = fk[0] * g[0];
                b[a][1][k] = fk[1] * g[1];
                b[a][2][k] = fk[2] * g[2];
                b[a][3][k] = fk[0] * g[1] + fk[1] * g[0];
                b[a][4][k] = fk[1] * g[2] + fk[2] * g[1];
                b[a][5][k] = fk[0] * g[2] + fk[2] * g[0];
            }
            for p in 0..6 {
                let mut row = [0.0f64; 3];
                for q in 0..6 {
                    for k in 0..3 {
                        row[k] += dm[p][q] * b[a][q][k];
                    }
                }
                db[a][p] = row;
            }
        }
        // S dN_a for the geometric stiffness (dN_a . S dN_b) I.
        let mut sg = [[0.0f64; 3]; 4];
        for a in 0..4 {
            let ga = self.grad[a];
            for j in 0..3 {
                sg[a][j] = s[(0, j)] * ga[0] + s[(1, j)] * ga[1] + s[(2, j)] * ga[2];
            }
        }
        // K_ab = V0 (B_a^T D B_b + (dN_a . S dN_b) I) for a <= b; K_ba = K_ab^T (D and S are
        // symmetric).
        let mut k = Mat12::zeros();
        for a in 0..4 {
            for bn in a..4 {
                let gb = self.grad[bn];
                let gsg = sg[a][0] * gb[0] + sg[a][1] * gb[1] + sg[a][2] * gb[2];
                for i in 0..3 {
                    for j in 0..3 {
                        let mut v = 0.0;
                        for p in 0..6 {
                            v += b[a][p][i] * db[bn][p][j];
                        }
                        if i == j {
                            v += gsg;
                        }
                        v *= v0;
                        k[(3 * a + i, 3 * bn + j)] = v;
                        k[(3 * bn + j, 3 * a + i)] = v;
                    }
                }
            }
        }
        (force, Some(k))
    }
}

/// A 12 x 12 element matrix laid out for 4-wide SIMD: `k[a][i][j][b]` = K(3a + i, 3b + j), the
/// column node b innermost (the kernel computes all four column nodes of one entry at once).
pub(crate) type ElementMatrix = [[[[f64; 4]; 3]; 3]; 4];

/// A node-major 12 x 12 matrix in the [`ElementMatrix`] layout.
pub(crate) fn element_matrix_of(k: &Mat12) -> ElementMatrix {
    let mut out = [[[[0.0; 4]; 3]; 3]; 4];
    for a in 0..4 {
        for i in 0..3 {
            for j in 0..3 {
                for b in 0..4 {
                    out[a][i][j][b] = k[(3 * a + i, 3 * b + j)];
                }
            }
        }
    }
    out
}

/// Stress and tangent of a law written in I1 and I3 (plus a volumetric part and a history
/// stress), in the scalars of the spatial form (per unit reference volume):
///
/// S = 2 psi1 I + tau C^-1 + S_h,
/// D = c_uu I ⊗ I + c_uw (I ⊗ C^-1 + C^-1 ⊗ I) + c_ww C^-1 ⊗ C^-1 - 2 tau C^-1 ⊙ C^-1.
///
/// For Psi(I1, I3) scaled by gamma and a Kirchhoff pressure p = J U'(J) with q = J^2 U''(J):
/// psi1 = gamma Psi_1, tau = 2 gamma Psi_3 I3 + p, c_uu = 4 gamma Psi_11, c_uw = 4 gamma Psi_13 I3,
/// c_ww = 4 gamma (Psi_33 I3^2 + Psi_3 I3) + p + q (Holzapfel 2000, ch. 6, with
/// d^2 I3 / dC^2 = I3 (C^-1 ⊗ C^-1 - C^-1 ⊙ C^-1) and the volumetric tangent of
/// `material::invariants::volumetric_stress_tangent`).
#[derive(Debug, Clone, Copy)]
pub(crate) struct SpatialResponse {
    pub psi1: f64,
    pub tau: f64,
    pub c_uu: f64,
    pub c_uw: f64,
    pub c_ww: f64,
}

impl Tet4Geometry {
    /// Internal force and (when `k` is given) the upper tangent blocks of a [`SpatialResponse`]
    /// at deformation `f` with cofactor matrix `cof` (= J F^-T) and J = det F.
    ///
    /// With u_a = F dN_a and w_a = F^-T dN_a (so that B_a^T S_voigt(I) = u_a and
    /// B_a^T S_voigt(C^-1) = w_a), the Voigt products B_a^T D B_b + (dN_a . S dN_b) I collapse to
    ///
    /// f_a = V0 (2 psi1 u_a + tau w_a + F S_h dN_a),
    /// K_ab = V0 [u_a (c_uu u_b + c_uw w_b)^T + w_a (c_uw u_b + c_ww w_b)^T - tau w_b w_a^T
    ///        + (2 psi1 dN_a . dN_b + dN_a . S_h dN_b) I],
    ///
    /// where the C^-1 ⊙ C^-1 part, 1/2 (w_b w_a^T + (w_a . w_b) I), cancels the C^-1 part of the
    /// geometric term (the spatial form of Bonet & Wood 2008, ch. 9). No allocation.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    pub fn spatial_force_and_tangent(
        &self,
        f: &Mat3,
        cof: &Mat3,
        j: f64,
        r: &SpatialResponse,
        s_hist: Option<&Mat3>,
        fe: &mut [f64; 12],
        k: Option<&mut ElementMatrix>,
    ) {
        let v0 = self.vol0;
        let g = &self.grad;
        let inv_j = 1.0 / j;
        let mut uu = [[0.0f64; 3]; 4];
        let mut ww = [[0.0f64; 3]; 4];
        for a in 0..4 {
            for i in 0..3 {
                uu[a][i] = f[(i, 0)] * g[a][0] + f[(i, 1)] * g[a][1] + f[(i, 2)] * g[a][2];
                ww[a][i] = (cof[(i, 0)] * g[a][0] + cof[(i, 1)] * g[a][1] + cof[(i, 2)] * g[a][2]) * inv_j;
            }
        }
        let two_psi1 = 2.0 * r.psi1;
        // S_h dN_a (for the geometric term) and F S_h dN_a (for the force).
        let mut sg = [[0.0f64; 3]; 4];
        if let Some(sh) = s_hist {
            let fsh = f * sh;
            for a in 0..4 {
                for i in 0..3 {
                    sg[a][i] = sh[(i, 0)] * g[a][0] + sh[(i, 1)] * g[a][1] + sh[(i, 2)] * g[a][2];
                    fe[3 * a + i] = v0
                        * (two_psi1 * uu[a][i]
                            + r.tau * ww[a][i]
                            + fsh[(i, 0)] * g[a][0]
                            + fsh[(i, 1)] * g[a][1]
                            + fsh[(i, 2)] * g[a][2]);
                }
            }
        } else {
            for a in 0..4 {
                for i in 0..3 {
                    fe[3 * a + i] = v0 * (two_psi1 * uu[a][i] + r.tau * ww[a][i]);
                }
            }
        }
        let Some(k) = k else { return };
        // Node vectors transposed (component-major, node innermost) so that the loops over the
        // column node b below are 4-wide: ut[i][b] = u_b,i, pt[j][b] = V0 (c_uu u_b + c_uw w_b)_j,
        // qt[j][b] = V0 (c_uw u_b + c_ww w_b)_j, tt[i][b] = V0 tau w_b,i,
        // ht[m][b] = V0 (2 psi1 dN_b + S_h dN_b)_m.
        let mut pt = [[0.0f64; 4]; 3];
        let mut qt = [[0.0f64; 4]; 3];
        let mut tt = [[0.0f64; 4]; 3];
        let mut ht = [[0.0f64; 4]; 3];
        for i in 0..3 {
            for b in 0..4 {
                pt[i][b] = v0 * (r.c_uu * uu[b][i] + r.c_uw * ww[b][i]);
                qt[i][b] = v0 * (r.c_uw * uu[b][i] + r.c_ww * ww[b][i]);
                tt[i][b] = v0 * r.tau * ww[b][i];
                ht[i][b] = v0 * (two_psi1 * g[b][i] + sg[b][i]);
            }
        }
        for a in 0..4 {
            let mut diag = [0.0f64; 4];
            for b in 0..4 {
                diag[b] = g[a][0] * ht[0][b] + g[a][1] * ht[1][b] + g[a][2] * ht[2][b];
            }
            let ka = &mut k[a];
            for i in 0..3 {
                for jj in 0..3 {
                    let row = &mut ka[i][jj];
                    for b in 0..4 {
                        row[b] = uu[a][i] * pt[jj][b] + ww[a][i] * qt[jj][b] - ww[a][jj] * tt[i][b];
                    }
                }
                for b in 0..4 {
                    ka[i][i][b] += diag[b];
                }
            }
        }
    }
}
