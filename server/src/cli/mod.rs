//! The `chaoslab` command line: one clap `Cli` with a subcommand per task.
//!
//! `main.rs` only parses and calls [`run`]; each subcommand lives in its own
//! module with its own arguments and error enum, and [`CliError`] gathers
//! those errors so that `main` can print one line and pick the exit status
//! (2 for bad input, as clap does for bad arguments). A new subcommand is a
//! module, a `Command` variant, a `CliError` variant and a match arm.

pub mod bar;
pub mod openapi;
pub mod remote;
pub mod run;
pub mod serve;
pub mod uniformity;
pub mod worker;

/// How long a process that computes waits, once it has stopped, for the
/// runtime's tasks to end before it exits without them.
pub const RUNTIME_SHUTDOWN: std::time::Duration = std::time::Duration::from_millis(500);

/// chaoslab: chaos in under-actuated mechanisms, scored by the uniformity L.
#[derive(Debug, clap::Parser)]
#[command(name = "chaoslab", version, about)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum Command {
    /// The uniformity L of a point file: JSON on stdout.
    Uniformity(uniformity::UniformityArgs),
    /// The HTTP job server with embedded workers and an SQLite queue.
    Serve(Box<serve::ServeArgs>),
    /// A compute-only process: runs the shards of jobs from a shared
    /// PostgreSQL database.
    Worker(worker::WorkerArgs),
    /// Run one job locally: the result JSON on stdout, progress on stderr.
    Run(run::RunArgs),
    /// The OpenAPI document the server serves, generated from the code.
    Openapi(openapi::OpenApiArgs),
    /// The commands for a server elsewhere (submit, status, watch, ...).
    #[command(flatten)]
    Remote(remote::RemoteCommand),
}

/// The bytes of a spec file, or of standard input for `-`: `chaoslab run`
/// and `chaoslab submit` read their spec alike.
pub fn read_spec_bytes(path: &std::path::Path) -> std::io::Result<Vec<u8>> {
    if path.as_os_str() == "-" {
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(&mut std::io::stdin(), &mut bytes)?;
        Ok(bytes)
    } else {
        std::fs::read(path)
    }
}

/// Why a subcommand failed.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    #[error(transparent)]
    Uniformity(#[from] uniformity::UniformityError),
    #[error(transparent)]
    Serve(#[from] serve::ServeError),
    #[error(transparent)]
    Run(#[from] run::RunError),
    #[error(transparent)]
    Remote(#[from] remote::RemoteError),
    #[error(transparent)]
    Worker(#[from] worker::WorkerError),
    #[error(transparent)]
    OpenApi(#[from] openapi::OpenApiError),
}

impl CliError {
    /// The process exit status for this failure.
    pub fn exit_code(&self) -> u8 {
        match self {
            Self::Uniformity(e) => e.exit_code(),
            Self::Serve(e) => e.exit_code(),
            Self::Run(e) => e.exit_code(),
            Self::Remote(e) => e.exit_code(),
            Self::Worker(e) => e.exit_code(),
            Self::OpenApi(e) => e.exit_code(),
        }
    }
}

/// Runs the subcommand `cli` names, writing its result to stdout.
///
/// # Errors
/// The subcommand's error, ready to print as one line.
pub fn run(cli: Cli) -> Result<(), CliError> {
    match cli.command {
        Command::Uniformity(args) => uniformity::run(&args, &mut std::io::stdout().lock())?,
        Command::Serve(args) => serve::run(*args)?,
        Command::Run(args) => run::run(&args)?,
        Command::Remote(command) => remote::run(command)?,
        Command::Worker(args) => worker::run(args)?,
        Command::Openapi(args) => openapi::run(&args, &mut std::io::stdout().lock())?,
    }
    Ok(())
}
