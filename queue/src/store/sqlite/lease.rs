//! Leases and the live servers on SQLite: heartbeats renew the leases of
//! attempts and the server's row, and any server requeues what the leases
//! that ran out held (the write lock keeps two from doing it at once).

use super::{BEGIN_IMMEDIATE, Q, SqliteStore};
use crate::store::{
    Expired, FINISHED_JOBS_PER_SWEEP, ServerInfo, StoreError, TaskHeartbeatParams, WorkerRow,
};

/// A row of `servers` as [`SqliteStore::workers`] reads it.
pub(crate) type ServerRow = crate::store::ServerRow;

impl SqliteStore {
    pub async fn heartbeat(
        &self,
        params: &TaskHeartbeatParams<'_>,
    ) -> Result<Vec<bool>, StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let mut held = Vec::with_capacity(params.tasks.len());
        for t in params.tasks {
            let n = sqlx::query(
                "UPDATE tasks SET heartbeat_at = ?1, lease_expires_at = ?2 \
                 WHERE job_id = ?3 AND task = ?4 AND attempts = ?5 AND status = 'running' \
                     AND lease_expires_at >= ?1",
            )
            .bind(params.now)
            .bind(params.lease_until)
            .bind(t.job_id)
            .bind(t.task)
            .bind(t.attempt)
            .execute(&mut *tx)
            .await?
            .rows_affected();
            held.push(n == 1);
        }
        sqlx::query(
            "UPDATE servers SET heartbeat_at = ?1, expires_at = ?2, units_done = ?3 WHERE id = ?4",
        )
        .bind(params.now)
        .bind(params.lease_until)
        .bind(params.units_done)
        .bind(&*self.server_id)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(held)
    }

    /// Requeues running tasks whose lease ran out (their process died), or
    /// fails their jobs once they used up `max_attempts`.
    pub async fn drop_finished_tasks(&self, before: i64) -> Result<u64, StoreError> {
        Q::drop_finished_tasks(&self.writer, before, FINISHED_JOBS_PER_SWEEP).await
    }

    pub async fn requeue_expired(
        &self,
        now: i64,
        max_attempts: u32,
        exhausted_problem: &str,
    ) -> Result<Expired, StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let failed: Vec<String> = sqlx::query_scalar(
            "UPDATE jobs SET status = 'failed', finished_at = ?1, lease_expires_at = NULL, error = ?3 \
             WHERE status = 'running' AND id IN (SELECT job_id FROM tasks \
                 WHERE status = 'running' AND lease_expires_at < ?1 AND attempts >= ?2) \
             RETURNING id",
        )
        .bind(now)
        .bind(i64::from(max_attempts))
        .bind(exhausted_problem)
        .fetch_all(&mut *tx)
        .await?;
        for id in &failed {
            Q::cancel_tasks(&mut tx, id).await?;
        }
        let requeued_tasks: Vec<(String, i64)> = sqlx::query_as(
            "UPDATE tasks SET status = 'queued', started_at = NULL, lease_expires_at = NULL, \
                 server_id = NULL \
             WHERE status = 'running' AND lease_expires_at < ? RETURNING job_id, task",
        )
        .bind(now)
        .fetch_all(&mut *tx)
        .await?;
        let mut requeued = Vec::new();
        let mut jobs: Vec<&str> = requeued_tasks.iter().map(|(j, _)| j.as_str()).collect();
        jobs.sort_unstable();
        jobs.dedup();
        for job in jobs {
            if Q::requeue_idle_job(&mut tx, job).await? {
                requeued.push(job.to_owned());
            }
        }
        tx.commit().await?;
        Ok(Expired {
            requeued_tasks,
            requeued,
            failed,
        })
    }

    pub async fn register_server(
        &self,
        info: &ServerInfo,
        now: i64,
        until: i64,
    ) -> Result<(), StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        sqlx::query(
            "INSERT INTO servers (id, started_at, heartbeat_at, expires_at, role, name, host, pid, threads) \
             VALUES (?1, ?2, ?2, ?3, ?4, ?5, ?6, ?7, ?8) \
             ON CONFLICT (id) DO UPDATE SET heartbeat_at = ?2, expires_at = ?3",
        )
        .bind(&*self.server_id)
        .bind(now)
        .bind(until)
        .bind(info.role)
        .bind(&info.name)
        .bind(&info.host)
        .bind(info.pid)
        .bind(info.threads)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(())
    }

    pub async fn deregister_server(&self) -> Result<(), StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        Q::delete_server(&mut *tx, &self.server_id).await?;
        tx.commit().await?;
        Ok(())
    }

    pub async fn live_servers(&self, now: i64) -> Result<Vec<String>, StoreError> {
        Ok(
            sqlx::query_scalar("SELECT id FROM servers WHERE expires_at >= ? ORDER BY id")
                .bind(now)
                .fetch_all(&self.reader)
                .await?,
        )
    }

    pub async fn workers(&self, now: i64) -> Result<Vec<WorkerRow>, StoreError> {
        let servers: Vec<ServerRow> = sqlx::query_as(
            "SELECT id, role, name, host, pid, threads, started_at, heartbeat_at, units_done \
             FROM servers WHERE expires_at >= ? AND threads > 0 ORDER BY name, id",
        )
        .bind(now)
        .fetch_all(&self.reader)
        .await?;
        Q::fleet(&self.reader, servers).await
    }
}
