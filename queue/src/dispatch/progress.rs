//! The bridge from rayon threads to the database: progress reports and
//! finished units (sweep points, swarm evaluations) travel over a channel
//! to one async writer task.
//!
//! A worker thread must never wait on the database (a busy writer would
//! stall the whole computation, and a blocking call from a rayon thread
//! could even deadlock against the tokio side), so [`ProgressSink`] and
//! [`UnitLog`] only serialise and `send` on an unbounded channel. The
//! writer drains whatever has accumulated into one transaction: units
//! first, then the latest progress of each task's attempt. Because a unit's
//! message is sent before the progress count that includes it, and a batch
//! commits atomically, a progress value visible in the database never
//! counts a unit that is not saved. A [`UnitLog`] also keeps what its
//! attempt computed, which the completion writes again under its own fence
//! (a checkpoint write may still be queued here when the task completes).
//!
//! Completions that carry their job's result (a simulation, an analysis, a
//! swarm's finish) go through the same writer: they need no gather, so the
//! completions of many tiny jobs commit in one transaction with whatever
//! progress is pending, and the slot that computed one is free for the
//! next job while it commits. Progress of an attempt completing in the
//! same batch is dropped (the completion sets it).

use crate::events::EventHub;
use crate::store::{
    BatchRecordParams, PointRecord, ProgressUpdate, Store, StoreError, StoredResult, TaskDone,
    TaskRef,
};
use chaoslab_worker::control::Progress;
use chaoslab_worker::study::shard::ShardUnits;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::{mpsc, oneshot};

/// Most messages written in one transaction.
const BATCH: usize = 1024;

/// One attempt of one task, owned: what the writer's messages carry.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Attempt {
    pub job: Arc<str>,
    pub task: i64,
    pub attempt: i64,
}

impl Attempt {
    pub fn task_ref(&self) -> TaskRef<'_> {
        TaskRef {
            job_id: &self.job,
            task: self.task,
            attempt: self.attempt,
        }
    }
}

/// What the writer task is told.
#[derive(Debug)]
pub enum WriterMessage {
    /// Units of the task done so far (its own range's).
    Progress { attempt: Attempt, done: u64 },
    Unit {
        attempt: Attempt,
        index: usize,
        data: Arc<str>,
    },
    /// An attempt that produced its job's result: answered with whether
    /// it still held its task once the batch is committed.
    Complete {
        attempt: Attempt,
        done: Box<TaskDone>,
        reply: oneshot::Sender<CompletionReply>,
    },
    /// Answered once everything sent before it is written.
    Flush(oneshot::Sender<()>),
}

/// Whether the attempt held its task; or the failure, with the result
/// handed back for a retry.
pub type CompletionReply = Result<bool, (StoreError, Option<StoredResult>)>;

/// The same failure for every completion of a batch (the store's error is
/// one value): unavailable stays unavailable, so the attempt retries.
fn batch_error(e: &StoreError) -> StoreError {
    if e.is_unavailable() {
        StoreError::Unavailable(e.to_string())
    } else {
        StoreError::Batch(e.to_string())
    }
}

pub type WriterSender = mpsc::UnboundedSender<WriterMessage>;

fn to_i64(n: u64) -> i64 {
    i64::try_from(n).unwrap_or(i64::MAX)
}

/// Runs until every sender is gone; progress is published on `events` once
/// it is committed. A write gives up after `patience` (the database out of
/// reach): lost progress is overwritten by the next report, lost units are
/// written again by the completion or computed again by the next attempt.
pub async fn run_writer(
    store: Store,
    mut rx: mpsc::UnboundedReceiver<WriterMessage>,
    events: EventHub,
    patience: Duration,
) {
    let mut batch = Vec::with_capacity(BATCH);
    while rx.recv_many(&mut batch, BATCH).await > 0 {
        let mut units = Vec::new();
        let mut latest: HashMap<Attempt, u64> = HashMap::new();
        let mut flushes = Vec::new();
        let mut completions = Vec::new();
        for message in batch.drain(..) {
            match message {
                WriterMessage::Complete {
                    attempt,
                    done,
                    reply,
                } => completions.push((attempt, done, reply)),
                WriterMessage::Progress { attempt, done } => {
                    latest.insert(attempt, done);
                }
                WriterMessage::Unit {
                    attempt,
                    index,
                    data,
                } => units.push((attempt, index, data)),
                WriterMessage::Flush(done) => flushes.push(done),
            }
        }
        let records: Vec<PointRecord<'_>> = units
            .iter()
            .map(|(attempt, index, data)| PointRecord {
                task: attempt.task_ref(),
                index: i64::try_from(*index).unwrap_or(i64::MAX),
                data,
            })
            .collect();
        for (attempt, _, _) in &completions {
            latest.remove(attempt);
        }
        let results: Vec<(TaskRef<'_>, &TaskDone)> = completions
            .iter()
            .map(|(attempt, d, _)| (attempt.task_ref(), &**d))
            .collect();
        let updates: Vec<ProgressUpdate<'_>> = latest
            .iter()
            .map(|(attempt, done)| ProgressUpdate {
                task: attempt.task_ref(),
                done: to_i64(*done),
            })
            .collect();
        let mut replies: Vec<Result<bool, StoreError>> = Vec::new();
        if !(records.is_empty() && updates.is_empty() && results.is_empty()) {
            let params = BatchRecordParams {
                units: &records,
                progress: &updates,
                results: &results,
                now: store.now(),
            };
            let write = store.record_batch(&params);
            match tokio::time::timeout(patience, write).await {
                Ok(Ok((jobs, held))) => {
                    for job in &jobs {
                        events.progress(&job.job_id, job.attempts, job.done, job.total);
                    }
                    replies = held.into_iter().map(Ok).collect();
                }
                Ok(Err(e)) => {
                    tracing::warn!(error = %e, units = records.len(), "progress write failed");
                    replies = results.iter().map(|_| Err(batch_error(&e))).collect();
                }
                Err(_) => {
                    tracing::warn!(
                        units = records.len(),
                        "progress write timed out: the database is out of reach"
                    );
                    let e = StoreError::Unavailable("the batched write timed out".into());
                    replies = results.iter().map(|_| Err(batch_error(&e))).collect();
                }
            }
        }
        drop(results);
        drop(records);
        drop(updates);
        for ((_, done, reply), outcome) in completions.into_iter().zip(replies) {
            let _ = reply.send(outcome.map_err(|e| (e, done.result)));
        }
        for done in flushes {
            let _ = done.send(());
        }
    }
}

/// The worker's progress callback for one attempt.
#[derive(Debug)]
pub struct ProgressSink {
    pub attempt: Attempt,
    pub tx: WriterSender,
}

impl Progress for ProgressSink {
    /// A report of the whole range is not written: the completion, right
    /// behind it, sets the task's count, and the last unit it counts may
    /// not be saved before then (see [`UnitLog::record`]).
    fn report(&self, done: u64, total: u64) {
        if done >= total {
            return;
        }
        let _ = self.tx.send(WriterMessage::Progress {
            attempt: self.attempt.clone(),
            done,
        });
    }
}

/// The units of one attempt: those saved before it (restored), and those
/// it computes, each sent to the writer as it finishes and kept for the
/// completion.
#[derive(Debug)]
pub struct UnitLog {
    pub attempt: Attempt,
    pub restored: Vec<(i64, String)>,
    pub computed: Mutex<Vec<(i64, Arc<str>)>>,
    pub tx: WriterSender,
    /// Units computed by every attempt of this process (the fleet view).
    pub counter: Arc<AtomicU64>,
    /// The units of the attempt's range, when it records them all.
    pub units: Option<usize>,
}

impl UnitLog {
    pub fn new(
        attempt: Attempt,
        restored: Vec<(i64, String)>,
        tx: WriterSender,
        counter: Arc<AtomicU64>,
        units: Option<usize>,
    ) -> UnitLog {
        UnitLog {
            attempt,
            restored,
            computed: Mutex::new(Vec::new()),
            tx,
            counter,
            units,
        }
    }

    /// Records one finished unit (its JSON): kept for the completion and,
    /// unless it is the range's last, sent to the writer as a checkpoint.
    /// The last one's checkpoint would race the completion that follows it
    /// at once with the same row (the completion's insert then waits for
    /// the writer's transaction: 1.4 ms a shard of one point, measured),
    /// and a process lost between the two loses that unit, as it loses
    /// those in flight. A damaged restored unit computed again may end the
    /// count one unit early: that unit, too, is written by the completion.
    pub fn record(&self, index: usize, data: String) {
        let data: Arc<str> = Arc::from(data);
        self.counter.fetch_add(1, Ordering::Relaxed);
        let last = {
            let mut computed = self
                .computed
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            computed.push((i64::try_from(index).unwrap_or(i64::MAX), data.clone()));
            self.units
                .is_some_and(|units| self.restored.len() + computed.len() >= units)
        };
        if !last {
            let _ = self.tx.send(WriterMessage::Unit {
                attempt: self.attempt.clone(),
                index,
                data,
            });
        }
    }

    /// What this attempt computed, as the completion writes it again.
    pub fn computed(&self) -> Vec<(i64, Arc<str>)> {
        self.computed
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clone()
    }
}

/// The attempt's units as the compute library's shard runner keeps them.
impl ShardUnits for UnitLog {
    fn restored(&self) -> &[(i64, String)] {
        &self.restored
    }

    fn record(&self, index: usize, data: String) {
        UnitLog::record(self, index, data);
    }

    fn damaged(&self, index: usize, error: &str) {
        tracing::warn!(job = %self.attempt.job, index, error, "dropping a damaged unit");
    }
}
