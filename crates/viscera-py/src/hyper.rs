//! The hyper-reduced model's offline binding: `ecsw_contributions`, the ECSW training matrix of
//! crates/viscera-core/src/rom/ecsw.rs, and the array readers of `ReducedRuntime.hyper`.

use numpy::ndarray::Array2;
use numpy::prelude::*;
use numpy::PyArray2;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use viscera_core::rom::{Coverage, HyperReduction};

use crate::convert::{read_f64, read_index, read_points, shape_str};
use crate::error::to_pyerr;
use crate::model::PyModel;

/// Two float64 matrices handed back to Python.
pub(crate) type Matrices<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<f64>>);

/// Per-entity projected internal-force contributions on training snapshots (the ECSW matrix).
///
/// Parameters
/// ----------
/// model : Model
///     The full model (its material, Prony series and element).
/// basis : ndarray, shape (3n, r), float64
///     The reduced basis V.
/// snapshots : ndarray, shape (m, 3n), float64
///     Training displacements [m], one per row.
/// times : ndarray, shape (m,), float64, optional
///     Snapshot times [s]: the snapshots are then time series of quasi-static steps (a new series
///     from rest wherever the time does not increase) and the element columns carry the QLV
///     history, so the viscous force is trained too. Without: the instantaneous elastic force.
///
/// Returns
/// -------
/// (elements, nodes) : ndarray (E, m r) and ndarray (N, m r) [N]
///     Row j of ``elements`` is element j's V_e^T f_e on every snapshot (snapshot-major: entry
///     s r + i is mode i of snapshot s); ``nodes`` likewise for the T4ANP nodal volumetric part,
///     with 0 rows for T4. ``elements.sum(0) + nodes.sum(0)`` is V^T f_int on each snapshot.
#[pyfunction]
#[pyo3(signature = (model, basis, snapshots, times=None))]
pub fn ecsw_contributions<'py>(
    py: Python<'py>,
    model: &Bound<'py, PyModel>,
    basis: &Bound<'py, PyAny>,
    snapshots: &Bound<'py, PyAny>,
    times: Option<&Bound<'py, PyAny>>,
) -> PyResult<Matrices<'py>> {
    let m = model.get().inner.clone();
    let (bshape, basis) = read_f64(basis, "basis", 2)?;
    let (sshape, snaps) = read_f64(snapshots, "snapshots", 2)?;
    if bshape[0] != m.n_dofs() || sshape[1] != m.n_dofs() {
        return Err(PyValueError::new_err(format!(
            "basis must have shape (3n, r) and snapshots (m, 3n) with 3n = {}; got {} and {}",
            m.n_dofs(),
            shape_str(&bshape),
            shape_str(&sshape)
        )));
    }
    let times = match times {
        Some(t) => Some(read_f64(t, "times", 1)?.1),
        None => None,
    };
    let r = bshape[1];
    let c = py
        .detach(|| viscera_core::rom::ecsw_contributions(&m, &basis, r, &snaps, times.as_deref()))
        .map_err(to_pyerr)?;
    let rows = c.n_rows;
    let ne = c.elements.len() / rows.max(1);
    let nn = c.nodes.len() / rows.max(1);
    let e = Array2::from_shape_vec((ne, rows), c.elements).map_err(|e| PyValueError::new_err(e.to_string()))?;
    let n = Array2::from_shape_vec((nn, rows), c.nodes).map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok((e.into_pyarray(py), n.into_pyarray(py)))
}

/// Reads the sampled entities and weights of a hyper-reduction.
pub(crate) fn read_hyper(
    elements: &Bound<'_, PyAny>,
    element_weights: &Bound<'_, PyAny>,
    nodes: &Bound<'_, PyAny>,
    node_weights: &Bound<'_, PyAny>,
) -> PyResult<HyperReduction> {
    Ok(HyperReduction {
        elements: read_index(elements, "elements", 1)?.1,
        element_weights: read_f64(element_weights, "element_weights", 1)?.1,
        nodes: read_index(nodes, "nodes", 1)?.1,
        node_weights: read_f64(node_weights, "node_weights", 1)?.1,
    })
}

/// Reads a coverage (training design) description.
pub(crate) fn read_coverage(
    points: &Bound<'_, PyAny>,
    radius: f64,
    max_depth: f64,
    max_force: f64,
    base_error: f64,
    threshold: f64,
) -> PyResult<Coverage> {
    let points = read_points(points, "points")?;
    Coverage::new(points, radius, max_depth, max_force, base_error, threshold).map_err(to_pyerr)
}
