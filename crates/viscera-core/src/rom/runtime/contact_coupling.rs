//! The reduced runtime's adapter to [`crate::contact`]: the contact frozen for a step, expressed on
//! the reduced coordinates (B_T^T n_T and reference gaps), its consistency check, the loads it
//! hands the operator, and its residual and Jacobian terms.

use super::*;

impl ReducedRuntime {
    /// x_s, probe => the contact frozen at x_s and its per-element B_T^T n and reference gap.
    /// The contact proxy (tracked across steps, see [`contact::Proxy`]) is updated; without a
    /// probe it is forgotten.
    pub(super) fn freeze_contact(&self, w: &mut Workspace, proxy: &mut contact::Proxy, probe: Option<&Probe>) {
        w.elem_bn.clear();
        w.elem_gap0.clear();
        let Some(p) = probe else {
            w.contact.clear();
            proxy.clear();
            return;
        };
        w.x_freeze.copy_from_slice(&w.x);
        self.freeze_at_positions(w, proxy, p);
    }

    /// The contact of `p` frozen at the surface positions w.x_freeze (proxy updated) and its
    /// per-element B_T^T n and reference gap.
    fn freeze_at_positions(&self, w: &mut Workspace, proxy: &mut contact::Proxy, p: &Probe) {
        let r = self.r;
        w.elem_bn.clear();
        w.elem_gap0.clear();
        w.contact
            .freeze_tracked(&p.tool(), p.stiffness, &w.x_freeze, &self.topology, None, Some(proxy));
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
                let row = |d: usize, a: usize| self.surface_basis(3 * i + d, a);
                for a in 0..r {
                    w.elem_bn[at + a] +=
                        b * (row(0, a) * e.normal[0] + row(1, a) * e.normal[1] + row(2, a) * e.normal[2]);
                }
            }
        }
    }

    /// After Newton round `round`: true (and the contact frozen again) if the frozen contact's
    /// reaction at the end positions differs from the reaction of the contact frozen there by more
    /// than [`contact::CONTACT_RTOL`] ([`contact::reaction_mismatch`]). The next freeze is at the
    /// end positions, or at the midpoint of the last freeze's positions and the end
    /// ([`contact::next_freeze`]: the rounds damped where their mismatch stops contracting).
    pub(super) fn contact_inconsistent(
        &self,
        w: &mut Workspace,
        proxy: &mut contact::Proxy,
        probe: Option<&Probe>,
        round: usize,
    ) -> bool {
        let Some(p) = probe else { return false };
        let (f_step, _) = Self::contact_reaction(w, &w.x);
        let mismatch =
            contact::reaction_mismatch(f_step, &p.tool(), p.stiffness, &w.x, &self.topology, proxy, &mut w.end);
        let previous = if round == 0 { f64::INFINITY } else { w.last_mismatch };
        w.last_mismatch = mismatch;
        let inconsistent = mismatch > contact::CONTACT_RTOL;
        if inconsistent {
            contact::next_freeze(&mut w.x_freeze, &w.x, mismatch, previous);
            self.freeze_at_positions(w, proxy, p);
        }
        inconsistent
    }

    /// Frozen contact forces and external loads => the loaded surface nodes with their load
    /// magnitudes (each contact element's force k w g shared out with its barycentric weights, then
    /// the external nodal forces); returns the node with the largest load (None if nothing loads).
    pub(super) fn surface_loads(
        &self,
        w: &mut Workspace,
        probe: Option<&Probe>,
        surface_force: Option<&[f64]>,
    ) -> Option<usize> {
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
    pub(super) fn external_force(&self, g: &mut [f64], surface_force: Option<&[f64]>) {
        g.fill(0.0);
        if let Some(f) = surface_force {
            // (B_s column-major: per mode, the sum over the rows in their order)
            for (ga, col) in g.iter_mut().zip(self.basis_t.chunks_exact(f.len())) {
                for (b, fi) in col.iter().zip(f) {
                    if *fi != 0.0 {
                        *ga += b * fi;
                    }
                }
            }
        }
    }

    /// The contact adapter: the contact elements frozen for the step ([`crate::contact`]) at xi =>
    /// res -= B^T f, jac += the symmetric part A of the contact tangent, and the rank-one rest
    /// -c u v^T of it kept in the workspace for [`Self::solve_contact_newton`].
    ///
    /// Element T has the gap g_T = g0_T + (B_T^T n_T) . xi (normal, barycentrics and offset frozen
    /// for the step) and, among the active elements (g > 0), the weight w_T = g_T^2 / S,
    /// S = sum_U g_U^2, of the *current* gaps: the weights are the law's own, not frozen, because
    /// with a stiff penalty the gaps are a small fraction of the indentation, so weights frozen at
    /// the step start swing between rounds (on a basis that dents one triangle without its
    /// neighbour the rounds alternated between two weightings and never settled). Its force on
    /// the organ is f_i = -k w_T g_T b_i n_T = -k (g_T^3 / S) b_i n_T, so with b_T = B_T^T n_T
    ///
    /// ```text
    /// R  -= -k sum_T (g_T^3 / S) b_T
    /// J  += k sum_T (3 g_T^2 / S) b_T b_T^T  -  (2k / S^2) u v^T,   u = sum_T g_T^3 b_T,  v = sum_T g_T b_T
    /// ```
    ///
    /// (the exact derivative; for one element it is k b_T b_T^T). The first part keeps J
    /// symmetric positive definite for the Cholesky factorisation; the rank-one rest is applied by
    /// Sherman-Morrison.
    ///
    /// With `w.live_weights` false the weights are the frozen ones instead (a linear law, one
    /// symmetric rank-one term per element): the robust first pass of a round from a state far
    /// from its solution (see `step_loaded`).
    pub(super) fn add_contact(&self, w: &mut Workspace, xi: &[f64], p: &Probe) {
        let r = self.r;
        w.rank_one_c = 0.0;
        if !w.live_weights {
            for (j, e) in w.contact.elements().iter().enumerate() {
                let bn = &w.elem_bn[j * r..(j + 1) * r];
                let pen = w.elem_gap0[j] + dot(bn, xi);
                if pen <= 0.0 {
                    continue;
                }
                let kw = p.stiffness * e.weight;
                for a in 0..r {
                    w.res[a] += kw * pen * bn[a];
                    for b in 0..r {
                        w.jac[a * r + b] += kw * bn[a] * bn[b];
                    }
                }
            }
            return;
        }
        let mut s2 = 0.0;
        for (j, gap0) in w.elem_gap0.iter().enumerate() {
            let pen = gap0 + dot(&w.elem_bn[j * r..(j + 1) * r], xi);
            if pen > 0.0 {
                s2 += pen * pen;
            }
        }
        if s2 <= 0.0 {
            return;
        }
        w.rank_one_u.fill(0.0);
        w.rank_one_v.fill(0.0);
        for j in 0..w.elem_gap0.len() {
            let bn = &w.elem_bn[j * r..(j + 1) * r];
            let pen = w.elem_gap0[j] + dot(bn, xi);
            if pen <= 0.0 {
                continue;
            }
            let (force, stiff) = (p.stiffness * pen * pen * pen / s2, 3.0 * p.stiffness * pen * pen / s2);
            for a in 0..r {
                // f_i = -k w g b_i n on the organ: B^T f = -k (g^3 / S) B_T^T n
                w.res[a] += force * bn[a];
                w.rank_one_u[a] += pen * pen * pen * bn[a];
                w.rank_one_v[a] += pen * bn[a];
                for b in 0..r {
                    w.jac[a * r + b] += stiff * bn[a] * bn[b];
                }
            }
        }
        w.rank_one_c = 2.0 * p.stiffness / (s2 * s2);
    }

    /// Solves (A - c u v^T) d = rhs in place, given `chol`, the Cholesky factor of A, and the
    /// rank-one term left by [`Self::add_contact`] (Sherman-Morrison:
    /// d = A^-1 rhs + c A^-1 u (v . A^-1 rhs) / (1 - c v . A^-1 u)).
    pub(super) fn solve_contact_newton(&self, w: &mut Workspace) {
        let r = self.r;
        cholesky_solve(&w.jac, r, &mut w.res);
        if w.rank_one_c == 0.0 {
            return;
        }
        cholesky_solve(&w.jac, r, &mut w.rank_one_u);
        let denom = 1.0 - w.rank_one_c * dot(&w.rank_one_v, &w.rank_one_u);
        // J is the derivative of a law whose symmetric part is positive definite: the denominator
        // stays away from 0; if round-off says otherwise, the symmetric part alone is a safe step.
        if denom.is_finite() && denom > 1e-12 {
            let t = w.rank_one_c * dot(&w.rank_one_v, &w.res) / denom;
            for (d, z) in w.res.iter_mut().zip(&w.rank_one_u) {
                *d += t * z;
            }
        }
    }

    /// The reaction on the probe k sum_T (g_T^3 / S) n_T at surface positions `x` (3s) with the
    /// current-gap weights of [`Self::add_contact`], and the number of active elements.
    pub(super) fn contact_reaction(w: &Workspace, x: &[f64]) -> ([f64; 3], usize) {
        w.contact
            .reaction_reweighted(|i| [x[3 * i], x[3 * i + 1], x[3 * i + 2]])
    }
}
