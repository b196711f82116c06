//! Per-step interactions: inputs to one quasi-static step that are not part of the [`Model`]
//! (a probe in contact with the surface, extra nodal forces), so that a real-time loop can change
//! them every step without rebuilding the model. The model stays immutable and the state holds
//! only what the step computed; an [`Interaction`] is handed to
//! [`Solver::step_quasi_static`](crate::Solver::step_quasi_static) and read, never kept.
//!
//! | symbol | size    | field / meaning                                                     |
//! |--------|---------|---------------------------------------------------------------------|
//! | p      | 3       | [`Probe::position`]: sphere centre \[m\]                              |
//! | R      | 1       | [`Probe::radius`] \[m\]                                               |
//! | k      | 1       | [`Probe::stiffness`]: penalty stiffness [N/m]                       |
//! | T      | c       | [`ProbeContact::elements`]: surface triangles in contact, frozen    |
//! | f_x    | 3N      | [`Interaction::force`]: extra external nodal force \[N\]              |
//!
//! The contact is the triangle penalty law of [`crate::contact`] (the same as the reduced
//! runtime's), frozen at the positions the step starts from, with x_i = X_i + u_i:
//!
//! ```text
//! g_T(u) = offset_T + n_T . sum_i b_{T,i} x_i               gap, affine in u
//! f_i(u) = -k sum_T w_T b_{T,i} max(0, g_T) n_T             contact force on node i
//! R(u)   = f_int(u) - f_ext - f_x - sum_i f_i(u)            residual of the step
//! dR/du  = K_t(u) + k sum_{T: g_T > 0} w_T b_{T,i} b_{T,j} n_T n_T^T   (block i, j)
//! ```
//!
//! a symmetric positive semi-definite contact tangent, exact for the frozen law. The reaction on
//! the probe is F = -sum_i f_i.

use crate::contact::{ContactElement, ContactGeometry, Probe, Proxy, SurfaceContact, SurfaceTopology};
use crate::error::{Error, Result};
use crate::model::Model;
use crate::state::State;

/// Penalty contact of a probe with surface triangles, frozen for a step (elements carry mesh
/// node indices).
#[derive(Debug, Clone, PartialEq)]
pub struct ProbeContact {
    probe: Probe,
    contact: SurfaceContact,
}

/// `triangles` (local, of the surface `nodes`: [`local_boundary_triangles`]) without the faces
/// whose three nodes are all fixed ([`crate::contact::touchable_triangles`]): the contact surface
/// of the full model's real-time runtime and of the error check of reduced states, so both see the
/// reduced runtime's surface.
///
/// Errors ([`Error::Parameter`]): every triangle fixed (the probe could never deform the model).
pub(crate) fn local_touchable_triangles(
    model: &Model,
    nodes: &[usize],
    triangles: &[[usize; 3]],
) -> Result<Vec<[usize; 3]>> {
    let constrained = model.constrained();
    let touchable = crate::contact::touchable_triangles(triangles, |i| {
        let a = nodes[i];
        constrained[3 * a..3 * a + 3].iter().all(|&c| c)
    });
    if touchable.is_empty() {
        return Err(Error::Parameter(
            "every surface triangle has all its nodes fixed: the probe could never deform the model".into(),
        ));
    }
    Ok(touchable)
}

/// The boundary triangles of the mesh whose three nodes are all in `nodes`, in local indices
/// (local node i is mesh node `nodes[i]`): the touchable surface of a probe, for both the full
/// model's interaction and its real-time runtime.
///
/// Errors ([`Error::Parameter`]): a node out of range or listed twice, or no such triangle.
pub(crate) fn local_boundary_triangles(model: &Model, nodes: &[usize]) -> Result<Vec<[usize; 3]>> {
    let n = model.mesh.n_nodes();
    let mut local = vec![usize::MAX; n];
    for (i, &a) in nodes.iter().enumerate() {
        if a >= n {
            return Err(Error::Parameter(format!(
                "surface node {a} (entry {i}) is out of range (the model has {n} nodes)"
            )));
        }
        if local[a] != usize::MAX {
            return Err(Error::Parameter(format!(
                "surface node {a} is listed twice (entries {} and {i})",
                local[a]
            )));
        }
        local[a] = i;
    }
    let triangles: Vec<[usize; 3]> = model
        .mesh
        .boundary_faces()
        .into_iter()
        .filter(|f| f.iter().all(|&a| local[a] != usize::MAX))
        .map(|f| [local[f[0]], local[f[1]], local[f[2]]])
        .collect();
    if triangles.is_empty() {
        return Err(Error::Parameter(
            "no boundary triangle has all three nodes in the surface nodes: the probe touches surface \
             triangles, so list the boundary nodes"
                .into(),
        ));
    }
    Ok(triangles)
}

impl ProbeContact {
    /// A contact with nothing in it (a probe touching nothing).
    pub fn empty(probe: Probe) -> Result<Self> {
        probe.validate()?;
        Ok(Self {
            probe,
            contact: SurfaceContact::default(),
        })
    }

    /// The contact at the positions of `state` with the boundary triangles of the mesh whose
    /// three nodes are all in `nodes`, without those whose three nodes are all fixed
    /// (the touchable surface, the one the real-time runtimes and
    /// the error check see, so a probe is never pushed by the organ's support).
    ///
    /// Errors: an invalid probe, a state of another model, a node out of range or listed twice,
    /// no boundary triangle within `nodes`, or only fixed ones.
    pub fn frozen(model: &Model, state: &State, probe: Probe, nodes: &[usize]) -> Result<Self> {
        probe.validate()?;
        state.check(model)?;
        let triangles = local_boundary_triangles(model, nodes)?;
        let triangles = local_touchable_triangles(model, nodes, &triangles)?;
        let topo = SurfaceTopology::new(nodes.len(), &triangles);
        let x: Vec<f64> = nodes
            .iter()
            .flat_map(|&a| {
                let p = model.mesh.points()[a];
                [
                    p[0] + state.u[3 * a],
                    p[1] + state.u[3 * a + 1],
                    p[2] + state.u[3 * a + 2],
                ]
            })
            .collect();
        let mut c = Self::empty(probe)?;
        c.freeze(&x, &topo, nodes);
        Ok(c)
    }

    /// Freezes the contact of the probe at surface positions `x` (3s) of surface `topo`, whose
    /// local node i is mesh node `nodes[i]`.
    pub(crate) fn freeze(&mut self, x: &[f64], topo: &SurfaceTopology, nodes: &[usize]) -> ContactGeometry {
        self.contact
            .freeze(&self.probe.tool(), self.probe.stiffness, x, topo, Some(nodes))
    }

    /// [`Self::freeze`] with the contact proxy tracked across steps ([`Proxy`]), updated.
    pub(crate) fn freeze_tracked(
        &mut self,
        x: &[f64],
        topo: &SurfaceTopology,
        nodes: &[usize],
        proxy: &mut Proxy,
    ) -> ContactGeometry {
        self.contact.freeze_tracked(
            &self.probe.tool(),
            self.probe.stiffness,
            x,
            topo,
            Some(nodes),
            Some(proxy),
        )
    }

    /// Replaces the probe (the contact must be frozen again).
    pub(crate) fn set_probe(&mut self, probe: Probe) {
        self.probe = probe;
        self.contact.clear();
    }

    /// The probe.
    pub fn probe(&self) -> &Probe {
        &self.probe
    }
    /// The frozen contact elements (triangles in contact, mesh node indices).
    pub fn elements(&self) -> &[ContactElement] {
        self.contact.elements()
    }
    /// What the freeze found (signed distance of the centre, penetration).
    pub fn geometry(&self) -> ContactGeometry {
        self.contact.geometry()
    }

    fn position(model: &Model, u: &[f64], a: usize) -> [f64; 3] {
        let x0 = model.mesh.points()[a];
        [x0[0] + u[3 * a], x0[1] + u[3 * a + 1], x0[2] + u[3 * a + 2]]
    }

    /// (Reaction on the probe F = -sum_i f_i \[N\], triangles with g > 0) at displacements `u`.
    pub fn reaction(&self, model: &Model, u: &[f64]) -> ([f64; 3], usize) {
        self.contact.reaction(|a| Self::position(model, u, a))
    }

    /// out += scale * f_c(u) (3N).
    pub(crate) fn add_force(&self, model: &Model, u: &[f64], scale: f64, out: &mut [f64]) {
        self.contact.for_each_nodal_force(
            |a| Self::position(model, u, a),
            |a, f| {
                for k in 0..3 {
                    out[3 * a + k] += scale * f[k];
                }
            },
        );
    }

    /// K += the contact tangent k w b_i b_j n n^T on the blocks of the active triangles.
    pub(crate) fn add_tangent(&self, model: &Model, u: &[f64], k: &mut [f64]) {
        let pat = &model.pattern;
        self.contact.for_each_tangent_block(
            |a| Self::position(model, u, a),
            |a, b, c, n| {
                // Block (row node a, column node b): two nodes of one boundary face share a tet.
                let base = pat.block_base(a, b);
                for col in 0..3 {
                    for row in 0..3 {
                        k[pat.entry(base, b, row, col)] += c * n[row] * n[col];
                    }
                }
            },
        );
    }
}

/// Everything a step adds to the model's own loads; the default adds nothing.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Interaction {
    /// Probe contact, or None.
    pub contact: Option<ProbeContact>,
    /// Extra external nodal force f_x (3N, dof 3a + i) \[N\] held over the step, or empty for none.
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
            if let Some(&a) = c.elements().iter().flat_map(|e| e.nodes.iter()).find(|&&a| a >= n) {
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
        // A probe 1.5 mm into the top, off the nodes so the patch spans several triangles.
        let probe = Probe {
            position: [0.0071, 0.0118, 0.02 + 0.012 - 1.5e-3],
            radius: 0.012,
            stiffness: 800.0,
            tail: None,
        };
        let c = ProbeContact::frozen(&model, &state, probe, &top).unwrap();
        assert!(c.elements().len() >= 3, "{:?}", c.elements());
        // A smooth displacement that keeps every element strictly inside or outside (no kink).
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
        let mut nodes: Vec<usize> = c.elements().iter().flat_map(|e| e.nodes).collect();
        nodes.sort_unstable();
        nodes.dedup();
        for &a in &nodes {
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
        // The nodal contact forces sum to minus the reaction on the probe.
        let (with, _) = residual(&model, &c, &u, false);
        let mut ev = Evaluation::default();
        evaluate(&model, &u, None, false, 0.0, &mut ev).unwrap();
        let (reaction, contacts) = c.reaction(&model, &u);
        assert!(contacts > 0 && reaction[2] > 0.0, "{reaction:?}");
        for k in 0..3 {
            let sum: f64 = (0..model.mesh.n_nodes())
                .map(|a| ev.f_int[3 * a + k] - with[3 * a + k])
                .sum();
            assert!(
                (sum + reaction[k]).abs() < 1e-12 * reaction[2].abs().max(1.0),
                "axis {k}: {sum} vs {reaction:?}"
            );
        }
    }

    #[test]
    fn bad_interactions_are_errors() {
        let model = small_box();
        let p = Probe {
            position: [0.0; 3],
            radius: 0.01,
            stiffness: 1.0,
            tail: None,
        };
        let state = State::new(&model);
        assert!(ProbeContact::frozen(&model, &state, p, &[10_000]).is_err());
        assert!(ProbeContact::frozen(&model, &state, p, &[0])
            .unwrap_err()
            .to_string()
            .contains("triangle"));
        let big = Probe { radius: 1.0, ..p };
        assert!(ProbeContact::empty(big).unwrap_err().to_string().contains("radius"));
        let short = Interaction {
            contact: None,
            force: vec![0.0; 5],
        };
        assert!(short.validate(&model).unwrap_err().to_string().contains("3N"));
    }
}
