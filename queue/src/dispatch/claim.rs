//! The claim loop: one permit per slot is taken before a claim, so a task
//! is never claimed (and its lease never started) while it would only wait
//! for a thread; single-thread slots claim for every free one in one round
//! trip, and a server's multi-thread pools take a second shard of a job
//! only once the first leaves a thread idle ([`busy_jobs`]).
//!
//! The one exception to "never claimed while it would wait": while the
//! shards a process runs are short (tiny jobs), single-thread slots claim
//! up to the configured prefetch (`worker --prefetch`,
//! [`super::DEFAULT_PREFETCH`]) of tasks per free slot, which wait in a
//! backlog. Round trips and commits are then shared by many jobs; once no
//! slot has started a task for [`BACKLOG_WAIT`] (they all met long shards)
//! the backlog goes back to the queue uncounted, for other processes.
//!
//! A claim is a durable commit, and a commit waits for the database's WAL
//! flush (4-10 ms on this project's benchmark machine, more under load),
//! while a backlog of 32 tiny jobs runs in 3-5 ms: a slot that claimed only once its backlog
//! was empty spent most of its time waiting for the claim (measured: an 18
//! ms gap after every 32 tasks). So once the prefetch is reached (shards
//! steadily short) and the backlog holds less than a claim, the next
//! claim is sent at once in the background ([`prefetch`]), and its tasks
//! join the backlog while the ones before them run: one claim is always on
//! its way, and a slot holds at most twice the prefetch. Each prefetched task is
//! registered like any claimed one (its lease renewed, a cancel reaching
//! it), so a worker killed with a backlog loses nothing: the leases run
//! out and the reaper requeues them; shutdown waits for a prefetch in
//! flight and puts its tasks back.

use super::attempt::{register, release_unstarted, run_task};
use super::pools::Slot;
use super::{BACKLOG_WAIT, Inner, PREFETCH_IN_FLIGHT, Waiting, lock, store_failed, wait_for};
use crate::store::{Claimed, StoreError, TaskClaimParams, micros};
use chaoslab_worker::study::shard::ShardKind;
use std::sync::Arc;
use std::sync::atomic::Ordering;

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

/// Takes the oldest task of the backlog.
fn pop_backlog(inner: &Inner) -> Option<Waiting> {
    lock(&inner.backlog).pop_front()
}

/// Starts a claimed task on a slot.
fn start(inner: &Arc<Inner>, waiting: Waiting, slot: Slot) {
    *lock(&inner.last_start) = std::time::Instant::now();
    tokio::spawn(run_task(
        inner.clone(),
        waiting.claimed,
        waiting.registered,
        slot,
    ));
}

/// One claim of up to `limit` tasks, skipping the jobs in `exclude`
/// (within the lease: a database out of reach is an error, not a hang).
async fn claim(
    inner: &Inner,
    limit: usize,
    exclude: &[&str],
) -> Result<Result<Vec<Claimed>, StoreError>, tokio::time::error::Elapsed> {
    let known: Vec<Arc<str>> = lock(&inner.plans).iter().map(|(j, _)| j.clone()).collect();
    let known: Vec<&str> = known.iter().map(|j| &**j).collect();
    let now = inner.store.now();
    let request = TaskClaimParams {
        now,
        lease_until: now.saturating_add(micros(inner.config.lease)),
        limit,
        exclude_jobs: exclude,
        known_jobs: &known,
        worker: &inner.config.name,
    };
    tokio::time::timeout(inner.config.lease, inner.store.claim(&request)).await
}

/// Sends the next claim of short shards while the backlog's tasks still
/// run (see the module's documentation): only single-thread slots, only
/// once the prefetch is reached, only when the backlog holds less than a
/// claim, one claim in flight at most, never during shutdown.
fn prefetch(inner: &Arc<Inner>) {
    let per_slot = inner.claim_ahead.load(Ordering::Relaxed);
    let full = inner.config.prefetch;
    if inner.threads > 1 || full < 2 || per_slot < full || *inner.shutdown.borrow() {
        return;
    }
    let limit = per_slot.saturating_mul(inner.config.workers.max(1));
    if lock(&inner.backlog).len() >= limit {
        return;
    }
    if inner
        .prefetching
        .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| {
            (n < PREFETCH_IN_FLIGHT).then_some(n + 1)
        })
        .is_err()
    {
        return;
    }
    let inner = inner.clone();
    tokio::spawn(async move {
        match claim(&inner, limit, &[]).await {
            Ok(Ok(claimed)) => {
                for task in claimed {
                    let registered = register(&inner, &task);
                    lock(&inner.backlog).push_back(Waiting {
                        claimed: task,
                        registered,
                    });
                }
            }
            Ok(Err(e)) => store_failed(&e, "claiming ahead failed"),
            Err(_) => tracing::warn!("claiming ahead timed out: the database is out of reach"),
        }
        inner.prefetching.fetch_sub(1, Ordering::SeqCst);
        inner.wake.notify_one();
    });
}

/// Puts back every task of the backlog.
pub(super) async fn release_backlog(inner: &Inner) {
    let stale: Vec<Waiting> = lock(&inner.backlog).drain(..).collect();
    if stale.is_empty() {
        return;
    }
    tracing::debug!(
        tasks = stale.len(),
        "putting back shards claimed ahead that found no slot"
    );
    for waiting in stale {
        release_unstarted(inner, &waiting.claimed, waiting.registered).await;
    }
    inner.wake.notify_one();
}

/// Puts the backlog back once no slot has started a task for
/// [`BACKLOG_WAIT`] (every slot is on a long shard), until shutdown (which
/// releases the rest itself). A backlog that moves is left alone: its
/// shards are short.
pub(super) async fn backlog_loop(inner: Arc<Inner>) {
    let mut stop = inner.shutdown.subscribe();
    loop {
        tokio::select! {
            () = tokio::time::sleep(BACKLOG_WAIT / 4) => {}
            () = wait_for(&mut stop) => break,
        }
        let stuck = lock(&inner.last_start).elapsed() >= BACKLOG_WAIT;
        if stuck && !lock(&inner.backlog).is_empty() {
            release_backlog(&inner).await;
        }
    }
}

pub(super) async fn claim_loop(inner: Arc<Inner>) {
    let mut stop = inner.shutdown.subscribe();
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
            // Tasks claimed ahead run first.
            while let Some(permit) = permits.pop() {
                let Some(waiting) = pop_backlog(&inner) else {
                    permits.push(permit);
                    break;
                };
                let Some(slot) = Slot::take(&inner, permit) else {
                    tracing::error!("a worker permit without a free pool: claiming stopped");
                    break 'slots;
                };
                start(&inner, waiting, slot);
                prefetch(&inner);
            }
            if permits.is_empty() {
                continue 'slots;
            }
            if inner.prefetching.load(Ordering::SeqCst) > 0 {
                // The claim sent ahead brings this slot's next tasks.
                tokio::select! {
                    () = inner.wake.notified() => {}
                    () = tokio::time::sleep(inner.config.poll) => {}
                    () = wait_for(&mut stop) => break 'slots,
                }
                continue;
            }
            let busy = busy_jobs(&inner);
            // Single-thread slots claim for every free one in one round
            // trip, and while shards are short some more for each, which
            // wait in the backlog; a server's pools take one shard at a
            // time.
            let mut limit = permits.len();
            if busy.is_empty() && inner.threads <= 1 {
                while let Ok(more) = inner.slots.clone().try_acquire_owned() {
                    permits.push(more);
                }
                limit = permits.len() * inner.claim_ahead.load(Ordering::Relaxed).max(1);
            }
            let exclude: Vec<&str> = busy.iter().map(|j| &**j).collect();
            let claimed = tokio::select! {
                claimed = claim(&inner, limit, &exclude) => claimed,
                () = wait_for(&mut stop) => break 'slots,
            };
            match claimed {
                Ok(Ok(claimed)) if !claimed.is_empty() => {
                    for task in claimed {
                        let registered = register(&inner, &task);
                        let waiting = Waiting {
                            claimed: task,
                            registered,
                        };
                        match permits.pop() {
                            Some(permit) => {
                                let Some(slot) = Slot::take(&inner, permit) else {
                                    tracing::error!(
                                        "a worker permit without a free pool: claiming stopped"
                                    );
                                    break 'slots;
                                };
                                start(&inner, waiting, slot);
                            }
                            None => lock(&inner.backlog).push_back(waiting),
                        }
                    }
                    prefetch(&inner);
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
