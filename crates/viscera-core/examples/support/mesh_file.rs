//! The benchmark examples' mesh file: a whitespace-separated text file of node and tet
//! counts, points [m], 0-based positively oriented tets, and fixed node ids (the format the
//! `liver_gravity` example documents; written by `benchmarks/liver_mesh.py`). One reader, shared
//! by the examples through `#[path]` (a file under `examples/support/` is not an example itself).

/// Any error, with its message (the examples print it and exit).
pub type AnyResult<T> = std::result::Result<T, Box<dyn std::error::Error + Send + Sync>>;

/// Mesh and fixed nodes of a mesh file (see the module documentation).
pub struct MeshFile {
    pub points: Vec<[f64; 3]>,
    pub tets: Vec<[usize; 4]>,
    pub fixed: Vec<usize>,
}

/// Reads the mesh file at `path`; errors name the file and the item it ended before.
pub fn read_mesh(path: &str) -> AnyResult<MeshFile> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("cannot read {path}: {e}"))?;
    let mut tok = text.split_ascii_whitespace();
    let mut next = |what: &str| tok.next().ok_or_else(|| format!("{path}: file ends before {what}"));
    let n_nodes: usize = next("n_nodes")?.parse()?;
    let n_tets: usize = next("n_tets")?.parse()?;
    let mut points = Vec::with_capacity(n_nodes);
    for _ in 0..n_nodes {
        points.push([
            next("a node")?.parse()?,
            next("a node")?.parse()?,
            next("a node")?.parse()?,
        ]);
    }
    let mut tets = Vec::with_capacity(n_tets);
    for _ in 0..n_tets {
        let mut t = [0usize; 4];
        for v in &mut t {
            *v = next("a tetrahedron")?.parse()?;
        }
        tets.push(t);
    }
    let n_fixed: usize = next("n_fixed")?.parse()?;
    let mut fixed = Vec::with_capacity(n_fixed);
    for _ in 0..n_fixed {
        fixed.push(next("a fixed node id")?.parse()?);
    }
    Ok(MeshFile { points, tets, fixed })
}
