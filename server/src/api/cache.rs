//! Rendered resources of finished jobs, kept in memory.
//!
//! A finished job never changes again (only deletion removes it), and
//! polling clients and dashboards read the same finished jobs over and
//! over, so its rendered bytes and ETag are kept after the first read and
//! served without touching SQLite. Running and queued jobs are never
//! cached: their progress moves. Deletion goes through this process, which
//! evicts the entry (and remembers the id, so a read that raced the
//! deletion cannot put it back); the store is owned by one server process. The cache is
//! bounded and forgets the oldest entries first.

use axum::body::Bytes;
use axum::http::HeaderValue;
use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex, MutexGuard};

/// Entries kept at most.
pub const CAPACITY: usize = 16_384;

/// A rendered job resource.
#[derive(Debug)]
pub struct Rendered {
    pub body: Bytes,
    pub etag: HeaderValue,
}

/// Deleted ids remembered, so that a read racing a deletion cannot put the
/// deleted job back.
pub const TOMBSTONES: usize = 4096;

#[derive(Debug, Default)]
struct Entries {
    map: HashMap<String, Arc<Rendered>>,
    order: VecDeque<String>,
    deleted: VecDeque<String>,
}

/// The cache (cheap to clone).
#[derive(Debug, Clone, Default)]
pub struct JobCache {
    inner: Arc<Mutex<Entries>>,
}

impl JobCache {
    fn lock(&self) -> MutexGuard<'_, Entries> {
        // A panic cannot leave the map half-updated in a harmful way.
        self.inner
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    pub fn get(&self, id: &str) -> Option<Arc<Rendered>> {
        self.lock().map.get(id).cloned()
    }

    /// Keeps a finished job's resource.
    pub fn insert(&self, id: &str, rendered: Arc<Rendered>) {
        let mut entries = self.lock();
        if entries.deleted.iter().any(|d| d == id) {
            return;
        }
        if entries.map.insert(id.to_owned(), rendered).is_none() {
            entries.order.push_back(id.to_owned());
        }
        while entries.map.len() > CAPACITY {
            let Some(oldest) = entries.order.pop_front() else {
                break;
            };
            entries.map.remove(&oldest);
        }
    }

    /// Forgets a deleted job for good.
    pub fn remove(&self, id: &str) {
        let mut entries = self.lock();
        if entries.map.remove(id).is_some() {
            entries.order.retain(|k| k != id);
        }
        entries.deleted.push_back(id.to_owned());
        if entries.deleted.len() > TOMBSTONES {
            entries.deleted.pop_front();
        }
    }

    pub fn len(&self) -> usize {
        self.lock().map.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rendered(n: u8) -> Arc<Rendered> {
        Arc::new(Rendered {
            body: Bytes::from(vec![n]),
            etag: HeaderValue::from_static("\"x\""),
        })
    }

    #[test]
    fn bounded_oldest_first_and_removable() {
        let cache = JobCache::default();
        for i in 0..CAPACITY + 10 {
            cache.insert(&format!("j{i}"), rendered(1));
        }
        assert_eq!(cache.len(), CAPACITY);
        assert!(cache.get("j0").is_none() && cache.get("j9").is_none());
        assert!(cache.get("j10").is_some());
        cache.remove("j10");
        assert!(cache.get("j10").is_none());
        cache.insert("j10", rendered(3));
        assert!(cache.get("j10").is_none(), "a deleted job stays out");
        cache.insert("j11", rendered(2));
        assert_eq!(cache.get("j11").map(|r| r.body[0]), Some(2));
        assert_eq!(cache.len(), CAPACITY - 1);
    }
}
