//! The job resource as clients see it.
//!
//! A stored [`JobRow`] becomes the v1 job resource here and nowhere else:
//! RFC 3339 timestamps, progress, links, the stored failure problem (given
//! its `instance`), timing once finished, and a sweep's checkpoint counters.
//! ETags are computed from the bytes actually sent (`crate::conditional`),
//! so they change exactly when the representation does, whatever column
//! moved.

use super::cache::Rendered;
use crate::error::Problem;
use axum::body::Bytes;
use chaoslab_queue::store::{JobRow, JobStatus};
use chaoslab_worker::study::JobKind;
use serde::Serialize;
use std::sync::Arc;

#[derive(Debug, Serialize)]
pub struct ProgressOut {
    pub done: i64,
    pub total: i64,
}

#[derive(Debug, Serialize)]
pub struct Links {
    #[serde(rename = "self")]
    pub self_: String,
    pub result: String,
    pub portrait: String,
    pub cancel: String,
}

#[derive(Debug, Serialize)]
pub struct Timing {
    /// Compute time of the attempt that produced the result.
    pub wall_time_seconds: Option<f64>,
    /// From submission to the start of the last attempt.
    pub queued_seconds: Option<f64>,
    /// From submission to the end.
    pub total_seconds: f64,
}

/// How the job was cut into shards, and who ran them.
#[derive(Debug, Serialize)]
pub struct Shards {
    pub total: i64,
    pub done: i64,
    /// Shards completed per worker name.
    pub workers: std::collections::BTreeMap<String, i64>,
}

#[derive(Debug, Serialize)]
pub struct Checkpoint {
    pub points_restored: i64,
    pub points_computed: i64,
}

/// The v1 job resource.
#[derive(Debug, Serialize)]
pub struct JobResource {
    pub id: String,
    pub kind: JobKind,
    pub status: JobStatus,
    pub progress: ProgressOut,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    pub attempts: i64,
    pub spec_hash: String,
    /// The name of the token that submitted the job; null without tokens.
    pub submitted_by: Option<String>,
    pub error: Option<Problem>,
    pub timing: Option<Timing>,
    pub checkpoint: Option<Checkpoint>,
    pub shards: Option<Shards>,
    pub links: Links,
}

/// A job row rendered as the bytes sent, with their ETag.
pub fn render(row: JobRow) -> Result<Arc<Rendered>, crate::error::ApiError> {
    let body = serde_json::to_vec(&JobResource::from_row(row))
        .map_err(|e| crate::error::ApiError::Internal(format!("serialising a job: {e}")))?;
    let etag = crate::conditional::etag_of(&body);
    Ok(Arc::new(Rendered {
        body: Bytes::from(body),
        etag,
    }))
}

/// RFC 3339 (UTC, microseconds) of a time in microseconds since the epoch.
pub fn rfc3339(micros: i64) -> String {
    let nanos = i128::from(micros) * 1000;
    time::OffsetDateTime::from_unix_timestamp_nanos(nanos)
        .ok()
        .and_then(|t| {
            t.format(&time::format_description::well_known::Rfc3339)
                .ok()
        })
        .unwrap_or_else(|| String::from("1970-01-01T00:00:00Z"))
}

fn seconds(micros: i64) -> f64 {
    micros as f64 / 1e6
}

impl JobResource {
    pub fn from_row(row: JobRow) -> JobResource {
        let base = format!("/v1/jobs/{}", row.id);
        let error =
            row.error
                .as_deref()
                .and_then(|text| match serde_json::from_str::<Problem>(text) {
                    Ok(problem) => Some(problem.with_instance(base.clone())),
                    Err(e) => {
                        tracing::warn!(job = %row.id, error = %e, "stored error is not a problem");
                        None
                    }
                });
        let timing = row.finished_at.map(|finished| Timing {
            wall_time_seconds: row.wall_time_us.map(seconds),
            queued_seconds: row.started_at.map(|s| seconds(s - row.created_at)),
            total_seconds: seconds(finished - row.created_at),
        });
        let checkpoint = match (row.points_restored, row.points_computed) {
            (Some(points_restored), Some(points_computed)) => Some(Checkpoint {
                points_restored,
                points_computed,
            }),
            _ => None,
        };
        let shards = (row.shards_total > 0).then(|| Shards {
            total: row.shards_total,
            done: row.shards_done,
            workers: row
                .shard_workers
                .as_deref()
                .and_then(|text| serde_json::from_str(text).ok())
                .unwrap_or_default(),
        });
        JobResource {
            shards,
            links: Links {
                result: format!("{base}/result"),
                portrait: format!("{base}/portrait"),
                cancel: format!("{base}/cancel"),
                self_: base,
            },
            id: row.id,
            kind: row.kind,
            status: row.status,
            progress: ProgressOut {
                done: row.progress_done,
                total: row.progress_total,
            },
            created_at: rfc3339(row.created_at),
            started_at: row.started_at.map(rfc3339),
            finished_at: row.finished_at.map(rfc3339),
            attempts: row.attempts,
            spec_hash: row.spec_hash,
            submitted_by: row.submitted_by,
            error,
            timing,
            checkpoint,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timestamps_are_rfc3339_utc() {
        assert_eq!(rfc3339(0), "1970-01-01T00:00:00Z");
        assert_eq!(
            rfc3339(1_700_000_000_123_456),
            "2023-11-14T22:13:20.123456Z"
        );
    }
}
