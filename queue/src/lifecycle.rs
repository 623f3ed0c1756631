//! The one life of every process that runs jobs: `chaoslab serve` with its
//! slots and `chaoslab worker` alike.
//!
//! Both open the store, join the database's live processes (so the shards
//! of one that died go back at once), start the dispatcher, start the
//! relay on PostgreSQL, then start what is theirs alone (the HTTP API, or
//! nothing but a line on stdout), wait for the shutdown signal, and stop in
//! one order: what is theirs and the dispatcher together (requests drain
//! while the slots finish their units in flight and put the rest back),
//! the relay flushed (the others hear of the shards put back before this
//! process leaves), the process's row left, the store closed. The steps
//! were written twice once, and the copies could drift; here they are one
//! function, [`run`], and a process says what differs through a
//! [`Process`] (its row, its dispatcher's settings, what its relay hears)
//! and a [`Front`] (what it starts beside the dispatcher and how that
//! stops).
//!
//! Both ends are bounded by the database's behaviour, not trusting it. At
//! start-up a database that cannot be reached yet (refused, starting, out
//! of connections: what a fleet that Slurm or Kubernetes starts before its
//! database meets) is waited for with back-off, up to
//! `--database-wait-seconds`, its cause logged; a refusal that waiting
//! cannot cure (a wrong password) ends the start at once. At shutdown the
//! whole stop is held to the grace and a second and a half: a database that hangs
//! (stopped, cut off) costs the steps it blocks, logged, and the process
//! exits anyway, since the leases hand its shards over and its row
//! expires.

use crate::dispatch::{DispatchConfig, Dispatcher, Executor};
use crate::instance::Presence;
use crate::relay::Hears;
use crate::store::{Backend, Database, OpenOptions, ServerInfo, Store};
use anyhow::Context;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Back-off between attempts to reach the database at start-up.
const FIRST_WAIT: Duration = Duration::from_millis(500);
const LONGEST_WAIT: Duration = Duration::from_secs(10);
/// What the stop may take beyond the grace: the last steps after the work
/// in flight (flush, leave, close).
const STOP_MARGIN: Duration = Duration::from_millis(1500);

/// What a process that runs jobs is: everything [`run`] needs besides its
/// front.
pub struct Process {
    pub database: Database,
    /// The database as logged: no password.
    pub database_display: String,
    pub open: OpenOptions,
    /// How long start-up waits for a database it cannot reach yet.
    pub database_wait: Duration,
    /// Its row among the database's live processes.
    pub info: ServerInfo,
    pub dispatch: DispatchConfig,
    pub executor: Arc<dyn Executor>,
    /// What its relay hears of the others (PostgreSQL only; an SQLite
    /// file's processes share one machine and need none).
    pub hears: Hears,
}

impl std::fmt::Debug for Process {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Process")
            .field("database", &self.database_display)
            .field("info", &self.info)
            .field("dispatch", &self.dispatch)
            .field("hears", &self.hears)
            .finish_non_exhaustive()
    }
}

/// What a process starts beside its dispatcher, once everything that can
/// fail at start-up has started, and how that stops.
pub trait Front: Send {
    /// What runs until the shutdown.
    type Running: Send;

    /// Starts, with the open store and the running dispatcher; says on
    /// stdout that the process is ready.
    fn start(
        self,
        store: &Store,
        dispatcher: &Dispatcher,
    ) -> impl Future<Output = anyhow::Result<Self::Running>> + Send;

    /// Stops what [`Front::start`] started, while the dispatcher shuts down
    /// beside it.
    fn stop(running: Self::Running) -> impl Future<Output = anyhow::Result<()>> + Send;
}

/// Runs a process until `shutdown` completes, then stops it in order.
pub async fn run<F: Front>(
    process: Process,
    front: F,
    shutdown: impl Future<Output = ()> + Send,
) -> anyhow::Result<()> {
    let store = open_waiting(&process)
        .await
        .with_context(|| format!("opening the database {}", process.database_display))?;
    let dispatch = process.dispatch;
    // Held until the dispatcher has stopped; requeues dead processes' shards.
    let presence =
        Presence::announce(&store, &process.info, dispatch.lease, dispatch.max_attempts).await?;
    let grace = dispatch.grace;
    let (dispatcher, loops) = Dispatcher::start(store.clone(), dispatch, process.executor)
        .context("starting the worker pools")?;
    let relay = if store.backend() == Backend::Postgres {
        Some(
            crate::relay::start(&store, &dispatcher, process.hears)
                .await
                .context("listening for the other processes on the database")?,
        )
    } else {
        None
    };
    let running = front.start(&store, &dispatcher).await?;
    shutdown.await;
    tracing::info!(
        grace_s = grace.as_secs_f64(),
        "stopping: finishing the work in flight, putting the rest back in the queue"
    );
    let stop = async {
        let (stopped, ()) = tokio::join!(F::stop(running), dispatcher.shutdown());
        let _ = loops.await;
        if let Some(relay) = relay {
            relay.flush().await;
        }
        presence.leave().await;
        store.close().await;
        stopped
    };
    match tokio::time::timeout(grace + STOP_MARGIN, stop).await {
        Ok(stopped) => {
            tracing::info!("stopped");
            stopped
        }
        Err(_) => {
            tracing::warn!(
                grace_s = grace.as_secs_f64(),
                "stopped without finishing: the database did not answer within the grace; \
                 the shards not put back return when their leases expire, and this \
                 process's row when it does"
            );
            Ok(())
        }
    }
}

/// Opens the store, waiting with back-off while the database cannot be
/// reached (PostgreSQL), for at most the process's `database_wait`.
async fn open_waiting(process: &Process) -> anyhow::Result<Store> {
    let started = Instant::now();
    let mut wait = FIRST_WAIT;
    loop {
        match Store::open(&process.database, process.open).await {
            Ok(store) => {
                if started.elapsed() > FIRST_WAIT {
                    tracing::info!(
                        waited_s = started.elapsed().as_secs_f64(),
                        "the database answers"
                    );
                }
                return Ok(store);
            }
            // An SQLite file is there or it is not: only a server waits.
            Err(e)
                if e.is_unavailable()
                    && matches!(process.database, Database::Postgres(_))
                    && started.elapsed() + wait <= process.database_wait =>
            {
                tracing::warn!(
                    error = %e,
                    again_in_s = wait.as_secs_f64(),
                    waited_s = started.elapsed().as_secs_f64(),
                    "the database cannot be reached yet; waiting (--database-wait-seconds)"
                );
                tokio::time::sleep(wait).await;
                wait = (wait * 2).min(LONGEST_WAIT);
            }
            Err(e) => return Err(e.into()),
        }
    }
}
