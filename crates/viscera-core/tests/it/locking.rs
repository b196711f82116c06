//! Volumetric locking: a nearly incompressible cantilever under a small tip load, refined three
//! times. The average-nodal-pressure tetrahedron converges to beam theory; plain T4 locks.

use std::sync::Arc;

use viscera_core::material::{ReducedPolynomial, VolumetricLaw};
use viscera_core::mesh::TetMesh;
use viscera_core::{ElasticLimit, ElementKind, Load, Model, Solver, State, TimeFunction};

use crate::common::nodes_at;

const L: f64 = 0.1;
const H: f64 = 0.01;
const MU: f64 = 2000.0;
const P: f64 = 1.5e-6; // N: tip deflection ~ 1e-4 m = 0.1% of L, linear regime

fn tip_deflection(n: usize, element: ElementKind) -> f64 {
    let mesh = TetMesh::box_grid([10 * n, n, n], [L, H, H]).unwrap();
    let tip_faces: Vec<[usize; 3]> = mesh
        .boundary_faces()
        .into_iter()
        .filter(|f| f.iter().all(|&a| (mesh.points()[a][0] - L).abs() < 1e-12))
        .collect();
    let material = Arc::new(ReducedPolynomial::new(&[MU / 2.0], 1000.0 * MU, VolumetricLaw::SimoTaylor).unwrap());
    let model = Model::builder(mesh.clone(), material)
        .element(element)
        .fix(nodes_at(&mesh, 0, 0.0))
        .load(Load::Traction {
            faces: tip_faces,
            traction: [0.0, 0.0, P / (H * H)],
            time: TimeFunction::Constant,
        })
        .build()
        .unwrap();
    let mut state = State::new(&model);
    Solver::default()
        .solve_static(&model, &mut state, 1, ElasticLimit::Instantaneous)
        .unwrap();
    let tip = nodes_at(&mesh, 0, L);
    tip.iter().map(|&a| state.displacement()[3 * a + 2]).sum::<f64>() / tip.len() as f64
}

#[test]
fn locking_free_element_converges_while_plain_t4_locks() {
    // Timoshenko beam: P L^3 / (3 E I) + P L / (k G A), E = 2 mu (1 + nu), nu from kappa/mu.
    let kappa = 1000.0 * MU;
    let nu = (3.0 * kappa - 2.0 * MU) / (2.0 * (3.0 * kappa + MU));
    let e = 2.0 * MU * (1.0 + nu);
    let i = H.powi(4) / 12.0;
    let reference = P * L.powi(3) / (3.0 * e * i) + P * L / (5.0 / 6.0 * MU * H * H);
    let levels = [2, 4, 8];
    let anp: Vec<f64> = levels
        .iter()
        .map(|&n| tip_deflection(n, ElementKind::Tet4Anp))
        .collect();
    let t4: Vec<f64> = levels.iter().map(|&n| tip_deflection(n, ElementKind::Tet4)).collect();
    let r_anp: Vec<f64> = anp.iter().map(|d| d / reference).collect();
    let r_t4: Vec<f64> = t4.iter().map(|d| d / reference).collect();
    eprintln!("tip deflection / Timoshenko at n = {levels:?}: T4ANP {r_anp:.4?}, T4 {r_t4:.4?}");
    // Locking-free: the error shrinks with every refinement, the observed order is positive, and
    // the Richardson-extrapolated limit is beam theory (within 3%; the finest mesh within 10%).
    let err: Vec<f64> = r_anp.iter().map(|r| (r - 1.0).abs()).collect();
    assert!(err[1] < err[0] && err[2] < err[1], "T4ANP does not converge: {r_anp:?}");
    let ratio = (r_anp[1] - r_anp[0]) / (r_anp[2] - r_anp[1]);
    assert!(ratio > 1.5, "T4ANP convergence order too low: ratio {ratio}");
    let limit = r_anp[2] + (r_anp[2] - r_anp[1]) / (ratio - 1.0);
    assert!(
        (limit - 1.0).abs() < 0.03,
        "T4ANP extrapolates to {limit}, not beam theory"
    );
    assert!(err[2] < 0.10, "T4ANP finest mesh off beam theory: {r_anp:?}");
    // Plain T4 locks: under 15% of the beam-theory deflection even on the finest mesh.
    assert!(r_t4.iter().all(|&r| r < 0.15), "T4 did not lock: {r_t4:?}");
}
