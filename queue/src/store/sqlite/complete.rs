//! Completions and progress on SQLite: finished units and progress in
//! multi-row statements of bounded size, and the completion of one task,
//! which may gather its stage, in one transaction of the writer.

use super::{BEGIN_IMMEDIATE, PROGRESS_CHUNK, Q, SqliteStore};
use crate::store::StageEndParams;
use crate::store::{
    BatchRecordParams, Completion, Gather, JobProgress, PointRecord, ProgressUpdate, StageInput,
    StoreError, TaskCompleteParams, TaskDone,
};
use sqlx::{QueryBuilder, Sqlite};

/// Marks a completed attempt's task done, if the attempt still holds it,
/// bound as [`Queries::finish_task`] binds it; the task's stage if it did.
pub(super) const FINISH_TASK: &str = "UPDATE tasks SET status = 'done', finished_at = $1, \
         lease_expires_at = NULL, units_done = unit_count, units_restored = $2, \
         units_computed = $3, wall_time_us = $4, worker = $5 \
     WHERE job_id = $6 AND task = $7 AND attempts = $8 AND status = 'running' \
         AND lease_expires_at >= $1 \
     RETURNING stage";

/// Counts a completed shard on its job (its worker, its steps, the job's
/// progress); the state the job's stage started from, the steps its
/// completed tasks took, and its progress.
pub(super) async fn count_shard(
    tx: &mut sqlx::SqliteConnection,
    job_id: &str,
    done: &TaskDone,
) -> Result<(Option<String>, i64, JobProgress), StoreError> {
    let (shard_workers, state): (Option<String>, Option<String>) =
        sqlx::query_as("SELECT shard_workers, stage_state FROM jobs WHERE id = ?")
            .bind(job_id)
            .fetch_one(&mut *tx)
            .await?;
    let (steps_used, attempts, progress_done, total): (i64, i64, i64, i64) = sqlx::query_as(
        "UPDATE jobs SET shards_done = shards_done + 1, shard_workers = ?1, progress_done = \
             (SELECT COALESCE(SUM(units_done), 0) FROM tasks WHERE job_id = ?2), \
             steps_used = steps_used + ?3 \
         WHERE id = ?2 RETURNING steps_used, attempts, progress_done, progress_total",
    )
    .bind(count_worker(shard_workers.as_deref(), &done.worker))
    .bind(job_id)
    .bind(done.steps)
    .fetch_one(&mut *tx)
    .await?;
    let progress = JobProgress {
        job_id: job_id.to_owned(),
        attempts,
        done: progress_done,
        total,
    };
    Ok((state, steps_used, progress))
}

/// Tasks of a job's stage not done yet.
pub(super) async fn stage_left(
    tx: &mut sqlx::SqliteConnection,
    job_id: &str,
    stage: i64,
) -> Result<i64, StoreError> {
    Ok(sqlx::query_scalar(
        "SELECT count(*) FROM tasks WHERE job_id = ? AND stage = ? AND status != 'done'",
    )
    .bind(job_id)
    .bind(stage)
    .fetch_one(&mut *tx)
    .await?)
}

/// Marks a job succeeded with its tasks' figures, as the end of a stage
/// does ([`Queries::end_stage`]): `$1` now, `$2` the job.
const SUCCEED_JOB: &str = "UPDATE jobs SET status = 'succeeded', finished_at = $1, \
         progress_done = progress_total, lease_expires_at = NULL, error = NULL, \
         wall_time_us = (SELECT SUM(wall_time_us) FROM tasks WHERE job_id = $2), \
         points_restored = (SELECT SUM(units_restored) FROM tasks WHERE job_id = $2), \
         points_computed = (SELECT SUM(units_computed) FROM tasks WHERE job_id = $2) \
     WHERE id = $2";

/// Adds one shard by `worker` to a job's `shard_workers` JSON.
pub(crate) fn count_worker(shard_workers: Option<&str>, worker: &str) -> String {
    let mut map: serde_json::Map<String, serde_json::Value> = shard_workers
        .and_then(|text| serde_json::from_str(text).ok())
        .unwrap_or_default();
    let n = map
        .get(worker)
        .and_then(serde_json::Value::as_i64)
        .unwrap_or(0);
    map.insert(worker.to_owned(), serde_json::Value::from(n + 1));
    serde_json::Value::Object(map).to_string()
}

/// Writes finished units; with `fenced_at`, only those of attempts that
/// hold their task then (a completion writes its own under its fence).
pub(super) async fn insert_units(
    tx: &mut sqlx::SqliteConnection,
    units: &[PointRecord<'_>],
    fenced_at: Option<i64>,
) -> Result<(), StoreError> {
    for chunk in units.chunks(PROGRESS_CHUNK) {
        let mut q = QueryBuilder::<Sqlite>::new(
            "INSERT INTO sweep_points (job_id, point_index, attempt, data) \
             SELECT v.column1, v.column3, v.column4, v.column5 FROM (",
        );
        q.push_values(chunk, |mut row, p| {
            row.push_bind(p.task.job_id)
                .push_bind(p.task.task)
                .push_bind(p.index)
                .push_bind(p.task.attempt)
                .push_bind(p.data);
        });
        q.push(") AS v");
        if let Some(now) = fenced_at {
            q.push(
                " JOIN tasks ON tasks.job_id = v.column1 AND tasks.task = v.column2 \
                 AND tasks.attempts = v.column4 AND tasks.status = 'running' \
                 AND tasks.lease_expires_at >= ",
            )
            .push_bind(now);
        }
        q.push(" WHERE true ON CONFLICT (job_id, point_index) DO NOTHING");
        q.build().execute(&mut *tx).await?;
    }
    Ok(())
}

impl SqliteStore {
    /// Progress, then each completion in a transaction of its own: on one
    /// machine's file a commit costs little (WAL, `synchronous = NORMAL`),
    /// and the completion keeps one path.
    pub async fn record_batch(
        &self,
        params: &BatchRecordParams<'_>,
    ) -> Result<(Vec<JobProgress>, Vec<bool>), StoreError> {
        let touched = self
            .record_progress(params.units, params.progress, params.now)
            .await?;
        let mut held = Vec::with_capacity(params.results.len());
        for (task, done) in params.results {
            let params = TaskCompleteParams {
                task: *task,
                done,
                units: 0..0,
                now: params.now,
            };
            let completion = self
                .complete_task(&params, &crate::store::ResultOnly)
                .await?;
            held.push(completion == Completion::Succeeded);
        }
        Ok((touched, held))
    }

    pub async fn record_progress(
        &self,
        units: &[PointRecord<'_>],
        progress: &[ProgressUpdate<'_>],
        now: i64,
    ) -> Result<Vec<JobProgress>, StoreError> {
        // One statement per kind and chunk: the writer is shared with
        // submissions, and every statement is a round trip to its thread.
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        insert_units(&mut tx, units, Some(now)).await?;
        for chunk in progress.chunks(PROGRESS_CHUNK) {
            let mut q =
                QueryBuilder::<Sqlite>::new("UPDATE tasks SET units_done = v.column4 FROM (");
            q.push_values(chunk, |mut row, u| {
                row.push_bind(u.task.job_id)
                    .push_bind(u.task.task)
                    .push_bind(u.task.attempt)
                    .push_bind(u.done);
            });
            q.push(
                ") AS v WHERE tasks.job_id = v.column1 AND tasks.task = v.column2 \
                 AND tasks.attempts = v.column3 AND tasks.status = 'running' \
                 AND tasks.lease_expires_at >= ",
            )
            .push_bind(now);
            q.build().execute(&mut *tx).await?;
        }
        let mut jobs: Vec<&str> = progress.iter().map(|u| u.task.job_id).collect();
        jobs.sort_unstable();
        jobs.dedup();
        let mut touched = Vec::new();
        for chunk in jobs.chunks(PROGRESS_CHUNK) {
            let mut q = QueryBuilder::<Sqlite>::new(
                "UPDATE jobs SET progress_done = \
                     (SELECT COALESCE(SUM(units_done), 0) FROM tasks WHERE tasks.job_id = jobs.id) \
                 WHERE status = 'running' AND id IN (",
            );
            let mut list = q.separated(", ");
            for job in chunk {
                list.push_bind(*job);
            }
            q.push(") RETURNING id, attempts, progress_done, progress_total");
            touched.extend(
                q.build_query_as::<JobProgress>()
                    .fetch_all(&mut *tx)
                    .await?,
            );
        }
        tx.commit().await?;
        Ok(touched)
    }

    pub async fn complete_task(
        &self,
        params: &TaskCompleteParams<'_>,
        gather: &impl Gather,
    ) -> Result<Completion, StoreError> {
        let mut tx = self.writer.begin_with(BEGIN_IMMEDIATE).await?;
        let finished = Q::finish_task(&mut tx, FINISH_TASK, params.task, params.done, params.now);
        let Some((stage,)) = finished.await? else {
            return Ok(Completion::Fenced);
        };
        insert_units(&mut tx, &params.done.records(params.task), None).await?;
        let (state, steps_used, progress) =
            count_shard(&mut tx, params.task.job_id, params.done).await?;
        if params.done.result.is_none() && stage_left(&mut tx, params.task.job_id, stage).await? > 0
        {
            tx.commit().await?;
            return Ok(Completion::Recorded {
                progress: Some(progress),
            });
        }
        let input = StageInput::of(stage, steps_used, state);
        let outcome = Q::stage_outcome(&mut tx, params, input, gather).await?;
        let end = StageEndParams {
            job_id: params.task.job_id,
            stage,
            now: params.now,
            succeed: SUCCEED_JOB,
            numbering: None,
        };
        let completion = Q::end_stage(&mut tx, &end, outcome).await?;
        tx.commit().await?;
        Ok(completion)
    }
}
