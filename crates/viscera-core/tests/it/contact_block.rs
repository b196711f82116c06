//! The contact of a probe on the small reduced block of the Python real-time tests
//! (tests/realtime_model.py: 6 x 6 x 3 cm, E = 5 kPa, nu = 0.3, fixed base, r = 8 modes spanning
//! the linear responses to unit forces at the nine top nodes within 11 mm of the centre): held
//! presses set at once settle (no cycle between steps), and presses set deep at once push out of
//! the top face, never through the fixed base.

use std::sync::Arc;

use viscera_core::material::CompressibleNeoHookean;
use viscera_core::mesh::TetMesh;
use viscera_core::rom::{Probe, ReducedModelData, ReducedRuntime, StepOutput};
use viscera_core::Model;

use crate::common::{boundary_nodes, nodes_at, norm, response_basis};

const LX: f64 = 0.06;
const LZ: f64 = 0.03;

/// The block's reduced runtime, elastic; its contact surface is every boundary face (the fixed
/// base included, as the Python block passes them).
pub(super) fn block_runtime() -> ReducedRuntime {
    let mesh = TetMesh::box_grid([6, 6, 3], [LX, LX, LZ]).unwrap();
    let fixed = nodes_at(&mesh, 2, 0.0);
    let points = mesh.points().to_vec();
    let (surface, faces) = boundary_nodes(&mesh);
    let material = Arc::new(CompressibleNeoHookean::from_young_poisson(5000.0, 0.3).unwrap());
    let model = Model::builder(mesh, material).fix(fixed.clone()).build().unwrap();
    let n = points.len();
    let loaded: Vec<usize> = (0..n)
        .filter(|&a| {
            let p = points[a];
            (p[2] - LZ).abs() < 1e-12 && (p[0] - LX / 2.0).abs() <= 0.011 && (p[1] - LX / 2.0).abs() <= 0.011
        })
        .collect();
    assert_eq!(loaded.len(), 9);
    let r = 8;
    let (basis, stiffness) = response_basis(&model, &fixed, &loaded, r);
    ReducedRuntime::new(ReducedModelData {
        basis,
        n_modes: r,
        stiffness,
        points,
        surface_nodes: surface,
        surface_triangles: faces,
        creep_terms: vec![],
        n_creep_terms: 0,
        fixed,
    })
    .unwrap()
}

/// A 6 mm sphere at (x, y) whose lowest point is `depth` below the top face.
fn probe(rt: &ReducedRuntime, x: f64, y: f64, depth: f64) -> Probe {
    let radius = 0.006;
    Probe::sphere([x, y, LZ + radius - depth], radius, rt.default_contact_stiffness())
}

/// `n` steps of 10 ms (the Python loop's 100 Hz) with the probe held.
fn hold(rt: &ReducedRuntime, p: &Probe, n: usize) -> Vec<StepOutput> {
    let mut st = rt.new_state();
    (0..n).map(|_| rt.step(&mut st, Some(p), 0.01).unwrap()).collect()
}

#[test]
fn presses_set_at_once_settle_without_a_cycle() {
    // Set at once from rest and held: 4 mm at x = 15 mm (outside the nine loaded nodes: the
    // basis cannot form a dent there) and at the centre, then deeper. The old freeze of the
    // step-start contact cycled between two states (8 mm: 5.98 N / 0 N every other step, the
    // 0 N ones with the tool inside the organ).
    let rt = block_runtime();
    for (x, y, depth) in [
        (LX / 4.0, LX / 2.0, 0.004),
        (LX / 2.0, LX / 2.0, 0.004),
        (LX / 4.0, LX / 2.0, 0.008),
        (LX / 2.0 + 0.002, LX / 2.0, 0.012),
    ] {
        let out = hold(&rt, &probe(&rt, x, y, depth), 30);
        let last = out.last().unwrap();
        for o in &out[20..] {
            let f = o.probe_force;
            assert!(norm(f) > 0.0 && f[2] > 0.7 * norm(f), "({x}, {y}, {depth}): {o:?}");
            let d = norm([
                f[0] - last.probe_force[0],
                f[1] - last.probe_force[1],
                f[2] - last.probe_force[2],
            ]);
            assert!(
                d <= 1e-3 * norm(f),
                "({x}, {y}, {depth}) does not settle: {:?} vs {:?}",
                f,
                last.probe_force
            );
            assert_eq!(o.fallback, last.fallback, "({x}, {y}, {depth}): {o:?}");
        }
    }
}

#[test]
fn presses_set_deep_at_once_push_out_of_the_top_never_through_the_fixed_base() {
    // 25 and 30 mm into the 30 mm block: the tool centre is nearer the fixed base than the top,
    // but the base is not part of the contact surface (it cannot move), so the force pushes up.
    let rt = block_runtime();
    for depth in [0.025, 0.03] {
        for (x, y) in [(LX / 4.0, LX / 2.0), (LX / 2.0, LX / 2.0)] {
            let out = hold(&rt, &probe(&rt, x, y, depth), 3);
            for o in &out {
                let f = o.probe_force;
                assert!(
                    f[2] > 0.0 && norm(f) <= viscera_core::contact::MAX_FORCE,
                    "({x}, {y}, {depth}): {o:?}"
                );
                // Inside the deformed surface (the basis cannot follow: at x = 15 mm), flagged;
                // at the centre the basis follows and the press converges outside it.
                assert!(
                    o.fallback == o.tool_inside && (o.converged || o.fallback),
                    "({x}, {y}, {depth}): {o:?}"
                );
            }
        }
    }
}
