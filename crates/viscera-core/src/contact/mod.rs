//! Contact of a rigid tool (a sphere, or a capsule: a segment swept by a sphere) with the
//! surface triangles of an organ, by penalty, shared by the reduced runtime
//! ([`crate::rom::ReducedRuntime`]) and the full model ([`crate::interaction`]); and the limits
//! every probe and force obeys.
//!
//! | symbol | size  | meaning                                                                |
//! |--------|-------|------------------------------------------------------------------------|
//! | s(t)   | 3     | tool axis: the centre p (sphere) or the segment tip + t (tail - tip)    |
//! | R      | 1     | tool radius \[m\], in (0, [`MAX_PROBE_RADIUS`]]                          |
//! | k      | 1     | penalty stiffness [N/m]                                                |
//! | x_i    | 3     | surface node positions (deformed) \[m\]                                  |
//! | T      |       | a surface triangle (x_1, x_2, x_3), wound outward                      |
//! | c_T    | 3     | point of T closest to the axis, c_T = sum_i b_i x_i, b its barycentrics |
//! | s_T    | 3     | the axis point closest to T                                            |
//! | phi    | 1     | signed distance of the axis from the surface (< 0 inside)              |
//!
//! **Signed distance.** With (s*, c*) the closest pair of axis and surface over all triangles
//! and psi the angle-weighted pseudo-normal of the feature (face, edge or vertex) holding c*,
//!
//! ```text
//! phi = sign((s* - c*) . psi) |s* - c*|        (Baerentzen & Aanaes 2005: exact on a closed surface)
//! ```
//!
//! **Mirrored tool.** If the axis is inside (phi < 0; the tool jumped in, or the model could not
//! follow it) the contact is computed for the axis mirrored through its closest surface point,
//! with a radius grown by twice the depth:
//!
//! ```text
//! q = s + 2 (c* - s*),  R' = R - 2 phi          (phi >= 0: q = s, R' = R)
//! ```
//!
//! so the largest gap R' - |q - c*| = R - phi is the same formula on both sides of the surface
//! (continuous in depth through phi = 0), the contact normals below point from the surface to
//! q, out of the organ, and the force grows with depth however deep the tool is.
//!
//! **Proxy.** Inside, the global closest point c* jumps wherever the axis nears a medial axis of
//! the surface around it: the bowl the deformed surface forms over a tool it cannot follow has
//! its centre of curvature near the axis, so c* (and q, and the force's lateral part) hopped
//! between the bowl's sides. The runtimes therefore keep a proxy ([`Proxy`], a god-object point:
//! Zilles & Salisbury 1995; Ruspini et al. 1997) in their states: the triangle of the last
//! closest point. Outside (phi >= 0) the contact is exactly the one above and the proxy only
//! records c*'s triangle. Inside, c* is replaced by the local minimum of the distance reached by
//! descending over the surface from the proxy, which is c* itself as long as c* moves
//! continuously, in particular where the axis crosses the surface: the force is continuous
//! through phi = 0 by construction. (A tool set deep at once has no proxy yet and starts from
//! c*; the loop flags inside states, see the runtimes' `tool_inside`.)
//!
//! **Penalty law.** Every triangle T with the gap g_T = R' - |s_T - c_T| > 0 is a contact
//! element, with n_T = (s_T - c_T)/|s_T - c_T| (the pseudo-normal if the distance vanishes) and
//! the weight w_T = g_T^2 / sum_T' g_T'^2. The weights are a partition of unity over the
//! touching triangles that is continuous when the contact set changes (a triangle enters and
//! leaves with g = 0) and counts once an edge or vertex shared by several triangles (each of
//! them has the same closest point and gap there), so the force neither jumps between triangles
//! nor depends on how many share the closest feature. The reaction on the tool and the nodal
//! forces on the organ (the patch, distributed with the barycentric weights) are
//!
//! ```text
//! F   =  k sum_T w_T max(0, g_T) n_T
//! f_i = -k sum_{T ∋ i} w_T b_{T,i} max(0, g_T) n_T        (sum_i f_i = -F)
//! ```
//!
//! **Linearisation.** Within a step, n_T, b_T, s_T (hence g_T's offset) and w_T are frozen at
//! the positions the step starts from (and re-frozen at its end if the contact set changed, as
//! the runtimes do), so g_T(x) = R' - n_T . s_T + n_T . sum_i b_{T,i} x_i is affine in the
//! node positions and the law is piecewise linear with the exact (consistent) tangent
//!
//! ```text
//! d(-f_i)/dx_j = k sum_{T ∋ i, j; g_T > 0} w_T b_{T,i} b_{T,j} n_T n_T^T
//! ```
//!
//! a sum of rank-one positive semi-definite terms: Newton converges once the active set settles.
//!
//! **Weights of the current gaps.** With a stiff penalty the gaps are a small fraction of the
//! indentation, so weights frozen at one state are a poor guess of the weights at the next: on a
//! basis that can dent one triangle of the patch without its neighbour, the rounds below
//! alternated between two weightings and never settled. The reduced runtime therefore iterates
//! on the weights of the current gaps, w_T(x) = g_T(x)^2 / sum g^2 (normals, barycentrics and
//! offsets still frozen; its tangent adds the rank-one term of dw/dx, see
//! [`SurfaceContact::reaction_reweighted`] and the runtime's contact coupling). The full model
//! keeps the weights frozen within Newton (its sparse pattern has no blocks between nodes of
//! triangles that share no element) and relies on the rounds.
//!
//! **Consistency over a step.** Frozen at the start of a step, the elements describe the surface
//! before it deformed: pressed from rest, the tool touches one node of the flat surface and the
//! step's force is that node's, while the dimple it makes spreads the contact over the
//! neighbouring triangles (on a 1 cm mesh under a 12 mm sphere 2 mm deep the consistent force is
//! 1.46 x the first freeze's). So after each Newton round the runtimes freeze the contact again at
//! the end positions and compare the two reactions there, F_step(x) and F_end(x); if
//! |F_end - F_step| > [`CONTACT_RTOL`] max(|F_end|, |F_step|) the step is redone with the contact
//! frozen at its end, at most [`MAX_CONTACT_ROUNDS`] rounds ([`reaction_consistent`]). The step's
//! force is then the contact's at the positions the organ reached under it, within 1%.
//! (A geometric term from turning normals would make a node under a stiff tool laterally
//! unstable; frozen per step, the normals follow the surface over steps instead.) Because each
//! triangle's exact closest point is used, the tool cannot slip between nodes: it touches every
//! triangle it overlaps.
//!
//! **Limits.** [`MAX_PROBE_RADIUS`], [`MAX_TOOL_LENGTH`], [`MAX_FORCE`], [`MAX_PROBE_SPEED`] and
//! [`POSITION_MARGIN`] are the ranges the protocol documents (docs/haptics-protocol.md):
//! [`Probe::validate`] rejects radii outside (0, [`MAX_PROBE_RADIUS`]] and capsule axes longer
//! than [`MAX_TOOL_LENGTH`]; the runtimes reject tips and tails outside the model's box grown by
//! [`POSITION_MARGIN`] ([`Probe::check_within`]) and bound the reported force
//! by [`MAX_FORCE`] ([`bound_force`], direction kept, so the bound is continuous).

mod broad_phase;
mod geometry;
mod penalty;

pub use geometry::{
    closest_on_segment, closest_point_on_triangle, closest_segment_segment, closest_segment_triangle, Feature,
    SurfaceTopology, TrianglePoint, Vec3,
};
pub use penalty::{ContactElement, ContactGeometry, Proxy, SurfaceContact};

/// Relative difference of the step's reaction and the reaction of the contact frozen at the
/// step's end above which the step is redone with the latter (see the module documentation).
pub const CONTACT_RTOL: f64 = 0.01;
/// Most Newton rounds of one step, each with the contact frozen again ([`next_freeze`]), in the
/// real-time runtimes (the full model's [`crate::rom::FullRuntimeParams::contact_rounds`] can
/// raise it for offline solves).
pub const MAX_CONTACT_ROUNDS: usize = 5;
/// Most contact rounds a runtime may be configured to (an offline reference solve uses it).
pub const MAX_CONFIGURABLE_ROUNDS: usize = 100;

/// Largest ratio of a round's contact mismatch to the previous round's for which the next freeze
/// is the plain end positions ([`next_freeze`]): 1/2.
pub const ROUND_CONTRACTION: f64 = 0.5;

/// The positions `y` (3s) \[m\] the contact is frozen at for the next round, after a round whose
/// end positions `x` had the contact mismatch `mismatch` ([`reaction_mismatch`]) with the contact
/// frozen at `y`, the round before it `previous` (infinite after the first round): `x` while the
/// mismatch contracts (`mismatch <= ROUND_CONTRACTION previous`), else the midpoint (y + x) / 2.
/// Returns true if it damped.
///
/// The rounds are a fixed-point iteration y -> x(y), x(y) the equilibrium under the contact
/// frozen at y. Where the frozen law is a poor model of the surface over the motion it causes,
/// that map overshoots: a press set 4-8 mm deep at once on the test block (outside the nodes its
/// basis was trained on, where pressing also slides the top sideways) reached, under the contact
/// frozen at rest, a state whose surface had left the tool (no triangle touching), and the
/// contact frozen there sent the next round back to rest: a two-cycle between rest and that
/// state, every other step 0 N with the tool in the organ (tests/it/contact_block.rs). Halving
/// the move of the freeze where the mismatch stops contracting damps the cycle (it converges where
/// the map's slope is near -1, as in a two-cycle), and a convergent iteration keeps its plain
/// (faster) rounds.
pub fn next_freeze(y: &mut [f64], x: &[f64], mismatch: f64, previous: f64) -> bool {
    if mismatch <= ROUND_CONTRACTION * previous {
        y.copy_from_slice(x);
        false
    } else {
        for (a, b) in y.iter_mut().zip(x) {
            *a = 0.5 * (*a + b);
        }
        true
    }
}

/// True if `f_step` \[N\], the reaction of a step's frozen contact at the surface positions `x`
/// (3s, surface-local) the step ended at, agrees within [`CONTACT_RTOL`] with the reaction of the
/// contact of `tool` frozen at `x` itself (so the step need not be redone). `scratch` is reused.
/// `proxy` is the step's contact proxy (a copy is tracked, the step's is left as it is).
pub fn reaction_consistent(
    f_step: Vec3,
    tool: &Tool,
    stiffness: f64,
    x: &[f64],
    topology: &SurfaceTopology,
    proxy: &Proxy,
    scratch: &mut SurfaceContact,
) -> bool {
    reaction_mismatch(f_step, tool, stiffness, x, topology, proxy, scratch) <= CONTACT_RTOL
}

/// |F_end - F_step| / max(|F_end|, |F_step|) (0 if both vanish): how far `f_step` \[N\], the
/// reaction of a step's frozen contact at the surface positions `x` (3s), is from the reaction
/// F_end of the contact of `tool` frozen at `x` itself, i.e. how far the step is from a state
/// whose contact is its own (the rounds' fixed point). Arguments as [`reaction_consistent`].
pub fn reaction_mismatch(
    f_step: Vec3,
    tool: &Tool,
    stiffness: f64,
    x: &[f64],
    topology: &SurfaceTopology,
    proxy: &Proxy,
    scratch: &mut SurfaceContact,
) -> f64 {
    let mut proxy = *proxy;
    scratch.freeze_tracked(tool, stiffness, x, topology, None, Some(&mut proxy));
    let (f_end, _) = scratch.reaction(|i| [x[3 * i], x[3 * i + 1], x[3 * i + 2]]);
    relative_mismatch(f_end, f_step)
}

/// |a - b| / max(|a|, |b|), 0 if both vanish.
pub fn relative_mismatch(a: Vec3, b: Vec3) -> f64 {
    let scale = geometry::norm(a).max(geometry::norm(b));
    if scale > 0.0 {
        geometry::norm(geometry::sub(a, b)) / scale
    } else {
        0.0
    }
}

use crate::error::{Error, Result};

/// Largest probe (tool) radius \[m\]: 25 mm, above any surgical instrument tip or fingertip.
pub const MAX_PROBE_RADIUS: f64 = 0.025;
/// Largest force magnitude any runtime reports and the haptic server sends \[N\]; a loop can be
/// configured lower (`LoopParams::max_force`), never higher. 20 N is above the peak force of
/// desktop haptic devices (3-10 N), so clamping to it never hides a force a device could render.
pub const MAX_FORCE: f64 = 20.0;
/// Default largest probe speed the loop follows [m/s]: a commanded pose farther than
/// speed x dt from the applied one is approached at that speed (counted, flagged).
pub const MAX_PROBE_SPEED: f64 = 1.0;
/// Probe positions must lie within the model's bounding box grown by this much \[m\].
pub const POSITION_MARGIN: f64 = 0.5;

/// Longest capsule axis |tail - tip| a probe may have \[m\]: 0.1 m, the part of an instrument's
/// shaft that can lie on an organ (a longer axis is rejected by the API and shortened towards the
/// tip by the haptic server).
pub const MAX_TOOL_LENGTH: f64 = 0.1;

/// A probe (tool tip): a sphere of centre `position`, or, with a `tail`, a capsule (the segment
/// `position`-`tail` swept by a sphere of `radius`, e.g. the side of an instrument's shaft).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Probe {
    /// Centre of the sphere (the capsule's tip) in the reference frame of the mesh \[m\].
    pub position: [f64; 3],
    /// Sphere radius \[m\], in (0, [`MAX_PROBE_RADIUS`]].
    pub radius: f64,
    /// Penalty stiffness k_pen [N/m], > 0 (see the runtimes' `default_contact_stiffness`).
    pub stiffness: f64,
    /// Other end of a capsule's axis \[m\] (None: a sphere), finite, within
    /// [`MAX_TOOL_LENGTH`] of `position`; `Some(position)` is exactly the sphere.
    pub tail: Option<[f64; 3]>,
}

impl Probe {
    /// A spherical probe of centre `position` and `radius` \[m\] with penalty `stiffness` [N/m].
    pub fn sphere(position: [f64; 3], radius: f64, stiffness: f64) -> Self {
        Self {
            position,
            radius,
            stiffness,
            tail: None,
        }
    }

    /// A capsule probe: the axis `tip`-`tail` \[m\] swept by a sphere of `radius` \[m\], penalty
    /// `stiffness` [N/m].
    pub fn capsule(tip: [f64; 3], tail: [f64; 3], radius: f64, stiffness: f64) -> Self {
        Self {
            tail: Some(tail),
            ..Self::sphere(tip, radius, stiffness)
        }
    }

    /// Checks that every field is finite, the radius in (0, [`MAX_PROBE_RADIUS`]], the
    /// stiffness positive and a tail within [`MAX_TOOL_LENGTH`] of the tip.
    pub fn validate(&self) -> Result<()> {
        if self.position.iter().any(|v| !v.is_finite()) {
            return Err(Error::Parameter(format!(
                "probe position {:?} must be finite (metres)",
                self.position
            )));
        }
        check_radius(self.radius)?;
        if !(self.stiffness.is_finite() && self.stiffness > 0.0) {
            return Err(Error::Parameter(format!(
                "contact stiffness {} must be a positive finite value in N/m; use the runtime's \
                 default_contact_stiffness() if unsure",
                self.stiffness
            )));
        }
        if let Some(tail) = self.tail {
            check_tail(self.position, tail)?;
        }
        Ok(())
    }

    /// Checks that the tip and the tail lie within the box `lo`..`hi` grown by
    /// [`POSITION_MARGIN`] (see [`check_position`]).
    pub fn check_within(&self, lo: Vec3, hi: Vec3) -> Result<()> {
        check_position(self.position, lo, hi)?;
        if let Some(tail) = self.tail {
            check_position(tail, lo, hi).map_err(|e| Error::Parameter(format!("capsule tail: {e}")))?;
        }
        Ok(())
    }

    /// The probe as a tool: the capsule position-tail, or the sphere (tail None or equal to the
    /// position, which [`Tool`] treats exactly as a sphere).
    pub fn tool(&self) -> Tool {
        Tool {
            tip: self.position,
            tail: self.tail.unwrap_or(self.position),
            radius: self.radius,
        }
    }
}

/// Checks a capsule tail against its tip: finite and |tail - tip| <= [`MAX_TOOL_LENGTH`].
pub fn check_tail(tip: Vec3, tail: Vec3) -> Result<()> {
    if tail.iter().any(|v| !v.is_finite()) {
        return Err(Error::Parameter(format!(
            "capsule tail {tail:?} must be finite (metres)"
        )));
    }
    let length = distance(tip, tail);
    if !(length <= MAX_TOOL_LENGTH) {
        return Err(Error::Parameter(format!(
            "capsule axis length |tail - tip| = {length} m exceeds {MAX_TOOL_LENGTH} m; move the tail \
             closer to the tip (or pass no tail for a sphere)"
        )));
    }
    Ok(())
}

/// `tail` moved along the axis towards `tip` so that |tail - tip| <= [`MAX_TOOL_LENGTH`]; true
/// if it moved (the haptic server's clamp, direction kept).
pub fn clamp_tail(tip: Vec3, tail: Vec3) -> (Vec3, bool) {
    let length = distance(tip, tail);
    if length <= MAX_TOOL_LENGTH {
        return (tail, false);
    }
    let s = MAX_TOOL_LENGTH / length;
    (
        [
            tip[0] + s * (tail[0] - tip[0]),
            tip[1] + s * (tail[1] - tip[1]),
            tip[2] + s * (tail[2] - tip[2]),
        ],
        true,
    )
}

/// Checks a probe radius against (0, [`MAX_PROBE_RADIUS`]].
pub fn check_radius(r: f64) -> Result<()> {
    if !(r.is_finite() && r > 0.0 && r <= MAX_PROBE_RADIUS) {
        return Err(Error::Parameter(format!(
            "probe radius {r} must lie in (0, {MAX_PROBE_RADIUS}] metres (e.g. 0.006)"
        )));
    }
    Ok(())
}

/// A tool: the points within `radius` of the segment tip-tail (a sphere if tip == tail).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tool {
    /// Tip of the axis \[m\] (the sphere centre).
    pub tip: Vec3,
    /// Other end of the axis \[m\] (equal to `tip` for a sphere).
    pub tail: Vec3,
    /// Radius \[m\].
    pub radius: f64,
}

impl Tool {
    /// A sphere of centre `centre` and radius `radius` \[m\].
    pub fn sphere(centre: Vec3, radius: f64) -> Self {
        Self {
            tip: centre,
            tail: centre,
            radius,
        }
    }
    /// A capsule: the segment tip-tail swept by a sphere of radius `radius` \[m\].
    pub fn capsule(tip: Vec3, tail: Vec3, radius: f64) -> Result<Self> {
        check_radius(radius)?;
        if tip.iter().chain(&tail).any(|v| !v.is_finite()) {
            return Err(Error::Parameter(format!(
                "capsule ends {tip:?}, {tail:?} must be finite (metres)"
            )));
        }
        Ok(Self { tip, tail, radius })
    }
}

/// f scaled to magnitude at most `max` \[N\] (direction kept: continuous in f); true if it was.
pub fn bound_force(f: Vec3, max: f64) -> (Vec3, bool) {
    let m = geometry::norm(f);
    if m > max {
        // max / m can round the norm of the result one ulp above max; a device side that checks
        // |F| <= max must never see that, so shave ulps until it holds.
        let mut s = max / m;
        let mut g = geometry::scale(f, s);
        while geometry::norm(g) > max {
            s *= 1.0 - f64::EPSILON;
            g = geometry::scale(f, s);
        }
        (g, true)
    } else {
        (f, false)
    }
}

/// `f` \[N\] with its component along `outward` (a unit vector: the reference surface's outward
/// pseudo-normal where the tool entered) made non-negative by reflection,
/// f - 2 min(0, f . outward) outward; true if it was inward.
///
/// A converged reaction on a deformed state can point into the organ where the state is not
/// the one the tool made (a press set deep at once with a stiff penalty folds the surface over
/// the tool, whose closest point is then on the far side of the fold). Such a force is never
/// sent: the reflection keeps its magnitude (never zero while in contact, bounded as before)
/// and is continuous in f (the identity where f . outward = 0), and the runtimes flag it as a
/// fallback.
pub fn outward_force(f: Vec3, outward: Vec3) -> (Vec3, bool) {
    let along = geometry::dot(f, outward);
    if along < 0.0 {
        (geometry::add(f, geometry::scale(outward, -2.0 * along)), true)
    } else {
        (f, false)
    }
}

/// The probe force `f` \[N\] of a step, never into the organ: its part against the outward
/// normal, in the reference configuration `reference` (3s) of `topology`, of `entry` (the
/// proxy's triangle at the step start: where the tool is tracked from, the way it came in) is
/// reflected by [`outward_force`]; true if it was. Without an entry triangle or with no active
/// contact (`contacts` 0) `f` is returned as it is. Both runtimes report their force through it
/// (and flag a reflected one as a fallback).
pub fn outward_reaction(
    f: Vec3,
    contacts: usize,
    entry: Option<usize>,
    topology: &SurfaceTopology,
    reference: &[f64],
) -> (Vec3, bool) {
    match entry {
        Some(k) if contacts > 0 && k < topology.triangles().len() => {
            outward_force(f, topology.face_normal(reference, k))
        }
        _ => (f, false),
    }
}

/// The triangles a tool can touch: `triangles` without those whose three nodes are all fixed
/// (`fixed(node)`), i.e. the organ's support (a base on a table, a clamped face). A fixed face
/// cannot move, so pressing on it is not a deformation the model describes, and kept in the
/// contact surface it made "outward" point through the base for a tool set deep into the organ
/// (its closest point was on the base: the force pointed into the organ, -20 N).
pub fn touchable_triangles(triangles: &[[usize; 3]], fixed: impl Fn(usize) -> bool) -> Vec<[usize; 3]> {
    triangles
        .iter()
        .copied()
        .filter(|t| !t.iter().all(|&a| fixed(a)))
        .collect()
}

/// Checks that `p` lies within the box `lo`..`hi` grown by [`POSITION_MARGIN`].
pub fn check_position(p: Vec3, lo: Vec3, hi: Vec3) -> Result<()> {
    if p.iter().any(|v| !v.is_finite()) {
        return Err(Error::Parameter(format!(
            "probe position {p:?} must be finite (metres)"
        )));
    }
    if (0..3).any(|k| p[k] < lo[k] - POSITION_MARGIN || p[k] > hi[k] + POSITION_MARGIN) {
        return Err(Error::Parameter(format!(
            "probe position {p:?} m is more than {POSITION_MARGIN} m outside the model's box {lo:?}..{hi:?}; \
             move it closer (or remove the probe)"
        )));
    }
    Ok(())
}

/// `p` clamped into the box `lo`..`hi` grown by [`POSITION_MARGIN`]; true if it moved.
pub fn clamp_position(p: Vec3, lo: Vec3, hi: Vec3) -> (Vec3, bool) {
    let mut q = p;
    for k in 0..3 {
        q[k] = p[k].clamp(lo[k] - POSITION_MARGIN, hi[k] + POSITION_MARGIN);
    }
    (q, q != p)
}

/// |a - b| \[m\].
pub fn distance(a: Vec3, b: Vec3) -> f64 {
    geometry::norm(geometry::sub(a, b))
}

/// Bounding box (lo, hi) of positions x (3n) \[m\].
pub fn bounding_box(x: &[f64]) -> (Vec3, Vec3) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in x.chunks_exact(3) {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    (lo, hi)
}
