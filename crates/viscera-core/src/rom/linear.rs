//! The founding paper's reduced operator: linear reduced statics K_r = B^T K B with creep by
//! exact internal variables on fitted per-surface-node creep terms (the equations are in the
//! documentation of [`super::runtime`]).
//!
//! ```text
//! f_r(xi) = K_r (xi - h) / c,   K_r(xi) = K_r / c,
//! c = 1 + sum_k (1 - e_k) a_k,  h = sum_k e_k q_k^n,  e_k = exp(-dt/th_k)
//! commit: xi_e = (xi - h)/c,  q_k^{n+1} = e_k q_k^n + (1 - e_k) a_k xi_e
//! ```
//!
//! The creep terms (a_k, th_k) in use are the load-weighted blend of the loaded surface nodes'
//! fitted terms ([`super::operator::SurfaceLoads`]): a replay of recorded creep curves, not a
//! viscoelastic law.

use super::operator::SurfaceLoads;

/// The linear operator (immutable): K_r and the per-surface-node creep terms.
#[derive(Debug, Clone)]
pub struct LinearOperator {
    r: usize,
    n_creep: usize,
    n_surface: usize,
    /// K_r (r x r row-major) [N/m].
    k_r: Vec<f64>,
    /// (a_k, th_k) per surface node (s x K x 2).
    creep: Vec<f64>,
}

/// The state of a [`LinearOperator`]. Sizes: r modes, K creep terms.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearState {
    /// Elastic reduced coordinates xi_e (r); written by the commit.
    pub(crate) xi_e: Vec<f64>,
    /// Creep internal variables q_k (K x r, term-major); written by the commit.
    pub(crate) q: Vec<f64>,
    /// Creep amplitudes a_k in use (K): set by `begin_step` whenever the surface is loaded, kept
    /// while it is not (so an unloaded organ recovers with the constants it crept with).
    pub(crate) creep_a: Vec<f64>,
    /// Creep time constants th_k in use (K) [s]; as `creep_a`.
    pub(crate) creep_theta: Vec<f64>,
    /// e_k of the step (K).
    decay: Vec<f64>,
    /// h = sum_k e_k q_k^n (r).
    h: Vec<f64>,
    /// c = 1 + sum_k (1 - e_k) a_k.
    c: f64,
}

impl LinearOperator {
    /// From validated arrays (see [`super::ReducedModelData`]).
    pub(crate) fn new(r: usize, k_r: Vec<f64>, creep: Vec<f64>, n_creep: usize, n_surface: usize) -> Self {
        Self {
            r,
            n_creep,
            n_surface,
            k_r,
            creep,
        }
    }

    /// Number of modes r.
    pub fn n_modes(&self) -> usize {
        self.r
    }
    /// Number of creep terms K.
    pub fn n_creep_terms(&self) -> usize {
        self.n_creep
    }
    /// K_r (r x r row-major) [N/m].
    pub fn stiffness(&self) -> &[f64] {
        &self.k_r
    }

    /// A state at rest; its creep terms start as the surface average.
    pub fn new_state(&self) -> LinearState {
        let (s, r, kk) = (self.n_surface, self.r, self.n_creep);
        let mut creep_a = vec![0.0; kk];
        let mut creep_theta = vec![0.0; kk];
        for i in 0..s {
            for k in 0..kk {
                creep_a[k] += self.creep[2 * (i * kk + k)] / s as f64;
                creep_theta[k] += self.creep[2 * (i * kk + k) + 1] / s as f64;
            }
        }
        LinearState {
            xi_e: vec![0.0; r],
            q: vec![0.0; kk * r],
            creep_a,
            creep_theta,
            decay: vec![0.0; kk],
            h: vec![0.0; r],
            c: 1.0,
        }
    }

    /// Loads => (a_k, th_k) in use: the load-weighted blend over the loaded nodes; the `nearest`
    /// node's if the loads carry no weight; unchanged if nothing loads the surface.
    pub(crate) fn update_creep_terms(&self, state: &mut LinearState, loads: &SurfaceLoads<'_>) {
        let kk = self.n_creep;
        if kk == 0 {
            return;
        }
        let mut total = 0.0;
        for &(i, weight) in loads.loaded {
            if total == 0.0 {
                state.creep_a.fill(0.0);
                state.creep_theta.fill(0.0);
            }
            total += weight;
            for k in 0..kk {
                state.creep_a[k] += weight * self.creep[2 * (i * kk + k)];
                state.creep_theta[k] += weight * self.creep[2 * (i * kk + k) + 1];
            }
        }
        if total > 0.0 {
            for k in 0..kk {
                state.creep_a[k] /= total;
                state.creep_theta[k] /= total;
            }
        } else if let Some(i) = loads.nearest {
            for k in 0..kk {
                state.creep_a[k] = self.creep[2 * (i * kk + k)];
                state.creep_theta[k] = self.creep[2 * (i * kk + k) + 1];
            }
        }
    }

    /// dt, (a_k, th_k), q^n => e_k, h = sum_k e_k q_k^n, c = 1 + sum_k (1 - e_k) a_k.
    pub(crate) fn creep_factor(&self, state: &mut LinearState, dt: f64) {
        let r = self.r;
        state.h.fill(0.0);
        let mut c = 1.0;
        for k in 0..self.n_creep {
            let e = (-dt / state.creep_theta[k]).exp();
            state.decay[k] = e;
            c += (1.0 - e) * state.creep_a[k];
            for (h, q) in state.h.iter_mut().zip(&state.q[k * r..(k + 1) * r]) {
                *h += e * q;
            }
        }
        state.c = c;
    }

    /// xi => f_r = K_r (xi - h)/c, K = K_r / c.
    pub(crate) fn force_and_tangent(&self, state: &LinearState, xi: &[f64], f: &mut [f64], k: &mut [f64]) {
        let r = self.r;
        let c = state.c;
        for a in 0..r {
            let mut s = 0.0;
            for b in 0..r {
                s += self.k_r[a * r + b] * (xi[b] - state.h[b]);
                k[a * r + b] = self.k_r[a * r + b] / c;
            }
            f[a] = s / c;
        }
    }

    /// xi^{n+1}, h, c => xi_e^{n+1} = (xi - h)/c, q_k^{n+1} = e_k q_k^n + (1 - e_k) a_k xi_e.
    pub(crate) fn commit(&self, state: &mut LinearState, xi: &[f64]) {
        let r = self.r;
        for a in 0..r {
            state.xi_e[a] = (xi[a] - state.h[a]) / state.c;
        }
        for k in 0..self.n_creep {
            let e = state.decay[k];
            let gain = (1.0 - e) * state.creep_a[k];
            for a in 0..r {
                state.q[k * r + a] = e * state.q[k * r + a] + gain * state.xi_e[a];
            }
        }
    }
}
