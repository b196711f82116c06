//! The hyper-reduced nonlinear viscoelastic operator: Galerkin projection of the full model's
//! internal force and tangent onto a basis V (3n x r), integrated by energy-conserving sampling and
//! weighting (ECSW; Farhat, Avery, Chapman, Cortial 2014, IJNME 102) over a few elements and, for
//! the average-nodal-pressure tetrahedron, a few nodes.
//!
//! | symbol    | size      | meaning                                                          |
//! |-----------|-----------|------------------------------------------------------------------|
//! | V         | 3n x r    | basis (rows of the nodes the sampled entities touch are kept)    |
//! | V_e       | 12 x r    | rows of V of element e's four nodes                              |
//! | E, w_e    | m         | sampled elements and their ECSW weights (w_e > 0)                |
//! | A, w_a    | p         | sampled nodes (T4ANP volumetric part) and their weights          |
//! | h_k,e     | m x K     | QLV internal variables at the sampled elements [Pa]             |
//! | S_e^n     | m         | elastic element-part stress at the last commit [Pa]              |
//!
//! With u = V xi and the element / node terms of [`super::kernel`]:
//!
//! ```text
//! f_r(xi) = sum_{e in E} w_e V_e^T f_e(V xi) + sum_{a in A} w_a U'(J_a) V^T g_a
//! K_r(xi) = sum_{e in E} w_e V_e^T K_e V_e
//!         + sum_{a in A} w_a [ U''(J_a)/V_a (V^T g_a)(V^T g_a)^T + U'(J_a) sum_{e in P(a)} (1/4) V_e^T H_e V_e ]
//! ```
//!
//! (H_e = d^2 v_e / dx^2.) Both sums are exact derivatives of the weighted energy
//! sum_E w_e Pi_e + sum_A w_a V_a U(J_a), so K_r is symmetric and the reduced dynamics conserve
//! energy (the point of ECSW); with every entity sampled at weight 1, f_r = V^T f_int exactly.
//! A sampled node needs the current volumes of its patch elements only (not their stresses).
//!
//! Viscoelasticity (Fung's QLV, [`crate::viscous::prony`]) acts on the element part: each sampled
//! element carries its own h_k and S_e^n, advanced at every commit by the same exact exponential
//! recurrence as the full model,
//!
//! ```text
//! S = gamma S_e(C) + S_hist,   S_hist = sum_k (a_k h_k^n - b_k S_e^n),   gamma = g_inf + sum_k b_k
//! h_k^{n+1} = a_k h_k^n + b_k (S_e^{n+1} - S_e^n)
//! ```
//!
//! so creep under a held force and relaxation at a held depth come out of the reduced equations.

use std::sync::Arc;

use crate::element::tet4::{Mat12, Tet4Geometry};
use crate::element::volume::{volume_and_gradient, volume_hessian};
use crate::element::ElementKind;
use crate::error::{Error, Result};
use crate::material::{Hyperelastic, Mat3};
use crate::model::Model;
use crate::viscous::Prony;

use super::kernel::{element_force, element_stress, element_terms};
use super::operator::TangentCache;

/// The hyper-reduction chosen offline: sampled entities and their weights (input of
/// [`HyperOperator::new`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HyperReduction {
    /// Sampled element indices (distinct, < number of elements).
    pub elements: Vec<usize>,
    /// Their ECSW weights (> 0, finite), one per element.
    pub element_weights: Vec<f64>,
    /// Sampled node indices for the nodal volumetric part of T4ANP (distinct); must be empty for
    /// T4, whose volumetric part is in the element terms.
    pub nodes: Vec<usize>,
    /// Their ECSW weights (> 0, finite), one per node.
    pub node_weights: Vec<f64>,
}

/// The hyper-reduced operator (immutable). Memory O((m + p) r + p r^3): only the basis rows of the
/// nodes the sampled entities touch are kept, and the sampled nodes' precomputed patch Hessians.
#[derive(Debug, Clone)]
pub struct HyperOperator {
    r: usize,
    material: Arc<dyn Hyperelastic>,
    prony: Option<Prony>,
    kind: ElementKind,
    /// Reference positions of the local nodes (3 per node) [m].
    x_ref: Vec<f64>,
    /// Basis rows of the local nodes (3 x r per node, row-major).
    rows: Vec<f64>,
    /// The same rows column-major (r columns of 3 x local nodes): the positions x = X + V xi as r
    /// column updates, which vectorise, in the order of the row dot products (same bits).
    cols: Vec<f64>,
    /// Sampled elements: local node ids, reference geometry, weight, global index.
    elem_nodes: Vec<[usize; 4]>,
    elem_geo: Vec<Tet4Geometry>,
    elem_w: Vec<f64>,
    elem_global: Vec<usize>,
    /// Elements whose volumes the sampled nodes need (T4ANP): local node ids.
    vol_nodes: Vec<[usize; 4]>,
    vol_global: Vec<usize>,
    /// Sampled nodes: weight, reference nodal volume V_a, patch (CSR into `vol_nodes`).
    node_w: Vec<f64>,
    node_vol0: Vec<f64>,
    node_ptr: Vec<usize>,
    node_patch: Vec<usize>,
    node_global: Vec<usize>,
    /// Sampled nodes' projected patch volume Hessians, precomputed: H_e is linear in x = X + V xi,
    /// so M_a(xi) = sum_{e in P(a)} V_e^T H_e V_e = M_a,0 + sum_q xi_q M_a,q+1 with
    /// M_a,0 = sum V_e^T H_e(X) V_e and M_a,q+1 = sum V_e^T H_e(V_:q) V_e. The latter are the
    /// third derivatives of the cubic s_a(xi), T_a[q][p][t] = (M_a,q+1)_pt = d^3 s_a / dxi_q dxi_p
    /// dxi_t, a fully symmetric tensor: stored once per index set q <= p <= t (r (r + 1) (r + 2) / 6
    /// numbers instead of r times r (r + 1) / 2, 2.6x fewer at r = 24). Per node: M_a,0 packed
    /// (upper triangle, r (r + 1) / 2), then T_a: packed once (see [`sym3_contract`]) when
    /// `node_symmetric`, else as the r packed matrices M_a,q+1; node-major.
    node_hess: Vec<f64>,
    /// The layout of `node_hess`: the symmetric T_a stored once (the models whose force takes the
    /// node part from the patch elements, so the expansion serves the rare fresh tangents only and
    /// its memory is what counts), or every M_a,q+1 (the models whose force-only evaluation
    /// streams them: the r row updates of length r (r + 1) / 2 are faster there than the
    /// contraction's short runs, 2.2x on the level 0 liver's step at r = 12).
    node_symmetric: bool,
    /// Sampled nodes' patch volume sums at the reference, s_a,0 = sum_{e in P(a)} v_e(X) (p), and
    /// projected gradients g_a,0 = sum_{e in P(a)} V_e^T dv_e/dx(X) (p x r): with `node_hess`
    /// the exact cubic expansion of the patch volume in xi (see [`Self::node_polynomial`]).
    node_s0: Vec<f64>,
    node_g0: Vec<f64>,
    /// True: the force-only evaluation takes the node part from that expansion (O(p r^3), no
    /// patch element visited); false: from the patch elements' volumes at the current positions
    /// (O(patch elements)). Chosen by operation count at construction (see [`node_cost`]).
    node_polynomial: bool,
    /// Local nodes 0..n_elem_local are those of the sampled elements (numbered first): the only
    /// positions the element part and the commit need.
    n_elem_local: usize,
}

/// The mutable part of the hyper-reduced operator: QLV variables at the sampled elements, the
/// viscous step data, and scratch (sized once; evaluating allocates nothing).
#[derive(Debug, Clone, PartialEq)]
pub struct HyperState {
    /// S_e^n per sampled element (m) [Pa]; written by the commit.
    s_elastic: Vec<Mat3>,
    /// h_k per sampled element (m x K, element-major) [Pa]; written by the commit.
    h: Vec<Mat3>,
    /// S_hist per sampled element (m) [Pa]; written by `begin_step` (zero: elastic response).
    s_hist: Vec<Mat3>,
    /// gamma of the step (1 for the instantaneous elastic response before any step).
    gamma: f64,
    /// (a_k, b_k) of the step (K).
    coeffs: Vec<(f64, f64)>,
    /// Scratch: local node positions (3 per node).
    x: Vec<f64>,
    /// Scratch: V_e (12 x r) and K_e V_e (12 x r).
    ve: Vec<f64>,
    kv: Vec<f64>,
    /// Scratch (T4ANP): patch element volumes v_e and the packed pressure tangent (r (r + 1) / 2).
    vol: Vec<f64>,
    kp: Vec<f64>,
    /// Scratch: G_a(xi), then V^T g_a (r).
    ga: Vec<f64>,
    /// The last tangent, reused by the runtime's Newton stage (modified Newton).
    tangent: TangentCache,
    /// Scratch of the force-only evaluation: nodal forces at the local nodes (3 per node), the
    /// pressure coefficient per patch element, and the patch elements' volume gradients.
    fx: Vec<f64>,
    cvol: Vec<f64>,
    vgrad: Vec<[f64; 12]>,
    /// Scratch of the node expansion: M_a(xi) - M_a,0 (packed, r (r + 1) / 2) and two r-vectors.
    mx: Vec<f64>,
    y0: Vec<f64>,
    y1: Vec<f64>,
}

impl HyperState {
    /// The kept tangent of the Newton stage (see [`TangentCache`]).
    pub fn tangent_cache(&self) -> &TangentCache {
        &self.tangent
    }
    /// The kept tangent, mutable (e.g. [`TangentCache::set_reuse`]).
    pub fn tangent_cache_mut(&mut self) -> &mut TangentCache {
        &mut self.tangent
    }
}

fn invalid(msg: String) -> Error {
    Error::ReducedModel(msg)
}

impl HyperOperator {
    /// Keeps from `model` the material, Prony series, element kind and the reference geometry of
    /// the sampled entities, and from `basis` (3n x r row-major) the rows of their nodes.
    ///
    /// Errors ([`Error::ReducedModel`]): wrong basis length, an entity index out of range or
    /// repeated, weights that are not positive and finite or of the wrong count, sampled nodes for
    /// a T4 model, or nothing sampled at all.
    pub fn new(model: &Model, basis: &[f64], r: usize, hyper: &HyperReduction) -> Result<Self> {
        let n = model.mesh.n_nodes();
        let ne = model.mesh.n_tets();
        if r == 0 || basis.len() != 3 * n * r {
            return Err(invalid(format!(
                "basis has {} entries, expected 3n x r = {} x {r} (r >= 1) for the model's {n} nodes",
                basis.len(),
                3 * n
            )));
        }
        if let Some(i) = basis.iter().position(|v| !v.is_finite()) {
            return Err(invalid(format!("basis entry ({}, {}) is not finite", i / r, i % r)));
        }
        check_entities("element", &hyper.elements, &hyper.element_weights, ne)?;
        check_entities("node", &hyper.nodes, &hyper.node_weights, n)?;
        if model.element == ElementKind::Tet4 && !hyper.nodes.is_empty() {
            return Err(invalid(
                "sampled nodes were given for a T4 model, whose volumetric energy is per element: pass no \
                 nodes (or build the model with the T4ANP element)"
                    .into(),
            ));
        }
        if hyper.elements.is_empty() && hyper.nodes.is_empty() {
            return Err(invalid(
                "the hyper-reduction samples no element and no node: run the ECSW selection first".into(),
            ));
        }
        let mut local = vec![usize::MAX; n];
        let mut x_ref = Vec::new();
        let mut rows = Vec::new();
        let mut map = |a: usize, x_ref: &mut Vec<f64>, rows: &mut Vec<f64>| -> usize {
            if local[a] == usize::MAX {
                local[a] = x_ref.len() / 3;
                x_ref.extend_from_slice(&model.mesh.points()[a]);
                rows.extend_from_slice(&basis[3 * a * r..3 * (a + 1) * r]);
            }
            local[a]
        };
        let tets = model.mesh.tets();
        let elem_nodes: Vec<[usize; 4]> = hyper
            .elements
            .iter()
            .map(|&e| tets[e].map(|a| map(a, &mut x_ref, &mut rows)))
            .collect();
        let elem_geo = hyper.elements.iter().map(|&e| model.geometry[e]).collect();
        let mut vol_nodes = Vec::new();
        let mut vol_global = Vec::new();
        let mut node_vol0 = Vec::new();
        let mut node_ptr = vec![0usize];
        let mut node_patch = Vec::new();
        if let Some(anp) = &model.anp {
            let mut vol_local = std::collections::HashMap::new();
            for &a in &hyper.nodes {
                for &e in &anp.elems[anp.elem_ptr[a]..anp.elem_ptr[a + 1]] {
                    let j = *vol_local.entry(e).or_insert_with(|| {
                        vol_nodes.push(tets[e].map(|b| map(b, &mut x_ref, &mut rows)));
                        vol_global.push(e);
                        vol_nodes.len() - 1
                    });
                    node_patch.push(j);
                }
                node_ptr.push(node_patch.len());
                node_vol0.push(anp.vol0[a]);
            }
        }
        let n_elem_local = elem_nodes.iter().flatten().map(|&a| a + 1).max().unwrap_or(0);
        let node_hess = node_hessians(&x_ref, &rows, r, &vol_nodes, &node_ptr, &node_patch);
        let (node_s0, node_g0) = node_reference_terms(&x_ref, &rows, r, &vol_nodes, &node_ptr, &node_patch);
        let n_local = x_ref.len() / 3;
        let node_polynomial = node_cost(r, node_vol0.len(), vol_nodes.len(), n_local - n_elem_local);
        let node_symmetric = !node_polynomial;
        let node_hess = if node_symmetric {
            pack_node_hessians(&node_hess, r)
        } else {
            node_hess
        };
        let cols = (0..r)
            .flat_map(|q| rows.chunks_exact(r).map(move |row| row[q]))
            .collect();
        Ok(Self {
            r,
            material: model.material.clone(),
            prony: model.prony.clone(),
            kind: model.element,
            x_ref,
            rows,
            cols,
            elem_nodes,
            elem_geo,
            elem_w: hyper.element_weights.clone(),
            elem_global: hyper.elements.clone(),
            vol_nodes,
            vol_global,
            node_w: hyper.node_weights.clone(),
            node_vol0,
            node_ptr,
            node_patch,
            node_global: hyper.nodes.clone(),
            node_hess,
            node_symmetric,
            node_s0,
            node_g0,
            node_polynomial,
            n_elem_local,
        })
    }

    /// Forces the force-only evaluation's node part through the cubic expansion (`true`) or the
    /// patch elements (`false`), whatever the operation count says: both are exact to round-off
    /// (for comparing them).
    pub fn with_node_polynomial(mut self, on: bool) -> Self {
        self.node_polynomial = on;
        self
    }

    /// True if the force-only evaluation takes the node part from the cubic expansion.
    pub fn node_polynomial(&self) -> bool {
        self.node_polynomial
    }

    /// Number of modes r.
    pub fn n_modes(&self) -> usize {
        self.r
    }
    /// Sampled element indices (m).
    pub fn elements(&self) -> &[usize] {
        &self.elem_global
    }
    /// Sampled node indices (p; T4ANP only).
    pub fn nodes(&self) -> &[usize] {
        &self.node_global
    }
    /// Number of nodes whose basis rows are kept (those the sampled entities touch).
    pub fn n_local_nodes(&self) -> usize {
        self.x_ref.len() / 3
    }
    /// Number of Prony terms K (0 if elastic).
    pub fn n_prony_terms(&self) -> usize {
        self.prony.as_ref().map_or(0, |p| p.len())
    }

    /// A state at rest at t = 0 (no history; until [`Self::begin_step`] the response is the
    /// instantaneous elastic one).
    pub fn new_state(&self) -> HyperState {
        let m = self.elem_nodes.len();
        let kk = self.n_prony_terms();
        let r = self.r;
        HyperState {
            s_elastic: vec![Mat3::zeros(); m],
            h: vec![Mat3::zeros(); m * kk],
            s_hist: vec![Mat3::zeros(); m],
            gamma: 1.0,
            coeffs: vec![(1.0, 0.0); kk],
            x: self.x_ref.clone(),
            ve: vec![0.0; 12 * r],
            kv: vec![0.0; 12 * r],
            vol: vec![0.0; self.vol_nodes.len()],
            kp: vec![0.0; r * (r + 1) / 2],
            ga: vec![0.0; r],
            tangent: TangentCache::new(r),
            fx: vec![0.0; self.x_ref.len()],
            cvol: vec![0.0; self.vol_nodes.len()],
            vgrad: vec![[0.0; 12]; self.vol_nodes.len()],
            mx: vec![0.0; r * (r + 1) / 2],
            y0: vec![0.0; r],
            y1: vec![0.0; r],
        }
    }

    /// dt, h^n, S_e^n => gamma, (a_k, b_k), S_hist of the step (nothing without a Prony series).
    pub fn begin_step(&self, st: &mut HyperState, dt: f64) {
        let Some(p) = self.prony.as_ref() else { return };
        let kk = p.len();
        for (c, ab) in st.coeffs.iter_mut().zip(p.coefficients(dt)) {
            *c = ab;
        }
        st.gamma = p.gamma(dt);
        for i in 0..self.elem_nodes.len() {
            let mut s = Mat3::zeros();
            for (k, (a, b)) in st.coeffs.iter().enumerate() {
                s += st.h[i * kk + k] * *a - st.s_elastic[i] * *b;
            }
            st.s_hist[i] = s;
        }
    }

    /// xi => local node positions x = X + V xi of the first `n` local nodes: x = X, then
    /// x += V_:q xi_q for q = 0..r (each entry sums in the order of the dot product X_i + sum_q
    /// V_iq xi_q, so the bits are those of the row-wise evaluation; the column updates vectorise).
    #[inline(always)]
    fn positions(&self, st: &mut HyperState, xi: &[f64], n: usize) {
        let m = 3 * n;
        let len = self.x_ref.len();
        let x = &mut st.x[..m];
        x.copy_from_slice(&self.x_ref[..m]);
        for (col, &z) in self.cols.chunks_exact(len).zip(xi) {
            for (o, b) in x.iter_mut().zip(&col[..m]) {
                *o += b * z;
            }
        }
    }

    fn element_positions(x: &[f64], nodes: &[usize; 4]) -> [[f64; 3]; 4] {
        nodes.map(|a| [x[3 * a], x[3 * a + 1], x[3 * a + 2]])
    }

    /// V_e (12 x r row-major) of local nodes `nodes` into `ve`.
    fn gather_rows(&self, nodes: &[usize; 4], ve: &mut [f64]) {
        let r3 = 3 * self.r;
        for (ln, &a) in nodes.iter().enumerate() {
            ve[ln * r3..(ln + 1) * r3].copy_from_slice(&self.rows[a * r3..(a + 1) * r3]);
        }
    }

    /// Sampled node `a`'s patch (indices into the volume arrays) and its nodal volume ratio
    /// J_a = (sum of the patch volumes / 4) / V_a from the current element volumes `vol`;
    /// [`Error::Inverted`] naming the patch's first element if J_a <= 0 or not finite.
    fn node_jacobian(&self, vol: &[f64], a: usize) -> Result<(&[usize], f64)> {
        let patch = &self.node_patch[self.node_ptr[a]..self.node_ptr[a + 1]];
        let v_a: f64 = patch.iter().map(|&j| vol[j]).sum::<f64>() / 4.0;
        let jac = v_a / self.node_vol0[a];
        if !(jac > 0.0) || !jac.is_finite() {
            return Err(Error::Inverted {
                element: patch.first().map_or(usize::MAX, |&j| self.vol_global[j]),
                jacobian: jac,
                time: 0.0,
            });
        }
        Ok((patch, jac))
    }

    /// xi, step data => f_r (r) and, when `k` is given, K_r (r x r row-major), overwritten.
    /// Errors: [`Error::Inverted`] naming the first sampled element (or node patch) with J <= 0.
    pub fn force_and_tangent(
        &self,
        st: &mut HyperState,
        xi: &[f64],
        f: &mut [f64],
        k: Option<&mut [f64]>,
    ) -> Result<()> {
        // The loops are row updates over the r modes: with AVX2 (checked at run time, cached by
        // std) they run 4 wide instead of SSE2's 2. Same operations in the same order either way.
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            return unsafe { self.evaluate_avx2(st, xi, f, k) };
        }
        self.evaluate(st, xi, f, k)
    }

    /// xi, step data => f_r (r) only (no tangent): [`Self::force_and_tangent`] with `k = None`.
    pub fn force(&self, st: &mut HyperState, xi: &[f64], f: &mut [f64]) -> Result<()> {
        self.force_and_tangent(st, xi, f, None)
    }

    /// [`Self::evaluate`] compiled for AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn evaluate_avx2(
        &self,
        st: &mut HyperState,
        xi: &[f64],
        f: &mut [f64],
        k: Option<&mut [f64]>,
    ) -> Result<()> {
        self.evaluate(st, xi, f, k)
    }

    /// The body of [`Self::force_and_tangent`].
    #[inline(always)]
    fn evaluate(&self, st: &mut HyperState, xi: &[f64], f: &mut [f64], k: Option<&mut [f64]>) -> Result<()> {
        match k {
            Some(k) => self.evaluate_with_tangent(st, xi, f, Some(k)),
            None => self.evaluate_force(st, xi, f),
        }
    }

    /// Force only, as one projection: the sampled entities' weighted nodal forces are gathered at
    /// the local nodes, F = sum_E w_e f_e + sum_e c_e dv_e/dx with c_e = sum_{a in A, e in P(a)}
    /// w_a U'(J_a) / 4 (the node sum f_a = U'(J_a) sum_{P(a)} dv_e/dx / 4 regrouped by element),
    /// then f_r = V_loc^T F: no per-element projection, no element tangent.
    #[inline(always)]
    fn evaluate_force(&self, st: &mut HyperState, xi: &[f64], f: &mut [f64]) -> Result<()> {
        let r = self.r;
        // The expansion needs the element nodes' positions only; the patch elements need theirs.
        let expand = self.node_polynomial;
        let n = if expand {
            self.n_elem_local
        } else {
            self.x_ref.len() / 3
        };
        self.positions(st, xi, n);
        let material = self.material.as_ref();
        let visc = self.prony.is_some();
        st.fx[..3 * n].fill(0.0);
        for i in 0..self.elem_nodes.len() {
            let nodes = &self.elem_nodes[i];
            let x = Self::element_positions(&st.x, nodes);
            let v = visc.then(|| (st.gamma, &st.s_hist[i]));
            let fe = element_force(material, self.kind, &self.elem_geo[i], &x, v, self.elem_global[i])?;
            let w = self.elem_w[i];
            for (ln, &a) in nodes.iter().enumerate() {
                for c in 0..3 {
                    st.fx[3 * a + c] += w * fe[3 * ln + c];
                }
            }
        }
        if !self.node_w.is_empty() && !expand {
            for j in 0..self.vol_nodes.len() {
                let x = Self::element_positions(&st.x, &self.vol_nodes[j]);
                let (v, g) = volume_and_gradient(&x);
                st.vol[j] = v;
                st.vgrad[j].copy_from_slice(g.as_slice());
            }
            st.cvol.fill(0.0);
            for a in 0..self.node_w.len() {
                let (patch, jac) = self.node_jacobian(&st.vol, a)?;
                let c = 0.25 * self.node_w[a] * material.volumetric(jac).first;
                for &j in patch {
                    st.cvol[j] += c;
                }
            }
            for j in 0..self.vol_nodes.len() {
                let c = st.cvol[j];
                if c == 0.0 {
                    continue;
                }
                for (ln, &a) in self.vol_nodes[j].iter().enumerate() {
                    for d in 0..3 {
                        st.fx[3 * a + d] += c * st.vgrad[j][3 * ln + d];
                    }
                }
            }
        }
        // f_r = V_loc^T F
        f.fill(0.0);
        for (row, &fd) in self.rows.chunks_exact(r).zip(&st.fx[..3 * n]) {
            if fd != 0.0 {
                for (o, b) in f.iter_mut().zip(row) {
                    *o += fd * b;
                }
            }
        }
        if expand {
            // f_r += sum_a w_a U'(J_a) G_a / 4 (`node_expansion`)
            let HyperState { mx, y0, ga, .. } = st;
            for a in 0..self.node_w.len() {
                let s_a = self.node_expansion(a, xi, mx, y0, ga);
                let c = 0.25 * self.node_w[a] * material.volumetric(self.node_ratio(a, s_a)?).first;
                for (o, g) in f.iter_mut().zip(ga.iter()) {
                    *o += c * g;
                }
            }
        }
        Ok(())
    }

    /// Force and (when `k` is given) tangent, projected per entity.
    #[inline(always)]
    fn evaluate_with_tangent(
        &self,
        st: &mut HyperState,
        xi: &[f64],
        f: &mut [f64],
        mut k: Option<&mut [f64]>,
    ) -> Result<()> {
        let r = self.r;
        f.fill(0.0);
        if let Some(k) = k.as_deref_mut() {
            k.fill(0.0);
        }
        // (the node part needs no positions: `node_expansion`)
        self.positions(st, xi, self.n_elem_local);
        let material = self.material.as_ref();
        let visc = self.prony.is_some();
        // Element entities: f_r += w V_e^T f_e, K_r += w V_e^T K_e V_e.
        for i in 0..self.elem_nodes.len() {
            let x = Self::element_positions(&st.x, &self.elem_nodes[i]);
            let v = visc.then(|| (st.gamma, &st.s_hist[i]));
            let terms = element_terms(
                material,
                self.kind,
                &self.elem_geo[i],
                &x,
                v,
                k.is_some(),
                self.elem_global[i],
            )?;
            let w = self.elem_w[i];
            let HyperState { ve, kv, .. } = st;
            self.gather_rows(&self.elem_nodes[i], ve);
            for d in 0..12 {
                let fd = w * terms.force[d];
                for (fa, b) in f.iter_mut().zip(&ve[d * r..(d + 1) * r]) {
                    *fa += fd * b;
                }
            }
            if let (Some(k), Some(ke)) = (k.as_deref_mut(), terms.tangent.as_ref()) {
                project_add(ke, ve, kv, r, w, k);
            }
        }
        if self.node_w.is_empty() {
            if let Some(k) = k {
                mirror_upper(k, r);
            }
            return Ok(());
        }
        // Node entities from the cubic expansion of their patch volumes (`node_expansion`):
        // J_a = s_a / (4 V_a), V^T g_a = G_a / 4;
        // f_r += w U' V^T g_a, K_r += w U''/V_a (V^T g_a)(..)^T + (w U' / 4) M_a(xi).
        let np = r * (r + 1) / 2;
        let HyperState { kp, mx, y0, ga, .. } = st;
        kp.fill(0.0);
        for a in 0..self.node_w.len() {
            let s_a = self.node_expansion(a, xi, mx, y0, ga);
            let jac = self.node_ratio(a, s_a)?;
            let resp = material.volumetric(jac);
            let w = self.node_w[a];
            for g in ga.iter_mut() {
                *g *= 0.25;
            }
            for (fa, g) in f.iter_mut().zip(ga.iter()) {
                *fa += w * resp.first * g;
            }
            if let Some(k) = k.as_deref_mut() {
                let c = w * resp.second / self.node_vol0[a];
                for p in 0..r {
                    let cp = c * ga[p];
                    for (o, g) in k[p * r + p..(p + 1) * r].iter_mut().zip(&ga[p..]) {
                        *o += cp * g;
                    }
                }
                // the pressure part: M_a(xi) = M_a,0 + M'(xi), O(r^2) per node once M' is formed
                let c = 0.25 * w * resp.first;
                let at = a * self.node_block();
                let m0 = &self.node_hess[at..at + np];
                for ((o, v0), v1) in kp.iter_mut().zip(m0).zip(mx.iter()) {
                    *o += c * (v0 + v1);
                }
            }
        }
        if let Some(k) = k {
            let mut idx = 0;
            for p in 0..r {
                for (o, v) in k[p * r + p..(p + 1) * r].iter_mut().zip(&kp[idx..idx + r - p]) {
                    *o += v;
                }
                idx += r - p;
            }
            mirror_upper(k, r);
        }
        Ok(())
    }

    /// Node `a`'s patch volume sum s_a(xi) = sum_{e in P(a)} v_e(X + V xi) (returned) and its
    /// projected gradient G_a(xi) = sum_{e in P(a)} V_e^T dv_e/dx (into `grad`, r), exactly, from
    /// the precomputed reference terms: v_e is a cubic form of the nodal positions, so dv_e/dx is
    /// quadratic and H_e = d^2 v_e/dx^2 linear in them, and about X (Taylor, terminating)
    ///
    /// ```text
    /// s_a(xi) = s_a,0 + g_a,0 . xi + xi^T M_a,0 xi / 2 + xi^T M'(xi) xi / 6
    /// G_a(xi) = g_a,0 + M_a,0 xi + M'(xi) xi / 2,          M'(xi) = sum_q xi_q M_a,q+1
    /// ```
    ///
    /// (M'(xi) into `mx`, packed: the patch's projected volume Hessian is M_a,0 + M'(xi); `y0`
    /// scratch, r). O(r^3 / 2) per node, whatever the size of its patch.
    #[inline(always)]
    fn node_expansion(&self, a: usize, xi: &[f64], mx: &mut [f64], y0: &mut [f64], grad: &mut [f64]) -> f64 {
        let r = self.r;
        let np = r * (r + 1) / 2;
        let blocks = &self.node_hess[a * self.node_block()..(a + 1) * self.node_block()];
        let (m0, mq) = blocks.split_at(np);
        if self.node_symmetric {
            sym3_contract(mq, xi, mx, r);
        } else {
            mx.fill(0.0);
            for (m, &z) in mq.chunks_exact(np).zip(xi) {
                if z != 0.0 {
                    for (o, v) in mx.iter_mut().zip(m) {
                        *o += z * v;
                    }
                }
            }
        }
        packed_symv(m0, xi, y0, r);
        packed_symv(mx, xi, grad, r);
        let g0 = &self.node_g0[a * r..(a + 1) * r];
        let mut s = 0.0;
        for (((g, &y), &b), &z) in grad.iter_mut().zip(y0.iter()).zip(g0).zip(xi) {
            s += z * (b + 0.5 * y + *g / 6.0);
            *g = b + y + 0.5 * *g;
        }
        self.node_s0[a] + s
    }

    /// Numbers per sampled node in `node_hess` (its layout, `node_symmetric`).
    #[inline(always)]
    fn node_block(&self) -> usize {
        let r = self.r;
        if self.node_symmetric {
            sym_node_block(r)
        } else {
            (r + 1) * r * (r + 1) / 2
        }
    }

    /// J_a = s_a / (4 V_a) of sampled node `a` from its patch volume sum; [`Error::Inverted`]
    /// naming the patch's first element if J_a <= 0 or not finite.
    #[inline(always)]
    fn node_ratio(&self, a: usize, s_a: f64) -> Result<f64> {
        let jac = 0.25 * s_a / self.node_vol0[a];
        if !(jac > 0.0) || !jac.is_finite() {
            let first = self.node_patch[self.node_ptr[a]..self.node_ptr[a + 1]].first();
            return Err(Error::Inverted {
                element: first.map_or(usize::MAX, |&j| self.vol_global[j]),
                jacobian: jac,
                time: 0.0,
            });
        }
        Ok(jac)
    }

    /// xi^{n+1} => S_e^{n+1} at the sampled elements; h_k^{n+1} = a_k h_k^n + b_k (S_e^{n+1} - S_e^n).
    pub fn commit(&self, st: &mut HyperState, xi: &[f64]) {
        // As `force_and_tangent`: AVX2 when the CPU has it, the same operations in the same order.
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            return unsafe { self.commit_avx2(st, xi) };
        }
        self.commit_body(st, xi)
    }

    /// [`Self::commit_body`] compiled for AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn commit_avx2(&self, st: &mut HyperState, xi: &[f64]) {
        self.commit_body(st, xi)
    }

    /// The body of [`Self::commit`].
    #[inline(always)]
    fn commit_body(&self, st: &mut HyperState, xi: &[f64]) {
        let Some(p) = self.prony.as_ref() else { return };
        let kk = p.len();
        self.positions(st, xi, self.n_elem_local);
        for i in 0..self.elem_nodes.len() {
            let x = Self::element_positions(&st.x, &self.elem_nodes[i]);
            let s_new = element_stress(self.material.as_ref(), &self.elem_geo[i], &x);
            let ds = s_new - st.s_elastic[i];
            for (k, (a, b)) in st.coeffs.iter().enumerate() {
                let h = &mut st.h[i * kk + k];
                *h = *h * *a + ds * *b;
            }
            st.s_elastic[i] = s_new;
        }
    }
}

/// The sampled nodes' projected patch volume Hessians (see `HyperOperator::node_hess`): per node a,
/// M_a,0 = sum_{e in P(a)} V_e^T H_e(X) V_e and M_a,q+1 = sum_{e in P(a)} V_e^T H_e(V_:q) V_e (H_e is
/// linear and homogeneous in the nodal positions), packed upper triangles.
fn node_hessians(
    x_ref: &[f64],
    rows: &[f64],
    r: usize,
    vol_nodes: &[[usize; 4]],
    node_ptr: &[usize],
    node_patch: &[usize],
) -> Vec<f64> {
    let np = r * (r + 1) / 2;
    let p = node_ptr.len().saturating_sub(1);
    let mut out = vec![0.0; p * (r + 1) * np];
    let mut ve = vec![0.0; 12 * r];
    let mut kv = vec![0.0; 12 * r];
    let mut full = vec![0.0; r * r];
    // Per patch element: its r + 1 projected Hessians (computed once, shared by the nodes of its patch).
    let elem_hess: Vec<Vec<f64>> = vol_nodes
        .iter()
        .map(|nodes| {
            for (ln, &a) in nodes.iter().enumerate() {
                ve[3 * ln * r..3 * (ln + 1) * r].copy_from_slice(&rows[3 * a * r..3 * (a + 1) * r]);
            }
            let mut blocks = Vec::with_capacity((r + 1) * np);
            for j in 0..=r {
                let x: [[f64; 3]; 4] = nodes.map(|a| {
                    std::array::from_fn(|k| {
                        if j == 0 {
                            x_ref[3 * a + k]
                        } else {
                            rows[(3 * a + k) * r + j - 1]
                        }
                    })
                });
                full.fill(0.0);
                project_add(&volume_hessian(&x), &ve, &mut kv, r, 1.0, &mut full);
                for p in 0..r {
                    blocks.extend_from_slice(&full[p * r + p..(p + 1) * r]);
                }
            }
            blocks
        })
        .collect();
    for a in 0..p {
        let o = &mut out[a * (r + 1) * np..(a + 1) * (r + 1) * np];
        for &j in &node_patch[node_ptr[a]..node_ptr[a + 1]] {
            for (v, h) in o.iter_mut().zip(&elem_hess[j]) {
                *v += h;
            }
        }
    }
    out
}

/// Numbers per sampled node in the symmetric layout of `HyperOperator::node_hess`: M_a,0
/// packed, then T_a packed.
fn sym_node_block(r: usize) -> usize {
    r * (r + 1) / 2 + r * (r + 1) * (r + 2) / 6
}

/// The (M_a,0, M_a,1..r) blocks of [`node_hessians`] (r + 1 packed triangles per node) => the
/// layout of `HyperOperator::node_hess`: M_a,0, then T_a[i][j][k] = (M_a,i+1)_jk for i <= j <= k,
/// ordered by i, then j, then k (for each (i, j) the run k = j..r).
fn pack_node_hessians(full: &[f64], r: usize) -> Vec<f64> {
    let np = r * (r + 1) / 2;
    let row = |j: usize| j * r - j * j.saturating_sub(1) / 2;
    let mut out = Vec::with_capacity(full.len() / ((r + 1) * np).max(1) * sym_node_block(r));
    for blocks in full.chunks_exact((r + 1) * np) {
        out.extend_from_slice(&blocks[..np]);
        for i in 0..r {
            let m = &blocks[(i + 1) * np..(i + 2) * np];
            for j in i..r {
                out.extend_from_slice(&m[row(j)..row(j) + r - j]);
            }
        }
    }
    out
}

/// M'(xi) = sum_q xi_q M_q+1 (packed upper triangle, into `mx`) from the symmetric tensor
/// T[q][p][t] = (M_q+1)_pt stored once per q <= p <= t (`pack_node_hessians`). Each stored
/// T_ijk enters (M')_pt for every distinct way {q, p, t} = {i, j, k}: (j, k) with xi_i, (i, k)
/// with xi_j, (i, j) with xi_k, fewer when indices repeat. The runs over k are row updates and
/// one dot product, so they vectorise.
#[inline(always)]
fn sym3_contract(t: &[f64], xi: &[f64], mx: &mut [f64], r: usize) {
    let row = |j: usize| j * r - j * j.saturating_sub(1) / 2;
    mx.fill(0.0);
    let mut idx = 0;
    for i in 0..r {
        let zi = xi[i];
        for j in i..r {
            let run = &t[idx..idx + r - j];
            idx += r - j;
            let (t0, rest) = (run[0], &run[1..]);
            let zj = xi[j];
            // sum_{k > j} xi_k T_ijk: the pair (i, j) with q = k
            let mut acc = 0.0;
            for (v, z) in rest.iter().zip(&xi[j + 1..]) {
                acc += v * z;
            }
            let (ri, rj) = (row(i), row(j));
            if i < j {
                // k = j: (j, j) with xi_i, (i, j) with xi_j
                mx[rj] += zi * t0;
                mx[ri + j - i] += zj * t0 + acc;
                // k > j: (j, k) with xi_i, (i, k) with xi_j
                for (o, v) in mx[rj + 1..rj + r - j].iter_mut().zip(rest) {
                    *o += zi * v;
                }
                for (o, v) in mx[ri + j - i + 1..ri + r - i].iter_mut().zip(rest) {
                    *o += zj * v;
                }
            } else {
                // i = j: (i, i) with xi_i at k = i and with xi_k for k > i; (i, k) with xi_i
                mx[ri] += zi * t0 + acc;
                for (o, v) in mx[ri + 1..ri + r - i].iter_mut().zip(rest) {
                    *o += zi * v;
                }
            }
        }
    }
}

/// Upper triangle (q >= p) of k += w V_e^T M V_e for a symmetric 12 x 12 M (kv: 12 x r scratch);
/// the caller mirrors it ([`mirror_upper`]). Both stages are row updates (axpy) so they vectorise.
#[inline(always)]
fn project_add(m: &Mat12, ve: &[f64], kv: &mut [f64], r: usize, w: f64, k: &mut [f64]) {
    // kv = w M V_e
    kv.fill(0.0);
    for c in 0..12 {
        let row = &ve[c * r..(c + 1) * r];
        for d in 0..12 {
            let mdc = w * m[(d, c)];
            let out = &mut kv[d * r..(d + 1) * r];
            for (o, b) in out.iter_mut().zip(row) {
                *o += mdc * b;
            }
        }
    }
    // k += V_e^T kv (upper triangle)
    for d in 0..12 {
        let vrow = &ve[d * r..(d + 1) * r];
        let krow = &kv[d * r..(d + 1) * r];
        for p in 0..r {
            let a = vrow[p];
            for (o, b) in k[p * r + p..(p + 1) * r].iter_mut().zip(&krow[p..]) {
                *o += a * b;
            }
        }
    }
}

/// k (r x r row-major) := its upper triangle mirrored to the lower one.
fn mirror_upper(k: &mut [f64], r: usize) {
    for p in 0..r {
        for q in p + 1..r {
            k[q * r + p] = k[p * r + q];
        }
    }
}

/// y = M x for a symmetric r x r M given as its packed upper triangle (row p: entries p..r).
#[inline(always)]
fn packed_symv(m: &[f64], x: &[f64], y: &mut [f64], r: usize) {
    y.fill(0.0);
    let mut idx = 0;
    for p in 0..r {
        let row = &m[idx..idx + r - p];
        let xp = x[p];
        let mut acc = row[0] * xp;
        for ((v, xq), yq) in row[1..].iter().zip(&x[p + 1..]).zip(&mut y[p + 1..]) {
            acc += v * xq;
            *yq += v * xp;
        }
        y[p] += acc;
        idx += r - p;
    }
}

/// The sampled nodes' patch volume sums s_a,0 = sum_{e in P(a)} v_e(X) (p) and projected
/// gradients g_a,0 = sum_{e in P(a)} V_e^T dv_e/dx(X) (p x r) at the reference positions.
fn node_reference_terms(
    x_ref: &[f64],
    rows: &[f64],
    r: usize,
    vol_nodes: &[[usize; 4]],
    node_ptr: &[usize],
    node_patch: &[usize],
) -> (Vec<f64>, Vec<f64>) {
    let elem: Vec<(f64, Vec<f64>)> = vol_nodes
        .iter()
        .map(|nodes| {
            let x = nodes.map(|a| [x_ref[3 * a], x_ref[3 * a + 1], x_ref[3 * a + 2]]);
            let (v, g) = volume_and_gradient(&x);
            let mut gr = vec![0.0; r];
            for (ln, &a) in nodes.iter().enumerate() {
                for d in 0..3 {
                    let gd = g[3 * ln + d];
                    for (o, b) in gr.iter_mut().zip(&rows[(3 * a + d) * r..(3 * a + d + 1) * r]) {
                        *o += gd * b;
                    }
                }
            }
            (v, gr)
        })
        .collect();
    let p = node_ptr.len().saturating_sub(1);
    let mut s0 = vec![0.0; p];
    let mut g0 = vec![0.0; p * r];
    for a in 0..p {
        for &j in &node_patch[node_ptr[a]..node_ptr[a + 1]] {
            s0[a] += elem[j].0;
            for (o, v) in g0[a * r..(a + 1) * r].iter_mut().zip(&elem[j].1) {
                *o += v;
            }
        }
    }
    (s0, g0)
}

/// True if the cubic expansion (`HyperOperator::node_expansion`) is the cheaper way to the node
/// part of a force-only evaluation. The expansion streams the sampled nodes' precomputed
/// Hessians, p (r (r + 1) / 2 + r (r + 1) (r + 2) / 6) numbers for `p` nodes and r modes (M_a,0 and
/// the symmetric T_a), through about one multiply-add each (three per stored T_a entry, which
/// stands for three matrix entries); the patch elements cost about 400 instructions each (positions, volume gradient, scatter;
/// callgrind) plus the positions and projection of the `extra_nodes` only they bring (6 r each).
/// A streamed number is counted as 4 instructions: measured on the liver models (callgrind and
/// wall), the expansion is 3x cheaper per evaluation at r = 12 with 95 nodes (0.8 MB streamed
/// against 4046 patch elements) but 1.6x dearer at r = 24 with 42 nodes (2.5 MB against 904), in
/// the layout that stored all r + 1 matrices; the count is that layout's (p (r + 1) r (r + 1) / 2),
/// so the choice on those models is the one measured.
fn node_cost(r: usize, p: usize, patch_elements: usize, extra_nodes: usize) -> bool {
    4 * p * (r + 1) * r * (r + 1) / 2 < 400 * patch_elements + 6 * r * extra_nodes
}

fn check_entities(what: &str, idx: &[usize], w: &[f64], bound: usize) -> Result<()> {
    if idx.len() != w.len() {
        return Err(invalid(format!(
            "{} sampled {what}s but {} {what} weights: give one weight per sampled {what}",
            idx.len(),
            w.len()
        )));
    }
    let mut seen = vec![false; bound];
    for (i, (&e, &we)) in idx.iter().zip(w).enumerate() {
        if e >= bound {
            return Err(invalid(format!(
                "sampled {what} {e} (entry {i}) is out of range (the model has {bound} {what}s)"
            )));
        }
        if seen[e] {
            return Err(invalid(format!("sampled {what} {e} is listed twice")));
        }
        seen[e] = true;
        if !(we.is_finite() && we > 0.0) {
            return Err(invalid(format!(
                "weight {we} of sampled {what} {e} must be positive and finite (ECSW weights are non-negative; \
                 drop the entities whose weight is zero)"
            )));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::TetMesh;

    #[test]
    fn the_patch_volume_third_derivatives_are_symmetric_and_stored_once_contract_to_the_same_hessian() {
        // Two node patches (every element of a 2 x 2 x 1 box grid, and its first half) and a
        // basis of r = 5 arbitrary modes: the blocks M_q+1 of `node_hessians` must be the slices of
        // one symmetric tensor, (M_q+1)_pt = (M_p+1)_qt, and the packed tensor's contraction must
        // give M'(xi) = sum_q xi_q M_q+1 (the tangent's pressure part).
        let mesh = TetMesh::box_grid([2, 2, 1], [0.02, 0.02, 0.01]).unwrap();
        let (n, r) = (mesh.n_nodes(), 5);
        let np = r * (r + 1) / 2;
        let x_ref: Vec<f64> = mesh.points().iter().flatten().copied().collect();
        let rows: Vec<f64> = (0..3 * n * r)
            .map(|i| ((i * 7919 % 1009) as f64 / 1009.0 - 0.5) * 1e-2)
            .collect();
        let vol_nodes = mesh.tets().to_vec();
        let ne = vol_nodes.len();
        let node_ptr = vec![0, ne, ne + ne / 2];
        let node_patch: Vec<usize> = (0..ne).chain(0..ne / 2).collect();
        let full = node_hessians(&x_ref, &rows, r, &vol_nodes, &node_ptr, &node_patch);
        let packed = pack_node_hessians(&full, r);
        assert_eq!(packed.len(), 2 * sym_node_block(r));
        let row = |j: usize| j * r - j * j.saturating_sub(1) / 2;
        let entry = |m: &[f64], p: usize, t: usize| {
            let (p, t) = (p.min(t), p.max(t));
            m[row(p) + t - p]
        };
        let xi: Vec<f64> = (0..r).map(|q| 0.3 - 0.17 * q as f64).collect();
        let mut mx = vec![0.0; np];
        for a in 0..2 {
            let blocks = &full[a * (r + 1) * np..(a + 1) * (r + 1) * np];
            let m = |q: usize| &blocks[(q + 1) * np..(q + 2) * np];
            let scale = blocks[np..].iter().fold(0.0f64, |s, v| s.max(v.abs()));
            assert!(scale > 0.0);
            for q in 0..r {
                for p in 0..r {
                    for t in 0..r {
                        let (x, y) = (entry(m(q), p, t), entry(m(p), q, t));
                        assert!(
                            (x - y).abs() <= 1e-12 * scale,
                            "node {a}: T[{q}][{p}][{t}] {x:e} vs {y:e}"
                        );
                    }
                }
            }
            let direct: Vec<f64> = (0..np).map(|k| (0..r).map(|q| xi[q] * m(q)[k]).sum()).collect();
            let sb = sym_node_block(r);
            assert_eq!(&packed[a * sb..a * sb + np], &blocks[..np], "M_a,0 is kept as it is");
            sym3_contract(&packed[a * sb + np..(a + 1) * sb], &xi, &mut mx, r);
            for (k, (x, y)) in mx.iter().zip(&direct).enumerate() {
                assert!((x - y).abs() <= 1e-12 * scale, "node {a}: M'[{k}] {x:e} vs {y:e}");
            }
        }
    }
}
