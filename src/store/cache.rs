//! In-memory LRU of embeddings in front of SQLite, keyed (sku_id, model_id).
//!
//! Every entry carries the `patches_version` it was computed for; a lookup only hits when that
//! version equals the SKU's current one, so a stale entry (e.g. re-inserted by a reader racing a
//! writer) can never be served, merely occupy a slot until evicted or invalidated.

use std::num::NonZeroUsize;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

use lru::LruCache;

type Key = (String, String);
/// The patches_version the bytes were computed for, and the bytes.
type Entry = (i64, Arc<Vec<u8>>);
type Lru = LruCache<Key, Entry>;

/// Hits and misses since the store was opened (the same events as the Prometheus counters).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CacheStats {
    pub hits: u64,
    pub misses: u64,
}

pub(crate) struct EmbeddingCache {
    /// `None` when the configured capacity is 0 (cache disabled).
    lru: Option<Mutex<Lru>>,
    hits: AtomicU64,
    misses: AtomicU64,
}

impl EmbeddingCache {
    pub(crate) fn new(capacity: usize) -> Self {
        Self {
            lru: NonZeroUsize::new(capacity).map(|c| Mutex::new(LruCache::new(c))),
            hits: AtomicU64::new(0),
            misses: AtomicU64::new(0),
        }
    }

    fn lock(&self) -> Option<MutexGuard<'_, Lru>> {
        // A panic while holding the lock cannot leave the LRU logically broken: recover it.
        self.lru
            .as_ref()
            .map(|m| m.lock().unwrap_or_else(|e| e.into_inner()))
    }

    /// The cached bytes for (sku_id, model_id) if they were computed for `version`.
    pub(crate) fn get(&self, sku_id: &str, model_id: &str, version: i64) -> Option<Arc<Vec<u8>>> {
        let mut lru = self.lock()?;
        match lru.get(&(sku_id.to_owned(), model_id.to_owned())) {
            Some((v, data)) if *v == version => Some(Arc::clone(data)),
            _ => None,
        }
    }

    pub(crate) fn insert(&self, sku_id: &str, model_id: &str, version: i64, data: Arc<Vec<u8>>) {
        if let Some(mut lru) = self.lock() {
            lru.put((sku_id.to_owned(), model_id.to_owned()), (version, data));
        }
    }

    /// Drops every model's entry for `sku_id`. O(capacity), which is fine: writes are rare.
    pub(crate) fn invalidate(&self, sku_id: &str) {
        if let Some(mut lru) = self.lock() {
            let keys: Vec<Key> = lru
                .iter()
                .filter(|((s, _), _)| s == sku_id)
                .map(|(k, _)| k.clone())
                .collect();
            for k in keys {
                lru.pop(&k);
            }
        }
    }

    pub(crate) fn record(&self, hits: u64, misses: u64) {
        if hits > 0 {
            self.hits.fetch_add(hits, Ordering::Relaxed);
            metrics::counter!("skupatch_embedding_cache_hits_total").increment(hits);
        }
        if misses > 0 {
            self.misses.fetch_add(misses, Ordering::Relaxed);
            metrics::counter!("skupatch_embedding_cache_misses_total").increment(misses);
        }
    }

    pub(crate) fn stats(&self) -> CacheStats {
        CacheStats {
            hits: self.hits.load(Ordering::Relaxed),
            misses: self.misses.load(Ordering::Relaxed),
        }
    }

    pub(crate) fn len(&self) -> usize {
        self.lock().map_or(0, |l| l.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hits_only_for_matching_version_and_invalidates_all_models() {
        let c = EmbeddingCache::new(8);
        c.insert("a", "m1", 3, Arc::new(vec![1]));
        c.insert("a", "m2", 3, Arc::new(vec![2]));
        c.insert("b", "m1", 5, Arc::new(vec![3]));
        assert_eq!(c.get("a", "m1", 3).as_deref(), Some(&vec![1]));
        assert_eq!(c.get("a", "m1", 4), None);
        c.invalidate("a");
        assert_eq!(c.get("a", "m1", 3), None);
        assert_eq!(c.get("a", "m2", 3), None);
        assert_eq!(c.get("b", "m1", 5).as_deref(), Some(&vec![3]));
        assert_eq!(c.len(), 1);
    }

    #[test]
    fn evicts_least_recently_used_and_zero_capacity_disables() {
        let c = EmbeddingCache::new(2);
        c.insert("a", "m", 1, Arc::new(vec![1]));
        c.insert("b", "m", 1, Arc::new(vec![2]));
        assert!(c.get("a", "m", 1).is_some()); // "b" is now the least recently used
        c.insert("c", "m", 1, Arc::new(vec![3]));
        assert!(c.get("b", "m", 1).is_none());
        assert!(c.get("a", "m", 1).is_some());

        let off = EmbeddingCache::new(0);
        off.insert("a", "m", 1, Arc::new(vec![1]));
        assert!(off.get("a", "m", 1).is_none());
        assert_eq!(off.len(), 0);
    }
}
