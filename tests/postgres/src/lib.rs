//! A real PostgreSQL for the tests, never a mock: shared by the store's
//! conformance suite (queue/src/store/tests.rs) and the black-box server
//! tests (tests/server/), as the dev-only crate chaoslab-test-postgres.
//!
//! With `CHAOSLAB_TEST_POSTGRES` set (a server URL whose user may create
//! databases), the tests use that server. Otherwise the first test that
//! asks starts a throwaway cluster from the installed binaries: `initdb`
//! into a temporary folder, `postgres` on a free loopback port, run as the
//! `postgres` user when the tests run as root (PostgreSQL refuses to run as
//! root). Each test gets a database of its own, dropped when it ends. A
//! watchdog process stops the cluster and removes its folder once the test
//! binary exits, however it exits (Rust never drops statics, and a panic
//! or a kill skips any clean-up the binary could do itself).
//!
//! Where no PostgreSQL can be found the tests that need one print a loud
//! `SKIPPED` line and pass, except under `CI=true`, where they fail: CI
//! always runs them.

use std::os::unix::fs::MetadataExt;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// The variable naming an existing server to use instead.
pub const URL_ENV: &str = "CHAOSLAB_TEST_POSTGRES";

/// A PostgreSQL server the tests may create databases on.
#[derive(Debug)]
pub struct Cluster {
    /// `postgres://user@host:port` (with password, if any), no database.
    base: String,
    /// What every URL of it ends with (`?sslmode=require` on a TLS cluster).
    params: String,
    /// The certificate authorities of a TLS cluster.
    pub tls: Option<TlsFiles>,
    /// The cluster's folder and port, when the harness started it.
    own: Option<OwnCluster>,
}

/// A TLS cluster's certificate authorities, as PEM files.
#[derive(Debug, Clone)]
pub struct TlsFiles {
    /// The authority that signed the server's certificate (for
    /// `localhost` and `127.0.0.1`).
    pub ca: PathBuf,
    /// An authority that signed nothing of it.
    pub wrong_ca: PathBuf,
}

#[derive(Debug)]
struct OwnCluster {
    bin: PathBuf,
    dir: PathBuf,
    port: u16,
    as_postgres: bool,
    /// Stopped by its own drop (private clusters) rather than only by the
    /// watchdog at exit.
    stop_on_drop: bool,
    /// `listen_addresses`: loopback, and the addresses of test hosts.
    listen: String,
}

pub fn running_as_root() -> bool {
    std::fs::metadata("/proc/self").is_ok_and(|m| m.uid() == 0)
}

pub fn in_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v == "true")
}

/// The installed server binaries: the newest /usr/lib/postgresql/N/bin,
/// or `pg_config --bindir`.
fn find_binaries() -> Option<PathBuf> {
    let mut versions: Vec<(u32, PathBuf)> = std::fs::read_dir("/usr/lib/postgresql")
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|entry| {
            let version = entry.file_name().to_str()?.parse().ok()?;
            let bin = entry.path().join("bin");
            bin.join("initdb").exists().then_some((version, bin))
        })
        .collect();
    versions.sort();
    if let Some((_, bin)) = versions.pop() {
        return Some(bin);
    }
    let out = Command::new("pg_config").arg("--bindir").output().ok()?;
    let bin = PathBuf::from(String::from_utf8(out.stdout).ok()?.trim());
    bin.join("initdb").exists().then_some(bin)
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

impl OwnCluster {
    fn command(&self, program: &str) -> Command {
        let path = self.bin.join(program);
        if self.as_postgres {
            let mut c = Command::new("runuser");
            c.args(["-u", "postgres", "--"]).arg(path);
            c
        } else {
            Command::new(path)
        }
    }

    fn data(&self) -> PathBuf {
        self.dir.join("data")
    }

    fn pg_ctl(&self, args: &[&str]) -> Result<(), String> {
        let out = self
            .command("pg_ctl")
            .arg("-D")
            .arg(self.data())
            .args(args)
            .stdin(Stdio::null())
            .output()
            .map_err(|e| format!("pg_ctl: {e}"))?;
        if out.status.success() {
            Ok(())
        } else {
            Err(format!(
                "pg_ctl {args:?}: {}{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            ))
        }
    }

    /// Makes a throwaway authority, a certificate it signs for
    /// `localhost` and `127.0.0.1`, and a second authority that signs
    /// nothing; turns TLS on and lets TCP connections in over TLS only.
    fn serve_tls(&self) -> Result<TlsFiles, String> {
        let dir = self.dir.join("tls");
        std::fs::create_dir_all(&dir).map_err(|e| format!("tls folder: {e}"))?;
        let path = |name: &str| dir.join(name).display().to_string();
        std::fs::write(
            dir.join("server.ext"),
            "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n",
        )
        .map_err(|e| format!("server.ext: {e}"))?;
        // Two authorities, and the server's key and certificate signed by the
        // first (no white space in any argument: the lines are split on it).
        let authority = |stem: &str| {
            format!(
                "req -x509 -newkey rsa:2048 -nodes -days 2 -subj /CN=chaoslab-{stem} -keyout {} -out {}",
                path(&format!("{stem}.key")),
                path(&format!("{stem}.pem"))
            )
        };
        let steps = [
            authority("ca"),
            authority("wrong"),
            format!(
                "req -newkey rsa:2048 -nodes -subj /CN=localhost -keyout {} -out {}",
                path("server.key"),
                path("server.csr")
            ),
            format!(
                "x509 -req -in {} -CA {} -CAkey {} -CAcreateserial -days 2 -extfile {} -out {}",
                path("server.csr"),
                path("ca.pem"),
                path("ca.key"),
                path("server.ext"),
                path("server.crt")
            ),
        ];
        for step in &steps {
            let args: Vec<&str> = step.split_whitespace().collect();
            let out = Command::new("openssl")
                .args(&args)
                .stdin(Stdio::null())
                .output()
                .map_err(|e| format!("openssl (is it installed?): {e}"))?;
            if !out.status.success() {
                return Err(format!(
                    "openssl {args:?}: {}",
                    String::from_utf8_lossy(&out.stderr)
                ));
            }
        }
        if self.as_postgres {
            let status = Command::new("chown")
                .args(["-R", "postgres:"])
                .arg(&dir)
                .status()
                .map_err(|e| format!("chown: {e}"))?;
            if !status.success() {
                return Err("cannot hand the certificates to the postgres user".into());
            }
        }
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(
            dir.join("server.key"),
            std::fs::Permissions::from_mode(0o600),
        )
        .map_err(|e| format!("server.key: {e}"))?;
        let conf = format!(
            "\nssl = on\nssl_cert_file = '{}'\nssl_key_file = '{}'\n",
            path("server.crt"),
            path("server.key")
        );
        let mut postgresql = std::fs::OpenOptions::new()
            .append(true)
            .open(self.data().join("postgresql.conf"))
            .map_err(|e| format!("postgresql.conf: {e}"))?;
        use std::io::Write;
        postgresql
            .write_all(conf.as_bytes())
            .map_err(|e| format!("postgresql.conf: {e}"))?;
        // The socket for pg_ctl; TCP over TLS alone.
        std::fs::write(
            self.data().join("pg_hba.conf"),
            "local all all trust\nhostssl all all 127.0.0.1/32 trust\nhostssl all all ::1/128 trust\n",
        )
        .map_err(|e| format!("pg_hba.conf: {e}"))?;
        Ok(TlsFiles {
            ca: dir.join("ca.pem"),
            wrong_ca: dir.join("wrong.pem"),
        })
    }

    fn start(&self) -> Result<(), String> {
        // No fsync: the tests never outlive the machine. A private cluster
        // is stopped as if it crashed, so its commits must reach the WAL
        // before they are acknowledged (synchronous_commit on, PostgreSQL's
        // default), as a real database's do; the shared one may lose its
        // last commits on a crash, which never comes.
        let options = format!(
            "-p {} -k {} -c listen_addresses={} -c fsync=off -c synchronous_commit={} \
             -c full_page_writes=off -c max_connections=400 -c shared_buffers=64MB",
            self.port,
            self.dir.display(),
            self.listen,
            if self.stop_on_drop { "on" } else { "off" }
        );
        self.pg_ctl(&[
            "-l",
            &self.dir.join("postgres.log").display().to_string(),
            "-o",
            &options,
            "-w",
            "-t",
            "60",
            "start",
        ])
    }

    fn stop(&self) -> Result<(), String> {
        self.pg_ctl(&["-m", "immediate", "-w", "stop"])
    }
}

impl Cluster {
    /// The cluster every test of this binary shares, if there is one.
    pub fn shared() -> Option<&'static Cluster> {
        static SHARED: OnceLock<Result<Cluster, String>> = OnceLock::new();
        match SHARED.get_or_init(|| match std::env::var(URL_ENV) {
            Ok(url) if !url.trim().is_empty() => Ok(Cluster {
                base: url.trim().trim_end_matches('/').to_owned(),
                params: String::new(),
                tls: None,
                own: None,
            }),
            _ => Cluster::start_own(false, &[], None, false),
        }) {
            Ok(cluster) => Some(cluster),
            Err(reason) => {
                skip(reason);
                None
            }
        }
    }

    /// A cluster of this test's own, stopped when it is dropped (for tests
    /// that stop and restart the database); needs the binaries even when
    /// `CHAOSLAB_TEST_POSTGRES` is set.
    pub fn private() -> Option<Cluster> {
        match Cluster::start_own(true, &[], None, false) {
            Ok(cluster) => Some(cluster),
            Err(reason) => {
                skip(&reason);
                None
            }
        }
    }

    /// A private cluster that also listens on `addresses` (of test hosts
    /// in network namespaces) and lets `network` (a CIDR) in.
    pub fn private_on(addresses: &[String], network: &str) -> Option<Cluster> {
        match Cluster::start_own(true, addresses, Some(network), false) {
            Ok(cluster) => Some(cluster),
            Err(reason) => {
                skip(&reason);
                None
            }
        }
    }

    /// A private cluster that takes TCP connections over TLS only
    /// (`hostssl` lines alone in pg_hba.conf), with a certificate for
    /// `localhost` and `127.0.0.1` signed by a throwaway authority
    /// ([`Cluster::tls`]). Its own URLs carry `sslmode=require`.
    pub fn private_tls() -> Option<Cluster> {
        match Cluster::start_own(true, &[], None, true) {
            Ok(cluster) => Some(cluster),
            Err(reason) => {
                skip(&reason);
                None
            }
        }
    }

    fn start_own(
        stop_on_drop: bool,
        addresses: &[String],
        network: Option<&str>,
        tls: bool,
    ) -> Result<Cluster, String> {
        let bin = find_binaries().ok_or_else(|| {
            format!(
                "no PostgreSQL: set {URL_ENV} or install the server (initdb not found under /usr/lib/postgresql or by pg_config)"
            )
        })?;
        let dir = tempfile::Builder::new()
            .prefix("chaoslab-pg-")
            .tempdir()
            .map_err(|e| format!("tempdir: {e}"))?
            .keep();
        let as_postgres = running_as_root();
        let own = OwnCluster {
            bin,
            dir: dir.clone(),
            port: free_port(),
            as_postgres,
            stop_on_drop,
            listen: std::iter::once("127.0.0.1".to_owned())
                .chain(addresses.iter().cloned())
                .collect::<Vec<_>>()
                .join(","),
        };
        if as_postgres {
            let status = Command::new("chown")
                .args(["-R", "postgres:"])
                .arg(&dir)
                .status()
                .map_err(|e| format!("chown: {e}"))?;
            if !status.success() {
                return Err("cannot hand the cluster's folder to the postgres user".into());
            }
        }
        let out = own
            .command("initdb")
            .arg("-D")
            .arg(own.data())
            .args([
                "-U",
                "postgres",
                "--auth=trust",
                "--no-sync",
                "-E",
                "UTF8",
                "--locale=C",
            ])
            .stdin(Stdio::null())
            .output()
            .map_err(|e| format!("initdb: {e}"))?;
        if !out.status.success() {
            return Err(format!(
                "initdb failed: {}",
                String::from_utf8_lossy(&out.stderr)
            ));
        }
        if let Some(network) = network {
            use std::io::Write;
            let mut hba = std::fs::OpenOptions::new()
                .append(true)
                .open(own.data().join("pg_hba.conf"))
                .map_err(|e| format!("pg_hba.conf: {e}"))?;
            writeln!(hba, "host all all {network} trust")
                .map_err(|e| format!("pg_hba.conf: {e}"))?;
        }
        let files = if tls { Some(own.serve_tls()?) } else { None };
        own.start()?;
        spawn_watchdog(&own);
        Ok(Cluster {
            base: format!("postgres://postgres@127.0.0.1:{}", own.port),
            params: if tls {
                "?sslmode=require".into()
            } else {
                String::new()
            },
            tls: files,
            own: Some(own),
        })
    }

    /// A URL of `database` on this server.
    pub fn url(&self, database: &str) -> String {
        format!("{}/{database}{}", self.base, self.params)
    }

    /// A new, empty database, dropped with the returned guard.
    pub async fn database(&'static self) -> TestDatabase {
        self.database_on()
            .await
            .unwrap_or_else(|e| panic!("creating a test database: {e}"))
    }

    /// A new database on a cluster the caller owns.
    pub async fn database_owned(&self) -> TestDatabase {
        self.database_on()
            .await
            .unwrap_or_else(|e| panic!("creating a test database: {e}"))
    }

    async fn database_on(&self) -> Result<TestDatabase, sqlx::Error> {
        use sqlx::Connection;
        let name = format!("chaoslab_test_{}", uuid::Uuid::now_v7().simple());
        let mut admin = sqlx::PgConnection::connect(&self.url("postgres")).await?;
        sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}")))
            .execute(&mut admin)
            .await?;
        admin.close().await?;
        Ok(TestDatabase {
            url: self.url(&name),
            admin: self.url("postgres"),
            name,
        })
    }

    /// Stops the server (only a cluster the harness started).
    pub fn stop(&self) {
        let own = self.own.as_ref().expect("a cluster of the harness's own");
        own.stop().expect("pg_ctl stop");
    }

    /// Sends `signal` (`-STOP`, `-CONT`) to the postmaster and every
    /// process it started (only a cluster the harness started). SIGSTOP is
    /// a database that hangs with its sockets open, as one on a machine
    /// that froze or behind a cut cable: nothing is refused, nothing
    /// answers.
    pub fn signal_all(&self, signal: &str) {
        let own = self.own.as_ref().expect("a cluster of the harness's own");
        let pid_file =
            std::fs::read_to_string(own.data().join("postmaster.pid")).expect("postmaster.pid");
        let postmaster = pid_file
            .lines()
            .next()
            .expect("the postmaster's pid")
            .trim()
            .to_owned();
        let children = Command::new("pgrep")
            .args(["-P", &postmaster])
            .output()
            .expect("pgrep runs");
        let mut pids = vec![postmaster];
        pids.extend(
            String::from_utf8_lossy(&children.stdout)
                .split_whitespace()
                .map(str::to_owned),
        );
        let sent = Command::new("kill")
            .arg(signal)
            .args(&pids)
            .status()
            .expect("kill runs");
        assert!(sent.success(), "kill {signal} {pids:?}");
    }

    /// Starts it again on the same port, with the same data.
    pub fn start_again(&self) {
        let own = self.own.as_ref().expect("a cluster of the harness's own");
        own.start().expect("pg_ctl start");
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        if let Some(own) = &self.own
            && own.stop_on_drop
        {
            let _ = own.stop();
            let _ = std::fs::remove_dir_all(&own.dir);
        }
    }
}

/// Stops the cluster and removes its folder once this process is gone.
fn spawn_watchdog(own: &OwnCluster) {
    let parent = std::process::id();
    let stop = format!(
        "{} {} -D {} -m immediate -w stop",
        if own.as_postgres {
            "runuser -u postgres --"
        } else {
            ""
        },
        own.bin.join("pg_ctl").display(),
        own.data().display()
    );
    let script = format!(
        "while kill -0 {parent} 2>/dev/null; do sleep 0.2; done; {stop} >/dev/null 2>&1; rm -rf {}",
        own.dir.display()
    );
    let _ = Command::new("setsid")
        .args(["sh", "-c", &script])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn();
}

fn skip(reason: &str) {
    assert!(
        !in_ci(),
        "PostgreSQL tests cannot run under CI=true: {reason}"
    );
    // Straight to stderr, not through eprintln!, which the test harness
    // captures (and shows only for failing tests): once per test binary.
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        use std::io::Write;
        let _ = writeln!(
            std::io::stderr(),
            "SKIPPED (no PostgreSQL): every PostgreSQL test of this binary passes without running: {reason}"
        );
    });
}

/// A database of one test.
#[derive(Debug)]
pub struct TestDatabase {
    pub url: String,
    pub name: String,
    admin: String,
}

impl Drop for TestDatabase {
    fn drop(&mut self) {
        let admin = self.admin.clone();
        let name = self.name.clone();
        // Drop is synchronous and may run on a runtime's thread: drop the
        // database from a thread and runtime of its own.
        let done = std::thread::spawn(move || {
            let runtime = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .ok()?;
            runtime.block_on(async {
                use sqlx::Connection;
                let deadline = Instant::now() + Duration::from_secs(3);
                loop {
                    let attempt = async {
                        let mut c = sqlx::PgConnection::connect(&admin).await?;
                        sqlx::query(sqlx::AssertSqlSafe(format!(
                            "DROP DATABASE IF EXISTS {name} WITH (FORCE)"
                        )))
                        .execute(&mut c)
                        .await?;
                        c.close().await
                    };
                    match attempt.await {
                        Ok(()) => return Some(()),
                        // A private cluster the test stopped: nothing to drop.
                        Err(_) if Instant::now() > deadline => return None,
                        Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
                    }
                }
            })
        });
        let _ = done.join();
    }
}
