//! Analysis drivers: static (load stepping), quasi-static in time with viscoelastic history, and
//! implicit dynamics (Newmark). Each step that fails (Newton not converged, element inverted,
//! non-finite residual) is restarted from the last converged state with half the increment, up
//! to `NewtonParams::max_cutbacks` times in a row; after a success the increment grows back.
//!
//! Stages of a step (inputs => outputs):
//! 1. target       t_n, increment => t_{n+1}, lambda_{n+1}, viscous dt
//! 2. `newton`     state_n, target => u_{n+1}, evaluation at u_{n+1}
//! 3. `commit`     u_{n+1}, S_e^{n+1} => state_{n+1} (u, v, a, h_k, S_e, t)

use crate::assembly::global::{evaluate, positions, Evaluation, Visc};
use crate::error::{Error, Result};
use crate::interaction::Interaction;
use crate::material::Mat3;
use crate::model::Model;
use crate::params::{DynamicParams, ElasticLimit};
use crate::solver::newton::{Dyn, StepTarget, ViscMode};
use crate::solver::{Solver, StepInfo};
use crate::state::{Response, State};

/// Smallest increment relative to the nominal one before cut-back gives up.
const fn cutback_factor(n: usize) -> f64 {
    1.0 / (1u64 << n) as f64
}

impl Solver {
    /// Static equilibrium under the loads at the state's time, applied in `n_steps` equal load
    /// increments (lambda = 1/n, ..., 1) from the current displacements. A viscoelastic material
    /// answers with its instantaneous or fully relaxed (g_inf) elastic response; no earlier
    /// history is carried. On success the QLV history is set to the one that produces this
    /// equilibrium, so a following quasi-static or dynamic run continues from it (see
    /// `seed_history`): `Instantaneous` is the state just after a step load (h_k = g_k S_e, the
    /// material creeps from here), `LongTerm` the fully relaxed state (h_k = 0, no creep).
    /// Returns one `StepInfo` per converged increment (cut-backs add increments).
    pub fn solve_static(
        &mut self,
        model: &Model,
        state: &mut State,
        n_steps: usize,
        limit: ElasticLimit,
    ) -> Result<Vec<StepInfo>> {
        self.solve_static_observed(model, state, n_steps, limit, |_, _| true)
    }

    /// [`Solver::solve_static`] with `observer` called after every converged increment;
    /// returning false stops there (the state holds the last converged load share), which is how
    /// the bindings let Ctrl-C interrupt a long static solve between increments.
    pub fn solve_static_observed<F: FnMut(&State, &StepInfo) -> bool>(
        &mut self,
        model: &Model,
        state: &mut State,
        n_steps: usize,
        limit: ElasticLimit,
        mut observer: F,
    ) -> Result<Vec<StepInfo>> {
        state.check(model)?;
        crate::params::check_load_steps(n_steps, "n_steps")?;
        self.bind(model);
        let t = state.t;
        let nominal = 1.0 / n_steps as f64;
        let mut lambda = 0.0;
        let mut dl = nominal;
        let mut cut: usize = 0;
        let mut infos = Vec::new();
        let mut u = Vec::new();
        while lambda < 1.0 - 1e-12 {
            let target_l = (lambda + dl).min(1.0);
            let target = StepTarget {
                t,
                lambda: target_l,
                visc: ViscMode::Elastic(limit),
                dynamic: None,
            };
            match self.newton(model, state, target, None, &mut u) {
                Ok(info) => {
                    state.u.copy_from_slice(&u);
                    state.response = Response::Elastic(limit);
                    lambda = target_l;
                    let go_on = observer(state, &info);
                    infos.push(info);
                    if !go_on {
                        break;
                    }
                    cut = cut.saturating_sub(1);
                    dl = (dl * 2.0).min(nominal);
                }
                Err(e) => {
                    cut += 1;
                    dl *= 0.5;
                    if !recoverable(&e) || cut > self.params.max_cutbacks {
                        return Err(give_up(e, lambda + dl * 2.0, cut - 1, dl * 2.0));
                    }
                }
            }
        }
        // `self.eval` holds the evaluation at the last converged increment, i.e. at state.u.
        seed_history(model, state, &self.eval.s_elastic, limit);
        Ok(infos)
    }

    /// Quasi-static analysis in time from the state's time to `t_end` \[s\] with time step `dt`
    /// \[s\], carrying the QLV history. When the state is at t = 0 and its loads are not yet fully
    /// applied, the loads present at t = 0 are first applied (or their application resumed)
    /// instantaneously in `ramp_steps` increments (viscous dt = 0, the exact
    /// response to a step load). After [`Solver::solve_static`] the loads count as applied and
    /// the run continues from the history that static solve left (its `ElasticLimit`).
    /// `observer` is called after every converged ramp increment and at every point of the time
    /// grid t0 + k dt (and t_end), also after cut-backs (sub-steps are summed into the call);
    /// returning false stops the run there (the state stays consistent, so a later call resumes).
    pub fn run_quasi_static<F: FnMut(&State, &StepInfo) -> bool>(
        &mut self,
        model: &Model,
        state: &mut State,
        t_end: f64,
        dt: f64,
        ramp_steps: usize,
        mut observer: F,
    ) -> Result<()> {
        state.check(model)?;
        check_time(state.t, t_end, dt)?;
        if ramp_steps > 0 {
            crate::params::check_load_steps(ramp_steps, "ramp_steps")?;
        }
        self.bind(model);
        let mut u = Vec::new();
        if state.t == 0.0
            && state.ramp_lambda < 1.0
            && ramp_steps > 0
            && !self.ramp(model, state, ramp_steps, &mut u, &mut observer)?
        {
            return Ok(());
        }
        self.march(model, state, t_end, dt, None, None, &mut u, &mut observer)
    }

    /// Implicit dynamics (Newmark, consistent mass, optional Rayleigh damping) from the state's
    /// time to `t_end` \[s\] with step `dt` \[s\], carrying the QLV history. Loads follow their time
    /// functions (a load already present at t = 0 acts as a sudden load). `observer` as in
    /// [`Solver::run_quasi_static`].
    pub fn run_dynamic<F: FnMut(&State, &StepInfo) -> bool>(
        &mut self,
        model: &Model,
        state: &mut State,
        t_end: f64,
        dt: f64,
        params: DynamicParams,
        mut observer: F,
    ) -> Result<()> {
        state.check(model)?;
        check_time(state.t, t_end, dt)?;
        params.validate()?;
        self.bind(model);
        self.prepare_dynamics(model)?;
        if state.t == 0.0 && state.a.iter().all(|&a| a == 0.0) {
            self.initial_acceleration(model, state)?;
        }
        let mut u = Vec::new();
        self.march(model, state, t_end, dt, Some(params), None, &mut u, &mut observer)
    }

    /// One quasi-static step of length `dt` \[s\] from the state's time, carrying the QLV history,
    /// with `interaction` (probe contact, extra nodal forces) added to the model's own loads for
    /// this step only (see [`crate::interaction`]); the model's loads follow their time functions
    /// (no instantaneous ramp). A step that fails is cut back into substeps of the same interval
    /// (at most `NewtonParams::max_cutbacks` halvings); on an error the state is left at the last
    /// converged substep (consistent, so stepping can go on). Returns the iterations and residuals
    /// of all substeps.
    pub fn step_quasi_static(
        &mut self,
        model: &Model,
        state: &mut State,
        dt: f64,
        interaction: &Interaction,
    ) -> Result<StepInfo> {
        state.check(model)?;
        check_time(state.t, state.t + dt, dt)?;
        interaction.validate(model)?;
        self.bind(model);
        let mut u = Vec::new();
        let mut total = StepInfo::default();
        let extra = (!interaction.is_empty()).then_some(interaction);
        let t_end = state.t + dt;
        self.march(
            model,
            state,
            t_end,
            dt,
            None,
            extra,
            &mut u,
            &mut |_: &State, info: &StepInfo| {
                total.iterations += info.iterations;
                total.residuals.extend_from_slice(&info.residuals);
                true
            },
        )?;
        Ok(total)
    }

    fn ramp<F: FnMut(&State, &StepInfo) -> bool>(
        &mut self,
        model: &Model,
        state: &mut State,
        steps: usize,
        u: &mut Vec<f64>,
        observer: &mut F,
    ) -> Result<bool> {
        let nominal = 1.0 / steps as f64;
        let (mut lambda, mut dl, mut cut) = (state.ramp_lambda, nominal, 0);
        while lambda < 1.0 - 1e-12 {
            let target_l = (lambda + dl).min(1.0);
            let target = StepTarget {
                t: state.t,
                lambda: target_l,
                visc: ViscMode::History { dt: 0.0 },
                dynamic: None,
            };
            match self.newton(model, state, target, None, u) {
                Ok(info) => {
                    self.commit(model, state, u, state.t, 0.0, None);
                    lambda = target_l;
                    state.ramp_lambda = lambda;
                    if !observer(state, &info) {
                        return Ok(false);
                    }
                    cut = 0;
                    dl = (dl * 2.0).min(nominal);
                }
                Err(e) => {
                    cut += 1;
                    dl *= 0.5;
                    if !recoverable(&e) || cut > self.params.max_cutbacks {
                        return Err(give_up(e, 0.0, cut - 1, dl * 2.0));
                    }
                }
            }
        }
        Ok(true)
    }

    #[allow(clippy::too_many_arguments)]
    fn march<F: FnMut(&State, &StepInfo) -> bool>(
        &mut self,
        model: &Model,
        state: &mut State,
        t_end: f64,
        dt: f64,
        dynamic: Option<DynamicParams>,
        extra: Option<&Interaction>,
        u: &mut Vec<f64>,
        observer: &mut F,
    ) -> Result<()> {
        let mut h = dt;
        let mut cut = 0;
        let eps = 1e-9 * dt;
        // Records land on the caller's grid t0 + k dt (and t_end): a cut-back step is split into
        // sub-steps that end on the next grid point, and the observer sees one call per grid
        // point with the sub-steps' iterations and residuals summed.
        let t0 = state.t;
        let mut k: u64 = 1;
        let mut done = StepInfo::default();
        while state.t < t_end - eps {
            let grid = t0 + k as f64 * dt;
            let grid = if t_end - grid < eps { t_end } else { grid };
            let step = h.min(grid - state.t);
            let t_new = if grid - (state.t + step) < eps {
                grid
            } else {
                state.t + step
            };
            let step = t_new - state.t;
            let target = StepTarget {
                t: t_new,
                lambda: 1.0,
                visc: ViscMode::History { dt: step },
                dynamic: dynamic.map(|params| Dyn { dt: step, params }),
            };
            match self.newton(model, state, target, extra, u) {
                Ok(info) => {
                    let newmark = dynamic.map(|p| (p, step));
                    self.commit(model, state, u, t_new, step, newmark);
                    done.iterations += info.iterations;
                    done.residuals.extend_from_slice(&info.residuals);
                    if t_new == grid {
                        k += 1;
                        if !observer(state, &std::mem::take(&mut done)) {
                            return Ok(());
                        }
                    }
                    if cut > 0 {
                        cut -= 1;
                        h = (h * 2.0).min(dt);
                    }
                }
                Err(e) => {
                    cut += 1;
                    h *= 0.5;
                    if !recoverable(&e)
                        || cut > self.params.max_cutbacks
                        || h < dt * cutback_factor(self.params.max_cutbacks + 1)
                    {
                        return Err(give_up(e, t_new, cut - 1, h * 2.0));
                    }
                }
            }
        }
        Ok(())
    }

    /// Accepts a converged step: QLV internal variables, elastic stress, kinematics, time.
    fn commit(
        &mut self,
        model: &Model,
        state: &mut State,
        u: &[f64],
        t_new: f64,
        dt: f64,
        newmark: Option<(DynamicParams, f64)>,
    ) {
        if let Some(p) = model.prony.as_ref() {
            let coeffs: Vec<(f64, f64)> = p.coefficients(dt).collect();
            let nk = coeffs.len();
            for e in 0..model.mesh.n_tets() {
                let ds = self.eval.s_elastic[e] - state.s_elastic[e];
                for (k, (a, b)) in coeffs.iter().enumerate() {
                    let h = &mut state.h[e * nk + k];
                    *h = *h * *a + ds * *b;
                }
                state.s_elastic[e] = self.eval.s_elastic[e];
            }
        }
        if let Some((p, h)) = newmark {
            let (c0, c1, c2) = p.newmark_coefficients(h);
            for d in 0..u.len() {
                let a_new = c0 * (u[d] - state.u[d]) - c1 * state.v[d] - c2 * state.a[d];
                state.v[d] += h * ((1.0 - p.gamma) * state.a[d] + p.gamma * a_new);
                state.a[d] = a_new;
            }
        }
        state.u.copy_from_slice(u);
        if t_new > state.t {
            state.ramp_lambda = 1.0;
        }
        state.t = t_new;
        state.response = Response::History;
    }

    fn prepare_dynamics(&mut self, model: &Model) -> Result<()> {
        if self.mass.len() == model.nnz() {
            return Ok(());
        }
        // Consistent mass of the linear tetrahedron: M_ab = rho V (1 + delta_ab) / 20 I.
        let mut m = vec![0.0; model.nnz()];
        for (e, t) in model.mesh.tets().iter().enumerate() {
            let mv = model.density * model.mesh.volumes()[e] / 20.0;
            for r in 0..4 {
                for c in 0..4 {
                    let base = model.elem_base[e][4 * r + c];
                    let val = if r == c { 2.0 * mv } else { mv };
                    for i in 0..3 {
                        m[model.pattern.entry(base, t[c], i, i)] += val;
                    }
                }
            }
        }
        self.mass = m;
        let mut ev = Evaluation::default();
        evaluate(model, &vec![0.0; model.n_dofs()], None, true, 0.0, &mut ev)?;
        self.k0 = ev.k;
        Ok(())
    }

    /// a_0 from M a_0 = f_ext(0) - f_int(u_0) on the free dofs (zero on constrained dofs).
    fn initial_acceleration(&mut self, model: &Model, state: &mut State) -> Result<()> {
        let mut ev = Evaluation::default();
        evaluate(model, &state.u, None, false, state.t, &mut ev)?;
        let mut f = vec![0.0; model.n_dofs()];
        model.external_force(state.t, 1.0, &mut f);
        let mut rhs: Vec<f64> = model.free.free.iter().map(|&d| f[d] - ev.f_int[d]).collect();
        if rhs.iter().all(|&x| x == 0.0) {
            return Ok(());
        }
        let mass = self.mass.clone();
        self.lin.solve(&model.free, &mass, &mut rhs)?;
        for (&d, a) in model.free.free.iter().zip(rhs) {
            state.a[d] = a;
        }
        Ok(())
    }
}

/// The QLV history of an elastic equilibrium reached by a static solve with elastic stress `s_e`
/// (per element): S_e^n = S_e, and h_k = g_k S_e for the instantaneous response (the history
/// just after a step load: S = g_inf S_e + sum_k h_k = G(0) S_e = S_e) or h_k = 0 for the
/// long-term response (fully relaxed: S = g_inf S_e). The loads at the state's time count as
/// fully applied, so a quasi-static run does not ramp them again. Without this, the history
/// stayed at the undeformed state (S_e^n = 0) and the first viscous step treated the whole
/// static deformation as a new jump on top of an unloaded history.
fn seed_history(model: &Model, state: &mut State, s_e: &[Mat3], limit: ElasticLimit) {
    state.ramp_lambda = 1.0;
    let Some(p) = model.prony.as_ref() else {
        return;
    };
    let nk = p.len();
    for (e, s) in s_e.iter().enumerate().take(model.mesh.n_tets()) {
        state.s_elastic[e] = *s;
        for (k, &(g, _)) in p.terms().iter().enumerate() {
            state.h[e * nk + k] = match limit {
                ElasticLimit::Instantaneous => *s * g,
                ElasticLimit::LongTerm => Mat3::zeros(),
            };
        }
    }
}

fn check_time(t0: f64, t_end: f64, dt: f64) -> Result<()> {
    if !(dt.is_finite() && dt > 0.0) {
        return Err(Error::Parameter(format!("time step dt = {dt} s must be positive")));
    }
    if !(t_end.is_finite() && t_end >= t0) {
        return Err(Error::Parameter(format!(
            "end time {t_end} s must not be before the state's time {t0} s"
        )));
    }
    // Refuse runs that would never end: too many steps, or a dt below the resolution of t.
    let steps = (t_end - t0) / dt;
    if steps > crate::params::MAX_TIME_STEPS || (t_end > t0 && t0 + dt == t0) {
        return Err(Error::Parameter(format!(
            "dt = {dt:e} s from t = {t0} s to t_end = {t_end} s would take {steps:.3e} steps, more than the \
             {:e} one call may take: use a larger dt (e.g. (t_end - t) / 1000) or split the run into \
             several calls",
            crate::params::MAX_TIME_STEPS
        )));
    }
    Ok(())
}

fn recoverable(e: &Error) -> bool {
    matches!(e, Error::NotConverged { .. } | Error::Inverted { .. })
}

fn give_up(e: Error, time: f64, cutbacks: usize, dt: f64) -> Error {
    match e {
        Error::NotConverged { reason, .. } => Error::NotConverged {
            time,
            cutbacks,
            dt,
            reason,
        },
        Error::Inverted { element, jacobian, .. } => Error::NotConverged {
            time,
            cutbacks,
            dt,
            reason: format!("element {element} inverts (J = {jacobian:.3e}) even with the smallest step"),
        },
        other => other,
    }
}

/// Post-processed fields of a state.
#[derive(Debug, Clone, PartialEq)]
pub struct Fields {
    /// Cauchy stress per element, Voigt [xx, yy, zz, xy, yz, xz] \[Pa\].
    pub cauchy: Vec<[f64; 6]>,
    /// Volume ratio J per element.
    pub jacobian: Vec<f64>,
    /// Strain energy \[J\] of the response in use: the elastic law (instantaneous), g_inf W_e + U
    /// (long-term), or for a viscoelastic history the potential g_inf W_e + (sum_k h_k) : E + U
    /// whose gradient is the current stress.
    pub strain_energy: f64,
    /// Internal minus external force (3N) \[N\]: the reactions on constrained dofs, ~0 elsewhere
    /// (quasi-static); in dynamics it also holds the inertial force.
    pub reactions: Vec<f64>,
}

impl Model {
    /// Stresses, strain energy and reaction forces of `state`. For a state carrying viscoelastic
    /// history the stress is the QLV stress g_inf S_e + sum_k h_k; after a static analysis it is
    /// the elastic (instantaneous or long-term) stress that analysis used.
    pub fn fields(&self, state: &State) -> Result<Fields> {
        state.check(self)?;
        let ne = self.mesh.n_tets();
        let mut s_hist = Vec::new();
        let visc = match (self.prony.as_ref(), state.response) {
            (Some(p), Response::History) => {
                let nk = p.len();
                s_hist = (0..ne)
                    .map(|e| (0..nk).map(|k| state.h[e * nk + k]).fold(Mat3::zeros(), |a, b| a + b))
                    .collect();
                Some(p.g_inf())
            }
            (Some(p), Response::Elastic(ElasticLimit::LongTerm)) => {
                s_hist = vec![Mat3::zeros(); ne];
                Some(p.g_inf())
            }
            _ => None,
        };
        let visc = visc.map(|gamma| Visc { gamma, s_hist: &s_hist });
        let mut ev = Evaluation::default();
        evaluate(self, &state.u, visc, false, state.t, &mut ev)?;
        let mut f_ext = vec![0.0; self.n_dofs()];
        self.external_force(state.t, 1.0, &mut f_ext);
        let reactions: Vec<f64> = ev.f_int.iter().zip(&f_ext).map(|(a, b)| a - b).collect();
        let cauchy = (0..ne)
            .map(|e| {
                let f = self.geometry[e].deformation_gradient(&positions(self, &state.u, e));
                let s_dev = match visc {
                    Some(v) => ev.s_elastic[e] * v.gamma + v.s_hist[e],
                    None => ev.s_elastic[e],
                };
                let j = f.determinant();
                let mut sig = f * s_dev * f.transpose() / j;
                for i in 0..3 {
                    sig[(i, i)] += ev.pressure[e];
                }
                [
                    sig[(0, 0)],
                    sig[(1, 1)],
                    sig[(2, 2)],
                    sig[(0, 1)],
                    sig[(1, 2)],
                    sig[(0, 2)],
                ]
            })
            .collect();
        Ok(Fields {
            cauchy,
            jacobian: ev.jacobian,
            strain_energy: ev.energy,
            reactions,
        })
    }
}

/// A sparse matrix in compressed sparse columns (both triangles stored).
#[derive(Debug, Clone, PartialEq)]
pub struct SparseMatrix {
    /// Rows = columns.
    pub n: usize,
    /// Column pointers (n + 1).
    pub col_ptr: Vec<usize>,
    /// Row index of each entry, sorted within a column.
    pub row_idx: Vec<usize>,
    /// Entry values.
    pub values: Vec<f64>,
}

impl SparseMatrix {
    /// y = A x.
    pub fn matvec(&self, x: &[f64]) -> Vec<f64> {
        let mut y = vec![0.0; self.n];
        for c in 0..self.n {
            for k in self.col_ptr[c]..self.col_ptr[c + 1] {
                y[self.row_idx[k]] += self.values[k] * x[c];
            }
        }
        y
    }
    /// Entry (r, c), zero outside the pattern.
    pub fn get(&self, r: usize, c: usize) -> f64 {
        let rows = &self.row_idx[self.col_ptr[c]..self.col_ptr[c + 1]];
        rows.binary_search(&r).map_or(0.0, |k| self.values[self.col_ptr[c] + k])
    }
}

/// Energy, internal force and tangent stiffness of the elastic (instantaneous) model at a
/// displacement field, over all dofs (constraints not applied).
#[derive(Debug, Clone, PartialEq)]
pub struct Assembled {
    /// Stored elastic energy \[J\].
    pub energy: f64,
    /// Internal force f_int = dPi/du (3N) \[N\].
    pub internal_force: Vec<f64>,
    /// Consistent tangent K = d f_int / du (material + geometric part) [N/m].
    pub stiffness: SparseMatrix,
}

impl Model {
    /// Assembles energy, internal force and (when `tangent`) the tangent stiffness of the
    /// instantaneous elastic law at displacements `u` (3N) \[m\]. Useful for reduced models
    /// (B^T K B) and for checking the element against finite differences.
    pub fn assemble(&self, u: &[f64], tangent: bool) -> Result<Assembled> {
        self.check_dofs(u)?;
        if u.iter().any(|x| !x.is_finite()) {
            return Err(Error::Parameter(
                "the displacement field contains NaN or infinite values".into(),
            ));
        }
        let mut ev = Evaluation::default();
        evaluate(self, u, None, tangent, 0.0, &mut ev)?;
        let values = if tangent { ev.k } else { Vec::new() };
        let (col_ptr, row_idx) = if tangent {
            (self.pattern.col_ptr.clone(), self.pattern.row_idx.clone())
        } else {
            (vec![0; self.n_dofs() + 1], Vec::new())
        };
        Ok(Assembled {
            energy: ev.energy,
            internal_force: ev.f_int,
            stiffness: SparseMatrix {
                n: self.n_dofs(),
                col_ptr,
                row_idx,
                values,
            },
        })
    }
}
