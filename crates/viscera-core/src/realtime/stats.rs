//! Loop statistics written by the real-time thread with relaxed atomics and read from any thread.
//!
//! Step times go into a fixed logarithmic histogram (2% wide bins from 100 ns to 1 s), so the
//! median and the 99.9th percentile cover every step since the last reset at a fixed memory cost
//! and a one-increment cost per step; quantiles are read at the bin's geometric centre (within 1%).

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// Lower edge of the first histogram bin [ns].
const MIN_NS: f64 = 100.0;
/// Ratio of consecutive bin edges.
const GROWTH: f64 = 1.02;
/// Number of bins: 100 ns * 1.02^814 ~ 1 s (longer steps land in the last bin).
const BINS: usize = 814;

/// A consistent-enough copy of the loop's statistics (fields are read one by one while the loop
/// runs).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LoopStats {
    /// Steps per second over the last complete one-second window (the average since the start
    /// until the first window completes) \[Hz\].
    pub rate_hz: f64,
    /// The rate the loop was asked for \[Hz\].
    pub target_hz: f64,
    /// Median wall time of a step (input read, solve, publish) \[s\].
    pub step_median_s: f64,
    /// 99.9th percentile of the step time \[s\].
    pub step_p999_s: f64,
    /// Longest step \[s\].
    pub step_max_s: f64,
    /// Steps that ended after their deadline (the start of the next slot).
    pub deadline_misses: u64,
    /// Slots skipped to keep the schedule after overruns (the clock is kept, not stretched).
    pub skipped_slots: u64,
    /// Steps taken since the last reset.
    pub steps: u64,
    /// Steps whose Newton iteration hit its limit (the state still advanced).
    pub newton_limit_hits: u64,
    /// Times the state was reset because it became non-finite.
    pub recoveries: u64,
    /// Patch switches of a patched model (0 for the other models).
    pub patch_switches: u64,
    /// Steps whose haptic force was blended across a patch switch (datagram flag PATCH_BLEND).
    pub blended_steps: u64,
    /// True while the loop thread runs.
    pub running: bool,
    /// True if the loop thread got real-time (SCHED_FIFO) scheduling.
    pub realtime_priority: bool,
}

/// The atomics behind [`LoopStats`].
pub(crate) struct StatsCell {
    bins: Vec<AtomicU64>,
    steps: AtomicU64,
    misses: AtomicU64,
    skipped: AtomicU64,
    newton: AtomicU64,
    recoveries: AtomicU64,
    switches: AtomicU64,
    blended: AtomicU64,
    max_ns: AtomicU64,
    rate_bits: AtomicU64,
    /// Time of the last deadline miss since the loop's epoch [ns] + 1 (0: never).
    last_miss_ns: AtomicU64,
}

fn bin_of(ns: u64) -> usize {
    let x = ns as f64;
    if x <= MIN_NS {
        return 0;
    }
    ((x / MIN_NS).ln() / GROWTH.ln()).floor().min((BINS - 1) as f64) as usize
}

fn bin_centre_s(bin: usize) -> f64 {
    MIN_NS * GROWTH.powf(bin as f64 + 0.5) * 1e-9
}

impl StatsCell {
    pub(crate) fn new() -> Self {
        Self {
            bins: (0..BINS).map(|_| AtomicU64::new(0)).collect(),
            steps: AtomicU64::new(0),
            misses: AtomicU64::new(0),
            skipped: AtomicU64::new(0),
            newton: AtomicU64::new(0),
            recoveries: AtomicU64::new(0),
            switches: AtomicU64::new(0),
            blended: AtomicU64::new(0),
            max_ns: AtomicU64::new(0),
            rate_bits: AtomicU64::new(0),
            last_miss_ns: AtomicU64::new(0),
        }
    }

    /// Records one step's wall time.
    pub(crate) fn record_step(&self, elapsed: Duration) {
        let ns = elapsed.as_nanos().min(u64::MAX as u128) as u64;
        self.bins[bin_of(ns)].fetch_add(1, Ordering::Relaxed);
        self.max_ns.fetch_max(ns, Ordering::Relaxed);
        self.steps.fetch_add(1, Ordering::Relaxed);
    }

    /// Records an overrun that skipped `skipped` slots, at `now_ns` since the epoch.
    pub(crate) fn record_miss(&self, skipped: u64, now_ns: u64) {
        self.misses.fetch_add(1, Ordering::Relaxed);
        self.skipped.fetch_add(skipped, Ordering::Relaxed);
        self.last_miss_ns.store(now_ns.saturating_add(1), Ordering::Relaxed);
    }

    pub(crate) fn record_newton_limit(&self) {
        self.newton.fetch_add(1, Ordering::Relaxed);
    }

    pub(crate) fn record_recovery(&self) {
        self.recoveries.fetch_add(1, Ordering::Relaxed);
    }

    /// A step that began with a patch switch (`switched`) and/or sent a blended force.
    pub(crate) fn record_patch_step(&self, switched: bool, blended: bool) {
        if switched {
            self.switches.fetch_add(1, Ordering::Relaxed);
        }
        if blended {
            self.blended.fetch_add(1, Ordering::Relaxed);
        }
    }

    pub(crate) fn set_rate(&self, hz: f64) {
        self.rate_bits.store(hz.to_bits(), Ordering::Relaxed);
    }

    /// The last published rate [Hz].
    pub(crate) fn rate(&self) -> f64 {
        f64::from_bits(self.rate_bits.load(Ordering::Relaxed))
    }

    /// True if a deadline was missed within `window_ns` before `now_ns`.
    pub(crate) fn missed_recently(&self, now_ns: u64, window_ns: u64) -> bool {
        let t = self.last_miss_ns.load(Ordering::Relaxed);
        t != 0 && now_ns.saturating_sub(t - 1) < window_ns
    }

    /// Total deadline misses.
    pub(crate) fn misses(&self) -> u64 {
        self.misses.load(Ordering::Relaxed)
    }

    /// Zeroes everything. Called by the loop thread itself (or while it is stopped), so no step is
    /// recorded concurrently.
    pub(crate) fn clear(&self) {
        for b in &self.bins {
            b.store(0, Ordering::Relaxed);
        }
        for a in [
            &self.steps,
            &self.misses,
            &self.skipped,
            &self.newton,
            &self.recoveries,
            &self.switches,
            &self.blended,
            &self.max_ns,
            &self.rate_bits,
            &self.last_miss_ns,
        ] {
            a.store(0, Ordering::Relaxed);
        }
    }

    /// Reads the counters and the step-time quantiles.
    pub(crate) fn snapshot(&self, target_hz: f64, running: bool) -> LoopStats {
        let counts: Vec<u64> = self.bins.iter().map(|b| b.load(Ordering::Relaxed)).collect();
        let total: u64 = counts.iter().sum();
        let quantile = |q: f64| -> f64 {
            if total == 0 {
                return 0.0;
            }
            let rank = ((q * total as f64).ceil() as u64).clamp(1, total);
            let mut cum = 0;
            for (i, c) in counts.iter().enumerate() {
                cum += c;
                if cum >= rank {
                    return bin_centre_s(i);
                }
            }
            bin_centre_s(BINS - 1)
        };
        LoopStats {
            rate_hz: f64::from_bits(self.rate_bits.load(Ordering::Relaxed)),
            target_hz,
            step_median_s: quantile(0.5),
            step_p999_s: quantile(0.999),
            step_max_s: self.max_ns.load(Ordering::Relaxed) as f64 * 1e-9,
            deadline_misses: self.misses.load(Ordering::Relaxed),
            skipped_slots: self.skipped.load(Ordering::Relaxed),
            steps: self.steps.load(Ordering::Relaxed),
            newton_limit_hits: self.newton.load(Ordering::Relaxed),
            recoveries: self.recoveries.load(Ordering::Relaxed),
            patch_switches: self.switches.load(Ordering::Relaxed),
            blended_steps: self.blended.load(Ordering::Relaxed),
            running,
            realtime_priority: false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_come_from_the_histogram_within_its_resolution() {
        let s = StatsCell::new();
        // 998 steps of 10 us, 2 of 5 ms: median 10 us, p99.9 the slow ones.
        for _ in 0..998 {
            s.record_step(Duration::from_micros(10));
        }
        for _ in 0..2 {
            s.record_step(Duration::from_millis(5));
        }
        let st = s.snapshot(1000.0, false);
        assert_eq!(st.steps, 1000);
        assert!((st.step_median_s / 10e-6 - 1.0).abs() < 0.02, "{}", st.step_median_s);
        assert!((st.step_p999_s / 5e-3 - 1.0).abs() < 0.02, "{}", st.step_p999_s);
        assert!((st.step_max_s - 5e-3).abs() < 1e-12);
        s.clear();
        assert_eq!(s.snapshot(1000.0, false).steps, 0);
    }

    #[test]
    fn extreme_durations_land_in_the_end_bins() {
        assert_eq!(bin_of(0), 0);
        assert_eq!(bin_of(u64::MAX), BINS - 1);
        assert!(bin_centre_s(BINS - 1) > 0.9);
    }
}
