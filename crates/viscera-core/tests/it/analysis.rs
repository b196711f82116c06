//! Static analyses against closed-form solutions, and the solver's error paths.

use std::sync::Arc;

use nalgebra::Matrix3;
use viscera_core::material::{Hyperelastic, ReducedPolynomial, VolumetricLaw};
use viscera_core::mesh::TetMesh;
use viscera_core::{
    Dirichlet, ElasticLimit, ElementKind, Error, Load, Model, NewtonParams, Solver, State, TimeFunction,
};

use crate::common::{distorted_box, nodes_at};

const LIVER: [f64; 5] = viscera_core::material::LIVER_COEFFICIENTS;

/// Incompressible uniaxial Cauchy stress of W = sum C_i0 (I1 - 3)^i:
/// sigma = 2 (l^2 - 1/l) sum_i i C_i0 (I1 - 3)^(i-1), I1 = l^2 + 2/l.
fn incompressible_uniaxial(l: f64) -> f64 {
    let i1 = l * l + 2.0 / l;
    2.0 * (l * l - 1.0 / l)
        * LIVER
            .iter()
            .enumerate()
            .map(|(k, c)| (k + 1) as f64 * c * (i1 - 3.0).powi(k as i32))
            .sum::<f64>()
}

/// Exact homogeneous uniaxial Cauchy stress of a compressible law: F = diag(l, t, t) with the
/// lateral stretch t found by bisection so that sigma_22 = 0.
fn compressible_uniaxial(m: &dyn Hyperelastic, l: f64) -> f64 {
    let sigma = |t: f64| {
        let f = Matrix3::from_diagonal(&nalgebra::Vector3::new(l, t, t));
        let s = m.total(&(f.transpose() * f)).stress;
        f * s * f.transpose() / f.determinant()
    };
    let (mut lo, mut hi) = (0.3 / l.sqrt(), 3.0 / l.sqrt());
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if sigma(mid)[(1, 1)] > 0.0 {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    sigma(0.5 * (lo + hi))[(0, 0)]
}

/// Uniaxial stretch of a distorted unit cube with symmetry planes x = 0, y = 0, z = 0 and the
/// face x = 1 displaced; returns the Cauchy sigma_xx of every element.
fn uniaxial_fe(material: Arc<dyn Hyperelastic>, element: ElementKind, l: f64) -> Vec<f64> {
    let mesh = distorted_box([3, 3, 3], [1.0, 1.0, 1.0], 0.25, 21);
    let sym = |axis: usize| {
        let mut dofs = [false; 3];
        dofs[axis] = true;
        Dirichlet {
            nodes: nodes_at(&mesh, axis, 0.0),
            dofs,
            value: [0.0; 3],
            time: TimeFunction::Constant,
        }
    };
    let pulled = Dirichlet {
        nodes: nodes_at(&mesh, 0, 1.0),
        dofs: [true, false, false],
        value: [l - 1.0, 0.0, 0.0],
        time: TimeFunction::Constant,
    };
    let model = Model::builder(mesh.clone(), material)
        .element(element)
        .dirichlet(sym(0))
        .dirichlet(sym(1))
        .dirichlet(sym(2))
        .dirichlet(pulled)
        .build()
        .unwrap();
    let mut state = State::new(&model);
    let mut solver = Solver::new(NewtonParams {
        rtol: 1e-12,
        ..Default::default()
    });
    solver
        .solve_static(&model, &mut state, 8, ElasticLimit::Instantaneous)
        .unwrap();
    model.fields(&state).unwrap().cauchy.iter().map(|s| s[0]).collect()
}

#[test]
fn liver_uniaxial_stretch_matches_the_incompressible_closed_form() {
    // Nearly incompressible (kappa = 1e4 mu) liver law, locking-free element, irregular mesh:
    // within 0.5% of the incompressible formula (-1.8058, 1.5917, 23.785 kPa).
    let mu = 2.0 * LIVER[0];
    let material = Arc::new(ReducedPolynomial::new(&LIVER, 1e4 * mu, VolumetricLaw::SimoTaylor).unwrap());
    for (l, expected) in [(0.8, -1805.8), (1.2, 1591.7), (1.5, 23785.0)] {
        assert!((incompressible_uniaxial(l) - expected).abs() < 1e-4 * expected.abs());
        let s = uniaxial_fe(material.clone(), ElementKind::Tet4Anp, l);
        for (e, v) in s.iter().enumerate() {
            let err = (v / expected - 1.0).abs();
            assert!(
                err < 5e-3,
                "l = {l}: element {e} sigma_xx = {v:.2} Pa vs {expected} Pa ({:.3}%)",
                100.0 * err
            );
        }
    }
}

#[test]
fn uniaxial_stretch_matches_the_exact_compressible_solution_for_both_elements() {
    // At the default kappa = 1000 mu the FE solution of the homogeneous problem is exact
    // (to solver tolerance) for both elements.
    let material: Arc<dyn Hyperelastic> = Arc::new(ReducedPolynomial::liver());
    for element in [ElementKind::Tet4, ElementKind::Tet4Anp] {
        for l in [0.8, 1.2, 1.5] {
            let exact = compressible_uniaxial(material.as_ref(), l);
            for v in uniaxial_fe(material.clone(), element, l) {
                assert!(
                    (v / exact - 1.0).abs() < 1e-7,
                    "{element:?} l = {l}: {v} vs exact {exact}"
                );
            }
        }
    }
}

#[test]
fn reactions_balance_the_applied_load_and_energy_is_work() {
    // Linear regime: a small traction on x = 1, symmetry planes elsewhere. The reactions equal
    // the resultant, and the stored energy is half the external work (to O(load^2)).
    let mesh = distorted_box([3, 3, 3], [1.0, 1.0, 1.0], 0.2, 4);
    let faces: Vec<[usize; 3]> = mesh
        .boundary_faces()
        .into_iter()
        .filter(|f| f.iter().all(|&a| (mesh.points()[a][0] - 1.0).abs() < 1e-12))
        .collect();
    let sym = |axis: usize| {
        let mut dofs = [false; 3];
        dofs[axis] = true;
        Dirichlet {
            nodes: nodes_at(&mesh, axis, 0.0),
            dofs,
            value: [0.0; 3],
            time: TimeFunction::Constant,
        }
    };
    let t = 1.0; // Pa, tiny against mu ~ 1.8 kPa
    let model = Model::builder(mesh.clone(), Arc::new(ReducedPolynomial::liver()))
        .dirichlet(sym(0))
        .dirichlet(sym(1))
        .dirichlet(sym(2))
        .load(Load::Traction {
            faces,
            traction: [t, 0.0, 0.0],
            time: TimeFunction::Constant,
        })
        .build()
        .unwrap();
    let mut state = State::new(&model);
    Solver::default()
        .solve_static(&model, &mut state, 1, ElasticLimit::Instantaneous)
        .unwrap();
    let fields = model.fields(&state).unwrap();
    let rx: f64 = nodes_at(&mesh, 0, 0.0).iter().map(|&a| fields.reactions[3 * a]).sum();
    assert!((rx + t * 1.0).abs() < 1e-8, "reaction {rx} N vs applied {t} N");
    let u_mean: f64 = {
        let nodes = nodes_at(&mesh, 0, 1.0);
        nodes.iter().map(|&a| state.displacement()[3 * a]).sum::<f64>() / nodes.len() as f64
    };
    let external_work = t * 1.0 * u_mean;
    assert!(
        (fields.strain_energy / (0.5 * external_work) - 1.0).abs() < 2e-3,
        "energy {} vs work/2 {}",
        fields.strain_energy,
        0.5 * external_work
    );
    // E = 3 mu (nearly incompressible): uniaxial strain t / E.
    let e_mod = 9.0 * 1000.0 * 1767.6 * 1767.6 / (3.0 * 1000.0 * 1767.6 + 1767.6);
    assert!(
        (u_mean / (t / e_mod) - 1.0).abs() < 2e-3,
        "u = {u_mean} vs t/E = {}",
        t / e_mod
    );
}

#[test]
fn unconstrained_models_are_refused_as_singular() {
    let mesh = TetMesh::box_grid([2, 1, 1], [2.0, 1.0, 1.0]).unwrap();
    let m = Arc::new(ReducedPolynomial::liver());
    let err = Model::builder(mesh.clone(), m.clone())
        .fix(vec![0])
        .build()
        .unwrap_err();
    assert!(matches!(err, Error::Singular(_)), "{err:?}");
    assert!(err.to_string().contains("rigid-body"));
    // Two fixed nodes leave the rotation about their axis free: the solve must say singular.
    let model = Model::builder(mesh, m)
        .fix(vec![0, 1])
        .load(Load::NodalForce {
            nodes: vec![11],
            force: [0.0, 0.0, 1e-3],
            time: TimeFunction::Constant,
        })
        .build()
        .unwrap();
    let mut state = State::new(&model);
    let err = Solver::default()
        .solve_static(&model, &mut state, 1, ElasticLimit::Instantaneous)
        .unwrap_err();
    assert!(matches!(err, Error::Singular(_)), "{err:?}");
}

#[test]
fn an_impossible_load_fails_with_a_clear_error_after_cutbacks() {
    // A point force of 1e6 N on a 1 m cube of soft neo-Hookean tissue (mu = 1 kPa) inverts
    // elements however small the increment; Newton must give up after its cut-backs.
    let mesh = TetMesh::box_grid([2, 2, 2], [1.0, 1.0, 1.0]).unwrap();
    let bottom = nodes_at(&mesh, 2, 0.0);
    let top_centre = (0..mesh.n_nodes())
        .find(|&a| mesh.points()[a] == [0.5, 0.5, 1.0])
        .unwrap();
    let soft = Arc::new(ReducedPolynomial::new(&[500.0], 5e5, VolumetricLaw::SimoTaylor).unwrap());
    let model = Model::builder(mesh, soft)
        .fix(bottom)
        .load(Load::NodalForce {
            nodes: vec![top_centre],
            force: [0.0, 0.0, -1e6],
            time: TimeFunction::Constant,
        })
        .build()
        .unwrap();
    let mut state = State::new(&model);
    let mut solver = Solver::new(NewtonParams {
        max_cutbacks: 4,
        ..Default::default()
    });
    let err = solver
        .solve_static(&model, &mut state, 1, ElasticLimit::Instantaneous)
        .unwrap_err();
    match &err {
        Error::NotConverged { cutbacks, .. } => assert_eq!(*cutbacks, 4),
        other => panic!("expected NotConverged, got {other:?}"),
    }
    assert!(err.to_string().contains("cut-back"));
    // The state keeps the last converged (here: undeformed) displacements, never NaN.
    assert!(state.displacement().iter().all(|u| u.is_finite()));
}
