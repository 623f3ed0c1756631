//! Bad requests get the right 4xx as problem+json, and none of them hurts
//! the jobs already queued.

use crate::jobs::tiny_logistic;
use crate::support::{Backend, Options, Server, assert_problem};
use serde_json::{Value, json};
use std::time::Duration;

const TOKEN: &str = "s3cret-token";

/// A short sweep to keep the single worker busy while the bad requests land.
fn blocker() -> Value {
    json!({ "kind": "sweep",
            "base": { "model": { "type": "duffing" }, "integrator": { "method": "rk4", "step": 0.0628 },
                      "time": { "transient": 0, "duration": 3.0e5 }, "sampling": { "count": 500 } },
            "axes": [ { "param": "F", "values": [0.4, 0.45, 0.5, 0.55] } ] })
}

fn pointers(problem: &Value) -> Vec<String> {
    problem["errors"]
        .as_array()
        .expect("errors")
        .iter()
        .map(|e| e["pointer"].as_str().expect("pointer").to_owned())
        .collect()
}

async fn bad_requests_get_problems_and_queued_jobs_still_complete(backend: Backend) {
    let server = Server::start(
        backend,
        Options::default()
            .workers(1)
            .env("CHAOSLAB_TOKEN", TOKEN)
            .arg("--max-body-bytes", "8192"),
    )
    .await;
    let busy = server.submit(&blocker()).await;
    let queued = server.submit(&tiny_logistic(3.7)).await;
    server
        .wait_for(&busy, Duration::from_secs(30), |j| j["status"] == "running")
        .await;

    let raw = |body: &'static str, content_type: &'static str| {
        server
            .request(reqwest::Method::POST, "/v1/jobs")
            .header("content-type", content_type)
            .body(body)
            .send()
    };
    assert_problem(
        raw("{\"kind\": \"simulate\",", "application/json")
            .await
            .expect("sent"),
        400,
        "malformed-json",
    )
    .await;
    assert_problem(
        raw("", "application/json").await.expect("sent"),
        400,
        "malformed-json",
    )
    .await;
    assert_problem(
        raw("{}", "text/plain").await.expect("sent"),
        415,
        "unsupported-media-type",
    )
    .await;
    let no_type = server
        .request(reqwest::Method::POST, "/v1/jobs")
        .body("{}")
        .send()
        .await
        .expect("sent");
    assert_problem(no_type, 415, "unsupported-media-type").await;

    let invalid = |spec: Value| {
        let request = server
            .request(reqwest::Method::POST, "/v1/jobs")
            .header("content-type", "application/json")
            .body(spec.to_string());
        async move { request.send().await.expect("sent") }
    };
    let p = assert_problem(
        invalid(json!({ "model": { "type": "logistic" } })).await,
        422,
        "invalid-spec",
    )
    .await;
    assert_eq!(pointers(&p), ["/kind"]);
    let p = assert_problem(
        invalid(json!({ "kind": "dance" })).await,
        422,
        "invalid-spec",
    )
    .await;
    assert_eq!(pointers(&p), ["/kind"]);
    let p = assert_problem(invalid(json!([1, 2])).await, 422, "invalid-spec").await;
    assert_eq!(pointers(&p), [""]);
    let p = assert_problem(
        invalid(json!({ "kind": "simulate", "model": { "type": "logistic", "r": "fast" } })).await,
        422,
        "invalid-spec",
    )
    .await;
    assert_eq!(pointers(&p), ["/model/r"], "wrong type");
    let p = assert_problem(
        invalid(json!({ "kind": "simulate", "model": { "type": "logistic" }, "tempo": 3 })).await,
        422,
        "invalid-spec",
    )
    .await;
    assert_eq!(pointers(&p), ["/tempo"], "unknown field");
    let p = assert_problem(
        invalid(json!({ "kind": "simulate" })).await,
        422,
        "invalid-spec",
    )
    .await;
    // The worker points a missing field at the object that lacks it.
    assert_eq!(pointers(&p), [""], "missing field");
    assert!(
        p["errors"][0]["reason"]
            .as_str()
            .expect("reason")
            .contains("missing field `model`"),
        "{p}"
    );
    let p = assert_problem(invalid(json!({ "kind": "simulate", "model": { "type": "duffing" }, "time": { "duration": -1.0 } })).await, 422, "invalid-spec").await;
    assert_eq!(pointers(&p), ["/time/duration"], "out of range");
    let p = assert_problem(
        invalid(json!({ "kind": "sweep", "base": { "model": { "type": "logistic" } }, "axes": [ { "param": "r", "from": 1, "to": 4, "count": 100000 } ] })).await,
        422,
        "invalid-spec",
    )
    .await;
    assert_eq!(pointers(&p), ["/axes"], "over the limit");
    assert!(
        p["errors"][0]["reason"]
            .as_str()
            .expect("reason")
            .contains("limit")
    );
    let big: Vec<Vec<f64>> = (0..2000).map(|i| vec![f64::from(i), 0.5]).collect();
    assert_problem(
        invalid(json!({ "kind": "analyze", "points": big })).await,
        413,
        "payload-too-large",
    )
    .await;

    let unknown = "0190c0c0-0000-7000-8000-000000000000";
    assert_problem(
        server.get(&format!("/v1/jobs/{unknown}")).await,
        404,
        "job-not-found",
    )
    .await;
    // A string that is no job id is refused where it enters, with the
    // parameter named, on every route that takes one.
    for path in [
        "/v1/jobs/not-a-job-id",
        "/v1/jobs/not-a-job-id/result",
        "/v1/jobs/not-a-job-id/portrait",
        "/v1/jobs/not-a-job-id/plot",
        "/v1/jobs/not-a-job-id/events",
    ] {
        let problem = assert_problem(server.get(path).await, 400, "invalid-parameter").await;
        assert_eq!(problem["errors"][0]["pointer"], "/id", "{problem}");
        assert!(
            problem["errors"][0]["reason"]
                .as_str()
                .is_some_and(|r| r.contains("not-a-job-id") && r.contains("UUID")),
            "{problem}"
        );
    }
    assert_problem(
        server.cancel("not-a-job-id").await,
        400,
        "invalid-parameter",
    )
    .await;
    assert_problem(server.cancel(unknown).await, 404, "job-not-found").await;
    assert_problem(
        server.get(&format!("/v1/jobs/{busy}/result")).await,
        409,
        "job-not-finished",
    )
    .await;
    assert_problem(server.get("/v1/jobs?page_size=0").await, 400, "bad-request").await;
    assert_problem(
        server.get("/v1/jobs?page_size=many").await,
        400,
        "bad-request",
    )
    .await;
    assert_problem(
        server.get("/v1/jobs?status=sleeping").await,
        400,
        "bad-request",
    )
    .await;
    assert_problem(
        server.get("/v1/jobs?page_token=forged").await,
        400,
        "bad-request",
    )
    .await;
    assert_problem(server.get("/v1/nothing-here").await, 404, "route-not-found").await;
    let wrong_method = server
        .request(reqwest::Method::PUT, "/v1/jobs")
        .send()
        .await
        .expect("sent");
    let allow = wrong_method
        .headers()
        .get("allow")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_owned();
    assert!(
        allow.contains("GET") && allow.contains("POST"),
        "Allow: {allow}"
    );
    assert_problem(wrong_method, 405, "method-not-allowed").await;

    // Authentication: every path but /healthz.
    let anonymous = server
        .http
        .get(server.url("/v1/jobs"))
        .send()
        .await
        .expect("sent");
    assert_eq!(
        anonymous.headers()["www-authenticate"],
        "Bearer realm=\"chaoslab\""
    );
    assert_problem(anonymous, 401, "unauthorized").await;
    let wrong = server
        .http
        .get(server.url("/v1/models"))
        .bearer_auth("guess")
        .send()
        .await
        .expect("sent");
    assert_problem(wrong, 401, "unauthorized").await;
    let basic = server
        .http
        .get(server.url("/openapi.json"))
        .basic_auth("user", Some(TOKEN))
        .send()
        .await
        .expect("sent");
    assert_problem(basic, 401, "unauthorized").await;
    let post = server
        .http
        .post(server.url("/v1/jobs"))
        .header("content-type", "application/json")
        .body(tiny_logistic(3.5).to_string())
        .send()
        .await
        .expect("sent");
    assert_problem(post, 401, "unauthorized").await;
    assert_eq!(
        server
            .http
            .get(server.url("/healthz"))
            .send()
            .await
            .expect("sent")
            .status(),
        200
    );

    // The jobs that were there all along are untouched and complete.
    let done = server.finish(&queued, Duration::from_secs(60)).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    assert_eq!(
        server.finish(&busy, Duration::from_secs(60)).await["status"],
        "succeeded"
    );
    assert_problem(server.cancel(&queued).await, 409, "job-finished").await;
    let all = server.get_json("/v1/jobs").await;
    assert_eq!(
        all["jobs"].as_array().expect("jobs").len(),
        2,
        "no bad request stored a job"
    );
}

async fn hashed_token_files_are_honoured(backend: Backend) {
    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("tokens");
    let digest = chaoslab_queue::digest::hex(&chaoslab_queue::digest::sha256(b"from-a-file"));
    std::fs::write(&file, format!("# lab dashboards\n{digest}\n")).expect("write");
    let server = Server::start(
        backend,
        Options::default().arg("--tokens", file.to_str().expect("utf-8")),
    )
    .await;
    let ok = server
        .http
        .get(server.url("/v1/models"))
        .bearer_auth("from-a-file")
        .send()
        .await
        .expect("sent");
    assert_eq!(ok.status(), 200);
    let no = server
        .http
        .get(server.url("/v1/models"))
        .bearer_auth(&digest)
        .send()
        .await
        .expect("sent");
    assert_problem(no, 401, "unauthorized").await;
}

crate::backends!(
    bad_requests_get_problems_and_queued_jobs_still_complete,
    hashed_token_files_are_honoured,
);
