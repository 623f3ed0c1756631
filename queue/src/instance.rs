//! Which servers are alive on a database, so that the jobs of one that
//! died go back to the queue at once instead of after their leases.
//!
//! Leases are how a job finds its way back to the queue when the process
//! running it dies, but a lease only runs out after `--lease-seconds`, so a
//! server restarted after a crash would sit for that long before resuming
//! the work it had. Each backend therefore keeps its own record of the
//! live servers, the one that fails the moment a process dies:
//!
//! - SQLite, a file on one machine: every server holds a shared `flock` on
//!   `<database>-server.lock` for as long as it runs (the kernel drops it
//!   however the process dies). At start-up, before its dispatcher claims
//!   anything, a server first tries for the lock exclusively: if it gets
//!   it, no other server is alive on this database, every job still marked
//!   running belongs to a dead process, and those jobs go back to the queue
//!   at once. If it does not, another server is alive and the leases
//!   decide as before. A heartbeat row would only be slower here (a dead
//!   server's row has to expire first), and the file's servers all share
//!   one kernel, which knows at once. `flock` is advisory and local: a
//!   database on a network file system (where SQLite's own locking is
//!   unreliable too) gets no help from it, and then the leases still bring
//!   every job back.
//! - PostgreSQL, shared by many machines: a row per server in `servers`,
//!   renewed by the heartbeat, and a session lock held on a connection of
//!   the server's own, which PostgreSQL drops when that connection dies
//!   with its process (see the store's migration). Every reaper round
//!   requeues the running jobs of servers the database no longer counts as
//!   alive; a clean shutdown leaves the table.

use crate::store::{ServerInfo, Store, micros};
use anyhow::Context;
use std::fs::{File, OpenOptions, TryLockError};
use std::io;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// This machine's host name, as the fleet view shows it.
pub fn host_name() -> String {
    ["/proc/sys/kernel/hostname", "/etc/hostname"]
        .iter()
        .find_map(|path| {
            let name = std::fs::read_to_string(path).ok()?;
            let name = name.trim();
            (!name.is_empty()).then(|| name.to_owned())
        })
        .or_else(|| std::env::var("HOSTNAME").ok().filter(|h| !h.is_empty()))
        .unwrap_or_else(|| "localhost".to_owned())
}

/// A process's default name among the workers: `HOST-PID`.
pub fn default_name() -> String {
    format!("{}-{}", host_name(), std::process::id())
}

/// The lock file of a database file.
pub fn lock_path(database: &Path) -> PathBuf {
    let mut name = database.as_os_str().to_owned();
    name.push("-server.lock");
    PathBuf::from(name)
}

/// This server's hold on the lock file.
#[derive(Debug)]
pub struct ServerLock {
    file: File,
    alone: bool,
}

impl ServerLock {
    /// Opens (creating) the lock file and takes it exclusively if no other
    /// server holds it; shares it otherwise (waiting for a server that is
    /// itself just starting to share it).
    pub fn acquire(path: &Path) -> io::Result<ServerLock> {
        let file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .read(true)
            .write(true)
            .open(path)?;
        let alone = match file.try_lock() {
            Ok(()) => true,
            Err(TryLockError::WouldBlock) => {
                file.lock_shared()?;
                false
            }
            Err(TryLockError::Error(e)) => return Err(e),
        };
        Ok(ServerLock { file, alone })
    }

    /// Whether no other server was alive on the database when this one
    /// took the lock: then every running job is an orphan.
    pub fn alone(&self) -> bool {
        self.alone
    }

    /// Lets other servers start beside this one: the exclusive hold becomes
    /// a shared one. Call it once the orphans are back in the queue and
    /// before this server's dispatcher claims a job.
    pub fn share(mut self) -> io::Result<ServerLock> {
        if self.alone {
            self.file.unlock()?;
            self.file.lock_shared()?;
            self.alone = false;
        }
        Ok(self)
    }
}

/// This server's standing among the live servers of its database, held
/// until it stops.
#[derive(Debug)]
pub enum Presence {
    /// SQLite: the shared lock file (none if it could not be made), and
    /// the row among the servers (for the fleet view).
    LockFile(Option<ServerLock>, Store),
    /// PostgreSQL: the row and session lock in the database.
    Registered(Store),
}

impl Presence {
    /// Joins the live servers, and requeues the jobs of servers that are
    /// not alive (on SQLite only when this server is alone). Called before
    /// the dispatcher claims anything.
    pub async fn announce(
        store: &Store,
        info: &ServerInfo,
        lease: Duration,
        max_attempts: u32,
    ) -> anyhow::Result<Presence> {
        let now = store.now();
        // Names tell a fleet's processes apart (logs, GET /v1/workers, the
        // shards each ran): a second live one of a name is a mistake.
        if let Some((host, pid)) = store
            .live_namesake(&info.name, now)
            .await
            .context("looking for a live process of the same name")?
        {
            anyhow::bail!(
                "a live process named {:?} runs already on this database (host {host}, pid {pid}): give this one another --name",
                info.name
            );
        }
        store
            .register_server(info, now, now.saturating_add(micros(lease)))
            .await
            .context("entering this process among the database's live servers")?;
        let Some(sqlite) = store.as_sqlite() else {
            // Each recovered job is logged by name.
            crate::dispatch::requeue_orphans(store, max_attempts, Some(now))
                .await
                .context("requeueing the jobs of servers that stopped")?;
            return Ok(Presence::Registered(store.clone()));
        };
        let path = lock_path(sqlite.filename());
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
                return Ok(Presence::LockFile(None, store.clone()));
            }
        };
        if lock.alone() {
            crate::dispatch::requeue_orphans(store, max_attempts, None)
                .await
                .context("requeueing the jobs a stopped server left running")?;
        }
        let shared = tokio::task::spawn_blocking(move || lock.share())
            .await?
            .with_context(|| format!("sharing the server lock {}", path.display()))?;
        Ok(Presence::LockFile(Some(shared), store.clone()))
    }

    /// Leaves the live servers (after the dispatcher stopped).
    pub async fn leave(self) {
        let (Presence::LockFile(_, store) | Presence::Registered(store)) = &self;
        if let Err(e) = store.deregister_server().await {
            // The row expires; the jobs were requeued already.
            tracing::warn!(error = %e, "could not leave the table of live servers");
        }
        drop(self);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_server_is_alone_and_the_next_one_is_not() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = lock_path(&dir.path().join("jobs.db"));
        assert_eq!(path, dir.path().join("jobs.db-server.lock"));
        let first = ServerLock::acquire(&path).expect("lock");
        assert!(first.alone());
        let first = first.share().expect("shares");
        // Another server (a second open file description, as another
        // process would have) while the first one runs.
        let second = ServerLock::acquire(&path).expect("lock");
        assert!(!second.alone());
        drop(second);
        drop(first);
        // Both gone, as after a crash: the next one is alone again.
        assert!(ServerLock::acquire(&path).expect("lock").alone());
    }
}
