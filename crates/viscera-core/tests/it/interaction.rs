//! Per-step interactions (probe contact, extra nodal forces) in quasi-static steps, and the full
//! model as an online runtime in the real-time loop.

use std::sync::Arc;
use std::time::Duration;

use viscera_core::material::CompressibleNeoHookean;
use viscera_core::mesh::TetMesh;
use viscera_core::realtime::{LoopParams, RealtimeLoop};
use viscera_core::rom::{FullRuntime, FullRuntimeParams, Probe};
use viscera_core::{Interaction, Model, ProbeContact, Prony, Solver, State};

use crate::common::{nodes_at, unhurried_full_params};

const L: f64 = 0.04;

/// A 4 cm box (4^3 cells) of a soft compressible solid fixed at its base, optionally viscoelastic.
fn box_model(prony: Option<Prony>) -> Model {
    let mesh = TetMesh::box_grid([4, 4, 4], [L, L, L]).unwrap();
    let fixed = nodes_at(&mesh, 2, 0.0);
    let material = Arc::new(CompressibleNeoHookean::from_young_poisson(5000.0, 0.3).unwrap());
    let mut b = Model::builder(mesh, material).fix(fixed);
    if let Some(p) = prony {
        b = b.viscoelastic(p);
    }
    b.build().unwrap()
}

fn surface(model: &Model) -> Vec<usize> {
    let mut s: Vec<usize> = model.mesh().boundary_faces().iter().flatten().copied().collect();
    s.sort_unstable();
    s.dedup();
    s
}

/// A 1 cm probe whose lowest point is `depth` below the top face centre.
fn probe(depth: f64, stiffness: f64) -> Probe {
    let radius = 0.01;
    Probe {
        position: [L / 2.0, L / 2.0, L + radius - depth],
        radius,
        stiffness,
        tail: None,
    }
}

#[test]
fn frozen_probe_contact_never_touches_the_fixed_base() {
    // Every boundary node passed, the fixed base included: a probe overlapping the front face
    // and the fixed base near their shared edge touches the front face only (no element has all
    // three nodes fixed), and one 3 mm into the top is pushed up. Only fixed faces: refused.
    let model = box_model(None);
    let state = State::new(&model);
    let nodes = surface(&model);
    let fixed = nodes_at(model.mesh(), 2, 0.0);
    let corner = Probe {
        position: [L / 2.0 + 1.3e-3, 4e-3, 2e-3],
        ..probe(3e-3, 2000.0)
    };
    let c = ProbeContact::frozen(&model, &state, corner, &nodes).unwrap();
    assert!(!c.elements().is_empty());
    for e in c.elements() {
        assert!(
            !e.nodes.iter().all(|a| fixed.contains(a)),
            "a fixed face touched: {e:?}"
        );
    }
    let c = ProbeContact::frozen(&model, &state, probe(3e-3, 2000.0), &nodes).unwrap();
    let (f, contacts) = c.reaction(&model, state.displacement());
    assert!(contacts >= 1 && f[2] > 0.0, "{f:?}");
    // Only fixed triangles: refused, naming the problem.
    let err = ProbeContact::frozen(&model, &state, corner, &fixed)
        .unwrap_err()
        .to_string();
    assert!(err.contains("fixed"), "{err}");
}

#[test]
fn static_probe_push_is_balanced_by_the_support_reactions() {
    let model = box_model(None);
    let mut state = State::new(&model);
    let mut solver = Solver::default();
    let top = nodes_at(model.mesh(), 2, L);
    let p = probe(3e-3, 2000.0);
    // A few steps: the frozen normals follow the nodes, as in the loop.
    let mut reaction = [0.0; 3];
    for _ in 0..3 {
        let contact = ProbeContact::frozen(&model, &state, p, &top).unwrap();
        let step = Interaction {
            contact: Some(contact),
            force: Vec::new(),
        };
        let info = solver.step_quasi_static(&model, &mut state, 0.1, &step).unwrap();
        assert!(info.iterations >= 1);
        let (r, contacts) = step.contact.as_ref().unwrap().reaction(&model, state.displacement());
        assert!(contacts >= 1);
        reaction = r;
    }
    assert!(reaction[2] > 0.0, "the probe is pushed back up: {reaction:?}");
    // Mostly normal (the Kuhn-cell mesh is not mirror symmetric, so not exactly).
    assert!(
        reaction[0].abs() < 0.05 * reaction[2] && reaction[1].abs() < 0.05 * reaction[2],
        "{reaction:?}"
    );
    // Internal forces sum to zero, so the supports carry exactly what the probe pushes.
    let f = model.fields(&state).unwrap();
    let fixed = nodes_at(model.mesh(), 2, 0.0);
    for k in 0..3 {
        let support: f64 = fixed.iter().map(|&a| f.reactions[3 * a + k]).sum();
        assert!(
            (support - reaction[k]).abs() < 1e-6 * reaction[2],
            "axis {k}: supports {support} vs probe {}",
            reaction[k]
        );
    }
    // The same total as an extra external nodal force gives the same support reaction.
    let mut state2 = State::new(&model);
    let mut force = vec![0.0; model.n_dofs()];
    let c = top.iter().copied().find(|&a| {
        let x = model.mesh().points()[a];
        (x[0] - L / 2.0).abs() < 1e-9 && (x[1] - L / 2.0).abs() < 1e-9
    });
    force[3 * c.unwrap() + 2] = -reaction[2];
    solver
        .step_quasi_static(&model, &mut state2, 0.1, &Interaction { contact: None, force })
        .unwrap();
    let f2 = model.fields(&state2).unwrap();
    let support2: f64 = fixed.iter().map(|&a| f2.reactions[3 * a + 2]).sum();
    assert!((support2 - reaction[2]).abs() < 1e-6 * reaction[2]);
}

#[test]
fn full_runtime_force_grows_with_depth_and_relaxes_when_held() {
    let model = Arc::new(box_model(Some(Prony::new(&[(0.5, 0.2), (0.2, 2.0)]).unwrap())));
    let s = surface(&model);
    let rt = FullRuntime::new(model, s.clone(), unhurried_full_params()).unwrap();
    let k = rt.default_contact_stiffness();
    assert!(k > 0.0 && k.is_finite());
    let mut last = 0.0;
    for depth in [1e-3, 2e-3, 4e-3] {
        let mut st = rt.new_state();
        let out = rt.step(&mut st, Some(&probe(depth, k)), 1e-3).unwrap();
        assert!(out.converged && out.contacts >= 1, "{out:?}");
        assert!(out.probe_force[2] > last, "depth {depth}: {out:?} after {last}");
        last = out.probe_force[2];
    }
    // Held at 2 mm: the organ creeps in, the force relaxes towards g_inf-softened equilibrium.
    let mut st = rt.new_state();
    let p = probe(2e-3, k);
    let first = rt.step(&mut st, Some(&p), 1e-3).unwrap().probe_force[2];
    let mut f = first;
    for _ in 0..20 {
        let next = rt.step(&mut st, Some(&p), 0.25).unwrap().probe_force[2];
        assert!(next <= f * (1.0 + 1e-9), "{next} after {f}");
        f = next;
    }
    assert!(f < 0.8 * first, "force {first} -> {f}");
    assert!((st.time() - (1e-3 + 5.0)).abs() < 1e-9);
    // Surface rows follow surface_nodes.
    let mut x = vec![0.0; 3 * s.len()];
    rt.surface_positions(&st, &mut x).unwrap();
    assert_eq!(x.len(), 3 * rt.n_surface());
    // Probe away: no contact; bad dt and foreign states are errors, not panics.
    let out = rt.step(&mut rt.new_state(), Some(&probe(-2e-3, k)), 1e-3).unwrap();
    assert_eq!((out.contacts, out.probe_force), (0, [0.0; 3]));
    assert!(rt.step(&mut st, None, 0.0).is_err());
    let other = FullRuntime::new(rt.model().clone(), s, FullRuntimeParams::default()).unwrap();
    assert!(other.step(&mut st, None, 1e-3).is_err());
    assert!(FullRuntime::new(rt.model().clone(), vec![], FullRuntimeParams::default()).is_err());
    assert!(FullRuntime::new(rt.model().clone(), vec![0, 0], FullRuntimeParams::default()).is_err());
}

#[test]
fn free_running_loop_steps_the_full_model_without_counting_misses() {
    let model = Arc::new(box_model(Some(Prony::liver())));
    let s = surface(&model);
    let rt = Arc::new(FullRuntime::new(model, s, unhurried_full_params()).unwrap());
    let params = LoopParams {
        rate_hz: 0.0,
        probe_radius: 0.01,
        log_overruns: false,
        ..Default::default()
    };
    let lp = RealtimeLoop::new(rt.clone(), params).unwrap();
    assert_eq!(lp.runtime().kind(), "full");
    let t0 = std::time::Instant::now();
    // The probe before the start: steps at rest are fast enough that three could pass before it.
    lp.set_probe(Some(probe(2e-3, 1.0).position)).unwrap();
    lp.start().unwrap();
    // Wait for three steps however slow the machine is (the deadline only guards against a hang).
    let deadline = std::time::Instant::now() + Duration::from_secs(120);
    while lp.stats().steps < 3 && std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
    }
    let snap = lp.snapshot();
    let wall = t0.elapsed().as_secs_f64();
    let stats = lp.stats();
    lp.stop();
    eprintln!("{stats:?}");
    assert!(stats.steps >= 3 && stats.rate_hz > 0.0, "{stats:?}");
    assert_eq!(
        (stats.deadline_misses, stats.skipped_slots, stats.target_hz),
        (0, 0, 0.0)
    );
    assert!(!stats.realtime_priority);
    assert!(snap.probe_force[2] > 0.0 && snap.contacts > 0, "{snap:?}");
    // Simulated time never runs ahead of the wall clock and each step is capped at max_dt.
    assert!(
        snap.time > 0.0 && snap.time <= wall,
        "{} s simulated after {wall} s",
        snap.time
    );
    assert!(snap.time <= snap.seq as f64 * 0.05 + 1e-12);
}
