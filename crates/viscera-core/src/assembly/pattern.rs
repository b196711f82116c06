//! The fixed sparsity pattern of the global matrix, built once per model.
//!
//! The matrix is stored in compressed sparse columns over all 3N dofs (dof 3a + i), with both
//! triangles. Its structure is nodal: column 3c + j holds rows 3b + i for every node b adjacent to c
//! (sorted), so the entry (3b+i, 3c+j) sits at
//!   9 ptr[c] + 3 j deg(c) + 3 pos(b in nbr(c)) + i,
//! and each element only needs the block position 9 ptr[c] + 3 pos per node pair.

/// Node adjacency (CSR over nodes) and the derived dof-level CSC structure.
#[derive(Debug, Clone)]
pub(crate) struct Pattern {
    /// ptr[c]..ptr[c+1] indexes nbr for node c.
    pub ptr: Vec<usize>,
    /// Sorted neighbour nodes of each node (including itself).
    pub nbr: Vec<usize>,
    /// CSC column pointers over dofs.
    pub col_ptr: Vec<usize>,
    /// CSC row indices over dofs.
    pub row_idx: Vec<usize>,
}

impl Pattern {
    /// Builds the pattern from per-node neighbour lists (any order, duplicates allowed).
    pub fn from_adjacency(mut adj: Vec<Vec<usize>>) -> Self {
        let n = adj.len();
        let mut ptr = Vec::with_capacity(n + 1);
        ptr.push(0);
        let mut nbr = Vec::new();
        for (c, list) in adj.iter_mut().enumerate() {
            list.push(c);
            list.sort_unstable();
            list.dedup();
            nbr.extend_from_slice(list);
            ptr.push(nbr.len());
        }
        let mut col_ptr = Vec::with_capacity(3 * n + 1);
        col_ptr.push(0);
        let mut row_idx = Vec::with_capacity(9 * nbr.len());
        for c in 0..n {
            for _j in 0..3 {
                for &b in &nbr[ptr[c]..ptr[c + 1]] {
                    row_idx.extend_from_slice(&[3 * b, 3 * b + 1, 3 * b + 2]);
                }
                col_ptr.push(row_idx.len());
            }
        }
        Self {
            ptr,
            nbr,
            col_ptr,
            row_idx,
        }
    }

    /// Number of stored entries.
    pub fn nnz(&self) -> usize {
        self.row_idx.len()
    }
    /// Number of dofs (rows = columns).
    pub fn n_dofs(&self) -> usize {
        self.col_ptr.len() - 1
    }
    /// Degree (number of neighbours, itself included) of node c.
    #[inline]
    pub fn deg(&self, c: usize) -> usize {
        self.ptr[c + 1] - self.ptr[c]
    }

    /// Block base of the node pair (row node b, column node c): index of entry (3b, 3c).
    /// Panics only on an internal inconsistency (b not adjacent to c).
    pub fn block_base(&self, b: usize, c: usize) -> usize {
        let list = &self.nbr[self.ptr[c]..self.ptr[c + 1]];
        let pos = list.binary_search(&b).expect("node pair outside the sparsity pattern");
        9 * self.ptr[c] + 3 * pos
    }

    /// y = A x for values `a` on this pattern.
    pub fn matvec(&self, a: &[f64], x: &[f64]) -> Vec<f64> {
        let mut y = vec![0.0; self.n_dofs()];
        for col in 0..self.n_dofs() {
            let xj = x[col];
            if xj != 0.0 {
                for k in self.col_ptr[col]..self.col_ptr[col + 1] {
                    y[self.row_idx[k]] += a[k] * xj;
                }
            }
        }
        y
    }

    /// Index of entry (3b+i, 3c+j) from the block base of (b, c).
    #[inline]
    pub fn entry(&self, base: usize, c: usize, i: usize, j: usize) -> usize {
        base + 3 * j * self.deg(c) + i
    }
}

/// The sub-matrix over free (unconstrained) dofs, gathered from the full matrix by fixed maps.
///
/// The tangent is symmetric, so the factorisation and the matrix-vector products only need its
/// lower triangle (`col_ptr`, `row_idx`, `src`; the diagonal is the first entry of each column).
/// The full sub-matrix structure (`full_*`) is kept for the rare LU fallback.
#[derive(Debug, Clone)]
pub(crate) struct FreePattern {
    /// Free dof index -> global dof.
    pub free: Vec<usize>,
    /// Global dof -> free index (usize::MAX when constrained).
    pub to_free: Vec<usize>,
    /// Lower triangle (rows >= column), CSC, rows sorted.
    pub col_ptr: Vec<usize>,
    pub row_idx: Vec<usize>,
    /// For each lower entry, its index in the full value array.
    pub src: Vec<usize>,
    /// Both triangles, CSC, rows sorted.
    pub full_col_ptr: Vec<usize>,
    pub full_row_idx: Vec<usize>,
    pub full_src: Vec<usize>,
}

impl FreePattern {
    /// Restricts `full` to the dofs where `constrained` is false.
    pub fn new(full: &Pattern, constrained: &[bool]) -> Self {
        let n = full.n_dofs();
        let mut to_free = vec![usize::MAX; n];
        let mut free = Vec::new();
        for d in 0..n {
            if !constrained[d] {
                to_free[d] = free.len();
                free.push(d);
            }
        }
        let mut full_col_ptr = Vec::with_capacity(free.len() + 1);
        full_col_ptr.push(0);
        let mut full_row_idx = Vec::new();
        let mut full_src = Vec::new();
        let mut col_ptr = Vec::with_capacity(free.len() + 1);
        col_ptr.push(0);
        let mut row_idx = Vec::new();
        let mut src = Vec::new();
        for (c, &d) in free.iter().enumerate() {
            for k in full.col_ptr[d]..full.col_ptr[d + 1] {
                let r = to_free[full.row_idx[k]];
                if r != usize::MAX {
                    full_row_idx.push(r);
                    full_src.push(k);
                    if r >= c {
                        row_idx.push(r);
                        src.push(k);
                    }
                }
            }
            full_col_ptr.push(full_row_idx.len());
            col_ptr.push(row_idx.len());
            debug_assert_eq!(row_idx.get(col_ptr[c]), Some(&c), "diagonal first in each lower column");
        }
        Self {
            free,
            to_free,
            col_ptr,
            row_idx,
            src,
            full_col_ptr,
            full_row_idx,
            full_src,
        }
    }

    /// Number of free dofs.
    pub fn n(&self) -> usize {
        self.free.len()
    }

    /// y = A x for the symmetric matrix whose lower triangle `lower` is stored on this pattern.
    pub fn sym_matvec(&self, lower: &[f64], x: &[f64], y: &mut [f64]) {
        let n = self.n();
        y[..n].iter_mut().for_each(|v| *v = 0.0);
        for j in 0..n {
            let (lo, hi) = (self.col_ptr[j], self.col_ptr[j + 1]);
            let xj = x[j];
            // Diagonal first (rows sorted, each free dof couples to itself).
            let mut acc = lower[lo] * xj;
            for k in lo + 1..hi {
                let i = self.row_idx[k];
                let a = lower[k];
                y[i] += a * xj;
                acc += a * x[i];
            }
            y[j] += acc;
        }
    }
}
