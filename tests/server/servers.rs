//! Several servers on one database: every job runs exactly once whichever
//! server it was posted to; a cancel through one server stops the job on
//! the server running it within a second; a finished job deleted through
//! one server is gone from every other's cache at once. And the backend is
//! picked by the URL: a PostgreSQL URL stores the jobs there and writes
//! nothing beside the server, an unknown scheme is refused.

use crate::cancel::long_sweep;
use crate::jobs::tiny_logistic;
use crate::support::{Backend, Database, Options, Server, assert_problem};
use serde_json::Value;
use std::collections::HashSet;
use std::sync::Arc;
use std::time::{Duration, Instant};

const JOBS_EACH: usize = 150;

async fn three_servers_run_every_job_once_on_its_first_attempt(backend: Backend) {
    let db = Database::new(backend).await;
    let mut servers = Vec::new();
    for _ in 0..3 {
        servers.push(Arc::new(
            Server::start_in(db.clone(), Options::default().workers(1)).await,
        ));
    }
    let mut tasks = tokio::task::JoinSet::new();
    for (n, server) in servers.iter().enumerate() {
        for client in 0..4 {
            let server = server.clone();
            tasks.spawn(async move {
                let mut ids = Vec::new();
                for i in (client..JOBS_EACH).step_by(4) {
                    let r = 3.5 + 0.5 * (n * JOBS_EACH + i) as f64 / (3 * JOBS_EACH) as f64;
                    ids.push(server.submit(&tiny_logistic(r)).await);
                }
                ids
            });
        }
    }
    let mut ids = HashSet::new();
    while let Some(batch) = tasks.join_next().await {
        for id in batch.expect("client") {
            assert!(ids.insert(id), "an id was handed out twice");
        }
    }
    assert_eq!(ids.len(), 3 * JOBS_EACH);
    let deadline = Instant::now() + Duration::from_secs(120);
    let jobs = loop {
        let page = servers[0].get_json("/v1/jobs?page_size=1000").await;
        let jobs = page["jobs"].as_array().expect("jobs").clone();
        if jobs.iter().all(|j| j["status"] == "succeeded") {
            break jobs;
        }
        assert!(Instant::now() < deadline, "jobs still pending");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(jobs.len(), 3 * JOBS_EACH, "every job stored once");
    for job in &jobs {
        assert_eq!(job["attempts"], 1, "first attempt: {job}");
    }
    // Each completed once, and by one server: the logs add up.
    let deadline = Instant::now() + Duration::from_secs(10);
    let ran: Vec<usize> = loop {
        let ran: Vec<usize> = servers
            .iter()
            .map(|s| s.log_text().matches("job succeeded").count())
            .collect();
        if ran.iter().sum::<usize>() >= 3 * JOBS_EACH || Instant::now() > deadline {
            break ran;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert_eq!(ran.iter().sum::<usize>(), 3 * JOBS_EACH, "{ran:?}");
    assert!(
        ran.iter().filter(|&&n| n > 0).count() >= 2,
        "the servers shared the work: {ran:?}"
    );
}

async fn a_cancel_through_another_server_stops_the_job_within_a_second(backend: Backend) {
    let db = Database::new(backend).await;
    // PostgreSQL tells the running server at once, so the default
    // heartbeat (5 s) proves the notification; SQLite servers have no
    // channel, and the running attempt learns of it at its next
    // heartbeat, here every 0.25 s.
    let options = || match backend {
        Backend::Sqlite => Options::default()
            .workers(1)
            .arg("--heartbeat-seconds", "0.25")
            .arg("--lease-seconds", "3"),
        Backend::Postgres => Options::default().workers(1),
    };
    let a = Server::start_in(db.clone(), options()).await;
    let b = Server::start_in(db.clone(), options()).await;
    let sweep = a.submit(&long_sweep()).await;
    a.wait_for(&sweep, Duration::from_secs(30), |j| {
        j["status"] == "running"
    })
    .await;
    let (running, other) = if a.get_json("/healthz").await["running"] == 1 {
        (&a, &b)
    } else {
        (&b, &a)
    };
    assert_eq!(running.get_json("/healthz").await["running"], 1);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let started = Instant::now();
    let response = other.cancel(&sweep).await;
    assert_eq!(response.status(), 200);
    loop {
        if running.get_json("/healthz").await["running"] == 0 {
            break;
        }
        assert!(
            started.elapsed() < Duration::from_secs(1),
            "the running server still runs the cancelled job after {:?}\n{}",
            started.elapsed(),
            running.log_text()
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert_eq!(running.job(&sweep).await["status"], "cancelled");
    // The freed worker takes the next job.
    let next = running.submit(&tiny_logistic(3.7)).await;
    assert_eq!(
        running.finish(&next, Duration::from_secs(20)).await["status"],
        "succeeded"
    );
}

async fn each_servers_cache_follows_deletions_and_cancels_made_through_another(backend: Backend) {
    let db = Database::new(backend).await;
    let a = Server::start_in(db.clone(), Options::default().workers(1)).await;
    let b = Server::start_in(db.clone(), Options::default().workers(1)).await;
    let id = a.submit(&tiny_logistic(3.6)).await;
    a.finish(&id, Duration::from_secs(30)).await;
    // Read it often enough on A to be served from A's cache.
    for _ in 0..3 {
        assert_eq!(a.job(&id).await["status"], "succeeded");
    }
    let deleted = b
        .request(reqwest::Method::DELETE, &format!("/v1/jobs/{id}"))
        .send()
        .await
        .expect("sent");
    assert_eq!(deleted.status(), 204);
    // At once, not after some interval: the next read on A checks.
    assert_problem(a.get(&format!("/v1/jobs/{id}")).await, 404, "job-not-found").await;

    // A job A has read while unfinished, cancelled through B.
    let blocker = a.submit(&long_sweep()).await;
    let other_blocker = a.submit(&long_sweep()).await;
    let queued = a.submit(&tiny_logistic(3.9)).await;
    for server in [&a, &b] {
        let job = server.job(&queued).await;
        assert!(
            matches!(job["status"].as_str(), Some("queued" | "running")),
            "{job}"
        );
    }
    let cancelled: Value = b.cancel(&queued).await.json().await.expect("JSON");
    assert!(
        matches!(
            cancelled["status"].as_str(),
            Some("cancelled" | "succeeded")
        ),
        "{cancelled}"
    );
    assert_eq!(a.job(&queued).await["status"], cancelled["status"]);
    for id in [&blocker, &other_blocker] {
        assert_eq!(b.cancel(id).await.status(), 200);
        assert_eq!(a.job(id).await["status"], "cancelled");
    }
}

crate::backends!(
    three_servers_run_every_job_once_on_its_first_attempt,
    a_cancel_through_another_server_stops_the_job_within_a_second,
    each_servers_cache_follows_deletions_and_cancels_made_through_another,
);

/// `--database postgres://...`: the tables are in PostgreSQL and nothing
/// is written in the server's working directory.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_postgres_url_keeps_the_jobs_in_postgres_and_nothing_beside_the_server() {
    if crate::postgres::Cluster::shared().is_none() {
        return;
    }
    let db = Database::new(Backend::Postgres).await;
    let cwd = tempfile::tempdir().expect("tempdir");
    let server = Server::start_in(db.clone(), Options::default().cwd(cwd.path())).await;
    let id = server.submit(&tiny_logistic(3.7)).await;
    server.finish(&id, Duration::from_secs(30)).await;
    let leftovers: Vec<_> = std::fs::read_dir(cwd.path())
        .expect("cwd")
        .map(|e| e.expect("entry").file_name())
        .collect();
    assert!(
        leftovers.is_empty(),
        "written beside the server: {leftovers:?}"
    );
    use sqlx::Connection;
    let url = &db.postgres.as_ref().expect("PostgreSQL").url;
    let mut connection = sqlx::PgConnection::connect(url).await.expect("connects");
    let tables: Vec<String> = sqlx::query_scalar(
        "SELECT table_name::text FROM information_schema.tables WHERE table_schema = 'public' ORDER BY 1",
    )
    .fetch_all(&mut connection)
    .await
    .expect("tables");
    for table in ["counters", "jobs", "results", "servers", "sweep_points"] {
        assert!(
            tables.iter().any(|t| t == table),
            "{table} missing: {tables:?}"
        );
    }
    let (status, attempts): (String, i64) =
        sqlx::query_as("SELECT status, attempts FROM jobs WHERE id = $1")
            .bind(&id)
            .fetch_one(&mut connection)
            .await
            .expect("the job's row");
    assert_eq!((status.as_str(), attempts), ("succeeded", 1));
    let live: i64 = sqlx::query_scalar("SELECT count(*) FROM servers")
        .fetch_one(&mut connection)
        .await
        .expect("servers");
    assert_eq!(live, 1, "the running server has its row");
}

/// Any other scheme is refused with a message and exit status 2.
#[test]
fn an_unknown_database_scheme_exits_2_with_a_message() {
    let cwd = tempfile::tempdir().expect("tempdir");
    for url in ["mysql://root@localhost/jobs", "redis://127.0.0.1/0"] {
        let out = std::process::Command::new(crate::support::binary())
            .args(["serve", "--bind", "127.0.0.1:0", "--database", url])
            .current_dir(cwd.path())
            .output()
            .expect("runs");
        assert_eq!(out.status.code(), Some(2), "{url}");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            stderr.contains("unknown scheme") && stderr.contains("postgres://"),
            "{stderr}"
        );
        assert_eq!(std::fs::read_dir(cwd.path()).expect("cwd").count(), 0);
    }
}
