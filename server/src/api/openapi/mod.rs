//! `GET /openapi.json` and `chaoslab openapi`: the OpenAPI 3.1 document,
//! generated from the code.
//!
//! The document has two halves with two owners. The schemas of what a job
//! is and what it produces (`JobSpec`, `Result` and their parts) come from
//! the worker's own types through `chaoslab_worker::study::schema`, derived
//! where the spec is parsed and the result serialised, so the contract
//! cannot say something the parser does not do. The HTTP half (operations,
//! parameters, headers, the problem responses, the server's resource
//! schemas) is a table in code here (`operations.rs`, `components.rs`),
//! one entry per route, which a test holds to the router's own table
//! (`api::routes`): every route documented, nothing documented that is not
//! routed. A proc-macro route framework (utoipa) would put the same
//! information on the handlers at the cost of another derive crate and a
//! second attribute language; the routes are few and this table is plain
//! `serde_json`.
//!
//! `openapi/openapi.json` is this document written out
//! (`chaoslab openapi > openapi/openapi.json`); `tests/server/openapi.rs`
//! fails when the committed file differs from what the code generates, and
//! Schemathesis reads the committed file.

mod components;
mod operations;

use crate::error::ApiError;
use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};
use chaoslab_worker::study::schema::{self, SchemaClash};
use serde_json::{Map, Value, json};
use std::sync::LazyLock;

/// Why the document could not be made: a bug in the code that describes
/// it, which `tests/server/openapi.rs` catches.
#[derive(Debug, thiserror::Error)]
pub enum DocumentError {
    /// Two types claim one schema name.
    #[error(transparent)]
    Clash(#[from] SchemaClash),
    #[error("cannot render the document: {0}")]
    Render(#[from] serde_json::Error),
}

/// The document as a JSON value.
///
/// # Errors
/// [`DocumentError::Clash`] when two types claim one schema name.
pub fn generate() -> Result<Value, DocumentError> {
    let mut paths = Map::new();
    for (method, path, operation) in operations::operations() {
        let item = paths
            .entry(path.to_owned())
            .or_insert_with(|| Value::Object(Map::new()));
        if let Some(item) = item.as_object_mut() {
            if path.contains("{id}") && !item.contains_key("parameters") {
                item.insert(
                    "parameters".into(),
                    json!([{ "$ref": "#/components/parameters/JobId" }]),
                );
            }
            item.insert(method.as_str().to_ascii_lowercase(), operation);
        }
    }
    let mut schemas: Map<String, Value> = schema::components()?;
    for (name, resource) in components::resource_schemas() {
        if schemas.insert(name.to_owned(), resource).is_some() {
            return Err(SchemaClash { name: name.into() }.into());
        }
    }
    // Sorted by name: a reader finds a schema, a diff shows one.
    let schemas: Map<String, Value> = {
        let mut sorted: Vec<(String, Value)> = schemas.into_iter().collect();
        sorted.sort_by(|a, b| a.0.cmp(&b.0));
        sorted.into_iter().collect()
    };
    Ok(json!({
        "openapi": "3.1.0",
        "info": {
            "title": "chaoslab",
            "version": "1.0.0",
            "description": "Chaos-intensity studies as jobs: post a spec (simulate, sweep, optimize, analyze), poll the job, fetch its result and phase portrait. Errors are RFC 9457 problems (application/problem+json); their `type` URIs are under https://example.invalid/chaoslab/problems/. Without bearer tokens only loopback Host names (and those given with --allowed-host) are served (421 otherwise), and every POST must carry a JSON Content-Type, an Authorization header or an X-Requested-With header (403 otherwise). Limits on sizes, work, time and memory are flags of `chaoslab serve`; docs/SECURITY.md lists them. This document is generated from the code (`chaoslab openapi`)."
        },
        "servers": [{ "url": "/" }],
        "security": [{ "bearer": [] }, {}],
        "tags": [
            { "name": "jobs" },
            { "name": "models" },
            { "name": "operations" },
            { "name": "events", "description": "Live job changes as server-sent events." },
            { "name": "dashboard", "description": "The web page the server embeds: public, and holding no data." }
        ],
        "paths": paths,
        "components": {
            "securitySchemes": components::security_schemes(),
            "parameters": components::parameters(),
            "headers": components::headers(),
            "responses": components::responses(),
            "schemas": schemas,
        }
    }))
}

/// The document as `openapi/openapi.json` holds it: pretty-printed, with a
/// final newline.
///
/// # Errors
/// As [`generate`].
pub fn text() -> Result<String, DocumentError> {
    let mut text = serde_json::to_string_pretty(&generate()?)?;
    text.push('\n');
    Ok(text)
}

/// Generated once per process: the document never changes while it runs.
static DOCUMENT: LazyLock<Result<String, DocumentError>> = LazyLock::new(text);

/// `GET /openapi.json`
pub async fn document() -> Response {
    match &*DOCUMENT {
        Ok(text) => (
            [(
                header::CONTENT_TYPE,
                HeaderValue::from_static("application/json"),
            )],
            text.clone(),
        )
            .into_response(),
        Err(e) => ApiError::Internal(e.to_string()).into_response(),
    }
}
