//! The bounds on the work one job may ask for, which every spec is checked
//! against before anything runs.
//!
//! A floor of its own beneath the spec, the work model and the job kinds,
//! which all read it: the server fills it from its flags, `chaoslab run`
//! takes the defaults.

use serde::{Deserialize, Serialize};

/// Bounds on the work one job may ask for. The server sets them from its
/// configuration; `chaoslab run` uses the defaults.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Limits {
    /// Points of one sweep.
    pub max_sweep_points: usize,
    /// Integration steps of one simulation (RK4: known in advance; the
    /// adaptive method is stopped there).
    pub max_steps_per_simulation: u64,
    /// Samples kept by one simulation.
    pub max_samples: usize,
    /// Evaluations of one optimisation (particles x iterations).
    pub max_evaluations: usize,
    /// Points of one analysis.
    pub max_analyze_points: usize,
    /// Bifurcation values kept per sweep point.
    pub max_bifurcation_points: usize,
    /// Steps of one whole job (sweep points x steps, swarm evaluations x
    /// steps), in the work model's unit (see `study::work`).
    pub max_job_steps: u64,
    /// The least work a shard is given, in seconds on one core by the work
    /// model, whatever a spec's `shard_points` asks (unless the job, or
    /// its stage, is smaller): a shard costs the queue a claim, its
    /// checkpoints and a completion, milliseconds, so shards of a few
    /// microseconds of work spend their time on the queue. 0 lifts it.
    pub min_shard_seconds: f64,
    /// Shards of one stage of a job at most: the queue's tasks of one job,
    /// however small its shards are asked to be.
    pub max_shards_per_job: usize,
}

/// How finely a job may be cut into shards (see [`Limits`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShardLimits {
    pub min_seconds: f64,
    pub max_shards: usize,
}

impl Limits {
    pub fn shards(&self) -> ShardLimits {
        ShardLimits {
            min_seconds: self.min_shard_seconds,
            max_shards: self.max_shards_per_job,
        }
    }
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_sweep_points: 10_000,
            max_steps_per_simulation: 50_000_000,
            max_samples: 1_000_000,
            max_evaluations: 10_000,
            max_analyze_points: 10_000_000,
            max_bifurcation_points: 10_000,
            max_job_steps: 10_000_000_000,
            min_shard_seconds: 0.1,
            max_shards_per_job: 1_000,
        }
    }
}
