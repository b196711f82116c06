//! The hyper-reduced nonlinear viscoelastic runtime (rom/hyper.rs, rom/ecsw.rs, rom/coverage.rs)
//! on a small box of liver tissue fixed at its base.

use std::sync::Arc;

use viscera_core::material::{CompressibleNeoHookean, ReducedPolynomial};
use viscera_core::mesh::TetMesh;
use viscera_core::rom::{
    ecsw_contributions, Coverage, EcswContributions, HyperOperator, HyperReduction, Probe, ReducedModelData,
    ReducedRuntime,
};
use viscera_core::{ElasticLimit, ElementKind, Load, Model, Prony, Solver, State};

use crate::common::{boundary_nodes, distorted_box, nodes_at, rel_diff, Rng};

const L: f64 = 0.03;

/// A 3 cm box (3^3 distorted cells) of liver tissue (Prony series of the paper when `visc`),
/// fixed at z = 0, with element `kind`.
fn liver_box(kind: ElementKind, visc: bool) -> Model {
    let mesh = distorted_box([3, 3, 3], [L, L, L], 0.15, 7);
    let fixed = nodes_at(&mesh, 2, 0.0);
    let mut b = Model::builder(mesh, Arc::new(ReducedPolynomial::liver()))
        .element(kind)
        .fix(fixed);
    if visc {
        b = b.viscoelastic(Prony::liver());
    }
    b.build().unwrap()
}

/// Row-major 3n x r basis from column vectors, orthonormalised (modified Gram-Schmidt).
fn orthonormal_basis(cols: &[Vec<f64>]) -> Vec<f64> {
    let mut q: Vec<Vec<f64>> = Vec::new();
    for c in cols {
        let mut v = c.clone();
        for _ in 0..2 {
            for qq in &q {
                let d: f64 = v.iter().zip(qq).map(|(a, b)| a * b).sum();
                v.iter_mut().zip(qq).for_each(|(a, b)| *a -= d * b);
            }
        }
        let n = v.iter().map(|a| a * a).sum::<f64>().sqrt();
        assert!(n > 1e-12, "dependent basis column");
        v.iter_mut().for_each(|a| *a /= n);
        q.push(v);
    }
    let (nd, r) = (q[0].len(), q.len());
    let mut b = vec![0.0; nd * r];
    for (j, col) in q.iter().enumerate() {
        for d in 0..nd {
            b[d * r + j] = col[d];
        }
    }
    b
}

/// r random columns, zero at the fixed dofs, of typical size `scale` [m].
fn random_basis(model: &Model, r: usize, scale: f64, seed: u64) -> Vec<f64> {
    let mut rng = Rng(seed);
    let cols: Vec<Vec<f64>> = (0..r)
        .map(|_| {
            (0..model.n_dofs())
                .map(|d| {
                    if model.constrained()[d] {
                        0.0
                    } else {
                        scale * rng.next()
                    }
                })
                .collect()
        })
        .collect();
    orthonormal_basis(&cols)
}

fn everything(model: &Model) -> HyperReduction {
    let ne = model.mesh().n_tets();
    let n = model.mesh().n_nodes();
    let anp = model.element() == ElementKind::Tet4Anp;
    HyperReduction {
        elements: (0..ne).collect(),
        element_weights: vec![1.0; ne],
        nodes: if anp { (0..n).collect() } else { vec![] },
        node_weights: if anp { vec![1.0; n] } else { vec![] },
    }
}

fn hyper_runtime(model: &Model, basis: Vec<f64>, r: usize, hyper: &HyperReduction) -> ReducedRuntime {
    let (surface, faces) = boundary_nodes(model.mesh());
    let fixed = nodes_at(model.mesh(), 2, 0.0);
    let data = ReducedModelData {
        basis,
        n_modes: r,
        points: model.mesh().points().to_vec(),
        surface_nodes: surface,
        surface_triangles: faces,
        fixed,
        ..Default::default()
    };
    ReducedRuntime::hyper(model, data, hyper).unwrap()
}

/// V^T a for a row-major 3n x r basis.
fn project(basis: &[f64], r: usize, a: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; r];
    for (row, x) in basis.chunks_exact(r).zip(a) {
        for (o, b) in out.iter_mut().zip(row) {
            *o += b * x;
        }
    }
    out
}

fn expand(basis: &[f64], r: usize, xi: &[f64]) -> Vec<f64> {
    basis
        .chunks_exact(r)
        .map(|row| row.iter().zip(xi).map(|(b, x)| b * x).sum())
        .collect()
}

#[test]
fn hyper_force_and_tangent_with_all_weights_one_are_the_projected_full_ones() {
    for kind in [ElementKind::Tet4, ElementKind::Tet4Anp] {
        let model = liver_box(kind, false);
        let r = 5;
        let basis = random_basis(&model, r, 1.0, 3);
        let rt = hyper_runtime(&model, basis.clone(), r, &everything(&model));
        let xi = [2e-3, -1e-3, 1.5e-3, 0.5e-3, -2e-3];
        let mut f = vec![0.0; r];
        let mut k = vec![0.0; r * r];
        rt.reduced_force(&xi, &mut f, &mut k).unwrap();
        let u = expand(&basis, r, &xi);
        let full = model.assemble(&u, true).unwrap();
        let f_full = project(&basis, r, &full.internal_force);
        assert!(rel_diff(&f, &f_full) < 1e-10, "{kind:?}: {f:?} vs {f_full:?}");
        // K_r = V^T K V, column by column.
        let mut k_full = vec![0.0; r * r];
        for j in 0..r {
            let col: Vec<f64> = basis.chunks_exact(r).map(|row| row[j]).collect();
            let kv = full.stiffness.matvec(&col);
            let p = project(&basis, r, &kv);
            for i in 0..r {
                k_full[i * r + j] = p[i];
            }
        }
        assert!(rel_diff(&k, &k_full) < 1e-10, "{kind:?}: tangent differs");
    }
}

#[test]
fn hyper_tangent_is_the_derivative_of_the_hyper_force() {
    let model = liver_box(ElementKind::Tet4Anp, false);
    let r = 4;
    let basis = random_basis(&model, r, 1.0, 11);
    // A sparse weighted sample: every third element, every fourth node, weights in (0.5, 2).
    let mut rng = Rng(5);
    let elements: Vec<usize> = (0..model.mesh().n_tets()).step_by(3).collect();
    let nodes: Vec<usize> = (0..model.mesh().n_nodes()).step_by(4).collect();
    let hyper = HyperReduction {
        element_weights: elements.iter().map(|_| 1.25 + 0.75 * rng.next()).collect(),
        node_weights: nodes.iter().map(|_| 1.25 + 0.75 * rng.next()).collect(),
        elements,
        nodes,
    };
    let op = HyperOperator::new(&model, &basis, r, &hyper).unwrap();
    let mut st = op.new_state();
    let xi = [3e-3, -2e-3, 1e-3, 2.5e-3];
    let mut f = vec![0.0; r];
    let mut k = vec![0.0; r * r];
    op.force_and_tangent(&mut st, &xi, &mut f, Some(&mut k)).unwrap();
    let h = 1e-7;
    let mut scale = 0.0f64;
    let mut worst = 0.0f64;
    for j in 0..r {
        let (mut xp, mut xm) = (xi, xi);
        xp[j] += h;
        xm[j] -= h;
        let (mut fp, mut fm) = (vec![0.0; r], vec![0.0; r]);
        op.force_and_tangent(&mut st, &xp, &mut fp, None).unwrap();
        op.force_and_tangent(&mut st, &xm, &mut fm, None).unwrap();
        for i in 0..r {
            let fd = (fp[i] - fm[i]) / (2.0 * h);
            worst = worst.max((fd - k[i * r + j]).abs());
            scale = scale.max(k[i * r + j].abs());
        }
    }
    assert!(worst < 1e-6 * scale, "FD mismatch {worst:e} (scale {scale:e})");
    for i in 0..r {
        for j in 0..i {
            assert!(
                (k[i * r + j] - k[j * r + i]).abs() < 1e-12 * scale,
                "tangent not symmetric"
            );
        }
    }
}

/// What [`creep_problem`] returns.
type CreepProblem = (Model, Vec<Vec<f64>>, Vec<f64>, Vec<f64>, Vec<(f64, Vec<f64>)>);

/// Full static solutions (instantaneous and long-term) and creep snapshots under a small held
/// downward force on the top face, and the model.
fn creep_problem() -> CreepProblem {
    let base = liver_box(ElementKind::Tet4Anp, true);
    let top = nodes_at(base.mesh(), 2, L);
    let f_node = [0.0, 0.0, -2e-4];
    let load = Load::NodalForce {
        nodes: top.clone(),
        force: f_node,
        time: Default::default(),
    };
    let model = Model::builder(base.mesh().clone(), Arc::new(ReducedPolynomial::liver()))
        .element(ElementKind::Tet4Anp)
        .viscoelastic(Prony::liver())
        .fix(nodes_at(base.mesh(), 2, 0.0))
        .load(load)
        .build()
        .unwrap();
    let mut solver = Solver::default();
    let mut st0 = State::new(&model);
    solver
        .solve_static(&model, &mut st0, 1, ElasticLimit::Instantaneous)
        .unwrap();
    let mut st_inf = State::new(&model);
    solver
        .solve_static(&model, &mut st_inf, 1, ElasticLimit::LongTerm)
        .unwrap();
    let mut st = State::new(&model);
    let mut series = Vec::new();
    solver
        .run_quasi_static(&model, &mut st, 20.0, 0.5, 1, |s, _| {
            series.push((s.time(), s.displacement().to_vec()));
            true
        })
        .unwrap();
    let mut f_ext = vec![0.0; model.n_dofs()];
    for &a in &top {
        for i in 0..3 {
            f_ext[3 * a + i] = f_node[i];
        }
    }
    let cols = vec![
        st0.displacement().to_vec(),
        st_inf.displacement().to_vec(),
        series[4].1.clone(),
        series[12].1.clone(),
    ];
    (
        model,
        cols,
        st0.displacement().to_vec(),
        st_inf.displacement().to_vec(),
        series,
    )
}

#[test]
fn hyper_creep_comes_from_the_reduced_qlv_equations() {
    let (model, cols, u0, u_inf, series) = creep_problem();
    let r = cols.len();
    let basis = orthonormal_basis(&cols);
    let rt = hyper_runtime(&model, basis.clone(), r, &everything(&model));
    let mut st = rt.new_state();
    let surface = rt.surface_nodes().to_vec();
    let top = nodes_at(model.mesh(), 2, L);
    let mut force = vec![0.0; 3 * surface.len()];
    for (i, a) in surface.iter().enumerate() {
        if top.contains(a) {
            force[3 * i + 2] = -2e-4;
        }
    }
    let mut u = vec![0.0; model.n_dofs()];
    // The instantaneous response: one very short step.
    let out = rt.step_loaded(&mut st, None, Some(&force), 1e-9).unwrap();
    assert!(out.converged);
    rt.displacement(&st, &mut u).unwrap();
    assert!(rel_diff(&u, &u0) < 1e-4, "instantaneous: {:e}", rel_diff(&u, &u0));
    // The creep curve follows the full model's at every recorded time (same dt).
    let mut t = 1e-9;
    let mut worst = 0.0f64;
    for (k, (tf, uf)) in series.iter().enumerate().skip(1) {
        let dt = tf - t;
        rt.step_loaded(&mut st, None, Some(&force), dt).unwrap();
        t = *tf;
        rt.displacement(&st, &mut u).unwrap();
        let e = rel_diff(&u, uf);
        worst = worst.max(e);
        assert!(
            e < 2e-2,
            "creep at t = {tf} s (snapshot {k}): relative difference {e:e}"
        );
    }
    // Long-term: the held load creeps to the full long-term solution, 1/g_inf times the
    // instantaneous one for this small (linear, nearly incompressible) load.
    for _ in 0..400 {
        rt.step_loaded(&mut st, None, Some(&force), 0.5).unwrap();
    }
    rt.displacement(&st, &mut u).unwrap();
    assert!(rel_diff(&u, &u_inf) < 1e-4, "long-term: {:e}", rel_diff(&u, &u_inf));
    let g_inf = Prony::liver().g_inf();
    let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    let ratio = norm(&u) / norm(&u0);
    assert!(
        (ratio * g_inf - 1.0).abs() < 1e-2,
        "creep limit ratio {ratio} vs 1/g_inf = {}",
        1.0 / g_inf
    );
    eprintln!(
        "hyper creep: worst curve difference {worst:e}, limit ratio {ratio} (1/g_inf {})",
        1.0 / g_inf
    );
}

#[test]
fn ecsw_columns_sum_to_the_projected_full_force() {
    let (model, cols, _, _, series) = creep_problem();
    let r = cols.len();
    let basis = orthonormal_basis(&cols);
    let nd = model.n_dofs();
    // Elastic snapshots: the columns sum to V^T f_int(u) of the instantaneous law.
    let snaps: Vec<f64> = cols.iter().flatten().copied().collect();
    let c = ecsw_contributions(&model, &basis, r, &snaps, None).unwrap();
    let ne = model.mesh().n_tets();
    let n = model.mesh().n_nodes();
    assert_eq!(
        (c.n_rows, c.elements.len(), c.nodes.len()),
        (cols.len() * r, ne * c.n_rows, n * c.n_rows)
    );
    for (s, u) in cols.iter().enumerate() {
        let f = project(&basis, r, &model.assemble(u, false).unwrap().internal_force);
        let sum = snapshot_sum(&c, s, r);
        assert!(rel_diff(&sum, &f) < 1e-10, "snapshot {s}");
    }
    // A QLV time series: with the history carried through it, the columns sum to the step's
    // internal force, which balances the load: V^T f_ext at every snapshot.
    let times: Vec<f64> = series.iter().map(|s| s.0).collect();
    let snaps: Vec<f64> = series.iter().flat_map(|s| s.1.iter().copied()).collect();
    let c = ecsw_contributions(&model, &basis, r, &snaps, Some(&times)).unwrap();
    let top = nodes_at(model.mesh(), 2, L);
    let mut f_ext = vec![0.0; nd];
    for &a in &top {
        f_ext[3 * a + 2] = -2e-4;
    }
    let b = project(&basis, r, &f_ext);
    for s in 0..series.len() {
        let sum = snapshot_sum(&c, s, r);
        assert!(rel_diff(&sum, &b) < 1e-5, "QLV snapshot {s}: {sum:?} vs {b:?}");
    }
}

/// b_s = sum over every element and node column of the contributions of snapshot `s` (r rows).
fn snapshot_sum(c: &EcswContributions, s: usize, r: usize) -> Vec<f64> {
    let mut sum = vec![0.0; r];
    for col in c.elements.chunks_exact(c.n_rows).chain(c.nodes.chunks_exact(c.n_rows)) {
        for (acc, v) in sum.iter_mut().zip(&col[s * r..(s + 1) * r]) {
            *acc += v;
        }
    }
    sum
}

#[test]
fn error_indicator_flags_a_probe_outside_the_training_design() {
    let model = Model::builder(
        TetMesh::box_grid([3, 3, 3], [L, L, L]).unwrap(),
        Arc::new(CompressibleNeoHookean::from_young_poisson(5000.0, 0.3).unwrap()),
    )
    .fix(nodes_at(&TetMesh::box_grid([3, 3, 3], [L, L, L]).unwrap(), 2, 0.0))
    .build()
    .unwrap();
    let r = 6;
    let basis = random_basis(&model, r, 1.0, 2);
    // Trained around (1 cm, 1 cm) on the top face, up to 3 mm and 20 N.
    let cov = Coverage::new(
        vec![[0.01, 0.01, L], [0.02, 0.01, L], [0.01, 0.02, L]],
        0.006,
        3e-3,
        20.0,
        0.01,
        0.05,
    )
    .unwrap();
    let rt = hyper_runtime(&model, basis, r, &everything(&model)).with_coverage(cov);
    let k = rt.default_contact_stiffness();
    let press = |x: f64, y: f64, depth: f64| {
        let mut st = rt.new_state();
        let probe = Probe {
            position: [x, y, L + 0.004 - depth],
            radius: 0.004,
            stiffness: k,
            tail: None,
        };
        rt.step(&mut st, Some(&probe), 1e-3).unwrap()
    };
    let inside = press(0.01, 0.01, 1e-3);
    assert!(inside.contacts > 0 && inside.converged);
    assert!(
        !inside.error_flag,
        "inside the design: estimate {} ({inside:?})",
        inside.error_estimate
    );
    let far = press(L, L, 1e-3);
    assert!(far.contacts > 0);
    assert!(
        far.error_flag && far.error_estimate > 0.05,
        "far corner: estimate {}",
        far.error_estimate
    );
    let deep = press(0.01, 0.01, 6e-3);
    // Twice the trained indentation (of the reference surface): the depth term alone is
    // 6 mm / 3 mm - 1 = 1.
    assert!(
        deep.error_flag && deep.error_estimate > 0.99,
        "twice the trained depth: estimate {}",
        deep.error_estimate
    );
}

#[test]
fn force_only_evaluation_is_the_force_of_the_force_and_tangent_evaluation() {
    for kind in [ElementKind::Tet4, ElementKind::Tet4Anp] {
        let model = liver_box(kind, true);
        let r = 5;
        let basis = random_basis(&model, r, 1.0, 5);
        // Every other entity, with uneven weights.
        let all = everything(&model);
        let pick = |idx: &[usize]| -> (Vec<usize>, Vec<f64>) {
            let i: Vec<usize> = idx.iter().copied().step_by(2).collect();
            let w = i.iter().map(|&e| 1.0 + 0.1 * (e % 7) as f64).collect();
            (i, w)
        };
        let (elements, element_weights) = pick(&all.elements);
        let (nodes, node_weights) = pick(&all.nodes);
        let hyper = HyperReduction {
            elements,
            element_weights,
            nodes,
            node_weights,
        };
        let op = HyperOperator::new(&model, &basis, r, &hyper).unwrap();
        let mut st = op.new_state();
        let xi = [2e-3, -1e-3, 1.5e-3, 0.5e-3, -2e-3];
        // Some QLV history first, so the viscous stress enters.
        op.begin_step(&mut st, 0.05);
        op.commit(&mut st, &xi);
        op.begin_step(&mut st, 0.05);
        let xi2 = [2.5e-3, -0.5e-3, 1.0e-3, 0.8e-3, -2.5e-3];
        let (mut f1, mut f2, mut k) = (vec![0.0; r], vec![0.0; r], vec![0.0; r * r]);
        op.force(&mut st, &xi2, &mut f1).unwrap();
        op.force_and_tangent(&mut st, &xi2, &mut f2, Some(&mut k)).unwrap();
        assert!(rel_diff(&f1, &f2) < 1e-12, "{kind:?}: {f1:?} vs {f2:?}");
    }
}

/// A 4.5 x 4.5 x 2.25 cm block of liver tissue in 7.5 mm cells (the benchmark's spacing) and a
/// hyper-reduced runtime (every element sampled) whose basis is the static response to a 0.3 N
/// push at each interior node of its top face: a basis that can dent one node of the top
/// without its neighbours, like a POD basis of many point pushes.
fn pushed_block() -> (Arc<Model>, ReducedRuntime) {
    let size = [0.045, 0.045, 0.0225];
    let mesh = TetMesh::box_grid([6, 6, 3], size).unwrap();
    let fixed = nodes_at(&mesh, 2, 0.0);
    let build = |loads: Vec<Load>| {
        let mut b = Model::builder(mesh.clone(), Arc::new(ReducedPolynomial::liver()))
            .viscoelastic(Prony::liver())
            .fix(fixed.clone());
        for l in loads {
            b = b.load(l);
        }
        b.build().unwrap()
    };
    let p = mesh.points();
    let cols: Vec<Vec<f64>> = (0..mesh.n_nodes())
        .filter(|&a| {
            let x = p[a];
            (x[2] - size[2]).abs() < 1e-12 && (0..2).all(|k| x[k] > 1e-3 && x[k] < size[k] - 1e-3)
        })
        .map(|a| {
            let m = build(vec![Load::NodalForce {
                nodes: vec![a],
                force: [0.0, 0.0, -0.3],
                time: Default::default(),
            }]);
            let mut st = State::new(&m);
            Solver::default()
                .solve_static(&m, &mut st, 2, ElasticLimit::Instantaneous)
                .unwrap();
            st.displacement().to_vec()
        })
        .collect();
    let r = cols.len();
    let model = build(vec![]);
    let rt = hyper_runtime(&model, orthonormal_basis(&cols), r, &everything(&model));
    (Arc::new(model), rt)
}

#[test]
fn contact_rounds_settle_on_a_basis_that_dents_single_nodes_and_the_force_matches_the_full_model() {
    // A 6 mm sphere held 3 mm into the top over a node (the rom_hyper_rate press): with the
    // contact weights frozen per round, the rounds alternated between two weightings of the two
    // triangles under the tool and never settled (5 rounds every step, lateral force flipping).
    let (model, rt) = pushed_block();
    let k = rt.default_contact_stiffness();
    let probe = Probe {
        position: [0.0225, 0.0225, 0.0225 + 0.006 - 3e-3],
        radius: 0.006,
        stiffness: k,
        tail: None,
    };
    let mut st = rt.new_state();
    let mut last = None;
    for i in 0..80 {
        let out = rt.step(&mut st, Some(&probe), 1e-3).unwrap();
        assert!(out.converged && !out.fallback, "step {i}: {out:?}");
        let f = out.probe_force;
        let fz = f[2];
        assert!(
            f[0].hypot(f[1]) <= 0.05 * fz,
            "step {i}: the press is symmetric but the force leans {f:?}"
        );
        if i > 0 {
            // A held press creeps slowly: one round of a few kept-tangent iterations per step.
            assert!(out.iterations <= 8, "step {i}: {} iterations ({out:?})", out.iterations);
        }
        last = Some(out);
    }
    // The full model under the same press, ramped in over 5 ms then held to the same time.
    let (surface, _) = boundary_nodes(model.mesh());
    let full = viscera_core::rom::FullRuntime::new(model, surface, Default::default()).unwrap();
    let mut fs = full.new_state();
    let mut f_full = 0.0;
    for i in 0..80 {
        let ramp = ((i + 1) as f64 / 5.0).min(1.0);
        let mut p = probe;
        p.position[2] = 0.0225 + 0.006 - 3e-3 * ramp;
        let out = full.step(&mut fs, Some(&p), 1e-3).unwrap();
        assert!(out.converged, "full step {i}: {out:?}");
        f_full = out.probe_force[2];
    }
    let f_rom = last.unwrap().probe_force[2];
    assert!(
        (f_rom - f_full).abs() <= 0.3 * f_full,
        "reduced {f_rom} N vs full {f_full} N"
    );
}

#[test]
fn node_part_from_the_cubic_expansion_equals_the_patch_elements_one() {
    // The force-only evaluation takes the T4ANP node part either from the patch elements'
    // volumes at the current positions or from the exact cubic expansion of the patch volumes in
    // xi; both must give the same force to round-off, at small and large deformations, with QLV
    // history, on a sparse weighted sample.
    let model = liver_box(ElementKind::Tet4Anp, true);
    let r = 6;
    let basis = random_basis(&model, r, 1.0, 17);
    let mut rng = Rng(9);
    let elements: Vec<usize> = (0..model.mesh().n_tets()).step_by(4).collect();
    let nodes: Vec<usize> = (0..model.mesh().n_nodes()).step_by(3).collect();
    let hyper = HyperReduction {
        element_weights: elements.iter().map(|_| 1.0 + 0.5 * rng.next()).collect(),
        node_weights: nodes.iter().map(|_| 1.0 + 0.5 * rng.next()).collect(),
        elements,
        nodes,
    };
    let patches = HyperOperator::new(&model, &basis, r, &hyper)
        .unwrap()
        .with_node_polynomial(false);
    let expansion = patches.clone().with_node_polynomial(true);
    let (mut sp, mut se) = (patches.new_state(), expansion.new_state());
    for (op, st) in [(&patches, &mut sp), (&expansion, &mut se)] {
        op.begin_step(st, 0.05);
        op.commit(st, &[1e-3, -2e-3, 0.5e-3, 1e-3, 0.0, -1e-3]);
        op.begin_step(st, 0.05);
    }
    for scale in [1e-4, 1e-3, 4e-3] {
        let xi: Vec<f64> = (0..r).map(|i| scale * rng.next() * (1.0 + i as f64)).collect();
        let (mut fp, mut fe) = (vec![0.0; r], vec![0.0; r]);
        patches.force(&mut sp, &xi, &mut fp).unwrap();
        expansion.force(&mut se, &xi, &mut fe).unwrap();
        assert!(
            rel_diff(&fe, &fp) < 1e-10,
            "scale {scale:e}: expansion {fe:?} vs patch elements {fp:?}"
        );
        // and the tangent evaluation's force (always from the expansion) is the same force
        let (mut ft, mut k) = (vec![0.0; r], vec![0.0; r * r]);
        patches.force_and_tangent(&mut sp, &xi, &mut ft, Some(&mut k)).unwrap();
        assert!(
            rel_diff(&ft, &fp) < 1e-10,
            "scale {scale:e}: tangent path {ft:?} vs {fp:?}"
        );
    }
}
