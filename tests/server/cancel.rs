//! Cancellation reaches a running computation: the sweep stops, its worker
//! takes the next job, and the aborted attempt cannot complete the job.

use crate::jobs::tiny_logistic;
use crate::support::{Backend, Options, Server, assert_problem};
use serde_json::{Value, json};
use std::time::{Duration, Instant};

/// A sweep of about a minute on one worker (2 s per point, 30 points).
pub fn long_sweep() -> Value {
    json!({ "kind": "sweep",
            "base": { "model": { "type": "duffing" }, "integrator": { "method": "rk4", "step": 0.0628 },
                      "time": { "transient": 0, "duration": 2.4e6 }, "sampling": { "count": 2000 } },
            "axes": [ { "param": "F", "from": 0.3, "to": 0.6, "count": 30 } ] })
}

async fn cancelling_a_running_sweep_frees_its_worker_within_a_second(backend: Backend) {
    let server = Server::start(backend, Options::default().workers(1)).await;
    let sweep = server.submit(&long_sweep()).await;
    server
        .wait_for(&sweep, Duration::from_secs(30), |j| {
            j["status"] == "running"
        })
        .await;
    // Well inside the first point's integration.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let started = Instant::now();
    let response = server.cancel(&sweep).await;
    assert_eq!(response.status(), 200);
    let body: Value = response.json().await.expect("JSON");
    assert_eq!(body["status"], "cancelled");
    assert!(
        started.elapsed() < Duration::from_secs(1),
        "cancel took {:?}",
        started.elapsed()
    );
    assert_eq!(server.job(&sweep).await["status"], "cancelled");
    loop {
        if server.get_json("/healthz").await["running"] == 0 {
            break;
        }
        assert!(
            started.elapsed() < Duration::from_secs(1),
            "the worker was not freed within 1 s"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    // The freed worker runs the next job at once (the sweep had a minute left).
    let small = server.submit(&tiny_logistic(3.7)).await;
    let done = server.finish(&small, Duration::from_secs(10)).await;
    assert_eq!(done["status"], "succeeded");
    let cancelled = server.job(&sweep).await;
    assert_eq!(cancelled["status"], "cancelled");
    assert!(cancelled["progress"]["done"].as_i64().expect("done") < 30);
    assert_problem(
        server.get(&format!("/v1/jobs/{sweep}/result")).await,
        409,
        "no-result",
    )
    .await;
    let again = server.cancel(&sweep).await;
    assert_eq!(again.status(), 200, "cancelling twice is harmless");
}

async fn a_quick_job_runs_beside_a_sweep_that_fills_the_pool(backend: Backend) {
    // Two workers: the sweep spreads over both threads of its pool, and the
    // small job still runs at once on the other slot's pool.
    let server = Server::start(backend, Options::default().workers(2)).await;
    let sweep = server.submit(&long_sweep()).await;
    // A finished point: both threads are inside the sweep by now.
    server
        .wait_for(&sweep, Duration::from_secs(60), |j| {
            j["progress"]["done"].as_i64().is_some_and(|done| done >= 1)
        })
        .await;
    let small = server.submit(&tiny_logistic(3.7)).await;
    let done = server.finish(&small, Duration::from_secs(10)).await;
    assert_eq!(done["status"], "succeeded");
    let running = server.job(&sweep).await;
    assert_eq!(running["status"], "running");
    assert!(running["progress"]["done"].as_i64().expect("done") < 30);
    let response = server.cancel(&sweep).await;
    assert_eq!(response.status(), 200);
}

async fn a_cancelled_queued_job_never_runs(backend: Backend) {
    let server = Server::start(backend, Options::default().workers(1)).await;
    let blocker = server.submit(&long_sweep()).await;
    let queued = server.submit(&tiny_logistic(3.7)).await;
    server
        .wait_for(&blocker, Duration::from_secs(30), |j| {
            j["status"] == "running"
        })
        .await;
    let response = server.cancel(&queued).await;
    assert_eq!(response.status(), 200);
    server.cancel(&blocker).await;
    let next = server.submit(&tiny_logistic(3.8)).await;
    server.finish(&next, Duration::from_secs(10)).await;
    let job = server.job(&queued).await;
    assert_eq!(
        (job["status"].as_str(), job["attempts"].as_i64()),
        (Some("cancelled"), Some(0))
    );
    assert!(job["started_at"].is_null());
}

crate::backends!(
    cancelling_a_running_sweep_frees_its_worker_within_a_second,
    a_quick_job_runs_beside_a_sweep_that_fills_the_pool,
    a_cancelled_queued_job_never_runs,
);
