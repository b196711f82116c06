//! `Solver`: Newton settings plus a reusable workspace (symbolic factorisation, buffers).

use numpy::ndarray::{Array1, Array3};
use numpy::IntoPyArray;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use viscera_core::{DynamicParams, ElasticLimit, Model, NewtonParams, Solver, State, StepInfo};

use crate::error::to_pyerr;
use crate::model::{PyModel, PyState};

/// Nonlinear solver: Newton-Raphson with line search and automatic cut-back, sparse Cholesky
/// (faer, symbolic factorisation reused). One solver may be reused across calls and models.
///
/// Parameters
/// ----------
/// rtol : float
///     Relative residual tolerance (default 1e-9), relative to the larger of the external and
///     internal force norms.
/// atol : float
///     Absolute residual tolerance [N] (default 0).
/// max_iterations : int
///     Newton iterations per step before cutting the step back (default 25).
/// line_search : bool
///     Projection line search (default True).
/// max_cutbacks : int
///     Consecutive halvings of a failing step before giving up (default 10).
/// reuse_factor : bool
///     Solve with a Cholesky factor of an earlier tangent as conjugate-gradient preconditioner
///     when it converges fast (default True); False factorises every tangent in double
///     precision, as a plain direct solver does (same answers, for like-for-like timings).
#[pyclass(module = "viscera._core", name = "Solver")]
pub struct PySolver {
    inner: Solver,
}

/// Per-step records gathered while the GIL is released.
#[derive(Default)]
struct Records {
    time: Vec<f64>,
    iterations: Vec<usize>,
    nodes: Vec<f64>,
    fields: Vec<f64>,
}

impl PySolver {
    /// Runs a time analysis with recording, a Python callback and Ctrl-C handling.
    #[allow(clippy::too_many_arguments)]
    fn run_time<'py>(
        &mut self,
        py: Python<'py>,
        model: &PyModel,
        state: &mut PyState,
        record_nodes: Option<Vec<i64>>,
        record_fields: bool,
        callback: Option<Py<PyAny>>,
        run: impl FnOnce(
                &mut Solver,
                &Model,
                &mut State,
                &mut dyn FnMut(&State, &StepInfo) -> bool,
            ) -> viscera_core::Result<()>
            + Send,
    ) -> PyResult<Bound<'py, PyDict>> {
        let n = model.inner.mesh().n_nodes();
        let nodes = crate::convert::node_indices(record_nodes.unwrap_or_default(), "record_nodes")?;
        if let Some(&a) = nodes.iter().find(|&&a| a >= n) {
            return Err(PyValueError::new_err(format!(
                "record_nodes names node {a}, but the mesh has {n} nodes"
            )));
        }
        let m = model.inner.clone();
        let solver = &mut self.inner;
        let st = &mut state.inner;
        let mut rec = Records::default();
        let mut py_err: Option<PyErr> = None;
        let result = py.detach(|| {
            let mut observer = |s: &State, info: &StepInfo| -> bool {
                rec.time.push(s.time());
                rec.iterations.push(info.iterations);
                let u = s.displacement();
                for &a in &nodes {
                    rec.nodes.extend_from_slice(&u[3 * a..3 * a + 3]);
                }
                if record_fields {
                    rec.fields.extend_from_slice(u);
                }
                // Ctrl-C and the user's callback need the interpreter for a moment.
                Python::attach(|py| {
                    if let Err(e) = py.check_signals() {
                        py_err = Some(e);
                        return false;
                    }
                    if let Some(cb) = &callback {
                        // None (no return) continues; anything falsy (False, np.False_) stops.
                        match cb.call1(py, (s.time(), info.iterations)).and_then(|v| {
                            let v = v.bind(py);
                            if v.is_none() {
                                Ok(true)
                            } else {
                                v.is_truthy()
                            }
                        }) {
                            Ok(go) => go,
                            Err(e) => {
                                py_err = Some(e);
                                false
                            }
                        }
                    } else {
                        true
                    }
                })
            };
            run(solver, &m, st, &mut observer)
        });
        if let Some(e) = py_err {
            return Err(e);
        }
        result.map_err(to_pyerr)?;
        let k = rec.time.len();
        let d = PyDict::new(py);
        d.set_item("time", Array1::from(rec.time).into_pyarray(py))?;
        d.set_item(
            "iterations",
            Array1::from(rec.iterations.iter().map(|&i| i as i64).collect::<Vec<_>>()).into_pyarray(py),
        )?;
        d.set_item(
            "nodes",
            Array1::from(nodes.iter().map(|&a| a as i64).collect::<Vec<_>>()).into_pyarray(py),
        )?;
        let nd = Array3::from_shape_vec((k, nodes.len(), 3), rec.nodes).expect("recorded sizes");
        d.set_item("displacement", nd.into_pyarray(py))?;
        if record_fields {
            let f = Array3::from_shape_vec((k, n, 3), rec.fields).expect("recorded sizes");
            d.set_item("fields", f.into_pyarray(py))?;
        }
        Ok(d)
    }
}

#[pymethods]
impl PySolver {
    #[new]
    #[pyo3(signature = (*, rtol=1e-9, atol=0.0, max_iterations=25, line_search=true, max_cutbacks=10, reuse_factor=true))]
    fn new(
        rtol: f64,
        atol: f64,
        max_iterations: i64,
        line_search: bool,
        max_cutbacks: i64,
        reuse_factor: bool,
    ) -> PyResult<Self> {
        let count = |v: i64, what: &str| {
            usize::try_from(v).map_err(|_| PyValueError::new_err(format!("{what} = {v} must be a non-negative count")))
        };
        let (max_iterations, max_cutbacks) = (
            count(max_iterations, "max_iterations")?,
            count(max_cutbacks, "max_cutbacks")?,
        );
        let params = NewtonParams {
            max_iterations,
            rtol,
            atol,
            line_search,
            max_cutbacks,
            reuse_factor,
        };
        params.validate().map_err(to_pyerr)?;
        Ok(Self {
            inner: Solver::new(params),
        })
    }

    /// Static equilibrium under the loads at the state's time, in ``n_steps`` equal load
    /// increments (cut back automatically on failure). ``limit`` picks the elastic response of
    /// a viscoelastic material: "instantaneous" (default) or "long_term" (g_inf-scaled). Returns
    /// one dict per converged increment with ``iterations`` and ``residuals`` [N].
    #[pyo3(name = "static", signature = (model, state, n_steps=10, limit="instantaneous"))]
    fn static_solve<'py>(
        &mut self,
        py: Python<'py>,
        model: &PyModel,
        state: &mut PyState,
        n_steps: usize,
        limit: &str,
    ) -> PyResult<Bound<'py, PyList>> {
        let limit = match limit {
            "instantaneous" => ElasticLimit::Instantaneous,
            "long_term" => ElasticLimit::LongTerm,
            other => {
                return Err(PyValueError::new_err(format!(
                    "limit must be 'instantaneous' or 'long_term', got {other:?}"
                )))
            }
        };
        let m = model.inner.clone();
        let solver = &mut self.inner;
        let st = &mut state.inner;
        let infos = py
            .detach(move || solver.solve_static(&m, st, n_steps, limit))
            .map_err(to_pyerr)?;
        let out = PyList::empty(py);
        for info in infos {
            let d = PyDict::new(py);
            d.set_item("iterations", info.iterations)?;
            d.set_item("residuals", info.residuals)?;
            out.append(d)?;
        }
        Ok(out)
    }

    /// Quasi-static analysis in time from the state's time to ``t_end`` [s] with step ``dt``
    /// [s], carrying the viscoelastic history. At t = 0 the loads present at t = 0 are applied
    /// instantaneously in ``ramp_steps`` increments. Records the displacement of
    /// ``record_nodes`` (and every node if ``record_fields``) after each step. ``callback(t,
    /// iterations)`` is called after each step; returning False stops (the state stays
    /// consistent, so calling again resumes). Ctrl-C stops the same way and raises
    /// KeyboardInterrupt. Returns a dict: ``time`` (k,), ``iterations`` (k,), ``nodes``,
    /// ``displacement`` (k, len(record_nodes), 3) [m], optionally ``fields`` (k, n, 3) [m].
    #[pyo3(signature = (model, state, t_end, dt, *, ramp_steps=4, record_nodes=None, record_fields=false, callback=None))]
    #[allow(clippy::too_many_arguments)]
    fn quasi_static<'py>(
        &mut self,
        py: Python<'py>,
        model: &PyModel,
        state: &mut PyState,
        t_end: f64,
        dt: f64,
        ramp_steps: usize,
        record_nodes: Option<Vec<i64>>,
        record_fields: bool,
        callback: Option<Py<PyAny>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        self.run_time(
            py,
            model,
            state,
            record_nodes,
            record_fields,
            callback,
            move |s, m, st, obs| s.run_quasi_static(m, st, t_end, dt, ramp_steps, obs),
        )
    }

    /// Implicit dynamics (Newmark ``beta``, ``gamma``; consistent mass; Rayleigh damping
    /// ``alpha_mass`` [1/s] and ``beta_stiffness`` [s] on the initial stiffness) from the
    /// state's time to ``t_end`` [s] with step ``dt`` [s], carrying the viscoelastic history.
    /// Recording, callback and return value as in ``quasi_static``.
    #[pyo3(signature = (model, state, t_end, dt, *, beta=0.25, gamma=0.5, alpha_mass=0.0, beta_stiffness=0.0, record_nodes=None, record_fields=false, callback=None))]
    #[allow(clippy::too_many_arguments)]
    fn dynamic<'py>(
        &mut self,
        py: Python<'py>,
        model: &PyModel,
        state: &mut PyState,
        t_end: f64,
        dt: f64,
        beta: f64,
        gamma: f64,
        alpha_mass: f64,
        beta_stiffness: f64,
        record_nodes: Option<Vec<i64>>,
        record_fields: bool,
        callback: Option<Py<PyAny>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let params = DynamicParams {
            beta,
            gamma,
            alpha_mass,
            beta_stiffness,
        };
        self.run_time(
            py,
            model,
            state,
            record_nodes,
            record_fields,
            callback,
            move |s, m, st, obs| s.run_dynamic(m, st, t_end, dt, params, obs),
        )
    }

    /// Accumulated wall-clock seconds per phase (``assembly``, ``factorisation``, ``solve``)
    /// and counts (``factorisations``, ``lblt_fallbacks``, ``lu_fallbacks``: solves of an
    /// indefinite tangent by symmetric LBL^T, or by LU when LBL^T was not accurate).
    #[getter]
    fn timings<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let t = self.inner.timings();
        let d = PyDict::new(py);
        d.set_item("assembly", t.assembly)?;
        d.set_item("factorisation", t.factorisation)?;
        d.set_item("solve", t.solve)?;
        d.set_item("factorisations", t.factorisations)?;
        d.set_item("lblt_fallbacks", t.lblt_fallbacks)?;
        d.set_item("lu_fallbacks", t.lu_fallbacks)?;
        d.set_item("assembly_passes", t.assembly_passes)?;
        d.set_item("assembly_parallel_passes", t.assembly_parallel_passes)?;
        Ok(d)
    }

    /// Resets the accumulated timings.
    fn reset_timings(&mut self) {
        self.inner.reset_timings();
    }
}
