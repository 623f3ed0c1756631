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
//!
//! The statements that read the same as SQLite's are not here but in
//! `store::shared`; what is here is PostgreSQL's own, a file per concern:
//! submissions (`insert`), claims (`claim`), completions and progress
//! (`complete`), leases and the reaper (`lease`), the live servers
//! (`servers`) and notifications (`notify`).

mod claim;
mod complete;
mod insert;
mod lease;
mod notify;
mod servers;

use super::batch::{self, InsertRequest};
use super::shared::{Queries, settled};
use super::{
    Cancellation, Clock, Deletion, Insertion, NewJob, Notice, NoticeChannel, OpenOptions,
    ServerInfo, StoreError,
};
use insert::insert_batch;
use sqlx::postgres::{PgConnectOptions, PgConnection, PgPool, PgPoolOptions};
use sqlx::{Connection, Postgres, Transaction};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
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
    /// The database's clock as this process reads it: at open, then with
    /// every renewal of its row among the live servers (`upsert_server`).
    clock: Clock,
}

/// Live servers, by id: rows not expired whose lock is held, or was not
/// taken since the database started (a restarted PostgreSQL holds no lock
/// yet, and its servers are not dead for that).
const DEAD_SERVERS: &str = "SELECT s.id FROM servers s WHERE s.expires_at < $1 \
     OR (s.locked_at > pg_postmaster_start_time() AND NOT EXISTS ( \
         SELECT 1 FROM pg_locks l WHERE l.locktype = 'advisory' AND l.granted \
         AND l.database = (SELECT oid FROM pg_database WHERE datname = current_database()) \
         AND l.classid = 1667787874::oid AND l.objid = s.lock_key::oid AND l.objsubid = 2))";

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

impl PgStore {
    #[cfg(test)]
    pub(crate) fn pool(&self) -> &PgPool {
        &self.pool
    }

    /// Now, in microseconds since the Unix epoch, on the database's clock.
    pub fn now(&self) -> i64 {
        self.clock.now()
    }

    /// The database's clock, in microseconds since the Unix epoch.
    async fn clock_timestamp(pool: &PgPool) -> Result<i64, StoreError> {
        Ok(
            sqlx::query_scalar("SELECT (extract(epoch FROM clock_timestamp()) * 1000000)::int8")
                .fetch_one(pool)
                .await?,
        )
    }

    /// Connects and migrates the database.
    pub async fn open(options: PgConnectOptions, open: OpenOptions) -> Result<PgStore, StoreError> {
        // A session left inside a transaction by a process that was cut
        // off or stopped between two statements keeps its row locks until
        // the database ends it: without this limit that is when TCP
        // notices (hours), and the reaper that requeues the process's
        // shards waits behind those locks all that time.
        let idle = open.idle_transaction.as_millis().max(1);
        // A statement is cancelled by the database once it has run as long
        // as the store gives a call (the client gives up then too, in
        // `Store::within`). And the database probes a silent client's
        // socket after 10 s (three probes 5 s apart), so that the session
        // of a process that vanished without closing it (a machine lost, a
        // cable cut) ends in a fraction of a minute with its locks, not
        // when the kernel's two-hour default notices. sqlx sets no client
        // keepalive of its own: the call deadline covers that direction.
        let statement = open.call_timeout.as_millis().max(1);
        let options = options.application_name("chaoslab").options([
            ("idle_in_transaction_session_timeout", format!("{idle}ms")),
            ("statement_timeout", format!("{statement}ms")),
            ("tcp_keepalives_idle", "10".to_owned()),
            ("tcp_keepalives_interval", "5".to_owned()),
            ("tcp_keepalives_count", "3".to_owned()),
        ]);
        // One connection first, on its own: a pool that cannot connect says
        // only that it timed out, this says why (refused, too many
        // connections, authentication).
        let first = PgConnection::connect_with(&options).await?;
        let _ = first.close().await;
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
        let clock = Clock::default();
        let sent = super::now_micros();
        let database = Self::clock_timestamp(&pool).await?;
        clock.observe(sent, database, super::now_micros());
        Ok(PgStore {
            pool,
            options: Arc::new(options),
            inserts,
            server_id: Arc::from(uuid::Uuid::now_v7().hyphenated().to_string()),
            registered: Arc::new(AtomicBool::new(false)),
            registration: Arc::new(Mutex::new(None)),
            unanswered_claims: Arc::new(Mutex::new(Vec::new())),
            info: Arc::new(Mutex::new(None)),
            clock,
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
