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
//!
//! [`PortraitCache`] keeps the portraits of sweep points recomputed for
//! `GET .../portrait?point=N` (a sweep stores scores, not portraits, and a
//! point can take minutes), within a byte budget, least recently used
//! first out. An entry is keyed by the job, its result's SHA-256 and the
//! point, and the handler reads the job's row and result hash from the
//! store before every lookup, so a job deleted or recomputed through
//! another server on the same database is never served from here.

use axum::body::Bytes;
use axum::http::HeaderValue;
use chaoslab_worker::study::simulate::Portrait;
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

/// (job id, result SHA-256, point index).
type PortraitKey = (String, String, usize);

#[derive(Debug, Default)]
struct Portraits {
    map: HashMap<PortraitKey, (Arc<Portrait>, usize, u64)>,
    bytes: usize,
    clock: u64,
}

/// Recomputed sweep-point portraits within a byte budget (cheap to clone).
#[derive(Debug, Clone)]
pub struct PortraitCache {
    inner: Arc<Mutex<Portraits>>,
    budget: usize,
}

/// Roughly what a portrait holds in memory.
pub fn portrait_bytes(portrait: &Portrait) -> usize {
    let per_point = size_of::<Vec<f64>>() + 16 + 8 * portrait.axes.len();
    portrait.points.len() * per_point + 64 * portrait.axes.len() + 128
}

impl PortraitCache {
    pub fn new(budget: usize) -> Self {
        PortraitCache {
            inner: Arc::default(),
            budget,
        }
    }

    fn lock(&self) -> MutexGuard<'_, Portraits> {
        self.inner
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    pub fn get(&self, job: &str, sha: &str, point: usize) -> Option<Arc<Portrait>> {
        let mut entries = self.lock();
        entries.clock += 1;
        let now = entries.clock;
        let key = (job.to_owned(), sha.to_owned(), point);
        let entry = entries.map.get_mut(&key)?;
        entry.2 = now;
        Some(entry.0.clone())
    }

    /// Keeps a portrait, forgetting the least recently used ones to stay
    /// within the budget (one larger than the whole budget is not kept).
    pub fn insert(&self, job: &str, sha: &str, point: usize, portrait: Arc<Portrait>) {
        let size = portrait_bytes(&portrait);
        if size > self.budget {
            return;
        }
        let mut entries = self.lock();
        entries.clock += 1;
        let now = entries.clock;
        let key = (job.to_owned(), sha.to_owned(), point);
        if let Some((_, old, _)) = entries.map.insert(key, (portrait, size, now)) {
            entries.bytes -= old;
        }
        entries.bytes += size;
        while entries.bytes > self.budget {
            let Some(oldest) = entries
                .map
                .iter()
                .min_by_key(|(_, (_, _, used))| *used)
                .map(|(k, _)| k.clone())
            else {
                break;
            };
            if let Some((_, freed, _)) = entries.map.remove(&oldest) {
                entries.bytes -= freed;
            }
        }
    }

    /// Forgets every portrait of a deleted job.
    pub fn remove_job(&self, job: &str) {
        let mut entries = self.lock();
        let mut freed = 0;
        entries.map.retain(|(id, _, _), (_, size, _)| {
            let keep = id != job;
            if !keep {
                freed += *size;
            }
            keep
        });
        entries.bytes -= freed;
    }

    /// Bytes held now.
    pub fn bytes(&self) -> usize {
        self.lock().bytes
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn portrait(points: usize) -> Arc<Portrait> {
        Arc::new(Portrait {
            axes: vec!["x".into(), "y".into()],
            units: vec!["1".into(), "1".into()],
            points: vec![vec![0.5, 0.5]; points],
        })
    }

    #[test]
    fn portraits_stay_within_their_budget_and_leave_with_their_job() {
        let one = portrait_bytes(&portrait(1000));
        let cache = PortraitCache::new(3 * one);
        for point in 0..3 {
            cache.insert("a", "sha", point, portrait(1000));
        }
        assert!(cache.get("a", "sha", 0).is_some(), "0 is now the newest");
        cache.insert("b", "sha", 0, portrait(1000));
        assert!(cache.bytes() <= 3 * one);
        assert!(
            cache.get("a", "sha", 1).is_none(),
            "the least recently used left"
        );
        assert!(cache.get("a", "sha", 0).is_some());
        assert!(
            cache.get("a", "other-result", 0).is_none(),
            "keyed by the result"
        );
        cache.remove_job("a");
        assert!(cache.get("a", "sha", 0).is_none() && cache.get("a", "sha", 2).is_none());
        assert!(cache.get("b", "sha", 0).is_some());
        cache.insert("c", "sha", 0, portrait(10_000));
        assert!(cache.get("c", "sha", 0).is_none(), "too big to keep");
    }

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
