//! Two-parameter Mooney-Rivlin law: Wbar = C10 (Ibar1 - 3) + C01 (Ibar2 - 3).

use super::invariants::{isochoric_response, IsochoricDerivatives};
use super::volumetric::check_kappa;
use super::{ElasticResponse, Hyperelastic, Mat3, VolumetricLaw, VolumetricResponse};
use crate::error::{Error, Result};

/// Decoupled Mooney-Rivlin law (Holzapfel 2000, ch. 6), in the isochoric invariants:
///
/// W_e = Wbar = C10 (Ibar1 - 3) + C01 (Ibar2 - 3),  U(J) from a [`VolumetricLaw`].
///
/// Small-strain moduli: mu = 2 (C10 + C01), kappa as given.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MooneyRivlin {
    c10: f64,
    c01: f64,
    kappa: f64,
    volumetric: VolumetricLaw,
}

impl MooneyRivlin {
    /// Law with C10, C01, bulk modulus kappa \[Pa\] and volumetric energy `volumetric`.
    ///
    /// # Errors
    ///
    /// [`Error::Material`] for non-finite values, C10 < 0 or C01 < 0 (the energy then
    /// decreases at large uniaxial stretch if C10 < 0, where Ibar1 dominates, or at large
    /// equibiaxial stretch if C01 < 0, where Ibar2 dominates),
    /// C10 + C01 <= 0 (mu = 2 (C10 + C01) must be positive), kappa <= 0.
    pub fn new(c10: f64, c01: f64, kappa: f64, volumetric: VolumetricLaw) -> Result<Self> {
        for (name, v) in [("C10", c10), ("C01", c01)] {
            if !v.is_finite() {
                return Err(Error::Material(format!(
                    "{name} = {v} Pa is not a finite number: give it in Pa"
                )));
            }
            if v < 0.0 {
                return Err(Error::Material(format!(
                    "{name} = {v} Pa must not be negative: with a negative coefficient the energy \
                     decreases at large uniaxial (C10) or equibiaxial (C01) stretch and the law is \
                     unstable; refit with C10 >= 0 and C01 >= 0"
                )));
            }
        }
        if c10 + c01 <= 0.0 {
            return Err(Error::Material(format!(
                "C10 + C01 = {} Pa must be positive: it is half the initial shear modulus \
                 (mu = 2 (C10 + C01))",
                c10 + c01
            )));
        }
        check_kappa(kappa)?;
        Ok(MooneyRivlin {
            c10,
            c01,
            kappa,
            volumetric,
        })
    }

    /// C10 \[Pa\].
    pub fn c10(&self) -> f64 {
        self.c10
    }

    /// C01 \[Pa\].
    pub fn c01(&self) -> f64 {
        self.c01
    }

    /// Bulk modulus kappa \[Pa\].
    pub fn kappa(&self) -> f64 {
        self.kappa
    }

    /// Form of U(J).
    pub fn volumetric_law(&self) -> VolumetricLaw {
        self.volumetric
    }
}

impl Hyperelastic for MooneyRivlin {
    fn name(&self) -> &'static str {
        "mooney_rivlin"
    }

    /// Wbar is linear in (Ibar1, Ibar2): gradient (C10, C01), zero Hessian.
    #[inline]
    fn element_part(&self, c: &Mat3) -> ElasticResponse {
        isochoric_response(c, |ib1, ib2| IsochoricDerivatives {
            value: self.c10 * (ib1 - 3.0) + self.c01 * (ib2 - 3.0),
            first: [self.c10, self.c01],
            second: [[0.0; 2]; 2],
        })
    }

    #[inline]
    fn volumetric(&self, j: f64) -> VolumetricResponse {
        self.volumetric.eval(self.kappa, j)
    }

    /// mu = 2 (C10 + C01).
    fn shear_modulus(&self) -> f64 {
        2.0 * (self.c10 + self.c01)
    }

    fn bulk_modulus(&self) -> f64 {
        self.kappa
    }
}
