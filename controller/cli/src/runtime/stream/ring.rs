//! A preallocated lock-free single-producer single-consumer ring of `Copy` values: the control
//! loop pushes (no allocation, no lock, no system call: two atomic loads and one store), the
//! trace writer thread pops. A full ring refuses the value and counts it: the loop never waits
//! for the writer.

use std::cell::UnsafeCell;
use std::mem::MaybeUninit;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;

struct Shared<T> {
    slots: Box<[UnsafeCell<MaybeUninit<T>>]>,
    mask: usize,
    /// Values pushed (next slot to write, modulo the capacity); written by the producer only.
    head: AtomicUsize,
    /// Values popped; written by the consumer only.
    tail: AtomicUsize,
    /// Values refused because the ring was full.
    dropped: AtomicU64,
    /// Set when the producer is dropped (Release: every push before it is visible).
    closed: AtomicBool,
}

// SAFETY: a slot is written only by the one producer while it is free (head - tail < capacity)
// and read only by the one consumer after the producer published it (Release store of head,
// Acquire load by the consumer); T: Copy has no drop.
unsafe impl<T: Copy + Send> Sync for Shared<T> {}
unsafe impl<T: Copy + Send> Send for Shared<T> {}

/// The loop's end of the ring.
pub struct Producer<T> {
    shared: Arc<Shared<T>>,
}

/// The writer's end of the ring.
pub struct Consumer<T> {
    shared: Arc<Shared<T>>,
}

/// A ring of at least `capacity` slots (rounded up to a power of two), allocated here.
pub fn ring<T: Copy + Send>(capacity: usize) -> (Producer<T>, Consumer<T>) {
    let n = capacity.max(2).next_power_of_two();
    let slots: Box<[UnsafeCell<MaybeUninit<T>>]> = (0..n).map(|_| UnsafeCell::new(MaybeUninit::uninit())).collect();
    // Touch every page now, so the loop's pushes take no page fault and the resident memory
    // is flat from the start.
    for slot in slots.iter().filter(|_| std::mem::size_of::<T>() > 0) {
        // SAFETY: writing a byte into an uninitialised slot we own (no reads of it).
        unsafe { std::ptr::write_volatile(slot.get().cast::<u8>(), 0) };
    }
    let shared = Arc::new(Shared {
        slots,
        mask: n - 1,
        head: AtomicUsize::new(0),
        tail: AtomicUsize::new(0),
        dropped: AtomicU64::new(0),
        closed: AtomicBool::new(false),
    });
    (Producer { shared: shared.clone() }, Consumer { shared })
}

impl<T: Copy + Send> Producer<T> {
    /// Put `v` into the ring; `false` (and counted in [`Producer::dropped`]) when it is full.
    #[inline]
    pub fn push(&mut self, v: T) -> bool {
        let s = &*self.shared;
        let head = s.head.load(Ordering::Relaxed);
        let tail = s.tail.load(Ordering::Acquire);
        if head.wrapping_sub(tail) > s.mask {
            s.dropped.fetch_add(1, Ordering::Relaxed);
            return false;
        }
        // SAFETY: the slot is free (see `Shared`), and only this producer writes slots.
        unsafe { (*s.slots[head & s.mask].get()).write(v) };
        s.head.store(head.wrapping_add(1), Ordering::Release);
        true
    }

    /// Values refused so far because the ring was full.
    pub fn dropped(&self) -> u64 {
        self.shared.dropped.load(Ordering::Relaxed)
    }

    /// Number of slots.
    pub fn capacity(&self) -> usize {
        self.shared.mask + 1
    }
}

impl<T> Drop for Producer<T> {
    fn drop(&mut self) {
        self.shared.closed.store(true, Ordering::Release);
    }
}

impl<T: Copy + Send> Consumer<T> {
    /// The oldest value, if any.
    #[inline]
    pub fn pop(&mut self) -> Option<T> {
        let s = &*self.shared;
        let tail = s.tail.load(Ordering::Relaxed);
        let head = s.head.load(Ordering::Acquire);
        if tail == head {
            return None;
        }
        // SAFETY: the producer published this slot (Acquire above) and does not reuse it
        // before the Release store of `tail` below.
        let v = unsafe { (*s.slots[tail & s.mask].get()).assume_init_read() };
        s.tail.store(tail.wrapping_add(1), Ordering::Release);
        Some(v)
    }

    /// Values refused by the producer so far.
    pub fn dropped(&self) -> u64 {
        self.shared.dropped.load(Ordering::Relaxed)
    }

    /// Whether the producer end is gone: once true, every value it pushed can be popped (check
    /// it before the last `pop`, not after).
    pub fn producer_gone(&self) -> bool {
        self.shared.closed.load(Ordering::Acquire)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn values_come_out_in_order_and_a_full_ring_refuses_and_counts() {
        let (mut p, mut c) = ring::<u64>(4);
        assert_eq!(p.capacity(), 4);
        for v in 0..4 {
            assert!(p.push(v));
        }
        assert!(!p.push(99));
        assert_eq!(p.dropped(), 1);
        assert_eq!(c.pop(), Some(0));
        assert!(p.push(4));
        assert_eq!((1..5).map(|_| c.pop().unwrap()).collect::<Vec<_>>(), vec![1, 2, 3, 4]);
        assert_eq!(c.pop(), None);
        assert_eq!(c.dropped(), 1);
    }

    /// A writer made slow on purpose: the producer never waits, every value is either delivered
    /// (in order, exactly once) or counted as dropped.
    #[test]
    fn a_slow_consumer_loses_values_that_are_counted_never_blocks_the_producer() {
        const N: u64 = 20_000;
        let (mut p, mut c) = ring::<u64>(64);
        let reader = std::thread::spawn(move || {
            let mut got = Vec::new();
            loop {
                let gone = c.producer_gone();
                match c.pop() {
                    Some(v) => {
                        got.push(v);
                        std::thread::sleep(Duration::from_micros(50));
                    }
                    None if gone => break,
                    None => std::thread::sleep(Duration::from_micros(50)),
                }
            }
            (got, c.dropped())
        });
        let mut accepted = 0u64;
        for v in 0..N {
            accepted += p.push(v) as u64;
        }
        let dropped = p.dropped();
        drop(p);
        let (got, dropped_seen) = reader.join().unwrap();
        assert_eq!(dropped_seen, dropped);
        assert_eq!(accepted + dropped, N);
        assert_eq!(got.len() as u64, accepted);
        assert!(dropped > 0, "the consumer was slow on purpose: some values must have been dropped");
        assert!(got.windows(2).all(|w| w[0] < w[1]), "delivered out of order or twice");
    }
}
