//! One attempt of a task, from its claim to its recorded outcome: it
//! registers the attempt among the running ones (for heartbeats, cancels
//! and shutdown), has `compute` run it, and writes what it came to under
//! the attempt's fence, retrying as long as the lease makes a write worth
//! it (see [`with_retries`]). Outcomes map to the retry policy: a job's own
//! failure is final, the process's fault releases the attempt.

use super::compute::{Finished, Outcome, StageGather, execute};
use super::pools::Slot;
use super::progress::{Attempt, WriterMessage};
use super::{Inner, Load, Running, TaskKey, exhausted_problem, failed_problem, flush_writer, lock};
use crate::problem::Problem;
use crate::store::{
    AttemptReleaseParams, Claimed, Completion, JobStatus, Release, Store, StoreError,
    TaskCompleteParams, TaskDone, TaskRef, micros,
};
use chaoslab_worker::control::CancelToken;
use chaoslab_worker::study::shard::{self, ShardKind};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};
use std::time::Duration;
use tokio::sync::oneshot;

/// Retries a store write: a completion is worth waiting for. A failed
/// statement is tried four more times; an unreachable database (restarting,
/// say) for as long as `patience`, the attempt's lease: past that the
/// reaper may have requeued the task, and the fence refuses the write
/// anyway. No try waits longer than `patience` either (a network cut leaves
/// a statement hanging until TCP gives up).
async fn with_retries<T, F, Fut>(what: &str, patience: Duration, mut f: F) -> Result<T, StoreError>
where
    F: FnMut() -> Fut,
    Fut: Future<Output = Result<T, StoreError>>,
{
    let started = std::time::Instant::now();
    let mut delay = Duration::from_millis(50);
    let mut tries = 0;
    loop {
        let left = patience.saturating_sub(started.elapsed());
        let outcome = match tokio::time::timeout(left.max(Duration::from_millis(100)), f()).await {
            Ok(outcome) => outcome,
            Err(_) => Err(StoreError::Unavailable(format!(
                "no answer within {left:?}"
            ))),
        };
        match outcome {
            Ok(v) => return Ok(v),
            Err(e) if e.is_unavailable() && started.elapsed() < patience => {
                tracing::warn!(error = %e, what, "database unavailable; retrying the write");
                tokio::time::sleep(delay).await;
                delay = (delay * 2).min(Duration::from_secs(1));
            }
            Err(e) if tries < 4 && !e.is_unavailable() => {
                tracing::warn!(error = %e, what, "store write failed; retrying");
                tokio::time::sleep(delay).await;
                delay *= 2;
                tries += 1;
            }
            Err(e) => return Err(e),
        }
    }
}

/// Completes a shard whose units its stage gathers: under its fence, the
/// stage gathered in the same transaction when it is the last; retried
/// while the lease lasts, and told to the event hub.
async fn complete_in_stage(
    inner: &Inner,
    claimed: &Claimed,
    task: &Attempt,
    finished: &Finished,
    pool: &rayon::ThreadPool,
    units: &str,
    now: i64,
) -> Result<(), StoreError> {
    let (store, patience, fence) = (&inner.store, inner.config.lease, task.task_ref());
    let (job_id, shard, attempt) = (&task.job, claimed.task, claimed.attempt);
    let range = shard::stage_units(&finished.job, u64::try_from(claimed.stage).unwrap_or(0));
    let range = i64::try_from(range.start).unwrap_or(i64::MAX)
        ..i64::try_from(range.end).unwrap_or(i64::MAX);
    let gather = StageGather {
        job: finished.job.clone(),
        pool,
    };
    let params = TaskCompleteParams {
        task: fence,
        done: &finished.done,
        units: range,
        now,
    };
    let completed = with_retries("completion", patience, || {
        store.complete_task(&params, &gather)
    })
    .await;
    let completed = match completed {
        // A retry after a connection lost at the commit finds the
        // first try's commit: it did hold the task.
        Ok(Completion::Fenced) => committed_earlier(store, fence).await.map(|held| {
            if held {
                Completion::Recorded { progress: None }
            } else {
                Completion::Fenced
            }
        }),
        other => other,
    };
    completed.map(|completion| {
            let wall_time_s = finished.wall_time().as_secs_f64();
            match &completion {
                Completion::Fenced => {
                    tracing::info!(job = %job_id, shard, units, attempt, "shard done, but it was no longer this attempt's: dropped");
                }
                Completion::Recorded { progress } => {
                    tracing::info!(job = %job_id, shard, units, attempt, wall_time_s, "shard done");
                    if let Some(p) = progress {
                        inner.events.progress(job_id, p.attempts, p.done, p.total);
                    }
                }
                Completion::NextStage { tasks } => {
                    tracing::info!(job = %job_id, shard, units, attempt, wall_time_s, next_stage_shards = tasks, "shard done; stage gathered");
                    inner.events.shards_queued();
                    inner.wake.notify_one();
                }
                Completion::Succeeded => {
                    tracing::info!(job = %job_id, shard, units, attempt, wall_time_s, "shard done");
                    tracing::info!(job = %job_id, attempt, held = true, "job succeeded");
                    inner.events.finished(job_id, JobStatus::Succeeded, None);
                }
                Completion::Failed(problem) => {
                    tracing::info!(job = %job_id, shard, attempt, "job failed when its stage was gathered");
                    inner.events.finished(job_id, JobStatus::Failed, Some(problem));
                }
            }
        })
}

/// Releases an attempt that failed inside the process (a panic outside the
/// computation, a store error): the shard goes back to the queue, or the
/// job fails once its attempts are spent.
async fn release_attempt(
    inner: &Inner,
    fence: TaskRef<'_>,
    cause: &str,
    now: i64,
) -> Result<(), StoreError> {
    let (store, patience) = (&inner.store, inner.config.lease);
    let (job_id, shard, attempt) = (fence.job_id, fence.task, fence.attempt);
    tracing::error!(job = %job_id, shard, attempt, %cause, "task attempt failed inside the process");
    let problem = exhausted_problem(
        inner.config.max_attempts,
        "the server failed while running the job",
    );
    let params = AttemptReleaseParams {
        task: fence,
        max_attempts: inner.config.max_attempts,
        problem: &problem,
        now,
    };
    with_retries("release", patience, || {
        store.release_failed_attempt(&params)
    })
    .await
    .map(|release| {
        match release {
            Release::Requeued { job_queued: true } => inner.events.requeued(job_id),
            Release::Requeued { job_queued: false } => inner.events.shards_queued(),
            Release::Failed => inner
                .events
                .finished(job_id, JobStatus::Failed, Some(&problem)),
            Release::Stale => {}
        }
        if matches!(release, Release::Requeued { .. }) {
            inner.wake.notify_one();
        }
        tracing::warn!(job = %job_id, shard, attempt, ?release, "released the attempt");
    })
}

/// Completes an attempt that produced its job's result through the
/// progress writer (see `progress`), retried while the lease lasts; whether
/// it held its task.
async fn complete_through_writer(
    inner: &Inner,
    task: &Attempt,
    mut done: TaskDone,
    patience: Duration,
) -> Result<bool, StoreError> {
    // The result travels to the writer and, if the write fails, back.
    let result = std::sync::Mutex::new(done.result.take());
    with_retries("completion", patience, || async {
        let mut next = done.clone();
        next.result = lock(&result).take();
        if next.result.is_none() {
            return Err(StoreError::Corrupt(
                "a completion retried after its result was lost".into(),
            ));
        }
        let (reply, answer) = oneshot::channel();
        inner
            .writer
            .send(WriterMessage::Complete {
                attempt: task.clone(),
                done: Box::new(next),
                reply,
            })
            .map_err(|_| StoreError::Closed)?;
        match answer.await {
            Ok(Ok(held)) => Ok(held),
            Ok(Err((e, back))) => {
                *lock(&result) = back;
                Err(e)
            }
            Err(_) => Err(StoreError::Closed),
        }
    })
    .await
}

/// Fails the job under the attempt's fence (retried as every completion
/// is) and, when the fence held, tells the event hub.
async fn fail_job(
    inner: &Inner,
    fence: TaskRef<'_>,
    problem: &str,
    now: i64,
) -> Result<(), StoreError> {
    let held = with_retries("failure", inner.config.lease, || {
        inner.store.fail_job(fence, problem, now)
    })
    .await?;
    if held {
        inner
            .events
            .finished(fence.job_id, JobStatus::Failed, Some(problem));
    }
    Ok(())
}

/// Whether a completion refused by the fence was this attempt's own,
/// committed by a try whose answer the connection lost.
async fn committed_earlier(store: &Store, task: TaskRef<'_>) -> Result<bool, StoreError> {
    Ok(store
        .tasks(task.job_id)
        .await?
        .iter()
        .any(|t| t.task == task.task && t.attempts == task.attempt && t.status == "done"))
}

/// A claimed task's entry among the running ones, made when it is
/// claimed (also when it waits in the backlog: its lease is renewed and a
/// cancel reaches it from then on).
pub(super) struct Registered {
    key: TaskKey,
    cancel: CancelToken,
    stop: CancelToken,
    interrupted: Arc<AtomicBool>,
    load: Arc<Load>,
}

/// Enters a claimed task among the running ones.
pub(super) fn register(inner: &Inner, claimed: &Claimed) -> Registered {
    let key: TaskKey = (Arc::from(claimed.job_id.as_str()), claimed.task);
    let kind = ShardKind::from_name(&claimed.task_kind).unwrap_or(ShardKind::Whole);
    let registered = Registered {
        key: key.clone(),
        cancel: CancelToken::new(),
        stop: CancelToken::new(),
        interrupted: Arc::new(AtomicBool::new(false)),
        load: Arc::new(Load::default()),
    };
    registered
        .load
        .unstarted
        .store(claimed.count, Ordering::SeqCst);
    let lease_until = Arc::new(AtomicI64::new(
        inner.store.now().saturating_add(micros(inner.config.lease)),
    ));
    lock(&inner.running).insert(
        key,
        Running {
            attempt: claimed.attempt,
            cancel: registered.cancel.clone(),
            stop: registered.stop.clone(),
            interrupted: registered.interrupted.clone(),
            lease_until,
            load: registered.load.clone(),
            kind,
        },
    );
    if *inner.shutdown.borrow() {
        // Claimed just as shutdown began, which may have missed it.
        registered.interrupted.store(true, Ordering::SeqCst);
        registered.stop.cancel();
    }
    registered
}

/// Puts a claimed task that never started back in the queue without
/// counting the attempt (it waited in the backlog too long, or shutdown
/// came first).
pub(super) async fn release_unstarted(inner: &Inner, claimed: &Claimed, registered: Registered) {
    let fence = claimed.task_ref();
    let released = with_retries("release", inner.config.lease, || {
        inner.store.requeue_interrupted(fence, inner.store.now())
    })
    .await;
    match released {
        Ok(Some(true)) => inner.events.requeued(&claimed.job_id),
        Ok(Some(false)) => inner.events.shards_queued(),
        Ok(None) => {}
        Err(e) => {
            tracing::error!(job = %claimed.job_id, shard = claimed.task, error = %e, "could not put back a shard claimed ahead");
        }
    }
    lock(&inner.running).remove(&registered.key);
}

/// Whether a shard that took `wall_time` was short enough for the claim
/// loop to claim ahead of its slots (tiny jobs: the queue's round trips
/// would cost more than their work).
const SHORT_SHARD: Duration = Duration::from_millis(20);

pub(super) async fn run_task(
    inner: Arc<Inner>,
    claimed: Claimed,
    registered: Registered,
    slot: Slot,
) {
    let Registered {
        key,
        cancel,
        stop,
        interrupted,
        load,
    } = registered;
    let job_id = key.0.clone();
    let attempt = claimed.attempt;
    let kind = ShardKind::from_name(&claimed.task_kind).unwrap_or(ShardKind::Whole);
    let mut slot = Some(slot);
    if claimed.job_started {
        tracing::info!(job = %job_id, kind = %claimed.kind, attempt = claimed.job_attempts, "job started");
        inner.events.started(
            &job_id,
            claimed.kind,
            claimed.job_attempts,
            claimed.progress_total,
        );
    }
    let task = Attempt {
        job: job_id.clone(),
        task: claimed.task,
        attempt,
    };
    let outcome = match &slot {
        Some(slot) => execute(&inner, slot, &claimed, kind, &task, &cancel, &stop, &load).await,
        None => Outcome::Internal("no slot".into()),
    };
    if let Outcome::Done(finished) = &outcome {
        inner.claim_ahead(finished.wall_time() < SHORT_SHARD);
    }
    let shard = claimed.task;
    let units = format!("{}..{}", claimed.first, claimed.first + claimed.count);
    let store = &inner.store;
    let now = store.now();
    let patience = inner.config.lease;
    let fence = task.task_ref();
    let written = match outcome {
        Outcome::Done(mut finished) if finished.done.result.is_some() => {
            // Its slot is free now: the next job runs while this one's
            // completion commits, batched with others' by the writer.
            drop(slot.take());
            inner.wake.notify_one();
            let wall_time_s = finished.wall_time().as_secs_f64();
            let done = std::mem::take(&mut finished.done);
            let completed = complete_through_writer(&inner, &task, done, patience).await;
            let completed = match completed {
                Ok(false) => committed_earlier(store, fence).await,
                other => other,
            };
            completed.map(|held| {
                if held {
                    tracing::info!(job = %job_id, shard, units, attempt, wall_time_s, "shard done");
                    tracing::info!(job = %job_id, attempt, held = true, "job succeeded");
                    inner.events.finished(&job_id, JobStatus::Succeeded, None);
                } else {
                    tracing::info!(job = %job_id, shard, units, attempt, "shard done, but it was no longer this attempt's: dropped");
                }
            })
        }
        Outcome::Done(finished) => match slot.as_ref().map(Slot::pool) {
            None => Err(StoreError::Corrupt("the shard's slot went away".into())),
            Some(pool) => {
                complete_in_stage(&inner, &claimed, &task, &finished, pool, &units, now).await
            }
        },
        Outcome::Invalid(e) => {
            let problem = Problem::invalid_spec(&e).to_json();
            fail_job(&inner, fence, &problem, now).await.map(|()| {
                tracing::info!(job = %job_id, attempt, error = %e, "job spec invalid");
            })
        }
        Outcome::Failed(reason) => {
            let problem = failed_problem(&reason);
            fail_job(&inner, fence, &problem, now).await.map(|()| {
                tracing::info!(job = %job_id, shard, attempt, %reason, "job failed");
            })
        }
        Outcome::Cancelled if interrupted.load(Ordering::SeqCst) => {
            // The units that finished on the way out are saved before the
            // shard goes back: its next attempt restores them.
            flush_writer(&inner).await;
            let now = store.now();
            with_retries("requeue", patience, || store.requeue_interrupted(fence, now))
                .await
                .map(|requeued| {
                    match requeued {
                        Some(true) => inner.events.requeued(&job_id),
                        Some(false) => inner.events.shards_queued(),
                        None => {}
                    }
                    tracing::info!(job = %job_id, shard, units, attempt, held = requeued.is_some(), "job interrupted by shutdown: requeued");
                })
        }
        Outcome::Cancelled => {
            tracing::info!(job = %job_id, shard, attempt, "shard cancelled");
            Ok(())
        }
        Outcome::Internal(cause) => release_attempt(&inner, task.task_ref(), &cause, now).await,
    };
    if let Err(e) = written {
        // The lease will run out and a reaper requeues the task.
        tracing::error!(job = %job_id, shard, attempt, error = %e, "could not record the outcome");
    }
    lock(&inner.running).remove(&key);
    drop(slot);
    // A freed slot, or a shard of a job that this process would not
    // run twice at once: claim again.
    inner.wake.notify_one();
}
