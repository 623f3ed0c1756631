//! Slots and their pools: one rayon pool per slot, so the kernel shares
//! the cores between running tasks rather than rayon's global queue making
//! a quick job wait behind a long one, and the threads' priority lowered so
//! the API keeps the CPU when both want it. A [`Slot`] pairs a semaphore
//! permit with its pool, so a free permit always finds a free pool.

use super::{Inner, lock};
use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use tokio::sync::{OwnedSemaphorePermit, oneshot};

/// The right to run one task: a permit and the pool that goes with it.
/// Dropping it hands the pool back before the permit, so a free permit
/// always finds a free pool.
pub(super) struct Slot {
    index: usize,
    inner: Arc<Inner>,
    _permit: OwnedSemaphorePermit,
}

impl Slot {
    pub(super) fn take(inner: &Arc<Inner>, permit: OwnedSemaphorePermit) -> Option<Slot> {
        let index = lock(&inner.free_slots).pop()?;
        Some(Slot {
            index,
            inner: inner.clone(),
            _permit: permit,
        })
    }

    pub(super) fn pool(&self) -> &rayon::ThreadPool {
        &self.inner.pools[self.index]
    }
}

impl Drop for Slot {
    fn drop(&mut self) {
        lock(&self.inner.free_slots).push(self.index);
    }
}

/// Runs `f` on `pool` and awaits it; `None` if it panicked.
pub(super) async fn on_pool<T, F>(pool: &rayon::ThreadPool, f: F) -> Option<T>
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

/// All the job threads of a server at most, over every slot's pool.
const MAX_JOB_THREADS: usize = 2048;

pub(super) fn available_cores() -> usize {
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
pub(super) fn lower_priority(nice: i32, idle: bool) {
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
pub(super) fn lower_priority(_nice: i32, _idle: bool) {}
