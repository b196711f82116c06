//! The haptic step of a saved reduced liver model, counted and timed without Python: a 6 mm
//! sphere pressed normal to the top of the organ (ramped in over 100 steps, then held), then
//! lifted off (free steps while the organ creeps back), at 1 kHz on one thread.
//!
//! Usage:
//!
//! ```text
//! python benchmarks/rom_step_dump.py MODEL.vrom MODEL.txt
//! cargo run --release --example rom_step_count -- MODEL.txt [--depth-mm D] [--pressed N] [--free N]
//! valgrind --tool=callgrind cargo-built-binary MODEL.txt ...   (instruction counts)
//! ```
//!
//! `MODEL.txt` is written by `benchmarks/rom_step_dump.py` from a global hyper-reduced model or a
//! patched one (the pressed patch and its neighbours). The pressed steps (default 300, after the
//! 100-step ramp) and the free steps (default 300) run in the two functions `pressed_steps` and
//! `free_steps`, never inlined, so that callgrind's inclusive cost of each divided by its step
//! count is the instruction count of one step (independent of the machine's load), and the
//! inclusive costs of the operator's functions below them break the step down. Each step is the
//! runtime's `step_force` (what a haptic loop waits for: `Stepper::force_part`) then its
//! `finish_step` (the QLV commits and neighbour patches, after the force: `Stepper::finish_part`).
//! Prints one JSON object: per phase the step median / p99 / p99.9 wall time [us], the same of the
//! force part alone, Newton iterations and fresh tangents per step, and the last probe force and
//! |xi| with all digits (to compare code paths).

use std::sync::Arc;
use std::time::Instant;

use viscera_core::element::ElementKind;
use viscera_core::material::ReducedPolynomial;
use viscera_core::mesh::TetMesh;
use viscera_core::rom::{
    Coverage, HyperReduction, OperatorState, PatchedRuntime, PatchedState, Probe, ReducedModelData, ReducedRuntime,
    DEFAULT_ERROR_THRESHOLD,
};
use viscera_core::{Model, Prony};

type AnyResult<T> = std::result::Result<T, Box<dyn std::error::Error>>;

/// Probe radius [m] and time step [s].
const RADIUS: f64 = 0.006;
const DT: f64 = 1e-3;
/// Steps of the ramp to the held depth (not counted).
const RAMP: usize = 100;

/// The dump's `key values...` lines, in order.
struct Lines<'a>(std::iter::Peekable<std::str::Lines<'a>>);

impl Lines<'_> {
    /// The values of the next line, which must be `key`.
    fn take<T: std::str::FromStr>(&mut self, key: &str) -> AnyResult<Vec<T>>
    where
        T::Err: std::fmt::Display,
    {
        let line = self
            .0
            .next()
            .ok_or_else(|| format!("the file ends before the {key} line"))?;
        let mut it = line.split_whitespace();
        let k = it.next().unwrap_or("");
        if k != key {
            return Err(format!("expected a {key} line, found {k:?}").into());
        }
        it.map(|s| s.parse::<T>().map_err(|e| format!("{key}: {s:?}: {e}").into()))
            .collect()
    }
    /// True if the next line is `key`.
    fn next_is(&mut self, key: &str) -> bool {
        self.0.peek().is_some_and(|l| l.split_whitespace().next() == Some(key))
    }
}

fn triples<T: Copy + Default, const N: usize>(v: &[T]) -> Vec<[T; N]> {
    v.chunks_exact(N)
        .map(|c| std::array::from_fn(|i| c.get(i).copied().unwrap_or_default()))
        .collect()
}

/// The q-quantile of `v` (0 for no values: a phase of 0 steps).
fn quantile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Either runtime with its state (one, held for the run: the size difference does not matter).
#[allow(clippy::large_enum_variant)]
enum Stepper {
    Global(ReducedRuntime, Box<viscera_core::rom::RomState>),
    Patched(PatchedRuntime, Box<PatchedState>),
}

/// What one step reports that the example keeps.
struct Step {
    force: [f64; 3],
    iterations: usize,
    converged: bool,
}

impl Stepper {
    /// One whole step (the force part, then the rest).
    fn step(&mut self, probe: Option<&Probe>) -> AnyResult<Step> {
        let out = self.force_part(probe)?;
        self.finish_part()?;
        Ok(out)
    }
    /// The step up to its force (`step_force`): what a haptic loop waits for.
    #[inline(never)]
    fn force_part(&mut self, probe: Option<&Probe>) -> AnyResult<Step> {
        let out = match self {
            Self::Global(rt, st) => rt.step_force(st, probe, DT)?,
            Self::Patched(rt, st) => rt.step_force(st, probe, DT)?.step,
        };
        Ok(Step {
            force: out.probe_force,
            iterations: out.iterations,
            converged: out.converged,
        })
    }
    /// What the force did not need (`finish_step`): the QLV commits, the neighbour patches.
    #[inline(never)]
    fn finish_part(&mut self) -> AnyResult<()> {
        match self {
            Self::Global(rt, st) => rt.finish_step(st)?,
            Self::Patched(rt, st) => rt.finish_step(st)?,
        }
        Ok(())
    }
    /// Fresh tangent evaluations so far of the stepped (active) patch.
    fn tangents(&self) -> u64 {
        let op = match self {
            Self::Global(_, st) => st.operator_state(),
            Self::Patched(_, st) => st.patch_state(st.active_patch()).operator_state(),
        };
        match op {
            OperatorState::Hyper(h) => h.tangent_cache().evaluations(),
            OperatorState::Linear(_) => 0,
        }
    }
    fn xi(&self) -> &[f64] {
        match self {
            Self::Global(_, st) => st.xi(),
            Self::Patched(_, st) => st.xi(),
        }
    }
}

/// Per phase: wall times [us] of the whole step and of its force part, iterations, tangents,
/// last force, unconverged steps.
struct Phase {
    times: Vec<f64>,
    force_times: Vec<f64>,
    iterations: Vec<f64>,
    tangents: u64,
    force: [f64; 3],
    unconverged: usize,
}

fn run(s: &mut Stepper, probe: Option<&Probe>, n: usize) -> AnyResult<Phase> {
    let t0 = s.tangents();
    let mut ph = Phase {
        times: Vec::with_capacity(n),
        force_times: Vec::with_capacity(n),
        iterations: Vec::with_capacity(n),
        tangents: 0,
        force: [0.0; 3],
        unconverged: 0,
    };
    for _ in 0..n {
        let c = Instant::now();
        let out = s.force_part(probe)?;
        ph.force_times.push(c.elapsed().as_secs_f64() * 1e6);
        s.finish_part()?;
        ph.times.push(c.elapsed().as_secs_f64() * 1e6);
        ph.iterations.push(out.iterations as f64);
        ph.force = out.force;
        ph.unconverged += usize::from(!out.converged);
    }
    ph.tangents = s.tangents() - t0;
    Ok(ph)
}

#[inline(never)]
fn pressed_steps(s: &mut Stepper, probe: &Probe, n: usize) -> AnyResult<Phase> {
    std::hint::black_box(1);
    run(s, Some(probe), n)
}

#[inline(never)]
fn free_steps(s: &mut Stepper, n: usize) -> AnyResult<Phase> {
    std::hint::black_box(2);
    run(s, None, n)
}

fn phase_json(name: &str, ph: &Phase) -> String {
    let n = ph.times.len().max(1) as f64;
    format!(
        "\"{name}\": {{\"steps\": {}, \"median_us\": {:.2}, \"p99_us\": {:.2}, \"p999_us\": {:.2}, \
         \"force_median_us\": {:.2}, \"force_p99_us\": {:.2}, \"force_p999_us\": {:.2}, \
         \"iterations_per_step\": {:.3}, \"tangents_per_step\": {:.3}, \"unconverged\": {}, \
         \"force_n\": [{:e}, {:e}, {:e}]}}",
        ph.times.len(),
        quantile(&ph.times, 0.5),
        quantile(&ph.times, 0.99),
        quantile(&ph.times, 0.999),
        quantile(&ph.force_times, 0.5),
        quantile(&ph.force_times, 0.99),
        quantile(&ph.force_times, 0.999),
        ph.iterations.iter().sum::<f64>() / n,
        ph.tangents as f64 / n,
        ph.unconverged,
        ph.force[0],
        ph.force[1],
        ph.force[2]
    )
}

fn main() -> AnyResult<()> {
    let mut args = std::env::args().skip(1);
    let path = args
        .next()
        .ok_or("usage: rom_step_count MODEL.txt [--depth-mm D] [--pressed N] [--free N]")?;
    let (mut depth, mut pressed, mut free) = (3e-3, 300usize, 300usize);
    while let Some(a) = args.next() {
        let v = args.next().ok_or_else(|| format!("{a} needs a value"))?;
        match a.as_str() {
            "--depth-mm" => depth = v.parse::<f64>()? * 1e-3,
            "--pressed" => pressed = v.parse()?,
            "--free" => free = v.parse()?,
            _ => return Err(format!("unknown option {a}").into()),
        }
    }
    let text = std::fs::read_to_string(&path)?;
    let mut l = Lines(text.lines().peekable());
    let patched = l.take::<usize>("operator")?.first() == Some(&1);
    let points: Vec<[f64; 3]> = triples(&l.take::<f64>("points")?);
    let tets: Vec<[usize; 4]> = triples(&l.take::<usize>("tets")?);
    let fixed: Vec<usize> = l.take("fixed")?;
    let surface_nodes: Vec<usize> = l.take("surface_nodes")?;
    let triangles: Vec<[usize; 3]> = triples(&l.take::<usize>("surface_triangles")?);
    let mesh = TetMesh::new(points.clone(), tets)?;
    let model = Model::builder(mesh, Arc::new(ReducedPolynomial::liver()))
        .viscoelastic(Prony::liver())
        .element(ElementKind::Tet4Anp)
        .fix(fixed.clone())
        .build()?;
    let mut patches = Vec::new();
    let mut neighbours = Vec::new();
    let (mut m_total, mut p_total) = (0, 0);
    while l.next_is("patch") {
        let r = l.take::<usize>("patch")?[0];
        let basis: Vec<f64> = l.take("basis")?;
        let hyper = HyperReduction {
            elements: l.take("elements")?,
            element_weights: l.take("element_weights")?,
            nodes: l.take("nodes")?,
            node_weights: l.take("node_weights")?,
        };
        neighbours.push(l.take::<usize>("neighbours")?);
        if patches.is_empty() {
            (m_total, p_total) = (hyper.elements.len(), hyper.nodes.len());
        }
        let data = ReducedModelData {
            basis,
            n_modes: r,
            points: points.clone(),
            surface_nodes: surface_nodes.clone(),
            surface_triangles: triangles.clone(),
            fixed: fixed.clone(),
            ..Default::default()
        };
        patches.push(ReducedRuntime::hyper(&model, data, &hyper)?);
    }
    let (mut stepper, stiffness, reference) = if patched {
        let centres: Vec<[f64; 3]> = triples(&l.take::<f64>("centres")?);
        let spacing = l.take::<f64>("spacing")?[0];
        let hysteresis = l.take::<f64>("hysteresis")?[0];
        let rt = PatchedRuntime::new(
            patches.into_iter().map(Arc::new).collect(),
            centres,
            spacing,
            neighbours,
            hysteresis,
        )?;
        let (k, x0) = (rt.default_contact_stiffness(), rt.reference_surface().to_vec());
        let st = Box::new(rt.new_state());
        (Stepper::Patched(rt, st), k, x0)
    } else {
        let mut rt = patches.pop().ok_or("no patch in the file")?;
        if l.next_is("coverage_points") {
            let pts = triples(&l.take::<f64>("coverage_points")?);
            let c = l.take::<f64>("coverage")?;
            rt = rt.with_coverage(Coverage::new(pts, c[0], c[1], c[2], c[3], DEFAULT_ERROR_THRESHOLD)?);
        }
        let (k, x0) = (rt.default_contact_stiffness(), rt.reference_surface().to_vec());
        let st = Box::new(rt.new_state());
        (Stepper::Global(rt, st), k, x0)
    };
    // The press point: the patch centre (patched) or the highest surface node (global), along -z.
    let top = match &stepper {
        Stepper::Patched(rt, _) => rt.centres()[0],
        Stepper::Global(..) => {
            let i = (0..reference.len() / 3)
                .max_by(|&a, &b| reference[3 * a + 2].total_cmp(&reference[3 * b + 2]))
                .unwrap_or(0);
            [reference[3 * i], reference[3 * i + 1], reference[3 * i + 2]]
        }
    };
    let probe_at = |d: f64| Probe::sphere([top[0], top[1], top[2] + RADIUS - d], RADIUS, stiffness);
    for i in 0..RAMP {
        stepper.step(Some(&probe_at(depth * (i + 1) as f64 / RAMP as f64)))?;
    }
    let held = pressed_steps(&mut stepper, &probe_at(depth), pressed)?;
    let xi_pressed = stepper.xi().iter().map(|v| v * v).sum::<f64>().sqrt();
    let lifted = free_steps(&mut stepper, free)?;
    let xi_free = stepper.xi().iter().map(|v| v * v).sum::<f64>().sqrt();
    println!(
        "{{\"model\": \"{path}\", \"patched\": {patched}, \"modes\": {}, \"elements\": {m_total}, \"nodes\": {p_total}, \
         \"depth_mm\": {}, {}, {}, \"xi_norm_pressed\": {xi_pressed:e}, \"xi_norm_free\": {xi_free:e}}}",
        stepper.xi().len(),
        depth * 1e3,
        phase_json("pressed", &held),
        phase_json("free", &lifted)
    );
    Ok(())
}
