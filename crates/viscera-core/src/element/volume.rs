//! Current volume of a tetrahedron and its first and second derivatives with respect to the
//! nodal positions, used by the average-nodal-pressure element.
//!
//! v = e1 · (e2 × e3) / 6 with e_i = x_i - x_0;  dv/dx_1 = (e2 × e3)/6, dv/dx_2 = (e3 × e1)/6,
//! dv/dx_3 = (e1 × e2)/6, dv/dx_0 = -(sum of the others). The Hessian has skew 3 x 3 blocks,
//! d^2 v / dx_1 dx_2 = -[e3]_x / 6 and cyclic permutations.

use super::tet4::{Mat12, Vec12};
use crate::mesh::tet_mesh::{cross, dot, sub};

/// Current volume v and its gradient dv/dx (node-major 12-vector).
#[inline]
pub(crate) fn volume_and_gradient(x: &[[f64; 3]; 4]) -> (f64, Vec12) {
    let e1 = sub(x[1], x[0]);
    let e2 = sub(x[2], x[0]);
    let e3 = sub(x[3], x[0]);
    let g1 = cross(e2, e3);
    let g2 = cross(e3, e1);
    let g3 = cross(e1, e2);
    let v = dot(e1, g1) / 6.0;
    let mut g = Vec12::zeros();
    for i in 0..3 {
        g[3 + i] = g1[i] / 6.0;
        g[6 + i] = g2[i] / 6.0;
        g[9 + i] = g3[i] / 6.0;
        g[i] = -(g1[i] + g2[i] + g3[i]) / 6.0;
    }
    (v, g)
}

/// Hessian d^2 v / dx^2 (12 x 12, symmetric).
pub(crate) fn volume_hessian(x: &[[f64; 3]; 4]) -> Mat12 {
    let e = [sub(x[1], x[0]), sub(x[2], x[0]), sub(x[3], x[0])];
    // He[a][b] = d^2 v / de_a de_b for a, b in 0..3 (edges), each a 3 x 3 block.
    let skew = |w: [f64; 3], s: f64| -> [[f64; 3]; 3] {
        [
            [0.0, -w[2] * s, w[1] * s],
            [w[2] * s, 0.0, -w[0] * s],
            [-w[1] * s, w[0] * s, 0.0],
        ]
    };
    let z = [[0.0; 3]; 3];
    let s = 1.0 / 6.0;
    let he = [
        [z, skew(e[2], -s), skew(e[1], s)],
        [skew(e[2], s), z, skew(e[0], -s)],
        [skew(e[1], -s), skew(e[0], s), z],
    ];
    let mut h = Mat12::zeros();
    // x-blocks from edge blocks: e_a = x_{a+1} - x_0.
    for a in 0..3 {
        for b in 0..3 {
            for i in 0..3 {
                for j in 0..3 {
                    let v = he[a][b][i][j];
                    h[(3 * (a + 1) + i, 3 * (b + 1) + j)] += v;
                    h[(i, 3 * (b + 1) + j)] -= v;
                    h[(3 * (a + 1) + i, j)] -= v;
                    h[(i, j)] += v;
                }
            }
        }
    }
    h
}
