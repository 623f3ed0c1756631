//! The bridge from rayon threads to the database: progress reports and
//! finished sweep points travel over a channel to one async writer task.
//!
//! A worker thread must never wait on SQLite (a busy writer would stall the
//! whole computation, and a blocking call from a rayon thread could even
//! deadlock against the tokio side), so [`ProgressSink`] and
//! [`StoreCheckpoint`] only serialise and `send` on an unbounded channel.
//! The writer drains whatever has accumulated into one transaction: sweep
//! points first, then the latest progress of each attempt. Because a
//! point's message is sent before the progress count that includes it,
//! and a batch commits atomically, a progress value visible in the
//! database never counts a point that is not saved.

use crate::events::EventHub;
use crate::store::{PointRecord, ProgressUpdate, Store};
use chaoslab_worker::control::Progress;
use chaoslab_worker::study::SweepCheckpoint;
use chaoslab_worker::study::sweep::SweepPoint;
use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use tokio::sync::{mpsc, oneshot};

/// Most messages written in one transaction.
const BATCH: usize = 1024;

/// What the writer task is told.
#[derive(Debug)]
pub enum WriterMessage {
    Progress {
        job: Arc<str>,
        attempt: i64,
        done: u64,
        total: u64,
    },
    Point {
        job: Arc<str>,
        attempt: i64,
        index: usize,
        data: String,
    },
    /// Answered once everything sent before it is written.
    Flush(oneshot::Sender<()>),
}

pub type WriterSender = mpsc::UnboundedSender<WriterMessage>;

fn to_i64(n: u64) -> i64 {
    i64::try_from(n).unwrap_or(i64::MAX)
}

/// Runs until every sender is gone; progress is published on `events` once
/// it is committed.
pub async fn run_writer(
    store: Store,
    mut rx: mpsc::UnboundedReceiver<WriterMessage>,
    events: EventHub,
) {
    let mut batch = Vec::with_capacity(BATCH);
    while rx.recv_many(&mut batch, BATCH).await > 0 {
        let mut points = Vec::new();
        let mut latest: HashMap<(Arc<str>, i64), (u64, u64)> = HashMap::new();
        let mut flushes = Vec::new();
        for message in batch.drain(..) {
            match message {
                WriterMessage::Progress {
                    job,
                    attempt,
                    done,
                    total,
                } => {
                    latest.insert((job, attempt), (done, total));
                }
                WriterMessage::Point {
                    job,
                    attempt,
                    index,
                    data,
                } => points.push((job, attempt, index, data)),
                WriterMessage::Flush(done) => flushes.push(done),
            }
        }
        let point_records: Vec<PointRecord<'_>> = points
            .iter()
            .map(|(job, attempt, index, data)| PointRecord {
                job_id: job,
                attempt: *attempt,
                index: i64::try_from(*index).unwrap_or(i64::MAX),
                data,
            })
            .collect();
        let updates: Vec<ProgressUpdate<'_>> = latest
            .iter()
            .map(|((job, attempt), (done, total))| ProgressUpdate {
                job_id: job,
                attempt: *attempt,
                done: to_i64(*done),
                total: to_i64(*total),
            })
            .collect();
        if !(point_records.is_empty() && updates.is_empty()) {
            match store
                .record_progress(&point_records, &updates, crate::store::now_micros())
                .await
            {
                Ok(()) => {
                    for u in &updates {
                        events.progress(u.job_id, u.attempt, u.done, u.total);
                    }
                }
                // Lost progress is overwritten by the next report; lost points
                // are recomputed by a resumed attempt.
                Err(e) => {
                    tracing::warn!(error = %e, points = point_records.len(), "progress write failed")
                }
            }
        }
        for done in flushes {
            let _ = done.send(());
        }
    }
}

/// The worker's progress callback for one attempt.
#[derive(Debug)]
pub struct ProgressSink {
    pub job: Arc<str>,
    pub attempt: i64,
    pub tx: WriterSender,
}

impl Progress for ProgressSink {
    fn report(&self, done: u64, total: u64) {
        let _ = self.tx.send(WriterMessage::Progress {
            job: self.job.clone(),
            attempt: self.attempt,
            done,
            total,
        });
    }
}

/// A sweep's checkpoint in the `sweep_points` table.
#[derive(Debug)]
pub struct StoreCheckpoint {
    pub job: Arc<str>,
    pub attempt: i64,
    pub restored: Vec<(usize, SweepPoint)>,
    pub tx: WriterSender,
    /// Points this attempt computed.
    pub computed: AtomicU64,
}

impl StoreCheckpoint {
    /// Decodes saved points; a damaged one is dropped (and recomputed).
    pub fn new(
        job: Arc<str>,
        attempt: i64,
        saved: Vec<(i64, String)>,
        tx: WriterSender,
    ) -> StoreCheckpoint {
        let restored = saved
            .into_iter()
            .filter_map(|(index, data)| {
                let index = usize::try_from(index).ok()?;
                match serde_json::from_str::<SweepPoint>(&data) {
                    Ok(point) => Some((index, point)),
                    Err(e) => {
                        tracing::warn!(%job, index, error = %e, "dropping a damaged sweep point");
                        None
                    }
                }
            })
            .collect();
        StoreCheckpoint {
            job,
            attempt,
            restored,
            tx,
            computed: AtomicU64::new(0),
        }
    }
}

impl SweepCheckpoint for StoreCheckpoint {
    fn completed(&self) -> Vec<(usize, SweepPoint)> {
        self.restored.clone()
    }

    fn record(&self, index: usize, point: &SweepPoint) {
        self.computed.fetch_add(1, Ordering::Relaxed);
        match serde_json::to_string(point) {
            Ok(data) => {
                let _ = self.tx.send(WriterMessage::Point {
                    job: self.job.clone(),
                    attempt: self.attempt,
                    index,
                    data,
                });
            }
            Err(e) => {
                tracing::warn!(job = %self.job, index, error = %e, "cannot serialise a sweep point")
            }
        }
    }
}
