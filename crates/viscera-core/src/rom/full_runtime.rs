//! The full nonlinear model as an online model, beside [`ReducedRuntime`](super::ReducedRuntime):
//! one quasi-static viscoelastic step per call with the probe (a sphere or a capsule) in penalty contact, so the
//! real-time loop can step either and a viewer can switch between them row for row.
//!
//! | symbol | size   | field / meaning                                                       |
//! |--------|--------|-----------------------------------------------------------------------|
//! | model  |        | `FullRuntime::model`: mesh, material, Prony series, supports (no probe) |
//! | s      |        | `FullRuntime::surface_nodes`: the surface rows, in the caller's order |
//! | X_s    | 3s     | `FullRuntime::reference`: reference surface positions [m]            |
//! | u      | 3N     | `FullState::state`: displacements and QLV variables ([`State`])      |
//! | x_s    | 3s     | `FullState::x`: surface positions X_s + u_s after the last step [m]   |
//!
//! A step of length dt (stages in [`FullRuntime::step`]):
//!
//! ```text
//! contact     = the triangle penalty law of crate::contact, frozen at x_s of the step start
//! R(u) = f_int(u; QLV history, dt) - f_ext(t + dt) - f_contact(u) = 0
//! ```
//!
//! solved by Newton with line search and cut-back ([`Solver::step_quasi_static`], contact term as
//! in [`crate::interaction`]); if the contact frozen at the end positions gives a reaction there
//! that differs from the step's by more than [`crate::contact::CONTACT_RTOL`], the contact is
//! frozen there and the step redone (at most [`crate::contact::MAX_CONTACT_ROUNDS`] rounds, and
//! only within [`FullRuntimeParams::time_budget_s`]). The reaction on the probe is F = -sum_i f_i, the same
//! definition as the reduced runtime's, bounded by [`crate::contact::MAX_FORCE`].
//!
//! A step whose Newton iteration fails (after its cut-backs) stops the contact rounds, keeps the
//! last converged state (its last converged substep in the first round, the previous round's end
//! in a later one) and reports `converged = false` and `fallback`: its force is the frozen contact's reaction at that converged state (the
//! force of the new probe position against the last surface the model reached: continuous in
//! the probe position, bounded), never the unconverged iterate's.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use super::runtime::{StepOutput, DEFAULT_STIFFNESS_FACTOR};
use crate::assembly::global::{evaluate, Evaluation};
use crate::contact::{self, bounding_box, Probe, SurfaceTopology};
use crate::error::{Error, Result};
use crate::interaction::{local_boundary_triangles, local_touchable_triangles, Interaction, ProbeContact};
use crate::model::Model;
use crate::params::NewtonParams;
use crate::solver::linear::LinearSolver;
use crate::solver::Solver;
use crate::state::State;

/// Source of unique runtime identities (a state is only stepped by the runtime that made it).
static NEXT_ID: AtomicU64 = AtomicU64::new(1);

/// Surface nodes sampled for the default contact stiffness (evenly over the surface list).
const STIFFNESS_SAMPLES: usize = 12;

/// Settings of a [`FullRuntime`]; each field gives its default, range and unit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FullRuntimeParams {
    /// Longest step the real-time loop takes \[s\]: the wall time elapsed since the last step is
    /// capped to it (so a stall does not produce one huge creep step). Default 0.05, range
    /// (0, 10]. Direct calls of [`FullRuntime::step`] use their `dt` as given.
    pub max_dt: f64,
    /// Newton settings of each step. Default: 12 iterations, rtol 1e-6, line search, at most 1
    /// cut-back (a step that still fails keeps its last converged substep and reports
    /// `converged = false`, `fallback = true`): a failing step costs at most about 3 x 12
    /// iterations instead of seconds.
    pub newton: NewtonParams,
    /// Wall-time budget of one step \[s\]: no contact round starts after it is spent (the step
    /// then ends with the contact it has). Default 0.2, range (0, 60].
    pub time_budget_s: f64,
    /// Most contact rounds of one step (each redoes the step with the contact frozen again, see
    /// [`crate::contact::next_freeze`]). Default [`crate::contact::MAX_CONTACT_ROUNDS`] (5), range
    /// [1, [`crate::contact::MAX_CONFIGURABLE_ROUNDS`]]; an offline reference solve raises it (and
    /// the time budget) so that its rounds end consistent (`StepOutput::contact_mismatch`).
    pub contact_rounds: usize,
}

impl Default for FullRuntimeParams {
    fn default() -> Self {
        Self {
            max_dt: 0.05,
            newton: NewtonParams {
                max_iterations: 12,
                rtol: 1e-6,
                max_cutbacks: 1,
                ..NewtonParams::default()
            },
            time_budget_s: 0.2,
            contact_rounds: contact::MAX_CONTACT_ROUNDS,
        }
    }
}

impl FullRuntimeParams {
    /// Checks ranges.
    pub fn validate(&self) -> Result<()> {
        if !(self.max_dt.is_finite() && self.max_dt > 0.0 && self.max_dt <= 10.0) {
            return Err(Error::Parameter(format!(
                "max_dt = {} must lie in (0, 10] seconds (e.g. 0.05)",
                self.max_dt
            )));
        }
        if !(self.time_budget_s.is_finite() && self.time_budget_s > 0.0 && self.time_budget_s <= 60.0) {
            return Err(Error::Parameter(format!(
                "time_budget_s = {} must lie in (0, 60] seconds (e.g. 0.2)",
                self.time_budget_s
            )));
        }
        if !(1..=contact::MAX_CONFIGURABLE_ROUNDS).contains(&self.contact_rounds) {
            return Err(Error::Parameter(format!(
                "contact_rounds = {} must lie in [1, {}] (e.g. {})",
                self.contact_rounds,
                contact::MAX_CONFIGURABLE_ROUNDS,
                contact::MAX_CONTACT_ROUNDS
            )));
        }
        self.newton.validate()
    }
}

/// The immutable online full model (share with `Arc`; each [`FullState`] carries its own solver
/// workspace).
#[derive(Debug, Clone)]
pub struct FullRuntime {
    id: u64,
    model: Arc<Model>,
    surface_nodes: Vec<usize>,
    triangles: Vec<[usize; 3]>,
    reference: Vec<f64>,
    /// Adjacency of the surface triangles (contact pseudo-normals).
    topology: SurfaceTopology,
    /// Bounding box of the mesh [m] (probe positions must lie near it).
    bbox: ([f64; 3], [f64; 3]),
    params: FullRuntimeParams,
    default_stiffness: f64,
}

/// The mutable state of a [`FullRuntime`]: the model's [`State`] plus the solver workspace and
/// scratch of a step (droppable; sized once).
#[derive(Debug)]
pub struct FullState {
    /// Displacements, QLV internal variables, time; written by the Newton stage.
    state: State,
    /// Newton workspace (keeps the symbolic factorisation across steps).
    solver: Solver,
    /// The state at the start of the step, for redoing it with missed contacts.
    backup: State,
    /// The end of the last converged contact round, restored if the next round fails.
    round_end: State,
    /// Surface positions x_s (3s) [m] of `state`; written after every step.
    x: Vec<f64>,
    /// Surface positions at the start of the step (3s) [m].
    x_start: Vec<f64>,
    /// Surface positions the step's contact was last frozen at (3s) [m] ([`contact::next_freeze`]).
    x_freeze: Vec<f64>,
    /// The step's interaction (its buffers are reused).
    interaction: Interaction,
    /// The contact proxy: where the tool touches the surface, tracked across steps
    /// ([`contact::Proxy`]).
    proxy: contact::Proxy,
    runtime_id: u64,
}

impl FullState {
    /// The model's state (displacements, QLV variables, time).
    pub fn state(&self) -> &State {
        &self.state
    }
    /// Time t \[s\].
    pub fn time(&self) -> f64 {
        self.state.time()
    }
    /// Solver timings accumulated since the state was made.
    pub fn timings(&self) -> crate::Timings {
        self.solver.timings()
    }
}

impl FullRuntime {
    /// The full model `model` stepped online with the probe touching `surface_nodes` (rows of
    /// the surface positions, in this order; typically the same list as the reduced runtime's).
    ///
    /// Errors: an empty or repeated or out-of-range surface list ([`Error::Parameter`]), invalid
    /// parameters, or a model whose initial tangent cannot be factorised.
    pub fn new(model: Arc<Model>, surface_nodes: Vec<usize>, params: FullRuntimeParams) -> Result<Self> {
        params.validate()?;
        if surface_nodes.is_empty() {
            return Err(Error::Parameter(
                "surface_nodes is empty: the probe needs surface nodes to touch".into(),
            ));
        }
        let triangles = local_boundary_triangles(&model, &surface_nodes)?;
        let reference: Vec<f64> = surface_nodes.iter().flat_map(|&a| model.mesh.points()[a]).collect();
        // The contact surface: the triangles not all of whose nodes are fixed.
        let touchable = local_touchable_triangles(&model, &surface_nodes, &triangles)?;
        let topology = SurfaceTopology::new(surface_nodes.len(), &touchable).with_reference(&reference);
        let bbox = bounding_box(&model.mesh.points().iter().flatten().copied().collect::<Vec<f64>>());
        let default_stiffness = point_stiffness_median(&model, &surface_nodes)?.ok_or_else(|| {
            Error::Parameter("no surface node can move (all are fixed): the probe could never deform the model".into())
        })? * DEFAULT_STIFFNESS_FACTOR;
        Ok(Self {
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            model,
            surface_nodes,
            triangles,
            reference,
            topology,
            bbox,
            params,
            default_stiffness,
        })
    }

    /// The model stepped.
    pub fn model(&self) -> &Arc<Model> {
        &self.model
    }
    /// The settings.
    pub fn params(&self) -> &FullRuntimeParams {
        &self.params
    }
    /// Number of nodes n.
    pub fn n_nodes(&self) -> usize {
        self.model.mesh.n_nodes()
    }
    /// Number of surface nodes s.
    pub fn n_surface(&self) -> usize {
        self.surface_nodes.len()
    }
    /// Surface node indices (s), the row order of every surface array.
    pub fn surface_nodes(&self) -> &[usize] {
        &self.surface_nodes
    }
    /// Boundary triangles whose three nodes are surface nodes, in surface-local indices.
    pub fn surface_triangles(&self) -> &[[usize; 3]] {
        &self.triangles
    }
    /// Reference surface positions X_s (3s) \[m\].
    pub fn reference_surface(&self) -> &[f64] {
        &self.reference
    }

    /// The default penalty stiffness k_pen [N/m]: [`DEFAULT_STIFFNESS_FACTOR`] (50) times the
    /// median point stiffness 1 / max_d C_a,dd of up to 12 surface nodes spread over the list,
    /// C_a the 3 x 3 compliance of node a from the initial (instantaneous, u = 0) tangent: the
    /// reduced runtime's definition with the full model's compliance (which is softer than a
    /// reduced basis's, so this default is lower than a reduced model's).
    pub fn default_contact_stiffness(&self) -> f64 {
        self.default_stiffness
    }

    /// A new state at rest at t = 0.
    pub fn new_state(&self) -> FullState {
        let mut solver = Solver::new(self.params.newton);
        solver.bind(&self.model);
        let state = State::new(&self.model);
        FullState {
            backup: state.clone(),
            round_end: state.clone(),
            state,
            solver,
            x: self.reference.clone(),
            x_start: self.reference.clone(),
            x_freeze: self.reference.clone(),
            interaction: Interaction::default(),
            proxy: contact::Proxy::default(),
            runtime_id: self.id,
        }
    }

    fn check_state(&self, st: &FullState) -> Result<()> {
        if st.runtime_id != self.id {
            return Err(Error::StateMismatch(
                "this FullState was created by another FullRuntime; use runtime.new_state()".into(),
            ));
        }
        Ok(())
    }

    /// Puts `st` back at rest at t = 0 (keeps the solver workspace).
    pub fn reset(&self, st: &mut FullState) -> Result<()> {
        self.check_state(st)?;
        st.state = State::new(&self.model);
        st.x.copy_from_slice(&self.reference);
        st.proxy.clear();
        Ok(())
    }

    /// Surface positions x_s (3s) \[m\] of `st`, node order of [`Self::surface_nodes`] (cached).
    pub fn surface_positions(&self, st: &FullState, out: &mut [f64]) -> Result<()> {
        self.check_state(st)?;
        if out.len() != st.x.len() {
            return Err(Error::Parameter(format!(
                "output buffer has length {}, expected 3s = {}",
                out.len(),
                st.x.len()
            )));
        }
        out.copy_from_slice(&st.x);
        Ok(())
    }

    /// Displacements of all nodes u (3N) \[m\] of `st`.
    pub fn displacement<'a>(&self, st: &'a FullState) -> Result<&'a [f64]> {
        self.check_state(st)?;
        Ok(st.state.displacement())
    }

    /// One quasi-static step of length `dt` \[s\] with an optional probe; see the module
    /// documentation. Newton failure (after cut-backs) is not an error: the state keeps its last
    /// converged substep and the output says `converged = false`. Errors: invalid `dt` or probe,
    /// or a state of another runtime.
    pub fn step(&self, st: &mut FullState, probe: Option<&Probe>, dt: f64) -> Result<StepOutput> {
        self.check_state(st)?;
        if !(dt.is_finite() && dt > 0.0) {
            return Err(Error::Parameter(format!(
                "time step dt = {dt} must be a positive finite time in seconds"
            )));
        }
        if let Some(p) = probe {
            p.validate()?;
            p.check_within(self.bbox.0, self.bbox.1)?;
        }
        let started = std::time::Instant::now();
        // x_s, probe => contact frozen at the step start
        st.x_start.copy_from_slice(&st.x);
        let mut entry = None;
        match probe {
            Some(p) => {
                let c = match st.interaction.contact.take() {
                    Some(mut c) => {
                        c.set_probe(*p);
                        c
                    }
                    None => ProbeContact::empty(*p)?,
                };
                st.interaction.contact = Some(c);
                self.freeze(st, false);
                entry = st.proxy.triangle;
                st.backup.clone_from(&st.state);
            }
            None => {
                st.interaction.contact = None;
                st.proxy.clear();
            }
        }
        let mut out = StepOutput {
            converged: true,
            ..Default::default()
        };
        let mut scratch = contact::SurfaceContact::default();
        let mut previous = f64::INFINITY; // the first round's end: a plain freeze
        for round in 0..self.params.contact_rounds {
            if probe.is_some() {
                out.rounds = round + 1;
            }
            if round > 0 {
                // Keep the last round's converged end (restored if this round fails), then redo
                // the step from its start with the contact frozen at that end.
                st.round_end.clone_from(&st.state);
                st.state.clone_from(&st.backup);
            }
            // state_n, interaction => state_{n+1} (Newton, cut-back)
            let FullState {
                state,
                solver,
                interaction,
                ..
            } = st;
            match solver.step_quasi_static(&self.model, state, dt, interaction) {
                Ok(info) => {
                    out.iterations += info.iterations;
                    out.converged = true;
                }
                Err(e @ (Error::Parameter(_) | Error::StateMismatch(_))) => return Err(e),
                Err(_) => {
                    out.converged = false;
                    if round > 0 {
                        // No further round on an unconverged state: back to the last round's
                        // converged end, where the contact is frozen (its force is the law's there).
                        st.state.clone_from(&st.round_end);
                    }
                }
            }
            // u => x_s
            self.gather_surface(st);
            // x_s, probe => contact inconsistent at the end (redo the step with it frozen there)
            let in_budget = started.elapsed().as_secs_f64() < self.params.time_budget_s;
            let last = round + 1 == self.params.contact_rounds;
            let Some(p) = probe.filter(|_| !last && out.converged && in_budget) else {
                break;
            };
            let mismatch = self.mismatch(st, p, &mut scratch);
            if mismatch <= contact::CONTACT_RTOL {
                break;
            }
            contact::next_freeze(&mut st.x_freeze, &st.x, mismatch, previous);
            // Every later round damps (previous = 0): each step's rounds restart from a freeze at
            // the step start, and with plain rounds while the mismatch contracted an 8 mm press set
            // at once on the test block ended every step at the 5-round limit on one of two states
            // (mismatch 0.24, the force's lateral part swinging step to step; tests/it/contact.rs).
            previous = 0.0;
            self.freeze(st, true);
        }
        // u, contact => probe reaction (bounded), contacts, penetration
        if let (Some(c), Some(p)) = (&st.interaction.contact, probe) {
            let (raw, contacts) = c.reaction(&self.model, &st.state.u);
            // Never into the organ (the reduced runtime's guarantee, one owner: the contact module).
            let (force, inward) = contact::outward_reaction(raw, contacts, entry, &self.topology, &self.reference);
            let (force, limited) = contact::bound_force(force, contact::MAX_FORCE);
            let mut end = contact::SurfaceContact::default();
            let mut proxy = st.proxy;
            let geometry = end.freeze_tracked(&p.tool(), p.stiffness, &st.x, &self.topology, None, Some(&mut proxy));
            let x = &st.x;
            let (f_end, _) = end.reaction(|i| [x[3 * i], x[3 * i + 1], x[3 * i + 2]]);
            out.contact_mismatch = contact::relative_mismatch(f_end, raw);
            out.probe_force = force;
            out.contacts = contacts;
            out.force_limited = limited;
            out.penetration = geometry.penetration;
            out.tool_inside = geometry.signed_distance < 0.0;
            out.fallback = out.tool_inside || !out.converged || inward;
        }
        Ok(out)
    }

    /// x_s = X_s + u_s.
    fn gather_surface(&self, st: &mut FullState) {
        for (i, &a) in self.surface_nodes.iter().enumerate() {
            for k in 0..3 {
                st.x[3 * i + k] = self.reference[3 * i + k] + st.state.u[3 * a + k];
            }
        }
    }

    /// Freezes the step's contact at the step-start (`later_round` false; the round freeze then
    /// starts there) or at the round freeze positions `x_freeze` ([`contact::next_freeze`]).
    fn freeze(&self, st: &mut FullState, later_round: bool) {
        let FullState {
            interaction,
            x_freeze,
            x_start,
            proxy,
            ..
        } = st;
        if !later_round {
            x_freeze.copy_from_slice(x_start);
        }
        if let Some(c) = interaction.contact.as_mut() {
            c.freeze_tracked(
                if later_round { x_freeze } else { x_start },
                &self.topology,
                &self.surface_nodes,
                proxy,
            );
        }
    }

    /// The mismatch of the frozen contact's reaction at the current surface positions with the
    /// reaction of the contact frozen there ([`contact::reaction_mismatch`]; 0 without contact).
    fn mismatch(&self, st: &FullState, p: &Probe, scratch: &mut contact::SurfaceContact) -> f64 {
        let Some(c) = st.interaction.contact.as_ref() else {
            return 0.0;
        };
        let (f_step, _) = c.reaction(&self.model, &st.state.u);
        contact::reaction_mismatch(
            f_step,
            &p.tool(),
            p.stiffness,
            &st.x,
            &self.topology,
            &st.proxy,
            scratch,
        )
    }
}

/// Median over up to [`STIFFNESS_SAMPLES`] movable nodes of 1 / max_d C_a,dd (initial tangent).
fn point_stiffness_median(model: &Model, nodes: &[usize]) -> Result<Option<f64>> {
    let mut ev = Evaluation::default();
    evaluate(model, &vec![0.0; model.n_dofs()], None, true, 0.0, &mut ev)?;
    let fp = &model.free;
    let mut lin = LinearSolver::default();
    let movable: Vec<usize> = nodes
        .iter()
        .copied()
        .filter(|&a| (0..3).any(|d| fp.to_free[3 * a + d] != usize::MAX))
        .collect();
    if movable.is_empty() {
        return Ok(None);
    }
    let m = STIFFNESS_SAMPLES.min(movable.len());
    let mut k = Vec::with_capacity(m);
    let mut rhs = vec![0.0; fp.n()];
    for j in 0..m {
        let a = movable[j * movable.len() / m];
        let mut worst = 0.0f64;
        for d in 0..3 {
            let f = fp.to_free[3 * a + d];
            if f == usize::MAX {
                continue;
            }
            rhs.fill(0.0);
            rhs[f] = 1.0;
            lin.solve(fp, &ev.k, &mut rhs)?;
            worst = worst.max(rhs[f]);
        }
        if worst > 0.0 && worst.is_finite() {
            k.push(1.0 / worst);
        }
    }
    if k.is_empty() {
        return Ok(None);
    }
    k.sort_by(f64::total_cmp);
    Ok(Some(k[k.len() / 2]))
}
