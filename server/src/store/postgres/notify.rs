//! `LISTEN`/`NOTIFY` between the servers of one database.
//!
//! One channel, `chaoslab`, carries opaque payloads (the events module
//! gives them meaning). Publishing is one statement for a whole batch
//! (`pg_notify` over `UNNEST`), delivered when it commits. Listening needs
//! a connection of its own, held by a task that forwards payloads on a
//! bounded channel; when the connection drops (PostgreSQL restarted, a
//! network blip) the task reconnects with a capped backoff and then sends
//! [`Notice::Gap`], since whatever was published meanwhile is gone: the
//! receiver resyncs from the tables, which stay the truth.

use super::super::{Notice, StoreError};
use sqlx::postgres::{PgConnectOptions, PgListener, PgPool, PgPoolOptions};
use std::time::Duration;
use tokio::sync::mpsc;

/// The notification channel.
pub const CHANNEL: &str = "chaoslab";

/// Notices buffered for a slow receiver before new ones are dropped (the
/// receiver then gets a gap and resyncs).
const BUFFER: usize = 4096;

pub async fn publish(pool: &PgPool, payloads: &[String]) -> Result<(), StoreError> {
    if payloads.is_empty() {
        return Ok(());
    }
    sqlx::query("SELECT pg_notify($1, p) FROM UNNEST($2::text[]) AS p")
        .bind(CHANNEL)
        .bind(payloads)
        .execute(pool)
        .await?;
    Ok(())
}

async fn connect(options: &PgConnectOptions) -> Result<PgListener, sqlx::Error> {
    // A pool of one, without timeouts, only so PgListener can reconnect.
    let pool = PgPoolOptions::new()
        .max_connections(1)
        .acquire_timeout(Duration::from_secs(5))
        .idle_timeout(None)
        .max_lifetime(None)
        .connect_lazy_with(options.clone());
    let mut listener = PgListener::connect_with(&pool).await?;
    listener.listen(CHANNEL).await?;
    Ok(listener)
}

/// Listens on [`CHANNEL`]; the first connection is made before this
/// returns, so nothing published after it is missed.
pub async fn listen(options: PgConnectOptions) -> Result<mpsc::Receiver<Notice>, StoreError> {
    let first = connect(&options).await?;
    let (tx, rx) = mpsc::channel(BUFFER);
    tokio::spawn(run(options, first, tx));
    Ok(rx)
}

async fn run(options: PgConnectOptions, first: PgListener, tx: mpsc::Sender<Notice>) {
    let mut listener = Some(first);
    let mut backoff = Duration::from_millis(50);
    let mut overflowed = false;
    loop {
        let Some(current) = listener.as_mut() else {
            tokio::select! {
                () = tokio::time::sleep(backoff) => {}
                () = tx.closed() => return,
            }
            match connect(&options).await {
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
