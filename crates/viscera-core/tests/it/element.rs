//! Element kernels through the public `Model::assemble`: internal force is the derivative of the
//! energy, the tangent the derivative of the internal force (both by central differences on a
//! distorted mesh at large strain), objectivity under a large rigid rotation, and the patch test.

use std::sync::Arc;

use viscera_core::material::Hyperelastic;
use viscera_core::{Dirichlet, TimeFunction};
use viscera_core::{ElasticLimit, ElementKind, Model, NewtonParams, Solver, State};

use crate::common::{distorted_box, materials, rel_diff, Rng};

const ELEMENTS: [ElementKind; 2] = [ElementKind::Tet4, ElementKind::Tet4Anp];

fn model(material: Arc<dyn Hyperelastic>, element: ElementKind) -> Model {
    let mesh = distorted_box([2, 2, 2], [1.0, 1.0, 1.0], 0.25, 7);
    Model::builder(mesh, material)
        .element(element)
        .fix(vec![0, 1, 2])
        .build()
        .unwrap()
}

/// A smooth large deformation (stretches ~1.3, shear ~0.3) plus a small random field.
fn large_strain(model: &Model, seed: u64) -> Vec<f64> {
    let mut rng = Rng(seed);
    let p = model.mesh().points();
    let mut u = Vec::with_capacity(3 * p.len());
    for x in p {
        u.push(0.30 * x[0] + 0.25 * x[1] * x[2] + 0.02 * rng.next());
        u.push(-0.15 * x[1] + 0.20 * x[0] * x[0] + 0.02 * rng.next());
        u.push(0.10 * x[2] - 0.30 * x[0] * x[1] + 0.02 * rng.next());
    }
    u
}

#[test]
fn internal_force_is_the_energy_gradient() {
    for element in ELEMENTS {
        for (name, material) in materials() {
            let m = model(material, element);
            let u = large_strain(&m, 3);
            let a = m.assemble(&u, false).unwrap();
            let h = 1e-6;
            let mut fd = vec![0.0; u.len()];
            for d in 0..u.len() {
                let mut up = u.clone();
                let mut um = u.clone();
                up[d] += h;
                um[d] -= h;
                fd[d] = (m.assemble(&up, false).unwrap().energy - m.assemble(&um, false).unwrap().energy) / (2.0 * h);
            }
            let err = rel_diff(&a.internal_force, &fd);
            assert!(
                err < 1e-6,
                "{name} / {element:?}: |f_int - dPi/du| / |f_int| = {err:.2e}"
            );
        }
    }
}

#[test]
fn tangent_is_the_internal_force_derivative() {
    for element in ELEMENTS {
        for (name, material) in materials() {
            let m = model(material, element);
            let u = large_strain(&m, 5);
            let k = m.assemble(&u, true).unwrap().stiffness;
            let n = u.len();
            let h = 1e-6;
            let (mut num, mut den) = (0.0, 0.0);
            let mut pattern_miss = 0.0f64;
            for d in 0..n {
                let mut up = u.clone();
                let mut um = u.clone();
                up[d] += h;
                um[d] -= h;
                let fp = m.assemble(&up, false).unwrap().internal_force;
                let fm = m.assemble(&um, false).unwrap().internal_force;
                for r in 0..n {
                    let fd = (fp[r] - fm[r]) / (2.0 * h);
                    let kv = k.get(r, d);
                    num += (fd - kv) * (fd - kv);
                    den += fd * fd;
                    if kv == 0.0 {
                        pattern_miss = pattern_miss.max(fd.abs());
                    }
                }
            }
            let err = (num / den).sqrt();
            assert!(err < 1e-6, "{name} / {element:?}: |K - df/du| / |K| = {err:.2e}");
            // Symmetric, as it must be for a hyperelastic energy.
            let mut asym: f64 = 0.0;
            for c in 0..n {
                for r in 0..n {
                    asym = asym.max((k.get(r, c) - k.get(c, r)).abs());
                }
            }
            let kmax = k.values.iter().fold(0.0f64, |a, b| a.max(b.abs()));
            assert!(
                asym < 1e-10 * kmax,
                "{name} / {element:?}: tangent not symmetric ({asym:.2e})"
            );
            assert!(
                pattern_miss < 1e-6 * kmax,
                "{name} / {element:?}: coupling outside the sparsity pattern"
            );
        }
    }
}

/// Rotation matrix about a unit axis by `angle` (Rodrigues).
fn rotation(axis: [f64; 3], angle: f64) -> [[f64; 3]; 3] {
    let (s, c) = angle.sin_cos();
    let [x, y, z] = axis;
    [
        [
            c + x * x * (1.0 - c),
            x * y * (1.0 - c) - z * s,
            x * z * (1.0 - c) + y * s,
        ],
        [
            y * x * (1.0 - c) + z * s,
            c + y * y * (1.0 - c),
            y * z * (1.0 - c) - x * s,
        ],
        [
            z * x * (1.0 - c) - y * s,
            z * y * (1.0 - c) + x * s,
            c + z * z * (1.0 - c),
        ],
    ]
}

fn rotate_field(model: &Model, u: &[f64], r: &[[f64; 3]; 3]) -> Vec<f64> {
    // x' = R x  =>  u' = R (X + u) - X
    let mut out = vec![0.0; u.len()];
    for (a, p) in model.mesh().points().iter().enumerate() {
        let x = [p[0] + u[3 * a], p[1] + u[3 * a + 1], p[2] + u[3 * a + 2]];
        for i in 0..3 {
            out[3 * a + i] = r[i][0] * x[0] + r[i][1] * x[1] + r[i][2] * x[2] - p[i];
        }
    }
    out
}

#[test]
fn rigid_rotation_gives_no_force_and_leaves_energy_unchanged() {
    let norm = 1.0 / 3f64.sqrt();
    let r = rotation([norm, -norm, norm], 2.1);
    for element in ELEMENTS {
        for (name, material) in materials() {
            let m = model(material, element);
            let zero = vec![0.0; m.n_dofs()];
            let rigid = m.assemble(&rotate_field(&m, &zero, &r), false).unwrap();
            let u = large_strain(&m, 11);
            let deformed = m.assemble(&u, false).unwrap();
            let scale = deformed.internal_force.iter().fold(0.0f64, |a, b| a.max(b.abs()));
            let fmax = rigid.internal_force.iter().fold(0.0f64, |a, b| a.max(b.abs()));
            assert!(
                fmax < 1e-10 * scale,
                "{name} / {element:?}: rigid rotation produced force {fmax:.2e}"
            );
            assert!(
                rigid.energy.abs() < 1e-10 * deformed.energy,
                "{name} / {element:?}: rigid energy {}",
                rigid.energy
            );
            // Superposed rotation of a deformed state: same energy, forces rotated.
            let rotated = m.assemble(&rotate_field(&m, &u, &r), false).unwrap();
            assert!(
                (rotated.energy - deformed.energy).abs() < 1e-10 * deformed.energy,
                "{name} / {element:?}"
            );
            for a in 0..m.mesh().n_nodes() {
                let f = &deformed.internal_force[3 * a..3 * a + 3];
                for i in 0..3 {
                    let rf = r[i][0] * f[0] + r[i][1] * f[1] + r[i][2] * f[2];
                    assert!(
                        (rotated.internal_force[3 * a + i] - rf).abs() < 1e-9 * scale,
                        "{name} / {element:?}"
                    );
                }
            }
        }
    }
}

#[test]
fn patch_test_reproduces_a_linear_displacement_field() {
    // u = A X + b on the boundary, interior free: the nonlinear solution is exactly this
    // homogeneous field for any law, on a distorted mesh (finite-strain patch test).
    let a = [[0.20, 0.05, -0.03], [0.04, -0.10, 0.06], [-0.05, 0.02, 0.15]];
    let b = [0.01, -0.02, 0.03];
    for element in ELEMENTS {
        for (name, material) in materials() {
            let mesh = distorted_box([3, 3, 3], [1.0, 1.0, 1.0], 0.2, 13);
            let p = mesh.points().to_vec();
            let mut builder = Model::builder(mesh, material).element(element);
            let on_boundary = |x: &[f64; 3]| x.iter().any(|&c| c.abs() < 1e-12 || (c - 1.0).abs() < 1e-12);
            let exact = |x: &[f64; 3]| -> [f64; 3] {
                [0, 1, 2].map(|i| a[i][0] * x[0] + a[i][1] * x[1] + a[i][2] * x[2] + b[i])
            };
            for (k, x) in p.iter().enumerate() {
                if on_boundary(x) {
                    builder = builder.dirichlet(Dirichlet {
                        nodes: vec![k],
                        dofs: [true; 3],
                        value: exact(x),
                        time: TimeFunction::Constant,
                    });
                }
            }
            let m = builder.build().unwrap();
            let mut state = State::new(&m);
            let mut solver = Solver::new(NewtonParams {
                rtol: 1e-12,
                ..Default::default()
            });
            solver
                .solve_static(&m, &mut state, 2, ElasticLimit::Instantaneous)
                .unwrap();
            let u = state.displacement();
            let mut err: f64 = 0.0;
            for (k, x) in p.iter().enumerate() {
                let e = exact(x);
                for i in 0..3 {
                    err = err.max((u[3 * k + i] - e[i]).abs());
                }
            }
            assert!(err < 1e-9, "{name} / {element:?}: patch test error {err:.2e}");
        }
    }
}
