//! `chaoslab worker`: a compute-only process on any machine that reaches
//! the shared PostgreSQL database. It has no HTTP listener: it claims the
//! shards of jobs that any `chaoslab serve` accepted, runs them on its own
//! single-thread slots, and writes their units and outcomes back under
//! each attempt's fence, exactly as a server's embedded workers do (both
//! run [`chaoslab_queue::dispatch`]).
//!
//! It joins the database's live servers as one more process (a row and a
//! session lock, so its shards go back to the queue at once if it dies),
//! relays its jobs' changes to the API nodes' event streams and hears
//! their cancellations and wake-ups ([`chaoslab_queue::relay`]). On SIGTERM
//! or Ctrl-C it claims nothing more, lets the units in flight finish within
//! `--shutdown-grace-seconds`, puts the rest of each shard back in the
//! queue (taken over at once, not after the lease), leaves the live
//! servers and exits 0. Those steps are `serve`'s too, written once
//! ([`chaoslab_queue::lifecycle`]); a worker's front is only its line on
//! stdout.
//!
//! SQLite is refused: its file is shared by processes on one machine only,
//! where `chaoslab serve` already runs the jobs itself.
//!
//! A hidden `--test-executor` replaces the computation of a sweep point
//! (`sleep:MS`, a point that only sleeps, for the queue's benchmarks;
//! `panic-at:N`, point N panics, for the tests of a failing point).

use crate::config::{ConfigError, QueueTimes};
use crate::flags::seconds;
use crate::flags::{DatabaseArgs, LimitsArgs, LogArgs, QueueArgs, ShutdownArgs};
use chaoslab_queue::dispatch::{DispatchConfig, Dispatcher, Executor, StudyExecutor};
use chaoslab_queue::lifecycle::{self, Front, Process};
use chaoslab_queue::relay::Hears;
use chaoslab_queue::store::url::{parse as database, scheme};
use chaoslab_queue::store::{Database, OpenOptions, ServerInfo, Store};
use chaoslab_worker::control::{CancelToken, StepBudget};
use chaoslab_worker::study::sweep::{PointStatus, SweepPlan, SweepPoint};
use chaoslab_worker::study::{Job, JobError, JobOutput, RunContext};
use clap::Args;
use std::io::Write;
use std::num::NonZeroUsize;
use std::sync::Arc;
use std::time::Duration;

/// Flags of `chaoslab worker`: its own, and the groups it shares with
/// `serve` ([`crate::flags`]).
#[derive(Debug, Clone, Args)]
pub struct WorkerArgs {
    #[command(flatten)]
    pub database: DatabaseArgs,

    /// Slots: shards run at once, one thread each (default: one per
    /// core). `--threads` and CHAOSLAB_THREADS are its former names.
    #[arg(long = "slots", alias = "threads", env = "CHAOSLAB_SLOTS")]
    pub slots: Option<NonZeroUsize>,

    /// This worker's name in `GET /v1/workers` and on the shards it runs
    /// (default: HOST-PID).
    #[arg(long, env = "CHAOSLAB_WORKER_NAME")]
    pub name: Option<String>,

    #[command(flatten)]
    pub queue: QueueArgs,

    #[command(flatten)]
    pub shutdown: ShutdownArgs,

    /// Tasks of tiny jobs (shards under 20 ms) claimed per thread in one
    /// round trip at most (1 to 1024); while shards stay that short the
    /// next claim goes out while these run, so a worker holds up to twice
    /// this many per thread (their leases renewed, a
    /// cancel reaching them; a killed worker's go back with their leases).
    #[arg(long, env = "CHAOSLAB_PREFETCH", default_value_t = chaoslab_queue::dispatch::DEFAULT_PREFETCH,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=1024))]
    pub prefetch: usize,

    #[command(flatten)]
    pub limits: LimitsArgs,

    #[command(flatten)]
    pub log: LogArgs,

    /// Replaces the computation of sweep points: `sleep:MS` or `panic-at:N`
    /// (for the queue's benchmarks and tests).
    #[arg(long, env = "CHAOSLAB_TEST_EXECUTOR", hide = true)]
    pub test_executor: Option<String>,
}

/// A worker's `--shutdown-grace-seconds` when not given: its units may be
/// long, and the rest of each shard goes back to the queue either way.
pub const WORKER_SHUTDOWN_GRACE_SECONDS: f64 = 30.0;

/// A worker's `--database-connections` when not given.
pub const WORKER_DATABASE_CONNECTIONS: u32 = 4;

/// The checked configuration of a worker.
#[derive(Debug, Clone)]
pub struct WorkerConfig {
    pub database: Database,
    pub database_display: String,
    pub open: OpenOptions,
    /// How long start-up waits for the database.
    pub database_wait: Duration,
    pub dispatch: DispatchConfig,
    pub executor: TestExecutor,
}

/// What computes the shards.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TestExecutor {
    /// The worker's own computations.
    Study,
    /// Every sweep point sleeps this long instead of computing.
    Sleep(Duration),
    /// Sweep point N panics.
    PanicAt(usize),
}

/// Why the configuration was refused.
#[derive(Debug, thiserror::Error)]
pub enum WorkerConfigError {
    #[error("{0}")]
    Config(#[from] ConfigError),
    #[error(
        "chaoslab worker needs --database (or CHAOSLAB_DATABASE): the postgres:// URL \
         the API nodes (`chaoslab serve`) use"
    )]
    NoDatabase,
    #[error(
        "chaoslab worker needs the PostgreSQL database the API nodes share (a postgres:// URL): \
         {0:?} is an SQLite file, which only processes on one machine can share, and there \
         `chaoslab serve` runs the jobs itself (--slots N)"
    )]
    Sqlite(String),
    #[error("--slots {0} is more than the 4096 a worker runs")]
    Slots(usize),
    #[error("--name must be 1 to 100 visible characters")]
    Name,
    #[error("--test-executor {0:?}: give sleep:MS or panic-at:N")]
    TestExecutor(String),
}

impl WorkerConfig {
    /// Checks the flags.
    pub fn from_args(args: &WorkerArgs) -> Result<WorkerConfig, WorkerConfigError> {
        // Refused before anything is opened or created: an SQLite path
        // must not leave a directory behind.
        let url = args
            .database
            .database
            .as_deref()
            .ok_or(WorkerConfigError::NoDatabase)?;
        if matches!(scheme(url).as_deref(), None | Some("sqlite")) {
            return Err(WorkerConfigError::Sqlite(url.to_owned()));
        }
        let (database, database_display) = database(url).map_err(ConfigError::from)?;
        let slots = args.slots.map_or_else(
            || std::thread::available_parallelism().map_or(1, NonZeroUsize::get),
            NonZeroUsize::get,
        );
        if slots > 4096 {
            return Err(WorkerConfigError::Slots(slots));
        }
        let name = match &args.name {
            Some(name) => {
                let name = name.trim();
                if name.is_empty() || name.len() > 100 || name.chars().any(char::is_control) {
                    return Err(WorkerConfigError::Name);
                }
                name.to_owned()
            }
            None => chaoslab_queue::instance::default_name(),
        };
        let queue = QueueTimes::check(&args.queue)?;
        let limits = args.limits.limits().map_err(ConfigError::from)?;
        let executor = match args.test_executor.as_deref() {
            None => TestExecutor::Study,
            Some(text) => parse_executor(text)
                .ok_or_else(|| WorkerConfigError::TestExecutor(text.to_owned()))?,
        };
        Ok(WorkerConfig {
            database,
            database_display,
            // A worker submits no jobs: one submission batch.
            open: args
                .database
                .open_options(
                    args.database
                        .database_connections
                        .unwrap_or(WORKER_DATABASE_CONNECTIONS),
                    1,
                )
                .map_err(ConfigError::from)?,
            database_wait: args.database.wait().map_err(ConfigError::from)?,
            dispatch: DispatchConfig {
                workers: slots,
                threads: Some(1),
                name,
                lease: queue.lease,
                heartbeat: queue.heartbeat,
                poll: queue.poll,
                task_history: queue.task_history,
                max_attempts: args.queue.max_attempts,
                grace: seconds(
                    args.shutdown
                        .shutdown_grace_seconds
                        .unwrap_or(WORKER_SHUTDOWN_GRACE_SECONDS),
                    "shutdown-grace-seconds",
                )
                .map_err(ConfigError::from)?,
                worker_nice: args.queue.worker_nice.unwrap_or(0),
                worker_idle: args.queue.worker_idle,
                prefetch: args.prefetch,
                limits,
            },
            executor,
        })
    }
}

fn parse_executor(text: &str) -> Option<TestExecutor> {
    if let Some(ms) = text.strip_prefix("sleep:") {
        return ms
            .parse::<u64>()
            .ok()
            .map(|ms| TestExecutor::Sleep(Duration::from_millis(ms)));
    }
    text.strip_prefix("panic-at:")?
        .parse()
        .ok()
        .map(TestExecutor::PanicAt)
}

/// The hidden executors: the study's own computation except for sweep
/// points.
#[derive(Debug, Clone, Copy)]
struct Stand(TestExecutor);

impl Executor for Stand {
    fn execute(&self, job: &Job, context: RunContext<'_>) -> Result<JobOutput, JobError> {
        StudyExecutor.execute(job, context)
    }

    fn point(
        &self,
        plan: &SweepPlan,
        index: usize,
        cancel: &CancelToken,
        budget: &StepBudget,
    ) -> Result<SweepPoint, JobError> {
        match self.0 {
            TestExecutor::Sleep(pause) => {
                // Sleeps in slices, so a cancel still stops it at once.
                let deadline = std::time::Instant::now() + pause;
                while let Some(left) = deadline.checked_duration_since(std::time::Instant::now()) {
                    if cancel.is_cancelled() {
                        return Err(JobError::Cancelled);
                    }
                    std::thread::sleep(left.min(Duration::from_millis(10)));
                }
                Ok(SweepPoint {
                    index: plan.points[index].index.clone(),
                    params: plan.points[index].params.clone(),
                    status: PointStatus::Failed,
                    uniformity: None,
                    diagnostics: None,
                    error: Some("not computed: the benchmark's sleeping executor".into()),
                    bifurcation: None,
                    indicators: None,
                })
            }
            TestExecutor::PanicAt(n) if n == index => panic!("injected panic at point {index}"),
            _ => StudyExecutor.point(plan, index, cancel, budget),
        }
    }
}

/// Runs the worker until SIGTERM or Ctrl-C.
pub async fn run(config: WorkerConfig) -> anyhow::Result<()> {
    run_with(config, crate::serve::shutdown_signal()).await
}

/// Runs the worker until `shutdown` completes.
pub async fn run_with(
    config: WorkerConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let dispatch = config.dispatch;
    let executor: Arc<dyn Executor> = match config.executor {
        TestExecutor::Study => Arc::new(StudyExecutor),
        other => Arc::new(Stand(other)),
    };
    let front = Announce {
        name: dispatch.name.clone(),
        threads: dispatch.workers,
        database_display: config.database_display.clone(),
    };
    let process = Process {
        database: config.database,
        database_display: config.database_display,
        open: config.open,
        database_wait: config.database_wait,
        info: ServerInfo {
            role: "worker",
            name: dispatch.name.clone(),
            host: chaoslab_queue::instance::host_name(),
            pid: i64::from(std::process::id()),
            threads: i64::try_from(dispatch.workers).unwrap_or(i64::MAX),
        },
        dispatch,
        executor,
        hears: Hears::Control,
    };
    lifecycle::run(process, front, shutdown).await
}

/// A worker's front: no listener, a line on stdout once it runs.
struct Announce {
    name: String,
    threads: usize,
    database_display: String,
}

impl Front for Announce {
    type Running = ();

    async fn start(self, _store: &Store, _dispatcher: &Dispatcher) -> anyhow::Result<()> {
        let Announce {
            name,
            threads,
            database_display,
        } = self;
        {
            let mut stdout = std::io::stdout().lock();
            writeln!(stdout, "worker {name} running {threads} thread(s)")?;
            stdout.flush()?;
        }
        tracing::info!(worker = %name, threads, database = %database_display, "chaoslab worker running");
        Ok(())
    }

    async fn stop((): ()) -> anyhow::Result<()> {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Wrapper {
        #[command(flatten)]
        worker: WorkerArgs,
    }

    fn args(list: &[&str]) -> WorkerArgs {
        let mut argv = vec!["worker"];
        argv.extend_from_slice(list);
        Wrapper::try_parse_from(argv).expect("parses").worker
    }

    #[test]
    fn sqlite_is_refused_with_the_reason_and_nothing_is_created() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("sub/jobs.db");
        for database in [
            path.display().to_string(),
            format!("sqlite://{}", path.display()),
        ] {
            let e =
                WorkerConfig::from_args(&args(&["--database", &database])).expect_err("refused");
            let message = e.to_string();
            assert!(
                matches!(e, WorkerConfigError::Sqlite(_))
                    && message.contains("postgres://")
                    && message.contains("chaoslab serve"),
                "{message}"
            );
        }
        assert!(!dir.path().join("sub").exists());
        assert!(matches!(
            WorkerConfig::from_args(&args(&["--database", "mysql://x/y"])),
            Err(WorkerConfigError::Config(ConfigError::Database(..)))
        ));
    }

    #[test]
    fn a_postgres_url_gives_single_thread_slots_named_as_asked() {
        let config = WorkerConfig::from_args(&args(&[
            "--database",
            "postgres://me:pw@db.lab:5432/jobs",
            "--threads",
            "3",
            "--name",
            "lab-7",
        ]))
        .expect("valid");
        assert_eq!(config.dispatch.workers, 3);
        assert_eq!(config.dispatch.threads, Some(1));
        assert_eq!(config.dispatch.name, "lab-7");
        assert_eq!(config.dispatch.grace, Duration::from_secs(30));
        assert_eq!(config.database_display, "postgres://me@db.lab:5432/jobs");
        assert_eq!(config.executor, TestExecutor::Study);
        let hidden = WorkerConfig::from_args(&args(&[
            "--database",
            "postgres://db/jobs",
            "--test-executor",
            "sleep:200",
        ]))
        .expect("valid");
        assert_eq!(
            hidden.executor,
            TestExecutor::Sleep(Duration::from_millis(200))
        );
        assert!(
            WorkerConfig::from_args(&args(&[
                "--database",
                "postgres://db/jobs",
                "--test-executor",
                "fast",
            ]))
            .is_err()
        );
    }
}
