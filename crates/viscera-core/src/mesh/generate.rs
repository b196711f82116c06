//! Structured meshes for tests, examples and convergence studies.

use super::TetMesh;
use crate::error::{Error, Result};

/// Kuhn split of a cube into 6 positively oriented tetrahedra, all sharing the diagonal 0-7,
/// with corner k at offset ((k & 1), (k >> 1) & 1, (k >> 2) & 1). Conforming across cubes.
const KUHN: [[usize; 4]; 6] = [
    [0, 1, 3, 7],
    [0, 3, 2, 7],
    [0, 2, 6, 7],
    [0, 6, 4, 7],
    [0, 4, 5, 7],
    [0, 5, 1, 7],
];

impl TetMesh {
    /// A box [0, lx] x [0, ly] x [0, lz] \[m\] of nx x ny x nz cubes, each split into 6
    /// tetrahedra: (nx+1)(ny+1)(nz+1) nodes, 6 nx ny nz elements. Node (i, j, k) has index
    /// i + (nx+1) (j + (ny+1) k). Fails with `Error::Mesh` beyond [`super::MAX_TETS`]
    /// tetrahedra or [`super::MAX_NODES`] nodes.
    pub fn box_grid(n: [usize; 3], l: [f64; 3]) -> Result<Self> {
        if n.contains(&0) || l.iter().any(|&x| !(x > 0.0 && x.is_finite())) {
            return Err(Error::Mesh(format!(
                "box_grid needs at least one cell per direction and positive lengths, got {n:?} cells and {l:?} m"
            )));
        }
        let [nx, ny, nz] = n;
        // Sizes in checked arithmetic, refused beyond the limits before anything is allocated.
        let n_nodes = (nx.checked_add(1))
            .zip(ny.checked_add(1))
            .zip(nz.checked_add(1))
            .and_then(|((a, b), c)| a.checked_mul(b)?.checked_mul(c));
        let n_tets = nx.checked_mul(ny).and_then(|c| c.checked_mul(nz)?.checked_mul(6));
        super::tet_mesh::check_size(&format!("box_grid with {n:?} cells"), n_nodes, n_tets)?;
        let id = |i: usize, j: usize, k: usize| i + (nx + 1) * (j + (ny + 1) * k);
        let mut points = Vec::with_capacity((nx + 1) * (ny + 1) * (nz + 1));
        for k in 0..=nz {
            for j in 0..=ny {
                for i in 0..=nx {
                    points.push([
                        l[0] * i as f64 / nx as f64,
                        l[1] * j as f64 / ny as f64,
                        l[2] * k as f64 / nz as f64,
                    ]);
                }
            }
        }
        let mut tets = Vec::with_capacity(6 * nx * ny * nz);
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    let corner = |c: usize| id(i + (c & 1), j + ((c >> 1) & 1), k + ((c >> 2) & 1));
                    for t in KUHN {
                        tets.push(t.map(corner));
                    }
                }
            }
        }
        TetMesh::new(points, tets)
    }

    /// The same mesh with every node moved by `offset(index, point)`: for distorted-mesh tests.
    /// Fails (rather than flipping elements) if the result has inverted or degenerate elements.
    pub fn perturbed<F: Fn(usize, [f64; 3]) -> [f64; 3]>(&self, offset: F) -> Result<Self> {
        let points = self
            .points()
            .iter()
            .enumerate()
            .map(|(a, &p)| {
                let d = offset(a, p);
                [p[0] + d[0], p[1] + d[1], p[2] + d[2]]
            })
            .collect();
        TetMesh::new(points, self.tets().to_vec())
    }
}
