//! Completions and progress on PostgreSQL: the units, progress and
//! result-carrying completions of a batch in a few `UNNEST` statements, and
//! the completion of one task that may gather its stage, each statement in
//! the lock order every writer keeps (units, the task, then the job).

use super::{PgStore, Q};
use crate::store::StageEndParams;
use crate::store::{
    BatchRecordParams, Completion, Gather, JobProgress, PointRecord, ProgressUpdate, StageInput,
    StoreError, TaskCompleteParams, TaskDone, TaskRef,
};
use sqlx::postgres::PgConnection;

/// Writes finished units; with `fenced_at`, only those of attempts that
/// hold their task then.
pub(super) async fn insert_units(
    tx: &mut PgConnection,
    units: &[PointRecord<'_>],
    fenced_at: Option<i64>,
) -> Result<(), StoreError> {
    if units.is_empty() {
        return Ok(());
    }
    let ids: Vec<&str> = units.iter().map(|p| p.task.job_id).collect();
    let tasks: Vec<i64> = units.iter().map(|p| p.task.task).collect();
    let indexes: Vec<i64> = units.iter().map(|p| p.index).collect();
    let attempts: Vec<i64> = units.iter().map(|p| p.task.attempt).collect();
    let data: Vec<&str> = units.iter().map(|p| p.data).collect();
    let fence = if fenced_at.is_some() {
        "JOIN tasks ON tasks.job_id = v.id AND tasks.task = v.task AND tasks.attempts = v.attempt \
         AND tasks.status = 'running' AND tasks.lease_expires_at >= $6"
    } else {
        "WHERE $6::int8 IS NULL"
    };
    sqlx::query(sqlx::AssertSqlSafe(format!(
        "INSERT INTO sweep_points (job_id, point_index, attempt, data) \
         SELECT v.id, v.point_index, v.attempt, v.data \
         FROM UNNEST($1::text[], $2::int8[], $3::int8[], $4::int8[], $5::text[]) \
             AS v(id, task, point_index, attempt, data) {fence} \
         ON CONFLICT (job_id, point_index) DO NOTHING"
    )))
    .bind(&ids)
    .bind(&tasks)
    .bind(&indexes)
    .bind(&attempts)
    .bind(&data)
    .bind(fenced_at)
    .execute(&mut *tx)
    .await?;
    Ok(())
}

/// Writes the progress of running attempts (those that lost their task
/// write nothing); the progress of the jobs it moved.
pub(super) async fn record_progress(
    tx: &mut PgConnection,
    progress: &[ProgressUpdate<'_>],
    now: i64,
) -> Result<Vec<JobProgress>, StoreError> {
    if progress.is_empty() {
        return Ok(Vec::new());
    }
    let ids: Vec<&str> = progress.iter().map(|u| u.task.job_id).collect();
    let tasks: Vec<i64> = progress.iter().map(|u| u.task.task).collect();
    let attempts: Vec<i64> = progress.iter().map(|u| u.task.attempt).collect();
    let done: Vec<i64> = progress.iter().map(|u| u.done).collect();
    // The job's progress is the sum of its tasks': moved by each
    // task's change, read under the task's row lock (a sum over a
    // job's tasks on every write was quadratic in its shards).
    let deltas: Vec<(String, i64)> = sqlx::query_as(
        "WITH v AS ( \
                 SELECT * FROM UNNEST($1::text[], $2::int8[], $3::int8[], $4::int8[]) \
                     AS v(id, task, attempt, done) \
             ), old AS ( \
                 SELECT t.job_id, t.task, t.units_done, v.done FROM tasks t \
                 JOIN v ON t.job_id = v.id AND t.task = v.task AND t.attempts = v.attempt \
                 WHERE t.status = 'running' AND t.lease_expires_at >= $5 \
                 ORDER BY t.job_id, t.task FOR UPDATE OF t \
             ), moved AS ( \
                 UPDATE tasks SET units_done = old.done FROM old \
                 WHERE tasks.job_id = old.job_id AND tasks.task = old.task \
                 RETURNING tasks.job_id, old.done - old.units_done AS delta \
             ) \
             SELECT job_id, SUM(delta)::int8 FROM moved GROUP BY job_id",
    )
    .bind(&ids)
    .bind(&tasks)
    .bind(&attempts)
    .bind(&done)
    .bind(now)
    .fetch_all(&mut *tx)
    .await?;
    // Each job's row by a plain one-row UPDATE, in id order (as
    // every statement that locks several keeps them), and only
    // the jobs whose progress moved (a shard's first report, of
    // no unit done, moves none). One statement locking the rows
    // in a CTE and updating them in its outer scan deadlocked
    // against another writer's same statement on a sweep's one
    // row: the outer scan met an older version of the row that
    // the other, waiting on this transaction, held the tuple lock
    // of (PostgreSQL's log, 16 workers on one sweep: four in a
    // run, each a second of deadlock_timeout for the whole fleet).
    let mut moved: Vec<(String, i64)> = deltas
        .into_iter()
        .filter(|(_, delta)| *delta != 0)
        .collect();
    moved.sort_unstable();
    let mut touched: Vec<JobProgress> = Vec::with_capacity(moved.len());
    for (job, delta) in &moved {
        let row: Option<JobProgress> = sqlx::query_as(
            "UPDATE jobs SET progress_done = progress_done + $2 \
                 WHERE id = $1 AND status = 'running' \
                 RETURNING id, attempts, progress_done, progress_total",
        )
        .bind(job)
        .bind(delta)
        .fetch_optional(&mut *tx)
        .await?;
        touched.extend(row);
    }
    Ok(touched)
}

/// Completes attempts that produced their job's result, in a few
/// statements whatever their number; per attempt, whether it still held its
/// task (the rest write nothing). Each such task is the only one of its job
/// still running (a whole job, a swarm's finish), so no two of these
/// transactions wait on each other's job rows.
pub(super) async fn complete_results(
    tx: &mut PgConnection,
    results: &[(TaskRef<'_>, &TaskDone)],
    now: i64,
) -> Result<Vec<bool>, StoreError> {
    if results.is_empty() {
        return Ok(Vec::new());
    }
    let held = finish_result_tasks(tx, results, now).await?;
    let holds: Vec<bool> = results
        .iter()
        .map(|(t, _)| held.iter().any(|(j, n)| j == t.job_id && *n == t.task))
        .collect();
    let done: Vec<&(TaskRef<'_>, &TaskDone)> = results
        .iter()
        .zip(&holds)
        .filter_map(|(r, holds)| holds.then_some(r))
        .collect();
    if done.is_empty() {
        return Ok(holds);
    }
    let with_units = succeed_jobs(tx, &done, now).await?;
    insert_results(tx, &done).await?;
    if !with_units.is_empty() {
        sqlx::query("DELETE FROM sweep_points WHERE job_id = ANY($1)")
            .bind(&with_units)
            .execute(&mut *tx)
            .await?;
    }
    Ok(holds)
}

/// Marks done the tasks of the attempts that still hold them; those
/// tasks, (job, task).
pub(super) async fn finish_result_tasks(
    tx: &mut PgConnection,
    results: &[(TaskRef<'_>, &TaskDone)],
    now: i64,
) -> Result<Vec<(String, i64)>, StoreError> {
    let ids: Vec<&str> = results.iter().map(|(t, _)| t.job_id).collect();
    let tasks: Vec<i64> = results.iter().map(|(t, _)| t.task).collect();
    let attempts: Vec<i64> = results.iter().map(|(t, _)| t.attempt).collect();
    let restored: Vec<Option<i64>> = results.iter().map(|(_, d)| d.units_restored).collect();
    let computed: Vec<Option<i64>> = results.iter().map(|(_, d)| d.units_computed).collect();
    let walls: Vec<i64> = results.iter().map(|(_, d)| d.wall_time_us).collect();
    let workers: Vec<&str> = results.iter().map(|(_, d)| &*d.worker).collect();
    // Rows locked in (job, task) order, then the jobs' in id order, as
    // every statement that locks several does: no two wait in a cycle.
    Ok(sqlx::query_as(
        "WITH v AS ( \
             SELECT * FROM UNNEST($2::text[], $3::int8[], $4::int8[], $5::int8[], $6::int8[], \
                 $7::int8[], $8::text[]) AS v(id, task, attempt, restored, computed, wall, worker) \
         ), held AS ( \
             SELECT t.job_id, t.task FROM tasks t \
             JOIN v ON t.job_id = v.id AND t.task = v.task AND t.attempts = v.attempt \
             WHERE t.status = 'running' AND t.lease_expires_at >= $1 \
             ORDER BY t.job_id, t.task FOR UPDATE OF t \
         ) \
         UPDATE tasks SET status = 'done', finished_at = $1, lease_expires_at = NULL, \
             units_done = unit_count, units_restored = v.restored, units_computed = v.computed, \
             wall_time_us = v.wall, worker = v.worker \
         FROM held JOIN v ON v.id = held.job_id AND v.task = held.task \
         WHERE tasks.job_id = held.job_id AND tasks.task = held.task \
         RETURNING tasks.job_id, tasks.task",
    )
    .bind(now)
    .bind(&ids)
    .bind(&tasks)
    .bind(&attempts)
    .bind(&restored)
    .bind(&computed)
    .bind(&walls)
    .bind(&workers)
    .fetch_all(&mut *tx)
    .await?)
}

/// The jobs of completions that produced their result, succeeded with
/// their task's figures; those whose units are stored, to delete.
pub(super) async fn succeed_jobs(
    tx: &mut PgConnection,
    done: &[&(TaskRef<'_>, &TaskDone)],
    now: i64,
) -> Result<Vec<String>, StoreError> {
    let ids: Vec<&str> = done.iter().map(|(t, _)| t.job_id).collect();
    let workers: Vec<&str> = done.iter().map(|(_, d)| &*d.worker).collect();
    let steps: Vec<i64> = done.iter().map(|(_, d)| d.steps).collect();
    let walls: Vec<i64> = done.iter().map(|(_, d)| d.wall_time_us).collect();
    let restored: Vec<Option<i64>> = done.iter().map(|(_, d)| d.units_restored).collect();
    let computed: Vec<Option<i64>> = done.iter().map(|(_, d)| d.units_computed).collect();
    // The shard-worker counts as `count_worker` keeps them (a JSON object
    // of names to counts), here in jsonb so that no read comes first. A
    // job of one task (a simulation, an analysis, a sweep run whole) takes
    // its times and points from this task as it is; only a swarm's finish
    // sums the tasks before it (the CASE runs the subqueries for it alone).
    // The jobs whose units are stored come back, for the delete below.
    Ok(sqlx::query_scalar::<_, Option<String>>(
        "WITH locked AS (SELECT id FROM jobs WHERE id = ANY($2) ORDER BY id FOR NO KEY UPDATE) \
         UPDATE jobs SET status = 'succeeded', finished_at = $1, progress_done = progress_total, \
             lease_expires_at = NULL, error = NULL, shards_done = shards_done + 1, \
             steps_used = steps_used + v.steps, \
             shard_workers = (COALESCE(jobs.shard_workers, '{}')::jsonb || jsonb_build_object(v.worker, \
                 COALESCE((jobs.shard_workers::jsonb ->> v.worker)::int8, 0) + 1))::text, \
             wall_time_us = CASE WHEN jobs.shards_total = 1 THEN v.wall ELSE \
                 (SELECT SUM(wall_time_us)::int8 FROM tasks WHERE tasks.job_id = v.id) END, \
             points_restored = CASE WHEN jobs.shards_total = 1 THEN v.restored ELSE \
                 (SELECT SUM(units_restored)::int8 FROM tasks WHERE tasks.job_id = v.id) END, \
             points_computed = CASE WHEN jobs.shards_total = 1 THEN v.computed ELSE \
                 (SELECT SUM(units_computed)::int8 FROM tasks WHERE tasks.job_id = v.id) END \
         FROM UNNEST($2::text[], $3::text[], $4::int8[], $5::int8[], $6::int8[], $7::int8[]) \
             AS v(id, worker, steps, wall, restored, computed) \
         WHERE jobs.id = v.id AND jobs.id IN (SELECT id FROM locked) \
         RETURNING CASE WHEN jobs.kind IN ('sweep', 'optimize') THEN jobs.id END",
    )
    .bind(now)
    .bind(&ids)
    .bind(&workers)
    .bind(&steps)
    .bind(&walls)
    .bind(&restored)
    .bind(&computed)
    .fetch_all(&mut *tx)
    .await?
    .into_iter()
    .flatten()
    .collect())
}

/// The results of the completions that produced them.
pub(super) async fn insert_results(
    tx: &mut PgConnection,
    done: &[&(TaskRef<'_>, &TaskDone)],
) -> Result<(), StoreError> {
    let ids: Vec<&str> = done.iter().map(|(t, _)| t.job_id).collect();
    let mut encodings: Vec<&str> = Vec::with_capacity(done.len());
    let mut sizes: Vec<i64> = Vec::with_capacity(done.len());
    let mut hashes: Vec<&str> = Vec::with_capacity(done.len());
    let mut blobs: Vec<&[u8]> = Vec::with_capacity(done.len());
    for (_, d) in done {
        let Some(result) = &d.result else {
            return Err(StoreError::Corrupt(
                "a batched completion without its result".into(),
            ));
        };
        encodings.push(result.encoding.name());
        sizes.push(result.size);
        hashes.push(&result.sha256);
        blobs.push(&result.data);
    }
    sqlx::query(
        "INSERT INTO results (job_id, encoding, size, sha256, data) \
         SELECT * FROM UNNEST($1::text[], $2::text[], $3::int8[], $4::text[], $5::bytea[]) \
         ON CONFLICT (job_id) DO UPDATE SET encoding = excluded.encoding, size = excluded.size, \
             sha256 = excluded.sha256, data = excluded.data",
    )
    .bind(&ids)
    .bind(&encodings)
    .bind(&sizes)
    .bind(&hashes)
    .bind(&blobs)
    .execute(&mut *tx)
    .await?;
    Ok(())
}

/// Marks a completed attempt's task done, if the attempt still holds it,
/// bound as [`Queries::finish_task`] binds it: the task's stage, and the
/// units this completion adds to the job's progress (read under the task's
/// row lock).
pub(super) const FINISH_TASK: &str = "WITH old AS ( \
         SELECT units_done FROM tasks \
         WHERE job_id = $6 AND task = $7 AND attempts = $8 AND status = 'running' \
             AND lease_expires_at >= $1 FOR UPDATE \
     ) \
     UPDATE tasks SET status = 'done', finished_at = $1, lease_expires_at = NULL, \
         units_done = unit_count, units_restored = $2, units_computed = $3, \
         wall_time_us = $4, worker = $5 \
     FROM old \
     WHERE job_id = $6 AND task = $7 AND attempts = $8 AND status = 'running' \
         AND lease_expires_at >= $1 \
     RETURNING stage, unit_count - old.units_done";

/// A completed shard as its job's row counted it.
#[derive(Debug)]
pub(super) struct CountedShard {
    /// The state the job's stage started from.
    state: Option<String>,
    created_at: i64,
    shards_total: i64,
    /// Steps the job's completed tasks took, this one's included.
    steps_used: i64,
    /// Shards of the stage still to complete.
    left: i64,
    /// The job's progress with this shard counted.
    progress: JobProgress,
}

/// Counts a completed shard on its job's row, `moved` the units it adds to
/// the job's progress.
pub(super) async fn count_shard(
    tx: &mut PgConnection,
    job_id: &str,
    done: &TaskDone,
    moved: i64,
) -> Result<CountedShard, StoreError> {
    // The job's row lock makes the completions of one job take turns:
    // the last of a stage, whichever it is, sees every other one done.
    // NO KEY UPDATE, not UPDATE: the units just written hold a key-share
    // lock on the row (their foreign key), as do the other completions',
    // and two of those upgrading to FOR UPDATE would deadlock.
    // The job's row: its shard count, workers and steps, in one
    // statement that also takes the row's lock (the shard workers'
    // counts as `count_worker` keeps them, in jsonb, so that no read
    // comes first). `shards_total` counts every task inserted (the
    // first stage's with the job, each next stage's as the last shard
    // of the one before completes) and `shards_done` every fenced
    // completion, once per task; so, read under the row's lock, their
    // difference is the shards of this stage still to complete, with
    // no scan of the job's tasks (a count of them here was quadratic
    // in a sweep's shards: 0.9 ms a completion at 2,000). Not the
    // stage's last and no result: the commit need not wait for the
    // disk, and the job's row lock (which the job's other completions
    // queue on) goes at once. A crash of the database may lose it (the
    // shard runs again: no result depends on it yet); the durable
    // commit of the stage's last completion, later in the WAL, makes
    // every earlier one durable with it.
    let row: (Option<String>, i64, i64, i64, i64, String, i64, i64, i64) = sqlx::query_as(
        "UPDATE jobs SET shards_done = shards_done + 1, steps_used = steps_used + $2, \
             shard_workers = (COALESCE(shard_workers, '{}')::jsonb || jsonb_build_object($3::text, \
                 COALESCE((shard_workers::jsonb ->> $3::text)::int8, 0) + 1))::text, \
             progress_done = progress_done + $4 \
         WHERE id = $1 \
         RETURNING stage_state, created_at, shards_total, steps_used, shards_total - shards_done, \
             set_config('synchronous_commit', CASE WHEN $5 AND shards_total > shards_done THEN 'off' \
                 ELSE current_setting('synchronous_commit') END, true), \
             attempts, progress_done, progress_total",
    )
    .bind(job_id)
    .bind(done.steps)
    .bind(&*done.worker)
    .bind(moved)
    .bind(done.result.is_none())
    .fetch_one(&mut *tx)
    .await?;
    let (state, created_at, shards_total, steps_used, left, _commit, attempts, done, total) = row;
    Ok(CountedShard {
        state,
        created_at,
        shards_total,
        steps_used,
        left,
        progress: JobProgress {
            job_id: job_id.to_owned(),
            attempts,
            done,
            total,
        },
    })
}

/// Marks a job succeeded with its tasks' figures, as the end of a stage
/// does ([`Queries::end_stage`]): `$1` now, `$2` the job.
const SUCCEED_JOB: &str = "UPDATE jobs SET status = 'succeeded', finished_at = $1, \
         progress_done = progress_total, lease_expires_at = NULL, error = NULL, \
         wall_time_us = s.wall, points_restored = s.restored, points_computed = s.computed \
     FROM (SELECT SUM(wall_time_us)::int8 AS wall, SUM(units_restored)::int8 AS restored, \
               SUM(units_computed)::int8 AS computed FROM tasks WHERE job_id = $2) AS s \
     WHERE id = $2";

impl PgStore {
    pub async fn record_progress(
        &self,
        units: &[PointRecord<'_>],
        progress: &[ProgressUpdate<'_>],
        now: i64,
    ) -> Result<Vec<JobProgress>, StoreError> {
        let params = BatchRecordParams {
            units,
            progress,
            results: &[],
            now,
        };
        Ok(self.record_batch(&params).await?.0)
    }

    pub async fn record_batch(
        &self,
        params: &BatchRecordParams<'_>,
    ) -> Result<(Vec<JobProgress>, Vec<bool>), StoreError> {
        let mut tx = self.pool.begin().await?;
        if params.results.is_empty() {
            // A commit lost with a crash of the database costs recomputed
            // units at most (the fence holds either way): no need to wait
            // for the WAL to reach the disk. A completion does wait.
            sqlx::query("SET LOCAL synchronous_commit = off")
                .execute(&mut *tx)
                .await?;
        }
        insert_units(&mut tx, params.units, Some(params.now)).await?;
        let touched = record_progress(&mut tx, params.progress, params.now).await?;
        let held = complete_results(&mut tx, params.results, params.now).await?;
        tx.commit().await?;
        Ok((touched, held))
    }

    pub async fn complete_task(
        &self,
        params: &TaskCompleteParams<'_>,
        gather: &impl Gather,
    ) -> Result<Completion, StoreError> {
        let mut tx = self.pool.begin().await?;
        // The units first, then the task's row: the progress writer may be
        // inserting some of the same units (a shard's last point, say) and
        // then updating this task's row, so the other order deadlocks
        // (each waits for the other's transaction, until PostgreSQL's
        // deadlock_timeout breaks it a second later). A fenced attempt's
        // units go with the rollback below.
        insert_units(&mut tx, &params.done.records(params.task), None).await?;
        let finished = Q::finish_task(&mut tx, FINISH_TASK, params.task, params.done, params.now);
        let Some((stage, moved)) = finished.await? else {
            tx.rollback().await?;
            return Ok(Completion::Fenced);
        };
        let shard = count_shard(&mut tx, params.task.job_id, params.done, moved).await?;
        if params.done.result.is_none() && shard.left > 0 {
            tx.commit().await?;
            return Ok(Completion::Recorded {
                progress: Some(shard.progress),
            });
        }
        let input = StageInput::of(stage, shard.steps_used, shard.state.clone());
        let outcome = Q::stage_outcome(&mut tx, params, input, gather).await?;
        let end = StageEndParams {
            job_id: params.task.job_id,
            stage,
            now: params.now,
            succeed: SUCCEED_JOB,
            numbering: Some((shard.created_at, shard.shards_total)),
        };
        let completion = Q::end_stage(&mut tx, &end, outcome).await?;
        tx.commit().await?;
        Ok(completion)
    }
}
