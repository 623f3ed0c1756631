//! The durable side: jobs, results and sweep checkpoints, and the queue
//! operations on them (claim, heartbeat, complete, requeue), on SQLite or
//! on PostgreSQL.
//!
//! All SQL of the server lives under this module, one submodule per
//! backend (`sqlite`, `postgres`), each with its own migrations
//! (`migrations/sqlite/`, `migrations/postgres/`, numbered alike). The rest
//! of the server holds a [`Store`], chosen once from the database URL at
//! start-up, and never learns which backend it talks to; the two follow
//! atuin's and River's shape (one interface, SQL kept per backend, one
//! conformance suite in `tests.rs` that both must pass), which `sqlx::Any`
//! cannot give: the claim and the typed queries differ per backend. The
//! handle is an enum over the two stores rather than a trait object, so
//! every call is a plain `match` with no boxed future, and a method added
//! to one backend and not the other fails to compile.
//!
//! Every write made on behalf of a running attempt (progress, sweep points,
//! heartbeats, completion) is matched on the job's id, its attempt number,
//! `status = 'running'` and an unexpired lease (`lease_expires_at >= now`),
//! and is a no-op otherwise: a job that was cancelled, or requeued because
//! its lease ran out, cannot be written by the attempt that lost it.
//!
//! Failures that mean "the database cannot be reached right now" (a
//! refused or dropped connection, a pool that timed out, a server shutting
//! down) are [`StoreError::Unavailable`], which the API answers with 503 and
//! `Retry-After`; everything else is an internal error.

mod batch;
pub mod postgres;
pub mod result;
pub mod sqlite;

pub use result::{Encoding, StoredResult};

use std::time::Duration;

/// The store's failures.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database cannot be reached now; the request may be retried.
    #[error("the database is unavailable: {0}")]
    Unavailable(String),
    #[error("database: {0}")]
    Sqlx(sqlx::Error),
    #[error("migration: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("stored data is damaged: {0}")]
    Corrupt(String),
    /// A batched write failed for every request in its batch.
    #[error("batched write: {0}")]
    Batch(String),
    /// This backend cannot do it (notifications on SQLite).
    #[error("{0} is not supported by this database backend")]
    Unsupported(&'static str),
    #[error("the store is closed")]
    Closed,
}

impl From<sqlx::Error> for StoreError {
    fn from(e: sqlx::Error) -> Self {
        if is_unavailable(&e) {
            StoreError::Unavailable(e.to_string())
        } else {
            StoreError::Sqlx(e)
        }
    }
}

impl StoreError {
    /// Whether retrying later may succeed (the database was unreachable).
    pub fn is_unavailable(&self) -> bool {
        matches!(self, StoreError::Unavailable(_))
    }
}

/// Errors that say the database is out of reach rather than that the
/// statement was wrong: I/O on the connection, a pool with no connection
/// to give, and PostgreSQL's connection-exception (08), shutdown (57P01 to
/// 57P03) and too-many-connections (53300) classes.
fn is_unavailable(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::Io(_)
        | sqlx::Error::PoolTimedOut
        | sqlx::Error::PoolClosed
        | sqlx::Error::WorkerCrashed
        | sqlx::Error::Tls(_) => true,
        sqlx::Error::Database(db) => db.code().is_some_and(|code| {
            code.starts_with("08") || matches!(&*code, "57P01" | "57P02" | "57P03" | "53300")
        }),
        sqlx::Error::Protocol(message) => message.contains("closed"),
        _ => false,
    }
}

/// A job's status.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JobStatus {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobStatus {
    pub const ALL: [JobStatus; 5] = [
        JobStatus::Queued,
        JobStatus::Running,
        JobStatus::Succeeded,
        JobStatus::Failed,
        JobStatus::Cancelled,
    ];

    pub fn name(self) -> &'static str {
        match self {
            JobStatus::Queued => "queued",
            JobStatus::Running => "running",
            JobStatus::Succeeded => "succeeded",
            JobStatus::Failed => "failed",
            JobStatus::Cancelled => "cancelled",
        }
    }

    pub fn from_name(name: &str) -> Option<JobStatus> {
        JobStatus::ALL.into_iter().find(|s| s.name() == name)
    }

    pub fn is_finished(self) -> bool {
        matches!(
            self,
            JobStatus::Succeeded | JobStatus::Failed | JobStatus::Cancelled
        )
    }
}

/// A Rust enum kept as a TEXT column on both backends. sqlx's derive would
/// declare a PostgreSQL type of that name (an `ENUM` the migrations do not
/// create), so the impls are written out: encode the name, decode a `&str`.
macro_rules! text_column {
    ($ty:ty, $name:expr, $parse:expr) => {
        impl sqlx::Type<sqlx::Sqlite> for $ty {
            fn type_info() -> sqlx::sqlite::SqliteTypeInfo {
                <str as sqlx::Type<sqlx::Sqlite>>::type_info()
            }
            fn compatible(ty: &sqlx::sqlite::SqliteTypeInfo) -> bool {
                <&str as sqlx::Type<sqlx::Sqlite>>::compatible(ty)
            }
        }
        impl sqlx::Type<sqlx::Postgres> for $ty {
            fn type_info() -> sqlx::postgres::PgTypeInfo {
                <str as sqlx::Type<sqlx::Postgres>>::type_info()
            }
            fn compatible(ty: &sqlx::postgres::PgTypeInfo) -> bool {
                <&str as sqlx::Type<sqlx::Postgres>>::compatible(ty)
            }
        }
        impl<'q, DB: sqlx::Database> sqlx::Encode<'q, DB> for $ty
        where
            &'q str: sqlx::Encode<'q, DB>,
        {
            fn encode_by_ref(
                &self,
                buf: &mut <DB as sqlx::Database>::ArgumentBuffer,
            ) -> Result<sqlx::encode::IsNull, sqlx::error::BoxDynError> {
                let name: &'static str = $name(*self);
                <&str as sqlx::Encode<'q, DB>>::encode(name, buf)
            }
        }
        impl<'r, DB: sqlx::Database> sqlx::Decode<'r, DB> for $ty
        where
            &'r str: sqlx::Decode<'r, DB>,
        {
            fn decode(
                value: <DB as sqlx::Database>::ValueRef<'r>,
            ) -> Result<Self, sqlx::error::BoxDynError> {
                let text = <&str as sqlx::Decode<'r, DB>>::decode(value)?;
                $parse(text).ok_or_else(|| format!("unknown {} {text:?}", stringify!($ty)).into())
            }
        }
    };
}

text_column!(JobStatus, JobStatus::name, JobStatus::from_name);
text_column!(Encoding, Encoding::name, Encoding::from_name);

/// A job row without its spec and result.
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct JobRow {
    pub id: String,
    pub kind: String,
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
}

macro_rules! job_columns {
    () => {
        "id, kind, status, spec_hash, progress_done, progress_total, attempts, created_at, \
         started_at, finished_at, error, wall_time_us, points_restored, points_computed"
    };
}
pub(crate) use job_columns;

/// A validated job to enqueue.
#[derive(Debug, Clone)]
pub struct NewJob {
    pub id: String,
    pub kind: &'static str,
    /// The submitted JSON text.
    pub spec: String,
    pub spec_hash: String,
    pub idempotency_key: Option<String>,
    pub progress_total: i64,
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

/// A claimed job, ready to run.
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct Claimed {
    pub id: String,
    pub kind: String,
    pub spec: String,
    /// The attempt number: the fencing token of every write that follows.
    pub attempts: i64,
    pub progress_total: i64,
}

/// Filters and position of a job listing.
#[derive(Debug, Clone, Default)]
pub struct ListQuery {
    pub status: Option<JobStatus>,
    pub kind: Option<String>,
    pub spec_hash: Option<String>,
    /// Only jobs strictly older than this (created_at, id), newest first.
    pub before: Option<(i64, String)>,
    pub limit: u32,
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

/// What releasing a failed attempt did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Release {
    Requeued,
    Failed,
    /// The attempt no longer held the job.
    Stale,
}

/// Progress of one attempt.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ProgressUpdate<'a> {
    pub job_id: &'a str,
    pub attempt: i64,
    pub done: i64,
    pub total: i64,
}

/// A finished sweep point of one attempt.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PointRecord<'a> {
    pub job_id: &'a str,
    pub attempt: i64,
    pub index: i64,
    /// The point's JSON.
    pub data: &'a str,
}

/// How a successful attempt ends.
#[derive(Debug, Clone)]
pub struct Success {
    pub result: StoredResult,
    pub wall_time_us: i64,
    pub points_restored: Option<i64>,
    pub points_computed: Option<i64>,
}

/// Expired leases handled by [`Store::requeue_expired`].
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Expired {
    pub requeued: Vec<String>,
    pub failed: Vec<String>,
}

/// A message from the database's notification channel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Notice {
    /// A payload some server (maybe this one) published.
    Payload(String),
    /// The listening connection was lost and is back: anything published
    /// meanwhile was missed, so whoever relies on notices should resync.
    Gap,
}

/// Microseconds since the Unix epoch.
pub fn now_micros() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| i64::try_from(d.as_micros()).unwrap_or(i64::MAX))
}

/// Microseconds of a duration, saturating.
pub fn micros(d: Duration) -> i64 {
    i64::try_from(d.as_micros()).unwrap_or(i64::MAX)
}

/// Where the jobs live, parsed from `--database`.
#[derive(Debug, Clone)]
pub enum Database {
    Sqlite(sqlx::sqlite::SqliteConnectOptions),
    Postgres(sqlx::postgres::PgConnectOptions),
}

/// Which backend a store runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

/// How a store is opened.
#[derive(Debug, Clone, Copy)]
pub struct OpenOptions {
    /// Reader connections on SQLite; the whole pool on PostgreSQL.
    pub connections: u32,
    /// How long a request waits for a connection before the database
    /// counts as unavailable.
    pub acquire_timeout: Duration,
}

impl Default for OpenOptions {
    fn default() -> Self {
        OpenOptions {
            connections: 4,
            acquire_timeout: Duration::from_secs(3),
        }
    }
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

impl Store {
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
        Ok(Store { inner })
    }

    pub fn backend(&self) -> Backend {
        match self.inner {
            Inner::Sqlite(_) => Backend::Sqlite,
            Inner::Postgres(_) => Backend::Postgres,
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
        on_backend!(self, s => s.ping().await)
    }

    /// Enqueues a job, honouring its Idempotency-Key (batched with
    /// concurrent submissions into one transaction).
    pub async fn insert_job(&self, job: NewJob, now: i64) -> Result<Insertion, StoreError> {
        on_backend!(self, s => s.insert_job(job, now).await)
    }

    pub async fn get_job(&self, id: &str) -> Result<Option<JobRow>, StoreError> {
        on_backend!(self, s => s.get_job(id).await)
    }

    /// The spec of a job as submitted.
    pub async fn get_spec(&self, id: &str) -> Result<Option<String>, StoreError> {
        on_backend!(self, s => s.get_spec(id).await)
    }

    /// The latest succeeded job with this spec hash.
    pub async fn find_succeeded(&self, spec_hash: &str) -> Result<Option<JobRow>, StoreError> {
        on_backend!(self, s => s.find_succeeded(spec_hash).await)
    }

    /// Jobs newest first, keyset-paginated on (created_at, id).
    pub async fn list_jobs(&self, query: &ListQuery) -> Result<Vec<JobRow>, StoreError> {
        on_backend!(self, s => s.list_jobs(query).await)
    }

    /// Cancels a queued or running job.
    pub async fn cancel_job(&self, id: &str, now: i64) -> Result<Cancellation, StoreError> {
        on_backend!(self, s => s.cancel_job(id, now).await)
    }

    /// Deletes a finished job with its result and checkpoint, and counts
    /// the deletion (see [`Store::deletions`]).
    pub async fn delete_job(&self, id: &str) -> Result<Deletion, StoreError> {
        on_backend!(self, s => s.delete_job(id).await)
    }

    /// How many jobs were ever deleted from this database, by any server:
    /// one indexed row, the version a cache of finished jobs is checked
    /// against (a finished job changes only by being deleted).
    pub async fn deletions(&self) -> Result<i64, StoreError> {
        on_backend!(self, s => s.deletions().await)
    }

    /// The result's encoding, size and hash, without the blob.
    pub async fn result_meta(
        &self,
        id: &str,
    ) -> Result<Option<(Encoding, i64, String)>, StoreError> {
        on_backend!(self, s => s.result_meta(id).await)
    }

    /// Bytes the result's blob takes as stored (compressed or not), read
    /// without the blob: what holding it to stream it out will cost.
    pub async fn result_stored_bytes(&self, id: &str) -> Result<Option<i64>, StoreError> {
        on_backend!(self, s => s.result_stored_bytes(id).await)
    }

    pub async fn result(&self, id: &str) -> Result<Option<StoredResult>, StoreError> {
        on_backend!(self, s => s.result(id).await)
    }

    /// Claims the oldest queued job for a new attempt leased until
    /// `lease_until`. The claiming UPDATE returns no spec (a driver would
    /// buffer a large one once more per row it returns): the spec is read
    /// beside it.
    pub async fn claim(&self, now: i64, lease_until: i64) -> Result<Option<Claimed>, StoreError> {
        on_backend!(self, s => s.claim(now, lease_until).await)
    }

    /// Renews the leases of running attempts (and, on PostgreSQL, this
    /// server's row among the live servers); returns, per attempt, whether
    /// it still holds its job.
    pub async fn heartbeat(
        &self,
        attempts: &[(&str, i64)],
        now: i64,
        lease_until: i64,
    ) -> Result<Vec<bool>, StoreError> {
        on_backend!(self, s => s.heartbeat(attempts, now, lease_until).await)
    }

    /// Requeues running jobs whose lease ran out, or whose server is no
    /// longer alive (PostgreSQL), or fails them once they used up
    /// `max_attempts`.
    pub async fn requeue_expired(
        &self,
        now: i64,
        max_attempts: u32,
        exhausted_problem: &str,
    ) -> Result<Expired, StoreError> {
        on_backend!(self, s => s.requeue_expired(now, max_attempts, exhausted_problem).await)
    }

    /// Writes progress and finished sweep points of running attempts, in
    /// one transaction; writes of attempts that lost their job are dropped.
    pub async fn record_progress(
        &self,
        points: &[PointRecord<'_>],
        progress: &[ProgressUpdate<'_>],
        now: i64,
    ) -> Result<(), StoreError> {
        on_backend!(self, s => s.record_progress(points, progress, now).await)
    }

    /// The saved points of a sweep, by index.
    pub async fn sweep_points(&self, id: &str) -> Result<Vec<(i64, String)>, StoreError> {
        on_backend!(self, s => s.sweep_points(id).await)
    }

    /// The attempt that computed each saved point of a sweep.
    pub async fn sweep_point_attempts(&self, id: &str) -> Result<Vec<(i64, i64)>, StoreError> {
        on_backend!(self, s => s.sweep_point_attempts(id).await)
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
        on_backend!(self, s => s.complete_succeeded(id, attempt, success, now).await)
    }

    /// Fails an attempt for good (an invalid spec, a failed computation).
    pub async fn complete_failed(
        &self,
        id: &str,
        attempt: i64,
        problem: &str,
        now: i64,
    ) -> Result<bool, StoreError> {
        on_backend!(self, s => s.complete_failed(id, attempt, problem, now).await)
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
        on_backend!(self, s => s.release_failed_attempt(id, attempt, max_attempts, problem, now).await)
    }

    /// Puts back an attempt interrupted by a shutdown without counting it.
    pub async fn requeue_interrupted(
        &self,
        id: &str,
        attempt: i64,
        now: i64,
    ) -> Result<bool, StoreError> {
        on_backend!(self, s => s.requeue_interrupted(id, attempt, now).await)
    }

    /// Enters this server among the database's live servers (PostgreSQL: a
    /// heartbeat row and a session lock that dies with the process; SQLite
    /// keeps a lock file instead, see [`crate::instance`]).
    pub async fn register_server(&self, now: i64, until: i64) -> Result<(), StoreError> {
        match &self.inner {
            Inner::Sqlite(_) => Err(StoreError::Unsupported("a table of live servers")),
            Inner::Postgres(s) => s.register_server(now, until).await,
        }
    }

    /// Leaves the live servers (at a clean shutdown).
    pub async fn deregister_server(&self) -> Result<(), StoreError> {
        match &self.inner {
            Inner::Sqlite(_) => Err(StoreError::Unsupported("a table of live servers")),
            Inner::Postgres(s) => s.deregister_server().await,
        }
    }

    /// Ids of the servers the database counts as alive now.
    pub async fn live_servers(&self, now: i64) -> Result<Vec<String>, StoreError> {
        match &self.inner {
            Inner::Sqlite(_) => Err(StoreError::Unsupported("a table of live servers")),
            Inner::Postgres(s) => s.live_servers(now).await,
        }
    }

    /// Sends payloads to every server listening on this database
    /// (PostgreSQL NOTIFY; a hint only, receivers also poll).
    pub async fn publish(&self, payloads: &[String]) -> Result<(), StoreError> {
        match &self.inner {
            Inner::Sqlite(_) => Err(StoreError::Unsupported("notifications")),
            Inner::Postgres(s) => s.publish(payloads).await,
        }
    }

    /// Starts listening for published payloads; the receiver also gets a
    /// [`Notice::Gap`] after every lost and restored connection.
    pub async fn listen(&self) -> Result<tokio::sync::mpsc::Receiver<Notice>, StoreError> {
        match &self.inner {
            Inner::Sqlite(_) => Err(StoreError::Unsupported("notifications")),
            Inner::Postgres(s) => s.listen().await,
        }
    }
}

#[cfg(test)]
mod tests;
