//! Submissions on SQLite: a batch of jobs in one transaction of the one
//! writer, one statement to look its keys up and one multi-row `INSERT`,
//! since every statement is a round trip to the connection's thread.

use super::{BEGIN_IMMEDIATE, PROGRESS_CHUNK};
use crate::store::TaskInsertParams;
use crate::store::batch::{self, InsertRequest};
use crate::store::rows::{job_columns, keyed_jobs};
use crate::store::shared::InsertTasks;
use crate::store::spec_parts;
use crate::store::{Insertion, JobRow, StoreError};
use sqlx::sqlite::SqlitePool;
use sqlx::{QueryBuilder, Sqlite};
use std::collections::HashMap;

/// Inserts the tasks of one stage of a job, numbered from `first_task`.
async fn insert_tasks(
    tx: &mut sqlx::SqliteConnection,
    params: &TaskInsertParams<'_>,
) -> Result<(), StoreError> {
    for (c, chunk) in params.tasks.chunks(PROGRESS_CHUNK).enumerate() {
        let mut q = QueryBuilder::<Sqlite>::new(
            "INSERT INTO tasks (job_id, task, stage, rank, kind, first_unit, unit_count, status, job_created_at) ",
        );
        q.push_values(chunk.iter().enumerate(), |mut row, (i, t)| {
            let rank = (c * PROGRESS_CHUNK + i) as i64;
            row.push_bind(params.job_id)
                .push_bind(params.first_task + rank)
                .push_bind(params.stage)
                .push_bind(rank)
                .push_bind(t.kind)
                .push_bind(t.first)
                .push_bind(t.count)
                .push_bind("queued")
                .push_bind(params.job_created_at);
        });
        q.build().execute(&mut *tx).await?;
    }
    Ok(())
}

pub(super) async fn insert_batch(
    writer: &SqlitePool,
    batch: &[InsertRequest],
) -> Result<Vec<Insertion>, StoreError> {
    // Every statement is a round trip to the connection's thread, so the
    // batch is one SELECT for its Idempotency-Keys and one multi-row INSERT.
    let mut tx = writer.begin_with(BEGIN_IMMEDIATE).await?;
    let keys = batch::keys(batch);
    let mut known: HashMap<String, JobRow> = HashMap::new();
    if !keys.is_empty() {
        let mut q = QueryBuilder::<Sqlite>::new(concat!(
            "SELECT idempotency_key, ",
            job_columns!(),
            " FROM jobs WHERE idempotency_key IN ("
        ));
        let mut list = q.separated(", ");
        for key in &keys {
            list.push_bind(*key);
        }
        q.push(")");
        known = keyed_jobs(q.build().fetch_all(&mut *tx).await?)?;
    }
    let plans = batch::plan(batch, &known);
    let mut inserted: HashMap<String, JobRow> = HashMap::new();
    let rows = batch::to_insert(batch, &plans);
    if rows.clone().next().is_some() {
        let mut q = QueryBuilder::<Sqlite>::new(
            "INSERT INTO jobs (id, kind, status, spec_hash, limits, idempotency_key, progress_total, created_at, shards_total, submitted_by) ",
        );
        q.push_values(
            rows.clone(),
            |mut values, InsertRequest { job, now, .. }| {
                values
                    .push_bind(job.id.as_str())
                    .push_bind(job.kind.name())
                    .push_bind("queued")
                    .push_bind(job.spec_hash.as_str())
                    .push_bind(job.limits.as_deref())
                    .push_bind(job.idempotency_key.as_deref())
                    .push_bind(job.progress_total)
                    .push_bind(*now)
                    .push_bind(job.tasks.len() as i64)
                    .push_bind(job.submitted_by.as_deref());
            },
        );
        q.push(concat!(" RETURNING ", job_columns!()));
        // RETURNING yields rows in no promised order: match them by id.
        for row in q.build_query_as::<JobRow>().fetch_all(&mut *tx).await? {
            inserted.insert(row.id.clone(), row);
        }
        // The specs in parts, a part's worth of text per statement (see
        // `spec_parts`).
        let specs = rows
            .clone()
            .map(|r| (r.job.id.as_str(), r.job.spec.as_str()));
        for group in spec_parts::groups(specs) {
            let mut q =
                QueryBuilder::<Sqlite>::new("INSERT INTO job_spec_parts (job_id, part, chunk) ");
            q.push_values(group, |mut values, p| {
                values
                    .push_bind(p.job_id)
                    .push_bind(p.part)
                    .push_bind(p.chunk);
            });
            q.build().execute(&mut *tx).await?;
        }
        for InsertRequest { job, now, .. } in rows {
            let first = TaskInsertParams {
                job_id: &job.id,
                job_created_at: *now,
                stage: 0,
                first_task: 0,
                tasks: &job.tasks,
            };
            insert_tasks(&mut tx, &first).await?;
        }
    }
    tx.commit().await?;
    batch::outcomes(batch, &plans, &inserted, &HashMap::new())
}

impl InsertTasks for Sqlite {
    fn insert_tasks<'a>(
        tx: &'a mut sqlx::sqlite::SqliteConnection,
        params: &'a TaskInsertParams<'a>,
    ) -> impl Future<Output = Result<(), StoreError>> + Send + 'a {
        insert_tasks(tx, params)
    }
}
