//! Rendered resources of finished jobs, kept in memory, and kept true when
//! other servers share the database.
//!
//! A finished job never changes again (only deletion removes it), and
//! polling clients and dashboards read the same finished jobs over and
//! over, so its rendered bytes and ETag are kept after the first read and
//! served without reading the job again. Running and queued jobs are never
//! cached: their progress moves.
//!
//! Deletion may go through another server on the same database, so a hit
//! is only served after a check against the database's deletion counter
//! ([`Store::deletions`], one indexed row that every deletion bumps in its
//! own transaction): if it moved since the cache last looked, every entry
//! goes (deletions are rare; knowing which job went would need a log).
//! The check is read after the request arrived, so a job deleted anywhere
//! before a read began is never served from here; and it is shared: one
//! read answers every hit that arrived before it was sent (single flight),
//! so a burst of thousands of reads costs a few counter reads, not one
//! each. An entry is only inserted under the counter value known before
//! its row was read ([`JobCache::epoch`]), so a row read just before a
//! deletion cannot outlive the next check. The cache is bounded and
//! forgets the oldest entries first.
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
use chaoslab_queue::store::{Store, StoreError};
use chaoslab_worker::study::simulate::Portrait;
use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex, MutexGuard};
use tokio::sync::watch;

/// Entries kept at most.
pub const CAPACITY: usize = 16_384;

/// A rendered job resource.
#[derive(Debug)]
pub struct Rendered {
    pub body: Bytes,
    pub etag: HeaderValue,
}

#[derive(Debug, Default)]
struct Entries {
    map: HashMap<String, Arc<Rendered>>,
    order: VecDeque<String>,
    /// The deletion counter the entries are valid for (`None`: not read
    /// yet, so nothing may be cached).
    version: Option<i64>,
}

/// The outcome of one counter read: `(number of the read, value)`.
type Checked = (u64, Option<Result<i64, (bool, String)>>);

/// Single-flight reads of the deletion counter.
#[derive(Debug)]
struct Versions {
    state: Mutex<Flight>,
    done: watch::Sender<Checked>,
}

#[derive(Debug, Default)]
struct Flight {
    /// Reads sent so far (the number of the newest).
    started: u64,
    /// The newest read some request waits for.
    wanted: u64,
    /// A task is sending reads.
    running: bool,
}

impl Default for Versions {
    fn default() -> Self {
        Versions {
            state: Mutex::new(Flight::default()),
            done: watch::channel((0, None)).0,
        }
    }
}

/// The cache (cheap to clone).
#[derive(Debug, Clone, Default)]
pub struct JobCache {
    inner: Arc<Mutex<Entries>>,
    versions: Arc<Versions>,
}

fn lock<T>(mutex: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic cannot leave either map half-updated in a harmful way.
    mutex
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl JobCache {
    /// A finished job's resource, if cached and no job was deleted since
    /// (by any server) that the cache has not accounted for.
    pub async fn get(&self, id: &str, store: &Store) -> Result<Option<Arc<Rendered>>, StoreError> {
        if !lock(&self.inner).map.contains_key(id) {
            return Ok(None);
        }
        let version = self.check(store).await?;
        let mut entries = lock(&self.inner);
        if entries.version != Some(version) {
            entries.map.clear();
            entries.order.clear();
            entries.version = Some(version);
        }
        Ok(entries.map.get(id).cloned())
    }

    /// The counter value entries are valid for now: take it before reading
    /// the row that [`JobCache::insert`] will keep.
    pub fn epoch(&self) -> Option<i64> {
        lock(&self.inner).version
    }

    /// Keeps a finished job's resource, read after [`JobCache::epoch`]
    /// answered `epoch`; dropped if a deletion was seen since.
    pub fn insert(&self, id: &str, rendered: Arc<Rendered>, epoch: Option<i64>) {
        let mut entries = lock(&self.inner);
        if epoch.is_none() || entries.version != epoch {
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

    /// Reads the counter for the cache when nothing is cached yet, so the
    /// first finished job can be kept.
    pub async fn prime(&self, store: &Store) -> Result<(), StoreError> {
        let version = self.check(store).await?;
        let mut entries = lock(&self.inner);
        if entries.version.is_none() {
            entries.version = Some(version);
        }
        Ok(())
    }

    /// Forgets a job this server deleted (other servers' deletions are
    /// found by the counter).
    pub fn remove(&self, id: &str) {
        let mut entries = lock(&self.inner);
        if entries.map.remove(id).is_some() {
            entries.order.retain(|k| k != id);
        }
    }

    pub fn len(&self) -> usize {
        lock(&self.inner).map.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The deletion counter, as read by a query sent after this call began.
    async fn check(&self, store: &Store) -> Result<i64, StoreError> {
        let versions = &self.versions;
        let needed = {
            let mut flight = lock(&versions.state);
            let needed = flight.started + 1;
            flight.wanted = flight.wanted.max(needed);
            if !flight.running {
                flight.running = true;
                tokio::spawn(read_counter(versions.clone(), store.clone()));
            }
            needed
        };
        let mut done = versions.done.subscribe();
        let checked = done
            .wait_for(|(read, _)| *read >= needed)
            .await
            .map_err(|_| StoreError::Closed)?;
        match &checked.1 {
            Some(Ok(version)) => Ok(*version),
            Some(Err((true, message))) => Err(StoreError::Unavailable(message.clone())),
            Some(Err((false, message))) => Err(StoreError::Batch(message.clone())),
            None => Err(StoreError::Closed),
        }
    }
}

/// Sends counter reads while requests want newer ones than were sent.
async fn read_counter(versions: Arc<Versions>, store: Store) {
    loop {
        let read = {
            let mut flight = lock(&versions.state);
            if flight.wanted <= flight.started {
                flight.running = false;
                return;
            }
            flight.started += 1;
            flight.started
        };
        let outcome = store
            .deletions()
            .await
            .map_err(|e| (e.is_unavailable(), e.to_string()));
        versions.done.send_replace((read, Some(outcome)));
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
    fn bounded_oldest_first_removable_and_only_under_a_known_version() {
        let cache = JobCache::default();
        cache.insert("early", rendered(1), cache.epoch());
        assert!(
            cache.is_empty(),
            "nothing is kept before the counter was read"
        );
        lock(&cache.inner).version = Some(0);
        for i in 0..CAPACITY + 10 {
            cache.insert(&format!("j{i}"), rendered(1), Some(0));
        }
        assert_eq!(cache.len(), CAPACITY);
        let map = |id: &str| lock(&cache.inner).map.get(id).cloned();
        assert!(map("j0").is_none() && map("j9").is_none());
        assert!(map("j10").is_some());
        cache.remove("j10");
        assert!(map("j10").is_none());
        cache.insert("j11", rendered(2), Some(0));
        assert_eq!(map("j11").map(|r| r.body[0]), Some(2));
        assert_eq!(cache.len(), CAPACITY - 1);
        // A row read before a deletion the cache has since seen stays out.
        lock(&cache.inner).version = Some(1);
        cache.insert("stale", rendered(3), Some(0));
        assert!(map("stale").is_none());
    }
}
