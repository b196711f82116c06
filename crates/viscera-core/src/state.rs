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
                "this state was created by another model; use model.new_state() (State::new(&model) in Rust)".into(),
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
            return Err(Error::StateMismatch(format!(
                "displacement has length {}, expected {}",
                u.len(),
                self.u.len()
            )));
        }
        self.u.copy_from_slice(u);
        Ok(())
    }
}

/// Magic bytes and format version of a saved state.
const MAGIC: &[u8; 8] = b"VSCSTATE";
const VERSION: u32 = 1;

impl State {
    /// Serialises the state (little-endian f64 arrays behind a header that records the sizes
    /// and a fingerprint of the model), so that a long run can be checkpointed and resumed in
    /// another process.
    pub fn to_bytes(&self, model: &Model) -> Vec<u8> {
        let mut out = Vec::with_capacity(64 + 8 * (3 * self.u.len() + 9 * (self.s_elastic.len() + self.h.len())));
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&VERSION.to_le_bytes());
        for v in [
            self.u.len() as u64,
            self.s_elastic.len() as u64,
            self.h.len() as u64,
            fingerprint(model),
        ] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        let (tag, lim) = match self.response {
            Response::History => (0u32, 0u32),
            Response::Elastic(ElasticLimit::Instantaneous) => (1, 0),
            Response::Elastic(ElasticLimit::LongTerm) => (1, 1),
        };
        out.extend_from_slice(&tag.to_le_bytes());
        out.extend_from_slice(&lim.to_le_bytes());
        for x in [self.t, self.ramp_lambda]
            .iter()
            .chain(&self.u)
            .chain(&self.v)
            .chain(&self.a)
        {
            out.extend_from_slice(&x.to_le_bytes());
        }
        for m in self.s_elastic.iter().chain(&self.h) {
            for x in m.iter() {
                out.extend_from_slice(&x.to_le_bytes());
            }
        }
        out
    }

    /// Restores a state written by [`State::to_bytes`] for the same model (same mesh, element
    /// count and Prony terms); anything else is refused with `StateMismatch`.
    pub fn from_bytes(model: &Model, bytes: &[u8]) -> Result<Self> {
        let bad = |why: &str| Error::StateMismatch(format!("cannot read the saved state: {why}"));
        if bytes.len() < 52 || &bytes[..8] != MAGIC {
            return Err(bad("not a viscera state file"));
        }
        let u32_at = |k: usize| u32::from_le_bytes(bytes[k..k + 4].try_into().expect("4 bytes"));
        let u64_at = |k: usize| u64::from_le_bytes(bytes[k..k + 8].try_into().expect("8 bytes"));
        if u32_at(8) != VERSION {
            return Err(bad(&format!(
                "format version {} (this build reads {VERSION})",
                u32_at(8)
            )));
        }
        let mut state = State::new(model);
        let (nu, ne, nh, fp) = (
            u64_at(12) as usize,
            u64_at(20) as usize,
            u64_at(28) as usize,
            u64_at(36),
        );
        if nu != state.u.len() || ne != state.s_elastic.len() || nh != state.h.len() || fp != fingerprint(model) {
            return Err(Error::StateMismatch(
                "the saved state belongs to another model (mesh, elements or Prony terms differ)".into(),
            ));
        }
        let expected = 52 + 8 * (2 + 3 * nu + 9 * (ne + nh));
        if bytes.len() != expected {
            return Err(bad(&format!(
                "{} bytes instead of {expected}: the file is truncated or corrupt",
                bytes.len()
            )));
        }
        state.response = match (u32_at(44), u32_at(48)) {
            (0, _) => Response::History,
            (1, 0) => Response::Elastic(ElasticLimit::Instantaneous),
            (1, 1) => Response::Elastic(ElasticLimit::LongTerm),
            _ => return Err(bad("unknown response tag")),
        };
        let mut vals = bytes[52..]
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")));
        let mut next = || vals.next().expect("length checked");
        state.t = next();
        state.ramp_lambda = next();
        for x in state.u.iter_mut().chain(state.v.iter_mut()).chain(state.a.iter_mut()) {
            *x = next();
        }
        for m in state.s_elastic.iter_mut().chain(state.h.iter_mut()) {
            for x in m.iter_mut() {
                *x = next();
            }
        }
        if !(state.t.is_finite() && state.u.iter().all(|x| x.is_finite())) {
            return Err(bad("it holds non-finite values"));
        }
        Ok(state)
    }
}

/// A cheap fingerprint of the model's mesh and viscous layout (FNV-1a over sizes, coordinates
/// and connectivity), stable across processes.
fn fingerprint(model: &Model) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |v: u64| {
        for b in v.to_le_bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    eat(model.mesh.n_nodes() as u64);
    eat(model.prony.as_ref().map_or(0, |p| p.len()) as u64);
    for p in model.mesh.points() {
        for c in p {
            eat(c.to_bits());
        }
    }
    for t in model.mesh.tets() {
        for &a in t {
            eat(a as u64);
        }
    }
    h
}
