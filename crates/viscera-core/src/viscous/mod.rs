//! Fung's quasi-linear viscoelasticity (QLV) with a Prony series, integrated with internal
//! variables (Simo 1987; Puso & Weiss 1998).

mod prony;

pub use prony::{Prony, LIVER_PRONY};
