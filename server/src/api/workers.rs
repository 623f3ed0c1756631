//! `GET /v1/workers`: the live processes that compute, and what each runs.
//!
//! Every process that claims shards (a `chaoslab serve` with workers, a
//! `chaoslab worker` on any machine) has a row among the database's live
//! servers, renewed by its heartbeat; the shards it runs are the tasks
//! stamped with its id. So any API node answers for the whole fleet, one
//! heartbeat behind at most on the counters and exact on the shards. An
//! API-only node (`--workers 0`) is not a worker and is not listed.

use super::AppState;
use crate::error::ApiError;
use crate::jobs::resource::rfc3339;
use axum::extract::State;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use chaoslab_queue::store::{TaskRow, WorkerRow};
use serde::Serialize;

#[derive(Debug, Serialize)]
struct UnitsOut {
    first: i64,
    count: i64,
}

#[derive(Debug, Serialize)]
struct ShardOut {
    job: String,
    /// The task's number within its job.
    shard: i64,
    stage: i64,
    kind: String,
    units: UnitsOut,
    /// Units of the shard done so far.
    done: i64,
    attempt: i64,
}

#[derive(Debug, Serialize)]
struct WorkerOut {
    name: String,
    /// `serve` (embedded workers) or `worker`.
    role: String,
    host: String,
    pid: i64,
    threads: i64,
    started_at: String,
    last_heartbeat: String,
    /// Sweep points and swarm evaluations it computed, and whole jobs it ran.
    points_done: i64,
    current_shards: Vec<ShardOut>,
}

#[derive(Debug, Serialize)]
struct WorkerList {
    workers: Vec<WorkerOut>,
}

fn shard(task: TaskRow) -> ShardOut {
    ShardOut {
        job: task.job_id,
        shard: task.task,
        stage: task.stage,
        kind: task.kind,
        units: UnitsOut {
            first: task.first_unit,
            count: task.unit_count,
        },
        done: task.units_done,
        attempt: task.attempts,
    }
}

fn worker(row: WorkerRow) -> WorkerOut {
    WorkerOut {
        name: row.name,
        role: row.role,
        host: row.host,
        pid: row.pid,
        threads: row.threads,
        started_at: rfc3339(row.started_at),
        last_heartbeat: rfc3339(row.heartbeat_at),
        points_done: row.units_done,
        current_shards: row.tasks.into_iter().map(shard).collect(),
    }
}

/// `GET /v1/workers`
pub async fn list(State(state): State<AppState>) -> Result<Response, ApiError> {
    let rows = state.store.workers(state.store.now()).await?;
    let list = WorkerList {
        workers: rows.into_iter().map(worker).collect(),
    };
    Ok((
        StatusCode::OK,
        [(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"))],
        axum::Json(list),
    )
        .into_response())
}
