//! Issue 9's reproductions, one black-box test each: a hostile but
//! ordinary client cannot take the server down, lock others out, or hold
//! up its shutdown.
//!
//! Memory is read from /proc (VmRSS, VmHWM) and CPU time from
//! /proc/PID/stat, both of which the machine's load cannot inflate; the
//! few deadlines asserted are the documented ones (a refusal within 1 s,
//! a client served within the header timeout, an exit within the grace
//! period), each far above what the operation takes.
//!
//! Where the database takes part (the memory an upload costs on its way
//! into the store and out of it, the budget a submission waits on, results
//! streamed from the store, the portrait cache keyed by the stored result,
//! the requeue at shutdown, and the descriptors the database's connections
//! take beside the clients') a test runs on both backends (`backends!` at
//! the end). The rest never reach the store: a refusal by the spec parser,
//! the listener's timeouts and hyper's own errors, the Host and cross-site
//! guard, the token file. Those run once, on SQLite, since a second
//! backend would only start a second server for the same code path.

use crate::support::{Backend, Database, Options, Server, assert_problem};
use serde_json::{Value, json};
use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

/// A field of /proc/PID/status, in KiB.
fn status_kib(pid: u32, field: &str) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("status");
    status
        .lines()
        .find_map(|line| line.strip_prefix(field))
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no {field} in /proc/{pid}/status"))
}

/// CPU seconds (user + system) a process has used.
fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).expect("stat");
    // The fields after the command name, which is in parentheses.
    let after = &stat[stat.rfind(')').expect("comm") + 2..];
    let fields: Vec<&str> = after.split_whitespace().collect();
    let ticks: f64 =
        fields[11].parse::<f64>().expect("utime") + fields[12].parse::<f64>().expect("stime");
    let per_second: f64 = std::process::Command::new("getconf")
        .arg("CLK_TCK")
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or(100.0);
    ticks / per_second
}

fn address(server: &Server) -> String {
    server.base.trim_start_matches("http://").to_owned()
}

/// A raw HTTP/1.1 exchange: writes `request`, reads the response (status,
/// head, body) until the server closes or `timeout` passes.
fn exchange(server: &Server, request: &[u8], timeout: Duration) -> (u16, String, String) {
    let mut stream = TcpStream::connect(address(server)).expect("connect");
    stream.set_read_timeout(Some(timeout)).expect("timeout");
    stream.write_all(request).expect("write");
    let mut bytes = Vec::new();
    let mut buf = [0u8; 65536];
    loop {
        match stream.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => {
                bytes.extend_from_slice(&buf[..n]);
                if response_complete(&bytes) {
                    break;
                }
            }
            Err(_) => break,
        }
    }
    let text = String::from_utf8_lossy(&bytes).into_owned();
    let (head, body) = text.split_once("\r\n\r\n").unwrap_or((&text, ""));
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    (status, head.to_ascii_lowercase(), body.to_owned())
}

fn response_complete(bytes: &[u8]) -> bool {
    let text = String::from_utf8_lossy(bytes);
    let Some((head, body)) = text.split_once("\r\n\r\n") else {
        return false;
    };
    let length = head.lines().find_map(|l| {
        l.to_ascii_lowercase()
            .strip_prefix("content-length:")
            .and_then(|n| n.trim().parse::<usize>().ok())
    });
    length.is_some_and(|n| body.len() >= n)
}

/// Whether the server closed `stream` within `within` (a read returns 0).
fn closed_within(stream: &mut TcpStream, within: Duration) -> Option<Duration> {
    let started = Instant::now();
    stream.set_read_timeout(Some(within)).expect("timeout");
    let mut buf = [0u8; 1024];
    loop {
        match stream.read(&mut buf) {
            Ok(0) => return Some(started.elapsed()),
            Ok(_) => {}
            Err(_) if started.elapsed() < within => return Some(started.elapsed()),
            Err(_) => return None,
        }
    }
}

fn problem_of(status: u16, head: &str, body: &str, slug: &str) -> Value {
    assert!(
        head.contains("content-type: application/problem+json"),
        "{status} {head}"
    );
    let problem: Value = serde_json::from_str(body).expect("problem JSON");
    assert_eq!(problem["status"], status, "{problem}");
    assert!(
        problem["type"]
            .as_str()
            .is_some_and(|t| t.ends_with(&format!("/problems/{slug}"))),
        "expected {slug}: {problem}"
    );
    problem
}

async fn refused_quickly(server: &Server, spec: &Value) -> Value {
    let started = Instant::now();
    let response = server.post_json("/v1/jobs", spec).await;
    let problem = assert_problem(response, 422, "invalid-spec").await;
    let took = started.elapsed();
    assert!(took < Duration::from_secs(1), "refused after {took:?}");
    problem
}

#[tokio::test]
async fn oversized_sweeps_and_runaway_work_are_refused_at_once() {
    let server = Server::start(Backend::Sqlite, Options::default()).await;
    let pid = server.pid();
    let before = status_kib(pid, "VmRSS:");
    for count in [10_000_000_000u64, 1_000_000_000, 9_000_000_000_000_000_000] {
        let spec = json!({ "kind": "sweep", "base": { "model": { "type": "logistic" } },
                           "axes": [ { "param": "r", "from": 2.8, "to": 4, "count": count } ] });
        let problem = refused_quickly(&server, &spec).await;
        assert_eq!(problem["errors"][0]["pointer"], "/axes", "{problem}");
    }
    // 1e10 values would have been 80 GB: nothing near that was allocated.
    let grown = status_kib(pid, "VmHWM:").saturating_sub(before);
    assert!(grown < 64 * 1024, "the peak grew by {grown} KiB");

    // The logistic map is no longer exempt from --max-steps.
    let days = json!({ "kind": "simulate", "model": { "type": "logistic" },
                       "time": { "transient": 999_999_999_999_999u64, "duration": 2000 },
                       "sampling": { "every": 1 } });
    let problem = refused_quickly(&server, &days).await;
    assert_eq!(problem["errors"][0]["pointer"], "/time/transient");
    let reason = problem["errors"][0]["reason"].as_str().expect("reason");
    assert!(reason.contains("--max-steps 5e7"), "{reason}");
    // Affordable points that add up to too much.
    let total = json!({ "kind": "sweep",
                        "base": { "model": { "type": "logistic" }, "time": { "transient": 1.0e7, "duration": 1.0e7 },
                                  "sampling": { "count": 1000 } },
                        "axes": [ { "param": "r", "from": 2.8, "to": 4, "count": 10000 } ] });
    let problem = refused_quickly(&server, &total).await;
    assert_eq!(
        problem["errors"][0]["reason"],
        "2.0e7 iterations per point x 10,000 points = 2.0e11 > --max-job-steps 1e10"
    );
    // A huge duration is the duration's fault, in plain numbers.
    let long = json!({ "kind": "simulate", "model": { "type": "duffing" },
                       "integrator": { "method": "rk4", "step": 0.0628 },
                       "time": { "duration": 1e300 }, "sampling": { "count": 100 } });
    let problem = refused_quickly(&server, &long).await;
    assert_eq!(problem["errors"][0]["pointer"], "/time/duration");
    let reason = problem["errors"][0]["reason"].as_str().expect("reason");
    assert!(!reason.contains("inf") && reason.len() < 200, "{reason}");
    assert_eq!(server.get_json("/healthz").await["status"], "ok");
}

#[tokio::test]
async fn half_sent_and_silent_connections_are_closed_at_the_header_timeout() {
    let server = Server::start(
        Backend::Sqlite,
        Options::default()
            .arg("--header-read-timeout-seconds", "1")
            .arg("--keep-alive-timeout-seconds", "1"),
    )
    .await;
    let mut half = TcpStream::connect(address(&server)).expect("connect");
    half.write_all(b"GET /healthz HTTP/1.1\r\nHost: loc")
        .expect("write");
    let mut silent = TcpStream::connect(address(&server)).expect("connect");
    // Others are served meanwhile.
    assert_eq!(server.get_json("/healthz").await["status"], "ok");
    let closed =
        closed_within(&mut half, Duration::from_secs(5)).expect("half a header is cut off");
    assert!(closed < Duration::from_secs(3), "{closed:?}");
    closed_within(&mut silent, Duration::from_secs(5)).expect("a silent connection is closed");
    // A kept-alive connection that goes quiet is closed too.
    let mut kept = TcpStream::connect(address(&server)).expect("connect");
    kept.write_all(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\n\r\n")
        .expect("write");
    closed_within(&mut kept, Duration::from_secs(5))
        .expect("an idle kept-alive connection is closed");
}

async fn idle_connections_past_the_descriptor_limit_lock_nobody_out(backend: Backend) {
    let header_timeout = Duration::from_secs(5);
    let server = Server::start(
        backend,
        Options::default()
            .nofile(256)
            .arg("--header-read-timeout-seconds", "5")
            .arg("--keep-alive-timeout-seconds", "5"),
    )
    .await;
    let limits = std::fs::read_to_string(format!("/proc/{}/limits", server.pid())).expect("limits");
    assert!(
        limits
            .lines()
            .any(|l| l.starts_with("Max open files") && l.contains(" 256 ")),
        "{limits}"
    );
    let idle: Vec<TcpStream> = (0..300)
        .map(|_| TcpStream::connect(address(&server)).expect("connect"))
        .collect();
    let started = Instant::now();
    let client = reqwest::Client::new();
    let health = client
        .get(server.url("/healthz"))
        .timeout(header_timeout)
        .send()
        .await
        .expect("/healthz answers");
    assert_eq!(health.status(), 200);
    let took = started.elapsed();
    assert!(took < header_timeout, "/healthz took {took:?}");
    drop(idle);
    assert!(
        !server.log_text().contains("accept error"),
        "{}",
        server.log_text()
    );
}

/// The first line of what `stream` has been sent: its status line, or
/// `None` when the server closed the connection first (or said nothing).
fn status_line(stream: &mut TcpStream, within: Duration) -> Option<String> {
    stream.set_read_timeout(Some(within)).expect("timeout");
    let mut bytes = Vec::new();
    let mut buf = [0u8; 4096];
    while !bytes.windows(2).any(|w| w == b"\r\n") {
        match stream.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => bytes.extend_from_slice(&buf[..n]),
        }
    }
    let text = String::from_utf8_lossy(&bytes);
    text.split_once("\r\n").map(|(line, _)| line.to_owned())
}

async fn a_thousand_event_streams_leave_room_for_every_other_request(backend: Backend) {
    let server = Server::start(backend, Options::default().workers(0)).await;
    let job = server.submit(&crate::jobs::tiny_logistic(3.9)).await;
    let host = address(&server);
    // Half follow every job, half the one job: each a request that, let
    // in, never ends.
    let mut streams: Vec<TcpStream> = (0..1000)
        .map(|i| {
            let path = if i % 2 == 0 {
                "/v1/events".to_owned()
            } else {
                format!("/v1/jobs/{job}/events")
            };
            let mut stream = TcpStream::connect(&host).expect("connect");
            let request =
                format!("GET {path} HTTP/1.1\r\nHost: {host}\r\nAccept: text/event-stream\r\n\r\n");
            stream.write_all(request.as_bytes()).expect("write");
            stream
        })
        .collect();

    let client = reqwest::Client::new();
    let started = Instant::now();
    let health = client
        .get(server.url("/healthz"))
        .timeout(Duration::from_secs(10))
        .send()
        .await
        .expect("/healthz answers");
    assert_eq!(health.status(), 200);
    let health_took = started.elapsed();
    let started = Instant::now();
    let posted = client
        .post(server.url("/v1/jobs"))
        .json(&crate::jobs::tiny_logistic(3.9))
        .timeout(Duration::from_secs(10))
        .send()
        .await
        .expect("the POST is answered");
    assert_eq!(posted.status(), 202, "{:?}", posted.text().await);
    let post_took = started.elapsed();
    assert!(
        health_took < Duration::from_secs(1),
        "/healthz took {health_took:?}"
    );
    assert!(
        post_took < Duration::from_secs(2),
        "the POST took {post_took:?}"
    );

    // Of the thousand, the default quarter of the 512 connections got
    // their stream; every other that was answered got 503 and when to
    // come back.
    let mut open = 0;
    let mut refused = 0;
    for stream in &mut streams {
        match status_line(stream, Duration::from_secs(2)).as_deref() {
            Some("HTTP/1.1 200 OK") => open += 1,
            Some(line) if line.starts_with("HTTP/1.1 503") => refused += 1,
            Some(line) => panic!("a stream request got {line:?}"),
            None => {}
        }
    }
    eprintln!(
        "of 1000 stream requests: {open} streams, {refused} refused with 503, the rest closed unanswered; /healthz {health_took:?}, POST {post_took:?}"
    );
    assert_eq!(open, 128, "{refused} refused");
    assert!(refused > 0);
    let (status, head, body) = exchange(
        &server,
        format!("GET /v1/events HTTP/1.1\r\nHost: {host}\r\n\r\n").as_bytes(),
        Duration::from_secs(5),
    );
    let problem = problem_of(status, &head, &body, "server-busy");
    assert!(head.contains("retry-after: 5"), "{head}");
    assert!(
        problem["detail"]
            .as_str()
            .is_some_and(|d| d.contains("--max-event-streams")),
        "{problem}"
    );
    // A stream that ends gives its place back.
    drop(streams);
    tokio::time::sleep(Duration::from_millis(500)).await;
    let mut again = TcpStream::connect(&host).expect("connect");
    again
        .write_all(format!("GET /v1/events HTTP/1.1\r\nHost: {host}\r\n\r\n").as_bytes())
        .expect("write");
    assert_eq!(
        status_line(&mut again, Duration::from_secs(5)).as_deref(),
        Some("HTTP/1.1 200 OK")
    );
}

async fn sigterm_with_a_half_sent_request_exits_within_the_grace_and_requeues(backend: Backend) {
    let db = Database::new(backend).await;
    let mut server = Server::start_in(
        db.clone(),
        Options::default()
            .workers(1)
            .arg("--shutdown-grace-seconds", "1")
            .arg("--header-read-timeout-seconds", "60")
            .arg("--keep-alive-timeout-seconds", "60"),
    )
    .await;
    let id = server.submit(&crate::cancel::long_sweep()).await;
    server
        .wait_for(&id, Duration::from_secs(30), |j| j["status"] == "running")
        .await;
    let mut half = TcpStream::connect(address(&server)).expect("connect");
    half.write_all(b"POST /v1/jobs HTTP/1.1\r\nHost: localhost\r\nContent-Type: appl")
        .expect("write");
    std::thread::sleep(Duration::from_millis(100));
    let started = Instant::now();
    let status = server.terminate(Duration::from_secs(30));
    let took = started.elapsed();
    assert!(status.success(), "exit status {status:?}");
    assert!(
        took < Duration::from_secs(4),
        "exited {took:?} after SIGTERM, grace 1 s"
    );
    let log = server.log_text();
    assert!(
        log.contains("job interrupted by shutdown: requeued"),
        "{log}"
    );
    drop(server);
    // The interrupted sweep is in the queue for the next server.
    let next = Server::start_in(db, Options::default().workers(1)).await;
    let job = next.job(&id).await;
    assert!(
        matches!(job["status"].as_str(), Some("queued" | "running")),
        "{job}"
    );
    // Requeued with its attempt given back: at most the new server's own
    // claim counts (2 would mean the interruption was counted).
    assert!(
        job["attempts"].as_i64().is_some_and(|a| a <= 1),
        "the interruption spent no attempt: {job}"
    );
}

/// An analyze body of about `bytes` bytes of points.
fn points_body(bytes: usize) -> String {
    let mut body = String::with_capacity(bytes + 64);
    body.push_str(r#"{"kind":"analyze","scale":"unit","points":["#);
    let mut state: u64 = 0x2545_f491_4f6c_dd1d;
    let mut next = || {
        state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut first = true;
    while body.len() < bytes {
        if !first {
            body.push(',');
        }
        first = false;
        body.push_str(&format!("[{},{}]", next(), next()));
    }
    body.push_str("]}");
    body
}

/// Peak RSS growth (KiB) of a fresh server while `uploads` parallel
/// uploads of one `bytes`-byte body are read, checked and queued (the one
/// worker is busy, so none runs yet), then the growth once they have run.
async fn upload_peaks_kib(backend: Backend, bytes: usize, uploads: usize) -> (u64, u64, usize) {
    let server = Server::start(
        backend,
        Options::default()
            .workers(1)
            .arg("--max-body-bytes", "67108864"),
    )
    .await;
    let pid = server.pid();
    // In one shard, so the worker stays on it until it is cancelled (the
    // shards of other jobs interleave with a sweep's, and an analysis run
    // while the uploads arrive would be counted as their cost).
    let mut one_shard = crate::cancel::long_sweep();
    one_shard["shard_points"] = serde_json::json!(30);
    let blocker = server.submit(&one_shard).await;
    server
        .wait_for(&blocker, Duration::from_secs(30), |j| {
            j["status"] == "running"
        })
        .await;
    let body = points_body(bytes);
    let before = status_kib(pid, "VmRSS:");
    let posts = (0..uploads).map(|_| {
        server
            .request(reqwest::Method::POST, "/v1/jobs")
            .header("content-type", "application/json")
            .body(body.clone())
            .send()
    });
    let mut ids = Vec::new();
    for response in futures_util::future::join_all(posts).await {
        let response = response.expect("sent");
        assert_eq!(response.status(), 202);
        let job: Value = response.json().await.expect("JSON");
        ids.push(job["id"].as_str().expect("id").to_owned());
    }
    let queued = status_kib(pid, "VmHWM:").saturating_sub(before);
    assert_eq!(server.cancel(&blocker).await.status(), 200);
    for id in &ids {
        let job = server.finish(id, Duration::from_secs(120)).await;
        assert_eq!(job["status"], "succeeded", "{job}");
    }
    let ran = status_kib(pid, "VmHWM:").saturating_sub(before);
    (queued, ran, body.len())
}

/// Bodies above glibc's largest mmap threshold (32 MiB), as the 60 MB
/// ones of `scripts/bench-memory.py` are: smaller buffers go to per-thread
/// arenas that keep what is freed, which measures the allocator rather
/// than the server.
const UPLOAD_BYTES: usize = 36 << 20;

async fn uploads_cost_a_few_times_their_size_in_memory(backend: Backend) {
    let (one, one_ran, body) = upload_peaks_kib(backend, UPLOAD_BYTES, 1).await;
    let body_kib = body as u64 / 1024;
    eprintln!("one upload of {body_kib} KiB: peak RSS +{one} KiB queued, +{one_ran} KiB run");
    // The spec is stored and read in parts of a MiB and the job row does
    // not carry it (docs/BENCHMARKS.md, "Memory of large analyze
    // uploads"): about 1.4 x to queue, under 3 x over the job's life.
    assert!(
        one <= 2 * body_kib,
        "one upload: +{one} KiB queued for a {body_kib} KiB body"
    );
    assert!(
        4 * one_ran <= 13 * body_kib,
        "one upload: +{one_ran} KiB over its job's life for a {body_kib} KiB body"
    );
    let (three, three_ran, _) = upload_peaks_kib(backend, UPLOAD_BYTES, 3).await;
    eprintln!(
        "three uploads of {body_kib} KiB: peak RSS +{three} KiB queued, +{three_ran} KiB run"
    );
    assert!(
        2 * three <= 9 * body_kib,
        "three uploads: +{three} KiB queued for {body_kib} KiB bodies"
    );
    assert!(
        three_ran <= 6 * body_kib,
        "three uploads: +{three_ran} KiB over their jobs' lives for {body_kib} KiB bodies"
    );
}

async fn a_full_memory_budget_and_a_slow_body_are_answered(backend: Backend) {
    let server = Server::start(
        backend,
        Options::default()
            .arg("--max-body-bytes", "1048576")
            .arg("--max-inflight-body-bytes", "1048576")
            .arg("--body-read-timeout-seconds", "2"),
    )
    .await;
    // A client that declares a large body and sends it slowly holds the
    // budget...
    let mut slow = TcpStream::connect(address(&server)).expect("connect");
    slow.write_all(
        b"POST /v1/jobs HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\nContent-Length: 900000\r\n\r\n{\"kind\": ",
    )
    .expect("write");
    std::thread::sleep(Duration::from_millis(200));
    // ... so the next large body is refused before it is read.
    let busy = server
        .request(reqwest::Method::POST, "/v1/jobs")
        .header("content-type", "application/json")
        .body(format!(
            "{{\"kind\": \"analyze\", \"points\": [{}[0,1]]}}",
            "[0,1],".repeat(100_000)
        ))
        .send()
        .await
        .expect("sent");
    assert!(busy.headers().contains_key("retry-after"));
    assert_problem(busy, 503, "server-busy").await;
    // The slow body misses its deadline: 408, and the budget is free again.
    slow.set_read_timeout(Some(Duration::from_secs(10)))
        .expect("timeout");
    let mut response = Vec::new();
    let _ = slow.read_to_end(&mut response);
    let text = String::from_utf8_lossy(&response);
    assert!(text.starts_with("HTTP/1.1 408"), "{text}");
    assert!(text.contains("request-timeout"), "{text}");
    let id = server.submit(&crate::jobs::tiny_logistic(3.6)).await;
    assert_eq!(
        server.finish(&id, Duration::from_secs(30)).await["status"],
        "succeeded"
    );
}

/// A sweep of one five-bar point that takes a few seconds to compute.
fn slow_point_sweep() -> Value {
    json!({ "kind": "sweep",
            "base": { "model": { "type": "five_bar" }, "integrator": { "method": "rk4", "step": 1e-5 },
                      "time": { "transient": 0, "duration": 25 }, "sampling": { "count": 1000 } },
            "axes": [ { "param": "omega_rpm", "values": [1200, 900] } ] })
}

async fn a_dropped_portrait_request_stops_and_a_full_pool_says_so(backend: Backend) {
    let server = Server::start(backend, Options::default().arg("--max-request-tasks", "1")).await;
    let id = server.submit(&slow_point_sweep()).await;
    let job = server.finish(&id, Duration::from_secs(180)).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let pid = server.pid();
    let path = format!("/v1/jobs/{id}/portrait?point=0&max_points=100");
    // One request recomputes the point; the pool (one slot) is then full.
    let first = server.request(reqwest::Method::GET, &path).send();
    let sent = Instant::now();
    let first = tokio::spawn(first);
    // Time for it to reach the pool, even on a loaded machine.
    tokio::time::sleep(Duration::from_secs(1)).await;
    let busy = server.get(&format!("/v1/jobs/{id}/portrait?point=1")).await;
    assert!(busy.headers().contains_key("retry-after"));
    assert_problem(busy, 503, "server-busy").await;
    // The client of the first gives up: its computation stops.
    first.abort();
    let since_sent = sent.elapsed().as_secs_f64();
    tokio::time::sleep(Duration::from_secs(1)).await;
    let cpu = cpu_seconds(pid);
    tokio::time::sleep(Duration::from_secs(1)).await;
    let spent = cpu_seconds(pid) - cpu;
    assert!(
        spent < 0.3,
        "{spent} CPU seconds in the second after the drop"
    );
    let log = server.log_text();
    let cancelled = log
        .lines()
        .find(|l| l.contains("portrait recomputation cancelled"))
        .unwrap_or_else(|| panic!("no cancellation logged:\n{log}"));
    let after: f64 = cancelled
        .split("after_s=")
        .nth(1)
        .and_then(|s| s.split_whitespace().next())
        .and_then(|s| s.parse().ok())
        .expect("after_s");
    // It started after it was sent and stopped within a second of the drop.
    assert!(after < since_sent + 1.0, "{cancelled}");
    // The portrait is still there for a client that waits, and is then
    // kept: the second answer is the same.
    let full = server.get_json(&path).await;
    assert_eq!(full["total_points"], 1000);
    let again = server.get_json(&path).await;
    assert_eq!(full, again);
}

#[tokio::test]
async fn foreign_hosts_and_cross_site_posts_are_refused() {
    let server = Server::start(
        Backend::Sqlite,
        Options::default().arg("--allowed-host", "lab.example"),
    )
    .await;
    let port = address(&server)
        .rsplit(':')
        .next()
        .expect("port")
        .to_owned();
    let get =
        |host: &str| format!("GET /healthz HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n");
    let started = Instant::now();
    let (status, head, body) = exchange(
        &server,
        get("evil.example").as_bytes(),
        Duration::from_secs(5),
    );
    assert!(started.elapsed() < Duration::from_secs(1));
    assert_eq!(status, 421, "{head}");
    problem_of(status, &head, &body, "misdirected-request");
    let (status, head, body) = exchange(
        &server,
        get(&format!("evil.example:{port}")).as_bytes(),
        Duration::from_secs(5),
    );
    assert_eq!(status, 421);
    problem_of(status, &head, &body, "misdirected-request");
    for host in [
        format!("localhost:{port}"),
        format!("127.0.0.1:{port}"),
        format!("[::1]:{port}"),
        "LOCALHOST".to_owned(),
        "lab.example".to_owned(),
    ] {
        let (status, head, _) = exchange(&server, get(&host).as_bytes(), Duration::from_secs(5));
        assert_eq!(status, 200, "{host}: {head}");
    }
    // A cross-site form can POST without a preflight; such a POST is
    // refused, one that says it is JSON or sends a custom header is not.
    let id = server.submit(&crate::cancel::long_sweep()).await;
    let cancel = |headers: &str| {
        format!(
            "POST /v1/jobs/{id}/cancel HTTP/1.1\r\nHost: localhost\r\n{headers}Content-Length: 0\r\nConnection: close\r\n\r\n"
        )
    };
    for headers in [
        "",
        "Content-Type: text/plain\r\n",
        "Content-Type: application/x-www-form-urlencoded\r\n",
    ] {
        let (status, head, body) =
            exchange(&server, cancel(headers).as_bytes(), Duration::from_secs(5));
        assert_eq!(status, 403, "{headers:?}: {head}");
        problem_of(status, &head, &body, "cross-site-request");
    }
    assert_ne!(server.job(&id).await["status"], "cancelled");
    let (status, _, _) = exchange(
        &server,
        cancel("X-Requested-With: curl\r\n").as_bytes(),
        Duration::from_secs(5),
    );
    assert_eq!(status, 200);
    assert_eq!(server.job(&id).await["status"], "cancelled");
}

#[tokio::test]
async fn hyper_s_own_errors_are_problems_too() {
    let server = Server::start(Backend::Sqlite, Options::default()).await;
    let huge = format!(
        "GET /healthz HTTP/1.1\r\nHost: localhost\r\nX-Filler: {}\r\n\r\n",
        "a".repeat(80 * 1024)
    );
    let (status, head, body) = exchange(&server, huge.as_bytes(), Duration::from_secs(5));
    assert_eq!(status, 431, "{head}");
    problem_of(status, &head, &body, "headers-too-large");
    let (status, head, body) =
        exchange(&server, b"NOT HTTP AT ALL\r\n\r\n", Duration::from_secs(5));
    assert_eq!(status, 400, "{head}");
    problem_of(status, &head, &body, "bad-request");
    assert_eq!(server.get_json("/healthz").await["status"], "ok");
}

#[tokio::test]
async fn sha256sum_output_is_a_valid_token_file() {
    let db = Database::new(Backend::Sqlite).await;
    let file = db.dir.path().join("tokens");
    // What the README's `printf %s "$TOKEN" | sha256sum > tokens` writes.
    let digest = chaoslab_queue::digest::hex(&chaoslab_queue::digest::sha256(b"lab-token"));
    std::fs::write(&file, format!("{digest}  -\n")).expect("write");
    let server = Server::start_in(
        db.clone(),
        Options::default().arg("--tokens", file.to_str().expect("utf-8")),
    )
    .await;
    let ok = server
        .http
        .get(server.url("/v1/models"))
        .bearer_auth("lab-token")
        .send()
        .await
        .expect("sent");
    assert_eq!(ok.status(), 200);
}

async fn tables_and_plots_of_a_result_over_the_render_limit_are_refused(backend: Backend) {
    let server = Server::start(
        backend,
        Options::default().arg("--max-render-bytes", "1024"),
    )
    .await;
    let id = server.submit(&crate::jobs::tiny_logistic(3.9)).await;
    assert_eq!(
        server.finish(&id, Duration::from_secs(30)).await["status"],
        "succeeded"
    );
    let started = Instant::now();
    let csv = server
        .get(&format!("/v1/jobs/{id}/result?format=csv"))
        .await;
    assert_problem(csv, 422, "result-too-large").await;
    let plot = server.get(&format!("/v1/jobs/{id}/plot?format=svg")).await;
    assert_problem(plot, 422, "result-too-large").await;
    assert!(started.elapsed() < Duration::from_secs(1));
    // The JSON itself is still served, in full.
    let json: Value = server.get_json(&format!("/v1/jobs/{id}/result")).await;
    assert_eq!(json["kind"], "simulate");
}

crate::backends!(
    idle_connections_past_the_descriptor_limit_lock_nobody_out,
    a_thousand_event_streams_leave_room_for_every_other_request,
    sigterm_with_a_half_sent_request_exits_within_the_grace_and_requeues,
    uploads_cost_a_few_times_their_size_in_memory,
    a_full_memory_budget_and_a_slow_body_are_answered,
    a_dropped_portrait_request_stops_and_a_full_pool_says_so,
    tables_and_plots_of_a_result_over_the_render_limit_are_refused,
);
