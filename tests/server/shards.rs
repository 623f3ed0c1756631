//! A spec's `shard_points` is a request the queue holds to its limits: a
//! 10,000-point sweep asked in shards of one point becomes a couple of
//! shards of a tenth of a second (`--min-shard-seconds`), or at most
//! `--max-shards-per-job` of them, and gives the bytes of `chaoslab run`
//! either way.

use crate::support::{Backend, Options, Server};
use crate::workers::run_on_threads;
use serde_json::json;
use std::time::Duration;

async fn shard_points_is_held_to_the_floor_and_the_cap(backend: Backend) {
    // Logistic points of microseconds each: 10,000 shards of one asked.
    let spec = json!({ "kind": "sweep",
        "base": { "model": { "type": "logistic" }, "time": { "transient": 10, "duration": 50 } },
        "axes": [ { "param": "r", "from": 3.0, "to": 4.0, "count": 10000 } ],
        "shard_points": 1 });
    let expected = run_on_threads(&spec, 2);
    let floored = Server::start(backend, Options::default()).await;
    let id = floored.submit(&spec).await;
    let job = floored.finish(&id, Duration::from_secs(60)).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let shards = job["shards"]["total"].as_i64().expect("shards");
    assert!((1..=2).contains(&shards), "{job}");
    assert!(floored.result_bytes(&id).await == expected);

    let capped = Server::start(
        backend,
        Options::default()
            .arg("--min-shard-seconds", "0")
            .arg("--max-shards-per-job", "7"),
    )
    .await;
    let id = capped.submit(&spec).await;
    let job = capped.finish(&id, Duration::from_secs(60)).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["shards"]["total"], 7, "{job}");
    assert!(capped.result_bytes(&id).await == expected);
}

crate::backends!(shard_points_is_held_to_the_floor_and_the_cap);
