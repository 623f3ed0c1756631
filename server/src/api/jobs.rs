//! `/v1/jobs`: submit, list, inspect, cancel and delete jobs, and read
//! their results and portraits.
//!
//! A submission is checked completely with the worker's own
//! `study::parse_json` before anything is stored, so the queue only ever
//! holds specs that run; the parse (straight from the text into typed
//! buffers) and the spec hash are CPU work on a blocking thread, since an
//! analyze upload may be tens of megabytes, and the body's share of the
//! memory budget is held until the job is stored. The spec is stored as
//! the bytes that were sent. Its content hash is the SHA-256 of a
//! canonical rendering (object keys sorted at every level, whatever order
//! the client used; see `canonical`), which is what `reuse=true` and
//! `spec_hash=` match on.
//!
//! A result is streamed: a gzip-stored result is sent as stored to a
//! client that takes gzip, or decompressed chunk by chunk for one that
//! does not, never decoded whole; the stored bytes count against the
//! memory budget while they are held. A sweep point's portrait is
//! recomputed on the request pool (cancelled if the client leaves) and
//! then kept in the portrait cache.

use super::AppState;
use super::budget::Reservation;
use super::cache::Rendered;
use super::compute::compute;
use super::extract::{ApiPath, ApiQuery, JsonBody};
use super::resource::{JobResource, etag_of, not_modified, quoted, retry_after};
use crate::error::ApiError;
use crate::store::{
    Cancellation, Deletion, Encoding, Insertion, JobRow, JobStatus, ListQuery, NewJob,
    StoredResult, now_micros,
};
use axum::body::{Body, Bytes};
use axum::extract::State;
use axum::http::{HeaderMap, HeaderName, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use chaoslab_worker::control::NoProgress;
use chaoslab_worker::study::simulate::Portrait;
use chaoslab_worker::study::{self, Job, JobKind, Limits};
use futures_util::StreamExt;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::io::Read;
use std::sync::Arc;
use std::time::Duration;

/// Jobs per page unless asked otherwise, and at most.
pub const DEFAULT_PAGE_SIZE: u32 = 50;
pub const MAX_PAGE_SIZE: u32 = 1000;

/// The header that makes a submission idempotent.
pub static IDEMPOTENCY_KEY: HeaderName = HeaderName::from_static("idempotency-key");

/// SHA-256 (hex) of a spec's canonical JSON.
pub fn spec_hash(value: &Value) -> String {
    let json = serde_json::to_vec(value).unwrap_or_default();
    super::canonical::spec_hash_json(&json).unwrap_or_default()
}

/// A checked submission.
struct Checked {
    spec: String,
    hash: String,
    kind: JobKind,
    total: u64,
    /// The tasks of its first stage.
    tasks: Vec<crate::store::NewTask>,
}

/// Bodies up to this size are checked on the async thread (unless they
/// are sweeps, whose points are all planned); larger ones on a blocking
/// thread.
const INLINE_CHECK_BYTES: usize = 16 * 1024;

fn check_spec(body: Vec<u8>, limits: &Limits) -> Result<Checked, ApiError> {
    let job: Job = study::parse_json(&body, limits).map_err(|e| match e {
        study::ParseError::Malformed(detail) => ApiError::MalformedJson(detail),
        study::ParseError::Invalid(e) => ApiError::InvalidSpec(e),
    })?;
    let hash = super::canonical::spec_hash_json(&body)
        .map_err(|e| ApiError::MalformedJson(e.to_string()))?;
    let (kind, total) = (job.kind(), job.work_units());
    let tasks = study::shard::first_stage(&job)
        .iter()
        .map(crate::dispatch::new_task)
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

async fn check_submission(body: Vec<u8>, limits: Limits) -> Result<Checked, ApiError> {
    if body.len() <= INLINE_CHECK_BYTES && !names_a_sweep(&body) {
        return check_spec(body, &limits);
    }
    tokio::task::spawn_blocking(move || check_spec(body, &limits))
        .await
        .map_err(|e| ApiError::Internal(format!("validation task: {e}")))?
}

pub(crate) fn job_id(raw: &str) -> Result<String, ApiError> {
    uuid::Uuid::parse_str(raw)
        .map(|u| u.hyphenated().to_string())
        .map_err(|_| ApiError::JobNotFound {
            id: raw.chars().take(64).collect(),
        })
}

/// Renders a job resource with its ETag.
fn render(row: JobRow) -> Result<Arc<Rendered>, ApiError> {
    let body = serde_json::to_vec(&JobResource::from_row(row))
        .map_err(|e| ApiError::Internal(format!("serialising a job: {e}")))?;
    let etag = etag_of(&body);
    Ok(Arc::new(Rendered {
        body: Bytes::from(body),
        etag,
    }))
}

/// The job resource as a response, with its validators.
fn job_response(
    status: StatusCode,
    job_status: JobStatus,
    id: &str,
    rendered: &Rendered,
    request: &HeaderMap,
    location: bool,
) -> Response {
    let mut headers = HeaderMap::new();
    if let Some(seconds) = retry_after(job_status) {
        headers.insert(header::RETRY_AFTER, seconds);
    }
    if location && let Ok(value) = HeaderValue::from_str(&format!("/v1/jobs/{id}")) {
        headers.insert(header::LOCATION, value);
    }
    headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    headers.insert(header::ETAG, rendered.etag.clone());
    if status == StatusCode::OK && not_modified(request, &rendered.etag) {
        return (StatusCode::NOT_MODIFIED, headers).into_response();
    }
    headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    (status, headers, rendered.body.clone()).into_response()
}

/// A job row as a response.
fn row_response(
    status: StatusCode,
    row: JobRow,
    request: &HeaderMap,
    location: bool,
) -> Result<Response, ApiError> {
    let (job_status, id) = (row.status, row.id.clone());
    let rendered = render(row)?;
    Ok(job_response(
        status, job_status, &id, &rendered, request, location,
    ))
}

#[derive(Debug, Deserialize)]
pub struct SubmitQuery {
    /// Return an earlier succeeded job with the same spec instead.
    #[serde(default)]
    reuse: bool,
}

/// `POST /v1/jobs`
pub async fn submit(
    State(state): State<AppState>,
    headers: HeaderMap,
    ApiQuery(query): ApiQuery<SubmitQuery>,
    body: JsonBody,
) -> Result<Response, ApiError> {
    let key = match headers.get(&IDEMPOTENCY_KEY) {
        None => None,
        Some(v) => {
            let key = v
                .to_str()
                .ok()
                .map(str::trim)
                .filter(|k| !k.is_empty() && k.len() <= 255);
            Some(
                key.ok_or_else(|| {
                    ApiError::BadRequest(
                        "Idempotency-Key must be 1 to 255 visible ASCII characters".into(),
                    )
                })?
                .to_owned(),
            )
        }
    };
    let JsonBody {
        bytes: body,
        reservation,
    } = body;
    let checked = check_submission(body, state.limits).await?;
    if query.reuse
        && let Some(row) = state.store.find_succeeded(&checked.hash).await?
    {
        return row_response(StatusCode::OK, row, &headers, true);
    }
    let new = NewJob {
        id: uuid::Uuid::now_v7().hyphenated().to_string(),
        kind: checked.kind.name(),
        spec: checked.spec,
        spec_hash: checked.hash,
        idempotency_key: key,
        progress_total: i64::try_from(checked.total).unwrap_or(i64::MAX),
        tasks: checked.tasks,
    };
    let inserted = state.store.insert_job(new, now_micros()).await?;
    drop(reservation);
    match inserted {
        Insertion::Created(row) => {
            state
                .dispatcher
                .events()
                .created(&row.id, &row.kind, row.progress_total);
            state.dispatcher.wake();
            row_response(StatusCode::ACCEPTED, row, &headers, true)
        }
        Insertion::Replayed(row) => row_response(StatusCode::OK, row, &headers, true),
        Insertion::KeyConflict => Err(ApiError::Unprocessable {
            slug: "idempotency-key-reused",
            title: "Idempotency-Key reused",
            detail: "this Idempotency-Key was used for a different job spec".into(),
        }),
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

#[derive(Debug, Serialize)]
struct JobList {
    jobs: Vec<JobResource>,
    next_page_token: Option<String>,
}

/// An opaque page token: the keyset position, hex-encoded.
fn encode_token(created_at: i64, id: &str) -> String {
    crate::auth::hex(format!("{created_at}:{id}").as_bytes())
}

fn decode_token(token: &str) -> Option<(i64, String)> {
    if !token.len().is_multiple_of(2) || token.len() > 256 {
        return None;
    }
    let bytes: Option<Vec<u8>> = (0..token.len())
        .step_by(2)
        .map(|i| {
            token
                .get(i..i + 2)
                .and_then(|pair| u8::from_str_radix(pair, 16).ok())
        })
        .collect();
    let text = String::from_utf8(bytes?).ok()?;
    let (created_at, id) = text.split_once(':')?;
    let id = uuid::Uuid::parse_str(id).ok()?.hyphenated().to_string();
    Some((created_at.parse().ok()?, id))
}

/// `GET /v1/jobs`
pub async fn list(
    State(state): State<AppState>,
    ApiQuery(params): ApiQuery<ListParams>,
) -> Result<Response, ApiError> {
    let status = match params.status.as_deref() {
        None => None,
        Some(s) => Some(
            JobStatus::ALL
                .into_iter()
                .find(|st| st.name() == s)
                .ok_or_else(|| {
                    ApiError::BadRequest(format!(
                        "status `{s}`: one of queued, running, succeeded, failed, cancelled"
                    ))
                })?,
        ),
    };
    let kind = match params.kind.as_deref() {
        None => None,
        Some(k) => Some(
            JobKind::ALL
                .into_iter()
                .find(|kind| kind.name() == k)
                .ok_or_else(|| {
                    ApiError::BadRequest(format!(
                        "kind `{k}`: one of simulate, sweep, optimize, analyze"
                    ))
                })?
                .name()
                .to_owned(),
        ),
    };
    let page_size = params.page_size.unwrap_or(DEFAULT_PAGE_SIZE);
    if !(1..=MAX_PAGE_SIZE).contains(&page_size) {
        return Err(ApiError::BadRequest(format!(
            "page_size must lie between 1 and {MAX_PAGE_SIZE}"
        )));
    }
    let before = match params.page_token.as_deref() {
        None => None,
        Some(t) => Some(decode_token(t).ok_or_else(|| {
            ApiError::BadRequest("page_token is not one this server issued".into())
        })?),
    };
    let mut rows = state
        .store
        .list_jobs(&ListQuery {
            status,
            kind,
            spec_hash: params.spec_hash,
            before,
            limit: page_size + 1,
        })
        .await?;
    let next_page_token = if rows.len() > page_size as usize {
        rows.truncate(page_size as usize);
        rows.last().map(|r| encode_token(r.created_at, &r.id))
    } else {
        None
    };
    let list = JobList {
        jobs: rows.into_iter().map(JobResource::from_row).collect(),
        next_page_token,
    };
    Ok((StatusCode::OK, axum::Json(list)).into_response())
}

/// `GET /v1/jobs/{id}`
pub async fn get(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let id = job_id(&id)?;
    if let Some(rendered) = state.jobs.get(&id, &state.store).await? {
        // Only finished jobs are cached (and so get no Retry-After).
        return Ok(job_response(
            StatusCode::OK,
            JobStatus::Succeeded,
            &id,
            &rendered,
            &headers,
            false,
        ));
    }
    // Taken before the row is read: a deletion after this point that the
    // cache learns of first keeps this row out of it.
    let epoch = state.jobs.epoch();
    let row = state
        .store
        .get_job(&id)
        .await?
        .ok_or(ApiError::JobNotFound { id: id.clone() })?;
    let job_status = row.status;
    let rendered = render(row)?;
    if job_status.is_finished() {
        if epoch.is_some() {
            state.jobs.insert(&id, rendered.clone(), epoch);
        } else {
            // The first finished job this server reads: learn the
            // counter, for the next read to be served from memory.
            state.jobs.prime(&state.store).await?;
        }
    }
    Ok(job_response(
        StatusCode::OK,
        job_status,
        &id,
        &rendered,
        &headers,
        false,
    ))
}

/// `POST /v1/jobs/{id}/cancel`
pub async fn cancel(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let id = job_id(&id)?;
    match state.store.cancel_job(&id, now_micros()).await? {
        Cancellation::Cancelled(row) => {
            state.dispatcher.cancel(&id);
            state
                .dispatcher
                .events()
                .finished(&id, JobStatus::Cancelled, None);
            row_response(StatusCode::OK, row, &headers, false)
        }
        Cancellation::Finished(row) => Err(ApiError::Conflict {
            slug: "job-finished",
            title: "The job has already finished",
            detail: format!(
                "job {id} is {}; only queued or running jobs can be cancelled",
                row.status.name()
            ),
        }),
        Cancellation::NotFound => Err(ApiError::JobNotFound { id }),
    }
}

/// `DELETE /v1/jobs/{id}`
pub async fn delete(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
) -> Result<Response, ApiError> {
    let id = job_id(&id)?;
    match state.store.delete_job(&id).await? {
        Deletion::Deleted => {
            state.jobs.remove(&id);
            state.portraits.remove_job(&id);
            Ok(StatusCode::NO_CONTENT.into_response())
        }
        Deletion::NotFinished => Err(ApiError::Conflict {
            slug: "job-not-finished",
            title: "The job has not finished",
            detail: format!("job {id} is queued or running; cancel it first"),
        }),
        Deletion::NotFound => Err(ApiError::JobNotFound { id }),
    }
}

/// The job, which must have succeeded.
pub(crate) async fn succeeded(state: &AppState, id: &str) -> Result<JobRow, ApiError> {
    let row = state
        .store
        .get_job(id)
        .await?
        .ok_or_else(|| ApiError::JobNotFound { id: id.to_owned() })?;
    match row.status {
        JobStatus::Succeeded => Ok(row),
        JobStatus::Queued | JobStatus::Running => Err(ApiError::Conflict {
            slug: "job-not-finished",
            title: "The job has not finished",
            detail: format!(
                "job {id} is {}; poll it until it succeeds",
                row.status.name()
            ),
        }),
        JobStatus::Failed | JobStatus::Cancelled => Err(ApiError::Conflict {
            slug: "no-result",
            title: "The job has no result",
            detail: format!("job {id} {}; see its `error`", row.status.name()),
        }),
    }
}

/// A succeeded job's stored result, or the 304 that saved reading it.
pub(crate) enum StoredOrNotModified {
    /// The result, the response headers so far, and the result's share of
    /// the memory budget (to be held as long as the bytes are).
    Stored {
        result: StoredResult,
        headers: HeaderMap,
        reservation: Reservation,
    },
    NotModified(Response),
}

/// How long a result read waits for room in the memory budget.
pub const RESULT_WAIT: Duration = Duration::from_secs(10);

/// Chunks a result is streamed in.
const CHUNK: usize = 256 * 1024;

fn budget_full() -> ApiError {
    ApiError::Busy {
        detail: "the server holds as many results as its memory budget allows",
        retry_after: super::extract::BUSY_RETRY_SECONDS,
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

/// Reserves `bytes` of the memory budget for a result, waiting a little.
pub(crate) async fn reserve_for_result(
    state: &AppState,
    bytes: usize,
) -> Result<Reservation, ApiError> {
    state
        .budget
        .reserve_within(bytes, RESULT_WAIT)
        .await
        .ok_or_else(budget_full)
}

/// What a result read into a `serde_json::Value` (to draw or tabulate)
/// holds at its peak, per byte of its JSON.
const RENDER_BYTES_PER_BYTE: usize = 3;

/// Refuses to draw or tabulate a result over `--max-render-bytes`, and
/// reserves the memory doing so will take.
pub(crate) async fn reserve_for_rendering(
    state: &AppState,
    stored: &StoredResult,
) -> Result<Reservation, ApiError> {
    let size = usize::try_from(stored.size).unwrap_or(usize::MAX);
    if size > state.max_render_bytes {
        return Err(ApiError::Unprocessable {
            slug: "result-too-large",
            title: "The result is too large to draw or tabulate",
            detail: format!(
                "the result is {size} bytes of JSON, over this server's --max-render-bytes {}; download it as JSON",
                state.max_render_bytes
            ),
        });
    }
    reserve_for_result(state, size.saturating_mul(RENDER_BYTES_PER_BYTE)).await
}

/// A body streamed from bytes in memory, holding `reservation` until the
/// last chunk is sent or the client has gone.
fn held_body(data: Vec<u8>, reservation: Reservation) -> Body {
    let data = Bytes::from(data);
    let len = data.len();
    let chunks = (0..len).step_by(CHUNK).map(move |start| {
        Ok::<_, std::convert::Infallible>(data.slice(start..(start + CHUNK).min(len)))
    });
    Body::from_stream(futures_util::stream::iter(chunks).map(move |chunk| {
        let _held = &reservation;
        chunk
    }))
}

/// A body that decompresses a stored result chunk by chunk on a blocking
/// thread; dropping the body (the client went away) stops the thread.
fn decoded_body(id: String, stored: StoredResult, reservation: Reservation) -> Body {
    let (tx, rx) = tokio::sync::mpsc::channel::<std::io::Result<Bytes>>(2);
    tokio::task::spawn_blocking(move || {
        let _held = reservation;
        let mut reader = stored.into_reader();
        loop {
            let mut chunk = vec![0; CHUNK];
            let mut filled = 0;
            while filled < CHUNK {
                match reader.read(&mut chunk[filled..]) {
                    Ok(0) => break,
                    Ok(n) => filled += n,
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                    Err(e) => {
                        tracing::error!(job = %id, error = %e, "decoding a stored result");
                        let _ = tx.blocking_send(Err(e));
                        return;
                    }
                }
            }
            if filled == 0 {
                return;
            }
            chunk.truncate(filled);
            if tx.blocking_send(Ok(Bytes::from(chunk))).is_err() {
                return;
            }
        }
    });
    Body::from_stream(futures_util::stream::unfold(rx, |mut rx| async move {
        rx.recv().await.map(|chunk| (chunk, rx))
    }))
}

/// The shared start of every representation of a result (JSON, CSV, a
/// plot): the job must have succeeded, the ETag comes from the stored
/// result's encoding and hash, a matching `If-None-Match` gets its 304, and
/// only then is the (possibly large) result read. The headers start with
/// `Cache-Control: no-cache`, the ETag and, when given, `Vary`.
pub(crate) async fn stored_result(
    state: &AppState,
    id: &str,
    request: &HeaderMap,
    vary: Option<&'static str>,
    etag: impl FnOnce(Encoding, String) -> HeaderValue,
) -> Result<StoredOrNotModified, ApiError> {
    succeeded(state, id).await?;
    let Some((encoding, _, sha)) = state.store.result_meta(id).await? else {
        return Err(vanished(state, id).await);
    };
    let etag = etag(encoding, sha);
    let mut headers = HeaderMap::new();
    if let Some(vary) = vary {
        headers.insert(header::VARY, HeaderValue::from_static(vary));
    }
    headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    if not_modified(request, &etag) {
        headers.insert(header::ETAG, etag);
        return Ok(StoredOrNotModified::NotModified(
            (StatusCode::NOT_MODIFIED, headers).into_response(),
        ));
    }
    headers.insert(header::ETAG, etag);
    let Some(stored_bytes) = state.store.result_stored_bytes(id).await? else {
        return Err(vanished(state, id).await);
    };
    let reservation = reserve_for_result(state, held_while_read(stored_bytes)).await?;
    let Some(result) = state.store.result(id).await? else {
        return Err(vanished(state, id).await);
    };
    Ok(StoredOrNotModified::Stored {
        result,
        headers,
        reservation,
    })
}

/// Why a result read a moment ago is gone: its job was deleted meanwhile
/// (through any server on the database), or the store lost it.
async fn vanished(state: &AppState, id: &str) -> ApiError {
    match state.store.get_job(id).await {
        Ok(None) => ApiError::JobNotFound { id: id.to_owned() },
        Ok(Some(_)) => ApiError::Internal(format!("job {id}'s result vanished")),
        Err(e) => e.into(),
    }
}

fn accepts_gzip(headers: &HeaderMap) -> bool {
    headers
        .get_all(header::ACCEPT_ENCODING)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .any(|list| {
            list.split(',').any(|item| {
                let mut parts = item.split(';').map(str::trim);
                let coding = parts.next().unwrap_or("");
                let refused = parts
                    .filter_map(|p| p.strip_prefix("q="))
                    .any(|q| q.trim().parse::<f64>().is_ok_and(|q| q == 0.0));
                coding.eq_ignore_ascii_case("gzip") && !refused
            })
        })
}

/// `GET /v1/jobs/{id}/result`
pub async fn result(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let id = job_id(&id)?;
    let gzip = |encoding| encoding == Encoding::Gzip && accepts_gzip(&headers);
    let (stored, mut out, reservation) = match stored_result(
        &state,
        &id,
        &headers,
        Some("accept-encoding"),
        |encoding, sha| {
            quoted(&if gzip(encoding) {
                format!("{sha}.gz")
            } else {
                sha
            })
        },
    )
    .await?
    {
        StoredOrNotModified::Stored {
            result,
            headers,
            reservation,
        } => (result, headers, reservation),
        StoredOrNotModified::NotModified(response) => return Ok(response),
    };
    let (length, body) = if gzip(stored.encoding) {
        out.insert(header::CONTENT_ENCODING, HeaderValue::from_static("gzip"));
        (stored.data.len(), held_body(stored.data, reservation))
    } else if stored.encoding == Encoding::Identity {
        (stored.data.len(), held_body(stored.data, reservation))
    } else {
        let size = usize::try_from(stored.size).unwrap_or(0);
        (size, decoded_body(id, stored, reservation))
    };
    out.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    out.insert(header::CONTENT_LENGTH, HeaderValue::from(length));
    Ok((StatusCode::OK, out, body).into_response())
}

#[derive(Debug, Deserialize)]
pub struct PortraitParams {
    max_points: Option<usize>,
    point: Option<usize>,
}

#[derive(Debug, Deserialize)]
struct PortraitCarrier {
    portrait: Option<Portrait>,
    best: Option<BestCarrier>,
}

#[derive(Debug, Deserialize)]
struct BestCarrier {
    portrait: Portrait,
}

#[derive(Debug, Serialize)]
struct PortraitOut {
    job_id: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    point: Option<usize>,
    axes: Vec<String>,
    units: Vec<String>,
    /// Points in the full portrait.
    total_points: usize,
    /// Every `stride`-th point is returned, starting with the first.
    stride: usize,
    points: Vec<Vec<f64>>,
}

/// Every `stride`-th point, with the stride that keeps at most `max`.
pub fn decimate(points: &[Vec<f64>], max: Option<usize>) -> (usize, Vec<Vec<f64>>) {
    match max {
        Some(max) if max > 0 && points.len() > max => {
            let stride = points.len().div_ceil(max);
            (stride, points.iter().step_by(stride).cloned().collect())
        }
        _ => (1, points.to_vec()),
    }
}

fn no_portrait(detail: String) -> ApiError {
    ApiError::Conflict {
        slug: "no-portrait",
        title: "The job has no portrait",
        detail,
    }
}

/// `GET /v1/jobs/{id}/portrait`
pub async fn portrait(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
    ApiQuery(params): ApiQuery<PortraitParams>,
) -> Result<Response, ApiError> {
    let id = job_id(&id)?;
    if params.max_points == Some(0) {
        return Err(ApiError::BadRequest("max_points must be at least 1".into()));
    }
    let row = succeeded(&state, &id).await?;
    let portrait = if row.kind == JobKind::Sweep.name() {
        let Some(index) = params.point else {
            return Err(no_portrait(format!(
                "a sweep has no single portrait: ask for one point with ?point=N (0 to {})",
                row.progress_total - 1
            )));
        };
        if i64::try_from(index).map_or(true, |i| i >= row.progress_total) {
            return Err(ApiError::BadRequest(format!(
                "point must be below {} for this sweep",
                row.progress_total
            )));
        }
        // The row was read above and the result's hash is read now, so a
        // job deleted or recomputed elsewhere is never served from memory.
        let Some((_, _, sha)) = state.store.result_meta(&id).await? else {
            return Err(vanished(&state, &id).await);
        };
        match state.portraits.get(&id, &sha, index) {
            Some(portrait) => portrait,
            None => {
                let portrait = Arc::new(sweep_point_portrait(&state, &id, index).await?);
                state.portraits.insert(&id, &sha, index, portrait.clone());
                portrait
            }
        }
    } else {
        if params.point.is_some() {
            return Err(ApiError::BadRequest(
                "`point` applies to sweep jobs only".into(),
            ));
        }
        let Some(stored_bytes) = state.store.result_stored_bytes(&id).await? else {
            return Err(vanished(&state, &id).await);
        };
        let reservation = reserve_for_result(&state, held_while_read(stored_bytes)).await?;
        let Some(stored) = state.store.result(&id).await? else {
            return Err(vanished(&state, &id).await);
        };
        let task_id = id.clone();
        let carrier = compute(&state, "reading a portrait", move |_| {
            let _held = reservation;
            let reader = std::io::BufReader::new(stored.into_reader());
            serde_json::from_reader::<_, PortraitCarrier>(reader)
                .map_err(|e| ApiError::Internal(format!("reading job {task_id}'s result: {e}")))
        })
        .await?;
        Arc::new(
            carrier
                .portrait
                .or(carrier.best.map(|b| b.portrait))
                .ok_or_else(|| {
                    no_portrait(
                        "this analysis was given its points directly; it has no portrait of its own"
                            .into(),
                    )
                })?,
        )
    };
    let total_points = portrait.points.len();
    let (stride, points) = decimate(&portrait.points, params.max_points);
    let out = PortraitOut {
        job_id: id,
        point: params.point,
        axes: portrait.axes.clone(),
        units: portrait.units.clone(),
        total_points,
        stride,
        points,
    };
    Ok((StatusCode::OK, axum::Json(out)).into_response())
}

/// Recomputes one sweep point's simulation (deterministic: the portrait
/// the sweep scored) on the request pool; a client that leaves cancels it.
async fn sweep_point_portrait(
    state: &AppState,
    id: &str,
    index: usize,
) -> Result<Portrait, ApiError> {
    let spec = state
        .store
        .get_spec(id)
        .await?
        .ok_or_else(|| ApiError::JobNotFound { id: id.to_owned() })?;
    let limits = state.limits;
    let task_id = id.to_owned();
    compute(state, "recomputing a sweep point", move |cancel| {
        let started = std::time::Instant::now();
        let Ok(Job::Sweep(plan)) = study::parse_json(spec.as_bytes(), &limits) else {
            return Err(ApiError::Internal(
                "the stored sweep no longer parses".into(),
            ));
        };
        drop(spec);
        let point = plan.points.get(index).ok_or_else(|| {
            ApiError::BadRequest(format!(
                "point must be below {} for this sweep",
                plan.points.len()
            ))
        })?;
        // The portrait does not depend on the indicators: skip their cost.
        let plan = point.plan.without_indicators();
        let outcome = study::simulate::evaluate(&plan, cancel, &NoProgress);
        match outcome {
            Ok(e) => Ok(e.portrait),
            Err(e) if e.is_cancelled() => {
                tracing::info!(job = %task_id, point = index, after_s = started.elapsed().as_secs_f64(),
                    "portrait recomputation cancelled: the client went away");
                Err(ApiError::Internal("cancelled".into()))
            }
            Err(e) => Err(no_portrait(format!("point {index} failed: {e}"))),
        }
    })
    .await
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn the_hash_ignores_key_order_and_whitespace() {
        let a: Value =
            serde_json::from_str(r#"{"kind":"analyze","points":[[1,2],[3,4]],"scale":"raw"}"#)
                .expect("json");
        let b: Value = serde_json::from_str(
            r#"{ "scale": "raw", "points": [[1, 2], [3, 4]], "kind": "analyze" }"#,
        )
        .expect("json");
        assert_eq!(spec_hash(&a), spec_hash(&b));
        let c = json!({"kind": "analyze", "points": [[1, 2], [3, 5]], "scale": "raw"});
        assert_ne!(spec_hash(&a), spec_hash(&c));
        let mut canonical = Vec::new();
        super::super::canonical::write_canonical(
            json!({"b": {"d": 1, "c": [true, null]}, "a": "x"})
                .to_string()
                .as_bytes(),
            &mut canonical,
        )
        .expect("canonical");
        assert_eq!(
            String::from_utf8(canonical).expect("utf-8"),
            r#"{"a":"x","b":{"c":[true,null],"d":1}}"#
        );
    }

    #[test]
    fn page_tokens_round_trip_and_reject_forgeries() {
        let id = uuid::Uuid::now_v7().hyphenated().to_string();
        assert_eq!(decode_token(&encode_token(1234, &id)), Some((1234, id)));
        for bad in [
            "",
            "zz",
            "abc",
            &crate::auth::hex(b"12:not-a-uuid"),
            &crate::auth::hex(b"x:0190c0c0-0000-7000-8000-000000000000"),
        ] {
            assert_eq!(decode_token(bad), None, "{bad}");
        }
    }

    #[test]
    fn decimation_is_an_even_stride() {
        let points: Vec<Vec<f64>> = (0..10).map(|i| vec![f64::from(i)]).collect();
        assert_eq!(decimate(&points, None), (1, points.clone()));
        assert_eq!(decimate(&points, Some(20)).1.len(), 10);
        let (stride, kept) = decimate(&points, Some(4));
        assert_eq!(stride, 3);
        assert_eq!(kept, vec![vec![0.0], vec![3.0], vec![6.0], vec![9.0]]);
        assert_eq!(decimate(&points, Some(1)).1, vec![vec![0.0]]);
    }

    #[test]
    fn gzip_is_sent_only_when_accepted() {
        let mut h = HeaderMap::new();
        assert!(!accepts_gzip(&h));
        h.insert(
            header::ACCEPT_ENCODING,
            HeaderValue::from_static("gzip, deflate"),
        );
        assert!(accepts_gzip(&h));
        h.insert(
            header::ACCEPT_ENCODING,
            HeaderValue::from_static("br;q=1.0, gzip;q=0"),
        );
        assert!(!accepts_gzip(&h));
        h.insert(
            header::ACCEPT_ENCODING,
            HeaderValue::from_static("gzip;q=0.5"),
        );
        assert!(accepts_gzip(&h));
    }
}
