//! The document's reusable parts that belong to the HTTP layer: the
//! bearer scheme, shared parameters and headers, the problem responses
//! (RFC 9457, `application/problem+json`) and the schemas of the server's
//! own resources (the job, its list, the portrait page, the fleet). Job
//! specs and results are the worker's (`chaoslab_worker::study::schema`).

use serde_json::{Value, json};

/// `components.securitySchemes`
pub(super) fn security_schemes() -> Value {
    json!({
        "bearer": {
            "type": "http",
            "scheme": "bearer",
            "description": "Required on every path but /healthz when the server has tokens (CHAOSLAB_TOKEN or --tokens)."
        }
    })
}

/// `components.parameters`
pub(super) fn parameters() -> Value {
    json!({
        "JobId": {
            "name": "id",
            "in": "path",
            "required": true,
            "schema": {
                "type": "string",
                "format": "uuid"
            }
        },
        "IfNoneMatch": {
            "name": "If-None-Match",
            "in": "header",
            "required": false,
            "schema": {
                "type": "string"
            },
            "description": "An ETag from an earlier response: 304 while it still matches."
        },
        "LastEventId": {
            "name": "Last-Event-ID",
            "in": "header",
            "required": false,
            "schema": {
                "type": "string",
                "pattern": "^[0-9]+$"
            },
            "description": "The id of the last event received: the stream resumes right after it (EventSource sends it on reconnect). An id the server no longer holds, or another process's, gets a `resync` event first."
        }
    })
}

/// `components.headers`
pub(super) fn headers() -> Value {
    json!({
        "Location": {
            "description": "The job's URL.",
            "schema": {
                "type": "string"
            }
        },
        "ETag": {
            "description": "Strong validator of the representation.",
            "schema": {
                "type": "string"
            }
        },
        "RetryAfter": {
            "description": "Seconds to wait before polling again (queued or running jobs).",
            "schema": {
                "type": "string",
                "pattern": "^[0-9]+$"
            }
        }
    })
}

/// A response whose body is a problem document.
fn problem_response(description: &str) -> Value {
    json!({
        "description": description,
        "content": {
            "application/problem+json": {
                "schema": {
                    "$ref": "#/components/schemas/Problem"
                }
            }
        }
    })
}

/// `components.responses`
pub(super) fn responses() -> Value {
    json!({
        "BadRequest": problem_response("Malformed JSON, an unreadable body, or a bad query or header value."),
        "Unauthorized": {
            "description": "A missing or invalid bearer token.",
            "content": {
                "application/problem+json": {
                    "schema": {
                        "$ref": "#/components/schemas/Problem"
                    }
                }
            },
            "headers": {
                "WWW-Authenticate": {
                    "schema": {
                        "type": "string"
                    },
                    "required": true
                }
            }
        },
        "NotFound": problem_response("No such job."),
        "Conflict": problem_response("The job's state does not allow this (not finished, already finished, no portrait)."),
        "PayloadTooLarge": problem_response("The body exceeds the server's limit (--max-body-bytes)."),
        "UnsupportedMediaType": problem_response("The body is not sent as application/json."),
        "Unprocessable": problem_response("The job spec is invalid (`errors` lists each field), or an Idempotency-Key was reused for another spec."),
        "InternalError": problem_response("The server failed; details are in its log."),
        "Unavailable": {
            "description": "Try again later: the server is shutting down (problem type `shutting-down`, Retry-After 5); its database does not answer for now, e.g. while PostgreSQL restarts (problem type `database-unavailable`, Retry-After 1; a submission retried with the same Idempotency-Key is safe); or a bounded resource is full (problem type `server-busy`, Retry-After 2: the memory budget for request bodies and held results, --max-inflight-body-bytes, or the request-path CPU pool, --max-request-tasks).",
            "content": {
                "application/problem+json": {
                    "schema": {
                        "$ref": "#/components/schemas/Problem"
                    }
                }
            },
            "headers": {
                "Retry-After": {
                    "description": "Seconds to wait before retrying.",
                    "required": true,
                    "schema": {
                        "type": "string"
                    }
                }
            }
        },
        "NotModified": {
            "description": "The representation still matches If-None-Match.",
            "headers": {
                "ETag": {
                    "$ref": "#/components/headers/ETag"
                }
            }
        },
        "Misdirected": problem_response("The Host header names a host this server does not answer to (`misdirected-request`): without tokens only localhost, 127.0.0.1 and [::1] are served, plus the names given with --allowed-host."),
        "Forbidden": problem_response("A POST without a JSON Content-Type, an Authorization header or an X-Requested-With header (`cross-site-request`): a browser could send it cross-site without a preflight; or a token whose scope does not allow the request, or a job that is not its holder's to change (`forbidden`)."),
        "RequestTimeout": problem_response("The request body did not arrive within --body-read-timeout-seconds of the request's head (`request-timeout`).")
    })
}

/// The schemas of the server's own resources, by name.
pub(super) fn resource_schemas() -> Vec<(&'static str, Value)> {
    vec![
        ("Problem", problem()),
        ("Job", job()),
        ("JobList", joblist()),
        ("Portrait", portrait()),
        ("Models", models()),
        ("Health", health()),
        ("Whoami", whoami()),
        ("Workers", workers()),
        ("Worker", worker()),
        ("Shard", shard()),
    ]
}

/// `Problem`
fn problem() -> Value {
    json!({
        "type": "object",
        "description": "RFC 9457 problem details.",
        "required": ["type", "title", "status", "detail"],
        "properties": {
            "type": {
                "type": "string",
                "format": "uri-reference"
            },
            "title": {
                "type": "string"
            },
            "status": {
                "type": "integer",
                "minimum": 100,
                "maximum": 599
            },
            "detail": {
                "type": "string"
            },
            "instance": {
                "type": "string",
                "format": "uri-reference"
            },
            "errors": {
                "type": "array",
                "items": {
                    "$ref": "#/components/schemas/FieldError"
                },
                "description": "Field errors of a rejected job spec."
            }
        }
    })
}

/// `Job`
fn job() -> Value {
    json!({
        "type": "object",
        "required": ["id", "kind", "status", "progress", "created_at", "started_at", "finished_at", "attempts", "spec_hash", "submitted_by", "error", "timing", "checkpoint", "shards", "links"],
        "properties": {
            "id": {
                "type": "string",
                "format": "uuid"
            },
            "kind": {
                "type": "string",
                "enum": ["simulate", "sweep", "optimize", "analyze"]
            },
            "status": {
                "type": "string",
                "enum": ["queued", "running", "succeeded", "failed", "cancelled"]
            },
            "progress": {
                "type": "object",
                "required": ["done", "total"],
                "properties": {
                    "done": {
                        "type": "integer",
                        "minimum": 0
                    },
                    "total": {
                        "type": "integer",
                        "minimum": 0
                    }
                }
            },
            "created_at": {
                "type": "string",
                "format": "date-time"
            },
            "started_at": {
                "type": ["string", "null"],
                "format": "date-time",
                "description": "Start of the current (or last) attempt."
            },
            "finished_at": {
                "type": ["string", "null"],
                "format": "date-time"
            },
            "attempts": {
                "type": "integer",
                "minimum": 0,
                "description": "Attempts that counted (an attempt interrupted by a shutdown does not)."
            },
            "spec_hash": {
                "type": "string",
                "pattern": "^[0-9a-f]{64}$",
                "description": "SHA-256 of the spec's canonical JSON (keys sorted)."
            },
            "submitted_by": {
                "type": ["string", "null"],
                "description": "The name of the token that submitted the job (its line in the tokens file, or `token-` and its digest's first eight hex digits); null on a server without tokens. Its holder may cancel and delete it, besides an admin."
            },
            "error": {
                "oneOf": [
                    {
                        "$ref": "#/components/schemas/Problem"
                    },
                    {
                        "type": "null"
                    }
                ],
                "description": "Why the job failed."
            },
            "timing": {
                "oneOf": [
                    {
                        "type": "null"
                    },
                    {
                        "type": "object",
                        "required": ["wall_time_seconds", "queued_seconds", "total_seconds"],
                        "properties": {
                            "wall_time_seconds": {
                                "type": ["number", "null"],
                                "description": "Compute time of the attempt that produced the result."
                            },
                            "queued_seconds": {
                                "type": ["number", "null"]
                            },
                            "total_seconds": {
                                "type": "number"
                            }
                        }
                    }
                ]
            },
            "checkpoint": {
                "oneOf": [
                    {
                        "type": "null"
                    },
                    {
                        "type": "object",
                        "required": ["points_restored", "points_computed"],
                        "description": "A finished sweep: points taken from the checkpoint of earlier attempts, and points computed by the last one.",
                        "properties": {
                            "points_restored": {
                                "type": "integer",
                                "minimum": 0
                            },
                            "points_computed": {
                                "type": "integer",
                                "minimum": 0
                            }
                        }
                    }
                ]
            },
            "shards": {
                "oneOf": [
                    {
                        "type": "null"
                    },
                    {
                        "type": "object",
                        "required": ["total", "done", "workers"],
                        "description": "The tasks (shards) the job was cut into so far, how many are done, and how many of those each worker ran.",
                        "properties": {
                            "total": {
                                "type": "integer",
                                "minimum": 0
                            },
                            "done": {
                                "type": "integer",
                                "minimum": 0
                            },
                            "workers": {
                                "type": "object",
                                "additionalProperties": {
                                    "type": "integer",
                                    "minimum": 1
                                },
                                "description": "Shards completed, by worker name."
                            }
                        }
                    }
                ]
            },
            "links": {
                "type": "object",
                "required": ["self", "result", "portrait", "cancel"],
                "properties": {
                    "self": {
                        "type": "string"
                    },
                    "result": {
                        "type": "string"
                    },
                    "portrait": {
                        "type": "string"
                    },
                    "cancel": {
                        "type": "string"
                    }
                }
            }
        }
    })
}

/// `JobList`
fn joblist() -> Value {
    json!({
        "type": "object",
        "required": ["jobs", "next_page_token"],
        "properties": {
            "jobs": {
                "type": "array",
                "items": {
                    "$ref": "#/components/schemas/Job"
                }
            },
            "next_page_token": {
                "type": ["string", "null"],
                "description": "Pass as `page_token` for the next page; null on the last."
            }
        }
    })
}

/// `Portrait`
fn portrait() -> Value {
    json!({
        "type": "object",
        "required": ["job_id", "axes", "units", "total_points", "stride", "points"],
        "properties": {
            "job_id": {
                "type": "string",
                "format": "uuid"
            },
            "point": {
                "type": "integer",
                "minimum": 0,
                "description": "The sweep point, when asked for."
            },
            "axes": {
                "type": "array",
                "items": {
                    "type": "string"
                }
            },
            "units": {
                "type": "array",
                "items": {
                    "type": "string"
                }
            },
            "total_points": {
                "type": "integer",
                "minimum": 0
            },
            "stride": {
                "type": "integer",
                "minimum": 1
            },
            "points": {
                "type": "array",
                "items": {
                    "type": "array",
                    "items": {
                        "type": "number"
                    }
                }
            }
        }
    })
}

/// `Models`
fn models() -> Value {
    json!({
        "type": "object",
        "required": ["models"],
        "properties": {
            "models": {
                "type": "array",
                "items": {
                    "type": "object",
                    "required": ["type", "parameters", "observables", "default_portrait"],
                    "properties": {
                        "type": {
                            "type": "string",
                            "enum": ["five_bar", "duffing", "logistic", "henon", "lorenz"]
                        },
                        "parameters": {
                            "type": "array",
                            "items": {
                                "type": "object",
                                "required": ["name", "unit", "default", "description"],
                                "properties": {
                                    "name": {
                                        "type": "string"
                                    },
                                    "unit": {
                                        "type": "string"
                                    },
                                    "default": {
                                        "type": ["number", "null"],
                                        "description": "null where derived (a mass from its length)"
                                    },
                                    "description": {
                                        "type": "string"
                                    }
                                }
                            }
                        },
                        "observables": {
                            "type": "array",
                            "items": {
                                "type": "object",
                                "required": ["name", "unit"],
                                "properties": {
                                    "name": {
                                        "type": "string"
                                    },
                                    "unit": {
                                        "type": "string"
                                    }
                                }
                            }
                        },
                        "default_portrait": {
                            "type": "array",
                            "items": {
                                "type": "string"
                            }
                        }
                    }
                }
            }
        }
    })
}

/// `Health`
/// `Whoami`
fn whoami() -> Value {
    json!({
        "type": "object",
        "required": ["name", "scope"],
        "properties": {
            "name": {
                "type": ["string", "null"],
                "description": "The token's name; null on a server without tokens."
            },
            "scope": {
                "type": "string",
                "enum": ["read", "submit", "admin"],
                "description": "`read`: every GET. `submit`: also submit jobs, and cancel or delete its own. `admin`: anything. Every request is admin on a server without tokens."
            }
        }
    })
}

fn health() -> Value {
    json!({
        "type": "object",
        "required": ["status", "workers", "running"],
        "properties": {
            "status": {
                "const": "ok"
            },
            "workers": {
                "type": "integer",
                "minimum": 0,
                "description": "Tasks this process runs at once (0: an API-only node)."
            },
            "running": {
                "type": "integer",
                "minimum": 0,
                "description": "Jobs with a task running in this process."
            }
        }
    })
}

/// `Workers`
fn workers() -> Value {
    json!({
        "type": "object",
        "required": ["workers"],
        "properties": {
            "workers": {
                "type": "array",
                "items": {
                    "$ref": "#/components/schemas/Worker"
                }
            }
        }
    })
}

/// `Worker`
fn worker() -> Value {
    json!({
        "type": "object",
        "required": ["name", "role", "host", "pid", "threads", "started_at", "last_heartbeat", "points_done", "current_shards"],
        "description": "A live process that computes: a `chaoslab worker`, or a `chaoslab serve` with embedded workers.",
        "properties": {
            "name": {
                "type": "string"
            },
            "role": {
                "type": "string",
                "enum": ["serve", "worker"]
            },
            "host": {
                "type": "string"
            },
            "pid": {
                "type": "integer",
                "minimum": 0
            },
            "threads": {
                "type": "integer",
                "minimum": 1
            },
            "started_at": {
                "type": "string",
                "format": "date-time"
            },
            "last_heartbeat": {
                "type": "string",
                "format": "date-time"
            },
            "points_done": {
                "type": "integer",
                "minimum": 0,
                "description": "Sweep points and swarm evaluations it computed, and whole jobs it ran (as of its last heartbeat)."
            },
            "current_shards": {
                "type": "array",
                "items": {
                    "$ref": "#/components/schemas/Shard"
                }
            }
        }
    })
}

/// `Shard`
fn shard() -> Value {
    json!({
        "type": "object",
        "required": ["job", "shard", "stage", "kind", "units", "done", "attempt"],
        "properties": {
            "job": {
                "type": "string",
                "format": "uuid"
            },
            "shard": {
                "type": "integer",
                "minimum": 0,
                "description": "The task's number within its job."
            },
            "stage": {
                "type": "integer",
                "minimum": 0,
                "description": "0 for a sweep; a swarm's generation (and, after the last, its finishing step)."
            },
            "kind": {
                "type": "string",
                "enum": ["whole", "units", "finish"]
            },
            "units": {
                "type": "object",
                "required": ["first", "count"],
                "properties": {
                    "first": {
                        "type": "integer",
                        "minimum": 0
                    },
                    "count": {
                        "type": "integer",
                        "minimum": 0
                    }
                }
            },
            "done": {
                "type": "integer",
                "minimum": 0
            },
            "attempt": {
                "type": "integer",
                "minimum": 1
            }
        }
    })
}
