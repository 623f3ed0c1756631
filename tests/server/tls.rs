//! PostgreSQL over TLS: a throwaway cluster that takes TCP connections
//! over TLS only (`hostssl` lines alone in its pg_hba.conf), its
//! certificate signed by an authority of its own. `serve` and `worker`
//! connect with `sslmode=verify-full` and that authority (`sslrootcert`)
//! and run a job between them; a plain connection is turned away by the
//! cluster, and an authority that did not sign its certificate is refused
//! by the worker at once, not waited on. A password given on the command
//! line is warned about.

use crate::postgres::Cluster;
use crate::support::{Database, Options, Server, Worker, binary};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

/// The test database's URL with `sslmode=verify-full` under `ca`.
fn verified(url: &str, ca: &Path) -> String {
    url.replace(
        "sslmode=require",
        &format!("sslmode=verify-full&sslrootcert={}", ca.display()),
    )
}

/// `chaoslab worker --database URL`, which is expected to fail at start:
/// its exit status and stderr.
fn worker_refused(url: &str) -> (Option<i32>, String) {
    let mut command = Command::new(binary());
    for (key, _) in std::env::vars() {
        if key.starts_with("CHAOSLAB_") {
            command.env_remove(key);
        }
    }
    let out = command
        .args([
            "worker",
            "--database",
            url,
            "--database-wait-seconds",
            "0",
            "--threads",
            "1",
        ])
        .env("CHAOSLAB_LOG", "warn")
        .stdin(Stdio::null())
        .output()
        .expect("chaoslab worker runs");
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_and_worker_verify_postgres_and_refuse_a_wrong_authority() {
    let Some(cluster) = Cluster::private_tls() else {
        return;
    };
    let tls = cluster.tls.clone().expect("the cluster's authorities");
    let db = Database::on(&cluster).await;
    let url = db.argument();
    assert!(url.contains("sslmode=require"), "{url}");
    let good = verified(&url, &tls.ca);

    // With a password in the URL on the command line (the cluster trusts
    // every local connection, so any password does): it works, and is
    // warned about.
    let with_password = good.replacen("postgres@", "postgres:not-secret@", 1);
    let server = Server::start_in(
        db.clone(),
        Options::default().workers(0).database(&with_password),
    )
    .await;
    let worker = Worker::start_on(&db, &good, "over-tls", &[], &[]).await;
    let id = server.submit(&crate::jobs::tiny_logistic(3.8)).await;
    let done = server.finish(&id, Duration::from_secs(60)).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    let workers = server.get_json("/v1/workers").await;
    assert!(workers.to_string().contains("over-tls"), "{workers}");
    assert!(
        server
            .log_text()
            .contains("password is on the command line"),
        "{}",
        server.log_text()
    );
    assert!(
        !worker
            .log_text()
            .contains("password is on the command line"),
        "{}",
        worker.log_text()
    );

    // No TLS: the cluster has no line for it.
    let plain = url.replace("sslmode=require", "sslmode=disable");
    let (code, stderr) = worker_refused(&plain);
    assert_ne!(code, Some(0), "{stderr}");
    assert!(stderr.contains("no pg_hba.conf entry"), "{stderr}");
    // An authority that signed nothing of the cluster's: refused at once.
    let (code, stderr) = worker_refused(&verified(&url, &tls.wrong_ca));
    assert_ne!(code, Some(0), "{stderr}");
    assert!(stderr.contains("certificate"), "{stderr}");
    assert!(!stderr.contains("cannot be reached yet"), "{stderr}");
}
