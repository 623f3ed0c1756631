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
use super::{
    Cancellation, Claimed, Deletion, Encoding, Expired, Insertion, JobRow, JobStatus, ListQuery,
    NewJob, Notice, OpenOptions, PointRecord, ProgressUpdate, Release, StoreError, StoredResult,
    Success, job_columns,
};
use sqlx::postgres::{PgConnectOptions, PgConnection, PgPool, PgPoolOptions};
use sqlx::{Connection, FromRow, Postgres, QueryBuilder, Row};
use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use tokio::sync::{Mutex, mpsc};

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
}

/// Live servers, by id: rows not expired whose lock is held, or was not
/// taken since the database started (a restarted PostgreSQL holds no lock
/// yet, and its servers are not dead for that).
const DEAD_SERVERS: &str = "SELECT s.id FROM servers s WHERE s.expires_at < $1 \
     OR (s.locked_at > pg_postmaster_start_time() AND NOT EXISTS ( \
         SELECT 1 FROM pg_locks l WHERE l.locktype = 'advisory' AND l.granted \
         AND l.database = (SELECT oid FROM pg_database WHERE datname = current_database()) \
         AND l.classid = 1667787874::oid AND l.objid = s.lock_key::oid AND l.objsubid = 2))";

/// The jobs that carry these Idempotency-Keys, by key.
async fn jobs_by_key(
    tx: &mut PgConnection,
    keys: &[&str],
) -> Result<HashMap<String, JobRow>, StoreError> {
    let mut found = HashMap::new();
    if keys.is_empty() {
        return Ok(found);
    }
    let rows = sqlx::query(concat!(
        "SELECT idempotency_key, ",
        job_columns!(),
        " FROM jobs WHERE idempotency_key = ANY($1)"
    ))
    .bind(keys)
    .fetch_all(&mut *tx)
    .await?;
    for row in rows {
        let key: String = row.try_get("idempotency_key")?;
        found.insert(key, JobRow::from_row(&row)?);
    }
    Ok(found)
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
        let kinds: Vec<&str> = rows.iter().map(|r| r.job.kind).collect();
        let specs: Vec<&str> = rows.iter().map(|r| r.job.spec.as_str()).collect();
        let hashes: Vec<&str> = rows.iter().map(|r| r.job.spec_hash.as_str()).collect();
        let keys: Vec<Option<&str>> = rows
            .iter()
            .map(|r| r.job.idempotency_key.as_deref())
            .collect();
        let totals: Vec<i64> = rows.iter().map(|r| r.job.progress_total).collect();
        let created: Vec<i64> = rows.iter().map(|r| r.now).collect();
        // Another server may have committed one of the keys since the
        // look-up: that row wins, and its request replays it below.
        let returned: Vec<JobRow> = sqlx::query_as(concat!(
            "INSERT INTO jobs (id, kind, status, spec, spec_hash, idempotency_key, progress_total, created_at) \
             SELECT id, kind, 'queued', spec, spec_hash, key, total, created \
             FROM UNNEST($1::text[], $2::text[], $3::text[], $4::text[], $5::text[], $6::int8[], $7::int8[]) \
                 AS v(id, kind, spec, spec_hash, key, total, created) \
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
        .fetch_all(&mut *tx)
        .await?;
        for row in returned {
            inserted.insert(row.id.clone(), row);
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
    /// Connects and migrates the database.
    pub async fn open(options: PgConnectOptions, open: OpenOptions) -> Result<PgStore, StoreError> {
        let options = options.application_name("chaoslab");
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
        sqlx::migrate!("../migrations/postgres").run(&pool).await?;
        let (inserts, rx) = mpsc::channel(4 * batch::INSERT_BATCH);
        let batch_pool = pool.clone();
        tokio::spawn(batch::run_inserts(rx, move |requests| {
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
        })
    }

    /// This process's server id.
    pub fn server_id(&self) -> &str {
        &self.server_id
    }

    pub async fn close(&self) {
        if let Some(mut registration) = self.registration.lock().await.take()
            && let Some(connection) = registration.connection.take()
        {
            let _ = connection.close().await;
        }
        self.pool.close().await;
    }

    pub async fn ping(&self) -> Result<(), StoreError> {
        sqlx::query("SELECT 1").execute(&self.pool).await?;
        Ok(())
    }

    pub async fn insert_job(&self, job: NewJob, now: i64) -> Result<Insertion, StoreError> {
        batch::submit(&self.inserts, job, now).await
    }

    pub async fn get_job(&self, id: &str) -> Result<Option<JobRow>, StoreError> {
        Ok(sqlx::query_as(concat!(
            "SELECT ",
            job_columns!(),
            " FROM jobs WHERE id = $1"
        ))
        .bind(id)
        .fetch_optional(&self.pool)
        .await?)
    }

    pub async fn get_spec(&self, id: &str) -> Result<Option<String>, StoreError> {
        Ok(sqlx::query_scalar("SELECT spec FROM jobs WHERE id = $1")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?)
    }

    pub async fn find_succeeded(&self, spec_hash: &str) -> Result<Option<JobRow>, StoreError> {
        Ok(sqlx::query_as(concat!(
            "SELECT ",
            job_columns!(),
            " FROM jobs WHERE spec_hash = $1 AND status = 'succeeded' ORDER BY finished_at DESC, id DESC LIMIT 1"
        ))
        .bind(spec_hash)
        .fetch_optional(&self.pool)
        .await?)
    }

    pub async fn list_jobs(&self, query: &ListQuery) -> Result<Vec<JobRow>, StoreError> {
        let (created_at, id) = query.before.clone().unwrap_or((i64::MAX, String::new()));
        let mut q = QueryBuilder::<Postgres>::new(concat!(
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
        Ok(q.build_query_as::<JobRow>().fetch_all(&self.pool).await?)
    }

    pub async fn cancel_job(&self, id: &str, now: i64) -> Result<Cancellation, StoreError> {
        let cancelled: Option<JobRow> = sqlx::query_as(concat!(
            "UPDATE jobs SET status = 'cancelled', finished_at = $1, lease_expires_at = NULL \
             WHERE id = $2 AND status IN ('queued', 'running') RETURNING ",
            job_columns!()
        ))
        .bind(now)
        .bind(id)
        .fetch_optional(&self.pool)
        .await?;
        if let Some(row) = cancelled {
            return Ok(Cancellation::Cancelled(row));
        }
        // Not queued or running when the update looked: whatever it is now
        // is final (a finished job never goes back).
        Ok(match self.get_job(id).await? {
            None => Cancellation::NotFound,
            Some(row) if row.status == JobStatus::Cancelled => Cancellation::Cancelled(row),
            Some(row) => Cancellation::Finished(row),
        })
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
        let exists: Option<i32> = sqlx::query_scalar("SELECT 1 FROM jobs WHERE id = $1")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?;
        Ok(if exists.is_some() {
            Deletion::NotFinished
        } else {
            Deletion::NotFound
        })
    }

    pub async fn deletions(&self) -> Result<i64, StoreError> {
        Ok(
            sqlx::query_scalar("SELECT value FROM counters WHERE name = 'deletions'")
                .fetch_one(&self.pool)
                .await?,
        )
    }

    pub async fn result_meta(
        &self,
        id: &str,
    ) -> Result<Option<(Encoding, i64, String)>, StoreError> {
        Ok(
            sqlx::query_as("SELECT encoding, size, sha256 FROM results WHERE job_id = $1")
                .bind(id)
                .fetch_optional(&self.pool)
                .await?,
        )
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

    pub async fn result(&self, id: &str) -> Result<Option<StoredResult>, StoreError> {
        Ok(
            sqlx::query_as("SELECT encoding, size, sha256, data FROM results WHERE job_id = $1")
                .bind(id)
                .fetch_optional(&self.pool)
                .await?,
        )
    }

    /// Claims the oldest queued job. A claim whose outcome is unknown (the
    /// connection failed, so the commit may or may not have happened) is
    /// remembered by its token, and the next call first looks for it: a
    /// claim that did commit is handed out then, with its lease still
    /// running, rather than left to expire.
    pub async fn claim(&self, now: i64, lease_until: i64) -> Result<Option<Claimed>, StoreError> {
        let pending: Vec<String> = self.unanswered_claims.lock().await.clone();
        if !pending.is_empty() {
            let found = sqlx::query(
                "SELECT id, kind, spec, attempts, progress_total, claim_token FROM jobs \
                 WHERE claim_token = ANY($1) AND status = 'running' AND lease_expires_at >= $2 LIMIT 1",
            )
            .bind(&pending)
            .bind(now)
            .fetch_optional(&self.pool)
            .await?;
            let mut unanswered = self.unanswered_claims.lock().await;
            match found {
                Some(row) => {
                    let token: String = row.try_get("claim_token")?;
                    unanswered.retain(|t| *t != token);
                    let claimed = Claimed::from_row(&row)?;
                    tracing::info!(job = %claimed.id, "found a claim whose answer was lost; running it");
                    return Ok(Some(claimed));
                }
                // None of them committed (or their jobs moved on since).
                None => unanswered.clear(),
            }
        }
        let token = uuid::Uuid::now_v7().simple().to_string();
        let claimed = sqlx::query_as(
            "WITH next AS ( \
                 SELECT id FROM jobs WHERE status = 'queued' ORDER BY created_at, id \
                 LIMIT 1 FOR UPDATE SKIP LOCKED \
             ), claimed AS ( \
                 UPDATE jobs SET status = 'running', attempts = attempts + 1, started_at = $1, \
                     heartbeat_at = $1, lease_expires_at = $2, server_id = $3, claim_token = $4 \
                 FROM next WHERE jobs.id = next.id \
                 RETURNING jobs.id, jobs.kind, jobs.attempts, jobs.progress_total \
             ) \
             SELECT claimed.id, claimed.kind, jobs.spec, claimed.attempts, claimed.progress_total \
             FROM claimed JOIN jobs ON jobs.id = claimed.id",
        )
        .bind(now)
        .bind(lease_until)
        .bind(
            self.registered
                .load(Ordering::SeqCst)
                .then_some(&*self.server_id),
        )
        .bind(&token)
        .fetch_optional(&self.pool)
        .await;
        match claimed {
            Ok(claimed) => Ok(claimed),
            Err(e) => {
                let e = StoreError::from(e);
                if e.is_unavailable() {
                    self.unanswered_claims.lock().await.push(token);
                }
                Err(e)
            }
        }
    }

    pub async fn heartbeat(
        &self,
        attempts: &[(&str, i64)],
        now: i64,
        lease_until: i64,
    ) -> Result<Vec<bool>, StoreError> {
        self.beat_server(now, lease_until).await?;
        if attempts.is_empty() {
            return Ok(Vec::new());
        }
        let ids: Vec<&str> = attempts.iter().map(|(id, _)| *id).collect();
        let numbers: Vec<i64> = attempts.iter().map(|(_, a)| *a).collect();
        let renewed: Vec<(String, i64)> = sqlx::query_as(
            "UPDATE jobs SET heartbeat_at = $3, lease_expires_at = $4 \
             FROM UNNEST($1::text[], $2::int8[]) AS v(id, attempt) \
             WHERE jobs.id = v.id AND jobs.attempts = v.attempt AND jobs.status = 'running' \
                 AND jobs.lease_expires_at >= $3 \
             RETURNING jobs.id, jobs.attempts",
        )
        .bind(&ids)
        .bind(&numbers)
        .bind(now)
        .bind(lease_until)
        .fetch_all(&self.pool)
        .await?;
        Ok(attempts
            .iter()
            .map(|(id, attempt)| renewed.iter().any(|(i, a)| i == id && a == attempt))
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
        let failed: Vec<String> = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
            "UPDATE jobs SET status = 'failed', finished_at = $1, lease_expires_at = NULL, error = $3 \
             WHERE {orphaned} AND attempts >= $2 RETURNING id"
        )))
        .bind(now)
        .bind(i64::from(max_attempts))
        .bind(exhausted_problem)
        .fetch_all(&mut *tx)
        .await?;
        let requeued: Vec<String> = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
            "UPDATE jobs SET status = 'queued', started_at = NULL, lease_expires_at = NULL, server_id = NULL \
             WHERE {orphaned} RETURNING id"
        )))
        .bind(now)
        .fetch_all(&mut *tx)
        .await?;
        sqlx::query(sqlx::AssertSqlSafe(format!(
            "DELETE FROM servers WHERE id IN ({DEAD_SERVERS})"
        )))
        .bind(now)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(Expired { requeued, failed })
    }

    pub async fn record_progress(
        &self,
        points: &[PointRecord<'_>],
        progress: &[ProgressUpdate<'_>],
        now: i64,
    ) -> Result<(), StoreError> {
        let mut tx = self.pool.begin().await?;
        if !points.is_empty() {
            let ids: Vec<&str> = points.iter().map(|p| p.job_id).collect();
            let indexes: Vec<i64> = points.iter().map(|p| p.index).collect();
            let attempts: Vec<i64> = points.iter().map(|p| p.attempt).collect();
            let data: Vec<&str> = points.iter().map(|p| p.data).collect();
            sqlx::query(
                "INSERT INTO sweep_points (job_id, point_index, attempt, data) \
                 SELECT v.id, v.point_index, v.attempt, v.data \
                 FROM UNNEST($1::text[], $2::int8[], $3::int8[], $4::text[]) AS v(id, point_index, attempt, data) \
                 JOIN jobs ON jobs.id = v.id AND jobs.attempts = v.attempt AND jobs.status = 'running' \
                     AND jobs.lease_expires_at >= $5 \
                 ON CONFLICT (job_id, point_index) DO NOTHING",
            )
            .bind(&ids)
            .bind(&indexes)
            .bind(&attempts)
            .bind(&data)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        }
        if !progress.is_empty() {
            let ids: Vec<&str> = progress.iter().map(|u| u.job_id).collect();
            let attempts: Vec<i64> = progress.iter().map(|u| u.attempt).collect();
            let done: Vec<i64> = progress.iter().map(|u| u.done).collect();
            let total: Vec<i64> = progress.iter().map(|u| u.total).collect();
            sqlx::query(
                "UPDATE jobs SET progress_done = v.done, progress_total = v.total \
                 FROM UNNEST($1::text[], $2::int8[], $3::int8[], $4::int8[]) AS v(id, attempt, done, total) \
                 WHERE jobs.id = v.id AND jobs.attempts = v.attempt AND jobs.status = 'running' \
                     AND jobs.lease_expires_at >= $5",
            )
            .bind(&ids)
            .bind(&attempts)
            .bind(&done)
            .bind(&total)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(())
    }

    pub async fn sweep_points(&self, id: &str) -> Result<Vec<(i64, String)>, StoreError> {
        Ok(sqlx::query_as(
            "SELECT point_index, data FROM sweep_points WHERE job_id = $1 ORDER BY point_index",
        )
        .bind(id)
        .fetch_all(&self.pool)
        .await?)
    }

    pub async fn sweep_point_attempts(&self, id: &str) -> Result<Vec<(i64, i64)>, StoreError> {
        Ok(sqlx::query_as(
            "SELECT point_index, attempt FROM sweep_points WHERE job_id = $1 ORDER BY point_index",
        )
        .bind(id)
        .fetch_all(&self.pool)
        .await?)
    }

    pub async fn complete_succeeded(
        &self,
        id: &str,
        attempt: i64,
        success: &Success,
        now: i64,
    ) -> Result<bool, StoreError> {
        let mut tx = self.pool.begin().await?;
        let n = sqlx::query(
            "UPDATE jobs SET status = 'succeeded', finished_at = $1, progress_done = progress_total, \
                 lease_expires_at = NULL, error = NULL, wall_time_us = $2, points_restored = $3, points_computed = $4 \
             WHERE id = $5 AND attempts = $6 AND status = 'running' AND lease_expires_at >= $1",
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
                "INSERT INTO results (job_id, encoding, size, sha256, data) VALUES ($1, $2, $3, $4, $5) \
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
                sqlx::query("DELETE FROM sweep_points WHERE job_id = $1")
                    .bind(id)
                    .execute(&mut *tx)
                    .await?;
            }
        }
        tx.commit().await?;
        Ok(n == 1)
    }

    pub async fn complete_failed(
        &self,
        id: &str,
        attempt: i64,
        problem: &str,
        now: i64,
    ) -> Result<bool, StoreError> {
        let n = sqlx::query(
            "UPDATE jobs SET status = 'failed', finished_at = $1, lease_expires_at = NULL, error = $2 \
             WHERE id = $3 AND attempts = $4 AND status = 'running' AND lease_expires_at >= $1",
        )
        .bind(now)
        .bind(problem)
        .bind(id)
        .bind(attempt)
        .execute(&self.pool)
        .await?
        .rows_affected();
        Ok(n == 1)
    }

    pub async fn release_failed_attempt(
        &self,
        id: &str,
        attempt: i64,
        max_attempts: u32,
        problem: &str,
        now: i64,
    ) -> Result<Release, StoreError> {
        let status: Option<JobStatus> = sqlx::query_scalar(
            "UPDATE jobs SET \
                 status = CASE WHEN attempts >= $1 THEN 'failed' ELSE 'queued' END, \
                 finished_at = CASE WHEN attempts >= $1 THEN $2 ELSE NULL END, \
                 error = CASE WHEN attempts >= $1 THEN $3 ELSE NULL END, \
                 started_at = CASE WHEN attempts >= $1 THEN started_at ELSE NULL END, \
                 lease_expires_at = NULL, server_id = NULL \
             WHERE id = $4 AND attempts = $5 AND status = 'running' AND lease_expires_at >= $2 \
             RETURNING status",
        )
        .bind(i64::from(max_attempts))
        .bind(now)
        .bind(problem)
        .bind(id)
        .bind(attempt)
        .fetch_optional(&self.pool)
        .await?;
        Ok(match status {
            Some(JobStatus::Queued) => Release::Requeued,
            Some(_) => Release::Failed,
            None => Release::Stale,
        })
    }

    pub async fn requeue_interrupted(
        &self,
        id: &str,
        attempt: i64,
        now: i64,
    ) -> Result<bool, StoreError> {
        let n = sqlx::query(
            "UPDATE jobs SET status = 'queued', attempts = attempts - 1, started_at = NULL, \
                 lease_expires_at = NULL, server_id = NULL \
             WHERE id = $1 AND attempts = $2 AND status = 'running' AND lease_expires_at >= $3",
        )
        .bind(id)
        .bind(attempt)
        .bind(now)
        .execute(&self.pool)
        .await?
        .rows_affected();
        Ok(n == 1)
    }

    /// Enters this server in `servers` and takes its session lock on a
    /// connection of its own (kept outside the pool, so it lives exactly as
    /// long as this process or the connection does).
    pub async fn register_server(&self, now: i64, until: i64) -> Result<(), StoreError> {
        let lock_key: i32 = sqlx::query_scalar(
            "INSERT INTO servers (id, started_at, heartbeat_at, expires_at) VALUES ($1, $2, $2, $3) \
             ON CONFLICT (id) DO UPDATE SET heartbeat_at = $2, expires_at = $3 RETURNING lock_key",
        )
        .bind(&*self.server_id)
        .bind(now)
        .bind(until)
        .fetch_one(&self.pool)
        .await?;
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
    async fn beat_server(&self, now: i64, until: i64) -> Result<(), StoreError> {
        let mut guard = self.registration.lock().await;
        let Some(registration) = guard.as_mut() else {
            return Ok(());
        };
        let lock_key: i32 = sqlx::query_scalar(
            "INSERT INTO servers (id, started_at, heartbeat_at, expires_at) VALUES ($1, $2, $2, $3) \
             ON CONFLICT (id) DO UPDATE SET heartbeat_at = $2, expires_at = $3 RETURNING lock_key",
        )
        .bind(&*self.server_id)
        .bind(now)
        .bind(until)
        .fetch_one(&self.pool)
        .await?;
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
        sqlx::query("DELETE FROM servers WHERE id = $1")
            .bind(&*self.server_id)
            .execute(&self.pool)
            .await?;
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

    pub async fn publish(&self, payloads: &[String]) -> Result<(), StoreError> {
        notify::publish(&self.pool, payloads).await
    }

    pub async fn listen(&self) -> Result<mpsc::Receiver<Notice>, StoreError> {
        notify::listen((*self.options).clone()).await
    }
}
