//! Which servers are alive on a database: an advisory lock file beside it.
//!
//! Leases are how a job finds its way back to the queue when the process
//! running it dies, but a lease only runs out after `--lease-seconds`, so a
//! server restarted after a crash would sit for that long before resuming
//! the work it had. Every server therefore holds a shared `flock` on
//! `<database>-server.lock` for as long as it runs (the kernel drops it the
//! moment the process dies, however it dies). At start-up, before its
//! dispatcher claims anything, a server first tries for the lock
//! exclusively: if it gets it, no other server is alive on this database,
//! every job still marked running belongs to a dead process, and those jobs
//! can go back to the queue at once. If it does not, another server is
//! alive, its running jobs may be real, and their leases decide as before.
//! Several servers may share a database (the queue's claims and fencing are
//! made for it); the lock only ever tells one whether it is alone.
//!
//! `flock` is advisory and local: a database on a network file system (where
//! SQLite's own locking is unreliable too) gets no help from it, and then
//! the leases still bring every job back.

use std::fs::{File, OpenOptions, TryLockError};
use std::io;
use std::path::{Path, PathBuf};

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
