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

use super::batch::{self, InsertRequest};
use super::{
    Cancellation, Claimed, Deletion, Encoding, Expired, Insertion, JobRow, JobStatus, ListQuery,
    NewJob, OpenOptions, PointRecord, ProgressUpdate, Release, StoreError, StoredResult, Success,
    job_columns,
};
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{FromRow, QueryBuilder, Row, Sqlite};
use std::collections::HashMap;
use std::time::Duration;
use tokio::sync::mpsc;

/// The SQLite jobs database.
#[derive(Debug, Clone)]
pub struct SqliteStore {
    writer: SqlitePool,
    reader: SqlitePool,
    checkpointer: SqlitePool,
    inserts: mpsc::Sender<InsertRequest>,
    filename: std::path::PathBuf,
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

/// Rows per multi-row progress or checkpoint statement (4 parameters each,
/// well below SQLite's limit of 32766).
const PROGRESS_CHUNK: usize = 1024;

async fn insert_batch(
    writer: &SqlitePool,
    batch: &[InsertRequest],
) -> Result<Vec<Insertion>, StoreError> {
    // Every statement is a round trip to the connection's thread, so the
    // batch is one SELECT for its Idempotency-Keys and one multi-row INSERT.
    let mut tx = writer.begin_with(BEGIN_IMMEDIATE).await?;
    let keys = batch::keys(batch);
    let mut known: HashMap<String, JobRow> = HashMap::new();
    if !keys.is_empty() {
        let mut q = QueryBuilder::<Sqlite>::new(concat!(
            "SELECT idempotency_key, ",
            job_columns!(),
            " FROM jobs WHERE idempotency_key IN ("
        ));
        let mut list = q.separated(", ");
        for key in &keys {
            list.push_bind(*key);
        }
        q.push(")");
        for row in q.build().fetch_all(&mut *tx).await? {
            let key: String = row.try_get("idempotency_key")?;
            known.insert(key, JobRow::from_row(&row)?);
        }
    }
    let plans = batch::plan(batch, &known);
    let mut inserted: HashMap<String, JobRow> = HashMap::new();
    let rows = batch::to_insert(batch, &plans);
    if rows.clone().next().is_some() {
        let mut q = QueryBuilder::<Sqlite>::new(
            "INSERT INTO jobs (id, kind, status, spec, spec_hash, idempotency_key, progress_total, created_at) ",
        );
        q.push_values(rows, |mut values, InsertRequest { job, now, .. }| {
            values
                .push_bind(job.id.as_str())
                .push_bind(job.kind)
                .push_bind("queued")
                .push_bind(job.spec.as_str())
                .push_bind(job.spec_hash.as_str())
                .push_bind(job.idempotency_key.as_deref())
                .push_bind(job.progress_total)
                .push_bind(*now);
        });
        q.push(concat!(" RETURNING ", job_columns!()));
        // RETURNING yields rows in no promised order: match them by id.
        for row in q.build_query_as::<JobRow>().fetch_all(&mut *tx).await? {
            inserted.insert(row.id.clone(), row);
        }
    }
    tx.commit().await?;
    batch::outcomes(batch, &plans, &inserted, &HashMap::new())
}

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
        sqlx::migrate!("../migrations/sqlite").run(&writer).await?;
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
        tokio::spawn(batch::run_inserts(rx, move |requests| {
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
        })
    }

    /// The database file.
    pub fn filename(&self) -> &std::path::Path {
        &self.filename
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

    /// Checks that the database answers.
    pub async fn ping(&self) -> Result<(), StoreError> {
        sqlx::query("SELECT 1").execute(&self.reader).await?;
        Ok(())
    }

    /// Enqueues a job, honouring its Idempotency-Key (batched with
    /// concurrent submissions into one transaction).
    pub async fn insert_job(&self, job: NewJob, now: i64) -> Result<Insertion, StoreError> {
        batch::submit(&self.inserts, job, now).await
    }

    pub async fn get_job(&self, id: &str) -> Result<Option<JobRow>, StoreError> {
        Ok(sqlx::query_as(concat!(
            "SELECT ",
            job_columns!(),
            " FROM jobs WHERE id = ?"
        ))
        .bind(id)
        .fetch_optional(&self.reader)
        .await?)
    }

    /// The spec of a job as submitted.
    pub async fn get_spec(&self, id: &str) -> Result<Option<String>, StoreError> {
        Ok(sqlx::query_scalar("SELECT spec FROM jobs WHERE id = ?")
            .bind(id)
            .fetch_optional(&self.reader)
            .await?)
    }

    /// The latest succeeded job with this spec hash.
    pub async fn find_succeeded(&self, spec_hash: &str) -> Result<Option<JobRow>, StoreError> {
        Ok(sqlx::query_as(concat!(
            "SELECT ",
            job_columns!(),
            " FROM jobs WHERE spec_hash = ? AND status = 'succeeded' ORDER BY finished_at DESC, id DESC LIMIT 1"
        ))
        .bind(spec_hash)
        .fetch_optional(&self.reader)
        .await?)
    }

    /// Jobs newest first, keyset-paginated on (created_at, id).
    pub async fn list_jobs(&self, query: &ListQuery) -> Result<Vec<JobRow>, StoreError> {
        let (created_at, id) = query.before.clone().unwrap_or((i64::MAX, String::new()));
        let mut q = QueryBuilder::<Sqlite>::new(concat!(
            "SELECT ",
            job_columns!(),
            " FROM jobs WHERE (created_at, id) < ("
        ));
        q.push_bind(created_at).push(", ").push_bind(id).push(")");
        if let Some(status) = query.status {
            q.push(" AND status = ").push_bind(status);
        }
        if let Some(kind) = &query.kind {
            q.push(" AND kind = ").push_bind(kind.clone());
        }
        if let Some(hash) = &query.spec_hash {
            q.push(" AND spec_hash = ").push_bind(hash.clone());
        }
        q.push(" ORDER BY created_at DESC, id DESC LIMIT ")
            .push_bind(i64::from(query.limit));
        Ok(q.build_query_as::<JobRow>().fetch_all(&self.reader).await?)
    }

    /// Cancels a queued or running job.
    pub async fn cancel_job(&self, id: &str, now: i64) -> Result<Cancellation, StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let cancelled: Option<JobRow> = sqlx::query_as(concat!(
            "UPDATE jobs SET status = 'cancelled', finished_at = ?, lease_expires_at = NULL \
             WHERE id = ? AND status IN ('queued', 'running') RETURNING ",
            job_columns!()
        ))
        .bind(now)
        .bind(id)
        .fetch_optional(&mut *tx)
        .await?;
        let outcome = match cancelled {
            Some(row) => Cancellation::Cancelled(row),
            None => {
                let row: Option<JobRow> = sqlx::query_as(concat!(
                    "SELECT ",
                    job_columns!(),
                    " FROM jobs WHERE id = ?"
                ))
                .bind(id)
                .fetch_optional(&mut *tx)
                .await?;
                match row {
                    None => Cancellation::NotFound,
                    Some(row) if row.status == JobStatus::Cancelled => Cancellation::Cancelled(row),
                    Some(row) => Cancellation::Finished(row),
                }
            }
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
        } else {
            let exists: Option<i64> = sqlx::query_scalar("SELECT 1 FROM jobs WHERE id = ?")
                .bind(id)
                .fetch_optional(&mut *tx)
                .await?;
            if exists.is_some() {
                Deletion::NotFinished
            } else {
                Deletion::NotFound
            }
        };
        tx.commit().await?;
        Ok(outcome)
    }

    pub async fn deletions(&self) -> Result<i64, StoreError> {
        Ok(
            sqlx::query_scalar("SELECT value FROM counters WHERE name = 'deletions'")
                .fetch_one(&self.reader)
                .await?,
        )
    }

    /// The result's encoding, size and hash, without the blob.
    pub async fn result_meta(
        &self,
        id: &str,
    ) -> Result<Option<(Encoding, i64, String)>, StoreError> {
        Ok(
            sqlx::query_as("SELECT encoding, size, sha256 FROM results WHERE job_id = ?")
                .bind(id)
                .fetch_optional(&self.reader)
                .await?,
        )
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

    pub async fn result(&self, id: &str) -> Result<Option<StoredResult>, StoreError> {
        Ok(
            sqlx::query_as("SELECT encoding, size, sha256, data FROM results WHERE job_id = ?")
                .bind(id)
                .fetch_optional(&self.reader)
                .await?,
        )
    }

    /// Claims the oldest queued job for a new attempt leased until
    /// `lease_until`.
    ///
    /// The spec is read by a SELECT of its own: SQLite buffers every value
    /// a RETURNING clause names, so returning a 60 MB spec from the UPDATE
    /// held it three more times over.
    pub async fn claim(&self, now: i64, lease_until: i64) -> Result<Option<Claimed>, StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let claimed: Option<(String, String, i64, i64)> = sqlx::query_as(
            "UPDATE jobs SET status = 'running', attempts = attempts + 1, started_at = ?1, \
                 heartbeat_at = ?1, lease_expires_at = ?2 \
             WHERE id = (SELECT id FROM jobs WHERE status = 'queued' ORDER BY created_at, id LIMIT 1) \
             RETURNING id, kind, attempts, progress_total",
        )
        .bind(now)
        .bind(lease_until)
        .fetch_optional(&mut *tx)
        .await?;
        let claimed = match claimed {
            None => None,
            Some((id, kind, attempts, progress_total)) => {
                let spec: String = sqlx::query_scalar("SELECT spec FROM jobs WHERE id = ?")
                    .bind(&id)
                    .fetch_one(&mut *tx)
                    .await?;
                Some(Claimed {
                    id,
                    kind,
                    spec,
                    attempts,
                    progress_total,
                })
            }
        };
        tx.commit().await?;
        Ok(claimed)
    }

    /// Renews the leases of running attempts; returns, per attempt, whether
    /// it still holds its job.
    pub async fn heartbeat(
        &self,
        attempts: &[(&str, i64)],
        now: i64,
        lease_until: i64,
    ) -> Result<Vec<bool>, StoreError> {
        if attempts.is_empty() {
            return Ok(Vec::new());
        }
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let mut held = Vec::with_capacity(attempts.len());
        for (id, attempt) in attempts {
            let n = sqlx::query(
                "UPDATE jobs SET heartbeat_at = ?1, lease_expires_at = ?2 \
                 WHERE id = ?3 AND attempts = ?4 AND status = 'running' AND lease_expires_at >= ?1",
            )
            .bind(now)
            .bind(lease_until)
            .bind(id)
            .bind(attempt)
            .execute(&mut *tx)
            .await?
            .rows_affected();
            held.push(n == 1);
        }
        tx.commit().await?;
        Ok(held)
    }

    /// Requeues running jobs whose lease ran out (their process died), or
    /// fails them once they used up `max_attempts`.
    pub async fn requeue_expired(
        &self,
        now: i64,
        max_attempts: u32,
        exhausted_problem: &str,
    ) -> Result<Expired, StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let failed: Vec<String> = sqlx::query_scalar(
            "UPDATE jobs SET status = 'failed', finished_at = ?1, lease_expires_at = NULL, error = ?3 \
             WHERE status = 'running' AND lease_expires_at < ?1 AND attempts >= ?2 RETURNING id",
        )
        .bind(now)
        .bind(i64::from(max_attempts))
        .bind(exhausted_problem)
        .fetch_all(&mut *tx)
        .await?;
        let requeued: Vec<String> = sqlx::query_scalar(
            "UPDATE jobs SET status = 'queued', started_at = NULL, lease_expires_at = NULL \
             WHERE status = 'running' AND lease_expires_at < ? RETURNING id",
        )
        .bind(now)
        .fetch_all(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(Expired { requeued, failed })
    }

    /// Writes progress and finished sweep points of running attempts, in
    /// one transaction; writes of attempts that lost their job are dropped.
    pub async fn record_progress(
        &self,
        points: &[PointRecord<'_>],
        progress: &[ProgressUpdate<'_>],
        now: i64,
    ) -> Result<(), StoreError> {
        // One statement per kind and chunk: the writer is shared with
        // submissions, and every statement is a round trip to its thread.
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        for chunk in points.chunks(PROGRESS_CHUNK) {
            let mut q = QueryBuilder::<Sqlite>::new(
                "INSERT INTO sweep_points (job_id, point_index, attempt, data) \
                 SELECT v.column1, v.column2, v.column3, v.column4 FROM (",
            );
            q.push_values(chunk, |mut row, p| {
                row.push_bind(p.job_id)
                    .push_bind(p.index)
                    .push_bind(p.attempt)
                    .push_bind(p.data);
            });
            q.push(
                ") AS v JOIN jobs ON jobs.id = v.column1 AND jobs.attempts = v.column3 \
                 AND jobs.status = 'running' AND jobs.lease_expires_at >= ",
            )
            .push_bind(now)
            .push(" WHERE true ON CONFLICT (job_id, point_index) DO NOTHING");
            q.build().execute(&mut *tx).await?;
        }
        for chunk in progress.chunks(PROGRESS_CHUNK) {
            let mut q = QueryBuilder::<Sqlite>::new(
                "UPDATE jobs SET progress_done = v.column3, progress_total = v.column4 FROM (",
            );
            q.push_values(chunk, |mut row, u| {
                row.push_bind(u.job_id)
                    .push_bind(u.attempt)
                    .push_bind(u.done)
                    .push_bind(u.total);
            });
            q.push(
                ") AS v WHERE jobs.id = v.column1 AND jobs.attempts = v.column2 \
                 AND jobs.status = 'running' AND jobs.lease_expires_at >= ",
            )
            .push_bind(now);
            q.build().execute(&mut *tx).await?;
        }
        tx.commit().await?;
        Ok(())
    }

    /// The saved points of a sweep, by index.
    pub async fn sweep_points(&self, id: &str) -> Result<Vec<(i64, String)>, StoreError> {
        Ok(sqlx::query_as(
            "SELECT point_index, data FROM sweep_points WHERE job_id = ? ORDER BY point_index",
        )
        .bind(id)
        .fetch_all(&self.reader)
        .await?)
    }

    /// The attempt that computed each saved point of a sweep.
    pub async fn sweep_point_attempts(&self, id: &str) -> Result<Vec<(i64, i64)>, StoreError> {
        Ok(sqlx::query_as(
            "SELECT point_index, attempt FROM sweep_points WHERE job_id = ? ORDER BY point_index",
        )
        .bind(id)
        .fetch_all(&self.reader)
        .await?)
    }

    /// Completes an attempt with its result; false if the attempt no
    /// longer held the job (the result is then dropped).
    pub async fn complete_succeeded(
        &self,
        id: &str,
        attempt: i64,
        success: &Success,
        now: i64,
    ) -> Result<bool, StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let n = sqlx::query(
            "UPDATE jobs SET status = 'succeeded', finished_at = ?1, progress_done = progress_total, \
                 lease_expires_at = NULL, error = NULL, wall_time_us = ?2, points_restored = ?3, points_computed = ?4 \
             WHERE id = ?5 AND attempts = ?6 AND status = 'running' AND lease_expires_at >= ?1",
        )
        .bind(now)
        .bind(success.wall_time_us)
        .bind(success.points_restored)
        .bind(success.points_computed)
        .bind(id)
        .bind(attempt)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        if n == 1 {
            let r = &success.result;
            sqlx::query(
                "INSERT INTO results (job_id, encoding, size, sha256, data) VALUES (?, ?, ?, ?, ?) \
                 ON CONFLICT (job_id) DO UPDATE SET encoding = excluded.encoding, size = excluded.size, \
                     sha256 = excluded.sha256, data = excluded.data",
            )
            .bind(id)
            .bind(r.encoding)
            .bind(r.size)
            .bind(&r.sha256)
            .bind(&r.data)
            .execute(&mut *tx)
            .await?;
            if success.points_computed.is_some() {
                // A sweep's checkpoint has served its purpose.
                sqlx::query("DELETE FROM sweep_points WHERE job_id = ?")
                    .bind(id)
                    .execute(&mut *tx)
                    .await?;
            }
        }
        tx.commit().await?;
        Ok(n == 1)
    }

    /// Fails an attempt for good (an invalid spec, a failed computation).
    pub async fn complete_failed(
        &self,
        id: &str,
        attempt: i64,
        problem: &str,
        now: i64,
    ) -> Result<bool, StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let n = sqlx::query(
            "UPDATE jobs SET status = 'failed', finished_at = ?1, lease_expires_at = NULL, error = ?2 \
             WHERE id = ?3 AND attempts = ?4 AND status = 'running' AND lease_expires_at >= ?1",
        )
        .bind(now)
        .bind(problem)
        .bind(id)
        .bind(attempt)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        tx.commit().await?;
        Ok(n == 1)
    }

    /// Ends an attempt that failed through no fault of the job (a panic, a
    /// store error): requeued while attempts remain, else failed.
    pub async fn release_failed_attempt(
        &self,
        id: &str,
        attempt: i64,
        max_attempts: u32,
        problem: &str,
        now: i64,
    ) -> Result<Release, StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let status: Option<JobStatus> = sqlx::query_scalar(
            "UPDATE jobs SET \
                 status = CASE WHEN attempts >= ?1 THEN 'failed' ELSE 'queued' END, \
                 finished_at = CASE WHEN attempts >= ?1 THEN ?2 ELSE NULL END, \
                 error = CASE WHEN attempts >= ?1 THEN ?3 ELSE NULL END, \
                 started_at = CASE WHEN attempts >= ?1 THEN started_at ELSE NULL END, \
                 lease_expires_at = NULL \
             WHERE id = ?4 AND attempts = ?5 AND status = 'running' AND lease_expires_at >= ?2 \
             RETURNING status",
        )
        .bind(i64::from(max_attempts))
        .bind(now)
        .bind(problem)
        .bind(id)
        .bind(attempt)
        .fetch_optional(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(match status {
            Some(JobStatus::Queued) => Release::Requeued,
            Some(_) => Release::Failed,
            None => Release::Stale,
        })
    }

    /// Puts back an attempt interrupted by a shutdown without counting it.
    pub async fn requeue_interrupted(
        &self,
        id: &str,
        attempt: i64,
        now: i64,
    ) -> Result<bool, StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let n = sqlx::query(
            "UPDATE jobs SET status = 'queued', attempts = attempts - 1, started_at = NULL, lease_expires_at = NULL \
             WHERE id = ? AND attempts = ? AND status = 'running' AND lease_expires_at >= ?",
        )
        .bind(id)
        .bind(attempt)
        .bind(now)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        tx.commit().await?;
        Ok(n == 1)
    }
}
