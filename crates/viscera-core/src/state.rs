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

    /// Displacements (3N) \[m\].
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
    /// Time \[s\].
    pub fn time(&self) -> f64 {
        self.t
    }
    /// Sets the displacement field (3N) \[m\]; velocities and viscous history are kept. A field
    /// with a NaN or infinite entry is refused (`Error::Parameter`), since every later step would
    /// turn it into NaN results.
    pub fn set_displacement(&mut self, u: &[f64]) -> Result<()> {
        if u.len() != self.u.len() {
            return Err(Error::StateMismatch(format!(
                "displacement has length {}, expected {}",
                u.len(),
                self.u.len()
            )));
        }
        if let Some(d) = u.iter().position(|x| !x.is_finite()) {
            return Err(Error::Parameter(format!(
                "displacement of node {} (direction {}) is {}: every displacement must be a finite number of metres",
                d / 3,
                ["x", "y", "z"][d % 3],
                u[d]
            )));
        }
        self.u.copy_from_slice(u);
        Ok(())
    }
}

/// Magic bytes and format version of a saved state. Version 2 appends an FNV-1a 64 checksum
/// of everything before it; version 1 had none.
const MAGIC: &[u8; 8] = b"VSCSTATE";
const VERSION: u32 = 2;
/// Header bytes: magic, version, 4 sizes/fingerprint (u64), response tag and limit (u32).
const HEADER: usize = 52;
/// Bytes of the trailing checksum.
const CHECKSUM: usize = 8;

impl State {
    /// Serialises the state (little-endian f64 arrays behind a header that records the sizes
    /// and a fingerprint of the model, followed by an FNV-1a 64 checksum of all preceding bytes),
    /// so that a long run can be checkpointed and resumed in another process.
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
        let sum = fnv1a(&out);
        out.extend_from_slice(&sum.to_le_bytes());
        out
    }

    /// Restores a state written by [`State::to_bytes`] for the same model (same mesh, element
    /// count and Prony terms); anything else is refused with `StateMismatch`, as are a wrong
    /// checksum (a damaged file), an older format and non-finite values.
    pub fn from_bytes(model: &Model, bytes: &[u8]) -> Result<Self> {
        let bad = |why: &str| Error::StateMismatch(format!("cannot read the saved state: {why}"));
        if bytes.len() < 12 || &bytes[..8] != MAGIC {
            return Err(bad("not a viscera state (it does not start with the state header); \
                 give the bytes of State.to_bytes / a checkpoint written by viscera"));
        }
        let u32_at = |k: usize| u32::from_le_bytes(bytes[k..k + 4].try_into().expect("4 bytes"));
        let u64_at = |k: usize| u64::from_le_bytes(bytes[k..k + 8].try_into().expect("8 bytes"));
        let version = u32_at(8);
        if version != VERSION {
            return Err(bad(&format!(
                "format version {version}, this build reads version {VERSION} (states carry a checksum since \
                 version 2); start the run again with this viscera"
            )));
        }
        if bytes.len() < HEADER + CHECKSUM {
            return Err(bad(&format!("{} bytes: the file is truncated", bytes.len())));
        }
        let (body, stored) = bytes.split_at(bytes.len() - CHECKSUM);
        if fnv1a(body) != u64::from_le_bytes(stored.try_into().expect("8 bytes")) {
            return Err(bad("the checksum does not match: the file is truncated or damaged; \
                 resume from an earlier copy or start the run again"));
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
        let expected = HEADER + 8 * (2 + 3 * nu + 9 * (ne + nh)) + CHECKSUM;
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
        let mut vals = body[HEADER..]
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
        // A checksum only proves the bytes are what was written: a state edited (or written
        // after a failure) with NaN would resume into NaN results, so the values are checked too.
        if !(state.t.is_finite() && state.t >= 0.0) {
            return Err(bad(&format!(
                "its time is {} s; a state's time is finite and >= 0",
                state.t
            )));
        }
        if !(0.0..=1.0).contains(&state.ramp_lambda) {
            return Err(bad(&format!(
                "its load-ramp share is {}, outside [0, 1]",
                state.ramp_lambda
            )));
        }
        let finite = state.u.iter().chain(&state.v).chain(&state.a).all(|x| x.is_finite())
            && state
                .s_elastic
                .iter()
                .chain(&state.h)
                .all(|m| m.iter().all(|x| x.is_finite()));
        if !finite {
            return Err(bad("it holds non-finite displacements, velocities or stresses; \
                 resume from an earlier checkpoint or start the run again"));
        }
        Ok(state)
    }
}

/// FNV-1a 64 hash of `bytes` (the state checksum): cheap, dependency-free, and any single
/// flipped byte changes it.
fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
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
