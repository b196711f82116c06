//! Haptic UDP protocol v2 (the spec is docs/haptics-protocol.md; keep both in agreement) and its
//! server thread.
//!
//! A device or simulator sends a fixed-size little-endian *pose* datagram (probe position,
//! optional orientation and radius, flags, sequence number, client timestamp; version 2 adds an
//! optional capsule tail); the server writes it into the loop's probe input and answers at once
//! with a *force* datagram carrying the latest force the loop published (echoing the sequence
//! number, the client timestamp and the pose's version, so a v1 client only ever sees v1
//! datagrams). Version 1 poses (88 bytes) stay valid: they describe a sphere. Datagrams of the
//! wrong size, magic, version or type, with non-finite or out-of-range values, or with a sequence
//! number not newer than the last one seen from that peer are dropped and counted per reason;
//! nothing a peer sends can stop the server.

use std::collections::HashMap;
use std::io::ErrorKind;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::buffer::Reader;
use super::runner::{ForceSample, InputSide, Shared};
use crate::error::{Error, Result};

/// First four bytes of every datagram: ASCII "VHAP".
pub const MAGIC: [u8; 4] = *b"VHAP";
/// Newest protocol version this code speaks (it also speaks every older one: 1).
pub const VERSION: u8 = 2;
/// Message type of a pose (client to server).
pub const TYPE_POSE: u8 = 1;
/// Message type of a force (server to client).
pub const TYPE_FORCE: u8 = 2;
/// Size of a v1 pose datagram \[bytes\] (a sphere).
pub const POSE_SIZE: usize = 88;
/// Size of a v2 pose datagram \[bytes\]: the v1 fields, then the capsule tail (3 x f64).
pub const POSE_V2_SIZE: usize = 112;
/// Size of a v1 force datagram \[bytes\].
pub const FORCE_SIZE: usize = 80;

/// Pose flag: the probe is present (clear: remove the probe from the organ).
pub const POSE_ACTIVE: u16 = 1 << 0;
/// Pose flag: the orientation quaternion is valid.
pub const POSE_ORIENTATION: u16 = 1 << 1;
/// Pose flag: the radius field is valid and replaces the loop's probe radius.
pub const POSE_RADIUS: u16 = 1 << 2;
/// Pose flag (v2 only; ignored in v1): the tail field is valid and the tool is the capsule
/// position-tail (clear: a sphere at the position).
pub const POSE_TAIL: u16 = 1 << 3;

/// Force flag: at least one surface node touches the probe.
pub const FORCE_CONTACT: u16 = 1 << 0;
/// Force flag: the loop thread is running (clear: the force is stale).
pub const FORCE_RUNNING: u16 = 1 << 1;
/// Force flag: the loop missed a deadline within the last second.
pub const FORCE_OVERRUN: u16 = 1 << 2;
/// Force flag: the probe was present in the step that produced the force.
pub const FORCE_PROBE_ACTIVE: u16 = 1 << 3;
/// Force flag: that step's Newton iteration stopped at its limit.
pub const FORCE_NOT_CONVERGED: u16 = 1 << 4;
/// Force flag: the force reached the loop's maximum force and was scaled down to it (direction
/// kept): |force| <= max_force always holds.
pub const FORCE_LIMITED: u16 = 1 << 5;
/// Force flag: the model could not follow the tool (the tool centre is inside the deformed
/// surface, or Newton failed): the force is the bounded, continuous fallback, not the converged
/// reaction.
pub const FORCE_FALLBACK: u16 = 1 << 6;
/// Force flag: the applied pose differs from the one sent (radius or position clamped into the
/// documented ranges, or the probe speed limited).
pub const FORCE_POSE_LIMITED: u16 = 1 << 7;
/// Force flag: the force is the last valid one, held: no step has finished for
/// [`HELD_AFTER`] (the model is busy, e.g. the full model in the loop).
pub const FORCE_HELD: u16 = 1 << 8;
/// Force flag: the model's online error indicator flagged the step (estimated error above the
/// model's threshold, e.g. a contact outside the trained region, or the step failed): the force
/// may be inaccurate. See [`crate::rom::StepOutput::error_flag`].
pub const FORCE_MODEL_UNCERTAIN: u16 = 1 << 9;

/// Force flag: the probe is in contact and the asynchronous error check has not yet finished a
/// check of a state of this contact (MODEL_UNCERTAIN cannot be trusted to be clear yet). Only
/// with an error check attached to the loop.
pub const FORCE_UNCHECKED: u16 = 1 << 10;
/// Force flag: the force is the reduced model's, stepped beside the full model at the haptic
/// rate and corrected toward the full model's last force (`realtime::force_correction`), sent
/// whenever it is fresh; with [`FORCE_FALLBACK`] when the full model's step is busy (its last
/// force is older than [`HELD_AFTER`]).
pub const FORCE_FROM_REDUCED: u16 = 1 << 11;
/// The patched model switched its active patch lately and the force is blended from the force
/// sent before the switch to the new patch's (`realtime::switch_blend`: continuous, time constant
/// 30 ms, never against the model's force, within the force bound); it differs from the model's
/// own force by more than 1 mN.
pub const FORCE_PATCH_BLEND: u16 = 1 << 12;

/// A force older than this is flagged [`FORCE_HELD`].
pub const HELD_AFTER: Duration = Duration::from_millis(2);

/// A peer silent for this long is forgotten, so a restarted client may begin a new sequence.
pub const PEER_TIMEOUT: Duration = Duration::from_secs(1);
/// Peers whose last sequence number is remembered at once (the oldest is forgotten beyond).
pub const MAX_PEERS: usize = 64;

/// A decoded pose datagram.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseMessage {
    /// Flags (`POSE_*`).
    pub flags: u16,
    /// Sequence number, increasing per datagram (wrapping, compared in serial-number arithmetic).
    pub seq: u32,
    /// Client timestamp \[ns\], opaque to the server and echoed.
    pub client_time_ns: u64,
    /// Probe centre \[m\].
    pub position: [f64; 3],
    /// Orientation quaternion (w, x, y, z); meaningful if `POSE_ORIENTATION` is set.
    pub orientation: [f64; 4],
    /// Probe radius \[m\]; meaningful if `POSE_RADIUS` is set.
    pub radius: f64,
    /// Protocol version of the datagram (1 or 2); [`encode_pose`] writes a v1 datagram for
    /// version 1 and a v2 one otherwise.
    pub version: u8,
    /// Capsule tail \[m\] (v2); meaningful if `POSE_TAIL` is set in a v2 pose.
    pub tail: [f64; 3],
}

impl PoseMessage {
    /// The capsule tail the pose asks for: Some only for a v2 pose with `POSE_TAIL` set.
    pub fn tool_tail(&self) -> Option<[f64; 3]> {
        (self.version >= 2 && self.flags & POSE_TAIL != 0).then_some(self.tail)
    }
}

/// A force datagram.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ForceMessage {
    /// Flags (`FORCE_*`).
    pub flags: u16,
    /// Sequence number of the pose this answers.
    pub seq: u32,
    /// Sequence number of the last pose (from any peer) the loop had applied in the step that
    /// produced the force; 0 if the probe was last set through the API.
    pub applied_seq: u32,
    /// The pose's client timestamp, echoed \[ns\].
    pub client_time_ns: u64,
    /// Server time when the answer was sent, since the loop's creation \[ns\].
    pub server_time_ns: u64,
    /// Reaction force on the probe times the loop's force scale \[N\].
    pub force: [f64; 3],
    /// Surface nodes in contact.
    pub contacts: u32,
    /// Deadline misses since the loop's last reset (saturating).
    pub deadline_misses: u32,
    /// Simulated time of the step that produced the force \[s\].
    pub sim_time: f64,
    /// The loop's measured rate \[Hz\].
    pub loop_rate_hz: f32,
    /// Low 32 bits of the loop's step counter.
    pub loop_step: u32,
}

/// Why a datagram was dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DropReason {
    /// Shorter than a pose of its version.
    TooShort,
    /// Longer than a pose of its version.
    Oversized,
    /// The first four bytes are not "VHAP".
    BadMagic,
    /// Another protocol version.
    BadVersion,
    /// Not a pose.
    BadType,
    /// A non-finite number, a radius <= 0, or a zero quaternion.
    InvalidValue,
    /// Sequence number not newer than the last one from the same peer.
    OutOfOrder,
}

fn f64_at(b: &[u8], at: usize) -> f64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    f64::from_le_bytes(a)
}
fn u64_at(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}
fn u32_at(b: &[u8], at: usize) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[at..at + 4]);
    u32::from_le_bytes(a)
}
fn u16_at(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}

/// The common header: magic, version, type, flags (8 bytes) and sequence number.
fn put_header(out: &mut [u8], version: u8, kind: u8, flags: u16, seq: u32) {
    out[0..4].copy_from_slice(&MAGIC);
    out[4] = version;
    out[5] = kind;
    out[6..8].copy_from_slice(&flags.to_le_bytes());
    out[8..12].copy_from_slice(&seq.to_le_bytes());
}

/// Checks the header of a datagram whose size must be `size(version)` (None: not a version
/// spoken) and returns its version. Sizes outside every version's are checked first, so the drop
/// reason of a truncated or padded datagram does not depend on its garbage.
fn check_header(
    b: &[u8],
    sizes: (usize, usize),
    kind: u8,
    size: impl Fn(u8) -> Option<usize>,
) -> std::result::Result<u8, DropReason> {
    if b.len() < sizes.0 {
        return Err(DropReason::TooShort);
    }
    if b.len() > sizes.1 {
        return Err(DropReason::Oversized);
    }
    if b[0..4] != MAGIC {
        return Err(DropReason::BadMagic);
    }
    let Some(want) = size(b[4]) else {
        return Err(DropReason::BadVersion);
    };
    if b[5] != kind {
        return Err(DropReason::BadType);
    }
    if b.len() < want {
        return Err(DropReason::TooShort);
    }
    if b.len() > want {
        return Err(DropReason::Oversized);
    }
    Ok(b[4])
}

/// Size of a pose of protocol `version`, None if not spoken.
fn pose_size(version: u8) -> Option<usize> {
    match version {
        1 => Some(POSE_SIZE),
        2 => Some(POSE_V2_SIZE),
        _ => None,
    }
}

/// Decodes and validates a pose datagram, v1 (88 bytes) or v2 (112 bytes: with the capsule
/// tail), everything but the sequence order.
pub fn decode_pose(b: &[u8]) -> std::result::Result<PoseMessage, DropReason> {
    let version = check_header(b, (POSE_SIZE, POSE_V2_SIZE), TYPE_POSE, pose_size)?;
    let tail = if version >= 2 {
        [f64_at(b, 88), f64_at(b, 96), f64_at(b, 104)]
    } else {
        [0.0; 3]
    };
    let m = PoseMessage {
        flags: u16_at(b, 6),
        seq: u32_at(b, 8),
        client_time_ns: u64_at(b, 16),
        position: [f64_at(b, 24), f64_at(b, 32), f64_at(b, 40)],
        orientation: [f64_at(b, 48), f64_at(b, 56), f64_at(b, 64), f64_at(b, 72)],
        radius: f64_at(b, 80),
        version,
        tail,
    };
    if m.position.iter().any(|v| !v.is_finite()) {
        return Err(DropReason::InvalidValue);
    }
    if m.tool_tail().is_some_and(|t| t.iter().any(|v| !v.is_finite())) {
        return Err(DropReason::InvalidValue);
    }
    if m.flags & POSE_ORIENTATION != 0 {
        let q = m.orientation;
        if q.iter().any(|v| !v.is_finite()) || q.iter().all(|&v| v == 0.0) {
            return Err(DropReason::InvalidValue);
        }
    }
    if m.flags & POSE_RADIUS != 0 && !(m.radius.is_finite() && m.radius > 0.0) {
        return Err(DropReason::InvalidValue);
    }
    Ok(m)
}

/// Encodes a pose datagram (for Rust clients and tests): v1 (88 bytes) if `m.version` is 1,
/// else v2 (112 bytes, with the tail).
pub fn encode_pose(m: &PoseMessage) -> Vec<u8> {
    let v1 = m.version == 1;
    let mut b = vec![0u8; if v1 { POSE_SIZE } else { POSE_V2_SIZE }];
    put_header(&mut b, if v1 { 1 } else { 2 }, TYPE_POSE, m.flags, m.seq);
    b[16..24].copy_from_slice(&m.client_time_ns.to_le_bytes());
    for (k, v) in m.position.iter().enumerate() {
        b[24 + 8 * k..32 + 8 * k].copy_from_slice(&v.to_le_bytes());
    }
    for (k, v) in m.orientation.iter().enumerate() {
        b[48 + 8 * k..56 + 8 * k].copy_from_slice(&v.to_le_bytes());
    }
    b[80..88].copy_from_slice(&m.radius.to_le_bytes());
    if !v1 {
        for (k, v) in m.tail.iter().enumerate() {
            b[88 + 8 * k..96 + 8 * k].copy_from_slice(&v.to_le_bytes());
        }
    }
    b
}

/// Encodes a force datagram of protocol `version` (the answered pose's: the layout is the same
/// in v1 and v2, only the version byte differs).
pub fn encode_force(m: &ForceMessage, version: u8) -> [u8; FORCE_SIZE] {
    let mut b = [0u8; FORCE_SIZE];
    put_header(&mut b, version, TYPE_FORCE, m.flags, m.seq);
    b[12..16].copy_from_slice(&m.applied_seq.to_le_bytes());
    b[16..24].copy_from_slice(&m.client_time_ns.to_le_bytes());
    b[24..32].copy_from_slice(&m.server_time_ns.to_le_bytes());
    for (k, v) in m.force.iter().enumerate() {
        b[32 + 8 * k..40 + 8 * k].copy_from_slice(&v.to_le_bytes());
    }
    b[56..60].copy_from_slice(&m.contacts.to_le_bytes());
    b[60..64].copy_from_slice(&m.deadline_misses.to_le_bytes());
    b[64..72].copy_from_slice(&m.sim_time.to_le_bytes());
    b[72..76].copy_from_slice(&m.loop_rate_hz.to_le_bytes());
    b[76..80].copy_from_slice(&m.loop_step.to_le_bytes());
    b
}

/// Decodes a force datagram of any version spoken (for Rust clients and tests).
pub fn decode_force(b: &[u8]) -> std::result::Result<ForceMessage, DropReason> {
    check_header(b, (FORCE_SIZE, FORCE_SIZE), TYPE_FORCE, |v| {
        (1..=VERSION).contains(&v).then_some(FORCE_SIZE)
    })?;
    let mut rate = [0u8; 4];
    rate.copy_from_slice(&b[72..76]);
    Ok(ForceMessage {
        flags: u16_at(b, 6),
        seq: u32_at(b, 8),
        applied_seq: u32_at(b, 12),
        client_time_ns: u64_at(b, 16),
        server_time_ns: u64_at(b, 24),
        force: [f64_at(b, 32), f64_at(b, 40), f64_at(b, 48)],
        contacts: u32_at(b, 56),
        deadline_misses: u32_at(b, 60),
        sim_time: f64_at(b, 64),
        loop_rate_hz: f32::from_le_bytes(rate),
        loop_step: u32_at(b, 76),
    })
}

/// True if sequence number `seq` is newer than `last` (RFC 1982 serial-number arithmetic, so the
/// 32-bit counter may wrap).
pub fn seq_newer(seq: u32, last: u32) -> bool {
    (seq.wrapping_sub(last) as i32) > 0
}

/// The server's counters (all since the server started).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct HapticCounters {
    /// Datagrams received.
    pub received: u64,
    /// Valid poses applied to the loop.
    pub accepted: u64,
    /// Force datagrams sent.
    pub replied: u64,
    /// Dropped: shorter than a pose.
    pub too_short: u64,
    /// Dropped: longer than a pose.
    pub oversized: u64,
    /// Dropped: wrong magic.
    pub bad_magic: u64,
    /// Dropped: other protocol version.
    pub bad_version: u64,
    /// Dropped: not a pose.
    pub bad_type: u64,
    /// Dropped: non-finite or out-of-range values.
    pub invalid_value: u64,
    /// Dropped: sequence number not newer than the peer's last.
    pub out_of_order: u64,
    /// Replies the OS refused to send.
    pub send_errors: u64,
    /// Receive errors other than timeouts.
    pub recv_errors: u64,
    /// Poses whose radius was above `contact::MAX_PROBE_RADIUS` and clamped to it.
    pub radius_clamped: u64,
    /// Poses whose position (or capsule tail) was outside the model's box grown by
    /// `contact::POSITION_MARGIN` and clamped into it.
    pub position_clamped: u64,
    /// Poses whose capsule axis was longer than `contact::MAX_TOOL_LENGTH` and shortened
    /// towards the tip (direction kept).
    pub length_clamped: u64,
    /// Force replies scaled down to the loop's maximum force.
    pub force_clamped: u64,
    /// Loop steps whose probe was speed limited (from the loop, since it was made).
    pub speed_limited: u64,
}

impl HapticCounters {
    /// All dropped datagrams.
    pub fn dropped(&self) -> u64 {
        self.too_short
            + self.oversized
            + self.bad_magic
            + self.bad_version
            + self.bad_type
            + self.invalid_value
            + self.out_of_order
    }
}

/// Atomic twin of [`HapticCounters`], in field order.
#[derive(Default)]
struct CounterCell([AtomicU64; 16]);

impl CounterCell {
    fn bump(&self, i: usize) {
        self.0[i].fetch_add(1, Ordering::Relaxed);
    }
    fn read(&self) -> HapticCounters {
        let v: Vec<u64> = self.0.iter().map(|a| a.load(Ordering::Relaxed)).collect();
        HapticCounters {
            received: v[0],
            accepted: v[1],
            replied: v[2],
            too_short: v[3],
            oversized: v[4],
            bad_magic: v[5],
            bad_version: v[6],
            bad_type: v[7],
            invalid_value: v[8],
            out_of_order: v[9],
            send_errors: v[10],
            recv_errors: v[11],
            radius_clamped: v[12],
            position_clamped: v[13],
            force_clamped: v[14],
            length_clamped: v[15],
            speed_limited: 0,
        }
    }
}

const RECEIVED: usize = 0;
const ACCEPTED: usize = 1;
const REPLIED: usize = 2;
const SEND_ERRORS: usize = 10;
const RECV_ERRORS: usize = 11;
const RADIUS_CLAMPED: usize = 12;
const POSITION_CLAMPED: usize = 13;
const FORCE_CLAMPED: usize = 14;
const LENGTH_CLAMPED: usize = 15;

fn reason_index(r: DropReason) -> usize {
    match r {
        DropReason::TooShort => 3,
        DropReason::Oversized => 4,
        DropReason::BadMagic => 5,
        DropReason::BadVersion => 6,
        DropReason::BadType => 7,
        DropReason::InvalidValue => 8,
        DropReason::OutOfOrder => 9,
    }
}

/// The server thread and its handles.
pub(crate) struct HapticServer {
    address: SocketAddr,
    stop: Arc<AtomicBool>,
    counters: Arc<CounterCell>,
    thread: Option<JoinHandle<()>>,
}

/// How often the server wakes to check for stop when no datagram arrives.
const POLL: Duration = Duration::from_millis(20);

/// Parses `bind` and binds a UDP socket with the server's poll timeout.
pub(crate) fn bind_socket(bind: &str) -> Result<(UdpSocket, SocketAddr)> {
    let addr: SocketAddr = bind.parse().map_err(|_| {
        Error::Parameter(format!(
            "udp_bind = {bind:?} is not an address: use \"host:port\", e.g. \"127.0.0.1:0\" for any free \
             loopback port"
        ))
    })?;
    let socket = UdpSocket::bind(addr)
        .and_then(|s| s.set_read_timeout(Some(POLL)).map(|_| s))
        .map_err(|e| Error::Io(format!("cannot bind the haptic UDP socket to {addr}: {e}")))?;
    let local = socket
        .local_addr()
        .map_err(|e| Error::Io(format!("cannot read the haptic socket's address: {e}")))?;
    Ok((socket, local))
}

impl HapticServer {
    /// Starts the server thread on a socket from [`bind_socket`].
    pub(crate) fn start(
        socket: UdpSocket,
        address: SocketAddr,
        shared: Arc<Shared>,
        input: Arc<Mutex<InputSide>>,
        forces: Reader<ForceSample>,
        fallback: Option<Reader<ForceSample>>,
    ) -> Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let counters = Arc::new(CounterCell::default());
        let (st, ct) = (stop.clone(), counters.clone());
        let thread = std::thread::Builder::new()
            .name("viscera-haptics".into())
            .spawn(move || serve(socket, &st, &ct, &shared, &input, forces, fallback))
            .map_err(|e| Error::Io(format!("cannot start the haptic server thread: {e}")))?;
        Ok(Self {
            address,
            stop,
            counters,
            thread: Some(thread),
        })
    }

    pub(crate) fn address(&self) -> SocketAddr {
        self.address
    }

    pub(crate) fn counters(&self, shared: &Shared) -> HapticCounters {
        HapticCounters {
            speed_limited: shared.speed_limited.load(Ordering::Relaxed),
            ..self.counters.read()
        }
    }

    /// Stops the thread (within one poll interval) and waits for it.
    pub(crate) fn stop(mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Per-peer last sequence number, bounded to [`MAX_PEERS`] entries.
struct Peers {
    last: HashMap<SocketAddr, (u32, Instant)>,
}

impl Peers {
    /// Accepts `seq` from `peer` if it is newer than the last one (or the peer is new or was
    /// silent for [`PEER_TIMEOUT`]), and remembers it.
    fn accept(&mut self, peer: SocketAddr, seq: u32, now: Instant) -> bool {
        if let Some((last, seen)) = self.last.get_mut(&peer) {
            if now.duration_since(*seen) < PEER_TIMEOUT && !seq_newer(seq, *last) {
                return false;
            }
            *last = seq;
            *seen = now;
            return true;
        }
        if self.last.len() >= MAX_PEERS {
            self.last
                .retain(|_, (_, seen)| now.duration_since(*seen) < PEER_TIMEOUT);
            if self.last.len() >= MAX_PEERS {
                if let Some(oldest) = self.last.iter().min_by_key(|(_, (_, seen))| *seen).map(|(a, _)| *a) {
                    self.last.remove(&oldest);
                }
            }
        }
        self.last.insert(peer, (seq, now));
        true
    }
}

fn serve(
    socket: UdpSocket,
    stop: &AtomicBool,
    counters: &CounterCell,
    shared: &Shared,
    input: &Mutex<InputSide>,
    mut forces: Reader<ForceSample>,
    mut fallback: Option<Reader<ForceSample>>,
) {
    // Larger than any valid datagram, so oversized ones are seen as such (the OS truncates
    // anything beyond the buffer, which is still longer than a pose).
    let mut buf = [0u8; 2048];
    // Answer promptly on a busy machine too (best effort, like the loop thread).
    super::runner::priority::raise();
    let mut peers = Peers {
        last: HashMap::with_capacity(MAX_PEERS),
    };
    while !stop.load(Ordering::Relaxed) {
        let (len, peer) = match socket.recv_from(&mut buf) {
            Ok(x) => x,
            Err(e)
                if matches!(
                    e.kind(),
                    ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted
                ) =>
            {
                continue
            }
            Err(_) => {
                // e.g. ECONNREFUSED reported for an earlier reply to a closed port: not fatal.
                counters.bump(RECV_ERRORS);
                continue;
            }
        };
        counters.bump(RECEIVED);
        let pose = match decode_pose(&buf[..len]) {
            Ok(p) => p,
            Err(reason) => {
                counters.bump(reason_index(reason));
                continue;
            }
        };
        if !peers.accept(peer, pose.seq, Instant::now()) {
            counters.bump(reason_index(DropReason::OutOfOrder));
            continue;
        }
        counters.bump(ACCEPTED);
        // Documented ranges: clamp (counted, flagged in the reply) rather than drop, so the
        // device keeps getting forces.
        let (position, mut moved) = crate::contact::clamp_position(pose.position, shared.bbox.0, shared.bbox.1);
        // The tail: into the box, then within MAX_TOOL_LENGTH of the (clamped) tip.
        let mut shortened = false;
        let tail = pose.tool_tail().map(|t| {
            let (t, out) = crate::contact::clamp_position(t, shared.bbox.0, shared.bbox.1);
            moved |= out;
            let (t, short) = crate::contact::clamp_tail(position, t);
            shortened = short;
            t
        });
        if moved {
            counters.bump(POSITION_CLAMPED);
        }
        if shortened {
            counters.bump(LENGTH_CLAMPED);
        }
        let big = pose.flags & POSE_RADIUS != 0 && pose.radius > crate::contact::MAX_PROBE_RADIUS;
        if big {
            counters.bump(RADIUS_CLAMPED);
        }
        input.lock().unwrap_or_else(PoisonError::into_inner).update(|inp| {
            inp.active = pose.flags & POSE_ACTIVE != 0;
            inp.position = position;
            inp.tail = tail;
            if pose.flags & POSE_RADIUS != 0 {
                inp.radius = pose.radius.min(crate::contact::MAX_PROBE_RADIUS);
            }
            inp.pose_seq = pose.seq;
        });
        let model = *forces.read();
        let scale = shared.force_scale();
        let now_ns = shared.now_ns();
        let held_ns = HELD_AFTER.as_nanos() as u64;
        // With a reduced model beside the full one: its corrected force whenever it is fresh
        // (never alternating with the full model's, which would jump at every full step); else
        // the loop's force, held while the loop is busy.
        let busy = now_ns.saturating_sub(model.published_ns) > held_ns && (model.seq > 0 || fallback.is_some());
        let reduced = fallback.as_mut().and_then(|r| {
            let g = *r.read();
            (g.seq > 0 && now_ns.saturating_sub(g.published_ns) <= held_ns).then_some(g)
        });
        let f = reduced.unwrap_or(model);
        let stats = &shared.stats;
        let mut flags = 0;
        if reduced.is_some() {
            flags |= FORCE_FROM_REDUCED;
            if busy {
                flags |= FORCE_FALLBACK;
            }
        } else if busy && model.seq > 0 {
            flags |= FORCE_HELD;
        }
        if f.unchecked {
            flags |= FORCE_UNCHECKED;
        }
        if f.blending {
            flags |= FORCE_PATCH_BLEND;
        }
        if f.contacts > 0 {
            flags |= FORCE_CONTACT;
        }
        if shared.running.load(Ordering::Relaxed) {
            flags |= FORCE_RUNNING;
        }
        if stats.missed_recently(now_ns, 1_000_000_000) {
            flags |= FORCE_OVERRUN;
        }
        if f.probe_active {
            flags |= FORCE_PROBE_ACTIVE;
        }
        if !f.converged && f.seq > 0 {
            flags |= FORCE_NOT_CONVERGED;
        }
        if f.fallback {
            flags |= FORCE_FALLBACK;
        }
        if f.error_flag {
            flags |= FORCE_MODEL_UNCERTAIN;
        }
        if moved || big || shortened || f.pose_limited {
            flags |= FORCE_POSE_LIMITED;
        }
        let (force, clamped) = crate::contact::bound_force(f.force.map(|v| v * scale), shared.max_force);
        if clamped {
            counters.bump(FORCE_CLAMPED);
        }
        if clamped || f.limited {
            flags |= FORCE_LIMITED;
        }
        let reply = ForceMessage {
            flags,
            seq: pose.seq,
            applied_seq: f.pose_seq,
            client_time_ns: pose.client_time_ns,
            server_time_ns: now_ns,
            force,
            contacts: f.contacts.min(u32::MAX as usize) as u32,
            deadline_misses: stats.misses().min(u32::MAX as u64) as u32,
            sim_time: f.time,
            loop_rate_hz: stats.rate() as f32,
            loop_step: f.seq as u32,
        };
        match socket.send_to(&encode_force(&reply, pose.version), peer) {
            Ok(_) => counters.bump(REPLIED),
            Err(_) => counters.bump(SEND_ERRORS),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose() -> PoseMessage {
        PoseMessage {
            flags: POSE_ACTIVE | POSE_RADIUS,
            seq: 7,
            client_time_ns: 123_456_789,
            position: [0.01, -0.02, 0.03],
            orientation: [1.0, 0.0, 0.0, 0.0],
            radius: 0.005,
            version: 1,
            tail: [0.0; 3],
        }
    }

    #[test]
    fn pose_and_force_round_trip_through_bytes() {
        let p = pose();
        assert_eq!(encode_pose(&p).len(), POSE_SIZE);
        assert_eq!(decode_pose(&encode_pose(&p)), Ok(p));
        assert_eq!(p.tool_tail(), None);
        // v2 with a tail: 112 bytes, the tail decoded; a v1 pose ignores the (v2) tail flag.
        let c = PoseMessage {
            flags: POSE_ACTIVE | POSE_TAIL,
            version: 2,
            tail: [0.04, -0.02, 0.03],
            ..p
        };
        assert_eq!(encode_pose(&c).len(), POSE_V2_SIZE);
        assert_eq!(decode_pose(&encode_pose(&c)), Ok(c));
        assert_eq!(c.tool_tail(), Some([0.04, -0.02, 0.03]));
        let v1 = PoseMessage {
            version: 1,
            tail: [0.0; 3],
            ..c
        };
        assert_eq!(decode_pose(&encode_pose(&v1)).unwrap().tool_tail(), None);
        let f = ForceMessage {
            flags: FORCE_CONTACT | FORCE_RUNNING,
            seq: 7,
            applied_seq: 6,
            client_time_ns: 1,
            server_time_ns: 2,
            force: [0.1, 0.2, -0.3],
            contacts: 4,
            deadline_misses: 5,
            sim_time: 1.5,
            loop_rate_hz: 999.5,
            loop_step: 1500,
        };
        for version in [1, 2] {
            let b = encode_force(&f, version);
            assert_eq!(b[4], version);
            assert_eq!(decode_force(&b), Ok(f));
        }
    }

    #[test]
    fn malformed_poses_are_rejected_with_their_reason() {
        let good = encode_pose(&pose());
        assert_eq!(decode_pose(&good[..40]), Err(DropReason::TooShort));
        let mut long = good.to_vec();
        long.push(0);
        assert_eq!(decode_pose(&long), Err(DropReason::Oversized));
        let mut b = good.clone();
        b[0] = b'X';
        assert_eq!(decode_pose(&b), Err(DropReason::BadMagic));
        let mut b = good.clone();
        b[4] = 3;
        assert_eq!(decode_pose(&b), Err(DropReason::BadVersion));
        // The size must be the version's: an 88-byte v2 is short, a 112-byte v1 oversized.
        let mut b = good.clone();
        b[4] = 2;
        assert_eq!(decode_pose(&b), Err(DropReason::TooShort));
        let mut b = encode_pose(&PoseMessage { version: 2, ..pose() });
        b[4] = 1;
        assert_eq!(decode_pose(&b), Err(DropReason::Oversized));
        let mut b = encode_pose(&PoseMessage { version: 2, ..pose() });
        b.push(0);
        assert_eq!(decode_pose(&b), Err(DropReason::Oversized));
        // A non-finite tail is dropped only when the tail flag says it is valid.
        let nan_tail = PoseMessage {
            version: 2,
            tail: [f64::NAN, 0.0, 0.0],
            ..pose()
        };
        assert!(decode_pose(&encode_pose(&nan_tail)).is_ok());
        let flagged = PoseMessage {
            flags: POSE_ACTIVE | POSE_TAIL,
            ..nan_tail
        };
        assert_eq!(decode_pose(&encode_pose(&flagged)), Err(DropReason::InvalidValue));
        let mut b = good.clone();
        b[5] = TYPE_FORCE;
        assert_eq!(decode_pose(&b), Err(DropReason::BadType));
        let mut b = good.clone();
        b[24..32].copy_from_slice(&f64::NAN.to_le_bytes());
        assert_eq!(decode_pose(&b), Err(DropReason::InvalidValue));
        let mut b = good.clone();
        b[80..88].copy_from_slice(&(-1.0f64).to_le_bytes());
        assert_eq!(decode_pose(&b), Err(DropReason::InvalidValue));
        // A radius that is too large is not dropped: the server clamps it (and counts it).
        let mut b = good;
        b[80..88].copy_from_slice(&1e9f64.to_le_bytes());
        assert!(decode_pose(&b).is_ok());
        // A bad radius is fine when the radius flag is clear.
        let mut p = pose();
        p.flags = POSE_ACTIVE;
        p.radius = f64::NAN;
        assert!(decode_pose(&encode_pose(&p)).is_ok());
    }

    #[test]
    fn sequence_numbers_compare_across_wrap_around() {
        assert!(seq_newer(2, 1));
        assert!(!seq_newer(1, 1));
        assert!(!seq_newer(1, 2));
        assert!(seq_newer(0, u32::MAX));
        let mut peers = Peers { last: HashMap::new() };
        let a: SocketAddr = "127.0.0.1:1000".parse().unwrap();
        let t = Instant::now();
        assert!(peers.accept(a, 5, t));
        assert!(!peers.accept(a, 5, t));
        assert!(!peers.accept(a, 4, t));
        assert!(peers.accept(a, 6, t));
        // After the timeout a restarted client may start again from 1.
        assert!(peers.accept(a, 1, t + PEER_TIMEOUT));
        for port in 0..(2 * MAX_PEERS as u16) {
            let p = SocketAddr::from(([127, 0, 0, 1], 2000 + port));
            assert!(peers.accept(p, 1, t));
        }
        assert!(peers.last.len() <= MAX_PEERS);
    }
}
