//! Jobs cut into shards that any process on any machine can run: the
//! study side of the fan-out, with no notion of where a shard runs.
//!
//! A job is a sequence of stages, each a set of shards over a range of its
//! units (the points of a sweep, the evaluations of a swarm generation, or
//! the whole job for a simulation or an analysis). A shard's units are
//! computed in parallel ([`run_units`]) and checkpointed one by one as they
//! finish; when every shard of a stage is done, [`after_stage`] takes all of
//! the stage's units, in index order, and either gathers the result (a
//! sweep's [`assemble`](super::sweep::assemble)) or returns the next stage:
//! a swarm absorbs one generation and moves to the next positions, carried
//! as a serialised [`SwarmState`] by whichever process finished the
//! generation. Every step is the one [`super::run`] takes on one machine,
//! so the result is byte for byte the same whatever ran where, in how many
//! shards, on how many threads, and however often a shard was restarted.
//!
//! Shards are sized to a few seconds of work ([`SHARD_SECONDS`]) from a
//! rough work model ([`estimated_seconds`]): enough to keep the queue's
//! per-shard cost (a claim, checkpoints, a completion: milliseconds) small,
//! and little enough that a lost shard costs seconds and that the shards
//! of a small job are not stuck behind a long one. A job of less than
//! [`MIN_SHARDS`] such shards is cut finer, down to [`MIN_SHARD_SECONDS`],
//! so that a minute's sweep still spreads evenly over a few workers (with
//! 17 shards two workers could not beat 17/9 = 1.89 times one). Shards of
//! points that run in lanes hold whole tasks of full lanes
//! ([`units_per_lane_task`]). `"shard_points"`
//! in a spec overrides the estimate. A shard's units run as `chaoslab run` runs
//! them, a batch per rayon task in SIMD lanes ([`run_unit_batches`]), and
//! the work model counts a step at the lanes' cost for them. A shard
//! of fewer units than lanes (units of more than a shard's seconds each)
//! leaves lanes empty; it is not made longer to fill them, since a shard's
//! units in flight are what a stop waits for and a lost worker loses.
//!
//! How one attempt of a shard runs (which study function a kind of shard
//! calls, which saved units it reads first) is [`run_shard`] and
//! [`units_to_restore`], in `run`: the queue that claims the shard only
//! supplies where units are kept and what computes them.
//!
//! The runner of a range of units is beneath the job kinds, in `batch`
//! (re-exported here, where the server names it), because the sweep and
//! the swarm run their own points through it. This module is the one
//! that reads whole jobs, [`Job`] in and [`JobResult`] out, so it sits on
//! top, above every kind and beside `study` itself, and nothing in the
//! study reads it.

use super::job::JobError;
use super::limits::ShardLimits;
use super::model_type::ModelType;
use super::optimize::{OptimizePlan, Payload, Scored};
use super::point::SweepPoint;
use super::pso::{Evaluation, SwarmOutcome, SwarmState};
use super::spec::SimulationPlan;
use super::sweep::{SweepPlan, assemble};
use super::{Job, JobResult};
use crate::control::{CancelToken, Progress};
use crate::integrate::Method;
use crate::simulate::Model;
use crate::simulate::lanes::{LANES, runs_in_lanes};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::ops::Range;

pub use super::batch::{
    Batch, BatchFn, LANE_TASK_UNITS, check_shard_points, run_unit_batches, run_units,
    units_per_lane_task,
};
pub use run::{
    Executor, ShardContext, ShardUnits, StudyExecutor, UnitLoad, counted, job_step_limit,
    run_shard, units_to_restore,
};

mod run;

/// The work one shard aims at, in seconds on one core.
pub const SHARD_SECONDS: f64 = 4.0;

/// The fewest shards a job is cut into while each keeps at least
/// [`MIN_SHARD_SECONDS`]: enough that the last shard to finish is a small
/// part of each worker's share on a fleet of a few (the Figure 7 sweep:
/// 26 shards of 16 points).
pub const MIN_SHARDS: usize = 24;

/// The least work a shard is cut to in order to make [`MIN_SHARDS`]: some
/// hundred times the queue's cost per shard.
pub const MIN_SHARD_SECONDS: f64 = 0.5;

/// What a shard does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ShardKind {
    /// The whole job in one piece (a simulation, an analysis).
    Whole,
    /// A range of units: sweep points, or one generation's evaluations.
    Units,
    /// A swarm's last step: the best point's portrait and the result.
    Finish,
}

impl ShardKind {
    pub fn name(self) -> &'static str {
        match self {
            ShardKind::Whole => "whole",
            ShardKind::Units => "units",
            ShardKind::Finish => "finish",
        }
    }

    pub fn from_name(name: &str) -> Option<ShardKind> {
        [ShardKind::Whole, ShardKind::Units, ShardKind::Finish]
            .into_iter()
            .find(|k| k.name() == name)
    }
}

/// One shard: `count` units from index `first`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub kind: ShardKind,
    pub first: u64,
    pub count: u64,
}

impl Shard {
    pub fn range(&self) -> Range<usize> {
        let first = usize::try_from(self.first).unwrap_or(usize::MAX);
        first..first.saturating_add(usize::try_from(self.count).unwrap_or(usize::MAX))
    }
}

/// Why a stage's units could not be gathered.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StageError {
    /// A unit is missing or cannot be read back: the store lost or damaged
    /// it (never a property of the job).
    #[error("stage {stage}: {reason}")]
    Damaged { stage: u64, reason: String },
    /// The job fails (a swarm in which every evaluation failed).
    #[error("{0}")]
    Job(#[from] JobError),
}

/// What follows a finished stage.
#[derive(Debug, Clone, PartialEq)]
pub enum NextStage {
    /// The job's result: it is done.
    Result(Box<JobResult>),
    /// Another stage: its shards, and the state they start from.
    Shards { state: String, shards: Vec<Shard> },
}

/// Steps of the integrator (iterations of a map) one simulation takes,
/// and samples kept.
fn work_of(plan: &SimulationPlan) -> (f64, f64) {
    let end = plan.spec.window.end();
    let steps = match (&plan.spec.model, &plan.spec.method) {
        (Model::Logistic(_) | Model::Henon(_), _) => end,
        (_, Method::Rk4 { step }) => end / step,
        // An adaptive step is not known before the run. Measured at
        // rtol = 1e-9: about 330 accepted steps per crank revolution of the
        // five-bar (at 40 to 400 r/min) and 100 per forcing period of the
        // Duffing oscillator; an error per step of order h^5 makes the
        // count grow as rtol^(-1/5).
        (model, Method::Dopri5(options)) => {
            let (period, per_period) = match model {
                Model::FiveBar(m) => (60.0 / m.params().omega_rpm, 330.0),
                Model::Duffing(m) => (m.forcing_period(), 100.0),
                // Not measured: Dopri5 on Lorenz at rtol = 1e-9 is taken to
                // step about as finely as its RK4 default (h = 0.005).
                Model::Lorenz(_) => (1.0, 200.0),
                Model::Logistic(_) | Model::Henon(_) => (1.0, 1.0),
            };
            end / period * per_period * (1e-9 / options.rtol).powf(0.2)
        }
    };
    (steps, plan.samples as f64)
}

/// Seconds one simulation takes on one core, roughly: the cost of a step
/// of each model and method measured on this project's 2-core machine
/// (release build), plus the metric's cost per sample. Within a few times
/// either way, which is all shard sizing needs.
pub fn estimated_seconds(plan: &SimulationPlan) -> f64 {
    let (steps, samples) = work_of(plan);
    let in_lanes = runs_in_lanes(&plan.spec);
    let per_step = match (plan.model_type, &plan.spec.method, in_lanes) {
        (ModelType::Logistic | ModelType::Henon, _, _) => 3e-9,
        // 26.7 ms for 400,000 RK4 steps (docs/BENCHMARKS.md, load 7);
        // Dopri5's step is about 7/4 of that.
        (ModelType::Lorenz, Method::Rk4 { .. }, _) => 7e-8,
        (ModelType::Lorenz, Method::Dopri5(_), _) => 1.2e-7,
        // In lanes, as a sweep's or a swarm's points run: `chaoslab run
        // --threads 1` of 32-point sweeps on a quiet machine (2026-12-24):
        // five-bar RK4 at h = 1e-4 s, 8 s, 1.80 s; the Figure 7 sweep
        // (Dopri5 at 1e-9) 20.8 s for 407 points of some 36,300 steps each
        // on one worker; Duffing at h = 0.01 and Dopri5 at 1e-9 over
        // t = 10,000, 2.55 s and 0.85 s.
        (ModelType::Duffing, Method::Rk4 { .. }, true) => 8e-8,
        (ModelType::Duffing, Method::Dopri5(_), true) => 1.4e-7,
        (ModelType::FiveBar, Method::Rk4 { .. }, true) => 7e-7,
        (ModelType::FiveBar, Method::Dopri5(_), true) => 1.3e-6,
        // One at a time (a simulation, or tangent vectors beside the
        // state): the five-bar's measured under a load average of 4; a
        // Duffing simulation of 10^7 RK4 steps, 1.18 s on a quiet machine.
        (ModelType::Duffing, Method::Rk4 { .. }, false) => 1.2e-7,
        (ModelType::Duffing, Method::Dopri5(_), false) => 2e-7,
        (ModelType::FiveBar, Method::Rk4 { .. }, false) => 1.6e-6,
        (ModelType::FiveBar, Method::Dopri5(_), false) => 4.3e-6,
    };
    // Indicators: Lyapunov exponents multiply the integration (tangent
    // vectors beside the state), the series indicators add about 5 ns per
    // operation (the 0-1 test of 4000 samples and 100 frequencies: 370
    // million instructions, docs/BENCHMARKS.md).
    let (factor, series) = plan.indicators.as_ref().map_or((1.0, 0.0), |i| {
        (
            i.step_cost_factor(),
            i.series_operations(plan.samples) as f64 * 5e-9,
        )
    });
    steps * per_step * factor + samples * 2e-7 + series
}

/// Units per shard: `requested`, or as many as fit in the seconds a
/// shard aims at: [`SHARD_SECONDS`], or less (not under
/// [`MIN_SHARD_SECONDS`]) when that would make fewer than [`MIN_SHARDS`].
/// When the units run in lanes (`lanes` > 1), rounded down to a multiple
/// of [`LANE_TASK_UNITS`] when that many fit, else of `lanes`, so that a
/// shard is whole tasks of full lanes. Then held to `bounds`: at least
/// their seconds of work by the estimate (a request for shards of a few
/// microseconds is raised), and no more shards than they allow.
fn shard_size(
    requested: Option<usize>,
    seconds_per_unit: f64,
    units: usize,
    lanes: usize,
    bounds: ShardLimits,
) -> usize {
    let size = match requested {
        Some(n) => n,
        None if seconds_per_unit > 0.0 && seconds_per_unit.is_finite() => {
            let job_seconds = seconds_per_unit * units as f64;
            let seconds = (job_seconds / MIN_SHARDS as f64).clamp(MIN_SHARD_SECONDS, SHARD_SECONDS);
            let size = (seconds / seconds_per_unit).floor().min(1e12) as usize;
            let lanes = lanes.max(1);
            let whole = if lanes > 1 && size >= LANE_TASK_UNITS {
                LANE_TASK_UNITS
            } else {
                lanes
            };
            if size >= whole {
                size / whole * whole
            } else {
                size
            }
        }
        None => units,
    };
    let estimated = seconds_per_unit > 0.0 && seconds_per_unit.is_finite();
    let floor = if estimated && bounds.min_seconds > 0.0 {
        (bounds.min_seconds / seconds_per_unit).ceil().min(1e12) as usize
    } else {
        1
    };
    let cap = units.div_ceil(bounds.max_shards.max(1));
    size.max(floor).max(cap).clamp(1, units.max(1))
}

fn split(first: u64, units: usize, size: usize) -> Vec<Shard> {
    (0..units)
        .step_by(size.max(1))
        .map(|start| Shard {
            kind: ShardKind::Units,
            first: first + start as u64,
            count: size.min(units - start) as u64,
        })
        .collect()
}

fn sweep_shard_size(plan: &SweepPlan) -> usize {
    let n = plan.points.len();
    // The first, middle and last points: the grid's corners differ most.
    let sample: Vec<f64> = [0, n / 2, n.saturating_sub(1)]
        .iter()
        .filter_map(|&i| plan.points.get(i))
        .map(|p| estimated_seconds(&p.plan))
        .collect();
    let mean = sample.iter().sum::<f64>() / sample.len().max(1) as f64;
    let lanes = match plan.points.first() {
        Some(point) if runs_in_lanes(&point.plan.spec) => LANES,
        _ => 1,
    };
    shard_size(plan.shard_points, mean, n, lanes, plan.shard_limits)
}

fn generation_shards(plan: &OptimizePlan, generation: usize) -> Vec<Shard> {
    let particles = plan.swarm.particles;
    let centre: Vec<f64> = plan
        .bounds()
        .iter()
        .map(|(lo, hi)| 0.5 * (lo + hi))
        .collect();
    let (seconds, lanes) = plan.plan_at(&centre).map_or((0.0, 1), |p| {
        let lanes = if runs_in_lanes(&p.spec) { LANES } else { 1 };
        (estimated_seconds(&p), lanes)
    });
    let size = shard_size(
        plan.shard_points,
        seconds,
        particles,
        lanes,
        plan.shard_limits(),
    );
    split((generation * particles) as u64, particles, size)
}

/// The shards of a job's first stage.
pub fn first_stage(job: &Job) -> Vec<Shard> {
    match job {
        Job::Sweep(plan) => split(0, plan.points.len(), sweep_shard_size(plan)),
        Job::Optimize(plan) => generation_shards(plan, 0),
        Job::Simulate(_) | Job::Analyze(_) => vec![Shard {
            kind: ShardKind::Whole,
            first: 0,
            count: job.work_units(),
        }],
    }
}

/// What scores one position: [`OptimizePlan::score`], or a stand-in.
pub type ScoreFn<'a> = dyn Fn(&[f64], &CancelToken) -> Result<Scored, JobError> + Sync + 'a;

/// The swarm before generation 0, or as `state` carries it.
pub fn swarm_state(plan: &OptimizePlan, state: Option<&str>) -> Result<SwarmState, StageError> {
    match state {
        None => Ok(SwarmState::start(&plan.bounds(), &plan.swarm)),
        Some(text) => serde_json::from_str(text).map_err(|e| StageError::Damaged {
            stage: 0,
            reason: format!("the swarm's state cannot be read: {e}"),
        }),
    }
}

/// What scores several positions at once, answering through the batch
/// by the position's place in the slice: [`OptimizePlan::score_batch`],
/// or the positions one by one.
pub type ScoresFn<'a> = dyn Fn(&[&[f64]], &CancelToken, &mut Batch<'_, Scored>) + Sync + 'a;

/// Evaluates the particles `range` (evaluation indices, generation x
/// particles + particle) of the swarm in `state`, as [`run_unit_batches`]
/// does for sweep points: `batch` particles per rayon task, scored
/// together by `score_batch` (the lanes), each as `score` scores it alone.
#[expect(clippy::too_many_arguments, reason = "each is one independent seam")]
pub fn run_generation(
    plan: &OptimizePlan,
    state: &SwarmState,
    range: Range<usize>,
    restored: &HashMap<usize, Scored>,
    progress: &dyn Progress,
    cancel: &CancelToken,
    stop: &CancelToken,
    batch: usize,
    score: &ScoreFn<'_>,
    score_batch: &ScoresFn<'_>,
    record: &(dyn Fn(usize, &Scored) + Sync),
) -> Result<Vec<Scored>, JobError> {
    let particles = plan.swarm.particles;
    let base = state.iteration * particles;
    let position = |i: usize| state.positions.get(i.wrapping_sub(base));
    let missing = |i: usize| JobError::Failed {
        reason: format!("evaluation {i} is not in generation {}", state.iteration),
    };
    let range = range.start.max(base)..range.end.min(base + particles);
    run_unit_batches(
        range,
        restored,
        progress,
        cancel,
        stop,
        batch,
        &|i, cancel| match position(i) {
            Some(x) => score(x, cancel),
            None => Err(missing(i)),
        },
        &|units, cancel, batch| {
            let mut positions: Vec<&[f64]> = Vec::with_capacity(units.len());
            let mut at = Vec::with_capacity(units.len());
            for &i in units {
                match position(i) {
                    Some(x) => {
                        positions.push(x);
                        at.push(i);
                    }
                    None if (batch.start)() => (batch.finish)(i, Err(missing(i))),
                    None => return,
                }
            }
            let Batch { start, finish } = batch;
            let mut finish = |k: usize, scored| finish(at[k], scored);
            score_batch(
                &positions,
                cancel,
                &mut Batch {
                    start: &mut **start,
                    finish: &mut finish,
                },
            );
        },
        record,
        &|i| {
            format!(
                "evaluation {i} (particle {} of generation {})",
                i - base,
                state.iteration
            )
        },
    )
}

fn decode<T: serde::de::DeserializeOwned>(
    stage: u64,
    range: Range<u64>,
    units: &[(u64, String)],
) -> Result<Vec<T>, StageError> {
    let damaged = |reason: String| StageError::Damaged { stage, reason };
    if units.len() as u64 != range.end - range.start {
        return Err(damaged(format!(
            "{} of the {} units {}..{} are saved",
            units.len(),
            range.end - range.start,
            range.start,
            range.end
        )));
    }
    units
        .iter()
        .zip(range)
        .map(|((index, data), want)| {
            if *index != want {
                return Err(damaged(format!("unit {want} is missing")));
            }
            serde_json::from_str(data).map_err(|e| damaged(format!("unit {index}: {e}")))
        })
        .collect()
}

/// Every stage's units, in index order: what the stage spans.
pub fn stage_units(job: &Job, stage: u64) -> Range<u64> {
    match job {
        Job::Sweep(plan) => 0..plan.points.len() as u64,
        Job::Optimize(plan) => {
            let p = plan.swarm.particles as u64;
            let g = stage.min(plan.swarm.iterations as u64);
            if g == plan.swarm.iterations as u64 {
                // The finishing stage reads every evaluation.
                0..g * p
            } else {
                g * p..(g + 1) * p
            }
        }
        Job::Simulate(_) | Job::Analyze(_) => 0..0,
    }
}

/// What follows stage `stage` of `job`, from every unit it spans (index
/// order, see [`stage_units`]) and the state it started from.
pub fn after_stage(
    job: &Job,
    stage: u64,
    state: Option<&str>,
    units: &[(u64, String)],
) -> Result<NextStage, StageError> {
    match job {
        Job::Sweep(plan) => {
            let points: Vec<SweepPoint> = decode(stage, stage_units(job, stage), units)?;
            Ok(NextStage::Result(Box::new(JobResult::Sweep(assemble(
                plan, points,
            )))))
        }
        Job::Optimize(plan) => {
            let mut swarm = swarm_state(plan, state)?;
            if swarm.iteration as u64 != stage {
                return Err(StageError::Damaged {
                    stage,
                    reason: format!("the state is of generation {}", swarm.iteration),
                });
            }
            let scored: Vec<Scored> = decode(stage, stage_units(job, stage), units)?;
            swarm.absorb(plan.goal, scored.into_iter().map(|s| s.outcome).collect());
            let shards = if swarm.iteration + 1 < plan.swarm.iterations {
                swarm.advance(&plan.bounds(), &plan.swarm);
                generation_shards(plan, swarm.iteration)
            } else {
                vec![Shard {
                    kind: ShardKind::Finish,
                    first: plan.evaluations() as u64,
                    count: 0,
                }]
            };
            let state = serde_json::to_string(&swarm).map_err(|e| StageError::Damaged {
                stage,
                reason: format!("the swarm's state cannot be written: {e}"),
            })?;
            Ok(NextStage::Shards { state, shards })
        }
        Job::Simulate(_) | Job::Analyze(_) => Err(StageError::Damaged {
            stage,
            reason: format!("a {} job has no stages to gather", job.kind().name()),
        }),
    }
}

/// A swarm's last step: the result from the final state and every
/// evaluation (index order).
pub fn finish_swarm(
    plan: &OptimizePlan,
    state: Option<&str>,
    units: &[(u64, String)],
    cancel: &CancelToken,
) -> Result<JobResult, StageError> {
    let swarm = swarm_state(plan, state)?;
    let stage = plan.swarm.iterations as u64;
    let scored: Vec<Scored> = decode(stage, 0..plan.evaluations() as u64, units)?;
    let particles = plan.swarm.particles;
    let evaluations: Vec<Evaluation<Payload>> = scored
        .into_iter()
        .enumerate()
        .map(|(i, s)| Evaluation {
            iteration: i / particles,
            particle: i % particles,
            position: s.position,
            outcome: s.outcome,
        })
        .collect();
    let outcome = SwarmOutcome {
        best: swarm.best(),
        history: swarm.history,
        evaluations,
    };
    // The best point's portrait, computed again: one simulation, within
    // the job's step limit.
    let budget = crate::control::StepBudget::new(plan.max_job_steps());
    Ok(JobResult::Optimize(plan.finish(outcome, cancel, &budget)?))
}

#[cfg(test)]
mod tests;
