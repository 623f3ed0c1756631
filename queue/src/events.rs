//! The in-process event hub behind the server-sent event streams.
//!
//! Every change of a job's state (created, started, progress written,
//! finished, requeued) is published here by the one place that makes it,
//! after the store has committed it, so an event never announces a state a
//! client cannot read back. Events are numbered from one counter and kept
//! twice: in a bounded ring buffer, so a client that reconnects with
//! `Last-Event-ID` gets exactly what it missed, and on a tokio broadcast
//! channel that wakes live subscribers. Publishing appends to the ring and
//! sends on the channel under one lock, and subscribing takes its receiver
//! and reads the ring under the same lock, so a subscriber's replay ends
//! exactly where its live feed begins: no gap and no duplicate, without a
//! second look at the database. A subscriber that falls behind the channel
//! catches up from the ring; one whose position has left the ring (or comes
//! from another process) is told to resync from the store.
//!
//! Ids start at the process's start time in microseconds, so they grow
//! across restarts too: an id from an earlier process is older than this
//! one's ring and leads to a resync, never to a silently wrong replay. The
//! hub also keeps the latest state of each unfinished job it has seen, so a
//! new subscriber's first snapshot is consistent with the id it resumes
//! from; a progress report of an attempt that no longer holds its job is
//! dropped here, as the store drops its write.
//!
//! Servers sharing a PostgreSQL database also hear each other's changes:
//! with a relay set ([`EventHub::relay_to`]) every change published here
//! is handed on (see `crate::relay`), and a change that came from another
//! server enters through [`EventHub::apply_remote`], numbered by this hub
//! like its own, so a stream never needs to know where a job runs. Such
//! changes are hints: a lost one is made good by [`EventHub::gap`], which
//! tells every stream to resync from the store, and job streams on a
//! shared hub poll the store as well.

use crate::store::{JobStatus, now_micros};
use chaoslab_worker::study::JobKind;
use serde::{Deserialize, Serialize};
use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use tokio::sync::{broadcast, mpsc, watch};

/// Events kept for replay.
pub const BUFFER: usize = 10_000;

/// Events a live subscriber may fall behind before it catches up from the
/// ring buffer.
const CHANNEL: usize = 1024;

/// Finished jobs remembered, so that a late `created` cannot follow a job's
/// final event.
const FINISHED_MEMORY: usize = 4096;

/// The SSE event types.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EventType {
    /// `{id, done, total}`
    Progress,
    /// `{id, status, kind?, attempt?, done?, total?}` while queued or running.
    Status,
    /// Like `status`, for succeeded, failed (with `error`) or cancelled: the
    /// job will not change again.
    Final,
}

impl EventType {
    pub fn name(self) -> &'static str {
        match self {
            EventType::Progress => "progress",
            EventType::Status => "status",
            EventType::Final => "final",
        }
    }
}

/// One published event, shared by every subscriber.
#[derive(Debug)]
pub struct Event {
    pub id: u64,
    pub job: Arc<str>,
    pub kind: EventType,
    /// The event's JSON data.
    pub data: String,
}

/// What the hub knows of an unfinished job.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JobState {
    pub kind: Option<JobKind>,
    pub status: JobStatus,
    pub attempt: Option<i64>,
    /// (done, total), when known.
    pub progress: Option<(i64, i64)>,
}

#[derive(Debug, Serialize)]
struct ProgressData<'a> {
    id: &'a str,
    done: i64,
    total: i64,
}

#[derive(Debug, Serialize)]
struct StatusData<'a> {
    id: &'a str,
    status: JobStatus,
    #[serde(skip_serializing_if = "Option::is_none")]
    kind: Option<JobKind>,
    #[serde(skip_serializing_if = "Option::is_none")]
    attempt: Option<i64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    done: Option<i64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    total: Option<i64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    error: Option<serde_json::Value>,
}

/// The data of a `progress` event.
pub fn progress_data(job: &str, done: i64, total: i64) -> String {
    serde_json::to_string(&ProgressData {
        id: job,
        done,
        total,
    })
    .unwrap_or_default()
}

/// The data of a `status` or `final` event (`error`: a stored problem).
pub fn status_data(job: &str, state: &JobState, error: Option<&str>) -> String {
    serde_json::to_string(&StatusData {
        id: job,
        status: state.status,
        kind: state.kind,
        attempt: state.attempt,
        done: state.progress.map(|(done, _)| done),
        total: state.progress.map(|(_, total)| total),
        error: error.and_then(|e| serde_json::from_str(e).ok()),
    })
    .unwrap_or_default()
}

/// A state change, as its publisher knows it (and as it travels between
/// servers).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "change", rename_all = "lowercase")]
pub enum Change {
    Created {
        kind: JobKind,
        total: i64,
    },
    Started {
        kind: JobKind,
        attempt: i64,
        total: i64,
    },
    Progress {
        attempt: i64,
        done: i64,
        total: i64,
    },
    Requeued,
    Finished {
        status: JobStatus,
    },
    /// Shards were queued (see [`EventHub::shards_queued`]).
    Shards,
}

/// A change of one job, handed to the relay.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Relayed {
    pub job: String,
    #[serde(flatten)]
    pub change: Change,
    /// A failed job's stored problem.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub error: Option<String>,
}

/// What a subscriber missed since the id it gave.
#[derive(Debug)]
pub enum Replay {
    /// The events after it, oldest first (only the job's, for a job feed).
    Events(Vec<Arc<Event>>),
    /// It is older than the ring buffer, or not one of this process's ids:
    /// the subscriber must resync from the store.
    Gap,
}

/// A new subscription: a live receiver and what came before it.
#[derive(Debug)]
pub struct Subscription {
    pub live: broadcast::Receiver<Arc<Event>>,
    /// The newest event published before `live` starts; every later one
    /// arrives on `live`.
    pub head: u64,
    /// Events after the requested id up to `head` (empty without one).
    pub replay: Replay,
    /// For a job feed: the job's state as of `head`, if unfinished and seen.
    pub state: Option<JobState>,
    /// For a job feed: the job's final event was published before `head`
    /// (while this process remembers it).
    pub finished: bool,
    /// Becomes true when the server shuts down.
    pub closed: watch::Receiver<bool>,
    /// Changes when other servers' changes may have been missed: resync.
    pub gaps: watch::Receiver<u64>,
}

#[derive(Debug)]
struct Ring {
    next: u64,
    /// Every id up to this one has left the buffer (or predates the process).
    evicted_through: u64,
    events: VecDeque<Arc<Event>>,
    active: HashMap<Arc<str>, JobState>,
    finished: HashSet<Arc<str>>,
    finished_order: VecDeque<Arc<str>>,
}

impl Ring {
    fn head(&self) -> u64 {
        self.next - 1
    }

    fn replay(&self, after: u64, job: Option<&str>) -> Replay {
        if after < self.evicted_through || after > self.head() {
            return Replay::Gap;
        }
        let start = self.events.partition_point(|e| e.id <= after);
        Replay::Events(
            self.events
                .range(start..)
                .filter(|e| job.is_none_or(|j| *e.job == *j))
                .cloned()
                .collect(),
        )
    }

    fn remember_finished(&mut self, job: &Arc<str>) {
        if self.finished.insert(job.clone()) {
            self.finished_order.push_back(job.clone());
            if self.finished_order.len() > FINISHED_MEMORY
                && let Some(old) = self.finished_order.pop_front()
            {
                self.finished.remove(&old);
            }
        }
    }
}

#[derive(Debug)]
struct Inner {
    ring: Mutex<Ring>,
    live: broadcast::Sender<Arc<Event>>,
    closed: watch::Sender<bool>,
    capacity: usize,
    /// Where this hub's own changes go for other servers.
    relay: Mutex<Option<mpsc::UnboundedSender<Relayed>>>,
    /// Whether other servers feed this hub (job streams then also poll).
    shared: AtomicBool,
    gaps: watch::Sender<u64>,
}

/// The hub (cheap to clone).
#[derive(Debug, Clone)]
pub struct EventHub {
    inner: Arc<Inner>,
}

impl Default for EventHub {
    fn default() -> Self {
        EventHub::new()
    }
}

impl EventHub {
    /// A hub keeping [`BUFFER`] events.
    pub fn new() -> EventHub {
        EventHub::with_capacity(BUFFER)
    }

    /// A hub keeping `capacity` events (at least one).
    pub fn with_capacity(capacity: usize) -> EventHub {
        let first = u64::try_from(now_micros()).unwrap_or(0).max(1);
        let (live, _) = broadcast::channel(CHANNEL);
        let (closed, _) = watch::channel(false);
        let (gaps, _) = watch::channel(0);
        EventHub {
            inner: Arc::new(Inner {
                ring: Mutex::new(Ring {
                    next: first,
                    evicted_through: first - 1,
                    events: VecDeque::new(),
                    active: HashMap::new(),
                    finished: HashSet::new(),
                    finished_order: VecDeque::new(),
                }),
                live,
                closed,
                capacity: capacity.max(1),
                relay: Mutex::new(None),
                shared: AtomicBool::new(false),
                gaps,
            }),
        }
    }

    fn lock(&self) -> MutexGuard<'_, Ring> {
        // Every update leaves the ring consistent before it can panic.
        self.inner
            .ring
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Hands every change published from now on to `relay` as well, and
    /// marks the hub as shared with other servers.
    pub fn relay_to(&self, relay: mpsc::UnboundedSender<Relayed>) {
        *self
            .inner
            .relay
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = Some(relay);
        self.inner.shared.store(true, Ordering::SeqCst);
    }

    /// Whether other servers' changes reach this hub.
    pub fn is_shared(&self) -> bool {
        self.inner.shared.load(Ordering::SeqCst)
    }

    /// Publishes a change another server made (not relayed again).
    pub fn apply_remote(&self, relayed: &Relayed) {
        self.publish_from(
            &relayed.job,
            relayed.change.clone(),
            relayed.error.as_deref(),
            true,
        );
    }

    /// Other servers' changes may have been lost: every stream resyncs.
    pub fn gap(&self) {
        self.inner.gaps.send_modify(|n| *n += 1);
    }

    /// A job was queued by a submission.
    pub fn created(&self, job: &str, kind: JobKind, total: i64) {
        self.publish(job, Change::Created { kind, total }, None);
    }

    /// An attempt claimed the job.
    pub fn started(&self, job: &str, kind: JobKind, attempt: i64, total: i64) {
        self.publish(
            job,
            Change::Started {
                kind,
                attempt,
                total,
            },
            None,
        );
    }

    /// An attempt's progress reached the store.
    pub fn progress(&self, job: &str, attempt: i64, done: i64, total: i64) {
        self.publish(
            job,
            Change::Progress {
                attempt,
                done,
                total,
            },
            None,
        );
    }

    /// Tasks were queued (a stage gathered into the next, a shard put
    /// back) for a job that stays running: a hint for idle claimers on
    /// other servers, not an event of any stream.
    pub fn shards_queued(&self) {
        if let Some(relay) = self
            .inner
            .relay
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .as_ref()
        {
            let _ = relay.send(Relayed {
                job: String::new(),
                change: Change::Shards,
                error: None,
            });
        }
    }

    /// The job went back to the queue.
    pub fn requeued(&self, job: &str) {
        self.publish(job, Change::Requeued, None);
    }

    /// The job succeeded, failed (`error`: its stored problem) or was
    /// cancelled.
    pub fn finished(&self, job: &str, status: JobStatus, error: Option<&str>) {
        debug_assert!(status.is_finished());
        self.publish(job, Change::Finished { status }, error);
    }

    fn publish(&self, job: &str, change: Change, error: Option<&str>) {
        self.publish_from(job, change, error, false);
    }

    fn publish_from(&self, job: &str, change: Change, error: Option<&str>, remote: bool) {
        if !remote
            && let Some(relay) = self
                .inner
                .relay
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .as_ref()
        {
            let _ = relay.send(Relayed {
                job: job.to_owned(),
                change: change.clone(),
                error: error.map(str::to_owned),
            });
        }
        let mut ring = self.lock();
        let finished_before = ring.finished.contains(job);
        let Some(state) = next_state(&change, ring.active.get(job), finished_before, remote) else {
            return;
        };
        let (kind, data) = match change {
            Change::Progress { done, total, .. } => {
                (EventType::Progress, progress_data(job, done, total))
            }
            Change::Finished { .. } => (EventType::Final, status_data(job, &state, error)),
            _ => (EventType::Status, status_data(job, &state, None)),
        };
        let job: Arc<str> = Arc::from(job);
        if state.status.is_finished() {
            ring.active.remove(&job);
            ring.remember_finished(&job);
        } else {
            ring.active.insert(job.clone(), state);
        }
        let event = Arc::new(Event {
            id: ring.next,
            job,
            kind,
            data,
        });
        ring.next += 1;
        ring.events.push_back(event.clone());
        while ring.events.len() > self.inner.capacity {
            if let Some(old) = ring.events.pop_front() {
                ring.evicted_through = old.id;
            }
        }
        // No receivers is not an error: nobody is listening.
        let _ = self.inner.live.send(event);
    }

    /// Subscribes to every event (`job: None`) or one job's, resuming after
    /// `after` when given.
    pub fn subscribe(&self, after: Option<u64>, job: Option<&str>) -> Subscription {
        let ring = self.lock();
        let live = self.inner.live.subscribe();
        let head = ring.head();
        let replay = match after {
            None => Replay::Events(Vec::new()),
            Some(after) => ring.replay(after, job),
        };
        let finished = job.is_some_and(|j| ring.finished.contains(j));
        let state = job.and_then(|j| ring.active.get(j).cloned());
        drop(ring);
        Subscription {
            live,
            head,
            replay,
            state,
            finished,
            closed: self.inner.closed.subscribe(),
            gaps: self.inner.gaps.subscribe(),
        }
    }

    /// Whether the hub holds the state of this unfinished job (it was
    /// published here, by this server or, relayed, by another).
    pub fn follows(&self, job: &str) -> bool {
        self.lock().active.contains_key(job)
    }

    /// Every event after `after` (for a subscriber that fell behind).
    pub fn replay(&self, after: u64) -> Replay {
        self.lock().replay(after, None)
    }

    /// The newest event's id.
    pub fn head(&self) -> u64 {
        self.lock().head()
    }

    /// Ends every stream (at shutdown: open streams would hold the server's
    /// graceful shutdown forever).
    pub fn close(&self) {
        let _ = self.inner.closed.send(true);
    }
}

/// A job's state after `change`, from what the hub knew (`previous`, and
/// whether it had seen the job end); `None` when the change is not news:
/// a creation after the claim, a repeated or late progress report, a hint
/// between servers, a second end of one job.
fn next_state(
    change: &Change,
    previous: Option<&JobState>,
    finished_before: bool,
    remote: bool,
) -> Option<JobState> {
    Some(match change {
        Change::Created { kind, total } => {
            // The dispatcher may have claimed (or even finished) the job
            // before its submitter got here.
            if previous.is_some() || finished_before {
                return None;
            }
            JobState {
                kind: Some(*kind),
                status: JobStatus::Queued,
                attempt: None,
                progress: Some((0, *total)),
            }
        }
        Change::Started {
            kind,
            attempt,
            total,
        } => JobState {
            kind: Some(*kind),
            status: JobStatus::Running,
            attempt: Some(*attempt),
            progress: Some((previous.and_then(|p| p.progress).map_or(0, |p| p.0), *total)),
        },
        Change::Progress {
            attempt,
            done,
            total,
        } => match previous {
            Some(p) if p.status == JobStatus::Running && p.attempt == Some(*attempt) => {
                // Nothing moved; or a report older than one already
                // published: a job's progress is written by its shards'
                // completions and by the progress writer, whose events
                // may cross on their way here (and between servers), and
                // a stream shows an attempt's progress in order.
                match p.progress {
                    Some((seen, seen_total)) if seen_total == *total && seen >= *done => {
                        return None;
                    }
                    _ => {}
                }
                JobState {
                    progress: Some((*done, *total)),
                    ..p.clone()
                }
            }
            // Another server's job this hub did not see start (it
            // began before this server did, or its start was lost).
            None if remote && !finished_before => JobState {
                kind: None,
                status: JobStatus::Running,
                attempt: Some(*attempt),
                progress: Some((*done, *total)),
            },
            // A late report of an attempt that lost its job.
            _ => return None,
        },
        // A hint between servers only: nothing for the streams.
        Change::Shards => return None,
        Change::Requeued => JobState {
            status: JobStatus::Queued,
            ..previous.cloned().unwrap_or(JobState {
                kind: None,
                status: JobStatus::Queued,
                attempt: None,
                progress: None,
            })
        },
        Change::Finished { status } => {
            let status = *status;
            if remote && finished_before {
                // Both servers saw it end (a cancel through one of
                // them, say): one final event is enough.
                return None;
            }
            let mut state = previous.cloned().unwrap_or(JobState {
                kind: None,
                status,
                attempt: None,
                progress: None,
            });
            state.status = status;
            if status == JobStatus::Succeeded {
                state.progress = state.progress.map(|(_, total)| (total, total));
            }
            state
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ids(replay: &Replay) -> Vec<u64> {
        match replay {
            Replay::Events(events) => events.iter().map(|e| e.id).collect(),
            Replay::Gap => panic!("unexpected gap"),
        }
    }

    #[test]
    fn ids_are_consecutive_and_replay_resumes_exactly() {
        let hub = EventHub::with_capacity(100);
        let start = hub.head();
        hub.created("a", JobKind::Sweep, 10);
        hub.started("a", JobKind::Sweep, 1, 10);
        hub.created("b", JobKind::Simulate, 1);
        hub.progress("a", 1, 3, 10);
        let sub = hub.subscribe(Some(start + 1), Some("a"));
        assert_eq!(sub.head, start + 4);
        assert_eq!(ids(&sub.replay), [start + 2, start + 4]);
        assert_eq!(
            sub.state.as_ref().map(|s| (s.status, s.progress)),
            Some((JobStatus::Running, Some((3, 10))))
        );
        let all = hub.subscribe(Some(start), None);
        assert_eq!(
            ids(&all.replay),
            [start + 1, start + 2, start + 3, start + 4]
        );
        assert!(matches!(
            hub.subscribe(Some(start + 5), None).replay,
            Replay::Gap
        ));
        assert!(matches!(
            hub.subscribe(Some(start - 1), None).replay,
            Replay::Gap
        ));
    }

    #[tokio::test]
    async fn a_subscriber_gets_live_events_after_its_head_only() {
        let hub = EventHub::new();
        hub.created("a", JobKind::Simulate, 5);
        let mut sub = hub.subscribe(None, None);
        hub.started("a", JobKind::Simulate, 1, 5);
        let event = sub.live.recv().await.expect("an event");
        assert_eq!(event.id, sub.head + 1);
        assert_eq!(event.kind, EventType::Status);
        let data: serde_json::Value = serde_json::from_str(&event.data).expect("JSON");
        assert_eq!(
            data,
            serde_json::json!({"id": "a", "status": "running", "kind": "simulate",
                               "attempt": 1, "done": 0, "total": 5})
        );
    }

    #[test]
    fn the_ring_is_bounded_and_old_ids_resync() {
        let hub = EventHub::with_capacity(3);
        let start = hub.head();
        hub.created("a", JobKind::Sweep, 10);
        hub.started("a", JobKind::Sweep, 1, 10);
        for done in 1..=4 {
            hub.progress("a", 1, done, 10);
        }
        assert_eq!(hub.head(), start + 6);
        assert!(matches!(hub.replay(start + 2), Replay::Gap));
        assert_eq!(
            ids(&hub.replay(start + 3)),
            [start + 4, start + 5, start + 6]
        );
    }

    #[test]
    fn stale_and_late_reports_are_dropped() {
        let hub = EventHub::new();
        let start = hub.head();
        hub.created("a", JobKind::Simulate, 4);
        hub.started("a", JobKind::Simulate, 2, 4);
        hub.progress("a", 1, 1, 4);
        hub.progress("a", 2, 1, 4);
        hub.progress("a", 2, 1, 4);
        hub.finished("a", JobStatus::Succeeded, None);
        hub.progress("a", 2, 3, 4);
        hub.created("a", JobKind::Simulate, 4);
        let kinds: Vec<(EventType, String)> = match hub.replay(start) {
            Replay::Events(events) => events.iter().map(|e| (e.kind, e.data.clone())).collect(),
            Replay::Gap => panic!("gap"),
        };
        assert_eq!(
            kinds.iter().map(|k| k.0).collect::<Vec<_>>(),
            [
                EventType::Status,
                EventType::Status,
                EventType::Progress,
                EventType::Final
            ]
        );
        let last: serde_json::Value = serde_json::from_str(&kinds[3].1).expect("JSON");
        assert_eq!(last["status"], "succeeded");
        assert_eq!(
            (last["done"].as_i64(), last["total"].as_i64()),
            (Some(4), Some(4))
        );
        let sub = hub.subscribe(Some(hub.head()), Some("a"));
        assert!(sub.finished && sub.state.is_none());
    }

    /// Reports of one attempt that cross on their way (a completion's and
    /// the progress writer's, or two servers') are shown in order.
    #[test]
    fn an_attempts_progress_never_goes_back() {
        let hub = EventHub::new();
        let start = hub.head();
        hub.started("a", JobKind::Sweep, 1, 16);
        for done in [2, 5, 14, 13, 14, 16] {
            hub.progress("a", 1, done, 16);
        }
        let done: Vec<i64> = match hub.replay(start) {
            Replay::Events(events) => events
                .iter()
                .filter(|e| e.kind == EventType::Progress)
                .map(|e| {
                    let data: serde_json::Value = serde_json::from_str(&e.data).expect("JSON");
                    data["done"].as_i64().expect("done")
                })
                .collect(),
            Replay::Gap => panic!("gap"),
        };
        assert_eq!(done, [2, 5, 14, 16]);
    }

    #[test]
    fn failures_carry_their_problem() {
        let hub = EventHub::new();
        let start = hub.head();
        hub.finished(
            "x",
            JobStatus::Failed,
            Some(r#"{"type":"t","title":"The computation failed","status":422,"detail":"d"}"#),
        );
        let Replay::Events(events) = hub.replay(start) else {
            panic!("gap")
        };
        let data: serde_json::Value = serde_json::from_str(&events[0].data).expect("JSON");
        assert_eq!(data["status"], "failed");
        assert_eq!(data["error"]["title"], "The computation failed");
        assert!(data.get("done").is_none());
    }
}
