//! Compressible neo-Hookean law W = mu/2 (I1 - 3) - mu ln J + lambda/2 (ln J)^2.

use super::invariants::{invariant_response, EnergyDerivatives, InvariantDerivatives};
use super::{ElasticResponse, Hyperelastic, Mat3, VolumetricLaw, VolumetricResponse};
use crate::error::{Error, Result};

/// Compressible neo-Hookean law (Holzapfel 2000, ch. 6; Bonet & Wood, *Nonlinear Continuum
/// Mechanics for Finite Element Analysis*),
/// the one FEBio and SOFA call "neo-Hookean":
///
/// W = mu/2 (I1 - 3) - mu ln J + lambda/2 (ln J)^2,
///
/// split as element part W_e = mu/2 (I1 - 3) - mu/2 ln I3 (ln J = ln(I3)/2) and volumetric part
/// U(J) = lambda/2 (ln J)^2. The split is not isochoric/volumetric: W_e alone already has a bulk
/// modulus 2 mu / 3, so the small-strain moduli are mu and kappa = lambda + 2 mu / 3 and the law
/// reduces to Hooke's law with Lame constants (lambda, mu).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CompressibleNeoHookean {
    mu: f64,
    lambda: f64,
}

impl CompressibleNeoHookean {
    /// Law with Lame constants mu and lambda \[Pa\].
    ///
    /// # Errors
    ///
    /// [`Error::Material`] for non-finite values, mu <= 0, and
    /// lambda <= -2 mu / 3 (the bulk modulus kappa = lambda + 2 mu / 3 must be positive).
    pub fn new(mu: f64, lambda: f64) -> Result<Self> {
        if !(mu.is_finite() && mu > 0.0) {
            return Err(Error::Material(format!(
                "mu = {mu} Pa must be positive and finite: it is the shear modulus"
            )));
        }
        if !lambda.is_finite() {
            return Err(Error::Material(format!(
                "lambda = {lambda} Pa is not a finite number: give it in Pa"
            )));
        }
        let kappa = lambda + 2.0 * mu / 3.0;
        if kappa <= 0.0 {
            return Err(Error::Material(format!(
                "lambda = {lambda} Pa must exceed -2 mu / 3 = {} Pa: the bulk modulus \
                 kappa = lambda + 2 mu / 3 = {kappa} Pa must be positive",
                -2.0 * mu / 3.0
            )));
        }
        Ok(CompressibleNeoHookean { mu, lambda })
    }

    /// Law from Young's modulus E \[Pa\] and Poisson's ratio nu:
    /// mu = E / (2 (1 + nu)), lambda = E nu / ((1 + nu) (1 - 2 nu)).
    ///
    /// # Errors
    ///
    /// [`Error::Material`] for E <= 0 or non-finite, nu outside the open interval
    /// (-1, 0.5) (nu = 0.5 is incompressible: use [`super::ReducedPolynomial`] with a large kappa).
    pub fn from_young_poisson(e: f64, nu: f64) -> Result<Self> {
        if !(e.is_finite() && e > 0.0) {
            return Err(Error::Material(format!(
                "Young's modulus E = {e} Pa must be positive and finite"
            )));
        }
        if !(nu > -1.0 && nu < 0.5) {
            return Err(Error::Material(format!(
                "Poisson's ratio nu = {nu} must lie in (-1, 0.5); for incompressible tissue use \
                 nu = 0.49 or an isochoric law (reduced polynomial, Mooney-Rivlin) with a large kappa"
            )));
        }
        Self::new(e / (2.0 * (1.0 + nu)), e * nu / ((1.0 + nu) * (1.0 - 2.0 * nu)))
    }

    /// Shear modulus mu \[Pa\].
    pub fn mu(&self) -> f64 {
        self.mu
    }

    /// Lame's first parameter lambda \[Pa\].
    pub fn lambda(&self) -> f64 {
        self.lambda
    }
}

impl Hyperelastic for CompressibleNeoHookean {
    fn name(&self) -> &'static str {
        "compressible_neo_hookean"
    }

    /// Psi(I1, I3) = mu/2 (I1 - 3) - mu/2 ln I3: Psi_1 = mu/2, Psi_3 = -mu / (2 I3),
    /// Psi_33 = mu / (2 I3^2).
    #[inline]
    fn element_part(&self, c: &Mat3) -> ElasticResponse {
        let half_mu = 0.5 * self.mu;
        invariant_response(c, |inv| {
            let r3 = inv.i3.recip();
            InvariantDerivatives {
                value: half_mu * (inv.i1 - 3.0 - inv.i3.ln()),
                first: [half_mu, 0.0, -half_mu * r3],
                second: [[0.0; 3], [0.0; 3], [0.0, 0.0, half_mu * r3 * r3]],
            }
        })
    }

    /// Psi(I1, I3) as in `element_part`.
    #[inline]
    fn energy_i1_i3(&self, i1: f64, i3: f64) -> Option<EnergyDerivatives<2>> {
        let half_mu = 0.5 * self.mu;
        let r3 = i3.recip();
        Some(EnergyDerivatives {
            value: half_mu * (i1 - 3.0 - i3.ln()),
            first: [half_mu, -half_mu * r3],
            second: [[0.0, 0.0], [0.0, half_mu * r3 * r3]],
        })
    }

    /// U(J) = lambda/2 (ln J)^2, whatever [`VolumetricLaw`] other laws default to.
    #[inline]
    fn volumetric(&self, j: f64) -> VolumetricResponse {
        VolumetricLaw::LogSquared.eval(self.lambda, j)
    }

    fn shear_modulus(&self) -> f64 {
        self.mu
    }

    /// kappa = lambda + 2 mu / 3.
    fn bulk_modulus(&self) -> f64 {
        self.lambda + 2.0 * self.mu / 3.0
    }
}
