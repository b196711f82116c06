//! The reference (undeformed) tetrahedral mesh, validated once when it is built.

use crate::error::{Error, Result};

/// Largest number of element indices quoted in an error message.
const MAX_QUOTED: usize = 20;

/// A linear tetrahedral mesh in its reference configuration (coordinates in metres).
///
/// Construction checks everything that would otherwise surface later as a NaN or a panic:
/// finite coordinates, node indices in range, no repeated node in an element, every node used by
/// some element, and strictly positive element volumes (node order x0..x3 with
/// det[x1-x0, x2-x0, x3-x0] > 0). Inverted and degenerate elements are reported with their
/// indices; nothing is reordered silently.
#[derive(Debug, Clone)]
pub struct TetMesh {
    points: Vec<[f64; 3]>,
    tets: Vec<[usize; 4]>,
    volumes: Vec<f64>,
}

impl TetMesh {
    /// Builds and validates a mesh from node coordinates [m] and tetrahedra (0-based node indices).
    ///
    /// `degenerate_tol` is the relative volume below which an element counts as degenerate:
    /// |V_e| < tol * h_e^3 with h_e the element's longest edge (a regular tetrahedron has
    /// V/h^3 = 0.118). `TetMesh::new` uses 1e-8.
    pub fn with_tolerance(points: Vec<[f64; 3]>, tets: Vec<[usize; 4]>, degenerate_tol: f64) -> Result<Self> {
        if points.is_empty() || tets.is_empty() {
            return Err(Error::Mesh(format!(
                "the mesh has {} node(s) and {} tetrahedra; a solid needs at least 4 nodes and 1 tetrahedron",
                points.len(),
                tets.len()
            )));
        }
        if let Some((i, p)) = points
            .iter()
            .enumerate()
            .find(|(_, p)| p.iter().any(|c| !c.is_finite()))
        {
            return Err(Error::Mesh(format!(
                "node {i} has a non-finite coordinate {p:?}: fix or remove it before building the model"
            )));
        }
        let n = points.len();
        let mut used = vec![false; n];
        for (e, t) in tets.iter().enumerate() {
            for (k, &a) in t.iter().enumerate() {
                if a >= n {
                    return Err(Error::Mesh(format!(
                        "tetrahedron {e} refers to node {a}, but there are only {n} nodes (indices are 0-based)"
                    )));
                }
                if t[..k].contains(&a) {
                    return Err(Error::Mesh(format!(
                        "tetrahedron {e} repeats node {a}: {t:?} is not a tetrahedron"
                    )));
                }
                used[a] = true;
            }
        }
        let unused: Vec<usize> = (0..n).filter(|&a| !used[a]).collect();
        if !unused.is_empty() {
            return Err(Error::Mesh(format!(
                "{} node(s) belong to no tetrahedron (first: {:?}); remove unreferenced nodes and renumber, \
                 since they would make the stiffness matrix singular",
                unused.len(),
                &unused[..unused.len().min(MAX_QUOTED)]
            )));
        }
        let mut volumes = Vec::with_capacity(tets.len());
        let (mut inverted, mut degenerate) = (Vec::new(), Vec::new());
        for (e, t) in tets.iter().enumerate() {
            let x = t.map(|a| points[a]);
            let v = signed_volume(&x);
            let h = longest_edge(&x);
            if v.abs() < degenerate_tol * h * h * h {
                degenerate.push(e);
            } else if v < 0.0 {
                inverted.push(e);
            }
            volumes.push(v);
        }
        if !degenerate.is_empty() {
            return Err(Error::BadElements {
                kind: "degenerate",
                count: degenerate.len(),
                elements: degenerate.into_iter().take(MAX_QUOTED).collect(),
                hint: "their four nodes are (nearly) coplanar; remesh or remove them",
            });
        }
        if !inverted.is_empty() {
            return Err(Error::BadElements {
                kind: "inverted",
                count: inverted.len(),
                elements: inverted.into_iter().take(MAX_QUOTED).collect(),
                hint: "they have negative volume; swap two nodes of each (e.g. the last two) so that det[x1-x0, x2-x0, x3-x0] > 0",
            });
        }
        Ok(Self { points, tets, volumes })
    }

    /// Builds and validates a mesh with the default degeneracy tolerance (1e-8).
    pub fn new(points: Vec<[f64; 3]>, tets: Vec<[usize; 4]>) -> Result<Self> {
        Self::with_tolerance(points, tets, 1e-8)
    }

    /// Node coordinates [m].
    pub fn points(&self) -> &[[f64; 3]] {
        &self.points
    }
    /// Tetrahedra as 0-based node indices.
    pub fn tets(&self) -> &[[usize; 4]] {
        &self.tets
    }
    /// Reference element volumes [m^3], all positive.
    pub fn volumes(&self) -> &[f64] {
        &self.volumes
    }
    /// Number of nodes.
    pub fn n_nodes(&self) -> usize {
        self.points.len()
    }
    /// Number of tetrahedra.
    pub fn n_tets(&self) -> usize {
        self.tets.len()
    }
    /// Total reference volume [m^3].
    pub fn volume(&self) -> f64 {
        self.volumes.iter().sum()
    }
    /// Node coordinates of element `e`.
    pub fn element_points(&self, e: usize) -> [[f64; 3]; 4] {
        self.tets[e].map(|a| self.points[a])
    }

    /// The boundary triangles (faces used by exactly one tetrahedron), outward-oriented
    /// (counter-clockwise seen from outside), as node index triples.
    pub fn boundary_faces(&self) -> Vec<[usize; 3]> {
        use std::collections::HashMap;
        // Faces opposite each node, ordered so that the normal points away from that node.
        const FACES: [[usize; 3]; 4] = [[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]];
        let mut count: HashMap<[usize; 3], (usize, [usize; 3])> = HashMap::with_capacity(self.tets.len() * 2);
        for t in &self.tets {
            for f in FACES {
                let face = f.map(|k| t[k]);
                let mut key = face;
                key.sort_unstable();
                count.entry(key).and_modify(|c| c.0 += 1).or_insert((1, face));
            }
        }
        let mut faces: Vec<[usize; 3]> = count.into_values().filter(|c| c.0 == 1).map(|c| c.1).collect();
        faces.sort_unstable();
        faces
    }
}

/// Signed volume det[x1-x0, x2-x0, x3-x0] / 6.
pub(crate) fn signed_volume(x: &[[f64; 3]; 4]) -> f64 {
    let a = sub(x[1], x[0]);
    let b = sub(x[2], x[0]);
    let c = sub(x[3], x[0]);
    dot(a, cross(b, c)) / 6.0
}

fn longest_edge(x: &[[f64; 3]; 4]) -> f64 {
    let mut h2: f64 = 0.0;
    for i in 0..4 {
        for j in i + 1..4 {
            let d = sub(x[i], x[j]);
            h2 = h2.max(dot(d, d));
        }
    }
    h2.sqrt()
}

#[inline]
pub(crate) fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
#[inline]
pub(crate) fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
#[inline]
pub(crate) fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
