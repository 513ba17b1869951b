//! Admission control: a call is accepted or refused before any image is decoded, and decoding runs in a
//! bounded pool, so refusals cost microseconds and memory is bounded by configuration, not by clients.
//!
//! Two limits, checked in this order:
//! 1. Queue capacity ([`Admission::reserve`]): a Segment call reserves its (scene, SKU) items against
//!    `--max-queue` the moment it arrives. Reserved items count as queued while the call waits for a
//!    decode slot and decodes, so the check covers work that has not reached the batcher yet; a call
//!    that does not fit is refused with RESOURCE_EXHAUSTED without touching its image.
//! 2. Decode slots ([`DecodePool`]): at most `--decode-concurrency` calls decode images (scenes and
//!    patch photos) at once. A call whose deadline passes while it waits for a slot is answered
//!    DEADLINE_EXCEEDED and never decoded.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use super::error::ApiError;

/// Bounds concurrent image decoding (scenes, patch photos, stored patches being re-embedded).
pub struct DecodePool {
    slots: Arc<Semaphore>,
    size: usize,
    decodes: AtomicU64,
    expired: AtomicU64,
}

impl DecodePool {
    /// `size` 0: one slot per core (decoding is CPU-bound; more slots only add memory).
    pub fn new(size: usize) -> Self {
        let size = if size == 0 {
            std::thread::available_parallelism().map_or(2, |n| n.get())
        } else {
            size
        };
        Self {
            slots: Arc::new(Semaphore::new(size)),
            size,
            decodes: AtomicU64::new(0),
            expired: AtomicU64::new(0),
        }
    }

    pub fn size(&self) -> usize {
        self.size
    }

    /// Waits for a decode slot, at most until `deadline`. The slot is held until the permit drops.
    pub async fn acquire(&self, deadline: Option<Instant>) -> Result<DecodePermit, ApiError> {
        let wait = self.slots.clone().acquire_owned();
        let permit = match deadline {
            Some(d) => match tokio::time::timeout_at(d.into(), wait).await {
                Ok(p) => p,
                Err(_) => {
                    self.expired.fetch_add(1, Ordering::Relaxed);
                    metrics::counter!("skupatch_calls_expired_before_decode_total").increment(1);
                    return Err(ApiError::DeadlineExceeded(
                        "the deadline passed while the request waited for a decode slot".into(),
                    ));
                }
            },
            None => wait.await,
        }
        // The semaphore is never closed.
        .map_err(ApiError::internal)?;
        self.decodes.fetch_add(1, Ordering::Relaxed);
        metrics::counter!("skupatch_decodes_total").increment(1);
        Ok(DecodePermit { _permit: permit })
    }

    /// Calls that got a decode slot so far (each decodes its images once).
    pub fn decodes(&self) -> u64 {
        self.decodes.load(Ordering::Relaxed)
    }

    /// Calls whose deadline passed while waiting for a slot.
    pub fn expired(&self) -> u64 {
        self.expired.load(Ordering::Relaxed)
    }
}

/// A decode slot; moved into the blocking task that decodes.
pub struct DecodePermit {
    _permit: OwnedSemaphorePermit,
}

/// Items admitted but not yet in the batcher's queue, checked against its capacity.
pub struct Admission {
    max_queue: usize,
    reserved: Arc<Mutex<usize>>,
    refused: AtomicU64,
    /// Moving average of the model's time per item (microseconds), for the retry pushback.
    item_us: AtomicU64,
}

/// Before any call has been served: the shipped checkpoint's order of magnitude on 2 cores.
const FIRST_ITEM_ESTIMATE: Duration = Duration::from_millis(100);
/// The pushback never asks a client to wait longer than this.
const MAX_PUSHBACK: Duration = Duration::from_secs(10);

impl Admission {
    pub fn new(max_queue: usize) -> Self {
        Self {
            max_queue: max_queue.max(1),
            reserved: Arc::new(Mutex::new(0)),
            refused: AtomicU64::new(0),
            item_us: AtomicU64::new(FIRST_ITEM_ESTIMATE.as_micros() as u64),
        }
    }

    /// Feeds the pushback estimate: a batch of `batch_size` items took `compute`.
    pub fn observe_service(&self, compute: Duration, batch_size: usize) {
        let per_item = compute.as_micros() as u64 / batch_size.max(1) as u64;
        // An eighth of each new figure: steady under noise, a few calls to follow a change.
        let _ = self
            .item_us
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |old| {
                Some((old * 7 + per_item) / 8)
            });
    }

    /// How long until `excess` more queue places have drained, at the measured service time.
    pub fn pushback(&self, excess: usize) -> Duration {
        let us = self.item_us.load(Ordering::Relaxed) * excess.max(1) as u64;
        Duration::from_micros(us).min(MAX_PUSHBACK)
    }

    /// Reserves `items` queue places given the batcher's current `queued` depth, or refuses at once.
    pub fn reserve(&self, items: usize, queued: usize) -> Result<Reservation, ApiError> {
        let mut reserved = self.reserved.lock().unwrap_or_else(|p| p.into_inner());
        let waiting = queued + *reserved;
        if waiting + items > self.max_queue {
            drop(reserved);
            self.refused.fetch_add(1, Ordering::Relaxed);
            metrics::counter!("skupatch_refused_before_decode_total").increment(1);
            if items > self.max_queue {
                // Waiting would not help: no retry hint.
                return Err(ApiError::ResourceExhausted(format!(
                    "the call needs {items} queue places (SKUs x views), more than the whole \
                     queue ({}); ask for fewer SKUs per call or raise --max-queue",
                    self.max_queue
                )));
            }
            let retry_after = self.pushback(waiting + items - self.max_queue);
            return Err(ApiError::Overloaded {
                message: format!(
                    "the inference queue is full ({waiting} of {} items waiting or being decoded, \
                     {items} more asked); retry in {} ms or on another replica",
                    self.max_queue,
                    retry_after.as_millis().max(1)
                ),
                retry_after,
            });
        }
        *reserved += items;
        Ok(Reservation {
            items,
            reserved: self.reserved.clone(),
        })
    }

    /// Calls refused by the capacity check (before any decoding).
    pub fn refused(&self) -> u64 {
        self.refused.load(Ordering::Relaxed)
    }

    /// Items reserved now (admitted, not yet handed to the batcher).
    pub fn reserved(&self) -> usize {
        *self.reserved.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A reader of [`Admission::reserved`] that does not keep the admission alive (for the batcher).
    pub fn reserved_counter(&self) -> impl Fn() -> usize + Send + Sync + 'static {
        let reserved = Arc::downgrade(&self.reserved);
        move || {
            reserved
                .upgrade()
                .map_or(0, |r| *r.lock().unwrap_or_else(|p| p.into_inner()))
        }
    }
}

/// Queue places held for one call; released on drop (after the items reach the batcher, or when the
/// call fails or is cancelled).
pub struct Reservation {
    items: usize,
    reserved: Arc<Mutex<usize>>,
}

impl Drop for Reservation {
    fn drop(&mut self) {
        let mut r = self.reserved.lock().unwrap_or_else(|p| p.into_inner());
        *r = r.saturating_sub(self.items);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reservations_count_against_the_queue_until_dropped() {
        let a = Admission::new(4);
        let r1 = a.reserve(3, 0).unwrap();
        // 3 reserved + 1 queued = full.
        let err = a.reserve(1, 1).err().unwrap();
        assert!(matches!(err, ApiError::Overloaded { .. }), "{err:?}");
        assert!(a.reserve(2, 0).is_err());
        let r2 = a.reserve(1, 0).unwrap();
        assert_eq!(a.reserved(), 4);
        drop(r1);
        assert_eq!(a.reserved(), 1);
        assert!(a.reserve(3, 0).is_ok());
        drop(r2);
        assert_eq!(a.refused(), 2);
        // A call larger than the whole queue can never fit.
        assert!(a.reserve(5, 0).is_err());
    }

    #[test]
    fn the_pushback_follows_the_measured_service_time() {
        let a = Admission::new(4);
        assert_eq!(a.pushback(1), FIRST_ITEM_ESTIMATE);
        for _ in 0..64 {
            a.observe_service(Duration::from_millis(80), 4);
        }
        // Converged on 20 ms an item: three items over the queue wait for three items' service.
        let p = a.pushback(3);
        assert!((59..=61).contains(&p.as_millis()), "{p:?}");
        // 2 held + 3 asked: one item over the queue of 4.
        let _held = a.reserve(2, 0).unwrap();
        match a.reserve(3, 0) {
            Err(ApiError::Overloaded {
                retry_after,
                message,
            }) => {
                assert_eq!(retry_after, a.pushback(1));
                assert!(message.contains("retry in"), "{message}");
            }
            Err(other) => panic!("{other:?}"),
            Ok(_) => panic!("admitted past the queue"),
        }
        assert_eq!(a.pushback(10_000), MAX_PUSHBACK);
        // Waiting cannot help a call larger than the whole queue: no retry hint.
        assert!(matches!(
            a.reserve(5, 0),
            Err(ApiError::ResourceExhausted(_))
        ));
    }

    #[tokio::test]
    async fn a_deadline_passing_while_waiting_for_a_slot_skips_the_decode() {
        let pool = DecodePool::new(1);
        let held = pool.acquire(None).await.unwrap();
        let err = pool
            .acquire(Some(Instant::now() + Duration::from_millis(20)))
            .await
            .err()
            .unwrap();
        assert!(matches!(err, ApiError::DeadlineExceeded(_)), "{err:?}");
        assert_eq!((pool.decodes(), pool.expired()), (1, 1));
        drop(held);
        pool.acquire(Some(Instant::now() + Duration::from_secs(5)))
            .await
            .unwrap();
        assert_eq!(pool.decodes(), 2);
    }
}
