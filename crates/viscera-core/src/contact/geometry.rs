//! Closest-point geometry of tool axes (points, segments) and surface triangles, and the
//! angle-weighted pseudo-normals that sign distances to a closed triangle surface.
//!
//! Closest point on a triangle: Ericson, *Real-Time Collision Detection* (2005), sec. 5.1.5
//! (Voronoi regions of the vertices, edges and face). Segment-segment: sec. 5.1.9. Signed
//! distance: the sign of (p - c) . n_psi with n_psi the angle-weighted pseudo-normal of the
//! feature (face, edge, vertex) holding the closest point c, which is exact for a closed
//! manifold surface (Baerentzen & Aanaes, IEEE TVCG 11(3), 2005).

/// A point of R^3.
pub type Vec3 = [f64; 3];

pub(crate) fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
pub(crate) fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
pub(crate) fn scale(a: Vec3, s: f64) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
pub(crate) fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
pub(crate) fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
pub(crate) fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}
/// a / |a|, or None for a (near) zero vector.
pub(crate) fn unit(a: Vec3) -> Option<Vec3> {
    let l = norm(a);
    (l > 0.0 && l.is_finite()).then(|| scale(a, 1.0 / l))
}

/// The feature of a triangle (v0, v1, v2) that holds a closest point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Feature {
    /// The interior of the face.
    Face,
    /// The open edge from vertex i to vertex (i + 1) mod 3.
    Edge(usize),
    /// Vertex i.
    Vertex(usize),
}

/// A closest point on a triangle: barycentric weights (b0, b1, b2), b >= 0, sum 1, and its feature.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrianglePoint {
    /// Barycentric weights of the point on the vertices.
    pub bary: [f64; 3],
    /// The feature the point lies on.
    pub feature: Feature,
}

impl TrianglePoint {
    /// The point b0 v0 + b1 v1 + b2 v2.
    pub fn at(&self, v: &[Vec3; 3]) -> Vec3 {
        let b = self.bary;
        [
            b[0] * v[0][0] + b[1] * v[1][0] + b[2] * v[2][0],
            b[0] * v[0][1] + b[1] * v[1][1] + b[2] * v[2][1],
            b[0] * v[0][2] + b[1] * v[1][2] + b[2] * v[2][2],
        ]
    }
}

fn on_edge(i: usize, t: f64) -> TrianglePoint {
    // Point (1 - t) v_i + t v_{i+1}.
    let mut bary = [0.0; 3];
    bary[i] = 1.0 - t;
    bary[(i + 1) % 3] = t;
    let feature = if t <= 0.0 {
        Feature::Vertex(i)
    } else if t >= 1.0 {
        Feature::Vertex((i + 1) % 3)
    } else {
        Feature::Edge(i)
    };
    TrianglePoint { bary, feature }
}

/// The point of triangle `v` closest to `p` (Ericson sec. 5.1.5). Degenerate triangles fall
/// back to their closest edge point.
pub fn closest_point_on_triangle(p: Vec3, v: &[Vec3; 3]) -> TrianglePoint {
    let (a, b, c) = (v[0], v[1], v[2]);
    let ab = sub(b, a);
    let ac = sub(c, a);
    let ap = sub(p, a);
    let d1 = dot(ab, ap);
    let d2 = dot(ac, ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return on_edge(0, 0.0);
    }
    let bp = sub(p, b);
    let d3 = dot(ab, bp);
    let d4 = dot(ac, bp);
    if d3 >= 0.0 && d4 <= d3 {
        return on_edge(0, 1.0);
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return on_edge(0, d1 / (d1 - d3));
    }
    let cp = sub(p, c);
    let d5 = dot(ab, cp);
    let d6 = dot(ac, cp);
    if d6 >= 0.0 && d5 <= d6 {
        return on_edge(2, 0.0);
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        // On edge c -> a (edge 2) at parameter from c.
        return on_edge(2, 1.0 - d2 / (d2 - d6));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return on_edge(1, (d4 - d3) / ((d4 - d3) + (d5 - d6)));
    }
    let denom = va + vb + vc;
    if !(denom > 0.0 && denom.is_finite()) {
        // Degenerate (zero-area) triangle: the best of its edges.
        return (0..3)
            .map(|i| {
                let (t, _) = closest_on_segment(p, v[i], v[(i + 1) % 3]);
                on_edge(i, t)
            })
            .min_by(|x, y| {
                let dx = norm(sub(p, x.at(v)));
                let dy = norm(sub(p, y.at(v)));
                dx.total_cmp(&dy)
            })
            .expect("three edges");
    }
    let bv = vb / denom;
    let bw = vc / denom;
    TrianglePoint {
        bary: [1.0 - bv - bw, bv, bw],
        feature: Feature::Face,
    }
}

/// Parameter t in [0, 1] of the point of segment a + t (b - a) closest to p, and that point.
pub fn closest_on_segment(p: Vec3, a: Vec3, b: Vec3) -> (f64, Vec3) {
    let ab = sub(b, a);
    let l2 = dot(ab, ab);
    let t = if l2 > 0.0 {
        (dot(sub(p, a), ab) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (t, add(a, scale(ab, t)))
}

/// Closest points of segments p1 q1 and p2 q2: parameters (s, t) in [0, 1]^2 (Ericson 5.1.9).
pub fn closest_segment_segment(p1: Vec3, q1: Vec3, p2: Vec3, q2: Vec3) -> (f64, f64) {
    let d1 = sub(q1, p1);
    let d2 = sub(q2, p2);
    let r = sub(p1, p2);
    let a = dot(d1, d1);
    let e = dot(d2, d2);
    let f = dot(d2, r);
    let eps = 1e-300;
    if a <= eps && e <= eps {
        return (0.0, 0.0);
    }
    if a <= eps {
        return (0.0, (f / e).clamp(0.0, 1.0));
    }
    let c = dot(d1, r);
    if e <= eps {
        return ((-c / a).clamp(0.0, 1.0), 0.0);
    }
    let b = dot(d1, d2);
    let denom = a * e - b * b;
    let mut s = if denom > 1e-14 * a * e {
        ((b * f - c * e) / denom).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let mut t = (b * s + f) / e;
    if t < 0.0 {
        t = 0.0;
        s = (-c / a).clamp(0.0, 1.0);
    } else if t > 1.0 {
        t = 1.0;
        s = ((b - c) / a).clamp(0.0, 1.0);
    }
    (s, t)
}

/// Closest points of segment a b and triangle v: (parameter s on the segment, the triangle
/// point). If the segment pierces the triangle the pair is the piercing point (distance 0).
pub fn closest_segment_triangle(a: Vec3, b: Vec3, v: &[Vec3; 3]) -> (f64, TrianglePoint) {
    // Piercing: the segment crosses the triangle's plane inside it.
    let n = cross(sub(v[1], v[0]), sub(v[2], v[0]));
    let da = dot(n, sub(a, v[0]));
    let db = dot(n, sub(b, v[0]));
    if da * db <= 0.0 && da != db {
        let s = da / (da - db);
        let x = add(a, scale(sub(b, a), s));
        let tp = closest_point_on_triangle(x, v);
        if norm(sub(tp.at(v), x)) <= 1e-12 * (norm(sub(v[1], v[0])) + norm(sub(v[2], v[0]))) {
            return (s, tp);
        }
    }
    let mut best = (f64::INFINITY, 0.0, on_edge(0, 0.0));
    for (s, p) in [(0.0, a), (1.0, b)] {
        let tp = closest_point_on_triangle(p, v);
        let d = norm(sub(p, tp.at(v)));
        if d < best.0 {
            best = (d, s, tp);
        }
    }
    for i in 0..3 {
        let (s, t) = closest_segment_segment(a, b, v[i], v[(i + 1) % 3]);
        let x = add(a, scale(sub(b, a), s));
        let tp = on_edge(i, t);
        let d = norm(sub(x, tp.at(v)));
        if d < best.0 {
            best = (d, s, tp);
        }
    }
    (best.1, best.2)
}

/// Adjacency of a triangle surface (local node indices 0..s), fixed for a runtime: the
/// neighbour across each edge and the triangles around each vertex, for pseudo-normals.
#[derive(Debug, Clone, PartialEq)]
pub struct SurfaceTopology {
    triangles: Vec<[usize; 3]>,
    /// Triangle across edge i (v_i -> v_{i+1}) of each triangle, or usize::MAX on a border.
    across: Vec<[usize; 3]>,
    /// Triangles around each vertex, CSR (`vertex_ptr` has s + 1 entries).
    vertex_ptr: Vec<usize>,
    vertex_tris: Vec<usize>,
    /// Broad phase over the reference configuration ([`Self::with_reference`]); None: the
    /// contact loops visit every triangle.
    tree: Option<super::broad_phase::TriangleTree>,
}

impl SurfaceTopology {
    /// The adjacency of `triangles` over `n_nodes` nodes (indices must be < n_nodes).
    pub fn new(n_nodes: usize, triangles: &[[usize; 3]]) -> Self {
        let mut count = vec![0usize; n_nodes + 1];
        for t in triangles {
            for &a in t {
                count[a + 1] += 1;
            }
        }
        for i in 0..n_nodes {
            count[i + 1] += count[i];
        }
        let mut fill = count.clone();
        let mut vertex_tris = vec![0usize; count[n_nodes]];
        for (k, t) in triangles.iter().enumerate() {
            for &a in t {
                vertex_tris[fill[a]] = k;
                fill[a] += 1;
            }
        }
        let mut edges = std::collections::HashMap::with_capacity(3 * triangles.len());
        for (k, t) in triangles.iter().enumerate() {
            for i in 0..3 {
                let (a, b) = (t[i], t[(i + 1) % 3]);
                edges.entry((a.min(b), a.max(b))).or_insert_with(Vec::new).push(k);
            }
        }
        let across = triangles
            .iter()
            .enumerate()
            .map(|(k, t)| {
                let mut out = [usize::MAX; 3];
                for i in 0..3 {
                    let (a, b) = (t[i], t[(i + 1) % 3]);
                    if let Some(list) = edges.get(&(a.min(b), a.max(b))) {
                        out[i] = list.iter().copied().find(|&o| o != k).unwrap_or(usize::MAX);
                    }
                }
                out
            })
            .collect();
        Self {
            triangles: triangles.to_vec(),
            across,
            vertex_ptr: count,
            vertex_tris,
            tree: None,
        }
    }

    /// This topology with the contact's broad phase built over the reference positions
    /// `reference` (3s) \[m\] of its nodes (contact/broad_phase.rs): the contact then visits only
    /// the triangles near the tool, with the same result. A `reference` of the wrong length
    /// leaves the topology without one.
    pub fn with_reference(mut self, reference: &[f64]) -> Self {
        let s = self.vertex_ptr.len() - 1;
        self.tree =
            (reference.len() == 3 * s).then(|| super::broad_phase::TriangleTree::new(reference, &self.triangles));
        self
    }

    /// The broad phase, if built ([`Self::with_reference`]).
    pub(crate) fn tree(&self) -> Option<&super::broad_phase::TriangleTree> {
        self.tree.as_ref()
    }

    /// The triangles (local node indices).
    pub fn triangles(&self) -> &[[usize; 3]] {
        &self.triangles
    }

    /// The triangles around vertex `a`.
    pub fn triangles_at(&self, a: usize) -> &[usize] {
        &self.vertex_tris[self.vertex_ptr[a]..self.vertex_ptr[a + 1]]
    }

    /// Vertices of triangle k at positions x (3s).
    pub fn vertices(&self, x: &[f64], k: usize) -> [Vec3; 3] {
        let t = self.triangles[k];
        let p = |a: usize| [x[3 * a], x[3 * a + 1], x[3 * a + 2]];
        [p(t[0]), p(t[1]), p(t[2])]
    }

    /// Area-scaled normal (v1 - v0) x (v2 - v0) of triangle k (outward for an outward-wound surface).
    fn area_normal(&self, x: &[f64], k: usize) -> Vec3 {
        let v = self.vertices(x, k);
        cross(sub(v[1], v[0]), sub(v[2], v[0]))
    }

    /// Unit normal of triangle k (+z if degenerate).
    pub fn face_normal(&self, x: &[f64], k: usize) -> Vec3 {
        unit(self.area_normal(x, k)).unwrap_or([0.0, 0.0, 1.0])
    }

    /// Angle-weighted pseudo-normal (Baerentzen & Aanaes 2005) of `feature` of triangle k at
    /// positions x: the face normal; the sum of the two face normals at an edge; the sum over
    /// the triangles at a vertex of their normals times their angle there. Unit length.
    pub fn pseudo_normal(&self, x: &[f64], k: usize, feature: Feature) -> Vec3 {
        match feature {
            Feature::Face => self.face_normal(x, k),
            Feature::Edge(i) => {
                let o = self.across[k][i];
                let n = self.face_normal(x, k);
                let m = if o == usize::MAX { n } else { self.face_normal(x, o) };
                unit(add(n, m)).unwrap_or(n)
            }
            Feature::Vertex(i) => {
                let a = self.triangles[k][i];
                let mut sum = [0.0; 3];
                for &t in &self.vertex_tris[self.vertex_ptr[a]..self.vertex_ptr[a + 1]] {
                    let tri = self.triangles[t];
                    let j = tri.iter().position(|&b| b == a).expect("vertex of its triangle");
                    let v = self.vertices(x, t);
                    let e1 = sub(v[(j + 1) % 3], v[j]);
                    let e2 = sub(v[(j + 2) % 3], v[j]);
                    let angle = norm(cross(e1, e2)).atan2(dot(e1, e2));
                    sum = add(sum, scale(self.face_normal(x, t), angle));
                }
                unit(sum).unwrap_or_else(|| self.face_normal(x, k))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tiny deterministic generator (no dependency), uniform in [-1, 1).
    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((self.0 >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        }
        fn vec(&mut self) -> Vec3 {
            [self.next(), self.next(), self.next()]
        }
    }

    /// min over a fine barycentric grid of |p - x| (brute force).
    fn brute_triangle(p: Vec3, v: &[Vec3; 3]) -> f64 {
        let n = 300;
        let mut best = f64::INFINITY;
        for i in 0..=n {
            for j in 0..=n - i {
                let (b1, b2) = (i as f64 / n as f64, j as f64 / n as f64);
                let tp = TrianglePoint {
                    bary: [1.0 - b1 - b2, b1, b2],
                    feature: Feature::Face,
                };
                best = best.min(norm(sub(p, tp.at(v))));
            }
        }
        best
    }

    #[test]
    fn closest_point_on_triangle_matches_brute_force() {
        let mut g = Lcg(7);
        for _ in 0..60 {
            let v = [g.vec(), g.vec(), g.vec()];
            let p = scale(g.vec(), 2.0);
            let tp = closest_point_on_triangle(p, &v);
            assert!(tp.bary.iter().all(|&b| b >= -1e-12) && (tp.bary.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            let d = norm(sub(p, tp.at(&v)));
            let brute = brute_triangle(p, &v);
            // The grid is within h ~ edge/300 of any point: never closer than the exact answer.
            assert!(d <= brute + 1e-12, "{d} > brute {brute}");
            assert!(brute - d < 0.02, "{d} vs brute {brute}");
        }
    }

    #[test]
    fn closest_segment_points_match_brute_force() {
        let mut g = Lcg(11);
        for _ in 0..40 {
            let v = [g.vec(), g.vec(), g.vec()];
            let (a, b) = (scale(g.vec(), 2.0), scale(g.vec(), 2.0));
            let (s, tp) = closest_segment_triangle(a, b, &v);
            let d = norm(sub(add(a, scale(sub(b, a), s)), tp.at(&v)));
            let brute = (0..=400)
                .map(|i| brute_triangle(add(a, scale(sub(b, a), i as f64 / 400.0)), &v))
                .fold(f64::INFINITY, f64::min);
            assert!(d <= brute + 1e-9, "segment-triangle {d} > brute {brute}");
            assert!(brute - d < 0.03, "segment-triangle {d} vs brute {brute}");
            let (c, e) = (g.vec(), g.vec());
            let (s, t) = closest_segment_segment(a, b, c, e);
            let d = norm(sub(add(a, scale(sub(b, a), s)), add(c, scale(sub(e, c), t))));
            let mut brute: f64 = f64::INFINITY;
            for i in 0..=300 {
                for j in 0..=300 {
                    let x = add(a, scale(sub(b, a), i as f64 / 300.0));
                    let y = add(c, scale(sub(e, c), j as f64 / 300.0));
                    brute = brute.min(norm(sub(x, y)));
                }
            }
            assert!(d <= brute + 1e-12 && brute - d < 0.02, "segment-segment {d} vs {brute}");
        }
    }

    #[test]
    fn pseudo_normals_sign_the_distance_to_a_closed_surface() {
        // Octahedron |x| + |y| + |z| = 1, outward wound.
        let pts: Vec<Vec3> = vec![
            [1.0, 0.0, 0.0],
            [-1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, -1.0, 0.0],
            [0.0, 0.0, 1.0],
            [0.0, 0.0, -1.0],
        ];
        let mut tris = Vec::new();
        for &(x, sx) in &[(0usize, 1.0), (1, -1.0)] {
            for &(y, sy) in &[(2usize, 1.0), (3, -1.0)] {
                for &(z, sz) in &[(4usize, 1.0), (5, -1.0)] {
                    // Outward when sx sy sz > 0 for the order (x, y, z).
                    tris.push(if sx * sy * sz > 0.0 { [x, y, z] } else { [x, z, y] });
                }
            }
        }
        let x: Vec<f64> = pts.iter().flatten().copied().collect();
        let topo = SurfaceTopology::new(6, &tris);
        let mut g = Lcg(3);
        for _ in 0..400 {
            let p = scale(g.vec(), 1.5);
            let (mut best, mut arg) = (f64::INFINITY, (0, on_edge(0, 0.0)));
            for k in 0..tris.len() {
                let tp = closest_point_on_triangle(p, &topo.vertices(&x, k));
                let d = norm(sub(p, tp.at(&topo.vertices(&x, k))));
                if d < best {
                    best = d;
                    arg = (k, tp);
                }
            }
            let c = arg.1.at(&topo.vertices(&x, arg.0));
            let n = topo.pseudo_normal(&x, arg.0, arg.1.feature);
            let inside = p.iter().map(|v| v.abs()).sum::<f64>() < 1.0;
            if best > 1e-9 {
                assert_eq!(
                    dot(sub(p, c), n) < 0.0,
                    inside,
                    "p = {p:?}, feature {:?}",
                    arg.1.feature
                );
            }
        }
    }
}
