//! Studies: the four job kinds of the v1 contract, a spec in and a result
//! out.
//!
//! [`parse`] checks a whole spec before any work starts and reports every
//! problem with its JSON Pointer; [`run`] executes the checked [`Job`] on
//! the current rayon pool. The worker never learns where a job came from:
//! the server and `chaoslab run` both call these two functions, and so get
//! byte-identical results for the same spec. Parallel work (sweep points,
//! one swarm iteration's evaluations) is collected by index, and the random
//! numbers of the swarm are drawn on one thread in a fixed order, so the
//! number of threads never changes a result.

pub mod analyze;
pub mod error;
pub mod indicators;
pub mod optimize;
pub mod pso;
pub mod shard;
pub mod simulate;
pub mod spec;
pub mod sweep;

pub use error::{FieldError, SpecError};
pub use spec::{Limits, ModelType};

use crate::control::{CancelToken, Progress, RateLimited};
use serde::Serialize;
use serde_json::Value;
use std::time::{Duration, Instant};

/// A checked job.
#[derive(Debug, Clone, PartialEq)]
pub enum Job {
    Simulate(Box<spec::SimulationPlan>),
    Sweep(sweep::SweepPlan),
    Optimize(optimize::OptimizePlan),
    Analyze(analyze::AnalyzePlan),
}

/// The job kinds of the v1 contract.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JobKind {
    Simulate,
    Sweep,
    Optimize,
    Analyze,
}

impl JobKind {
    pub const ALL: [JobKind; 4] = [
        JobKind::Simulate,
        JobKind::Sweep,
        JobKind::Optimize,
        JobKind::Analyze,
    ];

    pub fn name(self) -> &'static str {
        match self {
            JobKind::Simulate => "simulate",
            JobKind::Sweep => "sweep",
            JobKind::Optimize => "optimize",
            JobKind::Analyze => "analyze",
        }
    }
}

impl Job {
    pub fn kind(&self) -> JobKind {
        match self {
            Job::Simulate(_) => JobKind::Simulate,
            Job::Sweep(_) => JobKind::Sweep,
            Job::Optimize(_) => JobKind::Optimize,
            Job::Analyze(_) => JobKind::Analyze,
        }
    }

    /// Units of work, the `total` of progress reports.
    pub fn work_units(&self) -> u64 {
        match self {
            Job::Simulate(_) => crate::simulate::PROGRESS_TOTAL,
            Job::Sweep(plan) => plan.points.len() as u64,
            Job::Optimize(plan) => plan.evaluations() as u64,
            Job::Analyze(_) => 1,
        }
    }
}

/// The kind named by a spec, without checking the rest.
pub fn kind_of(value: &Value) -> Result<JobKind, SpecError> {
    let Some(object) = value.as_object() else {
        return Err(SpecError::new("", "a job spec must be a JSON object"));
    };
    match object.get("kind") {
        None => Err(SpecError::new(
            "/kind",
            "missing: one of simulate, sweep, optimize, analyze",
        )),
        Some(Value::String(k)) => JobKind::ALL
            .into_iter()
            .find(|kind| kind.name() == k)
            .ok_or_else(|| {
                SpecError::new(
                    "/kind",
                    format!("unknown kind `{k}`: one of simulate, sweep, optimize, analyze"),
                )
            }),
        Some(_) => Err(SpecError::new("/kind", "must be a string")),
    }
}

/// Checks a job spec completely.
pub fn parse(value: &Value, limits: &Limits) -> Result<Job, SpecError> {
    let kind = kind_of(value)?;
    let mut body = value.clone();
    if let Some(object) = body.as_object_mut() {
        object.remove("kind");
    }
    Ok(match kind {
        JobKind::Simulate => Job::Simulate(Box::new(spec::parse_simulation(&body, "", limits)?)),
        JobKind::Sweep => Job::Sweep(sweep::parse(&body, limits)?),
        JobKind::Optimize => Job::Optimize(optimize::parse(&body, limits)?),
        JobKind::Analyze => Job::Analyze(analyze::parse(&body, limits)?),
    })
}

/// A finished job's result: the JSON the API serves. Contains nothing that
/// depends on the machine or the clock.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum JobResult {
    Simulate(simulate::SimulateResult),
    Sweep(sweep::SweepResult),
    Optimize(optimize::OptimizeResult),
    Analyze(analyze::AnalyzeResult),
}

/// A result with the wall time it took (kept apart: wall time differs
/// between identical runs).
#[derive(Debug, Clone, PartialEq)]
pub struct JobOutput {
    pub result: JobResult,
    pub wall_time: Duration,
}

/// Why a job did not produce a result.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JobError {
    /// The spec is wrong: no retry can help.
    #[error("invalid spec: {0}")]
    Invalid(#[from] SpecError),
    /// The computation itself failed (divergence, a locking mechanism):
    /// deterministic, so no retry can help either.
    #[error("{reason}")]
    Failed { reason: String },
    #[error("cancelled")]
    Cancelled,
}

/// Saved sweep points, so that an interrupted sweep resumes instead of
/// starting again. The server implements it over its database.
pub trait SweepCheckpoint: Sync {
    /// Points finished by an earlier attempt, by index.
    fn completed(&self) -> Vec<(usize, sweep::SweepPoint)>;
    /// Called once per newly finished point, from worker threads.
    fn record(&self, index: usize, point: &sweep::SweepPoint);
}

/// What a running job may talk to.
#[derive(Clone, Copy)]
pub struct RunContext<'a> {
    pub progress: &'a dyn Progress,
    pub cancel: &'a CancelToken,
    pub checkpoint: Option<&'a dyn SweepCheckpoint>,
}

impl std::fmt::Debug for RunContext<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunContext")
            .field("cancel", self.cancel)
            .field("checkpoint", &self.checkpoint.is_some())
            .finish_non_exhaustive()
    }
}

/// How often progress is passed on at most.
pub const PROGRESS_INTERVAL: Duration = Duration::from_millis(100);

/// Runs a checked job on the current rayon pool.
pub fn run(job: &Job, context: RunContext<'_>) -> Result<JobOutput, JobError> {
    let started = Instant::now();
    let limited = RateLimited::new(context.progress, PROGRESS_INTERVAL);
    let context = RunContext {
        progress: &limited,
        ..context
    };
    let result = match job {
        Job::Simulate(plan) => JobResult::Simulate(simulate::run(plan, &context)?),
        Job::Sweep(plan) => JobResult::Sweep(sweep::run(plan, &context)?),
        Job::Optimize(plan) => JobResult::Optimize(optimize::run(plan, &context)?),
        Job::Analyze(plan) => JobResult::Analyze(analyze::run(plan, &context)?),
    };
    Ok(JobOutput {
        result,
        wall_time: started.elapsed(),
    })
}

#[cfg(test)]
mod tests;
