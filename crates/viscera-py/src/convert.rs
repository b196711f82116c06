//! numpy <-> Rust conversions at the Python boundary.
//!
//! Readers copy the data into owned Rust vectors (so the GIL can be released afterwards) and accept
//! any memory layout (C, Fortran, strided, negative strides). Errors:
//! - `TypeError`: the object is not a `numpy.ndarray` (the Python layer calls `np.asarray` first);
//! - `ValueError`: wrong number of dimensions, wrong shape, wrong dtype, negative index.
//!
//! The messages name the argument (`what`) so users see e.g.
//! `nodes must have shape (n, 3), got (10, 2)`.

use numpy::ndarray::{Array2, ArrayView2};
use numpy::prelude::*;
use numpy::{PyArray1, PyArray2, PyArrayDyn, PyUntypedArray};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;

/// Casts to an ndarray and checks that it is 2-D with `cols` columns.
fn two_d<'a, 'py>(
    obj: &'a Bound<'py, PyAny>,
    what: &str,
    cols: usize,
    rows_name: &str,
) -> PyResult<&'a Bound<'py, PyUntypedArray>> {
    let array = obj.cast::<PyUntypedArray>().map_err(|_| {
        let type_name = obj
            .get_type()
            .name()
            .map(|n| n.to_string())
            .unwrap_or_else(|_| "?".to_owned());
        PyTypeError::new_err(format!(
            "{what} must be a numpy.ndarray of shape ({rows_name}, {cols}), got {type_name}"
        ))
    })?;
    let shape = array.shape();
    if shape.len() != 2 || shape[1] != cols {
        return Err(PyValueError::new_err(format!(
            "{what} must have shape ({rows_name}, {cols}), got {}",
            shape_str(shape)
        )));
    }
    Ok(array)
}

/// `(10, 2)`, `(5,)`, `()` as Python prints shapes.
pub(crate) fn shape_str(shape: &[usize]) -> String {
    match shape {
        [n] => format!("({n},)"),
        _ => format!(
            "({})",
            shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")
        ),
    }
}

fn dtype_str(array: &Bound<'_, PyUntypedArray>) -> String {
    array
        .dtype()
        .str()
        .map(|s| s.to_string())
        .unwrap_or_else(|_| "?".to_owned())
}

/// Reads an `(n, 3)` float64 array (e.g. node coordinates) into points.
pub fn read_points(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<[f64; 3]>> {
    let array = two_d(obj, what, 3, "n")?;
    let Ok(array) = array.cast::<PyArray2<f64>>() else {
        return Err(PyValueError::new_err(format!(
            "{what} must have dtype float64, got {}; convert with np.asarray({what}, dtype=np.float64)",
            dtype_str(array)
        )));
    };
    let readonly = array
        .try_readonly()
        .map_err(|e| PyValueError::new_err(format!("{what}: {e}")))?;
    Ok(rows::<f64, 3>(readonly.as_array()))
}

/// Reads an `(m, 4)` int32 or int64 array (e.g. tetrahedron node indices) into index quadruples.
///
/// Only the sign is checked here: that indices are below the node count is the mesh's check
/// (`viscera_core::Error::Mesh`), which knows the nodes.
pub fn read_tets(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<[usize; 4]>> {
    let array = two_d(obj, what, 4, "m")?;
    let signed: Vec<[i64; 4]> = if let Ok(a) = array.cast::<PyArray2<i64>>() {
        let readonly = a
            .try_readonly()
            .map_err(|e| PyValueError::new_err(format!("{what}: {e}")))?;
        rows::<i64, 4>(readonly.as_array())
    } else if let Ok(a) = array.cast::<PyArray2<i32>>() {
        let readonly = a
            .try_readonly()
            .map_err(|e| PyValueError::new_err(format!("{what}: {e}")))?;
        rows::<i32, 4>(readonly.as_array())
            .into_iter()
            .map(|r| r.map(i64::from))
            .collect()
    } else {
        return Err(PyValueError::new_err(format!(
            "{what} must have an integer dtype (int32 or int64), got {}; convert with np.asarray({what}, dtype=np.int64)",
            dtype_str(array)
        )));
    };
    signed
        .iter()
        .enumerate()
        .map(|(row, r)| {
            let mut out = [0usize; 4];
            for (o, &v) in out.iter_mut().zip(r) {
                *o = usize::try_from(v).map_err(|_| {
                    PyValueError::new_err(format!(
                        "{what} must hold non-negative node indices, got {v} in row {row}"
                    ))
                })?;
            }
            Ok(out)
        })
        .collect()
}

/// Copies the rows of an `(n, N)` view (any strides) into fixed-size arrays.
fn rows<T: Copy + Default, const N: usize>(view: ArrayView2<'_, T>) -> Vec<[T; N]> {
    debug_assert_eq!(view.ncols(), N);
    view.rows()
        .into_iter()
        .map(|row| {
            let mut out = [T::default(); N];
            for (o, &v) in out.iter_mut().zip(row.iter()) {
                *o = v;
            }
            out
        })
        .collect()
}

/// Builds an `(n, 3)` float64 array from points, without copying the data again.
pub fn points_to_numpy<'py>(py: Python<'py>, points: Vec<[f64; 3]>) -> Bound<'py, PyArray2<f64>> {
    let n = points.len();
    Array2::from_shape_vec((n, 3), points.into_flattened())
        .expect("n * 3 elements form an (n, 3) array")
        .into_pyarray(py)
}

/// Builds a 1-D float64 array, without copying the data again.
pub fn vec_to_numpy<'py>(py: Python<'py>, values: Vec<f64>) -> Bound<'py, PyArray1<f64>> {
    values.into_pyarray(py)
}

/// Non-negative indices (or counts) from any iterable of Python ints, with errors naming the
/// argument: a negative value, one beyond 2^63 (e.g. 2**64, which would otherwise surface as a
/// bare OverflowError) or a non-integer item.
pub fn index_list(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<usize>> {
    let items = obj.try_iter().map_err(|_| {
        PyTypeError::new_err(format!(
            "{what} must be a sequence of non-negative integers (node indices)"
        ))
    })?;
    items
        .enumerate()
        .map(|(k, item)| index_value(&item?, &format!("{what}[{k}]")))
        .collect()
}

/// One non-negative index or count from a Python int, with errors naming the argument.
pub fn index_value(item: &Bound<'_, PyAny>, what: &str) -> PyResult<usize> {
    match item.extract::<i64>() {
        Ok(v) => usize::try_from(v)
            .map_err(|_| PyValueError::new_err(format!("{what} = {v} must be a non-negative integer"))),
        Err(e) if e.is_instance_of::<pyo3::exceptions::PyOverflowError>(item.py()) => Err(PyValueError::new_err(
            format!("{what} = {item} is beyond any valid index or count (at most 2**63 - 1): check the value"),
        )),
        Err(_) => Err(PyTypeError::new_err(format!(
            "{what} must be an integer, got {} ({})",
            item.repr().map(|r| r.to_string()).unwrap_or_default(),
            item.get_type().name().map(|n| n.to_string()).unwrap_or_default()
        ))),
    }
}

// ---- N-D readers and index writers (the real-time bindings) ----

/// `obj` as a numpy array of `ndim` dimensions (any dtype), or a TypeError / ValueError naming it.
fn as_array<'a, 'py>(obj: &'a Bound<'py, PyAny>, what: &str, ndim: usize) -> PyResult<&'a Bound<'py, PyUntypedArray>> {
    let array = obj.cast::<PyUntypedArray>().map_err(|_| {
        PyTypeError::new_err(format!(
            "{what} must be a {ndim}-D numpy.ndarray; convert with np.asarray({what})"
        ))
    })?;
    if array.ndim() != ndim {
        return Err(PyValueError::new_err(format!(
            "{what} must be {ndim}-D, got shape {}",
            shape_str(array.shape())
        )));
    }
    Ok(array)
}

/// A float64 array of `ndim` dimensions as (shape, values in C order).
pub(crate) fn read_f64(obj: &Bound<'_, PyAny>, what: &str, ndim: usize) -> PyResult<(Vec<usize>, Vec<f64>)> {
    let array = as_array(obj, what, ndim)?;
    let shape = array.shape().to_vec();
    let typed = array.cast::<PyArrayDyn<f64>>().map_err(|_| {
        PyValueError::new_err(format!(
            "{what} must have dtype float64; convert with np.asarray({what}, dtype=np.float64)"
        ))
    })?;
    let ro = typed
        .try_readonly()
        .map_err(|e| PyValueError::new_err(format!("{what}: {e}")))?;
    Ok((shape, ro.as_array().iter().copied().collect()))
}

/// An int32/int64 array of `ndim` dimensions as (shape, non-negative indices in C order).
pub(crate) fn read_index(obj: &Bound<'_, PyAny>, what: &str, ndim: usize) -> PyResult<(Vec<usize>, Vec<usize>)> {
    let array = as_array(obj, what, ndim)?;
    let shape = array.shape().to_vec();
    let signed: Vec<i64> = if let Ok(a) = array.cast::<PyArrayDyn<i64>>() {
        let ro = a
            .try_readonly()
            .map_err(|e| PyValueError::new_err(format!("{what}: {e}")))?;
        ro.as_array().iter().copied().collect()
    } else if let Ok(a) = array.cast::<PyArrayDyn<i32>>() {
        let ro = a
            .try_readonly()
            .map_err(|e| PyValueError::new_err(format!("{what}: {e}")))?;
        ro.as_array().iter().map(|&v| i64::from(v)).collect()
    } else {
        return Err(PyValueError::new_err(format!(
            "{what} must have an integer dtype (int32 or int64); convert with np.asarray({what}, dtype=np.int64)"
        )));
    };
    let values = signed
        .into_iter()
        .map(|v| {
            usize::try_from(v)
                .map_err(|_| PyValueError::new_err(format!("{what} must hold non-negative node indices, got {v}")))
        })
        .collect::<PyResult<Vec<_>>>()?;
    Ok((shape, values))
}

/// Node indices as an int64 numpy array (both runtimes' `surface_nodes`).
pub(crate) fn indices_to_numpy<'py>(py: Python<'py>, v: &[usize]) -> Bound<'py, PyArray1<i64>> {
    v.iter().map(|&a| a as i64).collect::<Vec<_>>().into_pyarray(py)
}

/// Triangles as a (k, 3) int64 numpy array (both runtimes' `surface_triangles`).
pub(crate) fn triangles_to_numpy<'py>(py: Python<'py>, t: &[[usize; 3]]) -> Bound<'py, PyArray2<i64>> {
    Array2::from_shape_fn((t.len(), 3), |(e, k)| t[e][k] as i64).into_pyarray(py)
}
