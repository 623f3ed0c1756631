//! How one shard runs, whichever process runs it: the one call a queue
//! makes for an attempt ([`run_shard`]), and the one that says which
//! saved units it reads first ([`units_to_restore`]).
//!
//! What a shard means (a range of a sweep's points, of one swarm
//! generation's evaluations, a swarm's finish, a whole job) and which
//! study function computes it lived once in the queue, beside the claims
//! and leases, so a new kind of staged study had to be threaded through
//! two crates. Here it is decided once, next to the stages it belongs to;
//! the queue supplies only what is its own, through three small traits:
//! where finished units are kept ([`ShardUnits`]), how it counts the units
//! in flight ([`UnitLoad`]), and what computes a unit ([`Executor`], the
//! study's own functions in [`StudyExecutor`], or a stand-in for the
//! queue's tests and benchmarks).

use super::{Batch, ShardKind, StageError, finish_swarm, run_generation, swarm_state};
use crate::control::{CancelToken, Progress, StepBudget};
use crate::study::job::{JobError, RunContext};
use crate::study::optimize::{OptimizePlan, Scored};
use crate::study::point::{SweepCheckpoint, SweepPoint};
use crate::study::sweep::{self, SweepPlan};
use crate::study::{Job, JobOutput, JobResult};
use std::cell::Cell;
use std::collections::HashMap;
use std::ops::Range;

/// What computes a job: the seam where tests put a job that panics and
/// benchmarks one that only sleeps. The defaults are the study's own.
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

    /// Several points of a sweep side by side, each started when `batch`
    /// lets it and handed to it as it finishes. By default one by one
    /// with [`Executor::point`] (so a stand-in that overrides only that
    /// is what runs); the real executor runs them in SIMD lanes.
    fn points(
        &self,
        plan: &SweepPlan,
        indices: &[usize],
        cancel: &CancelToken,
        budget: &StepBudget,
        batch: &mut Batch<'_, SweepPoint>,
    ) {
        batch.one_by_one(indices, |i| self.point(plan, i, cancel, budget));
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

    /// Several evaluations of a swarm generation, as [`Executor::points`]
    /// for sweep points (answered by the position's place in `positions`).
    fn scores(
        &self,
        plan: &OptimizePlan,
        positions: &[&[f64]],
        cancel: &CancelToken,
        budget: &StepBudget,
        batch: &mut Batch<'_, Scored>,
    ) {
        for (k, position) in positions.iter().enumerate() {
            if !(batch.start)() {
                return;
            }
            let scored = self.score(plan, position, cancel, budget);
            (batch.finish)(k, scored);
        }
    }
}

/// The real thing: the study's functions, a shard's points and particles
/// in SIMD lanes as `chaoslab run` computes them.
#[derive(Debug, Clone, Copy, Default)]
pub struct StudyExecutor;

impl Executor for StudyExecutor {
    fn execute(&self, job: &Job, context: RunContext<'_>) -> Result<JobOutput, JobError> {
        crate::study::run(job, context)
    }

    fn points(
        &self,
        plan: &SweepPlan,
        indices: &[usize],
        cancel: &CancelToken,
        budget: &StepBudget,
        batch: &mut Batch<'_, SweepPoint>,
    ) {
        sweep::evaluate_points(plan, indices, cancel, budget, batch);
    }

    fn scores(
        &self,
        plan: &OptimizePlan,
        positions: &[&[f64]],
        cancel: &CancelToken,
        budget: &StepBudget,
        batch: &mut Batch<'_, Scored>,
    ) {
        plan.score_batch(positions, cancel, budget, batch);
    }
}

/// Where a shard's finished units are kept: those an earlier attempt
/// saved, and each this one finishes, as the JSON the store holds.
pub trait ShardUnits: Sync {
    /// The units saved before this attempt, by index.
    fn restored(&self) -> &[(i64, String)];
    /// One unit this attempt finished, called from the pool's threads.
    fn record(&self, index: usize, data: String);
    /// A saved unit that cannot be read back: it is computed again.
    fn damaged(&self, index: usize, error: &str);
}

/// How the units in flight are counted while they run (the queue's rule
/// on a second shard of the same job reads it).
pub trait UnitLoad: Sync {
    fn begin(&self);
    fn end(&self);
}

/// What an attempt of a shard runs with.
pub struct ShardContext<'a> {
    pub executor: &'a dyn Executor,
    pub units: &'a dyn ShardUnits,
    pub load: &'a dyn UnitLoad,
    pub progress: &'a dyn Progress,
    /// The job's cancel: the job stops.
    pub cancel: &'a CancelToken,
    /// The process's stop: the units in flight finish, no more start.
    pub stop: &'a CancelToken,
    /// The job's steps, shared by all its shards.
    pub budget: &'a StepBudget,
}

impl std::fmt::Debug for ShardContext<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ShardContext").finish_non_exhaustive()
    }
}

/// The steps a job may take in all, over every shard (`--max-job-steps`
/// as parsed into its plan); `None` for a job that runs in one piece,
/// whose computation keeps its own budget.
pub fn job_step_limit(job: &Job) -> Option<u64> {
    match job {
        Job::Sweep(plan) => Some(plan.max_job_steps),
        Job::Optimize(plan) => Some(plan.max_job_steps()),
        _ => None,
    }
}

/// The saved units an attempt of a `kind` shard over `range` reads before
/// it starts: its own range's for a range of units, every point for a
/// whole sweep (`units_total` of them), every evaluation for a swarm's
/// finish; none for a job that keeps no units.
pub fn units_to_restore(
    job: &Job,
    kind: ShardKind,
    range: Range<i64>,
    units_total: i64,
) -> Option<Range<i64>> {
    match (kind, job) {
        (ShardKind::Units, _) => Some(range),
        (ShardKind::Whole, Job::Sweep(_)) => Some(0..units_total),
        (ShardKind::Finish, Job::Optimize(plan)) => {
            Some(0..i64::try_from(plan.evaluations()).unwrap_or(i64::MAX))
        }
        _ => None,
    }
}

impl ShardKind {
    /// Whether an attempt records every unit of its range (a swarm's
    /// finish reads a generation's units and records none).
    pub fn records_units(self) -> bool {
        self != ShardKind::Finish
    }
}

/// The units saved before an attempt, decoded; a damaged one is reported
/// and left out (and computed again).
fn decoded<T: serde::de::DeserializeOwned>(units: &dyn ShardUnits) -> HashMap<usize, T> {
    units
        .restored()
        .iter()
        .filter_map(|(index, data)| {
            let index = usize::try_from(*index).ok()?;
            match serde_json::from_str::<T>(data) {
                Ok(unit) => Some((index, unit)),
                Err(e) => {
                    units.damaged(index, &e.to_string());
                    None
                }
            }
        })
        .collect()
}

/// Records a finished unit as its JSON (a unit that does not serialise is
/// reported as damaged and not kept: it is computed again next time).
fn record_value<T: serde::Serialize>(units: &dyn ShardUnits, index: usize, unit: &T) {
    match serde_json::to_string(unit) {
        Ok(data) => units.record(index, data),
        Err(e) => units.damaged(index, &format!("cannot serialise the unit: {e}")),
    }
}

/// A sweep's checkpoint over a shard's units.
struct SweepUnits<'a>(&'a dyn ShardUnits);

impl SweepCheckpoint for SweepUnits<'_> {
    fn completed(&self) -> Vec<(usize, SweepPoint)> {
        decoded::<SweepPoint>(self.0).into_iter().collect()
    }

    fn record(&self, index: usize, point: &SweepPoint) {
        record_value(self.0, index, point);
    }
}

/// The work of one shard, on the current (the slot's) pool: the job's
/// result for a whole job or a swarm's finish, `None` for a range of units
/// (each recorded in `context.units` as it finishes).
pub fn run_shard(
    job: &Job,
    kind: ShardKind,
    range: Range<usize>,
    state: Option<&str>,
    context: &ShardContext<'_>,
) -> Result<Option<JobResult>, JobError> {
    let stage_error = |e: StageError| match e {
        StageError::Job(e) => e,
        StageError::Damaged { .. } => JobError::Failed {
            reason: e.to_string(),
        },
    };
    let ShardContext {
        executor,
        units,
        load,
        progress,
        cancel,
        stop,
        budget,
    } = *context;
    match (kind, job) {
        (ShardKind::Units, Job::Sweep(plan)) => {
            let checkpoint = SweepUnits(units);
            let run = RunContext {
                progress,
                cancel,
                checkpoint: Some(&checkpoint),
            };
            // As `chaoslab run` computes them: a batch of points per rayon
            // task, side by side in SIMD lanes, each checkpointed as its
            // lane finishes it.
            let per_task = sweep::points_per_task(plan, range.len());
            sweep::run_points_batched(
                plan,
                range,
                &run,
                stop,
                per_task,
                &|i, c| counted_one(load, || executor.point(plan, i, c, budget)),
                &|indices, c, batch| {
                    counted(load, batch, &mut |batch| {
                        executor.points(plan, indices, c, budget, batch)
                    })
                },
            )?;
            Ok(None)
        }
        (ShardKind::Units, Job::Optimize(plan)) => {
            let swarm = swarm_state(plan, state).map_err(stage_error)?;
            let restored: HashMap<usize, Scored> = decoded(units);
            let per_task = plan.particles_per_task(range.len());
            run_generation(
                plan,
                &swarm,
                range,
                &restored,
                progress,
                cancel,
                stop,
                per_task,
                &|x, c| counted_one(load, || executor.score(plan, x, c, budget)),
                &|positions, c, batch| {
                    counted(load, batch, &mut |batch| {
                        executor.scores(plan, positions, c, budget, batch)
                    })
                },
                &|i, s| record_value(units, i, s),
            )?;
            Ok(None)
        }
        (ShardKind::Finish, Job::Optimize(plan)) => {
            let saved: Vec<(u64, String)> = units
                .restored()
                .iter()
                .map(|(i, d)| (u64::try_from(*i).unwrap_or(u64::MAX), d.clone()))
                .collect();
            finish_swarm(plan, state, &saved, cancel)
                .map(Some)
                .map_err(stage_error)
        }
        (_, job) => {
            let checkpoint = SweepUnits(units);
            let run = RunContext {
                progress,
                cancel,
                checkpoint: matches!(job, Job::Sweep(_)).then_some(&checkpoint as _),
            };
            Ok(Some(executor.execute(job, run)?.result))
        }
    }
}

/// Runs one unit, counted in `load` while it runs, a panic included.
pub(super) fn counted_one<T>(load: &dyn UnitLoad, run: impl FnOnce() -> T) -> T {
    struct InFlight<'a>(&'a dyn UnitLoad);
    impl Drop for InFlight<'_> {
        fn drop(&mut self) {
            self.0.end();
        }
    }
    load.begin();
    let _in_flight = InFlight(load);
    run()
}

/// Runs a batch whose units count in `load` from their start to their
/// finish, one by one as the lanes take and leave them; units a panic
/// left in flight end with the batch.
pub fn counted<T>(
    load: &dyn UnitLoad,
    batch: &mut Batch<'_, T>,
    run: &mut dyn FnMut(&mut Batch<'_, T>),
) {
    struct InFlight<'a> {
        units: Cell<usize>,
        load: &'a dyn UnitLoad,
    }
    impl Drop for InFlight<'_> {
        fn drop(&mut self) {
            for _ in 0..self.units.get() {
                self.load.end();
            }
        }
    }
    let in_flight = InFlight {
        units: Cell::new(0),
        load,
    };
    let Batch { start, finish } = batch;
    let mut start = || {
        let starts = start();
        if starts {
            load.begin();
            in_flight.units.set(in_flight.units.get() + 1);
        }
        starts
    };
    let mut finish = |i, unit| {
        if in_flight.units.get() > 0 {
            in_flight.units.set(in_flight.units.get() - 1);
            load.end();
        }
        finish(i, unit);
    };
    run(&mut Batch {
        start: &mut start,
        finish: &mut finish,
    });
}
