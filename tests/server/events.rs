//! Live progress over server-sent events: a job's stream and the global
//! one, read as raw HTTP. Progress arrives in order and ends with the final
//! event; a reconnect with `Last-Event-ID` gets exactly the events it
//! missed, no gap and no duplicate; a position the server no longer holds
//! gets a `resync`; keep-alives flow while nothing happens; and an open
//! stream does not hold up a shutdown.

use crate::cancel::long_sweep;
use crate::jobs::tiny_logistic;
use crate::support::{Backend, Database, Options, Server, assert_problem};
use serde_json::{Value, json};
use std::time::Duration;

const WITHIN: Duration = Duration::from_secs(30);

/// A sweep of some 2 s on one worker: 16 points of about 0.12 s, so the
/// progress writer (at most one write per 250 ms) reports several times.
fn paced_sweep() -> Value {
    json!({ "kind": "sweep",
            "base": { "model": { "type": "duffing" }, "integrator": { "method": "rk4", "step": 0.0628 },
                      "time": { "transient": 0, "duration": 1.5e5 }, "sampling": { "count": 200 } },
            "axes": [ { "param": "F", "from": 0.3, "to": 0.6, "count": 16 } ] })
}

#[derive(Debug, Clone, PartialEq)]
struct SseEvent {
    kind: String,
    id: Option<u64>,
    data: Value,
}

/// One open event stream.
struct Stream {
    response: reqwest::Response,
    buffer: Vec<u8>,
    /// Comment lines seen (keep-alives).
    comments: usize,
    /// The last `id` field seen, with or without data.
    last_id: Option<u64>,
}

impl Stream {
    async fn request(server: &Server, path: &str, last: Option<u64>) -> reqwest::Response {
        let mut request = server
            .request(reqwest::Method::GET, path)
            .header("accept", "text/event-stream");
        if let Some(id) = last {
            request = request.header("last-event-id", id.to_string());
        }
        request.send().await.expect("sent")
    }

    async fn open(server: &Server, path: &str, last: Option<u64>) -> Stream {
        let response = Stream::request(server, path, last).await;
        assert_eq!(response.status(), 200, "GET {path}");
        assert_eq!(response.headers()["content-type"], "text/event-stream");
        assert_eq!(response.headers()["cache-control"], "no-cache");
        Stream {
            response,
            buffer: Vec::new(),
            comments: 0,
            last_id: None,
        }
    }

    /// The next event that carries data; `None` once the server closed
    /// the stream. Panics if nothing comes within `WITHIN`.
    async fn next(&mut self) -> Option<SseEvent> {
        tokio::time::timeout(WITHIN, self.read())
            .await
            .expect("an event (or the end) in time")
    }

    async fn read(&mut self) -> Option<SseEvent> {
        loop {
            while let Some(end) = self.buffer.windows(2).position(|w| w == b"\n\n") {
                let block: Vec<u8> = self.buffer.drain(..end + 2).collect();
                if let Some(event) = self.parse(&String::from_utf8_lossy(&block)) {
                    return Some(event);
                }
            }
            match self.response.chunk().await.expect("the stream reads") {
                Some(bytes) => self.buffer.extend_from_slice(&bytes),
                None => return None,
            }
        }
    }

    fn parse(&mut self, block: &str) -> Option<SseEvent> {
        let (mut kind, mut id, mut data) = (String::from("message"), None, Vec::new());
        for line in block.lines() {
            if line.starts_with(':') {
                self.comments += 1;
                continue;
            }
            let (field, value) = line.split_once(':').unwrap_or((line, ""));
            let value = value.strip_prefix(' ').unwrap_or(value);
            match field {
                "event" => kind = value.to_owned(),
                "data" => data.push(value.to_owned()),
                "id" => {
                    let parsed: u64 = value.parse().expect("numeric event ids");
                    id = Some(parsed);
                    self.last_id = Some(parsed);
                }
                _ => {}
            }
        }
        if data.is_empty() {
            return None;
        }
        let data = serde_json::from_str(&data.join("\n")).expect("JSON data");
        Some(SseEvent { kind, id, data })
    }

    /// Every event up to the end of the stream.
    async fn rest(&mut self) -> Vec<SseEvent> {
        let mut out = Vec::new();
        while let Some(event) = self.next().await {
            out.push(event);
        }
        out
    }

    /// Reads for `period`, expecting no event.
    async fn idle(&mut self, period: Duration) {
        if let Ok(event) = tokio::time::timeout(period, self.read()).await {
            panic!("expected quiet, got {event:?}");
        }
    }
}

fn ids(events: &[SseEvent]) -> Vec<u64> {
    events.iter().filter_map(|e| e.id).collect()
}

async fn progress_arrives_in_order_and_a_resumed_stream_misses_nothing(backend: Backend) {
    let server = Server::start(
        backend,
        Options::default()
            .workers(1)
            .arg("--sse-keep-alive-seconds", "0.2"),
    )
    .await;
    let id = server.submit(&paced_sweep()).await;
    let path = format!("/v1/jobs/{id}/events");
    let mut whole = Stream::open(&server, &path, None).await;
    let mut broken = Stream::open(&server, &path, None).await;

    // The broken connection: its snapshot, then the first live progress.
    let status = broken.next().await.expect("a status snapshot");
    assert!(status.kind == "status" && status.id.is_none(), "{status:?}");
    let snapshot = broken.next().await.expect("a progress snapshot");
    assert_eq!(snapshot.kind, "progress");
    let snapshot_id = snapshot.id.expect("the snapshot carries the hub's head");
    let resume_from = loop {
        let event = broken.next().await.expect("live events");
        assert!(event.id.expect("live events have ids") > snapshot_id);
        if event.kind == "progress" {
            break event.id.expect("id");
        }
    };
    drop(broken);
    tokio::time::sleep(Duration::from_millis(600)).await;
    let mut resumed = Stream::open(&server, &path, Some(resume_from)).await;
    let (whole_events, resumed_events) = tokio::join!(whole.rest(), resumed.rest());

    // The unbroken stream: snapshot, then every change in order, then the end.
    assert_eq!(whole_events[0].kind, "status");
    assert!(matches!(
        whole_events[0].data["status"].as_str(),
        Some("queued" | "running")
    ));
    assert_eq!(whole_events[1].kind, "progress");
    let all_ids = ids(&whole_events);
    assert!(
        all_ids.windows(2).all(|w| w[0] < w[1]),
        "ids must increase: {all_ids:?}"
    );
    assert_eq!(
        all_ids.len(),
        whole_events.len() - 1,
        "only the first snapshot event has no id"
    );
    let progress: Vec<(i64, i64)> = whole_events
        .iter()
        .filter(|e| e.kind == "progress")
        .map(|e| {
            assert_eq!(e.data["id"], id.as_str());
            (
                e.data["done"].as_i64().expect("done"),
                e.data["total"].as_i64().expect("total"),
            )
        })
        .collect();
    assert!(progress.len() >= 4, "several progress events: {progress:?}");
    assert!(
        progress.iter().all(|(_, total)| *total == 16),
        "{progress:?}"
    );
    assert!(
        progress.windows(2).all(|w| w[0].0 <= w[1].0),
        "done must not decrease: {progress:?}"
    );
    let last = whole_events.last().expect("events");
    assert_eq!(last.kind, "final", "{whole_events:?}");
    assert_eq!(last.data["status"], "succeeded");
    assert_eq!(
        (last.data["done"].as_i64(), last.data["total"].as_i64()),
        (Some(16), Some(16))
    );
    assert_eq!(whole_events.iter().filter(|e| e.kind == "final").count(), 1);

    // The resumed stream: exactly the events after its id, then the end.
    let expected: Vec<&SseEvent> = whole_events
        .iter()
        .filter(|e| e.id.is_some_and(|i| i > resume_from))
        .collect();
    assert!(!expected.is_empty());
    assert_eq!(
        resumed_events.iter().collect::<Vec<_>>(),
        expected,
        "the resumed stream must hold every event after {resume_from}, once"
    );

    // Asking again after the final event: nothing more, and EventSource stops.
    let again = Stream::request(&server, &path, last.id).await;
    assert_eq!(again.status(), 204);

    // A stream with nothing to say keeps its connection alive.
    let mut quiet = Stream::open(&server, "/v1/events", None).await;
    quiet.idle(Duration::from_millis(700)).await;
    // The opening comment and at least two keep-alives.
    assert!(quiet.comments >= 3, "{} comments", quiet.comments);
    assert!(
        quiet
            .last_id
            .is_some_and(|head| head >= last.id.expect("id"))
    );
}

async fn the_global_stream_follows_every_job_resyncs_and_ends_at_shutdown(backend: Backend) {
    let mut server = Server::start(backend, Options::default()).await;
    let mut all = Stream::open(&server, "/v1/events", None).await;
    let id = server.submit(&tiny_logistic(3.7)).await;
    let mut seen = Vec::new();
    loop {
        let event = all.next().await.expect("events");
        assert_eq!(event.data["id"], id.as_str(), "{event:?}");
        let last = event.kind == "final";
        seen.push(event);
        if last {
            break;
        }
    }
    assert!(ids(&seen).len() == seen.len(), "every live event has an id");
    assert!(ids(&seen).windows(2).all(|w| w[0] < w[1]));
    let statuses: Vec<&str> = seen
        .iter()
        .filter(|e| e.kind != "progress")
        .map(|e| e.data["status"].as_str().expect("status"))
        .collect();
    assert_eq!(statuses.last(), Some(&"succeeded"), "{seen:?}");
    assert!(statuses.contains(&"running"), "{seen:?}");
    assert_eq!(seen[0].data["kind"], "simulate");

    // Resuming the global stream from before the job replays its events.
    let opening = seen[0].id.expect("id") - 1;
    let mut replay = Stream::open(&server, "/v1/events", Some(opening)).await;
    for expected in &seen {
        assert_eq!(replay.next().await.as_ref(), Some(expected));
    }

    // A finished job's stream: its state, then the end.
    let finished = Stream::open(&server, &format!("/v1/jobs/{id}/events"), None)
        .await
        .rest()
        .await;
    assert_eq!(
        finished.iter().map(|e| e.kind.as_str()).collect::<Vec<_>>(),
        ["progress", "final"]
    );
    assert_eq!(finished[1].data["status"], "succeeded");

    // Positions this process never issued (or no longer holds) resync.
    let long = server.submit(&long_sweep()).await;
    server
        .wait_for(&long, WITHIN, |j| j["status"] == "running")
        .await;
    let mut behind = Stream::open(&server, "/v1/events", Some(1)).await;
    let resync = behind.next().await.expect("a resync");
    assert_eq!(resync.kind, "resync");
    let running: Vec<&Value> = resync.data["jobs"]
        .as_array()
        .expect("jobs")
        .iter()
        .collect();
    assert_eq!(running.len(), 1, "{resync:?}");
    assert_eq!(running[0]["id"], long.as_str());
    assert_eq!(running[0]["status"], "running");
    let job_behind = Stream::open(&server, &format!("/v1/jobs/{id}/events"), Some(1))
        .await
        .rest()
        .await;
    assert_eq!(
        job_behind
            .iter()
            .map(|e| e.kind.as_str())
            .collect::<Vec<_>>(),
        ["resync", "final"]
    );
    let cancel = server.cancel(&long).await;
    assert_eq!(cancel.status(), 200);
    let cancelled = loop {
        let event = behind.next().await.expect("events");
        if event.data["id"] == long.as_str() && event.kind == "final" {
            break event;
        }
    };
    assert_eq!(cancelled.data["status"], "cancelled");

    // Bad requests are problems.
    assert_problem(
        server
            .get("/v1/jobs/0190c0c0-0000-7000-8000-000000000000/events")
            .await,
        404,
        "job-not-found",
    )
    .await;
    let bad = server
        .request(reqwest::Method::GET, "/v1/events")
        .header("last-event-id", "soon")
        .send()
        .await
        .expect("sent");
    assert_problem(bad, 400, "bad-request").await;

    // An open stream ends at shutdown instead of holding it up.
    let mut open = Stream::open(&server, "/v1/events", None).await;
    let status = server.terminate(Duration::from_secs(10));
    assert!(status.success(), "{status:?}\n{}", server.log_text());
    assert_eq!(open.next().await, None);
}

async fn a_stream_on_one_server_follows_a_job_running_on_another(backend: Backend) {
    let db = Database::new(backend).await;
    let a = Server::start_in(db.clone(), Options::default().workers(1)).await;
    let id = a.submit(&paced_sweep()).await;
    a.wait_for(&id, WITHIN, |j| j["status"] == "running").await;
    // B starts once A runs the job: B cannot have claimed it.
    let b = Server::start_in(db.clone(), Options::default().workers(1)).await;
    let mut all = Stream::open(&b, "/v1/events", None).await;
    let events = Stream::open(&b, &format!("/v1/jobs/{id}/events"), None)
        .await
        .rest()
        .await;
    assert_eq!(a.get_json("/healthz").await["running"], 0);
    let last = events.last().expect("events");
    assert_eq!(last.kind, "final", "{events:?}");
    assert_eq!(last.data["status"], "succeeded", "{events:?}");
    let done: Vec<i64> = events
        .iter()
        .filter(|e| e.kind == "progress")
        .map(|e| e.data["done"].as_i64().expect("done"))
        .collect();
    assert!(
        done.len() >= 2 && done.windows(2).all(|w| w[0] <= w[1]) && done[0] < 16,
        "progress of the job running on A, in order: {events:?}"
    );
    if backend == Backend::Postgres {
        // The global stream too hears of the job running elsewhere.
        let event = loop {
            let event = all.next().await.expect("events");
            if event.kind == "final" {
                break event;
            }
            assert_eq!(event.data["id"], id.as_str(), "{event:?}");
        };
        assert_eq!(event.data["id"], id.as_str());
        assert_eq!(event.data["status"], "succeeded");
    }
}

crate::backends!(
    a_stream_on_one_server_follows_a_job_running_on_another,
    progress_arrives_in_order_and_a_resumed_stream_misses_nothing,
    the_global_stream_follows_every_job_resyncs_and_ends_at_shutdown,
);
