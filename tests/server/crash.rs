//! Nothing is lost when the process dies: a sweep killed with SIGKILL half
//! way resumes on restart from its checkpoint, without recomputing saved
//! points, and ends with the bytes of an uninterrupted run; a server that
//! outlives the one that died takes its work over once the lease runs out;
//! a SIGTERM puts running work back in the queue without spending an
//! attempt. The first three keep the sweep in one shard (`shard_points`),
//! so they are about one attempt's checkpoint; the last kills a sweep cut
//! into shards, of which some are done, some half done, some not started.

use crate::support::{Backend, Options, Server, reference_result};
use serde_json::{Value, json};
use std::time::Duration;

/// 24 points of about half a second each, in one shard: they run four at
/// a time in SIMD lanes and finish in fours, so 12 could all be done
/// between two looks at the progress.
fn crash_sweep() -> Value {
    let mut spec = sharded_sweep();
    spec["axes"][0]["count"] = json!(24);
    spec["shard_points"] = json!(24);
    spec
}

/// The same 12 points, cut as the work model says. A point is about half a
/// second on a quiet core and two or three times that under the rest of
/// the suite: long enough to be killed half way, short enough that the
/// survivor finishes within the tests' minute on a busy machine.
fn sharded_sweep() -> Value {
    json!({ "kind": "sweep",
            "base": { "model": { "type": "duffing" }, "integrator": { "method": "rk4", "step": 0.0628 },
                      "time": { "transient": 0, "duration": 3.0e5 }, "sampling": { "count": 2000 } },
            "axes": [ { "param": "F", "from": 0.40, "to": 0.51, "count": 12 } ] })
}

fn short_leases(options: Options) -> Options {
    options
        .arg("--lease-seconds", "1.5")
        .arg("--heartbeat-seconds", "0.25")
}

async fn a_sweep_killed_half_way_resumes_where_it_was(backend: Backend) {
    let spec = crash_sweep();
    let reference = tokio::task::spawn_blocking({
        let spec = spec.clone();
        move || reference_result(&spec)
    });
    // The default 30 s lease: the restarted server, alone on the database,
    // must not wait for it.
    let mut first = Server::start(backend, Options::default().workers(2)).await;
    let id = first.submit(&spec).await;
    let seen = first
        .wait_for(&id, Duration::from_secs(60), |j| {
            j["progress"]["done"].as_i64().is_some_and(|d| d >= 3)
        })
        .await;
    first.kill();
    let done_before = seen["progress"]["done"].as_i64().expect("done");
    assert!(
        done_before < 24,
        "the sweep finished before the kill: make it longer"
    );

    let second = Server::start_in(first.db.clone(), Options::default().workers(2)).await;
    // Well under the lease (30 s): the orphan went back to the queue at
    // start-up and runs again at once. Finishing it may take longer on a
    // busy machine (the job threads run at nice 10).
    second
        .wait_for(&id, Duration::from_secs(15), |j| j["attempts"] == 2)
        .await;
    let job = second.finish(&id, Duration::from_secs(120)).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["attempts"], 2, "the killed attempt counts");
    let restored = job["checkpoint"]["points_restored"]
        .as_i64()
        .expect("restored");
    let computed = job["checkpoint"]["points_computed"]
        .as_i64()
        .expect("computed");
    assert!(
        restored >= done_before,
        "{restored} points restored, {done_before} were saved before the kill"
    );
    assert_eq!(restored + computed, 24, "no saved point was computed again");
    let got = second.result_bytes(&id).await;
    assert!(
        got == reference.await.expect("reference"),
        "the resumed sweep differs from an uninterrupted run"
    );
    assert!(
        second
            .log_text()
            .contains("left running by a server that stopped: requeued"),
        "{}",
        second.log_text()
    );
}

async fn a_server_beside_one_that_dies_takes_its_sweep_over(backend: Backend) {
    let spec = crash_sweep();
    let reference = tokio::task::spawn_blocking({
        let spec = spec.clone();
        move || reference_result(&spec)
    });
    let a = Server::start(backend, short_leases(Options::default().workers(1))).await;
    let b = Server::start_in(a.db.clone(), short_leases(Options::default().workers(1))).await;
    let id = a.submit(&spec).await;
    a.wait_for(&id, Duration::from_secs(60), |j| {
        j["progress"]["done"].as_i64().is_some_and(|d| d >= 2)
    })
    .await;
    // Either server may have claimed it; kill that one.
    let (mut dying, survivor) = if a.get_json("/healthz").await["running"] == 1 {
        (a, b)
    } else {
        (b, a)
    };
    dying.kill();
    let job = survivor.finish(&id, Duration::from_secs(60)).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["attempts"], 2, "the killed attempt counts");
    assert!(
        job["checkpoint"]["points_restored"]
            .as_i64()
            .expect("restored")
            >= 2
    );
    assert!(
        survivor.log_text().contains("lease expired: requeued"),
        "{}",
        survivor.log_text()
    );
    // The L grid (and every other byte) as `chaoslab run` prints it.
    assert!(
        survivor.result_bytes(&id).await == reference.await.expect("reference"),
        "the sweep finished by the survivor differs from an uninterrupted run"
    );
}

async fn sigterm_requeues_running_work_without_spending_an_attempt(backend: Backend) {
    let mut first = Server::start(backend, short_leases(Options::default().workers(1))).await;
    let id = first.submit(&crash_sweep()).await;
    first
        .wait_for(&id, Duration::from_secs(60), |j| {
            j["progress"]["done"].as_i64().is_some_and(|d| d >= 1)
        })
        .await;
    let status = first.terminate(Duration::from_secs(15));
    assert!(
        status.success(),
        "exit status {status:?}; log:\n{}",
        first.log_text()
    );
    assert!(
        first
            .log_text()
            .contains("job interrupted by shutdown: requeued"),
        "{}",
        first.log_text()
    );

    let second = Server::start_in(first.db.clone(), Options::default().workers(2)).await;
    let queued = second.job(&id).await;
    assert!(
        matches!(
            queued["status"].as_str(),
            Some("queued" | "running" | "succeeded")
        ),
        "{queued}"
    );
    let job = second.finish(&id, Duration::from_secs(90)).await;
    assert_eq!(job["status"], "succeeded");
    assert_eq!(job["attempts"], 1, "an interrupted attempt does not count");
    assert!(
        job["checkpoint"]["points_restored"]
            .as_i64()
            .expect("restored")
            >= 1
    );
}

async fn a_sweep_in_shards_killed_half_way_still_gives_the_bytes_of_one_run(backend: Backend) {
    let mut spec = sharded_sweep();
    spec["shard_points"] = json!(3);
    let reference = tokio::task::spawn_blocking({
        let spec = sharded_sweep();
        move || reference_result(&spec)
    });
    let mut first = Server::start(backend, Options::default().workers(2)).await;
    let id = first.submit(&spec).await;
    let seen = first
        .wait_for(&id, Duration::from_secs(60), |j| {
            j["progress"]["done"].as_i64().is_some_and(|d| d >= 4)
        })
        .await;
    first.kill();
    let done_before = seen["progress"]["done"].as_i64().expect("done");
    let shards_before = seen["shards"]["done"].as_i64().expect("shards done");
    assert_eq!(seen["shards"]["total"], 4);
    assert!(shards_before < 4, "the sweep finished before the kill");
    let second = Server::start_in(first.db.clone(), Options::default().workers(2)).await;
    let job = second.finish(&id, Duration::from_secs(120)).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(
        (
            job["shards"]["total"].as_i64(),
            job["shards"]["done"].as_i64()
        ),
        (Some(4), Some(4))
    );
    let restored = job["checkpoint"]["points_restored"]
        .as_i64()
        .expect("restored");
    let computed = job["checkpoint"]["points_computed"]
        .as_i64()
        .expect("computed");
    assert_eq!(
        restored + computed,
        12,
        "every point computed once by a shard's last attempt"
    );
    // Points saved before the kill: in the shards done then (3 each), or
    // restored by the next attempt of their shard, never computed again.
    assert!(
        3 * shards_before + restored >= done_before,
        "{restored} restored, {shards_before} shards done, {done_before} points saved before the kill"
    );
    assert!(
        second.result_bytes(&id).await == reference.await.expect("reference"),
        "a sweep in shards, killed and resumed, differs from an uninterrupted run"
    );
}

crate::backends!(
    a_sweep_in_shards_killed_half_way_still_gives_the_bytes_of_one_run,
    a_sweep_killed_half_way_resumes_where_it_was,
    a_server_beside_one_that_dies_takes_its_sweep_over,
    sigterm_requeues_running_work_without_spending_an_attempt,
);
