//! Tests of the patched runtime on a 4 x 2 x 2 cm liver block (T4ANP, Prony series), fixed at
//! z = 0, with three patches centred on the top nodes (0.01 | 0.02 | 0.03, 0.01, 0.02): each basis
//! holds the nonlinear static responses to pushes of two magnitudes at the centre and its four
//! nearest top nodes, so neighbouring patches share the responses of two or three nodes; the
//! hyper-reductions keep every entity (exact Galerkin), so what is tested is the switching.

use std::sync::Arc;

use super::*;
use crate::material::ReducedPolynomial;
use crate::mesh::TetMesh;
use crate::rom::HyperReduction;
use crate::{ElasticLimit, Load, Prony, Solver, State};

pub(crate) const H: f64 = 0.02;
pub(crate) const SPACING: f64 = 0.01;
const PATCH_NODES: usize = 9;

pub(crate) struct Block {
    pub(crate) model: Model,
    fixed: Vec<usize>,
    top: Vec<usize>,
    surface: Vec<usize>,
    faces: Vec<[usize; 3]>,
}

fn block() -> Block {
    let mesh = TetMesh::box_grid([4, 2, 2], [0.04, 0.02, H]).unwrap();
    let fixed: Vec<usize> = (0..mesh.n_nodes()).filter(|&a| mesh.points()[a][2] == 0.0).collect();
    let top: Vec<usize> = (0..mesh.n_nodes()).filter(|&a| mesh.points()[a][2] == H).collect();
    let model = Model::builder(mesh, Arc::new(ReducedPolynomial::liver()))
        .viscoelastic(Prony::liver())
        .fix(fixed.clone())
        .build()
        .unwrap();
    let faces = model.mesh().boundary_faces();
    let mut surface: Vec<usize> = faces.iter().flatten().copied().collect();
    surface.sort_unstable();
    surface.dedup();
    Block {
        model,
        fixed,
        top,
        surface,
        faces,
    }
}

/// The static response of the block to a push `f` [N] (down, slightly sideways) at node `a`.
fn response(b: &Block, a: usize, f: f64) -> Vec<f64> {
    let mut builder = Model::builder(b.model.mesh().clone(), Arc::new(ReducedPolynomial::liver()))
        .viscoelastic(Prony::liver())
        .fix(b.fixed.clone());
    builder = builder.load(Load::NodalForce {
        nodes: vec![a],
        force: [0.01 * f, 0.0, f],
        time: Default::default(),
    });
    let model = builder.build().unwrap();
    let mut st = State::new(&model);
    Solver::default()
        .solve_static(&model, &mut st, 2, ElasticLimit::Instantaneous)
        .unwrap();
    st.displacement().to_vec()
}

/// Orthonormal columns (Gram-Schmidt, twice) as a 3n x r row-major basis (also the basis of
/// rom/runtime/newton.rs's test block).
pub(crate) fn orthonormal(cols: &[Vec<f64>]) -> (Vec<f64>, usize) {
    let mut q: Vec<Vec<f64>> = Vec::new();
    for c in cols {
        let mut v = c.clone();
        for _ in 0..2 {
            for qq in &q {
                let d = dot(&v, qq);
                v.iter_mut().zip(qq).for_each(|(x, y)| *x -= d * y);
            }
        }
        let n = norm(&v);
        v.iter_mut().for_each(|x| *x /= n);
        q.push(v);
    }
    let (nd, r) = (q[0].len(), q.len());
    ((0..nd * r).map(|i| q[i % r][i / r]).collect(), r)
}

fn centre_node(b: &Block, x: f64) -> usize {
    let p = b.model.mesh().points();
    *b.top
        .iter()
        .find(|&&a| (p[a][0] - x).abs() < 1e-9 && (p[a][1] - 0.01).abs() < 1e-9)
        .unwrap()
}

/// The five top nodes nearest to node `c`.
fn patch_nodes(b: &Block, c: usize) -> Vec<usize> {
    let p = b.model.mesh().points();
    let mut near = b.top.clone();
    near.sort_by(|&i, &j| {
        let d = |a: usize| (0..3).map(|k| (p[a][k] - p[c][k]).powi(2)).sum::<f64>();
        d(i).total_cmp(&d(j)).then(i.cmp(&j))
    });
    near.truncate(PATCH_NODES);
    near
}

fn patch_runtime(b: &Block, cols: &[Vec<f64>]) -> ReducedRuntime {
    let (basis, r) = orthonormal(cols);
    let (ne, n) = (b.model.mesh().n_tets(), b.model.mesh().n_nodes());
    let hyper = HyperReduction {
        elements: (0..ne).collect(),
        element_weights: vec![1.0; ne],
        nodes: (0..n).collect(),
        node_weights: vec![1.0; n],
    };
    let data = ReducedModelData {
        basis,
        n_modes: r,
        points: b.model.mesh().points().to_vec(),
        surface_nodes: b.surface.clone(),
        surface_triangles: b.faces.clone(),
        fixed: b.fixed.clone(),
        ..Default::default()
    };
    ReducedRuntime::hyper(&b.model, data, &hyper).unwrap()
}

pub(crate) struct Fixture {
    pub(crate) block: Block,
    pub(crate) patched: PatchedRuntime,
    /// The response columns of each patch (before orthonormalisation).
    cols: Vec<Vec<Vec<f64>>>,
    centres: Vec<usize>,
}

fn fixture_with(neighbours: Vec<Vec<usize>>, hysteresis: f64) -> Fixture {
    let b = block();
    let centres: Vec<usize> = [0.01, 0.02, 0.03].iter().map(|&x| centre_node(&b, x)).collect();
    let mut cache: std::collections::HashMap<(usize, i32), Vec<f64>> = Default::default();
    let mut cols = Vec::new();
    for &c in &centres {
        let mut pc = Vec::new();
        for a in patch_nodes(&b, c) {
            for (k, f) in [(0, -0.05), (1, -0.3)] {
                pc.push(cache.entry((a, k)).or_insert_with(|| response(&b, a, f)).clone());
            }
        }
        cols.push(pc);
    }
    let patches: Vec<Arc<ReducedRuntime>> = cols.iter().map(|c| Arc::new(patch_runtime(&b, c))).collect();
    let p = b.model.mesh().points();
    let pts = centres.iter().map(|&c| p[c]).collect();
    let patched = PatchedRuntime::new(patches, pts, SPACING, neighbours, hysteresis).unwrap();
    Fixture {
        block: b,
        patched,
        cols,
        centres,
    }
}

/// The three-patch block (module documentation), every patch the neighbour of the others.
pub(crate) fn fixture() -> Fixture {
    fixture_with(vec![vec![1, 2], vec![0, 2], vec![0, 1]], DEFAULT_HYSTERESIS)
}

fn probe(x: f64, depth: f64, k: f64) -> Probe {
    let radius = 0.005;
    Probe {
        position: [x, 0.01, H + radius - depth],
        radius,
        stiffness: k,
        tail: None,
    }
}

#[test]
fn on_a_patch_centre_the_patched_model_is_that_patch_model() {
    let fx = fixture();
    let rt = &fx.patched;
    let k = rt.default_contact_stiffness();
    let single = rt.patch(1);
    let (mut a, mut b) = (rt.new_state(), single.new_state());
    for i in 0..40 {
        let depth = 2e-3 * ((i + 1) as f64 / 20.0).min(1.0);
        let p = probe(0.02, depth, k);
        let x = rt.step(&mut a, Some(&p), 1e-2).unwrap();
        let y = single.step(&mut b, Some(&p), 1e-2).unwrap();
        assert_eq!(x.patch, 1);
        assert!(!x.switched);
        assert_eq!(x.step, y, "step {i}");
        assert_eq!(a.xi(), b.xi());
    }
    assert!(norm(&b.xi) > 0.0);
    assert_eq!(a.switches(), 0);
}

#[test]
fn the_state_transfer_is_exact_for_a_displacement_in_the_shared_span() {
    let fx = fixture();
    let rt = &fx.patched;
    // patches 0 and 1 share the responses of the two nodes between their centres; one of them:
    let shared: Vec<&Vec<f64>> = fx.cols[0].iter().filter(|c| fx.cols[1].contains(c)).collect();
    assert!(
        shared.len() >= 4,
        "the fixture's neighbouring patches share node responses"
    );
    let (u, r0) = (shared[0], rt.patch(0).n_modes());
    // the patches' whole bases (3n x r row-major)
    let basis = |p: usize| {
        let (pr, r) = (rt.patch(p), rt.patch(p).n_modes());
        let mut v = vec![0.0; 3 * pr.n_nodes() * r];
        for (dof, row) in v.chunks_exact_mut(r).enumerate() {
            pr.basis_row(dof, row);
        }
        v
    };
    let (b0, b1) = (basis(0), basis(1));
    let xi0: Vec<f64> = (0..r0)
        .map(|q| u.iter().enumerate().map(|(i, v)| v * b0[i * r0 + q]).sum())
        .collect();
    let (xi1, err) = rt.transfer(0, &xi0, 1).unwrap();
    assert!(err < 1e-10, "transfer error {err:e} for u in both spans");
    let r1 = rt.patch(1).n_modes();
    let back: Vec<f64> = (0..u.len()).map(|i| dot(&b1[i * r1..(i + 1) * r1], &xi1)).collect();
    let diff: Vec<f64> = back.iter().zip(u.iter()).map(|(a, b)| a - b).collect();
    assert!(norm(&diff) <= 1e-10 * norm(u));
    // and not exact for one that is not: the response at patch 0's far end is not in patch 2
    let only0: &Vec<f64> = fx.cols[0].iter().find(|c| !fx.cols[2].contains(c)).unwrap();
    let xi0: Vec<f64> = (0..r0)
        .map(|q| only0.iter().enumerate().map(|(i, v)| v * b0[i * r0 + q]).sum())
        .collect();
    let (_, err) = rt.transfer(0, &xi0, 2).unwrap();
    assert!(err > 1e-3, "transfer error {err:e} of a response outside the span");
}

/// Slides the probe from x0 to x1 at fixed depth in `n` steps; returns the |F| per step, the
/// patch per step and the transfer errors at the switches.
fn slide(rt: &PatchedRuntime, xs: &[f64], depth: f64) -> (Vec<f64>, Vec<usize>, Vec<f64>, u64) {
    let k = rt.default_contact_stiffness();
    let mut st = rt.new_state();
    let (mut f, mut patch, mut transfer) = (Vec::new(), Vec::new(), Vec::new());
    // press down at the start position first
    for i in 0..10 {
        let p = probe(xs[0], depth * (i + 1) as f64 / 10.0, k);
        rt.step(&mut st, Some(&p), 1e-2).unwrap();
    }
    for &x in xs {
        let out = rt.step(&mut st, Some(&probe(x, depth, k)), 1e-2).unwrap();
        assert!(out.step.converged, "x = {x}: {out:?}");
        f.push(norm(&out.step.probe_force));
        patch.push(out.patch);
        if out.switched {
            transfer.push(out.transfer_error);
        }
    }
    (f, patch, transfer, st.switches())
}

#[test]
fn a_slow_slide_across_patch_boundaries_gives_a_continuous_force_without_chattering() {
    let fx = fixture();
    let rt = &fx.patched;
    let n = 200;
    let xs: Vec<f64> = (0..=n).map(|i| 0.01 + 0.02 * i as f64 / n as f64).collect();
    let (f, patch, transfer, switches) = slide(rt, &xs, 1.5e-3);
    // two boundaries crossed (0 -> 1 -> 2), each once
    assert_eq!(switches, 2, "patches along the slide: {patch:?}");
    assert_eq!((patch[0], patch[n]), (0, 2));
    // The force where the patch switches changes by no more than a bounded fraction of |F|: the
    // change from one 0.1 mm step to the next away from switches sets the scale.
    let fmax = f.iter().fold(0.0f64, |m, v| m.max(*v));
    let mut worst_switch: f64 = 0.0;
    let mut worst_plain: f64 = 0.0;
    for i in 1..f.len() {
        let jump = (f[i] - f[i - 1]).abs() / fmax;
        if patch[i] != patch[i - 1] {
            worst_switch = worst_switch.max(jump);
        } else {
            worst_plain = worst_plain.max(jump);
        }
    }
    eprintln!(
        "slide: force jump at a switch {:.3} % of max |F|, plain steps {:.3} %, transfer errors {transfer:?}",
        100.0 * worst_switch,
        100.0 * worst_plain
    );
    assert!(
        worst_switch <= 0.06,
        "force jump at a switch {:.2} % of max |F| (plain steps: {:.2} %), transfer errors {transfer:?}",
        100.0 * worst_switch,
        100.0 * worst_plain
    );
    assert!(transfer.iter().all(|e| e.is_finite() && *e < 0.2), "{transfer:?}");
    // Jitter of +-1 mm around the boundary between patches 0 and 1 (x = 0.015): at most one switch.
    let xs: Vec<f64> = (0..120).map(|i| 0.015 + 1e-3 * (i as f64 * 0.7).sin()).collect();
    let (_, patch, _, switches) = slide(rt, &xs, 1.5e-3);
    assert!(switches <= 1, "chattering: {switches} switches, patches {patch:?}");
}

/// The mean vertical displacement [m] of nodes `a`, `b` in the state's displacement.
fn mean_w(u: &[f64], a: usize, b: usize) -> f64 {
    0.5 * (u[3 * a + 2] + u[3 * b + 2])
}

/// Held force on the two centre nodes n0, n1 of patches 0 and 1 (0.3 N total, 0.55 / 0.45, then
/// 0.45 / 0.55 from `swap_at` s): the load point moves from n0 to n1, so the model switches from
/// patch 0 to patch 1 mid-hold. Returns the curve of the mean vertical displacement of n0, n1.
fn creep(fx: &Fixture, rt: &PatchedRuntime, swap_at: f64) -> (Vec<f64>, u64) {
    let (n0, n1) = (fx.centres[0], fx.centres[1]);
    let local = |a: usize| fx.block.surface.iter().position(|&s| s == a).unwrap();
    let (i0, i1) = (local(n0), local(n1));
    let s = rt.n_surface();
    let mut st = rt.new_state();
    let mut u = vec![0.0; 3 * rt.n_nodes()];
    let mut curve = Vec::new();
    let dt = 0.05;
    for step in 0..80 {
        let t = (step + 1) as f64 * dt;
        let ramp = (t / 0.2).min(1.0);
        let (w0, w1) = if t > swap_at { (0.45, 0.55) } else { (0.55, 0.45) };
        let mut force = vec![0.0; 3 * s];
        force[3 * i0 + 2] = -0.3 * w0 * ramp;
        force[3 * i1 + 2] = -0.3 * w1 * ramp;
        let out = rt.step_loaded(&mut st, None, Some(&force), dt).unwrap();
        assert!(out.step.converged, "t = {t}: {out:?}");
        rt.displacement(&st, &mut u).unwrap();
        curve.push(mean_w(&u, n0, n1));
    }
    (curve, st.switches())
}

#[test]
fn creep_under_a_held_force_across_a_switch_follows_the_curve_without_the_switch() {
    let fx = fixture();
    let (switched, n_sw) = creep(&fx, &fx.patched, 1.0);
    assert_eq!(n_sw, 1, "one switch mid-hold");
    // the same load history without a switch: patch 0 throughout (hysteresis larger than the
    // distance the load point moves)
    let no_switch = PatchedRuntime::new(
        fx.patched.patches.clone(),
        fx.patched.centres.clone(),
        SPACING,
        vec![vec![1, 2], vec![0, 2], vec![0, 1]],
        1.0,
    )
    .unwrap();
    let (reference, n_ref) = creep(&fx, &no_switch, 1.0);
    assert_eq!(n_ref, 0);
    // without the neighbour histories: the switched-to patch restarts its history at the switch
    let restarted = fixture_with(vec![vec![], vec![], vec![]], DEFAULT_HYSTERESIS);
    let (without, n_wo) = creep(&restarted, &restarted.patched, 1.0);
    assert_eq!(n_wo, 1);
    let scale = reference.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let dev = |c: &[f64]| c.iter().zip(&reference).fold(0.0f64, |m, (a, b)| m.max((a - b).abs())) / scale;
    let (e_ring, e_restart) = (dev(&switched), dev(&without));
    eprintln!(
        "creep: switched {:.3} %, restarted history {:.3} %",
        100.0 * e_ring,
        100.0 * e_restart
    );
    // creep continues after the switch (the curve still grows by the Prony series' slow term)
    let (i_sw, last) = (20, switched.len() - 1);
    assert!(switched[last].abs() > switched[i_sw].abs() * 1.02);
    assert!(
        e_ring <= 0.015,
        "switched curve {:.3} % off the no-switch curve (restarted history: {:.3} %)",
        100.0 * e_ring,
        100.0 * e_restart
    );
    assert!(
        e_ring < 0.5 * e_restart,
        "the neighbour histories must matter: {e_ring:e} vs restarted {e_restart:e}"
    );
}

#[test]
fn bad_patched_models_are_refused_with_a_reason() {
    let fx = fixture();
    let p = fx.patched.patches.clone();
    let c = fx.patched.centres.clone();
    let nb = || vec![vec![1], vec![0], vec![]];
    let msg = |r: Result<PatchedRuntime>| r.unwrap_err().to_string();
    assert!(msg(PatchedRuntime::new(vec![], vec![], SPACING, vec![], 0.25)).contains("at least one patch"));
    assert!(msg(PatchedRuntime::new(p.clone(), c[..2].to_vec(), SPACING, nb(), 0.25)).contains("centres"));
    assert!(msg(PatchedRuntime::new(p.clone(), c.clone(), -1.0, nb(), 0.25)).contains("spacing"));
    assert!(msg(PatchedRuntime::new(p.clone(), c.clone(), SPACING, nb(), 2.0)).contains("hysteresis"));
    assert!(msg(PatchedRuntime::new(
        p.clone(),
        c.clone(),
        SPACING,
        vec![vec![0], vec![], vec![]],
        0.25
    ))
    .contains("the patch itself"));
    assert!(msg(PatchedRuntime::new(
        p.clone(),
        c.clone(),
        SPACING,
        vec![vec![7], vec![], vec![]],
        0.25
    ))
    .contains("out of range"));
    let st = fx.patched.new_state();
    let mut other = PatchedRuntime::new(p, c, SPACING, nb(), 0.25).unwrap().new_state();
    let _ = st;
    assert!(fx
        .patched
        .step(&mut other, None, 1e-3)
        .unwrap_err()
        .to_string()
        .contains("another PatchedRuntime"));
}

#[test]
fn a_patch_basis_that_is_not_orthonormal_is_refused() {
    let fx = fixture();
    let b = &fx.block;
    // the same responses, scaled instead of orthonormalised
    let (basis, r) = orthonormal(&fx.cols[0]);
    let data = ReducedModelData {
        basis: basis.iter().map(|v| 2.0 * v).collect(),
        n_modes: r,
        points: b.model.mesh().points().to_vec(),
        surface_nodes: b.surface.clone(),
        surface_triangles: b.faces.clone(),
        fixed: b.fixed.clone(),
        ..Default::default()
    };
    let (ne, n) = (b.model.mesh().n_tets(), b.model.mesh().n_nodes());
    let hyper = HyperReduction {
        elements: (0..ne).collect(),
        element_weights: vec![1.0; ne],
        nodes: (0..n).collect(),
        node_weights: vec![1.0; n],
    };
    let scaled = Arc::new(ReducedRuntime::hyper(&b.model, data, &hyper).unwrap());
    let err = PatchedRuntime::new(vec![scaled], vec![[0.0; 3]], SPACING, vec![vec![]], 0.25).unwrap_err();
    assert!(err.to_string().contains("not orthonormal"), "{err}");
}

/// Pressed `depth` at x = 0.01 in 10 steps of 10 ms, then the probe jumps to `x` in one step: the
/// jump's step output and the state.
fn press_and_jump(rt: &PatchedRuntime, depth: f64, x: f64) -> (PatchedStepOutput, PatchedState) {
    let k = rt.default_contact_stiffness();
    let mut st = rt.new_state();
    for i in 0..10 {
        let out = rt
            .step(&mut st, Some(&probe(0.01, depth * (i + 1) as f64 / 10.0, k)), 1e-2)
            .unwrap();
        assert!(out.step.converged, "press step {i}: {out:?}");
    }
    let out = rt.step(&mut st, Some(&probe(x, depth, k)), 1e-2).unwrap();
    (out, st)
}

#[test]
fn a_switch_whose_newton_updates_invert_an_element_is_rescued_by_the_line_search() {
    // Pressed 3.5 mm at patch 0's centre, then the probe jumps 10.5 mm to just past patch 1's
    // centre: from the transferred state the new patch's full Newton updates fail (before the
    // line search the switch was refused, and the old patch's step then inverted an element too:
    // unconverged, |F| at the 20 N bound). Now the switch succeeds and lands on patch 1's equilibrium: the same force as
    // patch 1 alone (a one-patch model) stepped along the same path, whose state has the same
    // history of the same load, to the Newton tolerance's scale.
    let fx = fixture();
    let (out, st) = press_and_jump(&fx.patched, 3.5e-3, 0.0205);
    assert!(out.switched && !out.switch_refused && out.patch == 1, "{out:?}");
    assert!(out.step.converged && !out.step.fallback, "{out:?}");
    assert!(st.xi().iter().all(|v| v.is_finite()));
    let alone = PatchedRuntime::new(
        vec![fx.patched.patches[1].clone()],
        vec![fx.patched.centres()[1]],
        SPACING,
        vec![vec![]],
        DEFAULT_HYSTERESIS,
    )
    .unwrap();
    let (own, _) = press_and_jump(&alone, 3.5e-3, 0.0205);
    // (its own contact rounds may end unsettled, which flags the step; its force is bounded)
    assert!(!own.step.force_limited && own.step.residual.is_finite(), "{own:?}");
    let (f, f_own) = (norm(&out.step.probe_force), norm(&own.step.probe_force));
    eprintln!(
        "rescued switch: |F| = {f:.4} N, patch 1 alone {f_own:.4} N, transfer error {:.3}",
        out.transfer_error
    );
    assert!(
        f > 0.1 && (f - f_own).abs() <= 0.05 * f_own,
        "|F| = {f} N, patch 1 alone {f_own} N"
    );
    // A sudden 4 mm jump at 4 mm depth within patch 0 (no switch): the full Newton update of the
    // jump's step inverted an element before the line search (unconverged, |F| at the bound).
    let (out, _) = press_and_jump(&fx.patched, 4e-3, 0.014);
    assert!(
        !out.switched && out.step.converged && !out.step.force_limited,
        "{out:?}"
    );
}

#[test]
fn after_the_tool_is_lifted_the_free_steps_converge_and_the_dent_creeps_back() {
    // Pressed 2.5 mm at patch 1's centre (10 steps of 10 ms), held 40 steps, then stepped without
    // a probe. The last contact iteration's rank-one term once stayed in the Newton solve of the
    // free steps: every free step contracted only linearly (about 1/15 per iteration), ran out of
    // iterations unconverged and went back to its start, so the organ stayed dented for good.
    let fx = fixture();
    let rt = &fx.patched;
    let k = rt.default_contact_stiffness();
    let mut st = rt.new_state();
    for i in 0..50 {
        let depth = 2.5e-3 * ((i + 1) as f64 / 10.0).min(1.0);
        let out = rt.step(&mut st, Some(&probe(0.02, depth, k)), 1e-2).unwrap();
        assert!(out.step.converged && out.patch == 1, "press step {i}: {out:?}");
    }
    let pressed = norm(st.xi());
    let mut sizes = Vec::new();
    let mut iterations = Vec::new();
    for i in 0..40 {
        let out = rt.step(&mut st, None, 1e-2).unwrap();
        assert!(out.step.converged && !out.step.error_flag, "free step {i}: {out:?}");
        iterations.push(out.step.iterations);
        sizes.push(norm(st.xi()));
    }
    eprintln!(
        "lifted: |xi| {pressed:.4e} pressed, {:.4e} after the first free step, {:.4e} after 40; iterations {iterations:?}",
        sizes[0], sizes[39]
    );
    // The elastic part springs back at once, the viscous part creeps back: |xi| falls every step.
    assert!(
        sizes[0] < 0.8 * pressed,
        "no instantaneous recovery: {:e} of {pressed:e}",
        sizes[0]
    );
    for (i, w) in sizes.windows(2).enumerate() {
        assert!(
            w[1] < w[0],
            "free step {}: |xi| {:e} -> {:e} (no creep recovery)",
            i + 1,
            w[0],
            w[1]
        );
    }
    assert!(
        sizes[39] < 0.9 * sizes[0],
        "the dent does not creep back: {:e} -> {:e}",
        sizes[0],
        sizes[39]
    );
    // A few iterations per free step (most of them with the kept tangent), far from the two
    // attempts of 12 of a step that does not converge.
    let first = iterations[0];
    let most = iterations[1..].iter().copied().max().unwrap();
    assert!(first <= 12 && most <= 8, "free-step iterations {iterations:?}");
}

#[test]
fn the_force_first_step_gives_the_states_and_outputs_of_the_whole_step_bit_for_bit() {
    // Pressed 3 mm at the first centre, held, slid over both boundaries (switches, neighbour
    // histories carried), held, then lifted (free steps while the dent creeps back): the whole
    // step on one state; on another the force part (`step_force`), with the rest run by
    // `finish_step` at every other step and by the next step itself otherwise.
    let fx = fixture();
    let rt = &fx.patched;
    let k = rt.default_contact_stiffness();
    let (mut whole, mut split) = (rt.new_state(), rt.new_state());
    let mut schedule: Vec<Option<Probe>> = (0..10)
        .map(|i| Some(probe(0.01, 3e-3 * (i + 1) as f64 / 10.0, k)))
        .collect();
    schedule.extend((0..5).map(|_| Some(probe(0.01, 3e-3, k))));
    schedule.extend((0..=20).map(|i| Some(probe(0.01 + 0.02 * i as f64 / 20.0, 3e-3, k))));
    schedule.extend((0..5).map(|_| Some(probe(0.03, 3e-3, k))));
    schedule.extend((0..10).map(|_| None));
    let mut deferred = 0;
    for (i, p) in schedule.iter().enumerate() {
        let a = rt.step(&mut whole, p.as_ref(), 1e-2).unwrap();
        let b = rt.step_force(&mut split, p.as_ref(), 1e-2).unwrap();
        assert!(!whole.step_pending() && split.step_pending(), "step {i}");
        assert_eq!(a, b, "step {i}: the outputs");
        assert_eq!(
            whole.xi(),
            split.xi(),
            "step {i}: xi is the step's end before the rest runs"
        );
        // What was left is real work: the neighbours' histories are not yet at the step's end.
        if let Some(&j) = rt.neighbours(split.active_patch()).first() {
            assert_ne!(whole.patch_state(j), split.patch_state(j), "step {i}: neighbour {j}");
        }
        if i % 2 == 0 {
            rt.finish_step(&mut split).unwrap();
            assert_eq!(whole, split, "step {i}: the states after finish_step");
            deferred += 1;
        }
    }
    rt.finish_step(&mut split).unwrap();
    assert_eq!(whole, split, "the states at the end");
    assert!(whole.switches() >= 2 && deferred > 20, "{} switches", whole.switches());
}

#[test]
fn on_a_patch_model_the_kept_tangent_newton_reaches_the_full_newton_state_pressed_and_free() {
    // The middle patch alone (its tangents' pressure part from the packed symmetric tensor):
    // pressed 3 mm at its centre over 10 steps, held, lifted off; the modified Newton (kept
    // tangents) against full Newton (a fresh tangent every iteration), same tolerance.
    let fx = fixture();
    let rt = fx.patched.patch(1);
    assert!(
        matches!(rt.operator(), Operator::Hyper(h) if !h.node_polynomial()),
        "the fixture's patch must take its node part from the patch elements (the packed tensor's case)"
    );
    let k = fx.patched.default_contact_stiffness();
    let (mut fast, mut full) = (rt.new_state(), rt.new_state());
    fn tangents(st: &mut RomState) -> &mut crate::rom::TangentCache {
        match &mut st.op {
            OperatorState::Hyper(h) => h.tangent_cache_mut(),
            OperatorState::Linear(_) => unreachable!("a hyper-reduced patch"),
        }
    }
    tangents(&mut full).set_reuse(false);
    let (mut pressed, mut free) = (0, 0);
    for i in 0..40 {
        let p = (i < 25).then(|| probe(0.02, 3e-3 * ((i + 1) as f64 / 10.0).min(1.0), k));
        let a = rt.step(&mut fast, p.as_ref(), 1e-2).unwrap();
        let b = rt.step(&mut full, p.as_ref(), 1e-2).unwrap();
        assert!(a.converged && b.converged, "step {i}: {a:?} / {b:?}");
        let scale = norm(&full.xi).max(1e-12);
        let d: Vec<f64> = fast.xi.iter().zip(&full.xi).map(|(x, y)| x - y).collect();
        assert!(
            norm(&d) <= 1e-8 * scale,
            "step {i}: xi differs by {:.1e} relative",
            norm(&d) / scale
        );
        let f = norm(&b.probe_force);
        let df: Vec<f64> = a.probe_force.iter().zip(&b.probe_force).map(|(x, y)| x - y).collect();
        assert!(
            norm(&df) <= 1e-7 * f.max(1e-6),
            "step {i}: force {:?} vs {:?}",
            a.probe_force,
            b.probe_force
        );
        if p.is_some() && b.contacts > 0 {
            pressed += 1;
        } else if p.is_none() {
            free += 1;
        }
    }
    assert!(pressed >= 20 && free == 15 && norm(&full.xi) > 0.0);
    let (nf, nn) = (tangents(&mut fast).evaluations(), tangents(&mut full).evaluations());
    assert!(nf * 2 < nn, "kept-tangent evaluations {nf} against full Newton's {nn}");
}
