//! Following a job to its end: `chaoslab watch` and `submit --wait`.
//!
//! The job's event stream (`GET /v1/jobs/{id}/events`) carries its
//! progress and ends with a `final` event, so that is what is read, with a
//! progress bar drawn from it on a terminal. A stream can break (the
//! server restarts, a proxy drops it, nothing arrives for a minute): the
//! job is then read once with a plain GET (retried as every request is, so
//! a restarting server is waited for), which also tells whether it ended
//! meanwhile, and after the Retry-After of that answer the stream is opened
//! again with `Last-Event-ID`. A server that knows the id replays what was
//! missed; one that does not (a restarted process) sends a `resync` with
//! the job's state. A server whose stream cannot be had at all is simply
//! polled at its Retry-After.

use super::RemoteError;
use super::http::{Call, LAST_EVENT_ID, Remote, next_frame, read_problem, retry_after};
use crate::cli::bar::Bar;
use crate::error::Problem;
use hyper::StatusCode;
use hyper::header::{self, HeaderValue};
use serde::Deserialize;
use std::time::Duration;

/// One server-sent event.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Event {
    pub kind: String,
    pub id: Option<String>,
    pub data: String,
}

/// Longest line of an event stream read (the server's are under 1 KiB).
pub const MAX_LINE_BYTES: usize = 64 * 1024;
/// Most data one event may carry.
pub const MAX_EVENT_BYTES: usize = 1024 * 1024;

/// An event stream past the parser's bounds.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum StreamError {
    #[error("an event-stream line is longer than {MAX_LINE_BYTES} bytes")]
    LineTooLong,
    #[error("an event carries more than {MAX_EVENT_BYTES} bytes of data")]
    EventTooLarge,
}

/// An incremental `text/event-stream` parser (the WHATWG rules that
/// matter here: `event`, `data`, `id`, comments, CRLF or LF line ends).
///
/// Its memory is bounded whatever the server sends, and each byte is
/// looked at once: the bytes searched for a line end without finding one
/// are remembered, a line longer than [`MAX_LINE_BYTES`] or an event whose
/// data passes [`MAX_EVENT_BYTES`] is an error, and the lines a chunk
/// completes leave the buffer in one move.
#[derive(Debug, Default)]
pub struct Parser {
    buffer: Vec<u8>,
    /// How much of `buffer` is known to hold no line end.
    scanned: usize,
    event: Event,
    has_data: bool,
    /// The id to resume from: set at the end of every event that named
    /// one, with data or without (as an `EventSource` keeps it).
    pub last_id: Option<String>,
}

impl Parser {
    /// Feeds bytes, returning every event they complete.
    ///
    /// # Errors
    /// A line or an event past the bounds above.
    pub fn feed(&mut self, bytes: &[u8]) -> Result<Vec<Event>, StreamError> {
        self.buffer.extend_from_slice(bytes);
        let mut events = Vec::new();
        let mut start = 0;
        while let Some(offset) = self.buffer[self.scanned..].iter().position(|&b| b == b'\n') {
            let end = self.scanned + offset;
            if end - start > MAX_LINE_BYTES {
                return Err(StreamError::LineTooLong);
            }
            let mut line = &self.buffer[start..end];
            if let Some(without) = line.strip_suffix(b"\r") {
                line = without;
            }
            let line = String::from_utf8_lossy(line).into_owned();
            start = end + 1;
            self.scanned = start;
            if let Some(event) = self.line(&line)? {
                events.push(event);
            }
        }
        self.buffer.drain(..start);
        self.scanned = self.buffer.len();
        if self.buffer.len() > MAX_LINE_BYTES {
            return Err(StreamError::LineTooLong);
        }
        Ok(events)
    }

    /// One line, without its end; the event it completes, if any.
    fn line(&mut self, line: &str) -> Result<Option<Event>, StreamError> {
        if line.is_empty() {
            let event = std::mem::take(&mut self.event);
            if event.id.is_some() {
                self.last_id.clone_from(&event.id);
            }
            if !std::mem::take(&mut self.has_data) {
                return Ok(None);
            }
            let kind = if event.kind.is_empty() {
                "message".to_owned()
            } else {
                event.kind
            };
            return Ok(Some(Event { kind, ..event }));
        }
        if line.starts_with(':') {
            return Ok(None);
        }
        let (field, value) = match line.split_once(':') {
            Some((field, value)) => (field, value.strip_prefix(' ').unwrap_or(value)),
            None => (line, ""),
        };
        match field {
            "event" => self.event.kind = value.to_owned(),
            "data" => {
                if self.event.data.len() + value.len() + 1 > MAX_EVENT_BYTES {
                    return Err(StreamError::EventTooLarge);
                }
                if self.has_data {
                    self.event.data.push('\n');
                }
                self.event.data.push_str(value);
                self.has_data = true;
            }
            "id" if !value.contains('\0') => self.event.id = Some(value.to_owned()),
            _ => {}
        }
        Ok(None)
    }
}

/// What `status`, `final`, `resync` and `progress` events carry.
#[derive(Debug, Deserialize)]
struct EventData {
    status: Option<String>,
    done: Option<u64>,
    total: Option<u64>,
    error: Option<Problem>,
}

/// What the job resource says, for the polls.
#[derive(Debug, Deserialize)]
pub struct JobView {
    pub id: String,
    pub kind: String,
    pub status: String,
    pub progress: ProgressView,
    pub error: Option<Problem>,
    pub attempts: i64,
    pub created_at: String,
}

#[derive(Debug, Deserialize)]
pub struct ProgressView {
    pub done: u64,
    pub total: u64,
}

/// How a job ended.
#[derive(Debug, Clone, PartialEq)]
pub struct Ended {
    pub status: String,
    pub error: Option<Problem>,
}

fn finished(status: &str) -> bool {
    matches!(status, "succeeded" | "failed" | "cancelled")
}

/// Follows job `id` until it ends, drawing progress on `bar` if given.
///
/// # Errors
/// The job does not exist (or the token is refused), or the server stays
/// unreachable longer than the retry window.
pub async fn follow(remote: &Remote, id: &str, bar: Option<&Bar>) -> Result<Ended, RemoteError> {
    let mut last_event_id: Option<String> = None;
    loop {
        match stream(remote, id, &mut last_event_id, bar).await? {
            Streamed::Ended(ended) => return Ok(ended),
            Streamed::Broken(reason) => {
                if remote.verbose {
                    eprintln!("chaoslab: the event stream of job {id} broke ({reason}); polling");
                }
            }
        }
        let (_, headers, job) = remote
            .json::<JobView>(&Call::get(format!("/v1/jobs/{id}")))
            .await?;
        if let Some(bar) = bar {
            bar.draw(job.progress.done, job.progress.total);
        }
        if finished(&job.status) {
            return Ok(Ended {
                status: job.status,
                error: job.error,
            });
        }
        let wait = retry_after(&headers).unwrap_or(Duration::from_secs(1));
        tokio::time::sleep(wait).await;
    }
}

enum Streamed {
    Ended(Ended),
    Broken(String),
}

/// Reads the job's event stream until its final event or until it breaks.
async fn stream(
    remote: &Remote,
    id: &str,
    last_event_id: &mut Option<String>,
    bar: Option<&Bar>,
) -> Result<Streamed, RemoteError> {
    let mut call = Call::get(format!("/v1/jobs/{id}/events")).header(
        &header::ACCEPT,
        HeaderValue::from_static("text/event-stream"),
    );
    if let Some(last) = last_event_id.as_deref().and_then(|v| v.parse().ok()) {
        call = call.header(&LAST_EVENT_ID, last);
    }
    let response = remote.send(&call).await?;
    let status = response.status();
    let is_stream = response
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("text/event-stream"));
    if status == StatusCode::NO_CONTENT || (status.is_success() && !is_stream) {
        // Nothing more to stream (or a proxy that will not): ask the job.
        return Ok(Streamed::Broken(format!("{status} without events")));
    }
    if !status.is_success() {
        let problem = read_problem(response).await;
        if status.is_client_error() {
            return Err(RemoteError::from_problem(problem));
        }
        return Ok(Streamed::Broken(problem.detail));
    }
    let mut body = response.into_body();
    let mut parser = Parser {
        last_id: last_event_id.clone(),
        ..Parser::default()
    };
    loop {
        let frame = match next_frame(&mut body).await {
            Ok(Some(frame)) => frame,
            Ok(None) => return Ok(Streamed::Broken("the stream ended".into())),
            Err(e) => return Ok(Streamed::Broken(e.to_string())),
        };
        let Ok(data) = frame.into_data() else {
            continue;
        };
        let events = parser.feed(&data).map_err(|e| RemoteError::Protocol {
            what: format!("the event stream of job {id}"),
            detail: e.to_string(),
        })?;
        last_event_id.clone_from(&parser.last_id);
        for event in events {
            let Ok(data) = serde_json::from_str::<EventData>(&event.data) else {
                continue;
            };
            if let (Some(bar), Some(done), Some(total)) = (bar, data.done, data.total) {
                bar.draw(done, total);
            }
            if event.kind == "final"
                && let Some(status) = data.status.filter(|s| finished(s))
            {
                return Ok(Streamed::Ended(Ended {
                    status,
                    error: data.error,
                }));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn events_are_split_across_any_chunking() {
        let text = b": live\n\nid: 7\nevent: progress\ndata: {\"done\":1}\n\r\nevent: final\r\ndata: a\r\ndata: b\r\n\r\n";
        let whole = Parser::default().feed(text).expect("parses");
        assert_eq!(
            whole,
            vec![
                Event {
                    kind: "progress".into(),
                    id: Some("7".into()),
                    data: "{\"done\":1}".into()
                },
                Event {
                    kind: "final".into(),
                    id: None,
                    data: "a\nb".into()
                },
            ]
        );
        let mut parser = Parser::default();
        let bytewise: Vec<Event> = text
            .iter()
            .flat_map(|b| parser.feed(&[*b]).expect("parses"))
            .collect();
        assert_eq!(bytewise, whole);
    }

    #[test]
    fn an_event_without_data_is_not_dispatched_but_sets_the_id() {
        let mut parser = Parser::default();
        assert!(parser.feed(b"id: 3\n\n").expect("parses").is_empty());
        assert_eq!(parser.last_id.as_deref(), Some("3"));
        assert_eq!(
            parser.feed(b"data:x\n\n").expect("parses")[0].kind,
            "message"
        );
        assert_eq!(parser.last_id.as_deref(), Some("3"));
    }

    #[test]
    fn a_stream_past_its_bounds_is_an_error_with_little_held() {
        // Garbage without a line end, fed in chunks: refused once past the
        // line cap, holding no more than that.
        let mut parser = Parser::default();
        let chunk = vec![b'x'; 4096];
        let mut fed = 0;
        let refused = loop {
            match parser.feed(&chunk) {
                Ok(events) => assert!(events.is_empty()),
                Err(e) => break e,
            }
            fed += chunk.len();
            assert!(fed <= MAX_LINE_BYTES, "fed {fed} without refusal");
            assert_eq!(parser.scanned, parser.buffer.len());
        };
        assert_eq!(refused, StreamError::LineTooLong);
        // A line too long even when its end comes in the same chunk.
        let mut long = vec![b'x'; MAX_LINE_BYTES + 1];
        long.push(b'\n');
        assert_eq!(Parser::default().feed(&long), Err(StreamError::LineTooLong));
        // Data lines that never end their event.
        let mut parser = Parser::default();
        let lines = b"data: 0123456789abcdef\n".repeat(1024);
        let refused = (0..200).find_map(|_| parser.feed(&lines).err());
        assert_eq!(refused, Some(StreamError::EventTooLarge));
        // Many lines in one chunk leave the buffer empty.
        let mut parser = Parser::default();
        let many = b": keep-alive\n".repeat(10_000);
        assert!(parser.feed(&many).expect("comments").is_empty());
        assert!(parser.buffer.is_empty());
    }
}
