//! Element kernels: what one tetrahedron contributes to energy, internal force and tangent.

pub(crate) mod tet4;
pub(crate) mod volume;

/// Which tetrahedral formulation the model assembles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ElementKind {
    /// Plain linear tetrahedron (constant strain): the volumetric energy U(J) is evaluated with
    /// each element's own J. Locks for nearly incompressible materials.
    Tet4,
    /// Average-nodal-pressure tetrahedron (Bonet & Burton 1998; NiftySim's T4ANP): the volumetric
    /// energy is sum_a V_a U(J_a) with nodal volume ratios J_a = v_a / V_a, v_a = sum_{e∋a} v_e/4.
    /// One volume constraint per node instead of per element removes volumetric locking; the
    /// energy form keeps the consistent tangent symmetric (its stencil reaches node patches).
    Tet4Anp,
}

impl ElementKind {
    /// The recommended element for a material: T4ANP when nearly incompressible, else T4.
    pub fn default_for(nearly_incompressible: bool) -> Self {
        if nearly_incompressible {
            ElementKind::Tet4Anp
        } else {
            ElementKind::Tet4
        }
    }
}
