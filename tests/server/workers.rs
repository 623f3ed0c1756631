//! `chaoslab worker` processes beside an API-only `chaoslab serve
//! --workers 0`, on one PostgreSQL database: a five-bar sweep, a swarm and
//! a sweep with indicators spread over three workers give the bytes of
//! `chaoslab run`, through a worker killed and another stopped past its
//! lease; SIGTERM hands a
//! worker's shard to another at once; a cancel reaches every shard within
//! a second; a panicking point fails the job with the point named; the
//! fleet is listed by `GET /v1/workers`. SQLite is refused.

use crate::support::{Backend, Database, Options, Server, Worker, binary};
use serde_json::{Value, json};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

/// A database on the harness's PostgreSQL, or `None` (said loudly, and
/// failed under CI=true, by the harness).
async fn postgres() -> Option<Arc<Database>> {
    crate::postgres::Cluster::shared()?;
    Some(Database::new(Backend::Postgres).await)
}

/// Short leases, so that the tests see them run out.
const LEASE: &[&str] = &["--lease-seconds", "2", "--heartbeat-seconds", "0.25"];

/// `chaoslab run --threads N -` on `spec`: the bytes a job's result must be.
pub fn run_on_threads(spec: &Value, threads: usize) -> Vec<u8> {
    use std::io::Write;
    let mut child = std::process::Command::new(binary())
        .args(["run", "--threads", &threads.to_string(), "-"])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("chaoslab run starts");
    child
        .stdin
        .take()
        .expect("stdin")
        .write_all(spec.to_string().as_bytes())
        .expect("spec written");
    let out = child.wait_with_output().expect("chaoslab run ends");
    assert!(out.status.success(), "chaoslab run failed");
    let mut bytes = out.stdout;
    while bytes.last() == Some(&b'\n') {
        bytes.pop();
    }
    bytes
}

fn reference(spec: &Value, threads: usize) -> tokio::task::JoinHandle<Vec<u8>> {
    let spec = spec.clone();
    tokio::task::spawn_blocking(move || run_on_threads(&spec, threads))
}

/// Polls `GET /v1/workers` until `done` holds.
pub async fn wait_fleet(
    server: &Server,
    timeout: Duration,
    done: impl Fn(&[Value]) -> bool,
) -> Vec<Value> {
    let deadline = Instant::now() + timeout;
    loop {
        let fleet = server.get_json("/v1/workers").await;
        let workers = fleet["workers"].as_array().expect("workers").clone();
        if done(&workers) {
            return workers;
        }
        assert!(
            Instant::now() < deadline,
            "the fleet never got there in {timeout:?}: {workers:?}"
        );
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
}

/// The shards a worker of the fleet runs now, as (job, shard, attempt).
pub fn shards_of(workers: &[Value], name: &str) -> Vec<(String, i64, i64)> {
    workers
        .iter()
        .filter(|w| w["name"] == name)
        .flat_map(|w| w["current_shards"].as_array().cloned().unwrap_or_default())
        .map(|s| {
            (
                s["job"].as_str().unwrap_or_default().to_owned(),
                s["shard"].as_i64().unwrap_or(-1),
                s["attempt"].as_i64().unwrap_or(-1),
            )
        })
        .collect()
}

/// 24 five-bar points of a few tenths of a second each, two per shard.
pub fn five_bar_sweep() -> Value {
    json!({ "kind": "sweep",
            "base": { "model": { "type": "five_bar", "total_length": 0.48 },
                      "integrator": { "method": "rk4", "step": 1e-5 },
                      "time": { "transient": 0.5, "duration": 2.0 }, "sampling": { "count": 1000 },
                      "portrait": { "x": "x4_dm", "y": "x4_dot" } },
            "axes": [ { "param": "omega_rpm", "from": 120, "to": 420, "count": 6 },
                      { "param": "l3", "values": [0.04, 0.08, 0.12, 0.151] } ],
            "shard_points": 2 })
}

/// The task rows of a job, straight from the database: (shard, status,
/// attempts, worker).
pub async fn task_rows(db: &Database, job: &str) -> Vec<(i64, String, i64, Option<String>)> {
    use sqlx::Connection;
    let url = &db.postgres.as_ref().expect("PostgreSQL").url;
    let mut connection = sqlx::PgConnection::connect(url).await.expect("connects");
    sqlx::query_as(
        "SELECT task, status, attempts, worker FROM tasks WHERE job_id = $1 ORDER BY task",
    )
    .bind(job)
    .fetch_all(&mut connection)
    .await
    .expect("tasks")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_workers_give_the_bytes_of_chaoslab_run_through_a_kill_and_a_stop() {
    let Some(db) = postgres().await else {
        return;
    };
    let spec = five_bar_sweep();
    let expected = reference(&spec, 2);
    let api = Server::start_in(db.clone(), Options::default().workers(0)).await;
    let mut w1 = Worker::start(&db, "w1", LEASE).await;
    let w2 = Worker::start(&db, "w2", LEASE).await;
    let w3 = Worker::start(&db, "w3", LEASE).await;
    let id = api.submit(&spec).await;
    // Every worker inside a shard of the sweep.
    let fleet = wait_fleet(&api, Duration::from_secs(60), |workers| {
        ["w1", "w2", "w3"].iter().all(|name| {
            shards_of(workers, name)
                .iter()
                .any(|(job, _, _)| *job == id)
        })
    })
    .await;
    for w in &fleet {
        for field in ["host", "last_heartbeat", "started_at"] {
            assert!(
                w[field].as_str().is_some_and(|s| !s.is_empty()),
                "{field}: {w}"
            );
        }
        assert_eq!(
            (w["role"].as_str(), w["threads"].as_i64()),
            (Some("worker"), Some(1))
        );
        assert!(w["pid"].as_i64().is_some_and(|p| p > 0), "{w}");
        assert!(w["points_done"].as_i64().is_some(), "{w}");
    }
    let stopped = shards_of(&fleet, "w2");
    w1.kill();
    w2.signal("-STOP");
    // Past w2's lease: its shard goes to w3, or back to the queue.
    tokio::time::sleep(Duration::from_millis(3500)).await;
    w2.signal("-CONT");
    let job = api.finish(&id, Duration::from_secs(180)).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert!(
        api.result_bytes(&id).await == expected.await.expect("reference"),
        "the L grid (and every byte) differs from chaoslab run"
    );
    assert_eq!(
        (
            job["shards"]["total"].as_i64(),
            job["shards"]["done"].as_i64()
        ),
        (Some(12), Some(12))
    );
    let by_worker = job["shards"]["workers"]
        .as_object()
        .expect("workers")
        .clone();
    assert_eq!(
        by_worker.values().filter_map(Value::as_i64).sum::<i64>(),
        12,
        "{by_worker:?}"
    );
    assert!(by_worker.contains_key("w3"), "{by_worker:?}");
    // The stopped attempt completed nothing: another attempt of its shard
    // did, and w2 said on waking that it lost it.
    let rows = task_rows(&db, &id).await;
    for (job_id, shard, attempt) in &stopped {
        assert_eq!(job_id, &id);
        let row = rows.iter().find(|r| r.0 == *shard).expect("its row");
        assert_eq!(row.1, "done");
        assert!(row.2 > *attempt, "shard {shard} was taken over: {row:?}");
    }
    let deadline = Instant::now() + Duration::from_secs(10);
    while !w2.log_text().contains("abandoning") {
        assert!(
            Instant::now() < deadline,
            "w2 never noticed:\n{}",
            w2.log_text()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    for (_, shard, attempt) in &stopped {
        let completed = format!("shard={shard} units=");
        assert!(
            !w2.log_text().lines().any(|l| l.contains("shard done")
                && l.contains(&completed)
                && l.contains(&format!("attempt={attempt}"))
                && !l.contains("no longer")),
            "w2 completed its stopped shard:\n{}",
            w2.log_text()
        );
    }
    drop(w3);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_swarm_and_a_sweep_with_indicators_across_workers_give_the_bytes_of_chaoslab_run() {
    let Some(db) = postgres().await else {
        return;
    };
    let spec = json!({
        "kind": "optimize",
        "base": { "model": { "type": "duffing" }, "integrator": { "method": "rk4", "step": 0.0628 },
                  "time": { "transient": 200, "duration": 300 }, "sampling": { "count": 1000 } },
        "parameters": [ { "param": "F", "min": 0.3, "max": 0.6 }, { "param": "w", "min": 0.9, "max": 1.3 } ],
        "goal": "maximize",
        "swarm": { "particles": 6, "iterations": 4, "seed": 5 },
        "shard_points": 2 });
    let expected = reference(&spec, 1);
    // Beside it, a sweep whose points carry every indicator: they travel
    // through the checkpoints and the gather as L does.
    let indicators = json!({
        "kind": "sweep",
        "base": { "model": { "type": "duffing" }, "integrator": { "method": "rk4", "step": 0.0628 },
                  "time": { "transient": 100, "duration": 200 }, "sampling": { "count": 500 },
                  "indicators": { "lyapunov": { "exponents": 2 }, "zero_one": {}, "permutation_entropy": {} } },
        "axes": [ { "param": "F", "from": 0.3, "to": 0.5, "count": 9 } ],
        "shard_points": 2 });
    let expected_indicators = reference(&indicators, 2);
    // Points of milliseconds, cut into shards of two on purpose: no floor
    // on a shard's work (the limits the API node stores with the jobs).
    let api = Server::start_in(
        db.clone(),
        Options::default()
            .workers(0)
            .arg("--min-shard-seconds", "0"),
    )
    .await;
    let _workers = [
        Worker::start(&db, "a", &[]).await,
        Worker::start(&db, "b", &[]).await,
        Worker::start(&db, "c", &["--threads", "2"]).await,
    ];
    let id = api.submit(&spec).await;
    let sweep = api.submit(&indicators).await;
    let job = api.finish(&id, Duration::from_secs(120)).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    // Three shards per generation, then the finish.
    assert_eq!(job["shards"]["total"], 13, "{job}");
    assert_eq!(job["progress"]["done"], 24);
    assert!(
        api.result_bytes(&id).await == expected.await.expect("reference"),
        "the swarm across workers differs from chaoslab run on one thread"
    );
    let job = api.finish(&sweep, Duration::from_secs(120)).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["shards"]["total"], 5, "{job}");
    let bytes = api.result_bytes(&sweep).await;
    assert!(String::from_utf8_lossy(&bytes).contains("permutation_entropy"));
    assert!(
        bytes == expected_indicators.await.expect("reference"),
        "the sweep with indicators across workers differs from chaoslab run"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_on_a_worker_hands_its_shard_over_within_two_seconds() {
    let Some(db) = postgres().await else {
        return;
    };
    // One shard of 144 points of about a twenty-fifth of a second each (on
    // a quiet core): SIGTERM lets the points in flight finish before the
    // release, so their length is part of the takeover's time. They run
    // in SIMD lanes, four at a time on the worker's one thread, so four
    // points are in flight and finish together, and under the rest of the
    // suite they take two or three times as long.
    let spec = json!({ "kind": "sweep",
        "base": { "model": { "type": "duffing" }, "integrator": { "method": "rk4", "step": 0.0628 },
                  "time": { "transient": 0, "duration": 2.5e4 }, "sampling": { "count": 2000 } },
        "axes": [ { "param": "F", "from": 0.40, "to": 0.51, "count": 144 } ],
        "shard_points": 144 });
    let expected = reference(&spec, 2);
    let api = Server::start_in(db.clone(), Options::default().workers(0)).await;
    // The default lease (30 s): a takeover within 2 s is the release.
    let mut a = Worker::start(&db, "a", &[]).await;
    let id = api.submit(&spec).await;
    let seen = api
        .wait_for(&id, Duration::from_secs(60), |j| {
            j["progress"]["done"].as_i64().is_some_and(|d| d >= 2)
        })
        .await;
    let _b = Worker::start(&db, "b", &[]).await;
    let before = wait_fleet(&api, Duration::from_secs(10), |w| {
        shards_of(w, "a").len() == 1 && w.iter().any(|w| w["name"] == "b")
    })
    .await;
    assert!(
        shards_of(&before, "b").is_empty(),
        "b has nothing to do yet"
    );
    let signalled = Instant::now();
    a.signal("-TERM");
    wait_fleet(&api, Duration::from_secs(2), |w| {
        shards_of(w, "b")
            .iter()
            .any(|(job, shard, _)| *job == id && *shard == 0)
    })
    .await;
    let took_over = signalled.elapsed();
    assert!(took_over < Duration::from_secs(2), "{took_over:?}");
    let status = a.wait(Duration::from_secs(30));
    assert!(status.success(), "exit {status:?}:\n{}", a.log_text());
    assert!(
        a.log_text()
            .contains("job interrupted by shutdown: requeued"),
        "{}",
        a.log_text()
    );
    let job = api.finish(&id, Duration::from_secs(120)).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(
        job["attempts"], 1,
        "a released shard's attempt does not count"
    );
    assert!(
        job["checkpoint"]["points_restored"]
            .as_i64()
            .expect("restored")
            >= seen["progress"]["done"].as_i64().expect("done"),
        "a's points were not computed again: {job}"
    );
    assert!(
        api.result_bytes(&id).await == expected.await.expect("reference"),
        "the handed-over sweep differs from chaoslab run"
    );
}

/// When the worker's log says it stopped the job's shard (its timestamps
/// are UTC RFC 3339).
fn cancelled_at(log: &str, job: &str) -> Option<SystemTime> {
    let line = log
        .lines()
        .find(|l| l.contains("shard cancelled") && l.contains(job))?;
    let stamp = line.split_whitespace().next()?;
    let parsed =
        time::OffsetDateTime::parse(stamp, &time::format_description::well_known::Rfc3339).ok()?;
    let nanos = u64::try_from(parsed.unix_timestamp_nanos()).ok()?;
    Some(SystemTime::UNIX_EPOCH + Duration::from_nanos(nanos))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cancel_reaches_every_shard_within_a_second() {
    let Some(db) = postgres().await else {
        return;
    };
    let mut spec = crate::cancel::long_sweep();
    spec["shard_points"] = json!(1);
    let api = Server::start_in(db.clone(), Options::default().workers(0)).await;
    // The default heartbeat (5 s): within a second is the notification.
    let workers = [
        Worker::start(&db, "a", &[]).await,
        Worker::start(&db, "b", &[]).await,
        Worker::start(&db, "c", &[]).await,
    ];
    let id = api.submit(&spec).await;
    wait_fleet(&api, Duration::from_secs(30), |w| {
        ["a", "b", "c"].iter().all(|n| !shards_of(w, n).is_empty())
    })
    .await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let cancelled = SystemTime::now();
    assert_eq!(api.cancel(&id).await.status(), 200);
    let deadline = Instant::now() + Duration::from_secs(5);
    for w in &workers {
        let at = loop {
            if let Some(at) = cancelled_at(&w.log_text(), &id) {
                break at;
            }
            assert!(
                Instant::now() < deadline,
                "{} never stopped:\n{}",
                w.name,
                w.log_text()
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        };
        let after = at.duration_since(cancelled).unwrap_or_default();
        assert!(
            after < Duration::from_secs(1),
            "{} stopped {after:?} after the cancel",
            w.name
        );
    }
    assert_eq!(api.job(&id).await["status"], "cancelled");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_point_that_panics_fails_the_job_with_the_point_named() {
    let Some(db) = postgres().await else {
        return;
    };
    let api = Server::start_in(db.clone(), Options::default().workers(0)).await;
    let _worker = Worker::start(&db, "p", &["--test-executor", "panic-at:5"]).await;
    let spec = json!({ "kind": "sweep",
        "base": { "model": { "type": "logistic" }, "time": { "transient": 100, "duration": 200 } },
        "axes": [ { "param": "r", "from": 3.5, "to": 4.0, "count": 8 } ],
        "shard_points": 4 });
    let id = api.submit(&spec).await;
    let job = api.finish(&id, Duration::from_secs(60)).await;
    assert_eq!(job["status"], "failed", "{job}");
    assert_eq!(job["attempts"], 1, "a failing point is not retried");
    let detail = job["error"]["detail"].as_str().expect("detail");
    assert!(
        detail.contains("sweep point 5 (r = ") && detail.contains("panicked"),
        "{job}"
    );
    assert_eq!(job["error"]["status"], 422);
}

/// A worker on SQLite is refused with the reason, exit status 2.
#[test]
fn chaoslab_worker_refuses_sqlite_with_the_reason() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("jobs.db");
    let out = std::process::Command::new(binary())
        .args(["worker", "--database"])
        .arg(&path)
        .output()
        .expect("runs");
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("postgres://")
            && stderr.contains("chaoslab serve")
            && stderr.contains("SQLite"),
        "{stderr}"
    );
    assert_eq!(std::fs::read_dir(dir.path()).expect("dir").count(), 0);
}

/// On SQLite the fleet is the servers on the file, with their shards.
async fn serve_lists_itself_among_the_workers(backend: Backend) {
    let server = Server::start(backend, Options::default().workers(1)).await;
    let id = server.submit(&crate::cancel::long_sweep()).await;
    let workers = wait_fleet(&server, Duration::from_secs(30), |w| {
        w.len() == 1 && !shards_of(w, w[0]["name"].as_str().unwrap_or_default()).is_empty()
    })
    .await;
    assert_eq!(workers[0]["role"], "serve");
    assert_eq!(workers[0]["current_shards"][0]["job"], id.as_str());
    assert_eq!(server.cancel(&id).await.status(), 200);
}

crate::backends!(serve_lists_itself_among_the_workers,);

/// A job's limits are the accepting server's, whichever process runs it:
/// an API node with `--max-job-steps 2e10` accepts a 1.5e10-step sweep, and
/// a worker on its default limits (1e10) runs it to the end rather than
/// failing it; a job past the raised limit is refused at submission, the
/// limit named. The worker's hidden sleeping executor stands in for the
/// points' 1.5e10 iterations (hours of CPU): the spec is parsed and
/// checked against the limits exactly as for a computed one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_on_its_defaults_runs_a_job_under_the_limits_that_accepted_it() {
    let Some(db) = postgres().await else {
        return;
    };
    let api = Server::start_in(
        db.clone(),
        Options::default().workers(0).arg("--max-job-steps", "2e10"),
    )
    .await;
    let _worker = Worker::start(&db, "defaults", &["--test-executor", "sleep:1"]).await;
    let sweep = |count: u64| {
        json!({ "kind": "sweep",
                "base": { "model": { "type": "logistic" },
                          "time": { "transient": 0, "duration": 5.0e7 },
                          "sampling": { "count": 1000 } },
                "axes": [ { "param": "r", "from": 3.5, "to": 4.0, "count": count } ],
                "shard_points": 50 })
    };
    // 300 points x 5e7 iterations = 1.5e10 steps, over the worker's own 1e10.
    let id = api.submit(&sweep(300)).await;
    let job = api.finish(&id, Duration::from_secs(60)).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["attempts"], 1, "{job}");
    // 500 points = 2.5e10 steps: refused by the API node, the limit named.
    let response = api.post_json("/v1/jobs", &sweep(500)).await;
    let problem = crate::support::assert_problem(response, 422, "invalid-spec").await;
    let reason = problem["errors"][0]["reason"].as_str().expect("reason");
    assert!(reason.contains("--max-job-steps 2e10"), "{reason}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_live_worker_of_a_name_is_refused_and_a_restarted_one_is_not() {
    let Some(db) = postgres().await else {
        return;
    };
    let mut first = Worker::start(&db, "twin", &[]).await;
    let out = std::process::Command::new(binary())
        .args([
            "worker",
            "--database",
            &db.argument(),
            "--name",
            "twin",
            "--threads",
            "1",
        ])
        .env("CHAOSLAB_LOG", "warn")
        .stdin(std::process::Stdio::null())
        .output()
        .expect("chaoslab worker runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("a live process named \"twin\" runs already"),
        "{stderr}"
    );
    // Killed, its row outlives it until its lease, but it holds no lock:
    // a worker restarted under the name starts at once.
    first.kill();
    let _again = Worker::start(&db, "twin", &[]).await;
}
