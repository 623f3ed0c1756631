//! The remote commands (`chaoslab submit`, `status`, `watch`, `result`,
//! `plot`, `cancel`, `jobs`), black-box: the real binary as a client of a
//! real server, with and without tokens, through every exit status; a
//! server killed and restarted on its address under `submit --wait`; a
//! submission whose answer is lost on the way and retried, which must not
//! make a second job; https through a TLS-terminating proxy.

use crate::cancel::long_sweep;
use crate::jobs::{duffing_simulate, tiny_logistic};
use crate::support::{Backend, Options, Server, binary};
use serde_json::{Value, json};
use std::io::Write;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// What a command did.
#[derive(Debug)]
struct Ran {
    code: i32,
    stdout: Vec<u8>,
    stderr: String,
}

impl Ran {
    fn stdout(&self) -> String {
        String::from_utf8_lossy(&self.stdout).into_owned()
    }
}

/// `chaoslab` pointed at `base`, with nothing from the environment that
/// could point it elsewhere.
fn chaoslab(base: &str, token: Option<&str>) -> Command {
    let mut command = Command::new(binary());
    for (key, _) in std::env::vars() {
        if key.starts_with("CHAOSLAB_") {
            command.env_remove(key);
        }
    }
    command.env("CHAOSLAB_URL", base);
    command.env("CHAOSLAB_RETRY_SECONDS", "30");
    if let Some(token) = token {
        command.env("CHAOSLAB_TOKEN", token);
    }
    command
}

fn spawn(mut command: Command, stdin: Option<&[u8]>) -> Child {
    command
        .stdin(if stdin.is_some() {
            Stdio::piped()
        } else {
            Stdio::null()
        })
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let mut child = command.spawn().expect("chaoslab starts");
    if let Some(bytes) = stdin {
        let mut pipe = child.stdin.take().expect("stdin");
        pipe.write_all(bytes).expect("stdin written");
    }
    child
}

/// Waits for a command, killing it after `timeout`. Its output is read
/// while it runs: a result larger than a pipe's buffer would otherwise
/// block the command on a full pipe that nobody empties.
async fn finish(child: Child, timeout: Duration) -> Ran {
    tokio::task::spawn_blocking(move || {
        let mut child = child;
        let drain = |pipe: Option<Box<dyn std::io::Read + Send>>| {
            std::thread::spawn(move || {
                let mut bytes = Vec::new();
                if let Some(mut pipe) = pipe {
                    let _ = pipe.read_to_end(&mut bytes);
                }
                bytes
            })
        };
        let stdout = drain(child.stdout.take().map(|p| Box::new(p) as _));
        let stderr = drain(child.stderr.take().map(|p| Box::new(p) as _));
        let deadline = Instant::now() + timeout;
        let status = loop {
            if let Some(status) = child.try_wait().expect("wait") {
                break status;
            }
            if Instant::now() > deadline {
                let _ = child.kill();
                let _ = child.wait();
                let stderr = stderr.join().expect("stderr");
                panic!(
                    "chaoslab ran over {timeout:?}; stderr:\n{}",
                    String::from_utf8_lossy(&stderr)
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        Ran {
            code: status.code().unwrap_or(-1),
            stdout: stdout.join().expect("stdout"),
            stderr: String::from_utf8_lossy(&stderr.join().expect("stderr")).into_owned(),
        }
    })
    .await
    .expect("waiter")
}

async fn run(base: &str, token: Option<&str>, args: &[&str]) -> Ran {
    run_with(chaoslab(base, token), args, None).await
}

async fn run_with(mut command: Command, args: &[&str], stdin: Option<&[u8]>) -> Ran {
    command.args(args);
    finish(spawn(command, stdin), Duration::from_secs(120)).await
}

fn assert_code(ran: &Ran, code: i32, what: &str) {
    assert_eq!(
        ran.code,
        code,
        "{what}: stdout {:?}, stderr:\n{}",
        ran.stdout(),
        ran.stderr
    );
}

fn write_spec(dir: &Path, name: &str, spec: &Value) -> String {
    let path = dir.join(name);
    std::fs::write(&path, spec.to_string()).expect("spec written");
    path.display().to_string()
}

/// A spec that parses but fails when it runs: Dormand-Prince is allowed
/// ten steps for a hundred seconds.
fn failing_spec() -> Value {
    json!({ "kind": "simulate", "model": { "type": "duffing" },
            "integrator": { "method": "dopri5", "rtol": 1e-10, "atol": 1e-10, "max_steps": 10 },
            "time": { "transient": 0, "duration": 100 }, "sampling": { "count": 100 } })
}

/// Every command once, through `token` (None: the server has none).
async fn every_command(server: &Server, token: Option<&str>) {
    let base = server.base.as_str();
    let dir = server.db.dir.path();
    let spec = write_spec(dir, "simulate.json", &duffing_simulate());

    // submit: the id alone on stdout.
    let submitted = run(base, token, &["submit", &spec]).await;
    assert_code(&submitted, 0, "submit");
    let id = submitted.stdout().trim().to_owned();
    assert!(uuid_like(&id), "{id:?}");
    // watch: to the end, 0 for a success.
    let watched = run(base, token, &["watch", &id]).await;
    assert_code(&watched, 0, "watch");
    assert!(watched.stderr.contains("succeeded"), "{}", watched.stderr);

    // status: a line, or the resource itself.
    let status = run(base, token, &["status", &id]).await;
    assert_code(&status, 0, "status");
    let line = status.stdout();
    let fields: Vec<&str> = line.trim_end().split('\t').collect();
    assert_eq!(
        &fields[..3],
        [id.as_str(), "simulate", "succeeded"],
        "{line}"
    );
    let resource = run(base, token, &["status", &id, "--json"]).await;
    assert_code(&resource, 0, "status --json");
    let resource: Value = serde_json::from_slice(&resource.stdout).expect("JSON");
    assert_eq!(resource, server.job(&id).await);

    // result: the stored bytes, and the server's own CSV.
    let result = run(base, token, &["result", &id]).await;
    assert_code(&result, 0, "result");
    assert!(result.stdout == server.result_bytes(&id).await);
    let csv_file = dir.join("portrait.csv");
    let csv = run(
        base,
        token,
        &[
            "result",
            &id,
            "--format",
            "csv",
            "--table",
            "portrait",
            "-o",
            &csv_file.display().to_string(),
        ],
    )
    .await;
    assert_code(&csv, 0, "result --format csv");
    let expected = server
        .get(&format!("/v1/jobs/{id}/result?format=csv&table=portrait"))
        .await
        .text()
        .await
        .expect("CSV");
    assert_eq!(std::fs::read_to_string(&csv_file).expect("file"), expected);
    assert!(!dir.join("portrait.csv.part").exists());

    // plot: the server's figure, its format from the file name or --format.
    for (file, format) in [("p.png", "png"), ("p.svg", "svg")] {
        let path = dir.join(file).display().to_string();
        let plotted = run(
            base,
            token,
            &["plot", &id, "--kind", "portrait", "-o", &path],
        )
        .await;
        assert_code(&plotted, 0, "plot");
        let figure = server
            .get(&format!("/v1/jobs/{id}/plot?kind=portrait&format={format}"))
            .await
            .bytes()
            .await
            .expect("figure");
        assert!(std::fs::read(&path).expect("plot file") == figure, "{file}");
    }
    let to_stdout = run(
        base,
        token,
        &["plot", &id, "--kind", "series", "--format", "svg"],
    )
    .await;
    assert_code(&to_stdout, 0, "plot to stdout");
    assert!(to_stdout.stdout.starts_with(b"<svg") || to_stdout.stdout.starts_with(b"<?xml"));

    // jobs: filtered, one line (or one resource) each.
    let listed = run(
        base,
        token,
        &["jobs", "--status", "succeeded", "--kind", "simulate"],
    )
    .await;
    assert_code(&listed, 0, "jobs");
    assert!(
        listed.stdout().lines().any(|l| l.starts_with(&id)),
        "{}",
        listed.stdout()
    );
    let none = run(base, token, &["jobs", "--kind", "sweep", "--json"]).await;
    assert_code(&none, 0, "jobs --kind sweep");
    for line in none.stdout().lines() {
        let job: Value = serde_json::from_str(line).expect("a resource a line");
        assert_eq!(job["kind"], "sweep");
    }

    // cancel: a finished job cannot be; a running one is, and then it
    // ends as cancelled (exit status 1).
    let late = run(base, token, &["cancel", &id]).await;
    assert_code(&late, 1, "cancel of a finished job");
    assert!(late.stderr.contains("409"), "{}", late.stderr);
    let sweep = write_spec(dir, "sweep.json", &long_sweep());
    let long = run(base, token, &["submit", &sweep]).await;
    assert_code(&long, 0, "submit the long sweep");
    let long = long.stdout().trim().to_owned();
    server
        .wait_for(&long, Duration::from_secs(60), |j| j["status"] == "running")
        .await;
    assert_code(&run(base, token, &["cancel", &long]).await, 0, "cancel");
    assert_eq!(server.job(&long).await["status"], "cancelled");
    let watched = run(base, token, &["watch", &long]).await;
    assert_code(&watched, 1, "watch of a cancelled job");
    assert!(watched.stderr.contains("cancelled"), "{}", watched.stderr);

    // submit --wait: the result, into a file.
    let out = dir.join("logistic.json");
    let logistic = write_spec(dir, "logistic.json", &tiny_logistic(3.9));
    let waited = run(
        base,
        token,
        &[
            "submit",
            &logistic,
            "--wait",
            "-o",
            &out.display().to_string(),
        ],
    )
    .await;
    assert_code(&waited, 0, "submit --wait");
    let waited_id = waited
        .stderr
        .split_whitespace()
        .find(|w| uuid_like(w))
        .expect("the job id on stderr")
        .to_owned();
    assert!(std::fs::read(&out).expect("result file") == server.result_bytes(&waited_id).await);
}

fn uuid_like(text: &str) -> bool {
    text.len() == 36 && text.chars().all(|c| c.is_ascii_hexdigit() || c == '-')
}

async fn every_command_works_without_tokens(backend: Backend) {
    let server = Server::start(backend, Options::default().workers(1)).await;
    every_command(&server, None).await;
}

async fn every_command_works_with_a_token_and_none_without(backend: Backend) {
    let options = Options::default()
        .workers(1)
        .env("CHAOSLAB_TOKEN", "remote-secret,second-token");
    let server = Server::start(backend, options).await;
    // The token as the environment gives it: the first of the list.
    every_command(&server, Some("remote-secret,second-token")).await;
    let base = server.base.as_str();
    // --token, and the other token of the list.
    let listed = run(base, None, &["jobs", "--token", "second-token"]).await;
    assert_code(&listed, 0, "jobs --token");
    assert!(!listed.stdout().is_empty());
    let id = listed.stdout().split('\t').next().expect("id").to_owned();
    let spec = write_spec(server.db.dir.path(), "tiny.json", &tiny_logistic(3.6));
    let jobs_before = server.get_json("/v1/jobs").await["jobs"].clone();
    for args in [
        vec!["status", id.as_str()],
        vec!["watch", id.as_str()],
        vec!["result", id.as_str()],
        vec!["plot", id.as_str(), "--format", "svg"],
        vec!["cancel", id.as_str()],
        vec!["jobs"],
        vec!["submit", spec.as_str()],
    ] {
        let refused = run(base, None, &args).await;
        assert_code(&refused, 1, &format!("{args:?} without a token"));
        assert!(
            refused.stderr.contains("401") && refused.stderr.contains("--token"),
            "{args:?}: {}",
            refused.stderr
        );
        let wrong = run(base, Some("wrong"), &args).await;
        assert_code(&wrong, 1, &format!("{args:?} with a wrong token"));
    }
    // Nothing was submitted without the token.
    assert_eq!(server.get_json("/v1/jobs").await["jobs"], jobs_before);
}

async fn bad_input_failed_jobs_and_no_server_have_their_exit_statuses(backend: Backend) {
    let server = Server::start(backend, Options::default()).await;
    let base = server.base.as_str();
    let dir = server.db.dir.path();

    // 2: a spec that is not JSON, or one the server refuses: its field
    // errors a line each, as `chaoslab run` prints them (the parser names
    // the first problem it meets; the module's tests print several).
    let not_json = run_with(chaoslab(base, None), &["submit", "-"], Some(b"{ nope")).await;
    assert_code(&not_json, 2, "not JSON");
    assert!(
        not_json.stderr.starts_with("chaoslab: - is not JSON"),
        "{}",
        not_json.stderr
    );
    for bad in [
        json!({ "kind": "simulate", "model": { "type": "duffing", "F": "strong" } }),
        json!({ "kind": "simulate", "model": { "type": "duffing" }, "time": { "duration": -1 } }),
        json!({ "kind": "sweep", "base": { "model": { "type": "logistic" } },
                "axes": [ { "param": "nope", "values": [1] } ] }),
    ] {
        let bad_path = write_spec(dir, "bad.json", &bad);
        let refused = run(base, None, &["submit", &bad_path]).await;
        assert_code(&refused, 2, "invalid spec");
        let local = run_with(chaoslab(base, None), &["run", &bad_path], None).await;
        assert_code(&local, 2, "chaoslab run of the same spec");
        assert!(
            refused
                .stderr
                .lines()
                .all(|l| l.starts_with("chaoslab: invalid spec: /"))
        );
        assert_eq!(refused.stderr, local.stderr, "{bad}");
    }
    assert_code(
        &run(
            base,
            None,
            &["submit", &dir.join("missing.json").display().to_string()],
        )
        .await,
        2,
        "a spec file that does not exist",
    );
    // 2: what the server calls malformed, and a malformed id.
    let done = server.submit(&tiny_logistic(3.7)).await;
    server.finish(&done, Duration::from_secs(30)).await;
    let table = run(
        base,
        None,
        &["result", &done, "--format", "csv", "--table", "nope"],
    )
    .await;
    assert_code(&table, 2, "an unknown table");
    assert_code(
        &run(base, None, &["status", "../healthz"]).await,
        2,
        "not an id",
    );

    // 1: a job that fails, followed to its end; an id no job has.
    let failing = write_spec(dir, "failing.json", &failing_spec());
    let failed = run(base, None, &["submit", &failing, "--wait"]).await;
    assert_code(&failed, 1, "a failing job");
    assert!(
        failed.stderr.contains("failed: ") && failed.stderr.contains("step"),
        "{}",
        failed.stderr
    );
    assert!(failed.stdout.is_empty());
    let missing = run(
        base,
        None,
        &["status", "0190c0c0-0000-7000-8000-000000000000"],
    )
    .await;
    assert_code(&missing, 1, "no such job");
    assert!(missing.stderr.contains("404"), "{}", missing.stderr);
    // 1: the result of a job that failed.
    let failed_id = server.get_json("/v1/jobs?status=failed").await["jobs"][0]["id"]
        .as_str()
        .expect("the failed job")
        .to_owned();
    assert_code(
        &run(base, None, &["result", &failed_id]).await,
        1,
        "no result",
    );

    // 3: nothing listens there, for the whole (short) retry window.
    let closed = {
        let socket = std::net::TcpListener::bind("127.0.0.1:0").expect("port");
        socket.local_addr().expect("address")
    };
    let mut command = chaoslab(&format!("http://{closed}"), None);
    command.env("CHAOSLAB_RETRY_SECONDS", "1");
    let unreachable = run_with(command, &["submit", &failing, "--wait", "--verbose"], None).await;
    assert_code(&unreachable, 3, "no server");
    assert!(
        unreachable.stderr.contains("cannot reach"),
        "{}",
        unreachable.stderr
    );
    // It retried before giving up (the window, not a count, ends it).
    assert!(
        unreachable.stderr.contains("again in"),
        "{}",
        unreachable.stderr
    );
    for command in ["status", "watch", "result", "cancel"] {
        let closed = format!("http://{closed}");
        let ran = run(&closed, None, &[command, &done, "--retry-seconds", "0"]).await;
        assert_code(&ran, 3, &format!("{command} with no server"));
    }
    // A URL that is no server URL is a bad argument.
    let mut command = chaoslab("ftp://example.invalid", None);
    command.args(["jobs"]);
    assert_code(&run_with(command, &[], None).await, 2, "an ftp URL");
}

/// About six seconds of sweep (12 points), slow enough to restart under.
fn restart_sweep() -> Value {
    json!({ "kind": "sweep",
            "base": { "model": { "type": "duffing" }, "integrator": { "method": "rk4", "step": 0.0628 },
                      "time": { "transient": 0, "duration": 6.0e5 }, "sampling": { "count": 2000 } },
            "axes": [ { "param": "F", "from": 0.40, "to": 0.51, "count": 12 } ] })
}

async fn submit_wait_follows_the_job_across_a_server_restart(backend: Backend) {
    let mut first = Server::start(backend, Options::default().workers(1)).await;
    let base = first.base.clone();
    let dir = first.db.dir.path().to_owned();
    let spec = write_spec(&dir, "sweep.json", &restart_sweep());
    let out = dir.join("result.json");
    let mut command = chaoslab(&base, None);
    command.args(["submit", &spec, "--wait", "--verbose", "-o"]);
    command.arg(&out);
    let client = spawn(command, None);
    // Half way through, the server dies; another starts on its address.
    let id = loop {
        let jobs = first.get_json("/v1/jobs").await;
        if let Some(id) = jobs["jobs"][0]["id"].as_str() {
            break id.to_owned();
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let seen = first
        .wait_for(&id, Duration::from_secs(60), |j| {
            j["progress"]["done"].as_i64().is_some_and(|d| d >= 2)
        })
        .await;
    assert!(
        seen["progress"]["done"].as_i64() < Some(12),
        "too quick: {seen}"
    );
    first.kill();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let address = base.strip_prefix("http://").expect("http");
    let second = Server::start_on(first.db.clone(), Options::default().workers(1), address).await;
    let ran = finish(client, Duration::from_secs(180)).await;
    assert_code(&ran, 0, "submit --wait across the restart");
    assert!(
        ran.stderr.contains("broke") || ran.stderr.contains("again in"),
        "the client saw the server go: {}",
        ran.stderr
    );
    let job = second.job(&id).await;
    assert_eq!(job["status"], "succeeded");
    // Resumed by the second server: a shard the first held ran again (a
    // second attempt), or the first was killed between two shards and the
    // second ran the rest (two servers among the job's workers).
    let servers = job["shards"]["workers"].as_object().map_or(0, |w| w.len());
    assert!(job["attempts"].as_i64() >= Some(2) || servers >= 2, "{job}");
    assert!(std::fs::read(&out).expect("result") == second.result_bytes(&id).await);
    assert_eq!(
        second.get_json("/v1/jobs").await["jobs"]
            .as_array()
            .map(Vec::len),
        Some(1),
        "one job"
    );
}

/// A TCP proxy to `upstream` that, for the first `swallow` connections
/// whose first request is a submission, lets the request through, waits
/// for the server's answer and then closes the connection without handing
/// it on: the server has made the job, the client never hears of it.
async fn lossy_proxy(upstream: String, swallow: usize) -> (String, Arc<AtomicUsize>) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("proxy port");
    let address = format!("http://{}", listener.local_addr().expect("address"));
    let swallowed = Arc::new(AtomicUsize::new(0));
    let count = swallowed.clone();
    tokio::spawn(async move {
        while let Ok((mut client, _)) = listener.accept().await {
            let upstream = upstream.clone();
            let count = count.clone();
            tokio::spawn(async move {
                let Ok(mut server) = tokio::net::TcpStream::connect(&upstream).await else {
                    return;
                };
                let mut first = vec![0u8; 64 * 1024];
                let Ok(n) = client.read(&mut first).await else {
                    return;
                };
                if server.write_all(&first[..n]).await.is_err() {
                    return;
                }
                let submission = first[..n].starts_with(b"POST /v1/jobs ");
                if submission && count.fetch_add(1, Ordering::SeqCst) < swallow {
                    let (mut from_client, _) = client.split();
                    let (mut from_server, mut to_server) = server.split();
                    let forward = tokio::io::copy(&mut from_client, &mut to_server);
                    let mut answer = [0u8; 1];
                    tokio::select! {
                        _ = forward => {}
                        _ = from_server.read_exact(&mut answer) => {}
                    }
                    return;
                }
                let _ = tokio::io::copy_bidirectional(&mut client, &mut server).await;
            });
        }
    });
    (address, swallowed)
}

async fn a_submission_whose_answer_is_lost_makes_one_job(backend: Backend) {
    let server = Server::start(backend, Options::default()).await;
    let upstream = server
        .base
        .strip_prefix("http://")
        .expect("http")
        .to_owned();
    let (proxy, swallowed) = lossy_proxy(upstream, 2).await;
    let spec = write_spec(server.db.dir.path(), "tiny.json", &tiny_logistic(3.8));
    let ran = run(&proxy, None, &["submit", &spec, "--verbose"]).await;
    assert_code(&ran, 0, "a submission retried twice");
    assert_eq!(
        swallowed.load(Ordering::SeqCst),
        3,
        "two answers lost, the third heard"
    );
    assert!(ran.stderr.contains("Idempotency-Key: "), "{}", ran.stderr);
    assert!(ran.stderr.contains("already there"), "{}", ran.stderr);
    let id = ran.stdout().trim().to_owned();
    let jobs = server.get_json("/v1/jobs").await;
    let jobs = jobs["jobs"].as_array().expect("jobs");
    assert_eq!(jobs.len(), 1, "{jobs:?}");
    assert_eq!(jobs[0]["id"], id.as_str());

    // The same key from another run of the command: the same job again,
    // and with another spec a 422 (exit status 2).
    let again = run(&server.base, None, &["submit", &spec, "--key", "batch-7"]).await;
    let twice = run(&server.base, None, &["submit", &spec, "--key", "batch-7"]).await;
    assert_code(&again, 0, "--key");
    assert_eq!(again.stdout(), twice.stdout());
    let other = write_spec(server.db.dir.path(), "other.json", &tiny_logistic(3.85));
    let reused = run(&server.base, None, &["submit", &other, "--key", "batch-7"]).await;
    assert_code(&reused, 2, "the key with another spec");
    assert!(
        reused.stderr.contains("Idempotency-Key"),
        "{}",
        reused.stderr
    );
    assert_eq!(
        server.get_json("/v1/jobs").await["jobs"]
            .as_array()
            .map(Vec::len),
        Some(2)
    );
}

crate::backends!(
    every_command_works_without_tokens,
    every_command_works_with_a_token_and_none_without,
    bad_input_failed_jobs_and_no_server_have_their_exit_statuses,
    submit_wait_follows_the_job_across_a_server_restart,
    a_submission_whose_answer_is_lost_makes_one_job,
);

/// A TLS-terminating proxy on `localhost`, with a self-signed certificate
/// made by `openssl`, in front of `upstream`. Returns its port and the
/// certificate's file.
async fn tls_proxy(dir: &Path, upstream: String) -> Option<(u16, std::path::PathBuf)> {
    use rustls::pki_types::pem::PemObject;
    use rustls::pki_types::{CertificateDer, PrivateKeyDer};
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    let made = Command::new("openssl")
        .args([
            "req",
            "-x509",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
        ])
        .args(["-nodes", "-days", "1", "-subj", "/CN=localhost"])
        .args(["-addext", "subjectAltName=DNS:localhost"])
        // A server's certificate, not a CA's (webpki refuses a CA as one).
        .args(["-addext", "basicConstraints=critical,CA:FALSE"])
        .arg("-keyout")
        .arg(&key)
        .arg("-out")
        .arg(&cert)
        .stderr(Stdio::null())
        .status()
        .ok()?;
    if !made.success() {
        return None;
    }
    let certs = CertificateDer::pem_file_iter(&cert)
        .expect("certificate")
        .collect::<Result<Vec<_>, _>>()
        .expect("certificate");
    let key = PrivateKeyDer::from_pem_file(&key).expect("key");
    let provider = Arc::new(tls_provider());
    let config = rustls::ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .expect("versions")
        .with_no_client_auth()
        .with_single_cert(certs, key)
        .expect("server config");
    let acceptor = tokio_rustls::TlsAcceptor::from(Arc::new(config));
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("proxy port");
    let port = listener.local_addr().expect("address").port();
    tokio::spawn(async move {
        while let Ok((tcp, _)) = listener.accept().await {
            let (acceptor, upstream) = (acceptor.clone(), upstream.clone());
            tokio::spawn(async move {
                let Ok(mut tls) = acceptor.accept(tcp).await else {
                    return;
                };
                let Ok(mut server) = tokio::net::TcpStream::connect(&upstream).await else {
                    return;
                };
                let _ = tokio::io::copy_bidirectional(&mut tls, &mut server).await;
            });
        }
    });
    Some((port, cert))
}

#[expect(deprecated, reason = "the ring provider, as the client uses")]
fn tls_provider() -> rustls::crypto::CryptoProvider {
    rustls::crypto::ring::default_provider()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn https_through_a_tls_terminating_proxy() {
    let server = Server::start(Backend::Sqlite, Options::default()).await;
    let upstream = server
        .base
        .strip_prefix("http://")
        .expect("http")
        .to_owned();
    let Some((port, cert)) = tls_proxy(server.db.dir.path(), upstream).await else {
        assert!(
            std::env::var("CI").is_err(),
            "openssl is needed to make the test certificate"
        );
        eprintln!("SKIPPED (no openssl to make a certificate)");
        return;
    };
    let url = format!("https://localhost:{port}");
    let spec = write_spec(server.db.dir.path(), "tiny.json", &tiny_logistic(3.7));
    let mut trusted = chaoslab(&url, None);
    trusted.env("SSL_CERT_FILE", &cert);
    let ran = run_with(trusted, &["submit", &spec, "--wait"], None).await;
    assert_code(&ran, 0, "submit --wait over https");
    let result: Value = serde_json::from_slice(&ran.stdout).expect("result JSON");
    assert_eq!(result["kind"], "simulate");
    // A certificate nobody vouched for is refused, not retried for long.
    let mut untrusted = chaoslab(&url, None);
    untrusted.env("SSL_CERT_FILE", "/dev/null");
    // An empty directory: the test's own certificate lies beside the database.
    let no_roots = server.db.dir.path().join("no-roots");
    std::fs::create_dir_all(&no_roots).expect("directory");
    untrusted.env("SSL_CERT_DIR", &no_roots);
    untrusted.env("CHAOSLAB_RETRY_SECONDS", "0");
    let refused = run_with(untrusted, &["jobs"], None).await;
    assert_ne!(refused.code, 0, "{}", refused.stderr);
    assert!(refused.stderr.contains("certificate"), "{}", refused.stderr);
}
