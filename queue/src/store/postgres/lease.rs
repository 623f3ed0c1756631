//! Leases on PostgreSQL: heartbeats renew the leases of many attempts in
//! one statement, and one reaper at a time (under an advisory lock)
//! requeues the tasks of expired leases and of dead servers; one sweeper
//! at a time (under another) deletes the tasks of long-finished jobs.

use super::{
    DEAD_SERVERS, LOCK_NAMESPACE, PgStore, Q, REAPER_LOCK, cancel_tasks, lock_tasks,
    requeue_idle_jobs,
};
use crate::store::{Expired, FINISHED_JOBS_PER_SWEEP, StoreError, TaskHeartbeatParams};

/// The second key of the lock of the sweep of finished jobs' tasks:
/// negative, since the servers' session locks take the positive keys of
/// the same namespace (their `lock_key`, a serial) and 0 is the reaper's.
const SWEEPER_LOCK: i32 = -1;

/// Takes chaoslab's advisory lock `key` for the rest of the transaction,
/// if no other session holds it; whether it did.
async fn lock_for_the_transaction(
    tx: &mut sqlx::PgConnection,
    key: i32,
) -> Result<bool, StoreError> {
    Ok(
        sqlx::query_scalar("SELECT pg_try_advisory_xact_lock($1, $2)")
            .bind(LOCK_NAMESPACE)
            .bind(key)
            .fetch_one(&mut *tx)
            .await?,
    )
}

impl PgStore {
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

    /// Under a lock of its own, so that one process at a time sweeps.
    pub async fn drop_finished_tasks(&self, before: i64) -> Result<u64, StoreError> {
        let mut tx = self.pool.begin().await?;
        if !lock_for_the_transaction(&mut tx, SWEEPER_LOCK).await? {
            return Ok(0);
        }
        let dropped = Q::drop_finished_tasks(&mut *tx, before, FINISHED_JOBS_PER_SWEEP).await?;
        tx.commit().await?;
        Ok(dropped)
    }

    pub async fn requeue_expired(
        &self,
        now: i64,
        max_attempts: u32,
        exhausted_problem: &str,
    ) -> Result<Expired, StoreError> {
        let mut tx = self.pool.begin().await?;
        if !lock_for_the_transaction(&mut tx, REAPER_LOCK).await? {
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
}
