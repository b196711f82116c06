//! The online reduced model: linear reduced statics, creep by exact internal variables, and
//! penalty contact with a probe (a sphere or a capsule, [`Probe::tail`]), all on the r reduced
//! coordinates.
//!
//! | symbol | size      | field / meaning                                                     |
//! |--------|-----------|---------------------------------------------------------------------|
//! | B      | 3n x r    | `basis`: displacement modes over all dofs (dof 3a + i)              |
//! | B_s    | 3s x r    | `basis_t`: the surface rows of B (the only rows the loop needs),    |
//! |        |           | stored column-major (r columns of 3s); the other rows in `interior` |
//! | K_r    | r x r     | `k_r`: B^T K B, symmetric positive definite [N/m]                   |
//! | xi_e   | r         | `RomState::xi_e`: elastic (instantaneous) reduced coordinates       |
//! | q_k    | K x r     | `RomState::q`: creep internal variables                             |
//! | xi     | r         | `RomState::xi`: total reduced coordinates, xi = xi_e + sum_k q_k    |
//! | a_k    | s x K     | creep amplitudes per surface node                                   |
//! | th_k   | s x K     | creep time constants per surface node [s]                           |
//!
//! Equations of one step of length dt (u = B xi, f(xi) the contact plus external nodal forces):
//!
//! ```text
//! K_r xi_e^{n+1} = B_s^T f(xi^{n+1})                                  (reduced statics)
//! q_k^{n+1} = e_k q_k^n + (1 - e_k) a_k xi_e^{n+1},  e_k = exp(-dt/th_k)   (creep)
//! xi^{n+1} = xi_e^{n+1} + sum_k q_k^{n+1} = c xi_e^{n+1} + h,
//!     c = 1 + sum_k (1 - e_k) a_k,  h = sum_k e_k q_k^n
//! ```
//!
//! For a load held constant from t = 0 the recurrence gives q_k(t) = a_k (1 - exp(-t/th_k)) xi_e
//! for any dt, i.e. the creep ratio xi(t)/xi_e = 1 + sum_k a_k (1 - exp(-t/th_k)) exactly (the
//! Boltzmann superposition of that creep compliance for a load that is constant over each step).
//! Eliminating xi_e leaves the r-dimensional nonlinear system in xi
//!
//! ```text
//! R(xi) = K_r (xi - h) / c - B_s^T f(xi) = 0
//! ```
//!
//! solved by Newton's method. The contact force f(xi) is the penalty contact of the probe with
//! the surface triangles of [`crate::contact`], frozen at the start of the step (at x = X_s +
//! B_s xi^n), so that it is piecewise linear in xi with the Jacobian
//! K_r / c + sum_T k w_T (B_T^T n_T)(B_T^T n_T)^T, B_T = sum_i b_{T,i} B_i (SPD), and Newton
//! converges once the active set settles (1-3 iterations); the contact weights are those of the
//! current gaps (see [`crate::contact`], "Weights of the current gaps"). If the reaction of the contact frozen
//! at the end positions differs from the step's by more than [`crate::contact::CONTACT_RTOL`], the
//! contact is frozen again there and the step iterated again (at most
//! [`crate::contact::MAX_CONTACT_ROUNDS`] rounds). A round whose Newton iteration does not converge
//! ends the rounds: xi goes back to the round's start (the last converged state, with the contact
//! frozen there), the step reports `converged = false` and `fallback`, and its force is that
//! contact's reaction there (bounded, continuous in the probe position). The reaction on the probe, the haptic force, is F = k sum_T w_T g_T n_T,
//! bounded by [`crate::contact::MAX_FORCE`].
//!
//! Files: this one (the model, its state and the step), `build.rs` (validation and precomputation),
//! `contact_coupling.rs` (the contact on the reduced coordinates), `newton.rs` (the reduced Newton
//! stage), `tests.rs`.

use std::sync::atomic::{AtomicU64, Ordering};

pub use crate::contact::Probe;
use crate::contact::{self, bounding_box, SurfaceContact, SurfaceTopology};
use crate::error::{Error, Result};
use crate::model::Model;
/// The patched runtime's test fixture (a three-patch block), for the loop's tests.
#[cfg(test)]
pub(crate) use patched::tests as patched_fixture;
pub use patched::{PatchedRuntime, PatchedState, PatchedStepOutput, DEFAULT_HYSTERESIS};

use super::coverage::Coverage;
use super::dense::{cholesky, cholesky_solve, dot, norm};
use super::hyper::{HyperOperator, HyperReduction};
use super::linear::LinearOperator;
use super::operator::{Operator, OperatorState, ReducedOperator, SurfaceLoads};

mod build;
mod contact_coupling;
mod newton;
mod patched;
#[cfg(test)]
mod tests;

/// Default contact stiffness as a multiple of the surface point stiffness (see
/// [`ReducedRuntime::default_contact_stiffness`]): 50, so that the penetration is about 2% of the
/// indentation at a typical surface node.
pub const DEFAULT_STIFFNESS_FACTOR: f64 = 50.0;

/// Source of unique runtime identities, so a state is never stepped by a runtime it was not made
/// for.
static NEXT_ID: AtomicU64 = AtomicU64::new(1);

/// What one step reports.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepOutput {
    /// Reaction force on the probe, -sum of the nodal contact forces \[N\] (the haptic feedback).
    pub probe_force: [f64; 3],
    /// Number of surface nodes in contact (inside the probe along their contact normal) at the
    /// end of the step.
    pub contacts: usize,
    /// Newton iterations used (all rounds).
    pub iterations: usize,
    /// Contact rounds of the step (Newton passes with the contact frozen again, at most
    /// [`crate::contact::MAX_CONTACT_ROUNDS`]; 0 without a probe).
    pub rounds: usize,
    /// Relative difference of the step's probe reaction and the reaction of the contact frozen at
    /// the step's end positions ([`crate::contact::reaction_mismatch`]): how far the step's state
    /// is from one whose contact is its own (0 without a probe; above
    /// [`crate::contact::CONTACT_RTOL`] when the rounds stopped short).
    pub contact_mismatch: f64,
    /// False if Newton stopped at its iteration limit before reaching the tolerance (the state is
    /// still advanced with the last iterate, which is finite).
    pub converged: bool,
    /// Norm of the reduced residual |R(xi)| at the last Newton evaluation \[N\] (0 for models that
    /// do not report it).
    pub residual: f64,
    /// True if the model carries an online error indicator (a training design): only then do
    /// `error_estimate` and `error_flag` estimate anything (readers show "not available" otherwise).
    pub error_available: bool,
    /// Online error indicator: estimated relative error of the step's field (>= 0; 0 when the
    /// model carries no indicator). See [`crate::rom::Coverage`].
    pub error_estimate: f64,
    /// True when `error_estimate` exceeds the model's threshold: the answer should not be trusted.
    pub error_flag: bool,
    /// Largest penetration of the tool into the deformed surface at the end of the step, R - phi
    /// \[m\] (negative: apart; 0 without a probe).
    pub penetration: f64,
    /// True if the tool axis ended inside the deformed surface: the model could not follow the
    /// tool (beyond its valid depth); the force is then the mirrored-tool contact force of
    /// [`crate::contact`], bounded and continuous, and the loop flags it.
    pub tool_inside: bool,
    /// True if the force reached [`crate::contact::MAX_FORCE`] (or the loop's lower bound) and was
    /// scaled down to it, direction kept.
    pub force_limited: bool,
    /// True if `probe_force` is not the converged reaction of this step but the bounded fallback
    /// (the contact force at the last converged state: Newton failed, or the tool is inside).
    pub fallback: bool,
}

/// The reduced model's arrays, as produced offline (row-major, SI units). Input of
/// [`ReducedRuntime::new`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReducedModelData {
    /// Basis B, 3n x r row-major (row 3a + i is dof i of node a) [m per unit xi]; rows of fixed
    /// dofs must be zero.
    pub basis: Vec<f64>,
    /// Number of modes r >= 1.
    pub n_modes: usize,
    /// Reduced stiffness K_r = B^T K B, r x r row-major, symmetric positive definite [N/m].
    pub stiffness: Vec<f64>,
    /// Reference node positions (n) \[m\].
    pub points: Vec<[f64; 3]>,
    /// Surface node indices (s), distinct, < n.
    pub surface_nodes: Vec<usize>,
    /// Surface triangles as node indices (each node must be a surface node); may be empty.
    pub surface_triangles: Vec<[usize; 3]>,
    /// Creep terms (a_k, th_k \[s\]) per surface node, s x K x 2 row-major; a_k >= 0, th_k > 0.
    pub creep_terms: Vec<f64>,
    /// Number of creep terms K >= 0.
    pub n_creep_terms: usize,
    /// Fixed node indices (< n); their basis rows must be zero.
    pub fixed: Vec<usize>,
}

/// The immutable online reduced model (build once, share with `Arc`, step many states).
#[derive(Debug, Clone)]
pub struct ReducedRuntime {
    id: u64,
    n_nodes: usize,
    r: usize,
    n_creep: usize,
    /// Surface rows B_s (3s x r) column-major: column q is basis_t[q 3s..(q + 1) 3s], so the
    /// surface positions X_s + B_s xi are r vectorised column updates.
    basis_t: Vec<f64>,
    /// The basis rows of the other (interior) nodes, row-major (3 x r per node): with `basis_t`
    /// the whole basis, stored once, for reconstructing all nodes off the loop.
    interior: Vec<f64>,
    /// Per node: its surface index (< s) or s + its index among the interior nodes.
    node_slot: Vec<usize>,
    /// K_r (r x r): the linear model's stiffness, or the hyper-reduced tangent at rest.
    k_r: Vec<f64>,
    /// The reduced internal force the Newton stage calls.
    operator: Operator,
    /// Online error indicator (coverage of the training design), if the model carries one.
    coverage: Option<Coverage>,
    surface_nodes: Vec<usize>,
    /// Triangles in surface-local indices (0..s).
    triangles: Vec<[usize; 3]>,
    /// Reference surface positions X_s (3s) [m].
    reference: Vec<f64>,
    /// Adjacency of the surface triangles (pseudo-normals of the contact).
    topology: SurfaceTopology,
    /// Bounding box of the reference nodes [m] (probe positions must lie near it).
    bbox: ([f64; 3], [f64; 3]),
    /// Displacement scale below which the Newton test is absolute [m]: 1e-3 of the bounding-box
    /// diagonal, so that a state at (or relaxing back to) rest converges instead of chasing round-off
    /// relative to a vanishing |xi|.
    xi_floor: f64,
    default_stiffness: f64,
    max_iterations: usize,
    rtol: f64,
}

/// Scratch memory of a step; its contents mean nothing between steps. Sized once, so stepping
/// allocates nothing.
#[derive(Debug, Clone, PartialEq)]
struct Workspace {
    /// Surface positions (3s) [m]: after a step, those of the committed state.
    x: Vec<f64>,
    /// The contact frozen for the step (surface-local node indices).
    contact: SurfaceContact,
    /// The contact frozen at a round's end positions (consistency check, scratch).
    end: SurfaceContact,
    /// Surface positions (3s) the contact was last frozen at [m] (see `contact::next_freeze`).
    x_freeze: Vec<f64>,
    /// The xi that `x` holds the positions of (r): the step's first reconstruction is skipped
    /// when the state's xi is still that one (the last step's end).
    x_of: Vec<f64>,
    /// The contact mismatch of the step's last round ([`contact::reaction_mismatch`]).
    last_mismatch: f64,
    /// B_T^T n_T of each contact element (elements x r).
    elem_bn: Vec<f64>,
    /// Gap of each element at xi = 0, offset + n . sum_i b_i X_i [m].
    elem_gap0: Vec<f64>,
    /// Jacobian and its Cholesky factor (r x r).
    jac: Vec<f64>,
    /// Residual, then Newton update (r).
    res: Vec<f64>,
    /// Rank-one part -c u v^T of the contact tangent (r, r, c; c = 0: none), see `add_contact`.
    rank_one_u: Vec<f64>,
    rank_one_v: Vec<f64>,
    rank_one_c: f64,
    /// True while Newton iterates on the contact weights of the current gaps (false: frozen).
    live_weights: bool,
    /// B_s^T f_ext (r).
    g: Vec<f64>,
    /// xi at the start of the step (r), restored if an iterate inverts an element.
    xi_start: Vec<f64>,
    /// xi at the start of the contact round (r), restored if the round does not converge.
    xi_round: Vec<f64>,
    /// The last fresh (or rest-tangent) Newton update (r), searched back along (`newton.rs`).
    update: Vec<f64>,
    /// Loaded surface nodes with their load magnitudes, for the operator's `begin_step` (at most 3
    /// per contact element plus s).
    loads: Vec<(usize, f64)>,
}

/// The mutable state of a [`ReducedRuntime`]. Sizes: r modes, K creep terms, s surface nodes.
#[derive(Debug, Clone, PartialEq)]
pub struct RomState {
    /// Total reduced coordinates xi (r); written by the Newton stage.
    xi: Vec<f64>,
    /// Time t [s]; advanced by the commit stage.
    t: f64,
    /// The operator's internal variables (creep variables of the linear model, QLV history of the
    /// hyper-reduced one); written by the begin-step and commit stages.
    op: OperatorState,
    /// The contact proxy: where the tool touches the surface, tracked across steps (see
    /// [`contact::Proxy`]); written by the contact freezes.
    proxy: contact::Proxy,
    /// Scratch (and the cached surface positions).
    work: Workspace,
    /// dt \[s\] of the last step when its commit (the operator's internal variables at xi^{n+1})
    /// has not run yet: [`ReducedRuntime::step_force`] returns the force first, the commit runs in
    /// [`ReducedRuntime::finish_step`] or at the start of the next step.
    pending: Option<f64>,
    runtime_id: u64,
}

impl RomState {
    /// Time t \[s\].
    pub fn time(&self) -> f64 {
        self.t
    }
    /// Total reduced coordinates xi (r).
    pub fn xi(&self) -> &[f64] {
        &self.xi
    }
    /// Elastic reduced coordinates xi_e (r) of the linear model; for the hyper-reduced model,
    /// whose viscous history lives in the sampled elements, xi itself.
    pub fn xi_elastic(&self) -> &[f64] {
        match &self.op {
            OperatorState::Linear(s) => &s.xi_e,
            OperatorState::Hyper(_) => &self.xi,
        }
    }
    /// Creep internal variables q_k (K x r, term-major) of the linear model (empty otherwise).
    pub fn creep_variables(&self) -> &[f64] {
        match &self.op {
            OperatorState::Linear(s) => &s.q,
            OperatorState::Hyper(_) => &[],
        }
    }
    /// Creep terms (a_k, th_k \[s\]) the last loaded step of the linear model used (empty otherwise).
    pub fn creep_coefficients(&self) -> (&[f64], &[f64]) {
        match &self.op {
            OperatorState::Linear(s) => (&s.creep_a, &s.creep_theta),
            OperatorState::Hyper(_) => (&[], &[]),
        }
    }
    /// The operator's state. While a step's commit is pending ([`Self::step_pending`]) its
    /// internal variables are those of the step's start.
    pub fn operator_state(&self) -> &OperatorState {
        &self.op
    }
    /// True after [`ReducedRuntime::step_force`] until [`ReducedRuntime::finish_step`] (or the next
    /// step) has committed the step's internal variables.
    pub fn step_pending(&self) -> bool {
        self.pending.is_some()
    }
}

impl ReducedRuntime {
    /// Sets the Newton limits: `max_iterations` >= 1 per round (default 12) and the relative
    /// tolerance `rtol` on |d xi| / |xi| in [1e-15, 1e-2] (default 1e-10).
    pub fn with_newton(mut self, max_iterations: usize, rtol: f64) -> Result<Self> {
        if max_iterations == 0 {
            return Err(Error::Parameter("max_iterations must be >= 1".into()));
        }
        if !(1e-15..=1e-2).contains(&rtol) {
            return Err(Error::Parameter(format!("rtol = {rtol} must lie in [1e-15, 1e-2]")));
        }
        self.max_iterations = max_iterations;
        self.rtol = rtol;
        Ok(self)
    }

    /// Attaches the training design for the online error indicator (see [`Coverage`]): each step
    /// with a contact then reports `error_estimate` and `error_flag`.
    pub fn with_coverage(mut self, coverage: Coverage) -> Self {
        self.coverage = Some(coverage);
        self
    }

    /// The training design, if attached.
    pub fn coverage(&self) -> Option<&Coverage> {
        self.coverage.as_ref()
    }

    /// The reduced operator the Newton stage calls.
    pub fn operator(&self) -> &Operator {
        &self.operator
    }

    /// Reduced internal force f_r(xi) (r) \[N\] and tangent K_r(xi) (r x r row-major) [N/m] of the
    /// operator at `xi` for the instantaneous elastic response at rest (no history; the linear
    /// model's K_r xi): for checks and offline comparisons, not the loop (it allocates).
    pub fn reduced_force(&self, xi: &[f64], force: &mut [f64], tangent: &mut [f64]) -> Result<()> {
        if xi.len() != self.r || force.len() != self.r || tangent.len() != self.r * self.r {
            return Err(Error::Parameter(format!(
                "reduced_force needs xi and force of length r = {} and a tangent of r x r = {}; got {}, {}, {}",
                self.r,
                self.r * self.r,
                xi.len(),
                force.len(),
                tangent.len()
            )));
        }
        let mut st = self.operator.new_state();
        self.operator.force_and_tangent(&mut st, xi, force, tangent)
    }

    /// Number of nodes n.
    pub fn n_nodes(&self) -> usize {
        self.n_nodes
    }
    /// Number of modes r.
    pub fn n_modes(&self) -> usize {
        self.r
    }
    /// Number of surface nodes s.
    pub fn n_surface(&self) -> usize {
        self.surface_nodes.len()
    }
    /// Number of creep terms K.
    pub fn n_creep_terms(&self) -> usize {
        self.n_creep
    }
    /// Surface node indices into the full mesh (s).
    pub fn surface_nodes(&self) -> &[usize] {
        &self.surface_nodes
    }
    /// Surface triangles in surface-local indices (0..s), for rendering the surface positions.
    pub fn surface_triangles(&self) -> &[[usize; 3]] {
        &self.triangles
    }
    /// Reference surface positions X_s (3s) \[m\].
    pub fn reference_surface(&self) -> &[f64] {
        &self.reference
    }
    /// Reduced stiffness K_r (r x r row-major) [N/m].
    pub fn reduced_stiffness(&self) -> &[f64] {
        &self.k_r
    }

    /// The default penalty stiffness k_pen [N/m]: [`DEFAULT_STIFFNESS_FACTOR`] (50) times the
    /// median over the movable surface nodes of the point stiffness k_i = 1 / max_d C_i,dd, where
    /// C_i = B_i K_r^{-1} B_i^T is the 3 x 3 reduced compliance of node i (the stiffness of the
    /// node in its softest axis direction with the rest of the model free). Contact is then stiff
    /// against the organ (penetration about 2% of the indentation at a median node) while the
    /// Newton system stays well conditioned.
    pub fn default_contact_stiffness(&self) -> f64 {
        self.default_stiffness
    }

    /// A new state at rest at t = 0 (the linear model's creep terms start as the surface average).
    pub fn new_state(&self) -> RomState {
        let (s, r) = (self.n_surface(), self.r);
        RomState {
            xi: vec![0.0; r],
            t: 0.0,
            op: self.operator.new_state(),
            proxy: contact::Proxy::default(),
            work: Workspace {
                x: self.reference.clone(),
                contact: SurfaceContact::with_capacity(self.triangles.len()),
                end: SurfaceContact::with_capacity(self.triangles.len()),
                x_freeze: self.reference.clone(),
                x_of: vec![0.0; r],
                last_mismatch: 0.0,
                elem_bn: Vec::with_capacity(self.triangles.len() * r),
                elem_gap0: Vec::with_capacity(self.triangles.len()),
                jac: vec![0.0; r * r],
                res: vec![0.0; r],
                rank_one_u: vec![0.0; r],
                rank_one_v: vec![0.0; r],
                rank_one_c: 0.0,
                live_weights: false,
                g: vec![0.0; r],
                xi_start: vec![0.0; r],
                xi_round: vec![0.0; r],
                update: vec![0.0; r],
                loads: Vec::with_capacity(3 * self.triangles.len() + s),
            },
            pending: None,
            runtime_id: self.id,
        }
    }

    fn check_state(&self, state: &RomState) -> Result<()> {
        if state.runtime_id != self.id {
            return Err(Error::StateMismatch(
                "this RomState was created by another ReducedRuntime; use runtime.new_state()".into(),
            ));
        }
        Ok(())
    }

    /// Surface positions x_s = X_s + B_s xi of the state (3s) \[m\], node order of
    /// [`Self::surface_nodes`]. Copies positions cached by the last step (O(s)).
    pub fn surface_positions(&self, state: &RomState, out: &mut [f64]) -> Result<()> {
        self.check_state(state)?;
        if out.len() != 3 * self.n_surface() {
            return Err(Error::Parameter(format!(
                "output buffer has length {}, expected 3s = {}",
                out.len(),
                3 * self.n_surface()
            )));
        }
        out.copy_from_slice(&state.work.x);
        Ok(())
    }

    /// Displacements of all nodes u = B xi (3n) \[m\] (an O(n r) reconstruction, not for the loop).
    pub fn displacement(&self, state: &RomState, out: &mut [f64]) -> Result<()> {
        self.check_state(state)?;
        self.displacement_of(&state.xi, out)
    }

    /// Displacements u = B xi (3n) \[m\] of reduced coordinates `xi` (r), e.g. from a loop
    /// snapshot (the error check off the loop thread reconstructs its field this way).
    pub fn displacement_of(&self, xi: &[f64], out: &mut [f64]) -> Result<()> {
        if xi.len() != self.r {
            return Err(Error::Parameter(format!(
                "xi has length {}, expected r = {} reduced coordinates",
                xi.len(),
                self.r
            )));
        }
        if out.len() != 3 * self.n_nodes {
            return Err(Error::Parameter(format!(
                "output buffer has length {}, expected 3n = {}",
                out.len(),
                3 * self.n_nodes
            )));
        }
        let mut row = vec![0.0; self.r];
        for (dof, o) in out.iter_mut().enumerate() {
            self.basis_row(dof, &mut row);
            *o = dot(&row, xi);
        }
        Ok(())
    }

    /// Row `dof` (dof 3a + i of node a) of the basis B into `row` (r).
    pub(crate) fn basis_row(&self, dof: usize, row: &mut [f64]) {
        let (slot, d, s) = (self.node_slot[dof / 3], dof % 3, self.n_surface());
        if slot < s {
            for (o, col) in row.iter_mut().zip(self.basis_t.chunks_exact(3 * s)) {
                *o = col[3 * slot + d];
            }
        } else {
            let at = (3 * (slot - s) + d) * self.r;
            row.copy_from_slice(&self.interior[at..at + self.r]);
        }
    }

    /// B_s entry (surface dof `dof`, mode `q`).
    #[inline(always)]
    pub(crate) fn surface_basis(&self, dof: usize, q: usize) -> f64 {
        self.basis_t[q * self.reference.len() + dof]
    }

    /// Resets `state` to rest at t = 0 (keeps its memory).
    pub fn reset(&self, state: &mut RomState) -> Result<()> {
        self.check_state(state)?;
        *state = self.new_state();
        Ok(())
    }

    /// One step of length `dt` \[s\] with an optional probe: see the module documentation.
    pub fn step(&self, state: &mut RomState, probe: Option<&Probe>, dt: f64) -> Result<StepOutput> {
        self.step_loaded(state, probe, None, dt)
    }

    /// [`Self::step`] with additional external forces on the surface nodes (3s, node order of
    /// [`Self::surface_nodes`]) \[N\], held constant over the step.
    pub fn step_loaded(
        &self,
        state: &mut RomState,
        probe: Option<&Probe>,
        surface_force: Option<&[f64]>,
        dt: f64,
    ) -> Result<StepOutput> {
        let out = self.step_force_loaded(state, probe, surface_force, dt)?;
        self.commit_pending(state);
        Ok(out)
    }

    /// The part of [`Self::step`] the force needs (Newton, contact, force, flags), returned before
    /// the commit of the operator's internal variables at xi^{n+1} (the QLV history of the sampled
    /// elements), which the force does not read: that runs in [`Self::finish_step`] (e.g. after a
    /// haptic loop has sent the force) or else at the start of the next step. Every step starts
    /// from the same state either way, so the states and outputs are those of [`Self::step`] bit
    /// for bit. The time and xi are already those of the step's end.
    pub fn step_force(&self, state: &mut RomState, probe: Option<&Probe>, dt: f64) -> Result<StepOutput> {
        self.step_force_loaded(state, probe, None, dt)
    }

    /// Runs what [`Self::step_force`] left for after the force (the commit of the step's internal
    /// variables); nothing if no step is pending.
    pub fn finish_step(&self, state: &mut RomState) -> Result<()> {
        self.check_state(state)?;
        self.commit_pending(state);
        Ok(())
    }

    /// The pending commit of the last step, if any: xi^{n+1} => internal variables.
    fn commit_pending(&self, state: &mut RomState) {
        if let Some(dt) = state.pending.take() {
            self.operator.commit(&mut state.op, &state.xi, dt);
        }
    }

    /// [`Self::step_force`] with external surface forces (3s) \[N\] (see [`Self::step_loaded`]).
    pub fn step_force_loaded(
        &self,
        state: &mut RomState,
        probe: Option<&Probe>,
        surface_force: Option<&[f64]>,
        dt: f64,
    ) -> Result<StepOutput> {
        self.check_state(state)?;
        // the last step's commit, if it was left for after its force
        self.commit_pending(state);
        if !(dt.is_finite() && dt > 0.0) {
            return Err(Error::Parameter(format!(
                "time step dt = {dt} must be a positive finite time in seconds"
            )));
        }
        if let Some(p) = probe {
            p.validate()?;
            p.check_within(self.bbox.0, self.bbox.1)?;
        }
        if let Some(f) = surface_force {
            if f.len() != 3 * self.n_surface() {
                return Err(Error::Parameter(format!(
                    "surface force has length {}, expected 3s = {}",
                    f.len(),
                    3 * self.n_surface()
                )));
            }
            if f.iter().any(|v| !v.is_finite()) {
                return Err(Error::Parameter("surface force contains NaN or infinite values".into()));
            }
        }
        // xi^n => x_s (predictor positions; those the last step ended with, unless xi was set since)
        if state.work.x_of != state.xi {
            self.reconstruct_state(state);
        }
        // x_s, probe => contact elements frozen at the step start
        self.freeze_contact(&mut state.work, &mut state.proxy, probe);
        let entry = state.proxy.triangle;
        // frozen contact forces, loads => operator step constants (creep terms / QLV history)
        let nearest = self.surface_loads(&mut state.work, probe, surface_force);
        let loads = SurfaceLoads {
            loaded: &state.work.loads,
            nearest,
        };
        self.operator.begin_step(&mut state.op, dt, &loads);
        // f_ext => g = B_s^T f_ext
        self.external_force(&mut state.work.g, surface_force);
        // xi^n, step constants, g, contact => xi^{n+1}
        let mut out = StepOutput {
            converged: true,
            ..Default::default()
        };
        state.work.xi_start.copy_from_slice(&state.xi);
        for round in 0..contact::MAX_CONTACT_ROUNDS {
            if probe.is_some() {
                out.rounds = round + 1;
            }
            state.work.xi_round.copy_from_slice(&state.xi);
            // Round 0 starts from the last converged state, where the frozen weights are the
            // current gaps' ones: Newton on the law itself (weights of the current gaps, see
            // `add_contact`). A later round (contact frozen again at the last round's end) or a
            // failed first attempt starts far from its solution: Newton with the weights frozen
            // first (a linear law, robust), then on the law from there. Iterating on the weights
            // of the current gaps is what lets the rounds settle.
            let mut result = (0, false, 0.0);
            for attempt in usize::from(round > 0)..2 {
                state.xi.copy_from_slice(&state.work.xi_round);
                result = self.round_newton(state, probe, attempt == 1, &mut out.iterations);
                if result.1 {
                    break;
                }
            }
            let (_, converged, residual) = result;
            out.residual = residual;
            if !converged {
                // No further round on an unconverged state: back to the round's start (the last
                // converged state, with the contact frozen there), flagged.
                state.xi.copy_from_slice(&state.work.xi_round);
                self.reconstruct_state(state);
                out.converged = false;
                break;
            }
            self.reconstruct_state(state);
            // Contact inconsistent at the end positions: freeze there and iterate again.
            if round + 1 == contact::MAX_CONTACT_ROUNDS
                || !self.contact_inconsistent(&mut state.work, &mut state.proxy, probe, round)
            {
                break;
            }
        }
        // xi^{n+1} => internal variables: left for after the force (`commit_pending`); t
        state.pending = Some(dt);
        state.t += dt;
        // x_s, contact => probe force (bounded), contacts, penetration
        if let Some(p) = probe {
            let w = &state.work;
            let (raw, contacts) = Self::contact_reaction(w, &w.x);
            // Never into the organ: the reaction's part against the outward normal, in the
            // reference configuration, of the proxy's triangle at the step start (where the tool
            // is tracked from; the way it came in) is reflected and flagged.
            let (force, inward) = contact::outward_reaction(raw, contacts, entry, &self.topology, &self.reference);
            let (force, limited) = contact::bound_force(force, contact::MAX_FORCE);
            let mut end = SurfaceContact::default();
            let mut proxy = state.proxy;
            let geometry = end.freeze_tracked(&p.tool(), p.stiffness, &w.x, &self.topology, None, Some(&mut proxy));
            let (f_end, _) = end.reaction(|i| [w.x[3 * i], w.x[3 * i + 1], w.x[3 * i + 2]]);
            out.contact_mismatch = contact::relative_mismatch(f_end, raw);
            out.probe_force = force;
            out.contacts = contacts;
            out.force_limited = limited;
            out.penetration = geometry.penetration;
            out.tool_inside = geometry.signed_distance < 0.0;
            out.fallback = out.tool_inside || !out.converged || inward;
        }
        // contact point, depth, force => error indicator. The depth is the design's geometric
        // indentation: the tool's penetration into the reference surface (the contact geometry at
        // X_s), not the small penalty penetration into the deformed one.
        out.error_available = self.coverage.is_some();
        if let (Some(cov), Some(p)) = (&self.coverage, probe) {
            if out.contacts > 0 {
                let f = norm(&out.probe_force);
                let point = nearest.map_or(p.position, |i| {
                    [
                        self.reference[3 * i],
                        self.reference[3 * i + 1],
                        self.reference[3 * i + 2],
                    ]
                });
                let depth = state
                    .work
                    .end
                    .freeze(&p.tool(), p.stiffness, &self.reference, &self.topology, None)
                    .penetration
                    .max(0.0);
                out.error_estimate = cov.estimate(&point, depth, f);
                out.error_flag = out.error_estimate > cov.threshold();
            }
        }
        if !out.converged || out.fallback {
            out.error_flag = true;
        }
        Ok(out)
    }

    /// One round's Newton from the current xi: with `frozen_first` (and a contact), first with the
    /// contact weights frozen, then (if that converged) with the weights of the current gaps. Adds the iterations to `iterations`; returns (iterations, converged, |R|) of the
    /// last pass.
    fn round_newton(
        &self,
        state: &mut RomState,
        probe: Option<&Probe>,
        frozen_first: bool,
        iterations: &mut usize,
    ) -> (usize, bool, f64) {
        let mut result = (0, true, 0.0);
        for live in [false, true] {
            // (Without contact elements the weights do not matter: one pass.)
            if !live && (!frozen_first || state.work.contact.is_empty()) {
                continue;
            }
            state.work.live_weights = live;
            result = self.newton(state, probe);
            *iterations += result.0;
            if !result.1 {
                break;
            }
        }
        result
    }

    /// The state's xi => its surface positions (work.x), noted as those of that xi.
    fn reconstruct_state(&self, state: &mut RomState) {
        self.reconstruct(&state.xi, &mut state.work.x);
        state.work.x_of.copy_from_slice(&state.xi);
    }

    /// xi => x = X_s + B_s xi (3s): B_s xi as r column updates (each entry sums in the order of
    /// the row's dot product, so the bits are those of X_s + row . xi; the updates vectorise).
    fn reconstruct(&self, xi: &[f64], x: &mut [f64]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            return unsafe { self.reconstruct_avx2(xi, x) };
        }
        self.reconstruct_body(xi, x)
    }

    /// [`Self::reconstruct_body`] compiled for AVX2 (same operations, 4 wide).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn reconstruct_avx2(&self, xi: &[f64], x: &mut [f64]) {
        self.reconstruct_body(xi, x)
    }

    #[inline(always)]
    fn reconstruct_body(&self, xi: &[f64], x: &mut [f64]) {
        x.fill(0.0);
        for (col, &z) in self.basis_t.chunks_exact(x.len()).zip(xi) {
            for (o, b) in x.iter_mut().zip(col) {
                *o += b * z;
            }
        }
        for (o, x0) in x.iter_mut().zip(&self.reference) {
            *o += x0;
        }
    }
}
