//! Global energy, internal force and tangent for a displacement field.
//!
//! Stages (inputs => outputs):
//! 1. `anp_nodal`      u => nodal volume ratios J_a and pressures U'(J_a)      (T4ANP only)
//! 2. element pass     u, history => element energy, force, 12 x 12 tangent, scattered by node part
//! 3. node-patch pass  J_a => U''(J_a)/V_a g_a g_a^T on each node patch         (T4ANP only)

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::Instant;

use rayon::prelude::*;

use crate::assembly::batch::{ElementBatch, Lanes, LANES};
use crate::element::tet4::{element_matrix_of, ElementMatrix, Mat12, SpatialResponse, Vec12};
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
    /// Tangent values on the model's pattern (empty when not requested); for a T4ANP solver
    /// form ([`evaluate_split`]) the element part K_e on `AnpData::elem_pattern`.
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
    /// Whether the element pass ran on several threads (see `PassTuner`).
    pub parallel: bool,
    /// T4ANP: current volume v_e and its gradient dv_e/dx (node-major) of each element, from
    /// stage 1, reused by the node-patch pass.
    pub vol_grad: Vec<(f64, [f64; 12])>,
    /// T4ANP with the tangent: the rows g_a = dv_a/dx of the constraint gradient G over each
    /// node's patch dofs (3 per patch node, `AnpData::patch` order, row a from 3 patch_ptr[a]).
    pub anp_g: Vec<f64>,
    /// T4ANP with the tangent: D_a = U''(J_a)/V_a of each node [Pa/m^3].
    pub anp_d: Vec<f64>,
    /// Whether `k` leaves out the T4ANP patch coupling G^T D G (set by [`evaluate_split`]):
    /// the tangent is then k + G^T D G, with k on `AnpData::elem_pattern`.
    pub anp_split: bool,
}

/// Chooses, by measurement, whether the element pass runs its parts on rayon's threads or one
/// after another on the calling thread. On a machine whose cores are busy with other work a
/// static split over threads waits for the slowest (descheduled) thread and idle rayon workers
/// spin against the caller's sequential factorisation, so two threads can be slower than one.
/// The tuner keeps a moving average of the time per element of each mode, uses the faster, and
/// re-measures the other every [`PassTuner::PROBE_EVERY`] passes, so it follows the load.
/// Results do not depend on the choice (each matrix entry and force row is written by one part,
/// in element order, whichever thread runs it). `RAYON_NUM_THREADS=1` means sequential;
/// `VISCERA_ASSEMBLY_PARALLEL=always` or `never` overrides the measurement (for benchmarks).
pub(crate) struct PassTuner {
    /// Moving averages [s per element] as f64 bits, parallel then sequential; 0: not measured.
    cost: [AtomicU64; 2],
    passes: AtomicUsize,
}

/// The process-wide tuner (the load it measures is the machine's).
pub(crate) static TUNER: PassTuner = PassTuner {
    cost: [AtomicU64::new(0), AtomicU64::new(0)],
    passes: AtomicUsize::new(0),
};

impl PassTuner {
    /// Every this many passes the slower mode is measured again.
    const PROBE_EVERY: usize = 16;
    /// Weight of the newest measurement in the moving average.
    const WEIGHT: f64 = 0.3;

    /// Whether the next pass over `n_parts` parts should run in parallel.
    pub(crate) fn parallel(&self, n_parts: usize) -> bool {
        if n_parts < 2 || rayon::current_num_threads() < 2 {
            return false;
        }
        static FORCED: std::sync::OnceLock<Option<bool>> = std::sync::OnceLock::new();
        let forced = FORCED.get_or_init(|| match std::env::var("VISCERA_ASSEMBLY_PARALLEL").as_deref() {
            Ok("always") => Some(true),
            Ok("never") => Some(false),
            _ => None,
        });
        if let Some(f) = forced {
            return *f;
        }
        self.decide()
    }

    /// The measured rule behind [`PassTuner::parallel`]: parallel first, then one sequential
    /// pass, then whichever mode has the smaller moving average of its time per element, except
    /// that every [`PassTuner::PROBE_EVERY`]-th pass runs the other one to follow the load. So
    /// at most one pass in `PROBE_EVERY` runs in the slower mode, and a mode that became slower
    /// (two threads on a machine whose other core got busy) is left at the next pass after its
    /// average crosses the other's.
    fn decide(&self) -> bool {
        let k = self.passes.fetch_add(1, Ordering::Relaxed);
        let par = f64::from_bits(self.cost[0].load(Ordering::Relaxed));
        let seq = f64::from_bits(self.cost[1].load(Ordering::Relaxed));
        if par == 0.0 {
            return true;
        }
        if seq == 0.0 {
            return false;
        }
        let faster_par = par <= seq;
        if k % Self::PROBE_EVERY == Self::PROBE_EVERY - 1 {
            !faster_par
        } else {
            faster_par
        }
    }

    /// Records the measured time per element of a pass.
    pub(crate) fn record(&self, parallel: bool, n_parts: usize, seconds_per_element: f64) {
        if n_parts < 2 || !(seconds_per_element > 0.0) {
            return;
        }
        let slot = &self.cost[usize::from(!parallel)];
        let old = f64::from_bits(slot.load(Ordering::Relaxed));
        let new = if old == 0.0 {
            seconds_per_element
        } else {
            old + Self::WEIGHT * (seconds_per_element - old)
        };
        slot.store(new.to_bits(), Ordering::Relaxed);
    }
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

/// What one element contributes (its tangent goes to a caller's [`ElementMatrix`]).
struct ElementOut {
    energy: f64,
    fe: [f64; 12],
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

/// Energy, force and (when `k` is given) tangent blocks of element `e`: the spatial-form kernel
/// for laws in I1 and I3 (`Hyperelastic::energy_i1_i3`), the Voigt-form kernel otherwise.
#[inline(always)]
fn element(
    model: &Model,
    u: &[f64],
    e: usize,
    visc: Option<Visc<'_>>,
    nodal_ref: Option<&[VolumetricResponse]>,
    k: Option<&mut ElementMatrix>,
    time: f64,
) -> Result<ElementOut> {
    let x = positions(model, u, e);
    let geo = &model.geometry[e];
    let f = geo.deformation_gradient(&x);
    // Cofactor matrix cof = dJ/dF = J F^-T.
    let cof = Mat3::new(
        f[(1, 1)] * f[(2, 2)] - f[(1, 2)] * f[(2, 1)],
        f[(1, 2)] * f[(2, 0)] - f[(1, 0)] * f[(2, 2)],
        f[(1, 0)] * f[(2, 1)] - f[(1, 1)] * f[(2, 0)],
        f[(0, 2)] * f[(2, 1)] - f[(0, 1)] * f[(2, 2)],
        f[(0, 0)] * f[(2, 2)] - f[(0, 2)] * f[(2, 0)],
        f[(0, 1)] * f[(2, 0)] - f[(0, 0)] * f[(2, 1)],
        f[(0, 1)] * f[(1, 2)] - f[(0, 2)] * f[(1, 1)],
        f[(0, 2)] * f[(1, 0)] - f[(0, 0)] * f[(1, 2)],
        f[(0, 0)] * f[(1, 1)] - f[(0, 1)] * f[(1, 0)],
    );
    let j = f[(0, 0)] * cof[(0, 0)] + f[(0, 1)] * cof[(0, 1)] + f[(0, 2)] * cof[(0, 2)];
    if !(j > 0.0) || !j.is_finite() {
        return Err(Error::Inverted {
            element: e,
            jacobian: j,
            time,
        });
    }
    let material = model.material.as_ref();
    let i3 = j * j;
    let Some(psi) = material.energy_i1_i3(f.norm_squared(), i3) else {
        return element_voigt(model, e, &x, &f, j, visc, nodal_ref, k);
    };
    let [p1, p3] = psi.first;
    let [[p11, p13], [_, p33]] = psi.second;
    // C^-1 = F^-1 F^-T = cof^T cof / J^2; the elastic element-part stress S_e = 2 dPsi/dC.
    let c_inv = cof.tr_mul(&cof) / i3;
    let stress = Mat3::from_diagonal_element(2.0 * p1) + c_inv * (2.0 * p3 * i3);
    let (gamma, s_hist) = match visc {
        Some(v) => (v.gamma, Some(&v.s_hist[e])),
        None => (1.0, None),
    };
    let mut w = gamma * psi.value;
    if let Some(sh) = s_hist {
        // Step potential gamma W_e + S_hist : E (see `element_voigt`).
        let green = (f.tr_mul(&f) - Mat3::identity()) * 0.5;
        w += sh.component_mul(&green).sum();
    }
    // Kirchhoff pressure p = J U'(J) and q = J^2 U''(J) of the element's own volumetric energy
    // (T4); for T4ANP the element carries only p_e dv_e/dx and p_e d^2v_e/dx^2 with the patch
    // average p_e, i.e. p = J p_e and q = 0 (the nodal energy and its U'' part are stage 3).
    let (pressure, p, q) = match model.element {
        ElementKind::Tet4 => {
            let vol = material.volumetric(j);
            w += vol.energy;
            (vol.first, j * vol.first, i3 * vol.second)
        }
        ElementKind::Tet4Anp => {
            let nr = nodal_ref.expect("nodal data for T4ANP");
            let t = model.mesh.tets()[e];
            let pe = t.iter().map(|&a| nr[a].first).sum::<f64>() / 4.0;
            (pe, j * pe, 0.0)
        }
    };
    let resp = SpatialResponse {
        psi1: gamma * p1,
        tau: 2.0 * gamma * p3 * i3 + p,
        c_uu: 4.0 * gamma * p11,
        c_uw: 4.0 * gamma * p13 * i3,
        c_ww: 4.0 * gamma * (p33 * i3 + p3) * i3 + p + q,
    };
    let mut fe = [0.0; 12];
    geo.spatial_force_and_tangent(&f, &cof, j, &resp, s_hist, &mut fe, k);
    Ok(ElementOut {
        energy: geo.vol0 * w,
        fe,
        stress,
        pressure,
        jacobian: j,
    })
}

/// The Voigt-form element kernel: any law through `Hyperelastic::element_part`
/// (S_e, D_e as 3 x 3 and 6 x 6 matrices) and `Tet4Geometry::force_and_tangent`.
#[allow(clippy::too_many_arguments)]
fn element_voigt(
    model: &Model,
    e: usize,
    x: &[[f64; 3]; 4],
    f: &Mat3,
    j: f64,
    visc: Option<Visc<'_>>,
    nodal_ref: Option<&[VolumetricResponse]>,
    k: Option<&mut ElementMatrix>,
) -> Result<ElementOut> {
    let material = model.material.as_ref();
    let geo = &model.geometry[e];
    let tangent = k.is_some();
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
            let (_, g) = volume_and_gradient(x);
            let h = tangent.then(|| volume_hessian(x) * pressure);
            extra = Some((pressure, g * pressure, h));
        }
    }
    let (mut fe, ke) = geo.force_and_tangent(f, &s, tangent.then_some(&d));
    let mut ke = ke;
    if let Some((_, fv, hv)) = extra {
        fe += fv;
        if let (Some(k), Some(h)) = (ke.as_mut(), hv) {
            *k += h;
        }
    }
    if let (Some(out), Some(km)) = (k, ke.as_ref()) {
        *out = element_matrix_of(km);
    }
    let mut fa = [0.0; 12];
    fa.copy_from_slice(fe.as_slice());
    Ok(ElementOut {
        energy: w,
        fe: fa,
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
    /// Whether the element pass uses the batched spatial kernel (`assembly::batch`): laws in
    /// I1 and I3 only.
    batched: bool,
    /// Where the tangent is written: per element the block bases of its 16 node pairs, and the
    /// node pointer of their pattern (the model pattern, or the element part's own 1-ring
    /// pattern for a T4ANP solver form).
    base: &'a [[usize; 16]],
    pattern_ptr: &'a [usize],
    f: Shared,
    k: Shared,
    se: usize,
    p: Shared,
    j: Shared,
    w: Shared,
}

/// The element pass of one part (see `evaluate`), compiled for AVX2 when the CPU has it (the
/// element kernels are written as 4-wide loops over the column node). Results are identical on
/// both paths: no fused multiply-adds, no reassociation.
fn assemble_part(model: &Model, cx: &PartContext<'_>, part: usize, elems: &[usize]) -> Option<Error> {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2 (checked just above).
        return unsafe { assemble_part_avx2(model, cx, part, elems) };
    }
    assemble_part_body(model, cx, part, elems)
}

/// [`assemble_part_body`] compiled with AVX2.
///
/// # Safety
/// Only call on a CPU with AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn assemble_part_avx2(model: &Model, cx: &PartContext<'_>, part: usize, elems: &[usize]) -> Option<Error> {
    assemble_part_body(model, cx, part, elems)
}

/// The per-element results besides force and tangent, stored in the element slots.
struct ElementOutputs {
    stress: Mat3,
    pressure: f64,
    jacobian: f64,
    energy: f64,
}

/// Adds element `e`'s force `fe(a, i)` (dof i of local node a) and, if the tangent is wanted, its
/// matrix `k(r, i, jj, cn)` = K(3r + i, 3cn + jj) into the part's owned rows and columns of the
/// global CSR values, and stores its per-element outputs: the one scatter of both the per-element
/// and the batched kernels.
///
/// # Safety
/// `owned` must be the node range of this part; node ranges of the parts are disjoint, so the
/// force rows, matrix columns (those of the owned column node) and per-element slots (owner of
/// the first node) written here are written by this part only.
#[inline(always)]
unsafe fn scatter_element(
    model: &Model,
    cx: &PartContext<'_>,
    e: usize,
    owned: impl Fn(usize) -> bool,
    fe: impl Fn(usize, usize) -> f64,
    k: impl Fn(usize, usize, usize, usize) -> f64,
    outputs: &ElementOutputs,
) {
    let t = model.mesh.tets()[e];
    let ptr = cx.pattern_ptr;
    for a in 0..4 {
        if owned(t[a]) {
            for i in 0..3 {
                cx.f.add(3 * t[a] + i, fe(a, i));
            }
        }
    }
    if cx.tangent {
        let base = &cx.base[e];
        for cn in 0..4 {
            if !owned(t[cn]) {
                continue;
            }
            // Column dof 3 t[cn] + jj of the global matrix holds the rows of node t[r] as three
            // consecutive entries from base + 3 jj deg.
            let stride = 3 * (ptr[t[cn] + 1] - ptr[t[cn]]);
            for r in 0..4 {
                let b0 = base[4 * r + cn];
                for jj in 0..3 {
                    let col = b0 + jj * stride;
                    cx.k.add(col, k(r, 0, jj, cn));
                    cx.k.add(col + 1, k(r, 1, jj, cn));
                    cx.k.add(col + 2, k(r, 2, jj, cn));
                }
            }
        }
    }
    if owned(t[0]) {
        *((cx.se as *mut Mat3).add(e)) = outputs.stress;
        cx.p.set(e, outputs.pressure);
        cx.j.set(e, outputs.jacobian);
        cx.w.set(e, outputs.energy);
    }
}

#[inline(always)]
fn assemble_part_body(model: &Model, cx: &PartContext<'_>, part: usize, elems: &[usize]) -> Option<Error> {
    if cx.batched {
        return assemble_part_batched(model, cx, part);
    }
    let (lo, hi) = (model.part_nodes[part], model.part_nodes[part + 1]);
    let owned = |a: usize| a >= lo && a < hi;
    let mut km: ElementMatrix = [[[[0.0; 4]; 3]; 3]; 4];
    for &e in elems {
        let el = match element(
            model,
            cx.u,
            e,
            cx.visc,
            cx.nodal,
            cx.tangent.then_some(&mut km),
            cx.time,
        ) {
            Ok(el) => el,
            Err(err) => return Some(err),
        };
        let outputs = ElementOutputs {
            stress: el.stress,
            pressure: el.pressure,
            jacobian: el.jacobian,
            energy: el.energy,
        };
        // SAFETY: node ranges of the parts are disjoint (see `scatter_element`).
        unsafe {
            scatter_element(
                model,
                cx,
                e,
                owned,
                |a, i| el.fe[3 * a + i],
                |r, i, jj, cn| km[r][i][jj][cn],
                &outputs,
            );
        }
    }
    None
}

/// What one batch of elements contributes, lane by lane (see `assembly::batch`).
struct BatchOut {
    /// fe[a][i][l]: force on dof i of node a of lane l's element.
    fe: [[Lanes; 3]; 4],
    /// k[a][i][jj][b][l] = K(3a + i, 3b + jj) of lane l's element (the [`ElementMatrix`] layout
    /// with lanes innermost); only the upper blocks b >= a are written.
    k: [[[[Lanes; 4]; 3]; 3]; 4],
    energy: Lanes,
    pressure: Lanes,
    jacobian: Lanes,
    /// Elastic element-part stress S_e.
    stress: [Mat3; LANES],
}

/// `lanes!(l => expr)`: the array of `expr` for l = 0..LANES, one lane-wise step (a plain loop,
/// which the compiler turns into one vector instruction; closures were not inlined).
macro_rules! lanes {
    ($l:ident => $e:expr) => {{
        let mut r: Lanes = [0.0; LANES];
        for $l in 0..LANES {
            r[$l] = $e;
        }
        r
    }};
}

/// The spatial-form kernel of [`element`] for the [`LANES`] elements of a batch: each lane
/// repeats the scalar kernel's operations in the same order (see `assembly::batch`).
#[inline(always)]
fn element_batch(model: &Model, cx: &PartContext<'_>, b: &ElementBatch, out: &mut BatchOut) -> Result<()> {
    let tets = model.mesh.tets();
    let pts = model.mesh.points();
    let u = cx.u;
    // Current positions, lanes innermost.
    let mut x = [[[0.0f64; LANES]; 3]; 4];
    for l in 0..LANES {
        let t = tets[b.elems[l]];
        for a in 0..4 {
            let (pa, ua) = (&pts[t[a]], &u[3 * t[a]..3 * t[a] + 3]);
            for i in 0..3 {
                x[a][i][l] = pa[i] + ua[i];
            }
        }
    }
    let g = &b.grad;
    // F = sum_a x_a ⊗ dN_a/dX.
    let mut f = [[[0.0f64; LANES]; 3]; 3];
    for a in 0..4 {
        for i in 0..3 {
            for k in 0..3 {
                for l in 0..LANES {
                    f[i][k][l] += x[a][i][l] * g[a][k][l];
                }
            }
        }
    }
    // Cofactor matrix cof = J F^-T and J = det F.
    macro_rules! c {
        (($p0:expr, $p1:expr), ($q0:expr, $q1:expr), ($r0:expr, $r1:expr), ($s0:expr, $s1:expr)) => {
            lanes!(l => f[$p0][$p1][l] * f[$q0][$q1][l] - f[$r0][$r1][l] * f[$s0][$s1][l])
        };
    }
    let cof = [
        [
            c!((1, 1), (2, 2), (1, 2), (2, 1)),
            c!((1, 2), (2, 0), (1, 0), (2, 2)),
            c!((1, 0), (2, 1), (1, 1), (2, 0)),
        ],
        [
            c!((0, 2), (2, 1), (0, 1), (2, 2)),
            c!((0, 0), (2, 2), (0, 2), (2, 0)),
            c!((0, 1), (2, 0), (0, 0), (2, 1)),
        ],
        [
            c!((0, 1), (1, 2), (0, 2), (1, 1)),
            c!((0, 2), (1, 0), (0, 0), (1, 2)),
            c!((0, 0), (1, 1), (0, 1), (1, 0)),
        ],
    ];
    let j = lanes!(l => f[0][0][l] * cof[0][0][l] + f[0][1][l] * cof[0][1][l] + f[0][2][l] * cof[0][2][l]);
    // One test for the four lanes (the usual case), then the first bad lane of the batch.
    let bad = lanes!(l => if j[l] > 0.0 && j[l].is_finite() { 0.0 } else { 1.0 });
    for l in 0..if bad.iter().sum::<f64>() > 0.0 { b.len } else { 0 } {
        if !(j[l] > 0.0) || !j[l].is_finite() {
            return Err(Error::Inverted {
                element: b.elems[l],
                jacobian: j[l],
                time: cx.time,
            });
        }
    }
    // The material law, one call for the four lanes (`Hyperelastic::energy_i1_i3_lanes`).
    let material = model.material.as_ref();
    let (gamma, visc) = match cx.visc {
        Some(v) => (v.gamma, Some(v.s_hist)),
        None => (1.0, None),
    };
    // I1 = |F|^2 (column-major sum, as `Mat3::norm_squared`) and I3 = J^2.
    let i1 = lanes!(l => {
        let mut s = 0.0;
        for q in 0..3 {
            for p in 0..3 {
                s += f[p][q][l] * f[p][q][l];
            }
        }
        s
    });
    let i3 = lanes!(l => j[l] * j[l]);
    let Some(psi) = material.energy_i1_i3_lanes(&i1, &i3) else {
        return Err(Error::Material(format!(
            "law {} gave its I1, I3 form at the reference state but not at element {}: \
             energy_i1_i3 must be defined everywhere or nowhere",
            material.name(),
            b.elems[0]
        )));
    };
    let p1 = lanes!(l => psi[l].first[0]);
    let p3 = lanes!(l => psi[l].first[1]);
    // C^-1 = cof^T cof / J^2; the elastic element-part stress S_e = 2 dPsi/dC.
    let two_p1 = lanes!(l => 2.0 * p1[l]);
    let two_p3_i3 = lanes!(l => 2.0 * p3[l] * i3[l]);
    for p in 0..3 {
        for q in 0..3 {
            let s = lanes!(l => {
                let c_inv = (cof[0][p][l] * cof[0][q][l] + cof[1][p][l] * cof[1][q][l] + cof[2][p][l] * cof[2][q][l])
                    / i3[l];
                let d = if p == q { two_p1[l] } else { 0.0 };
                d + c_inv * two_p3_i3[l]
            });
            for l in 0..LANES {
                out.stress[l][(p, q)] = s[l];
            }
        }
    }
    let mut w = lanes!(l => gamma * psi[l].value);
    let mut sh = [[[0.0f64; LANES]; 3]; 3];
    if let Some(s_hist) = visc {
        for l in 0..LANES {
            let shl = &s_hist[b.elems[l]];
            let fl = Mat3::from_fn(|p, q| f[p][q][l]);
            let green = (fl.tr_mul(&fl) - Mat3::identity()) * 0.5;
            w[l] += shl.component_mul(&green).sum();
            for p in 0..3 {
                for q in 0..3 {
                    sh[p][q][l] = shl[(p, q)];
                }
            }
        }
    }
    // Kirchhoff pressure p = J U'(J) and q = J^2 U''(J) (see `element`).
    let (pressure, p, q) = match model.element {
        ElementKind::Tet4 => {
            let vol = material.volumetric_lanes(&j);
            for l in 0..LANES {
                w[l] += vol[l].energy;
            }
            let first = lanes!(l => vol[l].first);
            (first, lanes!(l => j[l] * first[l]), lanes!(l => i3[l] * vol[l].second))
        }
        ElementKind::Tet4Anp => {
            let nr = cx.nodal.expect("nodal data for T4ANP");
            let pe = lanes!(l => tets[b.elems[l]].iter().map(|&a| nr[a].first).sum::<f64>() / 4.0);
            (pe, lanes!(l => j[l] * pe[l]), [0.0; LANES])
        }
    };
    out.energy = lanes!(l => b.vol0[l] * w[l]);
    out.pressure = pressure;
    out.jacobian = j;
    let psi1 = lanes!(l => gamma * p1[l]);
    let tau = lanes!(l => 2.0 * gamma * p3[l] * i3[l] + p[l]);
    let c_uu = lanes!(l => 4.0 * gamma * psi[l].second[0][0]);
    let c_uw = lanes!(l => 4.0 * gamma * psi[l].second[0][1] * i3[l]);
    let c_ww = lanes!(l => 4.0 * gamma * (psi[l].second[1][1] * i3[l] + p3[l]) * i3[l] + p[l] + q[l]);
    // `Tet4Geometry::spatial_force_and_tangent`, lanes innermost.
    let v0 = &b.vol0;
    let inv_j = lanes!(l => 1.0 / j[l]);
    let mut uu = [[[0.0f64; LANES]; 3]; 4];
    let mut ww = [[[0.0f64; LANES]; 3]; 4];
    for a in 0..4 {
        for i in 0..3 {
            uu[a][i] = lanes!(l => f[i][0][l] * g[a][0][l] + f[i][1][l] * g[a][1][l] + f[i][2][l] * g[a][2][l]);
            ww[a][i] = lanes!(l => {
                (cof[i][0][l] * g[a][0][l] + cof[i][1][l] * g[a][1][l] + cof[i][2][l] * g[a][2][l]) * inv_j[l]
            });
        }
    }
    let two_psi1 = lanes!(l => 2.0 * psi1[l]);
    let mut sg = [[[0.0f64; LANES]; 3]; 4];
    if visc.is_some() {
        let mut fsh = [[[0.0f64; LANES]; 3]; 3];
        for i in 0..3 {
            for k in 0..3 {
                fsh[i][k] = lanes!(l => f[i][0][l] * sh[0][k][l] + f[i][1][l] * sh[1][k][l] + f[i][2][l] * sh[2][k][l]);
            }
        }
        for a in 0..4 {
            for i in 0..3 {
                sg[a][i] = lanes!(l => sh[i][0][l] * g[a][0][l] + sh[i][1][l] * g[a][1][l] + sh[i][2][l] * g[a][2][l]);
                out.fe[a][i] = lanes!(l => {
                    v0[l]
                        * (two_psi1[l] * uu[a][i][l]
                            + tau[l] * ww[a][i][l]
                            + fsh[i][0][l] * g[a][0][l]
                            + fsh[i][1][l] * g[a][1][l]
                            + fsh[i][2][l] * g[a][2][l])
                });
            }
        }
    } else {
        for a in 0..4 {
            for i in 0..3 {
                out.fe[a][i] = lanes!(l => v0[l] * (two_psi1[l] * uu[a][i][l] + tau[l] * ww[a][i][l]));
            }
        }
    }
    if !cx.tangent {
        return Ok(());
    }
    let mut pt = [[[0.0f64; LANES]; 4]; 3];
    let mut qt = [[[0.0f64; LANES]; 4]; 3];
    let mut tt = [[[0.0f64; LANES]; 4]; 3];
    let mut ht = [[[0.0f64; LANES]; 4]; 3];
    for i in 0..3 {
        for bn in 0..4 {
            pt[i][bn] = lanes!(l => v0[l] * (c_uu[l] * uu[bn][i][l] + c_uw[l] * ww[bn][i][l]));
            qt[i][bn] = lanes!(l => v0[l] * (c_uw[l] * uu[bn][i][l] + c_ww[l] * ww[bn][i][l]));
            tt[i][bn] = lanes!(l => v0[l] * tau[l] * ww[bn][i][l]);
            ht[i][bn] = lanes!(l => v0[l] * (two_psi1[l] * g[bn][i][l] + sg[bn][i][l]));
        }
    }
    // Upper blocks only (bn >= a): K is symmetric (D and S are), so the scatter reads
    // K_ba = K_ab^T from them; 10 of the 16 node blocks are computed.
    for a in 0..4 {
        for bn in a..4 {
            let diag = lanes!(l => g[a][0][l] * ht[0][bn][l] + g[a][1][l] * ht[1][bn][l] + g[a][2][l] * ht[2][bn][l]);
            for i in 0..3 {
                for jj in 0..3 {
                    let v = lanes!(l => {
                        uu[a][i][l] * pt[jj][bn][l] + ww[a][i][l] * qt[jj][bn][l] - ww[a][jj][l] * tt[i][bn][l]
                    });
                    out.k[a][i][jj][bn] = if i == jj { lanes!(l => v[l] + diag[l]) } else { v };
                }
            }
        }
    }
    Ok(())
}

/// The element pass of one part with the batched kernel: as the per-element loop of
/// [`assemble_part_body`], four elements at a time, the scatter lane by lane in element order.
#[inline(always)]
fn assemble_part_batched(model: &Model, cx: &PartContext<'_>, part: usize) -> Option<Error> {
    let (lo, hi) = (model.part_nodes[part], model.part_nodes[part + 1]);
    let owned = |a: usize| a >= lo && a < hi;
    let mut out = BatchOut {
        fe: [[[0.0; LANES]; 3]; 4],
        k: [[[[[0.0; LANES]; 4]; 3]; 3]; 4],
        energy: [0.0; LANES],
        pressure: [0.0; LANES],
        jacobian: [0.0; LANES],
        stress: [Mat3::zeros(); LANES],
    };
    for b in &model.batches[part] {
        if let Err(err) = element_batch(model, cx, b, &mut out) {
            return Some(err);
        }
        if b.all_owned {
            scatter_batch(model, cx, b, &out, |_| true);
        } else {
            scatter_batch(model, cx, b, &out, owned);
        }
    }
    None
}

/// The scatter of a batch's elements, lane by lane in element order, through
/// [`scatter_element`]; `owned` is the part's node test (always true for a batch whose
/// elements the part owns entirely).
#[inline(always)]
fn scatter_batch(
    model: &Model,
    cx: &PartContext<'_>,
    b: &ElementBatch,
    out: &BatchOut,
    owned: impl Fn(usize) -> bool + Copy,
) {
    for l in 0..b.len {
        let outputs = ElementOutputs {
            stress: out.stress[l],
            pressure: out.pressure[l],
            jacobian: out.jacobian[l],
            energy: out.energy[l],
        };
        // SAFETY: as in `assemble_part_body` (disjoint node ranges of the parts).
        unsafe {
            scatter_element(
                model,
                cx,
                b.elems[l],
                owned,
                |a, i| out.fe[a][i][l],
                // Upper blocks computed (see `element_batch`): K(3r + i, 3cn + jj) of a lower
                // block is K(3cn + jj, 3r + i).
                |r, i, jj, cn| {
                    if r <= cn {
                        out.k[r][i][jj][cn][l]
                    } else {
                        out.k[cn][jj][i][r][l]
                    }
                },
                &outputs,
            );
        }
    }
}

/// g_a = dv_a/dx = sum_{e∋a} (1/4) dv_e/dx of node `a` over its patch dofs, written to `g`
/// (3 entries per patch node, in the order of `AnpData::patch`): row a of the constraint
/// gradient G of the augmented system (see `solver::augmented`).
fn patch_gradient(model: &Model, vol_grad: &[(f64, [f64; 12])], a: usize, g: &mut [f64]) {
    let anp = model.anp.as_ref().expect("T4ANP data");
    let patch = &anp.patch[anp.patch_ptr[a]..anp.patch_ptr[a + 1]];
    assert!(g.len() == 3 * patch.len(), "patch gradient of node {a}");
    g.iter_mut().for_each(|v| *v = 0.0);
    let range = anp.elem_ptr[a]..anp.elem_ptr[a + 1];
    for (&e, slots) in anp.elems[range.clone()].iter().zip(&anp.elem_slot[range]) {
        let ge = &vol_grad[e].1;
        for (ln, &slot) in slots.iter().enumerate() {
            let slot = slot as usize;
            for i in 0..3 {
                g[3 * slot + i] += 0.25 * ge[3 * ln + i];
            }
        }
    }
}

/// Stage 3 of T4ANP for node `a`: adds coef g_a g_a^T to the matrix, with coef = U''(J_a)/V_a
/// and g_a = dv_a/dx from [`patch_gradient`]. Compiled for AVX2 when the CPU has it (same
/// results: no fused multiply-adds).
fn patch_coupling(model: &Model, coef: f64, g: &[f64], a: usize, k: Shared) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2 (checked just above).
        return unsafe { patch_coupling_avx2(model, coef, g, a, k) };
    }
    patch_coupling_body(model, coef, g, a, k)
}

/// [`patch_coupling_body`] compiled with AVX2.
///
/// # Safety
/// Only call on a CPU with AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn patch_coupling_avx2(model: &Model, coef: f64, g: &[f64], a: usize, k: Shared) {
    use std::arch::x86_64::*;
    let anp = model.anp.as_ref().expect("T4ANP data");
    let patch = &anp.patch[anp.patch_ptr[a]..anp.patch_ptr[a + 1]];
    let p = patch.len();
    let bases = &anp.pair_base[anp.pair_ptr[a]..anp.pair_ptr[a + 1]];
    assert!(bases.len() == p * p && g.len() == 3 * p, "patch data of node {a}");
    // The three rows of a patch node in one column are consecutive entries, and so are its
    // three g entries: one masked 4-wide multiply-add per row node (the fourth lane neither
    // read nor written). Each entry gets the scalar body's gr * gc, then +=: the same numbers.
    let mask = _mm256_setr_epi64x(-1, -1, -1, 0);
    for (cn, &cnode) in patch.iter().enumerate() {
        let deg = model.pattern.deg(cnode);
        for jj in 0..3 {
            let gc = _mm256_set1_pd(coef * g[3 * cn + jj]);
            for r in 0..p {
                // SAFETY: r < p, r * p + cn < p * p and 3 r + 2 < 3 p (asserted above); the mask
                // keeps the accesses to the three entries of row node r. Nodes of one colour have
                // disjoint patches, hence disjoint matrix columns.
                let col = *bases.get_unchecked(r * p + cn) + 3 * jj * deg;
                let gr = _mm256_maskload_pd(g.as_ptr().add(3 * r), mask);
                let dst = k.0.add(col);
                let sum = _mm256_add_pd(_mm256_maskload_pd(dst, mask), _mm256_mul_pd(gr, gc));
                _mm256_maskstore_pd(dst, mask, sum);
            }
        }
    }
}

#[inline(always)]
fn patch_coupling_body(model: &Model, coef: f64, g: &[f64], a: usize, k: Shared) {
    let anp = model.anp.as_ref().expect("T4ANP data");
    let patch = &anp.patch[anp.patch_ptr[a]..anp.patch_ptr[a + 1]];
    let p = patch.len();
    let bases = &anp.pair_base[anp.pair_ptr[a]..anp.pair_ptr[a + 1]];
    assert!(bases.len() == p * p && g.len() == 3 * p, "patch data of node {a}");
    // Column by column (node cn, dof jj): the three rows of each patch node r are consecutive
    // entries from the block base of (r, cn). Each entry still receives one term per node a,
    // in the colour order, so the sums do not depend on this loop order.
    for (cn, &cnode) in patch.iter().enumerate() {
        let deg = model.pattern.deg(cnode);
        for jj in 0..3 {
            let gc = coef * g[3 * cn + jj];
            for r in 0..p {
                // SAFETY: r < p and r * p + cn < p * p (asserted above); nodes of one colour have
                // disjoint patches, hence disjoint matrix columns.
                unsafe {
                    let col = *bases.get_unchecked(r * p + cn) + 3 * jj * deg;
                    let gr = g.get_unchecked(3 * r..3 * r + 3);
                    k.add(col, gr[0] * gc);
                    k.add(col + 1, gr[1] * gc);
                    k.add(col + 2, gr[2] * gc);
                }
            }
        }
    }
}

/// Adds the T4ANP patch coupling sum_a D_a g_a g_a^T (stage 3) to a tangent evaluated by
/// [`evaluate_split`], which left it out: afterwards `out.k` is the full tangent, as
/// [`evaluate`] gives it (the same sums in the same order, so the same values).
pub(crate) fn add_patch_coupling(model: &Model, out: &mut Evaluation) {
    let Some(anp) = &model.anp else {
        return;
    };
    if !out.anp_split {
        return;
    }
    if out.k.len() == anp.elem_pattern.nnz() {
        // K_e of the solver form sits on the 1-ring pattern: place it in the model's 2-ring
        // one (the other entries are zero, as the element pass leaves them there).
        let mut full = vec![0.0; model.pattern.nnz()];
        for (&m, &v) in anp.elem_to_model.iter().zip(&out.k) {
            full[m] = v;
        }
        out.k = full;
    }
    let k_ptr = Shared(out.k.as_mut_ptr());
    let (g, d) = (&out.anp_g, &out.anp_d);
    let ptr = &anp.patch_ptr;
    for group in &anp.node_colours {
        let couple = |&a: &usize| patch_coupling(model, d[a], &g[3 * ptr[a]..3 * ptr[a + 1]], a, k_ptr);
        if out.parallel {
            group.par_iter().for_each(couple);
        } else {
            group.iter().for_each(couple);
        }
    }
    out.anp_split = false;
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
    evaluate_with(model, u, visc, tangent, time, out, true, TangentForm::Assembled)
}

/// [`evaluate`] with the tangent, except that for T4ANP the patch coupling sum_a D_a g_a g_a^T
/// (stage 3) is left out of `out.k` and kept factored: `out.anp_g` holds the rows g_a of G,
/// `out.anp_d` the D_a = U''(J_a)/V_a, and `out.anp_split` is set. The tangent is then
/// K = out.k + G^T D G (solved through the augmented system of `solver::augmented`;
/// [`add_patch_coupling`] forms it), with `out.k` = K_e on the element part's 1-ring pattern
/// (`AnpData::elem_pattern`, `Model::solver_form_pattern`), whose entries receive the same
/// sums in the same order as on the model pattern. For T4 it is [`evaluate`].
pub(crate) fn evaluate_split(
    model: &Model,
    u: &[f64],
    visc: Option<Visc<'_>>,
    time: f64,
    out: &mut Evaluation,
) -> Result<()> {
    evaluate_with(model, u, visc, true, time, out, true, TangentForm::Factored)
}

/// The form of the tangent an evaluation leaves in `Evaluation::k`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum TangentForm {
    /// The whole tangent, T4ANP patch coupling included, on the model pattern.
    Assembled,
    /// For T4ANP the element part only, on its 1-ring pattern, the patch coupling kept factored
    /// (see [`evaluate_split`]); for tet4 as `Assembled`.
    Factored,
    /// As `Factored` but on the model's 2-ring pattern: the former solver form, kept as the
    /// reference the 1-ring one is tested against.
    #[cfg(test)]
    FactoredOnModelPattern,
}

/// [`evaluate`], with the batched kernel allowed or not (`batched = false`: the per-element
/// kernels, kept as the reference the batched one is tested against), and the T4ANP patch
/// coupling added to the tangent or kept factored (`form`, see [`evaluate_split`]).
#[allow(clippy::too_many_arguments)]
fn evaluate_with(
    model: &Model,
    u: &[f64],
    visc: Option<Visc<'_>>,
    tangent: bool,
    time: f64,
    out: &mut Evaluation,
    batched: bool,
    form: TangentForm,
) -> Result<()> {
    let split = model.anp.is_some() && form != TangentForm::Assembled;
    let ne = model.mesh.n_tets();
    let ndof = model.n_dofs();
    out.f_int.clear();
    out.f_int.resize(ndof, 0.0);
    // The T4ANP solver form writes K_e on the element part's 1-ring pattern (the patch
    // coupling, the only 2-ring part, stays factored).
    let (k_pattern, k_base) = match (&model.anp, form) {
        (Some(anp), TangentForm::Factored) => (&anp.elem_pattern, &anp.elem_base[..]),
        _ => (&model.pattern, &model.elem_base[..]),
    };
    if tangent {
        out.k.clear();
        out.k.resize(k_pattern.nnz(), 0.0);
    }
    out.s_elastic.resize(ne, Mat3::zeros());
    out.pressure.resize(ne, 0.0);
    out.jacobian.resize(ne, 0.0);
    out.elem_energy.resize(ne, 0.0);
    let material = model.material.as_ref();

    // Run the parts on rayon's threads or one after another here, whichever measured faster
    // (see `PassTuner`); both give identical results, since each entry is written by one part.
    let parallel = TUNER.parallel(model.elem_parts.len());

    // Stage 1 (T4ANP): nodal volume ratios and pressures.
    let nodal = if let Some(anp) = &model.anp {
        out.vol_grad.resize(ne, (0.0, [0.0; 12]));
        let vol_grad = |(e, slot): (usize, &mut (f64, [f64; 12]))| {
            let (v, g) = volume_and_gradient(&positions(model, u, e));
            slot.0 = v;
            slot.1.copy_from_slice(g.as_slice());
        };
        if parallel {
            out.vol_grad.par_iter_mut().enumerate().for_each(vol_grad);
        } else {
            out.vol_grad.iter_mut().enumerate().for_each(vol_grad);
        }
        if let Some(e) = out.vol_grad.iter().position(|&(v, _)| !(v > 0.0)) {
            return Err(Error::Inverted {
                element: e,
                jacobian: out.vol_grad[e].0 / model.mesh.volumes()[e],
                time,
            });
        }
        let mut v_nodal = vec![0.0; model.mesh.n_nodes()];
        for (t, (v, _)) in model.mesh.tets().iter().zip(&out.vol_grad) {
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
        batched: batched && material.energy_i1_i3(3.0, 1.0).is_some(),
        base: k_base,
        pattern_ptr: &k_pattern.ptr,
        f: f_ptr,
        k: k_ptr,
        se: se_ptr,
        p: p_ptr,
        j: j_ptr,
        w: w_ptr,
    };
    let t_pass = Instant::now();
    let reduce_err = |a: Option<Error>, b: Option<Error>| match (a, b) {
        // Report the lowest-numbered failing element, as a sequential loop would.
        (Some(x), Some(y)) => Some(if error_element(&x) <= error_element(&y) { x } else { y }),
        (x, y) => x.or(y),
    };
    let first_error: Option<Error> = if parallel {
        parts
            .par_iter()
            .enumerate()
            .map(|(part, elems)| -> Option<Error> { assemble_part(model, &cx, part, elems) })
            .reduce(|| None, reduce_err)
    } else {
        parts
            .iter()
            .enumerate()
            .map(|(part, elems)| assemble_part(model, &cx, part, elems))
            .fold(None, reduce_err)
    };
    TUNER.record(parallel, parts.len(), t_pass.elapsed().as_secs_f64() / ne.max(1) as f64);
    out.parallel = parallel;
    if let Some(err) = first_error {
        return Err(err);
    }
    let mut energy: f64 = out.elem_energy.iter().sum();

    // Stage 3 (T4ANP): nodal volumetric energy and the patch coupling U''/V_a g_a g_a^T.
    out.anp_split = false;
    if let (Some(anp), Some(nr)) = (&model.anp, nodal_ref) {
        energy += nr.iter().zip(&anp.vol0).map(|(r, v0)| v0 * r.energy).sum::<f64>();
        if tangent {
            // Rows g_a of G and D_a = U''(J_a)/V_a, then (unless kept factored) D_a g_a g_a^T.
            out.anp_d.clear();
            out.anp_d.extend(nr.iter().zip(&anp.vol0).map(|(r, v0)| r.second / v0));
            out.anp_g.resize(3 * anp.patch.len(), 0.0);
            let vol_grad = &out.vol_grad;
            let ptr = &anp.patch_ptr;
            let mut rows: Vec<(usize, &mut [f64])> = Vec::with_capacity(ptr.len() - 1);
            let mut rest = out.anp_g.as_mut_slice();
            for a in 0..ptr.len() - 1 {
                let (row, tail) = rest.split_at_mut(3 * (ptr[a + 1] - ptr[a]));
                rows.push((a, row));
                rest = tail;
            }
            let gradient = |(a, row): &mut (usize, &mut [f64])| patch_gradient(model, vol_grad, *a, row);
            if parallel {
                rows.par_iter_mut().for_each(gradient);
            } else {
                rows.iter_mut().for_each(gradient);
            }
            out.anp_split = true;
            if !split {
                add_patch_coupling(model, out);
            }
        }
    }
    out.energy = energy;
    Ok(())
}

/// Reusable buffers for [`Model::assemble_into`]: repeated evaluations allocate nothing.
#[derive(Debug, Clone, Default)]
pub struct AssemblyWorkspace {
    eval: Evaluation,
}

impl AssemblyWorkspace {
    /// Energy of the last evaluation \[J\].
    pub fn energy(&self) -> f64 {
        self.eval.energy
    }
    /// Internal force of the last evaluation (3N) \[N\].
    pub fn internal_force(&self) -> &[f64] {
        &self.eval.f_int
    }
    /// Tangent values of the last evaluation on the model's pattern (the order of
    /// [`crate::Assembled::stiffness`]), empty when the tangent was not requested [N/m]. After
    /// [`Model::assemble_solver_form_into`] of a T4ANP model: the element part K_e on the
    /// sparser pattern of node pairs sharing an element.
    pub fn stiffness_values(&self) -> &[f64] {
        &self.eval.k
    }
    /// Whether the element pass of the last evaluation ran on several threads: the choice of
    /// the measured thread rule (rayon's threads, or one after another on the calling thread,
    /// whichever has been faster lately), or of `VISCERA_ASSEMBLY_PARALLEL=always|never`.
    pub fn ran_in_parallel(&self) -> bool {
        self.eval.parallel
    }
}

impl Model {
    /// [`Error::StateMismatch`] unless `u` has one entry per dof (3N): the check of every
    /// assembly entry point.
    pub(crate) fn check_dofs(&self, u: &[f64]) -> Result<()> {
        if u.len() != self.n_dofs() {
            return Err(Error::StateMismatch(format!(
                "u has length {}, the model has {} dofs",
                u.len(),
                self.n_dofs()
            )));
        }
        Ok(())
    }

    /// As [`Model::assemble`] (instantaneous elastic law, all dofs), but into reusable buffers:
    /// the form to time assembly or to call it in a loop.
    ///
    /// # Errors
    ///
    /// [`Error::StateMismatch`] when `u` does not have 3N entries, [`Error::Inverted`] on an
    /// element with J <= 0.
    pub fn assemble_into(&self, u: &[f64], tangent: bool, ws: &mut AssemblyWorkspace) -> Result<()> {
        self.check_dofs(u)?;
        evaluate(self, u, None, tangent, 0.0, &mut ws.eval)
    }

    /// As [`Model::assemble_into`] with the tangent, in the form the Newton solver evaluates it:
    /// for T4ANP the node-patch coupling sum_a U''(J_a)/V_a g_a g_a^T is left out of
    /// [`AssemblyWorkspace::stiffness_values`] (the solver keeps it factored in its augmented
    /// nodal-pressure system), and the element part left is written on the pattern of node
    /// pairs sharing an element (the tet4 pattern, about a quarter of the model's); for tet4 it
    /// is [`Model::assemble_into`].
    ///
    /// # Errors
    ///
    /// As [`Model::assemble_into`].
    pub fn assemble_solver_form_into(&self, u: &[f64], ws: &mut AssemblyWorkspace) -> Result<()> {
        self.check_dofs(u)?;
        evaluate_split(self, u, None, 0.0, &mut ws.eval)
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::material::{CompressibleNeoHookean, Hyperelastic, ReducedPolynomial};
    use crate::mesh::TetMesh;

    /// A distorted 2 x 2 x 2 box (48 tets) under a large smooth displacement, and a history stress
    /// per element.
    fn setup(material: Arc<dyn Hyperelastic>, kind: ElementKind) -> (Model, Vec<f64>, Vec<Mat3>) {
        let mesh = TetMesh::box_grid([2, 2, 2], [0.02, 0.015, 0.01]).unwrap();
        let model = Model::builder(mesh, material)
            .element(kind)
            .fix(vec![0, 1, 2])
            .build()
            .unwrap();
        let u: Vec<f64> = (0..model.n_dofs())
            .map(|d| 1e-3 * ((d as f64 * 0.7).sin() + 0.5 * (d as f64 * 1.3).cos()))
            .collect();
        let s_hist = (0..model.mesh.n_tets())
            .map(|e| {
                let a = Mat3::from_fn(|i, j| 100.0 * ((e + 3 * i + 5 * j) as f64).sin());
                a + a.transpose()
            })
            .collect();
        (model, u, s_hist)
    }

    /// The two laws the kernels are checked with: the liver's Yeoh-5 and a neo-Hookean one.
    fn batch_test_laws() -> [Arc<dyn Hyperelastic>; 2] {
        [
            Arc::new(ReducedPolynomial::liver()),
            Arc::new(CompressibleNeoHookean::new(1923.0, 2885.0).unwrap()),
        ]
    }

    /// Same length and every entry within `tol` of `b`'s largest magnitude.
    fn close_to(a: &[f64], b: &[f64], tol: f64) -> bool {
        let s = b.iter().fold(0.0f64, |m, x| m.max(x.abs())).max(1e-300);
        a.len() == b.len() && a.iter().zip(b).all(|(p, q)| (p - q).abs() <= tol * s)
    }

    /// The batched kernel (four elements per vector) gives the per-element kernel's energy, force,
    /// tangent and per-element outputs, elastic and with a QLV history, for T4 and T4ANP, on
    /// meshes whose element count is not a multiple of the batch width.
    #[test]
    fn batched_kernel_matches_per_element_kernel() {
        let close = |a: &[f64], b: &[f64]| close_to(a, b, 1e-13);
        for law in batch_test_laws() {
            for kind in [ElementKind::Tet4, ElementKind::Tet4Anp] {
                let (model, u, s_hist) = setup(law.clone(), kind);
                // 48 tets: drop a few through a second model on fewer elements too.
                let mesh = TetMesh::new(model.mesh.points().to_vec(), model.mesh.tets()[..45].to_vec()).unwrap();
                let odd = Model::builder(mesh, law.clone())
                    .element(kind)
                    .fix(vec![0, 1, 2])
                    .build()
                    .unwrap();
                for m in [&model, &odd] {
                    assert!(m.batches.iter().flatten().all(|b| b.len >= 1 && b.len <= LANES));
                    for visc in [
                        None,
                        Some(Visc {
                            gamma: 0.7,
                            s_hist: &s_hist,
                        }),
                    ] {
                        let (mut a, mut b) = (Evaluation::default(), Evaluation::default());
                        evaluate_with(m, &u, visc, true, 0.0, &mut a, true, TangentForm::Assembled).unwrap();
                        evaluate_with(m, &u, visc, true, 0.0, &mut b, false, TangentForm::Assembled).unwrap();
                        assert!((a.energy - b.energy).abs() <= 1e-13 * b.energy.abs());
                        assert!(close(&a.f_int, &b.f_int), "force, {kind:?}");
                        assert!(close(&a.k, &b.k), "tangent, {kind:?}");
                        assert!(close(&a.pressure, &b.pressure) && close(&a.jacobian, &b.jacobian));
                        assert!(close(&a.elem_energy, &b.elem_energy));
                        let flat = |s: &[Mat3]| s.iter().flat_map(|x| x.iter().copied()).collect::<Vec<f64>>();
                        assert!(close(&flat(&a.s_elastic), &flat(&b.s_elastic)));
                    }
                }
            }
        }
    }

    /// Deterministic uniform numbers in [-1, 1) from `seed` (xorshift64*: no dependency, the
    /// same sequence on every machine).
    fn uniform_numbers(mut seed: u64) -> impl FnMut() -> f64 {
        move || {
            seed ^= seed >> 12;
            seed ^= seed << 25;
            seed ^= seed >> 27;
            (seed.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        }
    }

    /// A random state of `model` from `uniform`: displacements up to 1 mm, symmetric history
    /// stresses up to 600 Pa per entry and a viscous factor in [0.5, 1).
    fn random_state(model: &Model, uniform: &mut impl FnMut() -> f64) -> (Vec<f64>, Vec<Mat3>, f64) {
        let u: Vec<f64> = (0..model.n_dofs()).map(|_| 1e-3 * uniform()).collect();
        let s_hist: Vec<Mat3> = (0..model.mesh.n_tets())
            .map(|_| {
                let a = Mat3::from_fn(|_, _| 300.0 * uniform());
                a + a.transpose()
            })
            .collect();
        let gamma = 0.5 + 0.5 * uniform().abs();
        (u, s_hist, gamma)
    }

    /// On random states (displacements up to 20 % of the element size, random history
    /// stresses and viscous factors), the batched kernel (upper blocks mirrored, the law's lanes
    /// form with its Newton inverse cube root) agrees with the per-element reference kernel to
    /// 1e-12 of each quantity's largest magnitude, for both laws and both elements.
    #[test]
    fn batched_kernel_matches_reference_on_random_states() {
        let mut uniform = uniform_numbers(0x2545_f491_4f6c_dd1d);
        let close = |a: &[f64], b: &[f64]| close_to(a, b, 1e-12);
        for law in batch_test_laws() {
            for kind in [ElementKind::Tet4, ElementKind::Tet4Anp] {
                let (model, _, _) = setup(law.clone(), kind);
                for _ in 0..5 {
                    // The box's elements are about 5 mm: displacements up to 1 mm.
                    let (u, s_hist, gamma) = random_state(&model, &mut uniform);
                    for visc in [None, Some(Visc { gamma, s_hist: &s_hist })] {
                        let (mut a, mut b) = (Evaluation::default(), Evaluation::default());
                        evaluate_with(&model, &u, visc, true, 0.0, &mut a, true, TangentForm::Assembled).unwrap();
                        evaluate_with(&model, &u, visc, true, 0.0, &mut b, false, TangentForm::Assembled).unwrap();
                        assert!(
                            (a.energy - b.energy).abs() <= 1e-12 * b.energy.abs(),
                            "energy, {kind:?}"
                        );
                        assert!(close(&a.f_int, &b.f_int), "force, {kind:?}");
                        assert!(close(&a.k, &b.k), "tangent, {kind:?}");
                        assert!(close(&a.pressure, &b.pressure) && close(&a.jacobian, &b.jacobian));
                        let flat = |s: &[Mat3]| s.iter().flat_map(|x| x.iter().copied()).collect::<Vec<f64>>();
                        assert!(close(&flat(&a.s_elastic), &flat(&b.s_elastic)));
                    }
                }
            }
        }
    }

    /// The T4ANP solver form on the element part's 1-ring pattern agrees with the former one on
    /// the model's 2-ring pattern on random states (displacements up to 1 mm on 2.5 to 5 mm
    /// elements, random history stresses and viscous factors), for both laws: energy, force,
    /// G and D to 1e-12 of their largest magnitude, every 1-ring entry of K_e to 1e-12 of the
    /// largest, the 2-ring entries outside it zero; and adding the patch coupling gives the
    /// assembled tangent to 1e-12.
    #[test]
    fn solver_form_on_element_pattern_matches_model_pattern() {
        let mut uniform = uniform_numbers(0x9e37_79b9_7f4a_7c15);
        let close = |a: &[f64], b: &[f64]| close_to(a, b, 1e-12);
        for law in batch_test_laws() {
            let mesh = TetMesh::box_grid([4, 3, 2], [0.02, 0.015, 0.01]).unwrap();
            let model = Model::builder(mesh, law.clone())
                .element(ElementKind::Tet4Anp)
                .fix(vec![0, 1, 2])
                .build()
                .unwrap();
            let anp = model.anp.as_ref().unwrap();
            assert!(
                2 * anp.elem_pattern.nnz() < model.pattern.nnz(),
                "the 1-ring pattern is the sparser one"
            );
            let mut in_ring1 = vec![false; model.pattern.nnz()];
            anp.elem_to_model.iter().for_each(|&m| in_ring1[m] = true);
            for _ in 0..4 {
                let (u, s_hist, gamma) = random_state(&model, &mut uniform);
                for visc in [None, Some(Visc { gamma, s_hist: &s_hist })] {
                    let (mut new, mut old, mut full) =
                        (Evaluation::default(), Evaluation::default(), Evaluation::default());
                    evaluate_with(&model, &u, visc, true, 0.0, &mut new, true, TangentForm::Factored).unwrap();
                    let old_form = TangentForm::FactoredOnModelPattern;
                    evaluate_with(&model, &u, visc, true, 0.0, &mut old, true, old_form).unwrap();
                    evaluate_with(&model, &u, visc, true, 0.0, &mut full, true, TangentForm::Assembled).unwrap();
                    assert!(new.anp_split && old.anp_split && !full.anp_split);
                    assert_eq!(new.k.len(), anp.elem_pattern.nnz());
                    assert_eq!(old.k.len(), model.pattern.nnz());
                    assert!((new.energy - old.energy).abs() <= 1e-12 * old.energy.abs());
                    assert!(close(&new.f_int, &old.f_int), "force");
                    assert!(close(&new.anp_g, &old.anp_g) && close(&new.anp_d, &old.anp_d), "G, D");
                    assert!(close(&new.pressure, &old.pressure) && close(&new.jacobian, &old.jacobian));
                    let old_on_ring1: Vec<f64> = anp.elem_to_model.iter().map(|&m| old.k[m]).collect();
                    assert!(close(&new.k, &old_on_ring1), "K_e on the 1-ring pattern");
                    assert!(
                        old.k.iter().zip(&in_ring1).all(|(&v, &r)| r || v == 0.0),
                        "K_e outside the 1-ring"
                    );
                    add_patch_coupling(&model, &mut new);
                    assert!(!new.anp_split && close(&new.k, &full.k), "K_e + G^T D G");
                }
            }
        }
    }

    /// The thread rule: both modes are measured first; then the one with the smaller moving
    /// average runs, the other once every `PROBE_EVERY` passes; when the parallel pass becomes
    /// slower than the sequential one (a busy machine) the rule leaves it once the average
    /// crosses, and returns when it is faster again. Fed with synthetic timings, not measured.
    #[test]
    fn thread_rule_runs_the_faster_mode_and_probes_the_other() {
        let tuner = PassTuner {
            cost: [AtomicU64::new(0), AtomicU64::new(0)],
            passes: AtomicUsize::new(0),
        };
        // Synthetic costs per element [s] of each mode, and a run of `n` passes: the modes chosen.
        let run = |n: usize, par_cost: f64, seq_cost: f64| -> Vec<bool> {
            (0..n)
                .map(|_| {
                    let par = tuner.decide();
                    tuner.record(par, 4, if par { par_cost } else { seq_cost });
                    par
                })
                .collect()
        };
        // Unmeasured: one parallel pass, then one sequential one.
        assert_eq!(run(2, 1e-8, 2e-8), [true, false]);
        // Two threads twice as fast: parallel, except one sequential probe in PROBE_EVERY passes.
        let modes = run(4 * PassTuner::PROBE_EVERY, 1e-8, 2e-8);
        let seq_passes = modes.iter().filter(|&&p| !p).count();
        assert_eq!(seq_passes, 4, "{modes:?}");
        // The machine gets busy: two threads now three times slower than one. The average of the
        // parallel mode crosses the sequential one's within a few passes; from then on at most
        // one pass in PROBE_EVERY runs in parallel.
        let modes = run(4 * PassTuner::PROBE_EVERY, 6e-8, 2e-8);
        let first_seq = modes.iter().position(|&p| !p).expect("switches to one thread");
        assert!(first_seq <= 3, "{modes:?}");
        let par_after = modes[first_seq..].iter().filter(|&&p| p).count();
        assert!(par_after <= 4, "{modes:?}");
        // Idle again: the probes see the parallel pass faster and the rule returns to it (after
        // a few probes, each of weight WEIGHT in the parallel average); then again at most one
        // sequential probe in PROBE_EVERY passes.
        let modes = run(8 * PassTuner::PROBE_EVERY, 1e-8, 2e-8);
        let tail = &modes[modes.len() - 2 * PassTuner::PROBE_EVERY..];
        assert!(tail.iter().filter(|&&p| !p).count() <= 2, "{modes:?}");
        // A record of a non-positive time or of a single part is ignored.
        let before = tuner.cost[0].load(Ordering::Relaxed);
        tuner.record(true, 4, 0.0);
        tuner.record(true, 1, 1.0);
        assert_eq!(tuner.cost[0].load(Ordering::Relaxed), before);
    }

    /// The T4ANP patch coupling gives the same matrix on the AVX2 path (masked 4-wide rows) as
    /// on the portable one, bit for bit.
    #[test]
    fn patch_coupling_paths_agree() {
        let (model, u, _) = setup(Arc::new(ReducedPolynomial::liver()), ElementKind::Tet4Anp);
        let mut ev = Evaluation::default();
        evaluate_with(
            &model,
            &u,
            None,
            true,
            0.0,
            &mut ev,
            true,
            TangentForm::FactoredOnModelPattern,
        )
        .unwrap();
        let anp = model.anp.as_ref().unwrap();
        let (mut k1, mut k2) = (ev.k.clone(), ev.k.clone());
        for a in 0..model.mesh.n_nodes() {
            let g = &ev.anp_g[3 * anp.patch_ptr[a]..3 * anp.patch_ptr[a + 1]];
            patch_coupling(&model, ev.anp_d[a], g, a, Shared(k1.as_mut_ptr()));
            patch_coupling_body(&model, ev.anp_d[a], g, a, Shared(k2.as_mut_ptr()));
        }
        assert!(k1 != ev.k);
        assert_eq!(k1, k2);
    }

    /// The batched kernel reports an inverted element as the per-element kernel does: the
    /// lowest-numbered one, with its J.
    #[test]
    fn batched_kernel_reports_the_first_inverted_element() {
        let (model, mut u, _) = setup(Arc::new(ReducedPolynomial::liver()), ElementKind::Tet4);
        // Push one node far through the mesh.
        let n = model.mesh.n_nodes() / 2;
        u[3 * n] = -1.0;
        let (mut a, mut b) = (Evaluation::default(), Evaluation::default());
        let ea = evaluate_with(&model, &u, None, true, 0.5, &mut a, true, TangentForm::Assembled).unwrap_err();
        let eb = evaluate_with(&model, &u, None, true, 0.5, &mut b, false, TangentForm::Assembled).unwrap_err();
        match (ea, eb) {
            (
                Error::Inverted {
                    element: x,
                    jacobian: jx,
                    ..
                },
                Error::Inverted {
                    element: y,
                    jacobian: jy,
                    ..
                },
            ) => {
                assert_eq!(x, y);
                assert!(jx <= 0.0 && (jx - jy).abs() <= 1e-12 * jy.abs());
            }
            other => panic!("expected two Inverted errors, got {other:?}"),
        }
    }

    /// The spatial-form kernel (laws in I1, I3) and the Voigt-form kernel give the same energy,
    /// force, tangent, stress and pressure, elastic and with a QLV history, for T4 and T4ANP.
    #[test]
    fn spatial_kernel_matches_voigt_kernel() {
        for law in batch_test_laws() {
            for kind in [ElementKind::Tet4, ElementKind::Tet4Anp] {
                let (model, u, s_hist) = setup(law.clone(), kind);
                let nodal: Vec<VolumetricResponse> = (0..model.mesh.n_nodes())
                    .map(|a| law.volumetric(1.0 + 0.01 * (a as f64).sin()))
                    .collect();
                for visc in [
                    None,
                    Some(Visc {
                        gamma: 0.7,
                        s_hist: &s_hist,
                    }),
                ] {
                    for e in 0..model.mesh.n_tets() {
                        let x = positions(&model, &u, e);
                        let f = model.geometry[e].deformation_gradient(&x);
                        let (mut k1, mut k2) = ([[[[0.0; 4]; 3]; 3]; 4], [[[[0.0; 4]; 3]; 3]; 4]);
                        let a = element(&model, &u, e, visc, Some(&nodal), Some(&mut k1), 0.0).unwrap();
                        let b = element_voigt(&model, e, &x, &f, f.determinant(), visc, Some(&nodal), Some(&mut k2))
                            .unwrap();
                        let close = |p: f64, q: f64, scale: f64| (p - q).abs() <= 1e-11 * scale;
                        assert!(close(a.energy, b.energy, b.energy.abs().max(1e-12)));
                        let fs = b.fe.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                        assert!(
                            a.fe.iter().zip(&b.fe).all(|(p, q)| close(*p, *q, fs)),
                            "force, element {e}"
                        );
                        let k1f = k1.as_flattened().as_flattened().as_flattened();
                        let k2f = k2.as_flattened().as_flattened().as_flattened();
                        let ks = k2f.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                        assert!(
                            k1f.iter().zip(k2f).all(|(p, q)| close(*p, *q, ks)),
                            "tangent, element {e}"
                        );
                        assert!((a.stress - b.stress).norm() <= 1e-11 * b.stress.norm());
                        assert!(close(a.pressure, b.pressure, b.pressure.abs().max(1.0)));
                    }
                }
            }
        }
    }
}
