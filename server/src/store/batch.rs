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

/// Spec bytes one insert transaction takes at most (a larger spec goes
/// alone): a database driver holds every value bound to a statement at
/// once (SQLite copies each; PostgreSQL's arrays are built whole before
/// they are sent), so three 60 MB analyze uploads in one multi-row INSERT
/// held all three twice more.
pub const INSERT_BATCH_BYTES: usize = 8 * 1024 * 1024;

/// Runs batches until every sender is gone: `write` commits one batch and
/// returns each request's outcome, in order. What arrived together is cut
/// into batches of at most [`INSERT_BATCH_BYTES`] of specs, committed one
/// after the other. A failed transaction fails (and stores) none of its
/// batch; an unreachable database stays [`StoreError::Unavailable`] for
/// every request, so each gets its 503.
pub async fn run_inserts<F, Fut>(mut rx: mpsc::Receiver<InsertRequest>, mut write: F)
where
    F: FnMut(Vec<InsertRequest>) -> Fut,
    Fut: Future<Output = (Vec<InsertRequest>, Result<Vec<Insertion>, StoreError>)>,
{
    let mut received = Vec::with_capacity(INSERT_BATCH);
    while rx.recv_many(&mut received, INSERT_BATCH).await > 0 {
        let mut pending = received.drain(..).peekable();
        while pending.peek().is_some() {
            let mut batch = Vec::new();
            let mut bytes = 0;
            while let Some(next) = pending
                .next_if(|r| batch.is_empty() || bytes + r.job.spec.len() <= INSERT_BATCH_BYTES)
            {
                bytes += next.job.spec.len();
                batch.push(next);
            }
            let (done, outcome) = write(batch).await;
            answer(done, outcome);
        }
    }
}

/// Sends each request of a written batch its outcome.
fn answer(done: Vec<InsertRequest>, outcome: Result<Vec<Insertion>, StoreError>) {
    match outcome {
        Ok(outcomes) => {
            for (request, outcome) in done.into_iter().zip(outcomes) {
                let _ = request.reply.send(Ok(outcome));
            }
        }
        Err(e) => {
            let unavailable = e.is_unavailable();
            let message = e.to_string();
            for request in done {
                let error = if unavailable {
                    StoreError::Unavailable(message.clone())
                } else {
                    StoreError::Batch(message.clone())
                };
                let _ = request.reply.send(Err(error));
            }
        }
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

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    fn request(
        spec_bytes: usize,
    ) -> (
        InsertRequest,
        oneshot::Receiver<Result<Insertion, StoreError>>,
    ) {
        let (reply, outcome) = oneshot::channel();
        let job = NewJob {
            id: format!("j{spec_bytes}"),
            kind: chaoslab_worker::study::JobKind::Analyze,
            spec: "x".repeat(spec_bytes),
            spec_hash: String::new(),
            idempotency_key: None,
            progress_total: 1,
            tasks: Vec::new(),
        };
        (InsertRequest { job, now: 0, reply }, outcome)
    }

    /// What arrives together is cut into batches of at most
    /// INSERT_BATCH_BYTES of specs (a larger spec alone), in order, and
    /// every request hears back.
    #[tokio::test]
    async fn large_specs_are_written_in_batches_of_their_own() {
        const MB: usize = 1024 * 1024;
        let sizes = [10, 3 * MB, 3 * MB, 3 * MB, 20 * MB, 10, 20, 7 * MB];
        let (tx, rx) = mpsc::channel(16);
        let mut outcomes = Vec::new();
        for size in sizes {
            let (request, outcome) = request(size);
            tx.send(request).await.expect("queued");
            outcomes.push(outcome);
        }
        drop(tx);
        let written: Arc<Mutex<Vec<Vec<usize>>>> = Arc::default();
        let log = written.clone();
        run_inserts(rx, move |batch: Vec<InsertRequest>| {
            log.lock()
                .expect("log")
                .push(batch.iter().map(|r| r.job.spec.len()).collect());
            async move {
                let n = batch.len();
                (batch, Ok(vec![Insertion::KeyConflict; n]))
            }
        })
        .await;
        let written = written.lock().expect("log").clone();
        assert_eq!(
            written,
            vec![
                vec![10, 3 * MB, 3 * MB],
                vec![3 * MB],
                vec![20 * MB],
                vec![10, 20, 7 * MB],
            ]
        );
        for outcome in outcomes {
            assert_eq!(
                outcome.await.expect("answered").expect("ok"),
                Insertion::KeyConflict
            );
        }
    }
}
