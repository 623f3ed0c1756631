//! Claims on PostgreSQL: one statement that picks queued tasks with
//! `FOR UPDATE SKIP LOCKED`, starts their attempts and their jobs, and
//! returns what the attempts need, so any number of claimers on any number
//! of servers never wait for each other; and the recovery of a claim whose
//! answer was lost.

use super::{PgStore, cancel_tasks};
use crate::store::rows::{ClaimedJob, ClaimedTask, job_kind};
use crate::store::{Claimed, JobStatus, StoreError, TaskClaimParams};
use chaoslab_worker::study::JobKind;
use sqlx::postgres::{PgConnection, PgRow};
use sqlx::{FromRow, Row};
use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::Ordering;

/// A row of the one-statement claim: a task with its job's fields.
#[derive(Debug)]
pub(super) struct ClaimedRow {
    job_id: String,
    task: i64,
    stage: i64,
    task_kind: String,
    first_unit: i64,
    unit_count: i64,
    attempts: i64,
    kind: JobKind,
    spec: Option<String>,
    limits: Option<String>,
    job_attempts: i64,
    job_started: bool,
    progress_total: i64,
    stage_state: Option<String>,
    steps_used: i64,
}

impl FromRow<'_, PgRow> for ClaimedRow {
    fn from_row(row: &PgRow) -> Result<Self, sqlx::Error> {
        Ok(ClaimedRow {
            job_id: row.try_get("job_id")?,
            task: row.try_get("task")?,
            stage: row.try_get("stage")?,
            task_kind: row.try_get("task_kind")?,
            first_unit: row.try_get("first_unit")?,
            unit_count: row.try_get("unit_count")?,
            attempts: row.try_get("attempts")?,
            kind: job_kind(row, "kind")?,
            spec: row.try_get("spec")?,
            limits: row.try_get("limits")?,
            job_attempts: row.try_get("job_attempts")?,
            job_started: row.try_get("job_started")?,
            progress_total: row.try_get("progress_total")?,
            stage_state: row.try_get("stage_state")?,
            steps_used: row.try_get("steps_used")?,
        })
    }
}

/// The claim's rows as claimed tasks (ordered by job): one shared spec per
/// job, one `started` event per job (on its first task).
pub(super) fn claimed_rows(rows: Vec<ClaimedRow>) -> Vec<Claimed> {
    let mut claimed: Vec<Claimed> = Vec::with_capacity(rows.len());
    for row in rows {
        let same_job = claimed.last().filter(|c| c.job_id == row.job_id);
        let (spec, job_started) = match same_job {
            Some(previous) => (previous.spec.clone(), false),
            None => (row.spec.map(Arc::new), row.job_started),
        };
        claimed.push(Claimed {
            job_id: row.job_id,
            kind: row.kind,
            spec,
            limits: row.limits,
            task: row.task,
            stage: row.stage,
            task_kind: row.task_kind,
            first: row.first_unit,
            count: row.unit_count,
            attempt: row.attempts,
            progress_total: row.progress_total,
            state: row.stage_state,
            job_attempts: row.job_attempts,
            job_started,
            steps_used: row.steps_used,
        });
    }
    claimed
}

impl PgStore {
    /// Claims queued tasks. A claim whose outcome is unknown (the
    /// connection failed, so the commit may or may not have happened) is
    /// remembered by its token, and the next call first looks for it: a
    /// claim that did commit is handed out then, with its lease still
    /// running, rather than left to expire.
    pub async fn claim(&self, request: &TaskClaimParams<'_>) -> Result<Vec<Claimed>, StoreError> {
        let pending: Vec<String> = self.unanswered_claims.lock().await.clone();
        if !pending.is_empty() {
            let found: Vec<ClaimedTask> = sqlx::query_as(
                "SELECT job_id, task, stage, kind, first_unit, unit_count, attempts FROM tasks \
                 WHERE claim_token = ANY($1) AND status = 'running' AND lease_expires_at >= $2",
            )
            .bind(&pending)
            .bind(request.now)
            .fetch_all(&self.pool)
            .await?;
            self.unanswered_claims.lock().await.clear();
            if !found.is_empty() {
                tracing::info!(
                    tasks = found.len(),
                    "found claims whose answer was lost; running them"
                );
                let mut tx = self.pool.begin().await?;
                let claimed = self
                    .claimed_with_jobs(&mut tx, found, request.known_jobs)
                    .await?;
                tx.commit().await?;
                return Ok(claimed);
            }
        }
        let token = uuid::Uuid::now_v7().simple().to_string();
        // One statement, so one round trip and one commit: pick the tasks
        // (the partial index of queued tasks, in claim order, skipping
        // those another claimer holds), start their attempts, start their
        // jobs, and read what the attempts need of the jobs. The CTEs see
        // one snapshot: the outer read of `jobs` gets the rows as before
        // `started` changed them, hence the COALESCE.
        //
        // Its plan must not depend on the statistics: every good plan
        // walks `tasks_queue` in order and stops at the limit, nested
        // loops by primary key. A generic plan (prepared statement) cannot
        // see the LIMIT, guesses a tenth of the queue and hash-joins the
        // picked tasks with a sequential scan of every task ever queued
        // (40 ms a claim at 10,000 tasks, growing with the table); a
        // custom plan on a table not analysed since a burst of submissions
        // (autovacuum's analyze comes a minute later) guesses 23 queued
        // rows, bitmap-scans all 10,000 and sorts them (120 ms). So it is
        // planned for each claim (under a millisecond) with the paths
        // that read the whole queue switched off, in its own transaction.
        let mut tx = match self.pool.begin().await {
            Ok(tx) => tx,
            Err(e) => return Err(e.into()),
        };
        let claim = async {
            sqlx::raw_sql(
                "SET LOCAL enable_seqscan = off; SET LOCAL enable_bitmapscan = off; \
                 SET LOCAL enable_hashjoin = off; SET LOCAL enable_mergejoin = off",
            )
            .execute(&mut *tx)
            .await?;
            let rows = sqlx::query_as::<_, ClaimedRow>(
            "WITH next AS ( \
                 SELECT t.job_id, t.task FROM tasks t JOIN jobs j ON j.id = t.job_id \
                 WHERE t.status = 'queued' AND j.status IN ('queued', 'running') \
                     AND NOT (t.job_id = ANY($6)) \
                 ORDER BY t.rank, t.job_created_at, t.job_id, t.task \
                 LIMIT $5 FOR UPDATE OF t SKIP LOCKED \
             ), claimed AS ( \
                 UPDATE tasks SET status = 'running', attempts = attempts + 1, started_at = $1, \
                     heartbeat_at = $1, lease_expires_at = $2, server_id = $3, worker = $4, \
                     claim_token = $7 \
                 FROM next WHERE tasks.job_id = next.job_id AND tasks.task = next.task \
                 RETURNING tasks.job_id, tasks.task, tasks.stage, tasks.kind, tasks.first_unit, \
                     tasks.unit_count, tasks.attempts \
             ), per_job AS ( \
                 SELECT job_id, MAX(attempts) AS attempt FROM claimed GROUP BY job_id \
             ), started AS ( \
                 UPDATE jobs SET status = 'running', started_at = COALESCE(started_at, $1), \
                     attempts = GREATEST(jobs.attempts, p.attempt) \
                 FROM per_job p \
                 WHERE jobs.id = p.job_id AND jobs.status IN ('queued', 'running') \
                     AND (jobs.status = 'queued' OR jobs.attempts < p.attempt) \
                 RETURNING jobs.id, jobs.attempts \
             ) \
             SELECT c.job_id, c.task, c.stage, c.kind AS task_kind, c.first_unit, c.unit_count, \
                 c.attempts, j.kind, CASE WHEN c.job_id = ANY($8) THEN NULL \
                 ELSE (SELECT p.chunk FROM job_spec_parts p WHERE p.job_id = c.job_id AND p.part = 0 \
                     AND NOT EXISTS (SELECT 1 FROM job_spec_parts q WHERE q.job_id = c.job_id AND q.part = 1)) END AS spec, j.limits, \
                 COALESCE(s.attempts, j.attempts) AS job_attempts, s.id IS NOT NULL AS job_started, \
                 j.progress_total, j.stage_state, j.steps_used \
             FROM claimed c JOIN jobs j ON j.id = c.job_id LEFT JOIN started s ON s.id = c.job_id \
             ORDER BY c.job_id, c.task",
        )
        .bind(request.now)
        .bind(request.lease_until)
        .bind(
            self.registered
                .load(Ordering::SeqCst)
                .then_some(&*self.server_id),
        )
        .bind(request.worker)
        .bind(request.limit.max(1) as i64)
        .bind(request.exclude_jobs)
        .bind(&token)
        .bind(request.known_jobs)
        .persistent(false)
        .fetch_all(&mut *tx)
        .await?;
            tx.commit().await?;
            Ok::<_, sqlx::Error>(rows)
        };
        let outcome = claim.await.map_err(StoreError::from).map(claimed_rows);
        match outcome {
            Ok(claimed) => Ok(claimed),
            Err(e) => {
                if e.is_unavailable() {
                    self.unanswered_claims.lock().await.push(token);
                }
                Err(e)
            }
        }
    }

    /// Claimed tasks found again after their answer was lost, with their
    /// jobs' fields (the claim had started the jobs); a task whose job
    /// finished meanwhile (cancelled) is stopped instead of handed out.
    pub(super) async fn claimed_with_jobs(
        &self,
        tx: &mut PgConnection,
        found: Vec<ClaimedTask>,
        known_jobs: &[&str],
    ) -> Result<Vec<Claimed>, StoreError> {
        let mut ids: Vec<&str> = found.iter().map(|t| t.job_id.as_str()).collect();
        ids.sort_unstable();
        ids.dedup();
        let jobs: Vec<ClaimedJob> = sqlx::query_as(
            "SELECT id, kind, CASE WHEN id = ANY($2) THEN NULL \
                 ELSE (SELECT p.chunk FROM job_spec_parts p WHERE p.job_id = jobs.id AND p.part = 0 \
                     AND NOT EXISTS (SELECT 1 FROM job_spec_parts q WHERE q.job_id = jobs.id AND q.part = 1)) END AS spec, limits, status, \
                 attempts, progress_total, stage_state, steps_used FROM jobs WHERE id = ANY($1)",
        )
        .bind(&ids)
        .bind(known_jobs)
        .fetch_all(&mut *tx)
        .await?;
        let mut claimed = Vec::with_capacity(found.len());
        let mut stale: Vec<&str> = Vec::new();
        let mut specs: HashMap<&str, Option<Arc<String>>> = HashMap::new();
        for t in &found {
            let Some(job) = jobs
                .iter()
                .find(|j| j.id == t.job_id)
                .filter(|j| matches!(j.status, JobStatus::Queued | JobStatus::Running))
            else {
                stale.push(&t.job_id);
                continue;
            };
            let spec = specs
                .entry(&job.id)
                .or_insert_with(|| job.spec.clone().map(Arc::new))
                .clone();
            claimed.push(t.with_job(job, spec, false));
        }
        if !stale.is_empty() {
            cancel_tasks(&mut *tx, &stale).await?;
        }
        Ok(claimed)
    }
}
