//! Each job kind end to end, against what `chaoslab run` prints; and the
//! resource's contract: links, validators, pagination, idempotency, reuse.

use crate::support::{Backend, Options, Server, assert_problem, reference_result};
use serde_json::{Value, json};
use std::collections::HashSet;
use std::time::Duration;

const LONG: Duration = Duration::from_secs(60);

pub fn duffing_simulate() -> Value {
    json!({ "kind": "simulate", "model": { "type": "duffing", "F": 0.5 },
            "time": { "transient": 20.0, "duration": 40.0 }, "sampling": { "every": 0.05 },
            "observables": ["t", "x", "y"], "portrait": { "x": "x", "y": "y" } })
}

pub fn logistic_sweep(count: u32) -> Value {
    json!({ "kind": "sweep", "base": { "model": { "type": "logistic" }, "time": { "transient": 100, "duration": 300 } },
            "axes": [ { "param": "r", "from": 3.5, "to": 4.0, "count": count } ],
            "bifurcation": { "observable": "x", "max_points": 20 } })
}

fn logistic_optimize() -> Value {
    json!({ "kind": "optimize", "base": { "model": { "type": "logistic" }, "time": { "transient": 100, "duration": 300 } },
            "parameters": [ { "param": "r", "min": 3.5, "max": 4.0 } ], "goal": "maximize",
            "swarm": { "particles": 4, "iterations": 3, "seed": 7 } })
}

fn analyze_points() -> Value {
    json!({ "kind": "analyze", "points": [[0.1, 0.2], [0.3, 0.5], [0.9, 0.1], [0.4, 0.45], [0.7, 0.8]] })
}

fn analyze_series() -> Value {
    let t: Vec<f64> = (0..400).map(|i| f64::from(i) * 0.05).collect();
    let x: Vec<f64> = t.iter().map(|s| (1.3 * s).sin()).collect();
    json!({ "kind": "analyze", "series": { "t": t, "x": x }, "scale": "unit" })
}

pub fn tiny_logistic(r: f64) -> Value {
    json!({ "kind": "simulate", "model": { "type": "logistic", "r": r }, "time": { "transient": 10, "duration": 50 } })
}

async fn every_kind_gives_what_chaoslab_run_prints(backend: Backend) {
    let server = Server::start(backend, Options::default()).await;
    let specs = [
        duffing_simulate(),
        logistic_sweep(6),
        logistic_optimize(),
        analyze_points(),
        analyze_series(),
    ];
    let mut ids = Vec::new();
    for spec in &specs {
        ids.push(server.submit(spec).await);
    }
    for (spec, id) in specs.iter().zip(&ids) {
        let job = server.finish(id, LONG).await;
        assert_eq!(job["status"], "succeeded", "{job}");
        assert_eq!(job["kind"], spec["kind"]);
        assert_eq!(job["attempts"], 1);
        assert_eq!(job["progress"]["done"], job["progress"]["total"]);
        assert_eq!(job["links"]["self"], format!("/v1/jobs/{id}"));
        assert_eq!(job["links"]["result"], format!("/v1/jobs/{id}/result"));
        assert_eq!(job["links"]["portrait"], format!("/v1/jobs/{id}/portrait"));
        assert_eq!(job["links"]["cancel"], format!("/v1/jobs/{id}/cancel"));
        assert!(job["spec_hash"].as_str().is_some_and(|h| h.len() == 64));
        assert!(
            job["timing"]["wall_time_seconds"]
                .as_f64()
                .is_some_and(|t| t >= 0.0),
            "{job}"
        );
        assert!(
            job["finished_at"]
                .as_str()
                .is_some_and(|t| t.ends_with('Z'))
        );
        assert!(job["error"].is_null());
        let expected = reference_result(spec);
        let got = server.result_bytes(id).await;
        assert!(
            got == expected,
            "{} result differs from chaoslab run's ({} vs {} bytes)",
            spec["kind"],
            got.len(),
            expected.len()
        );
    }
    let sweep = server.job(&ids[1]).await;
    assert_eq!(
        sweep["checkpoint"],
        json!({ "points_restored": 0, "points_computed": 6 })
    );
    assert!(server.job(&ids[0]).await["checkpoint"].is_null());
}

async fn portraits_are_served_and_decimated(backend: Backend) {
    let server = Server::start(backend, Options::default()).await;
    let simulate = server.submit(&duffing_simulate()).await;
    let sweep = server.submit(&logistic_sweep(5)).await;
    let optimize = server.submit(&logistic_optimize()).await;
    let points = server.submit(&analyze_points()).await;
    let series = server.submit(&analyze_series()).await;
    for id in [&simulate, &sweep, &optimize, &points, &series] {
        assert_eq!(server.finish(id, LONG).await["status"], "succeeded");
    }
    let result: Value =
        serde_json::from_slice(&server.result_bytes(&simulate).await).expect("JSON");
    let full = server
        .get_json(&format!("/v1/jobs/{simulate}/portrait"))
        .await;
    assert_eq!(full["points"], result["portrait"]["points"]);
    assert_eq!(full["axes"], json!(["x", "y"]));
    assert_eq!(full["stride"], 1);
    let n = full["points"].as_array().expect("points").len();
    assert_eq!(full["total_points"], n);
    let decimated = server
        .get_json(&format!("/v1/jobs/{simulate}/portrait?max_points=100"))
        .await;
    let stride = n.div_ceil(100);
    assert_eq!(decimated["stride"], stride);
    let kept = decimated["points"].as_array().expect("points");
    assert!(kept.len() <= 100 && kept.len() == n.div_ceil(stride));
    for (i, p) in kept.iter().enumerate() {
        assert_eq!(p, &full["points"][i * stride]);
    }
    assert_eq!(
        server
            .get_json(&format!("/v1/jobs/{simulate}/portrait?max_points=100"))
            .await,
        decimated,
        "deterministic"
    );

    let best: Value = serde_json::from_slice(&server.result_bytes(&optimize).await).expect("JSON");
    assert_eq!(
        server
            .get_json(&format!("/v1/jobs/{optimize}/portrait"))
            .await["points"],
        best["best"]["portrait"]["points"]
    );
    let scored = server
        .get_json(&format!("/v1/jobs/{series}/portrait"))
        .await;
    assert_eq!(scored["axes"], json!(["x", "x_dot"]));
    assert_problem(
        server.get(&format!("/v1/jobs/{points}/portrait")).await,
        409,
        "no-portrait",
    )
    .await;

    // A sweep point's portrait is the one the sweep scored: the same
    // simulation written by hand.
    assert_problem(
        server.get(&format!("/v1/jobs/{sweep}/portrait")).await,
        409,
        "no-portrait",
    )
    .await;
    let point = server
        .get_json(&format!("/v1/jobs/{sweep}/portrait?point=2"))
        .await;
    assert_eq!(point["point"], 2);
    let by_hand = json!({ "kind": "simulate", "model": { "type": "logistic", "r": 3.75 }, "time": { "transient": 100, "duration": 300 }, "observables": ["x"] });
    let by_hand: Value = serde_json::from_slice(&reference_result(&by_hand)).expect("JSON");
    assert_eq!(point["points"], by_hand["portrait"]["points"]);
    let sweep_result: Value =
        serde_json::from_slice(&server.result_bytes(&sweep).await).expect("JSON");
    assert_eq!(
        sweep_result["points"][2]["uniformity"],
        by_hand["uniformity"]
    );
    assert_problem(
        server
            .get(&format!("/v1/jobs/{sweep}/portrait?point=5"))
            .await,
        400,
        "bad-request",
    )
    .await;
    assert_problem(
        server
            .get(&format!("/v1/jobs/{simulate}/portrait?point=0"))
            .await,
        400,
        "bad-request",
    )
    .await;
    assert_problem(
        server
            .get(&format!("/v1/jobs/{simulate}/portrait?max_points=0"))
            .await,
        400,
        "bad-request",
    )
    .await;
}

async fn submissions_carry_location_etags_and_retry_after(backend: Backend) {
    // One worker, busy with a sweep, so the next job stays queued.
    let server = Server::start(backend, Options::default().workers(1)).await;
    let blocker = server.submit(&crate::cancel::long_sweep()).await;
    let response = server.post_json("/v1/jobs", &tiny_logistic(3.7)).await;
    assert_eq!(response.status(), 202);
    let location = response.headers()["location"]
        .to_str()
        .expect("ascii")
        .to_owned();
    let body: Value = response.json().await.expect("JSON");
    let id = body["id"].as_str().expect("id").to_owned();
    assert_eq!(location, format!("/v1/jobs/{id}"));
    assert_eq!(body["status"], "queued");
    assert_eq!(body["attempts"], 0);
    assert!(
        body["started_at"].is_null() && body["finished_at"].is_null() && body["timing"].is_null()
    );

    let queued = server.get(&location).await;
    assert_eq!(queued.headers()["retry-after"], "2");
    let etag = queued.headers()["etag"].clone();
    let again = server
        .request(reqwest::Method::GET, &location)
        .header("if-none-match", etag.clone())
        .send()
        .await
        .expect("sent");
    assert_eq!(again.status(), 304);
    assert_eq!(again.headers()["etag"], etag);
    let running = server
        .wait_for(&blocker, LONG, |j| j["status"] == "running")
        .await;
    assert_eq!(running["attempts"], 1);
    assert_eq!(
        server.get(&format!("/v1/jobs/{blocker}")).await.headers()["retry-after"],
        "1"
    );
    assert_problem(
        server.get(&format!("/v1/jobs/{id}/result")).await,
        409,
        "job-not-finished",
    )
    .await;
    assert_problem(
        server.get(&format!("/v1/jobs/{blocker}/result")).await,
        409,
        "job-not-finished",
    )
    .await;
    server.cancel(&blocker).await;

    let done = server.finish(&id, LONG).await;
    assert_eq!(done["status"], "succeeded");
    let finished = server.get(&location).await;
    assert!(finished.headers().get("retry-after").is_none());
    assert_ne!(
        finished.headers()["etag"],
        etag,
        "the representation changed"
    );
    let result = server.get(&format!("/v1/jobs/{id}/result")).await;
    let result_etag = result.headers()["etag"].clone();
    assert_eq!(result.headers()["content-type"], "application/json");
    let cached = server
        .request(reqwest::Method::GET, &format!("/v1/jobs/{id}/result"))
        .header("if-none-match", result_etag)
        .send()
        .await
        .expect("sent");
    assert_eq!(cached.status(), 304);
    assert!(cached.bytes().await.expect("body").is_empty());
}

async fn idempotency_keys_and_reuse_of_identical_specs(backend: Backend) {
    let server = Server::start(backend, Options::default()).await;
    let spec = tiny_logistic(3.9);
    let post = |key: &'static str, body: Value| {
        let request = server
            .request(reqwest::Method::POST, "/v1/jobs")
            .header("content-type", "application/json")
            .header("idempotency-key", key)
            .body(body.to_string());
        async move { request.send().await.expect("sent") }
    };
    let first = post("batch-1", spec.clone()).await;
    assert_eq!(first.status(), 202);
    let first: Value = first.json().await.expect("JSON");
    let replay = post("batch-1", spec.clone()).await;
    assert_eq!(replay.status(), 200);
    assert!(replay.headers().contains_key("location"));
    let replay: Value = replay.json().await.expect("JSON");
    assert_eq!(replay["id"], first["id"]);
    assert_problem(
        post("batch-1", tiny_logistic(3.8)).await,
        422,
        "idempotency-key-reused",
    )
    .await;

    let id = first["id"].as_str().expect("id");
    server.finish(id, LONG).await;
    // The same spec with its keys in another order has the same hash.
    let reordered = r#"{"time":{"duration":50,"transient":10},"model":{"r":3.9,"type":"logistic"},"kind":"simulate"}"#;
    let reused = server
        .request(reqwest::Method::POST, "/v1/jobs?reuse=true")
        .header("content-type", "application/json")
        .body(reordered)
        .send()
        .await
        .expect("sent");
    assert_eq!(reused.status(), 200);
    let reused: Value = reused.json().await.expect("JSON");
    assert_eq!(reused["id"], first["id"]);
    assert_eq!(reused["status"], "succeeded");
    // Without reuse an identical spec is a new job with the same hash.
    let fresh = server.submit(&spec).await;
    assert_ne!(fresh, id);
    let hash = first["spec_hash"].as_str().expect("hash");
    let same = server.get_json(&format!("/v1/jobs?spec_hash={hash}")).await;
    let listed: HashSet<&str> = same["jobs"]
        .as_array()
        .expect("jobs")
        .iter()
        .filter_map(|j| j["id"].as_str())
        .collect();
    assert_eq!(listed, HashSet::from([id, fresh.as_str()]));
}

async fn pages_are_stable_under_inserts_and_filter(backend: Backend) {
    let server = Server::start(backend, Options::default().workers(1)).await;
    let mut older = Vec::new();
    for i in 0..7 {
        older.push(
            server
                .submit(&tiny_logistic(3.6 + 0.01 * f64::from(i)))
                .await,
        );
    }
    let sweep = server.submit(&logistic_sweep(3)).await;
    let first = server.get_json("/v1/jobs?page_size=3").await;
    let mut seen: Vec<String> = first["jobs"]
        .as_array()
        .expect("jobs")
        .iter()
        .map(|j| j["id"].as_str().expect("id").to_owned())
        .collect();
    assert_eq!(seen[0], sweep, "newest first");
    let mut token = first["next_page_token"].as_str().map(str::to_owned);
    // New jobs arrive while the client pages: they must not shift pages.
    for i in 0..3 {
        server
            .submit(&tiny_logistic(3.8 + 0.01 * f64::from(i)))
            .await;
    }
    while let Some(t) = token {
        let page = server
            .get_json(&format!("/v1/jobs?page_size=3&page_token={t}"))
            .await;
        seen.extend(
            page["jobs"]
                .as_array()
                .expect("jobs")
                .iter()
                .map(|j| j["id"].as_str().expect("id").to_owned()),
        );
        token = page["next_page_token"].as_str().map(str::to_owned);
    }
    let mut expected = vec![sweep.clone()];
    expected.extend(older.iter().rev().cloned());
    assert_eq!(seen, expected);

    // The queue is not first in, first out (a worker claims ahead and
    // shards interleave): wait for each job this test counts below.
    server.finish(&sweep, LONG).await;
    for id in &older {
        server.finish(id, LONG).await;
    }
    let sweeps = server.get_json("/v1/jobs?kind=sweep").await;
    assert_eq!(sweeps["jobs"].as_array().expect("jobs").len(), 1);
    assert!(sweeps["next_page_token"].is_null());
    let succeeded = server
        .get_json("/v1/jobs?status=succeeded&page_size=1000")
        .await;
    assert!(
        succeeded["jobs"]
            .as_array()
            .expect("jobs")
            .iter()
            .all(|j| j["status"] == "succeeded")
    );
    assert!(succeeded["jobs"].as_array().expect("jobs").len() >= 8);
}

async fn finished_jobs_can_be_deleted_and_running_ones_cannot(backend: Backend) {
    let server = Server::start(backend, Options::default().workers(1)).await;
    let blocker = server.submit(&crate::cancel::long_sweep()).await;
    server
        .wait_for(&blocker, LONG, |j| j["status"] == "running")
        .await;
    let delete = |id: String| {
        server
            .request(reqwest::Method::DELETE, &format!("/v1/jobs/{id}"))
            .send()
    };
    assert_problem(
        delete(blocker.clone()).await.expect("sent"),
        409,
        "job-not-finished",
    )
    .await;
    let cancelled = server.cancel(&blocker).await;
    assert_eq!(cancelled.status(), 200);
    let id = server.submit(&tiny_logistic(3.7)).await;
    server.finish(&id, LONG).await;
    assert_eq!(delete(id.clone()).await.expect("sent").status(), 204);
    assert_problem(
        server.get(&format!("/v1/jobs/{id}")).await,
        404,
        "job-not-found",
    )
    .await;
    assert_problem(
        server.get(&format!("/v1/jobs/{id}/result")).await,
        404,
        "job-not-found",
    )
    .await;
    assert_problem(delete(id).await.expect("sent"), 404, "job-not-found").await;
    assert_eq!(
        delete(blocker).await.expect("sent").status(),
        204,
        "a cancelled job is finished"
    );
}

async fn models_and_health(backend: Backend) {
    let server = Server::start(backend, Options::default().workers(3)).await;
    let models = server.get_json("/v1/models").await;
    let names: Vec<&str> = models["models"]
        .as_array()
        .expect("models")
        .iter()
        .filter_map(|m| m["type"].as_str())
        .collect();
    assert_eq!(
        names,
        ["five_bar", "duffing", "logistic", "henon", "lorenz"]
    );
    let duffing = &models["models"][1];
    assert!(
        duffing["parameters"]
            .as_array()
            .expect("parameters")
            .iter()
            .any(|p| p["name"] == "F")
    );
    let health = server.get_json("/healthz").await;
    assert_eq!(
        health,
        json!({ "status": "ok", "workers": 3, "running": 0 })
    );
}

async fn large_results_are_stored_compressed_and_sent_gzip_when_accepted(backend: Backend) {
    use std::io::Read;
    let server = Server::start(backend, Options::default()).await;
    // Some 4 000 samples of three series and the portrait: a few hundred KiB.
    let spec = json!({ "kind": "simulate", "model": { "type": "duffing" },
                       "time": { "transient": 0.0, "duration": 250.0 }, "sampling": { "count": 4000 },
                       "observables": ["t", "x", "y"] });
    let id = server.submit(&spec).await;
    assert_eq!(server.finish(&id, LONG).await["status"], "succeeded");
    let plain = server.result_bytes(&id).await;
    assert!(
        plain.len() > 64 * 1024,
        "{} bytes: not a large result",
        plain.len()
    );
    let path = format!("/v1/jobs/{id}/result");
    let gzip = server
        .request(reqwest::Method::GET, &path)
        .header("accept-encoding", "gzip")
        .send()
        .await
        .expect("sent");
    assert_eq!(gzip.status(), 200);
    assert_eq!(gzip.headers()["content-encoding"], "gzip");
    let etag = gzip.headers()["etag"].clone();
    let compressed = gzip.bytes().await.expect("body");
    assert!(
        compressed.len() < plain.len() / 2,
        "{} of {} bytes",
        compressed.len(),
        plain.len()
    );
    let mut inflated = Vec::new();
    flate2::read::GzDecoder::new(&compressed[..])
        .read_to_end(&mut inflated)
        .expect("gzip");
    assert!(
        inflated == plain,
        "the gzip representation holds the same bytes"
    );
    let cached = server
        .request(reqwest::Method::GET, &path)
        .header("accept-encoding", "gzip")
        .header("if-none-match", etag.clone())
        .send()
        .await
        .expect("sent");
    assert_eq!(cached.status(), 304);
    let identity = server
        .request(reqwest::Method::GET, &path)
        .header("if-none-match", etag)
        .send()
        .await
        .expect("sent");
    assert_eq!(
        identity.status(),
        200,
        "the identity representation has its own ETag"
    );
}

/// Jobs with every chaos indicator, one of each kind.
fn indicator_specs() -> Vec<Value> {
    let t: Vec<f64> = (0..600).map(|i| f64::from(i) * 0.05).collect();
    let x: Vec<f64> = t.iter().map(|s| (1.3 * s).sin()).collect();
    vec![
        json!({ "kind": "simulate", "model": { "type": "henon" },
                "time": { "transient": 100, "duration": 3000 },
                "indicators": { "lyapunov": { "exponents": 2 }, "zero_one": { "c_count": 30 },
                                "permutation_entropy": { "observable": "y", "order": 4 } } }),
        json!({ "kind": "simulate", "model": { "type": "lorenz" },
                "integrator": { "method": "dopri5", "rtol": 1e-8, "atol": 1e-8 },
                "time": { "transient": 10, "duration": 40 }, "sampling": { "count": 1000 },
                "indicators": { "lyapunov": { "exponents": 3 } } }),
        json!({ "kind": "sweep",
                "base": { "model": { "type": "logistic" }, "time": { "transient": 200, "duration": 800 },
                          "indicators": { "lyapunov": {}, "zero_one": { "c_count": 20 } } },
                "axes": [ { "param": "r", "from": 3.5, "to": 4.0, "count": 6 } ],
                "bifurcation": { "observable": "x", "max_points": 20 } }),
        json!({ "kind": "optimize",
                "base": { "model": { "type": "duffing" }, "time": { "transient": 50.0, "duration": 100.0 },
                          "indicators": { "lyapunov": { "exponents": 2 } } },
                "parameters": [ { "param": "F", "min": 0.4, "max": 0.6 } ], "goal": "maximize",
                "objective": { "indicator": "lyapunov" },
                "swarm": { "particles": 3, "iterations": 2, "seed": 4 } }),
        json!({ "kind": "analyze", "series": { "t": t, "x": x },
                "indicators": { "zero_one": {}, "permutation_entropy": { "observable": "x_dot", "order": 3 } } }),
    ]
}

async fn indicators_come_out_of_the_server_as_out_of_chaoslab_run(backend: Backend) {
    let server = Server::start(backend, Options::default()).await;
    let specs = indicator_specs();
    let mut ids = Vec::new();
    for spec in &specs {
        ids.push(server.submit(spec).await);
    }
    for (spec, id) in specs.iter().zip(&ids) {
        let job = server.finish(id, LONG).await;
        assert_eq!(job["status"], "succeeded", "{job}");
        let got = server.result_bytes(id).await;
        assert!(
            got == reference_result(spec),
            "{} with indicators differs from chaoslab run's",
            spec["kind"]
        );
        let result: Value = serde_json::from_slice(&got).expect("JSON");
        let indicators = match spec["kind"].as_str() {
            Some("optimize") => &result["best"]["indicators"],
            _ => &result["indicators"],
        };
        assert!(indicators.is_object(), "{}: {result}", spec["kind"]);
    }
    // The Henon simulation: the sum of its exponents is ln b.
    let henon: Value = serde_json::from_slice(&server.result_bytes(&ids[0]).await).expect("JSON");
    let e = &henon["indicators"]["lyapunov"]["exponents"];
    let sum = e[0].as_f64().expect("l1") + e[1].as_f64().expect("l2");
    assert!((sum - 0.3f64.ln()).abs() < 1e-6, "{e}");
    // The sweep's figure of L beside the indicators, and its CSV columns.
    let sweep = &ids[2];
    let plot = server
        .get(&format!("/v1/jobs/{sweep}/plot?kind=indicators&format=png"))
        .await;
    assert_eq!(plot.status(), 200);
    assert_eq!(plot.headers()["content-type"], "image/png");
    let svg = server
        .get(&format!("/v1/jobs/{sweep}/plot?kind=indicators&format=svg"))
        .await
        .text()
        .await
        .expect("svg");
    assert_eq!(
        svg.matches("class=\"lyap\"").count(),
        6,
        "one marker per point"
    );
    let csv = server
        .get(&format!("/v1/jobs/{sweep}/result?format=csv&table=grid"))
        .await
        .text()
        .await
        .expect("csv");
    assert!(
        csv.starts_with("r (1),L,lambda_1 (1/iteration),K,points,status"),
        "{csv}"
    );
    // A point's portrait is recomputed without the indicators, and is the
    // one the same sweep without them gives: tangents never move the
    // trajectory.
    let mut bare = specs[2].clone();
    bare["base"]
        .as_object_mut()
        .expect("base")
        .remove("indicators");
    let bare = server.submit(&bare).await;
    assert_eq!(server.finish(&bare, LONG).await["status"], "succeeded");
    for point in [0, 3, 5] {
        let with = server
            .get_json(&format!("/v1/jobs/{sweep}/portrait?point={point}"))
            .await;
        let without = server
            .get_json(&format!("/v1/jobs/{bare}/portrait?point={point}"))
            .await;
        assert_eq!(with["points"], without["points"], "point {point}");
        assert_eq!(with["total_points"], 800);
    }
    // The Lorenz simulation's running estimates, as a figure and a table.
    let lorenz = &ids[1];
    let plot = server
        .get(&format!(
            "/v1/jobs/{lorenz}/plot?kind=convergence&format=svg"
        ))
        .await;
    assert_eq!(plot.status(), 200);
    let csv = server
        .get(&format!(
            "/v1/jobs/{lorenz}/result?format=csv&table=convergence"
        ))
        .await
        .text()
        .await
        .expect("csv");
    assert!(
        csv.starts_with(
            "t (1),lambda_1 (1/time unit),lambda_2 (1/time unit),lambda_3 (1/time unit)\n"
        ),
        "{csv}"
    );
    // A sweep without indicators has no such figure: a 422 that says so.
    let plain = server.submit(&logistic_sweep(3)).await;
    assert_eq!(server.finish(&plain, LONG).await["status"], "succeeded");
    assert_problem(
        server
            .get(&format!("/v1/jobs/{plain}/plot?kind=indicators"))
            .await,
        422,
        "plot-not-available",
    )
    .await;
}

async fn bad_indicator_settings_get_a_422_naming_the_field(backend: Backend) {
    let server = Server::start(backend, Options::default()).await;
    let series =
        json!({ "t": [0, 1, 2, 3, 4, 5, 6, 7, 8, 9], "x": [0, 1, 0, 1, 0, 1, 0, 1, 0, 1] });
    let cases = [
        (
            json!({ "kind": "simulate", "model": { "type": "lorenz" }, "indicators": { "lyapunov": { "exponents": 4 } } }),
            "/indicators/lyapunov/exponents",
        ),
        (
            json!({ "kind": "simulate", "model": { "type": "logistic" }, "indicators": { "permutation_entropy": { "order": 1 } } }),
            "/indicators/permutation_entropy/order",
        ),
        (
            json!({ "kind": "simulate", "model": { "type": "logistic" }, "indicators": { "permutation_entropy": { "order": 11 } } }),
            "/indicators/permutation_entropy/order",
        ),
        (
            json!({ "kind": "simulate", "model": { "type": "logistic" }, "time": { "duration": 50 }, "indicators": { "zero_one": {} } }),
            "/indicators/zero_one",
        ),
        (
            json!({ "kind": "simulate", "model": { "type": "duffing" }, "indicators": { "zero_one": { "observable": "z" } } }),
            "/indicators/zero_one/observable",
        ),
        (
            json!({ "kind": "analyze", "series": series, "indicators": { "permutation_entropy": {} } }),
            "/indicators/permutation_entropy",
        ),
        (
            json!({ "kind": "analyze", "series": series, "indicators": { "lyapunov": {} } }),
            "/indicators/lyapunov",
        ),
        (
            json!({ "kind": "sweep", "base": { "model": { "type": "henon" }, "indicators": { "lyapunov": { "exponents": 3 } } },
                    "axes": [ { "param": "a", "values": [1.4] } ] }),
            "/base/indicators/lyapunov/exponents",
        ),
        (
            json!({ "kind": "optimize", "base": { "model": { "type": "logistic" } },
                    "parameters": [ { "param": "r", "min": 3.5, "max": 4.0 } ], "goal": "maximize",
                    "objective": { "indicator": "zero_one" } }),
            "/objective/indicator",
        ),
    ];
    for (spec, pointer) in cases {
        let p = assert_problem(
            server.post_json("/v1/jobs", &spec).await,
            422,
            "invalid-spec",
        )
        .await;
        assert_eq!(p["errors"][0]["pointer"], pointer, "{spec}: {p}");
    }
}

crate::backends!(
    every_kind_gives_what_chaoslab_run_prints,
    portraits_are_served_and_decimated,
    submissions_carry_location_etags_and_retry_after,
    idempotency_keys_and_reuse_of_identical_specs,
    pages_are_stable_under_inserts_and_filter,
    finished_jobs_can_be_deleted_and_running_ones_cannot,
    models_and_health,
    large_results_are_stored_compressed_and_sent_gzip_when_accepted,
    indicators_come_out_of_the_server_as_out_of_chaoslab_run,
    bad_indicator_settings_get_a_422_naming_the_field,
);
