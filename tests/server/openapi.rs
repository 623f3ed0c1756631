//! The committed OpenAPI document, the served one and the router agree.

use crate::support::{Backend, Options, Server, openapi_path};
use serde_json::Value;
use std::collections::BTreeSet;

fn documented(doc: &Value) -> BTreeSet<(String, String)> {
    let mut out = BTreeSet::new();
    for (path, item) in doc["paths"].as_object().expect("paths") {
        for method in ["get", "post", "put", "patch", "delete", "head", "options"] {
            if item.get(method).is_some() {
                out.insert((method.to_uppercase(), path.clone()));
            }
        }
    }
    out
}

async fn the_document_matches_the_router_and_is_served_verbatim(backend: Backend) {
    let committed = std::fs::read(openapi_path()).expect("openapi/openapi.json");
    let doc: Value = serde_json::from_slice(&committed).expect("the document is JSON");
    assert_eq!(doc["openapi"], "3.1.0");
    let routed: BTreeSet<(String, String)> = chaoslab_server::api::route_list()
        .into_iter()
        .map(|(method, path)| (method.to_string(), path.to_owned()))
        .collect();
    assert_eq!(documented(&doc), routed, "document and router disagree");

    let server = Server::start(backend, Options::default()).await;
    let served = server.get("/openapi.json").await;
    assert_eq!(served.headers()["content-type"], "application/json");
    assert!(
        served.bytes().await.expect("body").to_vec() == committed,
        "the served document is not the committed one"
    );

    // Every routed (method, path) reaches a handler: none falls through to
    // the not-found or method-not-allowed fallbacks.
    let id = "0190c0c0-0000-7000-8000-000000000000";
    for (method, path) in &routed {
        let path = path.replace("{id}", id);
        let method = reqwest::Method::from_bytes(method.as_bytes()).expect("method");
        let response = server
            .request(method.clone(), &path)
            .header("content-type", "application/json")
            .body("{}")
            .send()
            .await
            .expect("sent");
        let status = response.status().as_u16();
        // An event stream never ends: its status and type are the answer.
        let stream = response
            .headers()
            .get("content-type")
            .is_some_and(|v| v.as_bytes().starts_with(b"text/event-stream"));
        let body = if stream {
            String::new()
        } else {
            response.text().await.unwrap_or_default()
        };
        assert!(
            status != 405 && !body.contains("route-not-found"),
            "{method} {path}: {status} {body}"
        );
    }
}

#[test]
fn every_operation_documents_its_problems_and_refs_resolve() {
    let doc: Value =
        serde_json::from_slice(&std::fs::read(openapi_path()).expect("document")).expect("JSON");
    let text = doc.to_string();
    // Every local $ref points at something.
    for piece in text.split("\"$ref\":\"#/").skip(1) {
        let reference = piece.split('"').next().expect("ref");
        let target = reference.split('/').fold(&doc, |node, key| &node[key]);
        assert!(!target.is_null(), "dangling $ref #/{reference}");
    }
    for (path, item) in doc["paths"].as_object().expect("paths") {
        for (method, operation) in item.as_object().expect("item") {
            if method == "parameters" {
                continue;
            }
            let responses = operation["responses"].as_object().expect("responses");
            assert!(
                responses.contains_key("500"),
                "{method} {path} documents no 500"
            );
            assert!(
                operation["operationId"].is_string(),
                "{method} {path} has no operationId"
            );
        }
    }
    let kinds = doc["components"]["schemas"]["JobSpec"]["discriminator"]["mapping"]
        .as_object()
        .expect("mapping");
    assert_eq!(
        kinds.keys().map(String::as_str).collect::<Vec<_>>(),
        ["analyze", "optimize", "simulate", "sweep"]
    );
}

crate::backends!(the_document_matches_the_router_and_is_served_verbatim,);
