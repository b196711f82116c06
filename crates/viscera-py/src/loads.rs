//! `TimeFunction`, `Load` and `Dirichlet`: what acts on the model and when.

use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use viscera_core::{Dirichlet, Load, TimeFunction};

use crate::error::to_pyerr;

/// A scalar multiplier in time for a load or a prescribed displacement.
#[pyclass(module = "viscera._core", name = "TimeFunction", frozen)]
#[derive(Clone)]
pub struct PyTimeFunction {
    pub inner: TimeFunction,
}

impl PyTimeFunction {
    fn checked(inner: TimeFunction) -> PyResult<Self> {
        inner.validate().map_err(to_pyerr)?;
        Ok(Self { inner })
    }
}

pub fn time_or_default(t: Option<PyRef<'_, PyTimeFunction>>) -> TimeFunction {
    t.map(|t| t.inner.clone()).unwrap_or_default()
}

#[pymethods]
impl PyTimeFunction {
    /// 1 at all times (the default).
    #[staticmethod]
    fn constant() -> Self {
        Self {
            inner: TimeFunction::Constant,
        }
    }
    /// 0 before t0 [s], 1 from t0 on: a load applied at once and held.
    #[staticmethod]
    #[pyo3(signature = (t0=0.0))]
    fn step(t0: f64) -> PyResult<Self> {
        Self::checked(TimeFunction::Step { t0 })
    }
    /// 0 before t0, linear to 1 at t1 [s], then 1.
    #[staticmethod]
    fn ramp(t0: f64, t1: f64) -> PyResult<Self> {
        Self::checked(TimeFunction::Ramp { t0, t1 })
    }
    /// Piecewise-linear through (times [s], values), constant beyond the ends.
    #[staticmethod]
    fn table(times: Vec<f64>, values: Vec<f64>) -> PyResult<Self> {
        if times.len() != values.len() {
            return Err(PyValueError::new_err(format!(
                "table needs as many values as times, got {} and {}",
                values.len(),
                times.len()
            )));
        }
        Self::checked(TimeFunction::Table(times.into_iter().zip(values).collect()))
    }
    /// Value at time t [s] (ParameterError for a non-finite t).
    fn __call__(&self, t: f64) -> PyResult<f64> {
        self.inner.value(t).map_err(to_pyerr)
    }
    fn __repr__(&self) -> String {
        format!("TimeFunction({:?})", self.inner)
    }
}

/// An external load. Build it with one of the static constructors.
#[pyclass(module = "viscera._core", name = "Load", frozen)]
#[derive(Clone)]
pub struct PyLoad {
    pub inner: Load,
}

fn faces_from(faces: Vec<[i64; 3]>) -> PyResult<Vec<[usize; 3]>> {
    faces
        .into_iter()
        .map(|f| {
            let mut out = [0usize; 3];
            for (o, v) in out.iter_mut().zip(f) {
                *o = usize::try_from(v).map_err(|_| PyValueError::new_err(format!("face index {v} is negative")))?;
            }
            Ok(out)
        })
        .collect()
}

#[pymethods]
impl PyLoad {
    /// The same force [N] on each of ``nodes``.
    #[staticmethod]
    #[pyo3(signature = (nodes, force, time=None))]
    fn nodal_force(
        nodes: &Bound<'_, PyAny>,
        force: [f64; 3],
        time: Option<PyRef<'_, PyTimeFunction>>,
    ) -> PyResult<Self> {
        let nodes = crate::convert::index_list(nodes, "nodes")?;
        Ok(Self {
            inner: Load::nodal_force(nodes, force, time_or_default(time)).map_err(to_pyerr)?,
        })
    }
    /// Dead traction [Pa] (per reference area, fixed direction) on boundary triangles (f, 3).
    #[staticmethod]
    #[pyo3(signature = (faces, traction, time=None))]
    fn traction(faces: Vec<[i64; 3]>, traction: [f64; 3], time: Option<PyRef<'_, PyTimeFunction>>) -> PyResult<Self> {
        Ok(Self {
            inner: Load::Traction {
                faces: faces_from(faces)?,
                traction,
                time: time_or_default(time),
            },
        })
    }
    /// Dead pressure [Pa] on outward-oriented boundary triangles (positive pushes inward).
    #[staticmethod]
    #[pyo3(signature = (faces, pressure, time=None))]
    fn pressure(faces: Vec<[i64; 3]>, pressure: f64, time: Option<PyRef<'_, PyTimeFunction>>) -> PyResult<Self> {
        Ok(Self {
            inner: Load::Pressure {
                faces: faces_from(faces)?,
                pressure,
                time: time_or_default(time),
            },
        })
    }
    /// Body force per unit reference volume [N/m^3].
    #[staticmethod]
    #[pyo3(signature = (density, time=None))]
    fn body_force(density: [f64; 3], time: Option<PyRef<'_, PyTimeFunction>>) -> Self {
        Self {
            inner: Load::BodyForce {
                density,
                time: time_or_default(time),
            },
        }
    }
    /// Gravity: body force rho g with mass density ``rho`` [kg/m^3] and ``g`` [m/s^2].
    #[staticmethod]
    #[pyo3(signature = (rho, g=[0.0, 0.0, -9.81], time=None))]
    fn gravity(rho: f64, g: [f64; 3], time: Option<PyRef<'_, PyTimeFunction>>) -> PyResult<Self> {
        if !(rho > 0.0 && rho.is_finite()) {
            return Err(to_pyerr(viscera_core::Error::Material(format!(
                "density rho = {rho} kg/m^3 must be positive"
            ))));
        }
        Ok(Self {
            inner: Load::BodyForce {
                density: g.map(|c| rho * c),
                time: time_or_default(time),
            },
        })
    }
    fn __repr__(&self) -> String {
        match &self.inner {
            Load::NodalForce { nodes, force, .. } => format!("Load.nodal_force({} nodes, {force:?} N)", nodes.len()),
            Load::Traction { faces, traction, .. } => format!("Load.traction({} faces, {traction:?} Pa)", faces.len()),
            Load::Pressure { faces, pressure, .. } => format!("Load.pressure({} faces, {pressure} Pa)", faces.len()),
            Load::BodyForce { density, .. } => format!("Load.body_force({density:?} N/m^3)"),
        }
    }
}

/// Displacement constraint u_i = value_i * time(t) on chosen directions of ``nodes``.
///
/// Parameters
/// ----------
/// nodes : sequence of int
/// dofs : str
///     Constrained directions, any of "x", "y", "z" (default "xyz").
/// value : (3,) float
///     Prescribed displacement [m] (default zero: a support).
/// time : TimeFunction, optional
#[pyclass(module = "viscera._core", name = "Dirichlet", frozen)]
#[derive(Clone)]
pub struct PyDirichlet {
    pub inner: Dirichlet,
}

#[pymethods]
impl PyDirichlet {
    #[new]
    #[pyo3(signature = (nodes, dofs="xyz", value=[0.0, 0.0, 0.0], time=None))]
    fn new(
        nodes: &Bound<'_, PyAny>,
        dofs: &str,
        value: [f64; 3],
        time: Option<PyRef<'_, PyTimeFunction>>,
    ) -> PyResult<Self> {
        let nodes = crate::convert::index_list(nodes, "nodes")?;
        let mut mask = [false; 3];
        for ch in dofs.chars() {
            match ch {
                'x' => mask[0] = true,
                'y' => mask[1] = true,
                'z' => mask[2] = true,
                other => {
                    return Err(PyValueError::new_err(format!(
                        "dofs must be made of 'x', 'y', 'z', got {other:?} in {dofs:?}"
                    )))
                }
            }
        }
        if mask == [false; 3] {
            return Err(to_pyerr(viscera_core::Error::BoundaryCondition(
                "dofs is empty: name the constrained directions, e.g. 'xyz' or 'z'".into(),
            )));
        }
        Ok(Self {
            inner: Dirichlet {
                nodes,
                dofs: mask,
                value,
                time: time_or_default(time),
            },
        })
    }
    fn __repr__(&self) -> String {
        format!(
            "Dirichlet({} nodes, dofs={:?}, value={:?} m)",
            self.inner.nodes.len(),
            self.inner.dofs,
            self.inner.value
        )
    }
}
