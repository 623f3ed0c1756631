//! The dispatcher: claims queued jobs, runs them on rayon pools, and
//! writes their outcome back under the attempt's fence.
//!
//! It is the queue's only consumer and keeps the HTTP layer out of the
//! job's life: handlers talk to the store and at most [`Dispatcher::wake`]
//! or [`Dispatcher::cancel`] it. A semaphore with one permit per worker
//! bounds the jobs running at once; a permit is taken before a claim, so a
//! job is never claimed (and its lease never starts) while it would only
//! wait for a thread. Each permit comes with a slot, and each slot has a
//! rayon pool of its own, as many threads as there are workers (see
//! [`threads_per_slot`] for the bound on big machines): a sweep
//! spreads over every thread of its pool, and on one shared pool the job
//! claimed beside it waited in rayon's global queue until the sweep had no
//! work left to hand out (rayon's threads steal from each other before
//! they look there). With a pool per slot the kernel shares the cores
//! between the running jobs, and a quick simulation finishes beside an
//! hour-long sweep. Each attempt runs in `pool.spawn` under `catch_unwind`
//! and answers on a oneshot channel, so no CPU work runs on a tokio thread
//! and a panic is an outcome, not a dead server.
//!
//! Outcomes map to the retry policy: a spec the worker rejects or a
//! computation that fails is deterministic and fails the job for good; a
//! panic or a store error is the server's fault and the job goes back to
//! the queue until `max_attempts` is spent. A lease, renewed by the
//! heartbeat loop, covers the attempt; if the process dies the lease runs
//! out and the reaper (at start-up and on every heartbeat tick) requeues
//! the job, whose sweep checkpoint lets it resume. A heartbeat that finds
//! the attempt fenced out (cancelled, requeued) fires the job's cancel
//! token, so lost work stops promptly.
//!
//! The pool's threads run at a lower priority (nice 10 by default), so a
//! machine busy with jobs still answers requests promptly.
//!
//! Shutdown stops claiming, fires every running job's token with an
//! "interrupted" mark, waits (bounded) for the threads, and puts the
//! interrupted attempts back in the queue without counting them.

pub mod progress;

use crate::error::Problem;
use crate::events::EventHub;
use crate::store::{
    Claimed, JobStatus, Release, Store, StoreError, StoredResult, Success, micros, now_micros,
};
use axum::http::StatusCode;
use chaoslab_worker::control::{CancelToken, RateLimited};
use chaoslab_worker::study::{
    self, Job, JobError, JobOutput, Limits, RunContext, SpecError, SweepCheckpoint,
};
use progress::{ProgressSink, StoreCheckpoint, WriterMessage, WriterSender};
use std::collections::HashMap;
use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;
use tokio::sync::{Notify, OwnedSemaphorePermit, Semaphore, oneshot, watch};
use tokio::task::JoinHandle;

/// How often progress reaches the database at most, per job.
pub const PROGRESS_WRITE_INTERVAL: Duration = Duration::from_millis(250);

/// How long shutdown waits for interrupted jobs before leaving them to
/// their leases, unless configured (`--shutdown-grace-seconds`).
pub const SHUTDOWN_GRACE: Duration = Duration::from_secs(10);

/// Runs one checked job: the seam where tests put a job that panics.
pub trait Executor: Send + Sync + 'static {
    fn execute(&self, job: &Job, context: RunContext<'_>) -> Result<JobOutput, JobError>;
}

/// The real thing: the worker's `study::run`.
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
    pub workers: usize,
    pub lease: Duration,
    pub heartbeat: Duration,
    pub poll: Duration,
    pub max_attempts: u32,
    /// Nice value of the pool's threads (0: unchanged).
    pub worker_nice: i32,
    /// Job threads under SCHED_IDLE (the request-driven pool keeps its nice
    /// value only: a client is waiting on it).
    pub worker_idle: bool,
    pub limits: Limits,
    /// How long shutdown waits for interrupted jobs to stop.
    pub shutdown_grace: Duration,
}

/// A job running in this process.
#[derive(Debug)]
struct Running {
    attempt: i64,
    cancel: CancelToken,
    /// Set when shutdown (not a client) stopped it.
    interrupted: Arc<AtomicBool>,
}

struct Inner {
    store: Store,
    config: DispatchConfig,
    /// One pool per slot; a running job owns its slot's pool.
    pools: Vec<rayon::ThreadPool>,
    /// Request-driven CPU work ([`Dispatcher::run_cpu`]).
    cpu: rayon::ThreadPool,
    executor: Arc<dyn Executor>,
    slots: Arc<Semaphore>,
    /// The slots whose pool is free: as many as `slots` has permits.
    free_slots: Mutex<Vec<usize>>,
    running: Mutex<HashMap<Arc<str>, Running>>,
    wake: Notify,
    shutdown: watch::Sender<bool>,
    writer: WriterSender,
    /// Where every state change of a job is published for live streams.
    events: EventHub,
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
    /// `checkpoint`: a sweep's (points restored, points computed).
    Succeeded {
        result: StoredResult,
        wall_time: Duration,
        checkpoint: Option<(u64, u64)>,
    },
    Invalid(SpecError),
    Failed(String),
    Cancelled,
    /// The server's fault: retried.
    Internal(String),
}

fn lock<T>(mutex: &Mutex<T>) -> MutexGuard<'_, T> {
    // The running map and the free-slot list hold no invariant a panic
    // could break half-way.
    mutex
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// The right to run one job: a permit and the pool that goes with it.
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

/// The problem stored when the server gave up on a job.
fn exhausted_problem(max_attempts: u32, cause: &str) -> String {
    Problem::new(
        "job-internal-error",
        "The server failed to run the job",
        StatusCode::INTERNAL_SERVER_ERROR,
        format!("{cause}; gave up after {max_attempts} attempt(s)"),
    )
    .to_json()
}

impl Dispatcher {
    /// Starts the claim loop, the heartbeat loop and the progress writer.
    pub fn start(
        store: Store,
        config: DispatchConfig,
        executor: Arc<dyn Executor>,
    ) -> std::io::Result<(Dispatcher, JoinHandle<()>)> {
        let workers = config.workers.max(1);
        let threads = threads_per_slot(workers, available_cores());
        let nice = config.worker_nice;
        tracing::debug!(
            workers,
            threads_per_slot = threads,
            "starting the worker pools"
        );
        let pool = |name: String, idle: bool| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .thread_name(move |i| format!("{name}-{i}"))
                .start_handler(move |_| lower_priority(nice, idle))
                .build()
                .map_err(std::io::Error::other)
        };
        let pools = (0..workers)
            .map(|slot| pool(format!("chaoslab-worker-{slot}"), config.worker_idle))
            .collect::<std::io::Result<Vec<_>>>()?;
        let cpu = pool("chaoslab-cpu".to_owned(), false)?;
        let (writer, writer_rx) = tokio::sync::mpsc::unbounded_channel();
        let (shutdown, _) = watch::channel(false);
        let events = EventHub::new();
        let inner = Arc::new(Inner {
            store: store.clone(),
            config: DispatchConfig { workers, ..config },
            pools,
            cpu,
            executor,
            slots: Arc::new(Semaphore::new(workers)),
            free_slots: Mutex::new((0..workers).rev().collect()),
            running: Mutex::new(HashMap::new()),
            wake: Notify::new(),
            shutdown,
            writer,
            events: events.clone(),
        });
        tokio::spawn(progress::run_writer(store, writer_rx, events));
        let heartbeat = tokio::spawn(heartbeat_loop(inner.clone()));
        let claims = tokio::spawn(claim_loop(inner.clone()));
        let handle = tokio::spawn(async move {
            let _ = claims.await;
            let _ = heartbeat.await;
        });
        Ok((Dispatcher { inner }, handle))
    }

    /// Tells the claim loop that a job was queued.
    pub fn wake(&self) {
        self.inner.wake.notify_one();
    }

    /// Stops a running job of this process (after the store marked it
    /// cancelled); no-op for jobs not running here.
    pub fn cancel(&self, id: &str) {
        if let Some(running) = lock(&self.inner.running).get(id) {
            running.cancel.cancel();
        }
    }

    /// Jobs running in this process.
    pub fn running(&self) -> usize {
        lock(&self.inner.running).len()
    }

    pub fn workers(&self) -> usize {
        self.inner.config.workers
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
        let (tx, rx) = oneshot::channel();
        self.inner.cpu.spawn(move || {
            let _ = tx.send(std::panic::catch_unwind(AssertUnwindSafe(f)));
        });
        rx.await.ok()?.ok()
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

    /// Stops claiming, interrupts running jobs and requeues them, and
    /// flushes pending progress.
    pub async fn shutdown(&self) {
        let inner = &self.inner;
        let _ = inner.shutdown.send(true);
        {
            let running = lock(&inner.running);
            for job in running.values() {
                job.interrupted.store(true, Ordering::SeqCst);
                job.cancel.cancel();
            }
        }
        let all = u32::try_from(inner.config.workers).unwrap_or(u32::MAX);
        match tokio::time::timeout(inner.config.shutdown_grace, inner.slots.acquire_many(all)).await
        {
            Ok(_) => {}
            Err(_) => tracing::warn!(
                running = self.running(),
                "jobs did not stop in time; their leases will expire and requeue them"
            ),
        }
        let (tx, rx) = oneshot::channel();
        if inner.writer.send(WriterMessage::Flush(tx)).is_ok() {
            let _ = rx.await;
        }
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

async fn wait_shutdown(rx: &mut watch::Receiver<bool>) {
    let _ = rx.wait_for(|stop| *stop).await;
}

async fn claim_loop(inner: Arc<Inner>) {
    let mut stop = inner.shutdown.subscribe();
    let lease = micros(inner.config.lease);
    'slots: loop {
        let permit = tokio::select! {
            permit = inner.slots.clone().acquire_owned() => match permit {
                Ok(permit) => permit,
                Err(_) => break,
            },
            () = wait_shutdown(&mut stop) => break,
        };
        let Some(slot) = Slot::take(&inner, permit) else {
            tracing::error!("a worker permit without a free pool: claiming stopped");
            break;
        };
        loop {
            if *stop.borrow() {
                break 'slots;
            }
            let now = now_micros();
            match inner.store.claim(now, now.saturating_add(lease)).await {
                Ok(Some(claimed)) => {
                    tokio::spawn(run_attempt(inner.clone(), claimed, slot));
                    continue 'slots;
                }
                Ok(None) => {}
                Err(e) => store_failed(&e, "claiming a job failed"),
            }
            tokio::select! {
                () = inner.wake.notified() => {}
                () = tokio::time::sleep(inner.config.poll) => {}
                () = wait_shutdown(&mut stop) => break 'slots,
            }
        }
    }
}

async fn heartbeat_loop(inner: Arc<Inner>) {
    let mut stop = inner.shutdown.subscribe();
    let problem = exhausted_problem(
        inner.config.max_attempts,
        "the job's process stopped (its lease expired)",
    );
    loop {
        reap_expired(&inner, &problem).await;
        tokio::select! {
            () = tokio::time::sleep(inner.config.heartbeat) => {}
            () = wait_shutdown(&mut stop) => break,
        }
        // Even with nothing running: on PostgreSQL the heartbeat also
        // renews this server's row among the live servers.
        let held: Vec<(Arc<str>, i64)> = lock(&inner.running)
            .iter()
            .map(|(id, r)| (id.clone(), r.attempt))
            .collect();
        let now = now_micros();
        let attempts: Vec<(&str, i64)> = held.iter().map(|(id, a)| (&**id, *a)).collect();
        match inner
            .store
            .heartbeat(
                &attempts,
                now,
                now.saturating_add(micros(inner.config.lease)),
            )
            .await
        {
            Ok(still) => {
                let running = lock(&inner.running);
                for ((id, attempt), holds) in held.iter().zip(still) {
                    if !holds && let Some(r) = running.get(id).filter(|r| r.attempt == *attempt) {
                        tracing::info!(job = %id, attempt, "attempt lost its job; stopping it");
                        r.cancel.cancel();
                    }
                }
            }
            Err(e) => store_failed(&e, "heartbeat failed"),
        }
    }
}

async fn reap_expired(inner: &Inner, problem: &str) {
    match inner
        .store
        .requeue_expired(now_micros(), inner.config.max_attempts, problem)
        .await
    {
        Ok(expired) => {
            for id in &expired.requeued {
                tracing::warn!(job = %id, "lease expired: requeued");
                inner.events.requeued(id);
            }
            for id in &expired.failed {
                tracing::error!(job = %id, "lease expired with no attempts left: failed");
                inner.events.finished(id, JobStatus::Failed, Some(problem));
            }
            if !expired.requeued.is_empty() {
                inner.wake.notify_one();
            }
        }
        Err(e) => store_failed(&e, "requeueing expired leases failed"),
    }
}

/// Puts back in the queue every job a dead server left running, called at
/// start-up before the dispatcher claims anything, instead of waiting for
/// the leases to run out (see [`crate::instance`]): with `now` (PostgreSQL)
/// the jobs of servers the database counts as dead and expired leases;
/// without (SQLite, a server alone on its file) every running job. The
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
    for id in &orphans.requeued {
        tracing::warn!(job = %id, "left running by a server that stopped: requeued");
    }
    for id in &orphans.failed {
        tracing::error!(job = %id, "left running by a server that stopped, no attempts left: failed");
    }
    Ok(orphans)
}

/// Retries a store write: a completion is worth waiting for. A failed
/// statement is tried four more times; an unreachable database (restarting,
/// say) for as long as `patience`, the attempt's lease: past that the
/// reaper may have requeued the job, and the fence refuses the write anyway.
async fn with_retries<T, F, Fut>(what: &str, patience: Duration, mut f: F) -> Result<T, StoreError>
where
    F: FnMut() -> Fut,
    Fut: Future<Output = Result<T, StoreError>>,
{
    let started = std::time::Instant::now();
    let mut delay = Duration::from_millis(50);
    let mut tries = 0;
    loop {
        match f().await {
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
async fn committed_earlier(store: &Store, id: &str, attempt: i64) -> Result<bool, StoreError> {
    Ok(store
        .get_job(id)
        .await?
        .is_some_and(|row| row.status == JobStatus::Succeeded && row.attempts == attempt))
}

async fn run_attempt(inner: Arc<Inner>, claimed: Claimed, slot: Slot) {
    let id: Arc<str> = Arc::from(claimed.id.as_str());
    let attempt = claimed.attempts;
    let cancel = CancelToken::new();
    let interrupted = Arc::new(AtomicBool::new(false));
    lock(&inner.running).insert(
        id.clone(),
        Running {
            attempt,
            cancel: cancel.clone(),
            interrupted: interrupted.clone(),
        },
    );
    if *inner.shutdown.borrow() {
        // Claimed just as shutdown began, which may have missed it.
        interrupted.store(true, Ordering::SeqCst);
        cancel.cancel();
    }
    tracing::info!(job = %id, kind = %claimed.kind, attempt, "job started");
    inner
        .events
        .started(&id, &claimed.kind, attempt, claimed.progress_total);

    let outcome = execute(&inner, slot.pool(), &id, attempt, claimed, cancel).await;
    let now = now_micros();
    let store = &inner.store;
    let patience = inner.config.lease;
    let written = match outcome {
        Outcome::Succeeded {
            result,
            wall_time,
            checkpoint,
        } => {
            let count = |n: u64| i64::try_from(n).unwrap_or(i64::MAX);
            let success = Success {
                result,
                wall_time_us: micros(wall_time),
                points_restored: checkpoint.map(|(restored, _)| count(restored)),
                points_computed: checkpoint.map(|(_, computed)| count(computed)),
            };
            let completed = with_retries("completion", patience, || {
                store.complete_succeeded(&id, attempt, &success, now)
            })
            .await;
            let completed = match completed {
                // A retry after a connection lost at the commit finds the
                // first try's commit: it did hold the job.
                Ok(false) => committed_earlier(store, &id, attempt).await,
                other => other,
            };
            completed
                .map(|held| {
                    if held {
                        inner.events.finished(&id, JobStatus::Succeeded, None);
                    }
                    tracing::info!(job = %id, attempt, held, wall_time_s = wall_time.as_secs_f64(), "job succeeded");
                })
        }
        Outcome::Invalid(e) => {
            let problem = Problem::invalid_spec(&e).to_json();
            with_retries("failure", patience, || {
                store.complete_failed(&id, attempt, &problem, now)
            })
            .await
            .map(|held| {
                if held {
                    inner
                        .events
                        .finished(&id, JobStatus::Failed, Some(&problem));
                }
                tracing::info!(job = %id, attempt, error = %e, "job spec invalid");
            })
        }
        Outcome::Failed(reason) => {
            let problem = Problem::new(
                "job-failed",
                "The computation failed",
                StatusCode::UNPROCESSABLE_ENTITY,
                reason.clone(),
            )
            .to_json();
            with_retries("failure", patience, || {
                store.complete_failed(&id, attempt, &problem, now)
            })
            .await
            .map(|held| {
                if held {
                    inner
                        .events
                        .finished(&id, JobStatus::Failed, Some(&problem));
                }
                tracing::info!(job = %id, attempt, %reason, "job failed");
            })
        }
        Outcome::Cancelled if interrupted.load(Ordering::SeqCst) => {
            with_retries("requeue", patience, || {
                store.requeue_interrupted(&id, attempt, now)
            })
            .await
            .map(|held| {
                if held {
                    inner.events.requeued(&id);
                }
                tracing::info!(job = %id, attempt, "job interrupted by shutdown: requeued");
            })
        }
        Outcome::Cancelled => {
            tracing::info!(job = %id, attempt, "job cancelled");
            Ok(())
        }
        Outcome::Internal(cause) => {
            tracing::error!(job = %id, attempt, %cause, "job attempt failed inside the server");
            let problem = exhausted_problem(
                inner.config.max_attempts,
                "the server failed while running the job",
            );
            with_retries("release", patience, || {
                store.release_failed_attempt(&id, attempt, inner.config.max_attempts, &problem, now)
            })
            .await
            .map(|release| {
                match release {
                    Release::Requeued => inner.events.requeued(&id),
                    Release::Failed => {
                        inner
                            .events
                            .finished(&id, JobStatus::Failed, Some(&problem))
                    }
                    Release::Stale => {}
                }
                if release == Release::Requeued {
                    inner.wake.notify_one();
                }
                tracing::warn!(job = %id, attempt, ?release, "released the attempt");
            })
        }
    };
    if let Err(e) = written {
        // The lease will run out and the reaper requeues the job.
        tracing::error!(job = %id, attempt, error = %e, "could not record the outcome");
    }
    lock(&inner.running).remove(&id);
    drop(slot);
}

/// Loads the checkpoint, runs the job on `pool` and encodes its result.
async fn execute(
    inner: &Arc<Inner>,
    pool: &rayon::ThreadPool,
    id: &Arc<str>,
    attempt: i64,
    claimed: Claimed,
    cancel: CancelToken,
) -> Outcome {
    let checkpoint = if claimed.kind == "sweep" {
        match inner.store.sweep_points(id).await {
            Ok(saved) => Some(StoreCheckpoint::new(
                id.clone(),
                attempt,
                saved,
                inner.writer.clone(),
            )),
            Err(e) => return Outcome::Internal(format!("loading the sweep checkpoint: {e}")),
        }
    } else {
        None
    };
    let sink = ProgressSink {
        job: id.clone(),
        attempt,
        tx: inner.writer.clone(),
    };
    let limits = inner.config.limits;
    let executor = inner.executor.clone();
    let (tx, rx) = oneshot::channel();
    let spec = claimed.spec;
    pool.spawn(move || {
        let outcome = std::panic::catch_unwind(AssertUnwindSafe(|| {
            run_on_worker(
                &*executor,
                spec,
                &limits,
                &sink,
                &cancel,
                checkpoint.as_ref(),
            )
        }))
        .unwrap_or_else(|payload| {
            Outcome::Internal(format!("panic: {}", panic_message(&*payload)))
        });
        let _ = tx.send(outcome);
    });
    rx.await
        .unwrap_or_else(|_| Outcome::Internal("the worker thread went away".into()))
}

fn run_on_worker(
    executor: &dyn Executor,
    spec: String,
    limits: &Limits,
    sink: &ProgressSink,
    cancel: &CancelToken,
    checkpoint: Option<&StoreCheckpoint>,
) -> Outcome {
    let job = match study::parse_json(spec.as_bytes(), limits) {
        Ok(job) => job,
        Err(study::ParseError::Invalid(e)) => return Outcome::Invalid(e),
        Err(study::ParseError::Malformed(e)) => {
            return Outcome::Internal(format!("stored spec is not JSON: {e}"));
        }
    };
    // An analyze spec can be tens of megabytes: not held while it runs.
    drop(spec);
    let limited = RateLimited::new(sink, PROGRESS_WRITE_INTERVAL);
    let context = RunContext {
        progress: &limited,
        cancel,
        checkpoint: checkpoint.map(|c| c as &dyn SweepCheckpoint),
    };
    match executor.execute(&job, context) {
        Ok(output) => {
            let json = match serde_json::to_vec(&output.result) {
                Ok(json) => json,
                Err(e) => return Outcome::Internal(format!("serialising the result: {e}")),
            };
            match StoredResult::encode(json) {
                Ok(result) => Outcome::Succeeded {
                    result,
                    wall_time: output.wall_time,
                    checkpoint: checkpoint.map(|c| {
                        let total = job.work_units();
                        let restored = c
                            .restored
                            .iter()
                            .filter(|(i, _)| (*i as u64) < total)
                            .count() as u64;
                        (restored, c.computed.load(Ordering::Relaxed))
                    }),
                },
                Err(e) => Outcome::Internal(format!("encoding the result: {e}")),
            }
        }
        Err(JobError::Invalid(e)) => Outcome::Invalid(e),
        Err(JobError::Failed { reason }) => Outcome::Failed(reason),
        Err(JobError::Cancelled) => Outcome::Cancelled,
    }
}

#[cfg(test)]
mod tests;
