//! Quasi-linear viscoelasticity: step-stretch relaxation follows G(t) for any time step, creep
//! under a constant load tends to the long-term elastic solution.

use std::sync::Arc;

use viscera_core::material::ReducedPolynomial;
use viscera_core::mesh::TetMesh;
use viscera_core::{
    Dirichlet, ElasticLimit, ElementKind, Load, Model, NewtonParams, Prony, Solver, State, TimeFunction,
};

use crate::common::{distorted_box, nodes_at};

fn symmetric_cube(mesh: &TetMesh) -> Vec<Dirichlet> {
    (0..3)
        .map(|axis| {
            let mut dofs = [false; 3];
            dofs[axis] = true;
            Dirichlet {
                nodes: nodes_at(mesh, axis, 0.0),
                dofs,
                value: [0.0; 3],
                time: TimeFunction::Constant,
            }
        })
        .collect()
}

/// sigma_xx(t) of a liver cube held at stretch 1.2 from t = 0, sampled after every step.
fn relaxation(dt: f64, t_end: f64) -> Vec<(f64, f64)> {
    let mesh = distorted_box([2, 2, 2], [1.0, 1.0, 1.0], 0.2, 3);
    let mut b = Model::builder(mesh.clone(), Arc::new(ReducedPolynomial::liver())).viscoelastic(Prony::liver());
    for bc in symmetric_cube(&mesh) {
        b = b.dirichlet(bc);
    }
    let model = b
        .dirichlet(Dirichlet {
            nodes: nodes_at(&mesh, 0, 1.0),
            dofs: [true, false, false],
            value: [0.2, 0.0, 0.0],
            time: TimeFunction::Step { t0: 0.0 },
        })
        .build()
        .unwrap();
    let mut state = State::new(&model);
    let mut out = Vec::new();
    let mut solver = Solver::new(NewtonParams {
        rtol: 1e-11,
        ..Default::default()
    });
    solver
        .run_quasi_static(&model, &mut state, t_end, dt, 4, |s, _| {
            let f = model.fields(s).unwrap();
            let mean = f.cauchy.iter().map(|c| c[0]).sum::<f64>() / f.cauchy.len() as f64;
            out.push((s.time(), mean));
            true
        })
        .unwrap();
    out
}

#[test]
fn step_stretch_relaxation_follows_the_prony_series_for_any_step_size() {
    let g = Prony::liver();
    assert!((g.g_inf() - 0.3461).abs() < 1e-12);
    for dt in [0.05, 0.5, 2.5] {
        let history = relaxation(dt, 30.0);
        let sigma0 = history
            .iter()
            .rev()
            .find(|(t, _)| *t == 0.0)
            .expect("instantaneous response at t = 0")
            .1;
        // Instantaneous stress of the elastic law (compressible, kappa = 1000 mu) at l = 1.2.
        assert!((sigma0 / 1589.56 - 1.0).abs() < 1e-3, "sigma(0+) = {sigma0}");
        let mut checked = 0;
        for &(t, s) in history.iter().filter(|(t, _)| *t > 0.0) {
            let expected = g.relaxation(t).unwrap();
            let err = (s / sigma0 - expected).abs() / expected;
            assert!(
                err < 5e-3,
                "dt = {dt}: t = {t}: sigma/sigma0 = {:.5} vs G(t) = {expected:.5}",
                s / sigma0
            );
            checked += 1;
        }
        assert!(checked >= 12, "dt = {dt}: only {checked} samples");
        assert!((history.last().unwrap().0 - 30.0).abs() < 1e-12);
    }
}

#[test]
fn creep_under_constant_load_tends_to_the_long_term_elastic_solution() {
    let mesh = distorted_box([2, 2, 2], [1.0, 1.0, 1.0], 0.2, 9);
    let faces: Vec<[usize; 3]> = mesh
        .boundary_faces()
        .into_iter()
        .filter(|f| f.iter().all(|&a| (mesh.points()[a][0] - 1.0).abs() < 1e-12))
        .collect();
    let mut b = Model::builder(mesh.clone(), Arc::new(ReducedPolynomial::liver())).viscoelastic(Prony::liver());
    for bc in symmetric_cube(&mesh) {
        b = b.dirichlet(bc);
    }
    // 20 Pa: a small load (strain ~ 0.4% instantaneously, ~1.1% relaxed).
    let model = b
        .load(Load::Traction {
            faces,
            traction: [20.0, 0.0, 0.0],
            time: TimeFunction::Step { t0: 0.0 },
        })
        .build()
        .unwrap();
    let tip = nodes_at(&mesh, 0, 1.0);
    let ux = |s: &State| tip.iter().map(|&a| s.displacement()[3 * a]).sum::<f64>() / tip.len() as f64;

    let mut state = State::new(&model);
    let mut history = Vec::new();
    Solver::default()
        .run_quasi_static(&model, &mut state, 80.0, 0.5, 2, |s, _| {
            history.push((s.time(), ux(s)));
            true
        })
        .unwrap();
    let mut long_term = State::new(&model);
    Solver::default()
        .solve_static(&model, &mut long_term, 2, ElasticLimit::LongTerm)
        .unwrap();
    let mut instantaneous = State::new(&model);
    Solver::default()
        .solve_static(&model, &mut instantaneous, 2, ElasticLimit::Instantaneous)
        .unwrap();

    // Creep is monotonic and starts at the instantaneous response.
    let u0 = history.iter().rev().find(|(t, _)| *t == 0.0).unwrap().1;
    assert!((u0 / ux(&instantaneous) - 1.0).abs() < 1e-6);
    for w in history.windows(2) {
        assert!(w[1].1 >= w[0].1 - 1e-15, "creep not monotonic at t = {}", w[1].0);
    }
    // After 80 s (11.6 tau_2) it has reached the long-term solution.
    let u_end = ux(&state);
    assert!(
        (u_end / ux(&long_term) - 1.0).abs() < 2e-3,
        "u(80 s) = {u_end} vs long-term {}",
        ux(&long_term)
    );
    // Nearly incompressible and small strain: the ratio approaches 1/g_inf = 2.89.
    let ratio = u_end / u0;
    assert!(
        (ratio * Prony::liver().g_inf() - 1.0).abs() < 0.03,
        "creep ratio {ratio}"
    );
}

#[test]
fn a_saved_state_resumes_a_creep_run_exactly_and_refuses_another_model() {
    let build = |traction: f64| {
        let mesh = distorted_box([2, 2, 2], [1.0, 1.0, 1.0], 0.2, 9);
        let faces: Vec<[usize; 3]> = mesh
            .boundary_faces()
            .into_iter()
            .filter(|f| f.iter().all(|&a| (mesh.points()[a][0] - 1.0).abs() < 1e-12))
            .collect();
        let mut b = Model::builder(mesh.clone(), Arc::new(ReducedPolynomial::liver())).viscoelastic(Prony::liver());
        for bc in symmetric_cube(&mesh) {
            b = b.dirichlet(bc);
        }
        b.load(Load::Traction {
            faces,
            traction: [traction, 0.0, 0.0],
            time: TimeFunction::Step { t0: 0.0 },
        })
        .build()
        .unwrap()
    };
    let model = build(20.0);
    let mut straight = State::new(&model);
    Solver::default()
        .run_quasi_static(&model, &mut straight, 4.0, 0.5, 2, |_, _| true)
        .unwrap();
    // Stop at t = 1.5 s, save, restore into a fresh process-like state, continue.
    let mut first = State::new(&model);
    Solver::default()
        .run_quasi_static(&model, &mut first, 4.0, 0.5, 2, |s, _| s.time() < 1.5)
        .unwrap();
    assert!((first.time() - 1.5).abs() < 1e-12);
    let bytes = first.to_bytes(&model);
    let mut resumed = State::from_bytes(&model, &bytes).unwrap();
    assert_eq!(resumed, first);
    Solver::default()
        .run_quasi_static(&model, &mut resumed, 4.0, 0.5, 2, |_, _| true)
        .unwrap();
    let diff = resumed
        .displacement()
        .iter()
        .zip(straight.displacement())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(diff < 1e-12, "resumed run differs by {diff}");
    // Truncated files and states of a different model are refused.
    assert!(State::from_bytes(&model, &bytes[..bytes.len() - 8]).is_err());
    let mesh = TetMesh::box_grid([2, 2, 2], [1.0, 1.0, 1.0]).unwrap();
    let other = Model::builder(mesh, Arc::new(ReducedPolynomial::liver()))
        .viscoelastic(Prony::liver())
        .fix(vec![0, 1, 2])
        .build()
        .unwrap();
    assert!(matches!(
        State::from_bytes(&other, &bytes),
        Err(viscera_core::Error::StateMismatch(_))
    ));
}

/// A 40 x 10 x 10 mm liver block (T4ANP, QLV) under `force` [N] at the nodes of face x = 40 mm,
/// fixed at x = 0 and, if `both_ends`, at x = 40 mm too (then the force acts at mid-span).
fn liver_block(force: f64, both_ends: bool, time: TimeFunction) -> (Model, Vec<usize>) {
    let (l, w) = (0.04, 0.01);
    let mesh = TetMesh::box_grid([8, 2, 2], [l, w, w]).unwrap();
    let mut fixed = nodes_at(&mesh, 0, 0.0);
    let loaded = if both_ends {
        fixed.extend(nodes_at(&mesh, 0, l));
        nodes_at(&mesh, 0, l / 2.0)
    } else {
        nodes_at(&mesh, 0, l)
    };
    let model = Model::builder(mesh, Arc::new(ReducedPolynomial::liver()))
        .element(ElementKind::Tet4Anp)
        .viscoelastic(Prony::liver())
        .fix(fixed)
        .load(Load::NodalForce {
            nodes: loaded.clone(),
            force: [0.0, 0.0, -force / loaded.len() as f64],
            time,
        })
        .build()
        .unwrap();
    (model, loaded)
}

fn mean_uz(s: &State, nodes: &[usize]) -> f64 {
    nodes.iter().map(|&a| s.displacement()[3 * a + 2]).sum::<f64>() / nodes.len() as f64
}

#[test]
fn an_instantaneous_static_solve_followed_by_quasi_static_creeps_exactly_as_a_step_load() {
    // The loads that failed at t = 0 before the static solve seeded the QLV history.
    for (force, both_ends) in [(1.0, true), (0.1, false), (0.02, false)] {
        let (model, loaded) = liver_block(force, both_ends, TimeFunction::Step { t0: 0.0 });
        let params = NewtonParams {
            rtol: 1e-10,
            ..Default::default()
        };
        // Reference: quasi-static alone (instantaneous ramp at t = 0, then creep).
        let mut alone = State::new(&model);
        let mut reference = Vec::new();
        Solver::new(params)
            .run_quasi_static(&model, &mut alone, 4.0, 0.25, 4, |s, _| {
                if s.time() > 0.0 {
                    reference.push((s.time(), mean_uz(s, &loaded)));
                }
                true
            })
            .unwrap();
        // Static (instantaneous) first, then the same hold: no ramp, the same creep.
        let mut state = State::new(&model);
        let mut solver = Solver::new(params);
        solver
            .solve_static(&model, &mut state, 10, ElasticLimit::Instantaneous)
            .unwrap();
        let u_static = mean_uz(&state, &loaded);
        let mut after = Vec::new();
        solver
            .run_quasi_static(&model, &mut state, 4.0, 0.25, 4, |s, _| {
                after.push((s.time(), mean_uz(s, &loaded)));
                true
            })
            .unwrap();
        assert_eq!(
            after.len(),
            reference.len(),
            "F = {force}: the static solve must not ramp again"
        );
        let scale = reference.last().unwrap().1.abs();
        for (&(t, u), &(tr, ur)) in after.iter().zip(&reference) {
            assert!((t - tr).abs() < 1e-12);
            assert!((u - ur).abs() < 1e-6 * scale, "F = {force}, t = {t}: {u} vs {ur}");
        }
        // It does creep: the deflection grows from the static one (least at 1 N between fixed
        // ends, where the stiffening law limits it).
        let first = after[0].1.abs();
        assert!(
            first > u_static.abs() && scale > 1.05 * u_static.abs(),
            "F = {force}: static {u_static}, 0.25 s {first}, 4 s {scale}"
        );
    }
}

#[test]
fn a_long_term_static_solve_is_fully_relaxed_and_does_not_creep() {
    let (model, loaded) = liver_block(0.02, false, TimeFunction::Step { t0: 0.0 });
    let mut state = State::new(&model);
    let mut solver = Solver::new(NewtonParams {
        rtol: 1e-10,
        ..Default::default()
    });
    solver
        .solve_static(&model, &mut state, 10, ElasticLimit::LongTerm)
        .unwrap();
    let u_relaxed = mean_uz(&state, &loaded);
    let mut drift: f64 = 0.0;
    solver
        .run_quasi_static(&model, &mut state, 10.0, 1.0, 4, |s, _| {
            drift = drift.max((mean_uz(s, &loaded) - u_relaxed).abs());
            true
        })
        .unwrap();
    assert!(drift < 1e-6 * u_relaxed.abs(), "drift {drift} of {u_relaxed}");
}

#[test]
fn records_land_on_the_time_grid_after_a_first_step_cut_back() {
    // A load ramped over the first step with few Newton iterations allowed: the first step
    // of 0.2 s is cut back into sub-steps, the records stay on 0.2, 0.4, ...
    let (model, _) = liver_block(0.05, false, TimeFunction::Ramp { t0: 0.0, t1: 0.2 });
    let mut state = State::new(&model);
    let mut times = Vec::new();
    let mut first_iterations = 0;
    Solver::new(NewtonParams {
        max_iterations: 4,
        ..Default::default()
    })
    .run_quasi_static(&model, &mut state, 1.0, 0.2, 4, |s, info| {
        if s.time() > 0.0 {
            if times.is_empty() {
                first_iterations = info.iterations;
            }
            times.push(s.time());
        }
        true
    })
    .unwrap();
    assert_eq!(times.len(), 5, "{times:?}");
    for (k, t) in times.iter().enumerate() {
        assert!((t - 0.2 * (k + 1) as f64).abs() < 1e-12, "{times:?}");
    }
    // The first record sums its sub-steps: more iterations than one step may take.
    assert!(
        first_iterations > 4,
        "{first_iterations}: the first step was not cut back"
    );
}
