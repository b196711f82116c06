//! Fill-reducing orderings of the free-dof tangent for its sparse Cholesky factorisation.
//!
//! Two candidates, both on the *node* graph (nodes coupled through a common element; a node's
//! free dofs are kept together, so the factor's supernodes align with the 3 x 3 node blocks):
//!
//! - **AMD** (approximate minimum degree, Amestoy, Davis & Duff 1996; faer's implementation).
//! - **Nested dissection** (George 1973): a vertex separator S splits the graph into two parts
//!   A and B with no edge between them; A and B are ordered first (recursively), S last, so the
//!   eliminations of A never fill B and the factor's fill is confined to the separators' dense
//!   blocks. For a 3D mesh of n nodes the factor then has O(n^{4/3}) entries and costs O(n^2)
//!   flops, the optimal orders (Lipton, Rose & Tarjan 1979). Separators come from breadth-first
//!   level structures rooted at a pseudo-peripheral node (Gibbs, Poole & Stockmeyer 1976), as in
//!   George & Liu's "automatic nested dissection" (1978): the level of smallest ratio cut
//!   splits the part, and its nodes with no neighbour beyond it are moved back to the near side
//!   (they separate nothing). On an elongated organ mesh the levels are slices across
//!   the part's longest extent, i.e. a graph analogue of recursive coordinate bisection that
//!   needs no coordinates. Parts below [`LEAF_NODES`] nodes are ordered by AMD.
//!
//! Which one is used is decided per pattern by the predicted factorisation cost: both symbolic
//! analyses are computed (a few milliseconds each) and the one with fewer flops
//! (sum over the factor's columns of their squared entry counts) wins; see
//! [`crate::solver::linear`] and `docs/performance.md` for the measurements behind the rule.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::sparse::SymbolicSparseColMatRef;

use crate::assembly::pattern::FreePattern;
use crate::error::{Error, Result};

/// Parts of at most this many nodes are not dissected further but ordered by AMD. Measured on the
/// 4100-node liver of `benchmarks/liver_static.py`: 16 to 64 give the same flops within 0.5%.
pub(crate) const LEAF_NODES: usize = 48;

/// Which fill-reducing ordering the Cholesky factorisation uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum OrderingChoice {
    /// Whichever of AMD and nested dissection predicts fewer flops (the default).
    Auto,
    /// Approximate minimum degree on the node graph.
    Amd,
    /// Nested dissection on the node graph.
    NestedDissection,
}

impl OrderingChoice {
    /// The process-wide choice from `VISCERA_ORDERING` (`amd`, `nd`, `auto`; default `auto`).
    pub(crate) fn from_env() -> Self {
        static CHOICE: std::sync::OnceLock<OrderingChoice> = std::sync::OnceLock::new();
        *CHOICE.get_or_init(
            || match std::env::var("VISCERA_ORDERING").ok().as_deref().map(str::trim) {
                Some("amd") => OrderingChoice::Amd,
                Some("nd") => OrderingChoice::NestedDissection,
                _ => OrderingChoice::Auto,
            },
        )
    }
}

/// The node graph of a free pattern: its nodes with at least one free dof (`members[c]` = their
/// free dofs, ascending) and their adjacency in CSR form (`ptr`, `adj`; no self loops).
#[derive(Debug)]
pub(crate) struct NodeGraph {
    pub(crate) members: Vec<Vec<usize>>,
    pub(crate) ptr: Vec<usize>,
    pub(crate) adj: Vec<usize>,
}

impl NodeGraph {
    /// Builds the node graph of `fp` (a free dof d belongs to node d / 3 of the mesh).
    pub(crate) fn new(fp: &FreePattern) -> Self {
        Self::of_pattern(fp.n(), |i| fp.free[i] / 3, &fp.col_ptr, &fp.row_idx)
    }

    /// Builds the node graph of `n` unknowns, unknown x belonging to mesh node `node_of(x)`,
    /// whose couplings are the compressed-column pattern (`col_ptr`, `row_idx`; one triangle or
    /// both): the nodes with an unknown are numbered in order of appearance.
    pub(crate) fn of_pattern(n: usize, node_of: impl Fn(usize) -> usize, col_ptr: &[usize], row_idx: &[usize]) -> Self {
        let n_mesh_nodes = (0..n).map(|x| node_of(x) + 1).max().unwrap_or(0);
        let mut active = vec![usize::MAX; n_mesh_nodes];
        let mut members: Vec<Vec<usize>> = Vec::new();
        let mut local = vec![0usize; n];
        for x in 0..n {
            let a = node_of(x);
            if active[a] == usize::MAX {
                active[a] = members.len();
                members.push(Vec::new());
            }
            members[active[a]].push(x);
            local[x] = active[a];
        }
        let m = members.len();
        let mut lists: Vec<Vec<usize>> = vec![Vec::new(); m];
        for j in 0..n {
            let cj = local[j];
            for &i in &row_idx[col_ptr[j]..col_ptr[j + 1]] {
                let ci = local[i];
                if ci != cj {
                    lists[cj].push(ci);
                    lists[ci].push(cj);
                }
            }
        }
        let mut ptr = Vec::with_capacity(m + 1);
        ptr.push(0);
        let mut adj = Vec::new();
        for list in &mut lists {
            list.sort_unstable();
            list.dedup();
            adj.extend_from_slice(list);
            ptr.push(adj.len());
        }
        Self { members, ptr, adj }
    }

    /// Number of nodes.
    pub(crate) fn len(&self) -> usize {
        self.members.len()
    }

    fn neighbours(&self, v: usize) -> &[usize] {
        &self.adj[self.ptr[v]..self.ptr[v + 1]]
    }

    /// The dof permutation (fwd[k] = the free dof eliminated k-th, inv its inverse) of a node
    /// order: each node's dofs consecutively.
    pub(crate) fn dof_permutation(&self, node_order: &[usize]) -> (Vec<usize>, Vec<usize>) {
        let fwd: Vec<usize> = node_order
            .iter()
            .flat_map(|&c| self.members[c].iter().copied())
            .collect();
        let mut inv = vec![0usize; fwd.len()];
        for (k, &x) in fwd.iter().enumerate() {
            inv[x] = k;
        }
        (fwd, inv)
    }

    /// AMD order of the nodes `nodes` (global ids) on the graph they induce.
    fn amd_order(&self, nodes: &[usize], local: &mut [usize]) -> Result<Vec<usize>> {
        let m = nodes.len();
        if m <= 2 {
            return Ok(nodes.to_vec());
        }
        for (k, &v) in nodes.iter().enumerate() {
            local[v] = k;
        }
        let mut col_ptr = Vec::with_capacity(m + 1);
        col_ptr.push(0);
        let mut row_idx = Vec::new();
        for &v in nodes {
            let start = row_idx.len();
            row_idx.extend(self.neighbours(v).iter().filter_map(|&w| {
                let l = local[w];
                (l != usize::MAX).then_some(l)
            }));
            row_idx[start..].sort_unstable();
            col_ptr.push(row_idx.len());
        }
        for &v in nodes {
            local[v] = usize::MAX;
        }
        // SAFETY: sorted, without duplicates (the adjacency is), indices below m.
        let graph = unsafe { SymbolicSparseColMatRef::new_unchecked(m, m, &col_ptr, None, &row_idx) };
        let (mut fwd, mut inv) = (vec![0usize; m], vec![0usize; m]);
        let mut mem = MemBuffer::try_new(faer::sparse::linalg::amd::order_scratch::<usize>(m, row_idx.len()))
            .map_err(|_| Error::Singular("out of memory for the fill-reducing ordering".into()))?;
        faer::sparse::linalg::amd::order(&mut fwd, &mut inv, graph, Default::default(), MemStack::new(&mut mem))
            .map_err(|e| Error::Singular(format!("fill-reducing ordering failed: {e:?}")))?;
        Ok(fwd.iter().map(|&k| nodes[k]).collect())
    }

    /// Nested-dissection order of all nodes (see the module documentation).
    pub(crate) fn nested_dissection(&self) -> Result<Vec<usize>> {
        let m = self.len();
        let mut work = Dissection {
            part: vec![0u32; m],
            level: vec![usize::MAX; m],
            local: vec![usize::MAX; m],
            next_part: 1,
            order: Vec::with_capacity(m),
        };
        let all: Vec<usize> = (0..m).collect();
        self.dissect(all, 0, &mut work)?;
        debug_assert_eq!(work.order.len(), m);
        Ok(work.order)
    }

    /// Orders `nodes` (all tagged `tag` in `w.part`) into `w.order`.
    fn dissect(&self, nodes: Vec<usize>, tag: u32, w: &mut Dissection) -> Result<()> {
        if nodes.len() <= LEAF_NODES {
            let ordered = self.amd_order(&nodes, &mut w.local)?;
            w.order.extend(ordered);
            return Ok(());
        }
        let (a, b, sep) = self.split(&nodes, tag, w);
        if a.is_empty() && b.is_empty() {
            // No useful separator (a clique-like part): AMD.
            let ordered = self.amd_order(&nodes, &mut w.local)?;
            w.order.extend(ordered);
            return Ok(());
        }
        // Separator nodes leave the part; the halves get their own tags.
        for &v in &sep {
            w.part[v] = u32::MAX;
        }
        let (ta, tb) = (w.next_part, w.next_part + 1);
        w.next_part += 2;
        for &v in &a {
            w.part[v] = ta;
        }
        for &v in &b {
            w.part[v] = tb;
        }
        self.dissect(a, ta, w)?;
        self.dissect(b, tb, w)?;
        w.order.extend(sep);
        Ok(())
    }

    /// Breadth-first levels of the part `tag` from `root`: (levels as node lists, nodes reached).
    fn levels(&self, root: usize, tag: u32, w: &mut Dissection) -> Vec<Vec<usize>> {
        let mut levels = vec![vec![root]];
        w.level[root] = 0;
        loop {
            let d = levels.len();
            let mut next = Vec::new();
            for &v in &levels[d - 1] {
                for &u in self.neighbours(v) {
                    if w.part[u] == tag && w.level[u] == usize::MAX {
                        w.level[u] = d;
                        next.push(u);
                    }
                }
            }
            if next.is_empty() {
                break;
            }
            levels.push(next);
        }
        levels
    }

    fn clear_levels(levels: &[Vec<usize>], w: &mut Dissection) {
        for &v in levels.iter().flatten() {
            w.level[v] = usize::MAX;
        }
    }

    /// Splits the part `nodes` (tag `tag`) into (A, B, separator). A disconnected part splits
    /// into its first component and the rest, with an empty separator.
    fn split(&self, nodes: &[usize], tag: u32, w: &mut Dissection) -> (Vec<usize>, Vec<usize>, Vec<usize>) {
        // Pseudo-peripheral root: repeat BFS from a smallest-degree node of the last level while
        // the eccentricity grows.
        let degree = |v: usize, w: &Dissection| self.neighbours(v).iter().filter(|&&u| w.part[u] == tag).count();
        let mut root = *nodes.iter().min_by_key(|&&v| degree(v, w)).expect("part not empty");
        let mut levels = self.levels(root, tag, w);
        for _ in 0..8 {
            let last = levels.last().expect("at least the root");
            let cand = *last.iter().min_by_key(|&&v| degree(v, w)).expect("level not empty");
            Self::clear_levels(&levels, w);
            let trial = self.levels(cand, tag, w);
            if trial.len() > levels.len() {
                root = cand;
                levels = trial;
            } else {
                Self::clear_levels(&trial, w);
                levels = self.levels(root, tag, w);
                break;
            }
        }
        let reached: usize = levels.iter().map(Vec::len).sum();
        if reached < nodes.len() {
            // Disconnected: the component of the root, then the rest.
            let a: Vec<usize> = levels.iter().flatten().copied().collect();
            Self::clear_levels(&levels, w);
            for &v in &a {
                w.local[v] = 0;
            }
            let b: Vec<usize> = nodes.iter().copied().filter(|&v| w.local[v] == usize::MAX).collect();
            for &v in &a {
                w.local[v] = usize::MAX;
            }
            return (a, b, Vec::new());
        }
        if levels.len() < 3 {
            Self::clear_levels(&levels, w);
            return (Vec::new(), Vec::new(), Vec::new());
        }
        // The separating level: the one of smallest ratio cut |L_k| / (|A| |B|) (Wei & Cheng
        // 1989; a small separator between well-balanced halves) among those leaving 10-90% of
        // the nodes before it. Measured on the liver of `liver_static`: 2.55e9 flops against
        // 2.76e9 for the smallest level within 30-70% and 2.85e9 within 40-60%.
        let n = nodes.len() as f64;
        let mut before = 0usize;
        let mut best: Option<(f64, usize)> = None; // (cost, level index)
        let mut median = 1;
        let lo = 0.1;
        for (k, lev) in levels.iter().enumerate() {
            if k > 0 && k + 1 < levels.len() {
                let f = before as f64 / n;
                let after = n - before as f64 - lev.len() as f64;
                let cost = lev.len() as f64 / (before as f64 * after);
                if (lo..=1.0 - lo).contains(&f) && best.is_none_or(|(c, _)| cost < c) {
                    best = Some((cost, k));
                }
                if (before as f64) < 0.5 * n {
                    median = k;
                }
            }
            before += lev.len();
        }
        let k = best.map_or(median, |(_, k)| k);
        let mut a: Vec<usize> = levels[..k].iter().flatten().copied().collect();
        let b: Vec<usize> = levels[k + 1..].iter().flatten().copied().collect();
        let mut sep = Vec::with_capacity(levels[k].len());
        for &v in &levels[k] {
            // A level-k node with no neighbour in level k + 1 separates nothing: move it to A.
            // (Taking instead the level-(k+1) nodes touching level k when they are fewer gave
            // 3-4% more flops on the liver.)
            let touches_b = self
                .neighbours(v)
                .iter()
                .any(|&u| w.part[u] == tag && w.level[u] == k + 1);
            if touches_b {
                sep.push(v);
            } else {
                a.push(v);
            }
        }
        Self::clear_levels(&levels, w);
        (a, b, sep)
    }
}

/// Workspace of the nested dissection.
struct Dissection {
    /// Part tag of each node (u32::MAX once it is in a separator).
    part: Vec<u32>,
    /// BFS level of each node (usize::MAX: not visited).
    level: Vec<usize>,
    /// Scratch index map (usize::MAX everywhere between uses).
    local: Vec<usize>,
    next_part: u32,
    /// Nodes in elimination order.
    order: Vec<usize>,
}

/// Predicted cost of a numeric factorisation with this symbolic analysis: the sum over the
/// factor's columns of the squared number of entries (diagonal included), i.e. the multiplies
/// and adds of a column Cholesky (each column j updates n_j (n_j - 1) / 2 entries).
pub(crate) fn factor_flops(symbolic: &faer::sparse::linalg::cholesky::SymbolicCholesky<usize>) -> f64 {
    use faer::sparse::linalg::cholesky::SymbolicCholeskyRaw;
    match symbolic.raw() {
        SymbolicCholeskyRaw::Supernodal(sn) => {
            let mut flops = 0.0;
            for s in 0..sn.n_supernodes() {
                let node = sn.supernode(s);
                let c = (sn.supernode_end()[s] - sn.supernode_begin()[s]) as f64;
                let m = node.pattern().len() as f64;
                // Columns of the supernode have c + m, c + m - 1, ..., m + 1 entries.
                for j in 0..c as usize {
                    let nj = c - j as f64 + m;
                    flops += nj * nj;
                }
            }
            flops
        }
        SymbolicCholeskyRaw::Simplicial(s) => {
            let cp = s.col_ptr();
            (0..s.nrows())
                .map(|j| {
                    let nj = (cp[j + 1] - cp[j]) as f64;
                    nj * nj
                })
                .sum()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::assembly::pattern::Pattern;

    /// The node graph of an nx x ny x nz grid of nodes (26-neighbour stencil, like a tet mesh's
    /// node coupling), all dofs free.
    fn grid(nx: usize, ny: usize, nz: usize) -> FreePattern {
        let id = |i: usize, j: usize, k: usize| (k * ny + j) * nx + i;
        let mut adj = vec![Vec::new(); nx * ny * nz];
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    for (di, dj, dk) in itertools_product() {
                        let (a, b, c) = (i as i64 + di, j as i64 + dj, k as i64 + dk);
                        if (0..nx as i64).contains(&a) && (0..ny as i64).contains(&b) && (0..nz as i64).contains(&c) {
                            adj[id(i, j, k)].push(id(a as usize, b as usize, c as usize));
                        }
                    }
                }
            }
        }
        let pattern = Pattern::from_adjacency(adj);
        let n = pattern.n_dofs();
        FreePattern::new(&pattern, &vec![false; n])
    }

    fn itertools_product() -> Vec<(i64, i64, i64)> {
        let mut v = Vec::new();
        for a in -1..=1 {
            for b in -1..=1 {
                for c in -1..=1 {
                    if (a, b, c) != (0, 0, 0) {
                        v.push((a, b, c));
                    }
                }
            }
        }
        v
    }

    fn is_permutation(order: &[usize], m: usize) -> bool {
        let mut seen = vec![false; m];
        order.len() == m && order.iter().all(|&v| v < m && !std::mem::replace(&mut seen[v], true))
    }

    #[test]
    fn nested_dissection_is_a_permutation_with_valid_separators() {
        let fp = grid(14, 9, 7);
        let g = NodeGraph::new(&fp);
        let order = g.nested_dissection().unwrap();
        assert!(is_permutation(&order, g.len()));
        let (fwd, inv) = g.dof_permutation(&order);
        assert!(is_permutation(&fwd, fp.n()));
        assert!(fwd.iter().enumerate().all(|(k, &x)| inv[x] == k));
        // Each node's three dofs stay consecutive.
        for c in fwd.chunks(3) {
            assert_eq!(c[0] / 3, c[2] / 3);
        }
    }
}
