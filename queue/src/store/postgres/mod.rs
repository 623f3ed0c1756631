//! The PostgreSQL store: one database that any number of servers share.
//!
//! The queue follows the durable queues that run on PostgreSQL in
//! production (River, Oban, graphile-worker): a claim is one statement, an
//! `UPDATE` fed by a `SELECT ... FOR UPDATE SKIP LOCKED` CTE over the
//! partial index of queued jobs, so concurrent claimers on any number of
//! servers never wait for each other and never take the same job. Every
//! later write of the attempt is fenced as on SQLite (id, attempt, status
//! and an unexpired lease), which those queues do by state alone.
//!
//! Batches go through `UNNEST` of one array per column: one statement and
//! one round trip whatever the batch's size, with no limit on bind
//! parameters to chunk around.
//!
//! One reaper at a time: `requeue_expired` runs under a transaction-scoped
//! advisory lock, and a server that does not get it leaves the round to
//! the one that has it. Which servers are alive is the database's own
//! knowledge (the `servers` table and a session lock per server, see the
//! migration and [`PgStore::register_server`]); the jobs of a dead server
//! are requeued at once instead of after their leases.
//!
//! `LISTEN`/`NOTIFY` (in `notify`) carries hints between the servers: a
//! job was queued, cancelled, made progress. They are hints: whoever acts
//! on them also polls, so a notification lost to a dropped connection
//! delays, never loses, anything.

mod notify;

use super::batch::{self, InsertRequest};
use super::shared::{
    ClaimedJob, ClaimedTask, Queries, TaskInsertParams, job_columns, job_kind, keyed_jobs, settled,
};
use super::{
    BatchRecordParams, Cancellation, Claimed, Completion, Deletion, Expired, Gather, Insertion,
    JobProgress, JobRow, JobStatus, NewJob, Notice, NoticeChannel, OpenOptions, PointRecord,
    ProgressUpdate, ServerInfo, ServerRow, StageInput, StageOutcome, StoreError, TaskClaimParams,
    TaskCompleteParams, TaskDone, TaskHeartbeatParams, TaskRef, WorkerRow,
};
use chaoslab_worker::study::JobKind;
use sqlx::postgres::{PgConnectOptions, PgConnection, PgPool, PgPoolOptions, PgRow};
use sqlx::{Connection, FromRow, Postgres, Row, Transaction};
use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use tokio::sync::{Mutex, mpsc};

/// The statements PostgreSQL runs as SQLite does.
type Q = Queries<Postgres>;

/// The first key of every advisory lock chaoslab takes ("chlb").
const LOCK_NAMESPACE: i32 = 0x6368_6c62;
/// The second key of the reaper's lock (servers use their `lock_key`).
const REAPER_LOCK: i32 = 0;

/// This server's entry among the live servers.
#[derive(Debug)]
struct Registration {
    lock_key: i32,
    /// The connection holding the session lock; `None` after it died,
    /// until the next heartbeat takes the lock again.
    connection: Option<PgConnection>,
}

/// The PostgreSQL jobs database.
#[derive(Debug, Clone)]
pub struct PgStore {
    pool: PgPool,
    options: Arc<PgConnectOptions>,
    inserts: mpsc::Sender<InsertRequest>,
    /// This process's server id (a UUID), stamped on the jobs it claims.
    server_id: Arc<str>,
    /// Whether this server is among the live servers: only then do its
    /// claims carry its id (a job claimed by no registered server is
    /// recovered by its lease alone).
    registered: Arc<AtomicBool>,
    registration: Arc<Mutex<Option<Registration>>>,
    /// Tokens of claims sent whose answer was lost.
    unanswered_claims: Arc<Mutex<Vec<String>>>,
    /// What this server registered as.
    info: Arc<Mutex<Option<ServerInfo>>>,
}

/// Live servers, by id: rows not expired whose lock is held, or was not
/// taken since the database started (a restarted PostgreSQL holds no lock
/// yet, and its servers are not dead for that).
const DEAD_SERVERS: &str = "SELECT s.id FROM servers s WHERE s.expires_at < $1 \
     OR (s.locked_at > pg_postmaster_start_time() AND NOT EXISTS ( \
         SELECT 1 FROM pg_locks l WHERE l.locktype = 'advisory' AND l.granted \
         AND l.database = (SELECT oid FROM pg_database WHERE datname = current_database()) \
         AND l.classid = 1667787874::oid AND l.objid = s.lock_key::oid AND l.objsubid = 2))";

/// Inserts the tasks of one stage of a job, numbered from `first_task`.
async fn insert_tasks(
    tx: &mut PgConnection,
    params: &TaskInsertParams<'_>,
) -> Result<(), StoreError> {
    if params.tasks.is_empty() {
        return Ok(());
    }
    let kinds: Vec<&str> = params.tasks.iter().map(|t| t.kind).collect();
    let firsts: Vec<i64> = params.tasks.iter().map(|t| t.first).collect();
    let counts: Vec<i64> = params.tasks.iter().map(|t| t.count).collect();
    sqlx::query(
        "INSERT INTO tasks (job_id, task, stage, rank, kind, first_unit, unit_count, status, job_created_at) \
         SELECT $1, $2 + v.rank - 1, $3, v.rank - 1, v.kind, v.first, v.count, 'queued', $4 \
         FROM UNNEST($5::text[], $6::int8[], $7::int8[]) WITH ORDINALITY AS v(kind, first, count, rank)",
    )
    .bind(params.job_id)
    .bind(params.first_task)
    .bind(params.stage)
    .bind(params.job_created_at)
    .bind(&kinds)
    .bind(&firsts)
    .bind(&counts)
    .execute(&mut *tx)
    .await?;
    Ok(())
}

/// Locks every task of a job, in task order, before its job row: the
/// order every transaction that writes both keeps (claims and completions
/// lock one task, then the job), so none waits on another in a cycle.
async fn lock_tasks(tx: &mut PgConnection, job_id: &str) -> Result<(), StoreError> {
    sqlx::query("SELECT task FROM tasks WHERE job_id = $1 ORDER BY task FOR UPDATE")
        .bind(job_id)
        .fetch_all(&mut *tx)
        .await?;
    Ok(())
}

/// Stops every task of a job that has not finished.
async fn cancel_tasks(tx: &mut PgConnection, job_ids: &[&str]) -> Result<(), StoreError> {
    sqlx::query(
        "UPDATE tasks SET status = 'cancelled', lease_expires_at = NULL \
         WHERE job_id = ANY($1) AND status IN ('queued', 'running')",
    )
    .bind(job_ids)
    .execute(&mut *tx)
    .await?;
    Ok(())
}

/// Puts running jobs back in the queue when none of their tasks runs any
/// more; those it did.
async fn requeue_idle_jobs(
    tx: &mut PgConnection,
    job_ids: &[&str],
) -> Result<Vec<String>, StoreError> {
    Ok(sqlx::query_scalar(
        "UPDATE jobs SET status = 'queued', started_at = NULL \
         WHERE id = ANY($1) AND status = 'running' \
             AND NOT EXISTS (SELECT 1 FROM tasks WHERE tasks.job_id = jobs.id AND tasks.status = 'running') \
         RETURNING id",
    )
    .bind(job_ids)
    .fetch_all(&mut *tx)
    .await?)
}

/// Writes finished units; with `fenced_at`, only those of attempts that
/// hold their task then.
async fn insert_units(
    tx: &mut PgConnection,
    units: &[PointRecord<'_>],
    fenced_at: Option<i64>,
) -> Result<(), StoreError> {
    if units.is_empty() {
        return Ok(());
    }
    let ids: Vec<&str> = units.iter().map(|p| p.task.job_id).collect();
    let tasks: Vec<i64> = units.iter().map(|p| p.task.task).collect();
    let indexes: Vec<i64> = units.iter().map(|p| p.index).collect();
    let attempts: Vec<i64> = units.iter().map(|p| p.task.attempt).collect();
    let data: Vec<&str> = units.iter().map(|p| p.data).collect();
    let fence = if fenced_at.is_some() {
        "JOIN tasks ON tasks.job_id = v.id AND tasks.task = v.task AND tasks.attempts = v.attempt \
         AND tasks.status = 'running' AND tasks.lease_expires_at >= $6"
    } else {
        "WHERE $6::int8 IS NULL"
    };
    sqlx::query(sqlx::AssertSqlSafe(format!(
        "INSERT INTO sweep_points (job_id, point_index, attempt, data) \
         SELECT v.id, v.point_index, v.attempt, v.data \
         FROM UNNEST($1::text[], $2::int8[], $3::int8[], $4::int8[], $5::text[]) \
             AS v(id, task, point_index, attempt, data) {fence} \
         ON CONFLICT (job_id, point_index) DO NOTHING"
    )))
    .bind(&ids)
    .bind(&tasks)
    .bind(&indexes)
    .bind(&attempts)
    .bind(&data)
    .bind(fenced_at)
    .execute(&mut *tx)
    .await?;
    Ok(())
}

/// Writes the progress of running attempts (those that lost their task
/// write nothing); the progress of the jobs it moved.
async fn record_progress(
    tx: &mut PgConnection,
    progress: &[ProgressUpdate<'_>],
    now: i64,
) -> Result<Vec<JobProgress>, StoreError> {
    if progress.is_empty() {
        return Ok(Vec::new());
    }
    let ids: Vec<&str> = progress.iter().map(|u| u.task.job_id).collect();
    let tasks: Vec<i64> = progress.iter().map(|u| u.task.task).collect();
    let attempts: Vec<i64> = progress.iter().map(|u| u.task.attempt).collect();
    let done: Vec<i64> = progress.iter().map(|u| u.done).collect();
    // The job's progress is the sum of its tasks': moved by each
    // task's change, read under the task's row lock (a sum over a
    // job's tasks on every write was quadratic in its shards).
    let deltas: Vec<(String, i64)> = sqlx::query_as(
        "WITH v AS ( \
                 SELECT * FROM UNNEST($1::text[], $2::int8[], $3::int8[], $4::int8[]) \
                     AS v(id, task, attempt, done) \
             ), old AS ( \
                 SELECT t.job_id, t.task, t.units_done, v.done FROM tasks t \
                 JOIN v ON t.job_id = v.id AND t.task = v.task AND t.attempts = v.attempt \
                 WHERE t.status = 'running' AND t.lease_expires_at >= $5 \
                 ORDER BY t.job_id, t.task FOR UPDATE OF t \
             ), moved AS ( \
                 UPDATE tasks SET units_done = old.done FROM old \
                 WHERE tasks.job_id = old.job_id AND tasks.task = old.task \
                 RETURNING tasks.job_id, old.done - old.units_done AS delta \
             ) \
             SELECT job_id, SUM(delta)::int8 FROM moved GROUP BY job_id",
    )
    .bind(&ids)
    .bind(&tasks)
    .bind(&attempts)
    .bind(&done)
    .bind(now)
    .fetch_all(&mut *tx)
    .await?;
    // Each job's row by a plain one-row UPDATE, in id order (as
    // every statement that locks several keeps them), and only
    // the jobs whose progress moved (a shard's first report, of
    // no unit done, moves none). One statement locking the rows
    // in a CTE and updating them in its outer scan deadlocked
    // against another writer's same statement on a sweep's one
    // row: the outer scan met an older version of the row that
    // the other, waiting on this transaction, held the tuple lock
    // of (PostgreSQL's log, 16 workers on one sweep: four in a
    // run, each a second of deadlock_timeout for the whole fleet).
    let mut moved: Vec<(String, i64)> = deltas
        .into_iter()
        .filter(|(_, delta)| *delta != 0)
        .collect();
    moved.sort_unstable();
    let mut touched: Vec<JobProgress> = Vec::with_capacity(moved.len());
    for (job, delta) in &moved {
        let row: Option<JobProgress> = sqlx::query_as(
            "UPDATE jobs SET progress_done = progress_done + $2 \
                 WHERE id = $1 AND status = 'running' \
                 RETURNING id, attempts, progress_done, progress_total",
        )
        .bind(job)
        .bind(delta)
        .fetch_optional(&mut *tx)
        .await?;
        touched.extend(row);
    }
    Ok(touched)
}

/// Completes attempts that produced their job's result, in a few
/// statements whatever their number; per attempt, whether it still held its
/// task (the rest write nothing). Each such task is the only one of its job
/// still running (a whole job, a swarm's finish), so no two of these
/// transactions wait on each other's job rows.
async fn complete_results(
    tx: &mut PgConnection,
    results: &[(TaskRef<'_>, &TaskDone<'_>)],
    now: i64,
) -> Result<Vec<bool>, StoreError> {
    if results.is_empty() {
        return Ok(Vec::new());
    }
    let held = finish_result_tasks(tx, results, now).await?;
    let holds: Vec<bool> = results
        .iter()
        .map(|(t, _)| held.iter().any(|(j, n)| j == t.job_id && *n == t.task))
        .collect();
    let done: Vec<&(TaskRef<'_>, &TaskDone<'_>)> = results
        .iter()
        .zip(&holds)
        .filter_map(|(r, holds)| holds.then_some(r))
        .collect();
    if done.is_empty() {
        return Ok(holds);
    }
    let with_units = succeed_jobs(tx, &done, now).await?;
    insert_results(tx, &done).await?;
    if !with_units.is_empty() {
        sqlx::query("DELETE FROM sweep_points WHERE job_id = ANY($1)")
            .bind(&with_units)
            .execute(&mut *tx)
            .await?;
    }
    Ok(holds)
}

/// Marks done the tasks of the attempts that still hold them; those
/// tasks, (job, task).
async fn finish_result_tasks(
    tx: &mut PgConnection,
    results: &[(TaskRef<'_>, &TaskDone<'_>)],
    now: i64,
) -> Result<Vec<(String, i64)>, StoreError> {
    let ids: Vec<&str> = results.iter().map(|(t, _)| t.job_id).collect();
    let tasks: Vec<i64> = results.iter().map(|(t, _)| t.task).collect();
    let attempts: Vec<i64> = results.iter().map(|(t, _)| t.attempt).collect();
    let restored: Vec<Option<i64>> = results.iter().map(|(_, d)| d.units_restored).collect();
    let computed: Vec<Option<i64>> = results.iter().map(|(_, d)| d.units_computed).collect();
    let walls: Vec<i64> = results.iter().map(|(_, d)| d.wall_time_us).collect();
    let workers: Vec<&str> = results.iter().map(|(_, d)| d.worker).collect();
    // Rows locked in (job, task) order, then the jobs' in id order, as
    // every statement that locks several does: no two wait in a cycle.
    Ok(sqlx::query_as(
        "WITH v AS ( \
             SELECT * FROM UNNEST($2::text[], $3::int8[], $4::int8[], $5::int8[], $6::int8[], \
                 $7::int8[], $8::text[]) AS v(id, task, attempt, restored, computed, wall, worker) \
         ), held AS ( \
             SELECT t.job_id, t.task FROM tasks t \
             JOIN v ON t.job_id = v.id AND t.task = v.task AND t.attempts = v.attempt \
             WHERE t.status = 'running' AND t.lease_expires_at >= $1 \
             ORDER BY t.job_id, t.task FOR UPDATE OF t \
         ) \
         UPDATE tasks SET status = 'done', finished_at = $1, lease_expires_at = NULL, \
             units_done = unit_count, units_restored = v.restored, units_computed = v.computed, \
             wall_time_us = v.wall, worker = v.worker \
         FROM held JOIN v ON v.id = held.job_id AND v.task = held.task \
         WHERE tasks.job_id = held.job_id AND tasks.task = held.task \
         RETURNING tasks.job_id, tasks.task",
    )
    .bind(now)
    .bind(&ids)
    .bind(&tasks)
    .bind(&attempts)
    .bind(&restored)
    .bind(&computed)
    .bind(&walls)
    .bind(&workers)
    .fetch_all(&mut *tx)
    .await?)
}

/// The jobs of completions that produced their result, succeeded with
/// their task's figures; those whose units are stored, to delete.
async fn succeed_jobs(
    tx: &mut PgConnection,
    done: &[&(TaskRef<'_>, &TaskDone<'_>)],
    now: i64,
) -> Result<Vec<String>, StoreError> {
    let ids: Vec<&str> = done.iter().map(|(t, _)| t.job_id).collect();
    let workers: Vec<&str> = done.iter().map(|(_, d)| d.worker).collect();
    let steps: Vec<i64> = done.iter().map(|(_, d)| d.steps).collect();
    let walls: Vec<i64> = done.iter().map(|(_, d)| d.wall_time_us).collect();
    let restored: Vec<Option<i64>> = done.iter().map(|(_, d)| d.units_restored).collect();
    let computed: Vec<Option<i64>> = done.iter().map(|(_, d)| d.units_computed).collect();
    // The shard-worker counts as `count_worker` keeps them (a JSON object
    // of names to counts), here in jsonb so that no read comes first. A
    // job of one task (a simulation, an analysis, a sweep run whole) takes
    // its times and points from this task as it is; only a swarm's finish
    // sums the tasks before it (the CASE runs the subqueries for it alone).
    // The jobs whose units are stored come back, for the delete below.
    Ok(sqlx::query_scalar::<_, Option<String>>(
        "WITH locked AS (SELECT id FROM jobs WHERE id = ANY($2) ORDER BY id FOR NO KEY UPDATE) \
         UPDATE jobs SET status = 'succeeded', finished_at = $1, progress_done = progress_total, \
             lease_expires_at = NULL, error = NULL, shards_done = shards_done + 1, \
             steps_used = steps_used + v.steps, \
             shard_workers = (COALESCE(jobs.shard_workers, '{}')::jsonb || jsonb_build_object(v.worker, \
                 COALESCE((jobs.shard_workers::jsonb ->> v.worker)::int8, 0) + 1))::text, \
             wall_time_us = CASE WHEN jobs.shards_total = 1 THEN v.wall ELSE \
                 (SELECT SUM(wall_time_us)::int8 FROM tasks WHERE tasks.job_id = v.id) END, \
             points_restored = CASE WHEN jobs.shards_total = 1 THEN v.restored ELSE \
                 (SELECT SUM(units_restored)::int8 FROM tasks WHERE tasks.job_id = v.id) END, \
             points_computed = CASE WHEN jobs.shards_total = 1 THEN v.computed ELSE \
                 (SELECT SUM(units_computed)::int8 FROM tasks WHERE tasks.job_id = v.id) END \
         FROM UNNEST($2::text[], $3::text[], $4::int8[], $5::int8[], $6::int8[], $7::int8[]) \
             AS v(id, worker, steps, wall, restored, computed) \
         WHERE jobs.id = v.id AND jobs.id IN (SELECT id FROM locked) \
         RETURNING CASE WHEN jobs.kind IN ('sweep', 'optimize') THEN jobs.id END",
    )
    .bind(now)
    .bind(&ids)
    .bind(&workers)
    .bind(&steps)
    .bind(&walls)
    .bind(&restored)
    .bind(&computed)
    .fetch_all(&mut *tx)
    .await?
    .into_iter()
    .flatten()
    .collect())
}

/// The results of the completions that produced them.
async fn insert_results(
    tx: &mut PgConnection,
    done: &[&(TaskRef<'_>, &TaskDone<'_>)],
) -> Result<(), StoreError> {
    let ids: Vec<&str> = done.iter().map(|(t, _)| t.job_id).collect();
    let mut encodings: Vec<&str> = Vec::with_capacity(done.len());
    let mut sizes: Vec<i64> = Vec::with_capacity(done.len());
    let mut hashes: Vec<&str> = Vec::with_capacity(done.len());
    let mut blobs: Vec<&[u8]> = Vec::with_capacity(done.len());
    for (_, d) in done {
        let Some(result) = &d.result else {
            return Err(StoreError::Corrupt(
                "a batched completion without its result".into(),
            ));
        };
        encodings.push(result.encoding.name());
        sizes.push(result.size);
        hashes.push(&result.sha256);
        blobs.push(&result.data);
    }
    sqlx::query(
        "INSERT INTO results (job_id, encoding, size, sha256, data) \
         SELECT * FROM UNNEST($1::text[], $2::text[], $3::int8[], $4::text[], $5::bytea[]) \
         ON CONFLICT (job_id) DO UPDATE SET encoding = excluded.encoding, size = excluded.size, \
             sha256 = excluded.sha256, data = excluded.data",
    )
    .bind(&ids)
    .bind(&encodings)
    .bind(&sizes)
    .bind(&hashes)
    .bind(&blobs)
    .execute(&mut *tx)
    .await?;
    Ok(())
}

/// Marks a completed attempt's task done, if the attempt still holds it,
/// bound as [`Queries::finish_task`] binds it: the task's stage, and the
/// units this completion adds to the job's progress (read under the task's
/// row lock).
const FINISH_TASK: &str = "WITH old AS ( \
         SELECT units_done FROM tasks \
         WHERE job_id = $6 AND task = $7 AND attempts = $8 AND status = 'running' \
             AND lease_expires_at >= $1 FOR UPDATE \
     ) \
     UPDATE tasks SET status = 'done', finished_at = $1, lease_expires_at = NULL, \
         units_done = unit_count, units_restored = $2, units_computed = $3, \
         wall_time_us = $4, worker = $5 \
     FROM old \
     WHERE job_id = $6 AND task = $7 AND attempts = $8 AND status = 'running' \
         AND lease_expires_at >= $1 \
     RETURNING stage, unit_count - old.units_done";

/// A completed shard as its job's row counted it.
#[derive(Debug)]
struct CountedShard {
    /// The state the job's stage started from.
    state: Option<String>,
    created_at: i64,
    shards_total: i64,
    /// Steps the job's completed tasks took, this one's included.
    steps_used: i64,
    /// Shards of the stage still to complete.
    left: i64,
}

/// Counts a completed shard on its job's row, `moved` the units it adds to
/// the job's progress.
async fn count_shard(
    tx: &mut PgConnection,
    job_id: &str,
    done: &TaskDone<'_>,
    moved: i64,
) -> Result<CountedShard, StoreError> {
    // The job's row lock makes the completions of one job take turns:
    // the last of a stage, whichever it is, sees every other one done.
    // NO KEY UPDATE, not UPDATE: the units just written hold a key-share
    // lock on the row (their foreign key), as do the other completions',
    // and two of those upgrading to FOR UPDATE would deadlock.
    // The job's row: its shard count, workers and steps, in one
    // statement that also takes the row's lock (the shard workers'
    // counts as `count_worker` keeps them, in jsonb, so that no read
    // comes first). `shards_total` counts every task inserted (the
    // first stage's with the job, each next stage's as the last shard
    // of the one before completes) and `shards_done` every fenced
    // completion, once per task; so, read under the row's lock, their
    // difference is the shards of this stage still to complete, with
    // no scan of the job's tasks (a count of them here was quadratic
    // in a sweep's shards: 0.9 ms a completion at 2,000). Not the
    // stage's last and no result: the commit need not wait for the
    // disk, and the job's row lock (which the job's other completions
    // queue on) goes at once. A crash of the database may lose it (the
    // shard runs again: no result depends on it yet); the durable
    // commit of the stage's last completion, later in the WAL, makes
    // every earlier one durable with it.
    let (state, created_at, shards_total, steps_used, left, _commit): (
        Option<String>,
        i64,
        i64,
        i64,
        i64,
        String,
    ) = sqlx::query_as(
        "UPDATE jobs SET shards_done = shards_done + 1, steps_used = steps_used + $2, \
             shard_workers = (COALESCE(shard_workers, '{}')::jsonb || jsonb_build_object($3::text, \
                 COALESCE((shard_workers::jsonb ->> $3::text)::int8, 0) + 1))::text, \
             progress_done = progress_done + $4 \
         WHERE id = $1 \
         RETURNING stage_state, created_at, shards_total, steps_used, shards_total - shards_done, \
             set_config('synchronous_commit', CASE WHEN $5 AND shards_total > shards_done THEN 'off' \
                 ELSE current_setting('synchronous_commit') END, true)",
    )
    .bind(job_id)
    .bind(done.steps)
    .bind(done.worker)
    .bind(moved)
    .bind(done.result.is_none())
    .fetch_one(&mut *tx)
    .await?;
    Ok(CountedShard {
        state,
        created_at,
        shards_total,
        steps_used,
        left,
    })
}

/// Writes what a gathered stage (or a task's own result) came to: the
/// job's success, its next stage, or its failure.
async fn end_stage(
    tx: &mut PgConnection,
    job_id: &str,
    shard: &CountedShard,
    stage: i64,
    outcome: StageOutcome,
    now: i64,
) -> Result<Completion, StoreError> {
    Ok(match outcome {
        StageOutcome::Succeeded(result) => {
            sqlx::query(
                    "UPDATE jobs SET status = 'succeeded', finished_at = $1, \
                         progress_done = progress_total, lease_expires_at = NULL, error = NULL, \
                         wall_time_us = s.wall, points_restored = s.restored, points_computed = s.computed \
                     FROM (SELECT SUM(wall_time_us)::int8 AS wall, SUM(units_restored)::int8 AS restored, \
                               SUM(units_computed)::int8 AS computed FROM tasks WHERE job_id = $2) AS s \
                     WHERE id = $2",
                )
                .bind(now)
                .bind(job_id)
                .execute(&mut *tx)
                .await?;
            Q::keep_result(tx, job_id, &result).await?;
            Completion::Succeeded
        }
        StageOutcome::Next { state, tasks } => {
            let next = TaskInsertParams {
                job_id,
                job_created_at: shard.created_at,
                stage: stage + 1,
                first_task: shard.shards_total,
                tasks: &tasks,
            };
            insert_tasks(tx, &next).await?;
            Q::advance_stage(tx, job_id, &state, tasks.len()).await?;
            Completion::NextStage { tasks: tasks.len() }
        }
        StageOutcome::Failed(problem) => {
            // The other tasks of the stage are all done: none to lock.
            Q::fail_job(tx, job_id, &problem, now).await?;
            Completion::Failed(problem)
        }
    })
}

/// A row of the one-statement claim: a task with its job's fields.
#[derive(Debug)]
struct ClaimedRow {
    job_id: String,
    task: i64,
    stage: i64,
    task_kind: String,
    first_unit: i64,
    unit_count: i64,
    attempts: i64,
    kind: JobKind,
    spec: Option<String>,
    limits: Option<String>,
    job_attempts: i64,
    job_started: bool,
    progress_total: i64,
    stage_state: Option<String>,
    steps_used: i64,
}

impl FromRow<'_, PgRow> for ClaimedRow {
    fn from_row(row: &PgRow) -> Result<Self, sqlx::Error> {
        Ok(ClaimedRow {
            job_id: row.try_get("job_id")?,
            task: row.try_get("task")?,
            stage: row.try_get("stage")?,
            task_kind: row.try_get("task_kind")?,
            first_unit: row.try_get("first_unit")?,
            unit_count: row.try_get("unit_count")?,
            attempts: row.try_get("attempts")?,
            kind: job_kind(row, "kind")?,
            spec: row.try_get("spec")?,
            limits: row.try_get("limits")?,
            job_attempts: row.try_get("job_attempts")?,
            job_started: row.try_get("job_started")?,
            progress_total: row.try_get("progress_total")?,
            stage_state: row.try_get("stage_state")?,
            steps_used: row.try_get("steps_used")?,
        })
    }
}

/// The claim's rows as claimed tasks (ordered by job): one shared spec per
/// job, one `started` event per job (on its first task).
fn claimed_rows(rows: Vec<ClaimedRow>) -> Vec<Claimed> {
    let mut claimed: Vec<Claimed> = Vec::with_capacity(rows.len());
    for row in rows {
        let same_job = claimed.last().filter(|c| c.job_id == row.job_id);
        let (spec, job_started) = match same_job {
            Some(previous) => (previous.spec.clone(), false),
            None => (row.spec.map(Arc::new), row.job_started),
        };
        claimed.push(Claimed {
            job_id: row.job_id,
            kind: row.kind,
            spec,
            limits: row.limits,
            task: row.task,
            stage: row.stage,
            task_kind: row.task_kind,
            first: row.first_unit,
            count: row.unit_count,
            attempt: row.attempts,
            progress_total: row.progress_total,
            state: row.stage_state,
            job_attempts: row.job_attempts,
            job_started,
            steps_used: row.steps_used,
        });
    }
    claimed
}

/// The jobs that carry these Idempotency-Keys, by key.
async fn jobs_by_key(
    tx: &mut PgConnection,
    keys: &[&str],
) -> Result<HashMap<String, JobRow>, StoreError> {
    if keys.is_empty() {
        return Ok(HashMap::new());
    }
    let rows = sqlx::query(concat!(
        "SELECT idempotency_key, ",
        job_columns!(),
        " FROM jobs WHERE idempotency_key = ANY($1)"
    ))
    .bind(keys)
    .fetch_all(&mut *tx)
    .await?;
    keyed_jobs(rows)
}

async fn insert_batch(
    pool: &PgPool,
    batch: &[InsertRequest],
) -> Result<Vec<Insertion>, StoreError> {
    let mut tx = pool.begin().await?;
    let keys = batch::keys(batch);
    let known = jobs_by_key(&mut tx, &keys).await?;
    let plans = batch::plan(batch, &known);
    let rows: Vec<&InsertRequest> = batch::to_insert(batch, &plans).collect();
    let mut inserted: HashMap<String, JobRow> = HashMap::new();
    let mut raced = HashMap::new();
    if !rows.is_empty() {
        let ids: Vec<&str> = rows.iter().map(|r| r.job.id.as_str()).collect();
        let kinds: Vec<&str> = rows.iter().map(|r| r.job.kind.name()).collect();
        let specs: Vec<&str> = rows.iter().map(|r| r.job.spec.as_str()).collect();
        let hashes: Vec<&str> = rows.iter().map(|r| r.job.spec_hash.as_str()).collect();
        let keys: Vec<Option<&str>> = rows
            .iter()
            .map(|r| r.job.idempotency_key.as_deref())
            .collect();
        let totals: Vec<i64> = rows.iter().map(|r| r.job.progress_total).collect();
        let created: Vec<i64> = rows.iter().map(|r| r.now).collect();
        let shards: Vec<i64> = rows.iter().map(|r| r.job.tasks.len() as i64).collect();
        let limits: Vec<Option<&str>> = rows.iter().map(|r| r.job.limits.as_deref()).collect();
        // Another server may have committed one of the keys since the
        // look-up: that row wins, and its request replays it below.
        let returned: Vec<JobRow> = sqlx::query_as(concat!(
            "INSERT INTO jobs (id, kind, status, spec, spec_hash, idempotency_key, progress_total, created_at, shards_total, limits) \
             SELECT id, kind, 'queued', spec, spec_hash, key, total, created, shards, limits \
             FROM UNNEST($1::text[], $2::text[], $3::text[], $4::text[], $5::text[], $6::int8[], $7::int8[], $8::int8[], $9::text[]) \
                 AS v(id, kind, spec, spec_hash, key, total, created, shards, limits) \
             ON CONFLICT (idempotency_key) WHERE idempotency_key IS NOT NULL DO NOTHING \
             RETURNING ",
            job_columns!()
        ))
        .bind(&ids)
        .bind(&kinds)
        .bind(&specs)
        .bind(&hashes)
        .bind(&keys)
        .bind(&totals)
        .bind(&created)
        .bind(&shards)
        .bind(&limits)
        .fetch_all(&mut *tx)
        .await?;
        for row in returned {
            inserted.insert(row.id.clone(), row);
        }
        // All of a batch's tasks in one statement: most jobs have one.
        let mut t_jobs: Vec<&str> = Vec::new();
        let mut t_created: Vec<i64> = Vec::new();
        let mut t_numbers: Vec<i64> = Vec::new();
        let mut t_kinds: Vec<&str> = Vec::new();
        let mut t_firsts: Vec<i64> = Vec::new();
        let mut t_counts: Vec<i64> = Vec::new();
        for r in rows.iter().filter(|r| inserted.contains_key(&r.job.id)) {
            for (i, t) in r.job.tasks.iter().enumerate() {
                t_jobs.push(&r.job.id);
                t_created.push(r.now);
                t_numbers.push(i as i64);
                t_kinds.push(t.kind);
                t_firsts.push(t.first);
                t_counts.push(t.count);
            }
        }
        if !t_jobs.is_empty() {
            sqlx::query(
                "INSERT INTO tasks (job_id, task, stage, rank, kind, first_unit, unit_count, status, job_created_at) \
                 SELECT job, n, 0, n, kind, first, count, 'queued', created \
                 FROM UNNEST($1::text[], $2::int8[], $3::int8[], $4::text[], $5::int8[], $6::int8[]) \
                     AS v(job, created, n, kind, first, count)",
            )
            .bind(&t_jobs)
            .bind(&t_created)
            .bind(&t_numbers)
            .bind(&t_kinds)
            .bind(&t_firsts)
            .bind(&t_counts)
            .execute(&mut *tx)
            .await?;
        }
        let lost: Vec<&str> = rows
            .iter()
            .filter(|r| !inserted.contains_key(&r.job.id))
            .filter_map(|r| r.job.idempotency_key.as_deref())
            .collect();
        raced = jobs_by_key(&mut tx, &lost).await?;
    }
    tx.commit().await?;
    batch::outcomes(batch, &plans, &inserted, &raced)
}

impl PgStore {
    #[cfg(test)]
    pub(crate) fn pool(&self) -> &PgPool {
        &self.pool
    }

    /// Connects and migrates the database.
    pub async fn open(options: PgConnectOptions, open: OpenOptions) -> Result<PgStore, StoreError> {
        // A session left inside a transaction by a process that was cut
        // off or stopped between two statements keeps its row locks until
        // the database ends it: without this limit that is when TCP
        // notices (hours), and the reaper that requeues the process's
        // shards waits behind those locks all that time.
        let idle = open.idle_transaction.as_millis().max(1);
        let options = options
            .application_name("chaoslab")
            .options([("idle_in_transaction_session_timeout", format!("{idle}ms"))]);
        let pool = PgPoolOptions::new()
            .max_connections(open.connections.max(2))
            .min_connections(1)
            .acquire_timeout(open.acquire_timeout)
            // A connection broken by a restart of the database fails one
            // statement (a 503) and is dropped when it goes back; a ping
            // before every use would cost a round trip on every request.
            .test_before_acquire(false)
            .idle_timeout(Some(Duration::from_secs(300)))
            .connect_with(options.clone())
            .await?;
        super::migrations::postgres().run(&pool).await?;
        let (inserts, rx) = mpsc::channel(4 * batch::INSERT_BATCH);
        let batch_pool = pool.clone();
        // The lanes take connections of the pool: leave most to requests.
        let lanes = open
            .insert_transactions
            .clamp(1, usize::try_from(open.connections / 2).unwrap_or(1).max(1));
        tokio::spawn(batch::run_inserts(rx, lanes, move |requests| {
            let pool = batch_pool.clone();
            async move {
                let outcome = insert_batch(&pool, &requests).await;
                (requests, outcome)
            }
        }));
        Ok(PgStore {
            pool,
            options: Arc::new(options),
            inserts,
            server_id: Arc::from(uuid::Uuid::now_v7().hyphenated().to_string()),
            registered: Arc::new(AtomicBool::new(false)),
            registration: Arc::new(Mutex::new(None)),
            unanswered_claims: Arc::new(Mutex::new(Vec::new())),
            info: Arc::new(Mutex::new(None)),
        })
    }

    pub async fn close(&self) {
        if let Some(mut registration) = self.registration.lock().await.take()
            && let Some(connection) = registration.connection.take()
        {
            let _ = connection.close().await;
        }
        self.pool.close().await;
    }

    /// A write transaction.
    pub(crate) async fn begin_write(&self) -> Result<Transaction<'static, Postgres>, StoreError> {
        Ok(self.pool.begin().await?)
    }

    /// A write transaction for a fenced write to one job's tasks, with
    /// every task of the job locked first ([`lock_tasks`]).
    pub(crate) async fn begin_job_write(
        &self,
        job_id: &str,
    ) -> Result<Transaction<'static, Postgres>, StoreError> {
        let mut tx = self.pool.begin().await?;
        lock_tasks(&mut tx, job_id).await?;
        Ok(tx)
    }

    /// The pool that reads go through.
    pub(crate) fn reads(&self) -> &PgPool {
        &self.pool
    }

    pub async fn insert_job(&self, job: NewJob, now: i64) -> Result<Insertion, StoreError> {
        batch::submit(&self.inserts, job, now).await
    }

    pub async fn cancel_job(&self, id: &str, now: i64) -> Result<Cancellation, StoreError> {
        // Its tasks first, then the job (the order every writer keeps); a
        // finished job has none left to stop.
        let mut tx = self.pool.begin().await?;
        lock_tasks(&mut tx, id).await?;
        cancel_tasks(&mut tx, &[id]).await?;
        let cancelled = Q::cancel_job_row(&mut tx, id, now).await?;
        tx.commit().await?;
        if let Some(row) = cancelled {
            return Ok(Cancellation::Cancelled(row));
        }
        // Not queued or running when the update looked: whatever it is now
        // is final (a finished job never goes back).
        Ok(settled(Q::get_job(&self.pool, id).await?))
    }

    pub async fn delete_job(&self, id: &str) -> Result<Deletion, StoreError> {
        let deleted: i64 = sqlx::query_scalar(
            "WITH gone AS ( \
                 DELETE FROM jobs WHERE id = $1 AND status IN ('succeeded', 'failed', 'cancelled') RETURNING id \
             ), counted AS ( \
                 UPDATE counters SET value = value + (SELECT count(*) FROM gone) \
                 WHERE name = 'deletions' AND EXISTS (SELECT 1 FROM gone) RETURNING value \
             ) SELECT count(*) FROM gone",
        )
        .bind(id)
        .fetch_one(&self.pool)
        .await?;
        if deleted == 1 {
            return Ok(Deletion::Deleted);
        }
        Ok(if Q::job_exists(&self.pool, id).await? {
            Deletion::NotFinished
        } else {
            Deletion::NotFound
        })
    }

    /// `octet_length` of a bytea reads the TOAST header, not the value.
    pub async fn result_stored_bytes(&self, id: &str) -> Result<Option<i64>, StoreError> {
        let bytes: Option<i32> =
            sqlx::query_scalar("SELECT octet_length(data) FROM results WHERE job_id = $1")
                .bind(id)
                .fetch_optional(&self.pool)
                .await?;
        Ok(bytes.map(i64::from))
    }

    pub fn server_id(&self) -> &str {
        &self.server_id
    }

    /// Claims queued tasks. A claim whose outcome is unknown (the
    /// connection failed, so the commit may or may not have happened) is
    /// remembered by its token, and the next call first looks for it: a
    /// claim that did commit is handed out then, with its lease still
    /// running, rather than left to expire.
    pub async fn claim(&self, request: &TaskClaimParams<'_>) -> Result<Vec<Claimed>, StoreError> {
        let pending: Vec<String> = self.unanswered_claims.lock().await.clone();
        if !pending.is_empty() {
            let found: Vec<ClaimedTask> = sqlx::query_as(
                "SELECT job_id, task, stage, kind, first_unit, unit_count, attempts FROM tasks \
                 WHERE claim_token = ANY($1) AND status = 'running' AND lease_expires_at >= $2",
            )
            .bind(&pending)
            .bind(request.now)
            .fetch_all(&self.pool)
            .await?;
            self.unanswered_claims.lock().await.clear();
            if !found.is_empty() {
                tracing::info!(
                    tasks = found.len(),
                    "found claims whose answer was lost; running them"
                );
                let mut tx = self.pool.begin().await?;
                let claimed = self
                    .claimed_with_jobs(&mut tx, found, request.known_jobs)
                    .await?;
                tx.commit().await?;
                return Ok(claimed);
            }
        }
        let token = uuid::Uuid::now_v7().simple().to_string();
        // One statement, so one round trip and one commit: pick the tasks
        // (the partial index of queued tasks, in claim order, skipping
        // those another claimer holds), start their attempts, start their
        // jobs, and read what the attempts need of the jobs. The CTEs see
        // one snapshot: the outer read of `jobs` gets the rows as before
        // `started` changed them, hence the COALESCE.
        //
        // Its plan must not depend on the statistics: every good plan
        // walks `tasks_queue` in order and stops at the limit, nested
        // loops by primary key. A generic plan (prepared statement) cannot
        // see the LIMIT, guesses a tenth of the queue and hash-joins the
        // picked tasks with a sequential scan of every task ever queued
        // (40 ms a claim at 10,000 tasks, growing with the table); a
        // custom plan on a table not analysed since a burst of submissions
        // (autovacuum's analyze comes a minute later) guesses 23 queued
        // rows, bitmap-scans all 10,000 and sorts them (120 ms). So it is
        // planned for each claim (under a millisecond) with the paths
        // that read the whole queue switched off, in its own transaction.
        let mut tx = match self.pool.begin().await {
            Ok(tx) => tx,
            Err(e) => return Err(e.into()),
        };
        let claim = async {
            sqlx::raw_sql(
                "SET LOCAL enable_seqscan = off; SET LOCAL enable_bitmapscan = off; \
                 SET LOCAL enable_hashjoin = off; SET LOCAL enable_mergejoin = off",
            )
            .execute(&mut *tx)
            .await?;
            let rows = sqlx::query_as::<_, ClaimedRow>(
            "WITH next AS ( \
                 SELECT t.job_id, t.task FROM tasks t JOIN jobs j ON j.id = t.job_id \
                 WHERE t.status = 'queued' AND j.status IN ('queued', 'running') \
                     AND NOT (t.job_id = ANY($6)) \
                 ORDER BY t.rank, t.job_created_at, t.job_id, t.task \
                 LIMIT $5 FOR UPDATE OF t SKIP LOCKED \
             ), claimed AS ( \
                 UPDATE tasks SET status = 'running', attempts = attempts + 1, started_at = $1, \
                     heartbeat_at = $1, lease_expires_at = $2, server_id = $3, worker = $4, \
                     claim_token = $7 \
                 FROM next WHERE tasks.job_id = next.job_id AND tasks.task = next.task \
                 RETURNING tasks.job_id, tasks.task, tasks.stage, tasks.kind, tasks.first_unit, \
                     tasks.unit_count, tasks.attempts \
             ), per_job AS ( \
                 SELECT job_id, MAX(attempts) AS attempt FROM claimed GROUP BY job_id \
             ), started AS ( \
                 UPDATE jobs SET status = 'running', started_at = COALESCE(started_at, $1), \
                     attempts = GREATEST(jobs.attempts, p.attempt) \
                 FROM per_job p \
                 WHERE jobs.id = p.job_id AND jobs.status IN ('queued', 'running') \
                     AND (jobs.status = 'queued' OR jobs.attempts < p.attempt) \
                 RETURNING jobs.id, jobs.attempts \
             ) \
             SELECT c.job_id, c.task, c.stage, c.kind AS task_kind, c.first_unit, c.unit_count, \
                 c.attempts, j.kind, CASE WHEN c.job_id = ANY($8) THEN NULL ELSE j.spec END AS spec, j.limits, \
                 COALESCE(s.attempts, j.attempts) AS job_attempts, s.id IS NOT NULL AS job_started, \
                 j.progress_total, j.stage_state, j.steps_used \
             FROM claimed c JOIN jobs j ON j.id = c.job_id LEFT JOIN started s ON s.id = c.job_id \
             ORDER BY c.job_id, c.task",
        )
        .bind(request.now)
        .bind(request.lease_until)
        .bind(
            self.registered
                .load(Ordering::SeqCst)
                .then_some(&*self.server_id),
        )
        .bind(request.worker)
        .bind(request.limit.max(1) as i64)
        .bind(request.exclude_jobs)
        .bind(&token)
        .bind(request.known_jobs)
        .persistent(false)
        .fetch_all(&mut *tx)
        .await?;
            tx.commit().await?;
            Ok::<_, sqlx::Error>(rows)
        };
        let outcome = claim.await.map_err(StoreError::from).map(claimed_rows);
        match outcome {
            Ok(claimed) => Ok(claimed),
            Err(e) => {
                if e.is_unavailable() {
                    self.unanswered_claims.lock().await.push(token);
                }
                Err(e)
            }
        }
    }

    /// Claimed tasks found again after their answer was lost, with their
    /// jobs' fields (the claim had started the jobs); a task whose job
    /// finished meanwhile (cancelled) is stopped instead of handed out.
    async fn claimed_with_jobs(
        &self,
        tx: &mut PgConnection,
        found: Vec<ClaimedTask>,
        known_jobs: &[&str],
    ) -> Result<Vec<Claimed>, StoreError> {
        let mut ids: Vec<&str> = found.iter().map(|t| t.job_id.as_str()).collect();
        ids.sort_unstable();
        ids.dedup();
        let jobs: Vec<ClaimedJob> = sqlx::query_as(
            "SELECT id, kind, CASE WHEN id = ANY($2) THEN NULL ELSE spec END AS spec, limits, status, \
                 attempts, progress_total, stage_state, steps_used FROM jobs WHERE id = ANY($1)",
        )
        .bind(&ids)
        .bind(known_jobs)
        .fetch_all(&mut *tx)
        .await?;
        let mut claimed = Vec::with_capacity(found.len());
        let mut stale: Vec<&str> = Vec::new();
        let mut specs: HashMap<&str, Option<Arc<String>>> = HashMap::new();
        for t in &found {
            let Some(job) = jobs
                .iter()
                .find(|j| j.id == t.job_id)
                .filter(|j| matches!(j.status, JobStatus::Queued | JobStatus::Running))
            else {
                stale.push(&t.job_id);
                continue;
            };
            let spec = specs
                .entry(&job.id)
                .or_insert_with(|| job.spec.clone().map(Arc::new))
                .clone();
            claimed.push(t.with_job(job, spec, false));
        }
        if !stale.is_empty() {
            cancel_tasks(&mut *tx, &stale).await?;
        }
        Ok(claimed)
    }

    pub async fn heartbeat(
        &self,
        params: &TaskHeartbeatParams<'_>,
    ) -> Result<Vec<bool>, StoreError> {
        self.beat_server(params.now, params.lease_until, params.units_done)
            .await?;
        if params.tasks.is_empty() {
            return Ok(Vec::new());
        }
        let ids: Vec<&str> = params.tasks.iter().map(|t| t.job_id).collect();
        let numbers: Vec<i64> = params.tasks.iter().map(|t| t.task).collect();
        let attempts: Vec<i64> = params.tasks.iter().map(|t| t.attempt).collect();
        let renewed: Vec<(String, i64, i64)> = sqlx::query_as(
            "WITH held AS ( \
                 SELECT t.job_id, t.task FROM tasks t \
                 JOIN UNNEST($1::text[], $2::int8[], $3::int8[]) AS v(id, task, attempt) \
                     ON t.job_id = v.id AND t.task = v.task AND t.attempts = v.attempt \
                 WHERE t.status = 'running' AND t.lease_expires_at >= $4 \
                 ORDER BY t.job_id, t.task FOR UPDATE OF t \
             ) \
             UPDATE tasks SET heartbeat_at = $4, lease_expires_at = $5 FROM held \
             WHERE tasks.job_id = held.job_id AND tasks.task = held.task \
             RETURNING tasks.job_id, tasks.task, tasks.attempts",
        )
        .bind(&ids)
        .bind(&numbers)
        .bind(&attempts)
        .bind(params.now)
        .bind(params.lease_until)
        .fetch_all(&self.pool)
        .await?;
        Ok(params
            .tasks
            .iter()
            .map(|t| {
                renewed
                    .iter()
                    .any(|(j, n, a)| j == t.job_id && *n == t.task && *a == t.attempt)
            })
            .collect())
    }

    pub async fn requeue_expired(
        &self,
        now: i64,
        max_attempts: u32,
        exhausted_problem: &str,
    ) -> Result<Expired, StoreError> {
        let mut tx = self.pool.begin().await?;
        let reaper: bool = sqlx::query_scalar("SELECT pg_try_advisory_xact_lock($1, $2)")
            .bind(LOCK_NAMESPACE)
            .bind(REAPER_LOCK)
            .fetch_one(&mut *tx)
            .await?;
        if !reaper {
            // Another server is reaping right now.
            return Ok(Expired::default());
        }
        let orphaned = format!(
            "status = 'running' AND (lease_expires_at < $1 OR (server_id IS NOT NULL AND ( \
                 server_id IN ({DEAD_SERVERS}) OR server_id NOT IN (SELECT id FROM servers))))"
        );
        let exhausted: Vec<String> = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
            "SELECT DISTINCT job_id FROM tasks WHERE {orphaned} AND attempts >= $2"
        )))
        .bind(now)
        .bind(i64::from(max_attempts))
        .fetch_all(&mut *tx)
        .await?;
        let mut failed = Vec::new();
        for job in &exhausted {
            lock_tasks(&mut tx, job).await?;
            let n = sqlx::query(
                "UPDATE jobs SET status = 'failed', finished_at = $1, lease_expires_at = NULL, error = $2 \
                 WHERE id = $3 AND status = 'running'",
            )
            .bind(now)
            .bind(exhausted_problem)
            .bind(job)
            .execute(&mut *tx)
            .await?
            .rows_affected();
            if n == 1 {
                cancel_tasks(&mut tx, &[job]).await?;
                failed.push(job.clone());
            }
        }
        let requeued_tasks: Vec<(String, i64)> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "UPDATE tasks SET status = 'queued', started_at = NULL, lease_expires_at = NULL, \
                 server_id = NULL \
             WHERE {orphaned} RETURNING job_id, task"
        )))
        .bind(now)
        .fetch_all(&mut *tx)
        .await?;
        let mut jobs: Vec<&str> = requeued_tasks.iter().map(|(j, _)| j.as_str()).collect();
        jobs.sort_unstable();
        jobs.dedup();
        let requeued = requeue_idle_jobs(&mut tx, &jobs).await?;
        sqlx::query(sqlx::AssertSqlSafe(format!(
            "DELETE FROM servers WHERE id IN ({DEAD_SERVERS})"
        )))
        .bind(now)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(Expired {
            requeued_tasks,
            requeued,
            failed,
        })
    }

    pub async fn record_progress(
        &self,
        units: &[PointRecord<'_>],
        progress: &[ProgressUpdate<'_>],
        now: i64,
    ) -> Result<Vec<JobProgress>, StoreError> {
        let params = BatchRecordParams {
            units,
            progress,
            results: &[],
            now,
        };
        Ok(self.record_batch(&params).await?.0)
    }

    pub async fn record_batch(
        &self,
        params: &BatchRecordParams<'_>,
    ) -> Result<(Vec<JobProgress>, Vec<bool>), StoreError> {
        let mut tx = self.pool.begin().await?;
        if params.results.is_empty() {
            // A commit lost with a crash of the database costs recomputed
            // units at most (the fence holds either way): no need to wait
            // for the WAL to reach the disk. A completion does wait.
            sqlx::query("SET LOCAL synchronous_commit = off")
                .execute(&mut *tx)
                .await?;
        }
        insert_units(&mut tx, params.units, Some(params.now)).await?;
        let touched = record_progress(&mut tx, params.progress, params.now).await?;
        let held = complete_results(&mut tx, params.results, params.now).await?;
        tx.commit().await?;
        Ok((touched, held))
    }

    pub async fn complete_task(
        &self,
        params: &TaskCompleteParams<'_>,
        gather: &impl Gather,
    ) -> Result<Completion, StoreError> {
        let mut tx = self.pool.begin().await?;
        // The units first, then the task's row: the progress writer may be
        // inserting some of the same units (a shard's last point, say) and
        // then updating this task's row, so the other order deadlocks
        // (each waits for the other's transaction, until PostgreSQL's
        // deadlock_timeout breaks it a second later). A fenced attempt's
        // units go with the rollback below.
        insert_units(&mut tx, &params.done.units, None).await?;
        let finished = Q::finish_task(&mut tx, FINISH_TASK, params.task, params.done, params.now);
        let Some((stage, moved)) = finished.await? else {
            tx.rollback().await?;
            return Ok(Completion::Fenced);
        };
        let shard = count_shard(&mut tx, params.task.job_id, params.done, moved).await?;
        if params.done.result.is_none() && shard.left > 0 {
            tx.commit().await?;
            return Ok(Completion::Recorded);
        }
        let input = StageInput::of(stage, shard.steps_used, shard.state.clone());
        let outcome = Q::stage_outcome(&mut tx, params, input, gather).await?;
        let completion = end_stage(
            &mut tx,
            params.task.job_id,
            &shard,
            stage,
            outcome,
            params.now,
        )
        .await?;
        tx.commit().await?;
        Ok(completion)
    }

    pub async fn workers(&self, now: i64) -> Result<Vec<WorkerRow>, StoreError> {
        let servers: Vec<ServerRow> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT id, role, name, host, pid, threads, started_at, heartbeat_at, units_done \
             FROM servers WHERE threads > 0 AND id NOT IN ({DEAD_SERVERS}) ORDER BY name, id"
        )))
        .bind(now)
        .fetch_all(&self.pool)
        .await?;
        Q::fleet(&self.pool, servers).await
    }

    /// Enters this server in `servers` and takes its session lock on a
    /// connection of its own (kept outside the pool, so it lives exactly as
    /// long as this process or the connection does).
    pub async fn register_server(
        &self,
        info: &ServerInfo,
        now: i64,
        until: i64,
    ) -> Result<(), StoreError> {
        *self.info.lock().await = Some(info.clone());
        let lock_key = self.upsert_server(info, now, until, 0).await?;
        let mut registration = self.registration.lock().await;
        let connection = self.take_lock(lock_key).await?;
        *registration = Some(Registration {
            lock_key,
            connection: Some(connection),
        });
        self.registered.store(true, Ordering::SeqCst);
        Ok(())
    }

    async fn take_lock(&self, lock_key: i32) -> Result<PgConnection, StoreError> {
        let mut connection = PgConnection::connect_with(&self.options).await?;
        sqlx::query("SELECT pg_advisory_lock($1, $2)")
            .bind(LOCK_NAMESPACE)
            .bind(lock_key)
            .execute(&mut connection)
            .await?;
        sqlx::query("UPDATE servers SET locked_at = now() WHERE id = $1")
            .bind(&*self.server_id)
            .execute(&mut connection)
            .await?;
        Ok(connection)
    }

    /// Renews this server's row, and takes its lock again if the lock's
    /// connection died (PostgreSQL restarted, say). A server some reaper
    /// found dead meanwhile comes back as a new entry: the jobs it had
    /// were requeued, and their attempts here are fenced out.
    /// Inserts or renews this server's row; its lock key.
    async fn upsert_server(
        &self,
        info: &ServerInfo,
        now: i64,
        until: i64,
        units_done: i64,
    ) -> Result<i32, StoreError> {
        Ok(sqlx::query_scalar(
            "INSERT INTO servers (id, started_at, heartbeat_at, expires_at, role, name, host, pid, threads, units_done) \
             VALUES ($1, $2, $2, $3, $4, $5, $6, $7, $8, $9) \
             ON CONFLICT (id) DO UPDATE SET heartbeat_at = $2, expires_at = $3, units_done = $9 \
             RETURNING lock_key",
        )
        .bind(&*self.server_id)
        .bind(now)
        .bind(until)
        .bind(info.role)
        .bind(&info.name)
        .bind(&info.host)
        .bind(info.pid)
        .bind(info.threads)
        .bind(units_done)
        .fetch_one(&self.pool)
        .await?)
    }

    async fn beat_server(&self, now: i64, until: i64, units_done: i64) -> Result<(), StoreError> {
        let mut guard = self.registration.lock().await;
        let Some(registration) = guard.as_mut() else {
            return Ok(());
        };
        let Some(info) = self.info.lock().await.clone() else {
            return Ok(());
        };
        let lock_key = self.upsert_server(&info, now, until, units_done).await?;
        let alive = match registration.connection.as_mut() {
            Some(connection) if registration.lock_key == lock_key => {
                connection.ping().await.is_ok()
            }
            _ => false,
        };
        if !alive {
            registration.connection = None;
            registration.lock_key = lock_key;
            registration.connection = Some(self.take_lock(lock_key).await?);
            tracing::info!("took this server's lock on the database again");
        }
        Ok(())
    }

    pub async fn deregister_server(&self) -> Result<(), StoreError> {
        let registration = self.registration.lock().await.take();
        self.registered.store(false, Ordering::SeqCst);
        Q::delete_server(&self.pool, &self.server_id).await?;
        if let Some(connection) = registration.and_then(|r| r.connection) {
            let _ = connection.close().await;
        }
        Ok(())
    }

    pub async fn live_servers(&self, now: i64) -> Result<Vec<String>, StoreError> {
        Ok(sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
            "SELECT id FROM servers WHERE id NOT IN ({DEAD_SERVERS}) ORDER BY id"
        )))
        .bind(now)
        .fetch_all(&self.pool)
        .await?)
    }

    pub async fn publish(&self, payloads: &[(NoticeChannel, String)]) -> Result<(), StoreError> {
        notify::publish(&self.pool, payloads).await
    }

    pub async fn listen(
        &self,
        channels: &[NoticeChannel],
    ) -> Result<mpsc::Receiver<Notice>, StoreError> {
        notify::listen((*self.options).clone(), channels).await
    }
}
