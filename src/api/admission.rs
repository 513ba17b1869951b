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
use std::time::Instant;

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
}

impl Admission {
    pub fn new(max_queue: usize) -> Self {
        Self {
            max_queue: max_queue.max(1),
            reserved: Arc::new(Mutex::new(0)),
            refused: AtomicU64::new(0),
        }
    }

    /// Reserves `items` queue places given the batcher's current `queued` depth, or refuses at once.
    pub fn reserve(&self, items: usize, queued: usize) -> Result<Reservation, ApiError> {
        let mut reserved = self.reserved.lock().unwrap_or_else(|p| p.into_inner());
        let waiting = queued + *reserved;
        if waiting + items > self.max_queue {
            drop(reserved);
            self.refused.fetch_add(1, Ordering::Relaxed);
            metrics::counter!("skupatch_refused_before_decode_total").increment(1);
            return Err(ApiError::ResourceExhausted(format!(
                "the inference queue is full ({waiting} of {} items waiting or being decoded, \
                 {items} more asked); retry with backoff",
                self.max_queue
            )));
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
    use std::time::Duration;

    #[test]
    fn reservations_count_against_the_queue_until_dropped() {
        let a = Admission::new(4);
        let r1 = a.reserve(3, 0).unwrap();
        // 3 reserved + 1 queued = full.
        let err = a.reserve(1, 1).err().unwrap();
        assert!(matches!(err, ApiError::ResourceExhausted(_)), "{err:?}");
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
