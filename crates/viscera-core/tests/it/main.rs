//! Integration tests, one binary; modules mirror `src/`.

mod common;

mod analysis;
mod element;
mod interaction;
mod locking;
mod material;
mod mesh;
mod viscous;
mod realtime;
