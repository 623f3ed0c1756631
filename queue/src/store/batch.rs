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
use std::sync::Arc;
use tokio::sync::{Semaphore, mpsc, oneshot};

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

/// Insert transactions of one server in flight at once on PostgreSQL,
/// unless configured (`serve --insert-transactions`). A commit waits for
/// the WAL flush (4-10 ms on the benchmark machine), and one transaction
/// at a time made that the submissions' pace: 128 clients at once got ~39
/// jobs per 20 ms. With several, the next batch is written while the last
/// one waits for its flush, and their commits share the next one.
/// Concurrent batches are safe there for the reason several API nodes are:
/// a key committed by another transaction since the look-up loses its
/// `ON CONFLICT` and replays the winner's row. SQLite has one writer, and
/// takes one.
pub const INSERT_TRANSACTIONS: usize = 4;

/// Runs batches until every sender is gone: `write` commits one batch and
/// returns each request's outcome, in order. What arrived together is cut
/// into batches of at most [`INSERT_BATCH_BYTES`] of specs; up to `lanes`
/// of them are written at once, and the next batch is gathered only once a
/// lane is free (requests arriving meanwhile join it). A failed
/// transaction fails (and stores) none of its batch; an unreachable
/// database stays [`StoreError::Unavailable`] for every request, so each
/// gets its 503. Each request is answered only once its own batch's
/// commit returned.
pub async fn run_inserts<F, Fut>(mut rx: mpsc::Receiver<InsertRequest>, lanes: usize, mut write: F)
where
    F: FnMut(Vec<InsertRequest>) -> Fut,
    Fut: Future<Output = (Vec<InsertRequest>, Result<Vec<Insertion>, StoreError>)> + Send + 'static,
{
    let lanes = Arc::new(Semaphore::new(lanes.max(1)));
    let mut received = Vec::with_capacity(INSERT_BATCH);
    loop {
        let Ok(mut lane) = lanes.clone().acquire_owned().await else {
            return;
        };
        if rx.recv_many(&mut received, INSERT_BATCH).await == 0 {
            break;
        }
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
            let written = write(batch);
            tokio::spawn(async move {
                let (done, outcome) = written.await;
                answer(done, outcome);
                drop(lane);
            });
            if pending.peek().is_some() {
                lane = match lanes.clone().acquire_owned().await {
                    Ok(lane) => lane,
                    Err(_) => return,
                };
            } else {
                break;
            }
        }
    }
    // Every sender is gone: the batches in flight still answer theirs.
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
            limits: None,
            idempotency_key: None,
            submitted_by: None,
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
        run_inserts(rx, 1, move |batch: Vec<InsertRequest>| {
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

    /// With two lanes, a batch arriving while the first one still waits
    /// for its commit is written and answered meanwhile; the first request
    /// hears back only once its own write returned.
    #[tokio::test]
    async fn a_second_batch_is_written_while_the_first_commits() {
        let (tx, rx) = mpsc::channel(16);
        let (first, mut first_outcome) = request(10);
        tx.send(first).await.expect("queued");
        let started = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let commit = Arc::new(tokio::sync::Notify::new());
        let (seen, release) = (started.clone(), commit.clone());
        let runner = tokio::spawn(run_inserts(rx, 2, move |batch: Vec<InsertRequest>| {
            let n = seen.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            let release = release.clone();
            async move {
                if n == 0 {
                    release.notified().await;
                }
                let len = batch.len();
                (batch, Ok(vec![Insertion::KeyConflict; len]))
            }
        }));
        while started.load(std::sync::atomic::Ordering::SeqCst) == 0 {
            tokio::task::yield_now().await;
        }
        let (second, second_outcome) = request(20);
        tx.send(second).await.expect("queued");
        let answered = tokio::time::timeout(std::time::Duration::from_secs(10), second_outcome)
            .await
            .expect("the second batch did not wait for the first one's commit");
        assert_eq!(
            answered.expect("answered").expect("ok"),
            Insertion::KeyConflict
        );
        assert!(
            first_outcome.try_recv().is_err(),
            "the first request was answered before its write returned"
        );
        commit.notify_one();
        assert_eq!(
            first_outcome.await.expect("answered").expect("ok"),
            Insertion::KeyConflict
        );
        drop(tx);
        runner.await.expect("the batcher ends");
    }
}
