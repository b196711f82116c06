//! Volumetric energies U(J) of the nearly incompressible laws.
//!
//! All three laws share U(1) = 0, U'(1) = 0 and U''(1) = kappa, so kappa is the small-strain bulk
//! modulus whichever is chosen; they differ only at finite volume change (Holzapfel 2000, ch. 6;
//! Doll & Schweizerhof 2000 compare them).

use super::VolumetricResponse;

/// Form of the volumetric energy U(J) for a bulk modulus kappa.
///
/// J = det F is assumed positive (the element routines reject inverted elements first); for
/// J <= 0 the logarithmic laws return NaN or infinities rather than panicking.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum VolumetricLaw {
    /// U = kappa/2 (J - 1)^2. Simple, but U stays finite as J -> 0, so it does not resist
    /// total compression, and the pressure is not odd in ln J.
    Quadratic,
    /// U = kappa/2 (ln J)^2. Symmetric in ln J, but not convex for J > e (U'' < 0 there).
    LogSquared,
    /// U = kappa/4 (J^2 - 1 - 2 ln J) (Simo & Taylor 1991; FEBio's default). Convex for all
    /// J > 0 (U'' = kappa/2 (1 + J^-2) > 0) and U -> infinity as J -> 0, so it is the default.
    #[default]
    SimoTaylor,
}

impl VolumetricLaw {
    /// U(J), U'(J) and U''(J) for bulk modulus `kappa` \[Pa\]:
    ///
    /// * `Quadratic`:  U = k/2 (J-1)^2,        U' = k (J-1),          U'' = k
    /// * `LogSquared`: U = k/2 (ln J)^2,       U' = k ln J / J,       U'' = k (1 - ln J) / J^2
    /// * `SimoTaylor`: U = k/4 (J^2-1-2 ln J), U' = k/2 (J - 1/J),    U'' = k/2 (1 + 1/J^2)
    #[inline]
    pub fn eval(&self, kappa: f64, j: f64) -> VolumetricResponse {
        match self {
            VolumetricLaw::Quadratic => {
                let d = j - 1.0;
                VolumetricResponse {
                    energy: 0.5 * kappa * d * d,
                    first: kappa * d,
                    second: kappa,
                }
            }
            VolumetricLaw::LogSquared => {
                let l = j.ln();
                let inv_j = 1.0 / j;
                VolumetricResponse {
                    energy: 0.5 * kappa * l * l,
                    first: kappa * l * inv_j,
                    second: kappa * (1.0 - l) * inv_j * inv_j,
                }
            }
            VolumetricLaw::SimoTaylor => {
                let inv_j = 1.0 / j;
                VolumetricResponse {
                    energy: 0.25 * kappa * (j * j - 1.0 - 2.0 * j.ln()),
                    first: 0.5 * kappa * (j - inv_j),
                    second: 0.5 * kappa * (1.0 + inv_j * inv_j),
                }
            }
        }
    }

    /// [`VolumetricLaw::eval`] at four volume ratios (the form chosen once, then each lane's
    /// scalar operations: the same numbers).
    #[inline]
    pub fn eval_lanes(&self, kappa: f64, j: &[f64; 4]) -> [VolumetricResponse; 4] {
        match self {
            VolumetricLaw::Quadratic => j.map(|jl| VolumetricLaw::Quadratic.eval(kappa, jl)),
            VolumetricLaw::LogSquared => j.map(|jl| VolumetricLaw::LogSquared.eval(kappa, jl)),
            VolumetricLaw::SimoTaylor => j.map(|jl| VolumetricLaw::SimoTaylor.eval(kappa, jl)),
        }
    }

    /// Short name used in messages and file formats: "quadratic", "log_squared", "simo_taylor".
    pub fn name(&self) -> &'static str {
        match self {
            VolumetricLaw::Quadratic => "quadratic",
            VolumetricLaw::LogSquared => "log_squared",
            VolumetricLaw::SimoTaylor => "simo_taylor",
        }
    }
}

/// Checks a bulk modulus kappa \[Pa\] for the nearly incompressible laws: finite and positive.
pub(super) fn check_kappa(kappa: f64) -> crate::error::Result<()> {
    if kappa.is_finite() && kappa > 0.0 {
        Ok(())
    } else {
        Err(crate::error::Error::Material(format!(
            "kappa = {kappa} Pa must be positive and finite: it is the small-strain bulk modulus; for \
             nearly incompressible tissue use about 1000 times the shear modulus (nu = 0.4995)"
        )))
    }
}
