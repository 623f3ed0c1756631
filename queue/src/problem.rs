//! The RFC 9457 problem document a failed job keeps.
//!
//! A job that fails (its spec refused on a worker, its computation
//! failing, the processes giving up on it) stores the problem a client
//! will read, so the queue writes it in the same shape the HTTP API
//! answers with: `type` under [`PROBLEM_BASE`], `title`, `status`,
//! `detail`, the field errors of a spec. It lives here, below the HTTP
//! server, because the queue writes it and must not depend on the API;
//! the server's `ApiError` renders every request's failure through it.

use chaoslab_worker::study::{FieldError, SpecError};
use http::StatusCode;
use serde::{Deserialize, Serialize};

/// The media type of every error body.
pub const PROBLEM_JSON: &str = "application/problem+json";

/// Problem types are URIs under this base, one slug per kind of problem
/// (documented in the OpenAPI document).
pub const PROBLEM_BASE: &str = "https://example.invalid/chaoslab/problems/";

/// An RFC 9457 problem body.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Problem {
    #[serde(rename = "type")]
    pub problem_type: String,
    pub title: String,
    pub status: u16,
    pub detail: String,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub instance: Option<String>,
    /// Field errors of a rejected spec (JSON Pointer and reason).
    #[serde(skip_serializing_if = "Vec::is_empty", default)]
    pub errors: Vec<ProblemField>,
}

/// One field error inside a problem (the worker's [`FieldError`]).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ProblemField {
    pub pointer: String,
    pub reason: String,
}

impl From<&FieldError> for ProblemField {
    fn from(e: &FieldError) -> Self {
        ProblemField {
            pointer: e.pointer.clone(),
            reason: e.reason.clone(),
        }
    }
}

impl Problem {
    pub fn new(slug: &str, title: &str, status: StatusCode, detail: impl Into<String>) -> Self {
        Problem {
            problem_type: format!("{PROBLEM_BASE}{slug}"),
            title: title.to_owned(),
            status: status.as_u16(),
            detail: detail.into(),
            instance: None,
            errors: Vec::new(),
        }
    }

    /// The problem a job spec's field errors make.
    pub fn invalid_spec(error: &SpecError) -> Self {
        Problem {
            errors: error.errors.iter().map(ProblemField::from).collect(),
            ..Problem::new(
                "invalid-spec",
                "The job spec is invalid",
                StatusCode::UNPROCESSABLE_ENTITY,
                format!(
                    "{} problem(s) in the job spec; see `errors`",
                    error.errors.len()
                ),
            )
        }
    }

    /// The problem stored with a job the processes gave up on (its
    /// attempts spent on failures of theirs, not of the job's).
    pub fn job_internal_error(detail: impl Into<String>) -> Self {
        Problem::new(
            "job-internal-error",
            "The server failed to run the job",
            StatusCode::INTERNAL_SERVER_ERROR,
            detail,
        )
    }

    /// The problem stored with a job whose computation failed.
    pub fn job_failed(reason: impl Into<String>) -> Self {
        Problem::new(
            "job-failed",
            "The computation failed",
            StatusCode::UNPROCESSABLE_ENTITY,
            reason,
        )
    }

    pub fn with_instance(mut self, instance: impl Into<String>) -> Self {
        self.instance = Some(instance.into());
        self
    }

    pub fn to_json(&self) -> String {
        // A struct of strings and numbers always serialises.
        serde_json::to_string(self).unwrap_or_else(|_| String::from("{}"))
    }
}
