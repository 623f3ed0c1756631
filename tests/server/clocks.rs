//! Workers whose clocks are an hour off, under Debian's libfaketime (its
//! multi-threaded library preloaded, so every thread of the worker reads
//! the shifted time): leases are judged by the database's clock, so one an
//! hour behind keeps its live shard (its leases are not written already
//! expired), one an hour ahead takes no live shard of another (it does not
//! count them expired) and, stopped, keeps its own no longer than the
//! lease (its leases are not an hour too long). Without libfaketime the
//! test says it skipped and passes, except under CI=true, where it fails.

use crate::postgres::in_ci;
use crate::support::{Backend, Database, Options, Server, Worker};
use crate::workers::{run_on_threads, shards_of, task_rows, wait_fleet};
use serde_json::json;
use std::time::{Duration, Instant};

/// Short leases, so that a wrong judgement shows within seconds.
const LEASE: &[&str] = &["--lease-seconds", "2", "--heartbeat-seconds", "0.25"];

/// The multi-threaded libfaketime, wherever the architecture put it.
fn libfaketime() -> Option<String> {
    let lib = std::fs::read_dir("/usr/lib")
        .ok()?
        .flatten()
        .find_map(|d| {
            let path = d.path().join("faketime/libfaketimeMT.so.1");
            path.exists().then_some(path)
        })?;
    Some(lib.to_string_lossy().into_owned())
}

/// The time of a log's first line, as the process that wrote it saw it.
fn clock_of(log: &str) -> time::OffsetDateTime {
    let stamp = log.split_whitespace().next().expect("a log line");
    time::OffsetDateTime::parse(stamp, &time::format_description::well_known::Rfc3339)
        .expect("an RFC 3339 time")
}

/// `env LD_PRELOAD=... FAKETIME=OFFSET`: a prefix that runs the worker on
/// a clock `offset` from the machine's (`env` execs, so signals reach the
/// worker itself).
fn shifted(lib: &str, offset: &str) -> Vec<String> {
    vec![
        "env".into(),
        format!("LD_PRELOAD={lib}"),
        format!("FAKETIME={offset}"),
        // Instants (timers, timeouts) stay the machine's: only the wall
        // clock is off, as on a machine whose NTP is broken.
        "FAKETIME_DONT_FAKE_MONOTONIC=1".into(),
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn workers_an_hour_off_neither_take_a_live_shard_nor_keep_a_dead_one() {
    let Some(lib) = libfaketime() else {
        assert!(
            !in_ci(),
            "the clock test cannot run under CI=true: no libfaketime"
        );
        eprintln!("SKIPPED (clocks): no libfaketime (Debian's faketime package)");
        return;
    };
    if crate::postgres::Cluster::shared().is_none() {
        return;
    }
    let db = Database::new(Backend::Postgres).await;
    // One shard of 144 Duffing points, several seconds of work.
    let spec = json!({ "kind": "sweep",
        "base": { "model": { "type": "duffing" }, "integrator": { "method": "rk4", "step": 0.0628 },
                  "time": { "transient": 0, "duration": 5e4 }, "sampling": { "count": 2000 } },
        "axes": [ { "param": "F", "from": 0.40, "to": 0.51, "count": 144 } ],
        "shard_points": 144 });
    let expected = {
        let spec = spec.clone();
        tokio::task::spawn_blocking(move || run_on_threads(&spec, 2))
    };
    // The API node reaps with the machine's own clock.
    let api = Server::start_in(
        db.clone(),
        Options::default()
            .workers(0)
            .arg("--lease-seconds", "2")
            .arg("--heartbeat-seconds", "0.25"),
    )
    .await;
    let url = db.argument();
    let behind_prefix = shifted(&lib, "-1h");
    let behind_prefix: Vec<&str> = behind_prefix.iter().map(String::as_str).collect();
    let mut behind = Worker::start_on(&db, &url, "behind", LEASE, &behind_prefix).await;
    let off = clock_of(&behind.log_text()) - time::OffsetDateTime::now_utc();
    assert!(
        (off.whole_seconds() + 3600).abs() < 60,
        "libfaketime did not put the worker an hour behind ({off}):\n{}",
        behind.log_text()
    );
    let id = api.submit(&spec).await;
    wait_fleet(&api, Duration::from_secs(30), |w| {
        shards_of(w, "behind").iter().any(|(job, _, _)| *job == id)
    })
    .await;
    let ahead_prefix = shifted(&lib, "+1h");
    let ahead_prefix: Vec<&str> = ahead_prefix.iter().map(String::as_str).collect();
    let ahead = Worker::start_on(&db, &url, "ahead", LEASE, &ahead_prefix).await;

    // Two seconds of leases (eight heartbeats, each reaper's rounds): the
    // shard stays with its first attempt on the worker an hour behind.
    let watched = Instant::now();
    while watched.elapsed() < Duration::from_secs(2) {
        let tasks = task_rows(&db, &id).await;
        assert_eq!(tasks.len(), 1, "{tasks:?}");
        let (_, status, attempts, worker) = &tasks[0];
        if status == "done" {
            break;
        }
        assert_eq!(
            (status.as_str(), *attempts, worker.as_deref()),
            ("running", 1, Some("behind")),
            "a live shard was taken; logs:\n{}\n{}",
            behind.log_text(),
            ahead.log_text()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_ne!(
        task_rows(&db, &id).await[0].1,
        "done",
        "the shard ended before the watch did: make it longer"
    );

    // The shard goes to the worker an hour ahead; stopped there, it is
    // taken over once its lease has run out, not an hour later.
    behind.signal("-TERM");
    assert!(behind.wait(Duration::from_secs(30)).success());
    wait_fleet(&api, Duration::from_secs(10), |w| {
        shards_of(w, "ahead").iter().any(|(job, _, _)| *job == id)
    })
    .await;
    // The taker is up before the stop, so that its start-up is not
    // counted; it finds nothing to claim until the lease runs out.
    let _normal = Worker::start(&db, "normal", LEASE).await;
    ahead.signal("-STOP");
    let stopped = Instant::now();
    wait_fleet(&api, Duration::from_secs(15), |w| {
        shards_of(w, "normal").iter().any(|(job, _, _)| *job == id)
    })
    .await;
    let taken_over = stopped.elapsed();
    assert!(
        taken_over < Duration::from_secs(10),
        "the stopped worker's shard was held {taken_over:?}"
    );
    for worker in [&behind, &ahead] {
        assert!(
            worker.log_text().contains("clock is off the database's"),
            "a worker an hour off says nothing of it:\n{}",
            worker.log_text()
        );
    }
    let job = api.finish(&id, Duration::from_secs(180)).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert!(
        api.result_bytes(&id).await == expected.await.expect("reference"),
        "the sweep differs from chaoslab run"
    );
}
