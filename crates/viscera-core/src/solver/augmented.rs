//! The T4ANP Newton system solved through its sparse augmented (nodal-pressure) form.
//!
//! The T4ANP tangent is K = K_e + G^T D G: the element part K_e (deviatoric and geometric terms,
//! the tet4 sparsity) plus the patch coupling of the nodal volume constraints, with row a of G
//! the gradient g_a = dv_a/dx of node a's current volume and D_a = U''(J_a)/V_a. G^T D G couples
//! whole node patches (the 2-ring pattern, about 4x the nonzeros of tet4, and its fill). With one
//! nodal pressure unknown y_a per node the same solution comes from
//!
//! ```text
//!   [ K_e   G^T  ] [dx]   [b]
//!   [ G    -D^-1 ] [ y] = [0]      (y = D G dx, so K_e dx + G^T D G dx = b),
//! ```
//!
//! solved with the pressure unknowns scaled by D^(1/2) (blocks D^(1/2) G and -I), whose blocks have the tet4 pattern (3 displacement + 1 pressure unknowns per node). For
//! D > 0 and K_e positive definite on the free dofs the matrix is quasi-definite, so an LDL^T
//! factorisation without pivoting exists for every symmetric ordering (Vanderbei 1995, SIAM J.
//! Optim. 5(1)); faer's sparse LDL^T factorises it after an AMD ordering, the symbolic analysis
//! done once per pattern.
//!
//! The factor of the augmented matrix, applied to [r; 0], returns exactly (K_e + G^T D G)^-1 r for
//! the matrix it was built from: it is the preconditioner of conjugate gradients on the condensed
//! operator x -> K_e x + G^T (D (G x)), applied matrix-free (G^T D G is never formed). The
//! strategy is that of `solver::linear`: reuse the factor of an earlier iterate while CG converges
//! fast, else factorise again in single precision and refine, else in double precision. Every
//! solve ends with the true residual of the condensed system below the same tolerance as the
//! condensed solver's, so the Newton iterates are those of the condensed solve.
//!
//! Nodes with D_a <= 0 (a volumetric law with U''(J_a) <= 0 at the current nodal volume
//! ratio) are kept through the signed scaling of [`AugmentedSolver::solve`] (the matrix is then
//! not quasi-definite, which CG's residual check covers). When the double-precision factor does
//! not solve the condensed system (K_e or K far from definite) the caller falls back to the
//! condensed tangent, whose solver has the LBL^T and LU fallbacks for indefinite tangents; so
//! does a non-finite D_a.

use std::time::Instant;

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::ldlt::factor::LdltRegularization;
use faer::sparse::linalg::cholesky::{LdltRef, SymbolicCholesky, SymmetricOrdering};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::{Conj, MatMut, Side};

use super::linear::{
    dot, pcg_with, symbolic_with_workspaces, Cg, CgWork, FactorSetup, Numeric, Precision, Timings,
    MAX_FRESH_ITERATIONS, MAX_STALE_ITERATIONS, REL_TOL, SINGULAR_TOL,
};
use super::ordering::{factor_flops, NodeGraph, OrderingChoice};
use crate::error::{Error, Result};
use crate::model::Model;

/// How the Newton systems of a T4ANP model are solved.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AnpSolve {
    /// Condensed: the assembled tangent K_e + G^T D G (2-ring pattern), factorised by Cholesky.
    Condensed,
    /// Augmented: the nodal-pressure system of the solver's `augmented` module (tet4
    /// pattern per field), factorised by LDL^T; same Newton iterates.
    Augmented,
}

impl AnpSolve {
    /// The process-wide default: `VISCERA_ANP_SOLVE=condensed` or `augmented` (read once; any
    /// other value is reported on stderr), else [`AnpSolve::Augmented`] (measured twice as fast on the liver benchmark, the same
    /// Newton iterations; see `docs/performance.md`).
    pub fn from_env() -> Self {
        static MODE: std::sync::OnceLock<AnpSolve> = std::sync::OnceLock::new();
        *MODE.get_or_init(|| match std::env::var("VISCERA_ANP_SOLVE").as_deref().map(str::trim) {
            Ok("condensed") => AnpSolve::Condensed,
            Ok("augmented") | Err(std::env::VarError::NotPresent) => AnpSolve::Augmented,
            Ok(other) => {
                // read once per process: a typo must not pass unnoticed
                eprintln!(
                    "viscera: VISCERA_ANP_SOLVE={other:?} is neither \"condensed\" nor \"augmented\"; using augmented"
                );
                AnpSolve::Augmented
            }
            Err(std::env::VarError::NotUnicode(_)) => {
                eprintln!("viscera: VISCERA_ANP_SOLVE is not valid unicode; using augmented");
                AnpSolve::Augmented
            }
        })
    }
}

/// The augmented system of one model's free dofs: structure (built once), values, factor.
pub(crate) struct AugmentedSolver {
    /// Free displacement dofs (unknowns 0..nf); pressure unknowns are nf..nf + np.
    nf: usize,
    np: usize,
    /// Lower triangle of the augmented matrix, CSC, rows sorted, diagonal first.
    col_ptr: Vec<usize>,
    row_idx: Vec<usize>,
    /// End of the K_e entries of each displacement column (the G entries follow up to
    /// col_ptr[j + 1]).
    k_end: Vec<usize>,
    /// K_e entries: (position in `values`, index in the solver form's values, on the element
    /// part's 1-ring pattern `AnpData::elem_pattern`).
    k_map: Vec<(usize, usize)>,
    /// G entries: (position in `values`, index in `Evaluation::anp_g`).
    g_map: Vec<(usize, usize)>,
    /// Node of each pressure unknown, and of each free displacement dof.
    p_node: Vec<usize>,
    free_node: Vec<usize>,
    values: Vec<f64>,
    values32: Vec<f32>,
    /// D_a of each pressure unknown at the current iterate.
    d: Vec<f64>,
    symbolic: Option<SymbolicCholesky<usize>>,
    l64: Vec<f64>,
    l32: Vec<f32>,
    factor: Option<Precision>,
    /// Single precision proved inadequate for this pattern: factorise in f64 from now on.
    f64_only: bool,
    numeric_mem: Option<MemBuffer>,
    solve_mem: Option<MemBuffer>,
    /// The f64 factor once failed to solve the condensed system: the augmented form is not
    /// tried again for this model (the condensed solver's indefinite fallbacks take over).
    disabled: bool,
    /// Pressure-space scratch of the matrix-free product, augmented right-hand sides.
    t: Vec<f64>,
    rhs: Vec<f64>,
    rhs32: Vec<f32>,
    cg: CgWork,
    drift: f64,
    fail_drift: f64,
    /// Systems solved through the augmented form.
    pub(crate) solves: usize,
    /// The fill-reducing ordering chosen ("AMD" or "nested dissection"), the factor's stored
    /// entries and its predicted flops per factorisation.
    pub(crate) ordering: (&'static str, usize, f64),
}

impl std::fmt::Debug for AugmentedSolver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AugmentedSolver")
            .field("displacement_unknowns", &self.nf)
            .field("pressure_unknowns", &self.np)
            .field("factor", &self.factor)
            .field("disabled", &self.disabled)
            .finish_non_exhaustive()
    }
}

impl AugmentedSolver {
    /// The structure for `model` (T4ANP): K_e entries of the free lower triangle whose two nodes
    /// share an element, G entries of every node whose patch has a free dof.
    pub(crate) fn new(model: &Model) -> Self {
        let anp = model.anp.as_ref().expect("augmented solve of a T4ANP model");
        let fp = &model.free;
        let nf = fp.n();
        let n_nodes = model.mesh.n_nodes();
        let patch = |a: usize| &anp.patch[anp.patch_ptr[a]..anp.patch_ptr[a + 1]];
        // Model-pattern index -> index in the solver form's 1-ring values.
        let mut to_elem = vec![usize::MAX; model.pattern.nnz()];
        for (e, &m) in anp.elem_to_model.iter().enumerate() {
            to_elem[m] = e;
        }
        // Pressure unknowns: nodes whose patch has a free dof.
        let mut p_index = vec![usize::MAX; n_nodes];
        let mut p_node = Vec::new();
        for a in 0..n_nodes {
            if patch(a)
                .iter()
                .any(|&b| (0..3).any(|i| fp.to_free[3 * b + i] != usize::MAX))
            {
                p_index[a] = p_node.len();
                p_node.push(a);
            }
        }
        let np = p_node.len();
        let mut col_ptr = vec![0usize];
        let mut row_idx = Vec::new();
        let mut k_end = Vec::with_capacity(nf);
        let mut k_map = Vec::new();
        let mut g_map = Vec::new();
        for j in 0..nf {
            let dof = fp.free[j];
            let (c, i) = (dof / 3, dof % 3);
            for k in fp.col_ptr[j]..fp.col_ptr[j + 1] {
                let r = fp.row_idx[k];
                // Only node pairs of a common element: the rest of the T4ANP pattern is G^T D G.
                if patch(c).binary_search(&(fp.free[r] / 3)).is_ok() {
                    debug_assert!(to_elem[fp.src[k]] != usize::MAX, "node pair of an element");
                    k_map.push((row_idx.len(), to_elem[fp.src[k]]));
                    row_idx.push(r);
                }
            }
            k_end.push(row_idx.len());
            // Column `dof` of G: the nodes a whose patch holds c, i.e. the patch of c.
            for &a in patch(c) {
                if p_index[a] != usize::MAX {
                    let slot = patch(a).binary_search(&c).expect("patches are symmetric");
                    g_map.push((row_idx.len(), 3 * (anp.patch_ptr[a] + slot) + i));
                    row_idx.push(nf + p_index[a]);
                }
            }
            col_ptr.push(row_idx.len());
        }
        for q in 0..np {
            row_idx.push(nf + q);
            col_ptr.push(row_idx.len());
        }
        Self {
            nf,
            np,
            values: vec![0.0; row_idx.len()],
            col_ptr,
            row_idx,
            k_end,
            k_map,
            g_map,
            p_node,
            free_node: fp.free.iter().map(|&d| d / 3).collect(),
            values32: Vec::new(),
            d: vec![0.0; np],
            symbolic: None,
            l64: Vec::new(),
            l32: Vec::new(),
            factor: None,
            f64_only: false,
            numeric_mem: None,
            solve_mem: None,
            disabled: false,
            t: vec![0.0; np],
            rhs: vec![0.0; nf + np],
            rhs32: Vec::new(),
            cg: CgWork::default(),
            drift: 0.0,
            fail_drift: 0.0,
            solves: 0,
            ordering: ("", 0, 0.0),
        }
    }

    /// Stored entries of the augmented lower triangle (the fill-free size of the system).
    #[cfg(test)]
    pub(crate) fn nnz_lower(&self) -> usize {
        self.row_idx.len()
    }

    /// Solves (K_e + G^T D G) x = b on the free dofs in place (b on entry, x on return), with K_e
    /// the tangent values `k_full` of a split evaluation (`Evaluation::anp_split`, on the 1-ring
    /// `AnpData::elem_pattern`), G its
    /// `anp_g` and D its `anp_d`. Returns false, `b` untouched, when the augmented form does not
    /// apply (a non-finite D_a, or the f64 factor does not solve the condensed system): the caller
    /// then solves the condensed tangent.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn solve(
        &mut self,
        k_full: &[f64],
        g: &[f64],
        d_nodes: &[f64],
        b: &mut [f64],
        abs_tol: f64,
        factor_every_solve: bool,
        timings: &mut Timings,
    ) -> Result<bool> {
        if self.disabled {
            return Ok(false);
        }
        let (nf, np) = (self.nf, self.np);
        for (q, &a) in self.p_node.iter().enumerate() {
            let da = d_nodes[a];
            if !da.is_finite() {
                return Ok(false);
            }
            self.d[q] = da;
        }
        let b_norm = dot(b, b).sqrt();
        if b_norm == 0.0 {
            return Ok(true);
        }
        if !b_norm.is_finite() {
            return Err(Error::Singular(
                "the right-hand side of the linear system is not finite".into(),
            ));
        }
        let t0 = Instant::now();
        for &(pos, src) in &self.k_map {
            self.values[pos] = k_full[src];
        }
        // Pressure unknowns scaled by |D_a|^(1/2) (y_a = |D_a|^(1/2) (G dx)_a): the blocks become
        // |D|^(1/2) G and -sign(D), of the size of K_e's entries, instead of G ~ h^2 and
        // -1/D_a ~ h^3 / kappa (1e-12 for the liver), which cost the factorisation most of its
        // accuracy. The Schur complement is still K_e + G^T D G, and D_a = 0 is just a zero row.
        // A node with D_a < 0 (U''(J_a) < 0: `LogSquared` beyond J = e, which a large sag reaches
        // at a few nodes) makes its diagonal +1: the matrix is then no longer quasi-definite, so
        // the LDL^T without pivoting is not guaranteed; it is still tried, since CG checks the
        // condensed residual and a failure falls back to the condensed tangent.
        for &(pos, src) in &self.g_map {
            self.values[pos] = g[src];
        }
        for j in 0..nf {
            for k in self.k_end[j]..self.col_ptr[j + 1] {
                self.values[k] *= self.d[self.row_idx[k] - nf].abs().sqrt();
            }
        }
        for q in 0..np {
            self.values[self.col_ptr[nf + q]] = if self.d[q] < 0.0 { 1.0 } else { -1.0 };
        }
        if self.symbolic.is_none() {
            self.analyse()?;
            (timings.ordering, timings.factor_entries, timings.factor_flops) = self.ordering;
        }
        timings.factorisation += t0.elapsed().as_secs_f64();
        self.cg.resize(nf);
        let tol = (REL_TOL * b_norm).max(abs_tol.min(SINGULAR_TOL * b_norm));
        let debug = std::env::var_os("VISCERA_DEBUG").is_some();

        // 1. The factor of an earlier iterate as the preconditioner.
        let hopeless = factor_every_solve || (self.fail_drift > 0.0 && self.drift >= 0.5 * self.fail_drift);
        if self.factor.is_some() && !hopeless {
            let t = Instant::now();
            let outcome = self.run_pcg(b, tol, MAX_STALE_ITERATIONS);
            timings.solve += t.elapsed().as_secs_f64();
            if debug {
                eprintln!(
                    "  linear (augmented): reused factor (drift {:.2e}): {}",
                    self.drift,
                    outcome.describe()
                );
            }
            if let Cg::Converged(_) = outcome {
                b.copy_from_slice(&self.cg.x[..nf]);
                self.drift += dot(b, b).sqrt();
                self.solves += 1;
                return Ok(true);
            }
            self.fail_drift = if self.fail_drift > 0.0 {
                self.fail_drift.min(self.drift)
            } else {
                self.drift
            };
        }

        // 2. Factorise the augmented matrix (f32, else f64) and refine by CG.
        let mut precision = if self.f64_only || factor_every_solve {
            Precision::F64
        } else {
            Precision::F32
        };
        loop {
            let t = Instant::now();
            let ok = self.factorise(precision);
            timings.factorisation += t.elapsed().as_secs_f64();
            timings.factorisations += 1;
            let outcome = if ok {
                let t = Instant::now();
                let outcome = self.run_pcg(b, tol, MAX_FRESH_ITERATIONS);
                timings.solve += t.elapsed().as_secs_f64();
                outcome
            } else {
                Cg::Failed
            };
            if debug {
                eprintln!(
                    "  linear (augmented): new {precision:?} factor{}: {}",
                    if ok { "" } else { " failed" },
                    outcome.describe()
                );
            }
            match outcome {
                Cg::Converged(_) => {
                    if precision == Precision::F64 && !factor_every_solve {
                        self.f64_only = true;
                    }
                    b.copy_from_slice(&self.cg.x[..nf]);
                    self.drift = dot(b, b).sqrt();
                    self.solves += 1;
                    return Ok(true);
                }
                Cg::Failed if precision == Precision::F32 => precision = Precision::F64,
                Cg::Failed => {
                    self.factor = None;
                    self.disabled = true;
                    return Ok(false);
                }
            }
        }
    }

    /// Symbolic analysis and workspaces, once per pattern, with the fill-reducing ordering of
    /// the node graph that predicts fewer flops (see [`Self::node_graph`]).
    fn analyse(&mut self) -> Result<()> {
        let n = self.nf + self.np;
        // SAFETY: built above sorted, without duplicates, indices in range.
        let sym = unsafe { SymbolicSparseColMatRef::new_unchecked(n, n, &self.col_ptr, None, &self.row_idx) };
        let graph = self.node_graph();
        let choice = OrderingChoice::from_env();
        let debug = std::env::var_os("VISCERA_DEBUG").is_some();
        type Analysis = (SymbolicCholesky<usize>, MemBuffer, MemBuffer);
        let mut best: Option<(&'static str, f64, Analysis)> = None;
        for (name, wanted) in [
            ("AMD", OrderingChoice::Amd),
            ("nested dissection", OrderingChoice::NestedDissection),
        ] {
            if choice != OrderingChoice::Auto && choice != wanted {
                continue;
            }
            let order = match wanted {
                OrderingChoice::NestedDissection => graph.nested_dissection()?,
                _ => node_amd(&graph)?,
            };
            let (fwd, inv) = graph.dof_permutation(&order);
            let perm = faer::perm::PermRef::new_checked(&fwd, &inv, n);
            let analysis = symbolic_with_workspaces(sym, SymmetricOrdering::Custom(perm), Numeric::Ldlt)?;
            let flops = factor_flops(&analysis.0);
            if debug {
                eprintln!(
                    "  linear (augmented): symbolic LDL^T of {} + {} unknowns, {} lower entries, {name}: {} in the factor, {flops:.3e} flops",
                    self.nf,
                    self.np,
                    self.row_idx.len(),
                    analysis.0.len_val()
                );
            }
            // Fewer predicted flops wins (ties: AMD).
            if best.as_ref().is_none_or(|b| flops < b.1) {
                best = Some((name, flops, analysis));
            }
        }
        let (name, flops, (symbolic, numeric, solve)) = best.expect("at least one ordering is computed");
        self.ordering = (name, symbolic.len_val(), flops);
        self.numeric_mem = Some(numeric);
        self.solve_mem = Some(solve);
        self.symbolic = Some(symbolic);
        self.factor = None;
        Ok(())
    }

    /// The node graph of the augmented system (nodes coupled through a common element, the
    /// 1-ring), each node's unknowns (its free displacement dofs, then its pressure) kept
    /// together, for the orderings of `solver::ordering`. Ordering the unknowns themselves (AMD
    /// on the augmented pattern) does not see that a node's pressure shares its displacements'
    /// couplings: on the 12.3k-dof liver it gave 16.2 M factor entries and 1.78e10 flops against
    /// node-graph AMD's 11.3 M and 9.5e9 (the (4/3)^3 = 2.37 x of tet4's 4.0e9 for four
    /// unknowns per node instead of three) and nested dissection's 9.7 M and 6.1e9.
    fn node_graph(&self) -> NodeGraph {
        let nf = self.nf;
        let node_of = |x: usize| {
            if x < nf {
                self.free_node[x]
            } else {
                self.p_node[x - nf]
            }
        };
        NodeGraph::of_pattern(nf + self.np, node_of, &self.col_ptr, &self.row_idx)
    }

    /// Numeric LDL^T of the current values; false on a zero pivot or a non-finite factor.
    fn factorise(&mut self, precision: Precision) -> bool {
        let n = self.nf + self.np;
        let symbolic = self.symbolic.as_ref().expect("symbolic analysis done");
        // SAFETY: as in `analyse`.
        let sym = unsafe { SymbolicSparseColMatRef::new_unchecked(n, n, &self.col_ptr, None, &self.row_idx) };
        let stack = MemStack::new(self.numeric_mem.as_mut().expect("allocated with the symbolic analysis"));
        let par = FactorSetup::current().par();
        self.factor = None;
        let ok = match precision {
            Precision::F64 => ldlt_numeric(symbolic, sym, &self.values, &mut self.l64, par, stack),
            Precision::F32 => {
                self.values32.clear();
                self.values32.extend(self.values.iter().map(|&v| v as f32));
                ldlt_numeric(symbolic, sym, &self.values32, &mut self.l32, par, stack)
            }
        };
        if ok {
            self.factor = Some(precision);
        }
        ok
    }

    /// CG on the condensed operator, preconditioned by the augmented factor.
    fn run_pcg(&mut self, b: &[f64], tol: f64, max_it: usize) -> Cg {
        let Self {
            nf,
            col_ptr,
            row_idx,
            k_end,
            values,
            t,
            rhs,
            rhs32,
            symbolic,
            l64,
            l32,
            factor,
            solve_mem,
            cg,
            ..
        } = self;
        let nf = *nf;
        let symbolic = symbolic.as_ref().expect("symbolic analysis done");
        let mem = solve_mem.as_mut().expect("allocated with the symbolic analysis");
        let precision = factor.expect("a factor to precondition with");
        let matvec = |x: &[f64], y: &mut [f64]| condensed_matvec(nf, col_ptr, row_idx, k_end, values, t, x, y);
        // z = first block of M^-1 [r; 0], M the factorised augmented matrix.
        let precondition = |r: &[f64], z: &mut [f64]| match precision {
            Precision::F64 => ldlt_first_block(symbolic, l64, rhs, r, z, MemStack::new(mem)),
            Precision::F32 => ldlt_first_block(symbolic, l32, rhs32, r, z, MemStack::new(mem)),
        };
        pcg_with(b, tol, max_it, matvec, precondition, cg)
    }
}

/// AMD order of all the nodes of `graph` (faer's approximate minimum degree on the node graph).
fn node_amd(graph: &NodeGraph) -> Result<Vec<usize>> {
    let m = graph.len();
    // SAFETY: the adjacency lists are sorted, deduplicated and in range (`NodeGraph`).
    let pattern = unsafe { SymbolicSparseColMatRef::new_unchecked(m, m, &graph.ptr, None, &graph.adj) };
    let (mut fwd, mut inv) = (vec![0usize; m], vec![0usize; m]);
    let mut mem = MemBuffer::try_new(faer::sparse::linalg::amd::order_scratch::<usize>(m, graph.adj.len()))
        .map_err(|_| Error::Singular("out of memory for the fill-reducing ordering".into()))?;
    faer::sparse::linalg::amd::order(&mut fwd, &mut inv, pattern, Default::default(), MemStack::new(&mut mem))
        .map_err(|e| Error::Singular(format!("fill-reducing ordering failed: {e:?}")))?;
    Ok(fwd)
}

/// A precision the augmented matrix is factorised in (f32 for the cheap factor that CG refines,
/// f64 when single precision is not enough): one code path for both.
trait Lane: faer::traits::RealField + Copy {
    fn from_f64(v: f64) -> Self;
    fn to_f64(self) -> f64;
}

impl Lane for f64 {
    fn from_f64(v: f64) -> Self {
        v
    }
    fn to_f64(self) -> f64 {
        self
    }
}

impl Lane for f32 {
    fn from_f64(v: f64) -> Self {
        v as f32
    }
    fn to_f64(self) -> f64 {
        f64::from(self)
    }
}

/// Numeric LDL^T of the lower triangle `values` (pattern `sym`) into `l`; false on a non-finite
/// entry, a zero pivot or a non-finite factor.
fn ldlt_numeric<T: Lane>(
    symbolic: &SymbolicCholesky<usize>,
    sym: SymbolicSparseColMatRef<'_, usize>,
    values: &[T],
    l: &mut Vec<T>,
    par: faer::Par,
    stack: &mut MemStack,
) -> bool {
    if values.iter().any(|v| !v.to_f64().is_finite()) {
        return false;
    }
    l.resize(symbolic.len_val(), T::from_f64(0.0));
    let mat = SparseColMatRef::new(sym, values);
    symbolic
        .factorize_numeric_ldlt(
            l,
            mat,
            Side::Lower,
            LdltRegularization::default(),
            par,
            stack,
            Default::default(),
        )
        .is_ok()
        && l.iter().all(|v| v.to_f64().is_finite())
}

/// z = first block of M^-1 [r; 0], M = L D L^T the augmented factor `l` (in its precision `T`),
/// `rhs` the augmented right-hand side's scratch.
fn ldlt_first_block<T: Lane>(
    symbolic: &SymbolicCholesky<usize>,
    l: &[T],
    rhs: &mut Vec<T>,
    r: &[f64],
    z: &mut [f64],
    stack: &mut MemStack,
) {
    let n = symbolic.nrows();
    rhs.clear();
    rhs.extend(r.iter().map(|&v| T::from_f64(v)));
    rhs.resize(n, T::from_f64(0.0));
    LdltRef::new(symbolic, l).solve_in_place_with_conj(
        Conj::No,
        MatMut::from_column_major_slice_mut(rhs, n, 1),
        faer::Par::Seq,
        stack,
    );
    z.iter_mut().zip(rhs.iter()).for_each(|(zi, v)| *zi = v.to_f64());
}

/// y = (K_e + G^T D G) x over the free dofs, from the augmented lower triangle: K_e from its
/// symmetric lower part, then with the scaled block B = |D|^(1/2) G, t = B x,
/// y += B^T sign(D) t (G^T D G is never formed).
#[allow(clippy::too_many_arguments)]
fn condensed_matvec(
    nf: usize,
    col_ptr: &[usize],
    row_idx: &[usize],
    k_end: &[usize],
    values: &[f64],
    t: &mut [f64],
    x: &[f64],
    y: &mut [f64],
) {
    y[..nf].iter_mut().for_each(|v| *v = 0.0);
    t.iter_mut().for_each(|v| *v = 0.0);
    for j in 0..nf {
        let (lo, ke, hi) = (col_ptr[j], k_end[j], col_ptr[j + 1]);
        let xj = x[j];
        // Diagonal first (rows sorted).
        let mut acc = values[lo] * xj;
        for k in lo + 1..ke {
            let i = row_idx[k];
            let a = values[k];
            y[i] += a * xj;
            acc += a * x[i];
        }
        y[j] += acc;
        for k in ke..hi {
            t[row_idx[k] - nf] += values[k] * xj;
        }
    }
    // sign(D_a) = -(diagonal of pressure unknown a).
    for (q, tq) in t.iter_mut().enumerate() {
        *tq *= -values[col_ptr[nf + q]];
    }
    for j in 0..nf {
        let mut acc = 0.0;
        for k in k_end[j]..col_ptr[j + 1] {
            acc += values[k] * t[row_idx[k] - nf];
        }
        y[j] += acc;
    }
}

/// y -= G^T D G x over all dofs (the patch coupling's product, for the prescribed-displacement
/// predictor of a split evaluation), with G and D from `Evaluation::anp_g`, `anp_d`.
pub(crate) fn subtract_coupling_product(model: &Model, g: &[f64], d: &[f64], x: &[f64], y: &mut [f64]) {
    let anp = model.anp.as_ref().expect("T4ANP data");
    for a in 0..model.mesh.n_nodes() {
        let (lo, hi) = (anp.patch_ptr[a], anp.patch_ptr[a + 1]);
        let row = &g[3 * lo..3 * hi];
        let mut s = 0.0;
        for (slot, &b) in anp.patch[lo..hi].iter().enumerate() {
            for i in 0..3 {
                s += row[3 * slot + i] * x[3 * b + i];
            }
        }
        let s = d[a] * s;
        if s != 0.0 {
            for (slot, &b) in anp.patch[lo..hi].iter().enumerate() {
                for i in 0..3 {
                    y[3 * b + i] -= row[3 * slot + i] * s;
                }
            }
        }
    }
}

/// Diagonal of G^T D G over all dofs, added to `diag`.
pub(crate) fn add_coupling_diagonal(model: &Model, g: &[f64], d: &[f64], diag: &mut [f64]) {
    let anp = model.anp.as_ref().expect("T4ANP data");
    for a in 0..model.mesh.n_nodes() {
        let (lo, hi) = (anp.patch_ptr[a], anp.patch_ptr[a + 1]);
        for (slot, &b) in anp.patch[lo..hi].iter().enumerate() {
            for i in 0..3 {
                let gi = g[3 * (lo + slot) + i];
                diag[3 * b + i] += d[a] * gi * gi;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::assembly::global::{add_patch_coupling, evaluate, evaluate_split, Evaluation};
    use crate::element::ElementKind;
    use crate::loads::{Dirichlet, Load, TimeFunction};
    use crate::material::ReducedPolynomial;
    use crate::mesh::TetMesh;
    use crate::params::{ElasticLimit, NewtonParams};
    use crate::solver::linear::LinearSolver;
    use crate::{Solver, State};

    /// A 40 x 10 x 10 mm T4ANP bar of the paper's liver law (kappa = 1000 mu, nearly
    /// incompressible), clamped at x = 0; loaded at x = L by a nodal force or, with `stretch`, a
    /// prescribed axial displacement of 2 mm (the predictor's K_fc du_c path).
    fn bar(stretch: bool) -> Model {
        let mesh = TetMesh::box_grid([4, 2, 2], [0.04, 0.01, 0.01]).unwrap();
        let p = mesh.points().to_vec();
        let clamped: Vec<usize> = (0..p.len()).filter(|&a| p[a][0] < 1e-9).collect();
        let end: Vec<usize> = (0..p.len()).filter(|&a| p[a][0] > 0.04 - 1e-9).collect();
        let b = Model::builder(mesh, Arc::new(ReducedPolynomial::liver()))
            .element(ElementKind::Tet4Anp)
            .fix(clamped);
        let b = if stretch {
            b.dirichlet(Dirichlet {
                nodes: end,
                dofs: [true, false, false],
                value: [0.002, 0.0, 0.0],
                time: TimeFunction::Constant,
            })
        } else {
            let share = 0.002 / end.len() as f64;
            b.load(Load::nodal_force(end, [0.0, share, -share], TimeFunction::Constant).unwrap())
        };
        b.build().unwrap()
    }

    /// Static solve in `n` increments; the displacements after each and the step infos.
    fn solve(model: &Model, mode: AnpSolve, reuse: bool) -> (Vec<Vec<f64>>, Vec<crate::StepInfo>, Solver) {
        let mut solver = Solver::new(NewtonParams {
            reuse_factor: reuse,
            ..Default::default()
        });
        solver.set_anp_solve(mode);
        let mut state = State::new(model);
        let mut us = Vec::new();
        let infos = solver
            .solve_static_observed(model, &mut state, 4, ElasticLimit::Instantaneous, |s, _| {
                us.push(s.displacement().to_vec());
                true
            })
            .unwrap();
        (us, infos, solver)
    }

    /// The augmented solve gives the condensed solve's Newton iterates: the same iteration
    /// counts, residual histories equal to 1e-9 of the scale of the step's linear systems (its
    /// largest residual, or the predictor's K_fc du_c: both paths solve to 1e-10 of the
    /// right-hand side, and the tangent at the new iterate scales that difference), displacements
    /// equal to 1e-10 of the largest, under a load and under a prescribed displacement, with
    /// factor reuse and with a factorisation per iteration.
    #[test]
    fn augmented_solve_gives_the_condensed_newton_iterates() {
        for stretch in [false, true] {
            let model = bar(stretch);
            for reuse in [true, false] {
                let (uc, ic, _) = solve(&model, AnpSolve::Condensed, reuse);
                let (ua, ia, sa) = solve(&model, AnpSolve::Augmented, reuse);
                let aug = sa.augmented.as_ref().expect("the augmented solver was used");
                assert!(aug.solves > 0 && !aug.disabled, "augmented path taken");
                assert_eq!(ic.len(), ia.len());
                let zero = vec![0.0; model.n_dofs()];
                for (step, (c, a)) in ic.iter().zip(&ia).enumerate() {
                    assert_eq!(c.iterations, a.iterations, "stretch {stretch}, reuse {reuse}");
                    // The scale of the step's linear systems, which both paths solve to 1e-10 of
                    // their right-hand side: the residuals, and for the prescribed stretch the
                    // predictor's K_fc du_c (du_c = 0.5 mm per increment on the end nodes).
                    let u0 = if step == 0 { &zero } else { &uc[step - 1] };
                    let mut ev = Evaluation::default();
                    evaluate(&model, u0, None, true, 0.0, &mut ev).unwrap();
                    let du_c: Vec<f64> = (0..model.n_dofs())
                        .map(|d| {
                            let x = model.mesh.points()[d / 3][0];
                            if stretch && d % 3 == 0 && x > 0.04 - 1e-9 {
                                0.0005
                            } else {
                                0.0
                            }
                        })
                        .collect();
                    let kdu = model.pattern.matvec(&ev.k, &du_c);
                    let b_pred = model.free.free.iter().map(|&d| kdu[d] * kdu[d]).sum::<f64>().sqrt();
                    let scale = c.residuals.iter().fold(b_pred, |m, v| m.max(*v));
                    for (rc, ra) in c.residuals.iter().zip(&a.residuals) {
                        assert!(
                            (rc - ra).abs() <= 1e-9 * scale,
                            "stretch {stretch}, reuse {reuse}: residual {rc:e} vs {ra:e} (scale {scale:e})"
                        );
                    }
                }
                for (c, a) in uc.iter().zip(&ua) {
                    let scale = c.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                    assert!(scale > 1e-4, "the bar deforms ({scale:e} m)");
                    let diff = c.iter().zip(a).fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
                    assert!(
                        diff <= 1e-10 * scale,
                        "displacements differ by {diff:e} m of {scale:e} m"
                    );
                }
            }
        }
    }

    /// One augmented solve at a deformed state solves the assembled condensed tangent
    /// K_e + G^T D G: its residual in that matrix is below 1e-9 of the right-hand side.
    #[test]
    fn augmented_solve_inverts_the_assembled_tangent() {
        let model = bar(false);
        let u: Vec<f64> = (0..model.n_dofs())
            .map(|d| {
                if model.constrained[d] {
                    0.0
                } else {
                    2e-4 * ((d as f64 * 0.37).sin())
                }
            })
            .collect();
        let (mut split, mut full) = (Evaluation::default(), Evaluation::default());
        evaluate_split(&model, &u, None, 0.0, &mut split).unwrap();
        evaluate(&model, &u, None, true, 0.0, &mut full).unwrap();
        assert!(split.anp_split && !full.anp_split);
        let fp = &model.free;
        let b: Vec<f64> = (0..fp.n()).map(|i| (i as f64 * 0.91).cos()).collect();
        let mut aug = AugmentedSolver::new(&model);
        assert!(aug.nnz_lower() < fp.row_idx.len(), "sparser than the condensed tangent");
        let mut t = Timings::default();
        for reuse in [false, true] {
            let mut x = b.clone();
            assert!(aug
                .solve(&split.k, &split.anp_g, &split.anp_d, &mut x, 0.0, !reuse, &mut t)
                .unwrap());
            let lower: Vec<f64> = fp.src.iter().map(|&s| full.k[s]).collect();
            let mut kx = vec![0.0; fp.n()];
            fp.sym_matvec(&lower, &x, &mut kx);
            let res = kx.iter().zip(&b).map(|(p, q)| (p - q) * (p - q)).sum::<f64>().sqrt();
            assert!(res <= 1e-9 * dot(&b, &b).sqrt(), "residual {res:e}");
            // And the condensed solver agrees to the conditioning of K.
            let mut y = b.clone();
            LinearSolver::default().solve(fp, &full.k, &mut y).unwrap();
            let scale = y.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(x.iter().zip(&y).all(|(p, q)| (p - q).abs() <= 1e-6 * scale));
        }
    }

    /// A node with D_a = U''(J_a)/V_a <= 0 (U'' < 0 beyond J = e for `LogSquared`) is kept by the
    /// signed scaling: the solve still inverts K_e + G^T D G; a non-finite D_a declines the
    /// augmented form (b untouched) and the Newton step falls back to the condensed tangent.
    #[test]
    fn non_positive_nodal_stiffness_is_solved_and_non_finite_declined() {
        let model = bar(false);
        let u = vec![0.0; model.n_dofs()];
        let mut split = Evaluation::default();
        evaluate_split(&model, &u, None, 0.0, &mut split).unwrap();
        let fp = &model.free;
        let b: Vec<f64> = (0..fp.n()).map(|i| 1.0 + i as f64).collect();
        let mut t = Timings::default();
        let a = AugmentedSolver::new(&model).p_node[fp.n() / 6];
        // A small negative D_a (K stays positive definite; a large one makes K itself indefinite).
        for bad in [0.0, -1e-4, f64::NAN] {
            let mut d = split.anp_d.clone();
            d[a] *= bad;
            let mut aug = AugmentedSolver::new(&model);
            let mut x = b.clone();
            let solved = aug
                .solve(&split.k, &split.anp_g, &d, &mut x, 0.0, false, &mut t)
                .unwrap();
            if bad.is_nan() {
                assert!(!solved);
                assert_eq!(x, b);
                continue;
            }
            assert!(solved, "D_a scaled by {bad}");
            // The condensed tangent with this D, assembled densely from K_e and G.
            let mut ev = split.clone();
            ev.anp_d = d.clone();
            add_patch_coupling(&model, &mut ev);
            let lower: Vec<f64> = fp.src.iter().map(|&s| ev.k[s]).collect();
            let mut kx = vec![0.0; fp.n()];
            fp.sym_matvec(&lower, &x, &mut kx);
            let res = kx.iter().zip(&b).map(|(p, q)| (p - q) * (p - q)).sum::<f64>().sqrt();
            assert!(
                res <= 1e-9 * dot(&b, &b).sqrt(),
                "D_a scaled by {bad}: residual {res:e}"
            );
        }
    }
}
