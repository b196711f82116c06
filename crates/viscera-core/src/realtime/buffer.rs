//! A lock-free single-producer single-consumer triple buffer (std atomics only).
//!
//! Three slots: the writer owns one (the back buffer), the reader owns one (the front buffer) and
//! the third is the hand-over slot, whose index (plus a "fresh" bit) sits in one atomic byte.
//! Publishing swaps the back buffer with the hand-over slot; reading swaps the front buffer with
//! it if it holds something fresh. Neither side ever waits for the other and the reader always
//! sees a complete value: the latest one published, or the one it already had. The real-time loop
//! writes snapshots this way and reads probe input this way, so it never blocks on a slower thread.
//! Slots are written in place, so values holding heap buffers (surface positions) are reused and
//! publishing allocates nothing.

use std::cell::UnsafeCell;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;

/// Set in the hand-over byte when its slot holds a value the reader has not taken yet.
const FRESH: u8 = 0b100;
/// Mask of the slot index in the hand-over byte.
const INDEX: u8 = 0b011;

struct Shared<T> {
    slots: [UnsafeCell<T>; 3],
    /// Index of the hand-over slot, | FRESH if it holds an unread value.
    middle: AtomicU8,
}

// SAFETY: the slot indices held by the writer, the reader and `middle` are always a permutation
// of {0, 1, 2} (each swap exchanges one owned index with the hand-over index), so a slot is only
// ever accessed by the one side that owns its index; the AcqRel swaps order each side's accesses
// to a slot before the other side takes it over. T: Send because values cross threads.
unsafe impl<T: Send> Sync for Shared<T> {}

/// The producing half: fill [`Writer::back_mut`] in place, then [`Writer::publish`].
pub struct Writer<T> {
    shared: Arc<Shared<T>>,
    back: u8,
}

/// The consuming half: [`Reader::read`] returns the latest published value.
pub struct Reader<T> {
    shared: Arc<Shared<T>>,
    front: u8,
}

/// A triple buffer whose three slots start as copies of `initial`.
pub fn triple_buffer<T: Clone + Send>(initial: T) -> (Writer<T>, Reader<T>) {
    let shared = Arc::new(Shared {
        slots: [
            UnsafeCell::new(initial.clone()),
            UnsafeCell::new(initial.clone()),
            UnsafeCell::new(initial),
        ],
        middle: AtomicU8::new(1),
    });
    (
        Writer {
            shared: shared.clone(),
            back: 0,
        },
        Reader { shared, front: 2 },
    )
}

impl<T: Send> Writer<T> {
    /// The back buffer, to be overwritten in place. It holds an older value (not necessarily the
    /// last one published), so write every field that matters.
    pub fn back_mut(&mut self) -> &mut T {
        // SAFETY: the writer owns slot `back` (see the Sync impl).
        unsafe { &mut *self.shared.slots[self.back as usize].get() }
    }

    /// Makes the back buffer the latest value and takes the old hand-over slot as the new back
    /// buffer. Wait-free.
    pub fn publish(&mut self) {
        let old = self.shared.middle.swap(self.back | FRESH, Ordering::AcqRel);
        self.back = old & INDEX;
    }
}

impl<T: Send> Reader<T> {
    /// The latest published value (or the one returned last time if nothing new was published).
    /// Wait-free.
    pub fn read(&mut self) -> &T {
        if self.has_fresh() {
            let old = self.shared.middle.swap(self.front, Ordering::AcqRel);
            self.front = old & INDEX;
        }
        // SAFETY: the reader owns slot `front` (see the Sync impl).
        unsafe { &*self.shared.slots[self.front as usize].get() }
    }

    /// True if a value was published since the last [`Reader::read`].
    pub fn has_fresh(&self) -> bool {
        self.shared.middle.load(Ordering::Acquire) & FRESH != 0
    }
}

// SAFETY: each half only touches the slot it owns (see the Sync impl of Shared), so moving a half
// to another thread is sound when T itself may cross threads.
unsafe impl<T: Send> Send for Writer<T> {}
// SAFETY: as for Writer.
unsafe impl<T: Send> Send for Reader<T> {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reader_sees_the_latest_published_value() {
        let (mut w, mut r) = triple_buffer(0u32);
        assert_eq!(*r.read(), 0);
        *w.back_mut() = 1;
        assert_eq!(*r.read(), 0, "unpublished writes are invisible");
        w.publish();
        assert!(r.has_fresh());
        assert_eq!(*r.read(), 1);
        assert!(!r.has_fresh());
        for v in 2..10 {
            *w.back_mut() = v;
            w.publish();
        }
        assert_eq!(*r.read(), 9, "intermediate values are skipped");
        assert_eq!(*r.read(), 9);
    }

    #[test]
    fn values_stay_whole_and_ordered_across_threads() {
        // Each value is 64 copies of its sequence number: a torn read would mix two of them. The
        // producer publishes until the reader has seen 20000 distinct values, so the two threads
        // really overlap however the OS schedules them.
        use std::sync::atomic::AtomicBool;
        let (mut w, mut r) = triple_buffer(vec![0u64; 64]);
        let done = Arc::new(AtomicBool::new(false));
        let stop = done.clone();
        let producer = std::thread::spawn(move || {
            let mut seq = 0u64;
            while !stop.load(Ordering::Relaxed) {
                seq += 1;
                w.back_mut().iter_mut().for_each(|v| *v = seq);
                w.publish();
            }
            seq
        });
        let (mut last, mut distinct) = (0, 0);
        let t0 = std::time::Instant::now();
        while distinct < 20_000 {
            // a hang guard only: a loaded machine may starve either thread for a while
            assert!(t0.elapsed().as_secs() < 300, "reader saw only {distinct} values");
            let v = r.read();
            let seq = v[0];
            assert!(v.iter().all(|&x| x == seq), "torn read at {seq}");
            assert!(seq >= last, "went back from {last} to {seq}");
            if seq > last {
                distinct += 1;
            }
            last = seq;
        }
        done.store(true, Ordering::Relaxed);
        let published = producer.join().unwrap();
        assert!(published >= last);
    }
}
