//! The remote commands' HTTP client: one connection pool to one server,
//! every request retried the same way.
//!
//! Every request the remote commands make is safe to repeat (reads, a
//! cancel, and a submission carrying its Idempotency-Key), so [`Remote`]
//! retries all of them alike: on a connection that cannot be opened or
//! breaks before the answer, on a request with no answer in
//! [`HEAD_TIMEOUT`], and on 429, 502, 503 and 504, after the Retry-After
//! the server gave or else an exponential backoff with jitter, for as long
//! as `--retry-seconds` allows counted from the first failure in a row. A
//! server that stays away is then [`RemoteError::Unreachable`] (exit
//! status 3). Everything else the server answers is handed back as it is.
//!
//! Requests carry what the server's browser defences ask of a script
//! (docs/SECURITY.md: a POST is a script's when it has a JSON Content-Type,
//! an Authorization or an `X-Requested-With` header): a JSON Content-Type
//! and `X-Requested-With` on every POST, a body-less cancel included, the
//! bearer token when there is one, and the Host of the URL given. Bodies
//! are read frame by frame with an idle timeout, so a stalled server
//! cannot hang a command, and a download cut off half way starts again.
//!
//! The server is trusted no further than its answers need. No redirect is
//! followed (hyper's client follows none; a 3xx is
//! [`RemoteError::Redirected`]), so the token never reaches a host the
//! user did not name. Every call has a total deadline, `--timeout`, from
//! the first connection to the last byte, retries included, so a server
//! that sends a byte every few seconds cannot hold a command past it (an
//! event stream, which lasts as long as its job, has the idle timeout
//! instead). A JSON answer is read into memory up to 64 MiB and refused
//! beyond; results and figures are streamed to their file or to stdout.

use super::{RemoteError, Restart};
use crate::error::Problem;
use http_body_util::{BodyExt, Full};
use hyper::body::{Bytes, Incoming};
use hyper::header::{self, HeaderMap, HeaderName, HeaderValue};
use hyper::{Method, Request, Response, StatusCode, Uri};
use hyper_rustls::HttpsConnector;
use hyper_util::client::legacy::Client;
use hyper_util::client::legacy::connect::HttpConnector;
use hyper_util::rt::TokioExecutor;
use std::time::{Duration, Instant, SystemTime};

/// Longest wait for a response's head.
pub const HEAD_TIMEOUT: Duration = Duration::from_secs(120);
/// Longest silence inside a body (an event stream gets a keep-alive
/// comment every 15 s by default).
pub const IDLE_TIMEOUT: Duration = Duration::from_secs(60);
/// Longest wait to open a connection.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);
/// Largest JSON body (a job, a page of jobs, a problem) read into memory.
const MAX_JSON_BYTES: usize = 64 * 1024 * 1024;
/// Backoff between retries: from the first to the last, doubling.
const FIRST_BACKOFF: Duration = Duration::from_millis(200);
const LAST_BACKOFF: Duration = Duration::from_secs(5);
/// Longest Retry-After honoured as given.
const MAX_RETRY_AFTER: Duration = Duration::from_secs(30);

/// What marks a request as a script's, not a cross-site form's.
pub static REQUESTED_WITH: HeaderName = HeaderName::from_static("x-requested-with");
pub static IDEMPOTENCY_KEY: HeaderName = HeaderName::from_static("idempotency-key");
pub static LAST_EVENT_ID: HeaderName = HeaderName::from_static("last-event-id");

/// One request, kept so that it can be sent again.
#[derive(Debug, Clone)]
pub struct Call {
    pub method: Method,
    /// Path and query, from the API root: `/v1/jobs?status=running`.
    pub path: String,
    pub headers: HeaderMap,
    pub body: Option<Bytes>,
}

impl Call {
    pub fn get(path: impl Into<String>) -> Call {
        Call {
            method: Method::GET,
            path: path.into(),
            headers: HeaderMap::new(),
            body: None,
        }
    }

    /// A POST with a JSON body (possibly empty).
    pub fn post(path: impl Into<String>, body: Bytes) -> Call {
        Call {
            method: Method::POST,
            path: path.into(),
            headers: HeaderMap::new(),
            body: Some(body),
        }
    }

    pub fn header(mut self, name: &HeaderName, value: HeaderValue) -> Call {
        self.headers.insert(name.clone(), value);
        self
    }
}

/// A server and how to talk to it.
#[derive(Debug, Clone)]
pub struct Remote {
    client: Client<HttpsConnector<HttpConnector>, Full<Bytes>>,
    /// `scheme://authority` and any path prefix, without a trailing slash.
    base: String,
    token: Option<HeaderValue>,
    retry_for: Duration,
    /// The total deadline of one call.
    timeout: Duration,
    pub verbose: bool,
}

impl Remote {
    /// A client for the server at `url` (`http://` or `https://`, with an
    /// optional path prefix for a server behind a reverse proxy).
    ///
    /// # Errors
    /// A URL that is not http(s), a token that cannot be a header, or, for
    /// https, no root certificate to check the server's against.
    pub fn new(
        url: &str,
        token: Option<&str>,
        retry_for: Duration,
        timeout: Duration,
        verbose: bool,
    ) -> Result<Remote, RemoteError> {
        let bad_url = |reason: &str| RemoteError::Url {
            url: url.to_owned(),
            reason: reason.to_owned(),
        };
        let uri: Uri = url.parse().map_err(|_| bad_url("not a URL"))?;
        let https = match uri.scheme_str() {
            Some("http") => false,
            Some("https") => true,
            _ => return Err(bad_url("the scheme must be http or https")),
        };
        if uri.authority().is_none() {
            return Err(bad_url("no host"));
        }
        if uri.query().is_some() {
            return Err(bad_url("a server URL has no query"));
        }
        let token = match token.map(str::trim).filter(|t| !t.is_empty()) {
            None => None,
            Some(token) => Some(
                HeaderValue::from_str(&format!("Bearer {token}"))
                    .map_err(|_| RemoteError::Token)?,
            ),
        };
        let mut http = HttpConnector::new();
        http.enforce_http(false);
        http.set_connect_timeout(Some(CONNECT_TIMEOUT));
        http.set_nodelay(true);
        let provider = ring_provider();
        let tls = if https {
            hyper_rustls::HttpsConnectorBuilder::new()
                .with_provider_and_native_roots(provider)
                .map_err(|e| RemoteError::Tls(e.to_string()))?
        } else {
            // Plain http never reaches TLS: no certificates are read.
            let config = rustls::ClientConfig::builder_with_provider(provider.into())
                .with_safe_default_protocol_versions()
                .map_err(|e| RemoteError::Tls(e.to_string()))?
                .with_root_certificates(rustls::RootCertStore::empty())
                .with_no_client_auth();
            hyper_rustls::HttpsConnectorBuilder::new().with_tls_config(config)
        };
        let connector = tls.https_or_http().enable_http1().wrap_connector(http);
        let client = Client::builder(TokioExecutor::new())
            // Below the server's keep-alive timeout (5 s), so a pooled
            // connection is rarely one the server is closing.
            .pool_idle_timeout(Duration::from_secs(4))
            .build(connector);
        Ok(Remote {
            client,
            base: url.trim_end_matches('/').to_owned(),
            token,
            retry_for,
            timeout,
            verbose,
        })
    }

    /// `work` within the total deadline.
    async fn within<T>(
        &self,
        call: &Call,
        work: impl Future<Output = Result<T, RemoteError>>,
    ) -> Result<T, RemoteError> {
        tokio::time::timeout(self.timeout, work)
            .await
            .unwrap_or_else(|_| {
                Err(RemoteError::Deadline {
                    url: self.url(&call.path),
                    seconds: self.timeout.as_secs_f64(),
                })
            })
    }

    /// A redirect as the refusal it is here.
    fn redirected(&self, call: &Call, response: &Response<Incoming>) -> RemoteError {
        RemoteError::Redirected {
            url: self.url(&call.path),
            status: response.status().as_u16(),
            location: response
                .headers()
                .get(header::LOCATION)
                .and_then(|v| v.to_str().ok())
                .unwrap_or("nowhere")
                .chars()
                .take(200)
                .collect(),
        }
    }

    /// The full URL of an API path.
    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    fn request(&self, call: &Call) -> Result<Request<Full<Bytes>>, RemoteError> {
        let mut builder = Request::builder()
            .method(call.method.clone())
            .uri(self.url(&call.path))
            .header(
                header::USER_AGENT,
                concat!("chaoslab/", env!("CARGO_PKG_VERSION")),
            );
        if let Some(token) = &self.token {
            builder = builder.header(header::AUTHORIZATION, token.clone());
        }
        if call.method == Method::POST {
            builder = builder
                .header(header::CONTENT_TYPE, "application/json")
                .header(&REQUESTED_WITH, "chaoslab");
        }
        for (name, value) in &call.headers {
            builder = builder.header(name, value);
        }
        builder
            .body(Full::new(call.body.clone().unwrap_or_default()))
            .map_err(|e| RemoteError::Url {
                url: self.url(&call.path),
                reason: e.to_string(),
            })
    }

    /// Sends `call` until the server answers with anything but a retryable
    /// status, or the retry window closes.
    ///
    /// # Errors
    /// [`RemoteError::Unreachable`] once `--retry-seconds` have passed
    /// since the first failure.
    pub async fn send(&self, call: &Call) -> Result<Response<Incoming>, RemoteError> {
        let mut first_failure: Option<Instant> = None;
        let mut attempt: u32 = 0;
        loop {
            let sent = tokio::time::timeout(HEAD_TIMEOUT, self.client.request(self.request(call)?));
            let (reason, wait) = match sent.await {
                Ok(Ok(response)) if retryable(response.status()) => {
                    let status = response.status();
                    let wait = retry_after(response.headers());
                    let problem = read_problem(response).await;
                    (
                        format!("{}: {}", status_line(status), problem.detail),
                        wait.unwrap_or_else(|| backoff(attempt)),
                    )
                }
                Ok(Ok(response)) => return Ok(response),
                Ok(Err(e)) => (describe(&e), backoff(attempt)),
                Err(_) => (
                    format!("no answer in {} s", HEAD_TIMEOUT.as_secs()),
                    backoff(attempt),
                ),
            };
            let since = *first_failure.get_or_insert_with(Instant::now);
            if since.elapsed() + wait > self.retry_for {
                return Err(RemoteError::Unreachable {
                    url: self.url(&call.path),
                    reason,
                });
            }
            if self.verbose {
                eprintln!(
                    "chaoslab: {} {}: {reason}; again in {:.1} s",
                    call.method,
                    call.path,
                    wait.as_secs_f64()
                );
            }
            tokio::time::sleep(wait).await;
            attempt = attempt.saturating_add(1);
        }
    }

    /// Sends `call` and reads a JSON answer, or turns a refusal into its
    /// problem.
    pub async fn json<T: serde::de::DeserializeOwned>(
        &self,
        call: &Call,
    ) -> Result<(StatusCode, HeaderMap, T), RemoteError> {
        self.within(call, async {
            let response = self.send(call).await?;
            let status = response.status();
            if status.is_redirection() {
                return Err(self.redirected(call, &response));
            }
            if !status.is_success() {
                return Err(RemoteError::from_problem(read_problem(response).await));
            }
            let headers = response.headers().clone();
            let body = read_body(response, MAX_JSON_BYTES).await?;
            let value = serde_json::from_slice(&body).map_err(|e| RemoteError::Protocol {
                what: format!("{} {}", call.method, call.path),
                detail: format!("not the JSON expected: {e}"),
            })?;
            Ok((status, headers, value))
        })
        .await
    }

    /// Sends `call` and copies a successful answer's body to `out`, frame
    /// by frame; an answer cut off half way is fetched again from the start
    /// (within the retry window) when `out` can be restarted.
    pub async fn download(&self, call: &Call, out: &mut dyn Restart) -> Result<(), RemoteError> {
        self.within(call, self.download_once(call, out)).await
    }

    async fn download_once(&self, call: &Call, out: &mut dyn Restart) -> Result<(), RemoteError> {
        let mut first_failure: Option<Instant> = None;
        let mut attempt: u32 = 0;
        loop {
            let response = self.send(call).await?;
            if response.status().is_redirection() {
                return Err(self.redirected(call, &response));
            }
            if !response.status().is_success() {
                return Err(RemoteError::from_problem(read_problem(response).await));
            }
            let mut body = response.into_body();
            let copied = async {
                while let Some(frame) = next_frame(&mut body).await? {
                    if let Ok(data) = frame.into_data() {
                        out.write_all(&data).map_err(RemoteError::Write)?;
                    }
                }
                Ok::<(), RemoteError>(())
            };
            match copied.await {
                Ok(()) => return out.flush().map_err(RemoteError::Write),
                Err(RemoteError::Broken(reason)) => {
                    let wait = backoff(attempt);
                    let since = *first_failure.get_or_insert_with(Instant::now);
                    if since.elapsed() + wait > self.retry_for {
                        return Err(RemoteError::Broken(reason));
                    }
                    if let Err(e) = out.restart() {
                        return Err(RemoteError::Broken(format!("{reason}; {e}")));
                    }
                    if self.verbose {
                        eprintln!("chaoslab: {} {}: {reason}; again", call.method, call.path);
                    }
                    tokio::time::sleep(wait).await;
                    attempt = attempt.saturating_add(1);
                }
                Err(e) => return Err(e),
            }
        }
    }
}

/// rustls's *ring* provider: its key exchange is the classical one
/// (X25519, ECDHE), without the post-quantum hybrid that rustls now
/// deprecates it for; aws-lc-rs has that, at twice the build (132 s of CPU
/// against 59 s for the TLS crates, measured) and a larger C build.
#[expect(
    deprecated,
    reason = "ring has no post-quantum key exchange; chosen for its build, see above"
)]
fn ring_provider() -> rustls::crypto::CryptoProvider {
    rustls::crypto::ring::default_provider()
}

/// Statuses worth asking again: too many requests, an unavailable server
/// (full, restarting, its database away) or a proxy that could not reach
/// it.
fn retryable(status: StatusCode) -> bool {
    matches!(
        status,
        StatusCode::TOO_MANY_REQUESTS
            | StatusCode::BAD_GATEWAY
            | StatusCode::SERVICE_UNAVAILABLE
            | StatusCode::GATEWAY_TIMEOUT
    )
}

/// `Retry-After` in seconds (the only form the server sends), capped.
pub fn retry_after(headers: &HeaderMap) -> Option<Duration> {
    let seconds: f64 = headers
        .get(header::RETRY_AFTER)?
        .to_str()
        .ok()?
        .trim()
        .parse()
        .ok()?;
    (seconds.is_finite() && seconds >= 0.0)
        .then(|| Duration::from_secs_f64(seconds).min(MAX_RETRY_AFTER))
}

/// The wait before retry `attempt` (0-based): doubling from
/// [`FIRST_BACKOFF`] to [`LAST_BACKOFF`], each drawn between half and all
/// of that, so many clients turned away together do not return together.
pub fn backoff(attempt: u32) -> Duration {
    let full = FIRST_BACKOFF
        .saturating_mul(1u32 << attempt.min(16))
        .min(LAST_BACKOFF);
    let nanos = SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos());
    // Half, plus up to another half from the clock's nanoseconds.
    full / 2 + full.mul_f64(f64::from(nanos % 1000) / 2000.0)
}

/// The shortest true account of a failed request.
fn describe(error: &hyper_util::client::legacy::Error) -> String {
    use std::error::Error as _;
    let mut text = if error.is_connect() {
        "cannot connect".to_owned()
    } else {
        "the connection failed".to_owned()
    };
    let mut source = error.source();
    let mut last = String::new();
    while let Some(cause) = source {
        last = cause.to_string();
        source = cause.source();
    }
    if !last.is_empty() {
        text.push_str(": ");
        text.push_str(&last);
    }
    text
}

/// `503 Service Unavailable`
pub fn status_line(status: StatusCode) -> String {
    format!(
        "{} {}",
        status.as_u16(),
        status.canonical_reason().unwrap_or("")
    )
    .trim_end()
    .to_owned()
}

/// The next frame of a body, within [`IDLE_TIMEOUT`].
pub async fn next_frame(
    body: &mut Incoming,
) -> Result<Option<hyper::body::Frame<Bytes>>, RemoteError> {
    match tokio::time::timeout(IDLE_TIMEOUT, body.frame()).await {
        Err(_) => Err(RemoteError::Broken(format!(
            "nothing received for {} s",
            IDLE_TIMEOUT.as_secs()
        ))),
        Ok(None) => Ok(None),
        Ok(Some(Ok(frame))) => Ok(Some(frame)),
        Ok(Some(Err(e))) => Err(RemoteError::Broken(e.to_string())),
    }
}

/// A whole body, refused past `limit` bytes.
pub async fn read_body(response: Response<Incoming>, limit: usize) -> Result<Vec<u8>, RemoteError> {
    let mut body = response.into_body();
    let mut out = Vec::new();
    while let Some(frame) = next_frame(&mut body).await? {
        if let Ok(data) = frame.into_data() {
            if out.len() + data.len() > limit {
                return Err(RemoteError::Protocol {
                    what: "the answer".into(),
                    detail: format!("longer than the {limit} bytes read into memory"),
                });
            }
            out.extend_from_slice(&data);
        }
    }
    Ok(out)
}

/// The problem document of a refusal; an answer that is not one (a proxy's
/// HTML page, a broken body) becomes a problem with its status line.
pub async fn read_problem(response: Response<Incoming>) -> Problem {
    let status = response.status();
    let fallback = |detail: String| Problem {
        problem_type: "about:blank".to_owned(),
        title: status.canonical_reason().unwrap_or("HTTP error").to_owned(),
        status: status.as_u16(),
        detail,
        instance: None,
        errors: Vec::new(),
    };
    match read_body(response, MAX_JSON_BYTES).await {
        Ok(body) => serde_json::from_slice::<Problem>(&body).unwrap_or_else(|_| {
            let text = String::from_utf8_lossy(&body);
            let text = text.trim();
            fallback(if text.is_empty() {
                status_line(status)
            } else {
                text.chars().take(200).collect()
            })
        }),
        Err(e) => fallback(e.to_string()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn retry_after_is_seconds_and_capped() {
        let mut h = HeaderMap::new();
        assert_eq!(retry_after(&h), None);
        h.insert(header::RETRY_AFTER, HeaderValue::from_static("2"));
        assert_eq!(retry_after(&h), Some(Duration::from_secs(2)));
        h.insert(header::RETRY_AFTER, HeaderValue::from_static("3600"));
        assert_eq!(retry_after(&h), Some(MAX_RETRY_AFTER));
        h.insert(
            header::RETRY_AFTER,
            HeaderValue::from_static("Wed, 21 Oct 2015 07:28:00 GMT"),
        );
        assert_eq!(retry_after(&h), None);
    }

    #[test]
    fn backoff_doubles_to_its_cap_with_jitter() {
        for attempt in 0..40 {
            let full = FIRST_BACKOFF
                .saturating_mul(1 << attempt.min(16))
                .min(LAST_BACKOFF);
            let wait = backoff(attempt);
            assert!(wait >= full / 2 && wait <= full, "{attempt}: {wait:?}");
        }
    }

    #[test]
    fn only_transient_statuses_are_retried() {
        for code in [429, 502, 503, 504] {
            assert!(retryable(StatusCode::from_u16(code).expect("status")));
        }
        for code in [200, 400, 401, 404, 409, 413, 422, 500] {
            assert!(!retryable(StatusCode::from_u16(code).expect("status")));
        }
    }

    #[test]
    fn urls_are_checked_before_anything_is_sent() {
        let remote = |url| Remote::new(url, None, Duration::ZERO, Duration::from_secs(1), false);
        assert!(matches!(
            remote("ftp://host/"),
            Err(RemoteError::Url { .. })
        ));
        assert!(matches!(remote("not a url"), Err(RemoteError::Url { .. })));
        assert!(matches!(
            remote("http://host/?x=1"),
            Err(RemoteError::Url { .. })
        ));
        let ok = remote("http://127.0.0.1:9/prefix/").expect("valid");
        assert_eq!(ok.url("/v1/jobs"), "http://127.0.0.1:9/prefix/v1/jobs");
    }
}
