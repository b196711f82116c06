//! Hyperelastic laws: stress and tangent against finite differences of the energy, symmetry,
//! small-strain limit, the liver law's uniaxial response, and parameter validation.

use nalgebra::{Matrix3, Matrix6, Vector6};
use viscera_core::error::Error;
use viscera_core::material::invariants::{sym_product, volumetric_stress_tangent, VOIGT};
use viscera_core::material::{
    CompressibleNeoHookean, ElasticResponse, Hyperelastic, MooneyRivlin, ReducedPolynomial, VolumetricLaw,
};

type M3 = Matrix3<f64>;
type M6 = Matrix6<f64>;

const LIVER: [f64; 5] = viscera_core::material::LIVER_COEFFICIENTS;

/// Every law under test, each volumetric law at least once, with a label for failure messages.
fn materials() -> Vec<(String, Box<dyn Hyperelastic>)> {
    let mut m: Vec<(String, Box<dyn Hyperelastic>)> = vec![("liver".into(), Box::new(ReducedPolynomial::liver()))];
    for law in [
        VolumetricLaw::Quadratic,
        VolumetricLaw::LogSquared,
        VolumetricLaw::SimoTaylor,
    ] {
        m.push((
            format!("liver coefficients, {law:?}"),
            Box::new(ReducedPolynomial::new(&LIVER, 2.0e5, law).unwrap()),
        ));
    }
    // Yeoh with a (stable) negative C20, as rubber fits often have.
    m.push((
        "yeoh".into(),
        Box::new(ReducedPolynomial::new(&[500.0, -5.0, 1.0], 5.0e4, VolumetricLaw::Quadratic).unwrap()),
    ));
    m.push((
        "six-term".into(),
        Box::new(
            ReducedPolynomial::new(&[1000.0, 200.0, 30.0, 4.0, 0.5, 0.06], 1.0e5, VolumetricLaw::LogSquared).unwrap(),
        ),
    ));
    m.push((
        "neo-Hookean (N = 1)".into(),
        Box::new(ReducedPolynomial::new(&[300.0], 3.0e4, VolumetricLaw::SimoTaylor).unwrap()),
    ));
    m.push((
        "mooney-rivlin".into(),
        Box::new(MooneyRivlin::new(400.0, 150.0, 1.0e5, VolumetricLaw::SimoTaylor).unwrap()),
    ));
    m.push((
        "mooney-rivlin, C01 only".into(),
        Box::new(MooneyRivlin::new(0.0, 150.0, 3.0e3, VolumetricLaw::Quadratic).unwrap()),
    ));
    m.push((
        "compressible neo-Hookean".into(),
        Box::new(CompressibleNeoHookean::new(1500.0, 6000.0).unwrap()),
    ));
    m.push((
        "compressible neo-Hookean, nu < 0".into(),
        Box::new(CompressibleNeoHookean::from_young_poisson(4000.0, -0.3).unwrap()),
    ));
    m
}

/// Strongly deformed, non-symmetric deformation gradients: one compressive (J ~ 0.85), one
/// dilatational (J ~ 1.18), principal stretches up to ~1.6.
fn deformed() -> Vec<M3> {
    let fs = [
        M3::new(1.45, 0.22, -0.10, 0.15, 0.80, 0.18, -0.12, 0.08, 0.78),
        M3::new(0.95, -0.25, 0.30, 0.20, 1.45, -0.15, 0.05, 0.30, 0.80),
    ];
    fs.iter()
        .map(|f| {
            let c = f.transpose() * f;
            let j = f.determinant();
            let max_stretch = c.symmetric_eigenvalues().max().sqrt();
            assert!((0.8..=1.3).contains(&j), "test F has J = {j}");
            assert!(
                (1.3..=1.65).contains(&max_stretch),
                "test F has max stretch {max_stretch}"
            );
            c
        })
        .collect()
}

/// Symmetric direction of Voigt slot `a`: dC = 2 dE with dE the unit engineering strain of slot a
/// (normal: dE_KK = 1; shear: gamma_KL = 2 dE_KL = 1), i.e. Delta = e_K e_L^T + e_L e_K^T.
fn direction(a: usize) -> M3 {
    let (k, l) = VOIGT[a];
    let mut d = M3::zeros();
    d[(k, l)] += 1.0;
    d[(l, k)] += 1.0;
    d
}

fn rel(err: f64, scale: f64) -> f64 {
    err / scale.max(f64::MIN_POSITIVE)
}

/// S_IJ = 2 dW/dC_IJ by central differences along C +- h Delta: dW = S : dC / 2 = h S_IJ.
fn fd_stress(w: impl Fn(&M3) -> f64, c: &M3) -> M3 {
    let h = 1e-5;
    let mut s = M3::zeros();
    for (a, &(i, j)) in VOIGT.iter().enumerate() {
        let d = direction(a) * h;
        let v = (w(&(c + d)) - w(&(c - d))) / (2.0 * h);
        s[(i, j)] = v;
        s[(j, i)] = v;
    }
    s
}

/// D[(a, b)] = dS_a / d(gamma_b) by central differences of S along the engineering strain of b.
fn fd_tangent(s: impl Fn(&M3) -> M3, c: &M3) -> M6 {
    let h = 1e-5;
    let mut d = M6::zeros();
    for b in 0..6 {
        let dc = direction(b) * h;
        let col = (s(&(c + dc)) - s(&(c - dc))) / (2.0 * h);
        for (a, &(i, j)) in VOIGT.iter().enumerate() {
            d[(a, b)] = col[(i, j)];
        }
    }
    d
}

/// Check one evaluation path (element part or total) of one material at one C.
fn check_derivatives(label: &str, eval: impl Fn(&M3) -> ElasticResponse, c: &M3) {
    let r = eval(c);
    let s_fd = fd_stress(|x| eval(x).energy, c);
    let e = rel((s_fd - r.stress).norm(), r.stress.norm());
    assert!(
        e < 1e-6,
        "{label}: S vs 2 dW/dC relative error {e:.2e}\nS = {}\nfd = {s_fd}",
        r.stress
    );

    let d_fd = fd_tangent(|x| eval(x).stress, c);
    let e = rel((d_fd - r.tangent).norm(), r.tangent.norm());
    assert!(
        e < 1e-6,
        "{label}: D vs dS/dE relative error {e:.2e}\nD = {}\nfd = {d_fd}",
        r.tangent
    );

    // Major symmetry D_IJKL = D_KLIJ; minor symmetry in IJ shows as a symmetric S (in KL it is
    // the Voigt storage itself, checked against the index formula in invariants' unit tests).
    let e = rel((r.tangent - r.tangent.transpose()).norm(), r.tangent.norm());
    assert!(e < 1e-12, "{label}: D not major-symmetric ({e:.2e})");
    let e = rel((r.stress - r.stress.transpose()).norm(), r.stress.norm());
    assert!(e < 1e-14, "{label}: S not symmetric ({e:.2e})");
}

#[test]
fn stress_and_tangent_match_finite_differences() {
    for (name, m) in materials() {
        for (k, c) in deformed().iter().enumerate() {
            // Total response (what the trait's `total` gives) and each part on its own: with
            // kappa / mu ~ 1000 the volumetric part would hide errors in the element part.
            check_derivatives(&format!("{name}, C #{k}, total"), |x| m.total(x), c);
            check_derivatives(&format!("{name}, C #{k}, element part"), |x| m.element_part(x), c);
            let vol = |x: &M3| {
                let j = x.determinant().sqrt();
                let v = m.volumetric(j);
                let (stress, tangent) = volumetric_stress_tangent(x, j, v.first, v.second);
                ElasticResponse {
                    energy: v.energy,
                    stress,
                    tangent,
                }
            };
            check_derivatives(&format!("{name}, C #{k}, volumetric part"), vol, c);
        }
    }
}

/// Isotropic Hooke tensor lambda I (x) I + 2 mu II in Voigt form (tensor components).
fn hooke(lambda: f64, mu: f64) -> M6 {
    let mut d = sym_product(&M3::identity()) * (2.0 * mu);
    for a in 0..3 {
        for b in 0..3 {
            d[(a, b)] += lambda;
        }
    }
    d
}

#[test]
fn small_strain_limit_is_hooke_with_the_reported_moduli() {
    let id = M3::identity();
    for (name, m) in materials() {
        let (mu, kappa) = (m.shear_modulus(), m.bulk_modulus());
        let r = m.total(&id);
        assert!(r.stress.norm() < 1e-9 * mu, "{name}: S(I) = {} is not zero", r.stress);
        assert!(r.energy.abs() < 1e-9 * mu, "{name}: W(I) = {} is not zero", r.energy);
        let expected = hooke(kappa - 2.0 * mu / 3.0, mu);
        let e = rel((r.tangent - expected).norm(), expected.norm());
        assert!(
            e < 1e-9,
            "{name}: D(I) relative error {e:.2e}\nD = {}\nexpected = {expected}",
            r.tangent
        );

        // The element part alone carries all of mu and whatever bulk stiffness U''(1) does not.
        let v = m.volumetric(1.0);
        assert!(
            v.energy.abs() < 1e-12 * kappa && v.first.abs() < 1e-12 * kappa,
            "{name}: U(1), U'(1) not zero"
        );
        let expected_e = hooke(kappa - v.second - 2.0 * mu / 3.0, mu);
        let e = rel((m.element_part(&id).tangent - expected_e).norm(), expected_e.norm());
        assert!(e < 1e-9, "{name}: element D(I) relative error {e:.2e}");
    }
    // Each volumetric law gives U''(1) = kappa, so kappa is the bulk modulus whichever is used.
    for law in [
        VolumetricLaw::Quadratic,
        VolumetricLaw::LogSquared,
        VolumetricLaw::SimoTaylor,
    ] {
        let m = ReducedPolynomial::new(&[100.0], 7.0e4, law).unwrap();
        assert!((m.volumetric(1.0).second - 7.0e4).abs() < 1e-9 * 7.0e4, "{law:?}");
    }
}

#[test]
fn volumetric_laws_derivatives_and_shape() {
    let kappa = 2.5e4;
    for law in [
        VolumetricLaw::Quadratic,
        VolumetricLaw::LogSquared,
        VolumetricLaw::SimoTaylor,
    ] {
        for j in [0.3, 0.7, 0.95, 1.0, 1.2, 1.8] {
            let h = 1e-6;
            let (v, vp, vm) = (law.eval(kappa, j), law.eval(kappa, j + h), law.eval(kappa, j - h));
            let d1 = (vp.energy - vm.energy) / (2.0 * h);
            let d2 = (vp.first - vm.first) / (2.0 * h);
            assert!(
                (d1 - v.first).abs() < 1e-7 * kappa,
                "{law:?} U' at J = {j}: {} vs fd {d1}",
                v.first
            );
            assert!(
                (d2 - v.second).abs() < 1e-7 * kappa,
                "{law:?} U'' at J = {j}: {} vs fd {d2}",
                v.second
            );
            assert!(v.energy >= 0.0, "{law:?}: U({j}) < 0");
            // Pressure sign: compression gives negative U', expansion positive.
            assert!(v.first * (j - 1.0) >= 0.0, "{law:?}: U'({j}) has the wrong sign");
        }
    }
    // Simo-Taylor, the default, is convex for all J > 0 and blows up as J -> 0; log-squared is not
    // convex beyond J = e.
    assert_eq!(VolumetricLaw::default(), VolumetricLaw::SimoTaylor);
    for k in 1..=1000 {
        let j = 0.01 * k as f64;
        assert!(VolumetricLaw::SimoTaylor.eval(kappa, j).second > 0.0);
    }
    let (u4, u8) = (
        VolumetricLaw::SimoTaylor.eval(kappa, 1e-4).energy,
        VolumetricLaw::SimoTaylor.eval(kappa, 1e-8).energy,
    );
    assert!(
        u8 > u4 && u4 > 4.0 * kappa,
        "Simo-Taylor U must grow without bound as J -> 0"
    );
    assert!(VolumetricLaw::LogSquared.eval(kappa, 3.0).second < 0.0);
}

/// Isochoric uniaxial Cauchy stress difference sigma_11 - sigma_22 of the element part at
/// F = diag(l, l^-1/2, l^-1/2); the pressure that zeroes the lateral stress adds equally to both.
fn uniaxial(m: &dyn Hyperelastic, l: f64) -> f64 {
    let t = l.sqrt().recip();
    let f = M3::from_diagonal(&nalgebra::Vector3::new(l, t, t));
    let s = m.element_part(&(f.transpose() * f)).stress;
    let sigma = f * s * f.transpose() / f.determinant();
    sigma[(0, 0)] - sigma[(1, 1)]
}

#[test]
fn liver_uniaxial_cauchy_stress_matches_closed_form() {
    let liver = ReducedPolynomial::liver();
    assert_eq!(liver.coefficients(), &LIVER);
    assert!((liver.shear_modulus() - 1767.6).abs() < 1e-9);
    assert!((liver.bulk_modulus() - 1000.0 * 1767.6).abs() < 1e-6);
    let (k, mu) = (liver.bulk_modulus(), liver.shear_modulus());
    let nu = (3.0 * k - 2.0 * mu) / (6.0 * k + 2.0 * mu);
    assert!((nu - 0.4995).abs() < 1e-4, "nu = {nu}");
    assert!(liver.nearly_incompressible());

    for (l, tabulated) in [(0.8_f64, -1805.8), (1.2, 1591.7), (1.5, 23785.0)] {
        let x = l * l + 2.0 / l - 3.0;
        let dw: f64 = LIVER
            .iter()
            .enumerate()
            .map(|(i, c)| (i + 1) as f64 * c * x.powi(i as i32))
            .sum();
        let closed = 2.0 * (l * l - 1.0 / l) * dw;
        let fe = uniaxial(&liver, l);
        assert!(
            (fe - closed).abs() < 1e-3 * closed.abs(),
            "l = {l}: {fe} vs closed form {closed}"
        );
        assert!(
            (fe - tabulated).abs() < 1e-3 * tabulated.abs(),
            "l = {l}: {fe} vs tabulated {tabulated} Pa"
        );
    }
    // The liver law stiffens: the tangent modulus at l = 1.5 is far above 3 mu.
    let slope = (uniaxial(&liver, 1.5 + 1e-4) - uniaxial(&liver, 1.5 - 1e-4)) / 2e-4;
    assert!(slope > 20.0 * 3.0 * mu, "slope {slope}");
}

#[test]
fn reported_moduli() {
    let mr = MooneyRivlin::new(400.0, 150.0, 1.0e5, VolumetricLaw::Quadratic).unwrap();
    assert_eq!((mr.shear_modulus(), mr.bulk_modulus()), (1100.0, 1.0e5));
    assert_eq!(
        (mr.c10(), mr.c01(), mr.kappa(), mr.volumetric_law()),
        (400.0, 150.0, 1.0e5, VolumetricLaw::Quadratic)
    );
    let nh = CompressibleNeoHookean::new(1500.0, 6000.0).unwrap();
    assert_eq!(nh.shear_modulus(), 1500.0);
    assert!((nh.bulk_modulus() - 7000.0).abs() < 1e-9);
    assert!(!nh.nearly_incompressible());
    let (e, nu) = (3000.0, 0.45);
    let nh = CompressibleNeoHookean::from_young_poisson(e, nu).unwrap();
    assert!((nh.mu() - e / (2.0 * (1.0 + nu))).abs() < 1e-9);
    assert!((nh.lambda() - e * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))).abs() < 1e-9);
    assert!((nh.bulk_modulus() - e / (3.0 * (1.0 - 2.0 * nu))).abs() < 1e-9);
    let rp = ReducedPolynomial::new(&[500.0, -5.0, 1.0], 5.0e4, VolumetricLaw::Quadratic).unwrap();
    assert_eq!(
        (rp.shear_modulus(), rp.bulk_modulus(), rp.kappa()),
        (1000.0, 5.0e4, 5.0e4)
    );
    assert_eq!(rp.coefficients(), &[500.0, -5.0, 1.0]);
}

fn expect_err<T: std::fmt::Debug>(r: viscera_core::error::Result<T>, needles: &[&str]) {
    match r {
        Err(Error::Material(msg)) => {
            for n in needles {
                assert!(msg.contains(n), "message {msg:?} does not name {n:?}");
            }
        }
        other => panic!("expected Error::Material naming {needles:?}, got {other:?}"),
    }
}

#[test]
fn invalid_parameters_are_rejected_with_named_messages() {
    let st = VolumetricLaw::SimoTaylor;
    // Reduced polynomial.
    expect_err(ReducedPolynomial::new(&[], 1e5, st), &["C10", "got 0"]);
    expect_err(ReducedPolynomial::new(&[1.0; 7], 1e5, st), &["C60", "got 7"]);
    expect_err(ReducedPolynomial::new(&[f64::NAN], 1e5, st), &["C10", "NaN"]);
    expect_err(ReducedPolynomial::new(&[1.0, f64::INFINITY], 1e5, st), &["C20", "inf"]);
    expect_err(
        ReducedPolynomial::new(&[-1.0], 1e5, st),
        &["C10 = -1 Pa", "positive", "shear modulus"],
    );
    expect_err(ReducedPolynomial::new(&[0.0, 100.0], 1e5, st), &["C10 = 0 Pa"]);
    expect_err(
        ReducedPolynomial::new(&[100.0], 0.0, st),
        &["kappa = 0 Pa", "bulk modulus"],
    );
    expect_err(ReducedPolynomial::new(&[100.0], -5.0, st), &["kappa"]);
    expect_err(ReducedPolynomial::new(&[100.0], f64::NAN, st), &["kappa"]);
    // dW/dIbar1 = 1000 - 600 x < 0 beyond Ibar1 = 4.67.
    expect_err(
        ReducedPolynomial::new(&[1000.0, -300.0], 1e5, st),
        &["dW/dIbar1", "C20", "Ibar1 = 4.67"],
    );
    // dW/dIbar1 = 1000 - 3 x^2 < 0 beyond Ibar1 = 21.3: only a check over the whole range catches it.
    expect_err(
        ReducedPolynomial::new(&[1000.0, 0.0, -1.0], 1e5, st),
        &["dW/dIbar1", "C30"],
    );
    // ... and a negative coefficient that keeps dW/dIbar1 > 0 is accepted.
    assert!(ReducedPolynomial::new(&[1000.0, -20.0, 1.0], 1e5, st).is_ok());

    // Mooney-Rivlin.
    expect_err(MooneyRivlin::new(-1.0, 100.0, 1e5, st), &["C10 = -1 Pa"]);
    expect_err(MooneyRivlin::new(100.0, -1.0, 1e5, st), &["C01 = -1 Pa"]);
    expect_err(MooneyRivlin::new(0.0, 0.0, 1e5, st), &["C10 + C01", "shear modulus"]);
    expect_err(MooneyRivlin::new(f64::NAN, 1.0, 1e5, st), &["C10"]);
    expect_err(MooneyRivlin::new(1.0, f64::INFINITY, 1e5, st), &["C01"]);
    expect_err(MooneyRivlin::new(100.0, 10.0, -1.0, st), &["kappa"]);

    // Compressible neo-Hookean.
    expect_err(CompressibleNeoHookean::new(0.0, 1000.0), &["mu = 0 Pa"]);
    expect_err(CompressibleNeoHookean::new(f64::NAN, 1000.0), &["mu"]);
    expect_err(
        CompressibleNeoHookean::new(300.0, -200.0),
        &["lambda = -200 Pa", "-2 mu / 3"],
    );
    expect_err(CompressibleNeoHookean::new(300.0, f64::INFINITY), &["lambda"]);
    assert!(
        CompressibleNeoHookean::new(300.0, -150.0).is_ok(),
        "lambda in (-2mu/3, 0) is physical (nu < 0)"
    );
    expect_err(CompressibleNeoHookean::from_young_poisson(-1.0, 0.3), &["E = -1 Pa"]);
    expect_err(CompressibleNeoHookean::from_young_poisson(f64::NAN, 0.3), &["E"]);
    for nu in [0.5, 0.7, -1.0, -1.5, f64::NAN] {
        expect_err(
            CompressibleNeoHookean::from_young_poisson(1000.0, nu),
            &["nu", "(-1, 0.5)"],
        );
    }
}

#[test]
fn objectivity_and_isotropy() {
    // W(Q^T C Q) = W(C) and S(Q^T C Q) = Q^T S(C) Q for a rotation Q: catches index-order bugs in
    // the Voigt mapping that a symmetric C alone might hide.
    let q = nalgebra::Rotation3::from_euler_angles(0.3, -0.7, 1.1).into_inner();
    for (name, m) in materials() {
        for c in deformed() {
            let r = m.total(&c);
            let rq = m.total(&(q.transpose() * c * q));
            assert!(
                (rq.energy - r.energy).abs() < 1e-10 * r.energy.abs(),
                "{name}: energy not isotropic"
            );
            let e = rel((rq.stress - q.transpose() * r.stress * q).norm(), r.stress.norm());
            assert!(e < 1e-10, "{name}: stress not isotropic ({e:.2e})");
            // Tangent: D(Q^T C Q) applied to Q^T dE Q equals Q^T (D(C) dE) Q.
            let de = M3::new(0.3, -0.1, 0.2, -0.1, 0.5, 0.05, 0.2, 0.05, -0.4);
            let apply = |d: &M6, e: &M3| {
                let g = Vector6::new(
                    e[(0, 0)],
                    e[(1, 1)],
                    e[(2, 2)],
                    2.0 * e[(0, 1)],
                    2.0 * e[(1, 2)],
                    2.0 * e[(0, 2)],
                );
                let s = d * g;
                M3::new(s[0], s[3], s[5], s[3], s[1], s[4], s[5], s[4], s[2])
            };
            let lhs = apply(&rq.tangent, &(q.transpose() * de * q));
            let rhs = q.transpose() * apply(&r.tangent, &de) * q;
            let e = rel((lhs - rhs).norm(), rhs.norm());
            assert!(e < 1e-10, "{name}: tangent not isotropic ({e:.2e})");
        }
    }
}
