//! Many clients at once: every job is stored and run exactly once, and no
//! client ever sees a 5xx (such as a leaked "database is locked").

use crate::jobs::tiny_logistic;
use crate::support::{Backend, Options, Server};
use serde_json::Value;
use std::collections::HashSet;
use std::sync::Arc;
use std::time::Duration;

const JOBS: usize = 500;
const CLIENTS: usize = 32;

async fn five_hundred_jobs_from_thirty_two_clients_run_exactly_once(backend: Backend) {
    let server = Arc::new(Server::start(backend, Options::default().workers(2)).await);
    let mut tasks = tokio::task::JoinSet::new();
    for client in 0..CLIENTS {
        let server = server.clone();
        tasks.spawn(async move {
            let mut ids = Vec::new();
            for n in (client..JOBS).step_by(CLIENTS) {
                let spec = tiny_logistic(3.5 + 0.5 * n as f64 / JOBS as f64);
                let response = server.post_json("/v1/jobs", &spec).await;
                let status = response.status();
                let body: Value = response.json().await.expect("JSON");
                assert_eq!(status, 202, "job {n}: {body}");
                ids.push(body["id"].as_str().expect("id").to_owned());
                // Poll someone's job too, as real clients do.
                let poll = server.get(&format!("/v1/jobs/{}", ids[0])).await;
                assert!(poll.status().is_success(), "{}", poll.status());
            }
            ids
        });
    }
    let mut ids = HashSet::new();
    while let Some(batch) = tasks.join_next().await {
        for id in batch.expect("client task") {
            assert!(ids.insert(id), "an id was handed out twice");
        }
    }
    assert_eq!(ids.len(), JOBS);

    let deadline = std::time::Instant::now() + Duration::from_secs(120);
    let listed = loop {
        let page = server.get_json("/v1/jobs?page_size=1000").await;
        let jobs = page["jobs"].as_array().expect("jobs").clone();
        assert!(page["next_page_token"].is_null());
        if jobs.iter().all(|j| j["status"] == "succeeded") {
            break jobs;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "jobs still pending: {}",
            server.log_text()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(listed.len(), JOBS, "every job stored once");
    let listed_ids: HashSet<String> = listed
        .iter()
        .map(|j| j["id"].as_str().expect("id").to_owned())
        .collect();
    assert_eq!(listed_ids, ids);
    for job in &listed {
        assert_eq!(job["attempts"], 1, "run exactly once: {job}");
    }
    // The log is written by a background thread: give it a moment.
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    let log = loop {
        let log = server.log_text();
        if log.matches("job succeeded").count() >= JOBS || std::time::Instant::now() > deadline {
            break log;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert!(
        !log.contains("database is locked"),
        "lock errors in the log"
    );
    assert_eq!(
        log.matches("job succeeded").count(),
        JOBS,
        "each job completed once"
    );
}

crate::backends!(five_hundred_jobs_from_thirty_two_clients_run_exactly_once,);
