//! The statements the two backends run alike, written once (the rows they
//! return are decoded in `rows`, once for both too).
//!
//! Most of the store's SQL reads the same on SQLite and PostgreSQL: a job by
//! id, a listing, a result, the fenced update of one task. Both take
//! numbered parameters (`$1`: sqlx binds SQLite's `$NNN` by its number, as
//! PostgreSQL does), so such a statement is one string here, and the code
//! that binds its values and fetches its rows is one function, generic over
//! `sqlx::Database`. The functions hang off [`Queries`], whose one impl
//! block states what both backends give (executors for pools and
//! connections, the encoding and decoding of the column types), so each
//! function needs no bounds of its own; one that needs more of a database
//! than these is backend SQL, and lives in `sqlite` or `postgres`. A listing
//! whose text depends on its filters goes through `sqlx::QueryBuilder`,
//! whose `push_bind` writes each backend's own placeholder. What stays per
//! backend is what really differs: claims (`FOR UPDATE SKIP LOCKED` against
//! a read and updates under SQLite's one writer), batches (`UNNEST` arrays
//! against multi-row `VALUES`), PostgreSQL's statements that do in one
//! round trip (CTEs and `RETURNING`) what SQLite does in several, its lock
//! order and its notifications, and how a write begins (`BEGIN IMMEDIATE`
//! on SQLite).

use super::rows::{job_columns, task_columns};
use super::{
    AttemptReleaseParams, Cancellation, Completion, Encoding, Gather, JobListParams, JobRow,
    JobStatus, Release, ServerRow, StageEndParams, StageInput, StageOutcome, StoreError,
    StoredResult, TaskCompleteParams, TaskDone, TaskInsertParams, TaskRef, TaskRow, WorkerRow,
};
use sqlx::{
    ColumnIndex, Database, Decode, Encode, Executor, FromRow, IntoArguments, QueryBuilder,
    Transaction, Type,
};
use std::marker::PhantomData;

/// How many rows a statement changed, which sqlx gives per backend only.
pub(crate) trait RowsAffected {
    fn rows_affected(&self) -> u64;
}

impl RowsAffected for sqlx::sqlite::SqliteQueryResult {
    fn rows_affected(&self) -> u64 {
        sqlx::sqlite::SqliteQueryResult::rows_affected(self)
    }
}

impl RowsAffected for sqlx::postgres::PgQueryResult {
    fn rows_affected(&self) -> u64 {
        sqlx::postgres::PgQueryResult::rows_affected(self)
    }
}

/// The one statement of a stage's end that each backend words its own
/// way: the insert of the next stage's tasks (multi-row `VALUES` on
/// SQLite, `UNNEST` arrays on PostgreSQL).
pub(crate) trait InsertTasks: Database {
    fn insert_tasks<'a>(
        tx: &'a mut Self::Connection,
        params: &'a TaskInsertParams<'a>,
    ) -> impl Future<Output = Result<(), StoreError>> + Send + 'a;
}

/// The statements both backends run alike, on a pool or a connection of
/// `DB` (a transaction's, for the writes); never built, only named.
#[derive(Debug)]
pub(crate) struct Queries<DB>(PhantomData<DB>);

impl<DB> Queries<DB>
where
    DB: InsertTasks,
    DB::Arguments: IntoArguments<DB>,
    DB::QueryResult: RowsAffected,
    for<'c> &'c mut DB::Connection: Executor<'c, Database = DB>,
    for<'r> &'r str: ColumnIndex<DB::Row> + Encode<'r, DB> + Decode<'r, DB> + Type<DB>,
    usize: ColumnIndex<DB::Row>,
    for<'q> &'q [u8]: Encode<'q, DB> + Type<DB>,
    for<'q> i64: Encode<'q, DB> + Decode<'q, DB> + Type<DB>,
    for<'q> Option<i64>: Encode<'q, DB>,
    for<'r> String: Decode<'r, DB> + Type<DB>,
    for<'r> Vec<u8>: Decode<'r, DB> + Type<DB>,
    JobStatus: Type<DB>,
    Encoding: Type<DB>,
{
    /// Checks that the database answers.
    pub(crate) async fn ping<'e>(db: impl Executor<'e, Database = DB>) -> Result<(), StoreError> {
        sqlx::query("SELECT 1").execute(db).await?;
        Ok(())
    }

    pub(crate) async fn get_job<'e>(
        db: impl Executor<'e, Database = DB>,
        id: &str,
    ) -> Result<Option<JobRow>, StoreError> {
        Ok(sqlx::query_as(concat!(
            "SELECT ",
            job_columns!(),
            " FROM jobs WHERE id = $1"
        ))
        .bind(id)
        .fetch_optional(db)
        .await?)
    }

    /// A job's spec, its parts (`spec_parts`) read one by one and joined;
    /// `None` when the job has none (it is gone).
    pub(crate) async fn get_spec<'e>(
        db: impl Executor<'e, Database = DB> + Copy,
        id: &str,
    ) -> Result<Option<String>, StoreError> {
        let mut spec: Option<String> = None;
        for part in 0_i64.. {
            let chunk: Option<String> = sqlx::query_scalar(
                "SELECT chunk FROM job_spec_parts WHERE job_id = $1 AND part = $2",
            )
            .bind(id)
            .bind(part)
            .fetch_optional(db)
            .await?;
            match (chunk, &mut spec) {
                (None, _) => break,
                (Some(chunk), None) => spec = Some(chunk),
                (Some(chunk), Some(text)) => text.push_str(&chunk),
            }
        }
        Ok(spec)
    }

    /// Deletes the tasks of up to `jobs` jobs finished before `before`
    /// (their job rows keep the shard counts); how many tasks went.
    pub(crate) async fn drop_finished_tasks<'e>(
        db: impl Executor<'e, Database = DB>,
        before: i64,
        jobs: i64,
    ) -> Result<u64, StoreError> {
        Ok(sqlx::query(
            "DELETE FROM tasks WHERE job_id IN ( \
                 SELECT DISTINCT t.job_id FROM tasks t JOIN jobs j ON j.id = t.job_id \
                 WHERE t.status IN ('done', 'cancelled') \
                     AND j.status IN ('succeeded', 'failed', 'cancelled') AND j.finished_at < $1 \
                 LIMIT $2)",
        )
        .bind(before)
        .bind(jobs)
        .execute(db)
        .await?
        .rows_affected())
    }

    /// Whether a job of this id is stored.
    pub(crate) async fn job_exists<'e>(
        db: impl Executor<'e, Database = DB>,
        id: &str,
    ) -> Result<bool, StoreError> {
        let found: i64 = sqlx::query_scalar("SELECT count(*) FROM jobs WHERE id = $1")
            .bind(id)
            .fetch_one(db)
            .await?;
        Ok(found > 0)
    }

    pub(crate) async fn find_succeeded<'e>(
        db: impl Executor<'e, Database = DB>,
        spec_hash: &str,
    ) -> Result<Option<JobRow>, StoreError> {
        Ok(sqlx::query_as(concat!(
            "SELECT ",
            job_columns!(),
            " FROM jobs WHERE spec_hash = $1 AND status = 'succeeded' \
             ORDER BY finished_at DESC, id DESC LIMIT 1"
        ))
        .bind(spec_hash)
        .fetch_optional(db)
        .await?)
    }

    pub(crate) async fn list_jobs<'e>(
        db: impl Executor<'e, Database = DB>,
        params: &JobListParams,
    ) -> Result<Vec<JobRow>, StoreError> {
        let (created_at, id) = params.before.clone().unwrap_or((i64::MAX, String::new()));
        let mut q = QueryBuilder::<DB>::new(concat!(
            "SELECT ",
            job_columns!(),
            " FROM jobs WHERE (created_at, id) < ("
        ));
        q.push_bind(created_at)
            .push(", ")
            .push_bind(id.as_str())
            .push(")");
        if let Some(status) = params.status {
            q.push(" AND status = ").push_bind(status);
        }
        if let Some(kind) = params.kind {
            q.push(" AND kind = ").push_bind(kind.name());
        }
        if let Some(hash) = &params.spec_hash {
            q.push(" AND spec_hash = ").push_bind(hash.as_str());
        }
        q.push(" ORDER BY created_at DESC, id DESC LIMIT ")
            .push_bind(i64::from(params.limit));
        Ok(q.build_query_as::<JobRow>().fetch_all(db).await?)
    }

    pub(crate) async fn deletions<'e>(
        db: impl Executor<'e, Database = DB>,
    ) -> Result<i64, StoreError> {
        Ok(
            sqlx::query_scalar("SELECT value FROM counters WHERE name = 'deletions'")
                .fetch_one(db)
                .await?,
        )
    }

    /// The result's encoding, size and hash, without the blob.
    pub(crate) async fn result_meta<'e>(
        db: impl Executor<'e, Database = DB>,
        id: &str,
    ) -> Result<Option<(Encoding, i64, String)>, StoreError> {
        Ok(
            sqlx::query_as("SELECT encoding, size, sha256 FROM results WHERE job_id = $1")
                .bind(id)
                .fetch_optional(db)
                .await?,
        )
    }

    pub(crate) async fn result<'e>(
        db: impl Executor<'e, Database = DB>,
        id: &str,
    ) -> Result<Option<StoredResult>, StoreError> {
        Ok(
            sqlx::query_as("SELECT encoding, size, sha256, data FROM results WHERE job_id = $1")
                .bind(id)
                .fetch_optional(db)
                .await?,
        )
    }

    /// The saved units of a job with an index in `range`, by index.
    pub(crate) async fn units<'e>(
        db: impl Executor<'e, Database = DB>,
        id: &str,
        range: std::ops::Range<i64>,
    ) -> Result<Vec<(i64, String)>, StoreError> {
        Ok(sqlx::query_as(
            "SELECT point_index, data FROM sweep_points \
             WHERE job_id = $1 AND point_index >= $2 AND point_index < $3 ORDER BY point_index",
        )
        .bind(id)
        .bind(range.start)
        .bind(range.end)
        .fetch_all(db)
        .await?)
    }

    /// The attempt that computed each saved unit of a job.
    pub(crate) async fn sweep_point_attempts<'e>(
        db: impl Executor<'e, Database = DB>,
        id: &str,
    ) -> Result<Vec<(i64, i64)>, StoreError> {
        Ok(sqlx::query_as(
            "SELECT point_index, attempt FROM sweep_points WHERE job_id = $1 ORDER BY point_index",
        )
        .bind(id)
        .fetch_all(db)
        .await?)
    }

    pub(crate) async fn tasks<'e>(
        db: impl Executor<'e, Database = DB>,
        id: &str,
    ) -> Result<Vec<TaskRow>, StoreError> {
        Ok(sqlx::query_as(concat!(
            "SELECT ",
            task_columns!(),
            " FROM tasks WHERE job_id = $1 ORDER BY task"
        ))
        .bind(id)
        .fetch_all(db)
        .await?)
    }

    /// The live servers that compute, as each backend found them, with the
    /// running tasks each holds.
    pub(crate) async fn fleet<'e>(
        db: impl Executor<'e, Database = DB>,
        servers: Vec<ServerRow>,
    ) -> Result<Vec<WorkerRow>, StoreError> {
        let tasks: Vec<TaskRow> = sqlx::query_as(concat!(
            "SELECT ",
            task_columns!(),
            " FROM tasks WHERE status = 'running' ORDER BY job_id, task"
        ))
        .fetch_all(db)
        .await?;
        Ok(super::rows::with_tasks(servers, tasks))
    }

    /// Leaves the live servers.
    pub(crate) async fn delete_server<'e>(
        db: impl Executor<'e, Database = DB>,
        id: &str,
    ) -> Result<(), StoreError> {
        sqlx::query("DELETE FROM servers WHERE id = $1")
            .bind(id)
            .execute(db)
            .await?;
        Ok(())
    }

    /// Cancels a queued or running job's row (not its tasks); the row if
    /// it did.
    pub(crate) async fn cancel_job_row(
        tx: &mut DB::Connection,
        id: &str,
        now: i64,
    ) -> Result<Option<JobRow>, StoreError> {
        Ok(sqlx::query_as(concat!(
            "UPDATE jobs SET status = 'cancelled', finished_at = $1, lease_expires_at = NULL \
             WHERE id = $2 AND status IN ('queued', 'running') RETURNING ",
            job_columns!()
        ))
        .bind(now)
        .bind(id)
        .fetch_optional(&mut *tx)
        .await?)
    }

    /// Stops every task of a job that has not finished.
    pub(crate) async fn cancel_tasks(
        tx: &mut DB::Connection,
        job_id: &str,
    ) -> Result<(), StoreError> {
        sqlx::query(
            "UPDATE tasks SET status = 'cancelled', lease_expires_at = NULL \
             WHERE job_id = $1 AND status IN ('queued', 'running')",
        )
        .bind(job_id)
        .execute(&mut *tx)
        .await?;
        Ok(())
    }

    /// Fails a queued or running job with `problem`, and stops its tasks
    /// (on PostgreSQL, locked already).
    pub(crate) async fn fail_job(
        tx: &mut DB::Connection,
        job_id: &str,
        problem: &str,
        now: i64,
    ) -> Result<(), StoreError> {
        sqlx::query(
            "UPDATE jobs SET status = 'failed', finished_at = $1, lease_expires_at = NULL, \
                 error = $2 \
             WHERE id = $3 AND status IN ('queued', 'running')",
        )
        .bind(now)
        .bind(problem)
        .bind(job_id)
        .execute(&mut *tx)
        .await?;
        Self::cancel_tasks(tx, job_id).await
    }

    /// Puts a running job back in the queue when none of its tasks runs
    /// any more; whether it did.
    pub(crate) async fn requeue_idle_job(
        tx: &mut DB::Connection,
        job_id: &str,
    ) -> Result<bool, StoreError> {
        let n = sqlx::query(
            "UPDATE jobs SET status = 'queued', started_at = NULL \
             WHERE id = $1 AND status = 'running' \
                 AND NOT EXISTS (SELECT 1 FROM tasks WHERE job_id = $1 AND status = 'running')",
        )
        .bind(job_id)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        Ok(n == 1)
    }

    /// [`super::Store::fail_job`] inside the backend's transaction for
    /// one job's tasks.
    pub(crate) async fn fail_held(
        tx: &mut Transaction<'_, DB>,
        task: TaskRef<'_>,
        problem: &str,
        now: i64,
    ) -> Result<bool, StoreError> {
        let held = Self::holds(tx, task, now).await?;
        if held {
            Self::fail_job(tx, task.job_id, problem, now).await?;
        }
        Ok(held)
    }

    /// [`super::Store::release_failed_attempt`] inside the backend's
    /// transaction for one job's tasks.
    pub(crate) async fn release_attempt(
        tx: &mut Transaction<'_, DB>,
        params: &AttemptReleaseParams<'_>,
    ) -> Result<Release, StoreError> {
        let job_id = params.task.job_id;
        let status = Self::release_task(tx, params.task, params.max_attempts, params.now).await?;
        Ok(match status.as_deref() {
            None => Release::Stale,
            Some("queued") => Release::Requeued {
                job_queued: Self::requeue_idle_job(tx, job_id).await?,
            },
            Some(_) => {
                Self::fail_job(tx, job_id, params.problem, params.now).await?;
                Release::Failed
            }
        })
    }

    /// [`super::Store::requeue_interrupted`] inside the backend's write
    /// transaction.
    pub(crate) async fn put_back(
        tx: &mut Transaction<'_, DB>,
        task: TaskRef<'_>,
        now: i64,
    ) -> Result<Option<bool>, StoreError> {
        Ok(if Self::uncount_attempt(tx, task, now).await? {
            Some(Self::requeue_idle_job(tx, task.job_id).await?)
        } else {
            None
        })
    }

    /// Marks a completed attempt's task done by `sql`, which each backend
    /// words its own way (PostgreSQL also reads the task's progress under
    /// its row lock), bound alike: `$1` now, `$2` to `$5` the completion's
    /// figures, `$6` to `$8` the attempt. What `sql` returns if the attempt
    /// held its task.
    pub(crate) async fn finish_task<O>(
        tx: &mut DB::Connection,
        sql: &'static str,
        task: TaskRef<'_>,
        done: &TaskDone,
        now: i64,
    ) -> Result<Option<O>, StoreError>
    where
        O: for<'r> FromRow<'r, DB::Row> + Send + Unpin,
    {
        Ok(sqlx::query_as(sql)
            .bind(now)
            .bind(done.units_restored)
            .bind(done.units_computed)
            .bind(done.wall_time_us)
            .bind(&*done.worker)
            .bind(task.job_id)
            .bind(task.task)
            .bind(task.attempt)
            .fetch_optional(&mut *tx)
            .await?)
    }

    /// Whether `task`'s attempt still holds it (inside a write transaction).
    pub(crate) async fn holds(
        tx: &mut DB::Connection,
        task: TaskRef<'_>,
        now: i64,
    ) -> Result<bool, StoreError> {
        let found: Option<i64> = sqlx::query_scalar(
            "SELECT task FROM tasks WHERE job_id = $1 AND task = $2 AND attempts = $3 \
                 AND status = 'running' AND lease_expires_at >= $4",
        )
        .bind(task.job_id)
        .bind(task.task)
        .bind(task.attempt)
        .bind(now)
        .fetch_optional(&mut *tx)
        .await?;
        Ok(found.is_some())
    }

    /// Ends a failed attempt that holds its task: the task goes back to the
    /// queue (`queued`) while attempts remain, else it stops (`cancelled`,
    /// and its job is to fail); `None` if the attempt no longer held it.
    pub(crate) async fn release_task(
        tx: &mut DB::Connection,
        task: TaskRef<'_>,
        max_attempts: u32,
        now: i64,
    ) -> Result<Option<String>, StoreError> {
        Ok(sqlx::query_scalar(
            "UPDATE tasks SET status = CASE WHEN attempts >= $1 THEN 'cancelled' ELSE 'queued' END, \
                 started_at = NULL, lease_expires_at = NULL, server_id = NULL \
             WHERE job_id = $2 AND task = $3 AND attempts = $4 AND status = 'running' \
                 AND lease_expires_at >= $5 \
             RETURNING status",
        )
        .bind(i64::from(max_attempts))
        .bind(task.job_id)
        .bind(task.task)
        .bind(task.attempt)
        .bind(now)
        .fetch_optional(&mut *tx)
        .await?)
    }

    /// Puts back an attempt interrupted by a shutdown without counting it,
    /// and its job's attempts with it; whether the attempt held its task.
    pub(crate) async fn uncount_attempt(
        tx: &mut DB::Connection,
        task: TaskRef<'_>,
        now: i64,
    ) -> Result<bool, StoreError> {
        let n = sqlx::query(
            "UPDATE tasks SET status = 'queued', attempts = attempts - 1, started_at = NULL, \
                 lease_expires_at = NULL, server_id = NULL \
             WHERE job_id = $1 AND task = $2 AND attempts = $3 AND status = 'running' \
                 AND lease_expires_at >= $4",
        )
        .bind(task.job_id)
        .bind(task.task)
        .bind(task.attempt)
        .bind(now)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        if n != 1 {
            return Ok(false);
        }
        sqlx::query(
            "UPDATE jobs SET attempts = \
                 (SELECT COALESCE(MAX(attempts), 0) FROM tasks WHERE job_id = $1) \
             WHERE id = $1",
        )
        .bind(task.job_id)
        .execute(&mut *tx)
        .await?;
        Ok(true)
    }

    /// What a completion comes to once nothing else of its stage is left:
    /// the task's own result, or what `gather` makes of the stage's units
    /// (those with an index in `params.units`), given to it with `stage`.
    pub(crate) async fn stage_outcome(
        tx: &mut DB::Connection,
        params: &TaskCompleteParams<'_>,
        stage: StageInput,
        gather: &impl Gather,
    ) -> Result<StageOutcome, StoreError> {
        if let Some(result) = &params.done.result {
            return Ok(StageOutcome::Succeeded(result.clone()));
        }
        let units = Self::units(&mut *tx, params.task.job_id, params.units.clone()).await?;
        gather.gather(StageInput { units, ..stage }).await
    }

    /// Keeps a succeeded job's result, and drops its saved units: the
    /// checkpoint has served its purpose.
    pub(crate) async fn keep_result(
        tx: &mut DB::Connection,
        job_id: &str,
        result: &StoredResult,
    ) -> Result<(), StoreError> {
        sqlx::query(
            "INSERT INTO results (job_id, encoding, size, sha256, data) \
             VALUES ($1, $2, $3, $4, $5) \
             ON CONFLICT (job_id) DO UPDATE SET encoding = excluded.encoding, \
                 size = excluded.size, sha256 = excluded.sha256, data = excluded.data",
        )
        .bind(job_id)
        .bind(result.encoding)
        .bind(result.size)
        .bind(result.sha256.as_str())
        .bind(result.data.as_slice())
        .execute(&mut *tx)
        .await?;
        sqlx::query("DELETE FROM sweep_points WHERE job_id = $1")
            .bind(job_id)
            .execute(&mut *tx)
            .await?;
        Ok(())
    }

    /// Writes what a gathered stage (or a task's own result) came to: the
    /// job's success (by the backend's statement, then its result kept),
    /// its next stage, or its failure.
    pub(crate) async fn end_stage(
        tx: &mut DB::Connection,
        params: &StageEndParams<'_>,
        outcome: StageOutcome,
    ) -> Result<Completion, StoreError> {
        let job_id = params.job_id;
        Ok(match outcome {
            StageOutcome::Succeeded(result) => {
                sqlx::query(params.succeed)
                    .bind(params.now)
                    .bind(job_id)
                    .execute(&mut *tx)
                    .await?;
                Self::keep_result(tx, job_id, &result).await?;
                Completion::Succeeded
            }
            StageOutcome::Next { state, tasks } => {
                let (created_at, next_task): (i64, i64) = match params.numbering {
                    Some(numbering) => numbering,
                    None => {
                        sqlx::query_as("SELECT created_at, shards_total FROM jobs WHERE id = $1")
                            .bind(job_id)
                            .fetch_one(&mut *tx)
                            .await?
                    }
                };
                let next = TaskInsertParams {
                    job_id,
                    job_created_at: created_at,
                    stage: params.stage + 1,
                    first_task: next_task,
                    tasks: &tasks,
                };
                DB::insert_tasks(tx, &next).await?;
                Self::advance_stage(tx, job_id, &state, tasks.len()).await?;
                Completion::NextStage { tasks: tasks.len() }
            }
            StageOutcome::Failed(problem) => {
                // The stage's other tasks are all done: on PostgreSQL, none
                // to lock first.
                Self::fail_job(tx, job_id, &problem, params.now).await?;
                Completion::Failed(problem)
            }
        })
    }

    /// Moves a job on to its next stage, of `tasks` tasks (inserted
    /// already), which starts from `state`.
    pub(crate) async fn advance_stage(
        tx: &mut DB::Connection,
        job_id: &str,
        state: &str,
        tasks: usize,
    ) -> Result<(), StoreError> {
        sqlx::query(
            "UPDATE jobs SET stage = stage + 1, stage_state = $1, \
                 shards_total = shards_total + $2 \
             WHERE id = $3",
        )
        .bind(state)
        .bind(tasks as i64)
        .bind(job_id)
        .execute(&mut *tx)
        .await?;
        Ok(())
    }
}

impl StageInput {
    /// The gather's input of a stage whose units are still to be read.
    pub(crate) fn of(stage: i64, steps_used: i64, state: Option<String>) -> StageInput {
        StageInput {
            stage,
            steps_used,
            state,
            units: Vec::new(),
        }
    }
}

/// What a cancellation that found nothing to cancel reports, from the
/// job's row as it is now.
pub(crate) fn settled(row: Option<JobRow>) -> Cancellation {
    match row {
        None => Cancellation::NotFound,
        Some(row) if row.status == JobStatus::Cancelled => Cancellation::Cancelled(row),
        Some(row) => Cancellation::Finished(row),
    }
}
