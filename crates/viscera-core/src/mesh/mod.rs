//! Tetrahedral meshes: validation on construction, reference geometry, quality measures.

mod generate;
pub(crate) mod tet_mesh;

pub use tet_mesh::{TetMesh, MAX_COORDINATE, MAX_NODES, MAX_TETS, MIN_EXTENT};
