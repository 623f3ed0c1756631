//! The SQLite store: the embedded default, one file and no set-up.
//!
//! SQLite allows one writer at a time, so the store keeps two pools over
//! the same WAL-mode file: a single-connection writer pool, through which
//! every write goes in a `BEGIN IMMEDIATE` transaction (the write lock is
//! taken up front, so a transaction never fails half-way with
//! `SQLITE_BUSY` on lock upgrade, and in-process writers queue on the pool
//! instead of spinning on the busy timeout), and a reader pool that WAL
//! lets run beside it. `synchronous = NORMAL` in WAL mode keeps every
//! commit atomic and durable across a process crash (the case that matters
//! here); only an OS crash can lose the last commits.
//!
//! Several servers may share one file on one machine: claims are single
//! statements under the write lock, and fencing does the rest. What SQLite
//! lacks is a channel between them, so a cancel through another server
//! reaches the running attempt at its next heartbeat, and live event
//! streams show only the server's own jobs (PostgreSQL has both). Which
//! servers are alive is told by a lock file beside the database
//! ([`crate::instance`]): the kernel drops it the moment a process dies,
//! which no heartbeat row can match on one machine.
//!
//! The statements that read the same as PostgreSQL's are not here but in
//! `store::shared`; what is here is SQLite's own, a file per concern:
//! submissions (`insert`), claims (`claim`), completions and progress
//! (`complete`), and leases with the live servers (`lease`).

mod claim;
mod complete;
mod insert;
mod lease;

use super::batch::{self, InsertRequest};
use super::shared::{Queries, settled};
use super::{Cancellation, Deletion, Insertion, NewJob, OpenOptions, StoreError};
use insert::insert_batch;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{Sqlite, Transaction};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;

/// The statements SQLite runs as PostgreSQL does.
type Q = Queries<Sqlite>;

/// The SQLite jobs database.
#[derive(Debug, Clone)]
pub struct SqliteStore {
    writer: SqlitePool,
    reader: SqlitePool,
    checkpointer: SqlitePool,
    inserts: mpsc::Sender<InsertRequest>,
    filename: std::path::PathBuf,
    /// This process's id among the servers.
    server_id: Arc<str>,
}

const BEGIN_IMMEDIATE: &str = "BEGIN IMMEDIATE";

/// How often the WAL is checkpointed, and its size (in pages) above which
/// a checkpoint also restarts it.
const CHECKPOINT_INTERVAL: Duration = Duration::from_millis(250);
const RESTART_WAL_PAGES: i64 = 4096;

/// Copies the WAL back into the database, beside the writer.
///
/// SQLite's automatic checkpoint runs inside whichever commit crosses its
/// threshold, and its copying and fsyncs then stall that commit and every
/// write queued behind the one writer (measured: the p99 of submissions
/// under load roughly halves without it). Here a connection of its own
/// runs a passive checkpoint a few times a second, which does that work
/// while the writer goes on appending and never takes the write lock.
///
/// A passive checkpoint alone never lets the WAL start over under a steady
/// stream of writes, so once it holds more than 16 MiB a RESTART checkpoint
/// follows. That one holds the write lock, and it goes through the writer
/// connection, in turn with every other write: run from a connection of its
/// own it had to win the write lock from the writer through SQLite's busy
/// handler, and the writer, locked out meanwhile, slept in the busy
/// handler's coarse steps too (measured: BEGIN IMMEDIATE waiting 35 to 66 ms
/// at 2 000 submissions/s). Since the passive checkpoint just copied nearly
/// every frame, the RESTART has little left to copy.
async fn run_checkpoints(connection: SqlitePool, writer: SqlitePool) {
    let mut tick = tokio::time::interval(CHECKPOINT_INTERVAL);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        if connection.is_closed() {
            break;
        }
        if let Err(e) = checkpoint(&connection, &writer, RESTART_WAL_PAGES).await
            && !connection.is_closed()
        {
            tracing::warn!(error = %e, "WAL checkpoint failed");
        }
    }
}

/// One passive checkpoint on `connection`, and a RESTART one on `writer`
/// when the WAL held more than `restart_above` pages.
async fn checkpoint(
    connection: &SqlitePool,
    writer: &SqlitePool,
    restart_above: i64,
) -> Result<(), sqlx::Error> {
    let (_, wal_pages, _): (i64, i64, i64) = sqlx::query_as("PRAGMA wal_checkpoint(PASSIVE)")
        .fetch_one(connection)
        .await?;
    if wal_pages > restart_above {
        sqlx::query("PRAGMA wal_checkpoint(RESTART)")
            .execute(writer)
            .await?;
    }
    Ok(())
}

/// Rows per multi-row progress or checkpoint statement (at most 10
/// parameters each, well below SQLite's limit of 32766).
const PROGRESS_CHUNK: usize = 1024;

impl SqliteStore {
    /// Opens (creating if needed) and migrates the database.
    pub async fn open(
        options: SqliteConnectOptions,
        open: OpenOptions,
    ) -> Result<SqliteStore, StoreError> {
        let filename = options.get_filename().to_owned();
        let options = options
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .busy_timeout(Duration::from_secs(10))
            .foreign_keys(true)
            .statement_cache_capacity(64)
            // Checkpoints run beside the writer (`run_checkpoints`), never
            // inside a commit; the WAL file is cut back to 64 MiB after one.
            .pragma("wal_autocheckpoint", "0")
            .pragma("journal_size_limit", "67108864");
        // A local file needs no liveness ping before each use (sqlx's
        // default), which would be one more round trip per transaction.
        let writer = SqlitePoolOptions::new()
            .test_before_acquire(false)
            .max_connections(1)
            .min_connections(1)
            .idle_timeout(None)
            .max_lifetime(None)
            .acquire_timeout(Duration::from_secs(60))
            .connect_with(options.clone())
            .await?;
        super::migrations::sqlite().run(&writer).await?;
        let reader = SqlitePoolOptions::new()
            .test_before_acquire(false)
            .max_connections(open.connections.max(1))
            .idle_timeout(None)
            .max_lifetime(None)
            .acquire_timeout(Duration::from_secs(60))
            .connect_with(options.clone())
            .await?;
        let (inserts, rx) = mpsc::channel(4 * batch::INSERT_BATCH);
        let batch_writer = writer.clone();
        // One writer: one insert transaction at a time.
        tokio::spawn(batch::run_inserts(rx, 1, move |requests| {
            let writer = batch_writer.clone();
            async move {
                let outcome = insert_batch(&writer, &requests).await;
                (requests, outcome)
            }
        }));
        let checkpointer = SqlitePoolOptions::new()
            .test_before_acquire(false)
            .max_connections(1)
            .idle_timeout(None)
            .max_lifetime(None)
            .connect_with(options)
            .await?;
        tokio::spawn(run_checkpoints(checkpointer.clone(), writer.clone()));
        Ok(SqliteStore {
            writer,
            reader,
            checkpointer,
            inserts,
            filename,
            server_id: Arc::from(uuid::Uuid::now_v7().hyphenated().to_string()),
        })
    }

    /// The database file.
    pub fn filename(&self) -> &std::path::Path {
        &self.filename
    }

    pub fn server_id(&self) -> &str {
        &self.server_id
    }

    /// Waits for in-flight statements and closes the database.
    pub async fn close(&self) {
        self.checkpointer.close().await;
        self.reader.close().await;
        self.writer.close().await;
    }

    /// Checkpoints the WAL now (restarting it above `restart_above` pages),
    /// as the background task does every 250 ms.
    pub async fn checkpoint(&self, restart_above: i64) -> Result<(), StoreError> {
        Ok(checkpoint(&self.checkpointer, &self.writer, restart_above).await?)
    }

    /// A write transaction, on the one writer with its lock taken up front.
    pub(crate) async fn begin_write(&self) -> Result<Transaction<'static, Sqlite>, StoreError> {
        Ok(self.writer.begin_with(BEGIN_IMMEDIATE).await?)
    }

    /// A write transaction for a fenced write to one job's tasks: the
    /// write lock covers them already.
    pub(crate) async fn begin_job_write(
        &self,
        _job_id: &str,
    ) -> Result<Transaction<'static, Sqlite>, StoreError> {
        self.begin_write().await
    }

    /// The pool that reads go through, beside the writer.
    pub(crate) fn reads(&self) -> &SqlitePool {
        &self.reader
    }

    /// Enqueues a job, honouring its Idempotency-Key (batched with
    /// concurrent submissions into one transaction).
    pub async fn insert_job(&self, job: NewJob, now: i64) -> Result<Insertion, StoreError> {
        batch::submit(&self.inserts, job, now).await
    }

    /// Cancels a queued or running job.
    pub async fn cancel_job(&self, id: &str, now: i64) -> Result<Cancellation, StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let outcome = match Q::cancel_job_row(&mut tx, id, now).await? {
            Some(row) => {
                Q::cancel_tasks(&mut tx, id).await?;
                Cancellation::Cancelled(row)
            }
            None => settled(Q::get_job(&mut *tx, id).await?),
        };
        tx.commit().await?;
        Ok(outcome)
    }

    /// Deletes a finished job with its result and checkpoint.
    pub async fn delete_job(&self, id: &str) -> Result<Deletion, StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let deleted = sqlx::query(
            "DELETE FROM jobs WHERE id = ? AND status IN ('succeeded', 'failed', 'cancelled')",
        )
        .bind(id)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        let outcome = if deleted == 1 {
            sqlx::query("UPDATE counters SET value = value + 1 WHERE name = 'deletions'")
                .execute(&mut *tx)
                .await?;
            Deletion::Deleted
        } else if Q::job_exists(&mut *tx, id).await? {
            Deletion::NotFinished
        } else {
            Deletion::NotFound
        };
        tx.commit().await?;
        Ok(outcome)
    }

    /// Bytes the result's blob takes as stored, read without the blob.
    pub async fn result_stored_bytes(&self, id: &str) -> Result<Option<i64>, StoreError> {
        Ok(
            sqlx::query_scalar("SELECT length(data) FROM results WHERE job_id = ?")
                .bind(id)
                .fetch_optional(&self.reader)
                .await?,
        )
    }
}
