//! `chaoslab run SPEC.json`: one job, locally, exactly as the server would
//! run it.
//!
//! The spec goes through the same `study::parse` and `study::run` as a
//! posted job, so the JSON printed here is byte-for-byte the result the
//! server stores. Progress is drawn on stderr only when stderr is a
//! terminal (a redirected log gets the final summary line alone), and
//! Ctrl-C fires the job's cancel token: the integrators notice within
//! microseconds, and the command exits with status 130 and one line.
//! `--plot FILE.svg` (or `.png`) also draws the result's main figure.

use super::bar::Bar;
use chaoslab_worker::control::{CancelToken, Progress};
use chaoslab_worker::study::{self, JobError, Limits, RunContext};
use std::io::{IsTerminal, Write};
use std::path::PathBuf;

/// Arguments of `chaoslab run`.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// The job spec (JSON); `-` reads standard input.
    pub spec: PathBuf,
    /// Worker threads (default: one per core). Results do not depend on it.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Write the result JSON here instead of standard output.
    #[arg(long, short)]
    pub output: Option<PathBuf>,
    /// Also draw the job's main plot into this file (.svg or .png).
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

/// How `chaoslab run` can fail; each maps to one line and an exit status.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("cannot read {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path} is not JSON: {detail}")]
    Json { path: String, detail: String },
    #[error("invalid spec: {0}")]
    Invalid(#[from] study::SpecError),
    #[error("the job failed: {reason}")]
    Failed { reason: String },
    #[error("cancelled")]
    Cancelled,
    #[error("cannot write the result: {0}")]
    Write(std::io::Error),
    #[error("cannot start the worker pool: {0}")]
    Pool(String),
    #[error("cannot draw the plot: {0}")]
    Plot(#[from] chaoslab_render::plot::PlotError),
}

impl RunError {
    /// 2 for bad input, 1 for a failed computation, 130 for Ctrl-C.
    pub fn exit_code(&self) -> u8 {
        match self {
            RunError::Read { .. } | RunError::Json { .. } | RunError::Invalid(_) => 2,
            RunError::Cancelled => 130,
            RunError::Failed { .. }
            | RunError::Write(_)
            | RunError::Pool(_)
            | RunError::Plot(_) => 1,
        }
    }
}

struct Silent;

impl Progress for Silent {
    fn report(&self, _done: u64, _total: u64) {}
}

/// Reads and checks the spec, straight from its text as the server does.
fn read_job(path: &std::path::Path) -> Result<study::Job, RunError> {
    let name = path.display().to_string();
    let text = super::read_spec_bytes(path).map_err(|source| RunError::Read {
        path: name.clone(),
        source,
    })?;
    study::parse_json(&text, &Limits::default()).map_err(|e| match e {
        study::ParseError::Malformed(detail) => RunError::Json { path: name, detail },
        study::ParseError::Invalid(e) => RunError::Invalid(e),
    })
}

/// Runs the job and prints its result.
pub fn run(args: &RunArgs) -> Result<(), RunError> {
    let job = read_job(&args.spec)?;
    let cancel = CancelToken::new();
    let on_interrupt = cancel.clone();
    // A second handler cannot be installed in the same process (tests call
    // this function more than once): ignore that error, the first works.
    let _ = ctrlc::set_handler(move || on_interrupt.cancel());

    let terminal = std::io::stderr().is_terminal();
    let bar = Bar::new();
    let progress: &dyn Progress = if terminal { &bar } else { &Silent };
    let mut builder = rayon::ThreadPoolBuilder::new();
    if let Some(n) = args.threads {
        builder = builder.num_threads(n);
    }
    let pool = builder.build().map_err(|e| RunError::Pool(e.to_string()))?;
    let outcome = pool.install(|| {
        study::run(
            &job,
            RunContext {
                progress,
                cancel: &cancel,
                checkpoint: None,
            },
        )
    });
    bar.finish();
    let output = outcome.map_err(|e| match e {
        JobError::Invalid(e) => RunError::Invalid(e),
        JobError::Failed { reason } => RunError::Failed { reason },
        JobError::Cancelled => RunError::Cancelled,
    })?;
    let value = serde_json::to_value(&output.result).map_err(|e| RunError::Write(e.into()))?;
    if let Some(path) = &args.plot {
        chaoslab_render::plot::write_plot(&value, path)?;
    }
    let mut bytes = serde_json::to_vec(&output.result).map_err(|e| RunError::Write(e.into()))?;
    bytes.push(b'\n');
    match &args.output {
        Some(path) => std::fs::write(path, &bytes).map_err(RunError::Write)?,
        None => {
            let mut out = std::io::stdout().lock();
            out.write_all(&bytes).map_err(RunError::Write)?;
            out.flush().map_err(RunError::Write)?;
        }
    }
    eprintln!(
        "chaoslab: {} job finished in {:.3} s",
        job.kind().name(),
        output.wall_time.as_secs_f64()
    );
    Ok(())
}
