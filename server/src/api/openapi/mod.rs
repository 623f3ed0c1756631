//! `GET /openapi.json`: the committed OpenAPI 3.1 document.
//!
//! The document is written by hand in `openapi/openapi.json` and compiled
//! into the binary, so the served bytes are the committed bytes. Tests in
//! `tests/server/openapi.rs` hold it to the router (every route documented,
//! nothing documented that is not routed) and Schemathesis holds the
//! responses to it.

use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};

/// The committed document.
pub const DOCUMENT: &str = include_str!("../../../openapi/openapi.json");

/// `GET /openapi.json`
pub async fn document() -> Response {
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/json"),
        )],
        DOCUMENT,
    )
        .into_response()
}
