//! `chaoslab serve`: the process life every job-running process shares
//! ([`chaoslab_queue::lifecycle`]), with the HTTP API as its front.
//!
//! Start-up joins the database's live servers (see [`chaoslab_queue::instance`]):
//! the jobs of servers that died go straight back in the queue; on
//! PostgreSQL it also starts the relay that carries job events, wake-ups
//! and cancellations between the servers sharing the database
//! ([`chaoslab_queue::relay`]). The listener is bound before the first line is
//! printed, so `listening on http://ADDR` always carries the real port (a
//! test or a supervisor can bind port 0 and read it). On SIGTERM or Ctrl-C
//! the listener stops accepting and gives in-flight requests the grace
//! period (`--shutdown-grace-seconds`) while, at the same time, the
//! dispatcher stops claiming, interrupts running jobs and puts them back
//! in the queue; what is left of either after the grace period is dropped
//! (a job's lease brings it back), then the server leaves the live servers
//! and the database is closed, and the process exits 0: a restart picks up
//! exactly where this process stopped.

use crate::api::{self, AppState};
use crate::config::Config;
use anyhow::Context;
use chaoslab_queue::dispatch::{DispatchConfig, Dispatcher, Executor, StudyExecutor};
use chaoslab_queue::lifecycle::{self, Front, Process};
use chaoslab_queue::relay::Hears;
use chaoslab_queue::store::{ServerInfo, Store};
use std::io::Write;
use std::sync::Arc;

/// Runs the server until a shutdown signal.
pub async fn run(config: Config) -> anyhow::Result<()> {
    run_with(config, Arc::new(StudyExecutor), shutdown_signal()).await
}

/// Runs the server with a given executor until `shutdown` completes.
pub async fn run_with(
    config: Config,
    executor: Arc<dyn Executor>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    // Bound before anything starts, so that a port in use fails the start
    // before a shard is claimed.
    let listener = tokio::net::TcpListener::bind(config.bind)
        .await
        .with_context(|| format!("binding {}", config.bind))?;
    let name = chaoslab_queue::instance::default_name();
    let threads = config.slots * chaoslab_queue::dispatch::threads_per_slot(config.slots, cores());
    let process = Process {
        database: config.database.clone(),
        database_display: config.database_display.clone(),
        open: config.open,
        database_wait: config.database_wait,
        info: ServerInfo {
            role: "serve",
            name: name.clone(),
            host: chaoslab_queue::instance::host_name(),
            pid: i64::from(std::process::id()),
            threads: i64::try_from(threads).unwrap_or(i64::MAX),
        },
        dispatch: DispatchConfig {
            workers: config.slots,
            threads: None,
            name,
            grace: config.http.shutdown_grace,
            lease: config.lease,
            heartbeat: config.heartbeat,
            poll: config.poll,
            task_history: config.task_history,
            max_attempts: config.max_attempts,
            worker_nice: config.worker_nice,
            worker_idle: config.worker_idle,
            prefetch: chaoslab_queue::dispatch::DEFAULT_PREFETCH,
            limits: config.limits,
        },
        executor,
        hears: Hears::Everything,
    };
    lifecycle::run(process, Api { config, listener }, shutdown).await
}

/// The HTTP API, the front of `chaoslab serve`.
struct Api {
    config: Config,
    listener: tokio::net::TcpListener,
}

/// The API while it serves.
struct Serving {
    http: tokio::task::JoinHandle<()>,
    stop: tokio::sync::oneshot::Sender<()>,
    events: chaoslab_queue::events::EventHub,
}

impl Front for Api {
    type Running = Serving;

    async fn start(self, store: &Store, dispatcher: &Dispatcher) -> anyhow::Result<Serving> {
        let Api { config, listener } = self;
        let address = listener.local_addr()?;
        match &config.tokens {
            Some(tokens) => tracing::info!(tokens = tokens.len(), "bearer authentication on"),
            None if address.ip().is_loopback() => {
                tracing::warn!(%address, "no tokens configured: authentication is off, listening on loopback only")
            }
            None => {
                tracing::warn!(%address, "no tokens configured and --insecure-no-auth given: anyone who reaches this address can use the API")
            }
        }
        // Announced once everything that can fail at start-up has succeeded.
        {
            let mut stdout = std::io::stdout().lock();
            writeln!(stdout, "listening on http://{address}")?;
            stdout.flush()?;
        }
        tracing::info!(%address, database = %config.database_display, slots = config.slots, "chaoslab serving");
        // The caps once, for the listener and the stream routes alike.
        let caps = crate::listener::Caps::of(&config.http);
        let state = AppState::new(
            store.clone(),
            dispatcher.clone(),
            &config,
            caps.event_streams,
        );
        let app = api::app(state, &config);
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let limits = config.http.clone();
        let http = tokio::spawn(async move {
            crate::listener::serve(listener, app, &limits, caps, async move {
                let _ = stopped.await;
            })
            .await;
        });
        Ok(Serving {
            http,
            stop,
            events: dispatcher.events().clone(),
        })
    }

    async fn stop(serving: Serving) -> anyhow::Result<()> {
        tracing::info!("draining requests");
        // Open event streams would otherwise hold the drain until its deadline.
        serving.events.close();
        let _ = serving.stop.send(());
        serving.http.await.context("serving HTTP")
    }
}

fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
}

/// Completes on SIGTERM or Ctrl-C.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::error!(error = %e, "cannot listen for Ctrl-C");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut signal) => {
                signal.recv().await;
            }
            Err(e) => {
                tracing::error!(error = %e, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => tracing::info!("Ctrl-C received"),
        () = terminate => tracing::info!("SIGTERM received"),
    }
}
