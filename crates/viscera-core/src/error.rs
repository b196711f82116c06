//! One error enum for the whole core. Every variant names the problem and the fix, because these
//! messages reach users unchanged (the Python layer maps each variant to one exception class).

use thiserror::Error;

/// Result alias used across the core.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong in the core, grouped by what the user must change.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum Error {
    /// The mesh is unusable as given (bad indices, NaN coordinates, unreferenced nodes ...).
    #[error("invalid mesh: {0}")]
    Mesh(String),
    /// Tetrahedra with non-positive or near-zero reference volume; `elements` lists (some of) them.
    #[error("{kind} tetrahedra in the reference mesh: {count} element(s), first indices {elements:?}; {hint}")]
    BadElements {
        /// "inverted" or "degenerate".
        kind: &'static str,
        /// How many elements are affected in total.
        count: usize,
        /// The first affected element indices (at most 20).
        elements: Vec<usize>,
        /// What to do about it.
        hint: &'static str,
    },
    /// A material parameter is out of its physical range.
    #[error("invalid material: {0}")]
    Material(String),
    /// A boundary condition or load refers to something that does not exist or is inconsistent.
    #[error("invalid boundary condition: {0}")]
    BoundaryCondition(String),
    /// Solver or analysis settings out of range.
    #[error("invalid parameter: {0}")]
    Parameter(String),
    /// The stiffness matrix is singular: usually rigid-body motion is not prevented.
    #[error("singular system: {0}")]
    Singular(String),
    /// An element turned inside out (J <= 0) during the solve.
    #[error("element {element} inverted (J = {jacobian:.3e}) at t = {time}: the load step is too large or the load is beyond what the mesh can carry")]
    Inverted {
        /// Element index.
        element: usize,
        /// Its volume ratio.
        jacobian: f64,
        /// Time at which it happened.
        time: f64,
    },
    /// Newton could not converge even after all step cut-backs.
    #[error("Newton did not converge at t = {time} after {cutbacks} cut-back(s) (smallest step {dt:.3e}): {reason}. Try more load steps, a smaller time step, more iterations, or check that the load is not beyond the structure's limit")]
    NotConverged {
        /// Time (or load factor) that could not be reached.
        time: f64,
        /// Number of cut-backs tried.
        cutbacks: usize,
        /// The smallest step tried.
        dt: f64,
        /// What failed last.
        reason: String,
    },
    /// A state does not belong to the model it is used with.
    #[error("state does not match model: {0}")]
    StateMismatch(String),
    /// The arrays of a reduced model (basis, reduced stiffness, surface, creep terms) are inconsistent.
    #[error("invalid reduced model: {0}")]
    ReducedModel(String),
    /// An operating-system I/O operation failed (e.g. binding the haptic UDP socket).
    #[error("I/O error: {0}")]
    Io(String),
}
