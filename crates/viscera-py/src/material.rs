//! `Material` and `Prony`: hyperelastic laws and the viscoelastic relaxation function.

use std::sync::Arc;

use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray2, PyReadonlyArray2};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use viscera_core::material::{
    CompressibleNeoHookean, Hyperelastic, Mat3, MooneyRivlin, ReducedPolynomial, VolumetricLaw,
};
use viscera_core::Prony;

use crate::error::to_pyerr;

fn volumetric_law(name: &str) -> PyResult<VolumetricLaw> {
    match name {
        "simo_taylor" => Ok(VolumetricLaw::SimoTaylor),
        "quadratic" => Ok(VolumetricLaw::Quadratic),
        "log_squared" => Ok(VolumetricLaw::LogSquared),
        other => Err(PyValueError::new_err(format!(
            "unknown volumetric law {other:?}; use 'simo_taylor' (kappa/4 (J^2 - 1 - 2 ln J)), 'quadratic' (kappa/2 (J-1)^2) or 'log_squared' (kappa/2 (ln J)^2)"
        ))),
    }
}

/// A hyperelastic law. Build it with one of the static constructors; all moduli in Pa.
///
/// The nearly incompressible laws split W into an isochoric part W(Ibar1, Ibar2) and a
/// volumetric part U(J) with bulk modulus ``kappa``. With viscoelasticity the moduli are the
/// *instantaneous* moduli (the Prony series has G(0) = 1).
#[pyclass(module = "viscera._core", name = "Material", frozen)]
#[derive(Clone)]
pub struct PyMaterial {
    pub inner: Arc<dyn Hyperelastic>,
}

/// `(W [Pa], S (3, 3) [Pa], dS/dE (6, 6) [Pa])` as returned by `Material.evaluate`.
type Evaluated<'py> = (f64, Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<f64>>);

#[pymethods]
impl PyMaterial {
    /// Reduced polynomial W = sum_i C_i0 (Ibar1 - 3)^i + U(J), 1 to 6 coefficients [Pa]
    /// (one: neo-Hookean; three: Yeoh). ``kappa`` [Pa] defaults to ``DEFAULT_BULK_PER_SHEAR``
    /// (1000) times mu = 2 C10.
    #[staticmethod]
    #[pyo3(signature = (coefficients, kappa=None, volumetric="simo_taylor"))]
    fn reduced_polynomial(coefficients: Vec<f64>, kappa: Option<f64>, volumetric: &str) -> PyResult<Self> {
        let c10 = coefficients.first().copied().unwrap_or(0.0);
        let kappa = kappa.unwrap_or_else(|| viscera_core::material::default_kappa(c10));
        let m = ReducedPolynomial::new(&coefficients, kappa, volumetric_law(volumetric)?).map_err(to_pyerr)?;
        Ok(Self { inner: Arc::new(m) })
    }

    /// Human liver (Nava et al. 2008, the founding paper): C10..C50 = ``LIVER_COEFFICIENTS_PA``,
    /// kappa = ``DEFAULT_BULK_PER_SHEAR`` mu.
    #[staticmethod]
    fn liver() -> Self {
        Self {
            inner: Arc::new(ReducedPolynomial::liver()),
        }
    }

    /// Mooney-Rivlin W = C10 (Ibar1 - 3) + C01 (Ibar2 - 3) + U(J) [Pa].
    #[staticmethod]
    #[pyo3(signature = (c10, c01, kappa, volumetric="simo_taylor"))]
    fn mooney_rivlin(c10: f64, c01: f64, kappa: f64, volumetric: &str) -> PyResult<Self> {
        let m = MooneyRivlin::new(c10, c01, kappa, volumetric_law(volumetric)?).map_err(to_pyerr)?;
        Ok(Self { inner: Arc::new(m) })
    }

    /// Compressible neo-Hookean W = mu/2 (I1 - 3) - mu ln J + lam/2 (ln J)^2 [Pa] (the law FEBio
    /// and SOFA call neo-Hookean).
    #[staticmethod]
    fn neo_hookean(mu: f64, lam: f64) -> PyResult<Self> {
        Ok(Self {
            inner: Arc::new(CompressibleNeoHookean::new(mu, lam).map_err(to_pyerr)?),
        })
    }

    /// Compressible neo-Hookean from Young's modulus E [Pa] and Poisson's ratio nu.
    #[staticmethod]
    fn neo_hookean_from_young_poisson(young: f64, poisson: f64) -> PyResult<Self> {
        Ok(Self {
            inner: Arc::new(CompressibleNeoHookean::from_young_poisson(young, poisson).map_err(to_pyerr)?),
        })
    }

    /// Law name.
    #[getter]
    fn name(&self) -> &'static str {
        self.inner.name()
    }
    /// Initial shear modulus mu [Pa].
    #[getter]
    fn shear_modulus(&self) -> f64 {
        self.inner.shear_modulus()
    }
    /// Initial bulk modulus kappa [Pa].
    #[getter]
    fn bulk_modulus(&self) -> f64 {
        self.inner.bulk_modulus()
    }
    /// True when kappa > 50 mu: models then default to the locking-free element.
    #[getter]
    fn nearly_incompressible(&self) -> bool {
        self.inner.nearly_incompressible()
    }

    /// Energy density W [Pa], second Piola-Kirchhoff stress S (3, 3) [Pa] and tangent dS/dE
    /// (6, 6) in Voigt order [11, 22, 33, 12, 23, 13] at a deformation gradient F (3, 3).
    fn evaluate<'py>(&self, py: Python<'py>, f: PyReadonlyArray2<'py, f64>) -> PyResult<Evaluated<'py>> {
        let a = f.as_array();
        if a.shape() != [3, 3] {
            return Err(PyValueError::new_err(format!(
                "F must have shape (3, 3), got {:?}",
                a.shape()
            )));
        }
        let fm = Mat3::from_fn(|i, j| a[[i, j]]);
        let j = fm.determinant();
        if j.is_nan() || j <= 0.0 {
            return Err(PyValueError::new_err(format!(
                "det F = {j} must be positive (no inversion)"
            )));
        }
        let r = self.inner.total(&(fm.transpose() * fm));
        let s = Array2::from_shape_fn((3, 3), |(i, k)| r.stress[(i, k)]).into_pyarray(py);
        let d = Array2::from_shape_fn((6, 6), |(i, k)| r.tangent[(i, k)]).into_pyarray(py);
        Ok((r.energy, s, d))
    }

    fn __repr__(&self) -> String {
        format!(
            "Material({}, mu={:.6e} Pa, kappa={:.6e} Pa)",
            self.inner.name(),
            self.inner.shear_modulus(),
            self.inner.bulk_modulus()
        )
    }
}

/// Reduced relaxation function G(t) = g_inf + sum_k g_k exp(-t / tau_k) with G(0) = 1.
///
/// Parameters
/// ----------
/// terms : list of (g_k, tau_k)
///     Fractions g_k >= 0 (sum < 1) and time constants tau_k > 0 [s].
#[pyclass(module = "viscera._core", name = "Prony", frozen)]
#[derive(Clone)]
pub struct PyProny {
    pub inner: Prony,
}

#[pymethods]
impl PyProny {
    #[new]
    fn new(terms: Vec<(f64, f64)>) -> PyResult<Self> {
        Ok(Self {
            inner: Prony::new(&terms).map_err(to_pyerr)?,
        })
    }
    /// Human liver: the (g_k, tau_k [s]) pairs of ``LIVER_PRONY_TERMS``.
    #[staticmethod]
    fn liver() -> Self {
        Self { inner: Prony::liver() }
    }
    /// The (g_k, tau_k [s]) pairs.
    #[getter]
    fn terms(&self) -> Vec<(f64, f64)> {
        self.inner.terms().to_vec()
    }
    /// Long-term fraction g_inf = 1 - sum g_k.
    #[getter]
    fn g_inf(&self) -> f64 {
        self.inner.g_inf()
    }
    /// G(t) at time t >= 0 [s] since the load was applied (ParameterError for t < 0 or NaN).
    fn relaxation(&self, t: f64) -> PyResult<f64> {
        self.inner.relaxation(t).map_err(to_pyerr)
    }
    fn __repr__(&self) -> String {
        format!("Prony({:?})", self.inner.terms())
    }
}
