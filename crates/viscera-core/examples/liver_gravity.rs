//! Quasi-static sag of a liver-sized organ under its own weight: the performance benchmark.
//!
//! Compressible neo-Hookean tissue (E = 5000 Pa, nu = 0.3), gravity as a body force
//! rho g = [0, 0, -9810] N/m^3, a fixed region of nodes, 10 load steps of full Newton.
//!
//! Usage:
//!
//! ```text
//! cargo run --release --example liver_gravity -- MESH.txt [REPEATS]
//! ```
//!
//! `MESH.txt` is a whitespace-separated text file:
//!
//! ```text
//! n_nodes n_tets
//! x y z            (n_nodes lines, metres)
//! a b c d          (n_tets lines, 0-based node ids, positively oriented)
//! n_fixed
//! i                (n_fixed 0-based node ids, any whitespace)
//! ```
//!
//! The benchmark mesh comes from `benchmarks/liver_mesh.py` (`liver_like_mesh()` and
//! `fixed_region()`, 4385 nodes, 21049 tets, 285 fixed nodes). `REPEATS` (default 1) solves
//! the problem that many times from scratch (new model, state and solver) and reports each run
//! and the median wall time. Prints the wall time, the per-phase timings of the solver, the
//! Newton iterations of every load step and the largest displacement magnitude.

use std::sync::Arc;
use std::time::Instant;

use viscera_core::material::CompressibleNeoHookean;
use viscera_core::{ElasticLimit, Solver, State};

#[path = "support/mesh_file.rs"]
mod mesh_file;
use mesh_file::{read_mesh, AnyResult, MeshFile};
#[path = "support/liver_sag.rs"]
mod liver_sag;
use liver_sag::{max_displacement, sag_model, LOAD_STEPS};

/// One complete solve from scratch; returns the wall time [s].
fn run(mesh: &MeshFile, verbose: bool) -> AnyResult<f64> {
    let t0 = Instant::now();
    let material = Arc::new(CompressibleNeoHookean::from_young_poisson(5000.0, 0.3)?);
    let model = sag_model(mesh, material, None)?;
    let t_model = t0.elapsed().as_secs_f64();
    let mut state = State::new(&model);
    let mut solver = Solver::default();
    let infos = solver.solve_static(&model, &mut state, LOAD_STEPS, ElasticLimit::Instantaneous)?;
    let wall = t0.elapsed().as_secs_f64();

    if verbose {
        let tm = solver.timings();
        let iters: Vec<usize> = infos.iter().map(|i| i.iterations).collect();
        let umax = max_displacement(state.displacement());
        println!(
            "mesh: {} nodes, {} tets, {} fixed nodes, {} free dofs, nnz {}",
            model.mesh().n_nodes(),
            model.mesh().n_tets(),
            mesh.fixed.len(),
            model.n_free(),
            model.nnz()
        );
        println!("wall time      {:8.3} s  (model build {:.3} s)", wall, t_model);
        println!("  assembly     {:8.3} s", tm.assembly);
        println!(
            "  factorise    {:8.3} s  ({} factorisations, {} LU fallbacks)",
            tm.factorisation, tm.factorisations, tm.lu_fallbacks
        );
        println!("  solve        {:8.3} s", tm.solve);
        println!(
            "  other        {:8.3} s",
            wall - t_model - tm.assembly - tm.factorisation - tm.solve
        );
        println!(
            "Newton iterations per step: {:?} (total {})",
            iters,
            iters.iter().sum::<usize>()
        );
        println!("max |u| = {umax:.6} m");
    }
    Ok(wall)
}

fn main() -> AnyResult<()> {
    let mut args = std::env::args().skip(1);
    let path = args.next().ok_or("usage: liver_gravity MESH.txt [REPEATS]")?;
    let repeats: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(1).max(1);
    let mesh = read_mesh(&path)?;
    let mut walls = Vec::with_capacity(repeats);
    for k in 0..repeats {
        if repeats > 1 {
            println!("--- run {} of {repeats}", k + 1);
        }
        walls.push(run(&mesh, true)?);
    }
    if repeats > 1 {
        walls.sort_by(f64::total_cmp);
        println!("median wall time over {repeats} runs: {:.3} s", walls[repeats / 2]);
    }
    Ok(())
}
