//! One implicit step solved by Newton-Raphson:
//!   R(u) = f_int(u) [+ M a(u) + C v(u)] - f_ext(t) = 0 on the free dofs,
//! with a tangent predictor for prescribed displacements, a projection line search, and
//! inversion back-tracking. The drivers in `analysis` cut the step back when it fails.

use std::time::Instant;

use crate::assembly::global::{add_patch_coupling, evaluate, evaluate_split, Evaluation, Visc};
use crate::error::{Error, Result};
use crate::interaction::{Interaction, ProbeContact};
use crate::material::Mat3;
use crate::model::Model;
use crate::params::{DynamicParams, ElasticLimit, NewtonParams};
use crate::solver::augmented::{add_coupling_diagonal, subtract_coupling_product, AnpSolve, AugmentedSolver};
use crate::solver::linear::{LinearSolver, Timings};
use crate::state::State;

/// What one converged step did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StepInfo {
    /// Newton iterations (linear solves).
    pub iterations: usize,
    /// Free-dof residual norm after each evaluation \[N\].
    pub residuals: Vec<f64>,
}

/// How the step treats viscoelasticity.
#[derive(Debug, Clone, Copy)]
pub(crate) enum ViscMode {
    /// Elastic response, no history (static analyses).
    Elastic(ElasticLimit),
    /// QLV with this viscous time increment [s] (0 for an instantaneous step).
    History { dt: f64 },
}

/// Newmark data of a dynamic step.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Dyn {
    pub dt: f64,
    pub params: DynamicParams,
}

/// Target of one step.
#[derive(Debug, Clone, Copy)]
pub(crate) struct StepTarget {
    /// Time at the end of the step [s].
    pub t: f64,
    /// Load multiplier at the end of the step.
    pub lambda: f64,
    pub visc: ViscMode,
    pub dynamic: Option<Dyn>,
}

/// The solver workspace: scratch buffers, the reusable factorisation, timings. It holds no model
/// data and can be dropped at any time; one solver serves one model (it checks).
#[derive(Debug, Default)]
pub struct Solver {
    /// Newton settings.
    pub params: NewtonParams,
    pub(crate) eval: Evaluation,
    pub(crate) lin: LinearSolver,
    pub(crate) trial: Evaluation,
    f_ext: Vec<f64>,
    s_hist: Vec<Mat3>,
    /// Consistent mass and initial stiffness values (dynamics only), on the model pattern.
    pub(crate) mass: Vec<f64>,
    pub(crate) k0: Vec<f64>,
    model_id: Option<u64>,
    x_scale: f64,
    kdiag_max: f64,
    /// Displacements at which `eval` was computed, when it is a purely elastic evaluation (no
    /// viscous history) with tangent: a step starting there reuses it instead of assembling
    /// again (static load stepping starts each increment where the last one converged).
    eval_u: Option<Vec<f64>>,
    /// How T4ANP systems are solved; None: [`AnpSolve::from_env`].
    anp_solve: Option<AnpSolve>,
    /// The augmented T4ANP solver (built on first use for the bound model).
    pub(crate) augmented: Option<AugmentedSolver>,
}

impl Solver {
    /// A solver with the given Newton settings.
    pub fn new(params: NewtonParams) -> Self {
        Self {
            params,
            ..Default::default()
        }
    }

    /// Accumulated per-phase wall-clock timings.
    pub fn timings(&self) -> Timings {
        self.lin.timings
    }

    /// Chooses how the Newton systems of a T4ANP model are solved (default
    /// [`AnpSolve::from_env`]); the converged answers are the same either way.
    pub fn set_anp_solve(&mut self, mode: AnpSolve) {
        self.anp_solve = Some(mode);
    }

    /// Resets the accumulated timings.
    pub fn reset_timings(&mut self) {
        self.lin.timings = Timings::default();
    }

    /// Drops everything derived from another model (factorisation, mass, buffers).
    pub(crate) fn bind(&mut self, model: &Model) {
        let id = model.id;
        if self.model_id != Some(id) {
            let (params, anp_solve) = (self.params, self.anp_solve);
            *self = Solver::new(params);
            self.anp_solve = anp_solve;
            self.model_id = Some(id);
        }
    }

    /// Solves one step from the converged `state` to `target`; on success `u` holds the new
    /// displacements and `self.eval` the evaluation there. `state` itself is not modified.
    /// `extra` adds its nodal force to f_ext and its probe contact to the residual and tangent
    /// (see `crate::interaction`).
    pub(crate) fn newton(
        &mut self,
        model: &Model,
        state: &State,
        target: StepTarget,
        extra: Option<&Interaction>,
        u: &mut Vec<f64>,
    ) -> Result<StepInfo> {
        self.params.validate()?;
        let n = model.n_dofs();
        let fp = &model.free;
        // Viscous step data.
        let visc_gamma = match (target.visc, model.prony.as_ref()) {
            (ViscMode::History { dt }, Some(p)) => {
                let coeffs: Vec<(f64, f64)> = p.coefficients(dt).collect();
                let nk = coeffs.len();
                self.s_hist.clear();
                self.s_hist.extend((0..model.mesh.n_tets()).map(|e| {
                    let mut s = Mat3::zeros();
                    for (k, (a, b)) in coeffs.iter().enumerate() {
                        s += state.h[e * nk + k] * *a - state.s_elastic[e] * *b;
                    }
                    s
                }));
                Some(p.gamma(dt))
            }
            (ViscMode::Elastic(ElasticLimit::LongTerm), Some(p)) => {
                self.s_hist.clear();
                self.s_hist.resize(model.mesh.n_tets(), Mat3::zeros());
                Some(p.g_inf())
            }
            _ => None,
        };
        let visc = visc_gamma.map(|gamma| Visc {
            gamma,
            s_hist: &self.s_hist,
        });

        self.f_ext.resize(n, 0.0);
        model.external_force(target.t, target.lambda, &mut self.f_ext);
        if let Some(x) = extra.filter(|x| !x.force.is_empty()) {
            for (f, g) in self.f_ext.iter_mut().zip(&x.force) {
                *f += g;
            }
        }
        let contact = extra.and_then(|x| x.contact.as_ref());
        // Evaluations that include contact tangents are not the model's alone: never cached.
        let cacheable = visc.is_none() && contact.is_none();

        // Newmark constants: a = c0 (u - u_n) - c1 v_n - c2 a_n;  v = v_n + dt((1-g) a_n + g a).
        let newmark = target.dynamic.map(|d| {
            let (c0, c1, c2) = d.params.newmark_coefficients(d.dt);
            (c0, c1, c2, d.params.gamma, d.dt, d.params)
        });

        // T4ANP through the augmented system (`solver::augmented`): the patch coupling is kept
        // factored. Static and quasi-static steps without probe contact only: the dynamic
        // tangent's stiffness-proportional damping and the contact tangent are added on the
        // model's pattern, which the augmented form would have to re-derive.
        let split = model.anp.is_some()
            && newmark.is_none()
            && contact.is_none()
            && self.anp_solve.unwrap_or_else(AnpSolve::from_env) == AnpSolve::Augmented;

        // Start from the last converged displacements; the predictor applies prescribed values.
        u.clear();
        u.extend_from_slice(&state.u);
        let mut u_pres = state.u.clone();
        model.prescribe(target.t, target.lambda, &mut u_pres);
        let du_c: Vec<f64> = (0..n)
            .map(|d| if model.constrained[d] { u_pres[d] - u[d] } else { 0.0 })
            .collect();
        let has_du_c = du_c.iter().any(|&x| x != 0.0);

        let reusable = cacheable
            && self.eval_u.as_deref() == Some(&u[..])
            && self.eval.anp_split == split
            && self.eval.k.len()
                == if split {
                    model.solver_form_pattern().nnz()
                } else {
                    model.nnz()
                };
        if !reusable {
            self.eval_u = None;
            let t_asm = Instant::now();
            evaluate_tangent(model, u, visc, split, target.t, &mut self.eval)?;
            self.lin.timings.assembly += t_asm.elapsed().as_secs_f64();
            self.lin.timings.assembly_passes += 1;
            self.lin.timings.assembly_parallel_passes += usize::from(self.eval.parallel);
            if cacheable {
                self.eval_u = Some(u.clone());
            }
        }
        self.x_scale = model.mesh.points().iter().flatten().fold(0.0f64, |a, b| a.max(b.abs()))
            + u.iter().fold(0.0f64, |a, b| a.max(b.abs()));
        // Diagonal of the full tangent (with the patch coupling of a split evaluation).
        let mut coupling_diag = Vec::new();
        if self.eval.anp_split {
            coupling_diag.resize(n, 0.0);
            add_coupling_diagonal(model, &self.eval.anp_g, &self.eval.anp_d, &mut coupling_diag);
        }
        // The pattern `self.eval.k` is on (the 1-ring element part of a split evaluation).
        let k_pattern = if self.eval.anp_split {
            model.solver_form_pattern()
        } else {
            &model.pattern
        };
        self.kdiag_max = model.free.free.iter().fold(0.0f64, |a, &d| {
            let (lo, hi) = (k_pattern.col_ptr[d], k_pattern.col_ptr[d + 1]);
            let k = lo
                + k_pattern.row_idx[lo..hi]
                    .binary_search(&d)
                    .expect("diagonal in pattern");
            a.max((self.eval.k[k] + coupling_diag.get(d).copied().unwrap_or(0.0)).abs())
        });

        let mut info = StepInfo::default();
        let mut first = true;
        let mut r = vec![0.0; n];
        loop {
            // Residual on all dofs (reactions on constrained ones), and its free part.
            let resid_u: &[f64] = u;
            let (norm, reference) = self.residual(model, state, resid_u, newmark, contact, &mut r);
            info.residuals.push(norm);
            if std::env::var("VISCERA_DEBUG").is_ok() {
                eprintln!("it {} norm {norm:.3e} ref {reference:.3e}", info.iterations);
            }
            // Round-off floor: positions carry noise eps |x|, which the tangent turns into force
            // noise ~ eps |x| K_ii (large for nearly incompressible laws, where K_ii ~ kappa h).
            // A relative tolerance below that floor can never be met, so it is clamped to it.
            let floor = 16.0 * f64::EPSILON * self.x_scale * self.kdiag_max;
            let tol = (self.params.rtol * reference).max(floor) + self.params.atol;
            if !norm.is_finite() {
                return Err(Error::NotConverged {
                    time: target.t,
                    cutbacks: 0,
                    dt: 0.0,
                    reason: "the residual became non-finite".into(),
                });
            }
            if !first || !has_du_c {
                if norm <= tol || reference == 0.0 {
                    return Ok(info);
                }
                // Stagnation within a few hundred times the round-off floor: Newton has stopped
                // contracting (quadratic convergence would have cut the residual by far more
                // than half), so the residual is noise; accept.
                let prev = info.residuals.len().checked_sub(2).map(|k| info.residuals[k]);
                if let Some(prev) = prev {
                    if norm <= 256.0 * floor && norm > 0.5 * prev && info.iterations >= 2 {
                        return Ok(info);
                    }
                }
            }
            if info.iterations >= self.params.max_iterations {
                return Err(Error::NotConverged {
                    time: target.t,
                    cutbacks: 0,
                    dt: 0.0,
                    reason: format!(
                        "{} iterations, residual {:.3e} N > tolerance {:.3e} N",
                        info.iterations, norm, tol
                    ),
                });
            }
            // Contact tangent k n n^T of the active nodes (self.eval is fresh at every iteration).
            if let Some(c) = contact {
                c.add_tangent(model, u, &mut self.eval.k);
            }
            // Effective tangent values (dynamics adds mass and damping terms).
            let k_eff: Option<Vec<f64>> = newmark.map(|(c0, _, _, g, dt, p)| {
                let c_damp = g / (p.beta * dt);
                self.eval
                    .k
                    .iter()
                    .zip(&self.mass)
                    .zip(&self.k0)
                    .map(|((k, m), k0)| k + c0 * m + c_damp * (p.alpha_mass * m + p.beta_stiffness * k0))
                    .collect()
            });
            // RHS: -R_f, minus K_fc du_c on the predictor iteration.
            let mut rhs: Vec<f64> = fp.free.iter().map(|&d| -r[d]).collect();
            if first && has_du_c {
                let k_ref: &[f64] = k_eff.as_deref().unwrap_or(&self.eval.k);
                let pat = if self.eval.anp_split {
                    model.solver_form_pattern()
                } else {
                    &model.pattern
                };
                for col in 0..n {
                    if du_c[col] != 0.0 {
                        for k in pat.col_ptr[col]..pat.col_ptr[col + 1] {
                            let fr = fp.to_free[pat.row_idx[k]];
                            if fr != usize::MAX {
                                rhs[fr] -= k_ref[k] * du_c[col];
                            }
                        }
                    }
                }
                if self.eval.anp_split {
                    // The patch coupling's part of K_fc du_c.
                    let mut gdu = vec![0.0; n];
                    subtract_coupling_product(model, &self.eval.anp_g, &self.eval.anp_d, &du_c, &mut gdu);
                    for (fr, &d) in fp.free.iter().enumerate() {
                        rhs[fr] += gdu[d];
                    }
                }
            }
            // Linear residuals below 1% of Newton's tolerance leave its convergence unchanged.
            self.lin.factor_every_solve = !self.params.reuse_factor;
            let mut solved = false;
            if self.eval.anp_split {
                let aug = self.augmented.get_or_insert_with(|| AugmentedSolver::new(model));
                solved = aug.solve(
                    &self.eval.k,
                    &self.eval.anp_g,
                    &self.eval.anp_d,
                    &mut rhs,
                    1e-2 * tol,
                    !self.params.reuse_factor,
                    &mut self.lin.timings,
                )?;
                if !solved {
                    // The augmented form does not apply here: form the condensed tangent.
                    let t_asm = Instant::now();
                    add_patch_coupling(model, &mut self.eval);
                    self.lin.timings.assembly += t_asm.elapsed().as_secs_f64();
                }
            }
            if !solved {
                let k_ref: &[f64] = k_eff.as_deref().unwrap_or(&self.eval.k);
                self.lin.solve_to(fp, k_ref, &mut rhs, 1e-2 * tol)?;
            }
            info.iterations += 1;
            let r0_dot: f64 = fp.free.iter().zip(&rhs).map(|(&d, x)| r[d] * x).sum();

            // Line search: back-track on inversion, then one projection correction.
            let mut s = 1.0;
            let mut corrected = false;
            let mut halvings = 0;
            let mut trial_u = vec![0.0; n];
            loop {
                trial_u.copy_from_slice(u);
                for (&d, x) in fp.free.iter().zip(&rhs) {
                    trial_u[d] += s * x;
                }
                if first && has_du_c {
                    for d in 0..n {
                        if model.constrained[d] {
                            trial_u[d] = u_pres[d];
                        }
                    }
                }
                let t_asm = Instant::now();
                let ok = evaluate_tangent(model, &trial_u, visc, split, target.t, &mut self.trial);
                self.lin.timings.assembly += t_asm.elapsed().as_secs_f64();
                self.lin.timings.assembly_passes += 1;
                self.lin.timings.assembly_parallel_passes += usize::from(self.trial.parallel);
                match ok {
                    Err(Error::Inverted { .. }) if halvings < 8 && !(first && has_du_c) => {
                        s *= 0.5;
                        halvings += 1;
                        continue;
                    }
                    Err(e) => return Err(e),
                    Ok(()) => {}
                }
                if self.params.line_search && !first && !corrected && r0_dot < 0.0 {
                    std::mem::swap(&mut self.eval, &mut self.trial);
                    let mut rt = vec![0.0; n];
                    self.residual(model, state, &trial_u, newmark, contact, &mut rt);
                    std::mem::swap(&mut self.eval, &mut self.trial);
                    let rs: f64 = fp.free.iter().zip(&rhs).map(|(&d, x)| rt[d] * x).sum();
                    let ratio = rs / r0_dot;
                    if ratio.abs() > 0.5 && ratio.is_finite() {
                        // Quadratic interpolation of R(s).du (Bonet & Wood 2008, eq. 7.37).
                        let alpha = if ratio < 0.0 {
                            ratio / 2.0 + ((ratio / 2.0).powi(2) - ratio).sqrt()
                        } else {
                            1.0 / (2.0 * ratio)
                        };
                        s *= alpha.clamp(0.1, 1.0);
                        corrected = true;
                        if std::env::var_os("VISCERA_DEBUG").is_some() {
                            eprintln!("  line search: step scaled to {s:.3}");
                        }
                        continue;
                    }
                }
                break;
            }
            std::mem::swap(&mut self.eval, &mut self.trial);
            std::mem::swap(u, &mut trial_u);
            match (&mut self.eval_u, cacheable) {
                (Some(eu), true) => eu.copy_from_slice(u),
                (eu, true) => *eu = Some(u.clone()),
                (eu, false) => *eu = None,
            }
            first = false;
        }
    }

    /// Full residual r = f_int [+ M a + C v] - f_ext [- f_contact(u)] (3N) using `self.eval` at
    /// `u`; returns the free-dof norm and the reference force norm for the relative tolerance.
    fn residual(
        &self,
        model: &Model,
        state: &State,
        u: &[f64],
        newmark: Option<(f64, f64, f64, f64, f64, DynamicParams)>,
        contact: Option<&ProbeContact>,
        r: &mut [f64],
    ) -> (f64, f64) {
        let n = model.n_dofs();
        for d in 0..n {
            r[d] = self.eval.f_int[d] - self.f_ext[d];
        }
        // The probe's push is a load like f_ext: its size belongs in the reference force (without
        // it a press from rest, f_ext = f_int = 0, passed the test before the first iteration).
        let mut contact_norm = 0.0;
        if let Some(c) = contact {
            c.add_force(model, u, -1.0, r);
            let (f, _) = c.reaction(model, u);
            contact_norm = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
        }
        let mut inertia_norm = 0.0;
        if let Some((c0, c1, c2, g, dt, p)) = newmark {
            let acc: Vec<f64> = (0..n)
                .map(|d| c0 * (u[d] - state.u[d]) - c1 * state.v[d] - c2 * state.a[d])
                .collect();
            let vel: Vec<f64> = (0..n)
                .map(|d| state.v[d] + dt * ((1.0 - g) * state.a[d] + g * acc[d]))
                .collect();
            let ma = model.pattern.matvec(&self.mass, &acc);
            let cv_m = model.pattern.matvec(&self.mass, &vel);
            let cv_k = if p.beta_stiffness > 0.0 {
                model.pattern.matvec(&self.k0, &vel)
            } else {
                vec![0.0; n]
            };
            for d in 0..n {
                let inertial = ma[d] + p.alpha_mass * cv_m[d] + p.beta_stiffness * cv_k[d];
                r[d] += inertial;
                inertia_norm += ma[d] * ma[d];
            }
        }
        let norm = model.free.free.iter().map(|&d| r[d] * r[d]).sum::<f64>().sqrt();
        let fe = self.f_ext.iter().map(|x| x * x).sum::<f64>().sqrt();
        let fi = self.eval.f_int.iter().map(|x| x * x).sum::<f64>().sqrt();
        (norm, fe.max(fi).max(inertia_norm.sqrt()).max(contact_norm))
    }
}

/// Energy, force and tangent at `u`: with the T4ANP patch coupling kept factored when `split`
/// (see `assembly::global::evaluate_split`), else assembled.
fn evaluate_tangent(
    model: &Model,
    u: &[f64],
    visc: Option<Visc<'_>>,
    split: bool,
    time: f64,
    out: &mut Evaluation,
) -> Result<()> {
    if split {
        evaluate_split(model, u, visc, time, out)
    } else {
        evaluate(model, u, visc, true, time, out)
    }
}
