//! Reduced polynomial (generalised Yeoh) law: Wbar = sum_{i=1..N} C_i0 (Ibar1 - 3)^i.

use super::invariants::{isochoric_response, EnergyDerivatives, IsochoricDerivatives};
use super::volumetric::check_kappa;
use super::{ElasticResponse, Hyperelastic, Mat3, VolumetricLaw, VolumetricResponse};
use crate::error::{Error, Result};

/// Most terms accepted (C10 .. C60), as in Abaqus.
const MAX_TERMS: usize = 6;
/// Range of Ibar1 - 3 over which dWbar/dIbar1 > 0 is required (Ibar1 = 53 is a uniaxial stretch of
/// about 7.2, far beyond soft tissue).
const STABILITY_RANGE: f64 = 50.0;
/// Grid intervals for the stability check (step 0.005 in Ibar1).
const STABILITY_STEPS: usize = 10_000;

/// Reduced polynomial law (Rivlin's polynomial with C_ij = 0 for j > 0; Holzapfel 2000,
/// ch. 6; Yeoh 1993):
///
/// W_e = Wbar(Ibar1) = sum_{i=1..N} C_i0 (Ibar1 - 3)^i,  N = 1..=6,  U(J) from a [`VolumetricLaw`].
///
/// N = 1 is the isochoric neo-Hookean law, N = 3 the Yeoh law. Small-strain moduli:
/// mu = 2 C10, kappa as given.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReducedPolynomial {
    /// C_10 .. C_N0 \[Pa\]; entries past `n` are zero.
    c: [f64; MAX_TERMS],
    n: usize,
    kappa: f64,
    volumetric: VolumetricLaw,
}

/// Human liver coefficients C10 .. C50 \[Pa\] (Nava et al. 2008; the founding paper). The one
/// place they are written: the bindings expose them as `viscera.LIVER_COEFFICIENTS_PA`.
pub const LIVER_COEFFICIENTS: [f64; 5] = [883.8, 1707.9, 1449.9, 2691.8, 1757.5];

/// Default bulk modulus per initial shear modulus, kappa = 1000 mu (Poisson's ratio ~0.4995:
/// nearly incompressible tissue). The one owner of this default; the bindings and the Python
/// layer read it (`viscera.DEFAULT_BULK_PER_SHEAR`).
pub const DEFAULT_BULK_PER_SHEAR: f64 = 1000.0;

/// The default bulk modulus kappa = [`DEFAULT_BULK_PER_SHEAR`] mu = 2000 C10 \[Pa\] of a law whose
/// first coefficient is `c10` \[Pa\].
pub fn default_kappa(c10: f64) -> f64 {
    DEFAULT_BULK_PER_SHEAR * 2.0 * c10
}

/// Parameter name of coefficient index i (0-based): C10, C20, ...
fn coefficient_name(i: usize) -> String {
    format!("C{}0", i + 1)
}

impl ReducedPolynomial {
    /// Law with coefficients C10, C20, ... \[Pa\] (1 to 6 of them), bulk modulus `kappa` \[Pa\] and
    /// volumetric energy `volumetric`.
    ///
    /// # Errors
    ///
    /// [`Error::Material`] for no or more than 6 coefficients, non-finite values,
    /// C10 <= 0 (mu = 2 C10 must be positive), kappa <= 0, and energies with dWbar/dIbar1 <= 0
    /// anywhere for Ibar1 in [3, 53] (checked on a grid of step 0.005). The last condition keeps
    /// the generalised shear modulus positive; fits with negative higher-order terms often break
    /// it at moderate stretch, where Newton then diverges.
    pub fn new(coefficients: &[f64], kappa: f64, volumetric: VolumetricLaw) -> Result<Self> {
        let n = coefficients.len();
        if n == 0 || n > MAX_TERMS {
            return Err(Error::Material(format!(
                "reduced polynomial needs 1 to {MAX_TERMS} coefficients C10 .. C60, got {n}: pass \
                 [C10] for neo-Hookean, [C10, C20, C30] for Yeoh"
            )));
        }
        for (i, &ci) in coefficients.iter().enumerate() {
            if !ci.is_finite() {
                return Err(Error::Material(format!(
                    "{} = {ci} Pa is not a finite number: give every coefficient in Pa",
                    coefficient_name(i)
                )));
            }
        }
        let c10 = coefficients[0];
        if c10 <= 0.0 {
            return Err(Error::Material(format!(
                "C10 = {c10} Pa must be positive: it is half the initial shear modulus (mu = 2 C10)"
            )));
        }
        check_kappa(kappa)?;

        let mut c = [0.0; MAX_TERMS];
        c[..n].copy_from_slice(coefficients);
        let law = ReducedPolynomial {
            c,
            n,
            kappa,
            volumetric,
        };

        // Drucker-type check along Ibar1: the energy must keep increasing with Ibar1.
        for k in 0..=STABILITY_STEPS {
            let x = STABILITY_RANGE * k as f64 / STABILITY_STEPS as f64;
            let (_, d1, _) = law.wbar(x);
            if d1 <= 0.0 || !d1.is_finite() {
                let negative: Vec<String> = (0..n)
                    .filter(|&i| coefficients[i] < 0.0)
                    .map(coefficient_name)
                    .collect();
                return Err(Error::Material(format!(
                    "unstable reduced polynomial: dW/dIbar1 = {d1:.4e} Pa <= 0 at Ibar1 = {:.3} \
                     (coefficients C10 .. C{n}0 = {coefficients:?} Pa); the energy must increase \
                     with Ibar1 for Ibar1 in [3, {}]. Reduce the magnitude of the negative \
                     coefficient(s) {} or refit with non-negative coefficients",
                    3.0 + x,
                    3.0 + STABILITY_RANGE,
                    negative.join(", ")
                )));
            }
        }
        Ok(law)
    }

    /// Human liver (Nava et al. 2008, in vivo aspiration; the law of the founding paper):
    /// C10 .. C50 = 0.8838, 1.7079, 1.4499, 2.6918, 1.7575 kPa, kappa = 1000 mu with
    /// mu = 2 C10 = 1.7676 kPa (Poisson's ratio nu = (3 kappa - 2 mu) / (6 kappa + 2 mu) ≈ 0.4995),
    /// Simo-Taylor volumetric energy.
    ///
    /// These C_i0 are the instantaneous moduli: the paper's Prony series is normalised with
    /// G(0) = 1, so the relaxed law scales them by G(infinity).
    pub fn liver() -> Self {
        const C: [f64; 5] = LIVER_COEFFICIENTS;
        let mut c = [0.0; MAX_TERMS];
        c[..C.len()].copy_from_slice(&C);
        ReducedPolynomial {
            c,
            n: C.len(),
            kappa: default_kappa(C[0]),
            volumetric: VolumetricLaw::default(),
        }
    }

    /// C10 .. C_N0 \[Pa\].
    pub fn coefficients(&self) -> &[f64] {
        &self.c[..self.n]
    }

    /// Bulk modulus kappa \[Pa\].
    pub fn kappa(&self) -> f64 {
        self.kappa
    }

    /// Form of U(J).
    pub fn volumetric_law(&self) -> VolumetricLaw {
        self.volumetric
    }

    /// (Wbar, dWbar/dIbar1, d^2Wbar/dIbar1^2) at x = Ibar1 - 3, by Horner's rule:
    /// Wbar = sum C_i0 x^i, Wbar' = sum i C_i0 x^(i-1), Wbar'' = sum i (i-1) C_i0 x^(i-2).
    #[inline]
    fn wbar(&self, x: f64) -> (f64, f64, f64) {
        let (mut w, mut d1, mut d2) = (0.0, 0.0, 0.0);
        for i in (0..self.n).rev() {
            let p = (i + 1) as f64; // power of x carried by c[i]
            w = w * x + self.c[i];
            d1 = d1 * x + p * self.c[i];
            if i > 0 {
                d2 = d2 * x + p * (p - 1.0) * self.c[i];
            }
        }
        (w * x, d1, d2)
    }
}

/// The derivatives of Psi(I1, I3) = Wbar(Ibar1) with Ibar1 = s1 I1, s1 = I3^-1/3, from
/// Wbar = `w`, Wbar' = `d1` and Wbar'' = `d2` at Ibar1 (the chain rule through dIbar1/dI1,
/// dIbar1/dI3 and the second derivatives d^2Ibar1/dI1 dI3, d^2Ibar1/dI3^2).
#[inline(always)]
fn chain_i1_i3(i1: f64, i3: f64, s1: f64, w: f64, d1: f64, d2: f64) -> EnergyDerivatives<2> {
    let ib1 = s1 * i1;
    let r3 = i3.recip();
    let (a1, a3) = (s1, -ib1 * r3 / 3.0);
    let (b13, b33) = (-s1 * r3 / 3.0, 4.0 * ib1 * r3 * r3 / 9.0);
    let p13 = d2 * a1 * a3 + d1 * b13;
    EnergyDerivatives {
        value: w,
        first: [d1 * a1, d1 * a3],
        second: [[d2 * a1 * a1, p13], [p13, d2 * a3 * a3 + d1 * b33]],
    }
}

/// x^-1/3 for x > 0, to about 2 ulp, without a cube root or a division: the initial guess
/// from the bit pattern (the exponent divided by -3, relative error below 4 %), then four Newton
/// steps y <- y (4 - x y^3) / 3 on x y^3 = 1, whose error e becomes about 2 e^2 each (4e-2,
/// 3e-3, 2e-5, 6e-10, then rounding). Outside the normal range (0, subnormal, infinite, NaN) it
/// is `x.cbrt().recip()`.
#[inline(always)]
fn inverse_cube_root(x: f64) -> f64 {
    if !x.is_normal() || x < 0.0 {
        return x.cbrt().recip();
    }
    let mut y = f64::from_bits(INVERSE_CUBE_ROOT_MAGIC - x.to_bits() / 3);
    for _ in 0..4 {
        y = newton_inverse_cube_root(x, y);
    }
    y
}

/// [`inverse_cube_root`] of four values, the Newton steps lanes innermost (same numbers).
#[inline(always)]
fn inverse_cube_root_lanes(x: &[f64; 4]) -> [f64; 4] {
    if x.iter().any(|v| !v.is_normal() || *v < 0.0) {
        return x.map(inverse_cube_root);
    }
    let mut y = x.map(|v| f64::from_bits(INVERSE_CUBE_ROOT_MAGIC - v.to_bits() / 3));
    for _ in 0..4 {
        for l in 0..4 {
            y[l] = newton_inverse_cube_root(x[l], y[l]);
        }
    }
    y
}

/// About 4/3 of the bit pattern of 1.0 (so that magic - bits(x)/3 divides the exponent by -3),
/// tuned so that the guess is within 4 % of x^-1/3 for every normal x > 0.
const INVERSE_CUBE_ROOT_MAGIC: u64 = 0x553e_f0ff_289d_d794;

/// One Newton step for y = x^-1/3: y (4 - x y^3) / 3.
#[inline(always)]
fn newton_inverse_cube_root(x: f64, y: f64) -> f64 {
    let t = x * (y * y * y);
    y * (4.0 - t) * (1.0 / 3.0)
}

impl Hyperelastic for ReducedPolynomial {
    fn name(&self) -> &'static str {
        "reduced_polynomial"
    }

    /// Isochoric part Wbar(Ibar1) through [`isochoric_response`].
    #[inline]
    fn element_part(&self, c: &Mat3) -> ElasticResponse {
        isochoric_response(c, |ib1, _| {
            let (w, d1, d2) = self.wbar(ib1 - 3.0);
            IsochoricDerivatives {
                value: w,
                first: [d1, 0.0],
                second: [[d2, 0.0], [0.0, 0.0]],
            }
        })
    }

    /// Psi(I1, I3) = Wbar(I3^-1/3 I1): the chain rule of [`super::invariants::isochoric_to_invariant`]
    /// with no Ibar2 terms.
    #[inline]
    fn energy_i1_i3(&self, i1: f64, i3: f64) -> Option<EnergyDerivatives<2>> {
        let s1 = inverse_cube_root(i3); // I3^-1/3
        let (w, d1, d2) = self.wbar(s1 * i1 - 3.0);
        Some(chain_i1_i3(i1, i3, s1, w, d1, d2))
    }

    /// [`Hyperelastic::energy_i1_i3`] in four lanes: each step is one loop over the lanes (which
    /// the compiler vectorises) doing that lane's scalar operations in the same order, so the
    /// numbers are those of `energy_i1_i3`.
    fn energy_i1_i3_lanes(&self, i1: &[f64; 4], i3: &[f64; 4]) -> Option<[EnergyDerivatives<2>; 4]> {
        let s1 = inverse_cube_root_lanes(i3);
        let x: [f64; 4] = std::array::from_fn(|l| s1[l] * i1[l] - 3.0);
        // Horner's rule of `wbar`, lanes innermost.
        let (mut w, mut d1, mut d2) = ([0.0; 4], [0.0; 4], [0.0; 4]);
        for i in (0..self.n).rev() {
            let p = (i + 1) as f64;
            let (c, pc, ppc) = (self.c[i], p * self.c[i], p * (p - 1.0) * self.c[i]);
            for l in 0..4 {
                w[l] = w[l] * x[l] + c;
                d1[l] = d1[l] * x[l] + pc;
            }
            if i > 0 {
                for l in 0..4 {
                    d2[l] = d2[l] * x[l] + ppc;
                }
            }
        }
        Some(std::array::from_fn(|l| {
            chain_i1_i3(i1[l], i3[l], s1[l], w[l] * x[l], d1[l], d2[l])
        }))
    }

    #[inline]
    fn volumetric(&self, j: f64) -> VolumetricResponse {
        self.volumetric.eval(self.kappa, j)
    }

    fn volumetric_lanes(&self, j: &[f64; 4]) -> [VolumetricResponse; 4] {
        self.volumetric.eval_lanes(self.kappa, j)
    }

    /// mu = 2 C10.
    fn shear_modulus(&self) -> f64 {
        2.0 * self.c[0]
    }

    fn bulk_modulus(&self) -> f64 {
        self.kappa
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn liver_passes_its_own_validation() {
        let l = ReducedPolynomial::liver();
        let checked = ReducedPolynomial::new(l.coefficients(), l.kappa(), l.volumetric_law()).unwrap();
        assert_eq!(checked, l);
    }

    /// The inverse cube root is within 3 ulp of x^-1/3 (checked exactly: |x y^3 - 1| / 3 is its
    /// relative error) over the normal range, and the lanes form gives the same numbers.
    #[test]
    fn inverse_cube_root_is_accurate() {
        let mut xs: Vec<f64> = (-300..=300).map(|k| 10f64.powi(k) * 1.2345).collect();
        xs.extend((0..2000).map(|k| 0.5 + k as f64 * 7.7e-4));
        xs.extend([f64::MIN_POSITIVE, f64::MAX, 1.0, 8.0, 0.125]);
        for &x in &xs {
            let y = inverse_cube_root(x);
            // Against libm's cube root (within 1 ulp) and, below, exact cubes.
            let r = x.cbrt().recip();
            assert!((y - r).abs() <= 3.0 * f64::EPSILON * r, "x = {x:e}: {y:e} vs {r:e}");
        }
        assert_eq!(inverse_cube_root(8.0), 0.5);
        assert_eq!(inverse_cube_root(0.125), 2.0);
        let lanes = [0.9, 1.0, 1.1, 3.3e-7];
        assert_eq!(inverse_cube_root_lanes(&lanes), lanes.map(inverse_cube_root));
        assert!(inverse_cube_root(0.0).is_infinite() && inverse_cube_root(f64::NAN).is_nan());
    }

    /// The lanes form of the law gives the scalar form's numbers, lane by lane.
    #[test]
    fn lanes_match_scalar_law() {
        let l = ReducedPolynomial::liver();
        let (i1, i3) = ([3.0, 3.2, 2.95, 4.1], [1.0, 0.97, 1.05, 1.3]);
        let lanes = l.energy_i1_i3_lanes(&i1, &i3).unwrap();
        for k in 0..4 {
            assert_eq!(lanes[k], l.energy_i1_i3(i1[k], i3[k]).unwrap());
        }
    }

    #[test]
    fn horner_matches_power_sums() {
        let l = ReducedPolynomial::new(&[1.0, -0.2, 0.3, 0.04, 0.005, 0.0006], 1.0, VolumetricLaw::Quadratic).unwrap();
        let x: f64 = 0.7;
        let c = l.coefficients();
        let w: f64 = (0..6).map(|i| c[i] * x.powi(i as i32 + 1)).sum();
        let d1: f64 = (0..6).map(|i| (i + 1) as f64 * c[i] * x.powi(i as i32)).sum();
        let d2: f64 = (1..6).map(|i| ((i + 1) * i) as f64 * c[i] * x.powi(i as i32 - 1)).sum();
        let (hw, h1, h2) = l.wbar(x);
        assert!((hw - w).abs() < 1e-14 && (h1 - d1).abs() < 1e-14 && (h2 - d2).abs() < 1e-14);
    }
}
