//! The one error type of the HTTP surface, rendered as RFC 9457 problems.
//!
//! Every way a request can fail, from a malformed body to a store error,
//! is a variant of [`ApiError`], and only its `IntoResponse` decides what
//! the client sees: `application/problem+json` with `type`, `title`,
//! `status`, `detail` and `instance`, plus the field errors of a rejected
//! job spec. Internal failures are logged in full and reach the client as a
//! bare 500, so no SQL or panic message ever leaves the server.
//!
//! `instance` is the request path. `IntoResponse` cannot see the request,
//! so a middleware ([`scope_instance`]) puts the path in a task-local for
//! the duration of the request; an error rendered outside any request (a
//! stored job failure) names its job instead.

use axum::extract::Request;
use axum::http::{HeaderValue, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use chaoslab_worker::study::SpecError;

pub use chaoslab_queue::problem::{PROBLEM_BASE, PROBLEM_JSON, Problem, ProblemField};

tokio::task_local! {
    static INSTANCE: String;
}

/// Runs the rest of the stack with the request path available to
/// [`ApiError`]'s rendering.
pub async fn scope_instance(request: Request, next: Next) -> Response {
    let path = request.uri().path().to_owned();
    INSTANCE.scope(path, next.run(request)).await
}

/// Everything that can go wrong with a request.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    #[error("malformed JSON: {0}")]
    MalformedJson(String),
    #[error("unsupported media type: expected {expected}")]
    UnsupportedMediaType { expected: &'static str },
    #[error("request body over {limit} bytes")]
    PayloadTooLarge { limit: usize },
    #[error("bad request: {0}")]
    BadRequest(String),
    #[error("invalid job spec: {0}")]
    InvalidSpec(SpecError),
    /// A path or query parameter that does not parse (a job id that is
    /// no UUID): a field error named by the parameter.
    #[error("parameter `{name}`: {reason}")]
    InvalidParameter { name: &'static str, reason: String },
    #[error("no job {id}")]
    JobNotFound { id: String },
    #[error("no such route")]
    RouteNotFound,
    #[error("method not allowed")]
    MethodNotAllowed,
    /// The job is in a state that does not allow the request.
    #[error("{title}: {detail}")]
    Conflict {
        slug: &'static str,
        title: &'static str,
        detail: String,
    },
    /// Well-formed, but it cannot be done (an Idempotency-Key reused for
    /// another body, a portrait a sweep does not have).
    #[error("{title}: {detail}")]
    Unprocessable {
        slug: &'static str,
        title: &'static str,
        detail: String,
    },
    #[error("unauthorized: {detail}")]
    Unauthorized { detail: &'static str },
    /// A valid token whose scope does not cover the request, or a job that
    /// is not its holder's to change.
    #[error("forbidden: {detail}")]
    Forbidden { detail: String },
    /// A Host this server does not answer to (DNS rebinding, a wrong
    /// proxy).
    #[error("misdirected request for host {host:?}")]
    Misdirected { host: String },
    /// A state-changing request a browser could have sent cross-site
    /// without asking first.
    #[error("cross-site request refused")]
    CrossSite,
    /// The body did not arrive within the body read timeout.
    #[error("request body too slow")]
    RequestTimeout { seconds: f64 },
    /// A bounded resource is full; the client should come back.
    #[error("busy: {detail}")]
    Busy {
        detail: &'static str,
        retry_after: u32,
    },
    #[error("shutting down")]
    ShuttingDown,
    /// The database cannot be reached for now (restarting, overloaded).
    #[error("database unavailable: {0}")]
    Unavailable(String),
    #[error("internal error: {0}")]
    Internal(String),
}

impl From<chaoslab_queue::store::StoreError> for ApiError {
    fn from(e: chaoslab_queue::store::StoreError) -> Self {
        if e.is_unavailable() {
            ApiError::Unavailable(e.to_string())
        } else {
            ApiError::Internal(e.to_string())
        }
    }
}

impl ApiError {
    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::MalformedJson(_)
            | ApiError::BadRequest(_)
            | ApiError::InvalidParameter { .. } => StatusCode::BAD_REQUEST,
            ApiError::UnsupportedMediaType { .. } => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::PayloadTooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::InvalidSpec(_) | ApiError::Unprocessable { .. } => {
                StatusCode::UNPROCESSABLE_ENTITY
            }
            ApiError::JobNotFound { .. } | ApiError::RouteNotFound => StatusCode::NOT_FOUND,
            ApiError::MethodNotAllowed => StatusCode::METHOD_NOT_ALLOWED,
            ApiError::Conflict { .. } => StatusCode::CONFLICT,
            ApiError::Unauthorized { .. } => StatusCode::UNAUTHORIZED,
            ApiError::Forbidden { .. } => StatusCode::FORBIDDEN,
            ApiError::Misdirected { .. } => StatusCode::MISDIRECTED_REQUEST,
            ApiError::CrossSite => StatusCode::FORBIDDEN,
            ApiError::RequestTimeout { .. } => StatusCode::REQUEST_TIMEOUT,
            ApiError::Busy { .. } | ApiError::ShuttingDown | ApiError::Unavailable(_) => {
                StatusCode::SERVICE_UNAVAILABLE
            }
            ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// The problem body, without `instance`.
    pub fn problem(&self) -> Problem {
        let status = self.status();
        match self {
            ApiError::MalformedJson(detail) => Problem::new(
                "malformed-json",
                "The body is not valid JSON",
                status,
                detail.clone(),
            ),
            ApiError::UnsupportedMediaType { expected } => Problem::new(
                "unsupported-media-type",
                "Unsupported media type",
                status,
                format!("send the body as {expected}"),
            ),
            ApiError::PayloadTooLarge { limit } => Problem::new(
                "payload-too-large",
                "The body is too large",
                status,
                format!("the request body exceeds the limit of {limit} bytes"),
            ),
            ApiError::BadRequest(detail) => {
                Problem::new("bad-request", "Bad request", status, detail.clone())
            }
            ApiError::InvalidSpec(e) => Problem::invalid_spec(e),
            ApiError::InvalidParameter { name, reason } => Problem {
                // The pointer names the parameter (`/id`), as a spec's
                // field errors name their field.
                errors: vec![ProblemField {
                    pointer: format!("/{name}"),
                    reason: reason.clone(),
                }],
                ..Problem::new(
                    "invalid-parameter",
                    "A request parameter is malformed",
                    status,
                    format!("parameter `{name}`: {reason}"),
                )
            },
            ApiError::JobNotFound { id } => Problem::new(
                "job-not-found",
                "No such job",
                status,
                format!("there is no job `{id}`"),
            ),
            ApiError::RouteNotFound => Problem::new(
                "route-not-found",
                "Not found",
                status,
                "no resource at this path; see /openapi.json",
            ),
            ApiError::MethodNotAllowed => Problem::new(
                "method-not-allowed",
                "Method not allowed",
                status,
                "this resource does not support the method; see the Allow header",
            ),
            ApiError::Conflict {
                slug,
                title,
                detail,
            }
            | ApiError::Unprocessable {
                slug,
                title,
                detail,
            } => Problem::new(slug, title, status, detail.clone()),
            ApiError::Unauthorized { .. }
            | ApiError::Forbidden { .. }
            | ApiError::Misdirected { .. }
            | ApiError::CrossSite => self.access_problem(status),
            ApiError::RequestTimeout { seconds } => Problem::new(
                "request-timeout",
                "The request body arrived too slowly",
                status,
                format!("the whole body must arrive within {seconds} s of the request's head"),
            ),
            ApiError::Busy { detail, .. } => Problem::new(
                "server-busy",
                "The server is busy",
                status,
                format!("{detail}; retry after the time in Retry-After"),
            ),
            ApiError::ShuttingDown => Problem::new(
                "shutting-down",
                "The server is shutting down",
                status,
                "retry against the restarted server",
            ),
            ApiError::Unavailable(_) => Problem::new(
                "database-unavailable",
                "The database is unavailable",
                status,
                "the server cannot reach its database right now; retry after the time in Retry-After",
            ),
            ApiError::Internal(_) => Problem::new(
                "internal",
                "Internal server error",
                status,
                "the server failed; the error is logged",
            ),
        }
    }

    /// The problem of a request refused for who sent it or from where:
    /// no token, a token whose scope does not cover it, a foreign Host, a
    /// cross-site form. [`ApiError::problem`] sends only these here.
    fn access_problem(&self, status: StatusCode) -> Problem {
        match self {
            ApiError::Unauthorized { detail } => {
                Problem::new("unauthorized", "Unauthorized", status, *detail)
            }
            ApiError::Forbidden { detail } => Problem::new(
                "forbidden",
                "The token may not do this",
                status,
                detail.clone(),
            ),
            ApiError::Misdirected { host } => Problem::new(
                "misdirected-request",
                "This server does not answer to that host",
                status,
                format!(
                    "Host {:?} is not served here: use localhost, 127.0.0.1 or [::1], or start the server with --allowed-host",
                    chaoslab_worker::study::error::echo(host)
                ),
            ),
            ApiError::CrossSite => Problem::new(
                "cross-site-request",
                "A cross-site request was refused",
                status,
                "a POST must carry Content-Type: application/json (an empty body is fine where none is read), \
                 an Authorization header or an X-Requested-With header",
            ),
            other => other.problem(),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        match &self {
            ApiError::Internal(detail) => tracing::error!(%detail, "internal error"),
            ApiError::Unavailable(detail) => {
                tracing::warn!(%detail, "database unavailable: answered 503");
            }
            _ => {}
        }
        let mut problem = self.problem();
        problem.instance = INSTANCE.try_with(Clone::clone).ok();
        let mut response = (self.status(), problem.to_json()).into_response();
        let headers = response.headers_mut();
        headers.insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
        match self {
            ApiError::Unauthorized { .. } => {
                headers.insert(
                    header::WWW_AUTHENTICATE,
                    HeaderValue::from_static("Bearer realm=\"chaoslab\""),
                );
            }
            ApiError::ShuttingDown => {
                headers.insert(header::RETRY_AFTER, HeaderValue::from_static("5"));
            }
            ApiError::Busy { retry_after, .. } => {
                headers.insert(header::RETRY_AFTER, HeaderValue::from(retry_after));
            }
            ApiError::Unavailable(_) => {
                headers.insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
            }
            _ => {}
        }
        response
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spec_errors_become_the_errors_array() {
        let e = ApiError::InvalidSpec(SpecError::new("/model/l3", "must be positive"));
        let p = e.problem();
        assert_eq!(p.status, 422);
        assert_eq!(
            p.errors,
            vec![ProblemField {
                pointer: "/model/l3".into(),
                reason: "must be positive".into()
            }]
        );
        let json: serde_json::Value = serde_json::from_str(&p.to_json()).expect("json");
        assert_eq!(json["type"], format!("{PROBLEM_BASE}invalid-spec"));
    }

    #[test]
    fn an_unreachable_database_is_a_503_to_retry_not_a_500() {
        let e = ApiError::from(chaoslab_queue::store::StoreError::Unavailable(
            "connection refused at 10.0.0.7:5432".into(),
        ));
        let response = e.into_response();
        assert_eq!(response.status(), StatusCode::SERVICE_UNAVAILABLE);
        assert_eq!(response.headers()[header::RETRY_AFTER], "1");
        assert_eq!(response.headers()[header::CONTENT_TYPE], PROBLEM_JSON);
        let p = ApiError::Unavailable("connection refused at 10.0.0.7:5432".into()).problem();
        assert!(!p.detail.contains("10.0.0.7"), "{}", p.detail);
        assert!(p.problem_type.ends_with("/database-unavailable"));
    }

    #[test]
    fn internal_details_stay_inside() {
        let p = ApiError::Internal("SQLITE_CORRUPT at page 7".into()).problem();
        assert!(!p.detail.contains("SQLITE"));
        assert!(!p.to_json().contains("errors"));
    }
}
