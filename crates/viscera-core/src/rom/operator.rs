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

/// Where the surface is loaded at the start of a step: (surface-local node, weight \[N\]) pairs (the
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

/// The operator tangent a state keeps for the Newton stage to reuse (a modified Newton method: the
/// residual is always the exact one, so the converged xi is the same; only the iteration matrix is
/// older). Written after every fresh tangent evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct TangentCache {
    /// The last operator tangent K_r (r x r row-major) [N/m], valid when `valid`.
    k: Vec<f64>,
    valid: bool,
    /// False: a fresh tangent at every iteration (full Newton).
    reuse: bool,
    /// Number of fresh tangent evaluations so far (for checks and benchmarks).
    evaluations: u64,
    /// Scratch of the Newton stage: the last update taken with the kept tangent (r), undone if
    /// the residual grew.
    pub(crate) update: Vec<f64>,
}

impl TangentCache {
    /// An empty cache for r modes (reuse on).
    pub fn new(r: usize) -> Self {
        Self {
            k: vec![0.0; r * r],
            valid: false,
            reuse: true,
            evaluations: 0,
            update: vec![0.0; r],
        }
    }
    /// The kept tangent, if there is one and reuse is on.
    pub fn tangent(&self) -> Option<&[f64]> {
        (self.valid && self.reuse).then_some(&self.k[..])
    }
    /// Keeps `k` (r x r), a fresh tangent.
    pub fn store(&mut self, k: &[f64]) {
        self.k.copy_from_slice(k);
        self.valid = true;
        self.evaluations += 1;
    }
    /// Turns reuse on (default) or off (full Newton: a fresh tangent at every iteration).
    pub fn set_reuse(&mut self, reuse: bool) {
        self.reuse = reuse;
    }
    /// Number of fresh tangent evaluations stored so far.
    pub fn evaluations(&self) -> u64 {
        self.evaluations
    }
}

/// A reduced internal-force operator with its own state (see the module documentation).
pub trait ReducedOperator {
    /// What the operator carries between steps (internal variables) and its scratch.
    type State;
    /// Number of modes r.
    fn n_modes(&self) -> usize;
    /// A state at rest at t = 0.
    fn new_state(&self) -> Self::State;
    /// dt \[s\], loads => the step's constants.
    fn begin_step(&self, state: &mut Self::State, dt: f64, loads: &SurfaceLoads<'_>);
    /// xi => f_r(xi) into `f` (r) and K_r(xi) into `k` (r x r row-major, symmetric), overwritten.
    /// Errors: an element or node patch inverts at xi ([`crate::Error::Inverted`]).
    fn force_and_tangent(&self, state: &mut Self::State, xi: &[f64], f: &mut [f64], k: &mut [f64]) -> Result<()>;
    /// xi => f_r(xi) only (the Newton stage calls it when it reuses a kept tangent, see
    /// [`Self::tangent_cache`]). The default evaluates the tangent too and allocates: operators
    /// without a tangent cache are never asked for it in the loop.
    fn force(&self, state: &mut Self::State, xi: &[f64], f: &mut [f64]) -> Result<()> {
        let r = self.n_modes();
        let mut k = vec![0.0; r * r];
        self.force_and_tangent(state, xi, f, &mut k)
    }
    /// The state's kept tangent, for operators whose tangent costs much more than their force
    /// (the Newton stage then reuses it while the iteration contracts); None: a fresh tangent at
    /// every iteration.
    fn tangent_cache<'s>(&self, _state: &'s mut Self::State) -> Option<&'s mut TangentCache> {
        None
    }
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
// One per RomState, never in a collection: the size difference costs nothing, a Box would cost an
// indirection on the haptic path.
#[allow(clippy::large_enum_variant)]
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
    fn force(&self, state: &mut HyperState, xi: &[f64], f: &mut [f64]) -> Result<()> {
        self.force(state, xi, f)
    }
    fn tangent_cache<'s>(&self, state: &'s mut HyperState) -> Option<&'s mut TangentCache> {
        Some(state.tangent_cache_mut())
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
    fn force(&self, state: &mut OperatorState, xi: &[f64], f: &mut [f64]) -> Result<()> {
        match (self, state) {
            (Self::Linear(o), OperatorState::Linear(s)) => ReducedOperator::force(o, s, xi, f),
            (Self::Hyper(o), OperatorState::Hyper(s)) => ReducedOperator::force(o, s, xi, f),
            _ => unreachable!("operator states come from the same operator's new_state"),
        }
    }
    fn tangent_cache<'s>(&self, state: &'s mut OperatorState) -> Option<&'s mut TangentCache> {
        match (self, state) {
            (Self::Linear(o), OperatorState::Linear(s)) => ReducedOperator::tangent_cache(o, s),
            (Self::Hyper(o), OperatorState::Hyper(s)) => ReducedOperator::tangent_cache(o, s),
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
