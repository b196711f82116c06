//! Reduced relaxation function G(t) = g_inf + sum_k g_k exp(-t / tau_k), G(0) = 1.
//!
//! QLV stress: S(t) = int_0^t G(t - s) dS_e/ds ds = g_inf S_e(t) + sum_k h_k(t), with the
//! internal variables h_k(t) = int_0^t g_k exp(-(t - s)/tau_k) dS_e/ds ds. For S_e linear over a
//! step of length dt the recurrence is exact:
//!   h_k^{n+1} = a_k h_k^n + b_k (S_e^{n+1} - S_e^n),  a_k = exp(-dt/tau_k),
//!   b_k = g_k (1 - a_k) / (dt/tau_k)   (b_k -> g_k as dt -> 0),
//! so S^{n+1} = gamma S_e^{n+1} + S_hist with gamma = g_inf + sum_k b_k and the history stress
//! S_hist = sum_k (a_k h_k^n - b_k S_e^n), constant during the step. The algorithmic tangent is
//! gamma D_e. Because G(0) = 1, the elastic law's moduli are the *instantaneous* moduli; the
//! long-term (fully relaxed) moduli are g_inf times them.

use crate::error::{Error, Result};

/// The human liver's Prony terms (g_k, tau_k \[s\]) of the founding paper: the one place they
/// are written (exposed to Python as `viscera.LIVER_PRONY_TERMS`).
pub const LIVER_PRONY: [(f64, f64); 2] = [(0.5054, 0.5784), (0.1485, 6.8863)];

/// A Prony series with G(0) = 1.
#[derive(Debug, Clone, PartialEq)]
pub struct Prony {
    terms: Vec<(f64, f64)>,
}

impl Prony {
    /// Builds the series from (g_k, tau_k \[s\]) pairs: each g_k >= 0, tau_k > 0, sum g_k < 1.
    pub fn new(terms: &[(f64, f64)]) -> Result<Self> {
        for (k, &(g, tau)) in terms.iter().enumerate() {
            if !(g.is_finite() && g >= 0.0) {
                return Err(Error::Material(format!(
                    "Prony term {k}: g = {g} must be a finite non-negative fraction of the instantaneous modulus"
                )));
            }
            if !(tau.is_finite() && tau > 0.0) {
                return Err(Error::Material(format!(
                    "Prony term {k}: tau = {tau} s must be a positive time constant in seconds"
                )));
            }
        }
        let sum: f64 = terms.iter().map(|t| t.0).sum();
        if sum >= 1.0 {
            return Err(Error::Material(format!(
                "Prony coefficients sum to {sum:.6}; they must sum to less than 1 so that the long-term modulus \
                 g_inf = 1 - sum g_k stays positive"
            )));
        }
        Ok(Self { terms: terms.to_vec() })
    }

    /// Human liver (the founding paper): g1 = 0.5054, tau1 = 0.5784 s; g2 = 0.1485, tau2 = 6.8863 s.
    pub fn liver() -> Self {
        Self {
            terms: LIVER_PRONY.to_vec(),
        }
    }

    /// The (g_k, tau_k) pairs.
    pub fn terms(&self) -> &[(f64, f64)] {
        &self.terms
    }
    /// Number of terms.
    pub fn len(&self) -> usize {
        self.terms.len()
    }
    /// True for a series without terms (purely elastic).
    pub fn is_empty(&self) -> bool {
        self.terms.is_empty()
    }
    /// Long-term fraction g_inf = 1 - sum g_k.
    pub fn g_inf(&self) -> f64 {
        1.0 - self.terms.iter().map(|t| t.0).sum::<f64>()
    }
    /// G(t) for a time t >= 0 \[s\] since the load was applied. A negative or non-finite t is
    /// refused with `Error::Parameter`: G is only defined after the step (the exponentials would
    /// grow without bound before it).
    pub fn relaxation(&self, t: f64) -> Result<f64> {
        if !(t.is_finite() && t >= 0.0) {
            return Err(Error::Parameter(format!(
                "relaxation time t = {t} s must be finite and >= 0 (the time since the load was applied)"
            )));
        }
        Ok(self.g_inf() + self.terms.iter().map(|&(g, tau)| g * (-t / tau).exp()).sum::<f64>())
    }

    /// Recurrence coefficients (a_k, b_k) for a step dt >= 0 (dt = 0 is an instantaneous step).
    pub fn coefficients(&self, dt: f64) -> impl Iterator<Item = (f64, f64)> + '_ {
        self.terms.iter().map(move |&(g, tau)| {
            let x = dt / tau;
            let a = (-x).exp();
            // (1 - e^{-x})/x loses digits for small x: use its series there.
            let phi = if x < 1e-6 {
                1.0 - x / 2.0 + x * x / 6.0
            } else {
                -(-x).exp_m1() / x
            };
            (a, g * phi)
        })
    }

    /// gamma = g_inf + sum_k b_k: the factor on the elastic stress and tangent within a step.
    pub fn gamma(&self, dt: f64) -> f64 {
        self.g_inf() + self.coefficients(dt).map(|c| c.1).sum::<f64>()
    }
}
