//! The dispatcher: claims queued tasks (shards of jobs), runs them on
//! rayon pools, and writes their outcome back under the attempt's fence.
//!
//! Both kinds of process run it: `chaoslab serve` with its embedded
//! workers, and `chaoslab worker`, which has no HTTP side at all, so a
//! shard runs the same way wherever it runs. It is the queue's only
//! consumer and keeps the HTTP layer out of the job's life: handlers talk
//! to the store and at most [`Dispatcher::wake`] or [`Dispatcher::cancel`]
//! it. A semaphore with one permit per slot bounds the tasks running at
//! once; a permit is taken before a claim, so a task is never claimed (and
//! its lease never starts) while it would only wait for a thread. Each
//! permit comes with a slot, and each slot has a rayon pool of its own: a
//! job on one shared pool waited in rayon's global queue until the job
//! beside it had no work left to hand out, and with a pool per slot the
//! kernel shares the cores between the running tasks instead, so a quick
//! simulation finishes beside an hour-long sweep.
//!
//! `serve` gives each slot as many threads as it has slots (at most one
//! per core, see [`threads_per_slot`]): a lone sweep's shard spreads over
//! every core, and so that it does not also take every other slot (and
//! keep a quick job waiting for a shard to finish), a server runs a second
//! shard of a job only once the first leaves a thread of its pool idle.
//! `chaoslab worker` has single-thread slots and takes any shard it can,
//! several at a time in one claim.
//!
//! Each attempt runs in `pool.spawn` under `catch_unwind` and answers on a
//! oneshot channel, so no CPU work runs on a tokio thread and a panic is an
//! outcome, not a dead process. Outcomes map to the retry policy: a spec
//! the worker rejects or a computation that fails is deterministic and
//! fails the job for good (a sweep point or swarm evaluation that panics is
//! such a failure, named in the job's problem); a panic elsewhere or a
//! store error is the process's fault and the task goes back to the queue
//! until `max_attempts` is spent. A lease, renewed by the heartbeat loop,
//! covers every attempt; if the process dies the lease runs out and a
//! reaper (every process runs one on every heartbeat tick) requeues the
//! task, whose finished units are checkpointed. A heartbeat that finds an
//! attempt fenced out (cancelled, requeued), or that cannot reach the
//! database until the lease it last renewed has passed, stops the attempt:
//! lost work stops promptly and writes nothing.
//!
//! The pool's threads run at a lower priority (nice 10 by default), so a
//! machine busy with jobs still answers requests promptly.
//!
//! Shutdown stops claiming and lets every running shard finish the units
//! it has started (within `grace`; a whole job finishes or is stopped at
//! the end of it), then puts what is left of each shard back in the queue
//! without counting the attempt, so another process takes it over at once.

pub mod progress;

use crate::error::Problem;
use crate::events::EventHub;
use crate::store::{
    ClaimRequest, Claimed, Completion, Gather, JobStatus, NewTask, PointRecord, Release,
    StageInput, StageOutcome, Store, StoreError, StoredResult, TaskDone, TaskRef, micros,
    now_micros,
};
use axum::http::StatusCode;
use chaoslab_worker::control::{CancelToken, RateLimited, StepBudget};
use chaoslab_worker::study::optimize::{OptimizePlan, Scored};
use chaoslab_worker::study::shard::{self, ShardKind, StageError};
use chaoslab_worker::study::sweep::{self, SweepPlan, SweepPoint};
use chaoslab_worker::study::{
    self, Job, JobError, JobOutput, JobResult, Limits, RunContext, SpecError,
};
use progress::{Attempt, ProgressSink, SweepUnits, UnitLog, WriterMessage, WriterSender};
use std::collections::HashMap;
use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;
use tokio::sync::{Notify, OwnedSemaphorePermit, Semaphore, oneshot, watch};
use tokio::task::JoinHandle;

/// How often progress reaches the database at most, per task.
pub const PROGRESS_WRITE_INTERVAL: Duration = Duration::from_millis(250);

/// How long shutdown lets running shards finish their units, unless
/// configured (`serve --shutdown-grace-seconds`, `worker --grace-seconds`).
pub const SHUTDOWN_GRACE: Duration = Duration::from_secs(10);

/// Parsed specs kept per process: a sweep's shards share their job's plan
/// instead of each parsing every point again.
const PLAN_CACHE: usize = 16;

/// What computes a job: the seam where tests put a job that panics and
/// benchmarks one that only sleeps. The defaults are the worker's own.
pub trait Executor: Send + Sync + 'static {
    /// A job in one piece (a simulation, an analysis).
    fn execute(&self, job: &Job, context: RunContext<'_>) -> Result<JobOutput, JobError>;

    /// One point of a sweep, within the steps `budget` still has.
    fn point(
        &self,
        plan: &SweepPlan,
        index: usize,
        cancel: &CancelToken,
        budget: &StepBudget,
    ) -> Result<SweepPoint, JobError> {
        sweep::evaluate_point(plan, index, cancel, budget)
    }

    /// One evaluation of a swarm, within the steps `budget` still has.
    fn score(
        &self,
        plan: &OptimizePlan,
        position: &[f64],
        cancel: &CancelToken,
        budget: &StepBudget,
    ) -> Result<Scored, JobError> {
        plan.score(position, cancel, budget)
    }
}

/// The real thing: the worker's `study` functions.
#[derive(Debug, Clone, Copy, Default)]
pub struct StudyExecutor;

impl Executor for StudyExecutor {
    fn execute(&self, job: &Job, context: RunContext<'_>) -> Result<JobOutput, JobError> {
        study::run(job, context)
    }
}

/// The dispatcher's settings.
#[derive(Debug, Clone)]
pub struct DispatchConfig {
    /// Tasks run at once (0: none, an API-only node).
    pub workers: usize,
    /// Threads of each slot's pool; `None`: [`threads_per_slot`].
    pub threads: Option<usize>,
    /// This process's name among the workers, kept on the tasks it runs.
    pub name: String,
    pub lease: Duration,
    pub heartbeat: Duration,
    pub poll: Duration,
    pub max_attempts: u32,
    /// How long shutdown lets running shards finish their units.
    pub grace: Duration,
    /// Nice value of the pool's threads (0: unchanged).
    pub worker_nice: i32,
    /// Job threads under SCHED_IDLE (the request-driven pool keeps its nice
    /// value only: a client is waiting on it).
    pub worker_idle: bool,
    pub limits: Limits,
}

/// How busy a running shard keeps its pool, for the rule that a server
/// starts a second shard of a job only once the first leaves a thread idle.
#[derive(Debug, Default)]
struct Load {
    /// Units not started yet (restored ones never are).
    unstarted: AtomicI64,
    in_flight: AtomicI64,
}

impl Load {
    fn begin(&self) {
        self.unstarted.fetch_sub(1, Ordering::SeqCst);
        self.in_flight.fetch_add(1, Ordering::SeqCst);
    }

    /// A unit ended: a thread of the pool may be idle now, which the claim
    /// loop wants to know.
    fn end(&self, wake: &Notify) {
        self.in_flight.fetch_sub(1, Ordering::SeqCst);
        wake.notify_one();
    }
}

/// A task running in this process.
#[derive(Debug)]
struct Running {
    attempt: i64,
    cancel: CancelToken,
    /// Set at shutdown: start no more units.
    stop: CancelToken,
    /// Set when shutdown (not a client, not a lost lease) stopped it.
    interrupted: Arc<AtomicBool>,
    /// The lease as last renewed, in microseconds.
    lease_until: Arc<AtomicI64>,
    load: Arc<Load>,
    /// `units` (sweep points, evaluations), `whole` or `finish`.
    kind: ShardKind,
}

type TaskKey = (Arc<str>, i64);

struct Inner {
    store: Store,
    config: DispatchConfig,
    threads: usize,
    /// One pool per slot; a running task owns its slot's pool.
    pools: Vec<rayon::ThreadPool>,
    /// Request-driven CPU work ([`Dispatcher::run_cpu`]).
    cpu: rayon::ThreadPool,
    executor: Arc<dyn Executor>,
    slots: Arc<Semaphore>,
    /// The slots whose pool is free: as many as `slots` has permits.
    free_slots: Mutex<Vec<usize>>,
    running: Mutex<HashMap<TaskKey, Running>>,
    plans: Mutex<Vec<(Arc<str>, Arc<Job>)>>,
    wake: Notify,
    shutdown: watch::Sender<bool>,
    /// Set once shutdown has stopped every task: the heartbeat loop ends.
    stopped: watch::Sender<bool>,
    writer: WriterSender,
    /// Where every state change of a job is published for live streams.
    events: EventHub,
    /// Units this process computed.
    units_done: Arc<AtomicU64>,
}

/// A handle on the dispatcher (cheap to clone).
#[derive(Clone)]
pub struct Dispatcher {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for Dispatcher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Dispatcher")
            .field("config", &self.inner.config)
            .finish_non_exhaustive()
    }
}

/// What an attempt came to, decided on the worker thread.
enum Outcome {
    /// The task's work is done.
    Done(Box<Finished>),
    Invalid(SpecError),
    Failed(String),
    Cancelled,
    /// The process's fault: retried.
    Internal(String),
}

/// A task's finished work, ready for its completion.
struct Finished {
    units: Vec<(i64, Arc<str>)>,
    restored: Option<i64>,
    computed: Option<i64>,
    wall_time: Duration,
    result: Option<StoredResult>,
    job: Arc<Job>,
}

fn lock<T>(mutex: &Mutex<T>) -> MutexGuard<'_, T> {
    // The maps and lists behind these locks hold no invariant a panic
    // could break half-way.
    mutex
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// The right to run one task: a permit and the pool that goes with it.
/// Dropping it hands the pool back before the permit, so a free permit
/// always finds a free pool.
struct Slot {
    index: usize,
    inner: Arc<Inner>,
    _permit: OwnedSemaphorePermit,
}

impl Slot {
    fn take(inner: &Arc<Inner>, permit: OwnedSemaphorePermit) -> Option<Slot> {
        let index = lock(&inner.free_slots).pop()?;
        Some(Slot {
            index,
            inner: inner.clone(),
            _permit: permit,
        })
    }

    fn pool(&self) -> &rayon::ThreadPool {
        &self.inner.pools[self.index]
    }
}

impl Drop for Slot {
    fn drop(&mut self) {
        lock(&self.inner.free_slots).push(self.index);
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

/// The problem stored when the processes gave up on a job.
fn exhausted_problem(max_attempts: u32, cause: &str) -> String {
    Problem::new(
        "job-internal-error",
        "The server failed to run the job",
        StatusCode::INTERNAL_SERVER_ERROR,
        format!("{cause}; gave up after {max_attempts} attempt(s)"),
    )
    .to_json()
}

/// The problem of a computation that failed.
fn failed_problem(reason: &str) -> String {
    Problem::new(
        "job-failed",
        "The computation failed",
        StatusCode::UNPROCESSABLE_ENTITY,
        reason.to_owned(),
    )
    .to_json()
}

/// Runs `f` on `pool` and awaits it; `None` if it panicked.
async fn on_pool<T, F>(pool: &rayon::ThreadPool, f: F) -> Option<T>
where
    T: Send + 'static,
    F: FnOnce() -> T + Send + 'static,
{
    let (tx, rx) = oneshot::channel();
    pool.spawn(move || {
        let _ = tx.send(std::panic::catch_unwind(AssertUnwindSafe(f)));
    });
    rx.await.ok()?.ok()
}

impl Dispatcher {
    /// Starts the claim loop, the heartbeat loop and the progress writer.
    pub fn start(
        store: Store,
        config: DispatchConfig,
        executor: Arc<dyn Executor>,
    ) -> std::io::Result<(Dispatcher, JoinHandle<()>)> {
        let workers = config.workers;
        let threads = config
            .threads
            .unwrap_or_else(|| threads_per_slot(workers, available_cores()))
            .max(1);
        let nice = config.worker_nice;
        tracing::debug!(
            workers,
            threads_per_slot = threads,
            "starting the worker pools"
        );
        let pool = |name: String, idle: bool, threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .thread_name(move |i| format!("{name}-{i}"))
                .start_handler(move |_| lower_priority(nice, idle))
                .build()
                .map_err(std::io::Error::other)
        };
        let pools = (0..workers)
            .map(|slot| {
                pool(
                    format!("chaoslab-worker-{slot}"),
                    config.worker_idle,
                    threads,
                )
            })
            .collect::<std::io::Result<Vec<_>>>()?;
        let cpu = pool(
            "chaoslab-cpu".to_owned(),
            false,
            threads_per_slot(workers.max(1), available_cores()),
        )?;
        let (writer, writer_rx) = tokio::sync::mpsc::unbounded_channel();
        let (shutdown, _) = watch::channel(false);
        let (stopped, _) = watch::channel(false);
        let events = EventHub::new();
        let lease = config.lease;
        let inner = Arc::new(Inner {
            store: store.clone(),
            config,
            threads,
            pools,
            cpu,
            executor,
            slots: Arc::new(Semaphore::new(workers)),
            free_slots: Mutex::new((0..workers).rev().collect()),
            running: Mutex::new(HashMap::new()),
            plans: Mutex::new(Vec::new()),
            wake: Notify::new(),
            shutdown,
            stopped,
            writer,
            events: events.clone(),
            units_done: Arc::new(AtomicU64::new(0)),
        });
        tokio::spawn(progress::run_writer(store, writer_rx, events, lease));
        let heartbeat = tokio::spawn(heartbeat_loop(inner.clone()));
        let claims = tokio::spawn(claim_loop(inner.clone()));
        let handle = tokio::spawn(async move {
            let _ = claims.await;
            let _ = heartbeat.await;
        });
        Ok((Dispatcher { inner }, handle))
    }

    /// Tells the claim loop that tasks were queued.
    pub fn wake(&self) {
        self.inner.wake.notify_one();
    }

    /// Stops every task of a job running in this process (after the store
    /// marked the job cancelled); no-op for jobs not running here.
    pub fn cancel(&self, id: &str) {
        for ((job, _), running) in lock(&self.inner.running).iter() {
            if **job == *id {
                running.cancel.cancel();
            }
        }
    }

    /// Jobs with a task running in this process.
    pub fn running(&self) -> usize {
        let running = lock(&self.inner.running);
        let mut jobs: Vec<&Arc<str>> = running.keys().map(|(job, _)| job).collect();
        jobs.sort_unstable();
        jobs.dedup();
        jobs.len()
    }

    /// Tasks running in this process.
    pub fn running_tasks(&self) -> usize {
        lock(&self.inner.running).len()
    }

    /// Slots: tasks that may run at once.
    pub fn workers(&self) -> usize {
        self.inner.config.workers
    }

    /// Compute threads in all (slots x threads per slot).
    pub fn threads(&self) -> usize {
        self.inner.config.workers * self.inner.threads
    }

    /// The hub the job changes of this process are published on.
    pub fn events(&self) -> &EventHub {
        &self.inner.events
    }

    /// Runs request-driven CPU work on its own pool (never under
    /// SCHED_IDLE: a client waits on it) and awaits it; `None` if it
    /// panicked.
    pub async fn run_cpu<T, F>(&self, f: F) -> Option<T>
    where
        T: Send + 'static,
        F: FnOnce() -> T + Send + 'static,
    {
        on_pool(&self.inner.cpu, f).await
    }

    /// [`run_cpu`](Self::run_cpu) for work that can stop early: `f` gets a
    /// cancel token that fires when the returned future is dropped (the
    /// client went away), so abandoned work ends within its next check.
    pub async fn run_cpu_cancellable<T, F>(&self, f: F) -> Option<T>
    where
        T: Send + 'static,
        F: FnOnce(&CancelToken) -> T + Send + 'static,
    {
        /// Fires the token unless the work finished first.
        struct CancelOnDrop(CancelToken);
        impl Drop for CancelOnDrop {
            fn drop(&mut self) {
                self.0.cancel();
            }
        }
        let cancel = CancelOnDrop(CancelToken::new());
        let token = cancel.0.clone();
        let result = self.run_cpu(move || f(&token)).await;
        drop(cancel);
        result
    }

    /// Stops claiming, lets running shards finish the units they started
    /// (within the configured grace; then stops them), puts what is left
    /// of them back in the queue, and flushes pending progress.
    pub async fn shutdown(&self) {
        let inner = &self.inner;
        let _ = inner.shutdown.send(true);
        let running = self.running_tasks();
        {
            let running = lock(&inner.running);
            for task in running.values() {
                task.interrupted.store(true, Ordering::SeqCst);
                task.stop.cancel();
            }
        }
        let all = u32::try_from(inner.config.workers).unwrap_or(u32::MAX);
        if running > 0 {
            tracing::info!(
                running,
                grace_s = inner.config.grace.as_secs_f64(),
                "shutting down: letting the units in flight finish"
            );
        }
        if tokio::time::timeout(inner.config.grace, inner.slots.acquire_many(all))
            .await
            .is_err()
        {
            tracing::warn!(
                running = self.running_tasks(),
                "units still running at the end of the grace period: stopping them"
            );
            for task in lock(&inner.running).values() {
                task.cancel.cancel();
            }
            let last = inner.config.lease.min(Duration::from_secs(10));
            if tokio::time::timeout(last, inner.slots.acquire_many(all))
                .await
                .is_err()
            {
                tracing::warn!(
                    running = self.running_tasks(),
                    "tasks did not stop in time; their leases will expire and requeue them"
                );
            }
        }
        flush_writer(inner).await;
        let _ = inner.stopped.send(true);
    }
}

/// All the job threads of a server at most, over every slot's pool.
const MAX_JOB_THREADS: usize = 2048;

fn available_cores() -> usize {
    std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
}

/// Threads of each slot's pool: as many as there are workers (a lone sweep
/// may then use every core the server was given), never more than the
/// machine's cores, and fewer when the slots times their threads would
/// pass [`MAX_JOB_THREADS`]: the pools are `workers` squared threads, and
/// a 64-core machine would otherwise start 4 096 of them.
pub fn threads_per_slot(workers: usize, cores: usize) -> usize {
    let workers = workers.max(1);
    workers
        .min(cores.max(1))
        .min((MAX_JOB_THREADS / workers).max(1))
}

/// Lowers the calling thread's scheduling priority: the job threads yield
/// the CPU to the API's threads whenever both want it, so request latency
/// holds up while every core computes (and jobs lose nothing when the API
/// is idle).
///
/// A nice value still lets a running job thread finish its time slice
/// before a woken request thread gets the core (measured: submissions p50
/// 2.4 ms with both cores computing at nice 10); a SCHED_IDLE thread is
/// preempted the moment a normal one wakes (p50 0.46 ms), but then gets
/// nothing while any other process on the machine is busy, so it is the
/// operator's choice (`--worker-idle`).
#[cfg(target_os = "linux")]
fn lower_priority(nice: i32, idle: bool) {
    if idle {
        use thread_priority::unix::{
            NormalThreadSchedulePolicy, ThreadSchedulePolicy, set_thread_priority_and_policy,
            thread_native_id,
        };
        static WARNED: std::sync::Once = std::sync::Once::new();
        let idle_policy = ThreadSchedulePolicy::Normal(NormalThreadSchedulePolicy::Idle);
        // The crate sets the policy, then the nice value it thinks goes with
        // it (0), which fails without privileges under an inherited positive
        // nice: only the policy matters here.
        if let Err(e) = set_thread_priority_and_policy(
            thread_native_id(),
            thread_priority::ThreadPriority::Min,
            idle_policy,
        ) && thread_priority::unix::thread_schedule_policy().ok() != Some(idle_policy)
        {
            WARNED.call_once(|| {
                tracing::warn!(error = ?e, "cannot put the job threads under SCHED_IDLE");
            });
        }
    }
    if nice == 0 {
        return;
    }
    let thread = rustix::thread::gettid();
    // Never raise a priority someone already lowered further.
    if rustix::process::getpriority_process(Some(thread)).is_ok_and(|current| current >= nice) {
        return;
    }
    if let Err(e) = rustix::process::setpriority_process(Some(thread), nice) {
        tracing::warn!(error = %e, nice, "cannot lower the job threads' priority");
    }
}

#[cfg(not(target_os = "linux"))]
fn lower_priority(_nice: i32, _idle: bool) {}

/// Logs a failed queue operation: a warning while the database is out of
/// reach (the loop tries again on its next round, and nothing is lost), an
/// error otherwise.
fn store_failed(e: &StoreError, what: &'static str) {
    if e.is_unavailable() {
        tracing::warn!(error = %e, "{what}: the database is unavailable");
    } else {
        tracing::error!(error = %e, "{what}");
    }
}

async fn wait_for(rx: &mut watch::Receiver<bool>) {
    let _ = rx.wait_for(|stop| *stop).await;
}

/// Jobs of which a shard runs here with no thread of its pool idle: a
/// server with pools of several threads takes no other shard of those
/// (see the module's documentation). Single-thread slots take any.
fn busy_jobs(inner: &Inner) -> Vec<Arc<str>> {
    if inner.threads <= 1 {
        return Vec::new();
    }
    let threads = inner.threads as i64;
    let running = lock(&inner.running);
    let mut jobs: Vec<Arc<str>> = running
        .iter()
        .filter(|(_, r)| {
            r.kind != ShardKind::Units
                || r.load.unstarted.load(Ordering::SeqCst) > 0
                || r.load.in_flight.load(Ordering::SeqCst) >= threads
        })
        .map(|((job, _), _)| job.clone())
        .collect();
    jobs.sort_unstable();
    jobs.dedup();
    jobs
}

async fn claim_loop(inner: Arc<Inner>) {
    let mut stop = inner.shutdown.subscribe();
    let lease = micros(inner.config.lease);
    'slots: loop {
        if inner.config.workers == 0 {
            break;
        }
        let permit = tokio::select! {
            permit = inner.slots.clone().acquire_owned() => match permit {
                Ok(permit) => permit,
                Err(_) => break,
            },
            () = wait_for(&mut stop) => break,
        };
        let mut permits = vec![permit];
        loop {
            if *stop.borrow() {
                break 'slots;
            }
            let busy = busy_jobs(&inner);
            // Single-thread slots claim for every free one in one round
            // trip; a server's pools take one shard at a time.
            if busy.is_empty() && inner.threads <= 1 {
                while let Ok(more) = inner.slots.clone().try_acquire_owned() {
                    permits.push(more);
                }
            }
            let exclude: Vec<&str> = busy.iter().map(|j| &**j).collect();
            let now = now_micros();
            let request = ClaimRequest {
                now,
                lease_until: now.saturating_add(lease),
                limit: permits.len(),
                exclude_jobs: &exclude,
                worker: &inner.config.name,
            };
            let claimed = tokio::select! {
                claimed = tokio::time::timeout(inner.config.lease, inner.store.claim(&request)) => claimed,
                () = wait_for(&mut stop) => break 'slots,
            };
            match claimed {
                Ok(Ok(claimed)) if !claimed.is_empty() => {
                    for task in claimed {
                        let Some(permit) = permits.pop() else {
                            tracing::error!("a claim returned more tasks than it asked for");
                            break;
                        };
                        let Some(slot) = Slot::take(&inner, permit) else {
                            tracing::error!(
                                "a worker permit without a free pool: claiming stopped"
                            );
                            break 'slots;
                        };
                        tokio::spawn(run_task(inner.clone(), task, slot));
                    }
                    if permits.is_empty() {
                        continue 'slots;
                    }
                    // Fewer tasks than free slots: the rest wait below.
                    permits.truncate(1);
                }
                Ok(Ok(_)) => permits.truncate(1),
                Ok(Err(e)) => store_failed(&e, "claiming a task failed"),
                Err(_) => tracing::warn!("claiming a task timed out: the database is out of reach"),
            }
            tokio::select! {
                () = inner.wake.notified() => {}
                () = tokio::time::sleep(inner.config.poll) => {}
                () = wait_for(&mut stop) => break 'slots,
            }
        }
    }
}

async fn heartbeat_loop(inner: Arc<Inner>) {
    let mut stopped = inner.stopped.subscribe();
    let problem = exhausted_problem(
        inner.config.max_attempts,
        "the job's process stopped (its lease expired)",
    );
    // A heartbeat that does not answer within this is given up on (a
    // network cut leaves queries hanging until TCP gives up, far later).
    let patience = inner.config.heartbeat.max(Duration::from_secs(1));
    loop {
        reap_expired(&inner, &problem, patience).await;
        tokio::select! {
            () = tokio::time::sleep(inner.config.heartbeat) => {}
            () = wait_for(&mut stopped) => break,
        }
        // Even with nothing running: the heartbeat also renews this
        // process's row among the live servers.
        let held: Vec<(TaskKey, i64)> = lock(&inner.running)
            .iter()
            .map(|(key, r)| (key.clone(), r.attempt))
            .collect();
        let now = now_micros();
        let until = now.saturating_add(micros(inner.config.lease));
        let tasks: Vec<TaskRef<'_>> = held
            .iter()
            .map(|((job, task), attempt)| TaskRef {
                job_id: job,
                task: *task,
                attempt: *attempt,
            })
            .collect();
        let units = i64::try_from(inner.units_done.load(Ordering::Relaxed)).unwrap_or(i64::MAX);
        let beat = inner.store.heartbeat(&tasks, now, until, units);
        match tokio::time::timeout(patience, beat).await {
            Ok(Ok(still)) => {
                let running = lock(&inner.running);
                for ((key, attempt), holds) in held.iter().zip(still) {
                    let Some(r) = running.get(key).filter(|r| r.attempt == *attempt) else {
                        continue;
                    };
                    if holds {
                        r.lease_until.store(until, Ordering::SeqCst);
                    } else {
                        tracing::info!(job = %key.0, shard = key.1, attempt, "attempt lost its shard; abandoning it");
                        r.cancel.cancel();
                    }
                }
            }
            failed => {
                match failed {
                    Ok(Err(e)) => store_failed(&e, "heartbeat failed"),
                    _ => tracing::warn!("heartbeat timed out: the database is out of reach"),
                }
                // Past the lease it last renewed an attempt may have been
                // taken over: stop it, it can write nothing anyway.
                let now = now_micros();
                for ((job, task), r) in lock(&inner.running).iter() {
                    if r.lease_until.load(Ordering::SeqCst) < now && !r.cancel.is_cancelled() {
                        tracing::warn!(job = %job, shard = task, attempt = r.attempt, "lease ran out without a heartbeat; abandoning the shard");
                        r.cancel.cancel();
                    }
                }
            }
        }
    }
}

async fn reap_expired(inner: &Inner, problem: &str, patience: Duration) {
    let reaped = inner
        .store
        .requeue_expired(now_micros(), inner.config.max_attempts, problem);
    match tokio::time::timeout(patience, reaped).await {
        Ok(Ok(expired)) => {
            for (job, task) in &expired.requeued_tasks {
                tracing::warn!(job = %job, shard = task, "lease expired: requeued");
            }
            for id in &expired.requeued {
                inner.events.requeued(id);
            }
            for id in &expired.failed {
                tracing::error!(job = %id, "lease expired with no attempts left: failed");
                inner.events.finished(id, JobStatus::Failed, Some(problem));
            }
            if !expired.requeued_tasks.is_empty() {
                inner.events.shards_queued();
                inner.wake.notify_one();
            }
        }
        Ok(Err(e)) => store_failed(&e, "requeueing expired leases failed"),
        Err(_) => tracing::warn!("requeueing expired leases timed out"),
    }
}

/// Puts back in the queue every task a dead server left running, called at
/// start-up before the dispatcher claims anything, instead of waiting for
/// the leases to run out (see [`crate::instance`]): with `now` (PostgreSQL)
/// the tasks of servers the database counts as dead and expired leases;
/// without (SQLite, a server alone on its file) every running task. The
/// dead attempt counts, as it would have had its lease run out, so a job
/// that keeps killing its server fails in the end.
pub async fn requeue_orphans(
    store: &Store,
    max_attempts: u32,
    now: Option<i64>,
) -> Result<crate::store::Expired, StoreError> {
    let problem = exhausted_problem(max_attempts, "the job's server stopped while running it");
    let orphans = store
        .requeue_expired(now.unwrap_or(i64::MAX), max_attempts, &problem)
        .await?;
    for (job, task) in &orphans.requeued_tasks {
        tracing::warn!(job = %job, shard = task, "left running by a server that stopped: requeued");
    }
    for id in &orphans.failed {
        tracing::error!(job = %id, "left running by a server that stopped, no attempts left: failed");
    }
    Ok(orphans)
}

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

/// Whether a completion refused by the fence was this attempt's own,
/// committed by a try whose answer the connection lost.
async fn committed_earlier(store: &Store, task: TaskRef<'_>) -> Result<bool, StoreError> {
    Ok(store
        .tasks(task.job_id)
        .await?
        .iter()
        .any(|t| t.task == task.task && t.attempts == task.attempt && t.status == "done"))
}

/// The job's plan, parsed once per process (on `pool`: a large sweep's
/// points take a while to check).
async fn plan_of(
    inner: &Inner,
    claimed: &Claimed,
    pool: &rayon::ThreadPool,
) -> Result<Arc<Job>, Outcome> {
    let id: Arc<str> = Arc::from(claimed.job_id.as_str());
    if let Some((_, job)) = lock(&inner.plans).iter().find(|(j, _)| *j == id) {
        return Ok(job.clone());
    }
    let spec = claimed.spec.clone();
    let limits = inner.config.limits;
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
struct StageGather<'a> {
    job: Arc<Job>,
    pool: &'a rayon::ThreadPool,
}

impl Gather for StageGather<'_> {
    async fn gather(&self, input: StageInput) -> Result<StageOutcome, StoreError> {
        let job = self.job.clone();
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

async fn run_task(inner: Arc<Inner>, claimed: Claimed, slot: Slot) {
    let job_id: Arc<str> = Arc::from(claimed.job_id.as_str());
    let key: TaskKey = (job_id.clone(), claimed.task);
    let attempt = claimed.attempt;
    let kind = ShardKind::from_name(&claimed.task_kind).unwrap_or(ShardKind::Whole);
    let cancel = CancelToken::new();
    let stop = CancelToken::new();
    let interrupted = Arc::new(AtomicBool::new(false));
    let load = Arc::new(Load::default());
    load.unstarted.store(claimed.count, Ordering::SeqCst);
    let lease_until = Arc::new(AtomicI64::new(
        now_micros().saturating_add(micros(inner.config.lease)),
    ));
    lock(&inner.running).insert(
        key.clone(),
        Running {
            attempt,
            cancel: cancel.clone(),
            stop: stop.clone(),
            interrupted: interrupted.clone(),
            lease_until,
            load: load.clone(),
            kind,
        },
    );
    if *inner.shutdown.borrow() {
        // Claimed just as shutdown began, which may have missed it.
        interrupted.store(true, Ordering::SeqCst);
        stop.cancel();
    }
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
    let outcome = execute(&inner, &slot, &claimed, kind, &task, &cancel, &stop, &load).await;
    let shard = claimed.task;
    let units = format!("{}..{}", claimed.first, claimed.first + claimed.count);
    let now = now_micros();
    let store = &inner.store;
    let patience = inner.config.lease;
    let fence = task.task_ref();
    let written = match outcome {
        Outcome::Done(finished) => {
            let records: Vec<PointRecord<'_>> = finished
                .units
                .iter()
                .map(|(index, data)| PointRecord {
                    task: fence,
                    index: *index,
                    data,
                })
                .collect();
            let done = TaskDone {
                units: records,
                units_restored: finished.restored,
                units_computed: finished.computed,
                wall_time_us: micros(finished.wall_time),
                result: finished.result,
                worker: &inner.config.name,
            };
            let range =
                shard::stage_units(&finished.job, u64::try_from(claimed.stage).unwrap_or(0));
            let range = i64::try_from(range.start).unwrap_or(i64::MAX)
                ..i64::try_from(range.end).unwrap_or(i64::MAX);
            let gather = StageGather {
                job: finished.job.clone(),
                pool: slot.pool(),
            };
            let completed = with_retries("completion", patience, || {
                store.complete_task(fence, &done, range.clone(), now, &gather)
            })
            .await;
            let completed = match completed {
                // A retry after a connection lost at the commit finds the
                // first try's commit: it did hold the task.
                Ok(Completion::Fenced) => committed_earlier(store, fence).await.map(|held| {
                    if held {
                        Completion::Recorded
                    } else {
                        Completion::Fenced
                    }
                }),
                other => other,
            };
            completed.map(|completion| {
                let wall_time_s = finished.wall_time.as_secs_f64();
                match &completion {
                    Completion::Fenced => {
                        tracing::info!(job = %job_id, shard, units, attempt, "shard done, but it was no longer this attempt's: dropped");
                    }
                    Completion::Recorded => {
                        tracing::info!(job = %job_id, shard, units, attempt, wall_time_s, "shard done");
                    }
                    Completion::NextStage { tasks } => {
                        tracing::info!(job = %job_id, shard, units, attempt, wall_time_s, next_stage_shards = tasks, "shard done; stage gathered");
                        inner.events.shards_queued();
                        inner.wake.notify_one();
                    }
                    Completion::Succeeded => {
                        tracing::info!(job = %job_id, shard, units, attempt, wall_time_s, "shard done");
                        tracing::info!(job = %job_id, attempt, held = true, "job succeeded");
                        inner.events.finished(&job_id, JobStatus::Succeeded, None);
                    }
                    Completion::Failed(problem) => {
                        tracing::info!(job = %job_id, shard, attempt, "job failed when its stage was gathered");
                        inner.events.finished(&job_id, JobStatus::Failed, Some(problem));
                    }
                }
            })
        }
        Outcome::Invalid(e) => {
            let problem = Problem::invalid_spec(&e).to_json();
            with_retries("failure", patience, || store.fail_job(fence, &problem, now))
                .await
                .map(|held| {
                    if held {
                        inner
                            .events
                            .finished(&job_id, JobStatus::Failed, Some(&problem));
                    }
                    tracing::info!(job = %job_id, attempt, error = %e, "job spec invalid");
                })
        }
        Outcome::Failed(reason) => {
            let problem = failed_problem(&reason);
            with_retries("failure", patience, || store.fail_job(fence, &problem, now))
                .await
                .map(|held| {
                    if held {
                        inner
                            .events
                            .finished(&job_id, JobStatus::Failed, Some(&problem));
                    }
                    tracing::info!(job = %job_id, shard, attempt, %reason, "job failed");
                })
        }
        Outcome::Cancelled if interrupted.load(Ordering::SeqCst) => {
            // The units that finished on the way out are saved before the
            // shard goes back: its next attempt restores them.
            flush_writer(&inner).await;
            let now = now_micros();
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
        Outcome::Internal(cause) => {
            tracing::error!(job = %job_id, shard, attempt, %cause, "task attempt failed inside the process");
            let problem = exhausted_problem(
                inner.config.max_attempts,
                "the server failed while running the job",
            );
            with_retries("release", patience, || {
                store.release_failed_attempt(fence, inner.config.max_attempts, &problem, now)
            })
            .await
            .map(|release| {
                match release {
                    Release::Requeued { job_queued: true } => inner.events.requeued(&job_id),
                    Release::Requeued { job_queued: false } => inner.events.shards_queued(),
                    Release::Failed => {
                        inner
                            .events
                            .finished(&job_id, JobStatus::Failed, Some(&problem))
                    }
                    Release::Stale => {}
                }
                if matches!(release, Release::Requeued { .. }) {
                    inner.wake.notify_one();
                }
                tracing::warn!(job = %job_id, shard, attempt, ?release, "released the attempt");
            })
        }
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

/// Waits until everything sent to the progress writer is written.
async fn flush_writer(inner: &Inner) {
    let (tx, rx) = oneshot::channel();
    if inner.writer.send(WriterMessage::Flush(tx)).is_ok() {
        let _ = rx.await;
    }
}

/// Runs one attempt of a task on its slot's pool.
#[expect(
    clippy::too_many_arguments,
    reason = "the attempt's parts, each used once"
)]
async fn execute(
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
    let restore = match (kind, &*job) {
        (ShardKind::Units, _) => Some(range.clone()),
        (ShardKind::Whole, Job::Sweep(_)) => Some(0..claimed.progress_total),
        (ShardKind::Finish, Job::Optimize(plan)) => Some(0..plan.evaluations() as i64),
        _ => None,
    };
    let restored = match restore {
        Some(range) => {
            let read = inner.store.units(&task.job, range);
            match tokio::time::timeout(inner.config.lease, read).await {
                Ok(Ok(units)) => units,
                Ok(Err(e)) => return Outcome::Internal(format!("loading the checkpoint: {e}")),
                Err(_) => return Outcome::Internal("loading the checkpoint timed out".into()),
            }
        }
        None => Vec::new(),
    };
    load.unstarted
        .fetch_sub(restored.len() as i64, Ordering::SeqCst);
    let log = UnitLog::new(
        task.clone(),
        restored,
        inner.writer.clone(),
        inner.units_done.clone(),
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
    let job_for_run = job.clone();
    let (tx, rx) = oneshot::channel();
    slot.pool().spawn(move || {
        let outcome = std::panic::catch_unwind(AssertUnwindSafe(|| {
            let started = std::time::Instant::now();
            let limited = RateLimited::new(&sink, PROGRESS_WRITE_INTERVAL);
            let ran = run_shard(
                &*executor,
                &job_for_run,
                kind,
                claimed_range(&range),
                state.as_deref(),
                &log,
                &limited,
                &cancel,
                &stop,
                (&load, &wake.wake),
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
                        restored: checkpointed.then_some(restored),
                        computed: checkpointed.then_some(computed.len() as i64),
                        units: if result.is_some() {
                            Vec::new()
                        } else {
                            computed
                        },
                        wall_time,
                        result,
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

/// The work of one shard, on the current (the slot's) pool: the job's
/// result for a whole job or a swarm's finish, `None` for a range of units
/// (each recorded in `log` as it finishes).
#[expect(
    clippy::too_many_arguments,
    reason = "the attempt's parts, each used once"
)]
fn run_shard(
    executor: &dyn Executor,
    job: &Job,
    kind: ShardKind,
    range: std::ops::Range<usize>,
    state: Option<&str>,
    log: &UnitLog,
    progress: &RateLimited<'_>,
    cancel: &CancelToken,
    stop: &CancelToken,
    // Units starting and ending, for the claim loop's rule on a second
    // shard of the same job.
    (load, wake): (&Load, &Notify),
) -> Result<Option<JobResult>, JobError> {
    let stage_error = |e: StageError| match e {
        StageError::Job(e) => e,
        StageError::Damaged { .. } => JobError::Failed {
            reason: e.to_string(),
        },
    };
    match (kind, job) {
        (ShardKind::Units, Job::Sweep(plan)) => {
            let units = SweepUnits(log);
            let context = RunContext {
                progress,
                cancel,
                checkpoint: Some(&units),
            };
            // Each shard's points share a budget of the job's whole
            // --max-job-steps: a bound per shard, not across a job's shards
            // (the parse-time check bounds the whole job when its cost is
            // known in advance).
            let budget = StepBudget::new(plan.max_job_steps);
            sweep::run_points(plan, range, &context, stop, &|i, c| {
                load.begin();
                let point = executor.point(plan, i, c, &budget);
                load.end(wake);
                point
            })?;
            Ok(None)
        }
        (ShardKind::Units, Job::Optimize(plan)) => {
            let swarm = shard::swarm_state(plan, state).map_err(stage_error)?;
            let restored: HashMap<usize, Scored> = log.decoded();
            let budget = StepBudget::new(plan.max_job_steps());
            shard::run_generation(
                plan,
                &swarm,
                range,
                &restored,
                progress,
                cancel,
                stop,
                &|x, c| {
                    load.begin();
                    let scored = executor.score(plan, x, c, &budget);
                    load.end(wake);
                    scored
                },
                &|i, s| log.record_value(i, s),
            )?;
            Ok(None)
        }
        (ShardKind::Finish, Job::Optimize(plan)) => {
            let units: Vec<(u64, String)> = log
                .restored
                .iter()
                .map(|(i, d)| (u64::try_from(*i).unwrap_or(u64::MAX), d.clone()))
                .collect();
            shard::finish_swarm(plan, state, &units, cancel)
                .map(Some)
                .map_err(stage_error)
        }
        (_, job) => {
            let units = SweepUnits(log);
            let context = RunContext {
                progress,
                cancel,
                checkpoint: matches!(job, Job::Sweep(_)).then_some(&units as _),
            };
            Ok(Some(executor.execute(job, context)?.result))
        }
    }
}

#[cfg(test)]
mod tests;
