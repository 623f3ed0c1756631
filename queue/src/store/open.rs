//! How a store is opened: which database (`Database`, parsed from
//! `--database` by `url`), on which backend, with which pool and deadlines
//! (`OpenOptions`), and this machine's clock (which `clock` corrects to
//! the database's). Kept apart from the `Store` handle so that a
//! process's configuration can name these without the store's operations.

use super::INSERT_TRANSACTIONS;
use std::time::Duration;

/// Microseconds since the Unix epoch.
pub fn now_micros() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| i64::try_from(d.as_micros()).unwrap_or(i64::MAX))
}

/// Microseconds of a duration, saturating.
pub fn micros(d: Duration) -> i64 {
    i64::try_from(d.as_micros()).unwrap_or(i64::MAX)
}

/// Where the jobs live, parsed from `--database`.
#[derive(Debug, Clone)]
pub enum Database {
    Sqlite(sqlx::sqlite::SqliteConnectOptions),
    Postgres(sqlx::postgres::PgConnectOptions),
}

/// Which backend a store runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

/// How a store is opened.
#[derive(Debug, Clone, Copy)]
pub struct OpenOptions {
    /// Reader connections on SQLite; the whole pool on PostgreSQL.
    pub connections: u32,
    /// How long a request waits for a connection before the database
    /// counts as unavailable.
    pub acquire_timeout: Duration,
    /// The longest one call of the store may take, its wait for a
    /// connection included: past it the call fails as unavailable (a
    /// database that hangs, stopped or cut off, cannot hold a request or a
    /// shutdown). PostgreSQL is told to cancel a statement that runs as
    /// long (`statement_timeout`).
    pub call_timeout: Duration,
    /// PostgreSQL: how long a session may sit idle inside a transaction
    /// before the database ends it and releases its locks (its
    /// `idle_in_transaction_session_timeout`); SQLite has one process.
    pub idle_transaction: Duration,
    /// Submission batches committed at once on PostgreSQL (SQLite: one);
    /// see [`INSERT_TRANSACTIONS`].
    pub insert_transactions: usize,
}

impl Default for OpenOptions {
    fn default() -> Self {
        OpenOptions {
            connections: 4,
            acquire_timeout: Duration::from_secs(3),
            call_timeout: Duration::from_secs(10),
            idle_transaction: Duration::from_secs(10),
            insert_transactions: INSERT_TRANSACTIONS,
        }
    }
}
