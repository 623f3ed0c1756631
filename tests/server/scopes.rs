//! Per-user tokens: a tokens file whose lines carry a name and a scope.
//! A `read` token sees everything and changes nothing (403 on submit,
//! cancel and delete, before a handler runs); a `submit` token submits,
//! and cancels or deletes its own jobs only; an `admin` token does
//! anything. Every job says who submitted it, `GET /v1/whoami` says who the
//! caller is, and Idempotency-Keys are each token name's own, so one user's
//! key neither returns nor blocks another's job.

use crate::cancel::long_sweep;
use crate::jobs::tiny_logistic;
use crate::support::{Backend, Options, Server, assert_problem};
use chaoslab_queue::digest::{hex, sha256};
use reqwest::{Method, StatusCode};
use serde_json::Value;

const ADMIN: &str = "token-of-ops";
const ALICE: &str = "token-of-alice";
const BOB: &str = "token-of-bob";
const SCREEN: &str = "token-of-the-wall-screen";

/// A request with `token`.
fn with(server: &Server, token: &str, method: Method, path: &str) -> reqwest::RequestBuilder {
    reqwest::Client::new()
        .request(method, server.url(path))
        .bearer_auth(token)
}

/// A GET with `token` that must answer 200 with JSON.
async fn read_json(server: &Server, token: &str, path: &str) -> Value {
    let response = with(server, token, Method::GET, path)
        .send()
        .await
        .expect("sent");
    assert_eq!(response.status(), StatusCode::OK, "GET {path}");
    response.json().await.expect("JSON")
}

async fn submit(server: &Server, token: &str, spec: &Value, key: &str) -> reqwest::Response {
    with(server, token, Method::POST, "/v1/jobs")
        .header("idempotency-key", key)
        .json(spec)
        .send()
        .await
        .expect("sent")
}

async fn scopes_decide_who_may_read_submit_and_change(backend: Backend) {
    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("tokens");
    let line = |token: &str, rest: &str| format!("{} {rest}\n", hex(&sha256(token.as_bytes())));
    std::fs::write(
        &file,
        [
            line(ADMIN, "ops admin"),
            line(ALICE, "alice"),
            line(BOB, "bob submit"),
            line(SCREEN, "wall-screen read"),
        ]
        .concat(),
    )
    .expect("tokens written");
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o600)).expect("chmod");
    let server = Server::start(
        backend,
        Options::default()
            .workers(1)
            .arg("--tokens", file.to_str().expect("utf-8")),
    )
    .await;

    // Who each caller is.
    for (token, name, scope) in [
        (ADMIN, "ops", "admin"),
        (ALICE, "alice", "submit"),
        (SCREEN, "wall-screen", "read"),
    ] {
        let me = read_json(&server, token, "/v1/whoami").await;
        assert_eq!(
            (me["name"].as_str(), me["scope"].as_str()),
            (Some(name), Some(scope))
        );
    }

    // Alice's long sweep, under her key.
    let created = submit(&server, ALICE, &long_sweep(), "k1").await;
    assert_eq!(created.status(), StatusCode::ACCEPTED);
    let job: Value = created.json().await.expect("a job");
    let id = job["id"].as_str().expect("id").to_owned();
    assert_eq!(job["submitted_by"], "alice");
    let path = format!("/v1/jobs/{id}");
    let cancel = format!("{path}/cancel");

    // The screen reads everything and changes nothing.
    assert_eq!(read_json(&server, SCREEN, &path).await["id"], id.as_str());
    let listed = read_json(&server, SCREEN, "/v1/jobs").await;
    assert_eq!(listed["jobs"][0]["submitted_by"], "alice");
    let refused = submit(&server, SCREEN, &tiny_logistic(3.7), "s1").await;
    let problem = assert_problem(refused, 403, "forbidden").await;
    assert!(
        problem["detail"]
            .as_str()
            .is_some_and(|d| d.contains("read")),
        "{problem}"
    );
    for (method, target) in [(Method::POST, &cancel), (Method::DELETE, &path)] {
        let response = with(&server, SCREEN, method, target)
            .header("content-type", "application/json")
            .send()
            .await
            .expect("sent");
        assert_problem(response, 403, "forbidden").await;
    }

    // Bob may not touch Alice's job...
    for (method, target) in [(Method::POST, &cancel), (Method::DELETE, &path)] {
        let response = with(&server, BOB, method, target)
            .header("content-type", "application/json")
            .send()
            .await
            .expect("sent");
        let problem = assert_problem(response, 403, "forbidden").await;
        assert!(
            problem["detail"]
                .as_str()
                .is_some_and(|d| d.contains("alice")),
            "{problem}"
        );
    }
    // ...and her key is not his: the same key and spec make a job of his
    // own, which that key then replays; with another spec it is his key
    // reused (422), which says nothing of hers.
    let his = submit(&server, BOB, &long_sweep(), "k1").await;
    assert_eq!(his.status(), StatusCode::ACCEPTED);
    let his: Value = his.json().await.expect("a job");
    assert_eq!(his["submitted_by"], "bob");
    assert_ne!(his["id"], id.as_str());
    let replayed = submit(&server, BOB, &long_sweep(), "k1").await;
    assert_eq!(replayed.status(), StatusCode::OK);
    assert_eq!(
        replayed.json::<Value>().await.expect("a job")["id"],
        his["id"]
    );
    let reused = submit(&server, BOB, &tiny_logistic(3.7), "k1").await;
    assert_problem(reused, 422, "idempotency-key-reused").await;
    // Alice's key still replays hers.
    let again = submit(&server, ALICE, &long_sweep(), "k1").await;
    assert_eq!(again.status(), StatusCode::OK);
    assert_eq!(
        again.json::<Value>().await.expect("a job")["id"],
        id.as_str()
    );

    // Alice cancels her own; the admin deletes it.
    let cancelled = with(&server, ALICE, Method::POST, &cancel)
        .header("content-type", "application/json")
        .send()
        .await
        .expect("sent");
    assert_eq!(cancelled.status(), StatusCode::OK);
    let deleted = with(&server, ADMIN, Method::DELETE, &path)
        .send()
        .await
        .expect("sent");
    assert_eq!(deleted.status(), StatusCode::NO_CONTENT);
}

crate::backends!(scopes_decide_who_may_read_submit_and_change);

#[tokio::test]
async fn a_tokens_file_others_may_write_stops_the_server() {
    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("tokens");
    std::fs::write(
        &file,
        format!("{} ops admin\n", hex(&sha256(ADMIN.as_bytes()))),
    )
    .expect("write");
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o666)).expect("chmod");
    let out = std::process::Command::new(crate::support::binary())
        .args(["serve", "--bind", "127.0.0.1:0", "--tokens"])
        .arg(&file)
        .arg("--database")
        .arg(dir.path().join("jobs.db"))
        .env_remove("CHAOSLAB_TOKEN")
        .env_remove("CHAOSLAB_TOKENS")
        .output()
        .expect("runs");
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("may be written by other users"), "{stderr}");
}
