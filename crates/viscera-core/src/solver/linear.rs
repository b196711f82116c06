//! Sparse symmetric direct solve of the free-dof tangent system with faer.
//!
//! The symbolic Cholesky factorisation (AMD fill-reducing ordering, supernodal or simplicial as
//! faer chooses from the flop count) is computed once per model and reused for every numeric
//! factorisation. A tangent that is not positive definite (beyond a limit point, or far from
//! equilibrium) falls back to a sparse LU factorisation, whose symbolic part is likewise reused.

use std::time::Instant;

use faer::linalg::solvers::SolveCore;
use faer::sparse::linalg::solvers::{Llt, Lu, SymbolicLlt, SymbolicLu};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::{Conj, MatMut, Side};

use crate::assembly::pattern::FreePattern;
use crate::error::{Error, Result};

/// Wall-clock time spent in each phase [s], accumulated.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Timings {
    /// Element loops and scatter into the global matrix.
    pub assembly: f64,
    /// Numeric factorisation (plus the one-off symbolic analysis).
    pub factorisation: f64,
    /// Triangular solves.
    pub solve: f64,
    /// Number of factorisations.
    pub factorisations: usize,
    /// How many of them fell back to LU (indefinite tangent).
    pub lu_fallbacks: usize,
}

/// Reusable direct solver for one free pattern.
#[derive(Debug, Default)]
pub(crate) struct LinearSolver {
    values: Vec<f64>,
    llt_symbolic: Option<SymbolicLlt<usize>>,
    lu_symbolic: Option<SymbolicLu<usize>>,
    rhs_copy: Vec<f64>,
    pub timings: Timings,
}

impl LinearSolver {
    /// Solves K_ff x = b in place (b holds the right-hand side on entry, x on return), gathering
    /// K_ff from the full tangent values `k_full`.
    pub fn solve(&mut self, fp: &FreePattern, k_full: &[f64], b: &mut [f64]) -> Result<()> {
        let n = fp.n();
        let t0 = Instant::now();
        self.values.clear();
        self.values.extend(fp.src.iter().map(|&s| k_full[s]));
        // SAFETY: the free pattern is built sorted, without duplicates, indices in range.
        let sym = unsafe { SymbolicSparseColMatRef::new_unchecked(n, n, &fp.col_ptr, None, &fp.row_idx) };
        let mat = SparseColMatRef::new(sym, &self.values);
        if self.llt_symbolic.is_none() {
            self.llt_symbolic = Some(
                SymbolicLlt::try_new(sym, Side::Lower)
                    .map_err(|e| Error::Singular(format!("symbolic factorisation failed: {e:?}")))?,
            );
        }
        self.rhs_copy.clear();
        self.rhs_copy.extend_from_slice(b);
        let llt = Llt::try_new_with_symbolic(self.llt_symbolic.clone().expect("set above"), mat, Side::Lower);
        self.timings.factorisations += 1;
        let factor: Box<dyn SolveCore<f64>> = match llt {
            Ok(f) => Box::new(f),
            Err(_) => {
                self.timings.lu_fallbacks += 1;
                if self.lu_symbolic.is_none() {
                    self.lu_symbolic = Some(
                        SymbolicLu::try_new(sym)
                            .map_err(|e| Error::Singular(format!("symbolic LU failed: {e:?}")))?,
                    );
                }
                let lu = Lu::try_new_with_symbolic(self.lu_symbolic.clone().expect("set above"), mat).map_err(|_| {
                    Error::Singular(
                        "the tangent stiffness is singular: some part of the body can move without resistance \
                         (rigid-body motion not fully prevented, or a disconnected piece); add displacement constraints"
                            .into(),
                    )
                })?;
                Box::new(lu)
            }
        };
        let t1 = Instant::now();
        self.timings.factorisation += (t1 - t0).as_secs_f64();
        factor.solve_in_place_with_conj(Conj::No, MatMut::from_column_major_slice_mut(b, n, 1));
        // A numerically singular matrix factorises with tiny pivots and returns garbage:
        // check the residual of the linear solve.
        let mut r2 = 0.0;
        let mut b2 = 0.0;
        let mut res = self.rhs_copy.clone();
        for col in 0..n {
            let xj = b[col];
            for k in fp.col_ptr[col]..fp.col_ptr[col + 1] {
                res[fp.row_idx[k]] -= self.values[k] * xj;
            }
        }
        for (r, b0) in res.iter().zip(&self.rhs_copy) {
            r2 += r * r;
            b2 += b0 * b0;
        }
        self.timings.solve += t1.elapsed().as_secs_f64();
        if !(r2.is_finite()) || r2 > 1e-12 * b2.max(f64::MIN_POSITIVE) {
            return Err(Error::Singular(format!(
                "the linear solve is inaccurate (relative residual {:.1e}): the tangent stiffness is (nearly) singular; \
                 check that the displacement constraints prevent rigid-body motion of every piece of the mesh",
                (r2 / b2.max(f64::MIN_POSITIVE)).sqrt()
            )));
        }
        Ok(())
    }
}
