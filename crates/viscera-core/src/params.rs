//! Solver and analysis parameters: plain structs with `Default`; every field documents its
//! default, range and unit.

use crate::error::{Error, Result};

/// Most time steps one quasi-static or dynamic call may take, (t_end - t) / dt: 10 million.
/// A step costs at least one factorisation, so more is a mistyped dt (e.g. 1e-300 s) that would
/// never finish; a longer run is split into several calls (each resumes from the state).
pub const MAX_TIME_STEPS: f64 = 1e7;

/// Most load increments (`n_steps`, `ramp_steps`) one static solve or ramp may take: 1 million.
pub const MAX_LOAD_STEPS: usize = 1_000_000;

/// Refuses a load-increment count outside 1..=[`MAX_LOAD_STEPS`], naming the argument.
pub(crate) fn check_load_steps(n: usize, what: &str) -> Result<()> {
    if n == 0 || n > MAX_LOAD_STEPS {
        return Err(Error::Parameter(format!(
            "{what} = {n} must be between 1 and {MAX_LOAD_STEPS} load increments (10 to 100 are typical)"
        )));
    }
    Ok(())
}

/// Newton-Raphson settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NewtonParams {
    /// Iterations per step before the step is cut back. Default 25, range >= 1.
    pub max_iterations: usize,
    /// Relative tolerance on the free-dof residual norm, relative to the larger of the external
    /// and internal force norms. Default 1e-9, range [1e-14, 1e-2].
    pub rtol: f64,
    /// Absolute residual tolerance \[N\]. Default 0.
    pub atol: f64,
    /// Projection line search (Bonet & Wood 2008, sec. 7.5.1) on every iteration after the first.
    /// Default true.
    pub line_search: bool,
    /// How many times a failing step is halved before giving up. Default 10, range >= 0.
    pub max_cutbacks: usize,
    /// Reuse a Cholesky factor of an earlier tangent as the preconditioner of conjugate gradients
    /// while that converges fast, and factorise in single precision with refinement (see
    /// `solver::linear`). False: a double-precision factorisation of every tangent, as a plain
    /// direct solver does (the same answers; for like-for-like timings). Default true.
    pub reuse_factor: bool,
}

impl Default for NewtonParams {
    fn default() -> Self {
        Self {
            max_iterations: 25,
            rtol: 1e-9,
            atol: 0.0,
            line_search: true,
            max_cutbacks: 10,
            reuse_factor: true,
        }
    }
}

impl NewtonParams {
    /// Checks ranges.
    pub fn validate(&self) -> Result<()> {
        if self.max_iterations == 0 {
            return Err(Error::Parameter("max_iterations must be at least 1".into()));
        }
        if !(self.rtol >= 1e-14 && self.rtol <= 1e-2) {
            return Err(Error::Parameter(format!(
                "rtol = {} is outside [1e-14, 1e-2]: below 1e-14 round-off prevents convergence",
                self.rtol
            )));
        }
        if !(self.atol >= 0.0 && self.atol.is_finite()) {
            return Err(Error::Parameter(format!(
                "atol = {} N must be a finite non-negative force",
                self.atol
            )));
        }
        Ok(())
    }
}

/// Newmark time integration and Rayleigh damping for implicit dynamics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DynamicParams {
    /// Newmark beta. Default 0.25 (average acceleration: unconditionally stable, no numerical
    /// damping). Range (0, 0.5].
    pub beta: f64,
    /// Newmark gamma. Default 0.5. Range [0.5, 1]; gamma > 0.5 adds numerical damping.
    pub gamma: f64,
    /// Mass-proportional Rayleigh damping alpha [1/s]. Default 0.
    pub alpha_mass: f64,
    /// Stiffness-proportional Rayleigh damping beta \[s\], on the initial (small-strain)
    /// stiffness. Default 0.
    pub beta_stiffness: f64,
}

impl Default for DynamicParams {
    fn default() -> Self {
        Self {
            beta: 0.25,
            gamma: 0.5,
            alpha_mass: 0.0,
            beta_stiffness: 0.0,
        }
    }
}

impl DynamicParams {
    /// Newmark coefficients (c0, c1, c2) for a step dt [s]: the end-of-step acceleration is
    /// a = c0 (u - u_n) - c1 v_n - c2 a_n, with c0 = 1/(beta dt^2), c1 = 1/(beta dt),
    /// c2 = 1/(2 beta) - 1.
    pub(crate) fn newmark_coefficients(&self, dt: f64) -> (f64, f64, f64) {
        (
            1.0 / (self.beta * dt * dt),
            1.0 / (self.beta * dt),
            1.0 / (2.0 * self.beta) - 1.0,
        )
    }

    /// Checks ranges.
    pub fn validate(&self) -> Result<()> {
        if !(self.beta > 0.0 && self.beta <= 0.5) {
            return Err(Error::Parameter(format!(
                "Newmark beta = {} must be in (0, 0.5]",
                self.beta
            )));
        }
        if !(self.gamma >= 0.5 && self.gamma <= 1.0) {
            return Err(Error::Parameter(format!(
                "Newmark gamma = {} must be in [0.5, 1]",
                self.gamma
            )));
        }
        if !(self.alpha_mass >= 0.0 && self.beta_stiffness >= 0.0) {
            return Err(Error::Parameter(
                "Rayleigh damping coefficients must be non-negative".into(),
            ));
        }
        Ok(())
    }
}

/// Which elastic response a static analysis uses for a viscoelastic material.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ElasticLimit {
    /// The instantaneous response (G(0) = 1): the elastic law as given.
    #[default]
    Instantaneous,
    /// The fully relaxed response: the element (shear) part scaled by g_inf.
    LongTerm,
}
