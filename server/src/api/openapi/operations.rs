//! The operations of the HTTP interface, one per route, in the router's
//! order: what each accepts and answers, problems included. Schemas are
//! referenced by name; `components.rs` and the worker's schemas define
//! them.

use axum::http::Method;
use serde_json::{Value, json};

/// Every documented operation: method, path (as routed) and the OpenAPI
/// operation object.
pub(super) fn operations() -> Vec<(Method, &'static str, Value)> {
    vec![
        (Method::POST, "/v1/jobs", submit_job()),
        (Method::GET, "/v1/jobs", list_jobs()),
        (Method::GET, "/v1/jobs/{id}", get_job()),
        (Method::DELETE, "/v1/jobs/{id}", delete_job()),
        (Method::POST, "/v1/jobs/{id}/cancel", cancel_job()),
        (Method::GET, "/v1/jobs/{id}/result", get_result()),
        (Method::GET, "/v1/jobs/{id}/portrait", get_portrait()),
        (Method::GET, "/v1/jobs/{id}/plot", get_plot()),
        (Method::GET, "/v1/jobs/{id}/events", get_job_events()),
        (Method::GET, "/v1/events", get_events()),
        (Method::GET, "/v1/models", list_models()),
        (Method::GET, "/v1/workers", list_workers()),
        (Method::GET, "/v1/whoami", whoami()),
        (Method::GET, "/healthz", health()),
        (Method::GET, "/openapi.json", openapi()),
        (Method::GET, "/", dashboard()),
        (Method::GET, "/dashboard/app.js", dashboard_script()),
        (Method::GET, "/dashboard/style.css", dashboard_style()),
    ]
}

/// The status codes whose answer is a shared problem response of
/// `components.responses`, and the name it has there.
const PROBLEM_RESPONSES: [(u16, &str); 13] = [
    (304, "NotModified"),
    (400, "BadRequest"),
    (401, "Unauthorized"),
    (403, "Forbidden"),
    (404, "NotFound"),
    (408, "RequestTimeout"),
    (409, "Conflict"),
    (413, "PayloadTooLarge"),
    (415, "UnsupportedMediaType"),
    (421, "Misdirected"),
    (422, "Unprocessable"),
    (500, "InternalError"),
    (503, "Unavailable"),
];

/// An operation's responses: its own (`specific`, an object keyed by
/// status) and, for each of `shared`, the shared response of that status
/// unless `specific` already describes it; in the order of the status
/// codes, whatever order the map keeps.
fn responses(specific: Value, shared: &[u16]) -> Value {
    let mut all: Vec<(String, Value)> = match specific {
        Value::Object(own) => own.into_iter().collect(),
        _ => Vec::new(),
    };
    for code in shared {
        let status = code.to_string();
        if all.iter().any(|(s, _)| *s == status) {
            continue;
        }
        // Every status passed here is in the table; a code that is not
        // would be left out, and the drift test would show it.
        if let Some((_, name)) = PROBLEM_RESPONSES.iter().find(|(c, _)| c == code) {
            all.push((
                status,
                json!({ "$ref": format!("#/components/responses/{name}") }),
            ));
        }
    }
    all.sort_by(|(a, _), (b, _)| a.cmp(b));
    Value::Object(all.into_iter().collect())
}

/// Response headers described by the shared `components.headers`:
/// (header name, component name) pairs.
fn header_refs(headers: &[(&str, &str)]) -> Value {
    Value::Object(
        headers
            .iter()
            .map(|(name, component)| {
                (
                    (*name).to_string(),
                    json!({ "$ref": format!("#/components/headers/{component}") }),
                )
            })
            .collect(),
    )
}

/// A JSON body of the named component schema.
fn json_content(schema: &str) -> Value {
    json!({
        "application/json": {
            "schema": { "$ref": format!("#/components/schemas/{schema}") }
        }
    })
}

/// `POST /v1/jobs`
fn submit_job() -> Value {
    json!({
        "operationId": "submitJob",
        "summary": "Validate and enqueue a job",
        "tags": ["jobs"],
        "parameters": [
            {
                "name": "reuse",
                "in": "query",
                "required": false,
                "schema": {
                    "type": "boolean"
                },
                "description": "Answer with an earlier succeeded job of the same spec (same spec_hash) instead of queueing a new one (200)."
            },
            {
                "name": "Idempotency-Key",
                "in": "header",
                "required": false,
                "schema": {
                    "type": "string",
                    "minLength": 1,
                    "maxLength": 255
                },
                "description": "A retry with the same key and spec gets the same job back (200); with another spec, 422. Keys are the token's own: the same key sent with another token's name is another key."
            }
        ],
        "requestBody": {
            "required": true,
            "content": json_content("JobSpec")
        },
        "responses": responses(
            json!({
                "200": {
                    "description": "An existing job: an Idempotency-Key replay, or `reuse=true` found a succeeded job with the same spec.",
                    "headers": header_refs(&[("Location", "Location"), ("ETag", "ETag"), ("Retry-After", "RetryAfter")]),
                    "content": json_content("Job")
                },
                "202": {
                    "description": "Queued.",
                    "headers": header_refs(&[("Location", "Location"), ("ETag", "ETag"), ("Retry-After", "RetryAfter")]),
                    "content": json_content("Job"),
                    "links": {
                        "GetJob": {
                            "operationId": "getJob",
                            "parameters": {
                                "id": "$response.body#/id"
                            }
                        },
                        "CancelJob": {
                            "operationId": "cancelJob",
                            "parameters": {
                                "id": "$response.body#/id"
                            }
                        },
                        "GetResult": {
                            "operationId": "getResult",
                            "parameters": {
                                "id": "$response.body#/id"
                            }
                        },
                        "GetPortrait": {
                            "operationId": "getPortrait",
                            "parameters": {
                                "id": "$response.body#/id"
                            }
                        },
                        "DeleteJob": {
                            "operationId": "deleteJob",
                            "parameters": {
                                "id": "$response.body#/id"
                            }
                        }
                    }
                }
            }),
            &[400, 401, 403, 408, 413, 415, 421, 422, 500, 503],
        )
    })
}

/// `GET /v1/jobs`
fn list_jobs() -> Value {
    json!({
        "operationId": "listJobs",
        "summary": "List jobs, newest first",
        "tags": ["jobs"],
        "parameters": [
            {
                "name": "status",
                "in": "query",
                "schema": {
                    "type": "string",
                    "enum": ["queued", "running", "succeeded", "failed", "cancelled"]
                }
            },
            {
                "name": "kind",
                "in": "query",
                "schema": {
                    "type": "string",
                    "enum": ["simulate", "sweep", "optimize", "analyze"]
                }
            },
            {
                "name": "spec_hash",
                "in": "query",
                "schema": {
                    "type": "string"
                },
                "description": "Only jobs with this spec hash."
            },
            {
                "name": "page_size",
                "in": "query",
                "schema": {
                    "type": "integer",
                    "minimum": 1,
                    "maximum": 1000,
                    "default": 50
                }
            },
            {
                "name": "page_token",
                "in": "query",
                "schema": {
                    "type": "string"
                },
                "description": "The `next_page_token` of the previous page; stable under inserts."
            }
        ],
        "responses": responses(
            json!({
                "200": {
                    "description": "A page of jobs.",
                    "content": json_content("JobList")
                }
            }),
            &[400, 401, 421, 500, 503],
        )
    })
}

/// `GET /v1/jobs/{id}`
fn get_job() -> Value {
    json!({
        "operationId": "getJob",
        "summary": "The job resource",
        "tags": ["jobs"],
        "parameters": [
            {
                "$ref": "#/components/parameters/IfNoneMatch"
            }
        ],
        "responses": responses(
            json!({
                "200": {
                    "description": "The job.",
                    "headers": header_refs(&[("ETag", "ETag"), ("Retry-After", "RetryAfter")]),
                    "content": json_content("Job")
                }
            }),
            &[304, 400, 401, 404, 421, 500, 503],
        )
    })
}

/// `DELETE /v1/jobs/{id}`
fn delete_job() -> Value {
    json!({
        "operationId": "deleteJob",
        "summary": "Delete a finished job and its result",
        "tags": ["jobs"],
        "responses": responses(
            json!({
                "204": {
                    "description": "Deleted."
                }
            }),
            &[400, 401, 403, 404, 409, 421, 500, 503],
        )
    })
}

/// `POST /v1/jobs/{id}/cancel`
fn cancel_job() -> Value {
    json!({
        "operationId": "cancelJob",
        "summary": "Cancel a queued or running job",
        "tags": ["jobs"],
        "responses": responses(
            json!({
                "200": {
                    "description": "Cancelled (or already cancelled); a running job's computation is stopped.",
                    "headers": header_refs(&[("ETag", "ETag"), ("Retry-After", "RetryAfter")]),
                    "content": json_content("Job")
                }
            }),
            &[400, 401, 403, 404, 409, 421, 500, 503],
        )
    })
}

/// `GET /v1/jobs/{id}/result`
fn get_result() -> Value {
    json!({
        "operationId": "getResult",
        "summary": "The full result of a succeeded job, as JSON or as a CSV table",
        "tags": ["jobs"],
        "parameters": [
            {
                "$ref": "#/components/parameters/IfNoneMatch"
            },
            {
                "name": "format",
                "in": "query",
                "schema": {
                    "type": "string",
                    "enum": ["json", "csv"]
                },
                "description": "The representation; without it `Accept` decides (default JSON)."
            },
            {
                "name": "table",
                "in": "query",
                "schema": {
                    "type": "string",
                    "enum": ["series", "portrait", "grid", "bifurcation", "history", "evaluations", "convergence"]
                },
                "description": "CSV only: the table to write. Default: `series` for a simulation, `grid` for a sweep, `history` for an optimisation, `portrait` for an analysis of a series. `convergence`: a simulation's running Lyapunov estimates. A sweep's grid has the indicators as columns (`lambda_1 (unit)`..., `K`, `permutation_entropy`)."
            }
        ],
        "responses": responses(
            json!({
                "200": {
                    "description": "The result, byte for byte what `chaoslab run` prints (gzip-encoded when large and accepted), or one table of it as CSV (with `Content-Disposition: attachment`).",
                    "headers": header_refs(&[("ETag", "ETag")]),
                    "content": {
                        "application/json": {
                            "schema": {
                                "$ref": "#/components/schemas/Result"
                            }
                        },
                        "text/csv": {
                            "schema": {
                                "type": "string"
                            }
                        }
                    }
                },
                "422": {
                    "description": "The result has no such table (`table-not-available`; the detail lists those it has).",
                    "content": {
                        "application/problem+json": {
                            "schema": {
                                "$ref": "#/components/schemas/Problem"
                            }
                        }
                    }
                }
            }),
            &[304, 400, 401, 404, 409, 421, 500, 503],
        ),
        "description": "JSON unless `format=csv` or `Accept: text/csv` asks for CSV (the query wins). CSV columns are named with their units (`x4_dot (m/s)`); numbers read back as the same doubles; a missing value is an empty field."
    })
}

/// `GET /v1/jobs/{id}/portrait`
fn get_portrait() -> Value {
    json!({
        "operationId": "getPortrait",
        "summary": "The phase-portrait points, decimated on request",
        "tags": ["jobs"],
        "parameters": [
            {
                "name": "max_points",
                "in": "query",
                "schema": {
                    "type": "integer",
                    "minimum": 1
                },
                "description": "At most this many points: every ceil(n / max_points)-th, starting with the first."
            },
            {
                "name": "point",
                "in": "query",
                "schema": {
                    "type": "integer",
                    "minimum": 0
                },
                "description": "Sweeps only: the grid point (row-major index) whose portrait to recompute."
            }
        ],
        "responses": responses(
            json!({
                "200": {
                    "description": "The portrait (simulate: `portrait`; optimize: the best point's; analyze of a series: the scored (x, v) portrait; sweep: one point's).",
                    "content": json_content("Portrait")
                }
            }),
            &[400, 401, 404, 409, 421, 500, 503],
        )
    })
}

/// `GET /v1/jobs/{id}/plot`
fn get_plot() -> Value {
    json!({
        "operationId": "getPlot",
        "summary": "A figure of a succeeded job's result, as SVG or PNG",
        "description": "Drawn from the stored result: a simulation's phase portrait or time series, a sweep's bifurcation diagram, L curve or L map, a swarm's convergence, and for results with chaos indicators L beside them (`indicators`) or a simulation's running exponent estimates (`convergence`). Without `kind`, the result's main figure. The format comes from `format`, else from `Accept` (`image/png` or `image/svg+xml`), else SVG. The ETag combines the result's hash and the query, so a conditional request draws nothing.",
        "tags": ["jobs"],
        "parameters": [
            {
                "$ref": "#/components/parameters/IfNoneMatch"
            },
            {
                "name": "kind",
                "in": "query",
                "schema": {
                    "type": "string",
                    "enum": ["portrait", "series", "bifurcation", "uniformity", "heatmap", "convergence", "indicators"]
                },
                "description": "The figure (default: the result's main one). `indicators`: a sweep's L, largest Lyapunov exponent, K and permutation entropy in panels on the shared parameter axis; `convergence` of a simulation with Lyapunov exponents: their running estimates."
            },
            {
                "name": "format",
                "in": "query",
                "schema": {
                    "type": "string",
                    "enum": ["svg", "png"]
                }
            },
            {
                "name": "width",
                "in": "query",
                "schema": {
                    "type": "integer",
                    "minimum": 200,
                    "maximum": 4000,
                    "default": 800
                },
                "description": "Pixels."
            },
            {
                "name": "height",
                "in": "query",
                "schema": {
                    "type": "integer",
                    "minimum": 200,
                    "maximum": 4000,
                    "default": 600
                },
                "description": "Pixels."
            },
            {
                "name": "point",
                "in": "query",
                "schema": {
                    "type": "integer",
                    "minimum": 0
                },
                "description": "Sweeps: a grid point (row-major index in `points`); it fixes the axes the figure does not show and is marked."
            },
            {
                "name": "x_axis",
                "in": "query",
                "schema": {
                    "type": "integer",
                    "minimum": 0
                },
                "description": "Sweeps: the axis along x (default 0)."
            },
            {
                "name": "y_axis",
                "in": "query",
                "schema": {
                    "type": "integer",
                    "minimum": 0
                },
                "description": "Heat maps: the axis along y."
            },
            {
                "name": "series",
                "in": "query",
                "schema": {
                    "type": "string"
                },
                "description": "Time series: comma-separated observables to draw, in order (default: all but the time)."
            }
        ],
        "responses": responses(
            json!({
                "200": {
                    "description": "The figure.",
                    "headers": header_refs(&[("ETag", "ETag")]),
                    "content": {
                        "image/svg+xml": {
                            "schema": {
                                "type": "string"
                            }
                        },
                        "image/png": {
                            "schema": {
                                "type": "string",
                                "format": "binary"
                            }
                        }
                    }
                },
                "422": {
                    "description": "The result cannot be drawn as asked (`plot-not-available`: a figure it lacks, an option that does not apply, a point out of range); the detail says what it has.",
                    "content": {
                        "application/problem+json": {
                            "schema": {
                                "$ref": "#/components/schemas/Problem"
                            }
                        }
                    }
                }
            }),
            &[304, 400, 401, 404, 409, 421, 500, 503],
        )
    })
}

/// `GET /v1/jobs/{id}/events`
fn get_job_events() -> Value {
    json!({
        "operationId": "getJobEvents",
        "summary": "One job's live progress, as server-sent events",
        "description": "Starts with the job's current state (a `status` and a `progress` event; `progress` and `final` for a finished job) unless `Last-Event-ID` resumes it, and ends right after the `final` event. A `text/event-stream`. Event types, each with JSON data: `status` ({id, status, kind?, attempt?, done?, total?}) when a job is queued, starts or is requeued; `progress` ({id, done, total}) as progress is written (a few per second at most); `final` (like `status`, with `error` for a failed job) once it succeeded, failed or was cancelled; `resync` when `Last-Event-ID` is older than the server's buffer: the current state from the store. Event ids increase. Comments are sent as keep-alives (every 15 s by default, `--sse-keep-alive-seconds`). At most `--max-event-streams` streams are open at once (a quarter of `--max-connections` by default); one more is answered 503 with Retry-After.",
        "tags": ["events"],
        "parameters": [
            {
                "$ref": "#/components/parameters/LastEventId"
            }
        ],
        "responses": responses(
            json!({
                "200": {
                    "description": "The event stream.",
                    "content": {
                        "text/event-stream": {
                            "schema": {
                                "type": "string"
                            }
                        }
                    }
                },
                "204": {
                    "description": "Resumed after the job's final event: there is nothing more (an EventSource stops reconnecting)."
                }
            }),
            &[400, 401, 404, 421, 500, 503],
        )
    })
}

/// `GET /v1/events`
fn get_events() -> Value {
    json!({
        "operationId": "getEvents",
        "summary": "Every job's live changes, as server-sent events",
        "description": "Starts with an event that carries only the current id (so a reconnect resumes from it), then every change of every job. A `text/event-stream`. Event types, each with JSON data: `status` ({id, status, kind?, attempt?, done?, total?}) when a job is queued, starts or is requeued; `progress` ({id, done, total}) as progress is written (a few per second at most); `final` (like `status`, with `error` for a failed job) once it succeeded, failed or was cancelled; `resync` when `Last-Event-ID` is older than the server's buffer: the current state from the store. Event ids increase. Comments are sent as keep-alives (every 15 s by default, `--sse-keep-alive-seconds`). At most `--max-event-streams` streams are open at once (a quarter of `--max-connections` by default); one more is answered 503 with Retry-After.",
        "tags": ["events"],
        "parameters": [
            {
                "$ref": "#/components/parameters/LastEventId"
            }
        ],
        "responses": responses(
            json!({
                "200": {
                    "description": "The event stream.",
                    "content": {
                        "text/event-stream": {
                            "schema": {
                                "type": "string"
                            }
                        }
                    }
                }
            }),
            &[400, 401, 421, 500, 503],
        )
    })
}

/// `GET /v1/models`
fn list_models() -> Value {
    json!({
        "operationId": "listModels",
        "summary": "The models, their parameters, units and defaults",
        "tags": ["models"],
        "responses": responses(
            json!({
                "200": {
                    "description": "The models.",
                    "content": json_content("Models")
                }
            }),
            &[400, 401, 421, 500, 503],
        )
    })
}

/// `GET /v1/workers`
fn list_workers() -> Value {
    json!({
        "operationId": "listWorkers",
        "summary": "The live processes that compute, and the shards each runs",
        "description": "Every `chaoslab worker` and every `chaoslab serve` with embedded workers that shares this database, renewed by its heartbeat. API-only nodes (`--workers 0`) are not listed.",
        "tags": ["operations"],
        "responses": responses(
            json!({
                "200": {
                    "description": "The fleet.",
                    "content": json_content("Workers")
                }
            }),
            &[401, 500, 503],
        )
    })
}

/// `GET /v1/whoami`
fn whoami() -> Value {
    json!({
        "operationId": "whoami",
        "summary": "The token's name and scope",
        "description": "What the presented token may do, so that a page offers only that (the dashboard hides the buttons of a `read` token, and a `submit` token's on other users' jobs).",
        "tags": ["operations"],
        "responses": responses(
            json!({
                "200": {
                    "description": "The caller.",
                    "content": json_content("Whoami")
                }
            }),
            &[401, 421, 500],
        )
    })
}

/// `GET /healthz`
fn health() -> Value {
    json!({
        "operationId": "health",
        "summary": "Liveness: the process and its database answer",
        "tags": ["operations"],
        "security": [],
        "responses": responses(
            json!({
                "200": {
                    "description": "Healthy.",
                    "content": json_content("Health")
                }
            }),
            &[421, 500, 503],
        )
    })
}

/// `GET /openapi.json`
fn openapi() -> Value {
    json!({
        "operationId": "openapi",
        "summary": "This document",
        "tags": ["operations"],
        "responses": responses(
            json!({
                "200": {
                    "description": "The OpenAPI 3.1 document.",
                    "content": {
                        "application/json": {
                            "schema": {
                                "type": "object"
                            }
                        }
                    }
                }
            }),
            &[400, 401, 421, 500, 503],
        )
    })
}

/// `GET /`
fn dashboard() -> Value {
    json!({
        "operationId": "dashboard",
        "summary": "The dashboard",
        "tags": ["dashboard"],
        "security": [],
        "parameters": [
            {
                "$ref": "#/components/parameters/IfNoneMatch"
            }
        ],
        "responses": responses(
            json!({
                "200": {
                    "description": "The dashboard page: job list with live progress, job pages with figures and diagnostics, and a form that submits jobs. Served with a strict content security policy; it asks for a token when the API needs one.",
                    "headers": header_refs(&[("ETag", "ETag")]),
                    "content": {
                        "text/html": {
                            "schema": {
                                "type": "string"
                            }
                        }
                    }
                }
            }),
            &[304, 421, 500, 503],
        )
    })
}

/// `GET /dashboard/app.js`
fn dashboard_script() -> Value {
    json!({
        "operationId": "dashboardScript",
        "summary": "The dashboard's script",
        "tags": ["dashboard"],
        "security": [],
        "parameters": [
            {
                "$ref": "#/components/parameters/IfNoneMatch"
            }
        ],
        "responses": responses(
            json!({
                "200": {
                    "description": "The page's script.",
                    "headers": header_refs(&[("ETag", "ETag")]),
                    "content": {
                        "text/javascript": {
                            "schema": {
                                "type": "string"
                            }
                        }
                    }
                }
            }),
            &[304, 421, 500, 503],
        )
    })
}

/// `GET /dashboard/style.css`
fn dashboard_style() -> Value {
    json!({
        "operationId": "dashboardStyle",
        "summary": "The dashboard's stylesheet",
        "tags": ["dashboard"],
        "security": [],
        "parameters": [
            {
                "$ref": "#/components/parameters/IfNoneMatch"
            }
        ],
        "responses": responses(
            json!({
                "200": {
                    "description": "The page's stylesheet.",
                    "headers": header_refs(&[("ETag", "ETag")]),
                    "content": {
                        "text/css": {
                            "schema": {
                                "type": "string"
                            }
                        }
                    }
                }
            }),
            &[304, 421, 500, 503],
        )
    })
}
