//! Online error indicator of a reduced model: how far the current probe state lies from the
//! training design the model was built on.
//!
//! A reduced basis (and its ECSW sampling) is accurate where it was trained: near the trained
//! probe positions, up to the trained depth and force. With d the distance from the probe's contact
//! point (the surface node nearest to the probe centre, in the reference configuration) to the
//! nearest trained position, h the design's coverage radius, delta the geometric indentation and
//! F the probe force,
//!
//! ```text
//! e = e_0 (1 + (d/h)^2) + max(0, delta/delta_max - 1) + max(0, F/F_max - 1)
//! ```
//!
//! where e_0 is the relative error measured offline on held-out cases inside the design. The first
//! term grows like an interpolation error with the distance; the others grow linearly with the
//! extrapolation in depth and force (the liver law stiffens strongly, so an untrained depth is
//! untrained physics). The step flags e > threshold (default 0.05, the accuracy target).

use crate::error::{Error, Result};

/// Default threshold on the estimate above which a step is flagged.
pub const DEFAULT_ERROR_THRESHOLD: f64 = 0.05;

/// The training design of a reduced model, for the online error indicator (see the module
/// documentation).
#[derive(Debug, Clone, PartialEq)]
pub struct Coverage {
    points: Vec<[f64; 3]>,
    radius: f64,
    max_depth: f64,
    max_force: f64,
    base_error: f64,
    threshold: f64,
}

impl Coverage {
    /// A design of trained contact `points` (reference positions \[m\]) with coverage `radius` h \[m\]
    /// (> 0; e.g. the largest distance from a surface node to its nearest trained point), deepest
    /// trained indentation `max_depth` \[m\] (> 0), largest trained probe force `max_force` \[N\]
    /// (> 0), the offline relative error `base_error` e_0 (>= 0) and the flag `threshold` (> 0).
    ///
    /// Errors ([`Error::ReducedModel`]): no points, non-finite values, or values out of range.
    pub fn new(
        points: Vec<[f64; 3]>,
        radius: f64,
        max_depth: f64,
        max_force: f64,
        base_error: f64,
        threshold: f64,
    ) -> Result<Self> {
        if points.is_empty() {
            return Err(Error::ReducedModel(
                "the coverage has no trained points: pass the (p, 3) trained contact positions in metres".into(),
            ));
        }
        if let Some(i) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
            return Err(Error::ReducedModel(format!(
                "trained point {i} is not finite: {:?}",
                points[i]
            )));
        }
        for (name, v, unit) in [
            ("coverage radius", radius, "m"),
            ("maximum trained depth", max_depth, "m"),
            ("maximum trained force", max_force, "N"),
            ("error threshold", threshold, "(relative)"),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::ReducedModel(format!(
                    "{name} = {v} must be positive and finite {unit}"
                )));
            }
        }
        if !(base_error.is_finite() && base_error >= 0.0) {
            return Err(Error::ReducedModel(format!(
                "base error = {base_error} must be a finite relative error >= 0"
            )));
        }
        Ok(Self {
            points,
            radius,
            max_depth,
            max_force,
            base_error,
            threshold,
        })
    }

    /// Trained contact positions (p) \[m\].
    pub fn points(&self) -> &[[f64; 3]] {
        &self.points
    }
    /// Coverage radius h \[m\].
    pub fn radius(&self) -> f64 {
        self.radius
    }
    /// Deepest trained indentation \[m\].
    pub fn max_depth(&self) -> f64 {
        self.max_depth
    }
    /// Largest trained probe force \[N\].
    pub fn max_force(&self) -> f64 {
        self.max_force
    }
    /// Offline relative error e_0 inside the design.
    pub fn base_error(&self) -> f64 {
        self.base_error
    }
    /// Flag threshold on the estimate.
    pub fn threshold(&self) -> f64 {
        self.threshold
    }

    /// Distance \[m\] from `x` to the nearest trained point (O(p); p is a few hundred at most).
    pub fn distance(&self, x: &[f64; 3]) -> f64 {
        let mut best = f64::INFINITY;
        for p in &self.points {
            let d = (p[0] - x[0]).powi(2) + (p[1] - x[1]).powi(2) + (p[2] - x[2]).powi(2);
            best = best.min(d);
        }
        best.sqrt()
    }

    /// The estimate e for a contact at `contact` \[m\] with indentation `depth` \[m\] and probe force
    /// `force` \[N\] (module documentation).
    pub fn estimate(&self, contact: &[f64; 3], depth: f64, force: f64) -> f64 {
        let d = self.distance(contact) / self.radius;
        self.base_error * (1.0 + d * d)
            + (depth / self.max_depth - 1.0).max(0.0)
            + (force / self.max_force - 1.0).max(0.0)
    }
}
