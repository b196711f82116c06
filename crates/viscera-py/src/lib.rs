//! `viscera._core`: the compiled half of the `viscera` Python package (python/viscera is the other).
//!
//! Pattern for every binding that does real work: convert the numpy inputs into owned Rust data
//! while attached to the interpreter (`convert`), run the core with the GIL released
//! (`py.detach(|| ...)`), map its error with `error::to_pyerr`, and build numpy outputs.
//! Functions whose names start with `_selftest_` exist only for tests/test_packaging.py.

use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

pub mod convert;
pub mod error;
mod error_check;
mod hyper;
mod loads;
mod material;
mod mesh;
mod model;
mod patched;
mod realtime;
mod solver;

pub use error::to_pyerr;

/// Sum of all coordinates of an `(n, 3)` float64 array, computed with the GIL released.
#[pyfunction]
fn _selftest_sum(py: Python<'_>, points: &Bound<'_, PyAny>) -> PyResult<f64> {
    let points = convert::read_points(points, "points")?;
    Ok(py.detach(move || points.iter().flatten().sum()))
}

/// `(nodes (n, 3) float64, flattened tet indices (4 m,) float64)`.
type Roundtrip<'py> = (Bound<'py, numpy::PyArray2<f64>>, Bound<'py, numpy::PyArray1<f64>>);

/// Reads nodes `(n, 3)` float64 and tets `(m, 4)` int32/int64 and returns them as
/// `(nodes (n, 3) float64, tet indices flattened to (4 m,) float64)`.
#[pyfunction]
fn _selftest_roundtrip<'py>(
    py: Python<'py>,
    nodes: &Bound<'py, PyAny>,
    tets: &Bound<'py, PyAny>,
) -> PyResult<Roundtrip<'py>> {
    let nodes = convert::read_points(nodes, "nodes")?;
    let tets = convert::read_tets(tets, "tets")?;
    let flat: Vec<f64> = tets.iter().flatten().map(|&i| i as f64).collect();
    Ok((convert::points_to_numpy(py, nodes), convert::vec_to_numpy(py, flat)))
}

/// Raises the Python exception that `to_pyerr` maps the named `viscera_core::Error` variant to.
#[pyfunction]
fn _selftest_raise(variant: &str) -> PyResult<()> {
    use viscera_core::Error;
    let text = || format!("selftest {variant}");
    let e = match variant {
        "Mesh" => Error::Mesh(text()),
        "BadElements" => Error::BadElements {
            kind: "inverted",
            count: 2,
            elements: vec![3, 7],
            hint: "selftest hint",
        },
        "Material" => Error::Material(text()),
        "BoundaryCondition" => Error::BoundaryCondition(text()),
        "Parameter" => Error::Parameter(text()),
        "Singular" => Error::Singular(text()),
        "Inverted" => Error::Inverted {
            element: 5,
            jacobian: -0.25,
            time: 0.5,
        },
        "NotConverged" => Error::NotConverged {
            time: 1.5,
            cutbacks: 4,
            dt: 1e-3,
            reason: text(),
        },
        "StateMismatch" => Error::StateMismatch(text()),
        "ReducedModel" => Error::ReducedModel(text()),
        "Io" => Error::Io(text()),
        other => return Err(PyValueError::new_err(format!("unknown variant {other:?}"))),
    };
    Err(to_pyerr(e))
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    error::register(m)?;
    // Constants owned by the core, read by the Python layer (materials, CLI help).
    m.add(
        "LIVER_COEFFICIENTS_PA",
        viscera_core::material::LIVER_COEFFICIENTS.to_vec(),
    )?;
    m.add("LIVER_PRONY_TERMS", viscera_core::viscous::LIVER_PRONY.to_vec())?;
    m.add("DEFAULT_BULK_PER_SHEAR", viscera_core::material::DEFAULT_BULK_PER_SHEAR)?;
    m.add("DEFAULT_ERROR_THRESHOLD", viscera_core::rom::DEFAULT_ERROR_THRESHOLD)?;
    m.add("MAX_TETS", viscera_core::mesh::MAX_TETS)?;
    m.add("MAX_NODES", viscera_core::mesh::MAX_NODES)?;
    m.add("MAX_TIME_STEPS", viscera_core::MAX_TIME_STEPS)?;
    m.add("MAX_LOAD_STEPS", viscera_core::MAX_LOAD_STEPS)?;
    m.add_class::<mesh::PyMesh>()?;
    m.add_class::<material::PyMaterial>()?;
    m.add_class::<material::PyProny>()?;
    m.add_class::<loads::PyTimeFunction>()?;
    m.add_class::<loads::PyLoad>()?;
    m.add_class::<loads::PyDirichlet>()?;
    m.add_class::<model::PyModel>()?;
    m.add_class::<model::PyState>()?;
    m.add_class::<solver::PySolver>()?;
    m.add_class::<realtime::PyReducedRuntime>()?;
    m.add_class::<realtime::PyRomState>()?;
    m.add_class::<realtime::PyFullRuntime>()?;
    m.add_class::<realtime::PyFullState>()?;
    m.add_class::<realtime::PyRealtimeLoop>()?;
    m.add_class::<realtime::PySwitchBlend>()?;
    m.add_class::<patched::PyPatchedRuntime>()?;
    m.add_class::<patched::PyPatchedState>()?;
    m.add_class::<error_check::PyErrorCheck>()?;
    m.add_function(wrap_pyfunction!(hyper::ecsw_contributions, m)?)?;
    m.add_function(wrap_pyfunction!(_selftest_sum, m)?)?;
    m.add_function(wrap_pyfunction!(_selftest_roundtrip, m)?)?;
    m.add_function(wrap_pyfunction!(_selftest_raise, m)?)?;
    Ok(())
}
