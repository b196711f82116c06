//! Nonlinear and linear solvers: the Newton-Raphson step with line search and cut-back, and the
//! sparse direct solve.

pub(crate) mod augmented;
pub(crate) mod linear;
pub(crate) mod newton;
pub(crate) mod ordering;
mod supernodal32;

pub use augmented::AnpSolve;
pub use linear::Timings;
pub use newton::{Solver, StepInfo};
