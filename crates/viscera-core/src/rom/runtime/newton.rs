//! The reduced Newton stage: R(xi) = f_r(xi) - g - B^T f_contact(xi) = 0 with the operator's tangent
//! plus the frozen contact's rank-one terms (symmetric positive definite), warm started at xi^n.
//!
//! For operators that keep their tangent ([`ReducedOperator::tangent_cache`], the hyper-reduced
//! one, whose tangent costs several force evaluations) this is a modified Newton method: the
//! residual is exact at every iterate, but the operator part of the iteration matrix is the last
//! fresh tangent (of an earlier iterate or step) while the iteration contracts by at least
//! [`CONTRACTION_MAX`] per iteration (and within the first half of the iteration budget); otherwise, or if the kept matrix is not positive definite or
//! an iterate inverts an element, or the residual grew after a kept-tangent update (which is then
//! undone), the next iteration evaluates a fresh tangent. The contact terms
//! are always the current ones. The iteration stops on full Newton's test, |d xi| <= rtol |xi|
//! (|xi| floored at 1e-3 of the model's size, so a state at rest converges),
//! or, with a kept tangent and an observed contraction rho = |d xi_k| / |d xi_{k-1}| < 1/10, when
//! the bound on the error left, rho / (1 - rho) |d xi_k|, is below rtol |xi|: either way the
//! converged xi agrees with full Newton's to the tolerance.

use super::*;

/// Largest contraction |d xi_k| / |d xi_{k-1}| accepted with a kept tangent: 1/10 (a slower
/// modified iteration costs more force evaluations than a fresh tangent saves).
pub(crate) const CONTRACTION_MAX: f64 = 0.1;

/// Most halvings of the updates in one Newton call ([`ReducedRuntime::newton`]'s line search):
/// 2^-12 of an update is below any tolerance a caller sets relative to the state.
pub(crate) const MAX_BACKTRACKS: usize = 12;

impl ReducedRuntime {
    /// True if the operator state holds a kept tangent to reuse.
    fn keeps_tangent(&self, op: &mut OperatorState) -> bool {
        self.operator.tangent_cache(op).is_some_and(|c| c.tangent().is_some())
    }

    /// Newton on R(xi) = f_r(xi) - g - sum_i B_i^T f_i(xi) over the contact candidates, from the
    /// current xi, with Jacobian K_r + sum_i B_i^T K_i B_i (K_r fresh or kept, see the module
    /// documentation). Returns (iterations, converged, |R| at the last evaluation). If an iterate
    /// inverts an element of the operator with a fresh tangent, xi goes back to the start of the
    /// step and the step reports not converged.
    ///
    /// Line search: a fresh-tangent update whose iterate inverts a sampled element (J <= 0) or
    /// makes |R| grow is halved (backtracking, at most [`MAX_BACKTRACKS`] halvings per call, not
    /// counted as iterations), so that a start far from equilibrium (a state just transferred
    /// from another patch, [`super::PatchedRuntime`]) does not end the step. When the fresh tangent
    /// is not positive definite (a state outside what the operator was trained on), the update
    /// uses the tangent at rest K_r(0) plus the contact (SPD) and is searched the same way; it
    /// never ends the iteration by itself (the next one evaluates a fresh tangent). A converged
    /// iteration never takes a halved step, so the converged xi is the one without the search.
    pub(super) fn newton(&self, state: &mut RomState, probe: Option<&Probe>) -> (usize, bool, f64) {
        let r = self.r;
        let RomState { xi, work: w, op, .. } = state;
        let mut residual = 0.0;
        // A fresh tangent unless the operator keeps one.
        let mut fresh = !self.keeps_tangent(op);
        let mut last_step = f64::INFINITY;
        // |R| before the last update taken with a kept tangent (infinite: none to check).
        let mut checked_residual = f64::INFINITY;
        // The line search on the last fresh update (w.update): its fraction taken and |R| before it.
        let mut search: Option<(f64, f64)> = None;
        let mut backtracks = 0;
        let mut it = 0;
        while it < self.max_iterations {
            it += 1;
            // R = f_r(xi) - g, J = K_r (fresh, then kept; or the kept one)
            let reused = !fresh;
            let evaluated = if reused {
                self.operator.force(op, xi, &mut w.res).map(|()| {
                    let kept = self.operator.tangent_cache(op).and_then(|c| c.tangent());
                    w.jac.copy_from_slice(kept.expect("a kept tangent"));
                })
            } else {
                self.operator
                    .force_and_tangent(op, xi, &mut w.res, &mut w.jac)
                    .map(|()| {
                        if let Some(c) = self.operator.tangent_cache(op) {
                            c.store(&w.jac);
                        }
                    })
            };
            if evaluated.is_ok() {
                for (res, g) in w.res.iter_mut().zip(&w.g) {
                    *res -= g;
                }
                // contact: R -= B^T f, J += B^T K B. The rank-one term of the solve is this
                // iteration's or none: one left from an earlier step's contact (a free step after
                // the tool is lifted) would bend every update and make Newton merely linear.
                w.rank_one_c = 0.0;
                if let Some(p) = probe {
                    self.add_contact(w, xi, p);
                }
                residual = norm(&w.res);
            }
            // Back along the last fresh update while its iterate inverts an element or |R| grew.
            if let Some((alpha, before)) = search {
                if (evaluated.is_err() || residual > before) && backtracks < MAX_BACKTRACKS {
                    backtracks += 1;
                    let half = 0.5 * alpha;
                    for (x, d) in xi.iter_mut().zip(&w.update) {
                        *x -= half * d;
                    }
                    search = Some((half, before));
                    it -= 1;
                    continue;
                }
            }
            search = None;
            // A kept-tangent update whose iterate inverts an element or makes the residual grow
            // is undone; a fresh tangent follows.
            if (evaluated.is_err() || residual > checked_residual) && checked_residual.is_finite() {
                if let Some(c) = self.operator.tangent_cache(op) {
                    for (x, d) in xi.iter_mut().zip(&c.update) {
                        *x -= d;
                    }
                }
                checked_residual = f64::INFINITY;
                fresh = true;
                last_step = f64::INFINITY;
                continue;
            }
            checked_residual = f64::INFINITY;
            if evaluated.is_err() {
                // The first iterate of the call, or one the line search could not rescue, inverted
                // an element: start the step again with fresh tangents.
                xi.copy_from_slice(&w.xi_start);
                if reused {
                    fresh = true;
                    last_step = f64::INFINITY;
                    continue;
                }
                return (it, false, f64::INFINITY);
            }
            // J dxi = -R (J is SPD: K_r plus positive semi-definite contact terms)
            let mut rest = false;
            if !cholesky(&mut w.jac, r) {
                if reused {
                    fresh = true;
                    last_step = f64::INFINITY;
                    continue;
                }
                // The fresh tangent is indefinite: the rest tangent K_r(0) plus the contact.
                w.update.copy_from_slice(&w.res);
                w.jac.copy_from_slice(&self.k_r);
                if let Some(p) = probe {
                    self.add_contact(w, xi, p);
                }
                w.res.copy_from_slice(&w.update);
                if !cholesky(&mut w.jac, r) {
                    return (it, false, residual);
                }
                rest = true;
            }
            for v in w.res.iter_mut() {
                *v = -*v;
            }
            self.solve_contact_newton(w);
            for (x, d) in xi.iter_mut().zip(&w.res) {
                *x += d;
            }
            let step = norm(&w.res);
            // With a kept tangent the iteration is linear, e_k <= rho / (1 - rho) |d xi_k| with the
            // observed contraction rho: that bound on the error left must meet the tolerance.
            let rho = step / last_step;
            let left = if reused && last_step.is_finite() && rho < CONTRACTION_MAX {
                rho / (1.0 - rho) * step
            } else {
                step
            };
            if !rest && (step == 0.0 || step.min(left) <= self.rtol * norm(xi).max(self.xi_floor)) {
                return (it, true, residual);
            }
            if !reused {
                w.update.copy_from_slice(&w.res);
                search = Some((1.0, residual));
            }
            if reused {
                if let Some(c) = self.operator.tangent_cache(op) {
                    c.update.copy_from_slice(&w.res);
                    checked_residual = residual;
                }
            }
            // Keep the tangent while the iteration contracts fast enough (always try it once), and
            // never let the modified iteration use up the second half of the iteration budget.
            fresh =
                rest || !self.keeps_tangent(op) || step > CONTRACTION_MAX * last_step || 2 * it >= self.max_iterations;
            last_step = if rest { f64::INFINITY } else { step };
        }
        (self.max_iterations, false, residual)
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::material::ReducedPolynomial;
    use crate::mesh::TetMesh;
    use crate::rom::TangentCache;
    use crate::{ElasticLimit, Load, Prony, Solver, State};

    const L: f64 = 0.03;

    /// A 3 x 3 x 2 cm liver block (T4ANP, Prony series), fixed at z = 0, with a hyper-reduced
    /// runtime on every entity and a basis of full static responses to point pushes on its top face.
    fn block_runtime() -> ReducedRuntime {
        let mesh = TetMesh::box_grid([3, 3, 2], [L, L, 0.02]).unwrap();
        let fixed: Vec<usize> = (0..mesh.n_nodes()).filter(|&a| mesh.points()[a][2] == 0.0).collect();
        let top: Vec<usize> = (0..mesh.n_nodes()).filter(|&a| mesh.points()[a][2] == 0.02).collect();
        let build = |loads: Vec<Load>| {
            let mut b = Model::builder(mesh.clone(), Arc::new(ReducedPolynomial::liver()))
                .viscoelastic(Prony::liver())
                .fix(fixed.clone());
            for l in loads {
                b = b.load(l);
            }
            b.build().unwrap()
        };
        let mut responses: Vec<Vec<f64>> = Vec::new();
        for (k, &a) in top.iter().enumerate().filter(|(k, _)| k % 3 == 0) {
            let f = if k % 2 == 0 { -0.05 } else { -0.3 };
            let model = build(vec![Load::NodalForce {
                nodes: vec![a],
                force: [0.01 * f, 0.0, f],
                time: Default::default(),
            }]);
            let mut st = State::new(&model);
            Solver::default()
                .solve_static(&model, &mut st, 2, ElasticLimit::Instantaneous)
                .unwrap();
            responses.push(st.displacement().to_vec());
        }
        let (basis, r) = crate::rom::runtime::patched::tests::orthonormal(&responses);
        let model = build(vec![]);
        let faces = model.mesh().boundary_faces();
        let mut surface: Vec<usize> = faces.iter().flatten().copied().collect();
        surface.sort_unstable();
        surface.dedup();
        let (ne, n) = (model.mesh().n_tets(), model.mesh().n_nodes());
        let hyper = HyperReduction {
            elements: (0..ne).collect(),
            element_weights: vec![1.0; ne],
            nodes: (0..n).collect(),
            node_weights: vec![1.0; n],
        };
        let data = ReducedModelData {
            basis,
            n_modes: r,
            points: model.mesh().points().to_vec(),
            surface_nodes: surface,
            surface_triangles: faces,
            fixed,
            ..Default::default()
        };
        ReducedRuntime::hyper(&model, data, &hyper).unwrap()
    }

    fn cache(state: &mut RomState) -> &mut TangentCache {
        match &mut state.op {
            OperatorState::Hyper(s) => s.tangent_cache_mut(),
            OperatorState::Linear(_) => panic!("not a hyper-reduced state"),
        }
    }

    #[test]
    fn kept_tangent_newton_converges_to_the_full_newton_xi() {
        let rt = block_runtime();
        let k = rt.default_contact_stiffness();
        let (mut fast, mut full) = (rt.new_state(), rt.new_state());
        cache(&mut full).set_reuse(false);
        // Pushed 2 mm in 20 steps, held 30, released in 20 (tool lifted clear of the surface).
        let depth = |i: usize| match i {
            0..20 => 2e-3 * (i + 1) as f64 / 20.0,
            20..50 => 2e-3,
            _ => 2e-3 * (1.0 - (i - 49) as f64 / 15.0),
        };
        let mut worst: f64 = 0.0;
        for i in 0..70 {
            let probe = Probe {
                position: [0.4 * L, 0.55 * L, 0.02 + 0.005 - depth(i)],
                radius: 0.005,
                stiffness: k,
                tail: None,
            };
            let a = rt.step(&mut fast, Some(&probe), 1e-3).unwrap();
            let b = rt.step(&mut full, Some(&probe), 1e-3).unwrap();
            assert!(a.converged && b.converged, "step {i}: {a:?} / {b:?}");
            let diff: Vec<f64> = fast.xi.iter().zip(&full.xi).map(|(x, y)| x - y).collect();
            let scale = norm(&full.xi).max(1e-12);
            worst = worst.max(norm(&diff) / scale);
            assert!(
                norm(&diff) <= 1e-8 * scale,
                "step {i}: xi differs by {:.2e} relative",
                norm(&diff) / scale
            );
            assert!((a.probe_force[2] - b.probe_force[2]).abs() <= 1e-7 * b.probe_force[2].abs().max(1e-6));
        }
        assert!(
            depth(69) < 0.0 && norm(&full.xi) > 0.0,
            "released: the tool is clear, the organ recovers by creep"
        );
        // The fast path must actually have kept tangents (far fewer evaluations than iterations).
        let (nf, nn) = (cache(&mut fast).evaluations(), cache(&mut full).evaluations());
        assert!(
            nf * 2 < nn,
            "kept-tangent evaluations {nf} vs full Newton {nn} (worst diff {worst:.1e})"
        );
    }

    #[test]
    fn an_unconverged_kept_tangent_step_is_flagged() {
        let rt = block_runtime().with_newton(1, 1e-12).unwrap();
        let k = rt.default_contact_stiffness();
        let mut st = rt.new_state();
        let probe = |d: f64| Probe {
            position: [0.5 * L, 0.5 * L, 0.02 + 0.005 - d],
            radius: 0.005,
            stiffness: k,
            tail: None,
        };
        // The first step makes and keeps a tangent; the next ones reuse it and cannot converge in one iteration.
        rt.step(&mut st, Some(&probe(1e-3)), 1e-3).unwrap();
        let out = rt.step(&mut st, Some(&probe(3e-3)), 1e-3).unwrap();
        assert!(cache(&mut st).tangent().is_some());
        assert!(!out.converged && out.error_flag && out.fallback, "{out:?}");
        assert!(st.xi.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn a_state_at_rest_converges_at_once_without_a_probe() {
        // |xi| = 0 must not make the relative test unreachable (it once ran every idle step to the
        // iteration limit and flagged it).
        let rt = block_runtime();
        let mut st = rt.new_state();
        for i in 0..20 {
            let out = rt.step(&mut st, None, 1e-3).unwrap();
            assert!(out.converged && out.iterations <= 2, "idle step {i}: {out:?}");
            assert!(!out.error_flag, "idle step {i} flagged: {out:?}");
        }
        assert!(
            norm(&st.xi) <= 1e-12,
            "the organ stays at rest: |xi| = {:e}",
            norm(&st.xi)
        );
    }

    #[test]
    fn a_free_step_after_a_press_depends_on_the_state_not_on_the_last_steps_scratch() {
        // Pressed 2 mm (10 steps of 10 ms), held 20, then stepped without a probe (the tool lifted
        // off), from the state and from a copy whose scratch is new: the same step, bit for bit.
        // The last contact iteration's rank-one term once stayed in the Newton solve of the free
        // steps; on the liver's patch models (K_r with eigenvalues near 1, which do not shrink
        // it) it bent every update: the free steps contracted linearly, ended unconverged and went
        // back to their start, and the organ stayed dented for good.
        let rt = block_runtime();
        let k = rt.default_contact_stiffness();
        let mut a = rt.new_state();
        for i in 0..30 {
            let p = Probe {
                position: [0.5 * L, 0.5 * L, 0.02 + 0.005 - 2e-3 * ((i + 1) as f64 / 10.0).min(1.0)],
                radius: 0.005,
                stiffness: k,
                tail: None,
            };
            assert!(rt.step(&mut a, Some(&p), 1e-2).unwrap().converged, "press step {i}");
        }
        assert!(a.work.rank_one_c != 0.0, "the press must leave a rank-one contact term");
        let mut b = a.clone();
        b.work = rt.new_state().work;
        let pressed = norm(&a.xi);
        for i in 0..5 {
            let (x, y) = (
                rt.step(&mut a, None, 1e-2).unwrap(),
                rt.step(&mut b, None, 1e-2).unwrap(),
            );
            assert!(x.converged && !x.error_flag, "free step {i}: {x:?}");
            assert_eq!(x, y, "free step {i}");
            assert_eq!(a.xi, b.xi, "free step {i}");
        }
        assert!(
            norm(&a.xi) < 0.8 * pressed,
            "the dent springs back: |xi| {:e} of {pressed:e}",
            norm(&a.xi)
        );
    }

    #[test]
    fn the_force_first_step_gives_the_states_of_the_whole_step_bit_for_bit() {
        // Pressed 2 mm, held (creep), lifted: the whole step against `step_force` with the QLV
        // commit run by `finish_step` at every third step and by the next step otherwise.
        let rt = block_runtime();
        let k = rt.default_contact_stiffness();
        let (mut whole, mut split) = (rt.new_state(), rt.new_state());
        for i in 0..40 {
            let p = (i < 30).then(|| Probe {
                position: [0.5 * L, 0.5 * L, 0.02 + 0.005 - 2e-3 * ((i + 1) as f64 / 10.0).min(1.0)],
                radius: 0.005,
                stiffness: k,
                tail: None,
            });
            let a = rt.step(&mut whole, p.as_ref(), 1e-2).unwrap();
            let b = rt.step_force(&mut split, p.as_ref(), 1e-2).unwrap();
            assert_eq!(a, b, "step {i}");
            assert!(split.step_pending() && !whole.step_pending());
            assert_ne!(
                whole.op, split.op,
                "step {i}: the QLV commit is left for after the force"
            );
            if i % 3 == 0 {
                rt.finish_step(&mut split).unwrap();
                assert_eq!(whole, split, "step {i}");
            }
        }
        rt.finish_step(&mut split).unwrap();
        assert_eq!(whole, split);
    }
}
