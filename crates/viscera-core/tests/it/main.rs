//! Integration tests, one binary; modules mirror `src/`.
#![allow(clippy::needless_range_loop)] // index loops mirror the index notation of the formulas

mod common;

mod analysis;
mod bad_inputs;
mod capsule;
mod contact;
mod contact_block;
mod contact_rounds;
mod element;
mod interaction;
mod locking;
mod material;
mod mesh;
mod realtime;
mod rom_hyper;
mod viscous;
