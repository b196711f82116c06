//! The reference (undeformed) tetrahedral mesh, validated once when it is built.

use crate::error::{Error, Result};

/// Largest number of element indices quoted in an error message.
const MAX_QUOTED: usize = 20;

/// Most tetrahedra a mesh may have. A model needs about 2 kB per tetrahedron (geometry,
/// sparsity pattern, factorisation), so this limit (50 million) is already ~100 GB: larger
/// requests are refused before anything is allocated instead of aborting the process.
pub const MAX_TETS: usize = 50_000_000;

/// Most nodes a mesh may have (a tetrahedral mesh has about 6 tetrahedra per node, so this
/// matches [`MAX_TETS`]).
pub const MAX_NODES: usize = MAX_TETS / 4;

/// Largest coordinate magnitude accepted \[m\]: 1 km. Coordinates are SI metres; an organ is
/// ~0.1 m across, so anything beyond this is a units mistake (mm or um given as m), and
/// coordinates beyond ~1e100 m would overflow the volume computation to inf or NaN.
pub const MAX_COORDINATE: f64 = 1e3;

/// Smallest bounding-box extent accepted \[m\]: 1 um. Smaller meshes are a units mistake (e.g.
/// metres scaled twice) and their volumes underflow to 0.
pub const MIN_EXTENT: f64 = 1e-6;

/// Nodes closer than this fraction of the bounding-box extent count as coincident.
const COINCIDENT_TOL: f64 = 1e-9;

/// Refuses a mesh of `n_nodes` nodes and `n_tets` tetrahedra beyond [`MAX_NODES`] / [`MAX_TETS`],
/// naming the request (`what`) and its approximate memory, before anything is allocated.
pub(crate) fn check_size(what: &str, n_nodes: Option<usize>, n_tets: Option<usize>) -> Result<()> {
    let describe = |n: Option<usize>| n.map_or_else(|| "more than 2^64".to_owned(), |n| n.to_string());
    let too_many_tets = n_tets.is_none_or(|n| n > MAX_TETS);
    let too_many_nodes = n_nodes.is_none_or(|n| n > MAX_NODES);
    if too_many_tets || too_many_nodes {
        // ~2 kB per tetrahedron once assembled (see MAX_TETS).
        let memory = n_tets.map_or_else(
            || "beyond any memory".to_owned(),
            |n| format!("about {:.3e} GB once assembled", n as f64 * 2048.0 / 1e9),
        );
        return Err(Error::Mesh(format!(
            "{what} would have {} nodes and {} tetrahedra ({memory}); the limits are \
             {MAX_NODES} nodes and {MAX_TETS} tetrahedra: use fewer cells or a coarser mesh",
            describe(n_nodes),
            describe(n_tets),
        )));
    }
    Ok(())
}

/// A linear tetrahedral mesh in its reference configuration (coordinates in metres).
///
/// Construction checks everything that would otherwise surface later as a NaN or a panic:
/// at most [`MAX_NODES`] nodes and [`MAX_TETS`] tetrahedra, finite coordinates in a plausible
/// range for metres (|x| <= [`MAX_COORDINATE`], extent >= [`MIN_EXTENT`]), node indices in
/// range, no repeated node in an element, every node used by some element, strictly positive
/// finite element volumes (node order x0..x3 with det[x1-x0, x2-x0, x3-x0] > 0), no two
/// tetrahedra on the same nodes and no two coincident nodes (a duplicated element or a mesh
/// listed twice would double the volume). Inverted and degenerate elements are reported with their
/// indices; nothing is reordered silently.
#[derive(Debug, Clone)]
pub struct TetMesh {
    points: Vec<[f64; 3]>,
    tets: Vec<[usize; 4]>,
    volumes: Vec<f64>,
}

impl TetMesh {
    /// Builds and validates a mesh from node coordinates \[m\] and tetrahedra (0-based node indices).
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
        check_size("the mesh", Some(points.len()), Some(tets.len()))?;
        if let Some((i, p)) = points
            .iter()
            .enumerate()
            .find(|(_, p)| p.iter().any(|c| !c.is_finite()))
        {
            return Err(Error::Mesh(format!(
                "node {i} has a non-finite coordinate {p:?}: fix or remove it before building the model"
            )));
        }
        let extent = check_scale(&points)?;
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
            if !v.is_finite() {
                return Err(Error::Mesh(format!(
                    "tetrahedron {e} has a non-finite volume {v} m^3: the coordinates are out of range for metres"
                )));
            }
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
        check_duplicate_tets(&tets)?;
        check_coincident_nodes(&points, extent)?;
        Ok(Self { points, tets, volumes })
    }

    /// Builds and validates a mesh with the default degeneracy tolerance (1e-8).
    pub fn new(points: Vec<[f64; 3]>, tets: Vec<[usize; 4]>) -> Result<Self> {
        Self::with_tolerance(points, tets, 1e-8)
    }

    /// Node coordinates \[m\].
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

/// Checks that the coordinates are plausible SI metres (|x| <= [`MAX_COORDINATE`], extent >=
/// [`MIN_EXTENT`]) and returns the bounding-box extent (largest side) [m].
fn check_scale(points: &[[f64; 3]]) -> Result<f64> {
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in points {
        for i in 0..3 {
            lo[i] = lo[i].min(p[i]);
            hi[i] = hi[i].max(p[i]);
        }
    }
    let largest = (0..3).map(|i| lo[i].abs().max(hi[i].abs())).fold(0.0, f64::max);
    let extent = (0..3).map(|i| hi[i] - lo[i]).fold(0.0, f64::max);
    if largest > MAX_COORDINATE {
        return Err(Error::Mesh(format!(
            "a coordinate is {largest:.3e} m from the origin, beyond the {MAX_COORDINATE:e} m accepted: coordinates \
             are SI metres; if the mesh is in millimetres, multiply the points by 1e-3"
        )));
    }
    if extent < MIN_EXTENT {
        return Err(Error::Mesh(format!(
            "the mesh is {extent:.3e} m across, below the {MIN_EXTENT:e} m accepted: coordinates are SI metres; \
             check the units (e.g. a mesh converted to metres twice)"
        )));
    }
    Ok(extent)
}

/// Refuses two tetrahedra on the same four nodes (in any order): a duplicated element (or a
/// mesh listed twice) would silently double its volume, mass and stiffness.
fn check_duplicate_tets(tets: &[[usize; 4]]) -> Result<()> {
    let mut seen = std::collections::HashMap::with_capacity(tets.len());
    let mut duplicates = Vec::new();
    let mut first_pair = None;
    for (e, t) in tets.iter().enumerate() {
        let mut key = *t;
        key.sort_unstable();
        if let Some(&first) = seen.get(&key) {
            first_pair.get_or_insert((first, e));
            duplicates.push(e);
        } else {
            seen.insert(key, e);
        }
    }
    if let Some((first, second)) = first_pair {
        return Err(Error::Mesh(format!(
            "{} tetrahedra repeat another one's nodes (first: tetrahedra {first} and {second}, nodes {:?}); a \
             duplicated element doubles its volume and stiffness: remove the duplicates (was the mesh listed twice?)",
            duplicates.len(),
            tets[first]
        )));
    }
    Ok(())
}

/// Refuses nodes at the same place (within [`COINCIDENT_TOL`] of the extent): a mesh listed
/// twice with its nodes, or two overlapping copies of a part, would otherwise pass every other
/// check and double the volume.
fn check_coincident_nodes(points: &[[f64; 3]], extent: f64) -> Result<()> {
    let tol = COINCIDENT_TOL * extent;
    let mut order: Vec<usize> = (0..points.len()).collect();
    order.sort_unstable_by(|&a, &b| points[a][0].total_cmp(&points[b][0]));
    let (mut count, mut first_pair) = (0usize, None);
    for (k, &a) in order.iter().enumerate() {
        // Sweep the nodes whose x lies within tol of node a's.
        for &b in order[k + 1..]
            .iter()
            .take_while(|&&b| points[b][0] - points[a][0] <= tol)
        {
            let d = sub(points[a], points[b]);
            if dot(d, d) <= tol * tol {
                count += 1;
                let pair = (a.min(b), a.max(b));
                first_pair = Some(first_pair.map_or(pair, |p: (usize, usize)| p.min(pair)));
            }
        }
    }
    if let Some((a, b)) = first_pair {
        return Err(Error::Mesh(format!(
            "{count} pair(s) of nodes coincide (first: nodes {a} and {b} at {:?} m); coincident nodes mean \
             overlapping or disconnected copies (was the mesh listed twice?): merge them and renumber",
            points[a]
        )));
    }
    Ok(())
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
