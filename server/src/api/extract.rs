//! Extractors whose rejections are the API's own problems.
//!
//! axum's built-in extractors reject with plain-text bodies; these wrappers
//! run the same extraction and turn every rejection into an [`ApiError`],
//! so a wrong content type, an oversized or unreadable body, or a query
//! string of the wrong shape still gets `application/problem+json`. The
//! JSON body is handed on as bytes, not parsed: the submit handler parses
//! and validates it off the async threads and stores the bytes as sent.
//!
//! The body is read here rather than by axum's `Bytes`: its size is
//! checked from `Content-Length` and reserved against the memory budget
//! before the first byte is read (503 when the budget is full), and it is
//! gathered into one buffer of that size as it arrives, where collecting
//! chunks and joining them held the body twice. A body that misses the
//! body read deadline gets 408.

use super::AppState;
use crate::budget::Reservation;
use crate::error::ApiError;
use crate::jobs::JobId;
use axum::extract::{FromRequest, FromRequestParts, Path, Query, Request};
use axum::http::header;
use axum::http::request::Parts;
use futures_util::StreamExt;
use serde::de::DeserializeOwned;

/// A body sent as `application/json` (or a `+json` type), not yet parsed,
/// with its share of the memory budget (held until it is dropped).
#[derive(Debug)]
pub struct JsonBody {
    pub bytes: Vec<u8>,
    pub reservation: Reservation,
}

/// What a body without `Content-Length` reserves before its first byte.
const UNKNOWN_LENGTH_RESERVE: usize = 64 * 1024;

pub use crate::budget::BUSY_RETRY_SECONDS;

fn busy() -> ApiError {
    ApiError::Busy {
        detail: "the server is reading and checking as many request bodies as its memory budget allows",
        retry_after: BUSY_RETRY_SECONDS,
    }
}

/// Whether a body read failed on the body read deadline.
fn timed_out(error: &axum::Error) -> bool {
    let mut source: Option<&(dyn std::error::Error + 'static)> = Some(error);
    while let Some(e) = source {
        if e.is::<tower_http::timeout::TimeoutError>() {
            return true;
        }
        source = e.source();
    }
    false
}

/// Whether a Content-Type names JSON.
pub fn is_json(content_type: &str) -> bool {
    let essence = content_type
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase();
    essence == "application/json"
        || (essence.starts_with("application/") && essence.ends_with("+json"))
}

impl FromRequest<AppState> for JsonBody {
    type Rejection = ApiError;

    async fn from_request(request: Request, state: &AppState) -> Result<Self, Self::Rejection> {
        let json = request
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .is_some_and(is_json);
        if !json {
            return Err(ApiError::UnsupportedMediaType {
                expected: "application/json",
            });
        }
        let limit = state.max_body_bytes;
        let declared = match request.headers().get(header::CONTENT_LENGTH) {
            None => None,
            Some(value) => Some(
                value
                    .to_str()
                    .ok()
                    .and_then(|v| v.trim().parse::<u64>().ok())
                    .ok_or_else(|| ApiError::BadRequest("Content-Length is not a number".into()))?,
            ),
        };
        if declared.is_some_and(|n| n > limit as u64) {
            return Err(ApiError::PayloadTooLarge { limit });
        }
        let declared = declared.map(|n| n as usize);
        let mut reservation = state
            .jobs
            .budget
            .try_reserve(declared.unwrap_or(UNKNOWN_LENGTH_RESERVE))
            .ok_or_else(busy)?;
        let mut bytes = Vec::with_capacity(declared.unwrap_or(0));
        let mut stream = request.into_body().into_data_stream();
        while let Some(chunk) = stream.next().await {
            let chunk = chunk.map_err(|e| {
                if timed_out(&e) {
                    ApiError::RequestTimeout {
                        seconds: state.body_read_timeout.as_secs_f64(),
                    }
                } else {
                    ApiError::BadRequest(format!("cannot read the body: {e}"))
                }
            })?;
            let length = bytes.len() + chunk.len();
            if length > limit {
                return Err(ApiError::PayloadTooLarge { limit });
            }
            if length > reservation.bytes() {
                let want = length.max(2 * reservation.bytes()).min(limit);
                if !reservation.grow_to(&state.jobs.budget, want) {
                    return Err(busy());
                }
            }
            bytes.extend_from_slice(&chunk);
        }
        Ok(JsonBody { bytes, reservation })
    }
}

/// A query string parsed into `T`.
#[derive(Debug)]
pub struct ApiQuery<T>(pub T);

impl<T: DeserializeOwned, S: Send + Sync> FromRequestParts<S> for ApiQuery<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        Query::<T>::from_request_parts(parts, state)
            .await
            .map(|Query(q)| ApiQuery(q))
            .map_err(|e| ApiError::BadRequest(format!("query string: {}", e.body_text())))
    }
}

/// Path parameters parsed into `T`.
#[derive(Debug)]
pub struct ApiPath<T>(pub T);

impl<T: DeserializeOwned + Send, S: Send + Sync> FromRequestParts<S> for ApiPath<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        Path::<T>::from_request_parts(parts, state)
            .await
            .map(|Path(p)| ApiPath(p))
            .map_err(|e| ApiError::BadRequest(format!("path: {}", e.body_text())))
    }
}

/// A job id from the path's `{id}`, parsed once: a string that is no
/// UUID is a 400 naming the parameter, before any handler runs.
impl<S: Send + Sync> FromRequestParts<S> for JobId {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        let ApiPath(raw) = ApiPath::<String>::from_request_parts(parts, state).await?;
        raw.parse()
            .map_err(|e: crate::jobs::InvalidJobId| ApiError::InvalidParameter {
                name: "id",
                reason: e.to_string(),
            })
    }
}

#[cfg(test)]
mod tests {
    use super::is_json;

    #[test]
    fn json_media_types() {
        for yes in [
            "application/json",
            "Application/JSON; charset=utf-8",
            "application/merge-patch+json",
        ] {
            assert!(is_json(yes), "{yes}");
        }
        for no in [
            "text/plain",
            "application/x-www-form-urlencoded",
            "",
            "json",
        ] {
            assert!(!is_json(no), "{no}");
        }
    }
}
