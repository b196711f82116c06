//! Bad inputs get a clear error, never an abort, a hang or a silently wrong result.

use std::sync::Arc;

use viscera_core::material::ReducedPolynomial;
use viscera_core::mesh::{TetMesh, MAX_TETS};
use viscera_core::{Dirichlet, ElasticLimit, Error, Load, Model, Prony, Solver, State, TimeFunction};

fn unit_box() -> TetMesh {
    TetMesh::box_grid([2, 2, 2], [0.02, 0.02, 0.02]).unwrap()
}

fn mesh_message(r: viscera_core::Result<TetMesh>) -> String {
    match r {
        Err(Error::Mesh(m)) => m,
        other => panic!("expected a mesh error, got {other:?}"),
    }
}

fn model(mesh: TetMesh) -> viscera_core::ModelBuilder {
    Model::builder(mesh, Arc::new(ReducedPolynomial::liver()))
}

#[test]
fn box_grid_beyond_the_size_limit_is_refused_before_allocating() {
    // 2000^3 cells (48e9 tetrahedra, once a 192 GB abort), 2^21 (overflowed the capacity) and
    // 1e5^3 (overflows usize when multiplied).
    for n in [2000usize, 1 << 21, 100_000] {
        let msg = mesh_message(TetMesh::box_grid([n; 3], [1.0; 3]));
        assert!(msg.contains(&format!("{n}, {n}, {n}")), "{msg}");
        assert!(msg.contains(&MAX_TETS.to_string()), "{msg}");
        assert!(msg.contains("GB") || msg.contains("beyond any memory"), "{msg}");
    }
    let msg = mesh_message(TetMesh::box_grid([usize::MAX, 2, 2], [1.0; 3]));
    assert!(msg.contains("more than 2^64"), "{msg}");
}

#[test]
fn a_duplicated_tetrahedron_is_refused() {
    let m = unit_box();
    let mut tets = m.tets().to_vec();
    let mut copy = tets[5];
    copy.swap(0, 1);
    copy.swap(2, 3); // same node set, other order (still positively oriented)
    tets.push(copy);
    let msg = mesh_message(TetMesh::new(m.points().to_vec(), tets));
    assert!(msg.contains("tetrahedra 5 and 48"), "{msg}");
}

#[test]
fn a_mesh_listed_twice_is_refused() {
    let m = unit_box();
    let n = m.n_nodes();
    // Same tetrahedra twice on the same nodes ...
    let twice: Vec<[usize; 4]> = m.tets().iter().chain(m.tets()).copied().collect();
    mesh_message(TetMesh::new(m.points().to_vec(), twice));
    // ... and nodes and tetrahedra both listed twice (two overlapping copies).
    let points: Vec<[f64; 3]> = m.points().iter().chain(m.points()).copied().collect();
    let tets: Vec<[usize; 4]> = m
        .tets()
        .iter()
        .copied()
        .chain(m.tets().iter().map(|t| t.map(|a| a + n)))
        .collect();
    let msg = mesh_message(TetMesh::new(points, tets));
    assert!(
        msg.contains("coincide") && msg.contains(&format!("nodes 0 and {n}")),
        "{msg}"
    );
}

#[test]
fn coordinates_out_of_range_for_metres_are_refused_with_a_units_hint() {
    let m = unit_box();
    for (scale, hint) in [(1e200, "millimetres"), (1e-120, "units"), (1e5, "millimetres")] {
        let points = m.points().iter().map(|p| p.map(|c| c * scale)).collect();
        let msg = mesh_message(TetMesh::new(points, m.tets().to_vec()));
        assert!(msg.contains(hint), "scale {scale}: {msg}");
    }
    // A liver-sized mesh in metres stays fine.
    let points: Vec<[f64; 3]> = m.points().iter().map(|p| p.map(|c| c * 10.0)).collect();
    let scaled = TetMesh::new(points, m.tets().to_vec()).unwrap();
    assert!((scaled.volume() - 0.2f64.powi(3)).abs() < 1e-12);
}

#[test]
fn a_nodal_force_naming_a_node_twice_is_refused() {
    let err = Load::nodal_force(vec![9, 3, 9], [0.0, 0.0, 1.0], TimeFunction::Constant).unwrap_err();
    assert!(
        matches!(&err, Error::BoundaryCondition(m) if m.contains("node 9 more than once")),
        "{err}"
    );
    // The raw variant is refused when the model is built.
    let load = Load::NodalForce {
        nodes: vec![9, 9],
        force: [0.0, 0.0, 1.0],
        time: TimeFunction::Constant,
    };
    let err = model(unit_box()).fix(vec![0, 1, 2, 3]).load(load).build().unwrap_err();
    assert!(
        matches!(&err, Error::BoundaryCondition(m) if m.contains("load 0")),
        "{err}"
    );
}

#[test]
fn conflicting_displacement_constraints_on_one_dof_are_refused() {
    let pull = |v: f64| Dirichlet {
        nodes: vec![4, 5],
        dofs: [false, false, true],
        value: [0.0, 0.0, v],
        time: TimeFunction::Constant,
    };
    let err = model(unit_box())
        .fix(vec![0, 1, 2, 3])
        .dirichlet(pull(1e-3))
        .dirichlet(pull(2e-3))
        .build()
        .unwrap_err();
    assert!(
        matches!(&err, Error::BoundaryCondition(m) if m.contains("constraints 1 and 2") && m.contains("node 4")),
        "{err}"
    );
    // A support and a prescribed displacement on the same node conflict too ...
    assert!(model(unit_box())
        .fix(vec![0, 1, 2, 4])
        .dirichlet(pull(1e-3))
        .build()
        .is_err());
    // ... while identical duplicates (and two supports) are merged.
    model(unit_box())
        .fix(vec![0, 1, 2, 3])
        .fix(vec![3, 6])
        .dirichlet(pull(1e-3))
        .dirichlet(pull(1e-3))
        .build()
        .unwrap();
}

fn cantilever() -> (Model, State) {
    let m = model(unit_box())
        .viscoelastic(Prony::liver())
        .fix(vec![0, 3, 6, 9, 12, 15, 18, 21, 24])
        .load(Load::nodal_force(vec![2, 8], [0.0, 0.0, 1e-3], TimeFunction::Constant).unwrap())
        .build()
        .unwrap();
    let s = State::new(&m);
    (m, s)
}

#[test]
fn a_non_finite_displacement_is_refused() {
    let (m, mut s) = cantilever();
    let mut u = vec![0.0; m.n_dofs()];
    u[7] = f64::NAN;
    let err = s.set_displacement(&u).unwrap_err();
    assert!(matches!(&err, Error::Parameter(msg) if msg.contains("node 2")), "{err}");
    assert!(s.displacement().iter().all(|x| *x == 0.0));
}

/// FNV-1a 64, as the state format's checksum.
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

#[test]
fn saved_states_carry_a_checksum_and_are_checked_on_load() {
    let (m, mut s) = cantilever();
    Solver::default()
        .run_quasi_static(&m, &mut s, 0.5, 0.25, 2, |_, _| true)
        .unwrap();
    let bytes = s.to_bytes(&m);
    assert_eq!(State::from_bytes(&m, &bytes).unwrap(), s);
    // Every single-byte flip past the magic is refused.
    for k in (8..bytes.len()).step_by(37) {
        let mut bad = bytes.clone();
        bad[k] ^= 0x10;
        assert!(
            matches!(State::from_bytes(&m, &bad), Err(Error::StateMismatch(_))),
            "byte {k}"
        );
    }
    // A format-1 file (no checksum) gets a clear message.
    let mut old = bytes[..bytes.len() - 8].to_vec();
    old[8..12].copy_from_slice(&1u32.to_le_bytes());
    let err = State::from_bytes(&m, &old).unwrap_err().to_string();
    assert!(err.contains("version 1") && err.contains("checksum"), "{err}");
    // A NaN written in with a valid checksum (an edited file) is refused too: displacement,
    // time and the viscous history.
    let values = 52 + 8 * 2;
    for at in [52, values + 8 * 5, bytes.len() - 16] {
        let mut edited = bytes[..bytes.len() - 8].to_vec();
        edited[at..at + 8].copy_from_slice(&f64::NAN.to_le_bytes());
        let sum = fnv1a(&edited);
        edited.extend_from_slice(&sum.to_le_bytes());
        let err = State::from_bytes(&m, &edited).unwrap_err().to_string();
        assert!(err.contains("time is NaN") || err.contains("non-finite"), "{err}");
    }
}

#[test]
fn relaxation_and_time_functions_refuse_times_they_are_not_defined_at() {
    let g = Prony::liver();
    assert!((g.relaxation(0.0).unwrap() - 1.0).abs() < 1e-12);
    for t in [-1.0, f64::NAN, f64::INFINITY] {
        assert!(matches!(g.relaxation(t), Err(Error::Parameter(_))), "t = {t}");
    }
    let ramp = TimeFunction::Ramp { t0: 0.0, t1: 2.0 };
    assert_eq!(ramp.value(1.0).unwrap(), 0.5);
    assert!(matches!(ramp.value(f64::NAN), Err(Error::Parameter(_))));
    assert!(TimeFunction::Step { t0: f64::NAN }.validate().is_err());
}

#[test]
fn time_and_load_step_counts_beyond_the_limits_are_refused_at_once() {
    let (m, mut s) = cantilever();
    let mut solver = Solver::default();
    let err = solver
        .run_quasi_static(&m, &mut s, 1.0, 1e-300, 4, |_, _| true)
        .unwrap_err()
        .to_string();
    assert!(err.contains("dt = 1e-300") && err.contains("t_end = 1"), "{err}");
    let err = solver.run_dynamic(&m, &mut s, 1.0, 1e-9, Default::default(), |_, _| true);
    assert!(matches!(err, Err(Error::Parameter(_))));
    // dt below the resolution of t (t + dt == t) would never advance either.
    let err = solver.step_quasi_static(&m, &mut s, 1e-30, &Default::default());
    assert!(err.is_ok(), "at t = 0 a tiny step is still a step");
    for n in [0, viscera_core::MAX_LOAD_STEPS + 1] {
        let err = solver
            .solve_static(&m, &mut s, n, ElasticLimit::Instantaneous)
            .unwrap_err();
        assert!(err.to_string().contains("n_steps"), "{err}");
    }
    assert!(s.time().is_finite());
}

#[test]
fn a_static_solve_stops_between_increments_when_the_observer_says_so() {
    let (m, mut s) = cantilever();
    let mut calls = 0;
    let infos = Solver::default()
        .solve_static_observed(&m, &mut s, 8, ElasticLimit::Instantaneous, |_, _| {
            calls += 1;
            calls < 3
        })
        .unwrap();
    assert_eq!((calls, infos.len()), (3, 3));
    // The state holds 3/8 of the load: its tip displacement is 3/8 of the full solve's to within
    // the geometric nonlinearity of a 1 mN load on a 2 cm block.
    let mut full = State::new(&m);
    Solver::default()
        .solve_static(&m, &mut full, 8, ElasticLimit::Instantaneous)
        .unwrap();
    let (part, whole) = (s.displacement()[3 * 2 + 2], full.displacement()[3 * 2 + 2]);
    assert!(
        whole > 0.0 && (part / whole - 3.0 / 8.0).abs() < 1e-3,
        "{part} vs {whole}"
    );
}
