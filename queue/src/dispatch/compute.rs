//! A shard's attempt on its slot's pool, as the queue sees it: the job's
//! plan (parsed once per process and shared by its shards, under the
//! limits stored with the job), the saved units it reads first, the
//! compute library's [`shard::run_shard`] under `catch_unwind`, and the
//! gather that the completion of a stage's last shard runs inside its
//! transaction. What a shard is and which study function runs it is the
//! compute library's; this module supplies where the units go (the
//! attempt's [`UnitLog`]) and how the slot counts the units in flight. It
//! returns an [`Outcome`]; writing it back is `attempt`'s.

use super::pools::{Slot, on_pool};
use super::progress::{Attempt, ProgressSink, UnitLog};
use super::{Inner, Load, PLAN_CACHE, PROGRESS_WRITE_INTERVAL, failed_problem, lock};
use crate::store::{
    Claimed, Gather, NewTask, StageInput, StageOutcome, StoreError, StoredResult, TaskDone, micros,
};
use chaoslab_worker::control::{CancelToken, RateLimited, StepBudget};
use chaoslab_worker::study::shard::{self, ShardContext, ShardKind, StageError, UnitLoad};
use chaoslab_worker::study::work;
use chaoslab_worker::study::{self, Job, JobError, JobResult, Limits, SpecError};
use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;
use tokio::sync::oneshot;

/// What an attempt came to, decided on the worker thread.
pub(super) enum Outcome {
    /// The task's work is done.
    Done(Box<Finished>),
    Invalid(SpecError),
    Failed(String),
    Cancelled,
    /// The process's fault: retried.
    Internal(String),
}

/// A task's finished work: its completion as the store writes it, and the
/// job's plan, which the stage's gather reads.
pub(super) struct Finished {
    pub(super) done: TaskDone,
    pub(super) job: Arc<Job>,
}

impl Finished {
    /// How long the attempt computed (as its completion records it).
    pub(super) fn wall_time(&self) -> Duration {
        Duration::from_micros(u64::try_from(self.done.wall_time_us).unwrap_or(0))
    }
}

fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_owned()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "a panic without a message".to_owned()
    }
}

/// The job's plan, parsed once per process (on `pool`: a large sweep's
/// points take a while to check). The claim brings the spec unless this
/// process had the plan when it claimed; a plan dropped from the cache
/// since is read again. The spec is shared, never copied.
async fn plan_of(
    inner: &Inner,
    claimed: &Claimed,
    pool: &rayon::ThreadPool,
) -> Result<Arc<Job>, Outcome> {
    let id: Arc<str> = Arc::from(claimed.job_id.as_str());
    if let Some((_, job)) = lock(&inner.plans).iter().find(|(j, _)| *j == id) {
        return Ok(job.clone());
    }
    let spec = match &claimed.spec {
        Some(spec) => spec.clone(),
        None => match inner.store.get_spec(&claimed.job_id).await {
            Ok(Some(spec)) => Arc::new(spec),
            Ok(None) => return Err(Outcome::Internal("the job's row is gone".into())),
            Err(e) => return Err(Outcome::Internal(format!("reading the spec: {e}"))),
        },
    };
    // The limits the accepting server checked the spec against, so that a
    // job accepted under raised limits runs under them on every process;
    // a job stored before limits were kept takes this process's own.
    let limits = match claimed.limits.as_deref() {
        Some(text) => serde_json::from_str::<Limits>(text)
            .map_err(|e| Outcome::Internal(format!("the job's stored limits: {e}")))?,
        None => inner.config.limits,
    };
    // Read straight from the text (a `Value` of a large analyze spec would
    // be many times its size).
    let parsed = on_pool(pool, move || {
        study::parse_json(spec.as_bytes(), &limits).map_err(|e| match e {
            study::ParseError::Invalid(e) => Outcome::Invalid(e),
            study::ParseError::Malformed(e) => {
                Outcome::Internal(format!("stored spec is not JSON: {e}"))
            }
        })
    })
    .await
    .unwrap_or_else(|| Err(Outcome::Internal("parsing the spec panicked".into())))?;
    let job = Arc::new(parsed);
    let mut plans = lock(&inner.plans);
    plans.retain(|(j, _)| *j != id);
    if plans.len() >= PLAN_CACHE {
        plans.remove(0);
    }
    plans.push((id, job.clone()));
    Ok(job)
}

/// The gather of a stage, run on the completing task's pool inside the
/// completion's transaction.
pub(super) struct StageGather<'a> {
    pub(super) job: Arc<Job>,
    pub(super) pool: &'a rayon::ThreadPool,
}

impl Gather for StageGather<'_> {
    async fn gather(&self, input: StageInput) -> Result<StageOutcome, StoreError> {
        let job = self.job.clone();
        // The stage's shards each started from the steps finished before
        // they were claimed; together they may have passed the limit.
        if let Some(limit) = shard::job_step_limit(&job)
            && u64::try_from(input.steps_used).unwrap_or(0) > limit
        {
            return Ok(StageOutcome::Failed(failed_problem(&work::over_budget(
                limit,
            ))));
        }
        let gathered = on_pool(self.pool, move || {
            let units: Vec<(u64, String)> = input
                .units
                .into_iter()
                .map(|(i, data)| (u64::try_from(i).unwrap_or(u64::MAX), data))
                .collect();
            let stage = u64::try_from(input.stage).unwrap_or(0);
            match shard::after_stage(&job, stage, input.state.as_deref(), &units) {
                Ok(shard::NextStage::Result(result)) => {
                    encode(&result).map(StageOutcome::Succeeded)
                }
                Ok(shard::NextStage::Shards { state, shards }) => Ok(StageOutcome::Next {
                    state,
                    tasks: shards.iter().map(new_task).collect(),
                }),
                Err(StageError::Job(JobError::Failed { reason })) => {
                    Ok(StageOutcome::Failed(failed_problem(&reason)))
                }
                Err(e) => Err(StoreError::Corrupt(e.to_string())),
            }
        })
        .await;
        gathered.unwrap_or_else(|| Err(StoreError::Corrupt("gathering the stage panicked".into())))
    }
}

/// A shard as the store queues it.
pub fn new_task(shard: &shard::Shard) -> NewTask {
    NewTask {
        kind: shard.kind.name(),
        first: i64::try_from(shard.first).unwrap_or(i64::MAX),
        count: i64::try_from(shard.count).unwrap_or(i64::MAX),
    }
}

/// A result's JSON, stored.
fn encode(result: &JobResult) -> Result<StoredResult, StoreError> {
    let json = serde_json::to_vec(result)
        .map_err(|e| StoreError::Corrupt(format!("serialising the result: {e}")))?;
    StoredResult::encode(json).map_err(|e| StoreError::Corrupt(format!("encoding the result: {e}")))
}

/// The saved units of `range` (none without one), read within the lease.
async fn saved_units(
    inner: &Inner,
    job: &str,
    range: Option<std::ops::Range<i64>>,
) -> Result<Vec<(i64, String)>, Outcome> {
    let Some(range) = range else {
        return Ok(Vec::new());
    };
    match tokio::time::timeout(inner.config.lease, inner.store.units(job, range)).await {
        Ok(Ok(units)) => Ok(units),
        Ok(Err(e)) => Err(Outcome::Internal(format!("loading the checkpoint: {e}"))),
        Err(_) => Err(Outcome::Internal("loading the checkpoint timed out".into())),
    }
}

/// Runs one attempt of a task on its slot's pool.
#[expect(
    clippy::too_many_arguments,
    reason = "the attempt's parts, each used once"
)]
pub(super) async fn execute(
    inner: &Arc<Inner>,
    slot: &Slot,
    claimed: &Claimed,
    kind: ShardKind,
    task: &Attempt,
    cancel: &CancelToken,
    stop: &CancelToken,
    load: &Arc<Load>,
) -> Outcome {
    let job = match plan_of(inner, claimed, slot.pool()).await {
        Ok(job) => job,
        Err(outcome) => return outcome,
    };
    let range = claimed.first..claimed.first.saturating_add(claimed.count);
    // What the attempt reads first: saved units of its range, and for a
    // swarm's finish every evaluation.
    let restore = shard::units_to_restore(&job, kind, range.clone(), claimed.progress_total);
    let recorded = restore
        .as_ref()
        .filter(|_| kind.records_units())
        .map(|r| usize::try_from(r.end.saturating_sub(r.start)).unwrap_or(usize::MAX));
    let restored = match saved_units(inner, &task.job, restore).await {
        Ok(units) => units,
        Err(outcome) => return outcome,
    };
    load.unstarted
        .fetch_sub(restored.len() as i64, Ordering::SeqCst);
    let log = UnitLog::new(
        task.clone(),
        restored,
        inner.writer.clone(),
        inner.units_done.clone(),
        recorded,
    );
    let sink = ProgressSink {
        attempt: task.clone(),
        tx: inner.writer.clone(),
    };
    let executor = inner.executor.clone();
    let (cancel, stop, load, state) = (
        cancel.clone(),
        stop.clone(),
        load.clone(),
        claimed.state.clone(),
    );
    let wake = inner.clone();
    let worker: Arc<str> = Arc::from(inner.config.name.as_str());
    let job_for_run = job.clone();
    // The job's budget, less what its finished tasks took: a job's shards
    // share one `--max-job-steps`, however many there are and wherever
    // they run (the stage's gather checks the sum).
    let budget = StepBudget::new(shard::job_step_limit(&job).unwrap_or(u64::MAX));
    let before = u64::try_from(claimed.steps_used).unwrap_or(0);
    budget.charge(before);
    let (tx, rx) = oneshot::channel();
    slot.pool().spawn(move || {
        let outcome = std::panic::catch_unwind(AssertUnwindSafe(|| {
            let started = std::time::Instant::now();
            let limited = RateLimited::new(&sink, PROGRESS_WRITE_INTERVAL);
            let context = ShardContext {
                executor: &*executor,
                units: &log,
                load: &SlotLoad {
                    load: &load,
                    wake: &wake.wake,
                },
                progress: &limited,
                cancel: &cancel,
                stop: &stop,
                budget: &budget,
            };
            let ran = shard::run_shard(
                &job_for_run,
                kind,
                claimed_range(&range),
                state.as_deref(),
                &context,
            );
            (ran, started.elapsed())
        }));
        let outcome = match outcome {
            Ok((Ok(result), wall_time)) => {
                let computed = log.computed();
                let restored = log.restored.len() as i64;
                let checkpointed = matches!(&*job_for_run, Job::Sweep(_));
                match result.map(|r| encode(&r)).transpose() {
                    Ok(result) => Outcome::Done(Box::new(Finished {
                        done: TaskDone {
                            steps: i64::try_from(budget.used().saturating_sub(before))
                                .unwrap_or(i64::MAX),
                            units_restored: checkpointed.then_some(restored),
                            units_computed: checkpointed.then_some(computed.len() as i64),
                            units: if result.is_some() {
                                Vec::new()
                            } else {
                                computed
                            },
                            wall_time_us: micros(wall_time),
                            result,
                            worker: worker.clone(),
                        },
                        job: job_for_run.clone(),
                    })),
                    Err(e) => Outcome::Internal(e.to_string()),
                }
            }
            Ok((Err(JobError::Invalid(e)), _)) => Outcome::Invalid(e),
            Ok((Err(JobError::Failed { reason }), _)) => Outcome::Failed(reason),
            Ok((Err(JobError::Cancelled), _)) => Outcome::Cancelled,
            Err(payload) => Outcome::Internal(format!("panic: {}", panic_message(&*payload))),
        };
        let _ = tx.send(outcome);
    });
    rx.await
        .unwrap_or_else(|_| Outcome::Internal("the worker thread went away".into()))
}

fn claimed_range(range: &std::ops::Range<i64>) -> std::ops::Range<usize> {
    usize::try_from(range.start).unwrap_or(usize::MAX)
        ..usize::try_from(range.end).unwrap_or(usize::MAX)
}

/// A slot's count of the units in flight, as the compute library's shard
/// runner moves it; the claim loop's rule on a second shard of the same
/// job reads it, and wakes on its changes.
pub(super) struct SlotLoad<'a> {
    pub(super) load: &'a Load,
    pub(super) wake: &'a tokio::sync::Notify,
}

impl UnitLoad for SlotLoad<'_> {
    fn begin(&self) {
        self.load.begin();
    }

    fn end(&self) {
        self.load.end(self.wake);
    }
}
