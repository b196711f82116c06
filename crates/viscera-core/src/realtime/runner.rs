//! The loop: a native thread stepping a [`LoopModel`] (the reduced runtime or the full model) on
//! an absolute-deadline clock, fed and read through triple buffers so it never waits for Python,
//! rendering or the network.
//!
//! Schedule: slot k starts at t0 + k P (P = 1 / rate). The thread sleeps until shortly before the
//! slot (`LoopParams::spin`) and spins the rest, steps, publishes, and records the step time. A
//! step that ends after its slot's end is a deadline miss: it is counted (and logged at most once
//! per second), and the next step starts at the next slot boundary after the overrun, skipping the
//! missed slots rather than drifting; that step covers the skipped slots (its dt is their total),
//! so simulated time stays locked to wall time.
//!
//! Free-running (`rate_hz = 0`, for the full model, which cannot hold a haptic rate): no slots and
//! no deadlines; each step starts as soon as the last one ended (after yielding the core once)
//! and covers the wall time since the previous step's start, capped at the model's `max_dt`. The
//! achieved rate is reported; deadline misses stay zero because there are no deadlines. (A full
//! model can also be given a rate it reaches, e.g. 20 Hz, and its misses then count against it.)

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::buffer::{triple_buffer, Reader, Writer};
use super::checker::{self, CheckCounters, CheckReading, CheckStatus, Checker, CheckerSetup, ErrorIndicator};
use super::haptics::{bind_socket, HapticCounters, HapticServer, HELD_AFTER};
use super::online::{LoopModel, LoopState};
use super::stats::{LoopStats, StatsCell};
use super::switch_blend::SwitchBlend;
use crate::contact::{self, Probe, MAX_FORCE, MAX_PROBE_SPEED};
use crate::error::{Error, Result};
use crate::rom::StepOutput;
use crate::rom::{ErrorCheck, DEFAULT_ERROR_THRESHOLD};

/// Highest rate the loop accepts \[Hz\] (a 10 us period; above this the clock itself dominates).
pub const MAX_RATE_HZ: f64 = 100_000.0;

/// Loop settings; each field gives its default, range and unit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopParams {
    /// Step rate \[Hz\]. Default 1000, range (0, 100000], or 0 for free-running (as fast as the
    /// model goes, see the module documentation; never with real-time priority).
    pub rate_hz: f64,
    /// Probe sphere radius \[m\]. Default 0.006, range (0, [`MAX_PROBE_RADIUS`](contact::MAX_PROBE_RADIUS)] = (0, 0.025].
    pub probe_radius: f64,
    /// Largest force magnitude sent to haptic devices \[N\] (after `force_scale`; larger forces
    /// are scaled down to it, direction kept, and flagged). Default and upper bound
    /// [`MAX_FORCE`] (20 N); range (0, 20].
    pub max_force: f64,
    /// Largest probe speed the loop follows [m/s]: a commanded position farther than
    /// max_speed x dt from the applied one is approached at that speed (counted, flagged), so
    /// a jump of the device never jumps the force. Default [`MAX_PROBE_SPEED`] (1), range (0, 10].
    pub max_speed: f64,
    /// Penalty stiffness [N/m]; None uses the runtime's `default_contact_stiffness()`. Default None.
    pub contact_stiffness: Option<f64>,
    /// Factor applied to the probe force sent to haptic devices (not to the physics). Default 1,
    /// range finite.
    pub force_scale: f64,
    /// How long before each slot the thread stops sleeping and spins, absorbing the OS's sleep
    /// overshoot \[s\]. Default 200e-6, range [0, period].
    pub spin_s: f64,
    /// Print deadline misses to stderr (at most once per second). Default true.
    pub log_overruns: bool,
    /// Ask the OS for real-time scheduling of the loop thread (Linux SCHED_FIFO, priority 10),
    /// so that it is woken on time on a busy machine; silently stays at normal priority if not
    /// permitted (see `LoopStats::realtime_priority`). The thread sleeps between steps, so it
    /// takes only its step time plus `spin_s` of each period from its core. Default true.
    pub realtime_priority: bool,
    /// Threshold on the asynchronous error check's relative field error estimate, used when
    /// [`RealtimeLoop::attach_error_check`] is given none (the model's own calibrated threshold
    /// takes precedence). Default [`DEFAULT_ERROR_THRESHOLD`] (0.05), range (0, inf).
    pub error_threshold: f64,
    /// Most error checks per second the companion thread runs \[Hz\] (fewer if a check takes
    /// longer than 1 / rate). Default 10, range (0, 1000].
    pub error_check_rate_hz: f64,
}

impl Default for LoopParams {
    fn default() -> Self {
        Self {
            rate_hz: 1000.0,
            probe_radius: 0.006,
            max_force: MAX_FORCE,
            max_speed: MAX_PROBE_SPEED,
            contact_stiffness: None,
            force_scale: 1.0,
            spin_s: 200e-6,
            log_overruns: true,
            realtime_priority: true,
            error_threshold: DEFAULT_ERROR_THRESHOLD,
            error_check_rate_hz: 10.0,
        }
    }
}

impl LoopParams {
    /// Checks ranges.
    pub fn validate(&self) -> Result<()> {
        if !(self.rate_hz == 0.0 || (self.rate_hz.is_finite() && self.rate_hz > 0.0 && self.rate_hz <= MAX_RATE_HZ)) {
            return Err(Error::Parameter(format!(
                "rate_hz = {} must lie in (0, {MAX_RATE_HZ}] steps per second, or be 0 for free-running",
                self.rate_hz
            )));
        }
        check_radius(self.probe_radius)?;
        if !(self.max_force.is_finite() && self.max_force > 0.0 && self.max_force <= MAX_FORCE) {
            return Err(Error::Parameter(format!(
                "max_force = {} must lie in (0, {MAX_FORCE}] N (the protocol's bound; lower it for a weaker device)",
                self.max_force
            )));
        }
        if !(self.max_speed.is_finite() && self.max_speed > 0.0 && self.max_speed <= 10.0) {
            return Err(Error::Parameter(format!(
                "max_speed = {} must lie in (0, 10] m/s (e.g. 1)",
                self.max_speed
            )));
        }
        if let Some(k) = self.contact_stiffness {
            if !(k.is_finite() && k > 0.0) {
                return Err(Error::Parameter(format!(
                    "contact_stiffness = {k} must be a positive finite value in N/m (or None for the default)"
                )));
            }
        }
        check_scale(self.force_scale)?;
        if !(self.error_threshold.is_finite() && self.error_threshold > 0.0) {
            return Err(Error::Parameter(format!(
                "error_threshold = {} must be a positive finite relative error (e.g. 0.05)",
                self.error_threshold
            )));
        }
        if !(self.error_check_rate_hz.is_finite()
            && self.error_check_rate_hz > 0.0
            && self.error_check_rate_hz <= checker::MAX_CHECK_RATE_HZ)
        {
            return Err(Error::Parameter(format!(
                "error_check_rate_hz = {} must lie in (0, {}] checks per second (e.g. 10)",
                self.error_check_rate_hz,
                checker::MAX_CHECK_RATE_HZ
            )));
        }
        let period = if self.rate_hz > 0.0 {
            1.0 / self.rate_hz
        } else {
            f64::INFINITY
        };
        if !(self.spin_s.is_finite() && self.spin_s >= 0.0 && self.spin_s <= period) {
            return Err(Error::Parameter(format!(
                "spin_s = {} must lie in [0, 1/rate_hz = {period}] seconds",
                self.spin_s
            )));
        }
        Ok(())
    }
}

fn check_radius(r: f64) -> Result<()> {
    contact::check_radius(r)
}

fn check_scale(x: f64) -> Result<()> {
    if !x.is_finite() {
        return Err(Error::Parameter(format!("force scale {x} must be finite")));
    }
    Ok(())
}

/// The probe command the loop reads each step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProbeInput {
    /// False: no probe (the organ is free and recovers).
    pub active: bool,
    /// Probe centre (a capsule's tip) \[m\].
    pub position: [f64; 3],
    /// Probe radius \[m\].
    pub radius: f64,
    /// Other end of a capsule's axis \[m\] (None: a sphere); see [`Probe::tail`].
    pub tail: Option<[f64; 3]>,
    /// Sequence number of the haptic pose that set this input (0 if set through the API).
    pub pose_seq: u32,
}

/// What the loop publishes after every step.
#[derive(Debug, Clone, PartialEq)]
pub struct Snapshot {
    /// Simulated time \[s\] (equal to the wall time since the start, slots skipped included).
    pub time: f64,
    /// Step counter (0 before the first step).
    pub seq: u64,
    /// Surface positions (3s, node order of `LoopModel::surface_nodes`) \[m\].
    pub surface_positions: Vec<f64>,
    /// Reaction force on the probe (physical, unscaled) \[N\].
    pub probe_force: [f64; 3],
    /// Surface nodes in contact.
    pub contacts: usize,
    /// Newton iterations of the step.
    pub iterations: usize,
    /// The online error indicator of `indicator`: the latest asynchronous check's relative
    /// error estimate, or the step's own (see [`crate::rom::StepOutput::error_estimate`]); 0
    /// when there is none.
    pub error_estimate: f64,
    /// The step's answer should not be trusted: the latest check over its threshold (or the
    /// step's own flag, see [`crate::rom::StepOutput::error_flag`]), or the step not converged.
    pub error_flag: bool,
    /// An estimate is there (a check has finished, or the model carries its own indicator).
    pub error_available: bool,
    /// The probe input the step used.
    pub probe: ProbeInput,
    /// The probe the step applied (the commanded position after the speed limit, the radius and
    /// the penalty stiffness), None without a probe.
    pub applied_probe: Option<Probe>,
    /// Reduced coordinates xi of the state (r; the active patch's r_a for a patched model; empty
    /// for the full model).
    pub xi: Vec<f64>,
    /// The active patch of a patched model (the basis `xi` refers to), None for the others.
    pub patch: Option<usize>,
    /// Patch switches of a patched model since the last reset (0 for the others).
    pub patch_switches: u64,
    /// The model's force is blended across a recent patch switch: `haptic_force` (the force a
    /// device gets) differs from `probe_force` (`realtime::switch_blend`; datagram flag
    /// PATCH_BLEND).
    pub blending: bool,
    /// Which error indicator `error_estimate` and `error_flag` come from.
    pub indicator: ErrorIndicator,
    /// The asynchronous error check's status (default when no check is attached).
    pub check: CheckStatus,
    /// Where the force a haptic device gets now comes from (see [`ForceSource`]); set when the
    /// snapshot is read.
    pub force_source: ForceSource,
    /// The force a haptic device gets now (physical, unscaled) \[N\]: `probe_force` (blended
    /// across a patch switch, see `blending`), or the reduced model's while the full step is busy
    /// (see [`ForceSource`]).
    pub haptic_force: [f64; 3],
    /// Contact episode: incremented each time a probe contact begins.
    pub contact_episode: u64,
    /// Reset generation: incremented by each reset.
    pub generation: u64,
    /// When the step was published, on the loop's clock \[ns\].
    pub published_ns: u64,
}

/// Where the force sent to a haptic device comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ForceSource {
    /// The loop's own model, its latest step (fresh: finished within
    /// [`HELD_AFTER`](super::haptics::HELD_AFTER)).
    #[default]
    Model,
    /// The reduced model stepped beside the full model, corrected toward the full model's last
    /// force (`realtime::force_correction`), whenever its force is fresh (datagram flag
    /// FROM_REDUCED, with FALLBACK while the full step is busy).
    Reduced,
    /// The last valid force of the loop's model, held: no step finished lately and no fresh
    /// reduced force beside it (datagram flag HELD).
    Held,
}

impl ForceSource {
    /// "model", "reduced" or "held".
    pub fn name(&self) -> &'static str {
        match self {
            Self::Model => "model",
            Self::Reduced => "reduced",
            Self::Held => "held",
        }
    }
}

/// The latest force, for the haptic server (a separate triple buffer, so the server and the API
/// never contend for the same reader).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub(crate) struct ForceSample {
    pub(crate) seq: u64,
    pub(crate) time: f64,
    pub(crate) force: [f64; 3],
    pub(crate) contacts: usize,
    pub(crate) pose_seq: u32,
    pub(crate) probe_active: bool,
    pub(crate) converged: bool,
    /// The step's force is the bounded fallback (tool inside the deformed surface, or Newton
    /// failed): see [`crate::rom::StepOutput::fallback`].
    pub(crate) fallback: bool,
    /// The physical force reached the runtime's bound.
    pub(crate) limited: bool,
    /// The model's error indicator flagged the step: see [`crate::rom::StepOutput::error_flag`].
    pub(crate) error_flag: bool,
    /// The applied probe position lagged the commanded one (speed limit).
    pub(crate) pose_limited: bool,
    /// The probe is in contact and no asynchronous error check of this contact has finished yet.
    pub(crate) unchecked: bool,
    /// The force is blended across a patch switch (`switch_blend`).
    pub(crate) blending: bool,
    /// When the sample was published, on the loop's clock [ns].
    pub(crate) published_ns: u64,
}

/// The writing side of the probe input, shared by the API and the haptic server (both outside
/// the real-time thread; the loop itself only holds the reader).
pub(crate) struct InputSide {
    writer: Writer<ProbeInput>,
    /// The reduced model stepped beside the full one reads the same commands.
    fallback: Option<Writer<ProbeInput>>,
    current: ProbeInput,
}

impl InputSide {
    pub(crate) fn update(&mut self, f: impl FnOnce(&mut ProbeInput)) {
        f(&mut self.current);
        *self.writer.back_mut() = self.current;
        self.writer.publish();
        if let Some(w) = &mut self.fallback {
            *w.back_mut() = self.current;
            w.publish();
        }
    }
    pub(crate) fn current(&self) -> ProbeInput {
        self.current
    }
}

/// State shared by the loop thread, the API and the haptic server.
pub(crate) struct Shared {
    pub(crate) stats: StatsCell,
    pub(crate) running: AtomicBool,
    /// True if the loop thread got real-time scheduling.
    pub(crate) elevated: AtomicBool,
    stop: AtomicBool,
    reset: AtomicBool,
    pub(crate) force_scale_bits: AtomicU64,
    /// Largest force sent to devices [N] (`LoopParams::max_force`).
    pub(crate) max_force: f64,
    /// Steps whose probe position was speed limited (since the loop was made).
    pub(crate) speed_limited: AtomicU64,
    /// Bounding box of the model's reference surface [m] (the server clamps positions into it,
    /// grown by `contact::POSITION_MARGIN`).
    pub(crate) bbox: ([f64; 3], [f64; 3]),
    /// Origin of all loop and server timestamps.
    pub(crate) epoch: Instant,
    /// The companion error check's counters.
    pub(crate) checks: Arc<CheckCounters>,
    /// The loop's latest force sample, for the reduced model beside the full one (its force
    /// correction, `force_correction`). The loop only try-locks it, so it never waits here.
    pub(crate) latest_force: Mutex<ForceSample>,
    /// Test hook: while set, the loop thread waits before each step (a model step that takes
    /// as long as the test wants).
    paused: AtomicBool,
}

impl Shared {
    pub(crate) fn force_scale(&self) -> f64 {
        f64::from_bits(self.force_scale_bits.load(Ordering::Relaxed))
    }
    pub(crate) fn now_ns(&self) -> u64 {
        self.epoch.elapsed().as_nanos().min(u64::MAX as u128) as u64
    }
}

/// Everything the loop thread owns while it runs (handed back when it stops).
struct Core {
    runtime: LoopModel,
    state: LoopState,
    input: Reader<ProbeInput>,
    output: Writer<Snapshot>,
    forces: Writer<ForceSample>,
    stiffness: f64,
    seq: u64,
    /// Largest probe speed [m/s] and the tool axis (tip, tail) applied last (None: no probe; a
    /// sphere's tail is its tip).
    max_speed: f64,
    applied: Option<ToolAxis>,
    /// The companion error check's readings (None: no check attached).
    checks: Option<Reader<CheckReading>>,
    last_check: Option<CheckReading>,
    /// Contact episode and whether the last step had a contact.
    episode: u64,
    in_contact: bool,
    generation: u64,
    /// The force sent across patch switches, and the switch count after the last step.
    blend: SwitchBlend,
    switches: u64,
}

enum Worker {
    Idle(Box<Core>),
    Running(JoinHandle<Box<Core>>),
    /// Only while switching (or if the thread panicked, which the core's error handling prevents).
    Gone,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic elsewhere while holding these locks cannot leave them inconsistent (each guarded
    // update is a plain overwrite), so poisoning is ignored.
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// A real-time loop over one online model (reduced or full); see the module documentation.
pub struct RealtimeLoop {
    runtime: LoopModel,
    params: LoopParams,
    shared: Arc<Shared>,
    input: Arc<Mutex<InputSide>>,
    output: Arc<Mutex<Reader<Snapshot>>>,
    forces: Mutex<Option<Reader<ForceSample>>>,
    worker: Mutex<Worker>,
    udp: Mutex<Option<HapticServer>>,
    checker: Mutex<Option<Checker>>,
    fallback: Mutex<Option<super::fallback::Fallback>>,
}

impl RealtimeLoop {
    /// A stopped loop over `runtime` (an `Arc<ReducedRuntime>`, an `Arc<PatchedRuntime>`, an
    /// `Arc<FullRuntime>` or a [`LoopModel`]) at rest; `start` launches the thread.
    pub fn new(runtime: impl Into<LoopModel>, params: LoopParams) -> Result<Self> {
        let runtime: LoopModel = runtime.into();
        params.validate()?;
        let stiffness = params
            .contact_stiffness
            .unwrap_or_else(|| runtime.default_contact_stiffness());
        let idle = ProbeInput {
            active: false,
            position: [0.0; 3],
            radius: params.probe_radius,
            tail: None,
            pose_seq: 0,
        };
        let (iw, ir) = triple_buffer(idle);
        let state = runtime.new_state();
        let surface = runtime.reference_surface().to_vec();
        let (ow, or) = triple_buffer(Snapshot {
            time: 0.0,
            seq: 0,
            surface_positions: surface,
            probe_force: [0.0; 3],
            contacts: 0,
            iterations: 0,
            error_estimate: 0.0,
            error_flag: false,
            error_available: false,
            probe: idle,
            applied_probe: None,
            // the largest r: a patched model's snapshots then never allocate
            xi: runtime.xi_len().map_or_else(Vec::new, |r| vec![0.0; r]),
            patch: LoopModel::patch(&state).map(|p| p.0),
            patch_switches: 0,
            blending: false,
            indicator: runtime.coverage_indicator(),
            check: CheckStatus::default(),
            force_source: ForceSource::Model,
            haptic_force: [0.0; 3],
            contact_episode: 0,
            generation: 0,
            published_ns: 0,
        });
        let (fw, fr) = triple_buffer(ForceSample::default());
        let shared = Arc::new(Shared {
            stats: StatsCell::new(),
            running: AtomicBool::new(false),
            elevated: AtomicBool::new(false),
            stop: AtomicBool::new(false),
            reset: AtomicBool::new(false),
            force_scale_bits: AtomicU64::new(params.force_scale.to_bits()),
            max_force: params.max_force,
            speed_limited: AtomicU64::new(0),
            bbox: contact::bounding_box(runtime.reference_surface()),
            epoch: Instant::now(),
            checks: Arc::new(CheckCounters::default()),
            paused: AtomicBool::new(false),
            latest_force: Mutex::new(ForceSample::default()),
        });
        let core = Core {
            runtime: runtime.clone(),
            state,
            input: ir,
            output: ow,
            forces: fw,
            stiffness,
            seq: 0,
            max_speed: params.max_speed,
            applied: None,
            checks: None,
            last_check: None,
            episode: 0,
            in_contact: false,
            generation: 0,
            blend: SwitchBlend::default(),
            switches: 0,
        };
        Ok(Self {
            runtime,
            params,
            shared,
            input: Arc::new(Mutex::new(InputSide {
                writer: iw,
                fallback: None,
                current: idle,
            })),
            output: Arc::new(Mutex::new(or)),
            forces: Mutex::new(Some(fr)),
            worker: Mutex::new(Worker::Idle(Box::new(core))),
            udp: Mutex::new(None),
            checker: Mutex::new(None),
            fallback: Mutex::new(None),
        })
    }

    /// Attaches the asynchronous error check: while the loop runs, a companion thread takes the
    /// latest published state (its reduced coordinates and applied probe), runs `check` on it at
    /// most `LoopParams::error_check_rate_hz` times per second, and publishes the reading, which
    /// the loop copies into its snapshots and haptic replies (flag MODEL_UNCERTAIN while the
    /// latest reading is over `threshold`, default `LoopParams::error_threshold`). The loop and
    /// the haptic server never wait for it. Call before `start`.
    ///
    /// Errors ([`Error::Parameter`]): the loop steps the full model (nothing to check), the
    /// loop is running, a check is already attached, the check's model is not the runtime's
    /// (node count), or the threshold is not positive and finite.
    pub fn attach_error_check(&self, check: Arc<ErrorCheck>, threshold: Option<f64>) -> Result<()> {
        if matches!(self.runtime, LoopModel::Full(_)) {
            return Err(Error::Parameter(
                "the error check judges a reduced or patched model: this loop steps the full model".into(),
            ));
        }
        let threshold = threshold.unwrap_or(self.params.error_threshold);
        checker::validate(
            &check,
            self.runtime.n_nodes(),
            threshold,
            self.params.error_check_rate_hz,
        )?;
        let mut slot = lock(&self.checker);
        if slot.is_some() {
            return Err(Error::Parameter(
                "an error check is already attached to this loop".into(),
            ));
        }
        let mut worker = lock(&self.worker);
        let Worker::Idle(core) = &mut *worker else {
            return Err(Error::Parameter(
                "attach the error check before starting the loop (stop it first)".into(),
            ));
        };
        let (w, r) = triple_buffer(CheckReading::default());
        core.checks = Some(r);
        core.last_check = None;
        let setup = CheckerSetup {
            check,
            runtime: self.runtime.clone(),
            threshold,
            max_rate_hz: self.params.error_check_rate_hz,
        };
        *slot = Some(Checker::Ready(Box::new(setup), w));
        Ok(())
    }

    /// True if an asynchronous error check is attached.
    pub fn has_error_check(&self) -> bool {
        lock(&self.checker).is_some()
    }

    /// Error checks finished and failed since the loop was made.
    pub fn error_check_counts(&self) -> (u64, u64) {
        (
            self.shared.checks.checks.load(Ordering::Relaxed),
            self.shared.checks.failures.load(Ordering::Relaxed),
        )
    }

    /// Which error indicator the snapshots report.
    pub fn error_indicator(&self) -> ErrorIndicator {
        if self.has_error_check() {
            ErrorIndicator::NewtonCheck
        } else {
            self.runtime.coverage_indicator()
        }
    }

    /// Steps the reduced model `reduced` (an `Arc<ReducedRuntime>` or `Arc<PatchedRuntime>`, whose
    /// force is then blended across its patch switches) beside the full model of this loop, on its own thread
    /// at `rate_hz` \[Hz\] (e.g. 1000) from the same probe commands, so that while a full step is
    /// busy the haptic server sends the reduced model's force (flags FALLBACK | FROM_REDUCED)
    /// instead of holding the last full one (HELD), and snapshots say so (`force_source`). Call
    /// before `start` and before `start_udp`.
    ///
    /// Errors ([`Error::Parameter`]): the loop steps a reduced model, `reduced` is a full model,
    /// the loop or the haptic server is running, a fallback is already attached, the reduced
    /// model's surface rows differ from the full model's, or the rate is out of (0, 100000].
    pub fn attach_fallback(&self, reduced: impl Into<LoopModel>, rate_hz: f64) -> Result<()> {
        let reduced: LoopModel = reduced.into();
        if matches!(reduced, LoopModel::Full(_)) {
            return Err(Error::Parameter(
                "the fallback beside the full model must be a reduced or patched model, not a full one".into(),
            ));
        }
        if !matches!(self.runtime, LoopModel::Full(_)) {
            return Err(Error::Parameter(
                "a reduced fallback is for a loop that steps the full model; this one steps a reduced model".into(),
            ));
        }
        if reduced.surface_nodes() != self.runtime.surface_nodes() {
            return Err(Error::Parameter(
                "the reduced fallback must have the full model's surface rows (the same surface_nodes)".into(),
            ));
        }
        if !(rate_hz.is_finite() && rate_hz > 0.0 && rate_hz <= MAX_RATE_HZ) {
            return Err(Error::Parameter(format!(
                "fallback rate_hz = {rate_hz} must lie in (0, {MAX_RATE_HZ}] steps per second (e.g. 1000)"
            )));
        }
        let mut slot = lock(&self.fallback);
        if slot.is_some() {
            return Err(Error::Parameter(
                "a reduced fallback is already attached to this loop".into(),
            ));
        }
        if lock(&self.udp).is_some() {
            return Err(Error::Parameter("attach the reduced fallback before start_udp".into()));
        }
        if !matches!(*lock(&self.worker), Worker::Idle(_)) {
            return Err(Error::Parameter(
                "attach the reduced fallback before starting the loop (stop it first)".into(),
            ));
        }
        let mut input = lock(&self.input);
        let (iw, ir) = triple_buffer(input.current());
        let stiffness = reduced.default_contact_stiffness();
        *slot = Some(super::fallback::Fallback::new(
            reduced,
            ir,
            stiffness,
            self.params.max_speed,
            rate_hz,
        ));
        input.fallback = Some(iw);
        Ok(())
    }

    /// True if a reduced fallback steps beside the full model.
    pub fn has_fallback(&self) -> bool {
        lock(&self.fallback).is_some()
    }

    /// Test hook: while `paused`, the loop thread waits before each step, as if the model's
    /// step took that long (the fallback and the haptic server keep running).
    #[doc(hidden)]
    pub fn pause_steps_for_test(&self, paused: bool) {
        self.shared.paused.store(paused, Ordering::Relaxed);
    }

    /// The model being stepped.
    pub fn runtime(&self) -> &LoopModel {
        &self.runtime
    }
    /// The settings the loop was made with.
    pub fn params(&self) -> &LoopParams {
        &self.params
    }
    /// The penalty stiffness in use [N/m].
    pub fn contact_stiffness(&self) -> f64 {
        self.params
            .contact_stiffness
            .unwrap_or_else(|| self.runtime.default_contact_stiffness())
    }

    /// Starts the loop thread (no-op if it runs). The model continues from where `stop` left it.
    pub fn start(&self) -> Result<()> {
        let mut worker = lock(&self.worker);
        let core = match std::mem::replace(&mut *worker, Worker::Gone) {
            Worker::Idle(core) => core,
            other => {
                *worker = other;
                return Ok(());
            }
        };
        self.shared.stop.store(false, Ordering::Relaxed);
        self.shared.running.store(true, Ordering::Relaxed);
        let shared = self.shared.clone();
        let params = self.params;
        let handle = std::thread::Builder::new()
            .name("viscera-rt".into())
            .spawn(move || run(core, &shared, &params));
        match handle {
            Ok(handle) => {
                *worker = Worker::Running(handle);
                drop(worker);
                if let Some(c) = lock(&self.checker).as_mut() {
                    c.start(self.output.clone(), self.shared.checks.clone())?;
                }
                if let Some(f) = lock(&self.fallback).as_mut() {
                    f.start(&self.shared)?;
                }
                Ok(())
            }
            Err(e) => {
                // The core went down with the closure: this loop cannot run again.
                self.shared.running.store(false, Ordering::Relaxed);
                Err(Error::Io(format!("cannot start the real-time thread: {e}")))
            }
        }
    }

    /// Stops the loop thread and waits for it (at most one step); no-op if stopped.
    pub fn stop(&self) {
        if let Some(c) = lock(&self.checker).as_mut() {
            c.stop();
        }
        if let Some(f) = lock(&self.fallback).as_mut() {
            f.stop();
        }
        let mut worker = lock(&self.worker);
        if let Worker::Running(handle) = std::mem::replace(&mut *worker, Worker::Gone) {
            self.shared.stop.store(true, Ordering::Relaxed);
            *worker = match handle.join() {
                Ok(core) => Worker::Idle(core),
                Err(_) => Worker::Gone,
            };
        }
        self.shared.running.store(false, Ordering::Relaxed);
    }

    /// True while the loop thread runs.
    pub fn is_running(&self) -> bool {
        self.shared.running.load(Ordering::Relaxed)
    }

    /// Puts the model back at rest at t = 0 and clears the statistics (the running loop does it
    /// before its next step). Haptic counters are kept.
    pub fn reset(&self) {
        let mut worker = lock(&self.worker);
        match &mut *worker {
            Worker::Idle(core) => {
                core.reset();
                self.shared.stats.clear();
            }
            Worker::Running(_) => self.shared.reset.store(true, Ordering::Relaxed),
            Worker::Gone => {}
        }
        if let Some(f) = lock(&self.fallback).as_ref() {
            f.request_reset();
        }
    }

    /// Moves the (spherical) probe to `position` \[m\], or removes it (None): [`Self::set_tool`]
    /// without a tail.
    pub fn set_probe(&self, position: Option<[f64; 3]>) -> Result<()> {
        self.set_tool(position, None)
    }

    /// Moves the probe's tip (a sphere's centre) to `position` \[m\] with an optional capsule
    /// `tail` \[m\] (None: a sphere), or removes the probe (`position` None; the tail is then
    /// ignored). Errors: a tip or tail that is not finite or lies more than
    /// `contact::POSITION_MARGIN` outside the model's box, or an axis longer than
    /// [`contact::MAX_TOOL_LENGTH`].
    pub fn set_tool(&self, position: Option<[f64; 3]>, tail: Option<[f64; 3]>) -> Result<()> {
        if let Some(p) = position {
            contact::check_position(p, self.shared.bbox.0, self.shared.bbox.1)?;
            if let Some(t) = tail {
                contact::check_tail(p, t)?;
                contact::check_position(t, self.shared.bbox.0, self.shared.bbox.1)
                    .map_err(|e| Error::Parameter(format!("capsule tail: {e}")))?;
            }
        }
        lock(&self.input).update(|inp| {
            inp.active = position.is_some();
            if let Some(p) = position {
                inp.position = p;
                inp.tail = tail;
            }
            inp.pose_seq = 0;
        });
        Ok(())
    }

    /// Changes the probe radius \[m\], in (0, 0.025].
    pub fn set_probe_radius(&self, radius: f64) -> Result<()> {
        check_radius(radius)?;
        lock(&self.input).update(|inp| inp.radius = radius);
        Ok(())
    }

    /// The probe command last written (by the API or the haptic server).
    pub fn probe_input(&self) -> ProbeInput {
        lock(&self.input).current()
    }

    /// Sets the factor applied to forces sent to haptic devices.
    pub fn set_force_scale(&self, scale: f64) -> Result<()> {
        check_scale(scale)?;
        self.shared.force_scale_bits.store(scale.to_bits(), Ordering::Relaxed);
        Ok(())
    }

    /// The factor applied to forces sent to haptic devices.
    pub fn force_scale(&self) -> f64 {
        self.shared.force_scale()
    }

    /// Calls `f` with the latest snapshot (the reader is locked meanwhile, never the loop).
    pub fn with_snapshot<R>(&self, f: impl FnOnce(&Snapshot) -> R) -> R {
        f(lock(&self.output).read())
    }

    /// A copy of the latest snapshot, with `force_source` and `haptic_force` saying what a
    /// haptic device gets now.
    pub fn snapshot(&self) -> Snapshot {
        let mut s = self.with_snapshot(Snapshot::clone);
        if s.seq == 0 {
            // before the first step: the indicator attached since the loop was made
            s.indicator = self.error_indicator();
        }
        let now = self.shared.now_ns();
        let stale = self.is_running() && now.saturating_sub(s.published_ns) > HELD_AFTER.as_nanos() as u64;
        // as the haptic server: the reduced model's corrected force whenever it is fresh
        let reduced = if self.is_running() {
            lock(&self.fallback).as_mut().and_then(|f| f.fresh_force(now))
        } else {
            None
        };
        (s.force_source, s.haptic_force) = match (stale, reduced) {
            (_, Some(f)) => (ForceSource::Reduced, f.force),
            (false, None) => (ForceSource::Model, s.haptic_force),
            (true, None) => (ForceSource::Held, s.haptic_force),
        };
        s
    }

    /// The loop's statistics.
    pub fn stats(&self) -> LoopStats {
        let mut s = self.shared.stats.snapshot(self.params.rate_hz, self.is_running());
        s.realtime_priority = self.shared.elevated.load(Ordering::Relaxed);
        s
    }

    /// Starts the haptic UDP server on `bind` (e.g. "127.0.0.1:0" for any free port) and returns
    /// the bound address. One server per loop.
    pub fn start_udp(&self, bind: &str) -> Result<SocketAddr> {
        let mut udp = lock(&self.udp);
        if udp.is_some() {
            return Err(Error::Parameter(
                "the haptic server is already running for this loop".into(),
            ));
        }
        let (socket, address) = bind_socket(bind)?;
        let Some(forces) = lock(&self.forces).take() else {
            return Err(Error::Parameter(
                "the haptic server cannot be restarted for this loop".into(),
            ));
        };
        let fallback = lock(&self.fallback).as_mut().and_then(|f| f.take_server_reader());
        // On a thread-spawn failure the force reader is lost with the closure: no second try.
        let server = HapticServer::start(
            socket,
            address,
            self.shared.clone(),
            self.input.clone(),
            forces,
            fallback,
        )?;
        *udp = Some(server);
        Ok(address)
    }

    /// The haptic server's address, if it runs.
    pub fn udp_address(&self) -> Option<SocketAddr> {
        lock(&self.udp).as_ref().map(HapticServer::address)
    }

    /// The haptic server's counters (zero if it was never started).
    pub fn udp_counters(&self) -> HapticCounters {
        lock(&self.udp)
            .as_ref()
            .map(|s| s.counters(&self.shared))
            .unwrap_or_default()
    }
}

impl Drop for RealtimeLoop {
    fn drop(&mut self) {
        self.stop();
        if let Some(server) = lock(&self.udp).take() {
            server.stop();
        }
    }
}

impl Core {
    fn reset(&mut self) {
        self.runtime.reset(&mut self.state);
        self.seq = 0;
        self.applied = None;
        self.generation += 1;
        self.last_check = None;
        self.in_contact = false;
        self.blend.reset();
        self.switches = 0;
        let snap = self.output.back_mut();
        snap.surface_positions.copy_from_slice(self.runtime.reference_surface());
        snap.time = 0.0;
        snap.seq = 0;
        snap.probe_force = [0.0; 3];
        snap.contacts = 0;
        snap.iterations = 0;
        snap.applied_probe = None;
        snap.xi.iter_mut().for_each(|v| *v = 0.0);
        snap.patch = LoopModel::patch(&self.state).map(|p| p.0);
        snap.patch_switches = 0;
        snap.blending = false;
        snap.haptic_force = [0.0; 3];
        snap.check = CheckStatus::default();
        snap.generation = self.generation;
        snap.contact_episode = self.episode;
        self.output.publish();
    }

    /// input, state => state, snapshot, force sample; `dt` covers the slots since the last step.
    fn step(&mut self, shared: &Shared, dt: f64) {
        let input = *self.input.read();
        let dt = self.runtime.max_dt().map_or(dt, |m| dt.min(m));
        // commanded axis, speed limit => applied axis (a device jump becomes a ramp)
        let (axis, pose_limited) = limit_speed(&input, self.applied, self.max_speed * dt);
        if pose_limited {
            shared.speed_limited.fetch_add(1, Ordering::Relaxed);
        }
        self.applied = axis;
        let probe = probe_on_axis(axis, input.radius, self.stiffness);
        let (out, finite) = step_or_rest(&self.runtime, &mut self.state, probe.as_ref(), dt);
        if !finite {
            // Recoverable: back to rest, counted.
            shared.stats.record_recovery();
        }
        if !out.converged && finite {
            shared.stats.record_newton_limit();
        }
        // a patched model's switch: the force sent is blended from the one sent before it
        let patch = LoopModel::patch(&self.state);
        let switches = patch.map_or(0, |p| p.1);
        let switched = switches > self.switches;
        self.switches = switches;
        let sent = self.blend.update(out.probe_force, switched, dt);
        if patch.is_some() {
            shared.stats.record_patch_step(switched, sent.blending);
        }
        self.seq += 1;
        let time = LoopModel::time(&self.state);
        let indicator = self.error_reading(&out, time);
        let published_ns = shared.now_ns();
        let snap = self.output.back_mut();
        // Same runtime, right length: cannot fail.
        let _ = self.runtime.surface_positions(&self.state, &mut snap.surface_positions);
        snap.time = time;
        snap.seq = self.seq;
        snap.probe_force = out.probe_force;
        snap.contacts = out.contacts;
        snap.iterations = out.iterations;
        snap.error_estimate = indicator.estimate;
        snap.error_flag = indicator.flag;
        snap.error_available = indicator.available;
        snap.indicator = indicator.kind;
        snap.check = indicator.status;
        snap.probe = input;
        snap.applied_probe = probe;
        if let Some(xi) = LoopModel::xi(&self.state) {
            // within the capacity of the largest r (see `RealtimeLoop::new`): no allocation
            snap.xi.clear();
            snap.xi.extend_from_slice(xi);
        }
        snap.patch = patch.map(|p| p.0);
        snap.patch_switches = switches;
        snap.blending = sent.blending;
        snap.contact_episode = self.episode;
        snap.generation = self.generation;
        snap.published_ns = published_ns;
        snap.force_source = ForceSource::Model;
        snap.haptic_force = sent.force;
        self.output.publish();
        *self.forces.back_mut() = ForceSample {
            seq: self.seq,
            time: LoopModel::time(&self.state),
            force: sent.force,
            contacts: out.contacts,
            pose_seq: input.pose_seq,
            probe_active: input.active,
            converged: out.converged,
            fallback: out.fallback,
            limited: out.force_limited || sent.limited,
            error_flag: indicator.flag,
            pose_limited,
            unchecked: indicator.status.pending,
            blending: sent.blending,
            published_ns,
        };
        if let Ok(mut latest) = shared.latest_force.try_lock() {
            *latest = *self.forces.back_mut();
        }
        self.forces.publish();
        // The force is out: now what it did not need (QLV commits, neighbour patches).
        self.runtime.finish_step(&mut self.state);
    }

    /// The step's error indicator: the latest asynchronous check if one is attached (the
    /// reading copied wait-free from the companion's buffer), else the model's own.
    fn error_reading(&mut self, out: &StepOutput, time: f64) -> IndicatorReading {
        let touching = out.contacts > 0;
        if touching && !self.in_contact {
            self.episode += 1;
        }
        self.in_contact = touching;
        let Some(reader) = &mut self.checks else {
            return IndicatorReading {
                kind: self.runtime.coverage_indicator(),
                estimate: out.error_estimate,
                flag: out.error_flag,
                available: out.error_available,
                status: CheckStatus::default(),
            };
        };
        if reader.has_fresh() {
            let c = *reader.read();
            if c.generation == self.generation {
                self.last_check = Some(c);
            }
        }
        let last = self.last_check;
        let checked = last.is_some_and(|c| c.contact && c.episode == self.episode);
        let over = last.is_some_and(|c| c.over);
        IndicatorReading {
            kind: ErrorIndicator::NewtonCheck,
            estimate: last.map_or(0.0, |c| c.relative),
            // the step's own failures (Newton at its limit, fallback force) are flagged too
            flag: over || (out.error_flag && (!out.converged || out.fallback)),
            available: last.is_some(),
            status: CheckStatus {
                reading: last,
                pending: touching && !checked,
                age_s: last.map_or(0.0, |c| (time - c.state_time).max(0.0)),
            },
        }
    }
}

/// The error indicator of one step, as the snapshot and the force sample carry it.
struct IndicatorReading {
    kind: ErrorIndicator,
    estimate: f64,
    flag: bool,
    available: bool,
    status: CheckStatus,
}

impl Core {
    /// Waits while the test hook pauses the loop (returns at once otherwise).
    fn wait_while_paused(shared: &Shared) {
        while shared.paused.load(Ordering::Relaxed) && !shared.stop.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_micros(500));
        }
    }
}

/// A tool axis (tip, tail) [m]; a sphere's tail is its tip.
pub(crate) type ToolAxis = ([f64; 3], [f64; 3]);

/// The tool axis (tip, tail) the loop applies for the commanded `input`, given the axis applied
/// last and the distance `reach` = max_speed x dt [m] either end may move in this step; true if
/// it was speed limited. Both ends move along their commands with one common fraction
/// s = min(1, reach / max(|d_tip|, |d_tail|)), so neither end exceeds the speed and the applied
/// axis, an interpolation of two admissible axes, is never longer than [`contact::MAX_TOOL_LENGTH`].
/// A sphere is the axis with tail = tip, so a tail that appears grows out of the tip at the
/// speed limit and one that is removed shrinks back into it (no force jump either way).
pub(crate) fn limit_speed(input: &ProbeInput, applied: Option<ToolAxis>, reach: f64) -> (Option<ToolAxis>, bool) {
    if !input.active {
        return (None, false);
    }
    let target = (input.position, input.tail.unwrap_or(input.position));
    let Some((tip, tail)) = applied else {
        return (Some(target), false);
    };
    let d_tip = contact::distance(target.0, tip);
    let d_tail = contact::distance(target.1, tail);
    let len = d_tip.max(d_tail);
    if len <= reach {
        return (Some(target), false);
    }
    let s = reach / len;
    let towards = |a: [f64; 3], b: [f64; 3]| {
        [
            a[0] + s * (b[0] - a[0]),
            a[1] + s * (b[1] - a[1]),
            a[2] + s * (b[2] - a[2]),
        ]
    };
    (Some((towards(tip, target.0), towards(tail, target.1))), true)
}

/// The probe of an applied tool axis (tip, tail): a sphere when tail == tip (None keeps the
/// sphere's own code path), else the capsule.
pub(crate) fn probe_on_axis(axis: Option<ToolAxis>, radius: f64, stiffness: f64) -> Option<Probe> {
    axis.map(|(position, tail)| Probe {
        position,
        radius,
        stiffness,
        tail: (tail != position).then_some(tail),
    })
}

/// One step of `runtime`; a step that fails or leaves a non-finite state or force puts `state`
/// back at rest and gives the default output (false: it did). Inputs are validated where they
/// are written, so a failing step means a broken state.
pub(crate) fn step_or_rest(
    runtime: &LoopModel,
    state: &mut LoopState,
    probe: Option<&Probe>,
    dt: f64,
) -> (StepOutput, bool) {
    let out = runtime.step(state, probe, dt).ok();
    let finite = out
        .as_ref()
        .is_some_and(|o| o.probe_force.iter().all(|v| v.is_finite()))
        && LoopModel::is_finite(state);
    if !finite {
        runtime.reset(state);
    }
    (out.filter(|_| finite).unwrap_or_default(), finite)
}

/// Sleeps until `target - spin`, then spins until `target`.
pub(crate) fn wait_until(target: Instant, spin: Duration) {
    let now = Instant::now();
    if target > now + spin {
        std::thread::sleep(target - now - spin);
    }
    while Instant::now() < target {
        std::hint::spin_loop();
    }
}

/// Publishes the achieved rate: over the last complete second, or the running average before the
/// first second completes.
struct RateMeter {
    t0: Instant,
    window_start: Instant,
    window_steps: u64,
    run_steps: u64,
    have_window: bool,
}

impl RateMeter {
    fn new(t0: Instant) -> Self {
        Self {
            t0,
            window_start: t0,
            window_steps: 0,
            run_steps: 0,
            have_window: false,
        }
    }

    /// One step ended at `end`; `min_span` [s] bounds the running average's time span from below.
    fn tick(&mut self, end: Instant, shared: &Shared, min_span: f64) {
        self.window_steps += 1;
        self.run_steps += 1;
        let in_window = end - self.window_start;
        if in_window >= Duration::from_secs(1) {
            shared
                .stats
                .set_rate(self.window_steps as f64 / in_window.as_secs_f64());
            self.window_start = end;
            self.window_steps = 0;
            self.have_window = true;
        } else if !self.have_window {
            let since = (end - self.t0).as_secs_f64().max(min_span);
            shared.stats.set_rate(self.run_steps as f64 / since);
        }
    }
}

/// The loop thread's body; returns the core when asked to stop.
fn run(core: Box<Core>, shared: &Shared, params: &LoopParams) -> Box<Core> {
    if params.rate_hz == 0.0 {
        return run_free(core, shared);
    }
    run_fixed(core, shared, params)
}

/// Free-running: step after step, each covering the wall time since the previous one started
/// (capped by the model), at normal priority (a thread that never sleeps must not be SCHED_FIFO).
fn run_free(mut core: Box<Core>, shared: &Shared) -> Box<Core> {
    shared.elevated.store(false, Ordering::Relaxed);
    let mut last = Instant::now();
    let mut meter = RateMeter::new(last);
    while !shared.stop.load(Ordering::Relaxed) {
        if shared.reset.swap(false, Ordering::Relaxed) {
            core.reset();
            shared.stats.clear();
            last = Instant::now();
            meter = RateMeter::new(last);
        }
        Core::wait_while_paused(shared);
        let begin = Instant::now();
        // At least 1 us: the very first step follows the start almost at once.
        let dt = (begin - last).as_secs_f64().max(1e-6);
        last = begin;
        core.step(shared, dt);
        let end = Instant::now();
        shared.stats.record_step(end - begin);
        meter.tick(end, shared, 0.0);
        // Let the API, the viewer and the haptic server in between two long steps.
        std::thread::yield_now();
    }
    shared.running.store(false, Ordering::Relaxed);
    core
}

/// Fixed rate on the absolute-deadline clock.
fn run_fixed(mut core: Box<Core>, shared: &Shared, params: &LoopParams) -> Box<Core> {
    let elevated = params.realtime_priority && priority::raise();
    shared.elevated.store(elevated, Ordering::Relaxed);
    let period = Duration::from_secs_f64(1.0 / params.rate_hz);
    let period_s = period.as_secs_f64();
    let spin = Duration::from_secs_f64(params.spin_s);
    let mut t0 = Instant::now();
    let mut slot: u64 = 0;
    let mut last_slot: Option<u64> = None;
    // Rate window and overrun log.
    let mut meter = RateMeter::new(t0);
    let mut last_log = t0;
    let mut logged_misses = shared.stats.misses();
    let mut worst = Duration::ZERO;
    while !shared.stop.load(Ordering::Relaxed) {
        if shared.reset.swap(false, Ordering::Relaxed) {
            core.reset();
            shared.stats.clear();
            t0 = Instant::now();
            slot = 0;
            last_slot = None;
            meter = RateMeter::new(t0);
            logged_misses = 0;
        }
        let slot_start = t0 + period.mul_f64(slot as f64);
        wait_until(slot_start, spin);
        Core::wait_while_paused(shared);
        let begin = Instant::now();
        let slots = last_slot.map_or(1, |l| slot - l);
        core.step(shared, slots as f64 * period_s);
        last_slot = Some(slot);
        let end = Instant::now();
        let elapsed = end - begin;
        shared.stats.record_step(elapsed);
        worst = worst.max(elapsed);
        // Keep the schedule: the next slot is the first one starting after this step ended.
        let deadline = slot_start + period;
        if end > deadline {
            let next = ((end - t0).as_secs_f64() / period_s).floor() as u64 + 1;
            let next = next.max(slot + 2);
            shared.stats.record_miss(next - slot - 1, shared.now_ns());
            slot = next;
        } else {
            slot += 1;
        }
        meter.tick(end, shared, period_s);
        if params.log_overruns && end - last_log >= Duration::from_secs(1) {
            let misses = shared.stats.misses();
            if misses > logged_misses {
                eprintln!(
                    "viscera realtime: {} deadline miss(es) in the last {:.1} s at {} Hz (worst step {:.0} us, period {:.0} us); the schedule is kept, missed slots are skipped",
                    misses - logged_misses,
                    (end - last_log).as_secs_f64(),
                    params.rate_hz,
                    worst.as_secs_f64() * 1e6,
                    period_s * 1e6
                );
                logged_misses = misses;
            }
            last_log = end;
            worst = Duration::ZERO;
        }
    }
    shared.running.store(false, Ordering::Relaxed);
    core
}

/// Real-time scheduling of the calling thread.
#[cfg(target_os = "linux")]
pub(crate) mod priority {
    /// `struct sched_param` of <sched.h>.
    #[repr(C)]
    struct SchedParam {
        sched_priority: i32,
    }
    extern "C" {
        fn pthread_self() -> usize;
        fn pthread_setschedparam(thread: usize, policy: i32, param: *const SchedParam) -> i32;
    }
    /// SCHED_FIFO of <sched.h>.
    const SCHED_FIFO: i32 = 1;
    /// Low in the 1-99 range: above every normal thread, below the kernel's own RT threads.
    const PRIORITY: i32 = 10;

    /// Puts the calling thread under SCHED_FIFO; false if not permitted (no CAP_SYS_NICE or
    /// RLIMIT_RTPRIO).
    pub(crate) fn raise() -> bool {
        let param = SchedParam {
            sched_priority: PRIORITY,
        };
        // SAFETY: pthread_self() is the calling thread's valid handle (pthread_t is an unsigned
        // long on Linux), and `param` outlives the call, which only reads it.
        unsafe { pthread_setschedparam(pthread_self(), SCHED_FIFO, &param) == 0 }
    }
}

/// Real-time scheduling is only attempted on Linux.
#[cfg(not(target_os = "linux"))]
pub(crate) mod priority {
    /// Always false here.
    pub(crate) fn raise() -> bool {
        false
    }
}

#[cfg(test)]
#[path = "patched_loop_tests.rs"]
mod patched_loop_tests;

#[cfg(test)]
mod speed_limit_tests {
    use super::*;

    fn input(position: [f64; 3], tail: Option<[f64; 3]>) -> ProbeInput {
        ProbeInput {
            active: true,
            position,
            radius: 0.006,
            tail,
            pose_seq: 0,
        }
    }

    #[test]
    fn both_ends_of_the_tool_obey_the_speed_limit_and_a_sphere_stays_a_sphere() {
        let reach = 1e-3;
        // A tail that appears grows out of the tip at the speed limit, never longer than commanded.
        let tip = [0.0, 0.0, 0.0];
        let (axis, limited) = limit_speed(&input(tip, Some([0.03, 0.0, 0.0])), Some((tip, tip)), reach);
        let (a, t) = axis.unwrap();
        assert!(limited && a == tip && (contact::distance(t, tip) - reach).abs() < 1e-15);
        // Both ends moving: one common fraction, neither end beyond the reach.
        let from = ([0.0, 0.0, 0.0], [0.05, 0.0, 0.0]);
        let to = input([0.0, 0.01, 0.0], Some([0.05, 0.0, 0.004]));
        let (axis, limited) = limit_speed(&to, Some(from), reach);
        let (a, t) = axis.unwrap();
        assert!(limited);
        assert!((contact::distance(a, from.0) - reach).abs() < 1e-15);
        assert!(contact::distance(t, from.1) <= reach);
        assert!(contact::distance(a, t) <= contact::MAX_TOOL_LENGTH);
        // A sphere moved fast stays exactly a sphere (tail == tip, bit for bit).
        let (axis, _) = limit_speed(&input([0.02, -0.01, 0.03], None), Some((tip, tip)), reach);
        let (a, t) = axis.unwrap();
        assert_eq!(a, t);
        // Within reach the command is applied as is; no probe, no axis.
        let (axis, limited) = limit_speed(&input([1e-4, 0.0, 0.0], None), Some((tip, tip)), reach);
        assert_eq!((axis, limited), (Some(([1e-4, 0.0, 0.0], [1e-4, 0.0, 0.0])), false));
        let off = ProbeInput {
            active: false,
            ..input(tip, None)
        };
        assert_eq!(limit_speed(&off, Some((tip, tip)), reach), (None, false));
    }
}
