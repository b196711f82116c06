//! Global energy, internal force and tangent for a displacement field.
//!
//! Stages (inputs => outputs):
//! 1. `anp_nodal`      u => nodal volume ratios J_a and pressures U'(J_a)      (T4ANP only)
//! 2. element pass     u, history => element energy, force, 12 x 12 tangent, scattered by node part
//! 3. node-patch pass  J_a => U''(J_a)/V_a g_a g_a^T on each node patch         (T4ANP only)

use rayon::prelude::*;

use crate::element::tet4::{Mat12, Vec12};
use crate::element::volume::{volume_and_gradient, volume_hessian};
use crate::element::ElementKind;
use crate::error::{Error, Result};
use crate::material::invariants::volumetric_stress_tangent;
use crate::material::{Mat3, VolumetricResponse};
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
    /// Energy of each element (summed in element order, so the total does not depend on the
    /// number of threads).
    pub elem_energy: Vec<f64>,
}

/// Raw pointer that may cross threads: the node-range partition (or, for the T4ANP patch pass,
/// the colouring) guarantees disjoint writes.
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
/// Current positions x = X + u of the four nodes of element `e`.
pub(crate) fn positions(model: &Model, u: &[f64], e: usize) -> [[f64; 3]; 4] {
    let t = model.mesh.tets()[e];
    let p = model.mesh.points();
    t.map(|a| [p[a][0] + u[3 * a], p[a][1] + u[3 * a + 1], p[a][2] + u[3 * a + 2]])
}

/// What one element contributes.
struct ElementOut {
    energy: f64,
    fe: Vec12,
    ke: Option<Mat12>,
    /// Elastic element-part stress S_e.
    stress: Mat3,
    pressure: f64,
    jacobian: f64,
}

fn error_element(e: &Error) -> usize {
    match e {
        Error::Inverted { element, .. } => *element,
        _ => usize::MAX,
    }
}

/// Energy, force and (when `tangent`) tangent of element `e`.
#[inline]
fn element(
    model: &Model,
    u: &[f64],
    e: usize,
    visc: Option<Visc<'_>>,
    nodal_ref: Option<&[VolumetricResponse]>,
    tangent: bool,
    time: f64,
) -> Result<ElementOut> {
    let material = model.material.as_ref();
    let x = positions(model, u, e);
    let geo = &model.geometry[e];
    let f = geo.deformation_gradient(&x);
    let j = f.determinant();
    if !(j > 0.0) || !j.is_finite() {
        return Err(Error::Inverted {
            element: e,
            jacobian: j,
            time,
        });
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
    Ok(ElementOut {
        energy: w,
        fe,
        ke,
        stress: resp.stress,
        pressure,
        jacobian: j,
    })
}

/// Inputs and output pointers of the element pass, shared by the parts.
struct PartContext<'a> {
    u: &'a [f64],
    visc: Option<Visc<'a>>,
    nodal: Option<&'a [VolumetricResponse]>,
    tangent: bool,
    time: f64,
    f: Shared,
    k: Shared,
    se: usize,
    p: Shared,
    j: Shared,
    w: Shared,
}

/// The element pass of one part (see `evaluate`).
fn assemble_part(model: &Model, cx: &PartContext<'_>, part: usize, elems: &[usize]) -> Option<Error> {
    let (lo, hi) = (model.part_nodes[part], model.part_nodes[part + 1]);
    let owned = |a: usize| a >= lo && a < hi;
    for &e in elems {
        let el = match element(model, cx.u, e, cx.visc, cx.nodal, cx.tangent, cx.time) {
            Ok(el) => el,
            Err(err) => return Some(err),
        };
        let t = model.mesh.tets()[e];
        // SAFETY: node ranges of the parts are disjoint, so these force rows, matrix
        // columns (those of the owned column node) and per-element slots (owner of the
        // first node) are written by this part only.
        unsafe {
            for a in 0..4 {
                if owned(t[a]) {
                    for i in 0..3 {
                        cx.f.add(3 * t[a] + i, el.fe[3 * a + i]);
                    }
                }
            }
            if let Some(k) = el.ke {
                let base = &model.elem_base[e];
                let ks = k.as_slice(); // column-major 12 x 12
                for cn in 0..4 {
                    if !owned(t[cn]) {
                        continue;
                    }
                    // Column dof 3 t[cn] + jj of the global matrix holds the rows of
                    // node t[r] as three consecutive entries from base + 3 jj deg.
                    let stride = 3 * model.pattern.deg(t[cn]);
                    for jj in 0..3 {
                        let src = &ks[12 * (3 * cn + jj)..12 * (3 * cn + jj) + 12];
                        for r in 0..4 {
                            let col = base[4 * r + cn] + jj * stride;
                            cx.k.add(col, src[3 * r]);
                            cx.k.add(col + 1, src[3 * r + 1]);
                            cx.k.add(col + 2, src[3 * r + 2]);
                        }
                    }
                }
            }
            if owned(t[0]) {
                *((cx.se as *mut Mat3).add(e)) = el.stress;
                cx.p.set(e, el.pressure);
                cx.j.set(e, el.jacobian);
                cx.w.set(e, el.energy);
            }
        }
    }
    None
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
    out.elem_energy.resize(ne, 0.0);
    let material = model.material.as_ref();

    // Stage 1 (T4ANP): nodal volume ratios and pressures.
    let nodal = if let Some(anp) = &model.anp {
        let cur: Vec<f64> = (0..ne)
            .into_par_iter()
            .map(|e| volume_and_gradient(&positions(model, u, e)).0)
            .collect();
        if let Some(e) = cur.iter().position(|&v| !(v > 0.0)) {
            return Err(Error::Inverted {
                element: e,
                jacobian: cur[e] / model.mesh.volumes()[e],
                time,
            });
        }
        let mut v_nodal = vec![0.0; model.mesh.n_nodes()];
        for (t, v) in model.mesh.tets().iter().zip(&cur) {
            for &a in t {
                v_nodal[a] += v / 4.0;
            }
        }
        let resp: Vec<_> = v_nodal
            .iter()
            .zip(&anp.vol0)
            .map(|(v, v0)| material.volumetric(v / v0))
            .collect();
        Some(resp)
    } else {
        None
    };
    let nodal_ref = nodal.as_deref();

    // Stage 2: element pass. Each part owns a range of nodes and visits, in element order,
    // every element touching them; it writes only its own nodes' force rows and matrix columns
    // (an element straddling two parts is evaluated by both), and the per-element slots of the
    // elements whose first node it owns. No two parts write the same entry, and every entry
    // receives its contributions in element order, whatever the number of parts.
    let f_ptr = Shared(out.f_int.as_mut_ptr());
    let k_ptr = Shared(out.k.as_mut_ptr());
    let se_ptr = out.s_elastic.as_mut_ptr() as usize;
    let p_ptr = Shared(out.pressure.as_mut_ptr());
    let j_ptr = Shared(out.jacobian.as_mut_ptr());
    let w_ptr = Shared(out.elem_energy.as_mut_ptr());
    let parts = &model.elem_parts;
    let cx = PartContext {
        u,
        visc,
        nodal: nodal_ref,
        tangent,
        time,
        f: f_ptr,
        k: k_ptr,
        se: se_ptr,
        p: p_ptr,
        j: j_ptr,
        w: w_ptr,
    };
    let first_error: Option<Error> = parts
        .par_iter()
        .enumerate()
        .map(|(part, elems)| -> Option<Error> { assemble_part(model, &cx, part, elems) })
        .reduce(
            || None,
            |a, b| match (a, b) {
                // Report the lowest-numbered failing element, as a sequential loop would.
                (Some(x), Some(y)) => Some(if error_element(&x) <= error_element(&y) { x } else { y }),
                (x, y) => x.or(y),
            },
        );
    if let Some(err) = first_error {
        return Err(err);
    }
    let mut energy: f64 = out.elem_energy.iter().sum();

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
