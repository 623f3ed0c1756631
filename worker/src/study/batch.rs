//! A range of units (a sweep's points, a swarm generation's evaluations)
//! computed in parallel on the current rayon pool, in batches that SIMD
//! lanes can run side by side, each unit handed on as it finishes.
//!
//! The runner knows nothing of what a unit is: the sweep and the swarm
//! hand it their evaluation, and the fan-out (`shard`) runs a shard's
//! range through it. So it sits beneath the job kinds, and `shard`
//! re-exports it where it has always been named. The answers come back
//! in index order whatever ran where, which is what makes a result the
//! same on any number of threads. The check of a spec's `"shard_points"`,
//! which the sweep and the swarm both parse, is here beside it.

use super::error::SpecError;
use super::job::JobError;
use crate::control::{CancelToken, Progress};
use crate::simulate::lanes::LANES;
use rayon::prelude::*;
use std::collections::HashMap;
use std::ops::Range;
use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

/// Most units a rayon task runs in lanes: four sets, so that a lane that
/// finishes is refilled within the task and the lanes drain (run part
/// empty) once per task.
pub const LANE_TASK_UNITS: usize = 4 * LANES;

/// Units per rayon task when `units` (a sweep's points, a generation's
/// particles, or a shard's share) run in lanes on the current pool: at
/// least a full set of lanes, at most [`LANE_TASK_UNITS`], and otherwise
/// two tasks per thread for the pool to balance. On one thread there is
/// nothing to balance, and every task more is one drain of the lanes
/// more (measured: the Figure 7 sweep's one-thread worker 18.8 to 22.5 s
/// in tasks of 12 points, 20.7 to 27.6 s in tasks of 6, against 17.5 s
/// for `chaoslab run --threads 1` in tasks of 16): one task, then.
pub fn units_per_lane_task(units: usize) -> usize {
    let threads = rayon::current_num_threads().max(1);
    let tasks_per_thread = if threads == 1 { 1 } else { 2 };
    units
        .div_ceil(tasks_per_thread * threads)
        .clamp(LANES, LANE_TASK_UNITS)
}

/// The units of `range`, computed in parallel on the current rayon pool
/// and returned in index order. Units in `restored` are not computed
/// again; every unit computed here goes to `record` as it finishes, and
/// `progress` counts the range's units (restored ones included). Once
/// `stop` is set no further unit starts, and the units already running
/// finish and are recorded before the call returns [`JobError::Cancelled`]
/// (a graceful shutdown); `cancel` aborts running units too. A unit that
/// panics stops the others from starting and fails the call, naming the
/// unit as `name` describes it.
#[expect(clippy::too_many_arguments, reason = "each is one independent seam")]
pub fn run_units<T: Clone + Send + Sync>(
    range: Range<usize>,
    restored: &HashMap<usize, T>,
    progress: &dyn Progress,
    cancel: &CancelToken,
    stop: &CancelToken,
    evaluate: &(dyn Fn(usize, &CancelToken) -> Result<T, JobError> + Sync),
    record: &(dyn Fn(usize, &T) + Sync),
    name: &(dyn Fn(usize) -> String + Sync),
) -> Result<Vec<T>, JobError> {
    run_unit_batches(
        range,
        restored,
        progress,
        cancel,
        stop,
        1,
        evaluate,
        &|units, cancel, batch| batch.one_by_one(units, |i| evaluate(i, cancel)),
        record,
        name,
    )
}

/// A batch's two seams to the task that runs it: `start`, asked before
/// each unit starts (no: start no more; the units not started stay
/// undone), and `finish`, told each unit's answer as it finishes (the
/// task records it then, so a batch that runs for a while checkpoints its
/// units one by one, not all at its end).
pub struct Batch<'a, T> {
    pub start: &'a mut dyn FnMut() -> bool,
    pub finish: &'a mut dyn FnMut(usize, Result<T, JobError>),
}

impl<T> std::fmt::Debug for Batch<'_, T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Batch")
    }
}

impl<T> Batch<'_, T> {
    /// The units one after another with `evaluate`: a batch computed
    /// without lanes.
    pub fn one_by_one(
        &mut self,
        units: &[usize],
        mut evaluate: impl FnMut(usize) -> Result<T, JobError>,
    ) {
        for &i in units {
            if !(self.start)() {
                return;
            }
            let answer = evaluate(i);
            (self.finish)(i, answer);
        }
    }
}

/// What computes a batch of units: each it starts (asking
/// [`Batch::start`] first) is answered through [`Batch::finish`] as it
/// finishes, in any order.
pub type BatchFn<'a, T> = dyn Fn(&[usize], &CancelToken, &mut Batch<'_, T>) + Sync + 'a;

/// [`run_units`], each rayon task computing up to `batch` units together
/// with `evaluate_batch` (whose answers must be, unit by unit, those of
/// `evaluate`: the sweep's SIMD lanes). Each unit is recorded as the batch
/// reports it finished, so a task killed mid-batch loses only the units
/// in flight. A batch that panics, or leaves units unanswered that could
/// still start, has those units computed again one by one with
/// `evaluate`, to name the unit that panics.
#[expect(clippy::too_many_arguments, reason = "each is one independent seam")]
pub fn run_unit_batches<T: Clone + Send + Sync>(
    range: Range<usize>,
    restored: &HashMap<usize, T>,
    progress: &dyn Progress,
    cancel: &CancelToken,
    stop: &CancelToken,
    batch: usize,
    evaluate: &(dyn Fn(usize, &CancelToken) -> Result<T, JobError> + Sync),
    evaluate_batch: &BatchFn<'_, T>,
    record: &(dyn Fn(usize, &T) + Sync),
    name: &(dyn Fn(usize) -> String + Sync),
) -> Result<Vec<T>, JobError> {
    let total = range.len() as u64;
    let done = AtomicU64::new(range.clone().filter(|i| restored.contains_key(i)).count() as u64);
    progress.report(done.load(Ordering::Relaxed), total);
    let halted = AtomicBool::new(false);
    let may_start =
        || !(cancel.is_cancelled() || stop.is_cancelled() || halted.load(Ordering::Relaxed));
    let one = |i: usize| -> Result<T, JobError> {
        match std::panic::catch_unwind(AssertUnwindSafe(|| evaluate(i, cancel))) {
            Ok(outcome) => outcome,
            Err(payload) => Err(JobError::Failed {
                reason: format!("{} panicked: {}", name(i), panic_message(&*payload)),
            }),
        }
    };
    // A unit's answer: recorded and counted if it is one, and a failure
    // stops the other units from starting.
    let settle = |answers: &mut [Option<Result<T, JobError>>], todo: &[usize], i: usize, unit| {
        let Ok(at) = todo.binary_search(&i) else {
            return;
        };
        if answers[at].is_some() {
            return;
        }
        match &unit {
            Ok(unit) => {
                record(i, unit);
                let n = done.fetch_add(1, Ordering::Relaxed) + 1;
                progress.report(n, total);
            }
            Err(e) => {
                if *e != JobError::Cancelled {
                    halted.store(true, Ordering::Relaxed);
                }
            }
        }
        answers[at] = Some(unit);
    };
    let indices: Vec<usize> = range.collect();
    let batches: Vec<Vec<Result<T, JobError>>> = indices
        .par_chunks(batch.max(1))
        .map(|chunk| {
            let todo: Vec<usize> = chunk
                .iter()
                .copied()
                .filter(|i| !restored.contains_key(i))
                .collect();
            let mut answers: Vec<Option<Result<T, JobError>>> = todo.iter().map(|_| None).collect();
            if !todo.is_empty() {
                let mut start = may_start;
                let mut finish = |i, unit| settle(&mut answers, &todo, i, unit);
                let mut feed = Batch {
                    start: &mut start,
                    finish: &mut finish,
                };
                // A panic is answered below, unit by unit.
                let _ = std::panic::catch_unwind(AssertUnwindSafe(|| {
                    evaluate_batch(&todo, cancel, &mut feed)
                }));
            }
            for (at, &i) in todo.iter().enumerate() {
                if answers[at].is_none() && may_start() {
                    let unit = one(i);
                    settle(&mut answers, &todo, i, unit);
                }
            }
            let mut answers = answers.into_iter();
            chunk
                .iter()
                .map(|i| match restored.get(i) {
                    Some(saved) => Ok(saved.clone()),
                    None => answers.next().flatten().unwrap_or(Err(JobError::Cancelled)),
                })
                .collect()
        })
        .collect();
    let units = batches.into_iter().flatten();
    // The failure that stopped the others, not the cancellations it caused.
    let mut cancelled = false;
    let mut finished = Vec::with_capacity(indices.len());
    for unit in units {
        match unit {
            Ok(unit) => finished.push(unit),
            Err(JobError::Cancelled) => cancelled = true,
            Err(e) => return Err(e),
        }
    }
    if cancelled {
        return Err(JobError::Cancelled);
    }
    progress.report(total, total);
    Ok(finished)
}

fn panic_message(payload: &(dyn std::any::Any + Send)) -> &str {
    if let Some(s) = payload.downcast_ref::<&str>() {
        s
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s
    } else {
        "a panic without a message"
    }
}

/// A spec's `"shard_points"` checked: at least one.
pub fn check_shard_points(value: Option<usize>) -> Result<Option<usize>, SpecError> {
    match value {
        Some(0) => Err(SpecError::new("/shard_points", "must be at least 1")),
        other => Ok(other),
    }
}
