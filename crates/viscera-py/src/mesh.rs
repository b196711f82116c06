//! `Mesh`: a validated tetrahedral mesh.

use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyArray2};
use pyo3::prelude::*;
use viscera_core::mesh::TetMesh;

use crate::convert;
use crate::error::to_pyerr;

/// A tetrahedral mesh in its reference configuration, validated on construction.
///
/// Parameters
/// ----------
/// points : ndarray, shape (n, 3), float64
///     Node coordinates [m].
/// tets : ndarray, shape (m, 4), int32 or int64
///     Node indices of each tetrahedron (0-based), ordered so that
///     det[x1 - x0, x2 - x0, x3 - x0] > 0.
///
/// Raises
/// ------
/// MeshError
///     Non-finite coordinates, out-of-range or repeated indices, unreferenced nodes.
/// BadElementsError
///     Inverted or degenerate tetrahedra (``.elements`` lists their indices).
#[pyclass(module = "viscera._core", name = "Mesh", frozen)]
pub struct PyMesh {
    pub inner: TetMesh,
}

#[pymethods]
impl PyMesh {
    #[new]
    fn new(py: Python<'_>, points: &Bound<'_, PyAny>, tets: &Bound<'_, PyAny>) -> PyResult<Self> {
        let points = convert::read_points(points, "points")?;
        let tets = convert::read_tets(tets, "tets")?;
        let inner = py.detach(move || TetMesh::new(points, tets)).map_err(to_pyerr)?;
        Ok(Self { inner })
    }

    /// A box [0, lx] x [0, ly] x [0, lz] [m] of nx x ny x nz cubes, each split into six
    /// tetrahedra. Node (i, j, k) has index i + (nx+1) (j + (ny+1) k).
    /// Fails with MeshError beyond ``MAX_TETS`` tetrahedra (checked before allocating).
    #[staticmethod]
    fn box_grid(py: Python<'_>, cells: &Bound<'_, PyAny>, lengths: [f64; 3]) -> PyResult<Self> {
        let c = convert::index_list(cells, "cells")?;
        let [nx, ny, nz] = c[..] else {
            return Err(pyo3::exceptions::PyValueError::new_err(format!(
                "cells must hold 3 counts (nx, ny, nz), got {}",
                c.len()
            )));
        };
        let inner = py
            .detach(move || TetMesh::box_grid([nx, ny, nz], lengths))
            .map_err(to_pyerr)?;
        Ok(Self { inner })
    }

    /// Node coordinates, shape (n, 3) [m] (a copy).
    #[getter]
    fn points<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        convert::points_to_numpy(py, self.inner.points().to_vec())
    }

    /// Tetrahedra, shape (m, 4), int64 (a copy).
    #[getter]
    fn tets<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<i64>> {
        let t = self.inner.tets();
        Array2::from_shape_fn((t.len(), 4), |(e, k)| t[e][k] as i64).into_pyarray(py)
    }

    /// Reference element volumes, shape (m,) [m^3].
    #[getter]
    fn volumes<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        convert::vec_to_numpy(py, self.inner.volumes().to_vec())
    }

    /// Number of nodes.
    #[getter]
    fn n_nodes(&self) -> usize {
        self.inner.n_nodes()
    }

    /// Number of tetrahedra.
    #[getter]
    fn n_tets(&self) -> usize {
        self.inner.n_tets()
    }

    /// Total reference volume [m^3].
    #[getter]
    fn volume(&self) -> f64 {
        self.inner.volume()
    }

    /// Boundary triangles, outward oriented, shape (f, 3), int64.
    fn boundary_faces<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<i64>> {
        let f = self.inner.boundary_faces();
        Array2::from_shape_fn((f.len(), 3), |(i, k)| f[i][k] as i64).into_pyarray(py)
    }

    fn __repr__(&self) -> String {
        format!(
            "Mesh(n_nodes={}, n_tets={}, volume={:.6e} m^3)",
            self.inner.n_nodes(),
            self.inner.n_tets(),
            self.inner.volume()
        )
    }
}
