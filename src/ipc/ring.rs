//! A bounded single-producer single-consumer queue for `Copy` values: the hand-over between the
//! real-time thread and the threads around it. Allocated once; `push` and `pop` never allocate,
//! lock or block. A full queue refuses the value (the caller counts the drop).

use std::cell::UnsafeCell;
use std::mem::MaybeUninit;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

struct Ring<T> {
    slots: Box<[UnsafeCell<MaybeUninit<T>>]>,
    /// Next slot to read (owned by the consumer).
    head: AtomicUsize,
    /// Next slot to write (owned by the producer).
    tail: AtomicUsize,
}

// The producer only writes slots the consumer has released and vice versa (acquire/release on
// head and tail), so sharing across the two threads is sound for Send values.
unsafe impl<T: Send> Sync for Ring<T> {}
unsafe impl<T: Send> Send for Ring<T> {}

/// The writing end.
pub struct Producer<T> {
    ring: Arc<Ring<T>>,
}

/// The reading end.
pub struct Consumer<T> {
    ring: Arc<Ring<T>>,
}

/// A queue holding at most `capacity` values.
pub fn channel<T: Copy + Send>(capacity: usize) -> (Producer<T>, Consumer<T>) {
    assert!(capacity > 0);
    // One slot stays empty to tell full from empty.
    let slots = (0..capacity + 1)
        .map(|_| UnsafeCell::new(MaybeUninit::uninit()))
        .collect();
    let ring = Arc::new(Ring {
        slots,
        head: AtomicUsize::new(0),
        tail: AtomicUsize::new(0),
    });
    (
        Producer {
            ring: Arc::clone(&ring),
        },
        Consumer { ring },
    )
}

impl<T: Copy + Send> Producer<T> {
    /// Appends `value`, or hands it back if the queue is full.
    pub fn push(&mut self, value: T) -> Result<(), T> {
        let r = &*self.ring;
        let tail = r.tail.load(Ordering::Relaxed);
        let next = (tail + 1) % r.slots.len();
        if next == r.head.load(Ordering::Acquire) {
            return Err(value);
        }
        // SAFETY: slot `tail` is not visible to the consumer until `tail` is published below.
        unsafe { (*r.slots[tail].get()).write(value) };
        r.tail.store(next, Ordering::Release);
        Ok(())
    }
}

impl<T: Copy + Send> Consumer<T> {
    /// Takes the oldest value, if any.
    pub fn pop(&mut self) -> Option<T> {
        let r = &*self.ring;
        let head = r.head.load(Ordering::Relaxed);
        if head == r.tail.load(Ordering::Acquire) {
            return None;
        }
        // SAFETY: the producer published this slot (tail moved past it) and will not touch it
        // again until `head` moves on.
        let value = unsafe { (*r.slots[head].get()).assume_init() };
        r.head.store((head + 1) % r.slots.len(), Ordering::Release);
        Some(value)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_order_and_refuses_when_full() {
        let (mut p, mut c) = channel::<u32>(3);
        assert!(p.push(1).is_ok() && p.push(2).is_ok() && p.push(3).is_ok());
        assert_eq!(p.push(4), Err(4));
        assert_eq!(c.pop(), Some(1));
        assert!(p.push(4).is_ok());
        assert_eq!(
            [c.pop(), c.pop(), c.pop(), c.pop()],
            [Some(2), Some(3), Some(4), None]
        );
    }

    #[test]
    fn crosses_threads_without_loss() {
        let (mut p, mut c) = channel::<u64>(64);
        let t = std::thread::spawn(move || {
            for i in 0..100_000u64 {
                while p.push(i).is_err() {
                    std::hint::spin_loop();
                }
            }
        });
        let mut next = 0;
        while next < 100_000 {
            if let Some(v) = c.pop() {
                assert_eq!(v, next);
                next += 1;
            }
        }
        t.join().unwrap();
    }
}
