//! Hyperelastic laws behind one trait.
//!
//! Every law is written as an *element part* W_e(C), evaluated with the element's deformation, plus a
//! *volumetric part* U(J). For the nearly incompressible laws W_e is the isochoric energy W(Ibar1,
//! Ibar2) with Ibar1 = J^{-2/3} I1, Ibar2 = J^{-4/3} I2, and U(J) carries the bulk modulus kappa.
//! For the compressible neo-Hookean law W = mu/2 (I1 - 3) - mu ln J + lambda/2 (ln J)^2 the element
//! part is mu/2 (I1 - 3) - mu ln J and U(J) = lambda/2 (ln J)^2. Keeping U apart lets the
//! locking-free tetrahedron evaluate it with a node-averaged J (see `element::tet4`), and lets
//! quasi-linear viscoelasticity relax only the element (shear) part.
//!
//! Conventions: C = F^T F; S = 2 dW/dC (second Piola-Kirchhoff); Voigt order
//! [11, 22, 33, 12, 23, 13] with engineering shear strains, so the 6 x 6 tangent D = dS/dE has
//! D[(0, 3)] = 4 d^2W / dC_11 dC_12 (the tensor component, no extra factors). Units: Pa.

use nalgebra::{Matrix3, Matrix6};

/// 3 x 3 matrix (deformation gradient, C, S).
pub type Mat3 = Matrix3<f64>;
/// 6 x 6 matrix in Voigt notation (material tangent).
pub type Mat6 = Matrix6<f64>;

/// Energy, stress and tangent of a material part at one C.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ElasticResponse {
    /// Strain energy density W_e [Pa = J/m^3], per unit reference volume.
    pub energy: f64,
    /// Second Piola-Kirchhoff stress S = 2 dW_e/dC \[Pa\].
    pub stress: Mat3,
    /// Material tangent D = dS/dE in Voigt notation \[Pa\].
    pub tangent: Mat6,
}

/// Value and first two derivatives of the volumetric energy U(J) \[Pa\].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VolumetricResponse {
    /// U(J)
    pub energy: f64,
    /// dU/dJ: the pressure-like quantity p = U'(J).
    pub first: f64,
    /// d^2U/dJ^2
    pub second: f64,
}

/// A hyperelastic law split into an element part W_e(C) and a volumetric part U(J).
///
/// Implementations may assume det C > 0: the element routines reject inverted elements before
/// calling a material.
pub trait Hyperelastic: Send + Sync + std::fmt::Debug {
    /// Short name, e.g. "reduced_polynomial".
    fn name(&self) -> &'static str;
    /// W_e, S_e = 2 dW_e/dC and D_e = dS_e/dE at the right Cauchy-Green tensor `c`.
    fn element_part(&self, c: &Mat3) -> ElasticResponse;
    /// U(J) and its first two derivatives.
    fn volumetric(&self, j: f64) -> VolumetricResponse;
    /// Initial (small-strain) shear modulus mu \[Pa\].
    fn shear_modulus(&self) -> f64;
    /// Initial (small-strain) bulk modulus kappa \[Pa\].
    fn bulk_modulus(&self) -> f64;
    /// True when kappa/mu is large enough (> 50, nu > 0.48) that plain linear tetrahedra lock;
    /// the model then defaults to the locking-free tetrahedron.
    fn nearly_incompressible(&self) -> bool {
        self.bulk_modulus() > 50.0 * self.shear_modulus()
    }
    /// For laws whose element part depends on C only through I1 = tr C and I3 = det C:
    /// W_e = Psi(I1, I3) with its derivatives (`first` = [Psi_1, Psi_3], `second` the 2 x 2
    /// Hessian in the same order). The element kernel then evaluates the tangent in its spatial
    /// form, a few 3-vectors per node instead of 6 x 6 Voigt products (see `element::tet4`).
    /// Must agree with [`Hyperelastic::element_part`]; `None` (the default) sends the law
    /// through `element_part`.
    fn energy_i1_i3(&self, _i1: f64, _i3: f64) -> Option<invariants::EnergyDerivatives<2>> {
        None
    }
    /// [`Hyperelastic::energy_i1_i3`] at four states (I1, I3) at once: the material call of the
    /// element-batched kernel (one call per four elements). The default evaluates them one by
    /// one; a law may override it with a form the compiler vectorises, giving the same numbers
    /// as [`Hyperelastic::energy_i1_i3`] lane by lane.
    fn energy_i1_i3_lanes(&self, i1: &[f64; 4], i3: &[f64; 4]) -> Option<[invariants::EnergyDerivatives<2>; 4]> {
        let mut out = [self.energy_i1_i3(i1[0], i3[0])?; 4];
        for l in 1..4 {
            out[l] = self.energy_i1_i3(i1[l], i3[l])?;
        }
        Some(out)
    }
    /// [`Hyperelastic::volumetric`] at four volume ratios at once (one call per four elements
    /// of the batched kernel).
    fn volumetric_lanes(&self, j: &[f64; 4]) -> [VolumetricResponse; 4] {
        j.map(|jl| self.volumetric(jl))
    }
    /// Full response W_e + U(J) at C (used by homogeneous tests and single-element evaluation).
    fn total(&self, c: &Mat3) -> ElasticResponse {
        let e = self.element_part(c);
        let j = c.determinant().sqrt();
        let v = self.volumetric(j);
        let (s_vol, d_vol) = invariants::volumetric_stress_tangent(c, j, v.first, v.second);
        ElasticResponse {
            energy: e.energy + v.energy,
            stress: e.stress + s_vol,
            tangent: e.tangent + d_vol,
        }
    }
}

pub mod invariants;
mod mooney_rivlin;
mod neo_hookean;
mod reduced_polynomial;
mod volumetric;

pub use mooney_rivlin::MooneyRivlin;
pub use neo_hookean::CompressibleNeoHookean;
pub use reduced_polynomial::{default_kappa, ReducedPolynomial, DEFAULT_BULK_PER_SHEAR, LIVER_COEFFICIENTS};
pub use volumetric::VolumetricLaw;
