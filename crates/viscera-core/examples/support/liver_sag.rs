//! The static sag the solver benchmarks time (`liver_gravity`, `anp_ratio`): the mesh file's
//! organ under gravity, rho g = [0, 0, -9810] N/m^3, its fixed nodes held, solved in 10 load
//! steps. One definition, shared through `#[path]` with `mesh_file.rs`.

use std::sync::Arc;

use viscera_core::material::Hyperelastic;
use viscera_core::mesh::TetMesh;
use viscera_core::{ElementKind, Load, Model, TimeFunction};

use super::mesh_file::{AnyResult, MeshFile};

/// Load steps of the sag solve.
pub const LOAD_STEPS: usize = 10;

/// The model of the sag: `mesh` with `material` and `element` (`None`: the builder's default for
/// the material), its fixed nodes held, gravity on.
pub fn sag_model(mesh: &MeshFile, material: Arc<dyn Hyperelastic>, element: Option<ElementKind>) -> AnyResult<Model> {
    let mut builder = Model::builder(TetMesh::new(mesh.points.clone(), mesh.tets.clone())?, material);
    if let Some(kind) = element {
        builder = builder.element(kind);
    }
    let model = builder
        .fix(mesh.fixed.clone())
        .load(Load::BodyForce {
            density: [0.0, 0.0, -9810.0],
            time: TimeFunction::Constant,
        })
        .build()?;
    Ok(model)
}

/// Largest nodal displacement magnitude [m] of the node-major field `u` (3N).
pub fn max_displacement(u: &[f64]) -> f64 {
    u.chunks_exact(3)
        .map(|d| (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt())
        .fold(0.0f64, f64::max)
}
