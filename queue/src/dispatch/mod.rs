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

//!
//! The parts, one file each: `claim` (the claim loop and the rule on a
//! second shard of a job), `lease` (heartbeats, the reaper, orphans at
//! start-up), `compute` (a shard's work on its pool: the plan, the units,
//! the stage gather), `attempt` (one attempt from claim to its recorded
//! outcome, with the retries a completion deserves), `pools` (slots,
//! threads and their priority) and `progress` (the writer of checkpoints
//! and progress). No HTTP type appears here: a stored problem is built by
//! `crate::problem`'s constructors, the one place that maps outcomes to
//! status codes.

mod attempt;
mod claim;
mod compute;
mod lease;
mod pools;
pub mod progress;

pub use compute::new_task;
pub use lease::requeue_orphans;
pub use pools::threads_per_slot;

use crate::events::EventHub;
use crate::problem::Problem;
use crate::store::{Store, StoreError};
use chaoslab_worker::control::CancelToken;
use chaoslab_worker::study::shard::ShardKind;
use chaoslab_worker::study::{Job, Limits};
use pools::{available_cores, lower_priority, on_pool};
use progress::{WriterMessage, WriterSender};
use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;
use tokio::sync::{Notify, Semaphore, oneshot, watch};
use tokio::task::JoinHandle;

/// How often progress reaches the database at most, per task.
pub const PROGRESS_WRITE_INTERVAL: Duration = Duration::from_millis(250);

/// How long shutdown lets running shards finish their units, unless
/// configured (`serve --shutdown-grace-seconds`, `worker --grace-seconds`).
pub const SHUTDOWN_GRACE: Duration = Duration::from_secs(10);

/// Parsed specs kept per process: a sweep's shards share their job's plan
/// instead of each parsing every point again.
const PLAN_CACHE: usize = 16;

/// What computes a shard's units, and the study's own: the compute
/// library's, named here where the dispatcher takes them.
pub use chaoslab_worker::study::shard::{Executor, StudyExecutor};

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
    /// How long the tasks of a finished job are kept before the reaper
    /// deletes them (`--task-history-seconds`).
    pub task_history: Duration,
    pub max_attempts: u32,
    /// How long shutdown lets running shards finish their units.
    pub grace: Duration,
    /// Nice value of the pool's threads (0: unchanged).
    pub worker_nice: i32,
    /// Job threads under SCHED_IDLE (the request-driven pool keeps its nice
    /// value only: a client is waiting on it).
    pub worker_idle: bool,
    /// Tasks of short shards (tiny jobs) a single-thread slot claims in one
    /// round trip at most; while shards stay short, the next such claim is
    /// sent while the last one's tasks still run (see `claim`). 1: one task
    /// per claim, none held ahead. [`DEFAULT_PREFETCH`] unless configured.
    pub prefetch: usize,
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
    /// Tasks claimed ahead of a free slot (single-thread slots only, while
    /// shards are short), oldest first.
    backlog: Mutex<VecDeque<Waiting>>,
    /// Tasks a claim asks for per free slot: doubled after each short
    /// shard up to the configured prefetch, back to one after a long one.
    claim_ahead: AtomicUsize,
    /// Claims sent ahead while the backlog's tasks run (see `claim`).
    prefetching: AtomicUsize,
    /// When a slot last started a task: a backlog that does not move goes
    /// back to the queue.
    last_start: Mutex<std::time::Instant>,
}

/// A claimed task waiting in the backlog.
struct Waiting {
    claimed: crate::store::Claimed,
    registered: attempt::Registered,
}

/// Tasks claimed per free slot at most, unless configured (`worker
/// --prefetch`): 32 tiny jobs take a single-thread slot a few
/// milliseconds, and a claim and a batched completion of 32 cost about what
/// one of each does (docs/BENCHMARKS.md, "Claim prefetch and insert
/// transactions", has 64 and 128 measured beside it, within this
/// machine's noise).
pub const DEFAULT_PREFETCH: usize = 32;

/// Claims sent ahead of the slots' need at most (one is enough: it is
/// answered within a durable commit, while the tasks already held run).
const PREFETCH_IN_FLIGHT: usize = 1;

/// How long the backlog may go without a slot starting a task before it
/// goes back to the queue (every slot ran into a long shard): other
/// processes take it.
const BACKLOG_WAIT: Duration = Duration::from_millis(200);

impl Inner {
    /// Records whether the shard just computed was short.
    fn claim_ahead(&self, short: bool) {
        if self.threads > 1 {
            return;
        }
        let next = if short {
            (self.claim_ahead.load(Ordering::Relaxed) * 2).min(self.config.prefetch.max(1))
        } else {
            1
        };
        self.claim_ahead.store(next, Ordering::Relaxed);
    }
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

fn lock<T>(mutex: &Mutex<T>) -> MutexGuard<'_, T> {
    // The maps and lists behind these locks hold no invariant a panic
    // could break half-way.
    mutex
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// The problem stored when the processes gave up on a job.
fn exhausted_problem(max_attempts: u32, cause: &str) -> String {
    Problem::job_internal_error(format!("{cause}; gave up after {max_attempts} attempt(s)"))
        .to_json()
}

/// The problem of a computation that failed.
fn failed_problem(reason: &str) -> String {
    Problem::job_failed(reason).to_json()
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
            backlog: Mutex::new(VecDeque::new()),
            claim_ahead: AtomicUsize::new(1),
            prefetching: AtomicUsize::new(0),
            last_start: Mutex::new(std::time::Instant::now()),
        });
        tokio::spawn(progress::run_writer(store, writer_rx, events, lease));
        let heartbeat = tokio::spawn(lease::heartbeat_loop(inner.clone()));
        let claims = tokio::spawn(claim::claim_loop(inner.clone()));
        tokio::spawn(claim::backlog_loop(inner.clone()));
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
        claim::release_backlog(inner).await;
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
        // Completions still committing (a slot is free as soon as its job's
        // result is computed).
        let deadline =
            tokio::time::Instant::now() + inner.config.lease.min(Duration::from_secs(10));
        while (self.running_tasks() > 0 || inner.prefetching.load(Ordering::SeqCst) > 0)
            && tokio::time::Instant::now() < deadline
        {
            // A claim that was answered as shutdown began.
            claim::release_backlog(inner).await;
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        flush_writer(inner).await;
        let _ = inner.stopped.send(true);
    }
}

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

/// Waits until everything sent to the progress writer is written.
async fn flush_writer(inner: &Inner) {
    let (tx, rx) = oneshot::channel();
    if inner.writer.send(WriterMessage::Flush(tx)).is_ok() {
        let _ = rx.await;
    }
}

#[cfg(test)]
mod tests;
