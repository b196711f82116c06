//! Models evaluated online: the reduced model and, for side-by-side comparison, the full one.
//!
//! The offline stage (snapshots, POD, projection, creep fitting) runs in Python and hands plain
//! arrays to [`ReducedRuntime`], the immutable online model; [`RomState`] is its mutable state,
//! stepped by [`ReducedRuntime::step`] with a spherical [`Probe`] in contact with the surface.
//! [`FullRuntime`] steps the full nonlinear viscoelastic [`Model`](crate::Model) with the same
//! probe, the same [`StepOutput`] and the same surface rows ([`FullState`] is its state).

mod full_runtime;
mod runtime;

pub use full_runtime::{FullRuntime, FullRuntimeParams, FullState};

pub use runtime::{Probe, ReducedModelData, ReducedRuntime, RomState, StepOutput, DEFAULT_STIFFNESS_FACTOR};
