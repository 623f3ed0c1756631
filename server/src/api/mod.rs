//! The v1 HTTP interface: one module per resource, assembled here.
//!
//! [`routes`] is the single table of (method, path, handler) the router is
//! built from; the OpenAPI test compares the same table with the committed
//! document, so a route cannot be added, renamed or dropped without the
//! document following. [`app`] wraps the routes in the cross-cutting
//! layers, outermost first: request tracing, the task-local request path
//! that problems report as `instance`, the Host and cross-site checks
//! (`guard`), CORS (so preflights never need a token), the body read
//! deadline and the body limit; bearer authentication is a `route_layer`
//! on [`protected_routes`] alone, so [`public_routes`] never meet it. Fallbacks
//! for unknown paths and methods answer with problems too, so every error
//! a client can receive has the same shape. Requests share two bounded
//! resources, both held by the job service (`crate::jobs`): the memory
//! budget for bodies and held results and the request-path CPU pool.

pub mod events;
pub mod export;
pub mod extract;
pub mod guard;
pub mod jobs;
pub mod media;
pub mod models;
pub mod openapi;
pub mod plot;
pub mod portrait;
pub mod result;
pub mod workers;

use crate::config::{Config, CorsOrigins};
use crate::dashboard;
use crate::error::{ApiError, scope_instance};
use crate::jobs::JobService;
use axum::Router;
use axum::extract::{DefaultBodyLimit, State};
use axum::http::{HeaderName, Method, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{MethodRouter, delete, get, post};
use chaoslab_queue::dispatch::Dispatcher;
use chaoslab_queue::store::Store;
use serde::Serialize;
use std::sync::Arc;
use tower_http::cors::{AllowOrigin, CorsLayer};
use tower_http::timeout::RequestBodyDeadlineLayer;
use tower_http::trace::{DefaultMakeSpan, DefaultOnResponse, TraceLayer};
use tracing::Level;

/// What every handler can reach.
#[derive(Debug, Clone)]
pub struct AppState {
    /// Everything a request about jobs does goes through here.
    pub jobs: JobService,
    /// For what is not a job: health, the fleet, event streams.
    pub store: Store,
    pub dispatcher: Dispatcher,
    pub max_body_bytes: usize,
    /// How often an idle event stream sends a keep-alive comment.
    pub sse_keep_alive: std::time::Duration,
    /// How long a body may take to arrive.
    pub body_read_timeout: std::time::Duration,
    /// One permit per event stream open ([`crate::listener::Caps`]).
    pub event_streams: Arc<tokio::sync::Semaphore>,
}

impl AppState {
    /// The state for a server with `config`, around its store and
    /// dispatcher, with `event_streams` streams allowed at once (the
    /// listener's [`crate::listener::Caps`]).
    pub fn new(
        store: Store,
        dispatcher: Dispatcher,
        config: &Config,
        event_streams: usize,
    ) -> AppState {
        AppState {
            jobs: JobService::new(store.clone(), dispatcher.clone(), config),
            store,
            dispatcher,
            max_body_bytes: config.max_body_bytes,
            sse_keep_alive: config.sse_keep_alive,
            body_read_timeout: config.http.body_read_timeout,
            event_streams: Arc::new(tokio::sync::Semaphore::new(event_streams)),
        }
    }
}

/// A route: method, path (axum syntax, as in OpenAPI), handler.
pub type Route = (Method, &'static str, MethodRouter<AppState>);

/// The routes that need a bearer token when tokens are configured: every
/// one that reads or changes jobs, and the contract.
pub fn protected_routes() -> Vec<Route> {
    vec![
        (Method::POST, "/v1/jobs", post(jobs::submit)),
        (Method::GET, "/v1/jobs", get(jobs::list)),
        (Method::GET, "/v1/jobs/{id}", get(jobs::get)),
        (Method::DELETE, "/v1/jobs/{id}", delete(jobs::delete)),
        (Method::POST, "/v1/jobs/{id}/cancel", post(jobs::cancel)),
        (Method::GET, "/v1/jobs/{id}/result", get(export::result)),
        (
            Method::GET,
            "/v1/jobs/{id}/portrait",
            get(portrait::portrait),
        ),
        (Method::GET, "/v1/jobs/{id}/plot", get(plot::plot)),
        (Method::GET, "/v1/jobs/{id}/events", get(events::job_events)),
        (Method::GET, "/v1/events", get(events::all_events)),
        (Method::GET, "/v1/models", get(models::list)),
        (Method::GET, "/v1/workers", get(workers::list)),
        (Method::GET, "/v1/whoami", get(crate::auth::whoami)),
        (Method::GET, "/openapi.json", get(openapi::document)),
    ]
}

/// The routes that never need a token: the liveness probe, and the
/// dashboard's page and assets (which hold no data; the page asks for a
/// token).
pub fn public_routes() -> Vec<Route> {
    vec![
        (Method::GET, "/healthz", get(health)),
        (Method::GET, dashboard::INDEX_PATH, get(dashboard::index)),
        (Method::GET, dashboard::SCRIPT_PATH, get(dashboard::app_js)),
        (
            Method::GET,
            dashboard::STYLE_PATH,
            get(dashboard::style_css),
        ),
    ]
}

/// Every route, protected and public.
pub fn routes() -> Vec<Route> {
    let mut all = protected_routes();
    all.extend(public_routes());
    all
}

/// (method, path) of every route.
pub fn route_list() -> Vec<(Method, &'static str)> {
    routes()
        .into_iter()
        .map(|(method, path, _)| (method, path))
        .collect()
}

#[derive(Debug, Serialize)]
struct Health {
    status: &'static str,
    workers: usize,
    running: usize,
}

/// `GET /healthz`: the process answers and its database does.
async fn health(State(state): State<AppState>) -> Result<Response, ApiError> {
    state.store.ping().await?;
    let health = Health {
        status: "ok",
        workers: state.dispatcher.workers(),
        running: state.dispatcher.running(),
    };
    Ok((StatusCode::OK, axum::Json(health)).into_response())
}

async fn not_found() -> ApiError {
    ApiError::RouteNotFound
}

async fn method_not_allowed() -> ApiError {
    ApiError::MethodNotAllowed
}

fn cors(origins: &CorsOrigins) -> Option<CorsLayer> {
    let allow = match origins {
        CorsOrigins::None => return None,
        CorsOrigins::Any => AllowOrigin::any(),
        CorsOrigins::List(list) => AllowOrigin::list(list.iter().cloned()),
    };
    Some(
        CorsLayer::new()
            .allow_origin(allow)
            .allow_methods([Method::GET, Method::POST, Method::DELETE])
            .allow_headers([
                header::AUTHORIZATION,
                header::CONTENT_TYPE,
                header::IF_NONE_MATCH,
                HeaderName::from_static(guard::REQUESTED_WITH),
                HeaderName::from_static("idempotency-key"),
                HeaderName::from_static("last-event-id"),
            ])
            .expose_headers([
                header::LOCATION,
                header::ETAG,
                header::RETRY_AFTER,
                header::CONTENT_DISPOSITION,
            ])
            .max_age(std::time::Duration::from_secs(600)),
    )
}

/// The whole application.
pub fn app(state: AppState, config: &Config) -> Router {
    let mut protected = Router::new();
    for (_, path, handler) in protected_routes() {
        protected = protected.route(path, handler);
    }
    if let Some(tokens) = &config.tokens {
        // On the protected routes only: the public ones are merged in
        // after, so authentication never needs to know their paths.
        protected = protected.route_layer(axum::middleware::from_fn_with_state(
            tokens.clone(),
            crate::auth::require_bearer,
        ));
    }
    let mut router = protected;
    for (_, path, handler) in public_routes() {
        router = router.route(path, handler);
    }
    let mut router = router
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(config.max_body_bytes))
        .layer(RequestBodyDeadlineLayer::new(config.http.body_read_timeout));
    if let Some(cors) = cors(&config.cors) {
        router = router.layer(cors);
    }
    let hosts = guard::Hosts(config.http.allowed_hosts.clone().map(Arc::new));
    router
        .layer(axum::middleware::from_fn_with_state(hosts, guard::check))
        .layer(axum::middleware::from_fn(scope_instance))
        // Every request gets a span and a response event at DEBUG: an
        // access log at INFO cost about 40 % of the submission rate in the
        // load test. CHAOSLAB_LOG=info,tower_http=debug turns it on; 5xx
        // responses are logged at ERROR whatever the level.
        .layer(
            TraceLayer::new_for_http()
                .make_span_with(DefaultMakeSpan::new().level(Level::DEBUG))
                .on_response(DefaultOnResponse::new().level(Level::DEBUG)),
        )
        .with_state(state)
}
