//! # viscera-core
//!
//! Nonlinear visco-hyperelastic finite elements for soft organs: total-Lagrangian linear
//! tetrahedra (plain and locking-free average-nodal-pressure), hyperelastic laws behind one trait,
//! Fung's quasi-linear viscoelasticity with a Prony series, Newton-Raphson with line search and
//! automatic cut-back, quasi-static and implicit dynamic time stepping.
//!
//! The [`Model`] (mesh, material, boundary conditions) is immutable; the [`State`] (displacements,
//! velocities, viscoelastic internal variables, time) is mutable and stepped by a [`Solver`], as
//! MuJoCo separates mjModel and mjData. Units are SI throughout (m, kg, s, N, Pa).
//!
//! ```
//! use std::sync::Arc;
//! use viscera_core::{material::CompressibleNeoHookean, mesh::TetMesh, ElasticLimit, Model, Solver, State};
//! // One tetrahedron, three nodes fixed, the fourth pulled.
//! let mesh = TetMesh::new(
//!     vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
//!     vec![[0, 1, 2, 3]],
//! ).unwrap();
//! let material = Arc::new(CompressibleNeoHookean::new(1e3, 1e3).unwrap());
//! let model = Model::builder(mesh, material)
//!     .fix(vec![0, 1, 2])
//!     .load(viscera_core::Load::NodalForce { nodes: vec![3], force: [0.0, 0.0, 10.0], time: Default::default() })
//!     .build()
//!     .unwrap();
//! let mut state = State::new(&model);
//! Solver::default().solve_static(&model, &mut state, 4, ElasticLimit::Instantaneous).unwrap();
//! assert!(state.displacement()[11] > 0.0);
//! ```

// Index loops mirror the component equations they implement (f_a = V F S dN_a, K_ab ...).
#![allow(clippy::needless_range_loop)]
// `!(x > 0.0)` is deliberate throughout: it rejects NaN together with the out-of-range values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

mod analysis;
mod assembly;
pub mod contact;
pub mod element;
pub mod error;
pub mod interaction;
mod loads;
pub mod material;
pub mod mesh;
mod model;
mod params;
pub mod realtime;
pub mod rom;
mod solver;
mod state;
pub mod viscous;

pub use analysis::{Assembled, Fields, SparseMatrix};
pub use assembly::global::AssemblyWorkspace;
pub use element::ElementKind;
pub use error::{Error, Result};
pub use interaction::{Interaction, ProbeContact};
pub use loads::{Dirichlet, Load, TimeFunction};
pub use model::{Model, ModelBuilder};
pub use params::{DynamicParams, ElasticLimit, NewtonParams, MAX_LOAD_STEPS, MAX_TIME_STEPS};
pub use solver::{AnpSolve, Solver, StepInfo, Timings};
pub use state::{Response, State};
pub use viscous::Prony;
