//! `chaoslab serve`: the flags are `config::ServeArgs`; this is the glue
//! that sets up logging and the tokio runtime and runs `serve::run`.
//!
//! Logs go to stderr (stdout carries only the `listening on` line), filtered
//! by CHAOSLAB_LOG or RUST_LOG (default `info`: start-up, job transitions,
//! errors; `info,tower_http=debug` adds one line per request), written off
//! the request path by a logging thread. A refused configuration exits with
//! status 2, like a bad argument; a server that fails while running exits
//! with 1.

pub use crate::config::ServeArgs;
use crate::config::{Config, ConfigError, TOKEN_ENV};
use std::io::IsTerminal;
use tracing_subscriber::EnvFilter;

/// Why `chaoslab serve` stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("{0}")]
    Config(#[from] ConfigError),
    #[error("{0}")]
    Log(#[from] LogFilterError),
    #[error("{0}")]
    FormerVariable(#[from] crate::flags::LegacyVariableError),
    #[error("cannot start the runtime: {0}")]
    Runtime(std::io::Error),
    #[error("{0:#}")]
    Server(anyhow::Error),
}

impl ServeError {
    /// The process exit status for this failure.
    pub fn exit_code(&self) -> u8 {
        match self {
            ServeError::Config(_) | ServeError::Log(_) | ServeError::FormerVariable(_) => 2,
            ServeError::Runtime(_) | ServeError::Server(_) => 1,
        }
    }
}

/// A `--log` filter that does not parse.
#[derive(Debug, thiserror::Error)]
#[error(
    "--log {filter:?} is not a log filter ({reason}); say `info`, `debug` or `info,tower_http=debug`"
)]
pub struct LogFilterError {
    pub filter: String,
    pub reason: String,
}

/// Logs to stderr, filtered by `--log` (CHAOSLAB_LOG), else RUST_LOG, else
/// `info`; the guard flushes what is left at exit.
pub fn init_logging(
    log: &crate::flags::LogArgs,
) -> Result<tracing_appender::non_blocking::WorkerGuard, LogFilterError> {
    let filter = match &log.log {
        Some(text) => EnvFilter::try_new(text).map_err(|e| LogFilterError {
            filter: text.clone(),
            reason: e.to_string(),
        })?,
        None => EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")),
    };
    // Lines are written by a background thread, so a request never waits
    // on the log's file or pipe.
    let (writer, flush) = tracing_appender::non_blocking::NonBlockingBuilder::default()
        .lossy(false)
        .thread_name("chaoslab-log")
        .finish(std::io::stderr());
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(writer)
        .try_init();
    Ok(flush)
}

/// Runs the server until SIGTERM or Ctrl-C.
pub fn run(mut args: ServeArgs) -> Result<(), ServeError> {
    let _flush = init_logging(&args.log)?;
    args.database.warn_about_a_password_in_argv();
    // `--slots` was `--workers`; its former variable is honoured for a
    // release.
    crate::flags::from_former_variable(&mut args.slots, "CHAOSLAB_WORKERS", "CHAOSLAB_SLOTS")?;
    let config = Config::from_args(&args, std::env::var(TOKEN_ENV).ok().as_deref())?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("chaoslab-io")
        .build()
        .map_err(ServeError::Runtime)?;
    let outcome = runtime.block_on(crate::serve::run(config));
    // Tasks still blocked on a database that hangs are dropped, not
    // waited for: the stop already kept to its grace.
    runtime.shutdown_timeout(crate::cli::RUNTIME_SHUTDOWN);
    outcome.map_err(ServeError::Server)
}
