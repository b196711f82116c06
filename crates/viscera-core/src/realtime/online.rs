//! The models a [`RealtimeLoop`](super::RealtimeLoop) can step: the reduced runtime (1 kHz and
//! more), the patched model (one reduced runtime per surface patch, [`PatchedRuntime`]) or the
//! full nonlinear model (at whatever rate it reaches), behind one enum so the loop, its
//! snapshots, the error check and the haptic server are the same for all.

use std::sync::Arc;

use crate::error::Result;
use crate::rom::{FullRuntime, FullState, PatchedRuntime, PatchedState, Probe, ReducedRuntime, RomState, StepOutput};

/// An online model for the loop; build it with `From` (`Arc<ReducedRuntime>`,
/// `Arc<PatchedRuntime>` or `Arc<FullRuntime>`).
#[derive(Debug, Clone)]
pub enum LoopModel {
    /// The reduced model ([`ReducedRuntime`]).
    Reduced(Arc<ReducedRuntime>),
    /// The patched model ([`PatchedRuntime`]): the reduced model of the patch nearest to the load.
    Patched(Arc<PatchedRuntime>),
    /// The full nonlinear model ([`FullRuntime`]).
    Full(Arc<FullRuntime>),
}

impl From<Arc<ReducedRuntime>> for LoopModel {
    fn from(r: Arc<ReducedRuntime>) -> Self {
        Self::Reduced(r)
    }
}

impl From<Arc<PatchedRuntime>> for LoopModel {
    fn from(r: Arc<PatchedRuntime>) -> Self {
        Self::Patched(r)
    }
}

impl From<Arc<FullRuntime>> for LoopModel {
    fn from(r: Arc<FullRuntime>) -> Self {
        Self::Full(r)
    }
}

/// The state of a [`LoopModel`].
#[derive(Debug)]
pub(crate) enum LoopState {
    Reduced(Box<RomState>),
    Patched(Box<PatchedState>),
    Full(Box<FullState>),
}

impl LoopModel {
    /// "reduced", "patched" or "full".
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Reduced(_) => "reduced",
            Self::Patched(_) => "patched",
            Self::Full(_) => "full",
        }
    }
    /// Number of surface nodes s.
    pub fn n_surface(&self) -> usize {
        match self {
            Self::Reduced(r) => r.n_surface(),
            Self::Patched(r) => r.n_surface(),
            Self::Full(r) => r.n_surface(),
        }
    }
    /// Surface node indices (s): the row order of the snapshots' surface positions.
    pub fn surface_nodes(&self) -> &[usize] {
        match self {
            Self::Reduced(r) => r.surface_nodes(),
            Self::Patched(r) => r.surface_nodes(),
            Self::Full(r) => r.surface_nodes(),
        }
    }
    /// Reference surface positions X_s (3s) \[m\].
    pub fn reference_surface(&self) -> &[f64] {
        match self {
            Self::Reduced(r) => r.reference_surface(),
            Self::Patched(r) => r.reference_surface(),
            Self::Full(r) => r.reference_surface(),
        }
    }
    /// The model's default penalty stiffness [N/m].
    pub fn default_contact_stiffness(&self) -> f64 {
        match self {
            Self::Reduced(r) => r.default_contact_stiffness(),
            Self::Patched(r) => r.default_contact_stiffness(),
            Self::Full(r) => r.default_contact_stiffness(),
        }
    }
    /// The longest step the loop gives the model \[s\] (None: no cap, the reduced model's exact
    /// creep recurrence takes any dt).
    pub fn max_dt(&self) -> Option<f64> {
        match self {
            Self::Reduced(_) | Self::Patched(_) => None,
            Self::Full(r) => Some(r.params().max_dt),
        }
    }

    /// Number of reduced coordinates r of the reduced model, the largest r_p over the patches of
    /// the patched model (its snapshots hold the active patch's r_a <= r), None for the full model.
    pub fn xi_len(&self) -> Option<usize> {
        match self {
            Self::Reduced(r) => Some(r.n_modes()),
            Self::Patched(r) => (0..r.n_patches()).map(|p| r.patch(p).n_modes()).max(),
            Self::Full(_) => None,
        }
    }

    /// Number of mesh nodes n.
    pub fn n_nodes(&self) -> usize {
        match self {
            Self::Reduced(r) => r.n_nodes(),
            Self::Patched(r) => r.n_nodes(),
            Self::Full(r) => r.n_nodes(),
        }
    }

    /// The displacements u (3n) \[m\] of reduced coordinates `xi`: u = V xi of the reduced model,
    /// u = V_p xi of patch `patch` of the patched model (the snapshot's active patch). Errors
    /// ([`crate::Error::Parameter`]): the full model (it has no reduced coordinates), a patch out
    /// of range or missing, a length that does not match.
    pub fn displacement_of(&self, patch: Option<usize>, xi: &[f64], out: &mut [f64]) -> Result<()> {
        match (self, patch) {
            (Self::Reduced(r), _) => r.displacement_of(xi, out),
            (Self::Patched(r), Some(p)) if p < r.n_patches() => r.patch(p).displacement_of(xi, out),
            (Self::Patched(r), p) => Err(crate::Error::Parameter(format!(
                "patch {p:?} is not one of the {} patches of the patched model",
                r.n_patches()
            ))),
            (Self::Full(_), _) => Err(crate::Error::Parameter(
                "the full model has no reduced coordinates".into(),
            )),
        }
    }

    /// The indicator the model computes in its own steps: the coverage of its training design
    /// when it carries one, else none.
    pub fn coverage_indicator(&self) -> super::ErrorIndicator {
        match self {
            Self::Reduced(r) if r.coverage().is_some() => super::ErrorIndicator::Coverage,
            Self::Patched(r) if r.patch(0).coverage().is_some() => super::ErrorIndicator::Coverage,
            _ => super::ErrorIndicator::None,
        }
    }

    /// The reduced coordinates xi of a reduced state (None for the full model).
    pub(crate) fn xi(st: &LoopState) -> Option<&[f64]> {
        match st {
            LoopState::Reduced(s) => Some(s.xi()),
            LoopState::Patched(s) => Some(s.xi()),
            LoopState::Full(_) => None,
        }
    }

    /// The active patch and the number of patch switches of a patched state (None otherwise).
    pub(crate) fn patch(st: &LoopState) -> Option<(usize, u64)> {
        match st {
            LoopState::Patched(s) => Some((s.active_patch(), s.switches())),
            _ => None,
        }
    }

    pub(crate) fn new_state(&self) -> LoopState {
        match self {
            Self::Reduced(r) => LoopState::Reduced(Box::new(r.new_state())),
            Self::Patched(r) => LoopState::Patched(Box::new(r.new_state())),
            Self::Full(r) => LoopState::Full(Box::new(r.new_state())),
        }
    }

    /// Back to rest at t = 0, keeping the state's memory (the full model's solver workspace).
    pub(crate) fn reset(&self, st: &mut LoopState) {
        let kept = match (self, &mut *st) {
            (Self::Full(r), LoopState::Full(s)) => r.reset(s).is_ok(),
            _ => false,
        };
        if !kept {
            *st = self.new_state();
        }
    }

    /// One step up to its force: the reduced models leave what the force does not need (the QLV
    /// commits, the neighbour patches' advance) for [`Self::finish_step`], which the loop calls
    /// after it has sent the force (and the next step runs first if it did not).
    pub(crate) fn step(&self, st: &mut LoopState, probe: Option<&Probe>, dt: f64) -> Result<StepOutput> {
        match (self, st) {
            (Self::Reduced(r), LoopState::Reduced(s)) => r.step_force(s, probe, dt),
            (Self::Patched(r), LoopState::Patched(s)) => r.step_force(s, probe, dt).map(|o| o.step),
            (Self::Full(r), LoopState::Full(s)) => r.step(s, probe, dt),
            (_, st) => {
                // Cannot happen (states come from new_state of the same model); recover anyway.
                *st = self.new_state();
                Err(crate::Error::StateMismatch(
                    "loop state of another model kind; reset".into(),
                ))
            }
        }
    }

    /// What the last [`Self::step`] left for after its force (nothing for the full model).
    pub(crate) fn finish_step(&self, st: &mut LoopState) {
        // Same model, same state kind (as in `step`): cannot fail.
        let _ = match (self, st) {
            (Self::Reduced(r), LoopState::Reduced(s)) => r.finish_step(s),
            (Self::Patched(r), LoopState::Patched(s)) => r.finish_step(s),
            _ => Ok(()),
        };
    }

    pub(crate) fn surface_positions(&self, st: &LoopState, out: &mut [f64]) -> Result<()> {
        match (self, st) {
            (Self::Reduced(r), LoopState::Reduced(s)) => r.surface_positions(s, out),
            (Self::Patched(r), LoopState::Patched(s)) => r.surface_positions(s, out),
            (Self::Full(r), LoopState::Full(s)) => r.surface_positions(s, out),
            _ => Err(crate::Error::StateMismatch("loop state of another model kind".into())),
        }
    }

    pub(crate) fn time(st: &LoopState) -> f64 {
        match st {
            LoopState::Reduced(s) => s.time(),
            LoopState::Patched(s) => s.time(),
            LoopState::Full(s) => s.time(),
        }
    }

    /// True if the state holds only finite numbers.
    pub(crate) fn is_finite(st: &LoopState) -> bool {
        match st {
            LoopState::Reduced(s) => s.xi().iter().all(|v| v.is_finite()),
            LoopState::Patched(s) => s.xi().iter().all(|v| v.is_finite()),
            LoopState::Full(s) => s.state().displacement().iter().all(|v| v.is_finite()),
        }
    }
}
