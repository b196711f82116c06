//! Sparse symmetric solve of the free-dof tangent system K x = b.
//!
//! Strategy (every branch ends with the true residual |b - K x| checked in f64):
//!
//! 1. **Reuse.** If a Cholesky factor of an earlier matrix is at hand (an earlier Newton
//!    iterate's tangent, usually), solve by conjugate gradients preconditioned with it. Newton
//!    iterates close to each other have close tangents, so this converges in a few iterations,
//!    each costing one pair of triangular solves and one product with K: far less than a new
//!    factorisation. The solve is still exact to [`REL_TOL`] (or to a small fraction of
//!    Newton's own tolerance, see [`LinearSolver::solve_to`]), so Newton's iterates and its
//!    quadratic convergence are those of a direct solve; only the linear algebra is cheaper.
//!    When the iteration converges too slowly (judged from its rate after two iterations), it
//!    is abandoned for step 2; once that has happened, a factor that has drifted as far again
//!    (sum of the solution norms since it was computed) is not tried at all.
//! 2. **Refactorise** K itself, in single precision by default (faster than double precision,
//!    and applied by single-precision triangular solves, `supernodal32`, that stream half the
//!    bytes), and refine the solution by the same preconditioned CG. If the single-precision
//!    factor fails (not positive definite in f32) or refines too slowly (K too ill-conditioned
//!    for f32), the solver switches to double-precision factors for good.
//! 3. **LU fallback** for a tangent that is not positive definite (beyond a limit point, far from
//!    equilibrium): sparse LU of the full sub-matrix, its symbolic part reused.
//!
//! The symbolic Cholesky analysis (fill-reducing ordering AMD or nested dissection, whichever
//! predicts fewer flops, see `solver::ordering`; supernodal or simplicial as faer chooses from
//! the flop count) is computed once per pattern; numeric factor values and all
//! workspaces are allocated once and reused. Only the lower triangle of K is gathered.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::Instant;

use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::linalg::solvers::SolveCore;
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, CholeskySymbolicParams, LltRef, SymbolicCholesky, SymmetricOrdering,
};
use faer::sparse::linalg::solvers::{Lu, SymbolicLu};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::{Conj, MatMut, Par, Side};

use super::ordering::{factor_flops, NodeGraph, OrderingChoice};
use super::supernodal32::SupernodalF32;
use crate::assembly::pattern::FreePattern;
use crate::error::{Error, Result};

/// Wall-clock time spent in each phase \[s\], accumulated.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Timings {
    /// Element loops and scatter into the global matrix.
    pub assembly: f64,
    /// Numeric factorisation (plus the one-off symbolic analysis).
    pub factorisation: f64,
    /// Triangular solves and the conjugate-gradient iterations around them.
    pub solve: f64,
    /// Number of factorisations.
    pub factorisations: usize,
    /// How many solves used the symmetric indefinite LBL^T factorisation (indefinite tangent).
    pub lblt_fallbacks: usize,
    /// How many solves fell back to LU (indefinite tangent that LBL^T could not solve).
    pub lu_fallbacks: usize,
    /// Element passes (assemblies) run.
    pub assembly_passes: usize,
    /// How many of them ran on several threads (the rest ran on the calling thread, which
    /// measured faster at the time: see the assembly's thread tuner).
    pub assembly_parallel_passes: usize,
    /// Fill-reducing ordering of the last symbolic Cholesky analysis ("AMD", "nested
    /// dissection"; empty before the first).
    pub ordering: &'static str,
    /// Stored entries of that Cholesky factor.
    pub factor_entries: usize,
    /// Predicted flops of one numeric factorisation with it (sum of squared column counts).
    pub factor_flops: f64,
}

/// Relative residual |b - K x| / |b| every solve reaches. Far below what Newton needs (its
/// residual after a step is |K dx + R| plus the quadratic term), so the iterates are those of an
/// exact solve.
pub(crate) const REL_TOL: f64 = 1e-10;
/// Relative residual above which a solve is reported as singular.
pub(crate) const SINGULAR_TOL: f64 = 1e-6;
/// Most CG iterations spent with a factor of an earlier matrix before refactorising. A
/// single-precision factorisation costs about as much as 15-20 of them.
pub(crate) const MAX_STALE_ITERATIONS: usize = 10;
/// Most CG iterations to refine the solution with a fresh single-precision factor of K itself
/// (2-3 for a well-conditioned K); beyond, K is too ill-conditioned for f32 and the solver
/// moves to f64 factors.
pub(crate) const MAX_FRESH_ITERATIONS: usize = 12;

/// How the numeric Cholesky factorisation runs: sequential (`Par::Seq`) or faer's parallel
/// supernodal path (faer 0.24's supernodal Cholesky walks the supernodes in order and
/// parallelises only the dense kernels inside each one, so threads pay only on the large
/// separator blocks at the top of the elimination tree).
///
/// Read once per process from `VISCERA_FACTOR_THREADS`: unset (the default), the choice is made
/// by measurement ([`FactorTuner`]) between sequential and rayon's thread count; 1: always
/// sequential; n >= 2: always parallel on n rayon threads; 0: always parallel on rayon's thread
/// count. Measured on the 12.3k-dof liver of `benchmarks/liver_static.py` at load average ~13
/// on the two cores (see `docs/performance.md`): the parallel path took 1.42x the sequential
/// time, `Par::rayon(1)` the same as `Par::Seq`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct FactorSetup {
    /// Threads of the parallel path (1 = sequential only).
    pub(crate) threads: usize,
    /// Choose between sequential and `threads` by measurement.
    pub(crate) tuned: bool,
}

impl FactorSetup {
    /// The process-wide setting (environment read on first use).
    pub(crate) fn current() -> Self {
        static SETUP: std::sync::OnceLock<FactorSetup> = std::sync::OnceLock::new();
        *SETUP.get_or_init(|| {
            let rayon_threads = rayon::current_num_threads();
            match std::env::var("VISCERA_FACTOR_THREADS")
                .ok()
                .and_then(|v| v.trim().parse::<usize>().ok())
            {
                Some(0) => FactorSetup {
                    threads: rayon_threads,
                    tuned: false,
                },
                Some(n) => FactorSetup {
                    threads: n,
                    tuned: false,
                },
                None => FactorSetup {
                    threads: rayon_threads,
                    tuned: rayon_threads >= 2,
                },
            }
        })
    }

    /// faer's parallelism for factorisations that are not tuned (the augmented and LBL^T
    /// paths): the fixed setting, sequential when tuned.
    pub(crate) fn par(&self) -> Par {
        if self.threads <= 1 || self.tuned {
            Par::Seq
        } else {
            Par::rayon(self.threads)
        }
    }

    /// The parallelism of the next Cholesky factorisation of the free tangent, and whether it
    /// is the parallel path (to record its time with [`FactorTuner::record`]).
    pub(crate) fn next_llt(&self) -> (Par, bool) {
        let parallel = if self.tuned {
            FACTOR_TUNER.parallel()
        } else {
            self.threads > 1
        };
        if parallel {
            (Par::rayon(self.threads), true)
        } else {
            (Par::Seq, false)
        }
    }

    /// One-line description, e.g. "sequential".
    pub(crate) fn describe(&self) -> String {
        if self.tuned {
            format!("sequential or parallel on {} threads, by measurement", self.threads)
        } else if self.threads <= 1 {
            "sequential".to_string()
        } else {
            format!("parallel on {} threads", self.threads)
        }
    }
}

/// Chooses by measurement whether a Cholesky factorisation runs sequentially or on faer's
/// parallel path: a moving average of the seconds per predicted flop of each mode, the faster
/// used, the other measured again every [`FactorTuner::PROBE_EVERY`] factorisations so the
/// choice follows the machine's load (as the assembly's `PassTuner`). Both modes compute the
/// same factor up to round-off, and every solve ends on the same f64 residual test, so the
/// choice changes the linear algebra's time, not its tolerance.
pub(crate) struct FactorTuner {
    /// Moving averages [s per flop] as f64 bits, parallel then sequential; 0: not measured.
    cost: [AtomicU64; 2],
    count: AtomicUsize,
}

/// The process-wide factorisation tuner (the load it measures is the machine's).
pub(crate) static FACTOR_TUNER: FactorTuner = FactorTuner::new();

impl FactorTuner {
    /// Every this many factorisations the slower mode is measured again.
    const PROBE_EVERY: usize = 16;
    /// Weight of the newest measurement in the moving average.
    const WEIGHT: f64 = 0.3;

    pub(crate) const fn new() -> Self {
        Self {
            cost: [AtomicU64::new(0), AtomicU64::new(0)],
            count: AtomicUsize::new(0),
        }
    }

    /// Whether the next factorisation should take the parallel path. The sequential path is
    /// measured first, so a single-factorisation solve never pays for a parallel probe.
    pub(crate) fn parallel(&self) -> bool {
        let k = self.count.fetch_add(1, Ordering::Relaxed);
        let par = f64::from_bits(self.cost[0].load(Ordering::Relaxed));
        let seq = f64::from_bits(self.cost[1].load(Ordering::Relaxed));
        if seq == 0.0 {
            return false;
        }
        if par == 0.0 {
            return true;
        }
        let faster_par = par < seq;
        if k % Self::PROBE_EVERY == Self::PROBE_EVERY - 1 {
            !faster_par
        } else {
            faster_par
        }
    }

    /// Records the time per predicted flop of a factorisation.
    pub(crate) fn record(&self, parallel: bool, seconds_per_flop: f64) {
        if !(seconds_per_flop > 0.0 && seconds_per_flop.is_finite()) {
            return;
        }
        let slot = &self.cost[usize::from(!parallel)];
        let old = f64::from_bits(slot.load(Ordering::Relaxed));
        let new = if old == 0.0 {
            seconds_per_flop
        } else {
            old + Self::WEIGHT * (seconds_per_flop - old)
        };
        slot.store(new.to_bits(), Ordering::Relaxed);
    }
}

/// Precision in which the Cholesky factor was computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Precision {
    F32,
    F64,
}

/// How a preconditioned CG solve ended.
pub(crate) enum Cg {
    /// After this many iterations.
    Converged(usize),
    /// Too slow, or broke down (K not positive definite along a search direction).
    Failed,
}

impl Cg {
    pub(crate) fn describe(&self) -> String {
        match self {
            Cg::Converged(k) => format!("CG converged in {k} iteration(s)"),
            Cg::Failed => "CG too slow, abandoned".into(),
        }
    }
}

/// Reusable solver for one free pattern.
#[derive(Default)]
pub(crate) struct LinearSolver {
    /// Lower-triangle values of the current K.
    values: Vec<f64>,
    values32: Vec<f32>,
    symbolic: Option<SymbolicCholesky<usize>>,
    l32: Vec<f32>,
    l64: Vec<f64>,
    /// The precision of the valid factor (of the current or an earlier matrix), if any: f32 in
    /// `l32` (supernodal; simplicial ones are widened into `l64`), f64 in `l64`.
    factor: Option<Precision>,
    /// Single precision proved inadequate for this pattern: factorise in f64 from now on.
    f64_only: bool,
    numeric_mem: Option<MemBuffer>,
    solve_mem: Option<MemBuffer>,
    /// Single-precision solves with a supernodal f32 factor, and their workspace.
    supernodal32: Option<SupernodalF32>,
    x32: Vec<f32>,
    tmp32: Vec<f32>,
    lu_symbolic: Option<SymbolicLu<usize>>,
    full_values: Vec<f64>,
    cg: CgWork,
    /// Sum of |x| over the solves since the last factorisation: how far the Newton iterates have
    /// moved from the matrix that was factorised, hence how stale the factor is.
    drift: f64,
    /// Smallest drift at which reusing a factor failed; from half of it on, refactorise straight
    /// away (saves the CG iterations of a doomed attempt). Zero: not known yet.
    fail_drift: f64,
    /// False: factorise every matrix in f64 and never reuse a factor (`NewtonParams::reuse_factor`).
    pub(crate) factor_every_solve: bool,
    /// Predicted flops of one numeric factorisation with `symbolic`.
    flops: f64,
    /// Fill-reducing ordering of the Cholesky factor; None: [`OrderingChoice::from_env`].
    pub(crate) ordering: Option<OrderingChoice>,
    pub timings: Timings,
}

impl std::fmt::Debug for LinearSolver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LinearSolver")
            .field("n", &self.values.len())
            .field("factor", &self.factor)
            .field("f64_only", &self.f64_only)
            .field("timings", &self.timings)
            .finish_non_exhaustive()
    }
}

/// CG vectors (free-dof length).
#[derive(Debug, Default)]
pub(crate) struct CgWork {
    /// The solution of the last [`pcg_with`].
    pub(crate) x: Vec<f64>,
    r: Vec<f64>,
    r_old: Vec<f64>,
    z: Vec<f64>,
    p: Vec<f64>,
    q: Vec<f64>,
}

impl CgWork {
    pub(crate) fn resize(&mut self, n: usize) {
        for v in [
            &mut self.x,
            &mut self.r,
            &mut self.r_old,
            &mut self.z,
            &mut self.p,
            &mut self.q,
        ] {
            v.resize(n, 0.0);
        }
    }
}

/// Which numeric factorisation a symbolic analysis serves: Cholesky L L^T (the condensed
/// tangent, positive definite) or L D L^T (the quasi-definite augmented T4ANP system).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Numeric {
    /// L L^T.
    Llt,
    /// L D L^T.
    Ldlt,
}

/// The symbolic factorisation of the lower triangle `sym` with `ordering`, and the workspaces
/// its numeric factorisations (f32 and f64, of `numeric`) and its one-column solves need,
/// allocated once per pattern so no factorisation allocates.
pub(crate) fn symbolic_with_workspaces(
    sym: SymbolicSparseColMatRef<'_, usize>,
    ordering: SymmetricOrdering<'_, usize>,
    numeric: Numeric,
) -> Result<(SymbolicCholesky<usize>, MemBuffer, MemBuffer)> {
    let symbolic = factorize_symbolic_cholesky(sym, Side::Lower, ordering, CholeskySymbolicParams::default())
        .map_err(|e| Error::Singular(format!("symbolic factorisation failed: {e:?}")))?;
    // Workspaces for the sequential and the parallel path (whichever the tuner picks).
    let setup = FactorSetup::current();
    let mut factor = StackReq::EMPTY;
    let mut solve = StackReq::EMPTY;
    for par in [Par::Seq, Par::rayon(setup.threads.max(1))] {
        factor = match numeric {
            Numeric::Llt => StackReq::any_of(&[
                factor,
                symbolic.factorize_numeric_llt_scratch::<f32>(par, Default::default()),
                symbolic.factorize_numeric_llt_scratch::<f64>(par, Default::default()),
            ]),
            Numeric::Ldlt => StackReq::any_of(&[
                factor,
                symbolic.factorize_numeric_ldlt_scratch::<f32>(par, Default::default()),
                symbolic.factorize_numeric_ldlt_scratch::<f64>(par, Default::default()),
            ]),
        };
        solve = StackReq::any_of(&[
            solve,
            symbolic.solve_in_place_scratch::<f32>(1, par),
            symbolic.solve_in_place_scratch::<f64>(1, par),
        ]);
    }
    let oom = |_| Error::Singular("out of memory for the sparse factorisation's workspace".into());
    Ok((
        symbolic,
        MemBuffer::try_new(factor).map_err(oom)?,
        MemBuffer::try_new(solve).map_err(oom)?,
    ))
}

#[inline]
pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// The factor of some matrix close to K, applied as z = (L L^T)^{-1} r: by our single-precision
/// supernodal solve for an f32 factor, by faer's f64 solve otherwise.
struct Preconditioner<'a> {
    symbolic: &'a SymbolicCholesky<usize>,
    /// Set for a single-precision supernodal factor, applied in f32.
    f32_solve: Option<F32Solve<'a>>,
    l64: &'a [f64],
    mem: &'a mut MemBuffer,
}

/// A single-precision supernodal factor and the workspace of its solves.
struct F32Solve<'a> {
    structure: &'a SupernodalF32,
    l32: &'a [f32],
    x: &'a mut Vec<f32>,
    tmp: &'a mut Vec<f32>,
}

impl Preconditioner<'_> {
    fn apply(&mut self, r: &[f64], z: &mut [f64]) {
        let n = r.len();
        if let Some(f) = self.f32_solve.as_mut() {
            f.structure.solve(f.l32, r, z, f.x, f.tmp);
            return;
        }
        z.copy_from_slice(r);
        LltRef::new(self.symbolic, self.l64).solve_in_place_with_conj(
            Conj::No,
            MatMut::from_column_major_slice_mut(z, n, 1),
            Par::Seq,
            MemStack::new(self.mem),
        );
    }
}

/// Preconditioned conjugate gradients for K x = b from x = 0 (K stored as the lower triangle
/// `k` on `fp`, preconditioned by `pre`): [`pcg_with`].
fn pcg(
    fp: &FreePattern,
    k: &[f64],
    b: &[f64],
    tol: f64,
    max_it: usize,
    pre: &mut Preconditioner<'_>,
    w: &mut CgWork,
) -> Cg {
    pcg_with(b, tol, max_it, |x, y| fp.sym_matvec(k, x, y), |r, z| pre.apply(r, z), w)
}

/// Preconditioned conjugate gradients for K x = b from x = 0, with the flexible (Polak-Ribiere)
/// beta, which tolerates the slight non-linearity of a single-precision preconditioner. Gives
/// up when the observed rate predicts more than `max_it` iterations. `matvec(x, y)` sets
/// y = K x, `precondition(r, z)` sets z = M^-1 r; the solution is left in `w.x`.
pub(crate) fn pcg_with(
    b: &[f64],
    tol: f64,
    max_it: usize,
    mut matvec: impl FnMut(&[f64], &mut [f64]),
    mut precondition: impl FnMut(&[f64], &mut [f64]),
    w: &mut CgWork,
) -> Cg {
    let CgWork { x, r, r_old, z, p, q } = w;
    let b_norm = dot(b, b).sqrt();
    x.iter_mut().for_each(|v| *v = 0.0);
    r.copy_from_slice(b);
    precondition(r, z);
    let mut rz = dot(r, z);
    if !(rz > 0.0 && rz.is_finite()) {
        return Cg::Failed;
    }
    p.copy_from_slice(z);
    let mut it = 0;
    while it < max_it {
        it += 1;
        matvec(p, q);
        let pq = dot(p, q);
        if !(pq > 0.0 && pq.is_finite()) {
            return Cg::Failed;
        }
        let alpha = rz / pq;
        r_old.copy_from_slice(r);
        for i in 0..x.len() {
            x[i] += alpha * p[i];
            r[i] -= alpha * q[i];
        }
        let mut r_norm = dot(r, r).sqrt();
        if r_norm <= tol {
            // Confirm with the true residual (the recursive one drifts by round-off).
            matvec(x, q);
            r.iter_mut()
                .zip(b)
                .zip(q.iter())
                .for_each(|((ri, bi), qi)| *ri = bi - qi);
            r_norm = dot(r, r).sqrt();
            if r_norm <= tol {
                return Cg::Converged(it);
            }
        }
        if !r_norm.is_finite() {
            return Cg::Failed;
        }
        // Predicted iterations at the average rate so far.
        if it >= 2 {
            let rate = (r_norm / b_norm).powf(1.0 / it as f64);
            let needed = if rate < 1.0 {
                (tol / b_norm).ln() / rate.ln()
            } else {
                f64::INFINITY
            };
            if needed > (max_it + 1) as f64 {
                return Cg::Failed;
            }
        }
        precondition(r, z);
        let rz_new = dot(r, z);
        let beta = (rz_new - dot(r_old, z)) / rz;
        if !(rz_new > 0.0 && beta.is_finite()) {
            return Cg::Failed;
        }
        rz = rz_new;
        for i in 0..p.len() {
            p[i] = z[i] + beta * p[i];
        }
    }
    Cg::Failed
}

impl LinearSolver {
    /// Solves K_ff x = b in place (b holds the right-hand side on entry, x on return), gathering
    /// K_ff from the full tangent values `k_full`.
    pub fn solve(&mut self, fp: &FreePattern, k_full: &[f64], b: &mut [f64]) -> Result<()> {
        self.solve_to(fp, k_full, b, 0.0)
    }

    /// As [`Self::solve`], accepting a residual |b - K x| up to `abs_tol` even when that is
    /// above `REL_TOL |b|` (Newton passes a small fraction of its own tolerance: a linear
    /// residual far below what Newton accepts cannot change its convergence).
    pub fn solve_to(&mut self, fp: &FreePattern, k_full: &[f64], b: &mut [f64], abs_tol: f64) -> Result<()> {
        let n = fp.n();
        let t0 = Instant::now();
        self.values.clear();
        self.values.extend(fp.src.iter().map(|&s| k_full[s]));
        // SAFETY: the free pattern is built sorted, without duplicates, indices in range.
        let sym = unsafe { SymbolicSparseColMatRef::new_unchecked(n, n, &fp.col_ptr, None, &fp.row_idx) };
        if self.symbolic.is_none() {
            let (symbolic, numeric, solve) = self.analyse(fp, sym)?;
            self.numeric_mem = Some(numeric);
            self.solve_mem = Some(solve);
            self.supernodal32 = SupernodalF32::new(&symbolic);
            self.symbolic = Some(symbolic);
            self.factor = None;
            self.timings.factorisation += t0.elapsed().as_secs_f64();
        }
        self.cg.resize(n);

        let b_norm = dot(b, b).sqrt();
        if b_norm == 0.0 {
            return Ok(());
        }
        if !b_norm.is_finite() {
            return Err(Error::Singular(
                "the right-hand side of the linear system is not finite".into(),
            ));
        }
        let tol = (REL_TOL * b_norm).max(abs_tol.min(SINGULAR_TOL * b_norm));

        // 1. A factor of an earlier matrix as preconditioner, unless it is known to be too stale.
        let hopeless = self.factor_every_solve || (self.fail_drift > 0.0 && self.drift >= 0.5 * self.fail_drift);
        let debug = std::env::var_os("VISCERA_DEBUG").is_some();
        if self.factor.is_some() && !hopeless {
            let t = Instant::now();
            let outcome = self.run_pcg(fp, b, tol, MAX_STALE_ITERATIONS);
            self.timings.solve += t.elapsed().as_secs_f64();
            if debug {
                eprintln!(
                    "  linear: reused factor (drift {:.2e}): {}",
                    self.drift,
                    outcome.describe()
                );
            }
            match outcome {
                Cg::Converged(_) => {
                    b.copy_from_slice(&self.cg.x);
                    self.drift += dot(b, b).sqrt();
                    return Ok(());
                }
                Cg::Failed => {
                    self.fail_drift = if self.fail_drift > 0.0 {
                        self.fail_drift.min(self.drift)
                    } else {
                        self.drift
                    };
                }
            }
        }

        // 2. Factorise K (f32, else f64) and refine.
        let mut precision = if self.f64_only || self.factor_every_solve {
            Precision::F64
        } else {
            Precision::F32
        };
        loop {
            let t = Instant::now();
            let ok = self.factorise(precision, sym);
            self.timings.factorisation += t.elapsed().as_secs_f64();
            self.timings.factorisations += 1;
            if !ok {
                if precision == Precision::F32 {
                    precision = Precision::F64;
                    continue;
                }
                break; // not positive definite: LU
            }
            if precision == Precision::F64 {
                self.f64_only = true;
            }
            let t = Instant::now();
            let outcome = self.run_pcg(fp, b, tol, MAX_FRESH_ITERATIONS);
            self.timings.solve += t.elapsed().as_secs_f64();
            if debug {
                eprintln!("  linear: new {precision:?} factor: {}", outcome.describe());
            }
            match outcome {
                Cg::Converged(_) => {
                    b.copy_from_slice(&self.cg.x);
                    self.drift = dot(b, b).sqrt();
                    return Ok(());
                }
                Cg::Failed if precision == Precision::F32 => {
                    precision = Precision::F64;
                }
                Cg::Failed => {
                    // The f64 factor of K itself does not solve K x = b: K is (nearly) singular,
                    // or indefinite with a factorisation that happened to succeed.
                    break;
                }
            }
        }

        // 3. Symmetric indefinite LBL^T (Bunch-Kaufman pivoting within supernodes) on the same
        //    symbolic analysis: far cheaper than LU on the same pattern. Its pivoting is local,
        //    so its answer is accepted only if the residual says so; else LU.
        self.factor = None;
        if self.solve_lblt(fp, b, tol)? {
            return Ok(());
        }
        self.solve_lu(fp, k_full, b)
    }

    /// The symbolic Cholesky analysis with the fill-reducing ordering of [`Self::ordering`]
    /// (by default whichever of AMD and nested dissection predicts fewer flops), and its
    /// workspaces.
    fn analyse(
        &mut self,
        fp: &FreePattern,
        sym: SymbolicSparseColMatRef<'_, usize>,
    ) -> Result<(SymbolicCholesky<usize>, MemBuffer, MemBuffer)> {
        let n = fp.n();
        let choice = self.ordering.unwrap_or_else(OrderingChoice::from_env);
        let debug = std::env::var_os("VISCERA_DEBUG").is_some();
        let amd = if choice == OrderingChoice::NestedDissection {
            None
        } else {
            Some(symbolic_with_workspaces(sym, SymmetricOrdering::Amd, Numeric::Llt)?)
        };
        let nd = if choice == OrderingChoice::Amd {
            None
        } else {
            let graph = NodeGraph::new(fp);
            let (fwd, inv) = graph.dof_permutation(&graph.nested_dissection()?);
            let perm = faer::perm::PermRef::new_checked(&fwd, &inv, n);
            Some(symbolic_with_workspaces(
                sym,
                SymmetricOrdering::Custom(perm),
                Numeric::Llt,
            )?)
        };
        let flops = |a: &Option<(SymbolicCholesky<usize>, MemBuffer, MemBuffer)>| {
            a.as_ref().map_or(f64::INFINITY, |(s, _, _)| factor_flops(s))
        };
        let (f_amd, f_nd) = (flops(&amd), flops(&nd));
        if debug {
            for (name, a, f) in [("AMD", &amd, f_amd), ("nested dissection", &nd, f_nd)] {
                if let Some((s, _, _)) = a {
                    eprintln!(
                        "  linear: symbolic Cholesky of {n} dofs, {name}: {} stored entries, {:.3e} flops ({})",
                        s.len_val(),
                        f,
                        FactorSetup::current().describe()
                    );
                }
            }
        }
        // Fewer predicted flops wins (ties: AMD, faer's default).
        let (name, chosen) = match (amd, nd) {
            (Some(a), Some(d)) => {
                if f_nd < f_amd {
                    ("nested dissection", d)
                } else {
                    ("AMD", a)
                }
            }
            (Some(a), None) => ("AMD", a),
            (None, Some(d)) => ("nested dissection", d),
            (None, None) => unreachable!("at least one ordering is computed"),
        };
        self.timings.ordering = name;
        self.timings.factor_entries = chosen.0.len_val();
        self.flops = factor_flops(&chosen.0);
        self.timings.factor_flops = self.flops;
        Ok(chosen)
    }

    /// Intranode LBL^T of the current lower-triangle values; true (with x in `b`) when the
    /// residual meets `tol`, false (b untouched) otherwise.
    fn solve_lblt(&mut self, fp: &FreePattern, b: &mut [f64], tol: f64) -> Result<bool> {
        let n = fp.n();
        let t0 = Instant::now();
        let symbolic = self.symbolic.as_ref().expect("symbolic analysis done");
        let par = FactorSetup::current().par();
        let req = StackReq::or(
            symbolic.factorize_numeric_intranode_lblt_scratch::<f64>(par, Default::default()),
            symbolic.solve_in_place_scratch::<f64>(1, par),
        );
        let mut mem = MemBuffer::try_new(req).map_err(|_| Error::Singular("out of memory".into()))?;
        self.l64.resize(symbolic.len_val(), 0.0);
        let mut subdiag = vec![0.0; n];
        let (mut fwd, mut inv) = (vec![0usize; n], vec![0usize; n]);
        // SAFETY: the free pattern is built sorted, without duplicates, indices in range.
        let sym = unsafe { SymbolicSparseColMatRef::new_unchecked(n, n, &fp.col_ptr, None, &fp.row_idx) };
        let mat = SparseColMatRef::new(sym, &self.values);
        let factor = symbolic.factorize_numeric_intranode_lblt(
            &mut self.l64,
            &mut subdiag,
            &mut fwd,
            &mut inv,
            mat,
            Side::Lower,
            par,
            MemStack::new(&mut mem),
            Default::default(),
        );
        let t1 = Instant::now();
        self.timings.factorisation += (t1 - t0).as_secs_f64();
        self.timings.factorisations += 1;
        let x = &mut self.cg.x;
        x.copy_from_slice(b);
        factor.solve_in_place_with_conj(
            Conj::No,
            MatMut::from_column_major_slice_mut(x, n, 1),
            par,
            MemStack::new(&mut mem),
        );
        let q = &mut self.cg.q;
        fp.sym_matvec(&self.values, x, q);
        let r2: f64 = q.iter().zip(b.iter()).map(|(qi, bi)| (bi - qi) * (bi - qi)).sum();
        self.timings.solve += t1.elapsed().as_secs_f64();
        if r2.is_finite() && r2.sqrt() <= tol.max(1e-8 * dot(b, b).sqrt()) {
            self.timings.lblt_fallbacks += 1;
            b.copy_from_slice(x);
            return Ok(true);
        }
        Ok(false)
    }

    /// Numeric Cholesky factorisation of the current values into `l32` or `l64`; false when
    /// the matrix is not numerically positive definite.
    fn factorise(&mut self, precision: Precision, sym: SymbolicSparseColMatRef<'_, usize>) -> bool {
        let symbolic = self.symbolic.as_ref().expect("symbolic analysis done");
        let stack = MemStack::new(self.numeric_mem.as_mut().expect("allocated with the symbolic analysis"));
        self.factor = None;
        let (par, parallel) = FactorSetup::current().next_llt();
        let t0 = Instant::now();
        let ok = match precision {
            Precision::F64 => {
                self.l64.resize(symbolic.len_val(), 0.0);
                let mat = SparseColMatRef::new(sym, &self.values);
                symbolic
                    .factorize_numeric_llt(
                        &mut self.l64,
                        mat,
                        Side::Lower,
                        Default::default(),
                        par,
                        stack,
                        Default::default(),
                    )
                    .is_ok()
            }
            Precision::F32 => {
                self.l32.resize(symbolic.len_val(), 0.0);
                self.values32.clear();
                self.values32.extend(self.values.iter().map(|&v| v as f32));
                if self.values32.iter().any(|v| !v.is_finite()) {
                    return false;
                }
                let mat = SparseColMatRef::new(sym, &self.values32);
                let ok = symbolic
                    .factorize_numeric_llt(
                        &mut self.l32,
                        mat,
                        Side::Lower,
                        Default::default(),
                        par,
                        stack,
                        Default::default(),
                    )
                    .is_ok();
                if ok && self.supernodal32.is_none() {
                    // Simplicial factor (small problems): solve with faer's f64 kernels.
                    self.l64.clear();
                    self.l64.extend(self.l32.iter().map(|&v| f64::from(v)));
                }
                ok
            }
        };
        if ok {
            self.factor = Some(precision);
            if self.flops > 0.0 {
                FACTOR_TUNER.record(parallel, t0.elapsed().as_secs_f64() / self.flops);
            }
        }
        ok
    }

    fn run_pcg(&mut self, fp: &FreePattern, b: &[f64], tol: f64, max_it: usize) -> Cg {
        let f32_solve = match (self.factor, self.supernodal32.as_ref()) {
            (Some(Precision::F32), Some(sn)) => Some(F32Solve {
                structure: sn,
                l32: &self.l32,
                x: &mut self.x32,
                tmp: &mut self.tmp32,
            }),
            _ => None,
        };
        let mut pre = Preconditioner {
            symbolic: self.symbolic.as_ref().expect("symbolic analysis done"),
            f32_solve,
            l64: &self.l64,
            mem: self.solve_mem.as_mut().expect("allocated with the symbolic analysis"),
        };
        pcg(fp, &self.values, b, tol, max_it, &mut pre, &mut self.cg)
    }

    /// Sparse LU of the full free sub-matrix (indefinite tangent), with a residual check.
    fn solve_lu(&mut self, fp: &FreePattern, k_full: &[f64], b: &mut [f64]) -> Result<()> {
        let n = fp.n();
        let t0 = Instant::now();
        self.timings.lu_fallbacks += 1;
        self.full_values.clear();
        self.full_values.extend(fp.full_src.iter().map(|&s| k_full[s]));
        // SAFETY: as for the lower triangle.
        let sym = unsafe { SymbolicSparseColMatRef::new_unchecked(n, n, &fp.full_col_ptr, None, &fp.full_row_idx) };
        let mat = SparseColMatRef::new(sym, &self.full_values);
        if self.lu_symbolic.is_none() {
            self.lu_symbolic =
                Some(SymbolicLu::try_new(sym).map_err(|e| Error::Singular(format!("symbolic LU failed: {e:?}")))?);
        }
        let lu = Lu::try_new_with_symbolic(self.lu_symbolic.clone().expect("set above"), mat).map_err(|_| {
            Error::Singular(
                "the tangent stiffness is singular: some part of the body can move without resistance \
                 (rigid-body motion not fully prevented, or a disconnected piece); add displacement constraints"
                    .into(),
            )
        })?;
        let t1 = Instant::now();
        self.timings.factorisation += (t1 - t0).as_secs_f64();
        let rhs = &mut self.cg.r;
        rhs.copy_from_slice(b);
        lu.solve_in_place_with_conj(Conj::No, MatMut::from_column_major_slice_mut(b, n, 1));
        // A numerically singular matrix factorises with tiny pivots and returns garbage:
        // check the residual of the linear solve.
        let q = &mut self.cg.q;
        fp.sym_matvec(&self.values, b, q);
        let (mut r2, mut b2) = (0.0, 0.0);
        for (qi, bi) in q.iter().zip(rhs.iter()) {
            r2 += (bi - qi) * (bi - qi);
            b2 += bi * bi;
        }
        self.timings.solve += t1.elapsed().as_secs_f64();
        if !(r2.is_finite()) || r2 > SINGULAR_TOL * SINGULAR_TOL * b2.max(f64::MIN_POSITIVE) {
            return Err(Error::Singular(format!(
                "the linear solve is inaccurate (relative residual {:.1e}): the tangent stiffness is (nearly) singular; \
                 check that the displacement constraints prevent rigid-body motion of every piece of the mesh",
                (r2 / b2.max(f64::MIN_POSITIVE)).sqrt()
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::assembly::global::{evaluate, Evaluation};
    use crate::assembly::pattern::Pattern;
    use crate::loads::{Load, TimeFunction};
    use crate::material::CompressibleNeoHookean;
    use crate::mesh::TetMesh;
    use crate::model::Model;
    use crate::params::{ElasticLimit, NewtonParams};
    use crate::solver::ordering::OrderingChoice;
    use crate::{Solver, State};

    /// The tuner measures the sequential path first, then probes the parallel one, uses the
    /// faster and re-probes the slower every PROBE_EVERY factorisations.
    #[test]
    fn factor_tuner_uses_the_faster_mode_and_reprobes() {
        let tuner = FactorTuner::new();
        assert!(!tuner.parallel(), "sequential first");
        tuner.record(false, 1e-9);
        assert!(tuner.parallel(), "then one parallel probe");
        tuner.record(true, 3e-9);
        let picks: Vec<bool> = (0..2 * FactorTuner::PROBE_EVERY).map(|_| tuner.parallel()).collect();
        assert_eq!(picks.iter().filter(|&&p| p).count(), 2, "{picks:?}");
        // The parallel path becomes faster (an idle machine): it is taken from then on.
        for _ in 0..10 {
            tuner.record(true, 2e-10);
        }
        let picks: Vec<bool> = (0..FactorTuner::PROBE_EVERY).map(|_| tuner.parallel()).collect();
        assert_eq!(picks.iter().filter(|&&p| !p).count(), 1, "{picks:?}");
        // Nonsense timings are ignored.
        tuner.record(false, f64::NAN);
        tuner.record(false, 0.0);
        assert!(f64::from_bits(tuner.cost[1].load(Ordering::Relaxed)) == 1e-9);
    }

    /// An organ-like solid: the cubes (6 tets each) of a grid of spacing `h` \[m\] whose centres
    /// lie in the union of a large and a smaller, flatter ellipsoid (two lobes, about
    /// 0.16 x 0.10 x 0.07 m), its nodes renumbered. Nodes at the large lobe's end (x < 0.02 m)
    /// are fixed.
    fn organ(h: f64) -> Model {
        let inside = |p: [f64; 3]| {
            let q = |c: [f64; 3], a: [f64; 3]| {
                ((p[0] - c[0]) / a[0]).powi(2) + ((p[1] - c[1]) / a[1]).powi(2) + ((p[2] - c[2]) / a[2]).powi(2)
            };
            q([0.06, 0.05, 0.035], [0.06, 0.05, 0.035]) < 1.0 || q([0.11, 0.055, 0.04], [0.05, 0.035, 0.02]) < 1.0
        };
        let n = [(0.165 / h) as usize, (0.105 / h) as usize, (0.075 / h) as usize];
        let grid = TetMesh::box_grid(n, [n[0] as f64 * h, n[1] as f64 * h, n[2] as f64 * h]).unwrap();
        let (pts, tets) = (grid.points(), grid.tets());
        let mut keep = vec![usize::MAX; pts.len()];
        let (mut points, mut kept) = (Vec::new(), Vec::new());
        // box_grid writes the 6 tets of each cube consecutively.
        for cube in tets.chunks_exact(6) {
            let c = cube[0].iter().chain(cube[5].iter()).fold([0.0; 3], |acc, &a| {
                [
                    acc[0] + pts[a][0] / 8.0,
                    acc[1] + pts[a][1] / 8.0,
                    acc[2] + pts[a][2] / 8.0,
                ]
            });
            if inside(c) {
                for t in cube {
                    kept.push(t.map(|a| {
                        if keep[a] == usize::MAX {
                            keep[a] = points.len();
                            points.push(pts[a]);
                        }
                        keep[a]
                    }));
                }
            }
        }
        let fixed: Vec<usize> = (0..points.len()).filter(|&a| points[a][0] < 0.02).collect();
        let mesh = TetMesh::new(points, kept).unwrap();
        sagging(mesh, fixed)
    }

    /// `mesh` of compressible neo-Hookean (E = 5 kPa, nu = 0.3), `fixed` held, under gravity
    /// (the liver_static problem's law and load).
    fn sagging(mesh: TetMesh, fixed: Vec<usize>) -> Model {
        let material = Arc::new(CompressibleNeoHookean::from_young_poisson(5000.0, 0.3).unwrap());
        Model::builder(mesh, material)
            .fix(fixed)
            .load(Load::BodyForce {
                density: [0.0, 0.0, -9810.0],
                time: TimeFunction::Constant,
            })
            .build()
            .unwrap()
    }

    /// A 10 x 6 x 5 block of 0.1 x 0.06 x 0.05 m, its x = 0 face fixed, under gravity.
    fn block() -> Model {
        let mesh = TetMesh::box_grid([10, 6, 5], [0.1, 0.06, 0.05]).unwrap();
        let fixed: Vec<usize> = (0..mesh.points().len())
            .filter(|&a| mesh.points()[a][0] < 1e-9)
            .collect();
        sagging(mesh, fixed)
    }

    /// |K x - b| / |b| with K the lower triangle `lower` on `fp`.
    fn relative_residual(fp: &FreePattern, lower: &[f64], x: &[f64], b: &[f64]) -> f64 {
        let mut kx = vec![0.0; fp.n()];
        fp.sym_matvec(lower, x, &mut kx);
        let r: f64 = kx.iter().zip(b).map(|(p, q)| (p - q) * (p - q)).sum();
        (r / dot(b, b)).sqrt()
    }

    /// Both orderings factorise the tangent of a deformed organ and block into factors that
    /// solve K x = b to REL_TOL (fresh factor and reused factor), agree with each other to the
    /// conditioning, and nested dissection (a permutation of the dofs, node blocks together)
    /// keeps its fill within that of AMD's order of magnitude.
    #[test]
    fn nested_dissection_and_amd_factors_solve_the_tangent() {
        for (name, model) in [("organ", organ(0.006)), ("block", block())] {
            let fp = &model.free;
            assert!(fp.n() > 1000, "{name}: {} dofs", fp.n());
            // A smooth deformation of a few per cent strain.
            let u: Vec<f64> = (0..model.n_dofs())
                .map(|d| {
                    let p = model.mesh.points()[d / 3];
                    if model.constrained[d] {
                        0.0
                    } else {
                        1e-3 * (20.0 * p[(d + 1) % 3] + (d % 3) as f64).sin() * p[0] / 0.1
                    }
                })
                .collect();
            let mut ev = Evaluation::default();
            evaluate(&model, &u, None, true, 0.0, &mut ev).unwrap();
            let lower: Vec<f64> = fp.src.iter().map(|&s| ev.k[s]).collect();
            let b1: Vec<f64> = (0..fp.n()).map(|i| (i as f64 * 0.91).cos()).collect();
            let b2: Vec<f64> = (0..fp.n()).map(|i| (i as f64 * 0.37).sin() + 0.5).collect();
            let mut solutions = Vec::new();
            let mut entries = Vec::new();
            for ordering in [OrderingChoice::Amd, OrderingChoice::NestedDissection] {
                let mut lin = LinearSolver {
                    ordering: Some(ordering),
                    ..Default::default()
                };
                for b in [&b1, &b2] {
                    let mut x = b.clone();
                    lin.solve(fp, &ev.k, &mut x).unwrap();
                    let res = relative_residual(fp, &lower, &x, b);
                    assert!(res <= REL_TOL, "{name}, {ordering:?}: residual {res:e}");
                    solutions.push(x);
                }
                let expected = match ordering {
                    OrderingChoice::Amd => "AMD",
                    _ => "nested dissection",
                };
                assert_eq!(lin.timings.ordering, expected);
                assert_eq!(
                    lin.timings.factorisations, 1,
                    "{name}: the second solve reuses the factor"
                );
                assert_eq!(lin.timings.lblt_fallbacks + lin.timings.lu_fallbacks, 0);
                entries.push(lin.timings.factor_entries);
            }
            for (x, y) in solutions[..2].iter().zip(&solutions[2..]) {
                let scale = y.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                let diff = x.iter().zip(y).fold(0.0f64, |m, (p, q)| m.max((p - q).abs()));
                assert!(
                    diff <= 1e-6 * scale,
                    "{name}: orderings differ by {diff:e} of {scale:e}"
                );
            }
            assert!(
                (entries[1] as f64) < 1.5 * entries[0] as f64,
                "{name}: nested dissection {} entries against AMD's {}",
                entries[1],
                entries[0]
            );
        }
    }

    /// The Newton iterates (hence the answers) of a large-deformation sag do not depend on the
    /// ordering beyond the linear tolerance: same iteration counts, displacements equal to 1e-9
    /// of the largest one.
    #[test]
    fn newton_answers_do_not_depend_on_the_ordering() {
        let model = organ(0.008);
        let mut answers = Vec::new();
        for ordering in [OrderingChoice::Amd, OrderingChoice::NestedDissection] {
            let mut solver = Solver::new(NewtonParams {
                rtol: 1e-10,
                ..NewtonParams::default()
            });
            solver.bind(&model);
            solver.lin.ordering = Some(ordering);
            let mut state = State::new(&model);
            let infos = solver
                .solve_static(&model, &mut state, 3, ElasticLimit::Instantaneous)
                .unwrap();
            let expected = match ordering {
                OrderingChoice::Amd => "AMD",
                _ => "nested dissection",
            };
            assert_eq!(solver.timings().ordering, expected, "the solver kept the ordering");
            answers.push((
                infos.iter().map(|i| i.iterations).collect::<Vec<_>>(),
                state.displacement().to_vec(),
            ));
        }
        let (its_amd, u_amd) = &answers[0];
        let (its_nd, u_nd) = &answers[1];
        assert_eq!(its_amd, its_nd);
        let scale = u_amd.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(scale > 1e-3, "the organ sags ({scale:e} m)");
        let diff = u_amd.iter().zip(u_nd).fold(0.0f64, |m, (p, q)| m.max((p - q).abs()));
        assert!(
            diff <= 1e-9 * scale,
            "displacements differ by {diff:e} m of {scale:e} m"
        );
    }

    /// Solves the 6 x 6 system of two coupled nodes for a given full (column-major) matrix.
    fn solve(k: &[[f64; 6]; 6], b: &[f64; 6]) -> (Vec<f64>, Timings) {
        let pattern = Pattern::from_adjacency(vec![vec![1], vec![0]]);
        let free = FreePattern::new(&pattern, &[false; 6]);
        let values: Vec<f64> = (0..6)
            .flat_map(|c| (pattern.col_ptr[c]..pattern.col_ptr[c + 1]).map(move |e| (e, c)))
            .map(|(e, c)| k[pattern.row_idx[e]][c])
            .collect();
        let mut solver = LinearSolver::default();
        let mut x = b.to_vec();
        solver.solve(&free, &values, &mut x).unwrap();
        (x, solver.timings)
    }

    fn residual(k: &[[f64; 6]; 6], x: &[f64], b: &[f64; 6]) -> f64 {
        (0..6)
            .map(|r| (b[r] - (0..6).map(|c| k[r][c] * x[c]).sum::<f64>()).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn definite_and_indefinite_symmetric_systems_are_solved_exactly() {
        let b = [1.0, -2.0, 0.5, 3.0, 0.0, -1.0];
        // Symmetric positive definite: Cholesky.
        let mut spd = [[0.0; 6]; 6];
        for i in 0..6 {
            spd[i][i] = 4.0 + i as f64;
            if i + 1 < 6 {
                spd[i][i + 1] = 1.0;
                spd[i + 1][i] = 1.0;
            }
        }
        let (x, t) = solve(&spd, &b);
        assert!(residual(&spd, &x, &b) < 1e-12);
        assert_eq!((t.lblt_fallbacks, t.lu_fallbacks), (0, 0));
        // Symmetric indefinite (a saddle, as a tangent beyond a limit point): Cholesky fails and
        // the symmetric indefinite factorisation (or LU) must still give the exact solution.
        let mut indef = spd;
        indef[2][2] = -3.0;
        indef[5][5] = -2.5;
        let (x, t) = solve(&indef, &b);
        assert!(
            residual(&indef, &x, &b) < 1e-12,
            "residual {}",
            residual(&indef, &x, &b)
        );
        assert_eq!(t.lblt_fallbacks + t.lu_fallbacks, 1);
    }
}
