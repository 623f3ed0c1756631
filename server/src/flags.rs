//! The flag groups every process that runs jobs shares, declared once.
//!
//! `chaoslab serve` and `chaoslab worker` both open the database, lease and
//! heartbeat shards, check specs against the job limits, log and shut down
//! within a grace. Each of those concerns is one clap `Args` struct here,
//! embedded with `#[command(flatten)]` by both subcommands, so that a flag,
//! its environment variable, its parser and its default cannot drift
//! between the two (they once did: the worker had no `--max-job-steps`, and
//! `CHAOSLAB_MAX_STEPS=1e10` parsed for `serve` only). Where the two
//! processes want different defaults (a worker's grace is longer, its
//! threads are not niced), the flag is optional here and each process's
//! configuration fills in its own default, named in the help text. A test
//! (`cli::tests`) holds every shared flag equal in both subcommands.
//!
//! Counts accept scientific notation (`--max-job-steps 1e10`), since that
//! is how the limits are printed in error messages.

use chaoslab_queue::store::OpenOptions;
use chaoslab_worker::study::Limits;
use clap::Args;
use std::time::Duration;

/// Where the jobs are stored, and how the process talks to it.
#[derive(Debug, Clone, Args)]
pub struct DatabaseArgs {
    /// The database: an SQLite file (a path or a `sqlite:` URL; the
    /// directory is created) or PostgreSQL (`postgres://user:password@host/db`),
    /// which any number of servers and workers may share. `serve` defaults
    /// to `./data/chaoslab.db`; `worker` needs the PostgreSQL URL the API
    /// nodes use.
    #[arg(long, env = "CHAOSLAB_DATABASE")]
    pub database: Option<String>,

    /// Connections to the database: SQLite's readers beside its one
    /// writer (serve: 4), or the process's whole PostgreSQL pool (serve:
    /// 16, worker: 4; each process also holds two of its own, for
    /// notifications and its liveness lock; mind the database's
    /// `max_connections` over all processes).
    #[arg(long, env = "CHAOSLAB_DATABASE_CONNECTIONS",
          value_parser = clap::value_parser!(u32).range(1..=1000))]
    pub database_connections: Option<u32>,

    /// The longest one database call may take, in seconds, its wait for a
    /// connection included (at most 3 s of it): past it the call fails as
    /// unavailable, and a request is answered 503 with Retry-After. On
    /// PostgreSQL a statement that runs as long is cancelled by the
    /// database too (`statement_timeout`). A database that hangs cannot
    /// hold a request, a heartbeat or a shutdown longer.
    #[arg(
        long,
        env = "CHAOSLAB_DATABASE_TIMEOUT_SECONDS",
        default_value_t = 10.0
    )]
    pub database_timeout_seconds: f64,

    /// How long start-up waits for a PostgreSQL database it cannot reach
    /// yet (refused, starting up, out of connections), in seconds, trying
    /// again with back-off and logging why; 0 gives up at the first
    /// failure. A refusal that waiting cannot cure (authentication) ends
    /// the start at once.
    #[arg(long, env = "CHAOSLAB_DATABASE_WAIT_SECONDS", default_value_t = 180.0)]
    pub database_wait_seconds: f64,

    /// How long a PostgreSQL session may sit idle inside a transaction
    /// before the database ends it, in seconds: a process cut off from the
    /// network (or stopped) between two statements of a transaction would
    /// otherwise hold its row locks until TCP notices, and the reaper that
    /// hands its shards over would wait behind them.
    #[arg(
        long,
        env = "CHAOSLAB_DATABASE_IDLE_TRANSACTION_SECONDS",
        default_value_t = 10.0
    )]
    pub database_idle_transaction_seconds: f64,
}

/// The longest wait for a connection within a database call's deadline.
pub const DATABASE_ACQUIRE_TIMEOUT: Duration = Duration::from_secs(3);

impl DatabaseArgs {
    /// The store's options from these flags; the pool's size and the
    /// submission batches are each process's own.
    pub fn open_options(
        &self,
        connections: u32,
        insert_transactions: usize,
    ) -> Result<OpenOptions, NotSeconds> {
        let call_timeout = seconds(self.database_timeout_seconds, "database-timeout-seconds")?;
        Ok(OpenOptions {
            connections,
            acquire_timeout: call_timeout.min(DATABASE_ACQUIRE_TIMEOUT),
            call_timeout,
            idle_transaction: seconds(
                self.database_idle_transaction_seconds,
                "database-idle-transaction-seconds",
            )?,
            insert_transactions,
        })
    }

    /// Warns when the database's password was given on the command line,
    /// where `ps` (and Slurm's `sacct`) show it to everyone on the machine.
    pub fn warn_about_a_password_in_argv(&self) {
        let Some(given) = &self.database else {
            return;
        };
        let from_environment = std::env::var("CHAOSLAB_DATABASE").is_ok_and(|v| v == *given);
        if !from_environment && chaoslab_queue::store::url::has_password(given) {
            tracing::warn!(
                "the database password is on the command line, where ps shows it: \
                 put the URL in CHAOSLAB_DATABASE, or the password in PGPASSWORD or a \
                 PGPASSFILE (~/.pgpass)"
            );
        }
    }

    /// How long start-up waits for the database.
    pub fn wait(&self) -> Result<Duration, NotSeconds> {
        if !(self.database_wait_seconds.is_finite()
            && (0.0..1e9).contains(&self.database_wait_seconds))
        {
            return Err(NotSeconds("database-wait-seconds"));
        }
        Ok(Duration::from_secs_f64(self.database_wait_seconds))
    }
}

/// How shards are leased, renewed, retried and run.
#[derive(Debug, Clone, Args)]
pub struct QueueArgs {
    /// How long a claimed shard stays leased without a heartbeat, in
    /// seconds: a process cut off from the database for longer loses its
    /// shards to the others, and writes nothing once it is back.
    #[arg(long, env = "CHAOSLAB_LEASE_SECONDS", default_value_t = 30.0)]
    pub lease_seconds: f64,

    /// How often running shards renew their lease, in seconds.
    #[arg(long, env = "CHAOSLAB_HEARTBEAT_SECONDS", default_value_t = 5.0)]
    pub heartbeat_seconds: f64,

    /// How often the queue is polled when nothing wakes it, in seconds.
    #[arg(long, env = "CHAOSLAB_POLL_SECONDS", default_value_t = 1.0)]
    pub poll_seconds: f64,

    /// How long the shards (task rows) of a finished job stay in the
    /// database, in seconds, before they are deleted; its job row keeps
    /// the shard counts and who ran them, and its result stays.
    #[arg(long, env = "CHAOSLAB_TASK_HISTORY_SECONDS", default_value_t = 600.0)]
    pub task_history_seconds: f64,

    /// Attempts a shard gets when a process fails it (a panic outside the
    /// computation, a store error, a dead process); a job's own failures
    /// are never retried.
    #[arg(long, env = "CHAOSLAB_MAX_ATTEMPTS", default_value_t = 3)]
    pub max_attempts: u32,

    /// Nice value of the compute threads (0 to 19; 0 leaves them alone),
    /// so that computations never starve the API of CPU (Linux only).
    /// serve: 10, worker: 0.
    #[arg(long, env = "CHAOSLAB_WORKER_NICE", value_parser = clap::value_parser!(i32).range(0..=19))]
    pub worker_nice: Option<i32>,

    /// Run the compute threads under SCHED_IDLE: they get a core only when
    /// nothing else on the machine wants it, so requests stay quick while
    /// every core computes. Best on a dedicated server; on a shared machine
    /// jobs nearly stop while anything else is busy (Linux only).
    #[arg(long, env = "CHAOSLAB_WORKER_IDLE")]
    pub worker_idle: bool,
}

/// How long SIGTERM gives the work in flight.
#[derive(Debug, Clone, Args)]
pub struct ShutdownArgs {
    /// Seconds SIGTERM gives in-flight requests and the units of running
    /// shards to finish, before the rest of each shard goes back to the
    /// queue (taken over at once, not after the lease) and the process
    /// exits 0. serve: 10, worker: 30.
    #[arg(long, alias = "grace-seconds", env = "CHAOSLAB_SHUTDOWN_GRACE_SECONDS")]
    pub shutdown_grace_seconds: Option<f64>,
}

/// What the process logs.
#[derive(Debug, Clone, Args)]
pub struct LogArgs {
    /// Which log lines go to stderr, as a tracing filter (`info`, `debug`,
    /// `info,tower_http=debug` for a line per request); RUST_LOG is read
    /// when this is not given, `info` when neither is.
    #[arg(long = "log", env = "CHAOSLAB_LOG", value_name = "FILTER")]
    pub log: Option<String>,
}

/// The job limits: what a spec may ask for. The server that accepts a job
/// checks it against these and stores them with the job, and every process
/// that runs its shards applies the stored ones (docs/architecture.md,
/// "The job's life"); a process's own limits govern the jobs it accepts.
#[derive(Debug, Clone, Args)]
pub struct LimitsArgs {
    /// Points of one sweep at most.
    #[arg(long, env = "CHAOSLAB_MAX_SWEEP_POINTS", default_value_t = Limits::default().max_sweep_points, value_parser = whole_number_usize)]
    pub max_sweep_points: usize,

    /// Integration steps of one simulation at most.
    #[arg(long, env = "CHAOSLAB_MAX_STEPS", default_value_t = Limits::default().max_steps_per_simulation, value_parser = whole_number)]
    pub max_steps: u64,

    /// Samples kept by one simulation at most.
    #[arg(long, env = "CHAOSLAB_MAX_SAMPLES", default_value_t = Limits::default().max_samples, value_parser = whole_number_usize)]
    pub max_samples: usize,

    /// Evaluations (particles x iterations) of one optimisation at most.
    #[arg(long, env = "CHAOSLAB_MAX_EVALUATIONS", default_value_t = Limits::default().max_evaluations, value_parser = whole_number_usize)]
    pub max_evaluations: usize,

    /// Steps of one whole job at most (sweep points x steps, swarm
    /// evaluations x steps; map iterations count as steps).
    #[arg(long, env = "CHAOSLAB_MAX_JOB_STEPS", default_value_t = Limits::default().max_job_steps, value_parser = whole_number)]
    pub max_job_steps: u64,

    /// Bifurcation values a sweep keeps per point at most.
    #[arg(long, env = "CHAOSLAB_MAX_BIFURCATION_POINTS", default_value_t = Limits::default().max_bifurcation_points, value_parser = whole_number_usize)]
    pub max_bifurcation_points: usize,

    /// Points of one analysis at most.
    #[arg(long, env = "CHAOSLAB_MAX_ANALYZE_POINTS", default_value_t = Limits::default().max_analyze_points, value_parser = whole_number_usize)]
    pub max_analyze_points: usize,

    /// The least work of one shard, in seconds on one core by the work
    /// model, whatever a spec's "shard_points" asks (unless the job is
    /// smaller); 0 lifts the floor.
    #[arg(long, env = "CHAOSLAB_MIN_SHARD_SECONDS", default_value_t = Limits::default().min_shard_seconds, value_parser = non_negative_seconds)]
    pub min_shard_seconds: f64,

    /// Shards (queue tasks) of one stage of a job at most, however small a
    /// spec's "shard_points" asks them to be.
    #[arg(long, env = "CHAOSLAB_MAX_SHARDS_PER_JOB", default_value_t = Limits::default().max_shards_per_job, value_parser = whole_number_usize)]
    pub max_shards_per_job: usize,
}

/// A duration flag that is not a positive number of seconds.
#[derive(Debug, thiserror::Error)]
#[error("--{0} must be a positive number of seconds")]
pub struct NotSeconds(pub &'static str);

/// A duration flag's value, checked: positive, finite, under 1e9 s.
pub fn seconds(value: f64, flag: &'static str) -> Result<Duration, NotSeconds> {
    if value.is_finite() && value > 0.0 && value < 1e9 {
        Ok(Duration::from_secs_f64(value))
    } else {
        Err(NotSeconds(flag))
    }
}

/// A limit that was given as zero.
#[derive(Debug, thiserror::Error)]
#[error("--{0} must be at least 1")]
pub struct ZeroLimit(pub &'static str);

impl LimitsArgs {
    /// The checked limits: none may be zero.
    pub fn limits(&self) -> Result<Limits, ZeroLimit> {
        for (flag, value) in [
            ("max-sweep-points", self.max_sweep_points),
            ("max-samples", self.max_samples),
            ("max-evaluations", self.max_evaluations),
            ("max-analyze-points", self.max_analyze_points),
            ("max-shards-per-job", self.max_shards_per_job),
        ] {
            if value == 0 {
                return Err(ZeroLimit(flag));
            }
        }
        for (flag, value) in [
            ("max-steps", self.max_steps),
            ("max-job-steps", self.max_job_steps),
        ] {
            if value == 0 {
                return Err(ZeroLimit(flag));
            }
        }
        Ok(Limits {
            max_sweep_points: self.max_sweep_points,
            max_steps_per_simulation: self.max_steps,
            max_samples: self.max_samples,
            max_evaluations: self.max_evaluations,
            max_analyze_points: self.max_analyze_points,
            max_job_steps: self.max_job_steps,
            max_bifurcation_points: self.max_bifurcation_points,
            min_shard_seconds: self.min_shard_seconds,
            max_shards_per_job: self.max_shards_per_job,
        })
    }
}

/// A variable under a name a flag had before, whose value did not parse.
#[derive(Debug, thiserror::Error)]
#[error("{variable} {value:?}: {reason}")]
pub struct LegacyVariableError {
    pub variable: &'static str,
    pub value: String,
    pub reason: String,
}

/// Fills `flag` from the variable `old`, a flag's former name, when the
/// flag was given neither on the command line nor under its own variable:
/// a renamed variable keeps working for a release, with a warning naming
/// the new one.
pub fn from_former_variable<T: std::str::FromStr>(
    flag: &mut Option<T>,
    old: &'static str,
    new: &'static str,
) -> Result<(), LegacyVariableError>
where
    T::Err: std::fmt::Display,
{
    if flag.is_some() {
        return Ok(());
    }
    if let Ok(value) = std::env::var(old) {
        let parsed = value
            .trim()
            .parse()
            .map_err(|e: T::Err| LegacyVariableError {
                variable: old,
                value: value.clone(),
                reason: e.to_string(),
            })?;
        tracing::warn!("{old} is deprecated: set {new}");
        *flag = Some(parsed);
    }
    Ok(())
}

/// Parses a count: digits, or scientific notation naming a whole number
/// (`10000`, `1e10`, `5.0e7`).
pub fn whole_number(text: &str) -> Result<u64, String> {
    let text = text.trim();
    if let Ok(n) = text.parse::<u64>() {
        return Ok(n);
    }
    match text.parse::<f64>() {
        Ok(x) if x >= 0.0 && x.fract() == 0.0 && x < 18_446_744_073_709_551_616.0 => Ok(x as u64),
        _ => Err(format!(
            "`{text}` is not a whole number (digits, or say 1e10)"
        )),
    }
}

/// A number of seconds that may be zero: finite, at least 0, under 1e9.
pub fn non_negative_seconds(text: &str) -> Result<f64, String> {
    match text.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && (0.0..1e9).contains(&v) => Ok(v),
        Ok(_) => Err("must be a number of seconds, 0 or more".into()),
        Err(e) => Err(e.to_string()),
    }
}

/// [`whole_number`] for a count held in a `usize`.
pub fn whole_number_usize(text: &str) -> Result<usize, String> {
    whole_number(text).and_then(|n| usize::try_from(n).map_err(|e| e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cli::Cli;
    use clap::{Command, CommandFactory, FromArgMatches};

    fn subcommand(name: &str) -> Command {
        Cli::command()
            .find_subcommand(name)
            .unwrap_or_else(|| panic!("no `{name}` subcommand"))
            .clone()
    }

    /// What a flag is to its user: its name, aliases, variable, default
    /// and what it takes.
    fn face(command: &Command, id: &str) -> String {
        let arg = command
            .get_arguments()
            .find(|a| a.get_id() == id)
            .unwrap_or_else(|| panic!("`{}` has no {id}", command.get_name()));
        format!(
            "--{:?} {:?} env {:?} default {:?} action {:?} parser {:?}",
            arg.get_long(),
            arg.get_all_aliases(),
            arg.get_env(),
            arg.get_default_values(),
            arg.get_action(),
            arg.get_value_parser().type_id(),
        )
    }

    #[test]
    fn serve_and_worker_share_every_flag_of_the_shared_groups() {
        let (serve, worker) = (subcommand("serve"), subcommand("worker"));
        let groups = [
            DatabaseArgs::augment_args(Command::new("g")),
            QueueArgs::augment_args(Command::new("g")),
            ShutdownArgs::augment_args(Command::new("g")),
            LogArgs::augment_args(Command::new("g")),
            LimitsArgs::augment_args(Command::new("g")),
        ];
        let mut shared = 0;
        for group in &groups {
            for arg in group.get_arguments() {
                let id = arg.get_id().as_str();
                assert!(arg.get_env().is_some(), "{id} has no variable");
                assert_eq!(face(&serve, id), face(&worker, id), "{id}");
                shared += 1;
            }
        }
        assert!(shared >= 18, "{shared} shared flags");
        // A flag of both that is in no shared group would be a copy.
        for arg in serve.get_arguments() {
            let id = arg.get_id().as_str();
            let in_worker = worker.get_arguments().any(|a| a.get_id() == id);
            let in_group = groups
                .iter()
                .any(|g| g.get_arguments().any(|a| a.get_id() == id));
            // `--slots` means a slot in both, but a serve slot has a pool
            // of threads and a worker's one thread, and each keeps its
            // own former name as an alias.
            assert!(
                !in_worker || in_group || matches!(id, "help" | "version" | "slots"),
                "{id} is declared twice"
            );
        }
    }

    #[test]
    fn slots_answer_to_their_former_names() {
        for (name, former) in [("serve", "--workers"), ("worker", "--threads")] {
            for flag in ["--slots", former] {
                let matches = subcommand(name)
                    .try_get_matches_from([name, flag, "3"])
                    .unwrap_or_else(|e| panic!("{name} {flag}: {e}"));
                let slots = matches
                    .get_raw("slots")
                    .and_then(|mut v| v.next())
                    .and_then(|v| v.to_str());
                assert_eq!(slots, Some("3"), "{name} {flag}");
            }
        }
    }

    #[test]
    fn both_take_the_limits_in_scientific_notation() {
        for name in ["serve", "worker"] {
            let matches = subcommand(name)
                .try_get_matches_from([
                    name,
                    "--database",
                    "postgres://db/jobs",
                    "--max-job-steps",
                    "2e10",
                    "--max-steps",
                    "1e8",
                    "--max-bifurcation-points",
                    "2e4",
                ])
                .expect("parses");
            let limits = LimitsArgs::from_arg_matches(&matches)
                .expect("limits")
                .limits()
                .expect("valid");
            assert_eq!(limits.max_job_steps, 20_000_000_000, "{name}");
            assert_eq!(limits.max_steps_per_simulation, 100_000_000, "{name}");
            assert_eq!(limits.max_bifurcation_points, 20_000, "{name}");
        }
        let zero = subcommand("worker")
            .try_get_matches_from(["worker", "--max-job-steps", "0"])
            .expect("parses");
        let error = LimitsArgs::from_arg_matches(&zero)
            .expect("limits")
            .limits()
            .expect_err("zero refused");
        assert_eq!(error.to_string(), "--max-job-steps must be at least 1");
    }
}
