//! Node-patch local bases online (docs/local-bases.md): a [`PatchedRuntime`] holds one reduced
//! model per patch centre (a free surface node), each with its own basis V_p (3n x r_p,
//! orthonormal) and its own hyper-reduction, and steps the one whose centre is nearest to where
//! the organ is loaded. Every step is the active patch's [`ReducedRuntime::step_loaded`]: the
//! Newton stage, the contact and the error indicator are that code, not a copy.
//!
//! * **Selection.** The load point is the probe centre (a sphere's contact point lies on the
//!   surface normal through it, so on the scale of a patch spacing it picks the same centre) or,
//!   without a probe, the reference position of the surface node with the largest external force;
//!   no load keeps the active patch. The active patch a changes to the nearest centre b only when
//!   |x - c_a| - |x - c_b| > h s (s the centre spacing, h the hysteresis fraction), so a load on a
//!   cell boundary does not chatter between two patches.
//! * **State transfer** at a switch a -> b: u = V_a xi_a, xi_b = V_b^T u (the Galerkin projection,
//!   exact for u in span V_b), and the transfer error ||(I - V_b V_b^T) u|| / ||u|| reported in
//!   the step output ([`PatchedStepOutput::transfer_error`]).
//! * **QLV history across a switch.** The internal variables live at each patch's sampled
//!   elements. Every step, after the active patch's step, each neighbour j of the active patch
//!   (the neighbour table: centres within a few spacings) is advanced by the exact recurrence of
//!   its own operator at xi_j = V_j^T V_a xi_a (the r_j x r_a matrices V_j^T V_a are precomputed):
//!   begin_step(dt) and commit(xi_j), no Newton; with the active patch's own commit this is what
//!   the force does not need, so [`PatchedRuntime::step_force`] returns before it and
//!   [`PatchedRuntime::finish_step`] (or the next step) runs it. The history a neighbour holds at a switch is then
//!   the one its own model would hold had it followed the projection of the active trajectory,
//!   i.e. consistent with the state xi_b = V_b^T u it receives (the history of the exact u at its
//!   elements would pair the new model's elastic stress of V_b V_b^T u with the stress history of
//!   another field). Cost per step: a commit per neighbour (element stresses at its sampled
//!   elements; no tangent). A patch that enters the neighbour ring after a switch without having
//!   been advanced at every step since the last time it was current starts from its projected
//!   state with no stored history; at the switch itself the new active patch was always in the
//!   ring (when it was not, e.g. a jump of the load across the organ, the same holds and the step
//!   output says `history_restarted`).
//! * **A switch that fails.** The transferred state is not an equilibrium of the new model (by the
//!   transfer error); the reduced Newton's line search (`newton.rs`) carries it there from far
//!   off. If the new patch's Newton still fails from it (an iterate inverts an element, or no
//!   convergence), the switch is undone (the new patch's state restored), the old patch takes
//!   the step, the output says `switch_refused`, and that switch is not tried again until the
//!   load point has moved by h s from where it failed.

use std::sync::Arc;

use super::*;

/// Default hysteresis: switch when the new centre is nearer by a quarter of the centre spacing.
pub const DEFAULT_HYSTERESIS: f64 = 0.25;

/// A state whose displacement ||u|| = ||xi|| (orthonormal basis) is below this is at rest \[m\]: the
/// free steps of an unloaded organ leave round-off (1e-17 m), not an exact zero, and a loop steps
/// many of them before the first touch.
const REST_DISPLACEMENT: f64 = 1e-12;

/// Largest deviation of V_p^T V_p from the identity accepted for a patch basis (the transfer
/// xi_b = V_b^T u assumes orthonormal columns).
const ORTHONORMAL_TOL: f64 = 1e-8;

fn invalid(msg: String) -> Error {
    Error::ReducedModel(msg)
}

/// The patched online model (immutable; build once, share, step many [`PatchedState`]s).
#[derive(Debug, Clone)]
pub struct PatchedRuntime {
    id: u64,
    patches: Vec<Arc<ReducedRuntime>>,
    centres: Vec<[f64; 3]>,
    spacing: f64,
    hysteresis: f64,
    neighbours: Vec<Vec<usize>>,
    /// cross[a][k] = V_j^T V_a (r_j x r_a row-major), j = neighbours[a][k].
    cross: Vec<Vec<Vec<f64>>>,
    default_stiffness: f64,
}

/// The state of a [`PatchedRuntime`]: the active patch and one [`RomState`] per patch.
#[derive(Debug, Clone, PartialEq)]
pub struct PatchedState {
    active: usize,
    states: Vec<RomState>,
    /// True for patches whose internal variables were advanced at every step (the neighbour ring
    /// of the active patch, and every patch while the organ has not moved).
    current: Vec<bool>,
    switches: u64,
    /// The last refused switch: the patch and the load point where its step failed.
    refused: Option<(usize, [f64; 3])>,
    /// Scratch: all-node displacements (3n) at a switch.
    u: Vec<f64>,
    /// dt \[s\] of the last step while what its force does not need (the active patch's commit
    /// and the neighbours' advance) has not run yet ([`PatchedRuntime::step_force`]).
    pending: Option<f64>,
    runtime_id: u64,
}

impl PatchedState {
    /// The active patch.
    pub fn active_patch(&self) -> usize {
        self.active
    }
    /// Number of patch switches since the state was made or reset.
    pub fn switches(&self) -> u64 {
        self.switches
    }
    /// Time t \[s\].
    pub fn time(&self) -> f64 {
        self.states[self.active].t
    }
    /// Reduced coordinates of the active patch (r_active).
    pub fn xi(&self) -> &[f64] {
        &self.states[self.active].xi
    }
    /// The state of patch `p` (the active one, or a neighbour advanced alongside).
    pub fn patch_state(&self, p: usize) -> &RomState {
        &self.states[p]
    }
    /// True after [`PatchedRuntime::step_force`] until [`PatchedRuntime::finish_step`] (or the
    /// next step) has run the step's remaining work.
    pub fn step_pending(&self) -> bool {
        self.pending.is_some()
    }
}

/// What a step of a [`PatchedRuntime`] reports: the active patch's [`StepOutput`] and the patch
/// bookkeeping.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PatchedStepOutput {
    /// The step of the active patch's model.
    pub step: StepOutput,
    /// The patch that took the step.
    pub patch: usize,
    /// True if the step started with a switch of the active patch.
    pub switched: bool,
    /// At a switch, ||(I - V_new V_new^T) u|| / ||u|| of the transferred displacement u (0
    /// otherwise, and 0 for u = 0).
    pub transfer_error: f64,
    /// True if the new active patch had no current history (it was outside the neighbour ring).
    pub history_restarted: bool,
    /// True if a switch was tried and undone because the new patch's step failed from the
    /// transferred state; the old patch took the step, and the same switch is not tried again
    /// until the load point has moved by the hysteresis distance.
    pub switch_refused: bool,
}

impl PatchedRuntime {
    /// Builds the patched model from one reduced runtime per patch (each with orthonormal basis
    /// columns), the patch centres (P) \[m\], the centre spacing \[m\] (> 0), the neighbour table (per
    /// patch, the other patches whose histories are kept current while it is active) and the
    /// hysteresis fraction h in [0, 1].
    ///
    /// Errors ([`Error::ReducedModel`]): no patch, counts that do not match, patches on different
    /// meshes or surfaces, a basis that is not orthonormal, a neighbour index out of range or
    /// naming the patch itself, a non-finite centre, spacing or hysteresis out of range.
    pub fn new(
        patches: Vec<Arc<ReducedRuntime>>,
        centres: Vec<[f64; 3]>,
        spacing: f64,
        neighbours: Vec<Vec<usize>>,
        hysteresis: f64,
    ) -> Result<Self> {
        let np = patches.len();
        if np == 0 {
            return Err(invalid("a patched model needs at least one patch".into()));
        }
        if centres.len() != np || neighbours.len() != np {
            return Err(invalid(format!(
                "{np} patches but {} centres and {} neighbour lists: pass one of each per patch",
                centres.len(),
                neighbours.len()
            )));
        }
        if !(spacing.is_finite() && spacing > 0.0) {
            return Err(invalid(format!(
                "patch spacing {spacing} must be a positive length in metres"
            )));
        }
        if !(0.0..=1.0).contains(&hysteresis) {
            return Err(invalid(format!(
                "hysteresis {hysteresis} must be a fraction of the spacing in [0, 1]"
            )));
        }
        if let Some(p) = centres.iter().position(|c| c.iter().any(|v| !v.is_finite())) {
            return Err(invalid(format!("patch centre {p} is not finite: {:?}", centres[p])));
        }
        let first = &patches[0];
        for (p, rt) in patches.iter().enumerate() {
            if rt.n_nodes != first.n_nodes || rt.surface_nodes != first.surface_nodes || rt.triangles != first.triangles
            {
                return Err(invalid(format!(
                    "patch {p} is built on another mesh or surface than patch 0 ({} nodes, {} surface nodes against \
                     {} and {}): build every patch on the same model and surface",
                    rt.n_nodes,
                    rt.surface_nodes.len(),
                    first.n_nodes,
                    first.surface_nodes.len()
                )));
            }
            let dev = orthonormality_defect(rt);
            if dev > ORTHONORMAL_TOL {
                return Err(invalid(format!(
                    "the basis of patch {p} is not orthonormal (max |V^T V - I| = {dev:.2e}): orthonormalise its \
                     columns (QR) before building the patched model"
                )));
            }
        }
        let mut table = Vec::with_capacity(np);
        for (p, list) in neighbours.into_iter().enumerate() {
            let mut list = list;
            list.sort_unstable();
            list.dedup();
            if let Some(&j) = list.iter().find(|&&j| j >= np || j == p) {
                return Err(invalid(format!(
                    "neighbour {j} of patch {p} is {}: neighbours are other patches, 0..{np}",
                    if j == p { "the patch itself" } else { "out of range" }
                )));
            }
            table.push(list);
        }
        let cross = table
            .iter()
            .enumerate()
            .map(|(a, list)| list.iter().map(|&j| gram(&patches[j], &patches[a])).collect())
            .collect();
        let mut k: Vec<f64> = patches.iter().map(|rt| rt.default_stiffness).collect();
        k.sort_by(f64::total_cmp);
        Ok(Self {
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            default_stiffness: k[k.len() / 2],
            patches,
            centres,
            spacing,
            hysteresis,
            neighbours: table,
            cross,
        })
    }

    /// Number of patches P.
    pub fn n_patches(&self) -> usize {
        self.patches.len()
    }
    /// The reduced model of patch `p`.
    pub fn patch(&self, p: usize) -> &ReducedRuntime {
        &self.patches[p]
    }
    /// Patch centres (P) \[m\].
    pub fn centres(&self) -> &[[f64; 3]] {
        &self.centres
    }
    /// Centre spacing \[m\].
    pub fn spacing(&self) -> f64 {
        self.spacing
    }
    /// Hysteresis fraction h of the spacing.
    pub fn hysteresis(&self) -> f64 {
        self.hysteresis
    }
    /// Neighbours of patch `p` (sorted).
    pub fn neighbours(&self, p: usize) -> &[usize] {
        &self.neighbours[p]
    }
    /// Number of nodes n.
    pub fn n_nodes(&self) -> usize {
        self.patches[0].n_nodes
    }
    /// Number of surface nodes s.
    pub fn n_surface(&self) -> usize {
        self.patches[0].n_surface()
    }
    /// Surface node indices into the full mesh (s).
    pub fn surface_nodes(&self) -> &[usize] {
        self.patches[0].surface_nodes()
    }
    /// Surface triangles in surface-local indices.
    pub fn surface_triangles(&self) -> &[[usize; 3]] {
        self.patches[0].surface_triangles()
    }
    /// Reference surface positions X_s (3s) \[m\].
    pub fn reference_surface(&self) -> &[f64] {
        self.patches[0].reference_surface()
    }
    /// Default penalty stiffness [N/m]: the median of the patches' defaults (one value for the
    /// whole surface, so a switch does not change the contact law).
    pub fn default_contact_stiffness(&self) -> f64 {
        self.default_stiffness
    }

    /// A state at rest at t = 0, patch 0 active (the first load selects its patch without
    /// hysteresis: every patch's history is that of rest).
    pub fn new_state(&self) -> PatchedState {
        PatchedState {
            active: 0,
            states: self.patches.iter().map(|rt| rt.new_state()).collect(),
            current: vec![true; self.patches.len()],
            switches: 0,
            refused: None,
            u: vec![0.0; 3 * self.n_nodes()],
            pending: None,
            runtime_id: self.id,
        }
    }

    fn check_state(&self, state: &PatchedState) -> Result<()> {
        if state.runtime_id != self.id {
            return Err(Error::StateMismatch(
                "this PatchedState was created by another PatchedRuntime; use runtime.new_state()".into(),
            ));
        }
        Ok(())
    }

    /// Resets `state` to rest at t = 0.
    pub fn reset(&self, state: &mut PatchedState) -> Result<()> {
        self.check_state(state)?;
        *state = self.new_state();
        Ok(())
    }

    /// The nearest centre to `x` and its distance \[m\].
    pub fn nearest_centre(&self, x: &[f64; 3]) -> (usize, f64) {
        let mut best = (0, f64::INFINITY);
        for (p, c) in self.centres.iter().enumerate() {
            let d = distance(c, x);
            if d < best.1 {
                best = (p, d);
            }
        }
        best
    }

    /// The patch to step for a load at `x` from active patch `active` (the hysteresis rule of the
    /// module documentation; `free`: no hysteresis, the nearest centre).
    pub fn select(&self, active: usize, x: &[f64; 3], free: bool) -> usize {
        let (best, d_best) = self.nearest_centre(x);
        if best == active || free {
            return best;
        }
        if distance(&self.centres[active], x) - d_best > self.hysteresis * self.spacing {
            best
        } else {
            active
        }
    }

    /// xi_from (r_from) of patch `from` => xi_to = V_to^T V_from xi_from (r_to) and the transfer
    /// error ||(I - V_to V_to^T) u|| / ||u|| of u = V_from xi_from (0 for u = 0). O(n r).
    pub fn transfer(&self, from: usize, xi_from: &[f64], to: usize) -> Result<(Vec<f64>, f64)> {
        let (a, b) = (self.patches.get(from), self.patches.get(to));
        let (Some(a), Some(b)) = (a, b) else {
            return Err(Error::Parameter(format!(
                "patches {from} and {to} must both be < {}",
                self.patches.len()
            )));
        };
        if xi_from.len() != a.r {
            return Err(Error::Parameter(format!(
                "xi has length {}, patch {from} has r = {} modes",
                xi_from.len(),
                a.r
            )));
        }
        let mut u = vec![0.0; 3 * a.n_nodes];
        let mut xi = vec![0.0; b.r];
        let err = project(a, b, xi_from, &mut u, &mut xi);
        Ok((xi, err))
    }

    /// One step with an optional probe: [`ReducedRuntime::step`] of the selected patch.
    pub fn step(&self, state: &mut PatchedState, probe: Option<&Probe>, dt: f64) -> Result<PatchedStepOutput> {
        self.step_loaded(state, probe, None, dt)
    }

    /// [`Self::step`] with external surface forces (3s) \[N\]: selection, transfer at a switch,
    /// the active patch's [`ReducedRuntime::step_loaded`], then the neighbours' histories.
    pub fn step_loaded(
        &self,
        state: &mut PatchedState,
        probe: Option<&Probe>,
        surface_force: Option<&[f64]>,
        dt: f64,
    ) -> Result<PatchedStepOutput> {
        let out = self.step_force_loaded(state, probe, surface_force, dt)?;
        self.run_pending(state);
        Ok(out)
    }

    /// The part of [`Self::step`] the force needs: selection, transfer, the active patch's
    /// [`ReducedRuntime::step_force_loaded`]. What the force does not read, the active patch's
    /// commit of its QLV history and the neighbours' advance (module documentation), is left for
    /// [`Self::finish_step`] (after a haptic loop has sent the force) or else for the start of
    /// the next step, so every step starts from the state [`Self::step`] gives, bit for bit.
    pub fn step_force(&self, state: &mut PatchedState, probe: Option<&Probe>, dt: f64) -> Result<PatchedStepOutput> {
        self.step_force_loaded(state, probe, None, dt)
    }

    /// Runs what [`Self::step_force`] left for after the force; nothing if no step is pending.
    pub fn finish_step(&self, state: &mut PatchedState) -> Result<()> {
        self.check_state(state)?;
        self.run_pending(state);
        Ok(())
    }

    /// The pending work of the last step: the active patch's commit, then the neighbours' advance.
    fn run_pending(&self, state: &mut PatchedState) {
        if let Some(dt) = state.pending.take() {
            let a = state.active;
            self.patches[a].commit_pending(&mut state.states[a]);
            self.advance_neighbours(state, dt);
        }
    }

    /// [`Self::step_force`] with external surface forces (3s) \[N\] (see [`Self::step_loaded`]).
    pub fn step_force_loaded(
        &self,
        state: &mut PatchedState,
        probe: Option<&Probe>,
        surface_force: Option<&[f64]>,
        dt: f64,
    ) -> Result<PatchedStepOutput> {
        self.check_state(state)?;
        // the last step's remaining work, if it was left for after its force
        self.run_pending(state);
        if let Some(p) = probe {
            p.validate()?;
        }
        let s = self.n_surface();
        // the load point: the probe centre, else the most loaded surface node
        let point = match (probe, surface_force) {
            (Some(p), _) => Some(p.position),
            (None, Some(f)) if f.len() == 3 * s && f.iter().all(|v| v.is_finite()) => {
                let (mut best, mut fmax) = (None, 0.0);
                for i in 0..s {
                    let m = norm(&f[3 * i..3 * i + 3]);
                    if m > fmax {
                        (best, fmax) = (Some(i), m);
                    }
                }
                let x0 = self.reference_surface();
                best.map(|i| [x0[3 * i], x0[3 * i + 1], x0[3 * i + 2]])
            }
            // a wrong length or a non-finite force: the active patch's step names the problem
            _ => None,
        };
        let mut out = PatchedStepOutput::default();
        // (the state before a switch, restored if the new patch's step fails)
        let mut undo = None;
        if let Some(x) = point {
            let a = state.active;
            // At rest every patch holds the same (zero) state and history: choose freely.
            let at_rest = norm(&state.states[a].xi) < REST_DISPLACEMENT && state.current.iter().all(|&c| c);
            let mut b = self.select(a, &x, at_rest);
            // a switch to b that failed is not tried again until the load point has moved on
            if let Some((r, xr)) = state.refused {
                if r == b && distance(&xr, &x) < self.hysteresis * self.spacing {
                    b = a;
                }
            }
            if b != a && at_rest {
                // nothing to transfer: the first load picks its patch
                self.make_current(state, b);
            } else if b != a {
                undo = Some((a, state.states[b].clone(), state.current.clone(), x));
                out.switched = true;
                out.history_restarted = !state.current[b];
                out.transfer_error = self.switch(state, a, b);
            }
        }
        let active = state.active;
        let step = self.patches[active].step_force_loaded(&mut state.states[active], probe, surface_force, dt);
        let failed = !matches!(&step, Ok(o) if o.converged);
        let step = match undo {
            // The new patch's Newton failed from the transferred state (an iterate inverted an
            // element, or no convergence): the switch is undone and the old patch steps.
            Some((a, old_b, current, x)) if failed => {
                state.states[active] = old_b;
                state.current = current;
                state.active = a;
                state.switches -= 1;
                state.refused = Some((active, x));
                out.switched = false;
                out.switch_refused = true;
                out.history_restarted = false;
                self.patches[a].step_force_loaded(&mut state.states[a], probe, surface_force, dt)?
            }
            _ => step?,
        };
        if out.switched {
            state.refused = None;
        }
        out.patch = state.active;
        out.step = step;
        // the active patch's commit and the neighbours' advance: `run_pending`
        state.pending = Some(dt);
        Ok(out)
    }

    /// Makes b active: xi_b = V_b^T V_a xi_a, b's time and (when b's history is not current) a
    /// history restarted at its projected state; updates the ring of current patches. Returns the
    /// transfer error.
    fn switch(&self, state: &mut PatchedState, a: usize, b: usize) -> f64 {
        let (pa, pb) = (&self.patches[a], &self.patches[b]);
        let xi_a = state.states[a].xi.clone();
        let t = state.states[a].t;
        let mut xi_b = vec![0.0; pb.r];
        let err = project(pa, pb, &xi_a, &mut state.u, &mut xi_b);
        if !state.current[b] {
            restart(pb, &mut state.states[b], &xi_b, t);
        }
        state.states[b].xi.copy_from_slice(&xi_b);
        state.states[b].t = t;
        // b's neighbours that were not current: restarted at their projection of u.
        for &j in &self.neighbours[b] {
            if !state.current[j] {
                let pj = &self.patches[j];
                let mut xi_j = vec![0.0; pj.r];
                project_u(pj, &state.u, &mut xi_j);
                restart(pj, &mut state.states[j], &xi_j, t);
            }
        }
        self.make_current(state, b);
        state.switches += 1;
        err
    }

    /// b active, its ring (b and its neighbours) the current patches.
    fn make_current(&self, state: &mut PatchedState, b: usize) {
        state.current.fill(false);
        state.current[b] = true;
        for &j in &self.neighbours[b] {
            state.current[j] = true;
        }
        state.active = b;
    }

    /// After the active patch's step: each neighbour j advanced at xi_j = V_j^T V_a xi_a (begin
    /// step, commit; module documentation).
    fn advance_neighbours(&self, state: &mut PatchedState, dt: f64) {
        let a = state.active;
        let (xi_a, t) = (state.states[a].xi.clone(), state.states[a].t);
        let ra = self.patches[a].r;
        let loads = SurfaceLoads {
            loaded: &[],
            nearest: None,
        };
        for (k, &j) in self.neighbours[a].iter().enumerate() {
            let pj = &self.patches[j];
            let st = &mut state.states[j];
            let c = &self.cross[a][k];
            for (x, row) in st.xi.iter_mut().zip(c.chunks_exact(ra)) {
                *x = dot(row, &xi_a);
            }
            pj.operator.begin_step(&mut st.op, dt, &loads);
            pj.operator.commit(&mut st.op, &st.xi, dt);
            st.t = t;
        }
    }

    /// Surface positions (3s) \[m\] of the state (the active patch's).
    pub fn surface_positions(&self, state: &PatchedState, out: &mut [f64]) -> Result<()> {
        self.check_state(state)?;
        self.patches[state.active].surface_positions(&state.states[state.active], out)
    }

    /// Displacements of all nodes (3n) \[m\] of the state (the active patch's u = V_a xi_a).
    pub fn displacement(&self, state: &PatchedState, out: &mut [f64]) -> Result<()> {
        self.check_state(state)?;
        self.patches[state.active].displacement(&state.states[state.active], out)
    }
}

/// A fresh state of `rt` at `xi` and time `t` with no stored history (its elements' present
/// elastic stress committed as the starting point of the recurrence).
fn restart(rt: &ReducedRuntime, st: &mut RomState, xi: &[f64], t: f64) {
    *st = rt.new_state();
    st.xi.copy_from_slice(xi);
    st.t = t;
    rt.operator.commit(&mut st.op, xi, 0.0);
}

/// u = V_a xi_a (into `u`, 3n), xi_b = V_b^T u; returns ||u - V_b xi_b|| / ||u|| (0 for u = 0).
fn project(a: &ReducedRuntime, b: &ReducedRuntime, xi_a: &[f64], u: &mut [f64], xi_b: &mut [f64]) -> f64 {
    let _ = a.displacement_of(xi_a, u);
    project_u(b, u, xi_b);
    let (mut e2, mut u2) = (0.0, 0.0);
    let mut row = vec![0.0; b.r];
    for (dof, ui) in u.iter().enumerate() {
        b.basis_row(dof, &mut row);
        let d = ui - dot(&row, xi_b);
        e2 += d * d;
        u2 += ui * ui;
    }
    if u2 > 0.0 {
        (e2 / u2).sqrt()
    } else {
        0.0
    }
}

/// xi = V^T u (r) of runtime `rt`.
fn project_u(rt: &ReducedRuntime, u: &[f64], xi: &mut [f64]) {
    xi.fill(0.0);
    let mut row = vec![0.0; rt.r];
    for (dof, ui) in u.iter().enumerate() {
        if *ui != 0.0 {
            rt.basis_row(dof, &mut row);
            for (x, v) in xi.iter_mut().zip(&row) {
                *x += v * ui;
            }
        }
    }
}

/// V_j^T V_a (r_j x r_a row-major).
fn gram(j: &ReducedRuntime, a: &ReducedRuntime) -> Vec<f64> {
    let (rj, ra) = (j.r, a.r);
    let mut g = vec![0.0; rj * ra];
    let (mut vj, mut va) = (vec![0.0; rj], vec![0.0; ra]);
    for dof in 0..3 * j.n_nodes {
        j.basis_row(dof, &mut vj);
        a.basis_row(dof, &mut va);
        for (p, x) in vj.iter().enumerate() {
            if *x != 0.0 {
                for (q, y) in va.iter().enumerate() {
                    g[p * ra + q] += x * y;
                }
            }
        }
    }
    g
}

/// max |V^T V - I| of the basis of `rt`.
fn orthonormality_defect(rt: &ReducedRuntime) -> f64 {
    let r = rt.r;
    let mut g = vec![0.0; r * r];
    let mut row = vec![0.0; r];
    for dof in 0..3 * rt.n_nodes {
        rt.basis_row(dof, &mut row);
        for p in 0..r {
            for q in 0..r {
                g[p * r + q] += row[p] * row[q];
            }
        }
    }
    (0..r * r).fold(0.0f64, |m, i| {
        let id = if i / r == i % r { 1.0 } else { 0.0 };
        m.max((g[i] - id).abs())
    })
}

fn distance(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

#[cfg(test)]
#[path = "patched_tests.rs"]
pub(crate) mod tests;
