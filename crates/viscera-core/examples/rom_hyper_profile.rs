//! Where one step of the hyper-reduced nonlinear viscoelastic runtime goes: the whole step, and
//! the operator's evaluations split into the element part (isochoric + viscous) and the T4ANP
//! node part (volumetric), each as force only and as force + tangent, at the state the probe
//! reaches. One core, no Python.
//!
//! Usage:
//!
//! ```text
//! cargo run --release --example rom_hyper_profile -- MODEL.txt [--steps N] [--parts 0|1]
//! ```
//!
//! `MODEL.txt` is a hyper-reduction of the 6 x 6 x 3 cm liver block of
//! `benchmarks/rom_hyper_rate.py` as written by its `--dump DIR` option: one line with r, then one
//! line each with the 3n x r basis (row-major), the sampled elements, their weights, the sampled
//! nodes and their weights (whitespace-separated). The probe (6 mm sphere, default stiffness) is
//! held 3 mm below the top face's centre at 1 kHz; after 50 warm-up steps, `--steps` steps are
//! timed (default 2000; exactly that many, so the run can be counted under callgrind). Prints one
//! JSON object: step median / p99 / p99.9 [us], Newton iterations, and per part the median time of
//! one evaluation [us] (`--parts 0` skips the parts).

use std::sync::Arc;
use std::time::Instant;

use viscera_core::material::ReducedPolynomial;
use viscera_core::mesh::TetMesh;
use viscera_core::rom::{
    HyperOperator, HyperReduction, Operator, OperatorState, Probe, ReducedModelData, ReducedRuntime, RomState,
};
use viscera_core::{Model, Prony};

type AnyResult<T> = std::result::Result<T, Box<dyn std::error::Error>>;

const LX: f64 = 0.06;
const LZ: f64 = 0.03;

/// The benchmark's block: 8 x 8 x 4 cells, liver law and Prony series, T4ANP, fixed at z = 0.
fn block() -> AnyResult<(Model, Vec<usize>)> {
    let mesh = TetMesh::box_grid([8, 8, 4], [LX, LX, LZ])?;
    let fixed: Vec<usize> = (0..mesh.n_nodes())
        .filter(|&a| mesh.points()[a][2].abs() < 1e-12)
        .collect();
    let model = Model::builder(mesh, Arc::new(ReducedPolynomial::liver()))
        .viscoelastic(Prony::liver())
        .fix(fixed.clone())
        .build()?;
    Ok((model, fixed))
}

fn parse<T: std::str::FromStr>(line: Option<&str>, what: &str) -> AnyResult<Vec<T>>
where
    T::Err: std::fmt::Display,
{
    let line = line.ok_or_else(|| format!("model file ends before the {what} line"))?;
    line.split_whitespace()
        .map(|s| s.parse::<T>().map_err(|e| format!("{what}: {s:?}: {e}").into()))
        .collect()
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Median time [us] of one evaluation of `op` at `xi` (force only, or force + tangent), `reps` times.
fn time_eval(op: &HyperOperator, xi: &[f64], tangent: bool, reps: usize) -> f64 {
    let r = op.n_modes();
    let mut st = op.new_state();
    op.begin_step(&mut st, 1e-3);
    let (mut f, mut k) = (vec![0.0; r], vec![0.0; r * r]);
    let mut t = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t0 = Instant::now();
        if tangent {
            op.force_and_tangent(&mut st, xi, &mut f, Some(&mut k))
                .expect("evaluation");
        } else {
            op.force(&mut st, xi, &mut f).expect("evaluation");
        }
        t.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    quantile(&mut t, 0.5)
}

// One named function per part, never inlined, so that callgrind's inclusive cost of each (divided
// by the repetitions) is the instruction count of one evaluation of that part.
macro_rules! parts {
    ($($name:ident: $tangent:expr, $id:expr);*) => {$(
        #[inline(never)]
        fn $name(op: &HyperOperator, xi: &[f64], reps: usize) -> f64 {
            // A distinct constant per function, so the linker does not fold identical bodies.
            std::hint::black_box($id);
            time_eval(op, xi, $tangent, reps)
        }
    )*};
}
parts!(elements_force: false, 1; elements_force_tangent: true, 2; elements_kernel_force: false, 3;
       elements_kernel_force_tangent: true, 4; nodes_force: false, 5; nodes_force_tangent: true, 6;
       nodes_kernel_force: false, 7; nodes_kernel_force_tangent: true, 8);

/// `steps` timed steps of the held probe: (times [us], iterations, last force [N], unconverged).
#[inline(never)]
fn timed_steps(
    rt: &ReducedRuntime,
    st: &mut RomState,
    probe: &Probe,
    steps: usize,
) -> AnyResult<(Vec<f64>, Vec<f64>, f64, usize)> {
    let mut times = Vec::with_capacity(steps);
    let mut iterations = Vec::with_capacity(steps);
    let mut force = 0.0;
    let mut unconverged = 0usize;
    for _ in 0..steps {
        let t0 = Instant::now();
        let out = rt.step(st, Some(probe), 1e-3)?;
        times.push(t0.elapsed().as_secs_f64() * 1e6);
        iterations.push(out.iterations as f64);
        force = out.probe_force[2];
        unconverged += usize::from(!out.converged);
    }
    Ok((times, iterations, force, unconverged))
}

fn main() -> AnyResult<()> {
    let mut args = std::env::args().skip(1);
    let path = args
        .next()
        .ok_or("usage: rom_hyper_profile MODEL.txt [--steps N] [--parts 0|1]")?;
    let mut steps = 2000usize;
    let mut parts = true;
    while let Some(a) = args.next() {
        let v = args.next().ok_or_else(|| format!("{a} needs a value"))?;
        match a.as_str() {
            "--steps" => steps = v.parse()?,
            "--parts" => parts = v != "0",
            _ => return Err(format!("unknown option {a}").into()),
        }
    }
    let text = std::fs::read_to_string(&path)?;
    let mut lines = text.lines();
    let r: usize = parse::<usize>(lines.next(), "r")?
        .first()
        .copied()
        .ok_or("empty r line")?;
    let basis: Vec<f64> = parse(lines.next(), "basis")?;
    let hyper = HyperReduction {
        elements: parse::<f64>(lines.next(), "elements")?
            .iter()
            .map(|&v| v as usize)
            .collect(),
        element_weights: parse(lines.next(), "element weights")?,
        nodes: parse::<f64>(lines.next(), "nodes")?
            .iter()
            .map(|&v| v as usize)
            .collect(),
        node_weights: parse(lines.next(), "node weights")?,
    };
    let (model, fixed) = block()?;
    let faces = model.mesh().boundary_faces();
    let mut surface: Vec<usize> = faces.iter().flatten().copied().collect();
    surface.sort_unstable();
    surface.dedup();
    let data = ReducedModelData {
        basis: basis.clone(),
        n_modes: r,
        points: model.mesh().points().to_vec(),
        surface_nodes: surface,
        surface_triangles: faces,
        fixed,
        ..Default::default()
    };
    let rt = ReducedRuntime::hyper(&model, data, &hyper)?;
    let probe = Probe {
        position: [LX / 2.0, LX / 2.0, LZ + 0.006 - 3e-3],
        radius: 0.006,
        stiffness: rt.default_contact_stiffness(),
        tail: None,
    };
    let mut st = rt.new_state();
    for _ in 0..50 {
        rt.step(&mut st, Some(&probe), 1e-3)?;
    }
    let (mut times, iterations, force, unconverged) = timed_steps(&rt, &mut st, &probe, steps)?;
    let mut json = format!(
        "{{\"modes\": {r}, \"elements\": {}, \"nodes\": {}, \"steps\": {steps}, \"step_median_us\": {:.2}, \
         \"step_p99_us\": {:.2}, \"step_p999_us\": {:.2}, \"iterations_mean\": {:.3}, \"unconverged\": {unconverged}, \
         \"probe_force_n\": {force:.6}",
        hyper.elements.len(),
        hyper.nodes.len(),
        quantile(&mut times.clone(), 0.5),
        quantile(&mut times.clone(), 0.99),
        quantile(&mut times, 0.999),
        iterations.iter().sum::<f64>() / steps as f64,
    );
    if parts {
        let Operator::Hyper(_) = rt.operator() else {
            return Err("not a hyper-reduced runtime".into());
        };
        let OperatorState::Hyper(_) = st.operator_state() else {
            return Err("not a hyper-reduced state".into());
        };
        let xi = st.xi().to_vec();
        let reps = 200;
        let elems = HyperReduction {
            elements: hyper.elements.clone(),
            element_weights: hyper.element_weights.clone(),
            ..Default::default()
        };
        let nodes = HyperReduction {
            nodes: hyper.nodes.clone(),
            node_weights: hyper.node_weights.clone(),
            ..Default::default()
        };
        // The same entities on the first mode only: the kernels' own cost (projections of size 1).
        let first: Vec<f64> = basis.chunks_exact(r).map(|row| row[0]).collect();
        let op = HyperOperator::new(&model, &basis, r, &elems)?;
        let op1 = HyperOperator::new(&model, &first, 1, &elems)?;
        let xi1 = [xi[0]];
        json += &format!(
            ", \"elements_force_us\": {:.2}, \"elements_force_tangent_us\": {:.2}, \"elements_kernel_force_us\": {:.2}, \
             \"elements_kernel_force_tangent_us\": {:.2}",
            elements_force(&op, &xi, reps),
            elements_force_tangent(&op, &xi, reps),
            elements_kernel_force(&op1, &xi1, reps),
            elements_kernel_force_tangent(&op1, &xi1, reps),
        );
        let op = HyperOperator::new(&model, &basis, r, &nodes)?;
        let op1 = HyperOperator::new(&model, &first, 1, &nodes)?;
        json += &format!(
            ", \"nodes_force_us\": {:.2}, \"nodes_force_tangent_us\": {:.2}, \"nodes_kernel_force_us\": {:.2}, \
             \"nodes_kernel_force_tangent_us\": {:.2}",
            nodes_force(&op, &xi, reps),
            nodes_force_tangent(&op, &xi, reps),
            nodes_kernel_force(&op1, &xi1, reps),
            nodes_kernel_force_tangent(&op1, &xi1, reps),
        );
    }
    println!("{json}}}");
    Ok(())
}
