//! The footprint of a tool on the surface, for the default penalty stiffness of the runtimes:
//! a uniform pressure over the disc of the tool's radius a around a surface node, in the node's
//! tangent plane, carried to the nodes as the contact carries its forces (barycentric weights of
//! the closest surface point), and the patch stiffness it gives.
//!
//! With w_j the share of node j (sum 1) and n the node's pseudo-normal, the unit load is
//! f_j = w_j n; its work-conjugate displacement is the footprint's mean normal displacement
//! u_bar = sum_j w_j n . u_j, so with C the model's compliance (K^{-1} of the initial tangent)
//!
//! ```text
//! k_patch = 1 / (f^T C f)                   [N/m]
//! ```
//!
//! is the stiffness of the organ's surface under the tool's footprint: the force per metre of
//! indentation of a tool of radius a pressed flat on it (for a half-space of modulus
//! E* = E / (1 - nu^2), about 1.7 E* a; the rigid flat punch gives 2 E* a, Johnson 1985, 3.3).
//! The penalty in series with the organ then takes the share k_patch / k of the indentation.

use super::geometry::{add, closest_point_on_triangle, cross, dot, norm, scale, sub, Feature, SurfaceTopology, Vec3};

/// Rings of the disc's midpoint quadrature (the k-th at radius (k + 1/2) a / RINGS, with about
/// 2 pi (k + 1/2) points, each carrying its ring's area share).
const RINGS: usize = 5;

/// The footprint of a disc of radius `radius` [m] around surface node `node` at positions `x`
/// (3s): (the node's pseudo-normal n, the shares (node j, w_j) of a uniform pressure on it, sum 1).
/// None if the node is on no triangle.
pub fn footprint(x: &[f64], topo: &SurfaceTopology, node: usize, radius: f64) -> Option<(Vec3, Vec<(usize, f64)>)> {
    let tris = topo.triangles();
    let p = [x[3 * node], x[3 * node + 1], x[3 * node + 2]];
    let (k0, corner) = tris
        .iter()
        .enumerate()
        .find_map(|(k, t)| t.iter().position(|&a| a == node).map(|i| (k, i)))?;
    let n = topo.pseudo_normal(x, k0, Feature::Vertex(corner));
    // Tangent basis (t1, t2) of the plane through the node normal to n.
    let helper = if n[0].abs() < 0.9 {
        [1.0, 0.0, 0.0]
    } else {
        [0.0, 1.0, 0.0]
    };
    let t1 = {
        let c = cross(n, helper);
        scale(c, 1.0 / norm(c))
    };
    let t2 = cross(n, t1);
    // Triangles near the disc (box test), so the projection below scans few.
    let reach = 2.0 * radius;
    let near: Vec<usize> = (0..tris.len())
        .filter(|&k| {
            let v = topo.vertices(x, k);
            (0..3).all(|d| {
                let lo = v[0][d].min(v[1][d]).min(v[2][d]);
                let hi = v[0][d].max(v[1][d]).max(v[2][d]);
                hi >= p[d] - reach && lo <= p[d] + reach
            })
        })
        .collect();
    let mut shares: Vec<(usize, f64)> = Vec::new();
    let mut add_share = |a: usize, w: f64| match shares.iter_mut().find(|(b, _)| *b == a) {
        Some(s) => s.1 += w,
        None => shares.push((a, w)),
    };
    for ring in 0..RINGS {
        let rho = (ring as f64 + 0.5) * radius / RINGS as f64;
        let count = ((2.0 * std::f64::consts::PI * (ring as f64 + 0.5)).round() as usize).max(1);
        // The ring's area 2 pi rho (a / RINGS), shared by its points.
        let w = 2.0 * std::f64::consts::PI * rho * (radius / RINGS as f64) / count as f64;
        for m in 0..count {
            let th = 2.0 * std::f64::consts::PI * (m as f64 + 0.5 * ring as f64) / count as f64;
            let q = add(p, add(scale(t1, rho * th.cos()), scale(t2, rho * th.sin())));
            // The surface point under q: the closest over the nearby triangles.
            let mut best = (f64::INFINITY, 0, [0.0; 3]);
            for &k in &near {
                let v = topo.vertices(x, k);
                let tp = closest_point_on_triangle(q, &v);
                let d = sub(tp.at(&v), q);
                let d2 = dot(d, d);
                if d2 < best.0 {
                    best = (d2, k, tp.bary);
                }
            }
            if best.0.is_finite() {
                for (&a, &b) in tris[best.1].iter().zip(&best.2) {
                    if b > 0.0 {
                        add_share(a, w * b);
                    }
                }
            }
        }
    }
    let total: f64 = shares.iter().map(|s| s.1).sum();
    if !(total > 0.0) {
        return None;
    }
    for s in &mut shares {
        s.1 /= total;
    }
    Some((n, shares))
}

/// Up to `count` surface nodes spread evenly over `0..s` among those `movable` says can move:
/// where the default stiffness samples the patch stiffness.
pub fn sample_nodes(s: usize, count: usize, movable: impl Fn(usize) -> bool) -> Vec<usize> {
    let candidates: Vec<usize> = (0..s).filter(|&i| movable(i)).collect();
    let m = count.min(candidates.len());
    (0..m).map(|j| candidates[j * candidates.len() / m]).collect()
}
