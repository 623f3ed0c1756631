//! What every job kind shares, beneath all four: the kind's name
//! ([`JobKind`]), how a job fails ([`JobError`]) and what a running job may
//! talk to ([`RunContext`]).
//!
//! Each kind (`simulate`, `sweep`, `optimize`, `analyze`) returns these and
//! runs under them, and `study` itself, which ties the kinds together into
//! a [`Job`](super::Job), sits above all of them. Kept apart from the kinds
//! and from `study`, they let every kind be built on this floor alone,
//! never on another kind's module or on the module that gathers them.

use super::error::{SpecError, echo};
use super::point::SweepCheckpoint;
use crate::control::{CancelToken, Progress};
use serde::Serialize;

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

/// A name that is not one of the job kinds.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown kind `{name}`: one of simulate, sweep, optimize, analyze")]
pub struct UnknownKind {
    /// The name given, shortened for an error message.
    pub name: String,
}

impl std::str::FromStr for JobKind {
    type Err = UnknownKind;

    fn from_str(name: &str) -> Result<Self, Self::Err> {
        JobKind::ALL
            .into_iter()
            .find(|kind| kind.name() == name)
            .ok_or_else(|| UnknownKind { name: echo(name) })
    }
}

/// For stores that read the kind back as text (sqlx's `try_from`).
impl TryFrom<String> for JobKind {
    type Error = UnknownKind;

    fn try_from(name: String) -> Result<Self, Self::Error> {
        name.parse()
    }
}

impl std::fmt::Display for JobKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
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
