//! Global energy, internal force and tangent for a displacement field.
//!
//! Stages (inputs => outputs):
//! 1. `anp_nodal`      u => nodal volume ratios J_a and pressures U'(J_a)      (T4ANP only)
//! 2. element pass     u, history => element energy, force, 12 x 12 tangent, scattered by colour
//! 3. node-patch pass  J_a => U''(J_a)/V_a g_a g_a^T on each node patch         (T4ANP only)

use rayon::prelude::*;

use crate::element::tet4::{Mat12, Vec12};
use crate::element::volume::{volume_and_gradient, volume_hessian};
use crate::element::ElementKind;
use crate::error::{Error, Result};
use crate::material::invariants::volumetric_stress_tangent;
use crate::material::Mat3;
use crate::model::Model;

/// The viscoelastic step data: S = gamma S_e + S_hist, D = gamma D_e (see `viscous::prony`).
#[derive(Clone, Copy)]
pub(crate) struct Visc<'a> {
    pub gamma: f64,
    /// Per element history stress.
    pub s_hist: &'a [Mat3],
}

/// Output buffers of one evaluation, reused across Newton iterations.
#[derive(Debug, Clone, Default)]
pub(crate) struct Evaluation {
    /// Energy [J]: sum_e V_e W_e + volumetric energy for the elastic law; with QLV the step
    /// potential sum_e V_e (gamma W_e + S_hist : E) + volumetric energy.
    pub energy: f64,
    /// Internal force (3N) [N].
    pub f_int: Vec<f64>,
    /// Tangent values on the model's pattern (empty when not requested).
    pub k: Vec<f64>,
    /// Elastic element-part stress S_e per element (for the QLV update) [Pa].
    pub s_elastic: Vec<Mat3>,
    /// Element pressure used for the volumetric stress (U'(J_e), or the patch average for T4ANP).
    pub pressure: Vec<f64>,
    /// Element volume ratio J_e.
    pub jacobian: Vec<f64>,
}

/// Raw pointer that may cross threads: the colouring guarantees disjoint writes.
#[derive(Clone, Copy)]
struct Shared(*mut f64);
unsafe impl Send for Shared {}
unsafe impl Sync for Shared {}
impl Shared {
    /// # Safety
    /// Callers write index `i` from one thread at a time (guaranteed by the colouring).
    #[inline]
    unsafe fn add(self, i: usize, v: f64) {
        *self.0.add(i) += v;
    }
    /// # Safety
    /// As `add`.
    #[inline]
    unsafe fn set(self, i: usize, v: f64) {
        *self.0.add(i) = v;
    }
}

#[inline]
fn positions(model: &Model, u: &[f64], e: usize) -> [[f64; 3]; 4] {
    let t = model.mesh.tets()[e];
    let p = model.mesh.points();
    t.map(|a| [p[a][0] + u[3 * a], p[a][1] + u[3 * a + 1], p[a][2] + u[3 * a + 2]])
}

/// Evaluates energy, internal force, optionally the tangent, for displacements `u`.
/// Fails with `Error::Inverted` on the first element (or nodal patch) with J <= 0.
pub(crate) fn evaluate(
    model: &Model,
    u: &[f64],
    visc: Option<Visc<'_>>,
    tangent: bool,
    time: f64,
    out: &mut Evaluation,
) -> Result<()> {
    let ne = model.mesh.n_tets();
    let ndof = model.n_dofs();
    out.f_int.clear();
    out.f_int.resize(ndof, 0.0);
    if tangent {
        out.k.clear();
        out.k.resize(model.pattern.nnz(), 0.0);
    }
    out.s_elastic.resize(ne, Mat3::zeros());
    out.pressure.resize(ne, 0.0);
    out.jacobian.resize(ne, 0.0);
    let material = model.material.as_ref();

    // Stage 1 (T4ANP): nodal volume ratios and pressures.
    let nodal = if let Some(anp) = &model.anp {
        let cur: Vec<f64> = (0..ne)
            .into_par_iter()
            .map(|e| volume_and_gradient(&positions(model, u, e)).0)
            .collect();
        if let Some(e) = cur.iter().position(|&v| !(v > 0.0)) {
            return Err(Error::Inverted { element: e, jacobian: cur[e] / model.mesh.volumes()[e], time });
        }
        let mut v_nodal = vec![0.0; model.mesh.n_nodes()];
        for (t, v) in model.mesh.tets().iter().zip(&cur) {
            for &a in t {
                v_nodal[a] += v / 4.0;
            }
        }
        let resp: Vec<_> = v_nodal.iter().zip(&anp.vol0).map(|(v, v0)| material.volumetric(v / v0)).collect();
        Some(resp)
    } else {
        None
    };
    let nodal_ref = nodal.as_deref();

    // Stage 2: element pass, colour by colour.
    let f_ptr = Shared(out.f_int.as_mut_ptr());
    let k_ptr = Shared(out.k.as_mut_ptr());
    let se_ptr = out.s_elastic.as_mut_ptr() as usize;
    let p_ptr = Shared(out.pressure.as_mut_ptr());
    let j_ptr = Shared(out.jacobian.as_mut_ptr());
    let mut energy = 0.0;
    for group in &model.elem_colours {
        let result: Result<f64> = group
            .par_iter()
            .map(|&e| -> Result<f64> {
                let x = positions(model, u, e);
                let geo = &model.geometry[e];
                let f = geo.deformation_gradient(&x);
                let j = f.determinant();
                if !(j > 0.0) || !j.is_finite() {
                    return Err(Error::Inverted { element: e, jacobian: j, time });
                }
                let c = f.transpose() * f;
                let resp = material.element_part(&c);
                // With QLV the element part acts through the step potential
                // gamma W_e(C) + S_hist : E, whose gradient is the viscous stress (and which is
                // the relaxed energy g_inf W_e for the long-term limit).
                let (mut w, mut s, mut d) = match visc {
                    Some(v) => {
                        let green = (c - Mat3::identity()) * 0.5;
                        let w = geo.vol0 * (v.gamma * resp.energy + v.s_hist[e].component_mul(&green).sum());
                        (w, resp.stress * v.gamma + v.s_hist[e], resp.tangent * v.gamma)
                    }
                    None => (geo.vol0 * resp.energy, resp.stress, resp.tangent),
                };
                let pressure;
                let mut extra: Option<(f64, Vec12, Option<Mat12>)> = None;
                match model.element {
                    ElementKind::Tet4 => {
                        let vol = material.volumetric(j);
                        w += geo.vol0 * vol.energy;
                        let (sv, dv) = volumetric_stress_tangent(&c, j, vol.first, vol.second);
                        s += sv;
                        d += dv;
                        pressure = vol.first;
                    }
                    ElementKind::Tet4Anp => {
                        let nr = nodal_ref.expect("nodal data for T4ANP");
                        let t = model.mesh.tets()[e];
                        pressure = t.iter().map(|&a| nr[a].first).sum::<f64>() / 4.0;
                        // Volumetric energy is nodal (added below); here only the element-local
                        // part of its derivatives: p_e dv_e/dx and p_e d^2 v_e/dx^2.
                        let (_, g) = volume_and_gradient(&x);
                        let h = tangent.then(|| volume_hessian(&x) * pressure);
                        extra = Some((pressure, g * pressure, h));
                    }
                }
                let (mut fe, ke) = geo.force_and_tangent(&f, &s, tangent.then_some(&d));
                let mut ke = ke;
                if let Some((_, fv, hv)) = extra {
                    fe += fv;
                    if let (Some(k), Some(h)) = (ke.as_mut(), hv) {
                        *k += h;
                    }
                }
                let t = model.mesh.tets()[e];
                // SAFETY: elements of one colour share no node, so these dofs, matrix columns and
                // per-element slots are written by this thread only.
                unsafe {
                    for a in 0..4 {
                        for i in 0..3 {
                            f_ptr.add(3 * t[a] + i, fe[3 * a + i]);
                        }
                    }
                    if let Some(k) = ke {
                        let base = &model.elem_base[e];
                        for r in 0..4 {
                            for cn in 0..4 {
                                let b0 = base[4 * r + cn];
                                let deg = model.pattern.deg(t[cn]);
                                for jj in 0..3 {
                                    let col = b0 + 3 * jj * deg;
                                    for ii in 0..3 {
                                        k_ptr.add(col + ii, k[(3 * r + ii, 3 * cn + jj)]);
                                    }
                                }
                            }
                        }
                    }
                    *((se_ptr as *mut Mat3).add(e)) = resp.stress;
                    p_ptr.set(e, pressure);
                    j_ptr.set(e, j);
                }
                Ok(w)
            })
            .try_reduce(|| 0.0, |a, b| Ok(a + b));
        energy += result?;
    }

    // Stage 3 (T4ANP): nodal volumetric energy and the patch coupling U''/V_a g_a g_a^T.
    if let (Some(anp), Some(nr)) = (&model.anp, nodal_ref) {
        energy += nr.iter().zip(&anp.vol0).map(|(r, v0)| v0 * r.energy).sum::<f64>();
        if tangent {
            for group in &anp.node_colours {
                group.par_iter().for_each_init(Vec::new, |g, &a| {
                    let patch = &anp.patch[anp.patch_ptr[a]..anp.patch_ptr[a + 1]];
                    let p = patch.len();
                    g.clear();
                    g.resize(3 * p, 0.0);
                    // g_a = dv_a/dx = sum_{e∋a} (1/4) dv_e/dx over the patch dofs.
                    for &e in &anp.elems[anp.elem_ptr[a]..anp.elem_ptr[a + 1]] {
                        let (_, ge) = volume_and_gradient(&positions(model, u, e));
                        for (ln, &node) in model.mesh.tets()[e].iter().enumerate() {
                            let slot = patch.binary_search(&node).expect("node in its patch");
                            for i in 0..3 {
                                g[3 * slot + i] += 0.25 * ge[3 * ln + i];
                            }
                        }
                    }
                    let coef = nr[a].second / anp.vol0[a];
                    let bases = &anp.pair_base[anp.pair_ptr[a]..anp.pair_ptr[a + 1]];
                    for (r, _) in patch.iter().enumerate() {
                        for (cn, &cnode) in patch.iter().enumerate() {
                            let b0 = bases[r * p + cn];
                            let deg = model.pattern.deg(cnode);
                            for jj in 0..3 {
                                let gc = coef * g[3 * cn + jj];
                                let col = b0 + 3 * jj * deg;
                                for ii in 0..3 {
                                    // SAFETY: nodes of one colour have disjoint patches, hence
                                    // disjoint matrix columns.
                                    unsafe { k_ptr.add(col + ii, g[3 * r + ii] * gc) };
                                }
                            }
                        }
                    }
                });
            }
        }
    }
    out.energy = energy;
    Ok(())
}
