//! The HTTP listener: an accept loop of our own over hyper's HTTP/1
//! connection, because `axum::serve` has no header timeout, no connection
//! cap and no deadline on shutdown, and one client sending half a header
//! could hold a connection (and a shutdown) forever.
//!
//! - **Timeouts.** hyper's `header_read_timeout` bounds the time to a
//!   complete request head, from the connection's start and, on a kept-alive
//!   connection, from the previous response (hyper 1.x starts the timer
//!   whenever it waits for a head). Idle kept-alive connections are closed
//!   sooner, after `--keep-alive-timeout-seconds` with no request in flight,
//!   and bodies have their own deadline (tower-http's, in `api`).
//! - **A connection cap.** At most `--max-connections` connections are
//!   served, fewer when the descriptor limit (RLIMIT_NOFILE) is lower, with
//!   room left for the database (its pool's connections counted). A connection accepted beyond the cap, or
//!   an accept that fails for want of descriptors, closes the connection
//!   that has been idle longest (no request in flight), so a flood of idle
//!   sockets can never lock out the next client: `/healthz` answers as soon
//!   as an idle one is reaped.
//! - **Event streams counted apart.** A stream keeps its request in flight
//!   for as long as it lasts, so a connection that carries one can never be
//!   evicted; were streams let take every slot, the accept loop would wait
//!   for one to end, and none does. [`Caps`] keeps them to at most three
//!   quarters of the connection cap (`--max-event-streams`, a quarter by
//!   default), and the stream routes answer 503 beyond it: a quarter of the
//!   connections or more always serve ordinary requests, and of those the
//!   idle are evicted first.
//! - **Shutdown with a deadline.** On shutdown the listener closes (new
//!   connections are refused), every connection finishes the request it
//!   is serving and closes, and whatever is still open after
//!   `--shutdown-grace-seconds` is dropped.
//! - **hyper's own errors as problems.** hyper answers a request it cannot
//!   parse (400, 414, 431) itself, with an empty body; the connection's
//!   writer recognises those responses (they are the only ones with an
//!   error status and no body) and sends an RFC 9457 problem instead.
//!
//! Only HTTP/1.1 is served: every client of this API speaks it, and HTTP/2
//! would bring a second set of timeouts and limits to get right.

use crate::config::HttpLimits;
use crate::error::{PROBLEM_BASE, PROBLEM_JSON};
use axum::Router;
use axum::body::Body;
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use std::collections::HashMap;
use std::convert::Infallible;
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll, ready};
use std::time::{Duration, Instant};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{Notify, Semaphore, watch};
use tokio::task::JoinSet;
use tower::ServiceExt;

/// Descriptors kept free for logs, the runtime and the database's files
/// when the connection cap is derived from RLIMIT_NOFILE; the database's
/// connections come on top ([`HttpLimits::database_descriptors`]).
pub const RESERVED_DESCRIPTORS: u64 = 64;

/// Largest request head (request line and headers) accepted; hyper
/// answers 431 beyond it.
pub const MAX_HEAD_BYTES: usize = 64 * 1024;

/// How long the accept loop pauses when the process is out of descriptors.
const DESCRIPTOR_BACKOFF: Duration = Duration::from_millis(50);

/// The connection cap for `wanted` connections under a descriptor limit,
/// leaving [`RESERVED_DESCRIPTORS`] and `database` more free.
pub fn connection_cap(wanted: usize, descriptor_limit: Option<u64>, database: u64) -> usize {
    match descriptor_limit {
        Some(limit) => {
            let reserved = RESERVED_DESCRIPTORS.saturating_add(database);
            let room = if limit > 2 * reserved {
                limit - reserved
            } else {
                limit / 2
            };
            wanted
                .min(usize::try_from(room).unwrap_or(usize::MAX))
                .max(1)
        }
        None => wanted.max(1),
    }
}

/// The connections served and the event streams among them, as the
/// descriptor limit allows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Caps {
    pub connections: usize,
    pub event_streams: usize,
}

impl Caps {
    /// The caps for `limits` under this process's descriptor limit.
    pub fn of(limits: &HttpLimits) -> Caps {
        Caps::under(
            limits.max_connections,
            limits.max_event_streams,
            descriptor_limit(),
            limits.database_descriptors,
        )
    }

    /// The caps for `connections` and `streams` wanted, under a descriptor
    /// limit with `database` descriptors kept for the database.
    pub fn under(
        connections: usize,
        streams: usize,
        descriptor_limit: Option<u64>,
        database: u64,
    ) -> Caps {
        let connections = connection_cap(connections, descriptor_limit, database);
        // A quarter (at least one) for requests that are not streams.
        let ordinary = (connections / 4).max(1);
        Caps {
            connections,
            event_streams: streams.min(connections - ordinary),
        }
    }
}

/// The process's soft limit on open descriptors.
#[cfg(target_os = "linux")]
fn descriptor_limit() -> Option<u64> {
    rustix::process::getrlimit(rustix::process::Resource::Nofile).current
}

#[cfg(not(target_os = "linux"))]
fn descriptor_limit() -> Option<u64> {
    None
}

/// Whether an accept failed because descriptors ran out (EMFILE, ENFILE:
/// 24 and 23 on Linux and the BSDs).
fn out_of_descriptors(error: &std::io::Error) -> bool {
    matches!(error.raw_os_error(), Some(23 | 24))
}

/// What the accept loop knows about one connection.
#[derive(Debug)]
struct Tracked {
    /// Requests whose response has not been sent completely.
    in_flight: AtomicUsize,
    /// When the last request finished (or the connection opened), in
    /// milliseconds since the listener started.
    idle_since_ms: AtomicU64,
    /// Told to close at once (evicted).
    close: Notify,
}

/// Every open connection, for eviction.
#[derive(Debug)]
struct Registry {
    started: Instant,
    open: Mutex<HashMap<u64, Arc<Tracked>>>,
}

impl Registry {
    fn now_ms(&self) -> u64 {
        u64::try_from(self.started.elapsed().as_millis()).unwrap_or(u64::MAX)
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<u64, Arc<Tracked>>> {
        self.open
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    fn add(&self, id: u64) -> Arc<Tracked> {
        let tracked = Arc::new(Tracked {
            in_flight: AtomicUsize::new(0),
            idle_since_ms: AtomicU64::new(self.now_ms()),
            close: Notify::new(),
        });
        self.lock().insert(id, tracked.clone());
        tracked
    }

    fn remove(&self, id: u64) {
        self.lock().remove(&id);
    }

    /// Closes the connection idle longest; `false` when none is idle.
    fn evict_idlest(&self) -> bool {
        let open = self.lock();
        let idlest = open
            .values()
            .filter(|c| c.in_flight.load(Ordering::Acquire) == 0)
            .min_by_key(|c| c.idle_since_ms.load(Ordering::Acquire));
        match idlest {
            Some(connection) => {
                connection.close.notify_one();
                true
            }
            None => false,
        }
    }
}

/// Marks a request in flight on its connection until the response has been
/// sent (or abandoned).
struct InFlight {
    tracked: Arc<Tracked>,
    registry: Arc<Registry>,
}

impl InFlight {
    fn start(tracked: Arc<Tracked>, registry: Arc<Registry>) -> Self {
        tracked.in_flight.fetch_add(1, Ordering::AcqRel);
        InFlight { tracked, registry }
    }
}

impl Drop for InFlight {
    fn drop(&mut self) {
        self.tracked
            .idle_since_ms
            .store(self.registry.now_ms(), Ordering::Release);
        self.tracked.in_flight.fetch_sub(1, Ordering::AcqRel);
    }
}

/// A response body that keeps its request marked in flight.
struct Tracking {
    inner: Body,
    _in_flight: InFlight,
}

impl http_body::Body for Tracking {
    type Data = axum::body::Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        Pin::new(&mut self.inner).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// A request body that records whether it was read to its end.
struct Observed {
    inner: Incoming,
    finished: Arc<AtomicBool>,
}

impl http_body::Body for Observed {
    type Data = axum::body::Bytes;
    type Error = hyper::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        let frame = ready!(Pin::new(&mut self.inner).poll_frame(cx));
        if frame.is_none() || self.inner.is_end_stream() {
            self.finished.store(true, Ordering::Release);
        }
        Poll::Ready(frame)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// Serves `app` on `listener`, at most `caps.connections` connections at
/// once, until `shutdown` completes, then drains the open connections for
/// at most the grace period.
pub async fn serve(
    listener: TcpListener,
    app: Router,
    limits: &HttpLimits,
    caps: Caps,
    shutdown: impl Future<Output = ()>,
) {
    let cap = caps.connections;
    if cap < limits.max_connections {
        tracing::info!(
            max_connections = cap,
            max_event_streams = caps.event_streams,
            asked = limits.max_connections,
            "connection cap lowered to fit the descriptor limit"
        );
    }
    let slots = Arc::new(Semaphore::new(cap));
    let registry = Arc::new(Registry {
        started: Instant::now(),
        open: Mutex::new(HashMap::new()),
    });
    let (stop, stopped) = watch::channel(false);
    let mut connections = JoinSet::new();
    let mut next_id: u64 = 0;
    let mut warned_at: Option<Instant> = None;
    tokio::pin!(shutdown);
    loop {
        let accepted = tokio::select! {
            accepted = listener.accept() => accepted,
            () = &mut shutdown => break,
        };
        while connections.try_join_next().is_some() {}
        let stream = match accepted {
            Ok((stream, _)) => stream,
            Err(e) if out_of_descriptors(&e) => {
                if warned_at.is_none_or(|t| t.elapsed() > Duration::from_secs(10)) {
                    tracing::warn!(error = %e, open = registry.lock().len(), "out of file descriptors: closing the longest-idle connection");
                    warned_at = Some(Instant::now());
                }
                registry.evict_idlest();
                tokio::time::sleep(DESCRIPTOR_BACKOFF).await;
                continue;
            }
            Err(e) => {
                tracing::debug!(error = %e, "accept failed");
                continue;
            }
        };
        let slot = match slots.clone().try_acquire_owned() {
            Ok(slot) => slot,
            Err(_) => {
                registry.evict_idlest();
                tokio::select! {
                    slot = slots.clone().acquire_owned() => match slot {
                        Ok(slot) => slot,
                        Err(_) => break,
                    },
                    () = &mut shutdown => break,
                }
            }
        };
        let _ = stream.set_nodelay(true);
        next_id += 1;
        let id = next_id;
        let tracked = registry.add(id);
        let registry = registry.clone();
        let app = app.clone();
        let limits = limits.clone();
        let stopped = stopped.clone();
        connections.spawn(async move {
            serve_connection(stream, app, &limits, tracked, registry.clone(), stopped).await;
            registry.remove(id);
            drop(slot);
        });
    }
    // New connections are refused from here on.
    drop(listener);
    let _ = stop.send(true);
    let open = connections.len();
    if open > 0 {
        tracing::info!(
            open,
            grace_s = limits.shutdown_grace.as_secs_f64(),
            "draining connections"
        );
    }
    let deadline = tokio::time::sleep(limits.shutdown_grace);
    tokio::pin!(deadline);
    loop {
        tokio::select! {
            next = connections.join_next() => if next.is_none() { break },
            () = &mut deadline => {
                tracing::warn!(open = connections.len(), "closing the connections still open after the grace period");
                connections.abort_all();
                while connections.join_next().await.is_some() {}
                break;
            }
        }
    }
}

/// Serves one connection until it closes, is evicted, idles out, or
/// shutdown has let its last request finish.
async fn serve_connection(
    stream: TcpStream,
    app: Router,
    limits: &HttpLimits,
    tracked: Arc<Tracked>,
    registry: Arc<Registry>,
    mut stopped: watch::Receiver<bool>,
) {
    let service = {
        let tracked = tracked.clone();
        let registry = registry.clone();
        hyper::service::service_fn(move |request: hyper::Request<Incoming>| {
            let in_flight = InFlight::start(tracked.clone(), registry.clone());
            let finished = Arc::new(AtomicBool::new(http_body::Body::is_end_stream(
                request.body(),
            )));
            let request = request.map(|inner| Observed {
                inner,
                finished: finished.clone(),
            });
            let call = app.clone().oneshot(request);
            async move {
                let mut response = match call.await {
                    Ok(response) => response,
                    Err(never) => match never {},
                };
                // A body left unread (refused before it was read: 413, 503,
                // 401...) means hyper closes the connection after this
                // response; saying so keeps the client from sending its
                // next request down a closing connection.
                if !finished.load(Ordering::Acquire) {
                    response.headers_mut().insert(
                        axum::http::header::CONNECTION,
                        axum::http::HeaderValue::from_static("close"),
                    );
                }
                Ok::<_, Infallible>(response.map(|inner| Tracking {
                    inner,
                    _in_flight: in_flight,
                }))
            }
        })
    };
    let mut builder = hyper::server::conn::http1::Builder::new();
    builder
        .timer(TokioTimer::new())
        .header_read_timeout(limits.header_read_timeout)
        .max_header_size(MAX_HEAD_BYTES)
        .keep_alive(true);
    let connection = builder.serve_connection(TokioIo::new(ProblemWriter::new(stream)), service);
    tokio::pin!(connection);
    let keep_alive_ms = u64::try_from(limits.keep_alive_timeout.as_millis()).unwrap_or(u64::MAX);
    let mut closing = false;
    loop {
        let idle_for = if tracked.in_flight.load(Ordering::Acquire) == 0 {
            registry
                .now_ms()
                .saturating_sub(tracked.idle_since_ms.load(Ordering::Acquire))
        } else {
            0
        };
        let check_in = Duration::from_millis(keep_alive_ms.saturating_sub(idle_for).max(10));
        tokio::select! {
            outcome = connection.as_mut() => {
                if let Err(e) = outcome {
                    tracing::debug!(error = %e, "connection ended with an error");
                }
                return;
            }
            () = tracked.close.notified() => return,
            changed = stopped.changed(), if !closing => {
                if changed.is_err() || *stopped.borrow() {
                    closing = true;
                    connection.as_mut().graceful_shutdown();
                }
            }
            () = tokio::time::sleep(check_in), if !closing => {
                let idle = tracked.in_flight.load(Ordering::Acquire) == 0
                    && registry.now_ms().saturating_sub(tracked.idle_since_ms.load(Ordering::Acquire)) >= keep_alive_ms;
                if idle {
                    // Closes an idle connection at once; one whose next head
                    // has begun to arrive gets no further request after it.
                    closing = true;
                    connection.as_mut().graceful_shutdown();
                }
            }
        }
    }
}

/// The body and reason hyper's automatic error responses stand for.
fn hyper_problem(status: u16) -> Option<(&'static str, &'static str, &'static str)> {
    match status {
        400 => Some((
            "bad-request",
            "Bad request",
            "the request line or a header could not be parsed as HTTP/1.1",
        )),
        414 => Some((
            "uri-too-long",
            "URI too long",
            "the request target is too long",
        )),
        431 => Some((
            "headers-too-large",
            "Request header fields too large",
            "the request line and headers exceed 64 KiB (or 100 headers)",
        )),
        _ => None,
    }
}

/// If `head` is one of hyper's automatic error responses (an error status
/// and `content-length: 0`, written in one piece), the problem response to
/// send instead.
fn replace_hyper_error(head: &[u8]) -> Option<Vec<u8>> {
    if head.len() > 1024 || !head.ends_with(b"\r\n\r\n") {
        return None;
    }
    let text = std::str::from_utf8(head).ok()?;
    let rest = text
        .strip_prefix("HTTP/1.1 ")
        .or_else(|| text.strip_prefix("HTTP/1.0 "))?;
    let status: u16 = rest.get(..3)?.parse().ok()?;
    let (slug, title, detail) = hyper_problem(status)?;
    let mut lines = text.split("\r\n");
    let status_line = lines.next()?;
    let mut date = None;
    let mut empty = false;
    for line in lines {
        let lower = line.to_ascii_lowercase();
        if lower == "content-length: 0" {
            empty = true;
        } else if lower.starts_with("date:") {
            date = Some(line);
        }
    }
    if !empty {
        return None;
    }
    let body = serde_json::json!({
        "type": format!("{PROBLEM_BASE}{slug}"),
        "title": title,
        "status": status,
        "detail": detail,
    })
    .to_string();
    let mut response = format!(
        "{status_line}\r\ncontent-type: {PROBLEM_JSON}\r\ncontent-length: {}\r\nconnection: close\r\n",
        body.len()
    );
    if let Some(date) = date {
        response.push_str(date);
        response.push_str("\r\n");
    }
    response.push_str("\r\n");
    response.push_str(&body);
    Some(response.into_bytes())
}

/// A connection's socket, whose writer swaps hyper's bodiless error
/// responses for problem+json ones. Vectored writes are off, so hyper
/// hands over every response head in one buffer.
struct ProblemWriter {
    inner: TcpStream,
    /// A replacement still to be written, and how much of it is.
    pending: Vec<u8>,
    written: usize,
}

impl ProblemWriter {
    fn new(inner: TcpStream) -> Self {
        ProblemWriter {
            inner,
            pending: Vec::new(),
            written: 0,
        }
    }

    fn flush_pending(&mut self, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        while self.written < self.pending.len() {
            let n =
                ready!(Pin::new(&mut self.inner).poll_write(cx, &self.pending[self.written..]))?;
            if n == 0 {
                return Poll::Ready(Err(std::io::ErrorKind::WriteZero.into()));
            }
            self.written += n;
        }
        Poll::Ready(Ok(()))
    }
}

impl AsyncRead for ProblemWriter {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl AsyncWrite for ProblemWriter {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        ready!(self.flush_pending(cx))?;
        if let Some(replacement) = replace_hyper_error(buf) {
            self.pending = replacement;
            self.written = 0;
            // Whatever does not go now goes on the next write or flush.
            if let Poll::Ready(Err(e)) = self.flush_pending(cx) {
                return Poll::Ready(Err(e));
            }
            return Poll::Ready(Ok(buf.len()));
        }
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        ready!(self.flush_pending(cx))?;
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        ready!(self.flush_pending(cx))?;
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }

    fn is_write_vectored(&self) -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cap_leaves_room_below_the_descriptor_limit() {
        assert_eq!(connection_cap(512, Some(256), 0), 192);
        // A PostgreSQL pool of 16 and its two connections of its own.
        assert_eq!(connection_cap(512, Some(256), 18), 174);
        assert_eq!(connection_cap(512, Some(1_048_576), 1000), 512);
        assert_eq!(connection_cap(512, Some(100), 0), 50);
        assert_eq!(connection_cap(512, Some(256), 200), 128);
        assert_eq!(connection_cap(512, None, 18), 512);
        assert_eq!(connection_cap(0, Some(1), 0), 1);
    }

    #[test]
    fn streams_always_leave_a_quarter_of_the_connections() {
        let caps = |c, s, limit| Caps::under(c, s, limit, 0);
        assert_eq!(
            caps(512, 128, None),
            Caps {
                connections: 512,
                event_streams: 128
            }
        );
        // Asked for more than three quarters: held there.
        assert_eq!(caps(512, 511, None).event_streams, 384);
        // Lowered with the connection cap: 192 connections under 256 descriptors.
        assert_eq!(
            caps(512, 500, Some(256)),
            Caps {
                connections: 192,
                event_streams: 144
            }
        );
        assert_eq!(
            caps(1, 1, None),
            Caps {
                connections: 1,
                event_streams: 0
            }
        );
        assert_eq!(caps(4, 0, None).event_streams, 0);
    }

    #[test]
    fn hyper_s_bodiless_errors_become_problems_and_nothing_else_does() {
        let head = b"HTTP/1.1 431 Request Header Fields Too Large\r\ncontent-length: 0\r\ndate: Mon, 01 Jan 2029 00:00:00 GMT\r\n\r\n";
        let replaced =
            String::from_utf8(replace_hyper_error(head).expect("replaced")).expect("utf-8");
        assert!(replaced.starts_with("HTTP/1.1 431 Request Header Fields Too Large\r\n"));
        assert!(replaced.contains("content-type: application/problem+json\r\n"));
        assert!(replaced.contains("date: Mon, 01 Jan 2029"));
        let body = replaced.split("\r\n\r\n").nth(1).expect("body");
        let problem: serde_json::Value = serde_json::from_str(body).expect("JSON");
        assert_eq!(problem["status"], 431);
        assert!(replaced.contains(&format!("content-length: {}\r\n", body.len())));
        assert!(
            replace_hyper_error(b"HTTP/1.1 400 Bad Request\r\ncontent-length: 0\r\n\r\n").is_some()
        );
        // Our own responses always carry a body; success is never touched.
        for untouched in [
            &b"HTTP/1.1 400 Bad Request\r\ncontent-type: application/problem+json\r\ncontent-length: 120\r\n\r\n"[..],
            b"HTTP/1.1 200 OK\r\ncontent-length: 0\r\n\r\n",
            b"HTTP/1.1 404 Not Found\r\ncontent-length: 0\r\n\r\n",
            b"{\"HTTP/1.1 400 \": 1}",
        ] {
            assert!(replace_hyper_error(untouched).is_none());
        }
    }
}
