//! Group commit for submissions, shared by both backends.
//!
//! Submissions are the one write that arrives in bursts from many clients,
//! so a batcher task takes whatever submissions queued up during the
//! previous commit and writes them in one transaction. Deciding what each
//! request gets (a new job, a replay of the job its Idempotency-Key names,
//! or a conflict) does not depend on the database, so it lives here; each
//! backend only runs its two statements (look the keys up, insert the new
//! rows) and hands the rows back.

use super::{Insertion, JobRow, NewJob, StoreError};
use std::collections::HashMap;
use tokio::sync::{mpsc, oneshot};

/// Submissions committed in one transaction at most.
pub const INSERT_BATCH: usize = 128;

/// A submission waiting for the insert batcher.
#[derive(Debug)]
pub struct InsertRequest {
    pub job: NewJob,
    pub now: i64,
    pub reply: oneshot::Sender<Result<Insertion, StoreError>>,
}

/// Queues a submission on the batcher and waits for its outcome.
pub async fn submit(
    inserts: &mpsc::Sender<InsertRequest>,
    job: NewJob,
    now: i64,
) -> Result<Insertion, StoreError> {
    let (reply, outcome) = oneshot::channel();
    inserts
        .send(InsertRequest { job, now, reply })
        .await
        .map_err(|_| StoreError::Closed)?;
    outcome.await.map_err(|_| StoreError::Closed)?
}

/// Runs batches until every sender is gone: `write` commits one batch and
/// returns each request's outcome, in order. A failed transaction fails
/// (and stores) none of its batch; an unreachable database stays
/// [`StoreError::Unavailable`] for every request, so each gets its 503.
pub async fn run_inserts<F, Fut>(mut rx: mpsc::Receiver<InsertRequest>, mut write: F)
where
    F: FnMut(Vec<InsertRequest>) -> Fut,
    Fut: Future<Output = (Vec<InsertRequest>, Result<Vec<Insertion>, StoreError>)>,
{
    let mut batch = Vec::with_capacity(INSERT_BATCH);
    while rx.recv_many(&mut batch, INSERT_BATCH).await > 0 {
        let (mut done, outcome) = write(std::mem::take(&mut batch)).await;
        match outcome {
            Ok(outcomes) => {
                for (request, outcome) in done.drain(..).zip(outcomes) {
                    let _ = request.reply.send(Ok(outcome));
                }
            }
            Err(e) => {
                let unavailable = e.is_unavailable();
                let message = e.to_string();
                for request in done.drain(..) {
                    let error = if unavailable {
                        StoreError::Unavailable(message.clone())
                    } else {
                        StoreError::Batch(message.clone())
                    };
                    let _ = request.reply.send(Err(error));
                }
            }
        }
        batch = done;
    }
}

/// What one request of a batch comes to.
#[derive(Debug)]
pub enum Plan {
    Insert,
    Existing(Box<JobRow>),
    /// The same key as an earlier request of the batch, with the same spec.
    SameAs(usize),
    Conflict,
}

/// The Idempotency-Keys a batch carries.
pub fn keys(batch: &[InsertRequest]) -> Vec<&str> {
    batch
        .iter()
        .filter_map(|r| r.job.idempotency_key.as_deref())
        .collect()
}

/// Decides each request, given the stored jobs of the batch's keys; a key
/// repeated inside the batch refers to the first request that carried it.
pub fn plan(batch: &[InsertRequest], known: &HashMap<String, JobRow>) -> Vec<Plan> {
    let mut first_with_key: HashMap<&str, usize> = HashMap::new();
    let mut plans = Vec::with_capacity(batch.len());
    for (i, InsertRequest { job, .. }) in batch.iter().enumerate() {
        let plan = match job.idempotency_key.as_deref() {
            None => Plan::Insert,
            Some(key) => match (known.get(key), first_with_key.get(key)) {
                (Some(row), _) if row.spec_hash == job.spec_hash => {
                    Plan::Existing(Box::new(row.clone()))
                }
                (Some(_), _) => Plan::Conflict,
                (None, Some(&first)) if batch[first].job.spec_hash == job.spec_hash => {
                    Plan::SameAs(first)
                }
                (None, Some(_)) => Plan::Conflict,
                (None, None) => {
                    first_with_key.insert(key, i);
                    Plan::Insert
                }
            },
        };
        plans.push(plan);
    }
    plans
}

/// The requests the plan inserts.
pub fn to_insert<'a>(
    batch: &'a [InsertRequest],
    plans: &'a [Plan],
) -> impl Iterator<Item = &'a InsertRequest> + Clone {
    batch
        .iter()
        .zip(plans)
        .filter(|(_, p)| matches!(p, Plan::Insert))
        .map(|(r, _)| r)
}

/// Each request's outcome, from the plan and the rows inserted (by id).
/// `raced` holds, by key, rows another server inserted between this
/// batch's look-up and its insert (PostgreSQL only): such a request
/// replays or conflicts as if the row had been there all along.
pub fn outcomes(
    batch: &[InsertRequest],
    plans: &[Plan],
    inserted: &HashMap<String, JobRow>,
    raced: &HashMap<String, JobRow>,
) -> Result<Vec<Insertion>, StoreError> {
    let missing = || StoreError::Corrupt("an inserted job was not returned".into());
    let created = |request: &InsertRequest| -> Result<Insertion, StoreError> {
        if let Some(row) = inserted.get(&request.job.id) {
            return Ok(Insertion::Created(row.clone()));
        }
        let key = request.job.idempotency_key.as_deref().ok_or_else(missing)?;
        let row = raced.get(key).ok_or_else(missing)?;
        Ok(if row.spec_hash == request.job.spec_hash {
            Insertion::Replayed(row.clone())
        } else {
            Insertion::KeyConflict
        })
    };
    let mut out = Vec::with_capacity(batch.len());
    for (request, plan) in batch.iter().zip(plans) {
        out.push(match plan {
            Plan::Insert => created(request)?,
            Plan::Existing(row) => Insertion::Replayed((**row).clone()),
            Plan::SameAs(first) => match created(&batch[*first])? {
                Insertion::Created(row) | Insertion::Replayed(row)
                    if row.spec_hash == request.job.spec_hash =>
                {
                    Insertion::Replayed(row)
                }
                _ => Insertion::KeyConflict,
            },
            Plan::Conflict => Insertion::KeyConflict,
        });
    }
    Ok(out)
}
