//! The harness: start `chaoslab serve` on port 0 with a fresh database,
//! find its address on the first stdout line, and talk to it.
//!
//! Every test runs on both backends from one source: [`backends!`] makes
//! a `sqlite` and a `postgres` test of each test function, which takes the
//! [`Backend`] to start its servers on (a temporary SQLite file, or a
//! database of its own on the harness's PostgreSQL, see
//! tests/postgres/src/lib.rs). Servers started on one [`Database`] share
//! it, as servers on one machine share a file or many machines one
//! PostgreSQL.
//!
//! The server's stderr (its log) goes to a file in the test's temporary
//! folder, so a chatty server can never block on a full pipe, and a
//! failing test can print the log. Dropping a [`Server`] kills the process.

use serde_json::Value;
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex, OnceLock, PoisonError};
use std::time::{Duration, Instant};

/// The binary under test: this package's `chaoslab`, or the one named by
/// CHAOSLAB_TEST_BINARY (to run the suite against another build).
pub fn binary() -> String {
    std::env::var("CHAOSLAB_TEST_BINARY")
        .unwrap_or_else(|_| env!("CARGO_BIN_EXE_chaoslab").to_owned())
}

/// What `chaoslab run SPEC` prints for `spec`: the bytes a job's result
/// must equal. Switching to the library (before `chaoslab run` existed) is
/// the one line below.
///
/// Computed once per spec in this test binary, whoever asks first: the
/// crash tests of both backends compare with the same sweeps, each some
/// seconds of CPU that the suite's two cores would otherwise spend six
/// times (docs/BENCHMARKS.md, "CI time"). A caller asking while the first
/// is computing waits for its bytes.
pub fn reference_result(spec: &Value) -> Vec<u8> {
    static COMPUTED: Mutex<BTreeMap<String, Arc<OnceLock<Vec<u8>>>>> = Mutex::new(BTreeMap::new());
    let cell = COMPUTED
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .entry(spec.to_string())
        .or_default()
        .clone();
    cell.get_or_init(|| {
        binary_result(spec)
        // library_result(spec)
    })
    .clone()
}

/// The worker library called exactly as `chaoslab run` calls it.
#[expect(
    dead_code,
    reason = "the other side of the one-line switch in reference_result"
)]
pub fn library_result(spec: &Value) -> Vec<u8> {
    use chaoslab_worker::control::{CancelToken, NoProgress};
    use chaoslab_worker::study::{self, Limits, RunContext};
    let job = study::parse(spec, &Limits::default()).expect("a valid spec");
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .expect("pool");
    let cancel = CancelToken::new();
    let output = pool
        .install(|| {
            study::run(
                &job,
                RunContext {
                    progress: &NoProgress,
                    cancel: &cancel,
                    checkpoint: None,
                },
            )
        })
        .expect("the job runs");
    serde_json::to_vec(&output.result).expect("serialises")
}

/// `chaoslab run -` with the spec on stdin.
pub fn binary_result(spec: &Value) -> Vec<u8> {
    use std::io::Write;
    let mut child = Command::new(binary())
        .args(["run", "-"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("chaoslab run starts");
    child
        .stdin
        .take()
        .expect("stdin")
        .write_all(spec.to_string().as_bytes())
        .expect("spec written");
    let out = child.wait_with_output().expect("chaoslab run ends");
    assert!(out.status.success(), "chaoslab run failed");
    let mut bytes = out.stdout;
    while bytes.last() == Some(&b'\n') {
        bytes.pop();
    }
    bytes
}

/// The database backend a test runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

/// Instantiates each named test function once per backend:
/// `backends!(a, b)` gives `sqlite::a`, `postgres::a`, `sqlite::b`, ...
#[macro_export]
macro_rules! backends {
    ($($name:ident),* $(,)?) => {
        mod sqlite {
            $(
                #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
                async fn $name() {
                    super::$name($crate::support::Backend::Sqlite).await;
                }
            )*
        }
        mod postgres {
            $(
                #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
                async fn $name() {
                    // No PostgreSQL: the harness said so loudly (and failed under CI).
                    if $crate::postgres::Cluster::shared().is_some() {
                        super::$name($crate::support::Backend::Postgres).await;
                    }
                }
            )*
        }
    };
}

/// Where a test's servers keep their jobs, and its temporary folder.
#[derive(Debug)]
pub struct Database {
    pub dir: tempfile::TempDir,
    /// The PostgreSQL database (dropped with this).
    pub postgres: Option<crate::postgres::TestDatabase>,
}

impl Database {
    /// A fresh database on `backend`.
    pub async fn new(backend: Backend) -> Arc<Database> {
        let dir = tempfile::tempdir().expect("tempdir");
        let postgres = match backend {
            Backend::Sqlite => None,
            Backend::Postgres => Some(
                crate::postgres::Cluster::shared()
                    .expect("PostgreSQL (the test checked)")
                    .database()
                    .await,
            ),
        };
        Arc::new(Database { dir, postgres })
    }

    /// A database on a cluster the test owns (one it stops and starts).
    pub async fn on(cluster: &crate::postgres::Cluster) -> Arc<Database> {
        Arc::new(Database {
            dir: tempfile::tempdir().expect("tempdir"),
            postgres: Some(cluster.database_owned().await),
        })
    }

    /// What `--database` gets.
    pub fn argument(&self) -> String {
        match &self.postgres {
            Some(db) => db.url.clone(),
            None => self.dir.path().join("chaoslab.db").display().to_string(),
        }
    }
}

/// How to start a server.
#[derive(Debug, Clone)]
pub struct Options {
    pub workers: usize,
    pub args: Vec<String>,
    pub env: Vec<(String, String)>,
    /// A limit on open descriptors (RLIMIT_NOFILE) for the server.
    pub nofile: Option<u64>,
    /// The server's working directory (default: the test's).
    pub cwd: Option<PathBuf>,
    /// `--database` (default: the test database's own URL or file).
    pub database: Option<String>,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            workers: 2,
            args: Vec::new(),
            env: Vec::new(),
            nofile: None,
            cwd: None,
            database: None,
        }
    }
}

impl Options {
    pub fn workers(mut self, n: usize) -> Self {
        self.workers = n;
        self
    }

    pub fn arg(mut self, flag: &str, value: &str) -> Self {
        self.args.push(flag.to_owned());
        self.args.push(value.to_owned());
        self
    }

    pub fn env(mut self, key: &str, value: &str) -> Self {
        self.env.push((key.to_owned(), value.to_owned()));
        self
    }

    pub fn nofile(mut self, limit: u64) -> Self {
        self.nofile = Some(limit);
        self
    }

    /// `--database URL` instead of the test database's own.
    pub fn database(mut self, url: &str) -> Self {
        self.database = Some(url.to_owned());
        self
    }

    pub fn cwd(mut self, dir: &Path) -> Self {
        self.cwd = Some(dir.to_owned());
        self
    }
}

/// A running `chaoslab serve`.
#[derive(Debug)]
pub struct Server {
    child: Child,
    _stdout: BufReader<ChildStdout>,
    pub base: String,
    pub db: Arc<Database>,
    pub log: PathBuf,
    pub http: reqwest::Client,
    token: Option<String>,
}

impl Server {
    /// A server on a fresh database.
    pub async fn start(backend: Backend, options: Options) -> Server {
        Server::start_in(Database::new(backend).await, options).await
    }

    /// A server on `db` (a restart when one ran there, another server
    /// beside it when one runs).
    pub async fn start_in(db: Arc<Database>, options: Options) -> Server {
        Server::start_on(db, options, "127.0.0.1:0").await
    }

    /// A server on `db` listening on `bind`: a restart on the address its
    /// clients know.
    pub async fn start_on(db: Arc<Database>, options: Options, bind: &str) -> Server {
        let database = options.database.clone().unwrap_or_else(|| db.argument());
        let log = db.dir.path().join(format!(
            "server-{}.log",
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos())
        ));
        let token = options
            .env
            .iter()
            .find(|(k, _)| k == "CHAOSLAB_TOKEN")
            .map(|(_, v)| v.split(',').next().unwrap_or_default().to_owned());
        // With a descriptor limit, a shell sets it and becomes the server.
        let mut command = match options.nofile {
            None => Command::new(binary()),
            Some(limit) => {
                let mut shell = Command::new("sh");
                shell.args([
                    "-c",
                    "ulimit -n \"$0\" && exec \"$@\"",
                    &limit.to_string(),
                    &binary(),
                ]);
                shell
            }
        };
        command
            .arg("serve")
            .args(["--bind", bind, "--database"])
            .arg(&database)
            .args(["--workers", &options.workers.to_string()])
            .args(&options.args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&log).expect("log file"));
        for (key, _) in std::env::vars() {
            if key.starts_with("CHAOSLAB_") {
                command.env_remove(key);
            }
        }
        command.env("CHAOSLAB_LOG", "info");
        for (key, value) in &options.env {
            command.env(key, value);
        }
        if let Some(dir) = &options.cwd {
            command.current_dir(dir);
        }
        let mut child = command.spawn().expect("chaoslab serve starts");
        let mut stdout = BufReader::new(child.stdout.take().expect("stdout"));
        let (stdout, line) = tokio::task::spawn_blocking(move || {
            let mut line = String::new();
            let _ = stdout.read_line(&mut line);
            (stdout, line)
        })
        .await
        .expect("reader");
        let Some(address) = line.trim().strip_prefix("listening on ") else {
            let _ = child.kill();
            panic!(
                "first stdout line was {line:?}; log:\n{}",
                std::fs::read_to_string(&log).unwrap_or_default()
            );
        };
        Server {
            child,
            _stdout: stdout,
            base: address.to_owned(),
            db,
            log,
            http: reqwest::Client::builder()
                .pool_max_idle_per_host(64)
                .build()
                .expect("client"),
            token,
        }
    }

    /// The server's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// A request with the server's token, if it has one.
    pub fn request(&self, method: reqwest::Method, path: &str) -> reqwest::RequestBuilder {
        let builder = self.http.request(method, self.url(path));
        match &self.token {
            Some(token) => builder.bearer_auth(token),
            None => builder,
        }
    }

    pub async fn post_json(&self, path: &str, body: &Value) -> reqwest::Response {
        self.request(reqwest::Method::POST, path)
            .header("content-type", "application/json")
            .body(body.to_string())
            .send()
            .await
            .expect("request sent")
    }

    pub async fn get(&self, path: &str) -> reqwest::Response {
        self.request(reqwest::Method::GET, path)
            .send()
            .await
            .expect("request sent")
    }

    pub async fn get_json(&self, path: &str) -> Value {
        let response = self.get(path).await;
        assert_eq!(response.status(), 200, "GET {path}");
        response.json().await.expect("JSON")
    }

    /// `POST /v1/jobs/{id}/cancel`, whatever it answers. It has no body,
    /// but says it is JSON, as every POST must (see `api::guard`).
    pub async fn cancel(&self, id: &str) -> reqwest::Response {
        self.request(reqwest::Method::POST, &format!("/v1/jobs/{id}/cancel"))
            .header("content-type", "application/json")
            .send()
            .await
            .expect("request sent")
    }

    /// Posts a job and returns its id (asserting 202).
    pub async fn submit(&self, spec: &Value) -> String {
        let response = self.post_json("/v1/jobs", spec).await;
        let status = response.status();
        let body: Value = response.json().await.expect("JSON");
        assert_eq!(status, 202, "submitting {spec}: {body}");
        body["id"].as_str().expect("id").to_owned()
    }

    pub async fn job(&self, id: &str) -> Value {
        self.get_json(&format!("/v1/jobs/{id}")).await
    }

    /// Polls a job until `done` holds (or panics after `timeout`).
    pub async fn wait_for(
        &self,
        id: &str,
        timeout: Duration,
        done: impl Fn(&Value) -> bool,
    ) -> Value {
        let deadline = Instant::now() + timeout;
        loop {
            let job = self.job(id).await;
            if done(&job) {
                return job;
            }
            if Instant::now() > deadline {
                panic!(
                    "job {id} did not get there in {timeout:?}: {job}\nlog:\n{}",
                    self.log_text()
                );
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// Polls a job until it has finished.
    pub async fn finish(&self, id: &str, timeout: Duration) -> Value {
        self.wait_for(id, timeout, |j| {
            matches!(
                j["status"].as_str(),
                Some("succeeded" | "failed" | "cancelled")
            )
        })
        .await
    }

    /// The result bytes of a succeeded job.
    pub async fn result_bytes(&self, id: &str) -> Vec<u8> {
        let response = self.get(&format!("/v1/jobs/{id}/result")).await;
        assert_eq!(response.status(), 200);
        response.bytes().await.expect("body").to_vec()
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// SIGKILL: the process dies at once, as in a crash.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// SIGTERM, then waits for the exit.
    pub fn terminate(&mut self, timeout: Duration) -> ExitStatus {
        let pid = self.child.id().to_string();
        let sent = Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .expect("kill runs");
        assert!(sent.success());
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(status) = self.child.try_wait().expect("wait") {
                return status;
            }
            assert!(
                Instant::now() < deadline,
                "no exit {timeout:?} after SIGTERM; log:\n{}",
                self.log_text()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A running `chaoslab worker`.
#[derive(Debug)]
pub struct Worker {
    child: Child,
    _stdout: BufReader<ChildStdout>,
    pub name: String,
    pub log: PathBuf,
}

impl Worker {
    /// `chaoslab worker --database URL --name NAME ARGS` (one thread unless
    /// ARGS say) on
    /// `db` (a PostgreSQL one), started once it says it runs.
    pub async fn start(db: &Database, name: &str, args: &[&str]) -> Worker {
        Worker::start_on(db, &db.argument(), name, args, &[]).await
    }

    /// As [`Worker::start`], with `prefix` before the binary (`ip netns
    /// exec NS`, say) and the database at `url` (an address of its own).
    pub async fn start_on(
        db: &Database,
        url: &str,
        name: &str,
        args: &[&str],
        prefix: &[&str],
    ) -> Worker {
        let log = db.dir.path().join(format!("worker-{name}.log"));
        let mut command = match prefix.split_first() {
            Some((program, rest)) => {
                let mut c = Command::new(program);
                c.args(rest).arg(binary());
                c
            }
            None => Command::new(binary()),
        };
        command.args(["worker", "--database", url, "--name", name]);
        if !args.contains(&"--threads") {
            command.args(["--threads", "1"]);
        }
        command
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&log).expect("log file"));
        for (key, _) in std::env::vars() {
            if key.starts_with("CHAOSLAB_") {
                command.env_remove(key);
            }
        }
        command.env("CHAOSLAB_LOG", "info");
        let mut child = command.spawn().expect("chaoslab worker starts");
        let mut stdout = BufReader::new(child.stdout.take().expect("stdout"));
        let (stdout, line) = tokio::task::spawn_blocking(move || {
            let mut line = String::new();
            let _ = stdout.read_line(&mut line);
            (stdout, line)
        })
        .await
        .expect("reader");
        if !line.starts_with(&format!("worker {name} running")) {
            let _ = child.kill();
            panic!(
                "first stdout line was {line:?}; log:\n{}",
                std::fs::read_to_string(&log).unwrap_or_default()
            );
        }
        Worker {
            child,
            _stdout: stdout,
            name: name.to_owned(),
            log,
        }
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Sends a signal (`-STOP`, `-CONT`, `-TERM`) without waiting.
    pub fn signal(&self, signal: &str) {
        let sent = Command::new("kill")
            .args([signal, &self.pid().to_string()])
            .status()
            .expect("kill runs");
        assert!(sent.success(), "kill {signal}");
    }

    /// SIGKILL: the process dies at once, as in a crash.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Waits for the exit (after a signal).
    pub fn wait(&mut self, timeout: Duration) -> ExitStatus {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(status) = self.child.try_wait().expect("wait") {
                return status;
            }
            assert!(
                Instant::now() < deadline,
                "worker {} did not exit within {timeout:?}; log:\n{}",
                self.name,
                self.log_text()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        // A stopped process cannot die of SIGKILL until it runs again.
        let _ = Command::new("kill")
            .args(["-CONT", &self.child.id().to_string()])
            .status();
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Asserts an RFC 9457 response and returns its body.
pub async fn assert_problem(response: reqwest::Response, status: u16, slug: &str) -> Value {
    let path = response.url().path().to_owned();
    assert_eq!(response.status().as_u16(), status, "{path}");
    let content_type = response
        .headers()
        .get("content-type")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_owned();
    assert_eq!(content_type, "application/problem+json", "{path}");
    let body: Value = response.json().await.expect("JSON problem");
    assert_eq!(body["status"], status, "{body}");
    assert!(
        body["type"]
            .as_str()
            .is_some_and(|t| t.ends_with(&format!("/problems/{slug}"))),
        "expected a {slug} problem, got {body}"
    );
    for field in ["title", "detail", "instance"] {
        assert!(
            body[field].as_str().is_some_and(|s| !s.is_empty()),
            "{field} missing in {body}"
        );
    }
    assert_eq!(body["instance"], path, "{body}");
    body
}

/// The committed OpenAPI document.
pub fn openapi_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../openapi/openapi.json")
}
