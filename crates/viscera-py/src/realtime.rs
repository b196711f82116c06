//! `ReducedRuntime`, `RomState`, `FullRuntime`, `FullState` and `RealtimeLoop`: the online
//! reduced model, the full model stepped online beside it, and the real-time loop over either.
//! The loop thread is native and never touches the interpreter: Python only writes probe
//! commands and reads snapshots through the core's lock-free buffers.

use std::sync::Arc;

use numpy::ndarray::Array2;
use numpy::prelude::*;
use numpy::{PyArray1, PyArray2};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use viscera_core::realtime::{
    ErrorIndicator, HapticCounters, LoopModel, LoopParams, LoopStats, RealtimeLoop, Snapshot,
};
use viscera_core::rom::{
    FullRuntime, FullRuntimeParams, FullState, Probe, ReducedModelData, ReducedRuntime, RomState, StepOutput,
};
use viscera_core::NewtonParams;

use crate::convert::{indices_to_numpy, read_f64, read_index, shape_str, triangles_to_numpy};
use crate::error::to_pyerr;
use crate::model::PyModel;

/// A reduced force (r,) and tangent (r, r) handed back to Python.
type ForceAndTangent<'py> = (Bound<'py, PyArray1<f64>>, Bound<'py, PyArray2<f64>>);

pub(crate) fn rows3(v: &[f64]) -> Array2<f64> {
    Array2::from_shape_fn((v.len() / 3, 3), |(a, i)| v[3 * a + i])
}

/// The online reduced model (immutable): u = B xi, K_r xi_e = B^T f, creep by internal variables,
/// penalty contact with a probe (sphere or capsule) on the surface triangles. See docs/haptics-protocol.md for
/// the loop that steps it and crates/viscera-core/src/rom/runtime/mod.rs for the equations.
///
/// Parameters
/// ----------
/// basis : ndarray, shape (3n, r), float64
///     Displacement modes over all dofs (row 3a + i is dof i of node a); zero rows at fixed dofs.
/// k_r : ndarray, shape (r, r), float64
///     Reduced stiffness B^T K B [N/m], symmetric positive definite.
/// points : ndarray, shape (n, 3), float64
///     Reference node positions [m].
/// surface_nodes : ndarray, shape (s,), int
///     Surface node indices (distinct).
/// surface_triangles : ndarray, shape (k, 3), int
///     Surface triangles as node indices (all surface nodes), k >= 1: the probe touches them.
/// creep_terms : ndarray, shape (s, K, 2), float64
///     Per surface node, K pairs (a_k, theta_k [s]): creep ratio 1 + sum a_k (1 - exp(-t/theta_k)).
/// fixed : ndarray, shape (f,), int
///     Fixed nodes (their basis rows must be zero).
///
/// Raises
/// ------
/// ReducedModelError
///     Inconsistent sizes, non-finite values, a stiffness that is not SPD, non-zero fixed rows...
#[pyclass(module = "viscera._core", name = "ReducedRuntime", frozen)]
pub struct PyReducedRuntime {
    pub inner: Arc<ReducedRuntime>,
}

/// The mutable state of a ReducedRuntime: reduced coordinates, creep variables, time.
#[pyclass(module = "viscera._core", name = "RomState")]
pub struct PyRomState {
    inner: RomState,
}

/// Reads an optional (s, 3) surface force [N] into 3s values.
pub(crate) fn read_surface_force(f: Option<&Bound<'_, PyAny>>, s: usize) -> PyResult<Option<Vec<f64>>> {
    let Some(f) = f else { return Ok(None) };
    let rows = crate::convert::read_points(f, "surface_force")?;
    if rows.len() != s {
        return Err(PyValueError::new_err(format!(
            "surface_force must have shape (s, 3) = ({s}, 3), got ({}, 3)",
            rows.len()
        )));
    }
    Ok(Some(rows.into_flattened()))
}

/// An optional point (3,) [m] from a numpy array or a sequence, or a ValueError naming `what`.
pub(crate) fn read_point(obj: Option<&Bound<'_, PyAny>>, what: &str) -> PyResult<Option<[f64; 3]>> {
    let Some(obj) = obj.filter(|o| !o.is_none()) else {
        return Ok(None);
    };
    let values: Vec<f64> = obj.extract().map_err(|_| {
        PyValueError::new_err(format!(
            "{what} must be 3 coordinates (x, y, z) in metres, e.g. [0.03, 0.03, 0.04], or None; got {}",
            obj.repr().map_or_else(|_| "?".into(), |r| r.to_string())
        ))
    })?;
    <[f64; 3]>::try_from(values.as_slice()).map(Some).map_err(|_| {
        PyValueError::new_err(format!(
            "{what} must be 3 coordinates (x, y, z) in metres, got {} values",
            values.len()
        ))
    })
}

/// The probe of a runtime step: a sphere at `position`, or the capsule `position`-`tail`.
pub(crate) fn probe_of(
    position: Option<[f64; 3]>,
    tail: Option<[f64; 3]>,
    radius: f64,
    stiffness: f64,
) -> PyResult<Option<Probe>> {
    match (position, tail) {
        (None, Some(_)) => Err(PyValueError::new_err(
            "tail was given without a probe position: pass probe=(x, y, z) [m], the capsule's tip, too",
        )),
        (None, None) => Ok(None),
        (Some(p), t) => Ok(Some(Probe {
            position: p,
            radius,
            stiffness,
            tail: t,
        })),
    }
}

pub(crate) fn step_dict<'py>(py: Python<'py>, out: &StepOutput) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("probe_force", PyArray1::from_slice(py, &out.probe_force))?;
    d.set_item("contacts", out.contacts)?;
    d.set_item("iterations", out.iterations)?;
    d.set_item("rounds", out.rounds)?;
    d.set_item("contact_mismatch", out.contact_mismatch)?;
    d.set_item("converged", out.converged)?;
    d.set_item("residual", out.residual)?;
    // None (not 0) when the model carries no indicator, so that readers say "not available".
    d.set_item("error_estimate", out.error_available.then_some(out.error_estimate))?;
    d.set_item("error_flag", out.error_available.then_some(out.error_flag))?;
    d.set_item("penetration", out.penetration)?;
    d.set_item("tool_inside", out.tool_inside)?;
    d.set_item("force_limited", out.force_limited)?;
    d.set_item("fallback", out.fallback)?;
    Ok(d)
}

#[pymethods]
impl PyReducedRuntime {
    #[new]
    #[pyo3(signature = (basis, k_r, points, surface_nodes, surface_triangles, creep_terms, fixed))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        basis: &Bound<'_, PyAny>,
        k_r: &Bound<'_, PyAny>,
        points: &Bound<'_, PyAny>,
        surface_nodes: &Bound<'_, PyAny>,
        surface_triangles: &Bound<'_, PyAny>,
        creep_terms: &Bound<'_, PyAny>,
        fixed: &Bound<'_, PyAny>,
    ) -> PyResult<Self> {
        let (bshape, basis) = read_f64(basis, "basis", 2)?;
        let (kshape, stiffness) = read_f64(k_r, "k_r", 2)?;
        let points = crate::convert::read_points(points, "points")?;
        let (_, surface_nodes) = read_index(surface_nodes, "surface_nodes", 1)?;
        let (tshape, tris) = read_index(surface_triangles, "surface_triangles", 2)?;
        let (cshape, creep) = read_f64(creep_terms, "creep_terms", 3)?;
        let (_, fixed) = read_index(fixed, "fixed", 1)?;
        let r = bshape[1];
        if bshape[0] != 3 * points.len() {
            return Err(PyValueError::new_err(format!(
                "basis must have shape (3n, r) = ({}, r) for n = {} points, got {}",
                3 * points.len(),
                points.len(),
                shape_str(&bshape)
            )));
        }
        if kshape != [r, r] {
            return Err(PyValueError::new_err(format!(
                "k_r must have shape (r, r) = ({r}, {r}) to match the basis, got {}",
                shape_str(&kshape)
            )));
        }
        if tshape[1] != 3 {
            return Err(PyValueError::new_err(format!(
                "surface_triangles must have shape (k, 3), got {}",
                shape_str(&tshape)
            )));
        }
        if cshape[0] != surface_nodes.len() || cshape[2] != 2 {
            return Err(PyValueError::new_err(format!(
                "creep_terms must have shape (s, K, 2) = ({}, K, 2), got {}",
                surface_nodes.len(),
                shape_str(&cshape)
            )));
        }
        let data = ReducedModelData {
            basis,
            n_modes: r,
            stiffness,
            points,
            surface_nodes,
            surface_triangles: tris.chunks_exact(3).map(|t| [t[0], t[1], t[2]]).collect(),
            creep_terms: creep,
            n_creep_terms: cshape[1],
            fixed,
        };
        let inner = py.detach(move || ReducedRuntime::new(data)).map_err(to_pyerr)?;
        Ok(Self { inner: Arc::new(inner) })
    }

    /// The hyper-reduced nonlinear viscoelastic runtime: the internal force of ``model`` projected
    /// on ``basis`` and integrated (ECSW) over the sampled ``elements`` and, for T4ANP, ``nodes``
    /// with their weights; QLV history at the sampled elements. See
    /// crates/viscera-core/src/rom/hyper.rs and docs/reduction.md.
    ///
    /// Parameters
    /// ----------
    /// model : Model
    ///     The full model the basis lives on (material, Prony series, element, supports).
    /// basis : ndarray, shape (3n, r), float64
    ///     Displacement modes; zero rows at fixed dofs.
    /// surface_nodes, surface_triangles, fixed : as for ``ReducedRuntime(...)``.
    /// elements, element_weights : ndarray (m,) int, (m,) float64
    ///     Sampled elements and their ECSW weights (> 0).
    /// nodes, node_weights : ndarray (p,) int, (p,) float64
    ///     Sampled nodes (T4ANP volumetric part) and weights; empty for T4.
    ///
    /// Raises
    /// ------
    /// ReducedModelError
    ///     Inconsistent sizes, invalid samples, a tangent at rest that is not positive definite.
    #[staticmethod]
    #[pyo3(signature = (model, basis, surface_nodes, surface_triangles, fixed, elements, element_weights, nodes, node_weights))]
    #[allow(clippy::too_many_arguments)]
    fn hyper(
        py: Python<'_>,
        model: &Bound<'_, PyModel>,
        basis: &Bound<'_, PyAny>,
        surface_nodes: &Bound<'_, PyAny>,
        surface_triangles: &Bound<'_, PyAny>,
        fixed: &Bound<'_, PyAny>,
        elements: &Bound<'_, PyAny>,
        element_weights: &Bound<'_, PyAny>,
        nodes: &Bound<'_, PyAny>,
        node_weights: &Bound<'_, PyAny>,
    ) -> PyResult<Self> {
        let m = model.get().inner.clone();
        let (bshape, basis) = read_f64(basis, "basis", 2)?;
        let (_, surface_nodes) = read_index(surface_nodes, "surface_nodes", 1)?;
        let (tshape, tris) = read_index(surface_triangles, "surface_triangles", 2)?;
        let (_, fixed) = read_index(fixed, "fixed", 1)?;
        if bshape[0] != m.n_dofs() {
            return Err(PyValueError::new_err(format!(
                "basis must have shape (3n, r) = ({}, r) for the model's {} nodes, got {}",
                m.n_dofs(),
                m.mesh().n_nodes(),
                shape_str(&bshape)
            )));
        }
        if tshape[1] != 3 {
            return Err(PyValueError::new_err(format!(
                "surface_triangles must have shape (k, 3), got {}",
                shape_str(&tshape)
            )));
        }
        let hyper = crate::hyper::read_hyper(elements, element_weights, nodes, node_weights)?;
        let data = ReducedModelData {
            basis,
            n_modes: bshape[1],
            points: m.mesh().points().to_vec(),
            surface_nodes,
            surface_triangles: tris.chunks_exact(3).map(|t| [t[0], t[1], t[2]]).collect(),
            fixed,
            ..Default::default()
        };
        let inner = py
            .detach(move || ReducedRuntime::hyper(&m, data, &hyper))
            .map_err(to_pyerr)?;
        Ok(Self { inner: Arc::new(inner) })
    }

    /// A copy of this runtime with the training design attached for the online error indicator:
    /// each step with a contact then reports ``error_estimate`` = e_0 (1 + (d/h)^2) +
    /// max(0, depth/max_depth - 1) + max(0, force/max_force - 1) and ``error_flag`` (estimate >
    /// ``threshold``), d the distance of the contact point to the nearest of ``points`` (p, 3)
    /// [m], h = ``radius`` [m], depths [m], forces [N]. See crates/viscera-core/src/rom/coverage.rs.
    #[pyo3(signature = (points, radius, max_depth, max_force, base_error=0.01, threshold=0.05))]
    #[allow(clippy::too_many_arguments)]
    fn with_coverage(
        &self,
        points: &Bound<'_, PyAny>,
        radius: f64,
        max_depth: f64,
        max_force: f64,
        base_error: f64,
        threshold: f64,
    ) -> PyResult<Self> {
        let cov = crate::hyper::read_coverage(points, radius, max_depth, max_force, base_error, threshold)?;
        Ok(Self {
            inner: Arc::new((*self.inner).clone().with_coverage(cov)),
        })
    }

    /// Which reduced operator the runtime holds: "linear" (the paper's K_r with creep terms) or
    /// "hyper" (the hyper-reduced nonlinear viscoelastic model).
    #[getter]
    fn operator(&self) -> &'static str {
        self.inner.operator().kind()
    }

    /// Sampled elements (m,) of the hyper-reduced operator (empty for the linear one).
    #[getter]
    fn sampled_elements<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        match self.inner.operator() {
            viscera_core::rom::Operator::Hyper(h) => indices_to_numpy(py, h.elements()),
            viscera_core::rom::Operator::Linear(_) => indices_to_numpy(py, &[]),
        }
    }

    /// Sampled nodes (p,) of the hyper-reduced operator (empty for the linear one and for T4).
    #[getter]
    fn sampled_nodes<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        match self.inner.operator() {
            viscera_core::rom::Operator::Hyper(h) => indices_to_numpy(py, h.nodes()),
            viscera_core::rom::Operator::Linear(_) => indices_to_numpy(py, &[]),
        }
    }

    /// Reduced internal force f_r(xi) (r,) [N] and tangent K_r(xi) (r, r) [N/m] at ``xi`` for the
    /// instantaneous elastic response at rest (for checks; the linear model gives K_r xi, K_r).
    fn reduced_force<'py>(&self, py: Python<'py>, xi: Vec<f64>) -> PyResult<ForceAndTangent<'py>> {
        let r = self.inner.n_modes();
        let mut f = vec![0.0; r];
        let mut k = vec![0.0; r * r];
        self.inner.reduced_force(&xi, &mut f, &mut k).map_err(to_pyerr)?;
        let k = Array2::from_shape_vec((r, r), k).map_err(|e| PyValueError::new_err(e.to_string()))?;
        Ok((PyArray1::from_vec(py, f), k.into_pyarray(py)))
    }

    /// Number of nodes n.
    #[getter]
    fn n_nodes(&self) -> usize {
        self.inner.n_nodes()
    }
    /// Number of modes r.
    #[getter]
    fn n_modes(&self) -> usize {
        self.inner.n_modes()
    }
    /// Number of surface nodes s.
    #[getter]
    fn n_surface(&self) -> usize {
        self.inner.n_surface()
    }
    /// Number of creep terms K.
    #[getter]
    fn n_creep_terms(&self) -> usize {
        self.inner.n_creep_terms()
    }
    /// Surface node indices (s,).
    #[getter]
    fn surface_nodes<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        indices_to_numpy(py, self.inner.surface_nodes())
    }
    /// Surface triangles (k, 3) in surface-local indices (rows of ``surface_positions``).
    #[getter]
    fn surface_triangles<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<i64>> {
        triangles_to_numpy(py, self.inner.surface_triangles())
    }
    /// Reference surface positions (s, 3) [m].
    #[getter]
    fn reference_surface<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        rows3(self.inner.reference_surface()).into_pyarray(py)
    }
    /// Default penalty stiffness [N/m]: 50 x the median surface point stiffness
    /// 1 / max_d (B_i K_r^-1 B_i^T)_dd.
    #[getter]
    fn default_contact_stiffness(&self) -> f64 {
        self.inner.default_contact_stiffness()
    }

    /// A new state at rest at t = 0.
    fn new_state(&self) -> PyRomState {
        PyRomState {
            inner: self.inner.new_state(),
        }
    }

    /// One step of length ``dt`` [s] with the probe centre at ``probe`` (3,) [m] (None: no probe)
    /// and optional external ``surface_force`` (s, 3) [N]. With ``tail`` (3,) [m] the tool is the
    /// capsule ``probe``-``tail`` of ``radius`` (axis at most 0.1 m long; ``tail == probe`` is
    /// exactly the sphere). ``stiffness`` [N/m] defaults to ``default_contact_stiffness``.
    /// Returns a dict: ``probe_force`` (3,)
    /// [N] (reaction on the probe), ``contacts``, ``iterations``, ``converged``, ``residual`` [N]
    /// (reduced residual norm at the last Newton evaluation), ``error_estimate`` (estimated
    /// relative error, 0 without a training design attached), ``error_flag`` (estimate above the
    /// design's threshold, or the step not converged or a fallback), ``penetration`` [m] (largest
    /// penetration of the tool into the deformed surface), ``tool_inside``, ``force_limited`` and
    /// ``fallback``.
    #[pyo3(signature = (state, probe=None, dt=1e-3, *, radius=0.006, stiffness=None, surface_force=None, tail=None))]
    #[allow(clippy::too_many_arguments)]
    fn step<'py>(
        &self,
        py: Python<'py>,
        state: &mut PyRomState,
        probe: Option<[f64; 3]>,
        dt: f64,
        radius: f64,
        stiffness: Option<f64>,
        surface_force: Option<&Bound<'py, PyAny>>,
        tail: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let tail = read_point(tail, "tail")?;
        let force = read_surface_force(surface_force, self.inner.n_surface())?;
        let stiffness = stiffness.unwrap_or_else(|| self.inner.default_contact_stiffness());
        let probe = probe_of(probe, tail, radius, stiffness)?;
        let rt = self.inner.clone();
        let st = &mut state.inner;
        let out = py
            .detach(move || rt.step_loaded(st, probe.as_ref(), force.as_deref(), dt))
            .map_err(to_pyerr)?;
        step_dict(py, &out)
    }

    /// Surface positions (s, 3) [m] of ``state``.
    fn surface_positions<'py>(&self, py: Python<'py>, state: &PyRomState) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let mut out = vec![0.0; 3 * self.inner.n_surface()];
        self.inner.surface_positions(&state.inner, &mut out).map_err(to_pyerr)?;
        Ok(rows3(&out).into_pyarray(py))
    }

    /// Displacements of all nodes (n, 3) [m] of ``state`` (u = B xi).
    fn displacement<'py>(&self, py: Python<'py>, state: &PyRomState) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let mut out = vec![0.0; 3 * self.inner.n_nodes()];
        self.inner.displacement(&state.inner, &mut out).map_err(to_pyerr)?;
        Ok(rows3(&out).into_pyarray(py))
    }

    fn __repr__(&self) -> String {
        format!(
            "ReducedRuntime(operator={:?}, n_nodes={}, n_modes={}, n_surface={}, n_creep_terms={})",
            self.inner.operator().kind(),
            self.inner.n_nodes(),
            self.inner.n_modes(),
            self.inner.n_surface(),
            self.inner.n_creep_terms()
        )
    }
}

#[pymethods]
impl PyRomState {
    /// Time t [s].
    #[getter]
    fn time(&self) -> f64 {
        self.inner.time()
    }
    /// Total reduced coordinates xi (r,).
    #[getter]
    fn xi<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, self.inner.xi())
    }
    /// Elastic reduced coordinates xi_e (r,).
    #[getter]
    fn xi_elastic<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        PyArray1::from_slice(py, self.inner.xi_elastic())
    }
}

/// The full nonlinear viscoelastic model stepped online: one quasi-static step (Newton with line
/// search and cut-back, QLV history) per call, with the same spherical probe contact as
/// ReducedRuntime (penalty k (R - n.(x - p)) n, normals frozen at the step start) and surface rows
/// in the order of ``surface_nodes``, so a viewer can switch between the two models row for row.
/// See crates/viscera-core/src/rom/full_runtime.rs.
///
/// Parameters
/// ----------
/// model : Model
///     The full model (mesh, material, Prony series for viscoelasticity, supports); its own loads
///     follow their time functions.
/// surface_nodes : ndarray, shape (s,), int
///     Surface node indices (distinct): the probe's candidates and the snapshot rows.
/// max_dt : float
///     Longest step the real-time loop takes [s] (default 0.05, in (0, 10]): the elapsed wall time
///     is capped to it. Direct ``step`` calls use their ``dt`` as given.
/// rtol : float
///     Newton's relative residual tolerance (default 1e-6, in [1e-14, 1e-2]).
/// max_iterations : int
///     Newton iterations per (sub)step before it is cut back (default 15, >= 1).
/// time_budget_s : float
///     Wall-time budget of one step [s] (default 0.2, in (0, 60]): no contact round starts after
///     it is spent. An offline solve that must not depend on the machine's speed sets 60.
/// contact_rounds : int
///     Most contact rounds of one step (default 5, in [1, 100]); each redoes the step with the
///     contact frozen again until the step's reaction and the reaction of the contact frozen at its
///     end agree within 1 % (the step output's ``contact_mismatch``).
///
/// Raises
/// ------
/// ParameterError
///     Empty, repeated or out-of-range surface nodes; settings out of range.
#[pyclass(module = "viscera._core", name = "FullRuntime", frozen)]
pub struct PyFullRuntime {
    pub inner: Arc<FullRuntime>,
    model: Py<PyModel>,
}

/// The mutable state of a FullRuntime: the model's State plus its Newton workspace.
#[pyclass(module = "viscera._core", name = "FullState")]
pub struct PyFullState {
    inner: FullState,
}

#[pymethods]
impl PyFullRuntime {
    #[new]
    #[pyo3(signature = (model, surface_nodes, *, max_dt=0.05, rtol=1e-6, max_iterations=15, time_budget_s=0.2, contact_rounds=5))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        model: Py<PyModel>,
        surface_nodes: &Bound<'_, PyAny>,
        max_dt: f64,
        rtol: f64,
        #[pyo3(from_py_with = crate::solver::max_iterations_arg)] max_iterations: usize,
        time_budget_s: f64,
        contact_rounds: usize,
    ) -> PyResult<Self> {
        let (_, nodes) = read_index(surface_nodes, "surface_nodes", 1)?;
        let defaults = FullRuntimeParams::default();
        let params = FullRuntimeParams {
            max_dt,
            newton: NewtonParams {
                rtol,
                max_iterations,
                ..defaults.newton
            },
            time_budget_s,
            contact_rounds,
        };
        let m = model.get().inner.clone();
        let inner = py
            .detach(move || FullRuntime::new(m, nodes, params))
            .map_err(to_pyerr)?;
        Ok(Self {
            inner: Arc::new(inner),
            model,
        })
    }

    /// The model stepped.
    #[getter]
    fn model(&self, py: Python<'_>) -> Py<PyModel> {
        self.model.clone_ref(py)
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
    /// Surface node indices (s,): the row order of every surface array.
    #[getter]
    fn surface_nodes<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        indices_to_numpy(py, self.inner.surface_nodes())
    }
    /// Boundary triangles (k, 3) whose nodes are all surface nodes, in surface-local indices.
    #[getter]
    fn surface_triangles<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<i64>> {
        triangles_to_numpy(py, self.inner.surface_triangles())
    }
    /// Reference surface positions (s, 3) [m].
    #[getter]
    fn reference_surface<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        rows3(self.inner.reference_surface()).into_pyarray(py)
    }
    /// Default penalty stiffness [N/m]: 50 x the median point stiffness of up to 12 surface nodes
    /// (compliance of the initial tangent of the full model).
    #[getter]
    fn default_contact_stiffness(&self) -> f64 {
        self.inner.default_contact_stiffness()
    }
    /// Longest step the real-time loop takes [s].
    #[getter]
    fn max_dt(&self) -> f64 {
        self.inner.params().max_dt
    }

    /// A new state at rest at t = 0.
    fn new_state(&self) -> PyFullState {
        PyFullState {
            inner: self.inner.new_state(),
        }
    }

    /// One quasi-static step of length ``dt`` [s] with the probe centre at ``probe`` (3,) [m]
    /// (None: no probe); with ``tail`` (3,) [m] the tool is the capsule ``probe``-``tail`` (axis
    /// at most 0.1 m long). ``stiffness`` [N/m] defaults to ``default_contact_stiffness``.
    /// Returns a dict (the keys of ``ReducedRuntime.step``): ``probe_force`` (3,) [N] (reaction on the probe),
    /// ``contacts``, ``iterations``, ``converged`` (False: Newton failed even after cut-backs;
    /// the state keeps its last converged substep).
    #[pyo3(signature = (state, probe=None, dt=1e-3, *, radius=0.006, stiffness=None, tail=None))]
    #[allow(clippy::too_many_arguments)]
    fn step<'py>(
        &self,
        py: Python<'py>,
        state: &mut PyFullState,
        probe: Option<[f64; 3]>,
        dt: f64,
        radius: f64,
        stiffness: Option<f64>,
        tail: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let tail = read_point(tail, "tail")?;
        let stiffness = stiffness.unwrap_or_else(|| self.inner.default_contact_stiffness());
        let probe = probe_of(probe, tail, radius, stiffness)?;
        let rt = self.inner.clone();
        let st = &mut state.inner;
        let out = py.detach(move || rt.step(st, probe.as_ref(), dt)).map_err(to_pyerr)?;
        step_dict(py, &out)
    }

    /// Surface positions (s, 3) [m] of ``state``.
    fn surface_positions<'py>(&self, py: Python<'py>, state: &PyFullState) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let mut out = vec![0.0; 3 * self.inner.n_surface()];
        self.inner.surface_positions(&state.inner, &mut out).map_err(to_pyerr)?;
        Ok(rows3(&out).into_pyarray(py))
    }

    /// Displacements of all nodes (n, 3) [m] of ``state``.
    fn displacement<'py>(&self, py: Python<'py>, state: &PyFullState) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let u = self.inner.displacement(&state.inner).map_err(to_pyerr)?;
        Ok(rows3(u).into_pyarray(py))
    }

    fn __repr__(&self) -> String {
        format!(
            "FullRuntime(n_nodes={}, n_surface={}, max_dt={})",
            self.inner.n_nodes(),
            self.inner.n_surface(),
            self.inner.params().max_dt
        )
    }
}

#[pymethods]
impl PyFullState {
    /// Time t [s].
    #[getter]
    fn time(&self) -> f64 {
        self.inner.time()
    }
}

/// A native thread stepping a ReducedRuntime or a PatchedRuntime at a fixed rate on an
/// absolute-deadline clock (or a FullRuntime as fast as it goes); it
/// never holds or waits for the GIL. Probe commands go in and snapshots come out through
/// lock-free triple buffers; an optional UDP server speaks the haptic protocol v1
/// (docs/haptics-protocol.md).
///
/// Parameters
/// ----------
/// runtime : ReducedRuntime, PatchedRuntime or FullRuntime
///     A PatchedRuntime's force sent to haptic devices is blended across its patch switches
///     (time constant 30 ms; flag PATCH_BLEND, snapshot ``blending``).
/// rate_hz : float, optional
///     Step rate (at most 100000), or 0 to step as fast as the model goes (free-running: no
///     deadlines, each step covers the elapsed wall time, capped at the runtime's max_dt).
///     Default: 1000 for a ReducedRuntime or PatchedRuntime, 0 for a FullRuntime.
/// probe_radius : float
///     Probe sphere radius [m] (default 0.006).
/// contact_stiffness : float, optional
///     Penalty stiffness [N/m]; default ``runtime.default_contact_stiffness``.
/// udp_bind : str, optional
///     Start the haptic UDP server on this "host:port" (e.g. "127.0.0.1:0" for a free loopback
///     port); None (default): no server.
/// force_scale : float
///     Factor on the force sent to haptic devices (default 1; the physics is unaffected).
/// spin_s : float
///     Spin (instead of sleeping) this long before each slot [s] (default 200e-6).
/// realtime_priority : bool
///     Ask for SCHED_FIFO scheduling of the loop thread (default True; ignored if not permitted).
/// log_overruns : bool
///     Print deadline misses to stderr at most once per second (default True).
/// error_check : ErrorCheck, optional
///     Run this Newton-step error estimate (built from the reduced model's full model) on the
///     latest state in a companion thread beside the loop (reduced and patched runtimes; for a
///     patched one the state of the active patch); snapshots and
///     haptic replies then carry its reading (``error_indicator`` "newton_check"). Default None:
///     the runtime's own coverage indicator, if it carries one.
/// error_threshold : float, optional
///     Threshold on the check's relative error estimate (default 0.05): MODEL_UNCERTAIN while
///     the latest reading is over it.
/// error_check_rate_hz : float
///     Most checks per second (default 10, range (0, 1000]).
/// fallback : ReducedRuntime or PatchedRuntime, optional
///     For a FullRuntime loop: a reduced model of the same surface stepped beside it at
///     ``fallback_rate_hz`` [Hz] (default 1000), whose force the haptic server sends while a
///     full step is busy (flags FALLBACK | FROM_REDUCED; snapshot ``force_source`` "reduced").
#[pyclass(module = "viscera._core", name = "RealtimeLoop", frozen)]
pub struct PyRealtimeLoop {
    inner: RealtimeLoop,
    runtime: Py<PyAny>,
}

fn stats_dict<'py>(
    py: Python<'py>,
    s: &LoopStats,
    udp: Option<HapticCounters>,
    checks: (u64, u64),
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("rate_hz", s.rate_hz)?;
    d.set_item("target_hz", s.target_hz)?;
    d.set_item("step_median_s", s.step_median_s)?;
    d.set_item("step_p999_s", s.step_p999_s)?;
    d.set_item("step_max_s", s.step_max_s)?;
    d.set_item("deadline_misses", s.deadline_misses)?;
    d.set_item("skipped_slots", s.skipped_slots)?;
    d.set_item("steps", s.steps)?;
    d.set_item("newton_limit_hits", s.newton_limit_hits)?;
    d.set_item("recoveries", s.recoveries)?;
    d.set_item("patch_switches", s.patch_switches)?;
    d.set_item("blended_steps", s.blended_steps)?;
    d.set_item("running", s.running)?;
    d.set_item("realtime_priority", s.realtime_priority)?;
    let (checks, failures) = checks;
    d.set_item("error_checks", checks)?;
    d.set_item("error_check_failures", failures)?;
    let u = PyDict::new(py);
    let c = udp.unwrap_or_default();
    for (k, v) in [
        ("received", c.received),
        ("accepted", c.accepted),
        ("replied", c.replied),
        ("dropped", c.dropped()),
        ("too_short", c.too_short),
        ("oversized", c.oversized),
        ("bad_magic", c.bad_magic),
        ("bad_version", c.bad_version),
        ("bad_type", c.bad_type),
        ("invalid_value", c.invalid_value),
        ("out_of_order", c.out_of_order),
        ("send_errors", c.send_errors),
        ("recv_errors", c.recv_errors),
        ("radius_clamped", c.radius_clamped),
        ("position_clamped", c.position_clamped),
        ("force_clamped", c.force_clamped),
        ("length_clamped", c.length_clamped),
        ("speed_limited", c.speed_limited),
    ] {
        u.set_item(k, v)?;
    }
    d.set_item("udp", u)?;
    Ok(d)
}

fn snapshot_dict<'py>(py: Python<'py>, s: &Snapshot, reference: &[f64]) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("time", s.time)?;
    d.set_item("seq", s.seq)?;
    d.set_item("surface_positions", rows3(&s.surface_positions).into_pyarray(py))?;
    let disp: Vec<f64> = s
        .surface_positions
        .iter()
        .zip(reference)
        .map(|(x, x0)| x - x0)
        .collect();
    d.set_item("displacement", rows3(&disp).into_pyarray(py))?;
    d.set_item("probe_force", PyArray1::from_slice(py, &s.probe_force))?;
    d.set_item("contacts", s.contacts)?;
    d.set_item("iterations", s.iterations)?;
    // None (not 0, not inf) when there is no finite estimate, so that readers say so.
    let finite = s.error_available && s.error_estimate.is_finite();
    d.set_item("error_estimate", finite.then_some(s.error_estimate))?;
    d.set_item("error_flag", s.error_available.then_some(s.error_flag))?;
    d.set_item("error_indicator", s.indicator.name())?;
    d.set_item("error_check", check_dict(py, s)?)?;
    d.set_item("force_source", s.force_source.name())?;
    d.set_item("haptic_force", PyArray1::from_slice(py, &s.haptic_force))?;
    d.set_item("xi", PyArray1::from_slice(py, &s.xi))?;
    d.set_item("patch", s.patch)?;
    d.set_item("patch_switches", s.patch_switches)?;
    d.set_item("blending", s.blending)?;
    d.set_item(
        "probe",
        s.probe.active.then(|| PyArray1::from_slice(py, &s.probe.position)),
    )?;
    d.set_item("probe_radius", s.probe.radius)?;
    d.set_item(
        "probe_tail",
        s.probe
            .tail
            .filter(|_| s.probe.active)
            .map(|t| PyArray1::from_slice(py, &t)),
    )?;
    Ok(d)
}

/// The asynchronous error check's part of a snapshot: None without a check attached.
fn check_dict<'py>(py: Python<'py>, s: &Snapshot) -> PyResult<Option<Bound<'py, PyDict>>> {
    if s.indicator != ErrorIndicator::NewtonCheck {
        return Ok(None);
    }
    let d = PyDict::new(py);
    let r = s.check.reading;
    d.set_item("pending", s.check.pending)?;
    d.set_item("estimate", r.filter(|c| c.relative.is_finite()).map(|c| c.relative))?;
    d.set_item("threshold", r.map(|c| c.threshold))?;
    d.set_item("over", r.map(|c| c.over))?;
    d.set_item("failed", r.map(|c| c.failed))?;
    d.set_item("contact", r.map(|c| c.contact))?;
    d.set_item("state_seq", r.map(|c| c.state_seq))?;
    d.set_item("state_time", r.map(|c| c.state_time))?;
    d.set_item("age_s", r.map(|_| s.check.age_s))?;
    Ok(Some(d))
}

/// The loop model of a ReducedRuntime, PatchedRuntime or FullRuntime (a TypeError naming
/// `what` otherwise).
fn loop_model(runtime: &Bound<'_, PyAny>, what: &str) -> PyResult<LoopModel> {
    if let Ok(r) = runtime.cast::<PyReducedRuntime>() {
        Ok(r.get().inner.clone().into())
    } else if let Ok(p) = runtime.cast::<crate::patched::PyPatchedRuntime>() {
        Ok(p.get().inner.clone().into())
    } else if let Ok(f) = runtime.cast::<PyFullRuntime>() {
        Ok(f.get().inner.clone().into())
    } else {
        Err(PyTypeError::new_err(format!(
            "{what} must be a ReducedRuntime, a PatchedRuntime or a FullRuntime, got {}",
            runtime.get_type().name()?
        )))
    }
}

#[pymethods]
impl PyRealtimeLoop {
    #[new]
    #[pyo3(signature = (runtime, rate_hz=None, probe_radius=0.006, contact_stiffness=None, udp_bind=None, *, force_scale=1.0, spin_s=200e-6, realtime_priority=true, log_overruns=true, max_force=20.0, max_speed=1.0, error_check=None, error_threshold=None, error_check_rate_hz=10.0, fallback=None, fallback_rate_hz=1000.0))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        runtime: &Bound<'_, PyAny>,
        rate_hz: Option<f64>,
        probe_radius: f64,
        contact_stiffness: Option<f64>,
        udp_bind: Option<&str>,
        force_scale: f64,
        spin_s: f64,
        realtime_priority: bool,
        log_overruns: bool,
        max_force: f64,
        max_speed: f64,
        error_check: Option<PyRef<'_, crate::error_check::PyErrorCheck>>,
        error_threshold: Option<f64>,
        error_check_rate_hz: f64,
        fallback: Option<&Bound<'_, PyAny>>,
        fallback_rate_hz: f64,
    ) -> PyResult<Self> {
        let model = loop_model(runtime, "runtime")?;
        let rate_hz = rate_hz.unwrap_or(match model {
            LoopModel::Reduced(_) | LoopModel::Patched(_) => 1000.0,
            LoopModel::Full(_) => 0.0,
        });
        let params = LoopParams {
            rate_hz,
            probe_radius,
            contact_stiffness,
            force_scale,
            spin_s,
            log_overruns,
            realtime_priority,
            max_force,
            max_speed,
            error_threshold: error_threshold.unwrap_or(viscera_core::rom::DEFAULT_ERROR_THRESHOLD),
            error_check_rate_hz,
        };
        let inner = RealtimeLoop::new(model, params).map_err(to_pyerr)?;
        if let Some(check) = error_check {
            inner
                .attach_error_check(check.inner.clone(), error_threshold)
                .map_err(to_pyerr)?;
        }
        if let Some(reduced) = fallback {
            let reduced = loop_model(reduced, "fallback")?;
            if matches!(reduced, LoopModel::Full(_)) {
                return Err(PyTypeError::new_err(
                    "fallback must be a ReducedRuntime or a PatchedRuntime (the fast model beside the full one)",
                ));
            }
            inner.attach_fallback(reduced, fallback_rate_hz).map_err(to_pyerr)?;
        }
        if let Some(bind) = udp_bind {
            inner.start_udp(bind).map_err(to_pyerr)?;
        }
        Ok(Self {
            inner,
            runtime: runtime.clone().unbind(),
        })
    }

    /// Starts the loop thread (no-op if running); the model continues where ``stop`` left it.
    fn start(&self, py: Python<'_>) -> PyResult<()> {
        py.detach(|| self.inner.start()).map_err(to_pyerr)
    }
    /// Stops the loop thread and waits for it (at most one step); no-op if stopped.
    fn stop(&self, py: Python<'_>) {
        py.detach(|| self.inner.stop())
    }
    /// Puts the model at rest at t = 0 and clears the loop statistics (haptic counters are kept).
    fn reset(&self) {
        self.inner.reset()
    }
    /// Moves the probe centre to ``position`` (3,) [m], or removes the probe (None). With
    /// ``tail`` (3,) [m] the tool is the capsule ``position``-``tail`` (axis at most 0.1 m long);
    /// the loop moves both ends at most at its speed limit, so a tail grows out of the tip.
    #[pyo3(signature = (position=None, *, tail=None))]
    fn set_probe(&self, position: Option<[f64; 3]>, tail: Option<&Bound<'_, PyAny>>) -> PyResult<()> {
        let tail = read_point(tail, "tail")?;
        if position.is_none() && tail.is_some() {
            return Err(PyValueError::new_err(
                "tail was given without a probe position: pass position=(x, y, z) [m], the capsule's tip, too",
            ));
        }
        self.inner.set_tool(position, tail).map_err(to_pyerr)
    }
    /// Sets the probe radius [m], in (0, 1].
    fn set_probe_radius(&self, radius: f64) -> PyResult<()> {
        self.inner.set_probe_radius(radius).map_err(to_pyerr)
    }
    /// Sets the factor applied to forces sent to haptic devices.
    fn set_force_scale(&self, scale: f64) -> PyResult<()> {
        self.inner.set_force_scale(scale).map_err(to_pyerr)
    }
    /// The latest published step: dict with ``time`` [s], ``seq``, ``surface_positions`` (s, 3)
    /// [m], ``displacement`` (s, 3) [m], ``probe_force`` (3,) [N], ``contacts``, ``iterations``,
    /// ``probe`` ((3,) or None), ``probe_radius`` [m], ``error_estimate`` (relative, None if
    /// none), ``error_flag``, ``error_indicator`` ("newton_check", "coverage" or "none"),
    /// ``error_check`` (None without a check, else ``pending``, ``estimate``, ``threshold``,
    /// ``over``, ``failed``, ``contact``, ``state_seq``, ``state_time`` [s], ``age_s`` [s]),
    /// ``force_source`` ("model", "reduced" or "held"), ``haptic_force`` (3,) [N] (the force a
    /// device gets: for a patched model blended across its switches), ``xi`` (r,) (of the
    /// active patch for a patched model), ``patch`` (the active patch, None unless patched),
    /// ``patch_switches``, ``blending`` (``haptic_force`` differs from ``probe_force`` by the
    /// blend after a switch) and ``probe_tail`` ((3,) [m] for a capsule, else None). Arrays are
    /// fresh copies.
    fn snapshot<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let s = self.inner.snapshot();
        snapshot_dict(py, &s, self.inner.runtime().reference_surface())
    }
    /// Loop statistics: ``rate_hz`` (last full second), ``target_hz``, ``step_median_s``,
    /// ``step_p999_s``, ``step_max_s``, ``deadline_misses``, ``skipped_slots``, ``steps``,
    /// ``newton_limit_hits``, ``recoveries``, ``patch_switches``, ``blended_steps`` (steps whose
    /// haptic force was blended across a patch switch), ``running``, ``realtime_priority``,
    /// ``error_checks``, ``error_check_failures`` and ``udp``
    /// (a dict of the haptic server's counters, zeros without a server).
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        stats_dict(
            py,
            &self.inner.stats(),
            Some(self.inner.udp_counters()),
            self.inner.error_check_counts(),
        )
    }
    /// The haptic server's "host:port", or None without a server.
    #[getter]
    fn udp_address(&self) -> Option<String> {
        self.inner.udp_address().map(|a| a.to_string())
    }
    /// True while the loop thread runs.
    #[getter]
    fn running(&self) -> bool {
        self.inner.is_running()
    }
    /// The penalty stiffness in use [N/m].
    #[getter]
    fn contact_stiffness(&self) -> f64 {
        self.inner.contact_stiffness()
    }
    /// "reduced", "patched" or "full": the kind of model being stepped.
    #[getter]
    fn kind(&self) -> &'static str {
        self.inner.runtime().kind()
    }
    /// Which error indicator the snapshots report: "newton_check" (the asynchronous error check),
    /// "coverage" (the runtime's distance to its training design) or "none".
    #[getter]
    fn error_indicator(&self) -> &'static str {
        self.inner.error_indicator().name()
    }
    /// True if a reduced model steps beside this loop's full model (``fallback=``).
    #[getter]
    fn has_fallback(&self) -> bool {
        self.inner.has_fallback()
    }
    /// The step rate asked for [Hz] (0: free-running).
    #[getter]
    fn rate_hz(&self) -> f64 {
        self.inner.params().rate_hz
    }
    /// The factor applied to forces sent to haptic devices.
    #[getter]
    fn force_scale(&self) -> f64 {
        self.inner.force_scale()
    }
    /// The model being stepped (the ReducedRuntime, PatchedRuntime or FullRuntime passed in).
    #[getter]
    fn runtime(&self, py: Python<'_>) -> Py<PyAny> {
        self.runtime.clone_ref(py)
    }

    fn __repr__(&self) -> String {
        format!(
            "RealtimeLoop(kind={:?}, rate_hz={}, running={}, udp_address={:?})",
            self.inner.runtime().kind(),
            self.inner.params().rate_hz,
            self.inner.is_running(),
            self.inner.udp_address().map(|a| a.to_string())
        )
    }
}

/// The force sent to haptic devices across a patch switch of a patched model, as the real-time
/// loop computes it (crates/viscera-core/src/realtime/switch_blend.rs): at a switch the jump
/// d = F_new - F_sent is kept and F_new - w d exp(-t / SWITCH_BLEND_TIME) is sent, with the
/// contact weight w = min(1, |F_new| / |F_new at the switch|), no component against the model's
/// force and |F| <= 20 N. For replaying a recorded force sequence (benchmarks).
#[pyclass(module = "viscera._core", name = "SwitchBlend")]
#[derive(Default)]
pub struct PySwitchBlend {
    inner: viscera_core::realtime::SwitchBlend,
}

#[pymethods]
impl PySwitchBlend {
    #[new]
    fn new() -> Self {
        Self::default()
    }

    /// The blend's time constant tau [s].
    #[classattr]
    #[allow(non_snake_case)]
    fn TIME_CONSTANT() -> f64 {
        viscera_core::realtime::SWITCH_BLEND_TIME
    }

    /// The force to send (3,) [N] for the model's force ``model`` (3,) [N] of a step of ``dt``
    /// [s] that began with a patch switch if ``switched``; returns ``(force, blending, limited)``
    /// (``blending``: the sent force differs from the model's by more than 1 mN; ``limited``:
    /// scaled down to the force bound).
    fn update<'py>(
        &mut self,
        py: Python<'py>,
        model: [f64; 3],
        switched: bool,
        dt: f64,
    ) -> PyResult<(Bound<'py, PyArray1<f64>>, bool, bool)> {
        if !(model.iter().all(|v| v.is_finite()) && dt.is_finite() && dt >= 0.0) {
            return Err(PyValueError::new_err(format!(
                "model force {model:?} must be finite and dt = {dt} a non-negative time in seconds"
            )));
        }
        let b = self.inner.update(model, switched, dt);
        Ok((PyArray1::from_slice(py, &b.force), b.blending, b.limited))
    }

    /// Forgets the blend (as a loop reset).
    fn reset(&mut self) {
        self.inner.reset()
    }
}
