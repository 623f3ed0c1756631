//! What a database URL names: SQLite (a path or a `sqlite:` URL) or
//! PostgreSQL (`postgres://` or `postgresql://`), chosen here once.
//!
//! Every process that opens the store (`chaoslab serve`, `chaoslab
//! worker`, the tests) reads its database through [`parse`], so a URL
//! means the same to all of them. Anything else that looks like a URL
//! scheme is refused rather than taken as a file name (`postgres:` once
//! became a directory of that name), an in-memory SQLite is refused (it
//! would lose every job on restart), and a password never reaches a
//! message.

use super::Database;
use sqlx::postgres::PgConnectOptions;
use sqlx::sqlite::SqliteConnectOptions;
use std::path::PathBuf;
use std::str::FromStr;

/// Why a database URL was refused.
#[derive(Debug, thiserror::Error)]
pub enum DatabaseUrlError {
    /// Not a database this store opens; `url` has no password.
    #[error("{url:?}: {reason}")]
    Invalid { url: String, reason: String },
    #[error("cannot create the database directory {}: {source}", dir.display())]
    Directory {
        dir: PathBuf,
        source: std::io::Error,
    },
}

/// The URL scheme `database` starts with, if it has one: letters, digits,
/// `+`, `-` or `.` before a colon, at least two of them (so `C:\jobs.db`
/// is a path).
pub fn scheme(database: &str) -> Option<String> {
    let (head, _) = database.split_once(':')?;
    let mut chars = head.chars();
    let well_formed = chars.next().is_some_and(|c| c.is_ascii_alphabetic())
        && chars.all(|c| c.is_ascii_alphanumeric() || matches!(c, '+' | '-' | '.'))
        && head.len() >= 2;
    well_formed.then(|| head.to_ascii_lowercase())
}

/// The database a URL or path names: SQLite or PostgreSQL by its scheme,
/// with the form of it that may be logged (no password).
pub fn parse(database: &str) -> Result<(Database, String), DatabaseUrlError> {
    match scheme(database).as_deref() {
        Some("postgres" | "postgresql") => {
            let options =
                PgConnectOptions::from_str(database).map_err(|e| DatabaseUrlError::Invalid {
                    url: redact(database),
                    reason: e.to_string(),
                })?;
            let display = format!(
                "postgres://{}@{}:{}/{}",
                options.get_username(),
                options.get_host(),
                options.get_port(),
                options.get_database().unwrap_or_default()
            );
            Ok((Database::Postgres(options), display))
        }
        None | Some("sqlite") => Ok((
            Database::Sqlite(sqlite_options(database)?),
            database.to_owned(),
        )),
        Some(other) => Err(DatabaseUrlError::Invalid {
            url: redact(database),
            reason: format!(
                "unknown scheme `{other}:`; give a file path, a sqlite: URL or a postgres:// URL \
                 (a file whose name has a colon: prefix it with ./)"
            ),
        }),
    }
}

/// A URL without the password it may carry, for messages.
/// Whether a PostgreSQL URL carries a password (`user:password@`).
pub fn has_password(url: &str) -> bool {
    redact(url) != url
}

fn redact(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(start), Some(at)) if at > start => {
            let credentials = &url[start + 3..at];
            match credentials.split_once(':') {
                Some((user, _)) => format!("{}{user}:***{}", &url[..start + 3], &url[at..]),
                None => url.to_owned(),
            }
        }
        _ => url.to_owned(),
    }
}

/// Connect options for a path or a `sqlite:` URL, creating the directory.
pub fn sqlite_options(database: &str) -> Result<SqliteConnectOptions, DatabaseUrlError> {
    let options = if database.starts_with("sqlite:") {
        SqliteConnectOptions::from_str(database).map_err(|e| DatabaseUrlError::Invalid {
            url: database.to_owned(),
            reason: e.to_string(),
        })?
    } else {
        SqliteConnectOptions::new().filename(database)
    };
    let filename = options.get_filename();
    if database.contains(":memory:")
        || database.contains("mode=memory")
        || filename.as_os_str().is_empty()
    {
        return Err(DatabaseUrlError::Invalid {
            url: database.to_owned(),
            reason: "an in-memory database would lose every job on restart; give a file".into(),
        });
    }
    if let Some(dir) = filename.parent()
        && !dir.as_os_str().is_empty()
    {
        std::fs::create_dir_all(dir).map_err(|source| DatabaseUrlError::Directory {
            dir: dir.to_owned(),
            source,
        })?;
    }
    Ok(options.create_if_missing(true))
}
