//! How the store's rows are read: the column lists of its statements, and
//! the decoding of each row type, written once for both backends.
//!
//! Rows are decoded by hand rather than through `#[derive(sqlx::FromRow)]`,
//! whose proc macro needs sqlx's `macros` feature and the host build that
//! comes with it (see `migrations`): each impl is the derive's, every field
//! from the column of its name, generic over the row type, so one impl
//! reads a row of either backend.

use super::{Claimed, JobProgress, JobRow, JobStatus, StoreError, TaskRow};
use chaoslab_worker::study::JobKind;
use sqlx::{ColumnIndex, Decode, FromRow, Row, Type};
use std::collections::HashMap;
use std::sync::Arc;

/// The columns of a [`JobRow`], in a statement's text.
macro_rules! job_columns {
    () => {
        "id, kind, status, spec_hash, progress_done, progress_total, attempts, created_at, \
         started_at, finished_at, error, wall_time_us, points_restored, points_computed, \
         shards_total, shards_done, shard_workers, submitted_by"
    };
}
pub(crate) use job_columns;

/// The columns of a [`TaskRow`], in a statement's text.
macro_rules! task_columns {
    () => {
        "job_id, task, stage, kind, first_unit, unit_count, status, attempts, worker, server_id, \
         units_done, units_restored, units_computed"
    };
}
pub(crate) use task_columns;

/// Rows of `idempotency_key` and the job's columns, by key.
pub(crate) fn keyed_jobs<R: Row>(rows: Vec<R>) -> Result<HashMap<String, JobRow>, StoreError>
where
    for<'r> &'r str: ColumnIndex<R>,
    for<'r> String: Decode<'r, R::Database> + Type<R::Database>,
    for<'r> JobRow: FromRow<'r, R>,
{
    let mut found = HashMap::with_capacity(rows.len());
    for row in rows {
        let key: String = row.try_get("idempotency_key")?;
        found.insert(key, JobRow::from_row(&row)?);
    }
    Ok(found)
}

impl<'r, R: Row> FromRow<'r, R> for JobRow
where
    &'r str: ColumnIndex<R>,
    String: Decode<'r, R::Database> + Type<R::Database>,
    i64: Decode<'r, R::Database> + Type<R::Database>,
    JobStatus: Decode<'r, R::Database> + Type<R::Database>,
{
    fn from_row(row: &'r R) -> Result<Self, sqlx::Error> {
        Ok(JobRow {
            id: row.try_get("id")?,
            kind: job_kind(row, "kind")?,
            status: row.try_get("status")?,
            spec_hash: row.try_get("spec_hash")?,
            progress_done: row.try_get("progress_done")?,
            progress_total: row.try_get("progress_total")?,
            attempts: row.try_get("attempts")?,
            created_at: row.try_get("created_at")?,
            started_at: row.try_get("started_at")?,
            finished_at: row.try_get("finished_at")?,
            error: row.try_get("error")?,
            wall_time_us: row.try_get("wall_time_us")?,
            points_restored: row.try_get("points_restored")?,
            points_computed: row.try_get("points_computed")?,
            shards_total: row.try_get("shards_total")?,
            shards_done: row.try_get("shards_done")?,
            shard_workers: row.try_get("shard_workers")?,
            submitted_by: row.try_get("submitted_by")?,
        })
    }
}

/// A `kind` column, TEXT, as a [`JobKind`] (which lives in the worker crate,
/// so it cannot be a `text_column!` here); a name that is not a kind is
/// the column's decode error, as the derive's `try_from = "String"` made it.
pub(crate) fn job_kind<'r, R: Row>(row: &'r R, column: &'r str) -> Result<JobKind, sqlx::Error>
where
    &'r str: ColumnIndex<R>,
    String: Decode<'r, R::Database> + Type<R::Database>,
{
    let name: String = row.try_get(column)?;
    JobKind::try_from(name).map_err(|e| sqlx::Error::ColumnDecode {
        index: column.to_owned(),
        source: Box::new(e),
    })
}

impl<'r, R: Row> FromRow<'r, R> for TaskRow
where
    &'r str: ColumnIndex<R>,
    String: Decode<'r, R::Database> + Type<R::Database>,
    i64: Decode<'r, R::Database> + Type<R::Database>,
{
    fn from_row(row: &'r R) -> Result<Self, sqlx::Error> {
        Ok(TaskRow {
            job_id: row.try_get("job_id")?,
            task: row.try_get("task")?,
            stage: row.try_get("stage")?,
            kind: row.try_get("kind")?,
            first_unit: row.try_get("first_unit")?,
            unit_count: row.try_get("unit_count")?,
            status: row.try_get("status")?,
            attempts: row.try_get("attempts")?,
            worker: row.try_get("worker")?,
            server_id: row.try_get("server_id")?,
            units_done: row.try_get("units_done")?,
            units_restored: row.try_get("units_restored")?,
            units_computed: row.try_get("units_computed")?,
        })
    }
}

/// The job's fields a claim hands out, read inside the claim.
#[derive(Debug)]
pub(crate) struct ClaimedJob {
    pub id: String,
    pub kind: JobKind,
    pub spec: Option<String>,
    pub limits: Option<String>,
    pub status: JobStatus,
    pub attempts: i64,
    pub progress_total: i64,
    pub stage_state: Option<String>,
    pub steps_used: i64,
}

impl<'r, R: Row> FromRow<'r, R> for ClaimedJob
where
    &'r str: ColumnIndex<R>,
    String: Decode<'r, R::Database> + Type<R::Database>,
    i64: Decode<'r, R::Database> + Type<R::Database>,
    JobStatus: Decode<'r, R::Database> + Type<R::Database>,
{
    fn from_row(row: &'r R) -> Result<Self, sqlx::Error> {
        Ok(ClaimedJob {
            id: row.try_get("id")?,
            kind: job_kind(row, "kind")?,
            spec: row.try_get("spec")?,
            limits: row.try_get("limits")?,
            status: row.try_get("status")?,
            attempts: row.try_get("attempts")?,
            progress_total: row.try_get("progress_total")?,
            stage_state: row.try_get("stage_state")?,
            steps_used: row.try_get("steps_used")?,
        })
    }
}

/// A claimed task's own fields.
#[derive(Debug)]
pub(crate) struct ClaimedTask {
    pub job_id: String,
    pub task: i64,
    pub stage: i64,
    pub kind: String,
    pub first_unit: i64,
    pub unit_count: i64,
    pub attempts: i64,
}

impl<'r, R: Row> FromRow<'r, R> for ClaimedTask
where
    &'r str: ColumnIndex<R>,
    String: Decode<'r, R::Database> + Type<R::Database>,
    i64: Decode<'r, R::Database> + Type<R::Database>,
{
    fn from_row(row: &'r R) -> Result<Self, sqlx::Error> {
        Ok(ClaimedTask {
            job_id: row.try_get("job_id")?,
            task: row.try_get("task")?,
            stage: row.try_get("stage")?,
            kind: row.try_get("kind")?,
            first_unit: row.try_get("first_unit")?,
            unit_count: row.try_get("unit_count")?,
            attempts: row.try_get("attempts")?,
        })
    }
}

impl ClaimedTask {
    /// The claimed task with what it needs of its job: `spec` as the claim
    /// shares it among the job's tasks, `job_started` whether a `started`
    /// event is due for it.
    pub(crate) fn with_job(
        &self,
        job: &ClaimedJob,
        spec: Option<Arc<String>>,
        job_started: bool,
    ) -> Claimed {
        Claimed {
            job_id: self.job_id.clone(),
            kind: job.kind,
            spec,
            limits: job.limits.clone(),
            task: self.task,
            stage: self.stage,
            task_kind: self.kind.clone(),
            first: self.first_unit,
            count: self.unit_count,
            attempt: self.attempts,
            progress_total: job.progress_total,
            state: job.stage_state.clone(),
            job_attempts: job.attempts.max(self.attempts),
            job_started,
            steps_used: job.steps_used,
        }
    }
}

/// A job's progress as a write returns it: `id, attempts, progress_done,
/// progress_total`.
impl<'r, R: Row> FromRow<'r, R> for JobProgress
where
    &'r str: ColumnIndex<R>,
    String: Decode<'r, R::Database> + Type<R::Database>,
    i64: Decode<'r, R::Database> + Type<R::Database>,
{
    fn from_row(row: &'r R) -> Result<Self, sqlx::Error> {
        Ok(JobProgress {
            job_id: row.try_get("id")?,
            attempts: row.try_get("attempts")?,
            done: row.try_get("progress_done")?,
            total: row.try_get("progress_total")?,
        })
    }
}

/// A live process that computes, with the tasks it runs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WorkerRow {
    pub id: String,
    pub role: String,
    pub name: String,
    pub host: String,
    pub pid: i64,
    pub threads: i64,
    pub started_at: i64,
    pub heartbeat_at: i64,
    pub units_done: i64,
    pub tasks: Vec<TaskRow>,
}

/// A row of `servers` as the fleet view reads it: id, role, name, host,
/// pid, threads, started_at, heartbeat_at, units_done.
pub(crate) type ServerRow = (String, String, String, String, i64, i64, i64, i64, i64);

/// Live servers (id, role, name, host, pid, threads, started_at,
/// heartbeat_at, units_done) with the running tasks each holds.
pub(crate) fn with_tasks(servers: Vec<ServerRow>, tasks: Vec<TaskRow>) -> Vec<WorkerRow> {
    let mut by_server: HashMap<String, Vec<TaskRow>> = HashMap::new();
    for task in tasks {
        if let Some(server) = task.server_id.clone() {
            by_server.entry(server).or_default().push(task);
        }
    }
    servers
        .into_iter()
        .map(
            |(id, role, name, host, pid, threads, started_at, heartbeat_at, units_done)| {
                WorkerRow {
                    tasks: by_server.remove(&id).unwrap_or_default(),
                    id,
                    role,
                    name,
                    host,
                    pid,
                    threads,
                    started_at,
                    heartbeat_at,
                    units_done,
                }
            },
        )
        .collect()
}
