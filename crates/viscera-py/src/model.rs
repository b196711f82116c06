//! `Model` (immutable) and `State` (mutable), as MuJoCo's mjModel and mjData.

use std::sync::Arc;

use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyArray2};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use viscera_core::{ElementKind, Model, State};

use crate::convert;
use crate::error::to_pyerr;
use crate::loads::{PyDirichlet, PyLoad};
use crate::material::{PyMaterial, PyProny};
use crate::mesh::PyMesh;

pub fn nodal<'py>(py: Python<'py>, v: &[f64]) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_fn((v.len() / 3, 3), |(a, i)| v[3 * a + i]).into_pyarray(py)
}

pub fn read_nodal(obj: &Bound<'_, PyAny>, what: &str, n_nodes: usize) -> PyResult<Vec<f64>> {
    let rows = convert::read_points(obj, what)?;
    if rows.len() != n_nodes {
        return Err(PyValueError::new_err(format!(
            "{what} must have shape ({n_nodes}, 3), got ({}, 3)",
            rows.len()
        )));
    }
    Ok(rows.into_iter().flatten().collect())
}

fn element_kind(name: &str) -> PyResult<ElementKind> {
    match name {
        "tet4" => Ok(ElementKind::Tet4),
        "tet4anp" => Ok(ElementKind::Tet4Anp),
        other => Err(PyValueError::new_err(format!(
            "unknown element {other:?}: use 'tet4' (plain linear tetrahedron) or 'tet4anp' (locking-free average nodal pressure)"
        ))),
    }
}

pub fn element_name(kind: ElementKind) -> &'static str {
    match kind {
        ElementKind::Tet4 => "tet4",
        ElementKind::Tet4Anp => "tet4anp",
    }
}

/// The finite-element model: mesh, material, element, viscoelasticity, boundary conditions
/// and loads. Immutable once built; the sparsity pattern is computed here once.
///
/// Parameters
/// ----------
/// mesh : Mesh
/// material : Material
/// element : {"tet4", "tet4anp"}, optional
///     Default: "tet4anp" (locking-free) for nearly incompressible materials, else "tet4".
/// prony : Prony, optional
///     Quasi-linear viscoelasticity; None for a purely elastic model.
/// density : float
///     Mass density [kg/m^3] for dynamics (default 1000).
/// fixed : sequence of int, optional
///     Nodes fixed in all directions.
/// dirichlet : list of Dirichlet
/// loads : list of Load
#[pyclass(module = "viscera._core", name = "Model", frozen)]
pub struct PyModel {
    pub inner: Arc<Model>,
}

#[pymethods]
impl PyModel {
    #[new]
    #[pyo3(signature = (mesh, material, *, element=None, prony=None, density=1000.0, fixed=None, dirichlet=Vec::new(), loads=Vec::new()))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        mesh: &PyMesh,
        material: &PyMaterial,
        element: Option<&str>,
        prony: Option<PyRef<'_, PyProny>>,
        density: f64,
        fixed: Option<&Bound<'_, PyAny>>,
        dirichlet: Vec<PyRef<'_, PyDirichlet>>,
        loads: Vec<PyRef<'_, PyLoad>>,
    ) -> PyResult<Self> {
        let mut b = Model::builder(mesh.inner.clone(), material.inner.clone()).density(density);
        if let Some(e) = element {
            b = b.element(element_kind(e)?);
        }
        if let Some(p) = prony {
            b = b.viscoelastic(p.inner.clone());
        }
        if let Some(f) = fixed.filter(|f| !f.is_none()) {
            b = b.fix(convert::index_list(f, "fixed")?);
        }
        for d in dirichlet {
            b = b.dirichlet(d.inner.clone());
        }
        for l in loads {
            b = b.load(l.inner.clone());
        }
        let model = py.detach(move || b.build()).map_err(to_pyerr)?;
        Ok(Self { inner: Arc::new(model) })
    }

    /// The element formulation in use: "tet4" or "tet4anp".
    #[getter]
    fn element(&self) -> &'static str {
        element_name(self.inner.element())
    }
    /// Number of degrees of freedom (3 per node).
    #[getter]
    fn n_dofs(&self) -> usize {
        self.inner.n_dofs()
    }
    /// Number of unconstrained degrees of freedom.
    #[getter]
    fn n_free(&self) -> usize {
        self.inner.n_free()
    }
    /// Stored non-zeros of the global stiffness matrix.
    #[getter]
    fn nnz(&self) -> usize {
        self.inner.nnz()
    }
    /// Number of nodes.
    #[getter]
    fn n_nodes(&self) -> usize {
        self.inner.mesh().n_nodes()
    }
    /// The mesh.
    #[getter]
    fn mesh(&self) -> PyMesh {
        PyMesh {
            inner: self.inner.mesh().clone(),
        }
    }
    /// Constrained directions, shape (n, 3), bool.
    #[getter]
    fn constrained<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<bool>> {
        let c = self.inner.constrained();
        Array2::from_shape_fn((c.len() / 3, 3), |(a, i)| c[3 * a + i]).into_pyarray(py)
    }

    /// Restores a state saved with ``State.to_bytes()`` for this model (checkpoint/resume).
    ///
    /// Raises
    /// ------
    /// StateMismatchError
    ///     The bytes are not a state of this model (other mesh, Prony terms), truncated or corrupt.
    fn state_from_bytes(&self, data: &[u8]) -> PyResult<PyState> {
        let inner = State::from_bytes(&self.inner, data).map_err(to_pyerr)?;
        Ok(PyState {
            inner,
            model: self.inner.clone(),
        })
    }

    /// A new state at rest, undeformed, at t = 0.
    fn new_state(&self) -> PyState {
        PyState {
            inner: State::new(&self.inner),
            model: self.inner.clone(),
        }
    }

    /// Energy [J], internal force (n, 3) [N] and, if ``tangent``, the tangent stiffness as CSC
    /// arrays (data, indices, indptr) over all 3n dofs (dof 3a + i) [N/m], of the instantaneous
    /// elastic law at displacements ``u`` (n, 3) [m]; boundary conditions are not applied.
    #[pyo3(signature = (u, tangent=true))]
    fn assemble<'py>(&self, py: Python<'py>, u: &Bound<'py, PyAny>, tangent: bool) -> PyResult<Bound<'py, PyDict>> {
        let u = read_nodal(u, "u", self.inner.mesh().n_nodes())?;
        let model = self.inner.clone();
        let a = py.detach(move || model.assemble(&u, tangent)).map_err(to_pyerr)?;
        let d = PyDict::new(py);
        d.set_item("energy", a.energy)?;
        d.set_item("internal_force", nodal(py, &a.internal_force))?;
        if tangent {
            let k = a.stiffness;
            d.set_item("data", k.values.into_pyarray(py))?;
            d.set_item(
                "indices",
                k.row_idx.iter().map(|&i| i as i64).collect::<Vec<_>>().into_pyarray(py),
            )?;
            d.set_item(
                "indptr",
                k.col_ptr.iter().map(|&i| i as i64).collect::<Vec<_>>().into_pyarray(py),
            )?;
            d.set_item("shape", (k.n, k.n))?;
        }
        Ok(d)
    }

    /// Post-processed fields of ``state``: ``cauchy`` (m, 6) [Pa] in Voigt order
    /// [xx, yy, zz, xy, yz, xz], ``jacobian`` (m,), ``strain_energy`` [J] and ``reactions``
    /// (n, 3) [N] (internal minus external force; non-zero on constrained dofs).
    fn fields<'py>(&self, py: Python<'py>, state: &PyState) -> PyResult<Bound<'py, PyDict>> {
        let f = self.inner.fields(&state.inner).map_err(to_pyerr)?;
        let d = PyDict::new(py);
        let m = f.cauchy.len();
        d.set_item(
            "cauchy",
            Array2::from_shape_fn((m, 6), |(e, k)| f.cauchy[e][k]).into_pyarray(py),
        )?;
        d.set_item("jacobian", PyArray1::from_vec(py, f.jacobian))?;
        d.set_item("strain_energy", f.strain_energy)?;
        d.set_item("reactions", nodal(py, &f.reactions))?;
        Ok(d)
    }

    fn __repr__(&self) -> String {
        format!(
            "Model(n_nodes={}, n_tets={}, element={}, material={}, viscoelastic={}, n_free={})",
            self.inner.mesh().n_nodes(),
            self.inner.mesh().n_tets(),
            element_name(self.inner.element()),
            self.inner.material().name(),
            self.inner.prony().is_some(),
            self.inner.n_free()
        )
    }
}

/// The mutable state of a model: displacements, velocities, accelerations, viscoelastic
/// internal variables and time. Create it with ``Model.new_state()``; arrays returned are
/// copies.
#[pyclass(module = "viscera._core", name = "State")]
pub struct PyState {
    pub inner: State,
    pub model: Arc<Model>,
}

#[pymethods]
impl PyState {
    /// Nodal displacements, shape (n, 3) [m].
    #[getter]
    fn displacement<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        nodal(py, self.inner.displacement())
    }
    /// Sets the displacements, shape (n, 3) [m] (e.g. an initial guess).
    #[setter]
    fn set_displacement(&mut self, u: &Bound<'_, PyAny>) -> PyResult<()> {
        let u = read_nodal(u, "displacement", self.model.mesh().n_nodes())?;
        self.inner.set_displacement(&u).map_err(to_pyerr)
    }
    /// Nodal velocities, shape (n, 3) [m/s].
    #[getter]
    fn velocity<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        nodal(py, self.inner.velocity())
    }
    /// Nodal accelerations, shape (n, 3) [m/s^2].
    #[getter]
    fn acceleration<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        nodal(py, self.inner.acceleration())
    }
    /// Time [s].
    #[getter]
    fn time(&self) -> f64 {
        self.inner.time()
    }
    /// The complete state (displacements, velocities, accelerations, viscoelastic internal
    /// variables, time) as bytes, for ``Model.state_from_bytes`` in this or another process.
    fn to_bytes<'py>(&self, py: Python<'py>) -> Bound<'py, pyo3::types::PyBytes> {
        pyo3::types::PyBytes::new(py, &self.inner.to_bytes(&self.model))
    }

    /// An independent copy (to branch a simulation or keep a checkpoint).
    fn copy(&self) -> Self {
        Self {
            inner: self.inner.clone(),
            model: self.model.clone(),
        }
    }
    fn __repr__(&self) -> String {
        let umax = self
            .inner
            .displacement()
            .chunks(3)
            .map(|c| (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt())
            .fold(0.0, f64::max);
        format!("State(t={} s, max |u|={:.6e} m)", self.inner.time(), umax)
    }
}
