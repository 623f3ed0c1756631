//! A sweep's finished point: what a sweep hands on for every point of its
//! grid, checkpoints as each finishes, stores between the shards that
//! compute them and assembles into its result.
//!
//! A floor beneath the job kinds because more than the sweep reads it: the
//! [`SweepCheckpoint`] a running job may be given ([`super::job::RunContext`])
//! saves these points, and the fan-out (`shard`) carries them between
//! machines; the sweep re-exports them where they have always been named.

use super::indicators::IndicatorResults;
use crate::metric::uniformity::Uniformity;
use crate::simulate::Diagnostics;
use serde::{Deserialize, Serialize};

/// Whether a point produced a score.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum PointStatus {
    Succeeded,
    Failed,
}

/// One finished point (also the unit of checkpointing).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SweepPoint {
    pub index: Vec<usize>,
    pub params: Vec<f64>,
    pub status: PointStatus,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub uniformity: Option<Uniformity>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub diagnostics: Option<Diagnostics>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub error: Option<String>,
    /// The first `max_points` values of the bifurcation observable.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub bifurcation: Option<Vec<f64>>,
    /// The chaos indicators (no Lyapunov running estimates).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub indicators: Option<IndicatorResults>,
}

/// Saved sweep points, so that an interrupted sweep resumes instead of
/// starting again. The server implements it over its database.
pub trait SweepCheckpoint: Sync {
    /// Points finished by an earlier attempt, by index.
    fn completed(&self) -> Vec<(usize, SweepPoint)>;
    /// Called once per newly finished point, from worker threads.
    fn record(&self, index: usize, point: &SweepPoint);
}
