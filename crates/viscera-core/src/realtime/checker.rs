//! The error check beside the loop: a companion thread (never the loop or the haptic thread)
//! that takes the latest published state, runs the Newton-step error estimate
//! ([`crate::rom::ErrorCheck`]) on it a few times per second, and publishes the reading through a
//! lock-free triple buffer that the loop reads at the start of its next step (wait-free: the loop
//! never waits for a check, it only copies the latest finished reading).
//!
//! A reading refers to one state (its step counter and simulated time). The loop flags
//! MODEL_UNCERTAIN while the latest reading is over its threshold: the flag stays set until a
//! reading under it arrives, and readings always refer to newer states than the one before
//! (the companion skips a state it has already checked). A state without the probe in contact
//! is not judged: the elastic check cannot see the organ's own creep recovery after the tool
//! lifts (rom/error_check.rs: a bias of the order of 1 - g(t) on held states), so such a reading
//! says `contact = false` with estimate 0, which clears the flag.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::buffer::{Reader, Writer};
use super::online::LoopModel;
use super::runner::Snapshot;
use crate::contact::Probe;
use crate::error::{Error, Result};
use crate::rom::{CheckLoads, ErrorCheck};

/// Highest check rate the loop accepts \[Hz\]: a check costs milliseconds at least.
pub const MAX_CHECK_RATE_HZ: f64 = 1000.0;

/// How long the companion sleeps when the loop has published nothing new.
const IDLE_POLL: Duration = Duration::from_millis(1);

/// Which online error indicator the loop reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ErrorIndicator {
    /// None: the model carries no indicator and no check is attached.
    #[default]
    None,
    /// The reduced model's coverage of its training design ([`crate::rom::Coverage`]), computed
    /// in each step: the fallback when no error check can be built.
    Coverage,
    /// The Newton-step error estimate on the full model, run asynchronously beside the loop.
    NewtonCheck,
}

impl ErrorIndicator {
    /// "none", "coverage" or "newton_check".
    pub fn name(&self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Coverage => "coverage",
            Self::NewtonCheck => "newton_check",
        }
    }
}

/// One finished error check, as the companion publishes it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CheckReading {
    /// Relative field error estimate e = |delta| / |u + delta| of the state (0 when the probe
    /// was not in contact; infinite when the check failed).
    pub relative: f64,
    /// The threshold it is compared with.
    pub threshold: f64,
    /// True if `relative` > `threshold` (or the check failed): the state should not be trusted.
    pub over: bool,
    /// True if the check could not be evaluated (e.g. an inverted element: far outside what
    /// the model can represent); counted as over the threshold.
    pub failed: bool,
    /// True if the probe was in contact in the state checked.
    pub contact: bool,
    /// Step counter of the state checked.
    pub state_seq: u64,
    /// Simulated time of the state checked \[s\].
    pub state_time: f64,
    /// The loop's contact episode of the state (incremented each time a contact begins).
    pub(crate) episode: u64,
    /// The loop's reset generation of the state (readings of an older generation are ignored).
    pub(crate) generation: u64,
}

/// What the loop's snapshot says of the check.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CheckStatus {
    /// The latest reading since the last reset (None: no check has finished yet).
    pub reading: Option<CheckReading>,
    /// The probe is in contact and no check of a state of this contact has finished yet.
    pub pending: bool,
    /// Simulated time since the state the reading refers to \[s\] (the loop's time is wall time).
    pub age_s: f64,
}

/// The counters of the companion.
#[derive(Debug, Default)]
pub(crate) struct CheckCounters {
    pub(crate) checks: AtomicU64,
    pub(crate) failures: AtomicU64,
}

/// What the companion thread needs.
pub(crate) struct CheckerSetup {
    pub(crate) check: Arc<ErrorCheck>,
    /// The loop's reduced or patched model (u of a snapshot: `LoopModel::displacement_of`).
    pub(crate) runtime: LoopModel,
    pub(crate) threshold: f64,
    pub(crate) max_rate_hz: f64,
}

/// The companion: ready (with its writer) or running.
pub(crate) enum Checker {
    Ready(Box<CheckerSetup>, Writer<CheckReading>),
    Running(JoinHandle<(Box<CheckerSetup>, Writer<CheckReading>)>, Arc<AtomicBool>),
    Gone,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// Checks the check against the runtime's node count `n_nodes` and the settings.
pub(crate) fn validate(check: &ErrorCheck, n_nodes: usize, threshold: f64, max_rate_hz: f64) -> Result<()> {
    if check.model().n_dofs() != 3 * n_nodes {
        return Err(Error::Parameter(format!(
            "the error check's model has {} nodes but the reduced runtime has {}: build the check from the \
             reduced model's own full model",
            check.model().n_dofs() / 3,
            n_nodes
        )));
    }
    if !(threshold.is_finite() && threshold > 0.0) {
        return Err(Error::Parameter(format!(
            "error threshold = {threshold} must be a positive finite relative error (e.g. 0.05)"
        )));
    }
    if !(max_rate_hz.is_finite() && max_rate_hz > 0.0 && max_rate_hz <= MAX_CHECK_RATE_HZ) {
        return Err(Error::Parameter(format!(
            "error_check_rate_hz = {max_rate_hz} must lie in (0, {MAX_CHECK_RATE_HZ}] checks per second (e.g. 10)"
        )));
    }
    Ok(())
}

impl Checker {
    /// Starts the companion thread if it is ready (no-op otherwise).
    pub(crate) fn start(
        &mut self,
        snapshots: Arc<Mutex<Reader<Snapshot>>>,
        counters: Arc<CheckCounters>,
    ) -> Result<()> {
        let (setup, writer) = match std::mem::replace(self, Checker::Gone) {
            Checker::Ready(s, w) => (s, w),
            other => {
                *self = other;
                return Ok(());
            }
        };
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let handle = std::thread::Builder::new()
            .name("viscera-check".into())
            .spawn(move || run(setup, writer, &snapshots, &flag, &counters))
            .map_err(|e| Error::Io(format!("cannot start the error-check thread: {e}")))?;
        *self = Checker::Running(handle, stop);
        Ok(())
    }

    /// Stops the companion (after the check under way, if any) and keeps it ready for a restart.
    pub(crate) fn stop(&mut self) {
        if let Checker::Running(handle, stop) = std::mem::replace(self, Checker::Gone) {
            stop.store(true, Ordering::Relaxed);
            if let Ok((s, w)) = handle.join() {
                *self = Checker::Ready(s, w);
            }
        }
    }
}

/// The companion's body: latest snapshot => u = V xi (of the snapshot's active patch for a
/// patched model) => estimate => published reading.
fn run(
    setup: Box<CheckerSetup>,
    mut out: Writer<CheckReading>,
    snapshots: &Mutex<Reader<Snapshot>>,
    stop: &AtomicBool,
    counters: &CheckCounters,
) -> (Box<CheckerSetup>, Writer<CheckReading>) {
    let period = Duration::from_secs_f64(1.0 / setup.max_rate_hz);
    let mut xi = Vec::with_capacity(setup.runtime.xi_len().unwrap_or(0));
    let mut u = vec![0.0; 3 * setup.runtime.n_nodes()];
    let mut last: Option<(u64, u64)> = None;
    while !stop.load(Ordering::Relaxed) {
        let begin = Instant::now();
        // Copy the little the check needs (the API shares this reader; the loop never locks it).
        let (seq, time, probe, episode, generation, patch) = {
            let mut reader = lock(snapshots);
            let s = reader.read();
            xi.clear();
            xi.extend_from_slice(&s.xi);
            (s.seq, s.time, s.applied_probe, s.contact_episode, s.generation, s.patch)
        };
        if seq == 0 || last == Some((generation, seq)) {
            std::thread::sleep(IDLE_POLL);
            continue;
        }
        last = Some((generation, seq));
        let reading = check_state(&setup, patch, &xi, &mut u, probe, time);
        counters.checks.fetch_add(1, Ordering::Relaxed);
        if reading.failed {
            counters.failures.fetch_add(1, Ordering::Relaxed);
        }
        *out.back_mut() = CheckReading {
            state_seq: seq,
            state_time: time,
            episode,
            generation,
            ..reading
        };
        out.publish();
        // At most `max_rate_hz`: sleep out the rest of the period (in short naps, to stop soon).
        while !stop.load(Ordering::Relaxed) {
            let left = period.saturating_sub(begin.elapsed());
            if left.is_zero() {
                break;
            }
            std::thread::sleep(left.min(Duration::from_millis(20)));
        }
    }
    (setup, out)
}

/// The reading of one state (without its identity fields).
fn check_state(
    setup: &CheckerSetup,
    patch: Option<usize>,
    xi: &[f64],
    u: &mut [f64],
    probe: Option<Probe>,
    time: f64,
) -> CheckReading {
    let threshold = setup.threshold;
    let nothing = CheckReading {
        threshold,
        ..Default::default()
    };
    let Some(probe) = probe else {
        return nothing;
    };
    let failed = CheckReading {
        relative: f64::INFINITY,
        threshold,
        over: true,
        failed: true,
        contact: true,
        ..Default::default()
    };
    if setup.runtime.displacement_of(patch, xi, u).is_err() {
        return failed;
    }
    let loads = CheckLoads {
        probe: Some(probe),
        nodal_forces: None,
        time,
    };
    match setup.check.estimate(u, &loads) {
        Ok(e) if e.contacts == 0 => nothing,
        Ok(e) if e.relative.is_finite() => CheckReading {
            relative: e.relative,
            threshold,
            over: e.relative > threshold,
            contact: true,
            ..Default::default()
        },
        _ => failed,
    }
}
