//! Models evaluated online: the reduced model and, for side-by-side comparison, the full one.
//!
//! The offline stage (snapshots, POD, projection or ECSW sampling) runs in Python and hands plain
//! arrays to [`ReducedRuntime`], the immutable online model; [`RomState`] is its mutable state,
//! stepped by [`ReducedRuntime::step`] with a spherical [`Probe`] in contact with the surface.
//! The runtime's Newton calls a [`ReducedOperator`]: the paper-way [`LinearOperator`] or the
//! hyper-reduced nonlinear viscoelastic [`HyperOperator`] (trained by [`ecsw_contributions`]).
//! [`FullRuntime`] steps the full nonlinear viscoelastic [`Model`](crate::Model) with the same
//! probe, the same [`StepOutput`] and the same surface rows ([`FullState`] is its state).
//! [`PatchedRuntime`] steps node-patch local bases, one [`ReducedRuntime`] per patch, chosen by
//! where the organ is loaded (docs/local-bases.md).

mod coverage;
mod dense;
mod ecsw;
mod error_check;
mod full_runtime;
mod hyper;
mod kernel;
mod linear;
mod operator;
mod runtime;

pub use coverage::{Coverage, DEFAULT_ERROR_THRESHOLD};
pub use ecsw::{ecsw_contributions, EcswContributions};
pub use error_check::{CheckLoads, ErrorCheck, ErrorEstimate, ProbePointEstimate};
pub use full_runtime::{FullRuntime, FullRuntimeParams, FullState};
pub use hyper::{HyperOperator, HyperReduction, HyperState};
pub use linear::{LinearOperator, LinearState};
pub use operator::{Operator, OperatorState, ReducedOperator, SurfaceLoads, TangentCache};

#[cfg(test)]
pub(crate) use runtime::patched_fixture;
pub use runtime::{
    PatchedRuntime, PatchedState, PatchedStepOutput, Probe, ReducedModelData, ReducedRuntime, RomState, StepOutput,
    DEFAULT_HYSTERESIS, DEFAULT_STIFFNESS_FACTOR,
};
