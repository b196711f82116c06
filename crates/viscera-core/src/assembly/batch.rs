//! Element-batched tet4 kernel: [`LANES`] elements per vector, structure-of-arrays layout.
//!
//! The spatial-form kernel of `element::tet4` (laws in I1 and I3, see
//! `Tet4Geometry::spatial_force_and_tangent`) evaluated for four elements at once: every
//! quantity of one element becomes a `[f64; 4]` over the four elements of a batch, so each
//! arithmetic step of the scalar kernel is one AVX2 instruction for four elements. The order of
//! the floating-point operations of each lane is that of the scalar kernel (no fused
//! multiply-adds, no reassociation), so a lane gives the scalar kernel's numbers up to the
//! symmetric half: only the node blocks K_ab with b >= a are computed and K_ba is scattered
//! from their transposes (equal to rounding). The material law is called once per batch
//! (`Hyperelastic::energy_i1_i3_lanes`, `Hyperelastic::volumetric_lanes`).
//!
//! The batches of each assembly part are built once with the model: element indices in the
//! part's element order (so every matrix entry still receives its contributions in element
//! order), the shape-function gradients and reference volumes transposed to lanes.

use crate::element::tet4::Tet4Geometry;

/// Elements per batch (one AVX2 vector of f64).
pub(crate) const LANES: usize = 4;
/// One scalar per lane.
pub(crate) type Lanes = [f64; LANES];

/// Up to [`LANES`] consecutive elements of one assembly part, geometry in lanes.
#[derive(Debug, Clone)]
pub(crate) struct ElementBatch {
    /// Element indices; lanes past `len` repeat the first element (computed, never scattered).
    pub elems: [usize; LANES],
    /// Number of real elements (1..=LANES).
    pub len: usize,
    /// grad[a][k][l] = dN_a/dX_k of element elems[l] [1/m].
    pub grad: [[Lanes; 3]; 4],
    /// Reference volumes [m^3].
    pub vol0: Lanes,
    /// Whether the part owns every node of every element of the batch (no straddling element:
    /// the scatter then needs no ownership test).
    pub all_owned: bool,
}

/// The batches of every part, element order kept within each part; part p owns the nodes
/// `part_nodes[p]..part_nodes[p + 1]` of the elements `tets`.
pub(crate) fn batches_of(
    parts: &[Vec<usize>],
    part_nodes: &[usize],
    tets: &[[usize; 4]],
    geometry: &[Tet4Geometry],
) -> Vec<Vec<ElementBatch>> {
    parts
        .iter()
        .enumerate()
        .map(|(p, elems)| {
            let owned = |a: usize| a >= part_nodes[p] && a < part_nodes[p + 1];
            elems
                .chunks(LANES)
                .map(|chunk| {
                    let mut b = ElementBatch {
                        elems: [chunk[0]; LANES],
                        len: chunk.len(),
                        grad: [[[0.0; LANES]; 3]; 4],
                        vol0: [0.0; LANES],
                        all_owned: chunk.iter().all(|&e| tets[e].iter().all(|&a| owned(a))),
                    };
                    for l in 0..LANES {
                        let e = chunk[l.min(chunk.len() - 1)];
                        if l < chunk.len() {
                            b.elems[l] = e;
                        }
                        let e = b.elems[l];
                        let g = &geometry[e];
                        for a in 0..4 {
                            for k in 0..3 {
                                b.grad[a][k][l] = g.grad[a][k];
                            }
                        }
                        b.vol0[l] = g.vol0;
                    }
                    b
                })
                .collect()
        })
        .collect()
}
