//! The online reduced model: linear reduced statics, creep by exact internal variables, and
//! penalty contact with a spherical probe, all on the r reduced coordinates.
//!
//! | symbol | size      | field / meaning                                                     |
//! |--------|-----------|---------------------------------------------------------------------|
//! | B      | 3n x r    | `basis`: displacement modes over all dofs (dof 3a + i)              |
//! | B_s    | 3s x r    | `basis_s`: the surface rows of B (the only rows the loop needs)     |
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
//! converges once the active set settles (1-3 iterations). If the reaction of the contact frozen
//! at the end positions differs from the step's by more than [`crate::contact::CONTACT_RTOL`], the
//! contact is frozen again there and the step iterated again (at most
//! [`crate::contact::MAX_CONTACT_ROUNDS`] rounds). The reaction on the probe, the haptic force, is F = k sum_T w_T g_T n_T,
//! bounded by [`crate::contact::MAX_FORCE`].

use std::sync::atomic::{AtomicU64, Ordering};

pub use crate::contact::Probe;
use crate::contact::{self, bounding_box, check_position, SurfaceContact, SurfaceTopology};
use crate::error::{Error, Result};
use crate::model::Model;

use super::coverage::Coverage;
use super::dense::{cholesky, cholesky_solve, dot, norm};
use super::hyper::{HyperOperator, HyperReduction};
use super::linear::LinearOperator;
use super::operator::{Operator, OperatorState, ReducedOperator, SurfaceLoads};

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
    /// Reaction force on the probe, -sum of the nodal contact forces [N] (the haptic feedback).
    pub probe_force: [f64; 3],
    /// Number of surface nodes in contact (inside the probe along their contact normal) at the
    /// end of the step.
    pub contacts: usize,
    /// Newton iterations used (all rounds).
    pub iterations: usize,
    /// False if Newton stopped at its iteration limit before reaching the tolerance (the state is
    /// still advanced with the last iterate, which is finite).
    pub converged: bool,
    /// Norm of the reduced residual |R(xi)| at the last Newton evaluation [N] (0 for models that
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
    /// [m] (negative: apart; 0 without a probe).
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
    /// Reference node positions (n) [m].
    pub points: Vec<[f64; 3]>,
    /// Surface node indices (s), distinct, < n.
    pub surface_nodes: Vec<usize>,
    /// Surface triangles as node indices (each node must be a surface node); may be empty.
    pub surface_triangles: Vec<[usize; 3]>,
    /// Creep terms (a_k, th_k [s]) per surface node, s x K x 2 row-major; a_k >= 0, th_k > 0.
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
    /// Full basis (3n x r) for reconstructing all nodes off the loop.
    basis: Vec<f64>,
    /// Surface rows B_s (3s x r).
    basis_s: Vec<f64>,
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
    /// B_T^T n_T of each contact element (elements x r).
    elem_bn: Vec<f64>,
    /// Gap of each element at xi = 0, offset + n . sum_i b_i X_i [m].
    elem_gap0: Vec<f64>,
    /// Jacobian and its Cholesky factor (r x r).
    jac: Vec<f64>,
    /// Residual, then Newton update (r).
    res: Vec<f64>,
    /// B_s^T f_ext (r).
    g: Vec<f64>,
    /// xi at the start of the step (r), restored if an iterate inverts an element.
    xi_start: Vec<f64>,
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
    /// Scratch (and the cached surface positions).
    work: Workspace,
    runtime_id: u64,
}

impl RomState {
    /// Time t [s].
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
    /// Creep terms (a_k, th_k [s]) the last loaded step of the linear model used (empty otherwise).
    pub fn creep_coefficients(&self) -> (&[f64], &[f64]) {
        match &self.op {
            OperatorState::Linear(s) => (&s.creep_a, &s.creep_theta),
            OperatorState::Hyper(_) => (&[], &[]),
        }
    }
    /// The operator's state.
    pub fn operator_state(&self) -> &OperatorState {
        &self.op
    }
}

fn invalid(msg: String) -> Error {
    Error::ReducedModel(msg)
}

impl ReducedRuntime {
    /// Validates the arrays and precomputes the surface rows of the basis, the reference surface
    /// and its contact topology, and the default contact stiffness.
    ///
    /// Errors ([`Error::ReducedModel`]) name the offending array: wrong lengths, non-finite values,
    /// indices out of range or repeated, a stiffness that is not symmetric positive definite, basis
    /// rows at fixed dofs that are not zero, negative creep amplitudes or non-positive time
    /// constants, or a surface that cannot move at all.
    pub fn new(data: ReducedModelData) -> Result<Self> {
        Self::build(data, None)
    }

    /// The hyper-reduced nonlinear viscoelastic runtime ([`HyperOperator`]): the internal force of
    /// `model` (material, Prony series, element; the mesh the basis lives on) projected on
    /// `data.basis` and integrated over the sampled entities of `hyper`. `data.stiffness` is
    /// ignored (pass it empty: the runtime uses the operator's tangent at rest for the default
    /// contact stiffness) and `data.creep_terms` must be empty (creep comes from the Prony series).
    ///
    /// Errors ([`Error::ReducedModel`]): as [`Self::new`], points that are not the model's nodes,
    /// creep terms given, an invalid hyper-reduction ([`HyperOperator::new`]), or a tangent at rest
    /// that is not positive definite (too few sampled entities to hold the basis).
    pub fn hyper(model: &Model, data: ReducedModelData, hyper: &HyperReduction) -> Result<Self> {
        Self::build(data, Some((model, hyper)))
    }

    fn build(data: ReducedModelData, hyper: Option<(&Model, &HyperReduction)>) -> Result<Self> {
        let ReducedModelData {
            basis,
            n_modes: r,
            stiffness: k_r,
            points,
            surface_nodes,
            surface_triangles,
            creep_terms,
            n_creep_terms: n_creep,
            fixed,
        } = data;
        let n = points.len();
        if n == 0 {
            return Err(invalid(
                "points is empty: pass the (n, 3) reference node positions in metres".into(),
            ));
        }
        if let Some(a) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
            return Err(invalid(format!("points row {a} is not finite: {:?}", points[a])));
        }
        if r == 0 {
            return Err(invalid(
                "the basis has no modes: pass a (3n, r) basis with r >= 1".into(),
            ));
        }
        if basis.len() != 3 * n * r {
            return Err(invalid(format!(
                "basis has {} entries, expected 3n x r = {} x {r} for n = {n} points",
                basis.len(),
                3 * n
            )));
        }
        if let Some(i) = basis.iter().position(|v| !v.is_finite()) {
            return Err(invalid(format!("basis entry ({}, {}) is not finite", i / r, i % r)));
        }
        let hyper_operator = match hyper {
            Some((model, h)) => {
                if model.mesh.n_nodes() != n || model.mesh.points().iter().zip(&points).any(|(a, b)| a != b) {
                    return Err(invalid(format!(
                        "points ({n} nodes) are not the reference nodes of the model ({} nodes): build the \
                         hyper-reduced runtime with the model the basis was computed on",
                        model.mesh.n_nodes()
                    )));
                }
                if n_creep != 0 || !creep_terms.is_empty() {
                    return Err(invalid(
                        "creep terms were given to a hyper-reduced runtime, whose creep comes from the model's \
                         Prony series: pass no creep terms"
                            .into(),
                    ));
                }
                Some(HyperOperator::new(model, &basis, r, h)?)
            }
            None => None,
        };
        // The hyper-reduced operator's tangent at rest stands for K_r (default contact stiffness,
        // and its positive definiteness is the check that the sampling holds the basis).
        let k_r = match &hyper_operator {
            Some(op) => {
                let mut st = op.new_state();
                let mut f = vec![0.0; r];
                let mut k = vec![0.0; r * r];
                op.force_and_tangent(&mut st, &vec![0.0; r], &mut f, Some(&mut k))?;
                k
            }
            None => k_r,
        };
        if k_r.len() != r * r {
            return Err(invalid(format!(
                "reduced stiffness has {} entries, expected r x r = {r} x {r} to match the basis",
                k_r.len()
            )));
        }
        if k_r.iter().any(|v| !v.is_finite()) {
            return Err(invalid("reduced stiffness contains NaN or infinite values".into()));
        }
        let kmax = k_r.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for i in 0..r {
            for j in 0..i {
                let (a, b) = (k_r[i * r + j], k_r[j * r + i]);
                if (a - b).abs() > 1e-8 * kmax {
                    return Err(invalid(format!(
                        "reduced stiffness is not symmetric: K[{i},{j}] = {a:e} but K[{j},{i}] = {b:e}; \
                         use B^T K B with a symmetric K (or (K + K^T)/2)"
                    )));
                }
            }
        }
        let mut chol = k_r.clone();
        if !cholesky(&mut chol, r) {
            return Err(invalid(
                "reduced stiffness is not positive definite: check that the basis columns are linearly \
                 independent and that the full stiffness has the boundary conditions applied (for a \
                 hyper-reduced model: that the sampled elements hold every mode, i.e. lower the ECSW \
                 tolerance)"
                    .into(),
            ));
        }
        for &a in &fixed {
            if a >= n {
                return Err(invalid(format!("fixed node {a} is out of range (n = {n} points)")));
            }
        }
        let bmax = basis.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for &a in &fixed {
            let rows = &basis[3 * a * r..3 * (a + 1) * r];
            let worst = rows.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            if worst > 1e-9 * bmax {
                return Err(invalid(format!(
                    "basis rows of fixed node {a} are not zero (max |B| = {worst:e} there, {bmax:e} overall): \
                     zero the rows of fixed dofs so the modes satisfy the boundary conditions, or do not list \
                     node {a} as fixed"
                )));
            }
        }
        let s = surface_nodes.len();
        if s == 0 {
            return Err(invalid(
                "surface_nodes is empty: the probe needs surface nodes to touch".into(),
            ));
        }
        let mut local = vec![usize::MAX; n];
        for (i, &a) in surface_nodes.iter().enumerate() {
            if a >= n {
                return Err(invalid(format!(
                    "surface node {a} (entry {i}) is out of range (n = {n} points)"
                )));
            }
            if local[a] != usize::MAX {
                return Err(invalid(format!(
                    "surface node {a} is listed twice (entries {} and {i})",
                    local[a]
                )));
            }
            local[a] = i;
        }
        let mut triangles = Vec::with_capacity(surface_triangles.len());
        for (t, tri) in surface_triangles.iter().enumerate() {
            let mut out = [0usize; 3];
            for (o, &a) in out.iter_mut().zip(tri) {
                if a >= n || local[a] == usize::MAX {
                    return Err(invalid(format!(
                        "surface triangle {t} uses node {a}, which is not in surface_nodes; triangles index \
                         nodes of the full mesh and all their nodes must be surface nodes"
                    )));
                }
                *o = local[a];
            }
            if out[0] == out[1] || out[1] == out[2] || out[0] == out[2] {
                return Err(invalid(format!("surface triangle {t} repeats a node: {tri:?}")));
            }
            triangles.push(out);
        }
        if creep_terms.len() != s * n_creep * 2 {
            return Err(invalid(format!(
                "creep_terms has {} entries, expected s x K x 2 = {s} x {n_creep} x 2 (one (a_k, theta_k) pair \
                 per surface node and term)",
                creep_terms.len()
            )));
        }
        for i in 0..s {
            for k in 0..n_creep {
                let (a, th) = (
                    creep_terms[2 * (i * n_creep + k)],
                    creep_terms[2 * (i * n_creep + k) + 1],
                );
                if !(a.is_finite() && a >= 0.0) {
                    return Err(invalid(format!(
                        "creep amplitude a_{k} = {a} of surface entry {i} must be finite and >= 0 (creep ratio \
                         1 + sum a_k (1 - exp(-t/theta_k)) can only grow)"
                    )));
                }
                if !(th.is_finite() && th > 0.0) {
                    return Err(invalid(format!(
                        "creep time constant theta_{k} = {th} of surface entry {i} must be a positive time in seconds"
                    )));
                }
            }
        }

        let mut basis_s = Vec::with_capacity(3 * s * r);
        let mut reference = Vec::with_capacity(3 * s);
        for &a in &surface_nodes {
            basis_s.extend_from_slice(&basis[3 * a * r..3 * (a + 1) * r]);
            reference.extend_from_slice(&points[a]);
        }
        if triangles.is_empty() {
            return Err(invalid(
                "surface_triangles is empty: the probe touches the surface triangles; pass the (k, 3) outward \
                 boundary triangles of the mesh"
                    .into(),
            ));
        }
        let topology = SurfaceTopology::new(s, &triangles);
        let bbox = bounding_box(&points.iter().flatten().copied().collect::<Vec<f64>>());
        let default_stiffness = point_stiffness_median(&basis_s, &chol, r, s).ok_or_else(|| {
            invalid(
                "no surface node moves in any mode (all surface rows of the basis are zero): the probe \
                     could never deform the model"
                    .into(),
            )
        })? * DEFAULT_STIFFNESS_FACTOR;
        let operator = match hyper_operator {
            Some(op) => Operator::Hyper(op),
            None => Operator::Linear(LinearOperator::new(r, k_r.clone(), creep_terms, n_creep, s)),
        };
        Ok(Self {
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            n_nodes: n,
            r,
            n_creep,
            basis,
            basis_s,
            k_r,
            operator,
            coverage: None,
            surface_nodes,
            triangles,
            reference,
            topology,
            bbox,
            default_stiffness,
            max_iterations: 12,
            rtol: 1e-10,
        })
    }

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

    /// Reduced internal force f_r(xi) (r) [N] and tangent K_r(xi) (r x r row-major) [N/m] of the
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
    /// Reference surface positions X_s (3s) [m].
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
            work: Workspace {
                x: self.reference.clone(),
                contact: SurfaceContact::with_capacity(self.triangles.len()),
                end: SurfaceContact::with_capacity(self.triangles.len()),
                elem_bn: Vec::with_capacity(self.triangles.len() * r),
                elem_gap0: Vec::with_capacity(self.triangles.len()),
                jac: vec![0.0; r * r],
                res: vec![0.0; r],
                g: vec![0.0; r],
                xi_start: vec![0.0; r],
                loads: Vec::with_capacity(3 * self.triangles.len() + s),
            },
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

    /// Surface positions x_s = X_s + B_s xi of the state (3s) [m], node order of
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

    /// Displacements of all nodes u = B xi (3n) [m] (an O(n r) reconstruction, not for the loop).
    pub fn displacement(&self, state: &RomState, out: &mut [f64]) -> Result<()> {
        self.check_state(state)?;
        if out.len() != 3 * self.n_nodes {
            return Err(Error::Parameter(format!(
                "output buffer has length {}, expected 3n = {}",
                out.len(),
                3 * self.n_nodes
            )));
        }
        for (o, row) in out.iter_mut().zip(self.basis.chunks_exact(self.r)) {
            *o = dot(row, &state.xi);
        }
        Ok(())
    }

    /// Resets `state` to rest at t = 0 (keeps its memory).
    pub fn reset(&self, state: &mut RomState) -> Result<()> {
        self.check_state(state)?;
        *state = self.new_state();
        Ok(())
    }

    /// One step of length `dt` [s] with an optional probe: see the module documentation.
    pub fn step(&self, state: &mut RomState, probe: Option<&Probe>, dt: f64) -> Result<StepOutput> {
        self.step_loaded(state, probe, None, dt)
    }

    /// [`Self::step`] with additional external forces on the surface nodes (3s, node order of
    /// [`Self::surface_nodes`]) [N], held constant over the step.
    pub fn step_loaded(
        &self,
        state: &mut RomState,
        probe: Option<&Probe>,
        surface_force: Option<&[f64]>,
        dt: f64,
    ) -> Result<StepOutput> {
        self.check_state(state)?;
        if !(dt.is_finite() && dt > 0.0) {
            return Err(Error::Parameter(format!(
                "time step dt = {dt} must be a positive finite time in seconds"
            )));
        }
        if let Some(p) = probe {
            p.validate()?;
            check_position(p.position, self.bbox.0, self.bbox.1)?;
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
        // xi^n => x_s (predictor positions)
        self.reconstruct(&state.xi, &mut state.work.x);
        // x_s, probe => contact elements frozen at the step start
        self.freeze_contact(&mut state.work, probe);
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
            let (iterations, converged, residual) = self.newton(state, probe);
            out.iterations += iterations;
            out.converged &= converged;
            out.residual = residual;
            self.reconstruct(&state.xi, &mut state.work.x);
            // Contact inconsistent at the end positions: freeze there and iterate again.
            if round + 1 == contact::MAX_CONTACT_ROUNDS || !self.contact_inconsistent(&mut state.work, probe) {
                break;
            }
        }
        // xi^{n+1} => internal variables, t
        self.operator.commit(&mut state.op, &state.xi, dt);
        state.t += dt;
        // x_s, contact => probe force (bounded), contacts, penetration
        if let Some(p) = probe {
            let w = &state.work;
            let (force, contacts) = w.contact.reaction(|i| [w.x[3 * i], w.x[3 * i + 1], w.x[3 * i + 2]]);
            let (force, limited) = contact::bound_force(force, contact::MAX_FORCE);
            let mut end = SurfaceContact::default();
            let geometry = end.freeze(&p.tool(), p.stiffness, &w.x, &self.topology, None);
            out.probe_force = force;
            out.contacts = contacts;
            out.force_limited = limited;
            out.penetration = geometry.penetration;
            out.tool_inside = geometry.signed_distance < 0.0;
            out.fallback = out.tool_inside || !out.converged;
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

    /// xi => x = X_s + B_s xi (3s).
    fn reconstruct(&self, xi: &[f64], x: &mut [f64]) {
        for ((o, row), x0) in x.iter_mut().zip(self.basis_s.chunks_exact(self.r)).zip(&self.reference) {
            *o = x0 + dot(row, xi);
        }
    }

    /// x_s, probe => the contact frozen at x_s and its per-element B_T^T n and reference gap.
    fn freeze_contact(&self, w: &mut Workspace, probe: Option<&Probe>) {
        let r = self.r;
        w.elem_bn.clear();
        w.elem_gap0.clear();
        let Some(p) = probe else {
            w.contact.clear();
            return;
        };
        w.contact.freeze(&p.tool(), p.stiffness, &w.x, &self.topology, None);
        for e in w.contact.elements() {
            let mut gap0 = e.offset;
            for (&i, &b) in e.nodes.iter().zip(&e.bary) {
                for k in 0..3 {
                    gap0 += e.normal[k] * b * self.reference[3 * i + k];
                }
            }
            w.elem_gap0.push(gap0);
            let at = w.elem_bn.len();
            w.elem_bn.resize(at + r, 0.0);
            for (&i, &b) in e.nodes.iter().zip(&e.bary) {
                let rows = &self.basis_s[3 * i * r..3 * (i + 1) * r];
                for a in 0..r {
                    w.elem_bn[at + a] +=
                        b * (rows[a] * e.normal[0] + rows[r + a] * e.normal[1] + rows[2 * r + a] * e.normal[2]);
                }
            }
        }
    }

    /// After a Newton round: true (and the contact frozen again at the end positions) if the
    /// frozen contact's reaction there differs from the reaction of the contact frozen there
    /// ([`contact::reaction_consistent`]).
    fn contact_inconsistent(&self, w: &mut Workspace, probe: Option<&Probe>) -> bool {
        let Some(p) = probe else { return false };
        let (f_step, _) = w.contact.reaction(|i| [w.x[3 * i], w.x[3 * i + 1], w.x[3 * i + 2]]);
        let inconsistent =
            !contact::reaction_consistent(f_step, &p.tool(), p.stiffness, &w.x, &self.topology, &mut w.end);
        if inconsistent {
            self.freeze_contact(w, probe);
        }
        inconsistent
    }

    /// Frozen contact forces and external loads => the loaded surface nodes with their load
    /// magnitudes (each contact element's force k w g shared out with its barycentric weights, then
    /// the external nodal forces); returns the node with the largest load (None if nothing loads).
    fn surface_loads(&self, w: &mut Workspace, probe: Option<&Probe>, surface_force: Option<&[f64]>) -> Option<usize> {
        w.loads.clear();
        if let Some(p) = probe {
            let x = &w.x;
            for e in w.contact.elements() {
                let g = e.gap(|i| [x[3 * i], x[3 * i + 1], x[3 * i + 2]]);
                if g > 0.0 {
                    for (&i, &b) in e.nodes.iter().zip(&e.bary) {
                        if b > 0.0 {
                            w.loads.push((i, p.stiffness * e.weight * b * g));
                        }
                    }
                }
            }
        }
        if let Some(f) = surface_force {
            for i in 0..self.n_surface() {
                let m = norm(&f[3 * i..3 * i + 3]);
                if m > 0.0 {
                    w.loads.push((i, m));
                }
            }
        }
        w.loads.iter().max_by(|a, b| a.1.total_cmp(&b.1)).map(|&(i, _)| i)
    }

    /// f_ext => g = B_s^T f_ext (r).
    fn external_force(&self, g: &mut [f64], surface_force: Option<&[f64]>) {
        g.fill(0.0);
        if let Some(f) = surface_force {
            for (row, fi) in self.basis_s.chunks_exact(self.r).zip(f) {
                if *fi != 0.0 {
                    for (ga, b) in g.iter_mut().zip(row) {
                        *ga += b * fi;
                    }
                }
            }
        }
    }

    /// Newton on R(xi) = f_r(xi) - g - sum_i B_i^T f_i(xi) over the contact candidates, from the
    /// current xi, with Jacobian K_r(xi) + sum_i B_i^T K_i B_i. Returns (iterations, converged,
    /// |R| at the last evaluation). If an iterate inverts an element of the operator, xi goes back to
    /// the start of the step and the step reports not converged.
    fn newton(&self, state: &mut RomState, probe: Option<&Probe>) -> (usize, bool, f64) {
        let r = self.r;
        let RomState { xi, work: w, op, .. } = state;
        let mut residual = 0.0;
        for it in 1..=self.max_iterations {
            // R = f_r(xi) - g, J = K_r(xi)
            if self.operator.force_and_tangent(op, xi, &mut w.res, &mut w.jac).is_err() {
                xi.copy_from_slice(&w.xi_start);
                return (it, false, f64::INFINITY);
            }
            for (res, g) in w.res.iter_mut().zip(&w.g) {
                *res -= g;
            }
            // contact: R -= B^T f, J += B^T K B
            if let Some(p) = probe {
                self.add_contact(w, xi, p);
            }
            residual = norm(&w.res);
            // J dxi = -R (J is SPD: K_r plus positive semi-definite contact terms)
            if !cholesky(&mut w.jac, r) {
                return (it, false, residual);
            }
            for v in w.res.iter_mut() {
                *v = -*v;
            }
            cholesky_solve(&w.jac, r, &mut w.res);
            for (x, d) in xi.iter_mut().zip(&w.res) {
                *x += d;
            }
            let step = norm(&w.res);
            if step == 0.0 || step <= self.rtol * norm(xi) {
                return (it, true, residual);
            }
        }
        (self.max_iterations, false, residual)
    }

    /// The contact adapter: the contact elements frozen for the step ([`crate::contact`]) at xi =>
    /// res -= B^T f, jac += B^T K B. Element T with gap g_T = g0_T + (B_T^T n_T) . xi > 0 pushes
    /// the organ with f_i = -k w_T g_T b_i n_T at its nodes; its stiffness is the rank-one
    /// k w_T (B_T^T n_T)(B_T^T n_T)^T, so the Jacobian stays symmetric positive definite.
    fn add_contact(&self, w: &mut Workspace, xi: &[f64], p: &Probe) {
        let r = self.r;
        // active contact elements: R -= k w g B_T^T n, J += k w (B_T^T n)(B_T^T n)^T
        for (j, e) in w.contact.elements().iter().enumerate() {
            let bn = &w.elem_bn[j * r..(j + 1) * r];
            let pen = w.elem_gap0[j] + dot(bn, xi);
            if pen <= 0.0 {
                continue;
            }
            let kw = p.stiffness * e.weight;
            for a in 0..r {
                // f_i = -k w g b_i n on the organ: B^T f = -k w g B_T^T n
                w.res[a] += kw * pen * bn[a];
                for b in 0..r {
                    w.jac[a * r + b] += kw * bn[a] * bn[b];
                }
            }
        }
    }
}

/// Median over surface nodes that move of k_i = 1 / max_d (B_i K_r^{-1} B_i^T)_dd; None if no
/// surface node moves.
fn point_stiffness_median(basis_s: &[f64], chol: &[f64], r: usize, s: usize) -> Option<f64> {
    let mut y = vec![0.0; r];
    let mut k = Vec::with_capacity(s);
    for i in 0..s {
        let mut worst = 0.0f64;
        for d in 0..3 {
            let row = &basis_s[(3 * i + d) * r..(3 * i + d + 1) * r];
            y.copy_from_slice(row);
            cholesky_solve(chol, r, &mut y);
            worst = worst.max(dot(row, &y));
        }
        if worst > 0.0 {
            k.push(1.0 / worst);
        }
    }
    if k.is_empty() {
        return None;
    }
    k.sort_by(f64::total_cmp);
    Some(k[k.len() / 2])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A wide triangle around the origin (z = 0, outward +z) moving rigidly along z (one mode,
    /// K_r = [k]), no creep unless given: a probe above the origin touches its interior.
    fn one_node(k: f64, creep: &[(f64, f64)]) -> ReducedRuntime {
        ReducedRuntime::new(ReducedModelData {
            basis: vec![0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0],
            n_modes: 1,
            stiffness: vec![k],
            points: vec![[-0.05, -0.05, 0.0], [0.05, -0.05, 0.0], [0.0, 0.05, 0.0]],
            surface_nodes: vec![0, 1, 2],
            surface_triangles: vec![[0, 1, 2]],
            creep_terms: (0..3).flat_map(|_| creep.iter().flat_map(|&(a, t)| [a, t])).collect(),
            n_creep_terms: creep.len(),
            fixed: vec![],
        })
        .unwrap()
    }

    /// Probe from above, centre at height R - delta0 (geometric indentation delta0).
    fn probe_above(delta0: f64, k_pen: f64) -> Probe {
        let radius = 0.005;
        Probe {
            position: [0.0, 0.0, radius - delta0],
            radius,
            stiffness: k_pen,
        }
    }

    #[test]
    fn contact_force_is_the_penalty_spring_in_series_with_the_organ() {
        let (k, k_pen, delta0) = (200.0, 5000.0, 2e-3);
        let rt = one_node(k, &[]);
        let mut st = rt.new_state();
        let out = rt.step(&mut st, Some(&probe_above(delta0, k_pen)), 1e-3).unwrap();
        let series = k * k_pen / (k + k_pen) * delta0;
        assert!(out.converged);
        assert_eq!(out.contacts, 1);
        assert!(
            (out.probe_force[2] - series).abs() < 1e-9 * series,
            "{:?} vs {series}",
            out.probe_force
        );
        assert!(out.probe_force[0].abs() < 1e-15 && out.probe_force[1].abs() < 1e-15);
        // The node moves down by the organ spring's share of the indentation.
        assert!((st.xi()[0] + series / k).abs() < 1e-12);
    }

    #[test]
    fn force_opposes_the_push_and_grows_with_depth() {
        let rt = one_node(100.0, &[]);
        let k_pen = rt.default_contact_stiffness();
        let mut last = 0.0;
        for depth in [0.5e-3, 1e-3, 2e-3, 4e-3] {
            let mut st = rt.new_state();
            let f = rt
                .step(&mut st, Some(&probe_above(depth, k_pen)), 1e-3)
                .unwrap()
                .probe_force[2];
            assert!(f > last, "depth {depth}: force {f} after {last}");
            last = f;
        }
        // Far away: nothing.
        let mut st = rt.new_state();
        let out = rt.step(&mut st, Some(&probe_above(-1e-3, k_pen)), 1e-3).unwrap();
        assert_eq!((out.contacts, out.probe_force), (0, [0.0; 3]));
    }

    #[test]
    fn default_stiffness_is_fifty_times_the_point_stiffness() {
        let rt = one_node(123.0, &[]);
        assert!((rt.default_contact_stiffness() - 50.0 * 123.0).abs() < 1e-9);
    }

    #[test]
    fn held_force_creeps_by_the_given_creep_ratio_exactly() {
        let terms = [(0.6, 0.4), (0.3, 5.0)];
        let rt = one_node(50.0, &terms);
        let mut st = rt.new_state();
        let force = [0.0, 0.0, -0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let elastic = -0.5 / 50.0;
        let dt = 0.01;
        for n in 1..=800 {
            rt.step_loaded(&mut st, None, Some(&force), dt).unwrap();
            let t = n as f64 * dt;
            let ratio: f64 = 1.0 + terms.iter().map(|&(a, th)| a * (1.0 - (-t / th).exp())).sum::<f64>();
            let got = st.xi()[0] / elastic;
            assert!((got - ratio).abs() < 1e-12 * ratio, "t = {t}: ratio {got} vs {ratio}");
        }
    }

    #[test]
    fn held_probe_displacement_relaxes_the_force() {
        let rt = one_node(100.0, &[(0.8, 0.2)]);
        let probe = probe_above(2e-3, rt.default_contact_stiffness());
        let mut st = rt.new_state();
        let first = rt.step(&mut st, Some(&probe), 1e-3).unwrap().probe_force[2];
        let mut last = first;
        for _ in 0..2000 {
            let f = rt.step(&mut st, Some(&probe), 1e-3).unwrap().probe_force[2];
            assert!(f <= last + 1e-12 * first);
            last = f;
        }
        // Long-term: the organ spring softens to k / (1 + a): series force drops accordingly.
        let k_pen = probe.stiffness;
        let k_long = 100.0 / 1.8;
        let expected = k_long * k_pen / (k_long + k_pen) * 2e-3;
        assert!(last < 0.99 * first);
        assert!((last - expected).abs() < 1e-3 * expected, "{last} vs {expected}");
    }

    #[test]
    fn released_probe_lets_the_organ_recover() {
        let rt = one_node(100.0, &[(0.5, 0.1)]);
        let probe = probe_above(2e-3, rt.default_contact_stiffness());
        let mut st = rt.new_state();
        for _ in 0..500 {
            rt.step(&mut st, Some(&probe), 1e-3).unwrap();
        }
        let held = st.xi()[0];
        for _ in 0..3000 {
            rt.step(&mut st, None, 1e-3).unwrap();
        }
        assert!(held < 0.0 && st.xi()[0].abs() < 1e-6 * held.abs());
    }

    #[test]
    fn bad_inputs_are_errors_not_panics() {
        let base = ReducedModelData {
            basis: vec![0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0],
            n_modes: 1,
            stiffness: vec![1.0],
            points: vec![[0.0; 3], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0]],
            surface_nodes: vec![0, 1, 2],
            surface_triangles: vec![[0, 1, 2]],
            creep_terms: vec![],
            ..Default::default()
        };
        let cases: Vec<(ReducedModelData, &str)> = vec![
            (
                ReducedModelData {
                    basis: vec![0.0; 2],
                    ..base.clone()
                },
                "basis has 2 entries",
            ),
            (
                ReducedModelData {
                    stiffness: vec![-1.0],
                    ..base.clone()
                },
                "not positive definite",
            ),
            (
                ReducedModelData {
                    stiffness: vec![f64::NAN],
                    ..base.clone()
                },
                "NaN",
            ),
            (
                ReducedModelData {
                    surface_nodes: vec![3],
                    ..base.clone()
                },
                "out of range",
            ),
            (
                ReducedModelData {
                    surface_nodes: vec![0, 0, 1],
                    ..base.clone()
                },
                "listed twice",
            ),
            (
                ReducedModelData {
                    fixed: vec![0],
                    ..base.clone()
                },
                "not zero",
            ),
            (
                ReducedModelData {
                    creep_terms: vec![-0.1, 1.0, 0.1, 1.0, 0.1, 1.0],
                    n_creep_terms: 1,
                    ..base.clone()
                },
                "amplitude",
            ),
            (
                ReducedModelData {
                    creep_terms: vec![0.1, 0.0, 0.1, 1.0, 0.1, 1.0],
                    n_creep_terms: 1,
                    ..base.clone()
                },
                "time constant",
            ),
            (
                ReducedModelData {
                    creep_terms: vec![0.1],
                    n_creep_terms: 1,
                    ..base.clone()
                },
                "s x K x 2",
            ),
            (
                ReducedModelData {
                    surface_triangles: vec![[0, 0, 0]],
                    ..base.clone()
                },
                "repeats",
            ),
            (
                ReducedModelData {
                    surface_triangles: vec![],
                    ..base.clone()
                },
                "surface_triangles is empty",
            ),
            (
                ReducedModelData {
                    points: vec![[f64::INFINITY, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0]],
                    ..base.clone()
                },
                "not finite",
            ),
        ];
        for (data, needle) in cases {
            let e = ReducedRuntime::new(data).unwrap_err().to_string();
            assert!(e.contains(needle), "{e:?} should mention {needle:?}");
        }
        let rt = ReducedRuntime::new(base).unwrap();
        let mut st = rt.new_state();
        assert!(rt.step(&mut st, None, 0.0).is_err());
        let bad = Probe {
            position: [f64::NAN, 0.0, 0.0],
            radius: 0.01,
            stiffness: 1.0,
        };
        assert!(rt.step(&mut st, Some(&bad), 1e-3).is_err());
        // The issue's fuzz cases: a 1 m or 1e9 m radius, a probe kilometres away.
        for radius in [1.0, 1e9] {
            let e = rt
                .step(
                    &mut st,
                    Some(&Probe {
                        radius,
                        ..probe_above(1e-3, 1.0)
                    }),
                    1e-3,
                )
                .unwrap_err();
            assert!(e.to_string().contains("radius"), "{e}");
        }
        let far = Probe {
            position: [0.0, 0.0, 1e3],
            ..probe_above(1e-3, 1.0)
        };
        assert!(rt
            .step(&mut st, Some(&far), 1e-3)
            .unwrap_err()
            .to_string()
            .contains("outside"));
        let other = one_node(1.0, &[]);
        assert!(matches!(other.step(&mut st, None, 1e-3), Err(Error::StateMismatch(_))));
    }
}
