//! The store conformance suite: every test runs against both backends, a
//! real SQLite file and a real PostgreSQL database (never a mock), from one
//! source. Each test is written once against [`Store`] and instantiated per
//! backend by [`suite!`], each on a database of its own; a test branches on
//! the backend only where a capability differs, and then asserts the exact
//! `Unsupported` error. Times are passed in (`now` in every lease-related
//! call), so leases expire by the test's clock, not the wall's.
//!
//! The tests live by concern in `tests/` (`jobs`, `attempts`, `shards`,
//! `servers`), and are instantiated here, with the fixture and the helpers
//! they share; the migration tests, which run once rather than per
//! backend, stay at the end of this file.

use super::*;
use std::collections::HashSet;
use std::sync::Arc;

use chaoslab_test_postgres as harness;

/// A store on a fresh database, and what it takes to open it again.
struct Fixture {
    store: Store,
    database: Database,
    _dir: Option<tempfile::TempDir>,
    _pg: Option<harness::TestDatabase>,
}

impl Fixture {
    async fn sqlite() -> Option<Fixture> {
        let dir = tempfile::tempdir().expect("tempdir");
        let (database, _) =
            url::parse(dir.path().join("t.db").to_str().expect("utf-8")).expect("options");
        let store = Store::open(&database, options()).await.expect("opens");
        Some(Fixture {
            store,
            database,
            _dir: Some(dir),
            _pg: None,
        })
    }

    async fn postgres() -> Option<Fixture> {
        let cluster = harness::Cluster::shared()?;
        let db = cluster.database().await;
        let (database, _) = url::parse(&db.url).expect("options");
        let store = Store::open(&database, options()).await.expect("opens");
        Some(Fixture {
            store,
            database,
            _dir: None,
            _pg: Some(db),
        })
    }

    /// A second handle on the same database (a restart, or another server).
    async fn open_again(&self) -> Store {
        Store::open(&self.database, options())
            .await
            .expect("reopens")
    }
}

fn options() -> OpenOptions {
    OpenOptions {
        connections: 4,
        acquire_timeout: Duration::from_secs(10),
        call_timeout: Duration::from_secs(30),
        ..OpenOptions::default()
    }
}

/// Instantiates each named test once per backend.
macro_rules! suite {
    ($($name:ident),* $(,)?) => {
        mod sqlite {
            $(
                #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
                async fn $name() {
                    let fixture = super::Fixture::sqlite().await.expect("SQLite is embedded");
                    super::$name(fixture).await;
                }
            )*
        }
        mod postgres {
            $(
                #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
                async fn $name() {
                    // None: no PostgreSQL, and the harness said so (or failed under CI).
                    if let Some(fixture) = super::Fixture::postgres().await {
                        super::$name(fixture).await;
                    }
                }
            )*
        }
    };
}

suite!(
    insert_get_and_reopen,
    idempotency_keys_replay_or_conflict,
    a_burst_of_submissions_with_shared_keys_is_one_job_per_key,
    claims_oldest_first_and_fences_completion,
    concurrent_claims_take_each_job_once,
    heartbeats_renew_only_held_leases_and_expired_ones_are_requeued,
    writes_of_an_attempt_whose_lease_ran_out_are_refused,
    progress_and_points_are_fenced_and_cleared_on_success,
    failed_attempts_are_retried_until_the_budget_is_spent,
    interrupted_attempts_go_back_uncounted,
    cancel_and_delete_follow_the_status,
    deletions_are_counted_for_every_handle,
    cancelling_a_running_job_fences_its_attempt,
    lists_paginate_newest_first_and_filter,
    live_servers_and_notifications,
    a_job_in_shards_is_gathered_by_the_completion_of_its_last_shard,
    shards_completing_at_once_gather_their_stage_exactly_once,
    claims_interleave_the_shards_of_concurrent_jobs,
    cancel_and_failure_stop_every_shard_of_the_job,
    a_job_stays_running_while_any_of_its_shards_runs,
    workers_are_the_live_processes_that_compute_with_their_shards,
    large_specs_and_results_go_in_and_out_whole,
    finished_jobs_lose_their_tasks_after_the_history,
);

mod attempts;
mod jobs;
mod servers;
mod shards;

use attempts::*;
use jobs::*;
use servers::*;
use shards::*;

fn job(id: &str, hash: &str, key: Option<&str>) -> NewJob {
    NewJob {
        id: id.into(),
        kind: JobKind::Analyze,
        spec: format!(r#"{{"kind":"analyze","points":[[0],[1]],"tag":"{id}"}}"#),
        spec_hash: hash.into(),
        limits: None,
        idempotency_key: key.map(Into::into),
        submitted_by: None,
        progress_total: 1,
        tasks: NewTask::whole(1),
    }
}

/// A job of `shards` tasks over 4 units each.
fn sharded(id: &str, shards: i64, created_at_hash: &str) -> NewJob {
    NewJob {
        id: id.into(),
        kind: JobKind::Sweep,
        spec: r#"{"kind":"sweep"}"#.into(),
        spec_hash: created_at_hash.into(),
        limits: None,
        idempotency_key: None,
        submitted_by: None,
        progress_total: 4 * shards,
        tasks: (0..shards)
            .map(|i| NewTask {
                kind: "units",
                first: 4 * i,
                count: 4,
            })
            .collect(),
    }
}

fn created(i: Insertion) -> JobRow {
    match i {
        Insertion::Created(row) => row,
        other => panic!("expected a new job, got {other:?}"),
    }
}

fn request(now: i64, lease_until: i64, limit: usize) -> TaskClaimParams<'static> {
    TaskClaimParams {
        now,
        lease_until,
        limit,
        exclude_jobs: &[],
        known_jobs: &[],
        worker: "w1",
    }
}

/// Claims one task, if any is queued.
async fn claim1(store: &Store, now: i64, lease_until: i64) -> Option<Claimed> {
    let mut claimed = store
        .claim(&request(now, lease_until, 1))
        .await
        .expect("claim");
    assert!(claimed.len() <= 1);
    claimed.pop()
}

fn task<'a>(job_id: &'a str, task: i64, attempt: i64) -> TaskRef<'a> {
    TaskRef {
        job_id,
        task,
        attempt,
    }
}

/// A job's shard workers: a JSON object of names to counts (its text is the
/// backend's: PostgreSQL counts them in jsonb).
fn shard_workers(row: &JobRow) -> serde_json::Value {
    serde_json::from_str(row.shard_workers.as_deref().expect("shard workers"))
        .expect("a JSON object")
}

/// A whole task's successful end, with its result.
fn whole_done(body: &[u8]) -> TaskDone {
    TaskDone {
        units: Vec::new(),
        units_restored: Some(2),
        units_computed: Some(3),
        wall_time_us: 1234,
        steps: 0,
        result: Some(StoredResult::encode(body.to_vec()).expect("encodes")),
        worker: "w1".into(),
    }
}

/// A gather that must not be called (a whole job has none).
struct NoGather;

impl Gather for NoGather {
    async fn gather(&self, input: StageInput) -> Result<StageOutcome, StoreError> {
        panic!("no stage to gather: {input:?}")
    }
}

/// Completes a whole task.
async fn complete(store: &Store, t: TaskRef<'_>, body: &[u8], now: i64) -> Completion {
    store
        .complete_task(
            &TaskCompleteParams {
                task: t,
                done: &whole_done(body),
                units: 0..0,
                now,
            },
            &NoGather,
        )
        .await
        .expect("complete")
}

#[test]
fn migrations_are_numbered_alike_on_both_backends() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../migrations");
    let numbers = |backend: &str| -> Vec<String> {
        let mut names: Vec<String> = std::fs::read_dir(root.join(backend))
            .expect("migrations folder")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".sql"))
            .collect();
        names.sort();
        names
    };
    let sqlite = numbers("sqlite");
    assert!(!sqlite.is_empty());
    assert_eq!(
        sqlite,
        numbers("postgres"),
        "every migration exists under one number and name on both backends"
    );
}

/// A session of the store's that sits idle inside a transaction (its
/// process cut off from the network, or stopped, between two statements)
/// is ended by PostgreSQL after `idle_transaction`, so its row locks do
/// not hold the reaper up until TCP notices; one that keeps talking is
/// left alone.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_ends_a_session_left_idle_inside_a_transaction() {
    let Some(cluster) = harness::Cluster::shared() else {
        return;
    };
    let db = cluster.database().await;
    let (database, _) = url::parse(&db.url).expect("options");
    let open = |idle_ms| OpenOptions {
        idle_transaction: Duration::from_millis(idle_ms),
        ..options()
    };
    for (idle_ms, ended) in [(300, true), (60_000, false)] {
        let store = Store::open(&database, open(idle_ms)).await.expect("opens");
        let pool = store.postgres_pool().expect("a PostgreSQL store");
        let mut tx = pool.begin().await.expect("begins");
        sqlx::query("SELECT 1")
            .execute(&mut *tx)
            .await
            .expect("runs");
        tokio::time::sleep(Duration::from_millis(1_200)).await;
        let after = sqlx::query("SELECT 1").execute(&mut *tx).await;
        assert_eq!(after.is_err(), ended, "idle limit {idle_ms} ms: {after:?}");
    }
}

/// The store's migrations as sqlx reads them from a backend's folder: what
/// a binary built with `sqlx::migrate!` applied (the macro ran this reader
/// at compile time).
async fn migrations_from_the_folder(backend: &str) -> sqlx::migrate::Migrator {
    let folder = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../migrations")
        .join(backend);
    sqlx::migrate::Migrator::new(folder.as_path())
        .await
        .expect("the folder reads")
}

/// What opening the store on a database does with its applied migrations.
async fn opens(database: &Database) -> Result<(), StoreError> {
    Store::open(database, options()).await.map(drop)
}

/// One connection to the SQLite file at `path`, made if missing, with no
/// migration run.
async fn sqlite_file(path: &std::path::Path) -> sqlx::SqlitePool {
    sqlx::sqlite::SqlitePoolOptions::new()
        .max_connections(1)
        .connect_with(
            sqlx::sqlite::SqliteConnectOptions::new()
                .filename(path)
                .create_if_missing(true),
        )
        .await
        .expect("connects")
}

/// The first migration's version, whose recorded checksum the tests change.
const FIRST_MIGRATION: i64 = 20250101000000;

/// A SQLite file migrated from the folder, as the binaries before the
/// embedded list left it, opens with that list (sqlx checks every applied
/// checksum at each open) and keeps its rows; the same file with one
/// checksum changed is refused, so the open does check them.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sqlite_opens_a_database_migrated_from_the_folder() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("before.db");
    let connect = || sqlite_file(&path);
    let pool = connect().await;
    let folder = migrations_from_the_folder("sqlite").await;
    folder.run(&pool).await.expect("migrates");
    pool.close().await;
    let (database, _) = url::parse(path.to_str().expect("utf-8")).expect("options");
    opens(&database)
        .await
        .expect("the embedded list accepts it");

    let pool = connect().await;
    let applied: Vec<(i64, Vec<u8>)> =
        sqlx::query_as("SELECT version, checksum FROM _sqlx_migrations ORDER BY version")
            .fetch_all(&pool)
            .await
            .expect("reads");
    assert_applied_as_listed(&applied, &folder);
    sqlx::query("UPDATE _sqlx_migrations SET checksum = x'00' WHERE version = ?")
        .bind(FIRST_MIGRATION)
        .execute(&pool)
        .await
        .expect("changes a checksum");
    pool.close().await;
    assert_refused_as_changed(&database).await;
}

/// The same on PostgreSQL.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn postgres_opens_a_database_migrated_from_the_folder() {
    let Some(cluster) = harness::Cluster::shared() else {
        return;
    };
    let db = cluster.database().await;
    let pool = sqlx::postgres::PgPoolOptions::new()
        .max_connections(1)
        .connect(&db.url)
        .await
        .expect("connects");
    let folder = migrations_from_the_folder("postgres").await;
    folder.run(&pool).await.expect("migrates");
    let (database, _) = url::parse(&db.url).expect("options");
    opens(&database)
        .await
        .expect("the embedded list accepts it");

    let applied: Vec<(i64, Vec<u8>)> =
        sqlx::query_as("SELECT version, checksum FROM _sqlx_migrations ORDER BY version")
            .fetch_all(&pool)
            .await
            .expect("reads");
    assert_applied_as_listed(&applied, &folder);
    sqlx::query("UPDATE _sqlx_migrations SET checksum = '\\x00' WHERE version = $1")
        .bind(FIRST_MIGRATION)
        .execute(&pool)
        .await
        .expect("changes a checksum");
    assert_refused_as_changed(&database).await;
    pool.close().await;
}

/// The migrations a database records are the folder's, in order, each
/// once: opening it with the embedded list applied nothing again.
fn assert_applied_as_listed(applied: &[(i64, Vec<u8>)], folder: &sqlx::migrate::Migrator) {
    let expected: Vec<(i64, Vec<u8>)> = folder
        .iter()
        .map(|m| (m.version, m.checksum.to_vec()))
        .collect();
    assert_eq!(applied, expected, "nothing applied again, nothing added");
}

/// A database whose first recorded checksum was changed is refused with
/// the version that no longer matches.
async fn assert_refused_as_changed(database: &Database) {
    let refused = opens(database).await;
    assert!(
        matches!(
            refused,
            Err(StoreError::Migrate(
                sqlx::migrate::MigrateError::VersionMismatch(FIRST_MIGRATION)
            ))
        ),
        "{refused:?}"
    );
    // Said once, with what happened.
    let text = refused.err().map(|e| e.to_string()).unwrap_or_default();
    assert_eq!(text.matches("migration").count(), 2, "{text}");
    assert!(
        text.contains(&format!("migration {FIRST_MIGRATION} differs")),
        "{text}"
    );
}

/// A job queued before specs moved to `job_spec_parts` keeps its spec
/// through the migration, byte for byte, and the column is gone.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_queued_before_its_spec_moved_keeps_it() {
    const PARTS: i64 = 20250801000000;
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("before.db");
    let pool = sqlite_file(&path).await;
    let mut before = migrations_from_the_folder("sqlite").await;
    before.migrations = before
        .migrations
        .iter()
        .filter(|m| m.version < PARTS)
        .cloned()
        .collect::<Vec<_>>()
        .into();
    before.run(&pool).await.expect("migrates to the one before");
    let spec = r#"{"kind":"analyze","points":[[0.5, 1e-3],[1,2]],"note":"é"}"#;
    sqlx::query(
        "INSERT INTO jobs (id, kind, status, spec, spec_hash, progress_total, created_at) \
         VALUES ('old', 'analyze', 'queued', ?, 'h', 2, 1)",
    )
    .bind(spec)
    .execute(&pool)
    .await
    .expect("an old job");
    pool.close().await;
    let (database, _) = url::parse(path.to_str().expect("utf-8")).expect("options");
    let store = Store::open(&database, options()).await.expect("migrates");
    assert_eq!(
        store.get_spec("old").await.expect("reads").as_deref(),
        Some(spec)
    );
    let columns: Vec<String> = sqlx::query_scalar("SELECT name FROM pragma_table_info('jobs')")
        .fetch_all(store.as_sqlite().expect("SQLite").reads())
        .await
        .expect("columns");
    assert!(!columns.iter().any(|c| c == "spec"), "{columns:?}");
}
