//! Per-step interactions: inputs to one quasi-static step that are not part of the [`Model`]
//! (a probe in contact with the surface, extra nodal forces), so that a real-time loop can change
//! them every step without rebuilding the model. The model stays immutable and the state holds
//! only what the step computed; an [`Interaction`] is handed to
//! [`Solver::step_quasi_static`](crate::Solver::step_quasi_static) and read, never kept.
//!
//! | symbol | size    | field / meaning                                                     |
//! |--------|---------|---------------------------------------------------------------------|
//! | p      | 3       | [`Probe::position`]: sphere centre [m]                              |
//! | R      | 1       | [`Probe::radius`] [m]                                               |
//! | k      | 1       | [`Probe::stiffness`]: penalty stiffness [N/m]                       |
//! | a      | c       | [`ProbeContact::nodes`]: candidate nodes                            |
//! | n_a    | c x 3   | [`ProbeContact::normals`]: contact normals frozen for the step      |
//! | f_x    | 3N      | [`Interaction::force`]: extra external nodal force [N]              |
//!
//! With x_a = X_a + u_a, the penalty force on candidate a is (as in the reduced runtime,
//! [`crate::rom`])
//!
//! ```text
//! g_a(u) = R - n_a . (x_a - p)           penetration along the frozen normal
//! f_a(u) = k max(0, g_a) n_a              contact force on node a
//! R(u)   = f_int(u) - f_ext - f_x - sum_a f_a(u)            residual of the step
//! dR/du  = K_t(u) + sum_{a: g_a > 0} k n_a n_a^T            (on the 3 x 3 block of node a)
//! ```
//!
//! The normal n_a = (x_a - p)/|x_a - p| is taken at the start of the step, so the contact term is
//! piecewise linear in u with a symmetric positive semi-definite tangent (the geometric term of a
//! radial normal would make a node under a stiff probe laterally unstable; across steps n_a
//! follows the node and a held probe converges to the radial penalty solution). The reaction on
//! the probe is -sum_a f_a.

use crate::error::{Error, Result};
use crate::model::Model;
use crate::rom::{Probe, CONTACT_MARGIN};
use crate::state::State;

/// Penalty contact of a spherical probe with a set of nodes, normals frozen at the step start.
#[derive(Debug, Clone, PartialEq)]
pub struct ProbeContact {
    probe: Probe,
    nodes: Vec<usize>,
    normals: Vec<[f64; 3]>,
}

impl ProbeContact {
    /// A contact with explicit candidate `nodes` and their unit contact `normals` (one each).
    ///
    /// Errors ([`Error::Parameter`]): an invalid probe, lengths that differ, a repeated node, or a
    /// normal that is not a finite unit vector. Node indices are checked against the model when
    /// the step runs.
    pub fn new(probe: Probe, nodes: Vec<usize>, normals: Vec<[f64; 3]>) -> Result<Self> {
        probe.validate()?;
        if nodes.len() != normals.len() {
            return Err(Error::Parameter(format!(
                "probe contact has {} nodes but {} normals; give one unit normal per node",
                nodes.len(),
                normals.len()
            )));
        }
        let mut sorted = nodes.clone();
        sorted.sort_unstable();
        if let Some(w) = sorted.windows(2).find(|w| w[0] == w[1]) {
            return Err(Error::Parameter(format!("probe contact lists node {} twice", w[0])));
        }
        for (a, n) in nodes.iter().zip(&normals) {
            let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            if !(len.is_finite() && (len - 1.0).abs() < 1e-9) {
                return Err(Error::Parameter(format!(
                    "contact normal {n:?} of node {a} must be a finite unit vector (length {len})"
                )));
            }
        }
        Ok(Self { probe, nodes, normals })
    }

    /// The contact at the positions of `state`: the nodes of `nodes` within
    /// (1 + [`CONTACT_MARGIN`]) R of the probe centre become candidates, each with the normal
    /// (x_a - p)/|x_a - p| (or `fallback[i]` for `nodes[i]`, +z without one, if it sits at the
    /// centre).
    ///
    /// Errors: an invalid probe, a state of another model, a node out of range, or `fallback` of
    /// the wrong length.
    pub fn frozen(
        model: &Model,
        state: &State,
        probe: Probe,
        nodes: &[usize],
        fallback: Option<&[[f64; 3]]>,
    ) -> Result<Self> {
        probe.validate()?;
        state.check(model)?;
        if let Some(f) = fallback {
            if f.len() != nodes.len() {
                return Err(Error::Parameter(format!(
                    "fallback normals have length {}, expected one per node ({})",
                    f.len(),
                    nodes.len()
                )));
            }
        }
        let n = model.mesh.n_nodes();
        let mut c = Self {
            probe,
            nodes: Vec::new(),
            normals: Vec::new(),
        };
        let reach = (1.0 + CONTACT_MARGIN) * probe.radius;
        for (i, &a) in nodes.iter().enumerate() {
            if a >= n {
                return Err(Error::Parameter(format!(
                    "contact node {a} is out of range (the model has {n} nodes)"
                )));
            }
            let d = c.offset(model, &state.u, a);
            let dist = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            if dist < reach {
                let fb = fallback.map_or([0.0, 0.0, 1.0], |f| f[i]);
                c.push(a, d, dist, fb);
            }
        }
        Ok(c)
    }

    /// Empties the candidate list (keeping its memory) for a new step with `probe`.
    pub(crate) fn clear(&mut self, probe: Probe) {
        self.probe = probe;
        self.nodes.clear();
        self.normals.clear();
    }

    /// Adds node `a` with the normal of offset `d` (length `dist`), or `fallback` at the centre.
    pub(crate) fn push(&mut self, a: usize, d: [f64; 3], dist: f64, fallback: [f64; 3]) {
        let n = if dist > 1e-12 * self.probe.radius {
            [d[0] / dist, d[1] / dist, d[2] / dist]
        } else {
            fallback
        };
        self.nodes.push(a);
        self.normals.push(n);
    }

    /// The probe.
    pub fn probe(&self) -> &Probe {
        &self.probe
    }
    /// Candidate nodes.
    pub fn nodes(&self) -> &[usize] {
        &self.nodes
    }
    /// Their frozen contact normals (unit).
    pub fn normals(&self) -> &[[f64; 3]] {
        &self.normals
    }

    /// x_a - p at displacements `u`.
    pub(crate) fn offset(&self, model: &Model, u: &[f64], a: usize) -> [f64; 3] {
        let x0 = model.mesh.points()[a];
        let p = self.probe.position;
        [
            x0[0] + u[3 * a] - p[0],
            x0[1] + u[3 * a + 1] - p[1],
            x0[2] + u[3 * a + 2] - p[2],
        ]
    }

    /// Penetration g_j = R - n_j . (x_a - p) of candidate j at `u`.
    fn penetration(&self, model: &Model, u: &[f64], j: usize) -> f64 {
        let d = self.offset(model, u, self.nodes[j]);
        let n = self.normals[j];
        self.probe.radius - (n[0] * d[0] + n[1] * d[1] + n[2] * d[2])
    }

    /// (reaction on the probe -sum_a f_a [N], number of nodes with g_a > 0) at displacements `u`.
    pub fn reaction(&self, model: &Model, u: &[f64]) -> ([f64; 3], usize) {
        let mut force = [0.0; 3];
        let mut contacts = 0;
        for j in 0..self.nodes.len() {
            let g = self.penetration(model, u, j);
            if g > 0.0 {
                contacts += 1;
                for k in 0..3 {
                    force[k] -= self.probe.stiffness * g * self.normals[j][k];
                }
            }
        }
        (force, contacts)
    }

    /// out += scale * f_c(u) (3N).
    pub(crate) fn add_force(&self, model: &Model, u: &[f64], scale: f64, out: &mut [f64]) {
        for j in 0..self.nodes.len() {
            let g = self.penetration(model, u, j);
            if g > 0.0 {
                let a = self.nodes[j];
                for k in 0..3 {
                    out[3 * a + k] += scale * self.probe.stiffness * g * self.normals[j][k];
                }
            }
        }
    }

    /// K += sum over active candidates of k n n^T on the node's diagonal block (pattern values).
    pub(crate) fn add_tangent(&self, model: &Model, u: &[f64], k: &mut [f64]) {
        let pat = &model.pattern;
        for j in 0..self.nodes.len() {
            if self.penetration(model, u, j) > 0.0 {
                let a = self.nodes[j];
                let base = pat.block_base(a, a);
                let n = self.normals[j];
                for c in 0..3 {
                    for r in 0..3 {
                        k[pat.entry(base, a, r, c)] += self.probe.stiffness * n[r] * n[c];
                    }
                }
            }
        }
    }
}

/// Everything a step adds to the model's own loads; the default adds nothing.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Interaction {
    /// Probe contact, or None.
    pub contact: Option<ProbeContact>,
    /// Extra external nodal force f_x (3N, dof 3a + i) [N] held over the step, or empty for none.
    pub force: Vec<f64>,
}

impl Interaction {
    /// Checks sizes and values against `model`.
    pub fn validate(&self, model: &Model) -> Result<()> {
        let nd = model.n_dofs();
        if !self.force.is_empty() {
            if self.force.len() != nd {
                return Err(Error::Parameter(format!(
                    "interaction force has length {}, expected 3N = {nd} (or empty for none)",
                    self.force.len()
                )));
            }
            if self.force.iter().any(|v| !v.is_finite()) {
                return Err(Error::Parameter(
                    "interaction force contains NaN or infinite values".into(),
                ));
            }
        }
        if let Some(c) = &self.contact {
            let n = model.mesh.n_nodes();
            if let Some(&a) = c.nodes.iter().find(|&&a| a >= n) {
                return Err(Error::Parameter(format!(
                    "contact node {a} is out of range (the model has {n} nodes)"
                )));
            }
        }
        Ok(())
    }

    /// True if the step is the model's own (nothing added).
    pub fn is_empty(&self) -> bool {
        self.contact.is_none() && self.force.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::assembly::global::{evaluate, Evaluation};
    use crate::material::CompressibleNeoHookean;
    use crate::mesh::TetMesh;

    /// A 2 cm box (2^3 cells) fixed at its base.
    fn small_box() -> Model {
        let mesh = TetMesh::box_grid([2, 2, 2], [0.02, 0.02, 0.02]).unwrap();
        let fixed: Vec<usize> = (0..mesh.n_nodes())
            .filter(|&a| mesh.points()[a][2].abs() < 1e-12)
            .collect();
        let material = Arc::new(CompressibleNeoHookean::from_young_poisson(5000.0, 0.3).unwrap());
        Model::builder(mesh, material).fix(fixed).build().unwrap()
    }

    /// R(u) = f_int(u) - f_c(u) and its tangent, as the Newton step forms them.
    fn residual(model: &Model, c: &ProbeContact, u: &[f64], tangent: bool) -> (Vec<f64>, Vec<f64>) {
        let mut ev = Evaluation::default();
        evaluate(model, u, None, tangent, 0.0, &mut ev).unwrap();
        c.add_force(model, u, -1.0, &mut ev.f_int);
        if tangent {
            c.add_tangent(model, u, &mut ev.k);
        }
        (ev.f_int, ev.k)
    }

    #[test]
    fn contact_residual_and_tangent_match_finite_differences() {
        let model = small_box();
        let nd = model.n_dofs();
        let state = State::new(&model);
        let top: Vec<usize> = (0..model.mesh.n_nodes())
            .filter(|&a| (model.mesh.points()[a][2] - 0.02).abs() < 1e-12)
            .collect();
        // A probe 1.5 mm into the top centre, slightly off axis so the normals differ per node.
        let probe = Probe {
            position: [0.0101, 0.0098, 0.02 + 0.012 - 1.5e-3],
            radius: 0.012,
            stiffness: 800.0,
        };
        let c = ProbeContact::frozen(&model, &state, probe, &top, None).unwrap();
        assert!(c.nodes().len() >= 5, "{:?}", c.nodes());
        // A smooth displacement that keeps every candidate strictly inside or outside (no kink).
        let mut u = vec![0.0; nd];
        for a in 0..model.mesh.n_nodes() {
            let x = model.mesh.points()[a];
            u[3 * a] = 1e-4 * x[2] / 0.02 * (x[0] / 0.02);
            u[3 * a + 2] = -4e-4 * (x[2] / 0.02).powi(2);
        }
        let (_, k) = residual(&model, &c, &u, true);
        let h = 1e-8;
        let pat = &model.pattern;
        let mut worst: f64 = 0.0;
        let kmax = k.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for &a in c.nodes() {
            for i in 0..3 {
                let col = 3 * a + i;
                let mut up = u.clone();
                let mut um = u.clone();
                up[col] += h;
                um[col] -= h;
                let (rp, _) = residual(&model, &c, &up, false);
                let (rm, _) = residual(&model, &c, &um, false);
                for kk in pat.col_ptr[col]..pat.col_ptr[col + 1] {
                    let row = pat.row_idx[kk];
                    let fd = (rp[row] - rm[row]) / (2.0 * h);
                    worst = worst.max((fd - k[kk]).abs());
                }
            }
        }
        assert!(
            worst < 1e-5 * kmax,
            "tangent vs finite differences: {worst:e} (|K| max {kmax:e})"
        );
        // The contact part alone is the penalty spring: removing it changes exactly the active blocks.
        let (with, _) = residual(&model, &c, &u, false);
        let mut ev = Evaluation::default();
        evaluate(&model, &u, None, false, 0.0, &mut ev).unwrap();
        let (reaction, contacts) = c.reaction(&model, &u);
        assert!(contacts > 0 && reaction[2] > 0.0, "{reaction:?}");
        let sum_z: f64 = (0..model.mesh.n_nodes())
            .map(|a| ev.f_int[3 * a + 2] - with[3 * a + 2])
            .sum();
        assert!(
            (sum_z + reaction[2]).abs() < 1e-12 * reaction[2].abs().max(1.0),
            "{sum_z} vs {reaction:?}"
        );
    }

    #[test]
    fn bad_interactions_are_errors() {
        let model = small_box();
        let p = Probe {
            position: [0.0; 3],
            radius: 0.01,
            stiffness: 1.0,
        };
        assert!(ProbeContact::new(p, vec![0, 1], vec![[0.0, 0.0, 1.0]]).is_err());
        assert!(ProbeContact::new(p, vec![0, 0], vec![[0.0, 0.0, 1.0]; 2]).is_err());
        assert!(ProbeContact::new(p, vec![0], vec![[0.0, 0.0, 2.0]]).is_err());
        let far = Interaction {
            contact: Some(ProbeContact::new(p, vec![10_000], vec![[0.0, 0.0, 1.0]]).unwrap()),
            force: vec![],
        };
        assert!(far.validate(&model).unwrap_err().to_string().contains("out of range"));
        let short = Interaction {
            contact: None,
            force: vec![0.0; 5],
        };
        assert!(short.validate(&model).unwrap_err().to_string().contains("3N"));
        let state = State::new(&model);
        assert!(ProbeContact::frozen(&model, &state, p, &[0], Some(&[])).is_err());
    }
}
