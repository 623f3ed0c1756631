//! `chaoslab worker`: the flags are `worker::WorkerArgs`; this is the glue
//! that sets up logging and the tokio runtime and runs `worker::run`.
//!
//! Logs go to stderr, one line per shard at `info` (filtered by
//! `--log`, CHAOSLAB_LOG or RUST_LOG); stdout carries one line once the worker is
//! registered and listening (`worker NAME running N thread(s)`). A refused
//! configuration, SQLite among them, exits with status 2; a worker that
//! fails while running exits with 1.

pub use crate::worker::WorkerArgs;
use crate::worker::{WorkerConfig, WorkerConfigError};

/// The worker's grace variable before the flags were shared with `serve`.
const LEGACY_GRACE_ENV: &str = "CHAOSLAB_GRACE_SECONDS";

/// Why `chaoslab worker` stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    #[error("{0}")]
    Config(#[from] WorkerConfigError),
    #[error("{0}")]
    Log(#[from] super::serve::LogFilterError),
    #[error("CHAOSLAB_GRACE_SECONDS {0:?} is not a number of seconds")]
    LegacyGrace(String),
    #[error("cannot start the runtime: {0}")]
    Runtime(std::io::Error),
    #[error("{0:#}")]
    Worker(anyhow::Error),
}

impl WorkerError {
    /// The process exit status for this failure.
    pub fn exit_code(&self) -> u8 {
        match self {
            WorkerError::Config(_) | WorkerError::Log(_) | WorkerError::LegacyGrace(_) => 2,
            WorkerError::Runtime(_) | WorkerError::Worker(_) => 1,
        }
    }
}

/// Runs the worker until SIGTERM or Ctrl-C.
pub fn run(mut args: WorkerArgs) -> Result<(), WorkerError> {
    let _flush = super::serve::init_logging(&args.log)?;
    // The worker's grace was once read from CHAOSLAB_GRACE_SECONDS; it is
    // still honoured, for a release, when the shared variable is not set.
    if args.shutdown.shutdown_grace_seconds.is_none()
        && let Ok(text) = std::env::var(LEGACY_GRACE_ENV)
    {
        let seconds = text
            .trim()
            .parse()
            .map_err(|_| WorkerError::LegacyGrace(text.clone()))?;
        tracing::warn!("{LEGACY_GRACE_ENV} is deprecated: set CHAOSLAB_SHUTDOWN_GRACE_SECONDS");
        args.shutdown.shutdown_grace_seconds = Some(seconds);
    }
    let config = WorkerConfig::from_args(&args)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .worker_threads(2)
        .thread_name("chaoslab-io")
        .build()
        .map_err(WorkerError::Runtime)?;
    runtime
        .block_on(crate::worker::run(config))
        .map_err(WorkerError::Worker)
}
