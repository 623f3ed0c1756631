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
use super::shared::{
    ClaimedJob, ClaimedTask, Queries, TaskInsertParams, job_columns, keyed_jobs, settled,
};
use super::{
    BatchRecordParams, Cancellation, Claimed, Completion, Deletion, Expired, Gather, Insertion,
    JobProgress, JobRow, JobStatus, NewJob, OpenOptions, PointRecord, ProgressUpdate, ServerInfo,
    StageInput, StageOutcome, StoreError, TaskClaimParams, TaskCompleteParams, TaskDone,
    TaskHeartbeatParams, WorkerRow,
};
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{QueryBuilder, Sqlite, Transaction};
use std::collections::HashMap;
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

/// Inserts the tasks of one stage of a job, numbered from `first_task`.
async fn insert_tasks(
    tx: &mut sqlx::SqliteConnection,
    params: &TaskInsertParams<'_>,
) -> Result<(), StoreError> {
    for (c, chunk) in params.tasks.chunks(PROGRESS_CHUNK).enumerate() {
        let mut q = QueryBuilder::<Sqlite>::new(
            "INSERT INTO tasks (job_id, task, stage, rank, kind, first_unit, unit_count, status, job_created_at) ",
        );
        q.push_values(chunk.iter().enumerate(), |mut row, (i, t)| {
            let rank = (c * PROGRESS_CHUNK + i) as i64;
            row.push_bind(params.job_id)
                .push_bind(params.first_task + rank)
                .push_bind(params.stage)
                .push_bind(rank)
                .push_bind(t.kind)
                .push_bind(t.first)
                .push_bind(t.count)
                .push_bind("queued")
                .push_bind(params.job_created_at);
        });
        q.build().execute(&mut *tx).await?;
    }
    Ok(())
}

/// Adds one shard by `worker` to a job's `shard_workers` JSON.
pub(crate) fn count_worker(shard_workers: Option<&str>, worker: &str) -> String {
    let mut map: serde_json::Map<String, serde_json::Value> = shard_workers
        .and_then(|text| serde_json::from_str(text).ok())
        .unwrap_or_default();
    let n = map
        .get(worker)
        .and_then(serde_json::Value::as_i64)
        .unwrap_or(0);
    map.insert(worker.to_owned(), serde_json::Value::from(n + 1));
    serde_json::Value::Object(map).to_string()
}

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
        known = keyed_jobs(q.build().fetch_all(&mut *tx).await?)?;
    }
    let plans = batch::plan(batch, &known);
    let mut inserted: HashMap<String, JobRow> = HashMap::new();
    let rows = batch::to_insert(batch, &plans);
    if rows.clone().next().is_some() {
        let mut q = QueryBuilder::<Sqlite>::new(
            "INSERT INTO jobs (id, kind, status, spec, spec_hash, limits, idempotency_key, progress_total, created_at, shards_total) ",
        );
        q.push_values(
            rows.clone(),
            |mut values, InsertRequest { job, now, .. }| {
                values
                    .push_bind(job.id.as_str())
                    .push_bind(job.kind.name())
                    .push_bind("queued")
                    .push_bind(job.spec.as_str())
                    .push_bind(job.spec_hash.as_str())
                    .push_bind(job.limits.as_deref())
                    .push_bind(job.idempotency_key.as_deref())
                    .push_bind(job.progress_total)
                    .push_bind(*now)
                    .push_bind(job.tasks.len() as i64);
            },
        );
        q.push(concat!(" RETURNING ", job_columns!()));
        // RETURNING yields rows in no promised order: match them by id.
        for row in q.build_query_as::<JobRow>().fetch_all(&mut *tx).await? {
            inserted.insert(row.id.clone(), row);
        }
        for InsertRequest { job, now, .. } in rows {
            let first = TaskInsertParams {
                job_id: &job.id,
                job_created_at: *now,
                stage: 0,
                first_task: 0,
                tasks: &job.tasks,
            };
            insert_tasks(&mut tx, &first).await?;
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

    pub async fn claim(&self, request: &TaskClaimParams<'_>) -> Result<Vec<Claimed>, StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let mut q = QueryBuilder::<Sqlite>::new(
            "SELECT t.job_id, t.task FROM tasks t JOIN jobs j ON j.id = t.job_id \
             WHERE t.status = 'queued' AND j.status IN ('queued', 'running')",
        );
        if !request.exclude_jobs.is_empty() {
            q.push(" AND t.job_id NOT IN (");
            let mut list = q.separated(", ");
            for job in request.exclude_jobs {
                list.push_bind(*job);
            }
            q.push(")");
        }
        q.push(" ORDER BY t.rank, t.job_created_at, t.job_id, t.task LIMIT ")
            .push_bind(request.limit.max(1) as i64);
        let picked: Vec<(String, i64)> = q.build_query_as().fetch_all(&mut *tx).await?;
        let mut claimed = Vec::with_capacity(picked.len());
        let mut specs: Vec<(String, Arc<String>)> = Vec::new();
        for (job_id, task) in picked {
            let started: ClaimedTask = sqlx::query_as(
                "UPDATE tasks SET status = 'running', attempts = attempts + 1, started_at = ?1, \
                     heartbeat_at = ?1, lease_expires_at = ?2, server_id = ?3, worker = ?4 \
                 WHERE job_id = ?5 AND task = ?6 \
                 RETURNING job_id, task, stage, kind, first_unit, unit_count, attempts",
            )
            .bind(request.now)
            .bind(request.lease_until)
            .bind(&*self.server_id)
            .bind(request.worker)
            .bind(&job_id)
            .bind(task)
            .fetch_one(&mut *tx)
            .await?;
            let attempt = started.attempts;
            // No spec for a job the claimer knows, nor again for a job
            // already read in this claim (its tasks share one).
            let known = request.known_jobs.contains(&job_id.as_str())
                || specs.iter().any(|(id, _)| *id == job_id);
            let mut job: ClaimedJob = sqlx::query_as(
                "SELECT id, kind, CASE WHEN ?2 THEN NULL ELSE spec END AS spec, limits, status, \
                     attempts, progress_total, stage_state, steps_used FROM jobs WHERE id = ?1",
            )
            .bind(&job_id)
            .bind(known)
            .fetch_one(&mut *tx)
            .await?;
            let spec = match job.spec.take() {
                Some(spec) => {
                    let spec = Arc::new(spec);
                    specs.push((job_id.clone(), spec.clone()));
                    Some(spec)
                }
                None => specs
                    .iter()
                    .find(|(id, _)| *id == job_id)
                    .map(|(_, spec)| spec.clone()),
            };
            let job_started = job.status == JobStatus::Queued || job.attempts < attempt;
            if job_started {
                sqlx::query(
                    "UPDATE jobs SET status = 'running', started_at = COALESCE(started_at, ?1), \
                         attempts = max(attempts, ?2) WHERE id = ?3",
                )
                .bind(request.now)
                .bind(attempt)
                .bind(&job_id)
                .execute(&mut *tx)
                .await?;
            }
            claimed.push(started.with_job(&job, spec, job_started));
        }
        tx.commit().await?;
        Ok(claimed)
    }

    pub async fn heartbeat(
        &self,
        params: &TaskHeartbeatParams<'_>,
    ) -> Result<Vec<bool>, StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let mut held = Vec::with_capacity(params.tasks.len());
        for t in params.tasks {
            let n = sqlx::query(
                "UPDATE tasks SET heartbeat_at = ?1, lease_expires_at = ?2 \
                 WHERE job_id = ?3 AND task = ?4 AND attempts = ?5 AND status = 'running' \
                     AND lease_expires_at >= ?1",
            )
            .bind(params.now)
            .bind(params.lease_until)
            .bind(t.job_id)
            .bind(t.task)
            .bind(t.attempt)
            .execute(&mut *tx)
            .await?
            .rows_affected();
            held.push(n == 1);
        }
        sqlx::query(
            "UPDATE servers SET heartbeat_at = ?1, expires_at = ?2, units_done = ?3 WHERE id = ?4",
        )
        .bind(params.now)
        .bind(params.lease_until)
        .bind(params.units_done)
        .bind(&*self.server_id)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(held)
    }

    /// Requeues running tasks whose lease ran out (their process died), or
    /// fails their jobs once they used up `max_attempts`.
    pub async fn requeue_expired(
        &self,
        now: i64,
        max_attempts: u32,
        exhausted_problem: &str,
    ) -> Result<Expired, StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let failed: Vec<String> = sqlx::query_scalar(
            "UPDATE jobs SET status = 'failed', finished_at = ?1, lease_expires_at = NULL, error = ?3 \
             WHERE status = 'running' AND id IN (SELECT job_id FROM tasks \
                 WHERE status = 'running' AND lease_expires_at < ?1 AND attempts >= ?2) \
             RETURNING id",
        )
        .bind(now)
        .bind(i64::from(max_attempts))
        .bind(exhausted_problem)
        .fetch_all(&mut *tx)
        .await?;
        for id in &failed {
            Q::cancel_tasks(&mut tx, id).await?;
        }
        let requeued_tasks: Vec<(String, i64)> = sqlx::query_as(
            "UPDATE tasks SET status = 'queued', started_at = NULL, lease_expires_at = NULL, \
                 server_id = NULL \
             WHERE status = 'running' AND lease_expires_at < ? RETURNING job_id, task",
        )
        .bind(now)
        .fetch_all(&mut *tx)
        .await?;
        let mut requeued = Vec::new();
        let mut jobs: Vec<&str> = requeued_tasks.iter().map(|(j, _)| j.as_str()).collect();
        jobs.sort_unstable();
        jobs.dedup();
        for job in jobs {
            if Q::requeue_idle_job(&mut tx, job).await? {
                requeued.push(job.to_owned());
            }
        }
        tx.commit().await?;
        Ok(Expired {
            requeued_tasks,
            requeued,
            failed,
        })
    }

    /// Progress, then each completion in a transaction of its own: on one
    /// machine's file a commit costs little (WAL, `synchronous = NORMAL`),
    /// and the completion keeps one path.
    pub async fn record_batch(
        &self,
        params: &BatchRecordParams<'_>,
    ) -> Result<(Vec<JobProgress>, Vec<bool>), StoreError> {
        let touched = self
            .record_progress(params.units, params.progress, params.now)
            .await?;
        let mut held = Vec::with_capacity(params.results.len());
        for (task, done) in params.results {
            let params = TaskCompleteParams {
                task: *task,
                done,
                units: 0..0,
                now: params.now,
            };
            let completion = self.complete_task(&params, &super::ResultOnly).await?;
            held.push(completion == Completion::Succeeded);
        }
        Ok((touched, held))
    }

    pub async fn record_progress(
        &self,
        units: &[PointRecord<'_>],
        progress: &[ProgressUpdate<'_>],
        now: i64,
    ) -> Result<Vec<JobProgress>, StoreError> {
        // One statement per kind and chunk: the writer is shared with
        // submissions, and every statement is a round trip to its thread.
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        insert_units(&mut tx, units, Some(now)).await?;
        for chunk in progress.chunks(PROGRESS_CHUNK) {
            let mut q =
                QueryBuilder::<Sqlite>::new("UPDATE tasks SET units_done = v.column4 FROM (");
            q.push_values(chunk, |mut row, u| {
                row.push_bind(u.task.job_id)
                    .push_bind(u.task.task)
                    .push_bind(u.task.attempt)
                    .push_bind(u.done);
            });
            q.push(
                ") AS v WHERE tasks.job_id = v.column1 AND tasks.task = v.column2 \
                 AND tasks.attempts = v.column3 AND tasks.status = 'running' \
                 AND tasks.lease_expires_at >= ",
            )
            .push_bind(now);
            q.build().execute(&mut *tx).await?;
        }
        let mut jobs: Vec<&str> = progress.iter().map(|u| u.task.job_id).collect();
        jobs.sort_unstable();
        jobs.dedup();
        let mut touched = Vec::new();
        for chunk in jobs.chunks(PROGRESS_CHUNK) {
            let mut q = QueryBuilder::<Sqlite>::new(
                "UPDATE jobs SET progress_done = \
                     (SELECT COALESCE(SUM(units_done), 0) FROM tasks WHERE tasks.job_id = jobs.id) \
                 WHERE status = 'running' AND id IN (",
            );
            let mut list = q.separated(", ");
            for job in chunk {
                list.push_bind(*job);
            }
            q.push(") RETURNING id, attempts, progress_done, progress_total");
            touched.extend(
                q.build_query_as::<JobProgress>()
                    .fetch_all(&mut *tx)
                    .await?,
            );
        }
        tx.commit().await?;
        Ok(touched)
    }

    pub async fn complete_task(
        &self,
        params: &TaskCompleteParams<'_>,
        gather: &impl Gather,
    ) -> Result<Completion, StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let finished = Q::finish_task(&mut tx, FINISH_TASK, params.task, params.done, params.now);
        let Some((stage,)) = finished.await? else {
            return Ok(Completion::Fenced);
        };
        insert_units(&mut tx, &params.done.units, None).await?;
        let (state, steps_used) = count_shard(&mut tx, params.task.job_id, params.done).await?;
        if params.done.result.is_none() && stage_left(&mut tx, params.task.job_id, stage).await? > 0
        {
            tx.commit().await?;
            return Ok(Completion::Recorded);
        }
        let input = StageInput::of(stage, steps_used, state);
        let outcome = Q::stage_outcome(&mut tx, params, input, gather).await?;
        let completion = end_stage(&mut tx, params.task.job_id, stage, outcome, params.now).await?;
        tx.commit().await?;
        Ok(completion)
    }

    pub async fn register_server(
        &self,
        info: &ServerInfo,
        now: i64,
        until: i64,
    ) -> Result<(), StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        sqlx::query(
            "INSERT INTO servers (id, started_at, heartbeat_at, expires_at, role, name, host, pid, threads) \
             VALUES (?1, ?2, ?2, ?3, ?4, ?5, ?6, ?7, ?8) \
             ON CONFLICT (id) DO UPDATE SET heartbeat_at = ?2, expires_at = ?3",
        )
        .bind(&*self.server_id)
        .bind(now)
        .bind(until)
        .bind(info.role)
        .bind(&info.name)
        .bind(&info.host)
        .bind(info.pid)
        .bind(info.threads)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(())
    }

    pub async fn deregister_server(&self) -> Result<(), StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        Q::delete_server(&mut *tx, &self.server_id).await?;
        tx.commit().await?;
        Ok(())
    }

    pub async fn live_servers(&self, now: i64) -> Result<Vec<String>, StoreError> {
        Ok(
            sqlx::query_scalar("SELECT id FROM servers WHERE expires_at >= ? ORDER BY id")
                .bind(now)
                .fetch_all(&self.reader)
                .await?,
        )
    }

    pub async fn workers(&self, now: i64) -> Result<Vec<WorkerRow>, StoreError> {
        let servers: Vec<ServerRow> = sqlx::query_as(
            "SELECT id, role, name, host, pid, threads, started_at, heartbeat_at, units_done \
             FROM servers WHERE expires_at >= ? AND threads > 0 ORDER BY name, id",
        )
        .bind(now)
        .fetch_all(&self.reader)
        .await?;
        Q::fleet(&self.reader, servers).await
    }
}

/// Marks a completed attempt's task done, if the attempt still holds it,
/// bound as [`Queries::finish_task`] binds it; the task's stage if it did.
const FINISH_TASK: &str = "UPDATE tasks SET status = 'done', finished_at = $1, \
         lease_expires_at = NULL, units_done = unit_count, units_restored = $2, \
         units_computed = $3, wall_time_us = $4, worker = $5 \
     WHERE job_id = $6 AND task = $7 AND attempts = $8 AND status = 'running' \
         AND lease_expires_at >= $1 \
     RETURNING stage";

/// Counts a completed shard on its job (its worker, its steps, the job's
/// progress); the state the job's stage started from, and the steps its
/// completed tasks took.
async fn count_shard(
    tx: &mut sqlx::SqliteConnection,
    job_id: &str,
    done: &TaskDone<'_>,
) -> Result<(Option<String>, i64), StoreError> {
    let (shard_workers, state): (Option<String>, Option<String>) =
        sqlx::query_as("SELECT shard_workers, stage_state FROM jobs WHERE id = ?")
            .bind(job_id)
            .fetch_one(&mut *tx)
            .await?;
    let steps_used: i64 = sqlx::query_scalar(
        "UPDATE jobs SET shards_done = shards_done + 1, shard_workers = ?1, progress_done = \
             (SELECT COALESCE(SUM(units_done), 0) FROM tasks WHERE job_id = ?2), \
             steps_used = steps_used + ?3 \
         WHERE id = ?2 RETURNING steps_used",
    )
    .bind(count_worker(shard_workers.as_deref(), done.worker))
    .bind(job_id)
    .bind(done.steps)
    .fetch_one(&mut *tx)
    .await?;
    Ok((state, steps_used))
}

/// Tasks of a job's stage not done yet.
async fn stage_left(
    tx: &mut sqlx::SqliteConnection,
    job_id: &str,
    stage: i64,
) -> Result<i64, StoreError> {
    Ok(sqlx::query_scalar(
        "SELECT count(*) FROM tasks WHERE job_id = ? AND stage = ? AND status != 'done'",
    )
    .bind(job_id)
    .bind(stage)
    .fetch_one(&mut *tx)
    .await?)
}

/// Writes what a gathered stage (or a task's own result) came to: the
/// job's success, its next stage, or its failure.
async fn end_stage(
    tx: &mut sqlx::SqliteConnection,
    job_id: &str,
    stage: i64,
    outcome: StageOutcome,
    now: i64,
) -> Result<Completion, StoreError> {
    Ok(match outcome {
        StageOutcome::Succeeded(result) => {
            sqlx::query(
                "UPDATE jobs SET status = 'succeeded', finished_at = ?1, \
                     progress_done = progress_total, lease_expires_at = NULL, error = NULL, \
                     wall_time_us = (SELECT SUM(wall_time_us) FROM tasks WHERE job_id = ?2), \
                     points_restored = (SELECT SUM(units_restored) FROM tasks WHERE job_id = ?2), \
                     points_computed = (SELECT SUM(units_computed) FROM tasks WHERE job_id = ?2) \
                 WHERE id = ?2",
            )
            .bind(now)
            .bind(job_id)
            .execute(&mut *tx)
            .await?;
            Q::keep_result(tx, job_id, &result).await?;
            Completion::Succeeded
        }
        StageOutcome::Next { state, tasks } => {
            let (created_at, next_task): (i64, i64) =
                sqlx::query_as("SELECT created_at, shards_total FROM jobs WHERE id = ?")
                    .bind(job_id)
                    .fetch_one(&mut *tx)
                    .await?;
            let next = TaskInsertParams {
                job_id,
                job_created_at: created_at,
                stage: stage + 1,
                first_task: next_task,
                tasks: &tasks,
            };
            insert_tasks(tx, &next).await?;
            Q::advance_stage(tx, job_id, &state, tasks.len()).await?;
            Completion::NextStage { tasks: tasks.len() }
        }
        StageOutcome::Failed(problem) => {
            Q::fail_job(tx, job_id, &problem, now).await?;
            Completion::Failed(problem)
        }
    })
}

/// A row of `servers` as [`SqliteStore::workers`] reads it.
pub(crate) type ServerRow = super::ServerRow;

/// Writes finished units; with `fenced_at`, only those of attempts that
/// hold their task then (a completion writes its own under its fence).
async fn insert_units(
    tx: &mut sqlx::SqliteConnection,
    units: &[PointRecord<'_>],
    fenced_at: Option<i64>,
) -> Result<(), StoreError> {
    for chunk in units.chunks(PROGRESS_CHUNK) {
        let mut q = QueryBuilder::<Sqlite>::new(
            "INSERT INTO sweep_points (job_id, point_index, attempt, data) \
             SELECT v.column1, v.column3, v.column4, v.column5 FROM (",
        );
        q.push_values(chunk, |mut row, p| {
            row.push_bind(p.task.job_id)
                .push_bind(p.task.task)
                .push_bind(p.index)
                .push_bind(p.task.attempt)
                .push_bind(p.data);
        });
        q.push(") AS v");
        if let Some(now) = fenced_at {
            q.push(
                " JOIN tasks ON tasks.job_id = v.column1 AND tasks.task = v.column2 \
                 AND tasks.attempts = v.column4 AND tasks.status = 'running' \
                 AND tasks.lease_expires_at >= ",
            )
            .push_bind(now);
        }
        q.push(" WHERE true ON CONFLICT (job_id, point_index) DO NOTHING");
        q.build().execute(&mut *tx).await?;
    }
    Ok(())
}
