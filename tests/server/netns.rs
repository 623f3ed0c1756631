//! Several machines, for real: PostgreSQL on the host, and each worker on
//! a host of its own, a network namespace with a veth pair and addresses of
//! its own, so the workers reach the database over a network as on a lab
//! cluster. Taking one namespace's link down mid-sweep cuts that worker
//! off: its shards go to the others once its lease runs out, and the
//! result is still the bytes of `chaoslab run`.
//!
//! Needs root and `ip` (iproute2). Without them the test says so loudly and
//! passes, except under CI=true, where it fails. Namespaces, links and
//! processes are removed however the test ends (a drop guard), and ones
//! left by an earlier run that was killed are removed at the start. The
//! addresses are in 10.x.y.0/24 with x.y from the test's pid, checked to be
//! unused on this machine; nothing is routed beyond the veth pairs.

use crate::postgres::{Cluster, in_ci, running_as_root};
use crate::support::{Database, Options, Server, Worker};
use crate::workers::{five_bar_sweep, run_on_threads, shards_of, task_rows, wait_fleet};
use std::process::Command;
use std::time::{Duration, Instant};

/// Runs `ip ARGS`, returning whether it succeeded (and why not).
fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("ip: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// One test host: a namespace, the veth pair that links it to the host.
#[derive(Debug)]
struct Host {
    namespace: String,
    /// The host's end of the pair (its link is what the test cuts).
    link: String,
    /// The host's address on the pair, which the worker connects to.
    host_address: String,
}

/// The namespaces of one test, removed with it.
#[derive(Debug)]
struct Lab {
    hosts: Vec<Host>,
    network: String,
}

const PREFIX: &str = "chl";

impl Lab {
    /// `n` namespaces, each reaching the host over its own /30.
    fn new(n: usize) -> Result<Lab, String> {
        Lab::sweep_leftovers();
        let pid = std::process::id();
        let (x, y) = (200 + (pid / 256) % 50, pid % 256);
        let network = format!("10.{x}.{y}.0/24");
        let in_use = Command::new("ip")
            .args(["-o", "addr"])
            .output()
            .map_err(|e| format!("ip: {e}"))?;
        if String::from_utf8_lossy(&in_use.stdout).contains(&format!(" 10.{x}.{y}.")) {
            return Err(format!("{network} is in use on this machine"));
        }
        let mut lab = Lab {
            hosts: Vec::new(),
            network,
        };
        for i in 0..n {
            let namespace = format!("{PREFIX}{pid}n{i}");
            let link = format!("{PREFIX}{pid}h{i}");
            let peer = format!("{PREFIX}{pid}p{i}");
            let host_address = format!("10.{x}.{y}.{}", 4 * i + 1);
            let ns_address = format!("10.{x}.{y}.{}/30", 4 * i + 2);
            ip(&["netns", "add", &namespace])?;
            // Recorded at once: the drop removes what exists so far.
            lab.hosts.push(Host {
                namespace: namespace.clone(),
                link: link.clone(),
                host_address: host_address.clone(),
            });
            ip(&["link", "add", &link, "type", "veth", "peer", "name", &peer])?;
            ip(&["link", "set", &peer, "netns", &namespace])?;
            ip(&["addr", "add", &format!("{host_address}/30"), "dev", &link])?;
            ip(&["link", "set", &link, "up"])?;
            ip(&[
                "netns",
                "exec",
                &namespace,
                "ip",
                "addr",
                "add",
                &ns_address,
                "dev",
                &peer,
            ])?;
            ip(&[
                "netns", "exec", &namespace, "ip", "link", "set", &peer, "up",
            ])?;
            ip(&["netns", "exec", &namespace, "ip", "link", "set", "lo", "up"])?;
        }
        Ok(lab)
    }

    /// Removes namespaces and links of earlier runs whose process is gone.
    fn sweep_leftovers() {
        let Ok(out) = Command::new("ip").args(["netns", "list"]).output() else {
            return;
        };
        for line in String::from_utf8_lossy(&out.stdout).lines() {
            let Some(name) = line.split_whitespace().next() else {
                continue;
            };
            let Some(pid) = name
                .strip_prefix(PREFIX)
                .and_then(|rest| rest.split('n').next())
                .and_then(|pid| pid.parse::<u32>().ok())
            else {
                continue;
            };
            let alive = std::path::Path::new(&format!("/proc/{pid}")).exists();
            if !alive {
                let i = name.rsplit('n').next().unwrap_or("0");
                let _ = ip(&["link", "del", &format!("{PREFIX}{pid}h{i}")]);
                let _ = ip(&["netns", "del", name]);
            }
        }
    }
}

impl Drop for Lab {
    fn drop(&mut self) {
        for host in &self.hosts {
            // Deleting one end of a veth pair deletes the other.
            let _ = ip(&["link", "del", &host.link]);
            if let Err(e) = ip(&["netns", "del", &host.namespace]) {
                eprintln!("leaving namespace {}: {e}", host.namespace);
            }
        }
    }
}

/// Why this machine cannot run the test, if it cannot.
fn unavailable() -> Option<String> {
    if !running_as_root() {
        return Some("not root (network namespaces need CAP_SYS_ADMIN)".into());
    }
    if Command::new("ip").arg("-V").output().is_err() {
        return Some("no `ip` command (iproute2)".into());
    }
    None
}

fn skip(reason: &str) {
    assert!(
        !in_ci(),
        "the network-namespace test cannot run under CI=true: {reason}"
    );
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "SKIPPED (network namespaces): {reason}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn workers_on_hosts_of_their_own_survive_a_link_cut_mid_sweep() {
    if let Some(reason) = unavailable() {
        skip(&reason);
        return;
    }
    // Declared first, so dropped last: the namespaces outlive the
    // processes inside them, whichever way the test ends.
    let lab = Lab::new(3).unwrap_or_else(|reason| panic!("setting up the test hosts: {reason}"));
    let addresses: Vec<String> = lab.hosts.iter().map(|h| h.host_address.clone()).collect();
    let Some(cluster) = Cluster::private_on(&addresses, &lab.network) else {
        return;
    };
    let db = Database::on(&cluster).await;
    let spec = five_bar_sweep();
    let expected = tokio::task::spawn_blocking({
        let spec = spec.clone();
        move || run_on_threads(&spec, 2)
    });
    let api = Server::start_in(db.clone(), Options::default().workers(0)).await;
    let local = db.postgres.as_ref().expect("PostgreSQL").url.clone();
    let mut workers = Vec::new();
    for (i, host) in lab.hosts.iter().enumerate() {
        // The same database, by the host's address on this namespace's
        // link: the only way out of the namespace.
        let url = local.replacen("127.0.0.1", &host.host_address, 1);
        assert_ne!(url, local, "the test database's URL names 127.0.0.1");
        workers.push(
            Worker::start_on(
                &db,
                &url,
                &format!("host-{i}"),
                &["--lease-seconds", "3", "--heartbeat-seconds", "0.5"],
                &["ip", "netns", "exec", &host.namespace],
            )
            .await,
        );
    }
    let id = api.submit(&spec).await;
    // Every host inside a shard of the sweep: all three reach the database.
    wait_fleet(&api, Duration::from_secs(60), |w| {
        (0..3).all(|i| shards_of(w, &format!("host-{i}")).iter().any(|s| s.0 == id))
    })
    .await;
    ip(&["link", "set", &lab.hosts[1].link, "down"]).expect("the link goes down");
    let cut_at = Instant::now();
    // What host-1 held when it was cut off, from the database itself (a
    // commit already on the wire may still land: read after a moment).
    tokio::time::sleep(Duration::from_millis(200)).await;
    let held: Vec<(i64, i64)> = task_rows(&db, &id)
        .await
        .into_iter()
        .filter(|t| t.1 == "running" && t.3.as_deref() == Some("host-1"))
        .map(|t| (t.0, t.2))
        .collect();
    assert!(
        !held.is_empty(),
        "host-1 held no shard when its link went down"
    );
    let job = api.finish(&id, Duration::from_secs(240)).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert!(
        api.result_bytes(&id).await == expected.await.expect("reference"),
        "the sweep finished over the network differs from chaoslab run"
    );
    // The cut-off host's shards were done by the others, once its lease
    // had run out.
    assert!(
        cut_at.elapsed() > Duration::from_secs(3),
        "done before host-1's lease could run out"
    );
    let tasks = task_rows(&db, &id).await;
    for (shard, attempt) in &held {
        let (_, status, attempts, worker) = tasks
            .iter()
            .find(|t| t.0 == *shard)
            .expect("its row")
            .clone();
        assert_eq!(status, "done", "shard {shard}");
        assert!(attempts > *attempt, "shard {shard} was taken over");
        assert_ne!(worker.as_deref(), Some("host-1"), "shard {shard}");
    }
    let by_worker = job["shards"]["workers"].as_object().expect("workers");
    assert!(
        by_worker.contains_key("host-0") && by_worker.contains_key("host-2"),
        "{by_worker:?}"
    );
    // And host-1, alone in its namespace, gave its shard up by itself:
    // stopped when its lease ran out, or, had it computed the shard's
    // last points before that, failed to record the outcome (nothing it
    // wrote landed: the rows above are the other hosts').
    let deadline = Instant::now() + Duration::from_secs(15);
    let gave_up = |log: &str| {
        log.lines().any(|line| {
            (line.contains("abandoning the shard") || line.contains("could not record the outcome"))
                && held.iter().any(|(shard, attempt)| {
                    line.contains(&format!("shard={shard} attempt={attempt}"))
                })
        })
    };
    while !gave_up(&workers[1].log_text()) {
        assert!(
            Instant::now() < deadline,
            "the cut-off worker never gave its shard up:\n{}",
            workers[1].log_text()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    drop(workers);
    drop(api);
}
