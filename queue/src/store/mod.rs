//! The durable side: jobs, results and sweep checkpoints, and the queue
//! operations on them (claim, heartbeat, complete, requeue), on SQLite or
//! on PostgreSQL.
//!
//! All SQL of the server lives under this module: what reads the same on
//! both backends once (`shared`, `rows`), and what differs in one
//! submodule per backend (`sqlite`, `postgres`), each with its own
//! migrations (`migrations/sqlite/`, `migrations/postgres/`, numbered
//! alike). The rest of the server holds a [`Store`], chosen once from the
//! database URL at start-up, and never learns which backend it talks to;
//! the two follow atuin's and River's shape (one interface, SQL kept per
//! backend where it differs, one conformance suite in `tests.rs` that both
//! must pass), which `sqlx::Any` cannot give: the claim and the typed
//! queries differ per backend. The handle is an enum over the two stores
//! rather than a trait object, so every call is a plain `match` with no
//! boxed future, and a method added to one backend and not the other fails
//! to compile.
//!
//! A job fans out into tasks (see the migration that adds them): the unit
//! that is claimed, leased and completed. Every write made on behalf of a
//! running attempt of a task (progress, finished units, heartbeats,
//! completion) is matched on the task (job id and number), its attempt
//! number, `status = 'running'` and an unexpired lease
//! (`lease_expires_at >= now`), and is a no-op otherwise: a task whose job
//! was cancelled, or that was requeued because its lease ran out, cannot be
//! written by the attempt that lost it. The attempt that completes the last
//! task of a stage gathers the stage in the same transaction, through a
//! callback the store calls with the stage's units ([`Store::complete_task`]):
//! the job's result, or the next stage's tasks, commit with that completion
//! or not at all.
//!
//! Failures that mean "the database cannot be reached right now" (a
//! refused or dropped connection, a pool that timed out, a server shutting
//! down) are [`StoreError::Unavailable`], which the API answers with 503 and
//! `Retry-After`; everything else is an internal error.

mod attempts;
pub use attempts::{
    Claimed, Completion, Expired, JobProgress, PointRecord, ProgressUpdate, Release, StageInput,
    StageOutcome, TaskDone, TaskRef, TaskRow,
};
mod batch;
pub use batch::INSERT_TRANSACTIONS;
mod clock;
pub use clock::Clock;
mod error;
mod migrations;
mod open;
mod params;
pub mod postgres;
pub mod result;
mod rows;
mod shared;
mod spec_parts;
pub mod sqlite;
mod status;
pub mod url;

pub use error::StoreError;
pub use open::{Backend, Database, OpenOptions, micros, now_micros};
pub use params::{
    AttemptReleaseParams, BatchRecordParams, JobListParams, TaskClaimParams, TaskCompleteParams,
    TaskHeartbeatParams,
};
pub(crate) use params::{StageEndParams, TaskInsertParams};
pub use result::{Encoding, StoredResult};
pub(crate) use rows::ServerRow;
pub use rows::WorkerRow;
pub use status::{JobStatus, UnknownStatus};

use chaoslab_worker::study::JobKind;
use shared::Queries;
use std::time::Duration;

/// Finished jobs whose tasks one sweep deletes at most (the next beat
/// takes the next ones): a statement of bounded length however many wait.
pub const FINISHED_JOBS_PER_SWEEP: i64 = 100;

/// A job row without its spec and result.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JobRow {
    pub id: String,
    pub kind: JobKind,
    pub status: JobStatus,
    pub spec_hash: String,
    pub progress_done: i64,
    pub progress_total: i64,
    pub attempts: i64,
    pub created_at: i64,
    pub started_at: Option<i64>,
    pub finished_at: Option<i64>,
    /// RFC 9457 problem JSON, without `instance`.
    pub error: Option<String>,
    pub wall_time_us: Option<i64>,
    pub points_restored: Option<i64>,
    pub points_computed: Option<i64>,
    /// Tasks the job has been cut into so far, and how many are done.
    pub shards_total: i64,
    pub shards_done: i64,
    /// Shards completed per worker name (a JSON object).
    pub shard_workers: Option<String>,
    /// The name of the token that submitted the job (none without tokens).
    pub submitted_by: Option<String>,
}

/// A validated job to enqueue.
#[derive(Debug, Clone)]
pub struct NewJob {
    pub id: String,
    pub kind: JobKind,
    /// The submitted JSON text.
    pub spec: String,
    pub spec_hash: String,
    /// The limits the spec was checked against (the worker crate's
    /// `Limits` as JSON), honoured by every process that runs the job.
    pub limits: Option<String>,
    /// As the caller's scope stores it (a named caller's keys are its own).
    pub idempotency_key: Option<String>,
    /// The name of the token that submitted it.
    pub submitted_by: Option<String>,
    pub progress_total: i64,
    /// The tasks of its first stage.
    pub tasks: Vec<NewTask>,
}

/// A task to enqueue: `count` units of the job from index `first`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NewTask {
    /// `whole`, `units` or `finish` (see chaoslab_worker's `ShardKind`).
    pub kind: &'static str,
    pub first: i64,
    pub count: i64,
}

impl NewTask {
    /// The one task of a job that runs in one piece.
    pub fn whole(units: i64) -> Vec<NewTask> {
        vec![NewTask {
            kind: "whole",
            first: 0,
            count: units,
        }]
    }
}

/// What an insert did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Insertion {
    Created(JobRow),
    /// The Idempotency-Key was seen before with the same spec.
    Replayed(JobRow),
    /// The Idempotency-Key was seen before with another spec.
    KeyConflict,
}

/// What a cancellation did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Cancellation {
    /// Now cancelled (or already was).
    Cancelled(JobRow),
    /// It had already finished otherwise.
    Finished(JobRow),
    NotFound,
}

/// What a deletion did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Deletion {
    Deleted,
    NotFinished,
    NotFound,
}

/// What a process tells the others about itself.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerInfo {
    /// `serve` or `worker`.
    pub role: &'static str,
    pub name: String,
    pub host: String,
    pub pid: i64,
    /// Compute threads (0: an API node).
    pub threads: i64,
}

/// A stage gather: the attempt completing a stage's last task turns the
/// stage's units into what follows (see [`Store::complete_task`]).
pub trait Gather: Send + Sync {
    fn gather(
        &self,
        input: StageInput,
    ) -> impl Future<Output = Result<StageOutcome, StoreError>> + Send;
}

/// The gather of a completion that carries its job's result: never
/// called, as such a completion gathers nothing.
pub(crate) struct ResultOnly;

impl Gather for ResultOnly {
    async fn gather(&self, _input: StageInput) -> Result<StageOutcome, StoreError> {
        Err(StoreError::Corrupt(
            "a completion with its job's result asked for a gather".into(),
        ))
    }
}

/// Which notification channel a payload travels on. Every process hears
/// `Control` (a job queued, shards put back, a cancel: what wakes or stops
/// a dispatcher); only processes with event streams hear `Events` (a job
/// started, made progress, finished), so a fleet of workers does not read
/// each other's progress.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NoticeChannel {
    Control,
    Events,
}

/// A message from the database's notification channels.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Notice {
    /// A payload some server (maybe this one) published.
    Payload(String),
    /// The listening connection was lost and is back: anything published
    /// meanwhile was missed, so whoever relies on notices should resync.
    Gap,
}

#[derive(Debug, Clone)]
enum Inner {
    Sqlite(sqlite::SqliteStore),
    Postgres(postgres::PgStore),
}

/// The jobs database (cheap to clone).
#[derive(Debug, Clone)]
pub struct Store {
    inner: Inner,
    /// See [`OpenOptions::call_timeout`].
    call_timeout: Duration,
}

/// Calls the same method on whichever backend the store has.
macro_rules! on_backend {
    ($self:ident, $s:ident => $call:expr) => {
        match &$self.inner {
            Inner::Sqlite($s) => $call,
            Inner::Postgres($s) => $call,
        }
    };
}

/// [`on_backend!`] within the store's call deadline ([`Store::within`]).
macro_rules! bounded {
    ($self:ident, $s:ident => $call:expr) => {
        $self.within(async { on_backend!($self, $s => $call) }).await
    };
}

impl Store {
    /// `call`, failed as unavailable once it has taken longer than the
    /// call deadline. Dropping a call half way is what sqlx expects of a
    /// cancelled future: a transaction not committed is rolled back, and a
    /// connection left mid-statement is closed rather than reused.
    async fn within<T>(
        &self,
        call: impl Future<Output = Result<T, StoreError>>,
    ) -> Result<T, StoreError> {
        match tokio::time::timeout(self.call_timeout, call).await {
            Ok(outcome) => outcome,
            Err(_) => Err(StoreError::Unavailable(format!(
                "no answer within {} s (--database-timeout-seconds)",
                self.call_timeout.as_secs_f64()
            ))),
        }
    }

    /// Opens (creating if needed) and migrates the database.
    pub async fn open(database: &Database, options: OpenOptions) -> Result<Store, StoreError> {
        let inner = match database {
            Database::Sqlite(o) => {
                Inner::Sqlite(sqlite::SqliteStore::open(o.clone(), options).await?)
            }
            Database::Postgres(o) => {
                Inner::Postgres(postgres::PgStore::open(o.clone(), options).await?)
            }
        };
        Ok(Store {
            inner,
            call_timeout: options.call_timeout,
        })
    }

    /// Now, in microseconds since the Unix epoch, on the database's clock
    /// (see [`Clock`]): what every time this process writes is stamped
    /// with and every lease it judges is compared to. SQLite's is this
    /// machine's; PostgreSQL's is read at open and with every heartbeat.
    pub fn now(&self) -> i64 {
        match &self.inner {
            Inner::Sqlite(_) => now_micros(),
            Inner::Postgres(s) => s.now(),
        }
    }

    pub fn backend(&self) -> Backend {
        match self.inner {
            Inner::Sqlite(_) => Backend::Sqlite,
            Inner::Postgres(_) => Backend::Postgres,
        }
    }

    /// The PostgreSQL pool, for tests that look at its sessions.
    #[cfg(test)]
    pub(crate) fn postgres_pool(&self) -> Option<&sqlx::PgPool> {
        match &self.inner {
            Inner::Sqlite(_) => None,
            Inner::Postgres(s) => Some(s.pool()),
        }
    }

    /// The SQLite store, for what only SQLite has (its file, checkpoints).
    pub fn as_sqlite(&self) -> Option<&sqlite::SqliteStore> {
        match &self.inner {
            Inner::Sqlite(s) => Some(s),
            Inner::Postgres(_) => None,
        }
    }

    /// Waits for in-flight statements and closes the database.
    pub async fn close(&self) {
        on_backend!(self, s => s.close().await)
    }

    /// Checks that the database answers.
    pub async fn ping(&self) -> Result<(), StoreError> {
        bounded!(self, s => Queries::ping(s.reads()).await)
    }

    /// Enqueues a job, honouring its Idempotency-Key (batched with
    /// concurrent submissions into one transaction).
    pub async fn insert_job(&self, job: NewJob, now: i64) -> Result<Insertion, StoreError> {
        bounded!(self, s => s.insert_job(job, now).await)
    }

    pub async fn get_job(&self, id: &str) -> Result<Option<JobRow>, StoreError> {
        bounded!(self, s => Queries::get_job(s.reads(), id).await)
    }

    /// The spec of a job as submitted.
    pub async fn get_spec(&self, id: &str) -> Result<Option<String>, StoreError> {
        bounded!(self, s => Queries::get_spec(s.reads(), id).await)
    }

    /// The latest succeeded job with this spec hash.
    pub async fn find_succeeded(&self, spec_hash: &str) -> Result<Option<JobRow>, StoreError> {
        bounded!(self, s => Queries::find_succeeded(s.reads(), spec_hash).await)
    }

    /// Jobs newest first, keyset-paginated on (created_at, id).
    pub async fn list_jobs(&self, params: &JobListParams) -> Result<Vec<JobRow>, StoreError> {
        bounded!(self, s => Queries::list_jobs(s.reads(), params).await)
    }

    /// Cancels a queued or running job.
    pub async fn cancel_job(&self, id: &str, now: i64) -> Result<Cancellation, StoreError> {
        bounded!(self, s => s.cancel_job(id, now).await)
    }

    /// Deletes a finished job with its result and checkpoint, and counts
    /// the deletion (see [`Store::deletions`]).
    pub async fn delete_job(&self, id: &str) -> Result<Deletion, StoreError> {
        bounded!(self, s => s.delete_job(id).await)
    }

    /// How many jobs were ever deleted from this database, by any server:
    /// one indexed row, the version a cache of finished jobs is checked
    /// against (a finished job changes only by being deleted).
    pub async fn deletions(&self) -> Result<i64, StoreError> {
        bounded!(self, s => Queries::deletions(s.reads()).await)
    }

    /// The result's encoding, size and hash, without the blob.
    pub async fn result_meta(
        &self,
        id: &str,
    ) -> Result<Option<(Encoding, i64, String)>, StoreError> {
        bounded!(self, s => Queries::result_meta(s.reads(), id).await)
    }

    /// Bytes the result's blob takes as stored (compressed or not), read
    /// without the blob: what holding it to stream it out will cost.
    pub async fn result_stored_bytes(&self, id: &str) -> Result<Option<i64>, StoreError> {
        bounded!(self, s => s.result_stored_bytes(id).await)
    }

    pub async fn result(&self, id: &str) -> Result<Option<StoredResult>, StoreError> {
        bounded!(self, s => Queries::result(s.reads(), id).await)
    }

    /// This process's id among the servers (a UUID), stamped on the
    /// tasks it claims.
    pub fn server_id(&self) -> &str {
        on_backend!(self, s => s.server_id())
    }

    /// Claims up to `params.limit` queued tasks for new attempts leased
    /// until `params.lease_until`: lowest rank first (shards of
    /// concurrent jobs interleave), then oldest job.
    pub async fn claim(&self, params: &TaskClaimParams<'_>) -> Result<Vec<Claimed>, StoreError> {
        bounded!(self, s => s.claim(params).await)
    }

    /// Renews the leases of running attempts, and this process's row among
    /// the live servers (with `units_done`, its completed units); returns,
    /// per attempt, whether it still holds its task.
    pub async fn heartbeat(
        &self,
        params: &TaskHeartbeatParams<'_>,
    ) -> Result<Vec<bool>, StoreError> {
        bounded!(self, s => s.heartbeat(params).await)
    }

    /// Requeues running tasks whose lease ran out, or whose server is no
    /// longer alive (PostgreSQL), or fails their jobs once a task used up
    /// `max_attempts`.
    pub async fn requeue_expired(
        &self,
        now: i64,
        max_attempts: u32,
        exhausted_problem: &str,
    ) -> Result<Expired, StoreError> {
        bounded!(self, s => s.requeue_expired(now, max_attempts, exhausted_problem).await)
    }

    /// Deletes the tasks of jobs finished before `before`, a batch of jobs
    /// at a time (one process at a time on PostgreSQL); how many went.
    pub async fn drop_finished_tasks(&self, before: i64) -> Result<u64, StoreError> {
        bounded!(self, s => s.drop_finished_tasks(before).await)
    }

    /// Writes finished units and progress of running attempts in one
    /// transaction (writes of attempts that lost their task are dropped),
    /// and returns the progress of the jobs it touched.
    pub async fn record_progress(
        &self,
        units: &[PointRecord<'_>],
        progress: &[ProgressUpdate<'_>],
        now: i64,
    ) -> Result<Vec<JobProgress>, StoreError> {
        bounded!(self, s => s.record_progress(units, progress, now).await)
    }

    /// [`Store::record_progress`] and the completions of attempts that
    /// produced their job's result (`done.result` set; a whole job, a
    /// swarm's finish) in one transaction, durable if it completes any:
    /// one commit for a batch of tiny jobs. Per completion, whether the
    /// attempt still held its task (and its job succeeded) or was fenced
    /// out (nothing of it written).
    pub async fn record_batch(
        &self,
        params: &BatchRecordParams<'_>,
    ) -> Result<(Vec<JobProgress>, Vec<bool>), StoreError> {
        bounded!(self, s => s.record_batch(params).await)
    }

    /// The saved units of a job, by index.
    pub async fn sweep_points(&self, id: &str) -> Result<Vec<(i64, String)>, StoreError> {
        self.units(id, 0..i64::MAX).await
    }

    /// The saved units of a job with an index in `range`, by index.
    pub async fn units(
        &self,
        id: &str,
        range: std::ops::Range<i64>,
    ) -> Result<Vec<(i64, String)>, StoreError> {
        bounded!(self, s => Queries::units(s.reads(), id, range).await)
    }

    /// The attempt that computed each saved unit of a job.
    pub async fn sweep_point_attempts(&self, id: &str) -> Result<Vec<(i64, i64)>, StoreError> {
        bounded!(self, s => Queries::sweep_point_attempts(s.reads(), id).await)
    }

    /// A job's tasks, in order.
    pub async fn tasks(&self, id: &str) -> Result<Vec<TaskRow>, StoreError> {
        bounded!(self, s => Queries::tasks(s.reads(), id).await)
    }

    /// Completes an attempt of a task. Its job succeeds at once if the
    /// task produced the result (`done.result`); otherwise, if it was the
    /// last of its stage, `gather` is called inside the same transaction
    /// with the stage's units (those with an index in `params.units`) and what it
    /// returns commits with the completion: the job's result, the next
    /// stage, or the job's failure. [`Completion::Fenced`] if the attempt
    /// no longer held the task (nothing is written).
    pub async fn complete_task(
        &self,
        params: &TaskCompleteParams<'_>,
        gather: &impl Gather,
    ) -> Result<Completion, StoreError> {
        bounded!(self, s => s.complete_task(params, gather).await)
    }

    /// Fails a task's job for good (an invalid spec, a failed computation);
    /// false if the attempt no longer held its task.
    pub async fn fail_job(
        &self,
        task: TaskRef<'_>,
        problem: &str,
        now: i64,
    ) -> Result<bool, StoreError> {
        bounded!(self, s => {
            let mut tx = s.begin_job_write(task.job_id).await?;
            let held = Queries::fail_held(&mut tx, task, problem, now).await?;
            tx.commit().await?;
            Ok(held)
        })
    }

    /// Ends an attempt that failed through no fault of the job (a panic, a
    /// store error): the task is requeued while attempts remain, else the
    /// job fails.
    pub async fn release_failed_attempt(
        &self,
        params: &AttemptReleaseParams<'_>,
    ) -> Result<Release, StoreError> {
        bounded!(self, s => {
            let mut tx = s.begin_job_write(params.task.job_id).await?;
            let release = Queries::release_attempt(&mut tx, params).await?;
            tx.commit().await?;
            Ok(release)
        })
    }

    /// Puts back an attempt interrupted by a shutdown without counting it:
    /// `Some(job_queued)` if it held the task (and whether the job went
    /// back to the queue with it), `None` otherwise.
    pub async fn requeue_interrupted(
        &self,
        task: TaskRef<'_>,
        now: i64,
    ) -> Result<Option<bool>, StoreError> {
        bounded!(self, s => {
            let mut tx = s.begin_write().await?;
            let outcome = Queries::put_back(&mut tx, task, now).await?;
            tx.commit().await?;
            Ok(outcome)
        })
    }

    /// The live processes that compute (threads > 0), with their running
    /// tasks, by name.
    pub async fn workers(&self, now: i64) -> Result<Vec<WorkerRow>, StoreError> {
        bounded!(self, s => s.workers(now).await)
    }

    /// Enters this process among the database's live servers: a row
    /// renewed by every heartbeat (and on PostgreSQL a session lock that
    /// dies with the process; SQLite's recovery keeps its lock file, see
    /// [`crate::instance`]).
    pub async fn register_server(
        &self,
        info: &ServerInfo,
        now: i64,
        until: i64,
    ) -> Result<(), StoreError> {
        bounded!(self, s => s.register_server(info, now, until).await)
    }

    /// Leaves the live servers (at a clean shutdown).
    pub async fn deregister_server(&self) -> Result<(), StoreError> {
        bounded!(self, s => s.deregister_server().await)
    }

    /// Another live process that goes by `name` (PostgreSQL, where the
    /// fleet's workers are named): its host and pid. On SQLite, where every
    /// process is on this machine and named by its pid, none.
    pub async fn live_namesake(
        &self,
        name: &str,
        now: i64,
    ) -> Result<Option<(String, i64)>, StoreError> {
        match &self.inner {
            Inner::Sqlite(_) => Ok(None),
            Inner::Postgres(s) => self.within(s.live_namesake(name, now)).await,
        }
    }

    /// Ids of the servers the database counts as alive now.
    pub async fn live_servers(&self, now: i64) -> Result<Vec<String>, StoreError> {
        bounded!(self, s => s.live_servers(now).await)
    }

    /// Sends payloads, in order, to every server listening on their
    /// channels on this database (PostgreSQL NOTIFY, in one transaction; a
    /// hint only, receivers also poll).
    pub async fn publish(&self, payloads: &[(NoticeChannel, String)]) -> Result<(), StoreError> {
        match &self.inner {
            Inner::Sqlite(_) => Err(StoreError::Unsupported("notifications")),
            Inner::Postgres(s) => s.publish(payloads).await,
        }
    }

    /// Starts listening for payloads published on `channels`; the
    /// receiver also gets a [`Notice::Gap`] after every lost and restored
    /// connection.
    pub async fn listen(
        &self,
        channels: &[NoticeChannel],
    ) -> Result<tokio::sync::mpsc::Receiver<Notice>, StoreError> {
        match &self.inner {
            Inner::Sqlite(_) => Err(StoreError::Unsupported("notifications")),
            Inner::Postgres(s) => s.listen(channels).await,
        }
    }
}

#[cfg(test)]
mod tests;
