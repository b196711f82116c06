//! The contact rounds of a deep sphere press end where the contact is the state's own, in the
//! full model and in the reduced (Galerkin) model alike, and there the two agree.
//!
//! A 6 mm sphere pressed off-node 8 mm into a 6 x 6 x 3 cm liver block (fixed base) in 2 mm
//! steps. With one contact round per step (what the full model's wall-time budget left the
//! liver references on a loaded machine) every step ends under the contact frozen at its start:
//! its reaction is far from the reaction of the contact frozen at its own end. With the rounds
//! run to consistency the reduced model on every element (no hyper-reduction), in a basis that
//! holds the full model's step states, reaches an equilibrium of the reduced problem with the
//! contact frozen at its end state and the full model's field and force.

use std::sync::Arc;

use viscera_core::contact::{self, SurfaceContact, SurfaceTopology};
use viscera_core::material::ReducedPolynomial;
use viscera_core::mesh::TetMesh;
use viscera_core::rom::{FullRuntime, FullRuntimeParams, HyperReduction, Probe, ReducedModelData, ReducedRuntime};
use viscera_core::Model;

use crate::common::{boundary_nodes, nodes_at, norm, response_basis, unhurried_full_params};

const LX: f64 = 0.06;
const LZ: f64 = 0.03;
const RADIUS: f64 = 0.006;
/// Off the top face's 1 cm node grid, so the sphere presses on triangles, not on a node.
const AT: [f64; 2] = [0.37 * LX, 0.41 * LX];
const DEPTHS_MM: [f64; 4] = [2.0, 4.0, 6.0, 8.0];

fn block() -> (Model, Vec<usize>) {
    let mesh = TetMesh::box_grid([6, 6, 3], [LX, LX, LZ]).unwrap();
    let fixed = nodes_at(&mesh, 2, 0.0);
    let model = Model::builder(mesh, Arc::new(ReducedPolynomial::liver()))
        .fix(fixed.clone())
        .build()
        .unwrap();
    (model, fixed)
}

fn probe(depth_mm: f64, k: f64) -> Probe {
    Probe::sphere([AT[0], AT[1], LZ + RADIUS - 1e-3 * depth_mm], RADIUS, k)
}

/// The full model pressed through the depths with at most `rounds` contact rounds per step: the
/// largest contact mismatch of a step, the end force and the displacement after every step.
fn full_press(model: &Model, surface: &[usize], rounds: usize, k: f64) -> (f64, [f64; 3], Vec<Vec<f64>>) {
    let params = FullRuntimeParams {
        contact_rounds: rounds,
        ..unhurried_full_params()
    };
    let rt = FullRuntime::new(Arc::new(model.clone()), surface.to_vec(), params).unwrap();
    let mut st = rt.new_state();
    let (mut worst, mut force, mut states) = (0.0f64, [0.0; 3], vec![]);
    for d in DEPTHS_MM {
        let out = rt.step(&mut st, Some(&probe(d, k)), 0.02).unwrap();
        assert!(out.converged, "full model at {d} mm: {out:?}");
        assert!(out.rounds <= rounds);
        worst = worst.max(out.contact_mismatch);
        force = out.probe_force;
        states.push(rt.displacement(&st).unwrap().to_vec());
    }
    (worst, force, states)
}

/// Orthonormal columns (row-major 3n x r) spanning `cols` (modified Gram-Schmidt, twice).
fn orthonormal(cols: &[Vec<f64>]) -> (Vec<f64>, usize) {
    let mut q: Vec<Vec<f64>> = vec![];
    for c in cols {
        let mut v = c.clone();
        for _ in 0..2 {
            for u in &q {
                let a: f64 = u.iter().zip(&v).map(|(x, y)| x * y).sum();
                v.iter_mut().zip(u).for_each(|(x, y)| *x -= a * y);
            }
        }
        let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        if n > 1e-9 * c.iter().map(|x| x * x).sum::<f64>().sqrt() {
            q.push(v.iter().map(|x| x / n).collect());
        }
    }
    let (n3, r) = (cols[0].len(), q.len());
    let mut b = vec![0.0; n3 * r];
    for (j, u) in q.iter().enumerate() {
        for i in 0..n3 {
            b[i * r + j] = u[i];
        }
    }
    (b, r)
}

fn rel(a: &[f64], b: &[f64]) -> f64 {
    let d: f64 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
    (d / b.iter().map(|y| y * y).sum::<f64>()).sqrt()
}

#[test]
fn deep_press_rounds_end_consistent_and_the_galerkin_model_meets_the_full_one() {
    let (model, fixed) = block();
    let (surface, faces) = boundary_nodes(model.mesh());
    let probe_k = FullRuntime::new(Arc::new(model.clone()), surface.clone(), FullRuntimeParams::default())
        .unwrap()
        .default_contact_stiffness();

    // One round per step: the step ends under the contact of its start, far from its own.
    let (short, short_force, _) = full_press(&model, &surface, 1, probe_k);
    assert!(
        short > 0.1,
        "with one round per step the reaction should be far from its own contact's: mismatch {short:.3}"
    );
    // Rounds to consistency (the reference solves' settings).
    let (worst, force, states) = full_press(&model, &surface, 60, probe_k);
    assert!(
        worst <= contact::CONTACT_RTOL,
        "every step's contact must be its own within 1 %: {worst:.4}"
    );
    let df = norm([
        force[0] - short_force[0],
        force[1] - short_force[1],
        force[2] - short_force[2],
    ]) / norm(force);
    assert!(
        df > 0.03,
        "the short rounds' force differs from the consistent one: {df:.3}"
    );

    // The Galerkin model in a basis holding the full model's step states (and the block's linear
    // responses to forces at the top nodes near the press).
    let n = model.mesh().n_nodes();
    let points = model.mesh().points().to_vec();
    let near: Vec<usize> = (0..n)
        .filter(|&a| {
            let p = points[a];
            (p[2] - LZ).abs() < 1e-12 && (p[0] - AT[0]).abs() <= 0.011 && (p[1] - AT[1]).abs() <= 0.011
        })
        .collect();
    let r_lin = 6;
    let (linear, _) = response_basis(&model, &fixed, &near, r_lin);
    let mut cols: Vec<Vec<f64>> = (0..r_lin)
        .map(|j| (0..3 * n).map(|i| linear[i * r_lin + j]).collect())
        .collect();
    cols.extend(states.iter().cloned());
    let (basis, r) = orthonormal(&cols);
    let (ne, nn) = (model.mesh().n_tets(), n);
    let hyper = HyperReduction {
        elements: (0..ne).collect(),
        element_weights: vec![1.0; ne],
        nodes: (0..nn).collect(),
        node_weights: vec![1.0; nn],
    };
    let data = ReducedModelData {
        basis: basis.clone(),
        n_modes: r,
        points: points.clone(),
        surface_nodes: surface.clone(),
        surface_triangles: faces,
        fixed,
        ..Default::default()
    };
    let rt = ReducedRuntime::hyper(&model, data, &hyper).unwrap();
    let mut st = rt.new_state();
    let mut out = None;
    for d in DEPTHS_MM {
        let o = rt.step(&mut st, Some(&probe(d, probe_k)), 0.02).unwrap();
        assert!(o.converged && !o.fallback, "reduced model at {d} mm: {o:?}");
        out = Some(o);
    }
    let out = out.unwrap();
    assert!(
        out.contact_mismatch <= contact::CONTACT_RTOL,
        "the reduced rounds end consistent: {:.4}",
        out.contact_mismatch
    );

    // Equilibrium of the reduced problem with the contact frozen at the reduced end state:
    // |f_r(xi) - B^T f_c| small against |B^T f_c|.
    let s = surface.len();
    let mut x = vec![0.0; 3 * s];
    rt.surface_positions(&st, &mut x).unwrap();
    let mut frozen = SurfaceContact::default();
    let topology = SurfaceTopology::new(s, rt.surface_triangles());
    frozen.freeze(&probe(DEPTHS_MM[3], probe_k).tool(), probe_k, &x, &topology, None);
    let mut bf = vec![0.0; r];
    for e in frozen.elements() {
        let g = e.gap(|i| [x[3 * i], x[3 * i + 1], x[3 * i + 2]]);
        if g <= 0.0 {
            continue;
        }
        for (&i, &b) in e.nodes.iter().zip(&e.bary) {
            let a = surface[i];
            for k in 0..3 {
                // f_i = -k w g b_i n on the organ
                let f = -probe_k * e.weight * g * b * e.normal[k];
                for j in 0..r {
                    bf[j] += basis[(3 * a + k) * r + j] * f;
                }
            }
        }
    }
    let (mut fr, mut kr) = (vec![0.0; r], vec![0.0; r * r]);
    rt.reduced_force(st.xi(), &mut fr, &mut kr).unwrap();
    let residual: f64 = fr.iter().zip(&bf).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt();
    let scale: f64 = bf.iter().map(|b| b * b).sum::<f64>().sqrt();
    // The rounds stop once the reaction is consistent within CONTACT_RTOL (1 %); the reduced
    // contact force vector then differs by a few times that (2.0 % measured), one round short of
    // it by 20-60 %.
    eprintln!(
        "one round: mismatch {short:.3}, force off by {df:.3}; rounds: mismatch {worst:.4}; reduced: mismatch {:.4}, \
         residual {:.4} of the contact force",
        out.contact_mismatch,
        residual / scale
    );
    assert!(
        residual <= 5.0 * contact::CONTACT_RTOL * scale,
        "reduced residual with the contact frozen at the end state {residual:.3e} against the contact force {scale:.3e}"
    );

    // Agreement with the full model (same law, rounds consistent on both sides).
    let mut u = vec![0.0; 3 * n];
    rt.displacement(&st, &mut u).unwrap();
    let field = rel(&u, &states[3]);
    let f = out.probe_force;
    let dforce = norm([f[0] - force[0], f[1] - force[1], f[2] - force[2]]) / norm(force);
    eprintln!("reduced vs full: field {field:.4}, force {dforce:.4}");
    assert!(
        field <= 0.02 && dforce <= 0.02,
        "reduced vs full: field {field:.4}, force {dforce:.4} (forces {f:?} / {force:?})"
    );
}
