//! The mutable state stepped by the solvers (as MuJoCo's mjData beside mjModel).

use crate::error::{Error, Result};
use crate::material::Mat3;
use crate::model::Model;
use crate::params::ElasticLimit;

/// Which stress the state's displacements were solved with (so post-processing matches).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Response {
    /// A static analysis with this elastic limit (no viscous history).
    Elastic(ElasticLimit),
    /// A time analysis carrying the QLV internal variables.
    History,
}

/// Everything that changes in time. Sizes: N nodes, E elements, K Prony terms.
#[derive(Debug, Clone, PartialEq)]
pub struct State {
    /// Nodal displacements u (3N, dof 3a + i) [m]; written by every converged step.
    pub(crate) u: Vec<f64>,
    /// Nodal velocities (3N) [m/s]; written by dynamic steps (zero in quasi-static analyses).
    pub(crate) v: Vec<f64>,
    /// Nodal accelerations (3N) [m/s^2]; written by dynamic steps.
    pub(crate) a: Vec<f64>,
    /// Time t [s] (pseudo-time in static analyses).
    pub(crate) t: f64,
    /// Elastic element-part stress S_e^n (E) [Pa] at the last converged step (QLV history).
    pub(crate) s_elastic: Vec<Mat3>,
    /// Prony internal variables h_k (E x K, element-major) [Pa].
    pub(crate) h: Vec<Mat3>,
    /// The response the last analysis used.
    pub(crate) response: Response,
    /// Share of the t = 0 loads applied so far by the instantaneous ramp (1 once complete).
    pub(crate) ramp_lambda: f64,
    /// The model this state was made for.
    pub(crate) model_id: u64,
}

impl State {
    /// The undeformed state at rest at t = 0.
    pub fn new(model: &Model) -> Self {
        let n = model.n_dofs();
        let ne = model.mesh.n_tets();
        let nk = model.prony.as_ref().map_or(0, |p| p.len());
        Self {
            u: vec![0.0; n],
            v: vec![0.0; n],
            a: vec![0.0; n],
            t: 0.0,
            s_elastic: vec![Mat3::zeros(); ne],
            h: vec![Mat3::zeros(); ne * nk],
            response: Response::Elastic(ElasticLimit::Instantaneous),
            ramp_lambda: 0.0,
            model_id: model.id,
        }
    }

    /// Checks that this state was made for `model`.
    pub fn check(&self, model: &Model) -> Result<()> {
        if self.model_id != model.id {
            return Err(Error::StateMismatch(
                "this state was created for another model; create it with State::new(&model) (model.new_state() in Python)".into(),
            ));
        }
        Ok(())
    }

    /// Displacements (3N) [m].
    pub fn displacement(&self) -> &[f64] {
        &self.u
    }
    /// Velocities (3N) [m/s].
    pub fn velocity(&self) -> &[f64] {
        &self.v
    }
    /// Accelerations (3N) [m/s^2].
    pub fn acceleration(&self) -> &[f64] {
        &self.a
    }
    /// Time [s].
    pub fn time(&self) -> f64 {
        self.t
    }
    /// Sets the displacement field (3N) [m]; velocities and viscous history are kept.
    pub fn set_displacement(&mut self, u: &[f64]) -> Result<()> {
        if u.len() != self.u.len() {
            return Err(Error::StateMismatch(format!("displacement has length {}, expected {}", u.len(), self.u.len())));
        }
        self.u.copy_from_slice(u);
        Ok(())
    }
}
