//! The committed OpenAPI document is what the code generates, the server
//! serves it, it matches the router, and the shipped specs satisfy it.

use crate::support::{Backend, Options, Server, openapi_path};
use serde_json::{Value, json};
use std::collections::BTreeSet;
use std::path::Path;

#[test]
fn the_committed_document_is_the_generated_one() {
    let committed = std::fs::read_to_string(openapi_path()).expect("openapi/openapi.json");
    let generated = chaoslab_server::api::openapi::text().expect("generates");
    assert!(
        committed == generated,
        "openapi/openapi.json is not what the code generates; regenerate it with \
         `cargo run -p chaoslab-server -- openapi > openapi/openapi.json`"
    );
}

/// One schema of the document, compiled: boon keeps what it compiles in a
/// `Schemas` and names each schema by an index into it.
struct Validator {
    schemas: boon::Schemas,
    index: boon::SchemaIndex,
}

/// Where the document is said to live; only a name for the references to
/// resolve against, as the document is handed over whole and nothing is
/// loaded.
const DOCUMENT: &str = "http://chaoslab.invalid/openapi.json";

/// A validator of the schema `name` of `doc`, its references resolved in
/// `doc`.
fn validator(doc: &Value, name: &str) -> Validator {
    let document = json!({ "components": { "schemas": doc["components"]["schemas"] } });
    let mut compiler = boon::Compiler::new();
    compiler.set_default_draft(boon::Draft::V2020_12);
    compiler
        .add_resource(DOCUMENT, document)
        .expect("the document is a schema resource");
    let mut schemas = boon::Schemas::new();
    let index = compiler
        .compile(
            &format!("{DOCUMENT}#/components/schemas/{name}"),
            &mut schemas,
        )
        .unwrap_or_else(|e| panic!("{name} is not a valid schema: {e:#}"));
    Validator { schemas, index }
}

/// Every failed keyword under `value`, each with where in `value` it
/// failed; empty when `value` satisfies the schema.
fn violations(validator: &Validator, value: &Value) -> Vec<String> {
    fn leaves(error: &boon::ValidationError<'_, '_>, out: &mut Vec<String>) {
        if error.causes.is_empty() {
            out.push(format!("{} at '{}'", error.kind, error.instance_location));
        }
        for cause in &error.causes {
            leaves(cause, out);
        }
    }
    let mut out = Vec::new();
    if let Err(error) = validator.schemas.validate(value, validator.index) {
        leaves(&error, &mut out);
    }
    out
}

/// What a JSON block of the README shows: a whole job spec, a part of a
/// simulation spec (`"indicators": {...}`), or a problem.
enum Shown {
    Spec(Value),
    SimulationPart(Value),
    Problem(Value),
}

/// Every JSON block of the README, by what it shows.
fn readme_blocks(root: &Path) -> Vec<(String, Shown)> {
    let readme = std::fs::read_to_string(root.join("README.md")).expect("README.md");
    let mut out = Vec::new();
    for (i, block) in readme.split("```json\n").skip(1).enumerate() {
        let text = block.split("```").next().expect("a fenced block");
        let name = format!("README.md JSON block {i}");
        let shown = match serde_json::from_str::<Value>(text) {
            Ok(value) if value.get("kind").is_some() => Shown::Spec(value),
            Ok(value) if value.get("status").is_some() => Shown::Problem(value),
            Ok(value) => panic!("{name} shows neither a spec nor a problem: {value}"),
            Err(_) => {
                let part: Value = serde_json::from_str(&format!("{{{text}}}"))
                    .unwrap_or_else(|e| panic!("{name} is not JSON, nor fields of an object: {e}"));
                Shown::SimulationPart(part)
            }
        };
        out.push((name, shown));
    }
    out
}

/// Every job spec the repository ships: the files in examples/ and the
/// README's whole specs.
fn shipped_specs() -> Vec<(String, Value)> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut specs = Vec::new();
    for entry in std::fs::read_dir(root.join("examples")).expect("examples/") {
        let path = entry.expect("entry").path();
        if path.extension().is_some_and(|e| e == "json") {
            let text = std::fs::read_to_string(&path).expect("readable");
            specs.push((
                path.display().to_string(),
                serde_json::from_str(&text).expect("JSON"),
            ));
        }
    }
    let before = specs.len();
    for (name, shown) in readme_blocks(&root) {
        if let Shown::Spec(value) = shown {
            specs.push((name, value));
        }
    }
    assert!(specs.len() > before, "the README shows a job spec");
    specs
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_shipped_specs_satisfy_the_served_job_spec_schema() {
    let server = Server::start(Backend::Sqlite, Options::default()).await;
    let served: Value = server
        .get("/openapi.json")
        .await
        .json()
        .await
        .expect("JSON");
    let spec = validator(&served, "JobSpec");
    for (name, value) in shipped_specs() {
        let errors = violations(&spec, &value);
        assert!(errors.is_empty(), "{name}: {errors:#?}");
        chaoslab_worker::study::parse(&value, &Default::default())
            .unwrap_or_else(|e| panic!("{name}: the worker refuses it: {e}"));
    }
    // The README's parts of specs and its problem, against their schemas.
    let simulation = validator(&served, "Simulation");
    let problem = validator(&served, "Problem");
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    for (name, shown) in readme_blocks(&root) {
        let errors = match shown {
            Shown::Spec(_) => continue,
            Shown::SimulationPart(mut part) => {
                part["model"] = json!({"type": "duffing"});
                violations(&simulation, &part)
            }
            Shown::Problem(value) => violations(&problem, &value),
        };
        assert!(errors.is_empty(), "{name}: {errors:#?}");
    }
    // A spec the document once refused: the time unit of the paper's
    // five-bar studies.
    let periods = json!({"kind": "simulate", "model": {"type": "five_bar"},
                         "time": {"duration": 2, "unit": "periods"}});
    assert!(violations(&spec, &periods).is_empty());
    // And the served schema is not vacuous: it refuses what the worker
    // refuses, a field no spec has and a model no one has written.
    let mut unknown_field = periods.clone();
    unknown_field["colour"] = json!("red");
    let mut unknown_model = periods;
    unknown_model["model"]["type"] = json!("pendulum");
    for bad in [unknown_field, unknown_model] {
        assert!(
            chaoslab_worker::study::parse(&bad, &Default::default()).is_err(),
            "the worker takes {bad}"
        );
        assert!(
            !violations(&spec, &bad).is_empty(),
            "the served schema takes {bad}"
        );
    }
}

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
