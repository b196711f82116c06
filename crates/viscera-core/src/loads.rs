//! Boundary conditions and loads, each following a time function.

use crate::error::{Error, Result};

/// A scalar multiplier in time for a load or prescribed displacement.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum TimeFunction {
    /// 1 at all times.
    #[default]
    Constant,
    /// 0 before t0, 1 from t0 on (a load applied at once and held).
    Step {
        /// Switch-on time \[s\].
        t0: f64,
    },
    /// 0 before t0, rising linearly to 1 at t1, then 1.
    Ramp {
        /// Start \[s\].
        t0: f64,
        /// End \[s\] (> t0).
        t1: f64,
    },
    /// Piecewise-linear table of (t \[s\], value), times increasing; constant beyond the ends.
    Table(Vec<(f64, f64)>),
}

impl TimeFunction {
    /// Checks the parameters (ramp with t1 > t0, table sorted and finite).
    pub fn validate(&self) -> Result<()> {
        match self {
            TimeFunction::Constant => Ok(()),
            TimeFunction::Step { t0 } if t0.is_finite() => Ok(()),
            TimeFunction::Ramp { t0, t1 } if t0.is_finite() && t1.is_finite() && t1 > t0 => Ok(()),
            TimeFunction::Table(v)
                if !v.is_empty()
                    && v.iter().all(|p| p.0.is_finite() && p.1.is_finite())
                    && v.windows(2).all(|w| w[1].0 > w[0].0) =>
            {
                Ok(())
            }
            other => Err(Error::BoundaryCondition(format!(
                "time function {other:?} is invalid: a ramp needs t1 > t0, a table needs strictly increasing finite times"
            ))),
        }
    }

    /// Value at time t \[s\], refusing a non-finite t (`Error::Parameter`): the checked entry
    /// point for users; the solvers call [`TimeFunction::eval`] with times they have validated.
    pub fn value(&self, t: f64) -> Result<f64> {
        if !t.is_finite() {
            return Err(Error::Parameter(format!(
                "time function evaluated at t = {t} s: the time must be a finite number of seconds"
            )));
        }
        Ok(self.eval(t))
    }

    /// Value at time t (finite; see [`TimeFunction::value`]).
    pub fn eval(&self, t: f64) -> f64 {
        match self {
            TimeFunction::Constant => 1.0,
            TimeFunction::Step { t0 } => {
                if t >= *t0 {
                    1.0
                } else {
                    0.0
                }
            }
            TimeFunction::Ramp { t0, t1 } => ((t - t0) / (t1 - t0)).clamp(0.0, 1.0),
            TimeFunction::Table(v) => {
                if t <= v[0].0 {
                    return v[0].1;
                }
                for w in v.windows(2) {
                    if t <= w[1].0 {
                        let s = (t - w[0].0) / (w[1].0 - w[0].0);
                        return w[0].1 + s * (w[1].1 - w[0].1);
                    }
                }
                v[v.len() - 1].1
            }
        }
    }
}

/// Displacement constraint on chosen directions of a set of nodes: u_i = value_i * f(t).
#[derive(Debug, Clone, PartialEq)]
pub struct Dirichlet {
    /// Node indices.
    pub nodes: Vec<usize>,
    /// Which of x, y, z are constrained.
    pub dofs: [bool; 3],
    /// Prescribed displacement \[m\] (zero for a fixed support).
    pub value: [f64; 3],
    /// Time function multiplying `value`.
    pub time: TimeFunction,
}

impl Dirichlet {
    /// All directions of `nodes` held at zero displacement.
    pub fn fixed(nodes: Vec<usize>) -> Self {
        Self {
            nodes,
            dofs: [true; 3],
            value: [0.0; 3],
            time: TimeFunction::Constant,
        }
    }
}

/// An external load.
#[derive(Debug, Clone, PartialEq)]
pub enum Load {
    /// Point forces \[N\] on nodes.
    NodalForce {
        /// Node indices.
        nodes: Vec<usize>,
        /// Force on each of them \[N\].
        force: [f64; 3],
        /// Time function.
        time: TimeFunction,
    },
    /// Dead traction \[Pa\] on boundary triangles (per unit reference area, fixed direction).
    Traction {
        /// Triangles (node index triples) on the boundary.
        faces: Vec<[usize; 3]>,
        /// Traction vector \[Pa\].
        traction: [f64; 3],
        /// Time function.
        time: TimeFunction,
    },
    /// Dead pressure \[Pa\] on boundary triangles: t = -p N on the reference (outward) normal N.
    /// Positive p pushes into the body. Faces must be oriented outward (as
    /// `TetMesh::boundary_faces` returns them).
    Pressure {
        /// Outward-oriented triangles.
        faces: Vec<[usize; 3]>,
        /// Pressure \[Pa\].
        pressure: f64,
        /// Time function.
        time: TimeFunction,
    },
    /// Body force per unit reference volume [N/m^3] (gravity: density * g).
    BodyForce {
        /// Force density [N/m^3].
        density: [f64; 3],
        /// Time function.
        time: TimeFunction,
    },
}

/// Refuses a node list that names a node twice: a nodal force listing node 9 twice would
/// apply its force twice there, which is never what "this force on these nodes" means.
pub(crate) fn check_distinct_nodes(nodes: &[usize], what: &str) -> Result<()> {
    let mut sorted = nodes.to_vec();
    sorted.sort_unstable();
    if let Some(w) = sorted.windows(2).find(|w| w[0] == w[1]) {
        return Err(Error::BoundaryCondition(format!(
            "{what} names node {} more than once; list each node once (to load a node harder, raise the force)",
            w[0]
        )));
    }
    Ok(())
}

impl Load {
    /// Point forces `force` \[N\] on each of `nodes`, checked: at least one node, each named once
    /// (node indices and a finite force are checked when the model is built, which names the load).
    pub fn nodal_force(nodes: Vec<usize>, force: [f64; 3], time: TimeFunction) -> Result<Self> {
        if nodes.is_empty() {
            return Err(Error::BoundaryCondition("a nodal force needs at least one node".into()));
        }
        check_distinct_nodes(&nodes, "the nodal force")?;
        time.validate()?;
        Ok(Load::NodalForce { nodes, force, time })
    }

    /// The load's time function.
    pub fn time(&self) -> &TimeFunction {
        match self {
            Load::NodalForce { time, .. }
            | Load::Traction { time, .. }
            | Load::Pressure { time, .. }
            | Load::BodyForce { time, .. } => time,
        }
    }
}
