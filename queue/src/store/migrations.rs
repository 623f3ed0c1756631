//! The migrations of both backends, embedded in the binary as a plain list
//! instead of through `sqlx::migrate!`.
//!
//! The macro needs sqlx's `macros` feature, and that feature builds
//! sqlx-macros for the host with its own copies of sqlx-core, sqlx-sqlite,
//! sqlx-postgres, tokio and libsqlite3-sys (SQLite's C compiled a second
//! time): about a hundred host crates in every clean build, for four files
//! per backend. The list below gives sqlx what the macro gave it. sqlx
//! compares the checksum of every applied migration (the SHA-384 of its
//! text) with the list at each start, and refuses a database whose applied
//! migrations differ from it or are missing from it, so the list has to be
//! the macro's exactly: version and description from the file name
//! (`<version>_<name>.sql`, underscores of the name read as spaces),
//! `Simple` type, the file's bytes through `include_str!` (as the macro
//! did), the checksum as [`Migration::new`] computes it over them, and
//! `no_tx` when the text starts with `-- no-transaction`. The tests hold it
//! against sqlx's own reading of the `migrations/` folders (the code the
//! macro ran at compile time), so a file added to a folder and not here,
//! or listed under a wrong number or name, fails them.

use sqlx::SqlStr;
use sqlx::migrate::{Migration, MigrationType, Migrator};
use std::borrow::Cow;

/// One migration file, `migrations/<backend>/<version>_<name>.sql`.
struct File {
    version: i64,
    name: &'static str,
    sql: &'static str,
}

/// The files of one backend's folder, each named once: the path that is
/// embedded is made of the version and name listed.
macro_rules! files {
    ($backend:literal: $($version:literal $name:literal),* $(,)?) => {
        &[$(File {
            version: $version,
            name: $name,
            sql: include_str!(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../migrations/",
                $backend,
                "/",
                $version,
                "_",
                $name,
                ".sql"
            )),
        }),*]
    };
}

const SQLITE: &[File] = files!("sqlite":
    20250101000000 "jobs",
    20250201000000 "deletions_and_servers",
    20250301000000 "tasks_and_workers",
    20250401000000 "job_steps",
    20250501000000 "results_inline",
    20250601000000 "job_limits",
    20250701000000 "job_submitter",
    20250801000000 "job_spec_parts",
    20250901000000 "finished_tasks",
);

const POSTGRES: &[File] = files!("postgres":
    20250101000000 "jobs",
    20250201000000 "deletions_and_servers",
    20250301000000 "tasks_and_workers",
    20250401000000 "job_steps",
    20250501000000 "results_inline",
    20250601000000 "job_limits",
    20250701000000 "job_submitter",
    20250801000000 "job_spec_parts",
    20250901000000 "finished_tasks",
);

/// The SQLite store's migrations (`migrations/sqlite/`).
pub(crate) fn sqlite() -> Migrator {
    migrator(SQLITE)
}

/// The PostgreSQL store's migrations (`migrations/postgres/`).
pub(crate) fn postgres() -> Migrator {
    migrator(POSTGRES)
}

fn migrator(files: &[File]) -> Migrator {
    Migrator::with_migrations(
        files
            .iter()
            .map(|file| {
                Migration::new(
                    file.version,
                    Cow::Owned(file.name.replace('_', " ")),
                    MigrationType::Simple,
                    SqlStr::from_static(file.sql),
                    file.sql.starts_with("-- no-transaction"),
                )
            })
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    /// What sqlx keeps of a migration and checks at each open (the
    /// checksum in hex, which stands for the text).
    type Seen = (i64, String, MigrationType, String, bool);

    fn seen(migrator: &Migrator) -> Vec<Seen> {
        migrator
            .iter()
            .map(|m| {
                (
                    m.version,
                    m.description.to_string(),
                    m.migration_type,
                    crate::digest::hex(&m.checksum),
                    m.no_tx,
                )
            })
            .collect()
    }

    /// Every file of each folder is in the list, and nothing else, with the
    /// version, description, type, checksum, `no_tx` and text sqlx's folder
    /// reader gives it: the reader `sqlx::migrate!` ran at compile time, so
    /// a database migrated by a binary built with the macro passes this
    /// list's checksum check.
    #[tokio::test]
    async fn the_list_is_what_sqlx_reads_from_the_folders() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../migrations");
        for (backend, embedded) in [("sqlite", sqlite()), ("postgres", postgres())] {
            let folder = Migrator::new(root.join(backend).as_path())
                .await
                .expect("the folder reads");
            assert!(folder.iter().count() >= 4, "{backend}: the folder is read");
            assert_eq!(
                seen(&embedded),
                seen(&folder),
                "migrations/{backend}/: a file is missing from the list, or differs from it"
            );
            for (listed, read) in embedded.iter().zip(folder.iter()) {
                assert!(
                    listed.sql.as_str() == read.sql.as_str(),
                    "{backend} {}: the text run differs",
                    listed.version
                );
            }
            // The macro left these at sqlx's defaults too (no sqlx.toml).
            assert_eq!(embedded.table_name, folder.table_name, "{backend}");
            assert_eq!(
                (embedded.locking, embedded.no_tx, embedded.ignore_missing),
                (folder.locking, folder.no_tx, folder.ignore_missing),
                "{backend}"
            );
        }
    }

    /// The checksum is the SHA-384 of the file's bytes as they are on disk
    /// (what the `_sqlx_migrations` table holds), not of some copy of them.
    #[test]
    fn checksums_are_the_sha384_of_the_files() {
        use sha2::{Digest, Sha384};
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../migrations");
        for (backend, embedded) in [("sqlite", sqlite()), ("postgres", postgres())] {
            for m in embedded.iter() {
                let file = root.join(backend).join(format!(
                    "{}_{}.sql",
                    m.version,
                    m.description.replace(' ', "_")
                ));
                let bytes = std::fs::read(&file).expect("the file reads");
                assert_eq!(
                    m.checksum.to_vec(),
                    Sha384::digest(&bytes).to_vec(),
                    "{}",
                    file.display()
                );
            }
        }
    }
}
