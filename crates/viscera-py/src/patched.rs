//! `PatchedRuntime` and `PatchedState`: node-patch local bases online (crates/viscera-core/src/rom/
//! runtime/patched.rs), one `ReducedRuntime` per patch, with the same step API as
//! `ReducedRuntime` plus the patch bookkeeping in the step's dict.

use std::sync::Arc;

use numpy::prelude::*;
use numpy::{PyArray1, PyArray2};
use pyo3::prelude::*;
use viscera_core::rom::{PatchedRuntime, PatchedState, DEFAULT_HYSTERESIS};

use crate::convert::{indices_to_numpy, read_points, triangles_to_numpy};
use crate::error::to_pyerr;
use crate::realtime::{probe_of, read_point, read_surface_force, rows3, step_dict, PyReducedRuntime};

/// Node-patch local bases stepped online: the patch whose centre is nearest to the load point
/// (probe centre, or the most loaded surface node) steps, with hysteresis; at a switch the state
/// is projected on the new basis (xi_b = V_b^T V_a xi_a) and the neighbour patches' QLV
/// histories, advanced every step at their projection of the state, carry the creep across.
///
/// Parameters
/// ----------
/// patches : list of ReducedRuntime
///     One reduced model per patch, on the same mesh and surface, orthonormal bases.
/// centres : ndarray, shape (P, 3), float64
///     Patch centres [m].
/// spacing : float
///     Centre spacing [m] (the hysteresis is a fraction of it).
/// neighbours : list of list of int
///     Per patch, the patches whose histories are kept current while it is active.
/// hysteresis : float
///     Switch when another centre is nearer by ``hysteresis * spacing`` (default 0.25).
///
/// Raises
/// ------
/// ReducedModelError
///     No patch, mismatched counts or surfaces, a basis that is not orthonormal, a bad neighbour.
#[pyclass(module = "viscera._core", name = "PatchedRuntime", frozen)]
pub struct PyPatchedRuntime {
    pub(crate) inner: Arc<PatchedRuntime>,
}

/// The state of a PatchedRuntime: the active patch and one RomState per patch.
#[pyclass(module = "viscera._core", name = "PatchedState")]
pub struct PyPatchedState {
    inner: PatchedState,
}

/// An IndexError unless `p` names one of `rt`'s patches.
fn check_patch(rt: &PatchedRuntime, p: usize) -> PyResult<()> {
    if p >= rt.n_patches() {
        return Err(pyo3::exceptions::PyIndexError::new_err(format!(
            "patch {p} out of range (P = {})",
            rt.n_patches()
        )));
    }
    Ok(())
}

#[pymethods]
impl PyPatchedRuntime {
    #[new]
    #[pyo3(signature = (patches, centres, spacing, neighbours, hysteresis=DEFAULT_HYSTERESIS))]
    fn new(
        py: Python<'_>,
        patches: Vec<PyRef<'_, PyReducedRuntime>>,
        centres: &Bound<'_, PyAny>,
        spacing: f64,
        neighbours: Vec<Vec<usize>>,
        hysteresis: f64,
    ) -> PyResult<Self> {
        let patches: Vec<_> = patches.iter().map(|p| p.inner.clone()).collect();
        let centres = read_points(centres, "centres")?;
        let inner = py
            .detach(move || PatchedRuntime::new(patches, centres, spacing, neighbours, hysteresis))
            .map_err(to_pyerr)?;
        Ok(Self { inner: Arc::new(inner) })
    }

    /// "patched".
    #[getter]
    fn operator(&self) -> &'static str {
        "patched"
    }
    /// Number of patches P.
    #[getter]
    fn n_patches(&self) -> usize {
        self.inner.n_patches()
    }
    /// Patch centres (P, 3) [m].
    #[getter]
    fn centres<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let flat: Vec<f64> = self.inner.centres().iter().flatten().copied().collect();
        rows3(&flat).into_pyarray(py)
    }
    /// Centre spacing [m].
    #[getter]
    fn spacing(&self) -> f64 {
        self.inner.spacing()
    }
    /// Hysteresis fraction of the spacing.
    #[getter]
    fn hysteresis(&self) -> f64 {
        self.inner.hysteresis()
    }
    /// Neighbours of patch ``p``.
    fn neighbours(&self, p: usize) -> PyResult<Vec<usize>> {
        check_patch(&self.inner, p)?;
        Ok(self.inner.neighbours(p).to_vec())
    }
    /// Number of modes of patch ``p``.
    fn n_modes_of(&self, p: usize) -> PyResult<usize> {
        check_patch(&self.inner, p)?;
        Ok(self.inner.patch(p).n_modes())
    }
    /// Number of nodes n.
    #[getter]
    fn n_nodes(&self) -> usize {
        self.inner.n_nodes()
    }
    /// Number of surface nodes s.
    #[getter]
    fn n_surface(&self) -> usize {
        self.inner.n_surface()
    }
    /// Surface node indices (s,).
    #[getter]
    fn surface_nodes<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        indices_to_numpy(py, self.inner.surface_nodes())
    }
    /// Surface triangles (k, 3) in surface-local indices.
    #[getter]
    fn surface_triangles<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<i64>> {
        triangles_to_numpy(py, self.inner.surface_triangles())
    }
    /// Reference surface positions (s, 3) [m].
    #[getter]
    fn reference_surface<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        rows3(self.inner.reference_surface()).into_pyarray(py)
    }
    /// Default penalty stiffness [N/m]: the median of the patches' defaults.
    #[getter]
    fn default_contact_stiffness(&self) -> f64 {
        self.inner.default_contact_stiffness()
    }
    /// The patch selected for a load at ``point`` (3,) [m] from active patch ``active`` (with the
    /// hysteresis).
    fn select(&self, active: usize, point: [f64; 3]) -> PyResult<usize> {
        check_patch(&self.inner, active)?;
        Ok(self.inner.select(active, &point, false))
    }
    /// ``xi`` (r_from,) of patch ``from_patch`` projected on patch ``to``: (xi_to, transfer error
    /// ||(I - V_to V_to^T) u|| / ||u||).
    fn transfer<'py>(
        &self,
        py: Python<'py>,
        from_patch: usize,
        xi: Vec<f64>,
        to: usize,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, f64)> {
        let (x, e) = self.inner.transfer(from_patch, &xi, to).map_err(to_pyerr)?;
        Ok((PyArray1::from_vec(py, x), e))
    }
    /// A new state at rest at t = 0.
    fn new_state(&self) -> PyPatchedState {
        PyPatchedState {
            inner: self.inner.new_state(),
        }
    }
    /// Resets ``state`` to rest at t = 0.
    fn reset(&self, state: &mut PyPatchedState) -> PyResult<()> {
        self.inner.reset(&mut state.inner).map_err(to_pyerr)
    }

    /// One step, as ``ReducedRuntime.step`` (same arguments and dict), with in addition ``patch``
    /// (the patch that stepped), ``switched``, ``transfer_error`` (at a switch,
    /// ||(I - V_new V_new^T) u|| / ||u||; 0 otherwise), ``history_restarted`` and
    /// ``switch_refused`` (a switch undone because the new patch's step failed).
    #[pyo3(signature = (state, probe=None, dt=1e-3, *, radius=0.006, stiffness=None, surface_force=None, tail=None))]
    #[allow(clippy::too_many_arguments)]
    fn step<'py>(
        &self,
        py: Python<'py>,
        state: &mut PyPatchedState,
        probe: Option<[f64; 3]>,
        dt: f64,
        radius: f64,
        stiffness: Option<f64>,
        surface_force: Option<&Bound<'py, PyAny>>,
        tail: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
        let tail = read_point(tail, "tail")?;
        let force = read_surface_force(surface_force, self.inner.n_surface())?;
        let stiffness = stiffness.unwrap_or_else(|| self.inner.default_contact_stiffness());
        let probe = probe_of(probe, tail, radius, stiffness)?;
        let rt = self.inner.clone();
        let st = &mut state.inner;
        let out = py
            .detach(move || rt.step_loaded(st, probe.as_ref(), force.as_deref(), dt))
            .map_err(to_pyerr)?;
        let d = step_dict(py, &out.step)?;
        d.set_item("patch", out.patch)?;
        d.set_item("switched", out.switched)?;
        d.set_item("transfer_error", out.transfer_error)?;
        d.set_item("history_restarted", out.history_restarted)?;
        d.set_item("switch_refused", out.switch_refused)?;
        Ok(d)
    }

    /// Surface positions (s, 3) [m] of ``state``.
    fn surface_positions<'py>(&self, py: Python<'py>, state: &PyPatchedState) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let mut out = vec![0.0; 3 * self.inner.n_surface()];
        self.inner.surface_positions(&state.inner, &mut out).map_err(to_pyerr)?;
        Ok(rows3(&out).into_pyarray(py))
    }

    /// Displacements of all nodes (n, 3) [m] of ``state`` (the active patch's V xi).
    fn displacement<'py>(&self, py: Python<'py>, state: &PyPatchedState) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let mut out = vec![0.0; 3 * self.inner.n_nodes()];
        self.inner.displacement(&state.inner, &mut out).map_err(to_pyerr)?;
        Ok(rows3(&out).into_pyarray(py))
    }

    fn __repr__(&self) -> String {
        format!(
            "PatchedRuntime(n_patches={}, spacing={:.4} m, n_nodes={}, n_surface={})",
            self.inner.n_patches(),
            self.inner.spacing(),
            self.inner.n_nodes(),
            self.inner.n_surface()
        )
    }
}

#[pymethods]
impl PyPatchedState {
    /// Time t [s].
    #[getter]
    fn time(&self) -> f64 {
        self.inner.time()
    }
    /// The active patch.
    #[getter]
    fn active_patch(&self) -> usize {
        self.inner.active_patch()
    }
    /// Number of patch switches so far.
    #[getter]
    fn switches(&self) -> u64 {
        self.inner.switches()
    }
    /// Reduced coordinates of the active patch.
    #[getter]
    fn xi<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, self.inner.xi())
    }
}
