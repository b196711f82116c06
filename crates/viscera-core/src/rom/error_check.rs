//! Newton-step error estimate of a reduced state: one full-model Newton correction from the
//! reduced model's displacement field, run off the haptic thread a few times per second.
//!
//! | symbol | size | meaning                                                                      |
//! |--------|------|------------------------------------------------------------------------------|
//! | u_r    | 3N   | the reduced state's full displacement B xi [m]                               |
//! | f_int  | 3N   | full internal force of the instantaneous elastic law at u_r [N]              |
//! | f_ext  | 3N   | the given nodal forces plus the model's own loads at time t [N]               |
//! | f_c    | 3N   | the probe's penalty forces, the contact frozen at u_r ([`crate::contact`])   |
//! | K_0    | f x f| initial (u = 0) tangent on the free dofs, Cholesky-factorised once           |
//! | K_c    | f x f| frozen contact tangent, sum_e k w_e v_e v_e^T, one rank-one term per element |
//!
//! ```text
//! R     = f_int(u_r) - f_ext - f_c(u_r)                         (free dofs)
//! delta = -(K + K_c)^{-1} R,   K = K_0 (default) or K(u_r)
//! e     = |delta| / |u_r + delta|                               (relative field error estimate)
//! ```
//!
//! u_r + delta is the first full Newton iterate from the reduced state, so to first order in the
//! reduced model's error u_r - u* (u* the full solution), delta = u* - u_r and e is the relative
//! field error |u_r - u*| / |u*| itself; with K = K_0 instead of the tangent at the state the
//! correction is that of a modified Newton step (exact in the linear regime, an underestimate
//! where the liver law has stiffened: K_0 is softer than K(u_r), so |delta| is larger, not smaller,
//! by the ratio of the stiffnesses; see [`ErrorCheck::estimate_with_tangent`]).
//!
//! **Contact.** The active contact elements (gap > 0 at u_r) give the rank-one terms
//! v_e = sum_i b_{e,i} (e_i (x) n_e) with weight k w_e; with V' = [v_e sqrt(k w_e)] (f x m),
//! Woodbury's identity solves the contact-augmented system with the one factor of K:
//!
//! ```text
//! (K + V' V'^T)^{-1} r = y - Z (I + V'^T Z)^{-1} V'^T y,   y = K^{-1} r,  Z = K^{-1} V'
//! ```
//!
//! (m back-solves for Z; the m x m capacitance matrix I + V'^T Z is SPD).
//!
//! **Viscoelasticity.** The residual uses the instantaneous elastic law (no QLV history: the
//! reduced model carries its internal variables at the sampled elements only). During a ramp
//! (a few tenths of a second) the history stress is small against the elastic one, so R is
//! close to the viscoelastic step residual. During a hold the full model's true state has
//! relaxed: under a held depth the elastic residual of the true state is the history stress's
//! divergence (the relaxed stress is g(t) of the elastic one, g_inf = 0.35 for the liver), under
//! a held force it is that of the crept displacement. So on held states e also measures the
//! creep or relaxation the elastic law does not see, a bias of the order of 1 - g(t), and must be
//! calibrated separately for held and ramp states (the benchmark reports them apart).
//!
//! The estimator is immutable and `Sync` (share it with `Arc`): each call allocates its own
//! vectors (O(N + m f)), so several threads can check at once.

use std::sync::Arc;

use faer::linalg::solvers::SolveCore;
use faer::sparse::linalg::solvers::{Llt, Lu, SymbolicLlt, SymbolicLu};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::{Conj, Mat, Side};

use crate::assembly::global::{evaluate, Evaluation};
use crate::contact::{Probe, SurfaceContact, SurfaceTopology};
use crate::error::{Error, Result};
use crate::interaction::{local_boundary_triangles, local_touchable_triangles};
use crate::model::Model;

/// The loads of the state checked: the probe (its contact is frozen on the full surface at the
/// state) and/or external nodal forces. The model's own loads are added at `time`.
#[derive(Debug, Clone, Copy, Default)]
pub struct CheckLoads<'a> {
    /// The probe touching the surface, or None.
    pub probe: Option<Probe>,
    /// External nodal forces (3N, dof 3a + i) \[N\], or None. Force-controlled pushes pass the
    /// patch force here.
    pub nodal_forces: Option<&'a [f64]>,
    /// Time \[s\] at which the model's own loads (if any) are evaluated; 0 by default.
    pub time: f64,
}

/// The estimate at the probe point: the contact point of the frozen contact (the active
/// elements' closest points weighted by their force shares w_e) or, without a probe, the
/// force-weighted mean of the nodes carrying `nodal_forces` (weights |f_a| / sum |f_a|).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProbePointEstimate {
    /// Displacement of the probe point in the reduced state \[m\].
    pub displacement: [f64; 3],
    /// Its Newton correction \[m\] (the same weights applied to delta).
    pub correction: [f64; 3],
    /// |correction| / |displacement + correction|: the probe-point displacement error estimate.
    pub relative: f64,
    /// Reaction on the probe at u_r \[N\] (probe only).
    pub force: Option<[f64; 3]>,
    /// Change of the reaction from u_r to u_r + delta \[N\], the frozen contact (probe only).
    pub force_correction: Option<[f64; 3]>,
}

/// One Newton-step error estimate (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorEstimate {
    /// e = |delta| / |u_r + delta|: the relative field (L2 over all dofs) error estimate.
    pub relative: f64,
    /// |delta| \[m\].
    pub correction_norm: f64,
    /// |u_r| \[m\].
    pub displacement_norm: f64,
    /// |R| on the free dofs \[N\].
    pub residual_norm: f64,
    /// |f_ext| + |f_c| on the free dofs \[N\] (scale of the residual).
    pub load_norm: f64,
    /// Active contact elements m (the rank of K_c).
    pub contacts: usize,
    /// True if K(u) was not positive definite and was solved by sparse LU instead
    /// ([`ErrorCheck::estimate_with_tangent`] only).
    pub indefinite_tangent: bool,
    /// The probe point's part, when there is a probe in contact or a nodal force.
    pub probe_point: Option<ProbePointEstimate>,
}

/// The immutable Newton-step estimator of one full model: K_0 factorised once on the free dofs,
/// the touchable surface for the probe's contact.
#[derive(Debug, Clone)]
pub struct ErrorCheck {
    model: Arc<Model>,
    surface_nodes: Vec<usize>,
    topology: SurfaceTopology,
    symbolic: SymbolicLlt<usize>,
    k0: Llt<usize, f64>,
}

impl ErrorCheck {
    /// The estimator of `model` (the reduced basis's mesh, material, element and supports) with
    /// the probe touching the boundary triangles whose nodes are all in `surface_nodes` (mesh
    /// node indices; typically the reduced runtime's surface list). Assembles and factorises the
    /// initial tangent K_0 (sparse Cholesky, AMD ordering): about one full-model solve.
    ///
    /// Errors: an empty, repeated or out-of-range surface list ([`Error::Parameter`]), a model
    /// without free dofs, or a K_0 that is not positive definite ([`Error::Singular`]: the
    /// supports do not remove the rigid motions).
    pub fn new(model: Arc<Model>, surface_nodes: Vec<usize>) -> Result<Self> {
        if surface_nodes.is_empty() {
            return Err(Error::Parameter(
                "surface_nodes is empty: list the boundary nodes the probe can touch".into(),
            ));
        }
        // The runtimes' contact surface (fixed faces cannot be touched), so the check freezes the
        // contact the reduced state's step had.
        let triangles = local_touchable_triangles(
            &model,
            &surface_nodes,
            &local_boundary_triangles(&model, &surface_nodes)?,
        )?;
        let reference: Vec<f64> = surface_nodes.iter().flat_map(|&a| model.mesh.points()[a]).collect();
        let topology = SurfaceTopology::new(surface_nodes.len(), &triangles).with_reference(&reference);
        let fp = &model.free;
        if fp.n() == 0 {
            return Err(Error::Parameter("the model has no free dof: nothing to check".into()));
        }
        // SAFETY: the free pattern is built sorted, without duplicates, indices in range.
        let sym = unsafe { SymbolicSparseColMatRef::new_unchecked(fp.n(), fp.n(), &fp.col_ptr, None, &fp.row_idx) };
        let symbolic = SymbolicLlt::try_new(sym, Side::Lower)
            .map_err(|e| Error::Singular(format!("symbolic factorisation of K_0 failed: {e:?}")))?;
        let mut ev = Evaluation::default();
        evaluate(&model, &vec![0.0; model.n_dofs()], None, true, 0.0, &mut ev)?;
        let k0 = factorise(&model, &symbolic, &ev.k, "K_0 (the initial tangent)")?;
        Ok(Self {
            model,
            surface_nodes,
            topology,
            symbolic,
            k0,
        })
    }

    /// The model checked.
    pub fn model(&self) -> &Arc<Model> {
        &self.model
    }
    /// The surface nodes the probe touches (mesh indices).
    pub fn surface_nodes(&self) -> &[usize] {
        &self.surface_nodes
    }
    /// Number of free dofs f (size of K_0).
    pub fn n_free(&self) -> usize {
        self.model.free.n()
    }

    /// The Newton-step estimate at the full displacement `u` (3N, the reduced state's B xi) under
    /// `loads`, with K = K_0 (factorised once: the call costs one residual assembly, 1 + m pairs
    /// of triangular solves and an m x m Cholesky, m the active contact elements).
    ///
    /// Errors ([`Error::Parameter`]): `u` or the nodal forces not of length 3N or not finite, an
    /// invalid probe; [`Error::Inverted`] if an element of `u` is inverted.
    pub fn estimate(&self, u: &[f64], loads: &CheckLoads<'_>) -> Result<ErrorEstimate> {
        self.run(u, loads, None)
    }

    /// As [`Self::estimate`] with K = K(u), the tangent of the instantaneous elastic law at the
    /// state (a full Newton step: the estimate is then first-order exact also where the law has
    /// stiffened), at the cost of one numeric factorisation per call.
    ///
    /// Where K(u) is not positive definite (a state far from equilibrium whose stresses make the
    /// geometric stiffness of a soft mode negative) it is solved by sparse LU instead and the
    /// estimate says `indefinite_tangent`: the Newton step is still the first-order correction.
    ///
    /// Errors: as [`Self::estimate`], and [`Error::Singular`] when K(u) is singular.
    pub fn estimate_with_tangent(&self, u: &[f64], loads: &CheckLoads<'_>) -> Result<ErrorEstimate> {
        self.run(u, loads, Some(()))
    }

    fn run(&self, u: &[f64], loads: &CheckLoads<'_>, tangent_at_state: Option<()>) -> Result<ErrorEstimate> {
        let model = self.model.as_ref();
        let nd = model.n_dofs();
        check_vector("u (the reduced state's full displacement)", u, nd)?;
        if let Some(f) = loads.nodal_forces {
            check_vector("nodal_forces", f, nd)?;
        }
        if !loads.time.is_finite() {
            return Err(Error::Parameter(format!(
                "time {} must be finite (seconds)",
                loads.time
            )));
        }
        if let Some(p) = &loads.probe {
            p.validate()?;
        }
        // u_r => f_int (instantaneous elastic law), K(u_r) if asked
        let mut ev = Evaluation::default();
        evaluate(model, u, None, tangent_at_state.is_some(), loads.time, &mut ev)?;
        let own_factor;
        let mut indefinite_tangent = false;
        let factor: &dyn SolveCore<f64> = if tangent_at_state.is_some() {
            own_factor = match factorise(model, &self.symbolic, &ev.k, "K(u), the tangent at the state") {
                Ok(llt) => Factor::Llt(llt),
                Err(_) => {
                    indefinite_tangent = true;
                    Factor::Lu(Box::new(factorise_lu(model, &ev.k)?))
                }
            };
            match &own_factor {
                Factor::Llt(f) => f,
                Factor::Lu(f) => f.as_ref(),
            }
        } else {
            &self.k0
        };
        // f_ext = model loads + nodal forces
        let mut f_ext = vec![0.0; nd];
        model.external_force(loads.time, 1.0, &mut f_ext);
        if let Some(f) = loads.nodal_forces {
            f_ext.iter_mut().zip(f).for_each(|(a, b)| *a += b);
        }
        // probe, u_r => contact frozen on the full surface at u_r
        let mut contact = SurfaceContact::default();
        if let Some(p) = &loads.probe {
            let pts = model.mesh.points();
            let x: Vec<f64> = self
                .surface_nodes
                .iter()
                .flat_map(|&a| (0..3).map(move |k| pts[a][k] + u[3 * a + k]))
                .collect();
            contact.freeze(&p.tool(), p.stiffness, &x, &self.topology, Some(&self.surface_nodes));
        }
        let pos = |a: usize| {
            let p = model.mesh.points()[a];
            [p[0] + u[3 * a], p[1] + u[3 * a + 1], p[2] + u[3 * a + 2]]
        };
        let mut f_c = vec![0.0; nd];
        contact.for_each_nodal_force(pos, |a, f| {
            for k in 0..3 {
                f_c[3 * a + k] += f[k];
            }
        });
        // R = f_int - f_ext - f_c on the free dofs
        let fp = &model.free;
        let nf = fp.n();
        let mut r = Mat::<f64>::zeros(nf, 1);
        let (mut r2, mut l2) = (0.0, 0.0);
        for (i, &d) in fp.free.iter().enumerate() {
            let ri = ev.f_int[d] - f_ext[d] - f_c[d];
            r[(i, 0)] = ri;
            r2 += ri * ri;
            l2 += f_ext[d] * f_ext[d] + f_c[d] * f_c[d];
        }
        // V' columns: active elements, sqrt(k w_e) sum_i b_i (e_i (x) n_e), free rows only
        let active: Vec<_> = contact
            .elements()
            .iter()
            .filter(|e| e.gap(pos) > 0.0)
            .copied()
            .collect();
        let m = active.len();
        let mut cols: Vec<Vec<(usize, f64)>> = Vec::with_capacity(m);
        for e in &active {
            let s = (contact.stiffness() * e.weight).sqrt();
            let mut col = Vec::with_capacity(9);
            for (&a, &b) in e.nodes.iter().zip(&e.bary) {
                for k in 0..3 {
                    let f = fp.to_free[3 * a + k];
                    if f != usize::MAX && b * e.normal[k] != 0.0 {
                        col.push((f, s * b * e.normal[k]));
                    }
                }
            }
            cols.push(col);
        }
        // y = K^{-1} R, Z = K^{-1} V' (one multi-column solve)
        factor.solve_in_place_with_conj(Conj::No, r.as_mut());
        let mut delta: Vec<f64> = (0..nf).map(|i| r[(i, 0)]).collect();
        if m > 0 {
            let mut z = Mat::<f64>::zeros(nf, m);
            for (j, col) in cols.iter().enumerate() {
                for &(i, v) in col {
                    z[(i, j)] += v;
                }
            }
            factor.solve_in_place_with_conj(Conj::No, z.as_mut());
            // C = I + V'^T Z (SPD for an SPD K), t = C^{-1} V'^T y, delta = y - Z t
            let mut c = nalgebra::DMatrix::<f64>::identity(m, m);
            let mut vty = nalgebra::DVector::<f64>::zeros(m);
            for (a, col) in cols.iter().enumerate() {
                for &(i, v) in col {
                    vty[a] += v * delta[i];
                    for b in 0..m {
                        c[(a, b)] += v * z[(i, b)];
                    }
                }
            }
            let c = (&c + c.transpose()) * 0.5;
            let t = match c.clone().cholesky() {
                Some(chol) => chol.solve(&vty),
                None if indefinite_tangent => c.lu().solve(&vty).ok_or_else(|| {
                    Error::Singular("the contact capacitance matrix I + V^T K(u)^-1 V is singular".into())
                })?,
                None => {
                    return Err(Error::Singular(
                        "the contact capacitance matrix I + V^T K^-1 V is not positive definite".into(),
                    ))
                }
            };
            for (i, d) in delta.iter_mut().enumerate() {
                let mut s = 0.0;
                for b in 0..m {
                    s += z[(i, b)] * t[b];
                }
                *d -= s;
            }
        }
        // delta = -(K + K_c)^{-1} R on all dofs (zero on the constrained ones)
        let mut d_full = vec![0.0; nd];
        for (i, &d) in fp.free.iter().enumerate() {
            d_full[d] = -delta[i];
        }
        if d_full.iter().any(|v| !v.is_finite()) {
            return Err(Error::Singular("the Newton correction is not finite".into()));
        }
        let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        let dn = norm(&d_full);
        let un = norm(u);
        let sum: Vec<f64> = u.iter().zip(&d_full).map(|(a, b)| a + b).collect();
        // at rest and unloaded, f_int(0) is rounding only: nothing to correct
        let relative = if un == 0.0 && l2 == 0.0 {
            0.0
        } else {
            ratio(dn, norm(&sum))
        };
        let probe_point = if m > 0 {
            let total: f64 = active.iter().map(|e| e.weight).sum();
            let (mut pu, mut pd) = ([0.0; 3], [0.0; 3]);
            for e in &active {
                for (&a, &b) in e.nodes.iter().zip(&e.bary) {
                    for k in 0..3 {
                        pu[k] += e.weight / total * b * u[3 * a + k];
                        pd[k] += e.weight / total * b * d_full[3 * a + k];
                    }
                }
            }
            let pos_new = |a: usize| {
                let p = pos(a);
                [p[0] + d_full[3 * a], p[1] + d_full[3 * a + 1], p[2] + d_full[3 * a + 2]]
            };
            let (f0, _) = contact.reaction(pos);
            let (f1, _) = contact.reaction(pos_new);
            Some(point_estimate(
                pu,
                pd,
                Some((f0, [f1[0] - f0[0], f1[1] - f0[1], f1[2] - f0[2]])),
            ))
        } else if let Some(f) = loads.nodal_forces {
            let mags: Vec<f64> = f.chunks_exact(3).map(norm).collect();
            let total: f64 = mags.iter().sum();
            (total > 0.0).then(|| {
                let (mut pu, mut pd) = ([0.0; 3], [0.0; 3]);
                for (a, &w) in mags.iter().enumerate().filter(|(_, &w)| w > 0.0) {
                    for k in 0..3 {
                        pu[k] += w / total * u[3 * a + k];
                        pd[k] += w / total * d_full[3 * a + k];
                    }
                }
                point_estimate(pu, pd, None)
            })
        } else {
            None
        };
        Ok(ErrorEstimate {
            relative,
            correction_norm: dn,
            displacement_norm: un,
            residual_norm: r2.sqrt(),
            load_norm: l2.sqrt(),
            contacts: m,
            indefinite_tangent,
            probe_point,
        })
    }
}

/// a / b, 0 for 0 / 0 (nothing displaced, nothing to correct), infinite for a / 0.
fn ratio(a: f64, b: f64) -> f64 {
    if a == 0.0 {
        0.0
    } else if b > 0.0 {
        a / b
    } else {
        f64::INFINITY
    }
}

fn point_estimate(pu: [f64; 3], pd: [f64; 3], force: Option<([f64; 3], [f64; 3])>) -> ProbePointEstimate {
    let n = |v: [f64; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    ProbePointEstimate {
        displacement: pu,
        correction: pd,
        relative: ratio(n(pd), n([pu[0] + pd[0], pu[1] + pd[1], pu[2] + pd[2]])),
        force: force.map(|f| f.0),
        force_correction: force.map(|f| f.1),
    }
}

fn check_vector(what: &str, v: &[f64], n: usize) -> Result<()> {
    if v.len() != n {
        return Err(Error::Parameter(format!(
            "{what} has length {}, expected 3N = {n} (dof 3a + i)",
            v.len()
        )));
    }
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(Error::Parameter(format!(
            "{what} has a NaN or infinite entry at dof {i}"
        )));
    }
    Ok(())
}

/// The factor of K(u): Cholesky, or LU where K(u) is indefinite.
enum Factor {
    Llt(Llt<usize, f64>),
    // boxed: faer's numeric LU is much larger than a Cholesky factor
    Lu(Box<Lu<usize, f64>>),
}

/// Sparse LU of the free-dof tangent `k_full` (both triangles), for an indefinite K(u).
fn factorise_lu(model: &Model, k_full: &[f64]) -> Result<Lu<usize, f64>> {
    let fp = &model.free;
    let values: Vec<f64> = fp.full_src.iter().map(|&s| k_full[s]).collect();
    // SAFETY: the full free pattern is built sorted, without duplicates, indices in range.
    let sym =
        unsafe { SymbolicSparseColMatRef::new_unchecked(fp.n(), fp.n(), &fp.full_col_ptr, None, &fp.full_row_idx) };
    let symbolic =
        SymbolicLu::try_new(sym).map_err(|e| Error::Singular(format!("symbolic LU of K(u) failed: {e:?}")))?;
    Lu::try_new_with_symbolic(symbolic, SparseColMatRef::new(sym, &values))
        .map_err(|e| Error::Singular(format!("K(u), the tangent at the state, is singular ({e:?})")))
}

/// Cholesky factor of the free-dof lower triangle of the tangent `k_full` (model pattern values).
fn factorise(model: &Model, symbolic: &SymbolicLlt<usize>, k_full: &[f64], what: &str) -> Result<Llt<usize, f64>> {
    let fp = &model.free;
    let values: Vec<f64> = fp.src.iter().map(|&s| k_full[s]).collect();
    // SAFETY: as in `ErrorCheck::new`.
    let sym = unsafe { SymbolicSparseColMatRef::new_unchecked(fp.n(), fp.n(), &fp.col_ptr, None, &fp.row_idx) };
    let mat = SparseColMatRef::new(sym, &values);
    Llt::try_new_with_symbolic(symbolic.clone(), mat, Side::Lower).map_err(|e| {
        Error::Singular(format!(
            "{what} is not positive definite ({e:?}): the supports must remove the rigid motions and the \
             state must not be beyond a limit point"
        ))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::interaction::{Interaction, ProbeContact};
    use crate::material::CompressibleNeoHookean;
    use crate::mesh::TetMesh;
    use crate::params::NewtonParams;
    use crate::solver::Solver;
    use crate::state::State;

    const L: [f64; 3] = [0.04, 0.03, 0.02];

    /// A 4 x 3 x 2 block (soft tissue, E about 3 kPa), bottom face fixed.
    fn block() -> (Arc<Model>, Vec<usize>) {
        let mesh = TetMesh::box_grid([4, 3, 2], L).unwrap();
        let pts = mesh.points().to_vec();
        let fixed: Vec<usize> = (0..pts.len()).filter(|&a| pts[a][2] < 1e-9).collect();
        let material = Arc::new(CompressibleNeoHookean::new(1e3, 1e4).unwrap());
        let model = Model::builder(mesh, material).fix(fixed.clone()).build().unwrap();
        let surface: Vec<usize> = (0..pts.len()).filter(|a| !fixed.contains(a)).collect();
        let mut b: Vec<usize> = model.mesh.boundary_faces().into_iter().flatten().collect();
        b.sort();
        b.dedup();
        let surface = surface.into_iter().filter(|a| b.binary_search(a).is_ok()).collect();
        (Arc::new(model), surface)
    }

    /// Top-centre node of the block.
    fn top_node(model: &Model) -> usize {
        let pts = model.mesh.points();
        (0..pts.len())
            .min_by(|&a, &b| {
                let d = |p: [f64; 3]| (p[0] - L[0] / 2.0).powi(2) + (p[1] - L[1] / 2.0).powi(2) + (p[2] - L[2]).powi(2);
                d(pts[a]).total_cmp(&d(pts[b]))
            })
            .unwrap()
    }

    fn solver() -> Solver {
        Solver::new(NewtonParams {
            rtol: 1e-12,
            max_iterations: 40,
            ..NewtonParams::default()
        })
    }

    /// Converged full solution under a nodal force f at the top node.
    fn solve_force(model: &Model, f: [f64; 3]) -> (Vec<f64>, Vec<f64>) {
        let mut force = vec![0.0; model.n_dofs()];
        let a = top_node(model);
        force[3 * a..3 * a + 3].copy_from_slice(&f);
        let mut st = State::new(model);
        let it = Interaction {
            contact: None,
            force: force.clone(),
        };
        solver().step_quasi_static(model, &mut st, 0.01, &it).unwrap();
        (st.displacement().to_vec(), force)
    }

    /// Converged full solution under a probe pressed `depth` into the top node, the contact
    /// re-frozen at the solution until it is self-consistent (the estimator freezes it there).
    fn solve_probe(model: &Model, surface: &[usize], depth: f64) -> (Vec<f64>, Probe) {
        let a = top_node(model);
        let p0 = model.mesh.points()[a];
        let r = 0.006;
        let probe = Probe {
            position: [p0[0], p0[1], p0[2] + r - depth],
            radius: r,
            stiffness: 200.0,
            tail: None,
        };
        let mut st = State::new(model);
        let mut s = solver();
        for _ in 0..12 {
            let c = ProbeContact::frozen(model, &st, probe, surface).unwrap();
            let it = Interaction {
                contact: Some(c),
                force: Vec::new(),
            };
            // elastic model: the time advanced by each step changes nothing
            s.step_quasi_static(model, &mut st, 0.01, &it).unwrap();
        }
        (st.displacement().to_vec(), probe)
    }

    fn rel(a: &[f64], b: &[f64]) -> f64 {
        let d: f64 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f64>().sqrt();
        d / b.iter().map(|x| x * x).sum::<f64>().sqrt()
    }

    /// u + p with p a smooth perturbation field (zero on the fixed face), scaled to |p| = eps |u|.
    fn perturbed(model: &Model, u: &[f64], eps: f64) -> Vec<f64> {
        let pts = model.mesh.points();
        let mut p: Vec<f64> = (0..u.len())
            .map(|d| {
                let x = pts[d / 3];
                let z = x[2] / L[2];
                z * (1.0 + (d % 3) as f64) * (7.0 * x[0] / L[0] + 3.0 * x[1] / L[1]).sin()
            })
            .collect();
        let s = eps * u.iter().map(|x| x * x).sum::<f64>().sqrt() / p.iter().map(|x| x * x).sum::<f64>().sqrt();
        p.iter_mut().zip(u).for_each(|(x, a)| *x = a + *x * s);
        p
    }

    #[test]
    fn vanishes_at_the_converged_solution_under_a_force() {
        let (model, surface) = block();
        let (u, f) = solve_force(&model, [0.0, 0.0, -0.02]);
        let check = ErrorCheck::new(model.clone(), surface).unwrap();
        let loads = CheckLoads {
            nodal_forces: Some(&f),
            ..Default::default()
        };
        let e = check.estimate(&u, &loads).unwrap();
        assert!(e.displacement_norm > 1e-4, "the force must deform the block: {e:?}");
        assert!(e.relative < 1e-8, "{e:?}");
        let pp = e.probe_point.unwrap();
        assert!(pp.displacement[2] < 0.0 && pp.relative < 1e-8, "{pp:?}");
        // without the force the same state is far from equilibrium: the estimate says so
        let e0 = check.estimate(&u, &CheckLoads::default()).unwrap();
        assert!(e0.relative > 0.5, "{e0:?}");
    }

    #[test]
    fn vanishes_at_the_converged_solution_under_a_probe() {
        let (model, surface) = block();
        let (u, probe) = solve_probe(&model, &surface, 0.002);
        let check = ErrorCheck::new(model.clone(), surface).unwrap();
        let loads = CheckLoads {
            probe: Some(probe),
            ..Default::default()
        };
        let e = check.estimate(&u, &loads).unwrap();
        assert!(e.contacts > 0 && e.displacement_norm > 1e-4, "{e:?}");
        assert!(e.relative < 1e-6, "{e:?}");
        let pp = e.probe_point.unwrap();
        assert!(pp.force.unwrap()[2] > 0.0, "the reaction pushes the probe out: {pp:?}");
    }

    /// Linear regime: the estimate of u* + p is |p| / |u*| to first order, with K_0 and K(u).
    #[test]
    fn equals_the_true_error_for_a_small_perturbation() {
        let (model, surface) = block();
        let check = ErrorCheck::new(model.clone(), surface.clone()).unwrap();
        // force: small load (linear regime), 2 % perturbation
        let (u, f) = solve_force(&model, [0.0, 0.0, -1e-4]);
        let ur = perturbed(&model, &u, 0.02);
        let truth = rel(&ur, &u);
        let loads = CheckLoads {
            nodal_forces: Some(&f),
            ..Default::default()
        };
        for e in [
            check.estimate(&ur, &loads).unwrap(),
            check.estimate_with_tangent(&ur, &loads).unwrap(),
        ] {
            assert!(
                (e.relative - truth).abs() < 0.02 * truth,
                "estimate {} truth {truth}",
                e.relative
            );
        }
        // probe: shallow press (linear regime), the contact's Woodbury terms must carry it
        let (u, probe) = solve_probe(&model, &surface, 0.0002);
        let ur = perturbed(&model, &u, 0.02);
        let truth = rel(&ur, &u);
        let loads = CheckLoads {
            probe: Some(probe),
            ..Default::default()
        };
        let e = check.estimate(&ur, &loads).unwrap();
        assert!(e.contacts > 0);
        assert!(
            (e.relative - truth).abs() < 0.05 * truth,
            "estimate {} truth {truth}",
            e.relative
        );
    }

    /// In the nonlinear regime K(u) is first-order exact, K_0 is not (it overestimates).
    #[test]
    fn tangent_at_the_state_is_exact_under_a_large_force() {
        let (model, surface) = block();
        let check = ErrorCheck::new(model.clone(), surface).unwrap();
        let (u, f) = solve_force(&model, [0.0, 0.0, -0.05]);
        let ur = perturbed(&model, &u, 0.01);
        let truth = rel(&ur, &u);
        let loads = CheckLoads {
            nodal_forces: Some(&f),
            ..Default::default()
        };
        let e = check.estimate_with_tangent(&ur, &loads).unwrap();
        assert!(
            (e.relative - truth).abs() < 0.03 * truth,
            "estimate {} truth {truth}",
            e.relative
        );
        // the modified Newton step (K_0) is further off where the law has stiffened
        let e0 = check.estimate(&ur, &loads).unwrap();
        assert!(
            (e0.relative - truth).abs() > 2.0 * (e.relative - truth).abs(),
            "K_0 {} K(u) {} truth {truth}",
            e0.relative,
            e.relative
        );
    }

    /// The check's contact surface is the runtimes' (contact::touchable_triangles): a tool set
    /// inside the block and through its fixed base is pushed by the free surface, not out through
    /// the base (which would pull it down, into the support), even when the surface list names
    /// the base's nodes.
    #[test]
    fn fixed_faces_are_not_touchable() {
        let (model, _) = block();
        let mut all: Vec<usize> = model.mesh.boundary_faces().into_iter().flatten().collect();
        all.sort();
        all.dedup();
        let check = ErrorCheck::new(model.clone(), all).unwrap();
        let u = vec![0.0; model.n_dofs()];
        let r = 0.006;
        let probe = Probe {
            position: [L[0] / 2.0, L[1] / 2.0, r - 0.001],
            radius: r,
            stiffness: 200.0,
            tail: None,
        };
        let loads = CheckLoads {
            probe: Some(probe),
            ..Default::default()
        };
        let e = check.estimate(&u, &loads).unwrap();
        let f = e.probe_point.and_then(|p| p.force).unwrap();
        assert!(
            e.contacts > 0 && f[2] > 0.0,
            "the reaction must not point into the base: {e:?}"
        );
    }

    #[test]
    fn bad_input_is_an_error() {
        let (model, surface) = block();
        let check = ErrorCheck::new(model.clone(), surface).unwrap();
        let n = model.n_dofs();
        assert!(matches!(
            check.estimate(&[0.0; 3], &CheckLoads::default()),
            Err(Error::Parameter(_))
        ));
        let mut u = vec![0.0; n];
        u[5] = f64::NAN;
        assert!(matches!(
            check.estimate(&u, &CheckLoads::default()),
            Err(Error::Parameter(_))
        ));
        let u = vec![0.0; n];
        let f = vec![0.0; n - 1];
        let loads = CheckLoads {
            nodal_forces: Some(&f),
            ..Default::default()
        };
        assert!(matches!(check.estimate(&u, &loads), Err(Error::Parameter(_))));
        let loads = CheckLoads {
            probe: Some(Probe {
                position: [0.0; 3],
                radius: -1.0,
                stiffness: 1.0,
                tail: None,
            }),
            ..Default::default()
        };
        assert!(matches!(check.estimate(&u, &loads), Err(Error::Parameter(_))));
        assert!(ErrorCheck::new(model.clone(), vec![]).is_err());
        // at rest without load: nothing to correct
        assert_eq!(check.estimate(&u, &CheckLoads::default()).unwrap().relative, 0.0);
        // a free-floating model has no positive definite K_0
        let mesh = TetMesh::box_grid([1, 1, 1], L).unwrap();
        if let Ok(free) = Model::builder(mesh, Arc::new(CompressibleNeoHookean::new(1e3, 1e4).unwrap())).build() {
            assert!(matches!(
                ErrorCheck::new(Arc::new(free), (0..8).collect()),
                Err(Error::Singular(_))
            ));
        }
    }
}
