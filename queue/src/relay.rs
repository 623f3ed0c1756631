//! What the servers sharing one PostgreSQL database tell each other.
//!
//! Every change a server's event hub publishes (a job queued, started,
//! making progress, finished or requeued) is sent on the database's
//! notification channel, packed many to a payload, and every other server
//! feeds it to its own hub. That gives three things at once: event streams
//! on any server show jobs running on any other; a queued job wakes idle
//! dispatchers everywhere, not only the submitter's; and a job cancelled
//! through one server stops within moments on the one running it.
//!
//! Changes travel on two channels (`store::NoticeChannel`): what every
//! process acts on (a job queued, shards put back, a cancel) on the
//! control channel, which everyone hears, and the rest (a job started,
//! made progress, finished) on the events channel, which only processes
//! with event streams (`chaoslab serve`) hear; `chaoslab worker` has no
//! stream to feed. Changes are sent in rounds: the first change of a round
//! waits up to [`COALESCE`] for others, so a busy process sends one
//! notifying transaction for many jobs (each one is a commit that every
//! other notifying transaction in the cluster queues behind) instead of
//! one per change. Within a round, changes keep their order, cut into
//! payloads where the channel changes, all in one transaction.
//!
//! All of it is a hint. A lost notification delays, never loses, anything:
//! dispatchers poll the queue (`--poll-seconds`), a cancelled attempt finds
//! itself fenced out at its next heartbeat, and streams resync from the
//! store on a gap and poll their job (see `api::events`).

use crate::dispatch::Dispatcher;
use crate::events::{Change, Relayed};
use crate::store::{JobStatus, Notice, NoticeChannel, Store, StoreError};
use serde::{Deserialize, Serialize};
use std::time::Duration;
use tokio::sync::{mpsc, oneshot};

/// PostgreSQL takes payloads under 8000 bytes.
const MAX_PAYLOAD: usize = 7900;

/// Changes sent in one round at most.
const BATCH: usize = 512;

/// How long the first change of a round waits for more: small beside the
/// cancel's second, long beside a tiny job.
const COALESCE: Duration = Duration::from_millis(20);

/// What a process hears from the others.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Hears {
    /// Every change: a process with event streams (`chaoslab serve`).
    Everything,
    /// Wake-ups and cancels only: `chaoslab worker`.
    Control,
}

/// The channel a change travels on.
fn channel_of(change: &Change) -> NoticeChannel {
    match change {
        Change::Created { .. }
        | Change::Requeued
        | Change::Shards
        | Change::Finished {
            status: JobStatus::Cancelled,
        } => NoticeChannel::Control,
        Change::Started { .. } | Change::Progress { .. } | Change::Finished { .. } => {
            NoticeChannel::Events
        }
    }
}

#[derive(Debug, Serialize, Deserialize)]
struct Payload {
    /// The sending process, so that it skips its own payloads.
    origin: String,
    changes: Vec<Relayed>,
}

/// The running relay.
#[derive(Debug, Clone)]
pub struct Relay {
    flushes: mpsc::UnboundedSender<oneshot::Sender<()>>,
}

impl Relay {
    /// Waits until every change published so far was sent (or given up
    /// on): a process that shuts down tells the others of the shards it
    /// put back before it closes the database.
    pub async fn flush(&self) {
        let (tx, rx) = oneshot::channel();
        if self.flushes.send(tx).is_ok() {
            let _ = tokio::time::timeout(Duration::from_secs(2), rx).await;
        }
    }
}

/// Starts relaying between this server's hub and the others'.
pub async fn start(
    store: &Store,
    dispatcher: &Dispatcher,
    hears: Hears,
) -> Result<Relay, StoreError> {
    let channels: &[NoticeChannel] = match hears {
        Hears::Everything => &[NoticeChannel::Control, NoticeChannel::Events],
        Hears::Control => &[NoticeChannel::Control],
    };
    let notices = store.listen(channels).await?;
    let origin = uuid::Uuid::now_v7().hyphenated().to_string();
    let (tx, rx) = mpsc::unbounded_channel();
    let (flushes, flush_rx) = mpsc::unbounded_channel();
    dispatcher.events().relay_to(tx);
    tokio::spawn(send(store.clone(), origin.clone(), rx, flush_rx));
    tokio::spawn(receive(dispatcher.clone(), origin, notices));
    Ok(Relay { flushes })
}

/// Packs changes into payloads of at most [`MAX_PAYLOAD`] bytes, each of
/// one channel, in the changes' order.
fn pack(origin: &str, changes: Vec<Relayed>) -> Vec<(NoticeChannel, String)> {
    let mut payloads = Vec::new();
    let mut current: Vec<Relayed> = Vec::new();
    let mut channel = NoticeChannel::Control;
    let mut size = 0;
    let encode = |changes: Vec<Relayed>| {
        serde_json::to_string(&Payload {
            origin: origin.to_owned(),
            changes,
        })
        .unwrap_or_default()
    };
    for mut change in changes {
        let mut length = serde_json::to_string(&change).map_or(0, |s| s.len()) + 1;
        if length + origin.len() + 40 > MAX_PAYLOAD {
            // A huge stored problem: the receiver reads it from the store.
            change.error = None;
            length = serde_json::to_string(&change).map_or(0, |s| s.len()) + 1;
        }
        let this = channel_of(&change.change);
        if !current.is_empty()
            && (this != channel || size + length + origin.len() + 40 > MAX_PAYLOAD)
        {
            payloads.push((channel, encode(std::mem::take(&mut current))));
            size = 0;
        }
        channel = this;
        size += length;
        current.push(change);
    }
    if !current.is_empty() {
        payloads.push((channel, encode(current)));
    }
    payloads
}

async fn send(
    store: Store,
    origin: String,
    mut rx: mpsc::UnboundedReceiver<Relayed>,
    mut flushes: mpsc::UnboundedReceiver<oneshot::Sender<()>>,
) {
    let mut batch = Vec::with_capacity(BATCH);
    let mut open = true;
    while open {
        let mut flush = tokio::select! {
            n = rx.recv_many(&mut batch, BATCH) => {
                open = n > 0;
                None
            }
            Some(flush) = flushes.recv() => Some(flush),
        };
        // The round's first change waits a little for others.
        let deadline = tokio::time::Instant::now() + COALESCE;
        while open && flush.is_none() && batch.len() < BATCH {
            let room = BATCH - batch.len();
            tokio::select! {
                n = rx.recv_many(&mut batch, room) => open = n > 0,
                () = tokio::time::sleep_until(deadline) => break,
                Some(f) = flushes.recv() => flush = Some(f),
            }
        }
        if flush.is_some() {
            // Everything sent before the request is in the channel.
            while let Ok(change) = rx.try_recv() {
                batch.push(change);
            }
        }
        if !batch.is_empty() {
            let payloads = pack(&origin, std::mem::take(&mut batch));
            for attempt in 0..3 {
                match store.publish(&payloads).await {
                    Ok(()) => break,
                    Err(e) => {
                        tracing::debug!(error = %e, attempt, "could not notify the other servers");
                        tokio::time::sleep(Duration::from_millis(100 << attempt)).await;
                    }
                }
            }
        }
        if let Some(flush) = flush {
            let _ = flush.send(());
        }
    }
}

async fn receive(dispatcher: Dispatcher, origin: String, mut notices: mpsc::Receiver<Notice>) {
    let hub = dispatcher.events().clone();
    while let Some(notice) = notices.recv().await {
        let payload = match notice {
            Notice::Payload(text) => text,
            Notice::Gap => {
                hub.gap();
                dispatcher.wake();
                continue;
            }
        };
        let Ok(payload) = serde_json::from_str::<Payload>(&payload) else {
            tracing::debug!("ignoring a notification that is not chaoslab's");
            continue;
        };
        if payload.origin == origin {
            continue;
        }
        for relayed in &payload.changes {
            hub.apply_remote(relayed);
            match relayed.change {
                Change::Created { .. } | Change::Requeued | Change::Shards => dispatcher.wake(),
                Change::Finished {
                    status: JobStatus::Cancelled,
                } => dispatcher.cancel(&relayed.job),
                _ => {}
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use chaoslab_worker::study::JobKind;

    #[test]
    fn payloads_stay_under_the_limit_and_keep_every_change() {
        let changes: Vec<Relayed> = (0..500)
            .map(|i| Relayed {
                job: format!("0190c0c0-0000-7000-8000-{i:012}"),
                change: Change::Progress {
                    attempt: 1,
                    done: i,
                    total: 500,
                },
                error: None,
            })
            .collect();
        let payloads = pack("origin", changes.clone());
        assert!(payloads.len() > 1);
        let mut back = Vec::new();
        for (channel, p) in &payloads {
            assert_eq!(*channel, NoticeChannel::Events);
            assert!(p.len() <= MAX_PAYLOAD, "{}", p.len());
            let decoded: Payload = serde_json::from_str(p).expect("JSON");
            assert_eq!(decoded.origin, "origin");
            back.extend(decoded.changes);
        }
        assert_eq!(back, changes);
        let huge = Relayed {
            job: "j".into(),
            change: Change::Finished {
                status: JobStatus::Failed,
            },
            error: Some("x".repeat(20_000)),
        };
        let payloads = pack("origin", vec![huge]);
        assert_eq!(payloads.len(), 1);
        assert!(payloads[0].1.len() <= MAX_PAYLOAD);
    }

    #[test]
    fn a_round_keeps_its_order_across_channels() {
        let change = |i: usize, change: Change| Relayed {
            job: format!("job-{i}"),
            change,
            error: None,
        };
        let changes = vec![
            change(
                0,
                Change::Created {
                    kind: JobKind::Simulate,
                    total: 1,
                },
            ),
            change(
                1,
                Change::Created {
                    kind: JobKind::Simulate,
                    total: 1,
                },
            ),
            change(
                0,
                Change::Started {
                    kind: JobKind::Simulate,
                    attempt: 1,
                    total: 1,
                },
            ),
            change(
                0,
                Change::Finished {
                    status: JobStatus::Succeeded,
                },
            ),
            change(
                1,
                Change::Finished {
                    status: JobStatus::Cancelled,
                },
            ),
            change(
                2,
                Change::Progress {
                    attempt: 1,
                    done: 1,
                    total: 2,
                },
            ),
        ];
        let payloads = pack("origin", changes.clone());
        let channels: Vec<NoticeChannel> = payloads.iter().map(|(c, _)| *c).collect();
        assert_eq!(
            channels,
            [
                NoticeChannel::Control,
                NoticeChannel::Events,
                NoticeChannel::Control,
                NoticeChannel::Events
            ]
        );
        let back: Vec<Relayed> = payloads
            .iter()
            .flat_map(|(_, p)| serde_json::from_str::<Payload>(p).expect("JSON").changes)
            .collect();
        assert_eq!(back, changes);
    }
}
