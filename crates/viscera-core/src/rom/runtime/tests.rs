//! Unit tests of the reduced runtime on one-mode models with closed-form answers.

use super::*;

/// A wide triangle around the origin (z = 0, outward +z) moving rigidly along z (one mode,
/// K_r = [k]), no creep unless given: a probe above the origin touches its interior.
fn one_node(k: f64, creep: &[(f64, f64)]) -> ReducedRuntime {
    ReducedRuntime::new(ReducedModelData {
        basis: vec![0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0],
        n_modes: 1,
        stiffness: vec![k],
        points: vec![[-0.05, -0.05, 0.0], [0.05, -0.05, 0.0], [0.0, 0.05, 0.0]],
        surface_nodes: vec![0, 1, 2],
        surface_triangles: vec![[0, 1, 2]],
        creep_terms: (0..3).flat_map(|_| creep.iter().flat_map(|&(a, t)| [a, t])).collect(),
        n_creep_terms: creep.len(),
        fixed: vec![],
    })
    .unwrap()
}

/// Probe from above, centre at height R - delta0 (geometric indentation delta0).
fn probe_above(delta0: f64, k_pen: f64) -> Probe {
    let radius = 0.005;
    Probe {
        position: [0.0, 0.0, radius - delta0],
        radius,
        stiffness: k_pen,
        tail: None,
    }
}

#[test]
fn contact_force_is_the_penalty_spring_in_series_with_the_organ() {
    let (k, k_pen, delta0) = (200.0, 5000.0, 2e-3);
    let rt = one_node(k, &[]);
    let mut st = rt.new_state();
    let out = rt.step(&mut st, Some(&probe_above(delta0, k_pen)), 1e-3).unwrap();
    let series = k * k_pen / (k + k_pen) * delta0;
    assert!(out.converged);
    assert_eq!(out.contacts, 1);
    assert!(
        (out.probe_force[2] - series).abs() < 1e-9 * series,
        "{:?} vs {series}",
        out.probe_force
    );
    assert!(out.probe_force[0].abs() < 1e-15 && out.probe_force[1].abs() < 1e-15);
    // The node moves down by the organ spring's share of the indentation.
    assert!((st.xi()[0] + series / k).abs() < 1e-12);
}

#[test]
fn force_opposes_the_push_and_grows_with_depth() {
    let rt = one_node(100.0, &[]);
    let k_pen = rt.default_contact_stiffness();
    let mut last = 0.0;
    for depth in [0.5e-3, 1e-3, 2e-3, 4e-3] {
        let mut st = rt.new_state();
        let f = rt
            .step(&mut st, Some(&probe_above(depth, k_pen)), 1e-3)
            .unwrap()
            .probe_force[2];
        assert!(f > last, "depth {depth}: force {f} after {last}");
        last = f;
    }
    // Far away: nothing.
    let mut st = rt.new_state();
    let out = rt.step(&mut st, Some(&probe_above(-1e-3, k_pen)), 1e-3).unwrap();
    assert_eq!((out.contacts, out.probe_force), (0, [0.0; 3]));
}

#[test]
fn default_stiffness_is_fifty_times_the_point_stiffness() {
    let rt = one_node(123.0, &[]);
    assert!((rt.default_contact_stiffness() - 50.0 * 123.0).abs() < 1e-9);
}

#[test]
fn held_force_creeps_by_the_given_creep_ratio_exactly() {
    let terms = [(0.6, 0.4), (0.3, 5.0)];
    let rt = one_node(50.0, &terms);
    let mut st = rt.new_state();
    let force = [0.0, 0.0, -0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let elastic = -0.5 / 50.0;
    let dt = 0.01;
    for n in 1..=800 {
        rt.step_loaded(&mut st, None, Some(&force), dt).unwrap();
        let t = n as f64 * dt;
        let ratio: f64 = 1.0 + terms.iter().map(|&(a, th)| a * (1.0 - (-t / th).exp())).sum::<f64>();
        let got = st.xi()[0] / elastic;
        assert!((got - ratio).abs() < 1e-12 * ratio, "t = {t}: ratio {got} vs {ratio}");
    }
}

#[test]
fn held_probe_displacement_relaxes_the_force() {
    let rt = one_node(100.0, &[(0.8, 0.2)]);
    let probe = probe_above(2e-3, rt.default_contact_stiffness());
    let mut st = rt.new_state();
    let first = rt.step(&mut st, Some(&probe), 1e-3).unwrap().probe_force[2];
    let mut last = first;
    for _ in 0..2000 {
        let f = rt.step(&mut st, Some(&probe), 1e-3).unwrap().probe_force[2];
        assert!(f <= last + 1e-12 * first);
        last = f;
    }
    // Long-term: the organ spring softens to k / (1 + a): series force drops accordingly.
    let k_pen = probe.stiffness;
    let k_long = 100.0 / 1.8;
    let expected = k_long * k_pen / (k_long + k_pen) * 2e-3;
    assert!(last < 0.99 * first);
    assert!((last - expected).abs() < 1e-3 * expected, "{last} vs {expected}");
}

#[test]
fn released_probe_lets_the_organ_recover() {
    let rt = one_node(100.0, &[(0.5, 0.1)]);
    let probe = probe_above(2e-3, rt.default_contact_stiffness());
    let mut st = rt.new_state();
    for _ in 0..500 {
        rt.step(&mut st, Some(&probe), 1e-3).unwrap();
    }
    let held = st.xi()[0];
    for _ in 0..3000 {
        rt.step(&mut st, None, 1e-3).unwrap();
    }
    assert!(held < 0.0 && st.xi()[0].abs() < 1e-6 * held.abs());
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let base = ReducedModelData {
        basis: vec![0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0],
        n_modes: 1,
        stiffness: vec![1.0],
        points: vec![[0.0; 3], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0]],
        surface_nodes: vec![0, 1, 2],
        surface_triangles: vec![[0, 1, 2]],
        creep_terms: vec![],
        ..Default::default()
    };
    let cases: Vec<(ReducedModelData, &str)> = vec![
        (
            ReducedModelData {
                basis: vec![0.0; 2],
                ..base.clone()
            },
            "basis has 2 entries",
        ),
        (
            ReducedModelData {
                stiffness: vec![-1.0],
                ..base.clone()
            },
            "not positive definite",
        ),
        (
            ReducedModelData {
                stiffness: vec![f64::NAN],
                ..base.clone()
            },
            "NaN",
        ),
        (
            ReducedModelData {
                surface_nodes: vec![3],
                ..base.clone()
            },
            "out of range",
        ),
        (
            ReducedModelData {
                surface_nodes: vec![0, 0, 1],
                ..base.clone()
            },
            "listed twice",
        ),
        (
            ReducedModelData {
                fixed: vec![0],
                ..base.clone()
            },
            "not zero",
        ),
        (
            ReducedModelData {
                creep_terms: vec![-0.1, 1.0, 0.1, 1.0, 0.1, 1.0],
                n_creep_terms: 1,
                ..base.clone()
            },
            "amplitude",
        ),
        (
            ReducedModelData {
                creep_terms: vec![0.1, 0.0, 0.1, 1.0, 0.1, 1.0],
                n_creep_terms: 1,
                ..base.clone()
            },
            "time constant",
        ),
        (
            ReducedModelData {
                creep_terms: vec![0.1],
                n_creep_terms: 1,
                ..base.clone()
            },
            "s x K x 2",
        ),
        (
            ReducedModelData {
                surface_triangles: vec![[0, 0, 0]],
                ..base.clone()
            },
            "repeats",
        ),
        (
            ReducedModelData {
                surface_triangles: vec![],
                ..base.clone()
            },
            "surface_triangles is empty",
        ),
        (
            ReducedModelData {
                points: vec![[f64::INFINITY, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0]],
                ..base.clone()
            },
            "not finite",
        ),
    ];
    for (data, needle) in cases {
        let e = ReducedRuntime::new(data).unwrap_err().to_string();
        assert!(e.contains(needle), "{e:?} should mention {needle:?}");
    }
    let rt = ReducedRuntime::new(base).unwrap();
    let mut st = rt.new_state();
    assert!(rt.step(&mut st, None, 0.0).is_err());
    let bad = Probe {
        position: [f64::NAN, 0.0, 0.0],
        radius: 0.01,
        stiffness: 1.0,
        tail: None,
    };
    assert!(rt.step(&mut st, Some(&bad), 1e-3).is_err());
    // The fuzz cases: a 1 m or 1e9 m radius, a probe kilometres away.
    for radius in [1.0, 1e9] {
        let e = rt
            .step(
                &mut st,
                Some(&Probe {
                    radius,
                    ..probe_above(1e-3, 1.0)
                }),
                1e-3,
            )
            .unwrap_err();
        assert!(e.to_string().contains("radius"), "{e}");
    }
    let far = Probe {
        position: [0.0, 0.0, 1e3],
        ..probe_above(1e-3, 1.0)
    };
    assert!(rt
        .step(&mut st, Some(&far), 1e-3)
        .unwrap_err()
        .to_string()
        .contains("outside"));
    let other = one_node(1.0, &[]);
    assert!(matches!(other.step(&mut st, None, 1e-3), Err(Error::StateMismatch(_))));
}
