//! The remote commands: `chaoslab submit`, `status`, `watch`, `result`,
//! `plot`, `cancel` and `jobs`, a shell client for a `chaoslab serve`
//! elsewhere (`--server URL` or CHAOSLAB_URL, `--token` or
//! CHAOSLAB_TOKEN).
//!
//! They are shaped for scripts. What a command produces goes to stdout (a
//! job id, a result, a table, a figure, one line per job) and everything
//! else to stderr, with a progress bar only when stderr is a terminal. The
//! exit status says how it went: 0 done (for `submit --wait` and `watch`:
//! the job succeeded), 1 the job failed or was cancelled or the server
//! refused the request, 2 bad input (a spec that is not JSON or that the
//! server refuses, printed one field error a line as `chaoslab run` prints
//! them; a bad argument the server names), 3 the server could not be
//! reached, or stayed unavailable, for the whole retry window, or gave no
//! complete answer within `--timeout`.
//!
//! A submission carries an Idempotency-Key (generated unless `--key` gives
//! one; `--verbose` prints it), so the retries of `http::Remote`, which
//! resend after a connection broke without an answer, can never make a
//! second job: the server answers a repeated key with the job it made.

pub mod follow;
pub mod http;
mod output;

use self::follow::{Ended, JobView};
use self::http::{Call, IDEMPOTENCY_KEY, Remote};
pub use self::output::Restart;
use self::output::write_output;
use crate::cli::bar::Bar;
use crate::error::Problem;
use hyper::body::Bytes;
use hyper::header::HeaderValue;
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Where the server is and how to reach it; every remote command takes
/// these.
#[derive(Debug, Clone, clap::Args)]
pub struct Connection {
    /// The server's URL (with a path prefix behind a reverse proxy).
    #[arg(
        long,
        env = "CHAOSLAB_URL",
        default_value = "http://127.0.0.1:8080",
        value_name = "URL"
    )]
    pub server: String,
    /// The bearer token, if the server wants one (of a comma-separated
    /// list, as `serve` takes them, the first).
    #[arg(long, env = "CHAOSLAB_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// How long to keep retrying a server that cannot be reached or answers
    /// 429 or 503, in seconds from the first failure in a row.
    #[arg(
        long,
        env = "CHAOSLAB_RETRY_SECONDS",
        default_value_t = 60.0,
        value_name = "SECONDS"
    )]
    pub retry_seconds: f64,
    /// Longest any one request may take, in seconds, retries included,
    /// from the first connection to the last byte of the answer (an event
    /// stream followed by `watch` or `submit --wait` lasts as long as its
    /// job, with a minute's idle timeout instead).
    #[arg(
        long,
        env = "CHAOSLAB_TIMEOUT",
        default_value_t = 300.0,
        value_name = "SECONDS"
    )]
    pub timeout: f64,
    /// Say on stderr what is retried, and the Idempotency-Key of a
    /// submission.
    #[arg(long, short)]
    pub verbose: bool,
}

impl Connection {
    fn remote(&self) -> Result<Remote, RemoteError> {
        let token = self
            .token
            .as_deref()
            .map(|list| list.split(',').next().unwrap_or_default());
        if !(self.retry_seconds >= 0.0 && self.retry_seconds <= 86_400.0) {
            return Err(RemoteError::Argument(
                "--retry-seconds must be between 0 and 86400".into(),
            ));
        }
        if !(self.timeout > 0.0 && self.timeout <= 604_800.0) {
            return Err(RemoteError::Argument(
                "--timeout must be more than 0 and at most 604800 seconds".into(),
            ));
        }
        Remote::new(
            &self.server,
            token,
            Duration::from_secs_f64(self.retry_seconds),
            Duration::from_secs_f64(self.timeout),
            self.verbose,
        )
    }
}

/// The remote subcommands, flattened into the `chaoslab` command line.
#[derive(Debug, clap::Subcommand)]
pub enum RemoteCommand {
    /// Submit a job to a server: its id on stdout, or with --wait its result.
    Submit(SubmitArgs),
    /// One line on a job's state (its resource with --json).
    Status(StatusArgs),
    /// Follow a job until it ends, with a progress bar on a terminal.
    Watch(WatchArgs),
    /// A succeeded job's result, as JSON or as one of its CSV tables.
    Result(ResultArgs),
    /// A figure of a succeeded job's result, as SVG or PNG.
    Plot(PlotArgs),
    /// Cancel a queued or running job.
    Cancel(CancelArgs),
    /// The server's jobs, newest first, one line each.
    Jobs(JobsArgs),
}

#[derive(Debug, Clone, clap::Args)]
pub struct SubmitArgs {
    /// The job spec (JSON); `-` reads standard input.
    pub spec: PathBuf,
    /// Follow the job to its end and write its result.
    #[arg(long)]
    pub wait: bool,
    /// With --wait: write the result here instead of standard output.
    #[arg(long, short, requires = "wait")]
    pub output: Option<PathBuf>,
    /// The Idempotency-Key (default: a new one): the same key and spec
    /// give back the same job, however often they are sent.
    #[arg(long)]
    pub key: Option<String>,
    /// Take an earlier succeeded job of the identical spec instead.
    #[arg(long)]
    pub reuse: bool,
    #[command(flatten)]
    pub connection: Connection,
}

#[derive(Debug, Clone, clap::Args)]
pub struct StatusArgs {
    pub id: String,
    /// Print the job resource (JSON) instead of a line.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub connection: Connection,
}

#[derive(Debug, Clone, clap::Args)]
pub struct WatchArgs {
    pub id: String,
    #[command(flatten)]
    pub connection: Connection,
}

#[derive(Debug, Clone, clap::Args)]
pub struct ResultArgs {
    pub id: String,
    /// `json` (the stored result) or `csv` (one of its tables).
    #[arg(long, default_value = "json", value_parser = ["json", "csv"])]
    pub format: String,
    /// The CSV table: series, portrait, grid, bifurcation, history,
    /// evaluations (default: the result's first).
    #[arg(long, requires = "format")]
    pub table: Option<String>,
    /// Write here instead of standard output.
    #[arg(long, short)]
    pub output: Option<PathBuf>,
    #[command(flatten)]
    pub connection: Connection,
}

#[derive(Debug, Clone, clap::Args)]
pub struct PlotArgs {
    pub id: String,
    /// portrait, series, bifurcation, uniformity, heatmap, convergence
    /// (default: the result's main figure).
    #[arg(long)]
    pub kind: Option<String>,
    /// `svg` or `png` (default: from the output's extension, else svg).
    #[arg(long, value_parser = ["svg", "png"])]
    pub format: Option<String>,
    /// Width and height in pixels.
    #[arg(long)]
    pub width: Option<u32>,
    #[arg(long)]
    pub height: Option<u32>,
    /// A sweep's grid point (row-major index).
    #[arg(long)]
    pub point: Option<u64>,
    /// Write here instead of standard output.
    #[arg(long, short)]
    pub output: Option<PathBuf>,
    #[command(flatten)]
    pub connection: Connection,
}

#[derive(Debug, Clone, clap::Args)]
pub struct CancelArgs {
    pub id: String,
    #[command(flatten)]
    pub connection: Connection,
}

#[derive(Debug, Clone, clap::Args)]
pub struct JobsArgs {
    /// queued, running, succeeded, failed or cancelled.
    #[arg(long)]
    pub status: Option<String>,
    /// simulate, sweep, optimize or analyze.
    #[arg(long)]
    pub kind: Option<String>,
    /// Jobs of one spec (its `spec_hash`).
    #[arg(long)]
    pub spec_hash: Option<String>,
    /// Stop after this many.
    #[arg(long)]
    pub limit: Option<usize>,
    /// One job resource (JSON) a line instead of a summary.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub connection: Connection,
}

/// How a remote command can fail; [`RemoteError::exit_code`] sorts them
/// into the four statuses.
#[derive(Debug, thiserror::Error)]
pub enum RemoteError {
    #[error("cannot read {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path} is not JSON: {detail}")]
    Json { path: String, detail: String },
    /// A spec the server refused: one line per field error.
    #[error("{}", invalid_lines(.0))]
    Invalid(Box<Problem>),
    /// Any other refusal, with its problem document.
    #[error("{}", problem_lines(.0))]
    Refused(Box<Problem>),
    #[error("{0}")]
    Argument(String),
    #[error("`{url}` is not a server URL: {reason}")]
    Url { url: String, reason: String },
    #[error("the token cannot be sent as a header (is it one line of visible characters?)")]
    Token,
    #[error("cannot set up TLS: {0}")]
    Tls(String),
    #[error("cannot reach {url}: {reason}")]
    Unreachable { url: String, reason: String },
    #[error("no complete answer from {url} within --timeout {seconds} s")]
    Deadline { url: String, seconds: f64 },
    #[error(
        "{url} answered {status}, a redirect to {location}; chaoslab follows no redirect (give --server the URL the server answers at)"
    )]
    Redirected {
        url: String,
        status: u16,
        location: String,
    },
    #[error("the connection broke: {0}")]
    Broken(String),
    #[error("{what}: {detail}")]
    Protocol { what: String, detail: String },
    #[error("job {id} failed: {}", .problem.as_ref().map_or("no reason given".to_owned(), |p| p.detail.clone()))]
    Failed {
        id: String,
        problem: Option<Box<Problem>>,
    },
    #[error("job {id} was cancelled")]
    Cancelled { id: String },
    #[error("cannot write the output: {0}")]
    Write(std::io::Error),
    #[error("cannot start the runtime: {0}")]
    Runtime(std::io::Error),
}

/// `invalid spec: /pointer: reason`, one line per field error, each line
/// as `chaoslab run` prints it (main puts `chaoslab: ` before the first).
fn invalid_lines(problem: &Problem) -> String {
    problem
        .errors
        .iter()
        .map(|e| {
            let pointer = if e.pointer.is_empty() {
                "/"
            } else {
                &e.pointer
            };
            format!("invalid spec: {pointer}: {}", e.reason)
        })
        .collect::<Vec<_>>()
        .join("\nchaoslab: ")
}

/// `404 The job does not exist: no job 0190...`, field errors after it.
fn problem_lines(problem: &Problem) -> String {
    let mut text = format!("{} {}: {}", problem.status, problem.title, problem.detail);
    if problem.status == 401 {
        text.push_str(" (give the token with --token or CHAOSLAB_TOKEN)");
    }
    for e in &problem.errors {
        text.push_str(&format!("\nchaoslab:   {}: {}", e.pointer, e.reason));
    }
    text
}

impl RemoteError {
    /// A refusal as the error it is.
    pub fn from_problem(problem: Problem) -> RemoteError {
        if problem.status == 422
            && problem.problem_type.ends_with("/invalid-spec")
            && !problem.errors.is_empty()
        {
            RemoteError::Invalid(Box::new(problem))
        } else {
            RemoteError::Refused(Box::new(problem))
        }
    }

    /// 1 failed or refused, 2 bad input, 3 unreachable.
    pub fn exit_code(&self) -> u8 {
        match self {
            RemoteError::Read { .. }
            | RemoteError::Json { .. }
            | RemoteError::Invalid(_)
            | RemoteError::Argument(_)
            | RemoteError::Url { .. }
            | RemoteError::Token => 2,
            // What was asked is malformed: a bad id, table, size or body.
            RemoteError::Refused(p) if matches!(p.status, 400 | 413 | 415 | 422) => 2,
            RemoteError::Unreachable { .. }
            | RemoteError::Deadline { .. }
            | RemoteError::Broken(_) => 3,
            RemoteError::Refused(_)
            | RemoteError::Redirected { .. }
            | RemoteError::Tls(_)
            | RemoteError::Protocol { .. }
            | RemoteError::Failed { .. }
            | RemoteError::Cancelled { .. }
            | RemoteError::Write(_)
            | RemoteError::Runtime(_) => 1,
        }
    }
}

/// Runs a remote command on a runtime of its own.
pub fn run(command: RemoteCommand) -> Result<(), RemoteError> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(RemoteError::Runtime)?;
    runtime.block_on(async move {
        match command {
            RemoteCommand::Submit(args) => submit(&args).await,
            RemoteCommand::Status(args) => status(&args).await,
            RemoteCommand::Watch(args) => watch(&args).await.map(|_| ()),
            RemoteCommand::Result(args) => result(&args).await,
            RemoteCommand::Plot(args) => plot(&args).await,
            RemoteCommand::Cancel(args) => cancel(&args).await,
            RemoteCommand::Jobs(args) => jobs(&args).await,
        }
    })
}

/// The spec's bytes, checked to be JSON (the server checks the rest).
fn read_spec(path: &Path) -> Result<Vec<u8>, RemoteError> {
    let name = path.display().to_string();
    let bytes = super::read_spec_bytes(path).map_err(|source| RemoteError::Read {
        path: name.clone(),
        source,
    })?;
    serde_json::from_slice::<serde::de::IgnoredAny>(&bytes).map_err(|e| RemoteError::Json {
        path: name,
        detail: e.to_string(),
    })?;
    Ok(bytes)
}

/// A job id as a path segment: anything but a UUID's characters is left
/// for the server to refuse, but cannot change the path.
fn job_path(id: &str, rest: &str) -> Result<String, RemoteError> {
    if id.is_empty() || !id.chars().all(|c| c.is_ascii_hexdigit() || c == '-') {
        return Err(RemoteError::Argument(format!(
            "`{}` is not a job id (a UUID such as 0190c0c0-0000-7000-8000-000000000000)",
            id.chars().take(64).collect::<String>()
        )));
    }
    Ok(format!("/v1/jobs/{id}{rest}"))
}

async fn submit(args: &SubmitArgs) -> Result<(), RemoteError> {
    let spec = read_spec(&args.spec)?;
    let remote = args.connection.remote()?;
    let key = args
        .key
        .clone()
        .unwrap_or_else(|| uuid::Uuid::now_v7().hyphenated().to_string());
    let key_header = HeaderValue::from_str(&key).map_err(|_| {
        RemoteError::Argument("--key must be 1 to 255 visible ASCII characters".into())
    })?;
    if remote.verbose {
        eprintln!("chaoslab: Idempotency-Key: {key}");
    }
    let path = if args.reuse {
        "/v1/jobs?reuse=true"
    } else {
        "/v1/jobs"
    };
    let call = Call::post(path, Bytes::from(spec)).header(&IDEMPOTENCY_KEY, key_header);
    let (status, _, job) = remote.json::<JobView>(&call).await?;
    if remote.verbose {
        let how = if status == hyper::StatusCode::ACCEPTED {
            "created"
        } else {
            "already there (the same key, or --reuse)"
        };
        eprintln!("chaoslab: job {} {how}: {}", job.id, job.status);
    }
    if !args.wait {
        return print(format!("{}\n", job.id).as_bytes());
    }
    eprintln!("chaoslab: job {} submitted", job.id);
    let ended = follow_to_end(&remote, &job.id).await?;
    finish(&job.id, ended)?;
    if remote.verbose {
        eprintln!("chaoslab: job {} succeeded", job.id);
    }
    let call = Call::get(job_path(&job.id, "/result")?);
    write_output(&remote, &call, args.output.as_deref()).await
}

/// Follows a job, with a bar on a terminal, to its end.
async fn follow_to_end(remote: &Remote, id: &str) -> Result<Ended, RemoteError> {
    let bar = std::io::stderr().is_terminal().then(Bar::new);
    let ended = follow::follow(remote, id, bar.as_ref()).await;
    if let Some(bar) = &bar {
        bar.finish();
    }
    ended
}

/// Succeeded, or the error that says how the job ended.
fn finish(id: &str, ended: Ended) -> Result<(), RemoteError> {
    match ended.status.as_str() {
        "succeeded" => Ok(()),
        "cancelled" => Err(RemoteError::Cancelled { id: id.to_owned() }),
        _ => Err(RemoteError::Failed {
            id: id.to_owned(),
            problem: ended.error.map(Box::new),
        }),
    }
}

async fn watch(args: &WatchArgs) -> Result<(), RemoteError> {
    let remote = args.connection.remote()?;
    let path = job_path(&args.id, "")?;
    // A job that does not exist is refused here, before any stream.
    remote.json::<JobView>(&Call::get(path)).await?;
    let ended = follow_to_end(&remote, &args.id).await?;
    finish(&args.id, ended)?;
    eprintln!("chaoslab: job {} succeeded", args.id);
    Ok(())
}

fn summary(job: &JobView) -> String {
    let mut line = format!(
        "{}\t{}\t{}\t{}/{}\t{}",
        job.id, job.kind, job.status, job.progress.done, job.progress.total, job.created_at
    );
    if job.attempts > 1 {
        line.push_str(&format!("\tattempt {}", job.attempts));
    }
    if let Some(error) = &job.error {
        line.push_str(&format!("\t{}", error.detail));
    }
    line
}

async fn status(args: &StatusArgs) -> Result<(), RemoteError> {
    let remote = args.connection.remote()?;
    let (_, _, value) = remote
        .json::<serde_json::Value>(&Call::get(job_path(&args.id, "")?))
        .await?;
    let line = if args.json {
        value.to_string()
    } else {
        let job: JobView = serde_json::from_value(value).map_err(|e| RemoteError::Protocol {
            what: "the job resource".into(),
            detail: e.to_string(),
        })?;
        summary(&job)
    };
    print(format!("{line}\n").as_bytes())
}

/// Percent-encodes a query value (unreserved characters stay).
fn encode(value: &str) -> String {
    value
        .bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'.' | b'_' | b'~' => {
                (b as char).to_string()
            }
            _ => format!("%{b:02X}"),
        })
        .collect()
}

/// `?a=1&b=2` of the pairs that have a value.
fn query(pairs: &[(&str, Option<String>)]) -> String {
    let parts: Vec<String> = pairs
        .iter()
        .filter_map(|(k, v)| v.as_ref().map(|v| format!("{k}={}", encode(v))))
        .collect();
    if parts.is_empty() {
        String::new()
    } else {
        format!("?{}", parts.join("&"))
    }
}

async fn result(args: &ResultArgs) -> Result<(), RemoteError> {
    let remote = args.connection.remote()?;
    let rest = if args.format == "csv" {
        format!(
            "/result{}",
            query(&[
                ("format", Some("csv".into())),
                ("table", args.table.clone())
            ])
        )
    } else if args.table.is_some() {
        return Err(RemoteError::Argument(
            "--table is for CSV: add --format csv".into(),
        ));
    } else {
        "/result".to_owned()
    };
    let call = Call::get(job_path(&args.id, &rest)?);
    write_output(&remote, &call, args.output.as_deref()).await
}

async fn plot(args: &PlotArgs) -> Result<(), RemoteError> {
    let remote = args.connection.remote()?;
    let format = args.format.clone().unwrap_or_else(|| {
        match args
            .output
            .as_deref()
            .and_then(Path::extension)
            .and_then(|e| e.to_str())
        {
            Some(e) if e.eq_ignore_ascii_case("png") => "png".into(),
            _ => "svg".into(),
        }
    });
    let rest = format!(
        "/plot{}",
        query(&[
            ("kind", args.kind.clone()),
            ("format", Some(format)),
            ("width", args.width.map(|w| w.to_string())),
            ("height", args.height.map(|h| h.to_string())),
            ("point", args.point.map(|p| p.to_string())),
        ])
    );
    let call = Call::get(job_path(&args.id, &rest)?);
    write_output(&remote, &call, args.output.as_deref()).await
}

async fn cancel(args: &CancelArgs) -> Result<(), RemoteError> {
    let remote = args.connection.remote()?;
    let call = Call::post(job_path(&args.id, "/cancel")?, Bytes::new());
    match remote.json::<JobView>(&call).await {
        Ok(_) => {}
        // A retried cancel whose first answer was lost finds the job
        // cancelled already: that is what was asked.
        Err(RemoteError::Refused(p)) if p.status == 409 => {
            let (_, _, job) = remote
                .json::<JobView>(&Call::get(job_path(&args.id, "")?))
                .await?;
            if job.status != "cancelled" {
                return Err(RemoteError::Refused(p));
            }
        }
        Err(e) => return Err(e),
    }
    eprintln!("chaoslab: job {} cancelled", args.id);
    Ok(())
}

#[derive(Debug, serde::Deserialize)]
struct JobPage {
    jobs: Vec<serde_json::Value>,
    next_page_token: Option<String>,
}

async fn jobs(args: &JobsArgs) -> Result<(), RemoteError> {
    let remote = args.connection.remote()?;
    let mut token: Option<String> = None;
    let mut seen = std::collections::HashSet::new();
    let mut printed = 0usize;
    loop {
        let path = format!(
            "/v1/jobs{}",
            query(&[
                ("status", args.status.clone()),
                ("kind", args.kind.clone()),
                ("spec_hash", args.spec_hash.clone()),
                ("page_size", Some("200".into())),
                ("page_token", token.clone()),
            ])
        );
        let (_, _, page) = remote.json::<JobPage>(&Call::get(path)).await?;
        for value in page.jobs {
            if args.limit.is_some_and(|limit| printed >= limit) {
                return Ok(());
            }
            let line = if args.json {
                value.to_string()
            } else {
                let job: JobView =
                    serde_json::from_value(value).map_err(|e| RemoteError::Protocol {
                        what: "a job in the list".into(),
                        detail: e.to_string(),
                    })?;
                summary(&job)
            };
            print(format!("{line}\n").as_bytes())?;
            printed += 1;
        }
        match page.next_page_token {
            Some(next) if !next.is_empty() => {
                if !seen.insert(next.clone()) {
                    return Err(RemoteError::Protocol {
                        what: "the job list".into(),
                        detail: format!(
                            "the server gave the page token {:?} a second time",
                            next.chars().take(64).collect::<String>()
                        ),
                    });
                }
                token = Some(next);
            }
            _ => return Ok(()),
        }
    }
}

/// Writes to stdout; a reader that has gone (`| head`) wanted no more.
fn print(bytes: &[u8]) -> Result<(), RemoteError> {
    let mut out = std::io::stdout().lock();
    match out.write_all(bytes).and_then(|()| out.flush()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(RemoteError::Write(e)),
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::ProblemField;

    fn problem(status: u16, slug: &str, errors: &[(&str, &str)]) -> Problem {
        Problem {
            problem_type: format!("https://example.invalid/chaoslab/problems/{slug}"),
            title: "t".into(),
            status,
            detail: "d".into(),
            instance: None,
            errors: errors
                .iter()
                .map(|(p, r)| ProblemField {
                    pointer: (*p).into(),
                    reason: (*r).into(),
                })
                .collect(),
        }
    }

    #[test]
    fn field_errors_print_one_a_line_as_chaoslab_run_prints_them() {
        let e = RemoteError::from_problem(problem(
            422,
            "invalid-spec",
            &[("/model/l3", "must be positive"), ("", "unknown kind")],
        ));
        assert_eq!(e.exit_code(), 2);
        assert_eq!(
            format!("chaoslab: {e}"),
            "chaoslab: invalid spec: /model/l3: must be positive\nchaoslab: invalid spec: /: unknown kind"
        );
    }

    #[test]
    fn exit_statuses_sort_the_failures() {
        let refused =
            |status, slug| RemoteError::from_problem(problem(status, slug, &[])).exit_code();
        assert_eq!(refused(422, "idempotency-key-reused"), 2);
        assert_eq!(refused(400, "bad-request"), 2);
        assert_eq!(refused(404, "job-not-found"), 1);
        assert_eq!(refused(401, "unauthorized"), 1);
        assert_eq!(refused(409, "job-finished"), 1);
        let unreachable = RemoteError::Unreachable {
            url: "u".into(),
            reason: "r".into(),
        };
        assert_eq!(unreachable.exit_code(), 3);
        assert_eq!(RemoteError::Cancelled { id: "x".into() }.exit_code(), 1);
    }

    #[test]
    fn queries_are_encoded_and_ids_cannot_leave_their_segment() {
        assert_eq!(
            query(&[
                ("a", Some("x y&z".into())),
                ("b", None),
                ("c", Some("1".into()))
            ]),
            "?a=x%20y%26z&c=1"
        );
        assert_eq!(query(&[("a", None)]), "");
        assert!(job_path("../healthz", "").is_err());
        assert!(job_path("", "").is_err());
        assert_eq!(
            job_path("0190c0c0-0000-7000-8000-000000000000", "/result").expect("ok"),
            "/v1/jobs/0190c0c0-0000-7000-8000-000000000000/result"
        );
    }
}
