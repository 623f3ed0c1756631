//! `LISTEN`/`NOTIFY` between the servers of one database.
//!
//! Two channels carry opaque payloads (the relay gives them meaning):
//! `chaoslab` what every process must hear (wake-ups, cancels),
//! `chaoslab_events` what only processes with event streams want (a job
//! started, progressed, finished), so that a payload of a busy worker is
//! not copied to every other worker. Publishing is one statement for a
//! whole batch (`pg_notify` over `UNNEST`), delivered when it commits; a
//! listener on both channels gets the payloads of one transaction in the
//! order they were sent. That commit does not wait for the WAL to reach
//! the disk: a notification is a hint (see the relay), and a notifying
//! transaction takes a lock every other one in the cluster queues on, so a
//! flush under it would serialise every server's notifications behind the
//! disk. What it announces was committed, durably, before. Listening needs
//! a connection of its own, held by a task that forwards payloads on a
//! bounded channel; when the connection drops (PostgreSQL restarted, a
//! network blip) the task reconnects with a capped backoff and then sends
//! [`Notice::Gap`], since whatever was published meanwhile is gone: the
//! receiver resyncs from the tables, which stay the truth.

use super::super::{Notice, NoticeChannel, StoreError};
use sqlx::postgres::{PgConnectOptions, PgListener, PgPool, PgPoolOptions};
use std::time::Duration;
use tokio::sync::mpsc;

/// A channel's name in PostgreSQL.
fn channel_name(channel: NoticeChannel) -> &'static str {
    match channel {
        NoticeChannel::Control => "chaoslab",
        NoticeChannel::Events => "chaoslab_events",
    }
}

/// Notices buffered for a slow receiver before new ones are dropped (the
/// receiver then gets a gap and resyncs).
const BUFFER: usize = 4096;

pub async fn publish(
    pool: &PgPool,
    payloads: &[(NoticeChannel, String)],
) -> Result<(), StoreError> {
    if payloads.is_empty() {
        return Ok(());
    }
    let channels: Vec<&str> = payloads.iter().map(|(c, _)| channel_name(*c)).collect();
    let texts: Vec<&str> = payloads.iter().map(|(_, p)| p.as_str()).collect();
    // One implicit transaction; `set_config(..., true)` holds for it, and
    // its commit is where synchronous_commit is read.
    sqlx::query(
        "SELECT set_config('synchronous_commit', 'off', true), pg_notify(v.channel, v.payload) \
         FROM UNNEST($1::text[], $2::text[]) AS v(channel, payload)",
    )
    .bind(&channels)
    .bind(&texts)
    .execute(pool)
    .await?;
    Ok(())
}

async fn connect(
    options: &PgConnectOptions,
    channels: &[NoticeChannel],
) -> Result<PgListener, sqlx::Error> {
    // A pool of one, without timeouts, only so PgListener can reconnect.
    let pool = PgPoolOptions::new()
        .max_connections(1)
        .acquire_timeout(Duration::from_secs(5))
        .idle_timeout(None)
        .max_lifetime(None)
        .connect_lazy_with(options.clone());
    let mut listener = PgListener::connect_with(&pool).await?;
    let names: Vec<&str> = channels.iter().map(|c| channel_name(*c)).collect();
    listener.listen_all(names).await?;
    Ok(listener)
}

/// Listens on `channels`; the first connection is made before this
/// returns, so nothing published after it is missed.
pub async fn listen(
    options: PgConnectOptions,
    channels: &[NoticeChannel],
) -> Result<mpsc::Receiver<Notice>, StoreError> {
    let channels = channels.to_vec();
    let first = connect(&options, &channels).await?;
    let (tx, rx) = mpsc::channel(BUFFER);
    tokio::spawn(run(options, channels, first, tx));
    Ok(rx)
}

async fn run(
    options: PgConnectOptions,
    channels: Vec<NoticeChannel>,
    first: PgListener,
    tx: mpsc::Sender<Notice>,
) {
    let mut listener = Some(first);
    let mut backoff = Duration::from_millis(50);
    let mut overflowed = false;
    loop {
        let Some(current) = listener.as_mut() else {
            tokio::select! {
                () = tokio::time::sleep(backoff) => {}
                () = tx.closed() => return,
            }
            match connect(&options, &channels).await {
                Ok(l) => {
                    listener = Some(l);
                    backoff = Duration::from_millis(50);
                    tracing::info!("listening for other servers' notifications again");
                    if tx.send(Notice::Gap).await.is_err() {
                        return;
                    }
                }
                Err(e) => {
                    tracing::debug!(error = %e, "cannot listen yet; retrying");
                    backoff = (backoff * 2).min(Duration::from_secs(2));
                }
            }
            continue;
        };
        let received = tokio::select! {
            received = current.try_recv() => received,
            () = tx.closed() => return,
        };
        match received {
            Ok(Some(notification)) => {
                if overflowed {
                    // Room again: tell the receiver what it missed.
                    if tx.try_send(Notice::Gap).is_ok() {
                        overflowed = false;
                    }
                }
                if !overflowed
                    && tx
                        .try_send(Notice::Payload(notification.payload().to_owned()))
                        .is_err()
                {
                    if tx.is_closed() {
                        return;
                    }
                    overflowed = true;
                }
            }
            // Lost and re-established by PgListener itself.
            Ok(None) => {
                if tx.send(Notice::Gap).await.is_err() {
                    return;
                }
            }
            Err(e) => {
                tracing::warn!(error = %e, "lost the notification connection; reconnecting");
                listener = None;
            }
        }
    }
}
