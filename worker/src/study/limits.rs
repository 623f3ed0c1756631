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
        }
    }
}
