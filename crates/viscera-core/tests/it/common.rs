//! Shared meshes and materials for the integration tests.

use std::sync::Arc;

use viscera_core::material::{CompressibleNeoHookean, Hyperelastic, MooneyRivlin, ReducedPolynomial, VolumetricLaw};
use viscera_core::mesh::TetMesh;
use viscera_core::Model;

/// Deterministic pseudo-random numbers in [-1, 1) (SplitMix64), so tests never depend on a crate.
pub struct Rng(pub u64);
impl Rng {
    pub fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }
}

/// A box of n^3 Kuhn cells of side l whose nodes are moved by up to `amp` cell sizes: interior
/// nodes in all directions, face nodes only within their face (the box stays a box), so the
/// mesh is irregular (unstructured-like) but its boundary planes stay exact.
pub fn distorted_box(n: [usize; 3], l: [f64; 3], amp: f64, seed: u64) -> TetMesh {
    let base = TetMesh::box_grid(n, l).unwrap();
    let h = [l[0] / n[0] as f64, l[1] / n[1] as f64, l[2] / n[2] as f64];
    let mut rng = Rng(seed);
    let offsets: Vec<[f64; 3]> = base
        .points()
        .iter()
        .map(|p| {
            let mut d = [0.0; 3];
            for i in 0..3 {
                let r = rng.next();
                let on_face = p[i].abs() < 1e-12 || (p[i] - l[i]).abs() < 1e-12;
                if !on_face {
                    d[i] = amp * h[i] * r;
                }
            }
            d
        })
        .collect();
    base.perturbed(|a, _| offsets[a]).unwrap()
}

/// Every element law with a label: the liver law, a Yeoh, Mooney-Rivlin, compressible neo-Hookean.
pub fn materials() -> Vec<(&'static str, Arc<dyn Hyperelastic>)> {
    vec![
        ("liver reduced polynomial", Arc::new(ReducedPolynomial::liver())),
        (
            "yeoh",
            Arc::new(ReducedPolynomial::new(&[500.0, 80.0, 10.0], 2.0e4, VolumetricLaw::LogSquared).unwrap()),
        ),
        (
            "mooney-rivlin",
            Arc::new(MooneyRivlin::new(400.0, 150.0, 1.0e4, VolumetricLaw::Quadratic).unwrap()),
        ),
        (
            "compressible neo-Hookean",
            Arc::new(CompressibleNeoHookean::from_young_poisson(5000.0, 0.3).unwrap()),
        ),
    ]
}

/// Nodes with coordinate `axis` equal to `value` (within 1e-9).
pub fn nodes_at(mesh: &TetMesh, axis: usize, value: f64) -> Vec<usize> {
    (0..mesh.n_nodes())
        .filter(|&a| (mesh.points()[a][axis] - value).abs() < 1e-9)
        .collect()
}

/// The boundary nodes of `mesh` (sorted, each once) and its boundary triangles: a reduced
/// runtime's surface lists.
pub fn boundary_nodes(mesh: &TetMesh) -> (Vec<usize>, Vec<[usize; 3]>) {
    let faces = mesh.boundary_faces();
    let mut nodes: Vec<usize> = faces.iter().flatten().copied().collect();
    nodes.sort_unstable();
    nodes.dedup();
    (nodes, faces)
}

/// Relative difference ||a - b|| / ||b||.
pub fn rel_diff(a: &[f64], b: &[f64]) -> f64 {
    let num: f64 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
    let den: f64 = b.iter().map(|y| y * y).sum();
    (num / den).sqrt()
}

/// Euclidean length of a force or vector.
pub fn norm(f: [f64; 3]) -> f64 {
    (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt()
}

/// The initial stiffness of `model` on its free dofs (the dofs of the `fixed` nodes removed), as
/// a dense matrix: `(idx, pos, K_ff)` with `idx[j]` the dof of free row j and `pos[dof]` its row
/// (`usize::MAX` for a fixed dof). For the small test boxes whose reduced runtimes are built from
/// exact linear responses.
pub fn free_stiffness(model: &Model, fixed: &[usize]) -> (Vec<usize>, Vec<usize>, nalgebra::DMatrix<f64>) {
    let n = model.mesh().n_nodes();
    let k = model.assemble(&vec![0.0; 3 * n], true).unwrap().stiffness;
    let mut free = vec![true; 3 * n];
    for &a in fixed {
        free[3 * a..3 * a + 3].fill(false);
    }
    let idx: Vec<usize> = (0..3 * n).filter(|&i| free[i]).collect();
    let mut pos = vec![usize::MAX; 3 * n];
    for (j, &i) in idx.iter().enumerate() {
        pos[i] = j;
    }
    let mut kf = nalgebra::DMatrix::<f64>::zeros(idx.len(), idx.len());
    for c in 0..k.n {
        for e in k.col_ptr[c]..k.col_ptr[c + 1] {
            let r = k.row_idx[e];
            if pos[r] != usize::MAX && pos[c] != usize::MAX {
                kf[(pos[r], pos[c])] += k.values[e];
            }
        }
    }
    (idx, pos, kf)
}

/// A reduced basis of `r` modes spanning the exact linear responses to unit nodal forces (x, y,
/// z) at the `loaded` nodes of `model` (the `fixed` nodes' dofs removed): the leading left
/// singular vectors of the responses, as the runtime's node-major `(3n, r)` row layout, and the
/// projected initial stiffness `K_r = V^T K V` (row-major, symmetrised).
pub fn response_basis(model: &Model, fixed: &[usize], loaded: &[usize], r: usize) -> (Vec<f64>, Vec<f64>) {
    let n = model.mesh().n_nodes();
    let (idx, pos, kf) = free_stiffness(model, fixed);
    let chol = kf.clone().cholesky().expect("free stiffness is SPD");
    let mut responses = nalgebra::DMatrix::<f64>::zeros(idx.len(), 3 * loaded.len());
    for (c, &a) in loaded.iter().enumerate() {
        for d in 0..3 {
            let mut f = nalgebra::DVector::<f64>::zeros(idx.len());
            f[pos[3 * a + d]] = 1.0;
            responses.set_column(3 * c + d, &chol.solve(&f));
        }
    }
    let q = responses.svd(true, false).u.unwrap();
    let modes = q.columns(0, r).into_owned();
    let kr = modes.transpose() * &kf * &modes;
    let kr = (&kr + kr.transpose()) * 0.5;
    let mut basis = vec![0.0; 3 * n * r];
    for (j, &i) in idx.iter().enumerate() {
        for m in 0..r {
            basis[i * r + m] = modes[(j, m)];
        }
    }
    (basis, (0..r * r).map(|i| kr[(i / r, i % r)]).collect())
}

/// The full runtime's parameters for a test: the defaults with the engine's largest per-step
/// time budget, so that the contact rounds (not the machine's load) decide where a step ends
/// and equal probes give equal steps on any machine (the 0.2 s default is the haptic loop's).
pub fn unhurried_full_params() -> viscera_core::rom::FullRuntimeParams {
    viscera_core::rom::FullRuntimeParams {
        time_budget_s: 60.0,
        ..viscera_core::rom::FullRuntimeParams::default()
    }
}
