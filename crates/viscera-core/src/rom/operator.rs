//! The reduced operator the online Newton of [`super::ReducedRuntime`] calls: the reduced internal
//! force f_r(xi) (r) and tangent K_r(xi) (r x r) at reduced coordinates xi, with the viscoelastic
//! state it carries between steps. One step of length dt is
//!
//! ```text
//! begin_step(dt, surface loads)                  step constants (history stress, creep terms)
//! Newton on  f_r(xi) - V_s^T f_ext - V_s^T f_c(xi) = 0   (force_and_tangent at each iterate)
//! commit(xi)                                     internal variables at t + dt
//! ```
//!
//! Two implementations: [`LinearOperator`] (the founding paper's model: K_r = B^T K B, creep by
//! fitted per-node creep terms) and [`HyperOperator`] (the Galerkin projection of the full
//! nonlinear viscoelastic model, integrated by ECSW). [`Operator`] holds either, so the runtime, the
//! real-time loop and the bindings are the same for both.

use crate::error::Result;

use super::hyper::{HyperOperator, HyperState};
use super::linear::{LinearOperator, LinearState};

/// Where the surface is loaded at the start of a step: (surface-local node, weight [N]) pairs (the
/// frozen contact elements' forces shared out with their barycentric weights, then the external
/// nodal force magnitudes) and the most loaded node. Operators whose response depends on where the load acts (the fitted
/// creep terms of [`LinearOperator`]) read it; the others ignore it.
#[derive(Debug, Clone, Copy)]
pub struct SurfaceLoads<'a> {
    /// Loaded surface nodes with their load magnitudes.
    pub loaded: &'a [(usize, f64)],
    /// The loaded surface node with the largest load (None if nothing loads the surface).
    pub nearest: Option<usize>,
}

/// A reduced internal-force operator with its own state (see the module documentation).
pub trait ReducedOperator {
    /// What the operator carries between steps (internal variables) and its scratch.
    type State;
    /// Number of modes r.
    fn n_modes(&self) -> usize;
    /// A state at rest at t = 0.
    fn new_state(&self) -> Self::State;
    /// dt [s], loads => the step's constants.
    fn begin_step(&self, state: &mut Self::State, dt: f64, loads: &SurfaceLoads<'_>);
    /// xi => f_r(xi) into `f` (r) and K_r(xi) into `k` (r x r row-major, symmetric), overwritten.
    /// Errors: an element or node patch inverts at xi ([`crate::Error::Inverted`]).
    fn force_and_tangent(&self, state: &mut Self::State, xi: &[f64], f: &mut [f64], k: &mut [f64]) -> Result<()>;
    /// xi^{n+1} => internal variables at the end of the step.
    fn commit(&self, state: &mut Self::State, xi: &[f64], dt: f64);
}

/// Either reduced operator (held once per runtime, so the size difference of the variants does
/// not matter).
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)]
pub enum Operator {
    /// The paper-way linear model.
    Linear(LinearOperator),
    /// The hyper-reduced nonlinear viscoelastic model.
    Hyper(HyperOperator),
}

/// The state of an [`Operator`].
#[derive(Debug, Clone, PartialEq)]
pub enum OperatorState {
    /// State of [`Operator::Linear`].
    Linear(LinearState),
    /// State of [`Operator::Hyper`].
    Hyper(HyperState),
}

impl Operator {
    /// "linear" or "hyper".
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Linear(_) => "linear",
            Self::Hyper(_) => "hyper",
        }
    }
}

impl ReducedOperator for LinearOperator {
    type State = LinearState;
    fn n_modes(&self) -> usize {
        self.n_modes()
    }
    fn new_state(&self) -> LinearState {
        self.new_state()
    }
    fn begin_step(&self, state: &mut LinearState, dt: f64, loads: &SurfaceLoads<'_>) {
        self.update_creep_terms(state, loads);
        self.creep_factor(state, dt);
    }
    fn force_and_tangent(&self, state: &mut LinearState, xi: &[f64], f: &mut [f64], k: &mut [f64]) -> Result<()> {
        self.force_and_tangent(state, xi, f, k);
        Ok(())
    }
    fn commit(&self, state: &mut LinearState, xi: &[f64], _dt: f64) {
        self.commit(state, xi);
    }
}

impl ReducedOperator for HyperOperator {
    type State = HyperState;
    fn n_modes(&self) -> usize {
        self.n_modes()
    }
    fn new_state(&self) -> HyperState {
        self.new_state()
    }
    fn begin_step(&self, state: &mut HyperState, dt: f64, _loads: &SurfaceLoads<'_>) {
        self.begin_step(state, dt);
    }
    fn force_and_tangent(&self, state: &mut HyperState, xi: &[f64], f: &mut [f64], k: &mut [f64]) -> Result<()> {
        self.force_and_tangent(state, xi, f, Some(k))
    }
    fn commit(&self, state: &mut HyperState, xi: &[f64], _dt: f64) {
        self.commit(state, xi);
    }
}

impl ReducedOperator for Operator {
    type State = OperatorState;
    fn n_modes(&self) -> usize {
        match self {
            Self::Linear(o) => o.n_modes(),
            Self::Hyper(o) => o.n_modes(),
        }
    }
    fn new_state(&self) -> OperatorState {
        match self {
            Self::Linear(o) => OperatorState::Linear(o.new_state()),
            Self::Hyper(o) => OperatorState::Hyper(o.new_state()),
        }
    }
    fn begin_step(&self, state: &mut OperatorState, dt: f64, loads: &SurfaceLoads<'_>) {
        match (self, state) {
            (Self::Linear(o), OperatorState::Linear(s)) => ReducedOperator::begin_step(o, s, dt, loads),
            (Self::Hyper(o), OperatorState::Hyper(s)) => ReducedOperator::begin_step(o, s, dt, loads),
            _ => unreachable!("operator states come from the same operator's new_state"),
        }
    }
    fn force_and_tangent(&self, state: &mut OperatorState, xi: &[f64], f: &mut [f64], k: &mut [f64]) -> Result<()> {
        match (self, state) {
            (Self::Linear(o), OperatorState::Linear(s)) => ReducedOperator::force_and_tangent(o, s, xi, f, k),
            (Self::Hyper(o), OperatorState::Hyper(s)) => ReducedOperator::force_and_tangent(o, s, xi, f, k),
            _ => unreachable!("operator states come from the same operator's new_state"),
        }
    }
    fn commit(&self, state: &mut OperatorState, xi: &[f64], dt: f64) {
        match (self, state) {
            (Self::Linear(o), OperatorState::Linear(s)) => ReducedOperator::commit(o, s, xi, dt),
            (Self::Hyper(o), OperatorState::Hyper(s)) => ReducedOperator::commit(o, s, xi, dt),
            _ => unreachable!("operator states come from the same operator's new_state"),
        }
    }
}
