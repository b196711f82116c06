//! `ErrorCheck`: the Newton-step error estimate of a reduced state
//! (crates/viscera-core/src/rom/error_check.rs), with the GIL released while it runs.

use std::sync::Arc;

use numpy::PyArray1;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use viscera_core::contact::Probe;
use viscera_core::rom::{CheckLoads, ErrorCheck, ErrorEstimate};

use crate::convert::{index_list, read_f64};
use crate::error::to_pyerr;
use crate::model::PyModel;

/// Newton-step error estimator of a reduced state on the full model (immutable; thread-safe).
///
/// Built once from the full ``model`` (the reduced basis's mesh, material, element and supports):
/// factorises the initial tangent K_0 on the free dofs. ``estimate`` then computes the full
/// residual R = f_int(u) - f_ext - f_contact(u) of the instantaneous elastic law at the reduced
/// state's full displacement u = B xi and the Newton correction delta = -(K_0 + K_c)^{-1} R (the
/// probe's contact frozen on the full surface at u, its rank-one terms by Woodbury), and returns
/// the relative field error estimate |delta| / |u + delta|.
///
/// Parameters
/// ----------
/// model : Model
///     The full model.
/// surface_nodes : sequence of int
///     Mesh nodes the probe can touch (the boundary triangles with all three nodes listed).
#[pyclass(module = "viscera._core", name = "ErrorCheck", frozen)]
pub struct PyErrorCheck {
    pub(crate) inner: Arc<ErrorCheck>,
}

fn estimate_dict<'py>(py: Python<'py>, e: &ErrorEstimate) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("relative", e.relative)?;
    d.set_item("correction_norm", e.correction_norm)?;
    d.set_item("displacement_norm", e.displacement_norm)?;
    d.set_item("residual_norm", e.residual_norm)?;
    d.set_item("load_norm", e.load_norm)?;
    d.set_item("contacts", e.contacts)?;
    d.set_item("indefinite_tangent", e.indefinite_tangent)?;
    match &e.probe_point {
        Some(p) => {
            d.set_item("probe_point_displacement", PyArray1::from_slice(py, &p.displacement))?;
            d.set_item("probe_point_correction", PyArray1::from_slice(py, &p.correction))?;
            d.set_item("probe_point_relative", p.relative)?;
            d.set_item("probe_force", p.force.map(|f| PyArray1::from_slice(py, &f)))?;
            d.set_item(
                "probe_force_correction",
                p.force_correction.map(|f| PyArray1::from_slice(py, &f)),
            )?;
        }
        None => {
            for k in [
                "probe_point_displacement",
                "probe_point_correction",
                "probe_point_relative",
                "probe_force",
                "probe_force_correction",
            ] {
                d.set_item(k, py.None())?;
            }
        }
    }
    Ok(d)
}

#[pymethods]
impl PyErrorCheck {
    #[new]
    fn new(py: Python<'_>, model: &Bound<'_, PyModel>, surface_nodes: &Bound<'_, PyAny>) -> PyResult<Self> {
        let m = model.get().inner.clone();
        let nodes = index_list(surface_nodes, "surface_nodes")?;
        let inner = py.detach(move || ErrorCheck::new(m, nodes)).map_err(to_pyerr)?;
        Ok(Self { inner: Arc::new(inner) })
    }

    /// Number of free dofs (size of K_0).
    #[getter]
    fn n_free(&self) -> usize {
        self.inner.n_free()
    }

    /// The Newton-step estimate at the full displacement ``u`` ((n, 3) or (3n,) [m]).
    ///
    /// ``probe``: the probe centre (3,) [m] with ``radius`` [m] and penalty ``stiffness`` [N/m]
    /// (required with a probe: pass the runtime's contact stiffness); ``nodal_forces``: external
    /// forces ((n, 3) or (3n,) [N]); ``time`` [s]: time of the model's own loads; ``tangent``:
    /// ``"initial"`` (K_0, factorised once: default) or ``"state"`` (K(u), one factorisation per
    /// call; LU where K(u) is indefinite). Returns a dict: ``relative`` (|delta| / |u + delta|),
    /// ``correction_norm`` [m], ``displacement_norm`` [m], ``residual_norm`` [N], ``load_norm``
    /// [N], ``contacts`` (active contact elements), ``indefinite_tangent`` (K(u) solved by LU), and the probe point's part (None without probe contact or force):
    /// ``probe_point_displacement`` (3,) [m], ``probe_point_correction`` (3,) [m],
    /// ``probe_point_relative``, ``probe_force`` and ``probe_force_correction`` (3,) [N] (probe only).
    #[pyo3(signature = (u, probe=None, *, radius=0.006, stiffness=None, nodal_forces=None, time=0.0, tangent="initial"))]
    #[allow(clippy::too_many_arguments)]
    fn estimate<'py>(
        &self,
        py: Python<'py>,
        u: &Bound<'py, PyAny>,
        probe: Option<[f64; 3]>,
        radius: f64,
        stiffness: Option<f64>,
        nodal_forces: Option<&Bound<'py, PyAny>>,
        time: f64,
        tangent: &str,
    ) -> PyResult<Bound<'py, PyDict>> {
        let read = |obj: &Bound<'py, PyAny>, what: &str| -> PyResult<Vec<f64>> {
            let ndim = obj.getattr("ndim").and_then(|n| n.extract::<usize>()).unwrap_or(1);
            Ok(read_f64(obj, what, if ndim == 2 { 2 } else { 1 })?.1)
        };
        let u = read(u, "u")?;
        let forces = match nodal_forces {
            Some(f) => Some(read(f, "nodal_forces")?),
            None => None,
        };
        let probe = match probe {
            Some(position) => Some(Probe {
                position,
                radius,
                stiffness: stiffness.ok_or_else(|| {
                    PyValueError::new_err(
                        "stiffness [N/m] is required with a probe: pass the runtime's default_contact_stiffness",
                    )
                })?,
                tail: None,
            }),
            None => None,
        };
        let at_state = match tangent {
            "initial" => false,
            "state" => true,
            other => {
                return Err(PyValueError::new_err(format!(
                    "tangent must be \"initial\" (K_0) or \"state\" (K(u)), got {other:?}"
                )))
            }
        };
        let check = self.inner.clone();
        let e = py
            .detach(move || {
                let loads = CheckLoads {
                    probe,
                    nodal_forces: forces.as_deref(),
                    time,
                };
                if at_state {
                    check.estimate_with_tangent(&u, &loads)
                } else {
                    check.estimate(&u, &loads)
                }
            })
            .map_err(to_pyerr)?;
        estimate_dict(py, &e)
    }
}
