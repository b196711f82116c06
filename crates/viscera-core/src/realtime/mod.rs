//! The real-time runtime: a native thread stepping a reduced model at a fixed rate (or the full
//! model as fast as it goes, for side-by-side comparison), lock-free channels for probe input and
//! published snapshots, self-measurement, and the haptic UDP server. Beside the loop, on threads
//! of their own: the asynchronous error check of the reduced model's latest state
//! ([`RealtimeLoop::attach_error_check`], module `checker`) and, for the full model, a reduced
//! model whose force the server sends while a full step is busy
//! ([`RealtimeLoop::attach_fallback`], module `fallback`). A patched model's force is blended
//! across its patch switches (module `switch_blend`), so a device never feels a switch as a step.
//!
//! ```no_run
//! use std::sync::Arc;
//! use viscera_core::realtime::{LoopParams, RealtimeLoop};
//! # fn demo(runtime: Arc<viscera_core::rom::ReducedRuntime>) -> viscera_core::Result<()> {
//! let rt = RealtimeLoop::new(runtime, LoopParams::default())?; // 1 kHz, 6 mm probe
//! rt.start_udp("127.0.0.1:0")?;                                 // optional haptic server
//! rt.start()?;
//! rt.set_probe(Some([0.0, 0.0, 0.05]))?;
//! let force = rt.snapshot().probe_force;
//! println!("{force:?} N at {:.0} Hz", rt.stats().rate_hz);
//! rt.stop();
//! # Ok(()) }
//! ```

mod buffer;
mod checker;
mod fallback;
pub mod force_correction;
pub mod haptics;
mod online;
mod runner;
mod stats;
pub mod switch_blend;

pub use buffer::{triple_buffer, Reader, Writer};
pub use checker::{CheckReading, CheckStatus, ErrorIndicator, MAX_CHECK_RATE_HZ};
pub use haptics::{ForceMessage, HapticCounters, PoseMessage};
pub use online::LoopModel;
pub use runner::{ForceSource, LoopParams, ProbeInput, RealtimeLoop, Snapshot, MAX_RATE_HZ};
pub use stats::LoopStats;
pub use switch_blend::{BlendedForce, SwitchBlend, SWITCH_BLEND_TIME};
