//! The reduced model beside the full one: when the loop steps the full model (a step of tens of
//! milliseconds to seconds), a reduced model of the same organ is stepped on its own thread at a
//! haptic rate from the same probe commands, and the haptic server sends its force, corrected
//! toward the full model's last force ([`super::force_correction`]: continuous, no jump when a
//! full step lands), flagged FROM_REDUCED (and FALLBACK while the full step is busy), rather than
//! the full model's piecewise-constant force held between its steps (HELD). Its forces go out
//! through two triple buffers: one for the haptic server, one for the API's snapshots; neither
//! side ever waits for the other.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::buffer::{triple_buffer, Reader, Writer};
use super::force_correction::ForceCorrection;
use super::haptics::HELD_AFTER;
use super::online::{LoopModel, LoopState};
use super::runner::{limit_speed, probe_on_axis, step_or_rest, wait_until, ForceSample, ProbeInput, Shared, ToolAxis};
use super::switch_blend::SwitchBlend;
use crate::error::{Error, Result};

/// Spin before each fallback slot [s], as the loop's default.
const SPIN: Duration = Duration::from_micros(200);

/// What the fallback thread owns.
struct FallbackCore {
    runtime: LoopModel,
    state: LoopState,
    input: Reader<ProbeInput>,
    server: Writer<ForceSample>,
    api: Writer<ForceSample>,
    stiffness: f64,
    max_speed: f64,
    applied: Option<ToolAxis>,
    seq: u64,
    period: Duration,
    /// The reduced force's correction toward the full model's (`force_correction`).
    correction: ForceCorrection,
    /// A patched model's force across its switches (`switch_blend`), before the correction, and
    /// its switch count after the last step.
    blend: SwitchBlend,
    switches: u64,
}

enum Thread {
    Ready(Box<FallbackCore>),
    Running(JoinHandle<Box<FallbackCore>>, Arc<AtomicBool>),
    Gone,
}

/// The reduced fallback of a full-model loop (see the module documentation).
pub(crate) struct Fallback {
    thread: Thread,
    server_reader: Option<Reader<ForceSample>>,
    api_reader: Reader<ForceSample>,
    reset: Arc<AtomicBool>,
}

impl Fallback {
    pub(crate) fn new(
        runtime: LoopModel,
        input: Reader<ProbeInput>,
        stiffness: f64,
        max_speed: f64,
        rate_hz: f64,
    ) -> Self {
        let (sw, sr) = triple_buffer(ForceSample::default());
        let (aw, ar) = triple_buffer(ForceSample::default());
        let core = FallbackCore {
            state: runtime.new_state(),
            runtime,
            input,
            server: sw,
            api: aw,
            stiffness,
            max_speed,
            applied: None,
            seq: 0,
            period: Duration::from_secs_f64(1.0 / rate_hz),
            correction: ForceCorrection::default(),
            blend: SwitchBlend::default(),
            switches: 0,
        };
        Self {
            thread: Thread::Ready(Box::new(core)),
            server_reader: Some(sr),
            api_reader: ar,
            reset: Arc::new(AtomicBool::new(false)),
        }
    }

    /// The haptic server's reader (taken once).
    pub(crate) fn take_server_reader(&mut self) -> Option<Reader<ForceSample>> {
        self.server_reader.take()
    }

    /// The reduced model's latest force if it is fresh (published within [`HELD_AFTER`] of
    /// `now_ns`, on the loop's clock).
    pub(crate) fn fresh_force(&mut self, now_ns: u64) -> Option<ForceSample> {
        let f = *self.api_reader.read();
        (f.seq > 0 && now_ns.saturating_sub(f.published_ns) <= HELD_AFTER.as_nanos() as u64).then_some(f)
    }

    /// Puts the reduced model back at rest before its next step.
    pub(crate) fn request_reset(&self) {
        self.reset.store(true, Ordering::Relaxed);
    }

    /// Starts the thread (no-op if it runs).
    pub(crate) fn start(&mut self, shared: &Arc<Shared>) -> Result<()> {
        let core = match std::mem::replace(&mut self.thread, Thread::Gone) {
            Thread::Ready(core) => core,
            other => {
                self.thread = other;
                return Ok(());
            }
        };
        let stop = Arc::new(AtomicBool::new(false));
        let (flag, reset, shared) = (stop.clone(), self.reset.clone(), shared.clone());
        let handle = std::thread::Builder::new()
            .name("viscera-fallback".into())
            .spawn(move || run(core, &shared, &flag, &reset))
            .map_err(|e| Error::Io(format!("cannot start the reduced fallback thread: {e}")))?;
        self.thread = Thread::Running(handle, stop);
        Ok(())
    }

    /// Stops the thread and keeps the model for a restart.
    pub(crate) fn stop(&mut self) {
        if let Thread::Running(handle, stop) = std::mem::replace(&mut self.thread, Thread::Gone) {
            stop.store(true, Ordering::Relaxed);
            if let Ok(core) = handle.join() {
                self.thread = Thread::Ready(core);
            }
        }
    }
}

/// The fallback thread: fixed rate, skipping missed slots (no statistics: the loop's are the
/// full model's).
fn run(mut core: Box<FallbackCore>, shared: &Shared, stop: &AtomicBool, reset: &AtomicBool) -> Box<FallbackCore> {
    let period = core.period;
    let mut next = Instant::now();
    let mut last = next;
    while !stop.load(Ordering::Relaxed) {
        if reset.swap(false, Ordering::Relaxed) {
            core.runtime.reset(&mut core.state);
            core.applied = None;
            core.correction.reset();
            core.blend.reset();
            core.switches = 0;
        }
        wait_until(next, SPIN.min(period));
        let begin = Instant::now();
        let dt = (begin - last).as_secs_f64().max(1e-6);
        last = begin;
        core.step(shared, dt);
        next += period;
        let now = Instant::now();
        if next < now {
            next = now;
        }
    }
    core
}

impl FallbackCore {
    fn step(&mut self, shared: &Shared, dt: f64) {
        let input = *self.input.read();
        let (axis, pose_limited) = limit_speed(&input, self.applied, self.max_speed * dt);
        self.applied = axis;
        let probe = probe_on_axis(axis, input.radius, self.stiffness);
        let (out, _) = step_or_rest(&self.runtime, &mut self.state, probe.as_ref(), dt);
        let switches = LoopModel::patch(&self.state).map_or(0, |p| p.1);
        let sent = self.blend.update(out.probe_force, switches > self.switches, dt);
        self.switches = switches;
        // the full model's latest force (a copy; the loop only try-locks this cell)
        let full = *shared
            .latest_force
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let model = (full.seq > 0).then_some((full.seq, full.force, full.probe_active && full.contacts > 0));
        let force = self.correction.update(sent.force, model, dt);
        self.seq += 1;
        let sample = ForceSample {
            seq: self.seq,
            time: LoopModel::time(&self.state),
            force,
            contacts: out.contacts,
            pose_seq: input.pose_seq,
            probe_active: input.active,
            converged: out.converged,
            fallback: out.fallback,
            limited: out.force_limited || sent.limited,
            error_flag: out.error_flag,
            pose_limited,
            unchecked: false,
            blending: sent.blending,
            published_ns: shared.now_ns(),
        };
        *self.server.back_mut() = sample;
        self.server.publish();
        *self.api.back_mut() = sample;
        self.api.publish();
        self.runtime.finish_step(&mut self.state);
    }
}
