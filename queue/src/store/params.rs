//! The arguments of the store's operations, one struct per operation that
//! takes more than a few, named noun-verb as River's driver names its own
//! (`JobListParams`, `TaskHeartbeatParams`).
//!
//! Most of these operations take several times and counts of one type (a
//! `now`, a lease's end, an attempt budget, all `i64` or `u32`): as
//! positional arguments two of them could swap at a call site and still
//! compile. A struct makes every call name each value, and lets a backend
//! grow a field without rewriting every caller's argument list. Each is
//! passed by reference, as a claim's and a listing's always were, so a
//! caller that retries an operation builds its parameters once.

use super::{JobStatus, NewTask, PointRecord, ProgressUpdate, TaskDone, TaskRef};
use chaoslab_worker::study::JobKind;

/// What a claim asks for ([`super::Store::claim`]).
#[derive(Debug, Clone, Copy)]
pub struct TaskClaimParams<'a> {
    pub now: i64,
    pub lease_until: i64,
    /// Tasks to claim at most.
    pub limit: usize,
    /// Jobs none of whose tasks may be claimed now.
    pub exclude_jobs: &'a [&'a str],
    /// Jobs whose spec the claimer has parsed already: their tasks come
    /// without it.
    pub known_jobs: &'a [&'a str],
    /// The claiming worker's name, kept on the task.
    pub worker: &'a str,
}

/// Filters and position of a job listing ([`super::Store::list_jobs`]).
#[derive(Debug, Clone, Default)]
pub struct JobListParams {
    pub status: Option<JobStatus>,
    pub kind: Option<JobKind>,
    pub spec_hash: Option<String>,
    /// Only jobs strictly older than this (created_at, id), newest first.
    pub before: Option<(i64, String)>,
    pub limit: u32,
}

/// A renewal of running attempts' leases and of this process's entry among
/// the live servers ([`super::Store::heartbeat`]).
#[derive(Debug, Clone, Copy)]
pub struct TaskHeartbeatParams<'a> {
    /// The attempts whose leases to renew.
    pub tasks: &'a [TaskRef<'a>],
    pub now: i64,
    /// The new end of their leases, and of this process's entry.
    pub lease_until: i64,
    /// Units this process completed so far, shown in the fleet view.
    pub units_done: i64,
}

/// The end of an attempt that failed through no fault of its job
/// ([`super::Store::release_failed_attempt`]).
#[derive(Debug, Clone, Copy)]
pub struct AttemptReleaseParams<'a> {
    pub task: TaskRef<'a>,
    /// Attempts a task may take: at this many the job fails with `problem`
    /// instead of the task going back to the queue.
    pub max_attempts: u32,
    /// RFC 9457 problem JSON.
    pub problem: &'a str,
    pub now: i64,
}

/// The completion of an attempt of a task ([`super::Store::complete_task`]).
#[derive(Debug, Clone)]
pub struct TaskCompleteParams<'a> {
    pub task: TaskRef<'a>,
    pub done: &'a TaskDone,
    /// The units a gather of the task's stage is given (by index).
    pub units: std::ops::Range<i64>,
    pub now: i64,
}

/// Finished units, progress and result-carrying completions written
/// together ([`super::Store::record_batch`]).
#[derive(Debug, Clone, Copy)]
pub struct BatchRecordParams<'a> {
    pub units: &'a [PointRecord<'a>],
    pub progress: &'a [ProgressUpdate<'a>],
    /// Completions of attempts that produced their job's result.
    pub results: &'a [(TaskRef<'a>, &'a TaskDone)],
    pub now: i64,
}

/// The tasks of one stage of a job to insert, numbered from `first_task`
/// (each backend inserts them its own way: `VALUES` rows, `UNNEST` arrays).
#[derive(Debug, Clone, Copy)]
pub(crate) struct TaskInsertParams<'a> {
    pub job_id: &'a str,
    /// The job's `created_at`, kept on each task for the claim's order.
    pub job_created_at: i64,
    pub stage: i64,
    pub first_task: i64,
    pub tasks: &'a [NewTask],
}

/// How the completion that ends a stage writes what the stage came to
/// ([`super::shared::Queries::end_stage`]).
#[derive(Debug, Clone, Copy)]
pub(crate) struct StageEndParams<'a> {
    pub job_id: &'a str,
    /// The stage that ended.
    pub stage: i64,
    pub now: i64,
    /// The backend's statement that marks the job succeeded with its
    /// tasks' figures: `$1` now, `$2` the job.
    pub succeed: &'static str,
    /// The job's `created_at` and `shards_total` (the next stage's tasks
    /// are numbered from the latter) where the completion has read them
    /// already; `None`: read when a next stage needs them.
    pub numbering: Option<(i64, i64)>,
}
