//! `chaoslab serve`'s configuration: clap flags, each with an environment
//! variable, checked into a [`Config`] before anything starts.
//!
//! The flags are a clap `Args` struct so that the binary's `Command` enum
//! can embed them as the `serve` subcommand; every default works with no
//! configuration at all (loopback, `./data/chaoslab.db`, one worker per
//! core). [`Config::from_args`] is the one place that turns the loose wire
//! values into checked ones (durations, token hashes, the database's
//! connect options), so the rest of the server never sees an unchecked
//! setting and a bad flag fails at start-up with a message, not later.
//!
//! The database is a path or a `sqlite:` URL (SQLite, the default) or a
//! `postgres://` / `postgresql://` URL; the backend is chosen here, once.
//! Anything else that looks like a URL scheme is refused rather than taken
//! as a file name (`postgres:` once became a directory of that name).
//!
//! Every limit the server enforces is a flag here with its default in the
//! help text (docs/SECURITY.md lists them with what each protects). Counts
//! accept scientific notation (`--max-job-steps 1e10`), since that is how
//! the limits are printed in error messages.

use crate::auth::Tokens;
use crate::flags::{DatabaseArgs, LimitsArgs, LogArgs, QueueArgs, ShutdownArgs, seconds};
#[cfg(test)]
use chaoslab_queue::store::url::scheme;
use chaoslab_queue::store::url::{DatabaseUrlError, parse as database};
use chaoslab_queue::store::{Database, OpenOptions};
use chaoslab_worker::study::Limits;
use clap::Args;
use std::net::SocketAddr;
use std::num::NonZeroUsize;
use std::path::PathBuf;
use std::time::Duration;

/// The environment variable with comma-separated plain bearer tokens.
pub const TOKEN_ENV: &str = "CHAOSLAB_TOKEN";

/// `serve`'s database when `--database` is not given.
pub const DEFAULT_DATABASE: &str = "./data/chaoslab.db";

/// `serve`'s `--shutdown-grace-seconds` when not given: requests are short.
pub const SERVE_SHUTDOWN_GRACE_SECONDS: f64 = 10.0;

/// `serve`'s `--worker-nice` when not given: the API keeps the CPU it needs.
pub const SERVE_WORKER_NICE: i32 = 10;

/// Flags of `chaoslab serve`.
#[derive(Debug, Clone, Args)]
pub struct ServeArgs {
    /// Address to listen on; port 0 picks a free port. The first line on
    /// stdout is always `listening on http://ADDR`.
    #[arg(long, env = "CHAOSLAB_BIND", default_value = "127.0.0.1:8080")]
    pub bind: SocketAddr,

    #[command(flatten)]
    pub database: DatabaseArgs,

    /// Submission batches written at once on PostgreSQL (1 to 64, at most
    /// half of --database-connections): while one waits for its commit's
    /// WAL flush, the next is written, and their commits share a flush.
    /// SQLite, with its one writer, always takes one.
    #[arg(long, env = "CHAOSLAB_INSERT_TRANSACTIONS", default_value_t = chaoslab_queue::store::INSERT_TRANSACTIONS,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=64))]
    pub insert_transactions: usize,

    /// Slots: shards run at once (default: one per core). Each slot runs
    /// its shard on a rayon pool of its own (cores / slots threads, at
    /// least one, 2048 in all), so a sweep using all of them does not hold
    /// up the job beside it; the kernel shares the cores between them. 0:
    /// an API-only node, whose jobs `chaoslab worker` processes run.
    /// `--workers` and CHAOSLAB_WORKERS are its former names.
    #[arg(long = "slots", alias = "workers", env = "CHAOSLAB_SLOTS", value_parser = clap::value_parser!(u32).range(0..=4096))]
    pub slots: Option<u32>,

    /// A file of SHA-256 (hex) hashes of bearer tokens, one per line. Plain
    /// tokens may also come from CHAOSLAB_TOKEN (comma-separated).
    #[arg(long, env = "CHAOSLAB_TOKENS", value_name = "FILE")]
    pub tokens: Option<PathBuf>,

    /// Allow listening on a non-loopback address without tokens.
    #[arg(long, env = "CHAOSLAB_INSECURE_NO_AUTH")]
    pub insecure_no_auth: bool,

    /// An origin allowed by CORS (repeat, or comma-separate in the variable;
    /// `*` allows any).
    #[arg(
        long = "cors-origin",
        env = "CHAOSLAB_CORS_ORIGINS",
        value_delimiter = ','
    )]
    pub cors_origins: Vec<String>,

    /// Largest request body in bytes (an analyze upload can be large).
    #[arg(long, env = "CHAOSLAB_MAX_BODY_BYTES", default_value_t = 64 * 1024 * 1024, value_parser = whole_number_usize)]
    pub max_body_bytes: usize,

    /// Bytes of request bodies being read and checked at once, over all
    /// clients; a body that would pass it is refused with 503 and
    /// Retry-After before it is read. Held results count too while they
    /// are streamed out.
    #[arg(long, env = "CHAOSLAB_MAX_INFLIGHT_BODY_BYTES", default_value_t = 256 * 1024 * 1024, value_parser = whole_number_usize)]
    pub max_inflight_body_bytes: usize,

    /// Seconds a client has to send a request's head (the request line and
    /// headers), counted from the connection or from the previous response.
    #[arg(
        long,
        env = "CHAOSLAB_HEADER_READ_TIMEOUT_SECONDS",
        default_value_t = 10.0
    )]
    pub header_read_timeout_seconds: f64,

    /// Seconds a client has to send a whole request body once its head has
    /// arrived (64 MiB at 1.1 MB/s fits in the default).
    #[arg(
        long,
        env = "CHAOSLAB_BODY_READ_TIMEOUT_SECONDS",
        default_value_t = 60.0
    )]
    pub body_read_timeout_seconds: f64,

    /// Seconds an idle kept-alive connection stays open between requests
    /// (at most the header read timeout, which also runs while it waits).
    #[arg(
        long,
        env = "CHAOSLAB_KEEP_ALIVE_TIMEOUT_SECONDS",
        default_value_t = 5.0
    )]
    pub keep_alive_timeout_seconds: f64,

    /// Connections open at once. Kept below the descriptor limit
    /// (RLIMIT_NOFILE) with room for the database; a new connection beyond
    /// it closes the longest-idle one.
    #[arg(long, env = "CHAOSLAB_MAX_CONNECTIONS", default_value_t = 512, value_parser = whole_number_usize)]
    pub max_connections: usize,

    /// Event streams (`GET /v1/events`, `GET /v1/jobs/{id}/events`) open at
    /// once; one more is answered 503 with Retry-After. A stream holds its
    /// connection for as long as it lasts, so the cap stays below the
    /// connection cap (at most three quarters of it) and ordinary requests
    /// always find a connection. Default: a quarter of --max-connections
    /// (none below four connections).
    #[arg(long, env = "CHAOSLAB_MAX_EVENT_STREAMS", value_parser = whole_number_usize)]
    pub max_event_streams: Option<usize>,

    #[command(flatten)]
    pub shutdown: ShutdownArgs,

    /// A Host name (with or without port) served besides localhost,
    /// 127.0.0.1 and [::1], for a reverse proxy (repeat, or
    /// comma-separate in the variable). Without tokens only these names are
    /// served (DNS rebinding); with tokens, giving one turns the check on.
    #[arg(
        long = "allowed-host",
        env = "CHAOSLAB_ALLOWED_HOSTS",
        value_delimiter = ','
    )]
    pub allowed_hosts: Vec<String>,

    /// Request-path computations (a sweep point's portrait, plots, CSV)
    /// running or waiting at once; more are answered 503 with Retry-After.
    #[arg(long, env = "CHAOSLAB_MAX_REQUEST_TASKS", value_parser = whole_number_usize)]
    pub max_request_tasks: Option<usize>,

    /// Bytes of recomputed sweep-point portraits kept in memory.
    #[arg(long, env = "CHAOSLAB_PORTRAIT_CACHE_BYTES", default_value_t = 64 * 1024 * 1024, value_parser = whole_number_usize)]
    pub portrait_cache_bytes: usize,

    /// Largest result (uncompressed JSON bytes) drawn as a plot or written
    /// as CSV; larger ones are served as JSON only.
    #[arg(long, env = "CHAOSLAB_MAX_RENDER_BYTES", default_value_t = 128 * 1024 * 1024, value_parser = whole_number_usize)]
    pub max_render_bytes: usize,

    #[command(flatten)]
    pub queue: QueueArgs,

    /// How often an idle event stream (SSE) sends a keep-alive comment, in
    /// seconds, so proxies and clients do not time it out.
    #[arg(long, env = "CHAOSLAB_SSE_KEEP_ALIVE_SECONDS", default_value_t = 15.0)]
    pub sse_keep_alive_seconds: f64,

    #[command(flatten)]
    pub limits: LimitsArgs,

    #[command(flatten)]
    pub log: LogArgs,
}

/// Why the configuration was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("--database {0}")]
    Database(#[from] DatabaseUrlError),
    #[error("{0}")]
    Tokens(#[from] crate::auth::TokenError),
    #[error(
        "refusing to listen on {0} without authentication: configure tokens \
         (--tokens FILE or CHAOSLAB_TOKEN) or pass --insecure-no-auth"
    )]
    InsecureBind(SocketAddr),
    #[error("--{0} must be a positive number of seconds")]
    Duration(&'static str),
    #[error("--heartbeat-seconds must be shorter than --lease-seconds")]
    HeartbeatNotShorter,
    #[error("--max-attempts must be at least 1")]
    MaxAttempts,
    #[error("--cors-origin {0:?} is not a valid origin")]
    CorsOrigin(String),
    #[error("--max-body-bytes must be at least 1024")]
    BodyLimit,
    #[error("--max-inflight-body-bytes must be at least --max-body-bytes")]
    InflightLimit,
    #[error(
        "--keep-alive-timeout-seconds must not exceed --header-read-timeout-seconds (the header timer also runs while a connection waits for its next request)"
    )]
    KeepAliveLonger,
    #[error("--{0} must be at least 1")]
    Zero(&'static str),
    #[error(
        "--max-event-streams must be below --max-connections (a stream holds its connection, and ordinary requests need some)"
    )]
    StreamsNotBelowConnections,
    #[error("--slots {0} is more than the 4096 a server runs")]
    Slots(u32),
    #[error("--allowed-host {0:?} is not a host name")]
    AllowedHost(String),
}

pub use crate::flags::{whole_number, whole_number_usize};

/// How the HTTP listener treats connections.
#[derive(Debug, Clone)]
pub struct HttpLimits {
    pub header_read_timeout: Duration,
    pub body_read_timeout: Duration,
    pub keep_alive_timeout: Duration,
    pub max_connections: usize,
    /// Event streams open at once (lowered with the connection cap:
    /// [`crate::listener::Caps`]).
    pub max_event_streams: usize,
    pub shutdown_grace: Duration,
    /// Host names served (lowercase, without port), when checked at all.
    pub allowed_hosts: Option<Vec<String>>,
    pub max_inflight_body_bytes: usize,
    pub max_request_tasks: usize,
    pub portrait_cache_bytes: usize,
    pub max_render_bytes: usize,
    /// Descriptors the database's connections take (the pool, and on
    /// PostgreSQL the lock and notification connections; on SQLite the
    /// writer and the checkpointer), kept free below RLIMIT_NOFILE.
    pub database_descriptors: u64,
}

/// The Host names every server answers to (loopback).
pub const LOOPBACK_HOSTS: [&str; 3] = ["localhost", "127.0.0.1", "[::1]"];

/// A Host value's name, lowercase, without its port; `None` when it is not
/// a host name at all.
pub fn host_name(value: &str) -> Option<String> {
    let value = value.trim().to_ascii_lowercase();
    let name = if let Some(rest) = value.strip_prefix('[') {
        let end = rest.find(']')?;
        let after = &rest[end + 1..];
        if !(after.is_empty() || after.strip_prefix(':').is_some_and(is_port)) {
            return None;
        }
        format!("[{}]", &rest[..end])
    } else {
        match value.rsplit_once(':') {
            Some((name, port)) if is_port(port) => name.to_owned(),
            Some(_) => return None,
            None => value,
        }
    };
    let valid = match name.strip_prefix('[').and_then(|n| n.strip_suffix(']')) {
        Some(address) => {
            !address.is_empty()
                && address
                    .chars()
                    .all(|c| c.is_ascii_hexdigit() || matches!(c, ':' | '.'))
        }
        None => {
            !name.is_empty()
                && name.len() <= 255
                && name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | '_'))
        }
    };
    valid.then_some(name)
}

fn is_port(text: &str) -> bool {
    !text.is_empty() && text.len() <= 5 && text.bytes().all(|b| b.is_ascii_digit())
}

/// Who may call the API.
#[derive(Debug, Clone)]
pub enum CorsOrigins {
    None,
    Any,
    List(Vec<axum::http::HeaderValue>),
}

/// The checked configuration.
#[derive(Debug, Clone)]
pub struct Config {
    pub bind: SocketAddr,
    pub database: Database,
    /// The database as logged: a PostgreSQL URL without its password.
    pub database_display: String,
    /// How the store is opened: its pool, deadlines, submission batches.
    pub open: OpenOptions,
    /// How long start-up waits for the database.
    pub database_wait: Duration,
    /// Shards run at once (`--slots`).
    pub slots: usize,
    pub tokens: Option<Tokens>,
    pub cors: CorsOrigins,
    pub max_body_bytes: usize,
    pub lease: Duration,
    pub heartbeat: Duration,
    pub poll: Duration,
    pub task_history: Duration,
    pub sse_keep_alive: Duration,
    pub max_attempts: u32,
    pub worker_nice: i32,
    pub worker_idle: bool,
    pub limits: Limits,
    pub http: HttpLimits,
}

impl From<crate::flags::NotSeconds> for ConfigError {
    fn from(e: crate::flags::NotSeconds) -> Self {
        ConfigError::Duration(e.0)
    }
}

impl From<crate::flags::ZeroLimit> for ConfigError {
    fn from(zero: crate::flags::ZeroLimit) -> Self {
        ConfigError::Zero(zero.0)
    }
}

/// The queue's checked times, shared by `serve` and `worker`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct QueueTimes {
    pub lease: Duration,
    pub heartbeat: Duration,
    pub poll: Duration,
    pub task_history: Duration,
}

impl QueueTimes {
    /// Checks the queue flags: positive times, a heartbeat inside the
    /// lease, at least one attempt.
    pub fn check(args: &QueueArgs) -> Result<QueueTimes, ConfigError> {
        let lease = seconds(args.lease_seconds, "lease-seconds")?;
        let heartbeat = seconds(args.heartbeat_seconds, "heartbeat-seconds")?;
        if heartbeat >= lease {
            return Err(ConfigError::HeartbeatNotShorter);
        }
        if args.max_attempts == 0 {
            return Err(ConfigError::MaxAttempts);
        }
        Ok(QueueTimes {
            lease,
            heartbeat,
            poll: seconds(args.poll_seconds, "poll-seconds")?,
            task_history: seconds(args.task_history_seconds, "task-history-seconds")?,
        })
    }
}

impl Config {
    /// Checks the flags; `plain_tokens` is the value of CHAOSLAB_TOKEN.
    pub fn from_args(args: &ServeArgs, plain_tokens: Option<&str>) -> Result<Config, ConfigError> {
        let tokens = tokens_of(args, plain_tokens)?;
        if tokens.is_none() && !args.bind.ip().is_loopback() && !args.insecure_no_auth {
            return Err(ConfigError::InsecureBind(args.bind));
        }
        let queue = QueueTimes::check(&args.queue)?;
        let limits = args.limits.limits()?;
        let cors = cors_of(&args.cors_origins)?;
        let cores = std::thread::available_parallelism().map_or(1, NonZeroUsize::get);
        // Checked before the database is parsed, which creates its folder.
        let mut http = http_limits(args, tokens.is_some(), cores)?;
        let slots = match args.slots {
            Some(n) if n > 4096 => return Err(ConfigError::Slots(n)),
            Some(n) => n as usize,
            None => cores,
        };
        let database_path = args
            .database
            .database
            .as_deref()
            .unwrap_or(DEFAULT_DATABASE);
        let (database, database_display) = database(database_path)?;
        let database_connections = args.database.database_connections.unwrap_or(
            if matches!(database, Database::Postgres(_)) {
                16
            } else {
                4
            },
        );
        http.database_descriptors = u64::from(database_connections) + 2;
        Ok(Config {
            bind: args.bind,
            database_display,
            open: args
                .database
                .open_options(database_connections, args.insert_transactions)?,
            database_wait: args.database.wait()?,
            slots,
            tokens,
            cors,
            max_body_bytes: args.max_body_bytes,
            lease: queue.lease,
            heartbeat: queue.heartbeat,
            poll: queue.poll,
            task_history: queue.task_history,
            sse_keep_alive: seconds(args.sse_keep_alive_seconds, "sse-keep-alive-seconds")?,
            max_attempts: args.queue.max_attempts,
            worker_nice: args.queue.worker_nice.unwrap_or(SERVE_WORKER_NICE),
            worker_idle: args.queue.worker_idle,
            database,
            limits,
            http,
        })
    }
}

/// The bearer tokens: the file's and CHAOSLAB_TOKEN's together.
fn tokens_of(args: &ServeArgs, plain_tokens: Option<&str>) -> Result<Option<Tokens>, ConfigError> {
    let mut tokens = match &args.tokens {
        Some(path) => Some(Tokens::from_file(path)?),
        None => None,
    };
    if let Some(plain) = plain_tokens.filter(|s| !s.trim().is_empty()) {
        let from_env = Tokens::from_plain(plain)?;
        tokens = Some(match tokens {
            Some(file) => file.union(from_env),
            None => from_env,
        });
    }
    Ok(tokens)
}

/// The CORS origins: none, any (`*`), or a list of `http(s)://` origins.
fn cors_of(origins: &[String]) -> Result<CorsOrigins, ConfigError> {
    let origins: Vec<&str> = origins
        .iter()
        .map(|s| s.trim())
        .filter(|s| !s.is_empty())
        .collect();
    if origins.is_empty() {
        return Ok(CorsOrigins::None);
    }
    if origins.contains(&"*") {
        return Ok(CorsOrigins::Any);
    }
    let list = origins
        .iter()
        .map(|o| {
            axum::http::HeaderValue::from_str(o)
                .ok()
                .filter(|_| o.starts_with("http://") || o.starts_with("https://"))
                .ok_or_else(|| ConfigError::CorsOrigin((*o).to_owned()))
        })
        .collect::<Result<_, _>>()?;
    Ok(CorsOrigins::List(list))
}

/// The Host names served, when they are checked: without tokens the check
/// is what stops DNS rebinding; with tokens it is on when names are given.
fn allowed_hosts_of(names: &[String], tokens: bool) -> Result<Option<Vec<String>>, ConfigError> {
    let mut allowed: Vec<String> = Vec::new();
    for host in names.iter().map(|h| h.trim()).filter(|h| !h.is_empty()) {
        allowed.push(host_name(host).ok_or_else(|| ConfigError::AllowedHost(host.to_owned()))?);
    }
    if tokens && allowed.is_empty() {
        return Ok(None);
    }
    allowed.extend(LOOPBACK_HOSTS.iter().map(|h| (*h).to_owned()));
    Ok(Some(allowed))
}

/// The listener's limits, checked against each other.
/// `database_descriptors` is left for the caller, who knows the database.
fn http_limits(args: &ServeArgs, tokens: bool, cores: usize) -> Result<HttpLimits, ConfigError> {
    if args.max_body_bytes < 1024 {
        return Err(ConfigError::BodyLimit);
    }
    if args.max_inflight_body_bytes < args.max_body_bytes {
        return Err(ConfigError::InflightLimit);
    }
    let header_read_timeout = seconds(
        args.header_read_timeout_seconds,
        "header-read-timeout-seconds",
    )?;
    let keep_alive_timeout = seconds(
        args.keep_alive_timeout_seconds,
        "keep-alive-timeout-seconds",
    )?;
    if keep_alive_timeout > header_read_timeout {
        return Err(ConfigError::KeepAliveLonger);
    }
    for (flag, value) in [
        ("max-connections", args.max_connections),
        ("max-event-streams", args.max_event_streams.unwrap_or(1)),
        ("max-request-tasks", args.max_request_tasks.unwrap_or(1)),
    ] {
        if value == 0 {
            return Err(ConfigError::Zero(flag));
        }
    }
    let max_event_streams = args.max_event_streams.unwrap_or(args.max_connections / 4);
    if max_event_streams >= args.max_connections {
        return Err(ConfigError::StreamsNotBelowConnections);
    }
    Ok(HttpLimits {
        header_read_timeout,
        body_read_timeout: seconds(args.body_read_timeout_seconds, "body-read-timeout-seconds")?,
        keep_alive_timeout,
        max_connections: args.max_connections,
        max_event_streams,
        shutdown_grace: seconds(
            args.shutdown
                .shutdown_grace_seconds
                .unwrap_or(SERVE_SHUTDOWN_GRACE_SECONDS),
            "shutdown-grace-seconds",
        )?,
        allowed_hosts: allowed_hosts_of(&args.allowed_hosts, tokens)?,
        max_inflight_body_bytes: args.max_inflight_body_bytes,
        // Two per core: as many running as there are cores, as many
        // again waiting.
        max_request_tasks: args.max_request_tasks.unwrap_or(2 * cores),
        portrait_cache_bytes: args.portrait_cache_bytes,
        max_render_bytes: args.max_render_bytes,
        database_descriptors: 0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Wrapper {
        #[command(flatten)]
        serve: ServeArgs,
    }

    fn args(list: &[&str]) -> ServeArgs {
        let mut argv = vec!["serve"];
        argv.extend_from_slice(list);
        Wrapper::try_parse_from(argv).expect("parses").serve
    }

    #[test]
    fn defaults_need_nothing() {
        let dir = tempfile::tempdir().expect("tempdir");
        let db = dir.path().join("sub/dir/jobs.db");
        let a = args(&["--database", db.to_str().expect("utf-8")]);
        let config = Config::from_args(&a, None).expect("valid");
        assert_eq!(config.bind.to_string(), "127.0.0.1:8080");
        assert!(config.slots >= 1);
        assert!(config.tokens.is_none());
        assert_eq!(config.lease, Duration::from_secs(30));
        assert!(
            db.parent().expect("parent").is_dir(),
            "the directory is created"
        );
        assert_eq!(config.limits, Limits::default());
    }

    #[test]
    fn non_loopback_needs_tokens_or_the_insecure_flag() {
        let dir = tempfile::tempdir().expect("tempdir");
        let db = dir.path().join("a.db");
        let db = db.to_str().expect("utf-8");
        let open = args(&["--bind", "0.0.0.0:0", "--database", db]);
        assert!(matches!(
            Config::from_args(&open, None),
            Err(ConfigError::InsecureBind(_))
        ));
        assert!(Config::from_args(&open, Some("s3cret")).is_ok());
        let insecure = args(&[
            "--bind",
            "0.0.0.0:0",
            "--database",
            db,
            "--insecure-no-auth",
        ]);
        assert!(Config::from_args(&insecure, None).is_ok());
    }

    #[test]
    fn bad_values_are_refused() {
        let dir = tempfile::tempdir().expect("tempdir");
        let db = dir.path().join("a.db");
        let db = db.to_str().expect("utf-8");
        type Case<'a> = (&'a [&'a str], fn(&ConfigError) -> bool);
        let cases: [Case<'_>; 9] = [
            (&["--keep-alive-timeout-seconds", "20"], |e| {
                matches!(e, ConfigError::KeepAliveLonger)
            }),
            (&["--max-inflight-body-bytes", "2048"], |e| {
                matches!(e, ConfigError::InflightLimit)
            }),
            (&["--max-job-steps", "0"], |e| {
                matches!(e, ConfigError::Zero("max-job-steps"))
            }),
            (&["--allowed-host", "bad host!"], |e| {
                matches!(e, ConfigError::AllowedHost(_))
            }),
            (&["--lease-seconds", "1", "--heartbeat-seconds", "2"], |e| {
                matches!(e, ConfigError::HeartbeatNotShorter)
            }),
            (&["--lease-seconds", "0"], |e| {
                matches!(e, ConfigError::Duration(_))
            }),
            (&["--max-attempts", "0"], |e| {
                matches!(e, ConfigError::MaxAttempts)
            }),
            (&["--cors-origin", "not an origin"], |e| {
                matches!(e, ConfigError::CorsOrigin(_))
            }),
            (&["--max-body-bytes", "10"], |e| {
                matches!(e, ConfigError::BodyLimit)
            }),
        ];
        for (flags, expected) in cases {
            let mut list = vec!["--database", db];
            list.extend_from_slice(flags);
            let error = Config::from_args(&args(&list), None).expect_err("refused");
            assert!(expected(&error), "{flags:?}: {error}");
        }
        for unknown in [
            "mysql://root@localhost/jobs",
            "https://example.invalid/x",
            "file:jobs.db",
        ] {
            let error =
                Config::from_args(&args(&["--database", unknown]), None).expect_err("refused");
            assert!(
                matches!(error, ConfigError::Database(..))
                    && error.to_string().contains("unknown scheme"),
                "{unknown}: {error}"
            );
        }
        let secret = args(&["--database", "mysql://me:hunter2@db/jobs"]);
        let error = Config::from_args(&secret, None).expect_err("refused");
        assert!(!error.to_string().contains("hunter2"), "{error}");
        let memory = args(&["--database", "sqlite::memory:"]);
        assert!(matches!(
            Config::from_args(&memory, None),
            Err(ConfigError::Database(..))
        ));
    }

    #[test]
    fn postgres_urls_choose_the_second_backend_and_create_nothing() {
        let dir = tempfile::tempdir().expect("tempdir");
        let before = std::env::current_dir().expect("cwd");
        for url in [
            "postgres://chaoslab:s3cret@db.example:5433/jobs",
            "postgresql://chaoslab:s3cret@db.example:5433/jobs",
            "POSTGRES://chaoslab:s3cret@db.example:5433/jobs",
        ] {
            let config = Config::from_args(&args(&["--database", url]), None).expect("valid");
            let Database::Postgres(options) = &config.database else {
                panic!("{url}: not PostgreSQL");
            };
            assert_eq!(
                (options.get_host(), options.get_port()),
                ("db.example", 5433)
            );
            assert_eq!(
                config.database_display,
                "postgres://chaoslab@db.example:5433/jobs"
            );
        }
        assert!(!before.join("postgres:").exists() && !before.join("postgresql:").exists());
        // A drive letter is a path, not a scheme.
        assert_eq!(scheme("C:\\jobs.db"), None);
        assert_eq!(scheme("./a:b.db"), None);
        drop(dir);
    }

    #[test]
    fn sqlite_urls_and_cors_lists() {
        let dir = tempfile::tempdir().expect("tempdir");
        let url = format!("sqlite://{}/x/y.db", dir.path().display());
        let a = args(&[
            "--database",
            &url,
            "--cors-origin",
            "https://a.example,http://b.example:8000",
        ]);
        let config = Config::from_args(&a, None).expect("valid");
        assert!(dir.path().join("x").is_dir());
        assert!(matches!(config.cors, CorsOrigins::List(ref v) if v.len() == 2));
        let any = args(&["--database", &url, "--cors-origin", "*"]);
        assert!(matches!(
            Config::from_args(&any, None).expect("valid").cors,
            CorsOrigins::Any
        ));
    }

    #[test]
    fn counts_take_scientific_notation_and_hosts_lose_their_port() {
        assert_eq!(whole_number("10000"), Ok(10_000));
        assert_eq!(whole_number("1e10"), Ok(10_000_000_000));
        assert_eq!(whole_number("5.0e7"), Ok(50_000_000));
        assert!(whole_number("1.5").is_err() && whole_number("-1").is_err());
        assert!(whole_number("1e30").is_err() && whole_number("inf").is_err());
        assert_eq!(host_name("LocalHost:8080").as_deref(), Some("localhost"));
        assert_eq!(host_name("[::1]:8080").as_deref(), Some("[::1]"));
        assert_eq!(host_name("127.0.0.1").as_deref(), Some("127.0.0.1"));
        assert_eq!(
            host_name("lab.example.org").as_deref(),
            Some("lab.example.org")
        );
        assert_eq!(host_name("a:b"), None);
        assert_eq!(host_name("evil.example:80:80"), None);
        assert_eq!(host_name(""), None);
        let dir = tempfile::tempdir().expect("tempdir");
        let db = dir.path().join("a.db");
        let db = db.to_str().expect("utf-8");
        let open = Config::from_args(&args(&["--database", db]), None).expect("valid");
        let hosts = open.http.allowed_hosts.expect("checked without tokens");
        assert!(hosts.iter().any(|h| h == "localhost"));
        let with_tokens = Config::from_args(&args(&["--database", db]), Some("t")).expect("valid");
        assert!(with_tokens.http.allowed_hosts.is_none());
        let proxied = Config::from_args(
            &args(&["--database", db, "--allowed-host", "lab.example:443"]),
            Some("t"),
        )
        .expect("valid");
        assert!(
            proxied
                .http
                .allowed_hosts
                .expect("checked")
                .contains(&"lab.example".to_owned())
        );
        let limits = Config::from_args(&args(&["--database", db, "--max-job-steps", "1e9"]), None)
            .expect("valid")
            .limits;
        assert_eq!(limits.max_job_steps, 1_000_000_000);
    }
}
