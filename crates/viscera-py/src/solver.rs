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

/// Most bytes the records of one `quasi_static` / `dynamic` call may hold (8 GB).
const MAX_RECORD_BYTES: f64 = 8e9;

/// Expected step count of a run from `t0` to `t_end` with step `dt` plus `extra` ramp steps
/// (cut-backs add a few more; a non-finite value is left to the core's own checks).
fn expected_steps(t0: f64, t_end: f64, dt: f64, extra: usize) -> f64 {
    let steps = ((t_end - t0) / dt).ceil() + extra as f64;
    if steps.is_finite() {
        steps.max(0.0)
    } else {
        0.0
    }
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
        record_nodes: Option<&Bound<'py, PyAny>>,
        record_fields: bool,
        callback: Option<Py<PyAny>>,
        expected_steps: f64,
        run: impl FnOnce(
                &mut Solver,
                &Model,
                &mut State,
                &mut dyn FnMut(&State, &StepInfo) -> bool,
            ) -> viscera_core::Result<()>
            + Send,
    ) -> PyResult<Bound<'py, PyDict>> {
        let n = model.inner.mesh().n_nodes();
        let nodes = match record_nodes {
            Some(obj) if !obj.is_none() => crate::convert::index_list(obj, "record_nodes")?,
            _ => Vec::new(),
        };
        if let Some(&a) = nodes.iter().find(|&&a| a >= n) {
            return Err(PyValueError::new_err(format!(
                "record_nodes names node {a}, but the mesh has {n} nodes"
            )));
        }
        // Recorded fields grow with every step: refuse a request that could not fit in memory
        // before running for hours and then aborting.
        let bytes =
            expected_steps * 8.0 * (3.0 * nodes.len() as f64 + if record_fields { 3.0 * n as f64 } else { 0.0 });
        if bytes > MAX_RECORD_BYTES {
            return Err(to_pyerr(viscera_core::Error::Parameter(format!(
                "recording {expected_steps:.3e} steps would hold {:.3e} GB (limit {:.0} GB): record fewer nodes, \
                 drop record_fields, or run shorter calls (t_end) with a larger dt",
                bytes / 1e9,
                MAX_RECORD_BYTES / 1e9
            ))));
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
        let error = match (py_err, result) {
            (Some(e), _) => Some(e),
            (None, Err(e)) => Some(to_pyerr(e)),
            (None, Ok(())) => None,
        };
        let history = rec.into_dict(py, &nodes, n, record_fields)?;
        match error {
            // An interrupted or failed run keeps what it recorded: the state is at the last
            // converged step and `history` holds every step up to it.
            Some(e) => {
                e.value(py).setattr("history", &history)?;
                Err(e)
            }
            None => Ok(history),
        }
    }
}

/// `n_steps` as a count, with errors naming it (-3 or 2**64 are not bare OverflowErrors).
fn n_steps_arg(obj: &Bound<'_, PyAny>) -> PyResult<usize> {
    crate::convert::index_value(obj, "n_steps")
}

/// `max_iterations` as a count, with errors naming it (2**64 is not a bare OverflowError).
pub(crate) fn max_iterations_arg(obj: &Bound<'_, PyAny>) -> PyResult<usize> {
    crate::convert::index_value(obj, "max_iterations")
}

/// `max_cutbacks` as a count, with errors naming it.
fn max_cutbacks_arg(obj: &Bound<'_, PyAny>) -> PyResult<usize> {
    crate::convert::index_value(obj, "max_cutbacks")
}

/// `ramp_steps` as a count, with errors naming it.
fn ramp_steps_arg(obj: &Bound<'_, PyAny>) -> PyResult<usize> {
    crate::convert::index_value(obj, "ramp_steps")
}

impl Records {
    /// The recorded steps as the dict `quasi_static` and `dynamic` return.
    fn into_dict<'py>(
        self,
        py: Python<'py>,
        nodes: &[usize],
        n: usize,
        record_fields: bool,
    ) -> PyResult<Bound<'py, PyDict>> {
        let k = self.time.len();
        let d = PyDict::new(py);
        d.set_item("time", Array1::from(self.time).into_pyarray(py))?;
        d.set_item(
            "iterations",
            Array1::from(self.iterations.iter().map(|&i| i as i64).collect::<Vec<_>>()).into_pyarray(py),
        )?;
        d.set_item(
            "nodes",
            Array1::from(nodes.iter().map(|&a| a as i64).collect::<Vec<_>>()).into_pyarray(py),
        )?;
        let nd = Array3::from_shape_vec((k, nodes.len(), 3), self.nodes).expect("recorded sizes");
        d.set_item("displacement", nd.into_pyarray(py))?;
        if record_fields {
            let f = Array3::from_shape_vec((k, n, 3), self.fields).expect("recorded sizes");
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
        #[pyo3(from_py_with = max_iterations_arg)] max_iterations: usize,
        line_search: bool,
        #[pyo3(from_py_with = max_cutbacks_arg)] max_cutbacks: usize,
        reuse_factor: bool,
    ) -> PyResult<Self> {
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
    /// increments (cut back automatically on failure; 1 to ``MAX_LOAD_STEPS``). ``limit`` picks
    /// the elastic response of a viscoelastic material: "instantaneous" (default) or "long_term"
    /// (g_inf-scaled). The state then holds the matching viscoelastic history, so
    /// ``quasi_static`` continues from it: after "instantaneous" the material creeps as after a
    /// step load, after "long_term" it is fully relaxed (docs/theory.md). Returns one dict per
    /// converged increment with ``iterations`` and ``residuals`` [N]. Ctrl-C stops between
    /// increments (the state keeps the last converged load share) and raises KeyboardInterrupt.
    #[pyo3(name = "static", signature = (model, state, n_steps=10, limit="instantaneous"))]
    fn static_solve<'py>(
        &mut self,
        py: Python<'py>,
        model: &PyModel,
        state: &mut PyState,
        #[pyo3(from_py_with = n_steps_arg)] n_steps: usize,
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
        let mut interrupted: Option<PyErr> = None;
        let infos = py
            .detach(|| {
                // Between increments: Ctrl-C needs the interpreter for a moment.
                solver.solve_static_observed(&m, st, n_steps, limit, |_, _| {
                    Python::attach(|py| match py.check_signals() {
                        Ok(()) => true,
                        Err(e) => {
                            interrupted = Some(e);
                            false
                        }
                    })
                })
            })
            .map_err(to_pyerr)?;
        if let Some(e) = interrupted {
            return Err(e);
        }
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
    /// instantaneously in ``ramp_steps`` increments (not again after ``static``). Records the
    /// displacement of ``record_nodes`` (and every node if ``record_fields``) after each ramp
    /// increment and at every t0 + k dt (cut-back sub-steps are not recorded). ``callback(t,
    /// iterations)`` is called after each step; returning False stops (the state stays
    /// consistent, so calling again resumes). Ctrl-C stops the same way and raises
    /// KeyboardInterrupt; that exception (and any solver error) carries what was recorded up to
    /// the last converged step as ``.history``. At most ``MAX_TIME_STEPS`` steps per call
    /// (ParameterError naming dt and t_end beyond). Returns a dict: ``time`` (k,), ``iterations`` (k,), ``nodes``,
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
        #[pyo3(from_py_with = ramp_steps_arg)] ramp_steps: usize,
        record_nodes: Option<&Bound<'py, PyAny>>,
        record_fields: bool,
        callback: Option<Py<PyAny>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let steps = expected_steps(state.inner.time(), t_end, dt, ramp_steps);
        self.run_time(
            py,
            model,
            state,
            record_nodes,
            record_fields,
            callback,
            steps,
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
        record_nodes: Option<&Bound<'py, PyAny>>,
        record_fields: bool,
        callback: Option<Py<PyAny>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let params = DynamicParams {
            beta,
            gamma,
            alpha_mass,
            beta_stiffness,
        };
        let steps = expected_steps(state.inner.time(), t_end, dt, 0);
        self.run_time(
            py,
            model,
            state,
            record_nodes,
            record_fields,
            callback,
            steps,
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

    /// The condensed tangent's Cholesky factor of the last symbolic analysis: its fill-reducing
    /// ``ordering`` ("AMD" or "nested dissection"; "" before any, or when every system went
    /// through T4ANP's augmented solve), stored ``factor_entries`` and predicted ``factor_flops``
    /// per numeric factorisation.
    #[getter]
    fn factor_info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let t = self.inner.timings();
        let d = PyDict::new(py);
        d.set_item("ordering", t.ordering)?;
        d.set_item("factor_entries", t.factor_entries)?;
        d.set_item("factor_flops", t.factor_flops)?;
        Ok(d)
    }

    /// Resets the accumulated timings.
    fn reset_timings(&mut self) {
        self.inner.reset_timings();
    }
}
