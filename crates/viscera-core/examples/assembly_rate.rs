//! Assembly rate: energy + internal force + tangent of a tetrahedral mesh with the liver law
//! (reduced polynomial, Yeoh-5, Nava et al. 2008), per core and on several threads.
//!
//! Usage:
//!
//! ```text
//! cargo run --release --example assembly_rate -- MESH.txt [--threads 1,2] [--seconds 1.0] [--iterations N]
//!     [--elements tet4,tet4anp,tet4anp_solver]
//! ```
//!
//! `MESH.txt` has the format of the `liver_gravity` example (node and tet counts, points,
//! tets, fixed nodes). For each element formulation (`tet4`; `tet4anp` with the full condensed
//! tangent; `tet4anp_solver`, T4ANP as the Newton solver evaluates it, the node-patch coupling
//! kept factored, see `Model::assemble_solver_form_into`) and thread count, a model is
//! built on a rayon pool of that many threads and the full evaluation (energy, internal force,
//! tangent values on the model's pattern) is repeated at a fixed smooth displacement field for
//! about `--seconds` of wall time (or exactly `--iterations` times, for instruction counting
//! under callgrind). Prints one JSON object per line:
//! `{"element", "threads", "evaluations", "parallel_passes" (evaluations whose element pass
//! ran on several threads: all with `VISCERA_ASSEMBLY_PARALLEL=always`, the thread rule's choice
//! without it), "seconds": [...per evaluation...], "median_s",
//! "tets_per_s", "tets_per_s_per_thread", "n_tets", "n_nodes", "nnz"}` (nnz: the tangent values
//! stored, for `tet4anp_solver` those of the element part on its 1-ring pattern).

use std::sync::Arc;
use std::time::Instant;

use viscera_core::material::ReducedPolynomial;
use viscera_core::mesh::TetMesh;
use viscera_core::{AssemblyWorkspace, ElementKind, Model};

#[path = "support/mesh_file.rs"]
mod mesh_file;
use mesh_file::{read_mesh, AnyResult};

/// A smooth large-ish displacement (a few percent strain, no inversion): a linear map plus a
/// sine perturbation over the mesh's extent.
fn displacement(points: &[[f64; 3]]) -> Vec<f64> {
    let size = points
        .iter()
        .flat_map(|p| p.iter().map(|c| c.abs()))
        .fold(0.0f64, f64::max)
        .max(1e-12);
    let mut u = Vec::with_capacity(3 * points.len());
    for p in points {
        let s = (p[0] / size * 3.0).sin() * (p[1] / size * 2.0).cos();
        u.push(0.04 * p[0] + 0.02 * p[1] + 0.01 * size * s);
        u.push(-0.03 * p[1] + 0.015 * p[2]);
        u.push(0.02 * p[2] - 0.01 * p[0] + 0.005 * size * s);
    }
    u
}

fn main() -> AnyResult<()> {
    let mut args = std::env::args().skip(1);
    let path = args
        .next()
        .ok_or("usage: assembly_rate MESH.txt [--threads 1,2] [--seconds S] [--iterations N]")?;
    let mut threads = vec![1usize, 2];
    let mut seconds = 1.0f64;
    let mut iterations: Option<usize> = None;
    // (element, whether the T4ANP patch coupling is left factored as the Newton solver does)
    let mut elements = vec![
        (ElementKind::Tet4, false),
        (ElementKind::Tet4Anp, false),
        (ElementKind::Tet4Anp, true),
    ];
    while let Some(a) = args.next() {
        let v = args.next().ok_or_else(|| format!("{a} needs a value"))?;
        match a.as_str() {
            "--threads" => threads = v.split(',').map(|s| s.parse()).collect::<Result<_, _>>()?,
            "--seconds" => seconds = v.parse()?,
            "--iterations" => iterations = Some(v.parse()?),
            "--elements" => {
                elements = v
                    .split(',')
                    .map(|s| match s {
                        "tet4" => Ok((ElementKind::Tet4, false)),
                        "tet4anp" => Ok((ElementKind::Tet4Anp, false)),
                        "tet4anp_solver" => Ok((ElementKind::Tet4Anp, true)),
                        _ => Err(format!("unknown element {s}: tet4, tet4anp or tet4anp_solver")),
                    })
                    .collect::<Result<_, _>>()?
            }
            _ => return Err(format!("unknown option {a}").into()),
        }
    }
    let mesh_file::MeshFile { points, tets, fixed } = read_mesh(&path)?;
    let u = displacement(&points);
    for &(kind, solver_form) in &elements {
        let assemble = |model: &Model, ws: &mut AssemblyWorkspace| {
            if solver_form {
                model.assemble_solver_form_into(&u, ws)
            } else {
                model.assemble_into(&u, true, ws)
            }
        };
        for &nt in &threads {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(nt).build()?;
            let line = pool.install(|| -> AnyResult<String> {
                let mesh = TetMesh::new(points.clone(), tets.clone())?;
                let model = Model::builder(mesh, Arc::new(ReducedPolynomial::liver()))
                    .element(kind)
                    .fix(fixed.clone())
                    .build()?;
                let mut ws = AssemblyWorkspace::default();
                assemble(&model, &mut ws)?; // warm-up: first touch of the buffers
                let mut times = Vec::new();
                let mut parallel_passes = 0usize;
                let t_all = Instant::now();
                loop {
                    let t0 = Instant::now();
                    assemble(&model, &mut ws)?;
                    times.push(t0.elapsed().as_secs_f64());
                    parallel_passes += usize::from(ws.ran_in_parallel());
                    let done = match iterations {
                        Some(n) => times.len() >= n,
                        None => t_all.elapsed().as_secs_f64() >= seconds && times.len() >= 5,
                    };
                    if done {
                        break;
                    }
                }
                let mut sorted = times.clone();
                sorted.sort_by(f64::total_cmp);
                let med = sorted[sorted.len() / 2];
                let ne = model.mesh().n_tets() as f64;
                let name = match (kind, solver_form) {
                    (ElementKind::Tet4, _) => "tet4",
                    (ElementKind::Tet4Anp, false) => "tet4anp",
                    (ElementKind::Tet4Anp, true) => "tet4anp_solver",
                };
                let secs: Vec<String> = times.iter().map(|t| format!("{t:.6e}")).collect();
                Ok(format!(
                    "{{\"element\": \"{name}\", \"threads\": {nt}, \"evaluations\": {}, \"parallel_passes\": {parallel_passes}, \
                     \"median_s\": {med:.6e}, \
                     \"min_s\": {:.6e}, \"tets_per_s\": {:.6e}, \"tets_per_s_per_thread\": {:.6e}, \"n_tets\": {}, \
                     \"n_nodes\": {}, \"nnz\": {}, \"energy\": {:.17e}, \"seconds\": [{}]}}",
                    times.len(),
                    sorted[0],
                    ne / med,
                    ne / med / nt as f64,
                    model.mesh().n_tets(),
                    model.mesh().n_nodes(),
                    // the stored tangent: the 1-ring element part for the T4ANP solver form
                    ws.stiffness_values().len(),
                    ws.energy(),
                    secs.join(", ")
                ))
            })?;
            println!("{line}");
        }
    }
    Ok(())
}
