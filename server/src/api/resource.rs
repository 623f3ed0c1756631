//! The job resource as clients see it, and the HTTP caching around it.
//!
//! A stored [`JobRow`] becomes the v1 job resource here and nowhere else:
//! RFC 3339 timestamps, progress, links, the stored failure problem (given
//! its `instance`), timing once finished, and a sweep's checkpoint counters.
//! ETags are computed from the bytes actually sent, so they change exactly
//! when the representation does, whatever column moved.

use crate::error::Problem;
use crate::store::{JobRow, JobStatus};
use axum::http::{HeaderMap, HeaderValue, header};
use serde::Serialize;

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
    pub kind: String,
    pub status: JobStatus,
    pub progress: ProgressOut,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
    pub attempts: i64,
    pub spec_hash: String,
    pub error: Option<Problem>,
    pub timing: Option<Timing>,
    pub checkpoint: Option<Checkpoint>,
    pub shards: Option<Shards>,
    pub links: Links,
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
            error,
            timing,
            checkpoint,
        }
    }
}

/// A strong ETag for response bytes.
pub fn etag_of(bytes: &[u8]) -> HeaderValue {
    let digest = crate::auth::sha256(bytes);
    quoted(&crate::auth::hex(&digest[..16]))
}

/// `"tag"` as a header value.
pub fn quoted(tag: &str) -> HeaderValue {
    HeaderValue::from_str(&format!("\"{tag}\""))
        .unwrap_or_else(|_| HeaderValue::from_static("\"\""))
}

/// Whether `If-None-Match` matches `etag` (weak comparison, RFC 9110 13.1.2).
pub fn not_modified(headers: &HeaderMap, etag: &HeaderValue) -> bool {
    let Ok(ours) = etag.to_str() else {
        return false;
    };
    let ours = ours.trim_start_matches("W/");
    headers
        .get_all(header::IF_NONE_MATCH)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .any(|list| {
            list.split(',')
                .map(str::trim)
                .any(|tag| tag == "*" || tag.trim_start_matches("W/") == ours)
        })
}

/// Seconds a client should wait before polling a job again.
pub fn retry_after(status: JobStatus) -> Option<HeaderValue> {
    match status {
        JobStatus::Queued => Some(HeaderValue::from_static("2")),
        JobStatus::Running => Some(HeaderValue::from_static("1")),
        _ => None,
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

    #[test]
    fn if_none_match_lists_and_weak_tags() {
        let tag = quoted("abc");
        let mut h = HeaderMap::new();
        assert!(!not_modified(&h, &tag));
        h.insert(
            header::IF_NONE_MATCH,
            HeaderValue::from_static("\"x\", W/\"abc\""),
        );
        assert!(not_modified(&h, &tag));
        h.insert(header::IF_NONE_MATCH, HeaderValue::from_static("\"abcd\""));
        assert!(!not_modified(&h, &tag));
        h.insert(header::IF_NONE_MATCH, HeaderValue::from_static("*"));
        assert!(not_modified(&h, &tag));
    }
}
