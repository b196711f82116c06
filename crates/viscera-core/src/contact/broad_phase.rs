//! Broad phase of the tool-surface contact: which surface triangles can be near the tool, without
//! visiting every triangle of the organ.
//!
//! A bounding-volume tree over the triangles' boxes in the **reference** configuration X, built
//! once. The deformed positions x differ from X by at most
//!
//! ```text
//! delta = max_a |x_a - X_a|                      (one pass over the surface nodes, O(s))
//! ```
//!
//! so every deformed triangle lies inside its reference box grown by delta, and a query on the
//! grown boxes is conservative: it returns every triangle a brute-force loop over the deformed
//! triangles would accept, plus a few it would reject (the narrow phase rejects them). No refit
//! per step and no tree per state: the tree is immutable and shared by every state and thread.
//! A large whole-organ motion only makes delta, and the candidate set, larger (never wrong).
//!
//! Two queries, both returning exactly what the brute-force loops of `penalty.rs` compute
//! (candidates in ascending triangle order, ties broken by the lowest index as a forward loop
//! does):
//! * [`TriangleTree::overlapping`]: the triangles whose grown box meets a box (the triangles that
//!   may touch a tool of a given reach);
//! * [`TriangleTree::nearest`]: the triangle nearest to the tool axis by branch and bound, the
//!   box-box distance of a node's grown box to the tool's box being a lower bound of the
//!   distance of any of its triangles.
//!
//! Median split on the longest axis of the centroids' box, at most [`LEAF_SIZE`] triangles per
//! leaf (Ericson, *Real-Time Collision Detection* (2005), ch. 6).

use super::geometry::Vec3;

/// Most triangles in a leaf of the tree.
pub const LEAF_SIZE: usize = 4;

/// Deepest tree the traversal stack holds: a median split halves the triangles, so 64 levels
/// cover 2^64 leaves.
const MAX_DEPTH: usize = 64;

/// An axis-aligned box (lo, hi) \[m\].
#[derive(Debug, Clone, Copy, PartialEq)]
struct Aabb {
    lo: Vec3,
    hi: Vec3,
}

impl Aabb {
    const EMPTY: Aabb = Aabb {
        lo: [f64::INFINITY; 3],
        hi: [f64::NEG_INFINITY; 3],
    };

    fn grow(&mut self, p: Vec3) {
        for k in 0..3 {
            self.lo[k] = self.lo[k].min(p[k]);
            self.hi[k] = self.hi[k].max(p[k]);
        }
    }

    fn merge(&mut self, b: &Aabb) {
        self.grow(b.lo);
        self.grow(b.hi);
    }

    /// Euclidean distance between this box grown by `margin` and the box (lo, hi) (0 if they meet).
    fn distance_to(&self, margin: f64, lo: Vec3, hi: Vec3) -> f64 {
        let mut s = 0.0;
        for k in 0..3 {
            let gap = (lo[k] - (self.hi[k] + margin))
                .max((self.lo[k] - margin) - hi[k])
                .max(0.0);
            s += gap * gap;
        }
        s.sqrt()
    }

    /// True if this box grown by `margin` meets the box (lo, hi).
    fn meets(&self, margin: f64, lo: Vec3, hi: Vec3) -> bool {
        (0..3).all(|k| self.hi[k] + margin >= lo[k] && self.lo[k] - margin <= hi[k])
    }
}

/// A node: its box and either two children (`left`, `left + 1`... stored as indices) or a leaf
/// range of `order`.
#[derive(Debug, Clone, PartialEq)]
struct Node {
    bounds: Aabb,
    /// Leaf: (start, end) in `order`; inner: (left child, right child).
    a: u32,
    b: u32,
    leaf: bool,
}

/// The bounding-volume tree of a surface's triangles in their reference configuration (module
/// documentation).
#[derive(Debug, Clone, PartialEq)]
pub struct TriangleTree {
    nodes: Vec<Node>,
    /// Triangle indices, leaf ranges contiguous.
    order: Vec<u32>,
    /// Reference positions X (3s) \[m\].
    reference: Vec<f64>,
    /// Each triangle's reference box.
    boxes: Vec<Aabb>,
}

impl TriangleTree {
    /// The tree of `triangles` (surface-local node indices < s) at reference positions
    /// `reference` (3s) \[m\]. Indices are checked by the caller (`SurfaceTopology::new`).
    pub fn new(reference: &[f64], triangles: &[[usize; 3]]) -> Self {
        let p = |a: usize| [reference[3 * a], reference[3 * a + 1], reference[3 * a + 2]];
        let boxes: Vec<Aabb> = triangles
            .iter()
            .map(|t| {
                let mut b = Aabb::EMPTY;
                t.iter().for_each(|&a| b.grow(p(a)));
                b
            })
            .collect();
        let mut tree = TriangleTree {
            nodes: Vec::with_capacity(2 * triangles.len() / LEAF_SIZE + 1),
            order: (0..triangles.len() as u32).collect(),
            reference: reference.to_vec(),
            boxes,
        };
        if !triangles.is_empty() {
            tree.split(0, triangles.len(), 0);
        }
        tree
    }

    /// Builds the node of `order[start..end]` and its subtree; returns its index.
    fn split(&mut self, start: usize, end: usize, depth: usize) -> usize {
        let mut bounds = Aabb::EMPTY;
        let mut centres = Aabb::EMPTY;
        for &t in &self.order[start..end] {
            let b = self.boxes[t as usize];
            bounds.merge(&b);
            centres.grow(centre(&b));
        }
        let id = self.nodes.len();
        self.nodes.push(Node {
            bounds,
            a: start as u32,
            b: end as u32,
            leaf: true,
        });
        if end - start <= LEAF_SIZE || depth + 1 >= MAX_DEPTH {
            return id;
        }
        let axis = (0..3)
            .max_by(|&i, &j| (centres.hi[i] - centres.lo[i]).total_cmp(&(centres.hi[j] - centres.lo[j])))
            .unwrap_or(0);
        let mid = start + (end - start) / 2;
        let boxes = &self.boxes;
        // total_cmp, then the index: a deterministic split whatever the coordinates
        self.order[start..end].select_nth_unstable_by(mid - start, |&s, &t| {
            centre(&boxes[s as usize])[axis]
                .total_cmp(&centre(&boxes[t as usize])[axis])
                .then(s.cmp(&t))
        });
        let left = self.split(start, mid, depth + 1);
        let right = self.split(mid, end, depth + 1);
        self.nodes[id] = Node {
            bounds,
            a: left as u32,
            b: right as u32,
            leaf: false,
        };
        id
    }

    /// delta = max_a |x_a - X_a| \[m\] of the deformed positions `x` (3s) from the reference
    /// (infinite for a non-finite or wrongly sized `x`, which then makes every query return all
    /// triangles: the narrow phase sees what a brute-force loop sees).
    pub fn max_displacement(&self, x: &[f64]) -> f64 {
        if x.len() != self.reference.len() {
            return f64::INFINITY;
        }
        let mut m2: f64 = 0.0;
        for (p, q) in x.chunks_exact(3).zip(self.reference.chunks_exact(3)) {
            let d = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
            // NaN compares false: keep it as infinity (conservative)
            m2 = if d.is_nan() { f64::INFINITY } else { m2.max(d) };
        }
        m2.sqrt()
    }

    /// Appends to `out` (cleared first), in ascending order, every triangle whose reference box
    /// grown by `delta` meets the box (lo - reach, hi + reach): a superset of the deformed
    /// triangles whose own box meets it (module documentation).
    pub fn overlapping(&self, lo: Vec3, hi: Vec3, reach: f64, delta: f64, out: &mut Vec<usize>) {
        out.clear();
        if self.nodes.is_empty() {
            return;
        }
        let margin = reach + delta;
        if !margin.is_finite() {
            out.extend(0..self.order.len());
            return;
        }
        let mut stack = [0u32; MAX_DEPTH + 1];
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let node = &self.nodes[stack[top] as usize];
            if !node.bounds.meets(margin, lo, hi) {
                continue;
            }
            if node.leaf {
                for &t in &self.order[node.a as usize..node.b as usize] {
                    if self.boxes[t as usize].meets(margin, lo, hi) {
                        out.push(t as usize);
                    }
                }
            } else {
                stack[top] = node.b;
                stack[top + 1] = node.a;
                top += 2;
            }
        }
        out.sort_unstable();
    }

    /// The triangle k minimising `dist(k)` (the narrow-phase distance of the tool axis, whose box
    /// is (lo, hi), to deformed triangle k), and that distance: branch and bound over the grown
    /// boxes, nearer child first; equal distances go to the lowest index, as in a forward loop
    /// with a strict `<`. None for an empty surface, or when every distance is NaN.
    pub fn nearest(&self, lo: Vec3, hi: Vec3, delta: f64, mut dist: impl FnMut(usize) -> f64) -> Option<(usize, f64)> {
        if self.nodes.is_empty() {
            return None;
        }
        let margin = if delta.is_finite() { delta } else { f64::INFINITY };
        let mut best: Option<(usize, f64)> = None;
        let better = |k: usize, d: f64, best: &Option<(usize, f64)>| match best {
            None => !d.is_nan(),
            Some((kb, db)) => d < *db || (d == *db && k < *kb),
        };
        let mut stack = [(0u32, 0.0f64); MAX_DEPTH + 1];
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let (id, bound) = stack[top];
            // a node strictly farther than the best cannot hold a better (or tying) triangle
            if best.is_some_and(|(_, db)| bound > db) {
                continue;
            }
            let node = &self.nodes[id as usize];
            if node.leaf {
                for &t in &self.order[node.a as usize..node.b as usize] {
                    let k = t as usize;
                    if best.is_some_and(|(_, db)| self.boxes[k].distance_to(margin, lo, hi) > db) {
                        continue;
                    }
                    let d = dist(k);
                    if better(k, d, &best) {
                        best = Some((k, d));
                    }
                }
            } else {
                let (l, r) = (node.a, node.b);
                let dl = self.nodes[l as usize].bounds.distance_to(margin, lo, hi);
                let dr = self.nodes[r as usize].bounds.distance_to(margin, lo, hi);
                // push the farther first, so the nearer is visited first
                let (first, second) = if dl <= dr {
                    ((l, dl), (r, dr))
                } else {
                    ((r, dr), (l, dl))
                };
                stack[top] = second;
                stack[top + 1] = first;
                top += 2;
            }
        }
        best
    }
}

fn centre(b: &Aabb) -> Vec3 {
    [
        0.5 * (b.lo[0] + b.hi[0]),
        0.5 * (b.lo[1] + b.hi[1]),
        0.5 * (b.lo[2] + b.hi[2]),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::contact::geometry::{closest_point_on_triangle, norm, sub};

    /// A wavy sheet of 2 n^2 triangles over [0, 1]^2 and its vertices moved by a smooth field of
    /// amplitude `amp` (deterministic pseudo-random phases).
    fn sheet(n: usize, amp: f64) -> (Vec<f64>, Vec<f64>, Vec<[usize; 3]>) {
        let m = n + 1;
        let mut x0 = Vec::new();
        let mut x = Vec::new();
        for j in 0..m {
            for i in 0..m {
                let (u, v) = (i as f64 / n as f64, j as f64 / n as f64);
                let z = 0.05 * (7.0 * u).sin() * (5.0 * v).cos();
                x0.extend([u, v, z]);
                x.extend([
                    u + amp * (3.1 * v + 0.3).sin(),
                    v + amp * (2.3 * u + 1.1).cos(),
                    z + amp * (4.7 * u * v).sin(),
                ]);
            }
        }
        let mut tris = Vec::new();
        for j in 0..n {
            for i in 0..n {
                let a = j * m + i;
                tris.push([a, a + 1, a + m + 1]);
                tris.push([a, a + m + 1, a + m]);
            }
        }
        (x0, x, tris)
    }

    fn verts(x: &[f64], t: [usize; 3]) -> [Vec3; 3] {
        let p = |a: usize| [x[3 * a], x[3 * a + 1], x[3 * a + 2]];
        [p(t[0]), p(t[1]), p(t[2])]
    }

    fn tri_box(v: &[Vec3; 3]) -> (Vec3, Vec3) {
        let mut b = Aabb::EMPTY;
        v.iter().for_each(|&p| b.grow(p));
        (b.lo, b.hi)
    }

    #[test]
    fn overlapping_holds_every_deformed_triangle_that_a_brute_force_box_test_accepts() {
        let (x0, x, tris) = sheet(24, 0.03);
        let tree = TriangleTree::new(&x0, &tris);
        let delta = tree.max_displacement(&x);
        assert!(delta > 0.02 && delta < 0.07, "{delta}");
        let mut out = Vec::new();
        for (c, reach) in [
            ([0.3, 0.6, 0.1], 0.006),
            ([0.9, 0.1, -0.05], 0.02),
            ([0.5, 0.5, 0.5], 0.01),
        ] {
            tree.overlapping(c, c, reach, delta, &mut out);
            let brute: Vec<usize> = (0..tris.len())
                .filter(|&k| {
                    let (lo, hi) = tri_box(&verts(&x, tris[k]));
                    (0..3).all(|i| hi[i] >= c[i] - reach && lo[i] <= c[i] + reach)
                })
                .collect();
            assert!(
                brute.iter().all(|k| out.binary_search(k).is_ok()),
                "{c:?}: a touching triangle was missed"
            );
            assert!(out.windows(2).all(|w| w[0] < w[1]));
            // a broad phase: far fewer than all triangles near the sheet (none above it)
            assert!(out.len() < tris.len() / 4, "{} of {}", out.len(), tris.len());
        }
        // a non-finite position makes delta infinite: every triangle
        let mut bad = x.clone();
        bad[7] = f64::NAN;
        let d = tree.max_displacement(&bad);
        assert!(d.is_infinite());
        tree.overlapping([0.0; 3], [0.0; 3], 0.0, d, &mut out);
        assert_eq!(out.len(), tris.len());
    }

    #[test]
    fn the_contact_with_the_broad_phase_is_the_brute_force_contact() {
        use crate::contact::{Proxy, SurfaceContact, SurfaceTopology, Tool};
        // on an open wavy sheet: the same elements, weights and signed distance
        // (bit for bit) with and without the tree, above, at and below the deformed surface
        let (x0, x, tris) = sheet(16, 0.01);
        let plain = SurfaceTopology::new(x0.len() / 3, &tris);
        let fast = SurfaceTopology::new(x0.len() / 3, &tris).with_reference(&x0);
        assert!(fast.tree().is_some() && plain.tree().is_none());
        let mut tested = 0;
        for (i, j) in [(3, 4), (8, 8), (12, 5), (15, 15)] {
            let a = i * 17 + j;
            let p = [x[3 * a], x[3 * a + 1], x[3 * a + 2]];
            for dz in [0.01, 0.003, 0.0, -0.002, -0.01] {
                let c = [p[0] + 0.001, p[1] - 0.0007, p[2] + dz];
                for tool in [
                    Tool::sphere(c, 0.006),
                    Tool::capsule(c, [c[0] + 0.02, c[1], c[2] + 0.01], 0.004).unwrap(),
                ] {
                    let (mut f, mut b) = (SurfaceContact::default(), SurfaceContact::default());
                    let (mut pf, mut pb) = (Proxy::default(), Proxy::default());
                    let gf = f.freeze_tracked(&tool, 100.0, &x, &fast, None, Some(&mut pf));
                    let gb = b.freeze_tracked(&tool, 100.0, &x, &plain, None, Some(&mut pb));
                    assert_eq!((gf, pf), (gb, pb), "{c:?}");
                    assert_eq!(f, b, "{c:?}");
                    tested += usize::from(!f.is_empty());
                }
            }
        }
        assert!(tested >= 20, "{tested} poses in contact");
    }

    #[test]
    fn nearest_is_the_brute_force_closest_triangle_with_the_same_tie_break() {
        let (x0, x, tris) = sheet(20, 0.02);
        let tree = TriangleTree::new(&x0, &tris);
        let delta = tree.max_displacement(&x);
        for p in [
            [0.31, 0.62, 0.04],
            [0.5, 0.5, 0.4],
            [-0.3, 1.4, 0.0],
            [0.77, 0.05, -0.02],
        ] {
            let dist = |k: usize| {
                let v = verts(&x, tris[k]);
                norm(sub(p, closest_point_on_triangle(p, &v).at(&v)))
            };
            let mut evaluated = 0;
            let got = tree
                .nearest(p, p, delta, |k| {
                    evaluated += 1;
                    dist(k)
                })
                .unwrap();
            let mut want = (0, f64::INFINITY);
            for k in 0..tris.len() {
                let d = dist(k);
                if d < want.1 {
                    want = (k, d);
                }
            }
            assert_eq!(got, want, "{p:?}");
            if p[2].abs() < 0.1 {
                assert!(
                    evaluated < tris.len() / 4,
                    "{p:?}: {evaluated} of {} evaluated",
                    tris.len()
                );
            }
        }
        // a shared vertex: several triangles at the same distance, the lowest index wins
        let p = [0.5, 0.5, 1.0];
        let (x0, _, tris) = sheet(2, 0.0);
        let flat: Vec<f64> = x0.chunks(3).flat_map(|q| [q[0], q[1], 0.0]).collect();
        let tree = TriangleTree::new(&flat, &tris);
        let dist = |k: usize| {
            let v = verts(&flat, tris[k]);
            norm(sub(p, closest_point_on_triangle(p, &v).at(&v)))
        };
        let (k, d) = tree.nearest(p, p, 0.0, dist).unwrap();
        let first = (0..tris.len()).find(|&t| dist(t) == d).unwrap();
        assert_eq!(k, first);
        assert!(TriangleTree::new(&[], &[]).nearest(p, p, 0.0, |_| 0.0).is_none());
    }
}
