//! Reduced-order models evaluated online.
//!
//! The offline stage (snapshots, POD, projection, creep fitting) runs in Python and hands plain
//! arrays to [`ReducedRuntime`], the immutable online model; [`RomState`] is its mutable state,
//! stepped by [`ReducedRuntime::step`] with a spherical [`Probe`] in contact with the surface.

mod runtime;

pub use runtime::{
    Probe, ReducedModelData, ReducedRuntime, RomState, StepOutput, CONTACT_MARGIN, DEFAULT_STIFFNESS_FACTOR,
};
