//! `chaoslab serve`: opens the store, starts the dispatcher, serves the API
//! and shuts all of it down in order.
//!
//! Start-up takes the server lock beside the database (see
//! [`crate::instance`]): a server alone on its database puts the jobs a
//! crashed predecessor left running straight back in the queue; otherwise
//! the dispatcher's reaper requeues them when their leases run out. The
//! listener is bound before the first line is
//! printed, so `listening on http://ADDR` always carries the real port (a
//! test or a supervisor can bind port 0 and read it). On SIGTERM or Ctrl-C
//! the listener stops accepting and gives in-flight requests the grace
//! period (`--shutdown-grace-seconds`) while, at the same time, the
//! dispatcher stops claiming, interrupts running jobs and puts them back
//! in the queue; what is left of either after the grace period is dropped
//! (a job's lease brings it back), then the database is closed and the
//! process exits 0: a restart picks up exactly where this process stopped.

use crate::api::{self, AppState};
use crate::config::Config;
use crate::dispatch::{self, DispatchConfig, Dispatcher, Executor, StudyExecutor};
use crate::instance::{self, ServerLock};
use crate::store::Store;
use anyhow::Context;
use std::io::Write;
use std::sync::Arc;

/// Reader connections beside the one writer.
const READERS: u32 = 4;

/// Takes the server lock and, when no other server is alive on the
/// database, requeues the jobs left running by one that died. Without a
/// lock file (a read-only directory, say) the leases still bring those
/// jobs back, later.
async fn take_server_lock(config: &Config, store: &Store) -> anyhow::Result<Option<ServerLock>> {
    let path = instance::lock_path(config.database.get_filename());
    // flock may wait (for a server that is itself starting): not on a
    // tokio thread.
    let taken = {
        let path = path.clone();
        tokio::task::spawn_blocking(move || ServerLock::acquire(&path)).await?
    };
    let lock = match taken {
        Ok(lock) => lock,
        Err(e) => {
            tracing::warn!(path = %path.display(), error = %e, "cannot take the server lock; jobs left running by a crash wait for their leases");
            return Ok(None);
        }
    };
    if lock.alone() {
        // Each recovered job is logged by name.
        dispatch::requeue_orphans(store, config.max_attempts)
            .await
            .context("requeueing the jobs a stopped server left running")?;
    }
    let shared = tokio::task::spawn_blocking(move || lock.share())
        .await?
        .with_context(|| format!("sharing the server lock {}", path.display()))?;
    Ok(Some(shared))
}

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
    let store = Store::open(config.database.clone(), READERS)
        .await
        .with_context(|| format!("opening the database {}", config.database_display))?;
    // Held until this function returns, after the dispatcher has stopped.
    let _server_lock = take_server_lock(&config, &store).await?;
    let listener = tokio::net::TcpListener::bind(config.bind)
        .await
        .with_context(|| format!("binding {}", config.bind))?;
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
    let (dispatcher, dispatch_loops) = Dispatcher::start(
        store.clone(),
        DispatchConfig {
            workers: config.workers,
            lease: config.lease,
            heartbeat: config.heartbeat,
            poll: config.poll,
            max_attempts: config.max_attempts,
            worker_nice: config.worker_nice,
            worker_idle: config.worker_idle,
            limits: config.limits,
            shutdown_grace: config.http.shutdown_grace,
        },
        executor,
    )
    .context("starting the worker pools")?;
    // Announced once everything that can fail at start-up has succeeded.
    {
        let mut stdout = std::io::stdout().lock();
        writeln!(stdout, "listening on http://{address}")?;
        stdout.flush()?;
    }
    tracing::info!(%address, database = %config.database_display, workers = config.workers, "chaoslab serving");
    let state = AppState::new(store.clone(), dispatcher.clone(), &config);
    let app = api::app(state, &config);
    let events = dispatcher.events().clone();
    let (stopping, stop) = tokio::sync::oneshot::channel::<()>();
    let http = {
        let limits = config.http.clone();
        tokio::spawn(async move {
            crate::listener::serve(listener, app, &limits, async move {
                let _ = stop.await;
            })
            .await;
        })
    };
    shutdown.await;
    tracing::info!("shutting down: draining requests, requeueing running jobs");
    // Open event streams would otherwise hold the drain until its deadline.
    events.close();
    let _ = stopping.send(());
    let (drained, ()) = tokio::join!(http, dispatcher.shutdown());
    drained.context("serving HTTP")?;
    let _ = dispatch_loops.await;
    store.close().await;
    tracing::info!("stopped");
    Ok(())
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
