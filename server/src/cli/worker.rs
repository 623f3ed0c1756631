//! `chaoslab worker`: the flags are `worker::WorkerArgs`; this is the glue
//! that sets up logging and the tokio runtime and runs `worker::run`.
//!
//! Logs go to stderr, one line per shard at `info` (filtered by
//! `--log`, CHAOSLAB_LOG or RUST_LOG); stdout carries one line once the worker is
//! registered and listening (`worker NAME running N thread(s)`). A refused
//! configuration, SQLite among them, exits with status 2; a worker that
//! fails while running exits with 1.

use crate::flags::{LegacyVariableError, from_former_variable};
pub use crate::worker::WorkerArgs;
use crate::worker::{WorkerConfig, WorkerConfigError};

/// Why `chaoslab worker` stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    #[error("{0}")]
    Config(#[from] WorkerConfigError),
    #[error("{0}")]
    Log(#[from] super::serve::LogFilterError),
    #[error("{0}")]
    FormerVariable(#[from] LegacyVariableError),
    #[error("cannot start the runtime: {0}")]
    Runtime(std::io::Error),
    #[error("{0:#}")]
    Worker(anyhow::Error),
}

impl WorkerError {
    /// The process exit status for this failure.
    pub fn exit_code(&self) -> u8 {
        match self {
            WorkerError::Config(_) | WorkerError::Log(_) | WorkerError::FormerVariable(_) => 2,
            WorkerError::Runtime(_) | WorkerError::Worker(_) => 1,
        }
    }
}

/// Runs the worker until SIGTERM or Ctrl-C.
pub fn run(mut args: WorkerArgs) -> Result<(), WorkerError> {
    let _flush = super::serve::init_logging(&args.log)?;
    args.database.warn_about_a_password_in_argv();
    // Variables the worker's flags had before they were shared with
    // `serve`, honoured for a release.
    from_former_variable(
        &mut args.shutdown.shutdown_grace_seconds,
        "CHAOSLAB_GRACE_SECONDS",
        "CHAOSLAB_SHUTDOWN_GRACE_SECONDS",
    )?;
    from_former_variable(&mut args.slots, "CHAOSLAB_THREADS", "CHAOSLAB_SLOTS")?;
    let config = WorkerConfig::from_args(&args)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .worker_threads(2)
        .thread_name("chaoslab-io")
        .build()
        .map_err(WorkerError::Runtime)?;
    let outcome = runtime.block_on(crate::worker::run(config));
    // Tasks still blocked on a database that hangs are dropped, not
    // waited for: the stop already kept to its grace.
    runtime.shutdown_timeout(crate::cli::RUNTIME_SHUTDOWN);
    outcome.map_err(WorkerError::Worker)
}
