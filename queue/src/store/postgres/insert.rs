//! Submissions on PostgreSQL: a batch of jobs and their first tasks in a
//! few `UNNEST` statements whatever the batch's size, with the keys that
//! another server committed meanwhile replayed rather than refused.

use crate::store::TaskInsertParams;
use crate::store::batch::{self, InsertRequest};
use crate::store::rows::{job_columns, keyed_jobs};
use crate::store::shared::InsertTasks;
use crate::store::spec_parts;
use crate::store::{Insertion, JobRow, StoreError};
use sqlx::Postgres;
use sqlx::postgres::{PgConnection, PgPool};
use std::collections::HashMap;

/// The jobs that carry these Idempotency-Keys, by key.
pub(super) async fn jobs_by_key(
    tx: &mut PgConnection,
    keys: &[&str],
) -> Result<HashMap<String, JobRow>, StoreError> {
    if keys.is_empty() {
        return Ok(HashMap::new());
    }
    let rows = sqlx::query(concat!(
        "SELECT idempotency_key, ",
        job_columns!(),
        " FROM jobs WHERE idempotency_key = ANY($1)"
    ))
    .bind(keys)
    .fetch_all(&mut *tx)
    .await?;
    keyed_jobs(rows)
}

pub(super) async fn insert_batch(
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
        let kinds: Vec<&str> = rows.iter().map(|r| r.job.kind.name()).collect();
        let hashes: Vec<&str> = rows.iter().map(|r| r.job.spec_hash.as_str()).collect();
        let keys: Vec<Option<&str>> = rows
            .iter()
            .map(|r| r.job.idempotency_key.as_deref())
            .collect();
        let totals: Vec<i64> = rows.iter().map(|r| r.job.progress_total).collect();
        let created: Vec<i64> = rows.iter().map(|r| r.now).collect();
        let shards: Vec<i64> = rows.iter().map(|r| r.job.tasks.len() as i64).collect();
        let limits: Vec<Option<&str>> = rows.iter().map(|r| r.job.limits.as_deref()).collect();
        let submitters: Vec<Option<&str>> =
            rows.iter().map(|r| r.job.submitted_by.as_deref()).collect();
        // Another server may have committed one of the keys since the
        // look-up: that row wins, and its request replays it below.
        let returned: Vec<JobRow> = sqlx::query_as(concat!(
            "INSERT INTO jobs (id, kind, status, spec_hash, idempotency_key, progress_total, created_at, shards_total, limits, submitted_by) \
             SELECT id, kind, 'queued', spec_hash, key, total, created, shards, limits, submitted_by \
             FROM UNNEST($1::text[], $2::text[], $3::text[], $4::text[], $5::int8[], $6::int8[], $7::int8[], $8::text[], $9::text[]) \
                 AS v(id, kind, spec_hash, key, total, created, shards, limits, submitted_by) \
             ON CONFLICT (idempotency_key) WHERE idempotency_key IS NOT NULL DO NOTHING \
             RETURNING ",
            job_columns!()
        ))
        .bind(&ids)
        .bind(&kinds)
        .bind(&hashes)
        .bind(&keys)
        .bind(&totals)
        .bind(&created)
        .bind(&shards)
        .bind(&limits)
        .bind(&submitters)
        .fetch_all(&mut *tx)
        .await?;
        for row in returned {
            inserted.insert(row.id.clone(), row);
        }
        // The specs of the jobs inserted (not of those another server's
        // commit of their key beat), in parts, a part's worth of text per
        // statement (see `spec_parts`).
        let specs = rows
            .iter()
            .filter(|r| inserted.contains_key(&r.job.id))
            .map(|r| (r.job.id.as_str(), r.job.spec.as_str()));
        for group in spec_parts::groups(specs) {
            let ids: Vec<&str> = group.iter().map(|p| p.job_id).collect();
            let numbers: Vec<i64> = group.iter().map(|p| p.part).collect();
            let chunks: Vec<&str> = group.iter().map(|p| p.chunk).collect();
            sqlx::query(
                "INSERT INTO job_spec_parts (job_id, part, chunk) \
                 SELECT * FROM UNNEST($1::text[], $2::int8[], $3::text[])",
            )
            .bind(&ids)
            .bind(&numbers)
            .bind(&chunks)
            .execute(&mut *tx)
            .await?;
        }
        // All of a batch's tasks in one statement: most jobs have one.
        let mut t_jobs: Vec<&str> = Vec::new();
        let mut t_created: Vec<i64> = Vec::new();
        let mut t_numbers: Vec<i64> = Vec::new();
        let mut t_kinds: Vec<&str> = Vec::new();
        let mut t_firsts: Vec<i64> = Vec::new();
        let mut t_counts: Vec<i64> = Vec::new();
        for r in rows.iter().filter(|r| inserted.contains_key(&r.job.id)) {
            for (i, t) in r.job.tasks.iter().enumerate() {
                t_jobs.push(&r.job.id);
                t_created.push(r.now);
                t_numbers.push(i as i64);
                t_kinds.push(t.kind);
                t_firsts.push(t.first);
                t_counts.push(t.count);
            }
        }
        if !t_jobs.is_empty() {
            sqlx::query(
                "INSERT INTO tasks (job_id, task, stage, rank, kind, first_unit, unit_count, status, job_created_at) \
                 SELECT job, n, 0, n, kind, first, count, 'queued', created \
                 FROM UNNEST($1::text[], $2::int8[], $3::int8[], $4::text[], $5::int8[], $6::int8[]) \
                     AS v(job, created, n, kind, first, count)",
            )
            .bind(&t_jobs)
            .bind(&t_created)
            .bind(&t_numbers)
            .bind(&t_kinds)
            .bind(&t_firsts)
            .bind(&t_counts)
            .execute(&mut *tx)
            .await?;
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

/// Inserts the tasks of one stage of a job, numbered from `first_task`.
async fn insert_tasks(
    tx: &mut PgConnection,
    params: &TaskInsertParams<'_>,
) -> Result<(), StoreError> {
    if params.tasks.is_empty() {
        return Ok(());
    }
    let kinds: Vec<&str> = params.tasks.iter().map(|t| t.kind).collect();
    let firsts: Vec<i64> = params.tasks.iter().map(|t| t.first).collect();
    let counts: Vec<i64> = params.tasks.iter().map(|t| t.count).collect();
    sqlx::query(
        "INSERT INTO tasks (job_id, task, stage, rank, kind, first_unit, unit_count, status, job_created_at) \
         SELECT $1, $2 + v.rank - 1, $3, v.rank - 1, v.kind, v.first, v.count, 'queued', $4 \
         FROM UNNEST($5::text[], $6::int8[], $7::int8[]) WITH ORDINALITY AS v(kind, first, count, rank)",
    )
    .bind(params.job_id)
    .bind(params.first_task)
    .bind(params.stage)
    .bind(params.job_created_at)
    .bind(&kinds)
    .bind(&firsts)
    .bind(&counts)
    .execute(&mut *tx)
    .await?;
    Ok(())
}

impl InsertTasks for Postgres {
    fn insert_tasks<'a>(
        tx: &'a mut PgConnection,
        params: &'a TaskInsertParams<'a>,
    ) -> impl Future<Output = Result<(), StoreError>> + Send + 'a {
        insert_tasks(tx, params)
    }
}
