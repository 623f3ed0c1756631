//! The store's failures, and which of them mean that the database is out
//! of reach right now rather than that a statement was wrong: those are
//! [`StoreError::Unavailable`], which callers may retry (the API answers
//! them with 503 and `Retry-After`); everything else is an internal error.

/// The store's failures.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database cannot be reached now; the request may be retried.
    #[error("the database is unavailable: {0}")]
    Unavailable(String),
    #[error("database: {}", describe(.0))]
    Sqlx(sqlx::Error),
    #[error("{}", describe_migration(.0))]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("stored data is damaged: {0}")]
    Corrupt(String),
    /// A batched write failed for every request in its batch.
    #[error("batched write: {0}")]
    Batch(String),
    /// This backend cannot do it (notifications on SQLite).
    #[error("{0} is not supported by this database backend")]
    Unsupported(&'static str),
    #[error("the store is closed")]
    Closed,
}

impl From<sqlx::Error> for StoreError {
    fn from(e: sqlx::Error) -> Self {
        if is_unavailable(&e) {
            StoreError::Unavailable(describe(&e))
        } else {
            StoreError::Sqlx(e)
        }
    }
}

impl StoreError {
    /// Whether retrying later may succeed (the database was unreachable).
    pub fn is_unavailable(&self) -> bool {
        matches!(self, StoreError::Unavailable(_))
    }
}

/// An error as an operator reads it: the database's own message and its
/// SQLSTATE, without the source file and line of the server's C code that
/// sqlx's display adds.
pub fn describe(e: &sqlx::Error) -> String {
    match e {
        sqlx::Error::Database(db) => match db.code() {
            Some(code) => format!("{} (SQLSTATE {code})", db.message()),
            None => db.message().to_owned(),
        },
        other => other.to_string(),
    }
}

/// A migration failure said once, with what to do about it (sqlx's own
/// text begins "migration N", which a "migration:" prefix repeated).
pub fn describe_migration(e: &sqlx::migrate::MigrateError) -> String {
    use sqlx::migrate::MigrateError as M;
    match e {
        M::VersionMissing(version) => format!(
            "the database has migration {version}, which this chaoslab does not know: a newer \
             version migrated it; run that version (or one after it) on this database"
        ),
        M::VersionMismatch(version) => format!(
            "the database's migration {version} differs from this chaoslab's: the database was \
             migrated by a build whose migration {version} was another file"
        ),
        other => format!(
            "migrating the database: {}",
            describe_migration_cause(other)
        ),
    }
}

fn describe_migration_cause(e: &sqlx::migrate::MigrateError) -> String {
    match e {
        sqlx::migrate::MigrateError::Execute(inner)
        | sqlx::migrate::MigrateError::ExecuteMigration(inner, _) => describe(inner),
        other => other.to_string(),
    }
}

/// Errors that say the database is out of reach rather than that the
/// statement was wrong: I/O on the connection, a pool with no connection
/// to give, and PostgreSQL's connection-exception (08), shutdown (57P01 to
/// 57P03), too-many-connections (53300) and statement-timeout (57014)
/// classes.
fn is_unavailable(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::Io(_)
        | sqlx::Error::PoolTimedOut
        | sqlx::Error::PoolClosed
        | sqlx::Error::WorkerCrashed => true,
        // A handshake broken on the way may heal; a certificate the
        // authority given did not sign never will.
        sqlx::Error::Tls(tls) => !tls.to_string().contains("certificate"),
        sqlx::Error::Database(db) => db.code().is_some_and(|code| {
            code.starts_with("08")
                || matches!(&*code, "57P01" | "57P02" | "57P03" | "53300" | "57014")
        }),
        sqlx::Error::Protocol(message) => message.contains("closed"),
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_migration_this_build_does_not_know_is_said_once_with_what_to_do() {
        let text = StoreError::Migrate(sqlx::migrate::MigrateError::VersionMissing(20991231000000))
            .to_string();
        assert!(
            text.starts_with("the database has migration 20991231000000"),
            "{text}"
        );
        assert_eq!(text.matches("20991231000000").count(), 1, "{text}");
        assert!(text.contains("run that version"), "{text}");
    }
}
