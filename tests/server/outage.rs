//! PostgreSQL restarted in the middle of a run: the servers reconnect by
//! themselves, every request meanwhile is answered (a 503 problem with
//! Retry-After while the database is away, never a 500, never a hang),
//! and every job of the run succeeds, each exactly once.
//!
//! And PostgreSQL that hangs (every process of it stopped, its sockets
//! open): requests get their 503 within `--database-timeout-seconds`, and
//! SIGTERM still ends `serve` and `worker` within their grace.
//!
//! The cluster is the test's own (`Cluster::private`): stopping the shared
//! one would pull the database from under every other test.

use crate::support::{Database, Options, Server};
use serde_json::{Value, json};
use sqlx::Connection;
use std::collections::HashSet;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

const JOBS: usize = 200;
const CLIENTS: usize = 10;
/// No request may take longer than this, outage or not.
const HANG: Duration = Duration::from_secs(10);

/// A simulation of some 50 ms, so that jobs are running when the database
/// goes.
fn job(n: usize) -> Value {
    json!({ "kind": "simulate", "model": { "type": "duffing", "F": 0.3 + 0.001 * n as f64 },
            "integrator": { "method": "rk4", "step": 0.0628 },
            "time": { "transient": 0, "duration": 3000.0 }, "sampling": { "count": 100 } })
}

/// What the clients saw.
#[derive(Default)]
struct Seen {
    unavailable: AtomicUsize,
    answered: AtomicUsize,
}

/// Sends a request until it gets a non-503 answer, checking every answer.
async fn send(
    seen: &Seen,
    request: impl Fn() -> reqwest::RequestBuilder,
) -> (reqwest::StatusCode, Value) {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let started = Instant::now();
        let response = tokio::time::timeout(HANG, request().send())
            .await
            .expect("no request hangs")
            .expect("the server answers");
        assert!(started.elapsed() < HANG);
        let status = response.status();
        assert!(
            !status.is_server_error() || status == 503,
            "{status} during the outage"
        );
        seen.answered.fetch_add(1, Ordering::Relaxed);
        if status == 503 {
            seen.unavailable.fetch_add(1, Ordering::Relaxed);
            let headers = response.headers().clone();
            assert_eq!(headers["content-type"], "application/problem+json");
            let retry: u64 = headers["retry-after"]
                .to_str()
                .expect("ASCII")
                .parse()
                .expect("seconds");
            let body: Value = response.json().await.expect("a problem");
            assert_eq!(body["status"], 503, "{body}");
            assert!(Instant::now() < deadline, "still 503 after two minutes");
            tokio::time::sleep(Duration::from_millis(200).min(Duration::from_secs(retry))).await;
            continue;
        }
        let body = if status == 204 {
            Value::Null
        } else {
            response.json().await.expect("JSON")
        };
        return (status, body);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restart_of_postgres_mid_run_loses_no_job_and_runs_none_twice() {
    let Some(cluster) = crate::postgres::Cluster::private() else {
        return;
    };
    let db = Database::on(&cluster).await;
    let options = || {
        Options::default()
            .workers(2)
            .arg("--database-timeout-seconds", "1")
    };
    let a = Arc::new(Server::start_in(db.clone(), options()).await);
    let b = Arc::new(Server::start_in(db.clone(), options()).await);
    let seen = Arc::new(Seen::default());
    let submitted = Arc::new(AtomicUsize::new(0));
    let mut clients = tokio::task::JoinSet::new();
    for client in 0..CLIENTS {
        let server = if client % 2 == 0 {
            a.clone()
        } else {
            b.clone()
        };
        let (seen, submitted) = (seen.clone(), submitted.clone());
        clients.spawn(async move {
            let mut ids = Vec::new();
            for n in (client..JOBS).step_by(CLIENTS) {
                let body = job(n).to_string();
                // The key makes a retried submission safe.
                let (status, job) = send(&seen, || {
                    server
                        .request(reqwest::Method::POST, "/v1/jobs")
                        .header("content-type", "application/json")
                        .header("idempotency-key", format!("outage-{n}"))
                        .body(body.clone())
                })
                .await;
                assert!(status == 202 || status == 200, "{status}: {job}");
                ids.push(job["id"].as_str().expect("id").to_owned());
                submitted.fetch_add(1, Ordering::Relaxed);
                // Poll a job as clients do, through the outage too.
                let (status, _) = send(&seen, || {
                    server.request(reqwest::Method::GET, &format!("/v1/jobs/{}", ids[0]))
                })
                .await;
                assert_eq!(status, 200);
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            ids
        });
    }
    // A third of the way in: the database goes away for two seconds.
    while submitted.load(Ordering::Relaxed) < JOBS / 3 {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    cluster.stop();
    tokio::time::sleep(Duration::from_secs(2)).await;
    cluster.start_again();
    let mut ids = HashSet::new();
    while let Some(batch) = clients.join_next().await {
        for id in batch.expect("client") {
            assert!(ids.insert(id), "one job per idempotency key");
        }
    }
    assert_eq!(ids.len(), JOBS);
    assert!(
        seen.unavailable.load(Ordering::Relaxed) > 0,
        "no request met the outage: restart earlier"
    );
    // Every job succeeds, on its first attempt.
    let deadline = Instant::now() + Duration::from_secs(180);
    for id in &ids {
        loop {
            let (_, job) = send(&seen, || {
                a.request(reqwest::Method::GET, &format!("/v1/jobs/{id}"))
            })
            .await;
            if job["status"] == "succeeded" {
                let about = |log: String| -> String {
                    log.lines()
                        .filter(|l| l.contains(id.as_str()))
                        .collect::<Vec<_>>()
                        .join("\n")
                };
                assert_eq!(
                    job["attempts"],
                    1,
                    "run once: {job}\nA:\n{}\nB:\n{}",
                    about(a.log_text()),
                    about(b.log_text())
                );
                break;
            }
            assert!(
                !matches!(job["status"].as_str(), Some("failed" | "cancelled")),
                "{job}\n{}\n{}",
                a.log_text(),
                b.log_text()
            );
            assert!(Instant::now() < deadline, "{job}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
    // Each completed by one server, once.
    let deadline = Instant::now() + Duration::from_secs(10);
    let completed = loop {
        let held = |log: String| {
            log.lines()
                .filter(|l| l.contains("job succeeded") && l.contains("held=true"))
                .count()
        };
        let n = held(a.log_text()) + held(b.log_text());
        if n >= JOBS || Instant::now() > deadline {
            break n;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert_eq!(completed, JOBS, "each job completed once");
    for server in [&a, &b] {
        let log = server.log_text();
        // Every 5xx response is logged as an error by the trace layer: the
        // 503s of the outage are expected, any other error line is not.
        let errors: Vec<&str> = log
            .lines()
            .filter(|l| l.contains(" ERROR ") && !l.contains("503 Service Unavailable"))
            .collect();
        assert!(
            errors.is_empty(),
            "errors in the log:\n{}",
            errors.join("\n")
        );
        assert!(
            !log.contains("held=false"),
            "a completion was fenced out:\n{log}"
        );
    }
    eprintln!(
        "outage: {} requests answered, {} of them 503",
        seen.answered.load(Ordering::Relaxed),
        seen.unavailable.load(Ordering::Relaxed)
    );
    drop((a, b, db));
}

/// Sends SIGCONT to the cluster when dropped, so that a failing test does
/// not leave it stopped.
struct Resume<'a>(&'a crate::postgres::Cluster);

impl Drop for Resume<'_> {
    fn drop(&mut self) {
        self.0.signal_all("-CONT");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hung_postgres_gets_503_within_the_timeout_and_shutdown_keeps_its_grace() {
    let Some(cluster) = crate::postgres::Cluster::private() else {
        return;
    };
    let db = Database::on(&cluster).await;
    let timeout = Duration::from_secs(2);
    let grace = Duration::from_secs(3);
    let flags = [
        "--database-timeout-seconds",
        "2",
        "--shutdown-grace-seconds",
        "3",
    ];
    let mut options = Options::default().workers(1);
    for pair in flags.chunks(2) {
        options = options.arg(pair[0], pair[1]);
    }
    let mut server = Server::start_in(db.clone(), options).await;
    let mut worker = crate::support::Worker::start(&db, "hung-database", &flags).await;
    let id = server.submit(&crate::cancel::long_sweep()).await;
    server
        .wait_for(&id, Duration::from_secs(30), |job| {
            job["status"] == "running"
        })
        .await;

    // Every process of the database stops where it is, sockets open.
    cluster.signal_all("-STOP");
    let _resume = Resume(&cluster);
    let client = reqwest::Client::builder()
        .timeout(Duration::from_secs(30))
        .build()
        .expect("client");
    for path in [
        "/healthz".to_owned(),
        "/v1/jobs".to_owned(),
        "/v1/workers".to_owned(),
        format!("/v1/jobs/{id}"),
    ] {
        let started = Instant::now();
        let response = client
            .get(server.url(&path))
            .send()
            .await
            .expect("answered");
        let took = started.elapsed();
        assert_eq!(response.status(), 503, "GET {path}");
        assert!(response.headers().contains_key("retry-after"), "GET {path}");
        let problem: Value = response.json().await.expect("a problem");
        assert_eq!(problem["status"], 503, "{problem}");
        assert!(
            took < timeout + Duration::from_millis(1500),
            "GET {path} took {took:?}"
        );
    }

    // SIGTERM: both leave within the grace and two seconds, the database
    // still stopped.
    let started = Instant::now();
    worker.signal("-TERM");
    let status = server.terminate(grace + Duration::from_secs(10));
    let server_took = started.elapsed();
    let worker_status = worker.wait(grace + Duration::from_secs(10));
    let worker_took = started.elapsed();
    assert!(status.success(), "serve: {status:?}\n{}", server.log_text());
    assert!(
        worker_status.success(),
        "worker: {worker_status:?}\n{}",
        worker.log_text()
    );
    assert!(
        server_took < grace + Duration::from_secs(2),
        "serve took {server_took:?}"
    );
    assert!(
        worker_took < grace + Duration::from_secs(2),
        "worker took {worker_took:?}"
    );
}

/// `url` with its user replaced by `user` (trust authentication: no
/// password).
fn as_user(url: &str, user: &str) -> String {
    let (scheme, rest) = url.split_once("://").expect("a URL");
    let (_, host) = rest.split_once('@').expect("a user in the URL");
    format!("{scheme}://{user}@{host}")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn started_before_postgres_serve_and_worker_wait_for_it_and_run_a_job() {
    let Some(cluster) = crate::postgres::Cluster::private() else {
        return;
    };
    let db = Database::on(&cluster).await;
    cluster.stop();
    let early = db.clone();
    let server =
        tokio::spawn(async move { Server::start_in(early, Options::default().workers(0)).await });
    let early = db.clone();
    let worker = tokio::spawn(async move {
        crate::support::Worker::start(&early, "before-the-database", &[]).await
    });
    tokio::time::sleep(Duration::from_secs(20)).await;
    assert!(
        !server.is_finished() && !worker.is_finished(),
        "both still waiting"
    );
    cluster.start_again();
    let server = tokio::time::timeout(Duration::from_secs(60), server)
        .await
        .expect("serve comes up")
        .expect("serve");
    let worker = tokio::time::timeout(Duration::from_secs(60), worker)
        .await
        .expect("the worker comes up")
        .expect("worker");
    let id = server.submit(&job(0)).await;
    let done = server.finish(&id, Duration::from_secs(60)).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    for log in [server.log_text(), worker.log_text()] {
        assert!(log.contains("cannot be reached yet"), "{log}");
        assert!(
            log.contains("Connection refused") || log.contains("connection refused"),
            "{log}"
        );
    }

    // A role out of connections (SQLSTATE 53300) is waited out the same way.
    let url = db.argument();
    let mut admin = sqlx::PgConnection::connect(&url).await.expect("admin");
    let name = url.rsplit('/').next().expect("a database name").to_owned();
    for statement in [
        "CREATE ROLE chaoslab_limited LOGIN CONNECTION LIMIT 0".to_owned(),
        format!("ALTER DATABASE \"{name}\" OWNER TO chaoslab_limited"),
        "GRANT ALL ON ALL TABLES IN SCHEMA public TO chaoslab_limited".to_owned(),
        "GRANT ALL ON ALL SEQUENCES IN SCHEMA public TO chaoslab_limited".to_owned(),
    ] {
        sqlx::query(sqlx::AssertSqlSafe(statement.clone()))
            .execute(&mut admin)
            .await
            .expect(&statement);
    }
    let limited = as_user(&url, "chaoslab_limited");
    let late = db.clone();
    let second = tokio::spawn(async move {
        crate::support::Worker::start_on(&late, &limited, "out-of-connections", &[], &[]).await
    });
    tokio::time::sleep(Duration::from_secs(3)).await;
    assert!(!second.is_finished(), "the worker waits");
    sqlx::query("ALTER ROLE chaoslab_limited CONNECTION LIMIT -1")
        .execute(&mut admin)
        .await
        .expect("the limit lifted");
    let second = tokio::time::timeout(Duration::from_secs(60), second)
        .await
        .expect("the second worker comes up")
        .expect("worker");
    assert!(
        second.log_text().contains("too many connections"),
        "{}",
        second.log_text()
    );
}
