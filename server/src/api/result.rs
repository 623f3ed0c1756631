//! A succeeded job's result over HTTP: the conditional read every
//! representation shares, and the stored JSON streamed out.
//!
//! [`with_result`] is the one place a result representation (this JSON,
//! the CSV tables of `export`, the pictures of `plot`) starts: the ETag
//! comes from the stored result's encoding and SHA-256, a matching
//! `If-None-Match` is answered 304 without reading the blob, and only then
//! is the result read (by the job service, within the memory budget) and
//! handed to the representation's own rendering.
//!
//! The JSON is streamed: a gzip-stored result is sent as stored to a
//! client that takes gzip, or decompressed chunk by chunk for one that
//! does not, never decoded whole; the stored bytes count against the
//! memory budget while they are held.

use super::AppState;
use crate::budget::Reservation;
use crate::conditional::{not_modified, quoted};
use crate::error::ApiError;
use crate::jobs::JobId;
use crate::jobs::result::HeldResult;
use axum::body::{Body, Bytes};
use axum::extract::State;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use chaoslab_queue::store::{Encoding, StoredResult};
use futures_util::StreamExt;
use std::future::Future;
use std::io::Read;

/// Chunks a result is streamed in.
const CHUNK: usize = 256 * 1024;

/// Answers a request for a representation of job `id`'s result: a 304
/// when `If-None-Match` matches the ETag `etag` makes of the result's
/// encoding and SHA-256, else `respond` given the result read and the
/// response headers so far (`Cache-Control: no-cache`, the ETag and,
/// when given, `Vary`).
pub(crate) async fn with_result<F, Fut>(
    state: &AppState,
    id: &JobId,
    request: &HeaderMap,
    vary: Option<&'static str>,
    etag: impl FnOnce(Encoding, String) -> HeaderValue,
    respond: F,
) -> Result<Response, ApiError>
where
    F: FnOnce(HeldResult, HeaderMap) -> Fut,
    Fut: Future<Output = Result<Response, ApiError>>,
{
    let meta = state.jobs.result_meta(id).await?;
    let etag = etag(meta.encoding, meta.sha256);
    let mut headers = HeaderMap::new();
    if let Some(vary) = vary {
        headers.insert(header::VARY, HeaderValue::from_static(vary));
    }
    headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    let unchanged = not_modified(request, &etag);
    headers.insert(header::ETAG, etag);
    if unchanged {
        return Ok((StatusCode::NOT_MODIFIED, headers).into_response());
    }
    let held = state.jobs.read_result(id).await?;
    respond(held, headers).await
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
/// thread (it waits on the client as much as it inflates); dropping the
/// body (the client went away) stops the thread.
fn decoded_body(id: JobId, stored: StoredResult, reservation: Reservation) -> Body {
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

/// `GET /v1/jobs/{id}/result` as JSON (`export` decides which
/// representation a request gets).
pub async fn json(
    State(state): State<AppState>,
    id: JobId,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let gzip_ok = accepts_gzip(&headers);
    let gzip = move |encoding| encoding == Encoding::Gzip && gzip_ok;
    let etag = |encoding, sha: String| {
        quoted(&if gzip(encoding) {
            format!("{sha}.gz")
        } else {
            sha
        })
    };
    with_result(
        &state,
        &id.clone(),
        &headers,
        Some("accept-encoding"),
        etag,
        |held, mut out| async move {
            let HeldResult {
                result: stored,
                reservation,
            } = held;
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
        },
    )
    .await
}

#[cfg(test)]
mod tests {
    use super::*;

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
