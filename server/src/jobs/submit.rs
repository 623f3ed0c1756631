//! Checking a submission before anything is stored.
//!
//! A spec is checked completely with the worker's own
//! `study::parse_json`, so the queue only ever holds specs that run. The
//! parse (straight from the text into typed buffers) and the spec hash are
//! CPU work: a small body that is not a sweep is checked where it arrived
//! (a few microseconds, cheaper than the hand-off), anything else on the
//! dispatcher's request pool (rayon, `Dispatcher::run_cpu`), since an
//! analyze upload may be tens of megabytes and a sweep plans every point.
//! The spec is kept as the bytes that were sent; its hash is the SHA-256
//! of a canonical rendering (see `canonical`).

use crate::error::ApiError;
use chaoslab_queue::dispatch::Dispatcher;
use chaoslab_queue::store::NewTask;
use chaoslab_worker::study::{self, Job, JobKind, Limits};

/// A checked submission.
#[derive(Debug)]
pub(crate) struct Checked {
    pub spec: String,
    pub hash: String,
    pub kind: JobKind,
    pub total: u64,
    /// The tasks of its first stage.
    pub tasks: Vec<NewTask>,
}

/// Bodies up to this size are checked on the async thread (unless they
/// are sweeps, whose points are all planned); larger ones on rayon.
const INLINE_CHECK_BYTES: usize = 16 * 1024;

fn check_spec(body: Vec<u8>, limits: &Limits) -> Result<Checked, ApiError> {
    let job: Job = study::parse_json(&body, limits).map_err(|e| match e {
        study::ParseError::Malformed(detail) => ApiError::MalformedJson(detail),
        study::ParseError::Invalid(e) => ApiError::InvalidSpec(e),
    })?;
    let hash = study::canonical::spec_digest(&body)
        .map(|digest| chaoslab_queue::digest::hex(&digest))
        .map_err(|e| ApiError::MalformedJson(e.to_string()))?;
    let (kind, total) = (job.kind(), job.work_units());
    let tasks = study::shard::first_stage(&job)
        .iter()
        .map(chaoslab_queue::dispatch::new_task)
        .collect();
    drop(job);
    let spec = String::from_utf8(body).map_err(|e| ApiError::MalformedJson(e.to_string()))?;
    Ok(Checked {
        spec,
        hash,
        kind,
        total,
        tasks,
    })
}

/// Whether a small body names a sweep (read without building anything).
fn names_a_sweep(body: &[u8]) -> bool {
    serde_json::from_slice::<study::wire::KindField>(body)
        .is_ok_and(|k| k == study::wire::KindField::Named("sweep".into()))
}

pub(crate) async fn check(
    dispatcher: &Dispatcher,
    body: Vec<u8>,
    limits: Limits,
) -> Result<Checked, ApiError> {
    if body.len() <= INLINE_CHECK_BYTES && !names_a_sweep(&body) {
        return check_spec(body, &limits);
    }
    dispatcher
        .run_cpu(move || check_spec(body, &limits))
        .await
        .ok_or_else(|| ApiError::Internal("checking a submission panicked".into()))?
}
