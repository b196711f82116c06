//! Offline training data of ECSW (Farhat, Avery, Chapman, Cortial 2014): the projected internal
//! force contributions of every element and (T4ANP) every node on the training snapshots.
//!
//! For snapshot s with displacements u_s and entity j (terms of [`super::kernel`]) the column of
//! entity j holds c_j,s = V_j^T f_j(u_s) (r entries per snapshot), so that
//!
//! ```text
//! G w = b,   G = [c_j,s],   b_s = sum_j c_j,s = V^T f_int(u_s)
//! ```
//!
//! holds with w = 1; ECSW then looks for a sparse w >= 0 with ||G w - b|| <= tau ||b||. Elements and
//! nodes are returned apart so that the isochoric/viscous and the volumetric parts are each
//! integrated to the tolerance (the second has a different scale and sparsity).
//!
//! With snapshot times, the snapshots are read as time series of the full model's quasi-static
//! steps (a new series starts from rest wherever the time does not increase), and each element
//! carries its QLV history through them with the full model's recurrence, so c_e,s is the element's
//! force in the step that produced u_s (gamma S_e + S_hist): the viscous part is trained too.

use rayon::prelude::*;

use crate::assembly::global::positions;
use crate::element::volume::volume_and_gradient;
use crate::error::{Error, Result};
use crate::material::Mat3;
use crate::model::Model;

use super::kernel::element_terms;

/// The ECSW training matrix, entity-major: entity j's column is the slice
/// `[j * n_rows .. (j + 1) * n_rows]`, row `s * r + i` for snapshot s and mode i.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EcswContributions {
    /// Rows m r (snapshots times modes).
    pub n_rows: usize,
    /// Element columns (E x m r) \[N\].
    pub elements: Vec<f64>,
    /// Node columns for the T4ANP volumetric part (N x m r) \[N\]; empty for T4.
    pub nodes: Vec<f64>,
}

/// The contributions of every element and node on `snapshots` (m x 3n row-major displacements
/// \[m\]) projected on `basis` (3n x r row-major). `times` (m, \[s\]), when given, makes the element
/// columns carry the QLV history (see the module documentation); without them (or without a Prony
/// series) the instantaneous elastic response is used.
///
/// Errors: sizes that do not match the model, non-finite values, an inverted element.
pub fn ecsw_contributions(
    model: &Model,
    basis: &[f64],
    r: usize,
    snapshots: &[f64],
    times: Option<&[f64]>,
) -> Result<EcswContributions> {
    let nd = model.n_dofs();
    if r == 0 || basis.len() != nd * r {
        return Err(Error::Parameter(format!(
            "basis has {} entries, expected 3n x r = {nd} x {r} (r >= 1)",
            basis.len()
        )));
    }
    if snapshots.is_empty() || snapshots.len() % nd != 0 {
        return Err(Error::Parameter(format!(
            "snapshots have {} entries, expected m x 3n with 3n = {nd} and m >= 1",
            snapshots.len()
        )));
    }
    if basis.iter().chain(snapshots).any(|v| !v.is_finite()) {
        return Err(Error::Parameter(
            "basis or snapshots contain NaN or infinite values".into(),
        ));
    }
    let m = snapshots.len() / nd;
    if let Some(t) = times {
        if t.len() != m {
            return Err(Error::Parameter(format!(
                "times has {} entries, expected one per snapshot ({m})",
                t.len()
            )));
        }
        if t.iter().any(|v| !v.is_finite()) {
            return Err(Error::Parameter("times contain NaN or infinite values".into()));
        }
    }
    let rows = m * r;
    let ne = model.mesh.n_tets();
    let tets = model.mesh.tets();
    let material = model.material.as_ref();
    let prony = times.and(model.prony.as_ref());
    let mut elements = vec![0.0; ne * rows];
    elements
        .par_chunks_mut(rows)
        .enumerate()
        .try_for_each(|(e, col)| -> Result<()> {
            let t = tets[e];
            let kk = prony.map_or(0, |p| p.len());
            let mut h = vec![Mat3::zeros(); kk];
            let mut s_prev = Mat3::zeros();
            for s in 0..m {
                let u = &snapshots[s * nd..(s + 1) * nd];
                let x = positions(model, u, e);
                let visc = match (prony, times) {
                    (Some(p), Some(tm)) => {
                        let new_series = s == 0 || tm[s] <= tm[s - 1];
                        if new_series {
                            h.iter_mut().for_each(|v| *v = Mat3::zeros());
                            s_prev = Mat3::zeros();
                        }
                        let dt = if new_series { 0.0 } else { tm[s] - tm[s - 1] };
                        let coeffs: Vec<(f64, f64)> = p.coefficients(dt).collect();
                        let mut s_hist = Mat3::zeros();
                        for (k, (a, b)) in coeffs.iter().enumerate() {
                            s_hist += h[k] * *a - s_prev * *b;
                        }
                        Some((p.gamma(dt), s_hist, coeffs))
                    }
                    _ => None,
                };
                let terms = element_terms(
                    material,
                    model.element,
                    &model.geometry[e],
                    &x,
                    visc.as_ref().map(|v| (v.0, &v.1)),
                    false,
                    e,
                )?;
                if let Some((_, _, coeffs)) = &visc {
                    let ds = terms.stress - s_prev;
                    for (k, (a, b)) in coeffs.iter().enumerate() {
                        h[k] = h[k] * *a + ds * *b;
                    }
                    s_prev = terms.stress;
                }
                let out = &mut col[s * r..(s + 1) * r];
                for (ln, &a) in t.iter().enumerate() {
                    for i in 0..3 {
                        let fd = terms.force[3 * ln + i];
                        let row = &basis[(3 * a + i) * r..(3 * a + i + 1) * r];
                        for (o, b) in out.iter_mut().zip(row) {
                            *o += fd * b;
                        }
                    }
                }
            }
            Ok(())
        })?;
    let mut nodes = Vec::new();
    if let Some(anp) = &model.anp {
        let n = model.mesh.n_nodes();
        nodes = vec![0.0; n * rows];
        nodes
            .par_chunks_mut(rows)
            .enumerate()
            .try_for_each(|(a, col)| -> Result<()> {
                let patch = &anp.elems[anp.elem_ptr[a]..anp.elem_ptr[a + 1]];
                for s in 0..m {
                    let u = &snapshots[s * nd..(s + 1) * nd];
                    let mut v_a = 0.0;
                    for &e in patch {
                        v_a += volume_and_gradient(&positions(model, u, e)).0 / 4.0;
                    }
                    let j = v_a / anp.vol0[a];
                    if !(j > 0.0) || !j.is_finite() {
                        return Err(Error::Inverted {
                            element: patch.first().copied().unwrap_or(usize::MAX),
                            jacobian: j,
                            time: 0.0,
                        });
                    }
                    let p = material.volumetric(j).first;
                    let out = &mut col[s * r..(s + 1) * r];
                    // f_a = U'(J_a) g_a, g_a = sum_{e in P(a)} (1/4) dv_e/dx
                    for &e in patch {
                        let (_, g) = volume_and_gradient(&positions(model, u, e));
                        for (ln, &b) in tets[e].iter().enumerate() {
                            for i in 0..3 {
                                let fd = 0.25 * p * g[3 * ln + i];
                                let row = &basis[(3 * b + i) * r..(3 * b + i + 1) * r];
                                for (o, bv) in out.iter_mut().zip(row) {
                                    *o += fd * bv;
                                }
                            }
                        }
                    }
                }
                Ok(())
            })?;
    }
    Ok(EcswContributions {
        n_rows: rows,
        elements,
        nodes,
    })
}
