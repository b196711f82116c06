//! The penalty law of the tool against the surface triangles, linearised once per step (see the
//! module documentation of [`crate::contact`] for the equations).

use super::geometry::{
    add, closest_point_on_triangle, closest_segment_triangle, dot, norm, scale, sub, SurfaceTopology, Vec3,
};
use super::Tool;

/// One triangle in contact, frozen for the step: its gap is affine in the positions of its
/// three nodes, g(x) = offset + n . sum_i b_i x_i.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactElement {
    /// The triangle's nodes (the caller's indices: surface-local or mesh nodes).
    pub nodes: [usize; 3],
    /// Barycentric weights b_i of the triangle's closest point.
    pub bary: [f64; 3],
    /// Contact direction n (unit, from the organ towards the tool axis: outward).
    pub normal: Vec3,
    /// R' - n . s (with s the closest point on the tool axis) \[m\].
    pub offset: f64,
    /// Share w of the contact force (the weights sum to 1).
    pub weight: f64,
}

impl ContactElement {
    /// Gap g = offset + n . sum_i b_i x_i \[m\] with x_i given by `position(node)`.
    pub fn gap(&self, position: impl Fn(usize) -> Vec3) -> f64 {
        let mut c = [0.0; 3];
        for (&a, &b) in self.nodes.iter().zip(&self.bary) {
            c = add(c, scale(position(a), b));
        }
        self.offset + dot(self.normal, c)
    }
}

/// What [`SurfaceContact::freeze`] found at the positions it was given.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ContactGeometry {
    /// Signed distance phi of the tool axis from the surface \[m\] (negative: the axis is inside).
    pub signed_distance: f64,
    /// Largest gap over the triangles, R - phi for a sphere \[m\] (> 0: in contact).
    pub penetration: f64,
}

/// The contact of one step: the frozen elements and the penalty stiffness. Reuses its memory.
#[derive(Debug, Clone, Default)]
pub struct SurfaceContact {
    stiffness: f64,
    elements: Vec<ContactElement>,
    geometry: ContactGeometry,
    /// Scratch of the freeze: the broad phase's candidate triangles (not part of the contact).
    candidates: Vec<usize>,
}

/// Equal contacts: the same stiffness, elements and geometry (the scratch is not compared).
impl PartialEq for SurfaceContact {
    fn eq(&self, other: &Self) -> bool {
        self.stiffness == other.stiffness && self.elements == other.elements && self.geometry == other.geometry
    }
}

impl SurfaceContact {
    /// An empty contact with room for `capacity` elements (so the loop does not allocate).
    pub fn with_capacity(capacity: usize) -> Self {
        Self {
            stiffness: 0.0,
            elements: Vec::with_capacity(capacity),
            geometry: ContactGeometry::default(),
            candidates: Vec::with_capacity(capacity),
        }
    }

    /// Linearises the contact of `tool` (penalty `stiffness` [N/m]) with the surface `topo` at
    /// positions `x` (3s, surface-local): the signed distance and mirrored tool of a tool axis
    /// inside, then every triangle with a positive gap becomes an element; `nodes` maps the
    /// surface-local indices to the indices the elements carry (None: keep them).
    pub fn freeze(
        &mut self,
        tool: &Tool,
        stiffness: f64,
        x: &[f64],
        topo: &SurfaceTopology,
        nodes: Option<&[usize]>,
    ) -> ContactGeometry {
        self.freeze_tracked(tool, stiffness, x, topo, nodes, None)
    }

    /// [`Self::freeze`] with the closest point of a tool axis inside the surface taken from the
    /// proxy tracked across steps (see [`Proxy`]) instead of the global closest point, and the
    /// proxy updated; outside, exactly [`Self::freeze`] (the proxy only records where the closest
    /// point is).
    pub fn freeze_tracked(
        &mut self,
        tool: &Tool,
        stiffness: f64,
        x: &[f64],
        topo: &SurfaceTopology,
        nodes: Option<&[usize]>,
        proxy: Option<&mut Proxy>,
    ) -> ContactGeometry {
        self.stiffness = stiffness;
        self.elements.clear();
        let n_tri = topo.triangles().len();
        if n_tri == 0 {
            self.geometry = ContactGeometry {
                signed_distance: f64::INFINITY,
                penetration: f64::NEG_INFINITY,
            };
            return self.geometry;
        }
        // phi, c*, s*: the closest pair of tool axis and surface, signed by the pseudo-normal.
        let (mut best, mut c_star, mut s_star, mut k_star) = (f64::INFINITY, [0.0; 3], [0.0; 3], 0);
        let mut feature = super::geometry::Feature::Face;
        // Broad phase (contact/broad_phase.rs): the same closest triangle, the same tie-break,
        // without visiting the whole surface; delta bounds how far x moved from the reference.
        let delta = topo.tree().map(|t| t.max_displacement(x));
        let (lo, hi) = tool.axis_box();
        let nearest = topo.tree().zip(delta).and_then(|(tree, delta)| {
            tree.nearest(lo, hi, delta, |k| {
                let v = topo.vertices(x, k);
                let (s, tp) = tool.closest(&v);
                norm(sub(s, tp.at(&v)))
            })
        });
        if let Some((k, _)) = nearest {
            let v = topo.vertices(x, k);
            let (s, tp) = tool.closest(&v);
            let c = tp.at(&v);
            (best, c_star, s_star, k_star, feature) = (norm(sub(s, c)), c, s, k, tp.feature);
        } else {
            for k in 0..n_tri {
                let v = topo.vertices(x, k);
                if !tool.may_reach(&v, best) {
                    continue;
                }
                let (s, tp) = tool.closest(&v);
                let c = tp.at(&v);
                let d = norm(sub(s, c));
                if d < best {
                    (best, c_star, s_star, k_star, feature) = (d, c, s, k, tp.feature);
                }
            }
        }
        let psi = topo.pseudo_normal(x, k_star, feature);
        let inside = dot(sub(s_star, c_star), psi) < 0.0;
        let mut phi = if inside { -best } else { best };
        if let Some(proxy) = proxy {
            // Inside, the global closest point jumps where the axis nears the medial axis of the
            // surface around it (the bowl the deformed surface makes over a tool it cannot
            // follow); the proxy walks from where it was to the nearest local minimum of the
            // distance instead (Zilles & Salisbury 1995; Ruspini et al. 1997), which is the
            // global closest point as long as that moves continuously, in particular when the
            // axis crosses the surface (phi = 0).
            if inside {
                if let Some(k0) = proxy.triangle.filter(|&k| k < n_tri) {
                    let (d, c, s, k, f) = local_closest(tool, x, topo, k0);
                    let psi = topo.pseudo_normal(x, k, f);
                    // (A local minimum outside means the proxy lost the tool: the global closest
                    // point then restarts it.)
                    if dot(sub(s, c), psi) < 0.0 {
                        (c_star, s_star, k_star) = (c, s, k);
                        phi = -d;
                    }
                }
            }
            proxy.triangle = Some(k_star);
        }
        // A tool axis inside is mirrored through its closest surface point and its radius grown:
        // q = s + 2 (c* - s*), R' = R - 2 phi, so that the gap R' - |q - c*| = R - phi stays
        // continuous through phi = 0 and the contact normals point out of the organ.
        let (shift, radius) = if inside {
            (scale(sub(c_star, s_star), 2.0), tool.radius - 2.0 * phi)
        } else {
            ([0.0; 3], tool.radius)
        };
        let t = tool.translated(shift, radius);
        let mut total = 0.0;
        let mut candidates = std::mem::take(&mut self.candidates);
        match topo.tree().zip(delta) {
            Some((tree, delta)) => {
                let (lo, hi) = t.axis_box();
                tree.overlapping(lo, hi, t.radius, delta, &mut candidates);
            }
            None => {
                candidates.clear();
                candidates.extend(0..n_tri);
            }
        }
        for &k in &candidates {
            let v = topo.vertices(x, k);
            if !t.may_reach(&v, t.radius) {
                continue;
            }
            let (s, tp) = t.closest(&v);
            let d = sub(s, tp.at(&v));
            let dist = norm(d);
            let g = t.radius - dist;
            if g <= 0.0 {
                continue;
            }
            let n = if dist > 1e-9 * t.radius {
                scale(d, 1.0 / dist)
            } else {
                topo.pseudo_normal(x, k, tp.feature)
            };
            let tri = topo.triangles()[k];
            let map = |a: usize| nodes.map_or(a, |m| m[a]);
            // Weight g^2: a partition of unity over the touching triangles that is continuous
            // when a triangle enters or leaves (its g is 0 there) and counts a vertex or edge
            // shared by several triangles once.
            total += g * g;
            self.elements.push(ContactElement {
                nodes: [map(tri[0]), map(tri[1]), map(tri[2])],
                bary: tp.bary,
                normal: n,
                offset: t.radius - dot(n, s),
                weight: g * g,
            });
        }
        self.candidates = candidates;
        for e in &mut self.elements {
            e.weight /= total;
        }
        self.geometry = ContactGeometry {
            signed_distance: phi,
            penetration: tool.radius - phi,
        };
        self.geometry
    }

    /// Empties the contact (no probe), keeping its memory.
    pub fn clear(&mut self) {
        self.elements.clear();
        self.geometry = ContactGeometry {
            signed_distance: f64::INFINITY,
            penetration: f64::NEG_INFINITY,
        };
    }

    /// The frozen elements.
    pub fn elements(&self) -> &[ContactElement] {
        &self.elements
    }
    /// The penalty stiffness k [N/m].
    pub fn stiffness(&self) -> f64 {
        self.stiffness
    }
    /// What the last freeze found.
    pub fn geometry(&self) -> ContactGeometry {
        self.geometry
    }
    /// True if no triangle touches the tool.
    pub fn is_empty(&self) -> bool {
        self.elements.is_empty()
    }

    /// (Reaction on the tool F = k sum_e w_e max(0, g_e) n_e \[N\], elements with g_e > 0) at the
    /// positions `position(node)`.
    pub fn reaction(&self, position: impl Fn(usize) -> Vec3) -> (Vec3, usize) {
        let mut f = [0.0; 3];
        let mut active = 0;
        for e in &self.elements {
            let g = e.gap(&position);
            if g > 0.0 {
                active += 1;
                f = add(f, scale(e.normal, self.stiffness * e.weight * g));
            }
        }
        (f, active)
    }

    /// (Reaction on the tool \[N\], active elements) at the positions `position(node)` with the
    /// weights of the gaps there, w_e = g_e^2 / sum_{g > 0} g^2, instead of the frozen ones: the
    /// law the reduced runtime iterates on (its elements' normals, barycentrics and offsets stay
    /// frozen). At the positions of the freeze it equals [`Self::reaction`].
    pub fn reaction_reweighted(&self, position: impl Fn(usize) -> Vec3) -> (Vec3, usize) {
        let mut f = [0.0; 3];
        let (mut active, mut s2) = (0, 0.0);
        for e in &self.elements {
            let g = e.gap(&position);
            if g > 0.0 {
                active += 1;
                s2 += g * g;
                f = add(f, scale(e.normal, g * g * g));
            }
        }
        if active == 0 {
            return ([0.0; 3], 0);
        }
        (scale(f, self.stiffness / s2), active)
    }

    /// Calls `emit(node, force on that node)` for every node of every active element: the
    /// nodal contact forces f_i = -k w_e b_i max(0, g_e) n_e \[N\] (they sum to minus the reaction).
    pub fn for_each_nodal_force(&self, position: impl Fn(usize) -> Vec3, mut emit: impl FnMut(usize, Vec3)) {
        for e in &self.elements {
            let g = e.gap(&position);
            if g > 0.0 {
                for (&a, &b) in e.nodes.iter().zip(&e.bary) {
                    emit(a, scale(e.normal, -self.stiffness * e.weight * b * g));
                }
            }
        }
    }

    /// Calls `emit(node_i, node_j, c)` for every node pair of every active element, with the
    /// tangent block d(-f_i)/dx_j = c n n^T, c = k w_e b_i b_j (and `emit_normal` gives n): the
    /// exact derivative of the frozen law, symmetric positive semi-definite.
    pub fn for_each_tangent_block(
        &self,
        position: impl Fn(usize) -> Vec3,
        mut emit: impl FnMut(usize, usize, f64, Vec3),
    ) {
        for e in &self.elements {
            if e.gap(&position) > 0.0 {
                for i in 0..3 {
                    for j in 0..3 {
                        let c = self.stiffness * e.weight * e.bary[i] * e.bary[j];
                        if c != 0.0 {
                            emit(e.nodes[i], e.nodes[j], c, e.normal);
                        }
                    }
                }
            }
        }
    }
}

/// The contact proxy of a tool (god-object point): the surface triangle holding the closest
/// point of the tool axis, tracked across steps so that a tool axis inside the surface keeps
/// the contact point it entered with (moved by local descent) instead of jumping to whichever
/// part of the surface is globally closest. Default: no proxy yet (the global closest point).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Proxy {
    /// Triangle of the last closest point (index into the surface's triangles), if any.
    pub triangle: Option<usize>,
}

impl Proxy {
    /// Forgets the proxy (no tool, or a reset).
    pub fn clear(&mut self) {
        self.triangle = None;
    }
}

/// Local descent of the distance from the tool axis over the surface, from triangle `k0`: moves
/// to the closest of the triangles sharing a vertex with the current one while that is closer.
/// Returns (distance, surface point, axis point, triangle, feature) of the local minimum.
fn local_closest(
    tool: &Tool,
    x: &[f64],
    topo: &SurfaceTopology,
    k0: usize,
) -> (f64, Vec3, Vec3, usize, super::geometry::Feature) {
    let eval = |k: usize| {
        let v = topo.vertices(x, k);
        let (s, tp) = tool.closest(&v);
        let c = tp.at(&v);
        (norm(sub(s, c)), c, s, k, tp.feature)
    };
    let mut cur = eval(k0);
    // Each move strictly decreases the distance, so no triangle is visited twice.
    for _ in 0..topo.triangles().len() {
        let mut next = cur;
        for &a in &topo.triangles()[cur.3] {
            for &t in topo.triangles_at(a) {
                if t != cur.3 {
                    let cand = eval(t);
                    if cand.0 < next.0 {
                        next = cand;
                    }
                }
            }
        }
        if next.3 == cur.3 {
            break;
        }
        cur = next;
    }
    cur
}

impl Tool {
    /// Closest pair (point on the tool axis, the triangle's closest point) for triangle `v`.
    pub fn closest(&self, v: &[Vec3; 3]) -> (Vec3, super::geometry::TrianglePoint) {
        if self.tip == self.tail {
            (self.tip, closest_point_on_triangle(self.tip, v))
        } else {
            let (s, tp) = closest_segment_triangle(self.tip, self.tail, v);
            (add(self.tip, scale(sub(self.tail, self.tip), s)), tp)
        }
    }

    /// The box (lo, hi) of the tool axis (tip and tail) \[m\], without the radius.
    pub(crate) fn axis_box(&self) -> (Vec3, Vec3) {
        let mut lo = self.tip;
        let mut hi = self.tip;
        for k in 0..3 {
            lo[k] = lo[k].min(self.tail[k]);
            hi[k] = hi[k].max(self.tail[k]);
        }
        (lo, hi)
    }

    /// False if triangle `v` is certainly farther than `reach` from the axis (box test).
    pub fn may_reach(&self, v: &[Vec3; 3], reach: f64) -> bool {
        if !reach.is_finite() {
            return true;
        }
        (0..3).all(|k| {
            let lo = self.tip[k].min(self.tail[k]) - reach;
            let hi = self.tip[k].max(self.tail[k]) + reach;
            let vmin = v[0][k].min(v[1][k]).min(v[2][k]);
            let vmax = v[0][k].max(v[1][k]).max(v[2][k]);
            vmax >= lo && vmin <= hi
        })
    }

    /// The tool moved by `shift` with radius `radius`.
    pub(crate) fn translated(&self, shift: Vec3, radius: f64) -> Tool {
        Tool {
            tip: add(self.tip, shift),
            tail: add(self.tail, shift),
            radius,
        }
    }
}
