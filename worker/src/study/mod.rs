//! Studies: the four job kinds of the v1 contract, a spec in and a result
//! out.
//!
//! [`parse_json`] checks a whole spec before any work starts and reports
//! every problem with its JSON Pointer; [`run`] executes the checked
//! [`Job`] on the current rayon pool. The spec is read straight from its
//! JSON text into typed wire structs, never through a `serde_json::Value`
//! of the whole body: a first pass reads only `kind` (and finds any syntax
//! error), the second the kind's own shape, with the large arrays (points,
//! series, axis values) kept as raw text until they can be read into
//! compact buffers with their limits in hand (see `wire`). What a job
//! costs is counted in one unit for every model (see `work`). The worker never learns where a job came from:
//! the server and `chaoslab run` both call these two functions, and so get
//! byte-identical results for the same spec. Parallel work (sweep points,
//! one swarm iteration's evaluations) is collected by index, and the random
//! numbers of the swarm are drawn on one thread in a fixed order, so the
//! number of threads never changes a result.
//!
//! The modules are floors, each reading only those beneath it, so that
//! every one can be read with only the ones it names and none names one
//! above it:
//!
//! - the bottom floor, which all the others share: `error` (field errors
//!   and JSON Pointers),
//!   `model_type` and `limits` (the model table and the bounds a spec is
//!   checked against), with `clock` and `defaults` beside the table;
//!   `indicators` (the chaos indicators' wire shape, plan and output),
//!   `point` (a sweep's finished point and its checkpoint), `job` (the
//!   kind, [`JobError`], [`RunContext`]), `batch` (a range of units run in
//!   parallel batches), `schema_parts` (what the schema derives call for)
//!   and `pso`;
//! - the parts of a spec: `work` (what it costs), `wire` (the bounded
//!   readers), then `spec` (one simulation, wire in, plan out);
//! - the four job kinds: `simulate`, then `sweep`, `optimize` and
//!   `analyze`, which evaluate simulations (or score a portrait) as
//!   `simulate` does;
//! - this module, which ties the kinds into a [`Job`] and a [`JobResult`]
//!   and runs them, with the two that read whole jobs beside it: `shard`
//!   (a job cut into stages of shards) and `schema` (the contract's JSON
//!   Schemas). Nothing beneath names these.
//!
//! The types the server names are re-exported here from the floor that
//! defines them; inside the study each module imports from that floor.

pub mod analyze;
pub mod batch;
pub mod canonical;
pub mod clock;
pub mod defaults;
pub mod error;
pub mod indicators;
pub mod job;
pub mod limits;
pub mod model_type;
pub mod optimize;
pub mod point;
pub mod pso;
pub mod schema;
pub mod schema_parts;
pub mod shard;
pub mod simulate;
pub mod spec;
pub mod sweep;
pub mod wire;
pub mod work;

pub use clock::Clock;
pub use error::{FieldError, SpecError};
pub use job::{JobError, JobKind, RunContext, UnknownKind};
pub use limits::Limits;
pub use model_type::ModelType;
pub use point::SweepCheckpoint;

use crate::control::RateLimited;
use serde::Serialize;
use serde_json::Value;
use std::time::{Duration, Instant};

/// A checked job.
#[derive(Debug, Clone, PartialEq)]
pub enum Job {
    Simulate(Box<spec::SimulationPlan>),
    Sweep(sweep::SweepPlan),
    Optimize(Box<optimize::OptimizePlan>),
    Analyze(analyze::AnalyzePlan),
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
                    format!(
                        "unknown kind `{}`: one of simulate, sweep, optimize, analyze",
                        error::echo(k)
                    ),
                )
            }),
        Some(_) => Err(SpecError::new("/kind", "must be a string")),
    }
}

/// Checks a job spec completely (a spec already in memory as a `Value`:
/// tests and tools; bodies go through [`parse_json`]).
pub fn parse(value: &Value, limits: &Limits) -> Result<Job, SpecError> {
    let json = serde_json::to_vec(value)
        .map_err(|e| SpecError::new("", format!("cannot serialise the spec: {e}")))?;
    parse_json(&json, limits).map_err(|e| match e {
        ParseError::Invalid(e) => e,
        ParseError::Malformed(detail) => SpecError::new("", detail),
    })
}

/// Why a body is not a job.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ParseError {
    /// Not JSON at all (a syntax error, trailing text, an unfinished body).
    #[error("malformed JSON: {0}")]
    Malformed(String),
    #[error("invalid spec: {0}")]
    Invalid(#[from] SpecError),
}

/// Checks a job spec, given as JSON text, completely.
///
/// # Errors
/// [`ParseError::Malformed`] when the text is not JSON, else every problem
/// of the spec with its pointer.
pub fn parse_json(json: &[u8], limits: &Limits) -> Result<Job, ParseError> {
    let kind = {
        let mut probe = serde_json::Deserializer::from_slice(json);
        let kind = <wire::KindField as serde::Deserialize>::deserialize(&mut probe)
            .and_then(|kind| probe.end().map(|()| kind))
            .map_err(|e| ParseError::Malformed(e.to_string()))?;
        match kind {
            wire::KindField::NotAnObject => {
                return Err(SpecError::new("", "a job spec must be a JSON object").into());
            }
            wire::KindField::Missing => {
                return Err(SpecError::new(
                    "/kind",
                    "missing: one of simulate, sweep, optimize, analyze",
                )
                .into());
            }
            wire::KindField::NotAString => {
                return Err(SpecError::new("/kind", "must be a string").into());
            }
            wire::KindField::Named(name) => JobKind::ALL
                .into_iter()
                .find(|kind| kind.name() == name)
                .ok_or_else(|| {
                    SpecError::new(
                        "/kind",
                        format!("unknown kind `{name}`: one of simulate, sweep, optimize, analyze"),
                    )
                })?,
        }
    };
    Ok(match kind {
        JobKind::Simulate => {
            let wire: spec::SimulationWire = error::deserialize_slice(json, "")?;
            Job::Simulate(Box::new(spec::plan_simulation(&wire, "", limits)?))
        }
        JobKind::Sweep => Job::Sweep(sweep::parse(json, limits)?),
        JobKind::Optimize => Job::Optimize(Box::new(optimize::parse(json, limits)?)),
        JobKind::Analyze => Job::Analyze(analyze::parse(json, limits)?),
    })
}

/// A finished job's result: the JSON the API serves. Contains nothing that
/// depends on the machine or the clock.
// These types are the one definition of a result: the worker writes
// them and the server reads stored results back through them (plots, CSV,
// portraits), so a field added here is seen by both. Each variant carries
// its `kind` and (but for an analysis) its `model`, typed, so what a
// result is (a map or a flow, its time unit) follows from the result
// itself ([`ModelType::clock`]). Reading one back goes through
// [`JobResult::deserialize_as`] with the kind named in the result, not
// through an untagged guess.
#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
#[serde(untagged)]
#[schemars(rename = "Result")]
pub enum JobResult {
    Simulate(simulate::SimulateResult),
    Sweep(sweep::SweepResult),
    Optimize(optimize::OptimizeResult),
    Analyze(analyze::AnalyzeResult),
}

impl JobResult {
    pub fn kind(&self) -> JobKind {
        match self {
            JobResult::Simulate(_) => JobKind::Simulate,
            JobResult::Sweep(_) => JobKind::Sweep,
            JobResult::Optimize(_) => JobKind::Optimize,
            JobResult::Analyze(_) => JobKind::Analyze,
        }
    }

    /// Reads a result of `kind` back from any deserializer (the server
    /// wraps one that reports the failing field's path).
    ///
    /// # Errors
    /// The deserializer's, when the data is not a result of that kind.
    pub fn deserialize_as<'de, D: serde::Deserializer<'de>>(
        kind: JobKind,
        deserializer: D,
    ) -> Result<JobResult, D::Error> {
        use serde::Deserialize as _;
        Ok(match kind {
            JobKind::Simulate => {
                JobResult::Simulate(simulate::SimulateResult::deserialize(deserializer)?)
            }
            JobKind::Sweep => JobResult::Sweep(sweep::SweepResult::deserialize(deserializer)?),
            JobKind::Optimize => {
                JobResult::Optimize(optimize::OptimizeResult::deserialize(deserializer)?)
            }
            JobKind::Analyze => {
                JobResult::Analyze(analyze::AnalyzeResult::deserialize(deserializer)?)
            }
        })
    }
}

/// A result with the wall time it took (kept apart: wall time differs
/// between identical runs).
#[derive(Debug, Clone, PartialEq)]
pub struct JobOutput {
    pub result: JobResult,
    pub wall_time: Duration,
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
