//! Claims on SQLite: the tasks to claim picked in claim order and started
//! one by one, all under the write lock, which also keeps two servers on
//! one file from taking the same task.

use super::{BEGIN_IMMEDIATE, SqliteStore};
use crate::store::rows::{ClaimedJob, ClaimedTask};
use crate::store::{Claimed, JobStatus, StoreError, TaskClaimParams};
use sqlx::{QueryBuilder, Sqlite};
use std::sync::Arc;

impl SqliteStore {
    pub async fn claim(&self, request: &TaskClaimParams<'_>) -> Result<Vec<Claimed>, StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let mut q = QueryBuilder::<Sqlite>::new(
            "SELECT t.job_id, t.task FROM tasks t JOIN jobs j ON j.id = t.job_id \
             WHERE t.status = 'queued' AND j.status IN ('queued', 'running')",
        );
        if !request.exclude_jobs.is_empty() {
            q.push(" AND t.job_id NOT IN (");
            let mut list = q.separated(", ");
            for job in request.exclude_jobs {
                list.push_bind(*job);
            }
            q.push(")");
        }
        q.push(" ORDER BY t.rank, t.job_created_at, t.job_id, t.task LIMIT ")
            .push_bind(request.limit.max(1) as i64);
        let picked: Vec<(String, i64)> = q.build_query_as().fetch_all(&mut *tx).await?;
        let mut claimed = Vec::with_capacity(picked.len());
        let mut specs: Vec<(String, Arc<String>)> = Vec::new();
        for (job_id, task) in picked {
            let started: ClaimedTask = sqlx::query_as(
                "UPDATE tasks SET status = 'running', attempts = attempts + 1, started_at = ?1, \
                     heartbeat_at = ?1, lease_expires_at = ?2, server_id = ?3, worker = ?4 \
                 WHERE job_id = ?5 AND task = ?6 \
                 RETURNING job_id, task, stage, kind, first_unit, unit_count, attempts",
            )
            .bind(request.now)
            .bind(request.lease_until)
            .bind(&*self.server_id)
            .bind(request.worker)
            .bind(&job_id)
            .bind(task)
            .fetch_one(&mut *tx)
            .await?;
            let attempt = started.attempts;
            // No spec for a job the claimer knows, nor again for a job
            // already read in this claim (its tasks share one).
            let known = request.known_jobs.contains(&job_id.as_str())
                || specs.iter().any(|(id, _)| *id == job_id);
            let mut job: ClaimedJob = sqlx::query_as(
                "SELECT id, kind, CASE WHEN ?2 THEN NULL ELSE (SELECT p.chunk FROM job_spec_parts p WHERE p.job_id = jobs.id AND p.part = 0 \
                     AND NOT EXISTS (SELECT 1 FROM job_spec_parts q WHERE q.job_id = jobs.id AND q.part = 1)) END AS spec, \
                     limits, status, \
                     attempts, progress_total, stage_state, steps_used FROM jobs WHERE id = ?1",
            )
            .bind(&job_id)
            .bind(known)
            .fetch_one(&mut *tx)
            .await?;
            let spec = match job.spec.take() {
                Some(spec) => {
                    let spec = Arc::new(spec);
                    specs.push((job_id.clone(), spec.clone()));
                    Some(spec)
                }
                None => specs
                    .iter()
                    .find(|(id, _)| *id == job_id)
                    .map(|(_, spec)| spec.clone()),
            };
            let job_started = job.status == JobStatus::Queued || job.attempts < attempt;
            if job_started {
                sqlx::query(
                    "UPDATE jobs SET status = 'running', started_at = COALESCE(started_at, ?1), \
                         attempts = max(attempts, ?2) WHERE id = ?3",
                )
                .bind(request.now)
                .bind(attempt)
                .bind(&job_id)
                .execute(&mut *tx)
                .await?;
            }
            claimed.push(started.with_job(&job, spec, job_started));
        }
        tx.commit().await?;
        Ok(claimed)
    }
}
