//! A succeeded job's stored result, read within the memory budget.
//!
//! Every representation of a result (the JSON as stored, a CSV table, a
//! plot) starts the same way: the job must have succeeded, and the
//! result's encoding and SHA-256 are read first, so the caller can answer
//! a conditional request without touching the blob. Only then is the
//! (possibly large) result read, with what reading it holds at its peak
//! reserved against the memory budget; drawing or tabulating it reserves
//! more, for results up to `--max-render-bytes`. A result that vanishes
//! between two reads was deleted meanwhile, through any server.

use super::{JobId, JobService};
use crate::budget::{BUSY_RETRY_SECONDS, Reservation};
use crate::error::ApiError;
use chaoslab_queue::store::{Encoding, StoredResult};
use std::time::Duration;

/// How long a result read waits for room in the memory budget.
pub const RESULT_WAIT: Duration = Duration::from_secs(10);

/// What a result read into typed views (to draw or tabulate) holds at its
/// peak, per byte of its JSON.
const RENDER_BYTES_PER_BYTE: usize = 3;

/// A stored result's validators: how it is stored and its SHA-256.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ResultMeta {
    pub encoding: Encoding,
    pub sha256: String,
}

/// A stored result and its share of the memory budget (hold the one as
/// long as the other).
#[derive(Debug)]
pub struct HeldResult {
    pub result: StoredResult,
    pub reservation: Reservation,
}

fn budget_full() -> ApiError {
    ApiError::Busy {
        detail: "the server holds as many results as its memory budget allows",
        retry_after: BUSY_RETRY_SECONDS,
    }
}

/// What reading a stored result of `stored_bytes` holds at its peak: the
/// database's copy of the blob (SQLite's own buffer, or the PostgreSQL
/// message) while sqlx copies it out.
fn held_while_read(stored_bytes: i64) -> usize {
    usize::try_from(stored_bytes)
        .unwrap_or(usize::MAX)
        .saturating_mul(2)
}

impl JobService {
    /// The validators of a succeeded job's result.
    pub async fn result_meta(&self, id: &JobId) -> Result<ResultMeta, ApiError> {
        self.succeeded(id).await?;
        match self.store.result_meta(id.as_str()).await? {
            Some((encoding, _, sha256)) => Ok(ResultMeta { encoding, sha256 }),
            None => Err(self.vanished(id).await),
        }
    }

    /// The stored result, with what reading it holds reserved.
    pub async fn read_result(&self, id: &JobId) -> Result<HeldResult, ApiError> {
        let Some(stored_bytes) = self.store.result_stored_bytes(id.as_str()).await? else {
            return Err(self.vanished(id).await);
        };
        let reservation = self.reserve(held_while_read(stored_bytes)).await?;
        let Some(result) = self.store.result(id.as_str()).await? else {
            return Err(self.vanished(id).await);
        };
        Ok(HeldResult {
            result,
            reservation,
        })
    }

    /// Refuses to draw or tabulate a result over `--max-render-bytes`, and
    /// reserves the memory doing so will take.
    pub async fn reserve_for_rendering(
        &self,
        stored: &StoredResult,
    ) -> Result<Reservation, ApiError> {
        let size = usize::try_from(stored.size).unwrap_or(usize::MAX);
        if size > self.max_render_bytes {
            return Err(ApiError::Unprocessable {
                slug: "result-too-large",
                title: "The result is too large to draw or tabulate",
                detail: format!(
                    "the result is {size} bytes of JSON, over this server's --max-render-bytes {}; download it as JSON",
                    self.max_render_bytes
                ),
            });
        }
        self.reserve(size.saturating_mul(RENDER_BYTES_PER_BYTE))
            .await
    }

    /// Reads a held result's JSON on the request pool and hands it to
    /// `work` there (drawing it, tabulating it), for results up to
    /// `--max-render-bytes`, with the memory that takes reserved.
    pub async fn with_result_json<T, F>(
        &self,
        id: &JobId,
        held: HeldResult,
        what: &'static str,
        work: F,
    ) -> Result<T, ApiError>
    where
        T: Send + 'static,
        F: FnOnce(&serde_json::Value) -> Result<T, ApiError> + Send + 'static,
    {
        let HeldResult {
            result: stored,
            reservation,
        } = held;
        let rendering = self.reserve_for_rendering(&stored).await?;
        let task_id = id.clone();
        self.compute(what, move |_| {
            let _held = (reservation, rendering);
            let reader = std::io::BufReader::new(stored.into_reader());
            let value: serde_json::Value = serde_json::from_reader(reader)
                .map_err(|e| ApiError::Internal(format!("job {task_id}'s result: {e}")))?;
            work(&value)
        })
        .await
    }

    /// Reserves `bytes` of the memory budget for a result, waiting a little.
    async fn reserve(&self, bytes: usize) -> Result<Reservation, ApiError> {
        self.budget
            .reserve_within(bytes, RESULT_WAIT)
            .await
            .ok_or_else(budget_full)
    }

    /// Why a result read a moment ago is gone: its job was deleted
    /// meanwhile (through any server on the database), or the store lost
    /// it.
    pub(crate) async fn vanished(&self, id: &JobId) -> ApiError {
        match self.store.get_job(id.as_str()).await {
            Ok(None) => ApiError::JobNotFound { id: id.to_string() },
            Ok(Some(_)) => ApiError::Internal(format!("job {id}'s result vanished")),
            Err(e) => e.into(),
        }
    }
}
