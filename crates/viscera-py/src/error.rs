//! Python exceptions for `viscera_core::Error`: one class per variant, all in `viscera._core`,
//! all subclasses of `VisceraError(Exception)`.
//!
//! | variant              | class                    | bases                       |
//! |----------------------|--------------------------|-----------------------------|
//! | `Mesh`               | `MeshError`              | `VisceraError`, `ValueError` |
//! | `BadElements`        | `BadElementsError`       | `VisceraError`              |
//! | `Material`           | `MaterialError`          | `VisceraError`, `ValueError` |
//! | `BoundaryCondition`  | `BoundaryConditionError` | `VisceraError`, `ValueError` |
//! | `Parameter`          | `ParameterError`         | `VisceraError`, `ValueError` |
//! | `Singular`           | `SingularError`          | `VisceraError`              |
//! | `Inverted`           | `InvertedError`          | `VisceraError`              |
//! | `NotConverged`       | `NotConvergedError`      | `VisceraError`              |
//! | `StateMismatch`      | `StateMismatchError`     | `VisceraError`              |
//! | `ReducedModel`       | `ReducedModelError`      | `VisceraError`, `ValueError` |
//! | `Io`                 | `OSError` (built-in)     |                             |
//!
//! The message is the core's `Display` text, unchanged. Variants with fields also set them as
//! attributes on the exception instance (`BadElementsError.kind/.count/.elements`,
//! `InvertedError.element/.jacobian/.time`, `NotConvergedError.time/.cutbacks/.dt/.reason`) so
//! Python code can react without parsing messages.
//!
//! `create_exception!` takes a single base class, so the four "bad input" classes that are also
//! `ValueError`s are made by `create_value_exception!` below, which mirrors `create_exception!`
//! (lazily created, cached type object; same `new_err` API) but gives the class the two bases.

use pyo3::exceptions::{PyException, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple, PyType};
use viscera_core::Error;

/// The Python module the classes live in (their `__module__`).
pub const MODULE: &str = "viscera._core";

pyo3::create_exception!(
    viscera._core,
    VisceraError,
    PyException,
    "Base class of every error raised by viscera."
);

pyo3::create_exception!(
    viscera._core,
    BadElementsError,
    VisceraError,
    "The reference mesh has inverted or degenerate tetrahedra (attributes: kind, count, elements)."
);
pyo3::create_exception!(
    viscera._core,
    SingularError,
    VisceraError,
    "The stiffness matrix is singular, usually because rigid-body motion is not prevented."
);
pyo3::create_exception!(
    viscera._core,
    InvertedError,
    VisceraError,
    "An element turned inside out (J <= 0) during the solve (attributes: element, jacobian, time)."
);
pyo3::create_exception!(
    viscera._core,
    NotConvergedError,
    VisceraError,
    "Newton did not converge after all cut-backs (attributes: time, cutbacks, dt, reason)."
);
pyo3::create_exception!(
    viscera._core,
    StateMismatchError,
    VisceraError,
    "A state was used with a model it does not belong to."
);

/// Like `pyo3::create_exception!`, for a class with bases `(VisceraError, ValueError)`.
macro_rules! create_value_exception {
    ($name:ident, $doc:literal) => {
        #[doc = $doc]
        #[repr(transparent)]
        pub struct $name(pyo3::PyAny);

        impl $name {
            /// Creates a new [`PyErr`] of this type.
            pub fn new_err<A>(args: A) -> PyErr
            where
                A: pyo3::PyErrArguments + Send + Sync + 'static,
            {
                PyErr::new::<$name, A>(args)
            }
        }

        // SAFETY: `type_object_raw` returns a pointer to a live type object: the class is created
        // once, kept alive by the static for the rest of the process, and is a subclass of
        // BaseException whose instances have the plain `PyBaseExceptionObject` layout.
        unsafe impl pyo3::type_object::PyTypeInfo for $name {
            fn type_object_raw(py: Python<'_>) -> *mut pyo3::ffi::PyTypeObject {
                static TYPE_OBJECT: pyo3::sync::PyOnceLock<Py<PyType>> = pyo3::sync::PyOnceLock::new();
                TYPE_OBJECT
                    .get_or_init(py, || {
                        new_value_exception_type(py, stringify!($name), $doc)
                            .unwrap_or_else(|e| panic!("failed to create {}.{}: {e}", MODULE, stringify!($name)))
                    })
                    .as_ptr()
                    .cast()
            }
        }
    };
}

/// `type(name, (VisceraError, ValueError), {"__module__": MODULE, "__doc__": doc})`, which is what
/// `PyErr_NewExceptionWithDoc` does for a tuple of bases.
fn new_value_exception_type(py: Python<'_>, name: &str, doc: &str) -> PyResult<Py<PyType>> {
    let bases = PyTuple::new(py, [py.get_type::<VisceraError>(), py.get_type::<PyValueError>()])?;
    let namespace = PyDict::new(py);
    namespace.set_item("__module__", MODULE)?;
    namespace.set_item("__doc__", doc)?;
    let class = py.get_type::<PyType>().call1((name, bases, namespace))?;
    Ok(class.cast_into::<PyType>()?.unbind())
}

create_value_exception!(
    MeshError,
    "The mesh is unusable as given (bad indices, NaN coordinates, unreferenced nodes ...)."
);
create_value_exception!(MaterialError, "A material parameter is out of its physical range.");
create_value_exception!(
    BoundaryConditionError,
    "A boundary condition or load refers to something that does not exist or is inconsistent."
);
create_value_exception!(
    ReducedModelError,
    "The arrays of a reduced model (basis, reduced stiffness, surface, creep terms) are inconsistent."
);
create_value_exception!(ParameterError, "Solver or analysis settings are out of range.");

/// Converts a core error into the Python exception of its variant, with the core's message.
pub fn to_pyerr(e: Error) -> PyErr {
    let message = e.to_string();
    match e {
        Error::Mesh(_) => MeshError::new_err(message),
        Error::Material(_) => MaterialError::new_err(message),
        Error::BoundaryCondition(_) => BoundaryConditionError::new_err(message),
        Error::Parameter(_) => ParameterError::new_err(message),
        Error::Singular(_) => SingularError::new_err(message),
        Error::StateMismatch(_) => StateMismatchError::new_err(message),
        Error::ReducedModel(_) => ReducedModelError::new_err(message),
        Error::Io(_) => pyo3::exceptions::PyOSError::new_err(message),
        Error::BadElements {
            kind, count, elements, ..
        } => with_attributes(BadElementsError::new_err(message), |err| {
            err.setattr("kind", kind)?;
            err.setattr("count", count)?;
            err.setattr("elements", elements)
        }),
        Error::Inverted {
            element,
            jacobian,
            time,
        } => with_attributes(InvertedError::new_err(message), |err| {
            err.setattr("element", element)?;
            err.setattr("jacobian", jacobian)?;
            err.setattr("time", time)
        }),
        Error::NotConverged {
            time,
            cutbacks,
            dt,
            reason,
        } => with_attributes(NotConvergedError::new_err(message), |err| {
            err.setattr("time", time)?;
            err.setattr("cutbacks", cutbacks)?;
            err.setattr("dt", dt)?;
            err.setattr("reason", reason)
        }),
    }
}

/// Instantiates `err` and sets attributes on the exception object. If that fails (it should not),
/// the error raised while doing it is returned instead, so no failure is hidden.
fn with_attributes(
    err: PyErr,
    set: impl for<'py> FnOnce(&Bound<'py, pyo3::exceptions::PyBaseException>) -> PyResult<()>,
) -> PyErr {
    Python::attach(|py| match set(err.value(py)) {
        Ok(()) => err,
        Err(failure) => failure,
    })
}

/// Adds every exception class to the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("VisceraError", py.get_type::<VisceraError>())?;
    m.add("MeshError", py.get_type::<MeshError>())?;
    m.add("BadElementsError", py.get_type::<BadElementsError>())?;
    m.add("MaterialError", py.get_type::<MaterialError>())?;
    m.add("BoundaryConditionError", py.get_type::<BoundaryConditionError>())?;
    m.add("ParameterError", py.get_type::<ParameterError>())?;
    m.add("SingularError", py.get_type::<SingularError>())?;
    m.add("InvertedError", py.get_type::<InvertedError>())?;
    m.add("NotConvergedError", py.get_type::<NotConvergedError>())?;
    m.add("StateMismatchError", py.get_type::<StateMismatchError>())?;
    m.add("ReducedModelError", py.get_type::<ReducedModelError>())?;
    Ok(())
}
