//! Who may send a request at all: the Host check and the cross-site rule.
//!
//! Without tokens the server trusts whoever reaches it on loopback, which
//! a web page can do through DNS rebinding (its own name resolved to
//! 127.0.0.1): only loopback Host values, and the names given with
//! `--allowed-host`, are served, and any other gets 421 before anything
//! else runs. With tokens the check is on only when names are given.
//!
//! A browser sends a cross-site POST without asking the server first (a
//! CORS "simple" request) only when it carries no custom header and a
//! form-like Content-Type, so every POST must carry a JSON Content-Type,
//! an `Authorization` header or an `X-Requested-With` header; anything else
//! is 403. Every other method the API has (DELETE) makes a browser ask
//! first, and the CORS layer answers only `--cors-origin` origins.

use crate::config::host_name;
use crate::error::ApiError;
use axum::extract::{Request, State};
use axum::http::{Method, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use std::sync::Arc;

/// The header that marks a request as not a browser's cross-site form.
pub const REQUESTED_WITH: &str = "x-requested-with";

/// The names served, when the Host check is on.
#[derive(Debug, Clone)]
pub struct Hosts(pub Option<Arc<Vec<String>>>);

/// Refuses misdirected and cross-site requests.
pub async fn check(State(hosts): State<Hosts>, request: Request, next: Next) -> Response {
    if let Some(allowed) = &hosts.0 {
        let host = request
            .headers()
            .get(header::HOST)
            .and_then(|v| v.to_str().ok())
            .or_else(|| request.uri().authority().map(|a| a.as_str()))
            .unwrap_or("");
        let served = host_name(host).is_some_and(|name| allowed.contains(&name));
        if !served {
            return ApiError::Misdirected {
                host: host.to_owned(),
            }
            .into_response();
        }
    }
    if request.method() == Method::POST && !announced(&request) {
        return ApiError::CrossSite.into_response();
    }
    next.run(request).await
}

/// Whether a POST carries something a cross-site form cannot.
fn announced(request: &Request) -> bool {
    let headers = request.headers();
    headers.contains_key(header::AUTHORIZATION)
        || headers.contains_key(REQUESTED_WITH)
        || headers
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .is_some_and(super::extract::is_json)
}
