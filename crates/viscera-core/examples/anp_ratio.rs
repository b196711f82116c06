//! Cost of T4ANP against plain tet4 on the same mesh and load: the static sag of
//! `liver_gravity` (gravity rho g = [0, 0, -9810] N/m^3, 10 load steps of Newton), solved with
//! tet4, T4ANP through the condensed tangent and T4ANP through the augmented nodal-pressure
//! system (`AnpSolve`), interleaved run by run so the machine load hits every configuration alike.
//!
//! Usage:
//!
//! ```text
//! cargo run --release --example anp_ratio -- MESH.txt [REPEATS] [MATERIAL]
//! ```
//!
//! `MESH.txt` is the text mesh of `liver_gravity`. `MATERIAL`: `neo-hookean` (default; E = 5000
//! Pa, nu = 0.3, the material of `liver_gravity`) or `liver` (the paper's Yeoh-5 law,
//! kappa = 1000 mu, nearly incompressible). Prints one JSON line per run: configuration, wall time
//! [s] (model build excluded), solver timings, Newton iterations, the size of the systems and the
//! largest displacement [m].

use std::sync::Arc;
use std::time::Instant;

use viscera_core::material::{CompressibleNeoHookean, Hyperelastic, ReducedPolynomial};
use viscera_core::{AnpSolve, ElasticLimit, ElementKind, Solver, State};

#[path = "support/mesh_file.rs"]
mod mesh_file;
use mesh_file::{read_mesh, AnyResult, MeshFile};
#[path = "support/liver_sag.rs"]
mod liver_sag;
use liver_sag::{max_displacement, sag_model, LOAD_STEPS};

/// One solve from scratch; prints its JSON line.
fn run(mesh: &MeshFile, material: &Arc<dyn Hyperelastic>, element: ElementKind, mode: AnpSolve) -> AnyResult<()> {
    let model = sag_model(mesh, material.clone(), Some(element))?;
    let mut state = State::new(&model);
    let mut solver = Solver::default();
    solver.set_anp_solve(mode);
    let t0 = Instant::now();
    let infos = solver.solve_static(&model, &mut state, LOAD_STEPS, ElasticLimit::Instantaneous)?;
    let wall = t0.elapsed().as_secs_f64();
    let tm = solver.timings();
    let iters: Vec<usize> = infos.iter().map(|i| i.iterations).collect();
    let umax = max_displacement(state.displacement());
    let config = match (element, mode) {
        (ElementKind::Tet4, _) => "tet4",
        (ElementKind::Tet4Anp, AnpSolve::Condensed) => "tet4anp_condensed",
        (ElementKind::Tet4Anp, AnpSolve::Augmented) => "tet4anp_augmented",
    };
    println!(
        "{{\"config\": \"{config}\", \"solve_s\": {wall:.6}, \"assembly_s\": {:.6}, \"factorisation_s\": {:.6}, \
         \"linear_solve_s\": {:.6}, \"factorisations\": {}, \"lu_fallbacks\": {}, \"lblt_fallbacks\": {}, \
         \"assembly_passes\": {}, \"iterations\": {iters:?}, \"n_free\": {}, \"nnz_model_pattern\": {}, \
         \"max_u_m\": {umax:.9}}}",
        tm.assembly,
        tm.factorisation,
        tm.solve,
        tm.factorisations,
        tm.lu_fallbacks,
        tm.lblt_fallbacks,
        tm.assembly_passes,
        model.n_free(),
        model.nnz(),
    );
    Ok(())
}

fn main() -> AnyResult<()> {
    let mut args = std::env::args().skip(1);
    let path = args
        .next()
        .ok_or("usage: anp_ratio MESH.txt [REPEATS] [neo-hookean|liver]")?;
    let repeats: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(3).max(1);
    let material: Arc<dyn Hyperelastic> = match args.next().as_deref().unwrap_or("neo-hookean") {
        "neo-hookean" => Arc::new(CompressibleNeoHookean::from_young_poisson(5000.0, 0.3)?),
        "liver" => Arc::new(ReducedPolynomial::liver()),
        other => return Err(format!("unknown material {other:?}: use neo-hookean or liver").into()),
    };
    let mesh = read_mesh(&path)?;
    for _ in 0..repeats {
        run(&mesh, &material, ElementKind::Tet4, AnpSolve::Condensed)?;
        run(&mesh, &material, ElementKind::Tet4Anp, AnpSolve::Condensed)?;
        run(&mesh, &material, ElementKind::Tet4Anp, AnpSolve::Augmented)?;
    }
    Ok(())
}
