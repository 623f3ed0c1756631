//! Leases: the heartbeat loop renews the leases of this process's
//! attempts (and its row among the live servers), stops an attempt that
//! finds itself fenced out or that could not renew before its lease ran
//! out, and runs the reaper that requeues the tasks of dead processes.
//! Every lease it writes or judges is on the database's clock, read again
//! at each beat (`Store::now`: the beat's renewal of this process's row
//! brings the database's time back). Every half minute it
//! also deletes the tasks of jobs finished for longer than the history
//! keeps them (`--task-history-seconds`).

use super::{Inner, TaskKey, exhausted_problem, lock, store_failed, wait_for};
use crate::store::{JobStatus, Store, StoreError, TaskHeartbeatParams, TaskRef, micros};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

pub(super) async fn heartbeat_loop(inner: Arc<Inner>) {
    let mut stopped = inner.stopped.subscribe();
    let problem = exhausted_problem(
        inner.config.max_attempts,
        "the job's process stopped (its lease expired)",
    );
    // A heartbeat that does not answer within this is given up on (a
    // network cut leaves queries hanging until TCP gives up, far later).
    let patience = inner.config.heartbeat.max(Duration::from_secs(1));
    let mut last_sweep = None;
    loop {
        reap_expired(&inner, &problem, patience).await;
        sweep_finished(&inner, patience, &mut last_sweep).await;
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
        let now = inner.store.now();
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
        let params = TaskHeartbeatParams {
            tasks: &tasks,
            now,
            lease_until: until,
            units_done: units,
        };
        let beat = inner.store.heartbeat(&params);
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
                let now = inner.store.now();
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
        .requeue_expired(inner.store.now(), inner.config.max_attempts, problem);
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

/// How often a process sweeps away the tasks of jobs finished for longer
/// than `--task-history-seconds` (a write on SQLite's one writer, so not
/// with every beat).
const SWEEP_EVERY: Duration = Duration::from_secs(30);

/// Deletes the tasks of jobs finished for longer than the history keeps
/// them, when the last sweep is [`SWEEP_EVERY`] old (or none was made).
async fn sweep_finished(inner: &Inner, patience: Duration, last: &mut Option<Instant>) {
    if last.is_some_and(|at| at.elapsed() < SWEEP_EVERY) {
        return;
    }
    *last = Some(Instant::now());
    let before = inner
        .store
        .now()
        .saturating_sub(micros(inner.config.task_history));
    let swept = inner.store.drop_finished_tasks(before);
    match tokio::time::timeout(patience, swept).await {
        Ok(Ok(0)) => {}
        Ok(Ok(tasks)) => tracing::debug!(tasks, "finished jobs' tasks deleted"),
        Ok(Err(e)) => store_failed(&e, "deleting finished jobs' tasks failed"),
        Err(_) => tracing::warn!("deleting finished jobs' tasks timed out"),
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
