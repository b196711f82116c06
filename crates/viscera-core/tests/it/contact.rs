//! Surface contact of the probe in both online models: depth sweeps to 50 mm (or through the
//! organ's thickness), slides across triangle edges and vertices, and probes set deep at once.
//! The force must be continuous, oppose the penetration and never vanish inside the organ.

use std::sync::Arc;

use viscera_core::material::CompressibleNeoHookean;
use viscera_core::mesh::TetMesh;
use viscera_core::rom::{FullRuntime, FullRuntimeParams, Probe, ReducedModelData, ReducedRuntime, StepOutput};
use viscera_core::Model;

use crate::common::{norm, unhurried_full_params};

const W: f64 = 0.08;
const H: f64 = 0.06;
const R: f64 = 0.006;

/// An 8 x 8 x 6 cm box (cells of 1 cm, Kuhn tetrahedra) of soft tissue fixed at its base.
pub(super) fn box_model(cells: [usize; 3], size: [f64; 3]) -> Model {
    let mesh = TetMesh::box_grid(cells, size).unwrap();
    let fixed: Vec<usize> = (0..mesh.n_nodes())
        .filter(|&a| mesh.points()[a][2].abs() < 1e-12)
        .collect();
    let material = Arc::new(CompressibleNeoHookean::from_young_poisson(5000.0, 0.4).unwrap());
    Model::builder(mesh, material).fix(fixed).build().unwrap()
}

/// Free boundary nodes and the boundary triangles over them (mesh indices).
pub(super) fn surface(model: &Model) -> (Vec<usize>, Vec<[usize; 3]>) {
    let fixed: Vec<bool> = (0..model.mesh().n_nodes())
        .map(|a| model.mesh().points()[a][2].abs() < 1e-12)
        .collect();
    let tris: Vec<[usize; 3]> = model
        .mesh()
        .boundary_faces()
        .into_iter()
        .filter(|f| f.iter().all(|&a| !fixed[a]))
        .collect();
    let mut nodes: Vec<usize> = tris.iter().flatten().copied().collect();
    nodes.sort_unstable();
    nodes.dedup();
    (nodes, tris)
}

/// A Rayleigh-Ritz reduced model: modes z^p x^i y^j e_d (p = 1, 2; i + j <= 2; d = x, y, z), which
/// vanish on the fixed base, with K_r = B^T K B of the linear stiffness at rest.
pub(super) fn reduced(model: &Model, size: [f64; 3]) -> ReducedRuntime {
    let pts = model.mesh().points();
    let n = pts.len();
    let mut cols: Vec<Vec<f64>> = Vec::new();
    for p in 1..=2 {
        for i in 0..=2 {
            for j in 0..=(2 - i) {
                for d in 0..3 {
                    let mut c = vec![0.0; 3 * n];
                    for (a, x) in pts.iter().enumerate() {
                        let (u, v, w) = (x[0] / size[0] - 0.5, x[1] / size[1] - 0.5, x[2] / size[2]);
                        c[3 * a + d] = w.powi(p) * u.powi(i) * v.powi(j) * 0.01;
                    }
                    cols.push(c);
                }
            }
        }
    }
    let r = cols.len();
    let k = model.assemble(&vec![0.0; 3 * n], true).unwrap().stiffness;
    let kb: Vec<Vec<f64>> = cols.iter().map(|c| k.matvec(c)).collect();
    let mut k_r = vec![0.0; r * r];
    for a in 0..r {
        for b in 0..r {
            k_r[a * r + b] = cols[a].iter().zip(&kb[b]).map(|(x, y)| x * y).sum();
        }
    }
    for a in 0..r {
        for b in 0..a {
            let m = 0.5 * (k_r[a * r + b] + k_r[b * r + a]);
            k_r[a * r + b] = m;
            k_r[b * r + a] = m;
        }
    }
    let mut basis = vec![0.0; 3 * n * r];
    for (j, c) in cols.iter().enumerate() {
        for (row, v) in c.iter().enumerate() {
            basis[row * r + j] = *v;
        }
    }
    let (nodes, tris) = surface(model);
    let fixed: Vec<usize> = (0..n).filter(|&a| pts[a][2].abs() < 1e-12).collect();
    ReducedRuntime::new(ReducedModelData {
        basis,
        n_modes: r,
        stiffness: k_r,
        points: pts.to_vec(),
        surface_nodes: nodes,
        surface_triangles: tris,
        creep_terms: vec![],
        n_creep_terms: 0,
        fixed,
    })
    .unwrap()
}

/// Checks a sampled force history: every sample opposes the push (mostly +z, the top's
/// outward normal), is non-zero, and neighbours differ by at most `jump` of the larger force
/// plus the mean increment of a force growing steadily to the history's largest (5 x max / n):
/// a pop-through (the force dropping to 0) or a spike fails.
fn check_history(what: &str, forces: &[(f64, StepOutput)], jump: f64) {
    let fmax = forces.iter().map(|(_, o)| norm(o.probe_force)).fold(0.0, f64::max);
    let ramp = 5.0 * fmax / forces.len() as f64;
    for (i, (x, o)) in forces.iter().enumerate() {
        let f = o.probe_force;
        assert!(f.iter().all(|v| v.is_finite()), "{what} at {x}: {o:?}");
        assert!(
            f[2] > 0.0 && f[2] > 0.7 * norm(f),
            "{what} at {x}: force {f:?} does not oppose the push ({o:?})"
        );
        assert!(
            norm(f) <= viscera_core::contact::MAX_FORCE * (1.0 + 1e-12),
            "{what} at {x}: {f:?}"
        );
        // Continuity is asserted everywhere, with the tool inside the deformed surface too
        // (flagged `tool_inside` and `fallback`): there the contact point is the proxy tracked
        // across steps, which does not jump where the global closest point would.
        if o.tool_inside {
            assert!(o.fallback, "{what} at {x}: tool inside but not flagged: {o:?}");
        }
        if i > 0 {
            let (xp, p) = &forces[i - 1];
            let d = norm([
                f[0] - p.probe_force[0],
                f[1] - p.probe_force[1],
                f[2] - p.probe_force[2],
            ]);
            let scale = norm(f).max(norm(p.probe_force));
            assert!(
                d <= jump * scale + ramp,
                "{what}: jump {d:.3e} N from {xp} to {x} ({:?} -> {:?})",
                p.probe_force,
                f
            );
        }
    }
}

/// A probe centred at (x, y) whose lowest point is `depth` below the top face (z = top).
fn probe_at(x: f64, y: f64, top: f64, depth: f64, k: f64) -> Probe {
    Probe {
        position: [x, y, top + R - depth],
        radius: R,
        stiffness: k,
        tail: None,
    }
}

#[test]
fn reduced_force_is_continuous_outward_and_nonzero_from_0_to_50_mm_deep() {
    let model = box_model([8, 8, 6], [W, W, H]);
    let rt = reduced(&model, [W, W, H]);
    let k = rt.default_contact_stiffness();
    let mut st = rt.new_state();
    // 0.05 m/s in 0.25 mm steps (the push), off-centre so the sphere meets edges.
    let (x0, y0) = (0.5 * W + 0.0013, 0.5 * W - 0.0021);
    let mut history = Vec::new();
    for i in 1..=200 {
        let depth = 0.25e-3 * i as f64;
        let out = rt.step(&mut st, Some(&probe_at(x0, y0, H, depth, k)), 5e-3).unwrap();
        history.push((depth, out));
    }
    // The polynomial basis cannot form a local dent: past ~42 mm the tool is inside the deformed
    // surface (flagged); the force stays continuous (the slide's bound), outward, non-zero and
    // bounded.
    check_history("reduced depth sweep", &history, 0.05);
    let last = history.last().unwrap().1;
    assert!(
        norm(last.probe_force) > 2.0 * norm(history[40].1.probe_force),
        "{last:?}"
    );
    // A slide across the top at 3 mm over cell edges, diagonals and vertices (0.2 mm steps).
    let mut st = rt.new_state();
    let mut slide = Vec::new();
    for i in 0..=150 {
        let x = 0.5 * W - 0.015 + 0.2e-3 * i as f64;
        let out = rt.step(&mut st, Some(&probe_at(x, y0, H, 3e-3, k)), 5e-3).unwrap();
        if i >= 10 {
            slide.push((x, out));
        }
    }
    check_history("reduced slide", &slide, 0.05);
}

#[test]
fn reduced_probe_set_deep_at_once_is_pushed_out_and_flagged_inside() {
    let model = box_model([8, 8, 6], [W, W, H]);
    let rt = reduced(&model, [W, W, H]);
    let k = rt.default_contact_stiffness();
    let mut last = 0.0;
    for depth in [0.01, 0.02, 0.03] {
        let mut st = rt.new_state();
        let out = rt
            .step(&mut st, Some(&probe_at(0.5 * W + 0.002, 0.5 * W, H, depth, k)), 1e-3)
            .unwrap();
        let f = out.probe_force;
        assert!(f[2] > 0.7 * norm(f) && norm(f) > last, "depth {depth}: {out:?}");
        last = norm(f);
    }
    // 5 cm at once: the centre is nearer the sides than the top (past the medial axis of this
    // box), so the direction is the sides'; the force is still non-zero and bounded. The damped
    // contact rounds (contact::next_freeze) may settle on a state the coarse basis reaches with
    // the tool outside its deformed surface (consistent, not flagged); a state with the tool
    // inside must be flagged.
    let mut st = rt.new_state();
    let out = rt
        .step(&mut st, Some(&probe_at(0.5 * W + 0.002, 0.5 * W, H, 0.05, k)), 1e-3)
        .unwrap();
    assert!(out.fallback == out.tool_inside && out.converged, "{out:?}");
    assert!(
        norm(out.probe_force) > 0.0 && norm(out.probe_force) <= viscera_core::contact::MAX_FORCE,
        "{out:?}"
    );
}

#[test]
fn full_force_is_continuous_outward_and_nonzero_through_the_push_and_slide() {
    let size = [0.04, 0.04, 0.03];
    let model = Arc::new(box_model([4, 4, 3], size));
    let (nodes, _) = surface(&model);
    let rt = FullRuntime::new(model, nodes, unhurried_full_params()).unwrap();
    let k = rt.default_contact_stiffness();
    let mut st = rt.new_state();
    let (x0, y0) = (0.5 * size[0] + 0.0011, 0.5 * size[1] - 0.0017);
    let mut history = Vec::new();
    for i in 1..=40 {
        let depth = 0.5e-3 * i as f64;
        let out = rt
            .step(&mut st, Some(&probe_at(x0, y0, size[2], depth, k)), 0.01)
            .unwrap();
        history.push((depth, out));
    }
    check_history("full depth sweep", &history, 0.25);
    let mut slide = Vec::new();
    let mut st = rt.new_state();
    for i in 0..=40 {
        let x = 0.5 * size[0] - 0.008 + 0.4e-3 * i as f64;
        let out = rt
            .step(&mut st, Some(&probe_at(x, y0, size[2], 2e-3, k)), 0.01)
            .unwrap();
        if i >= 5 {
            slide.push((x, out));
        }
    }
    check_history("full slide", &slide, 0.08);
}

#[test]
fn reduced_step_whose_newton_fails_keeps_the_last_converged_state_and_its_force() {
    let model = box_model([8, 8, 6], [W, W, H]);
    let rt = reduced(&model, [W, W, H]);
    // The same runtime with one Newton iteration per pass: no round can pass the test.
    let starved = rt.clone().with_newton(1, 1e-12).unwrap();
    let k = rt.default_contact_stiffness();
    let (x0, y0) = (0.5 * W + 0.0013, 0.5 * W - 0.0021);
    let mut st = rt.new_state();
    let mut before = StepOutput::default();
    for i in 1..=12 {
        before = rt
            .step(&mut st, Some(&probe_at(x0, y0, H, 0.25e-3 * i as f64, k)), 5e-3)
            .unwrap();
        assert!(before.converged, "{before:?}");
    }
    let xi = st.xi().to_vec();
    // Pushed 0.5 mm further with Newton starved: flagged, the organ stays where it converged, and
    // the force is the contact's against that surface (finite, bounded, outward, and larger than
    // the last converged one since the tool went deeper).
    let mut forces = Vec::new();
    for j in 0..=20 {
        let mut s = st.clone();
        let depth = 3e-3 + 0.5e-3 + 0.01e-3 * j as f64;
        let out = starved
            .step(&mut s, Some(&probe_at(x0, y0, H, depth, k)), 5e-3)
            .unwrap();
        assert!(!out.converged && out.fallback && out.error_flag, "{out:?}");
        assert_eq!(s.xi(), &xi[..], "an unconverged step must not move the organ");
        let f = out.probe_force;
        assert!(f.iter().all(|v| v.is_finite()) && f[2] > 0.7 * norm(f), "{out:?}");
        assert!(norm(f) > norm(before.probe_force) && norm(f) <= viscera_core::contact::MAX_FORCE);
        forces.push(f);
    }
    // Continuous in the probe position: 0.01 mm steps change it by about k x 0.01 mm.
    for w in forces.windows(2) {
        let d = norm([w[1][0] - w[0][0], w[1][1] - w[0][1], w[1][2] - w[0][2]]);
        assert!(d <= 1.5 * k * 0.01e-3, "force jumps by {d} N between 0.01 mm steps");
    }
    // And the converging runtime takes over from that state as if nothing happened.
    let out = rt.step(&mut st, Some(&probe_at(x0, y0, H, 3.25e-3, k)), 5e-3).unwrap();
    assert!(out.converged && !out.fallback, "{out:?}");
}

#[test]
fn full_step_whose_newton_fails_is_flagged_with_a_bounded_outward_force() {
    let size = [0.04, 0.04, 0.03];
    let model = Arc::new(box_model([4, 4, 3], size));
    let (nodes, _) = surface(&model);
    let params = FullRuntimeParams {
        newton: viscera_core::NewtonParams {
            max_iterations: 2,
            max_cutbacks: 0,
            ..FullRuntimeParams::default().newton
        },
        ..unhurried_full_params()
    };
    let rt = FullRuntime::new(model, nodes, params).unwrap();
    let k = rt.default_contact_stiffness();
    let (x0, y0) = (0.5 * size[0] + 0.0011, 0.5 * size[1] - 0.0017);
    let mut st = rt.new_state();
    // 2 iterations cannot take a 4 mm press from rest.
    let u0 = rt.displacement(&st).unwrap().to_vec();
    let out = rt
        .step(&mut st, Some(&probe_at(x0, y0, size[2], 4e-3, k)), 0.01)
        .unwrap();
    assert!(!out.converged && out.fallback, "{out:?}");
    assert_eq!(
        rt.displacement(&st).unwrap(),
        &u0[..],
        "an unconverged step must not move the organ"
    );
    let f = out.probe_force;
    assert!(
        f[2] > 0.7 * norm(f) && norm(f) > 0.0 && norm(f) <= viscera_core::contact::MAX_FORCE,
        "{out:?}"
    );
}

/// Pushed in 0.25 mm steps to `depth` at (x0, y0), then slid along x by `length` in `dx` steps:
/// the slide's history (after the push).
fn push_then_slide(
    step: &mut dyn FnMut(Probe) -> StepOutput,
    (x0, y0, top): (f64, f64, f64),
    depth: f64,
    (length, dx): (f64, f64),
    k: f64,
) -> Vec<(f64, StepOutput)> {
    let n_push = (depth / 0.25e-3).round() as usize;
    for i in 1..=n_push {
        step(probe_at(x0, y0, top, depth * i as f64 / n_push as f64, k));
    }
    let n = (length / dx).round() as usize;
    (0..=n)
        .map(|i| {
            let x = x0 + dx * i as f64;
            (x, step(probe_at(x, y0, top, depth, k)))
        })
        .collect()
}

#[test]
fn force_stays_continuous_sliding_with_the_tool_inside_the_deformed_surface() {
    // Reduced: the coarse polynomial basis stops following past ~40 mm; slid 45 mm deep over
    // 2 cm (two cells: their edges, diagonals and vertices) in 0.2 mm steps.
    let model = box_model([8, 8, 6], [W, W, H]);
    let rt = reduced(&model, [W, W, H]);
    let k = rt.default_contact_stiffness();
    let mut st = rt.new_state();
    let (x0, y0) = (0.5 * W - 0.01 + 0.0013, 0.5 * W - 0.0021);
    let slide = push_then_slide(
        &mut |p| rt.step(&mut st, Some(&p), 5e-3).unwrap(),
        (x0, y0, H),
        0.045,
        (0.02, 0.2e-3),
        k,
    );
    assert!(slide.iter().all(|(_, o)| o.tool_inside), "the slide must be inside");
    check_history("reduced slide inside", &slide, 0.05);
    // Across the transition (the tool axis crossing the deformed surface) in 0.02 mm steps:
    // the proxy coincides with the closest point there, so the force is continuous through it.
    let mut st = rt.new_state();
    let mut crossing = Vec::new();
    for i in 1..=300 {
        let depth = if i <= 164 {
            0.25e-3 * i as f64
        } else {
            0.041 + 0.02e-3 * (i - 164) as f64
        };
        let out = rt.step(&mut st, Some(&probe_at(x0, y0, H, depth, k)), 5e-3).unwrap();
        if i > 164 {
            crossing.push((depth, out));
        }
    }
    let inside = crossing.iter().filter(|(_, o)| o.tool_inside).count();
    assert!(
        inside > 0 && inside < crossing.len(),
        "the sweep must cross: {inside} of {} inside",
        crossing.len()
    );
    check_history("reduced crossing", &crossing, 0.05);
}

#[test]
fn full_presses_set_at_once_settle_without_a_cycle() {
    // Set at once from rest and held, off-centre (over cell edges), 4 to 12 mm deep, with the
    // default penalty and 10 x it: the contact rounds of every step must end on one state, not
    // alternate between two from step to step. Undamped (each round frozen where the last one
    // ended) the 4 mm press alternated 0.31 N / 0.36 N with its lateral part swinging 3 x; the
    // damped rounds (contact::next_freeze, as in the reduced runtime) settle.
    let size = [0.04, 0.04, 0.03];
    let model = Arc::new(box_model([4, 4, 3], size));
    let (nodes, _) = surface(&model);
    let rt = FullRuntime::new(model, nodes, unhurried_full_params()).unwrap();
    let k = rt.default_contact_stiffness();
    for (depth, stiffer) in [
        (0.004, 1.0),
        (0.008, 1.0),
        (0.012, 1.0),
        (0.004, 10.0),
        (0.008, 10.0),
        (0.012, 10.0),
    ] {
        let p = probe_at(
            0.5 * size[0] + 0.0011,
            0.5 * size[1] - 0.0017,
            size[2],
            depth,
            stiffer * k,
        );
        let mut st = rt.new_state();
        let out: Vec<StepOutput> = (0..12).map(|_| rt.step(&mut st, Some(&p), 0.01).unwrap()).collect();
        let last = out.last().unwrap();
        for o in &out[8..] {
            let f = o.probe_force;
            assert!(norm(f) > 0.0 && f[2] > 0.7 * norm(f), "{depth}: {o:?}");
            let d = norm([
                f[0] - last.probe_force[0],
                f[1] - last.probe_force[1],
                f[2] - last.probe_force[2],
            ]);
            assert!(
                d <= 0.01 * norm(f),
                "{depth}: does not settle: {f:?} vs {:?}",
                last.probe_force
            );
            assert_eq!(o.fallback, last.fallback, "{depth}: {o:?}");
        }
    }
}
