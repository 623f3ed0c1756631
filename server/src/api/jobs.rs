//! `/v1/jobs` and `/v1/jobs/{id}`: submit, list, inspect, cancel and
//! delete jobs.
//!
//! Each handler parses its request into typed values (a [`JobId`], a
//! [`ListFilter`], a [`Submission`]), makes one call to the job service
//! (`crate::jobs`), which does the work with the store, the dispatcher,
//! the event hub and the caches, and renders the answer: the job resource
//! with its validators (`ETag`, `Cache-Control: no-cache`, `Retry-After`
//! while the job is unfinished, `Location` for a submission).

use super::AppState;
use super::extract::{ApiQuery, JsonBody};
use crate::auth::{Caller, Scope};
use crate::conditional::not_modified;
use crate::error::ApiError;
use crate::jobs::cache::Rendered;
use crate::jobs::{JobId, ListFilter, PageToken, Read, Submission, Submitted, resource};
use axum::extract::State;
use axum::http::{HeaderMap, HeaderName, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use chaoslab_queue::store::{JobRow, JobStatus};
use chaoslab_worker::study::JobKind;
use serde::Deserialize;

/// The header that makes a submission idempotent.
pub static IDEMPOTENCY_KEY: HeaderName = HeaderName::from_static("idempotency-key");

/// Seconds a client should wait before polling a job again.
pub fn retry_after(status: JobStatus) -> Option<HeaderValue> {
    match status {
        JobStatus::Queued => Some(HeaderValue::from_static("2")),
        JobStatus::Running => Some(HeaderValue::from_static("1")),
        _ => None,
    }
}

/// The job resource as a response, with its validators.
fn job_response(
    status: StatusCode,
    read: &Read,
    id: &str,
    request: &HeaderMap,
    location: bool,
) -> Response {
    let Read {
        status: job_status,
        rendered,
    } = read;
    let Rendered { body, etag } = &**rendered;
    let mut headers = HeaderMap::new();
    if let Some(seconds) = retry_after(*job_status) {
        headers.insert(header::RETRY_AFTER, seconds);
    }
    if location && let Ok(value) = HeaderValue::from_str(&format!("/v1/jobs/{id}")) {
        headers.insert(header::LOCATION, value);
    }
    headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    headers.insert(header::ETAG, etag.clone());
    if status == StatusCode::OK && not_modified(request, etag) {
        return (StatusCode::NOT_MODIFIED, headers).into_response();
    }
    headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    (status, headers, body.clone()).into_response()
}

/// A job row as a response.
fn row_response(
    status: StatusCode,
    row: JobRow,
    request: &HeaderMap,
    location: bool,
) -> Result<Response, ApiError> {
    let id = row.id.clone();
    let read = Read {
        status: row.status,
        rendered: resource::render(row)?,
    };
    Ok(job_response(status, &read, &id, request, location))
}

#[derive(Debug, Deserialize)]
pub struct SubmitQuery {
    /// Return an earlier succeeded job with the same spec instead.
    #[serde(default)]
    reuse: bool,
}

/// The Idempotency-Key header, checked.
fn idempotency_key(headers: &HeaderMap) -> Result<Option<String>, ApiError> {
    let Some(value) = headers.get(&IDEMPOTENCY_KEY) else {
        return Ok(None);
    };
    value
        .to_str()
        .ok()
        .map(str::trim)
        .filter(|k| !k.is_empty() && k.len() <= 255)
        .map(|k| Some(k.to_owned()))
        .ok_or_else(|| {
            ApiError::BadRequest("Idempotency-Key must be 1 to 255 visible ASCII characters".into())
        })
}

/// `POST /v1/jobs`
pub async fn submit(
    State(state): State<AppState>,
    caller: Caller,
    headers: HeaderMap,
    ApiQuery(query): ApiQuery<SubmitQuery>,
    body: JsonBody,
) -> Result<Response, ApiError> {
    caller.require(Scope::Submit)?;
    let submission = Submission {
        idempotency_key: idempotency_key(&headers)?.map(|key| caller.scoped_key(key)),
        body: body.bytes,
        reservation: body.reservation,
        reuse: query.reuse,
        submitted_by: caller.name.as_deref().map(str::to_owned),
    };
    match state.jobs.submit(submission).await? {
        Submitted::Created(row) => row_response(StatusCode::ACCEPTED, row, &headers, true),
        Submitted::Existing(row) => row_response(StatusCode::OK, row, &headers, true),
    }
}

#[derive(Debug, Deserialize)]
pub struct ListParams {
    status: Option<String>,
    kind: Option<String>,
    spec_hash: Option<String>,
    page_size: Option<u32>,
    page_token: Option<String>,
}

impl TryFrom<ListParams> for ListFilter {
    type Error = ApiError;

    fn try_from(params: ListParams) -> Result<Self, Self::Error> {
        let bad = |e: &dyn std::fmt::Display| ApiError::BadRequest(e.to_string());
        Ok(ListFilter {
            status: params
                .status
                .map(|s| s.parse::<JobStatus>())
                .transpose()
                .map_err(|e| bad(&e))?,
            kind: params
                .kind
                .map(|k| k.parse::<JobKind>())
                .transpose()
                .map_err(|e| bad(&e))?,
            spec_hash: params.spec_hash,
            page_size: params.page_size,
            page_token: params
                .page_token
                .map(|t| t.parse::<PageToken>())
                .transpose()
                .map_err(|e| bad(&e))?,
        })
    }
}

/// `GET /v1/jobs`
pub async fn list(
    State(state): State<AppState>,
    ApiQuery(params): ApiQuery<ListParams>,
) -> Result<Response, ApiError> {
    let page = state.jobs.list(params.try_into()?).await?;
    Ok((StatusCode::OK, axum::Json(page)).into_response())
}

/// `GET /v1/jobs/{id}`
pub async fn get(
    State(state): State<AppState>,
    id: JobId,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let read = state.jobs.get(&id).await?;
    Ok(job_response(
        StatusCode::OK,
        &read,
        id.as_str(),
        &headers,
        false,
    ))
}

/// `POST /v1/jobs/{id}/cancel`
pub async fn cancel(
    State(state): State<AppState>,
    caller: Caller,
    id: JobId,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let row = state.jobs.cancel(&id, &caller).await?;
    row_response(StatusCode::OK, row, &headers, false)
}

/// `DELETE /v1/jobs/{id}`
pub async fn delete(
    State(state): State<AppState>,
    caller: Caller,
    id: JobId,
) -> Result<Response, ApiError> {
    state.jobs.delete(&id, &caller).await?;
    Ok(StatusCode::NO_CONTENT.into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn list_queries_parse_once_into_typed_filters() {
        let params = |status: Option<&str>, kind: Option<&str>, token: Option<&str>| ListParams {
            status: status.map(str::to_owned),
            kind: kind.map(str::to_owned),
            spec_hash: None,
            page_size: None,
            page_token: token.map(str::to_owned),
        };
        let filter = ListFilter::try_from(params(Some("running"), Some("sweep"), None))
            .expect("a valid query");
        assert_eq!(filter.status, Some(JobStatus::Running));
        assert_eq!(filter.kind, Some(JobKind::Sweep));
        for bad in [
            params(Some("done"), None, None),
            params(None, Some("simulation"), None),
            params(None, None, Some("zz")),
        ] {
            let e = ListFilter::try_from(bad).expect_err("refused");
            assert_eq!(e.status(), StatusCode::BAD_REQUEST);
        }
    }

    #[test]
    fn idempotency_keys_are_visible_ascii_of_bounded_length() {
        let mut h = HeaderMap::new();
        assert_eq!(idempotency_key(&h).expect("none"), None);
        h.insert(&IDEMPOTENCY_KEY, HeaderValue::from_static(" k-1 "));
        assert_eq!(idempotency_key(&h).expect("ok"), Some("k-1".to_owned()));
        h.insert(&IDEMPOTENCY_KEY, HeaderValue::from_static("   "));
        assert!(idempotency_key(&h).is_err());
        let long = HeaderValue::from_str(&"k".repeat(256)).expect("header");
        h.insert(&IDEMPOTENCY_KEY, long);
        assert!(idempotency_key(&h).is_err());
    }
}
