//! The store conformance suite: every test runs against both backends, a
//! real SQLite file and a real PostgreSQL database (never a mock), from one
//! source. Each test is written once against [`Store`] and instantiated per
//! backend by [`suite!`], each on a database of its own; a test branches on
//! the backend only where a capability differs, and then asserts the exact
//! `Unsupported` error. Times are passed in (`now` in every lease-related
//! call), so leases expire by the test's clock, not the wall's.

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
);

fn job(id: &str, hash: &str, key: Option<&str>) -> NewJob {
    NewJob {
        id: id.into(),
        kind: JobKind::Analyze,
        spec: format!(r#"{{"kind":"analyze","points":[[0],[1]],"tag":"{id}"}}"#),
        spec_hash: hash.into(),
        limits: None,
        idempotency_key: key.map(Into::into),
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
fn whole_done(body: &[u8]) -> TaskDone<'static> {
    TaskDone {
        units: Vec::new(),
        units_restored: Some(2),
        units_computed: Some(3),
        wall_time_us: 1234,
        steps: 0,
        result: Some(StoredResult::encode(body.to_vec()).expect("encodes")),
        worker: "w1",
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

async fn insert_get_and_reopen(fixture: Fixture) {
    let store = &fixture.store;
    let row = created(
        store
            .insert_job(job("a", "h1", None), 10)
            .await
            .expect("insert"),
    );
    assert_eq!(row.status, JobStatus::Queued);
    assert_eq!(
        (
            row.attempts,
            row.progress_done,
            row.progress_total,
            row.created_at,
            row.shards_total
        ),
        (0, 0, 1, 10, 1)
    );
    assert_eq!(store.get_job("a").await.expect("get"), Some(row.clone()));
    assert_eq!(store.get_job("missing").await.expect("get"), None);
    assert!(
        store
            .get_spec("a")
            .await
            .expect("spec")
            .expect("present")
            .contains(r#""tag":"a""#)
    );
    let tasks = store.tasks("a").await.expect("tasks");
    assert_eq!(tasks.len(), 1);
    assert_eq!(
        (
            tasks[0].kind.as_str(),
            tasks[0].status.as_str(),
            tasks[0].unit_count
        ),
        ("whole", "queued", 1)
    );
    store.ping().await.expect("ping");
    if let Some(sqlite) = store.as_sqlite() {
        // Both checkpoint statements (the background task runs them too).
        sqlite
            .checkpoint(0)
            .await
            .expect("passive and restart checkpoints");
        sqlite
            .checkpoint(i64::MAX)
            .await
            .expect("passive checkpoint");
    }
    assert!(store.get_job("a").await.expect("get").is_some());
    store.close().await;
    // Durable across a reopen, and migrations run only once.
    let again = fixture.open_again().await;
    assert_eq!(again.get_job("a").await.expect("get"), Some(row));
}

async fn idempotency_keys_replay_or_conflict(fixture: Fixture) {
    let store = &fixture.store;
    let first = created(
        store
            .insert_job(job("a", "h1", Some("k")), 1)
            .await
            .expect("insert"),
    );
    let replay = store
        .insert_job(job("b", "h1", Some("k")), 2)
        .await
        .expect("insert");
    assert_eq!(replay, Insertion::Replayed(first));
    let conflict = store
        .insert_job(job("c", "h2", Some("k")), 3)
        .await
        .expect("insert");
    assert_eq!(conflict, Insertion::KeyConflict);
    assert_eq!(store.get_job("b").await.expect("get"), None);
    assert!(
        store.tasks("b").await.expect("tasks").is_empty(),
        "a replay queues nothing"
    );
    created(
        store
            .insert_job(job("d", "h2", Some("other")), 4)
            .await
            .expect("insert"),
    );
}

async fn claims_oldest_first_and_fences_completion(fixture: Fixture) {
    let store = &fixture.store;
    for (i, id) in ["a", "b"].iter().enumerate() {
        created(
            store
                .insert_job(job(id, "h", None), i as i64)
                .await
                .expect("insert"),
        );
    }
    let a = claim1(store, 100, 1000).await.expect("a job");
    assert_eq!(
        (
            a.job_id.as_str(),
            a.attempt,
            a.kind.name(),
            a.task_kind.as_str()
        ),
        ("a", 1, "analyze", "whole")
    );
    assert!(a.job_started && a.job_attempts == 1);
    assert!(
        a.spec
            .as_deref()
            .is_some_and(|s| s.contains(r#""tag":"a""#))
    );
    let b = claim1(store, 100, 1000).await.expect("b job");
    assert_eq!(b.job_id, "b");
    assert_eq!(claim1(store, 100, 1000).await, None, "queue empty");
    let row = store.get_job("a").await.expect("get").expect("row");
    assert_eq!(
        (row.status, row.attempts, row.started_at),
        (JobStatus::Running, 1, Some(100))
    );

    // A stale attempt cannot complete; the current one can, once.
    assert_eq!(
        complete(store, task("a", 0, 7), b"{}", 300).await,
        Completion::Fenced
    );
    assert_eq!(
        complete(store, a.task_ref(), b"{\"L\":1}", 300).await,
        Completion::Succeeded
    );
    assert_eq!(
        complete(store, a.task_ref(), b"{}", 301).await,
        Completion::Fenced
    );
    let row = store.get_job("a").await.expect("get").expect("row");
    assert_eq!(row.status, JobStatus::Succeeded);
    assert_eq!(
        (
            row.finished_at,
            row.wall_time_us,
            row.points_restored,
            row.points_computed
        ),
        (Some(300), Some(1234), Some(2), Some(3))
    );
    assert_eq!(row.progress_done, row.progress_total);
    assert_eq!((row.shards_total, row.shards_done), (1, 1));
    assert_eq!(shard_workers(&row), serde_json::json!({ "w1": 1 }));
    let (encoding, size, sha) = store
        .result_meta("a")
        .await
        .expect("meta")
        .expect("present");
    assert_eq!((encoding, size), (Encoding::Identity, 7));
    let stored = store.result("a").await.expect("result").expect("present");
    assert_eq!(stored.sha256, sha);
    assert_eq!(
        store.result_stored_bytes("a").await.expect("bytes"),
        Some(7),
        "the stored blob's length, read without it"
    );
    assert_eq!(stored.decode().expect("decodes"), b"{\"L\":1}");
    assert_eq!(store.result_stored_bytes("b").await.expect("bytes"), None);

    assert!(
        !store
            .fail_job(task("b", 0, 2), "{}", 5)
            .await
            .expect("fail")
    );
    assert!(
        store
            .fail_job(b.task_ref(), r#"{"title":"x"}"#, 5)
            .await
            .expect("fail")
    );
    let row = store.get_job("b").await.expect("get").expect("row");
    assert_eq!(
        (row.status, row.error.as_deref()),
        (JobStatus::Failed, Some(r#"{"title":"x"}"#))
    );
    assert_eq!(store.result_meta("b").await.expect("meta"), None);
}

async fn heartbeats_renew_only_held_leases_and_expired_ones_are_requeued(fixture: Fixture) {
    let store = &fixture.store;
    created(
        store
            .insert_job(job("a", "h", None), 1)
            .await
            .expect("insert"),
    );
    created(
        store
            .insert_job(job("b", "h", None), 2)
            .await
            .expect("insert"),
    );
    let a = claim1(store, 10, 20).await.expect("a");
    let b = claim1(store, 10, 20).await.expect("b");
    let held = store
        .heartbeat(&TaskHeartbeatParams {
            tasks: &[a.task_ref(), task("b", 0, 99)],
            now: 15,
            lease_until: 1000,
            units_done: 0,
        })
        .await
        .expect("heartbeat");
    assert_eq!(held, vec![true, false]);
    // b's lease (20) ran out at 30; a's was renewed to 1000.
    let expired = store.requeue_expired(30, 3, "{}").await.expect("requeue");
    assert_eq!(
        expired,
        Expired {
            requeued_tasks: vec![("b".into(), 0)],
            requeued: vec!["b".into()],
            failed: vec![]
        }
    );
    let row = store.get_job("b").await.expect("get").expect("row");
    assert_eq!((row.status, row.started_at), (JobStatus::Queued, None));
    // The lost attempt is fenced out; the next claim is attempt 2.
    assert_eq!(
        complete(store, b.task_ref(), b"{}", 31).await,
        Completion::Fenced
    );
    let b2 = claim1(store, 40, 50).await.expect("b again");
    assert_eq!((b2.job_id.as_str(), b2.attempt), ("b", 2));
    assert!(b2.job_started, "attempt 2 starts the job again");
    assert_eq!(
        store
            .get_job("b")
            .await
            .expect("get")
            .expect("row")
            .attempts,
        2
    );
    // With max_attempts = 2 an expired second attempt fails for good.
    let expired = store
        .requeue_expired(60, 2, r#"{"title":"lease"}"#)
        .await
        .expect("requeue");
    assert_eq!(
        expired,
        Expired {
            requeued_tasks: vec![],
            requeued: vec![],
            failed: vec!["b".into()]
        }
    );
    let row = store.get_job("b").await.expect("get").expect("row");
    assert_eq!(
        (row.status, row.finished_at, row.error.as_deref()),
        (JobStatus::Failed, Some(60), Some(r#"{"title":"lease"}"#))
    );
    assert_eq!(
        store.tasks("b").await.expect("tasks")[0].status,
        "cancelled"
    );
}

async fn progress_and_points_are_fenced_and_cleared_on_success(fixture: Fixture) {
    let store = &fixture.store;
    created(
        store
            .insert_job(sharded("s", 3, "h"), 1)
            .await
            .expect("insert"),
    );
    let s = claim1(store, 1, 1000).await.expect("s");
    assert_eq!((s.task, s.first, s.count), (0, 0, 4));
    let points = [
        PointRecord {
            task: s.task_ref(),
            index: 0,
            data: r#"{"i":0}"#,
        },
        PointRecord {
            task: s.task_ref(),
            index: 2,
            data: r#"{"i":2}"#,
        },
        PointRecord {
            task: task("s", 0, 42),
            index: 1,
            data: r#"{"stale":1}"#,
        },
        PointRecord {
            task: s.task_ref(),
            index: 0,
            data: r#"{"dup":0}"#,
        },
    ];
    let progress = [
        ProgressUpdate {
            task: s.task_ref(),
            done: 2,
        },
        ProgressUpdate {
            task: task("s", 0, 42),
            done: 4,
        },
    ];
    let jobs = store
        .record_progress(&points, &progress, 2)
        .await
        .expect("record");
    assert_eq!(
        jobs,
        vec![JobProgress {
            job_id: "s".into(),
            attempts: 1,
            done: 2,
            total: 12
        }]
    );
    assert_eq!(
        store.sweep_points("s").await.expect("points"),
        vec![(0, r#"{"i":0}"#.to_string()), (2, r#"{"i":2}"#.to_string())]
    );
    assert_eq!(
        store.units("s", 1..3).await.expect("units"),
        vec![(2, r#"{"i":2}"#.to_string())]
    );
    assert_eq!(
        store.sweep_point_attempts("s").await.expect("attempts"),
        vec![(0, 1), (2, 1)]
    );
    let row = store.get_job("s").await.expect("get").expect("row");
    assert_eq!((row.progress_done, row.progress_total), (2, 12));
    assert_eq!(store.tasks("s").await.expect("tasks")[0].units_done, 2);
    // A whole result ends the job, and its checkpoint with it.
    assert_eq!(
        complete(store, s.task_ref(), b"[]", 5).await,
        Completion::Succeeded
    );
    assert!(
        store.sweep_points("s").await.expect("points").is_empty(),
        "the checkpoint goes with success"
    );
}

async fn failed_attempts_are_retried_until_the_budget_is_spent(fixture: Fixture) {
    let store = &fixture.store;
    created(
        store
            .insert_job(job("p", "h", None), 1)
            .await
            .expect("insert"),
    );
    let first = claim1(store, 1, 100).await.expect("p");
    assert_eq!(
        store
            .release_failed_attempt(&AttemptReleaseParams {
                task: task("p", 0, 9),
                max_attempts: 2,
                problem: "{}",
                now: 2
            })
            .await
            .expect("release"),
        Release::Stale
    );
    assert_eq!(
        store
            .release_failed_attempt(&AttemptReleaseParams {
                task: first.task_ref(),
                max_attempts: 2,
                problem: "{}",
                now: 2
            })
            .await
            .expect("release"),
        Release::Requeued { job_queued: true }
    );
    let row = store.get_job("p").await.expect("get").expect("row");
    assert_eq!(
        (row.status, row.error, row.finished_at),
        (JobStatus::Queued, None, None)
    );
    let second = claim1(store, 3, 100).await.expect("p");
    assert_eq!(second.attempt, 2);
    assert_eq!(
        store
            .release_failed_attempt(&AttemptReleaseParams {
                task: second.task_ref(),
                max_attempts: 2,
                problem: r#"{"title":"panic"}"#,
                now: 4
            })
            .await
            .expect("release"),
        Release::Failed
    );
    let row = store.get_job("p").await.expect("get").expect("row");
    assert_eq!(
        (row.status, row.finished_at, row.error.as_deref()),
        (JobStatus::Failed, Some(4), Some(r#"{"title":"panic"}"#))
    );
}

async fn interrupted_attempts_go_back_uncounted(fixture: Fixture) {
    let store = &fixture.store;
    created(
        store
            .insert_job(job("i", "h", None), 1)
            .await
            .expect("insert"),
    );
    let claimed = claim1(store, 1, 100).await.expect("i");
    assert_eq!(
        store
            .requeue_interrupted(task("i", 0, 5), 2)
            .await
            .expect("requeue"),
        None
    );
    assert_eq!(
        store
            .requeue_interrupted(claimed.task_ref(), 2)
            .await
            .expect("requeue"),
        Some(true)
    );
    let row = store.get_job("i").await.expect("get").expect("row");
    assert_eq!((row.status, row.attempts), (JobStatus::Queued, 0));
    let again = claim1(store, 3, 100).await.expect("i again");
    assert_eq!(again.attempt, 1, "the interrupted attempt did not count");
}

async fn cancel_and_delete_follow_the_status(fixture: Fixture) {
    let store = &fixture.store;
    created(
        store
            .insert_job(job("q", "h", None), 1)
            .await
            .expect("insert"),
    );
    created(
        store
            .insert_job(job("r", "h", None), 2)
            .await
            .expect("insert"),
    );
    assert_eq!(
        store.delete_job("q").await.expect("delete"),
        Deletion::NotFinished
    );
    assert!(
        matches!(store.cancel_job("q", 5).await.expect("cancel"), Cancellation::Cancelled(row) if row.status == JobStatus::Cancelled && row.finished_at == Some(5))
    );
    assert!(
        matches!(store.cancel_job("q", 6).await.expect("cancel"), Cancellation::Cancelled(row) if row.finished_at == Some(5)),
        "idempotent"
    );
    let r = claim1(store, 7, 100).await.expect("r, not the cancelled q");
    assert_eq!(r.job_id, "r");
    assert_eq!(
        complete(store, r.task_ref(), b"{}", 8).await,
        Completion::Succeeded
    );
    assert!(
        matches!(store.cancel_job("r", 9).await.expect("cancel"), Cancellation::Finished(row) if row.status == JobStatus::Succeeded)
    );
    assert_eq!(
        store.cancel_job("nope", 9).await.expect("cancel"),
        Cancellation::NotFound
    );
    assert_eq!(
        store.delete_job("r").await.expect("delete"),
        Deletion::Deleted
    );
    assert_eq!(
        store.result_meta("r").await.expect("meta"),
        None,
        "the result goes with its job"
    );
    assert!(store.tasks("r").await.expect("tasks").is_empty());
    assert_eq!(
        store.delete_job("r").await.expect("delete"),
        Deletion::NotFound
    );
    assert_eq!(
        store.delete_job("q").await.expect("delete"),
        Deletion::Deleted
    );
}

async fn cancelling_a_running_job_fences_its_attempt(fixture: Fixture) {
    let store = &fixture.store;
    created(
        store
            .insert_job(job("c", "h", None), 1)
            .await
            .expect("insert"),
    );
    let c = claim1(store, 1, 100).await.expect("c");
    assert!(matches!(
        store.cancel_job("c", 2).await.expect("cancel"),
        Cancellation::Cancelled(_)
    ));
    assert_eq!(
        complete(store, c.task_ref(), b"{}", 3).await,
        Completion::Fenced
    );
    assert_eq!(
        store
            .heartbeat(&TaskHeartbeatParams {
                tasks: &[c.task_ref()],
                now: 3,
                lease_until: 200,
                units_done: 0
            })
            .await
            .expect("heartbeat"),
        vec![false]
    );
    assert_eq!(
        store.get_job("c").await.expect("get").expect("row").status,
        JobStatus::Cancelled
    );
}

async fn lists_paginate_newest_first_and_filter(fixture: Fixture) {
    let store = &fixture.store;
    // Equal timestamps exercise the id tie-break of the keyset.
    for i in 0..7 {
        let mut j = job(
            &format!("j{i}"),
            if i % 2 == 0 { "even" } else { "odd" },
            None,
        );
        if i == 3 {
            j.kind = JobKind::Sweep;
        }
        created(store.insert_job(j, i / 2).await.expect("insert"));
    }
    let mut seen = Vec::new();
    let mut before = None;
    loop {
        let page = store
            .list_jobs(&JobListParams {
                before: before.clone(),
                limit: 3,
                ..JobListParams::default()
            })
            .await
            .expect("list");
        if page.is_empty() {
            break;
        }
        before = page.last().map(|r| (r.created_at, r.id.clone()));
        seen.extend(page.into_iter().map(|r| r.id));
    }
    assert_eq!(seen, ["j6", "j5", "j4", "j3", "j2", "j1", "j0"]);
    let odd = store
        .list_jobs(&JobListParams {
            spec_hash: Some("odd".into()),
            limit: 10,
            ..JobListParams::default()
        })
        .await
        .expect("list");
    assert_eq!(
        odd.iter().map(|r| r.id.as_str()).collect::<Vec<_>>(),
        ["j5", "j3", "j1"]
    );
    let sweeps = store
        .list_jobs(&JobListParams {
            kind: Some(JobKind::Sweep),
            limit: 10,
            ..JobListParams::default()
        })
        .await
        .expect("list");
    assert_eq!(sweeps.len(), 1);
    let j0 = claim1(store, 10, 100).await.expect("oldest");
    assert_eq!(j0.job_id, "j0");
    let running = store
        .list_jobs(&JobListParams {
            status: Some(JobStatus::Running),
            limit: 10,
            ..JobListParams::default()
        })
        .await
        .expect("list");
    assert_eq!(
        running.iter().map(|r| r.id.as_str()).collect::<Vec<_>>(),
        ["j0"]
    );
    assert_eq!(
        complete(store, j0.task_ref(), b"{}", 11).await,
        Completion::Succeeded
    );
    assert_eq!(
        store
            .find_succeeded("even")
            .await
            .expect("find")
            .map(|r| r.id),
        Some("j0".into())
    );
    assert_eq!(store.find_succeeded("odd").await.expect("find"), None);
}

async fn a_burst_of_submissions_with_shared_keys_is_one_job_per_key(fixture: Fixture) {
    // Two handles (two servers on PostgreSQL, two processes' worth of
    // pools on SQLite) submit the same keys at once: one job per key.
    let other = fixture.open_again().await;
    let stores = [fixture.store.clone(), other];
    let mut tasks = tokio::task::JoinSet::new();
    for n in 0..64 {
        let store = stores[n % 2].clone();
        tasks.spawn(async move {
            let key = format!("k{}", n % 8);
            store
                .insert_job(job(&format!("id{n:03}"), "same", Some(&key)), n as i64)
                .await
                .expect("insert")
        });
    }
    let mut ids = HashSet::new();
    let mut answered = 0;
    while let Some(outcome) = tasks.join_next().await {
        match outcome.expect("task") {
            Insertion::Created(row) | Insertion::Replayed(row) => ids.insert(row.id),
            Insertion::KeyConflict => panic!("same spec, same key: never a conflict"),
        };
        answered += 1;
    }
    assert_eq!(answered, 64);
    assert_eq!(ids.len(), 8, "one job per key: {ids:?}");
    let all = fixture
        .store
        .list_jobs(&JobListParams {
            limit: 100,
            ..JobListParams::default()
        })
        .await
        .expect("list");
    assert_eq!(all.len(), 8);
    for row in &all {
        assert_eq!(
            fixture.store.tasks(&row.id).await.expect("tasks").len(),
            1,
            "one task per job, none for the replays"
        );
    }
    // A different spec under a taken key, from the other handle.
    assert_eq!(
        stores[1]
            .insert_job(job("late", "different", Some("k3")), 100)
            .await
            .expect("insert"),
        Insertion::KeyConflict
    );
}

async fn concurrent_claims_take_each_job_once(fixture: Fixture) {
    const JOBS: usize = 40;
    for i in 0..JOBS {
        created(
            fixture
                .store
                .insert_job(job(&format!("c{i:02}"), "h", None), i as i64)
                .await
                .expect("insert"),
        );
    }
    // And one job of many shards, claimed in batches.
    created(
        fixture
            .store
            .insert_job(sharded("many", 20, "h"), 0)
            .await
            .expect("insert"),
    );
    let other = fixture.open_again().await;
    let stores = [fixture.store.clone(), other];
    let mut tasks = tokio::task::JoinSet::new();
    for claimer in 0..8 {
        let store = stores[claimer % 2].clone();
        tasks.spawn(async move {
            let mut mine = Vec::new();
            loop {
                let claimed = store
                    .claim(&request(1_000, 100_000, 1 + claimer % 3))
                    .await
                    .expect("claim");
                if claimed.is_empty() {
                    break;
                }
                for c in claimed {
                    assert_eq!(c.attempt, 1);
                    mine.push((c.job_id, c.task));
                }
            }
            mine
        });
    }
    let mut seen = HashSet::new();
    while let Some(mine) = tasks.join_next().await {
        for id in mine.expect("task") {
            assert!(seen.insert(id.clone()), "{id:?} claimed twice");
        }
    }
    assert_eq!(seen.len(), JOBS + 20, "every task claimed");
}

async fn writes_of_an_attempt_whose_lease_ran_out_are_refused(fixture: Fixture) {
    let store = &fixture.store;
    created(
        store
            .insert_job(job("l", "h", None), 1)
            .await
            .expect("insert"),
    );
    let l = claim1(store, 10, 20).await.expect("l");
    // Nobody reaped it yet, but the lease is over at 21: every write of
    // the attempt is refused, as after a requeue.
    assert_eq!(
        store
            .heartbeat(&TaskHeartbeatParams {
                tasks: &[l.task_ref()],
                now: 21,
                lease_until: 100,
                units_done: 0
            })
            .await
            .expect("heartbeat"),
        vec![false]
    );
    store
        .record_progress(
            &[PointRecord {
                task: l.task_ref(),
                index: 0,
                data: "{}",
            }],
            &[ProgressUpdate {
                task: l.task_ref(),
                done: 1,
            }],
            21,
        )
        .await
        .expect("record");
    assert!(store.sweep_points("l").await.expect("points").is_empty());
    assert_eq!(
        store
            .get_job("l")
            .await
            .expect("get")
            .expect("row")
            .progress_done,
        0
    );
    assert_eq!(
        complete(store, l.task_ref(), b"{}", 21).await,
        Completion::Fenced
    );
    assert!(!store.fail_job(l.task_ref(), "{}", 21).await.expect("fail"));
    assert_eq!(
        store
            .release_failed_attempt(&AttemptReleaseParams {
                task: l.task_ref(),
                max_attempts: 3,
                problem: "{}",
                now: 21
            })
            .await
            .expect("release"),
        Release::Stale
    );
    assert_eq!(
        store
            .requeue_interrupted(l.task_ref(), 21)
            .await
            .expect("requeue"),
        None
    );
    // At the lease's last microsecond the attempt still holds the task.
    assert_eq!(
        complete(store, l.task_ref(), b"{}", 20).await,
        Completion::Succeeded
    );
}

/// Specs above the insert batch's byte budget, submitted at once, are
/// each stored whole (in batches of their own) and claimed whole; a
/// compressed result's stored size is its blob's, not its JSON's.
async fn large_specs_and_results_go_in_and_out_whole(fixture: Fixture) {
    let store = &fixture.store;
    let large = |id: &str, bytes: usize| NewJob {
        spec: format!(
            r#"{{"kind":"analyze","tag":"{id}","pad":"{}"}}"#,
            "p".repeat(bytes)
        ),
        ..job(id, id, None)
    };
    let jobs = [
        large("a", 5 << 20),
        job("b", "b", None),
        large("c", 5 << 20),
        large("d", batch::INSERT_BATCH_BYTES + 1),
    ];
    let specs: Vec<String> = jobs.iter().map(|j| j.spec.clone()).collect();
    let inserts = jobs
        .into_iter()
        .enumerate()
        .map(|(i, j)| store.insert_job(j, i as i64));
    for outcome in futures_util::future::join_all(inserts).await {
        created(outcome.expect("insert"));
    }
    for (id, spec) in ["a", "b", "c", "d"].iter().zip(&specs) {
        assert_eq!(store.get_spec(id).await.expect("spec").as_ref(), Some(spec));
        let claimed = claim1(store, 100, 1000).await.expect("a job");
        assert_eq!(&claimed.job_id, id);
        assert_eq!(claimed.spec.as_deref(), Some(spec), "{id}'s spec, claimed");
    }
    let json = format!(r#"{{"points":[{}0]}}"#, "0.5,".repeat(100_000)).into_bytes();
    let result = StoredResult::encode(json.clone()).expect("encodes");
    assert_eq!(result.encoding, Encoding::Gzip);
    let blob = result.data.len() as i64;
    let done = TaskDone {
        result: Some(result),
        ..whole_done(b"")
    };
    store
        .complete_task(
            &TaskCompleteParams {
                task: task("a", 0, 1),
                done: &done,
                units: 0..0,
                now: 200,
            },
            &NoGather,
        )
        .await
        .expect("complete");
    assert_eq!(
        store.result_stored_bytes("a").await.expect("bytes"),
        Some(blob)
    );
    let stored = store.result("a").await.expect("result").expect("present");
    let mut streamed = Vec::new();
    std::io::Read::read_to_end(&mut stored.into_reader(), &mut streamed).expect("reads");
    assert_eq!(streamed, json);
}

async fn deletions_are_counted_for_every_handle(fixture: Fixture) {
    let store = &fixture.store;
    let other = fixture.open_again().await;
    assert_eq!(store.deletions().await.expect("count"), 0);
    for id in ["d1", "d2"] {
        created(
            store
                .insert_job(job(id, "h", None), 1)
                .await
                .expect("insert"),
        );
        let c = claim1(store, 2, 100).await.expect("job");
        assert_eq!(
            complete(store, c.task_ref(), b"{}", 3).await,
            Completion::Succeeded
        );
    }
    assert_eq!(
        store.delete_job("d1").await.expect("delete"),
        Deletion::Deleted
    );
    assert_eq!(other.deletions().await.expect("count"), 1);
    assert_eq!(
        other.delete_job("d1").await.expect("delete"),
        Deletion::NotFound
    );
    assert_eq!(
        other.delete_job("d2").await.expect("delete"),
        Deletion::Deleted
    );
    assert_eq!(
        store.deletions().await.expect("count"),
        2,
        "seen from the other handle"
    );
}

fn info(name: &str, threads: i64) -> ServerInfo {
    ServerInfo {
        role: if threads > 0 { "worker" } else { "serve" },
        name: name.into(),
        host: "lab-1".into(),
        pid: 4242,
        threads,
    }
}

async fn live_servers_and_notifications(fixture: Fixture) {
    let store = &fixture.store;
    let now = now_micros();
    let lease = 60_000_000;
    if store.backend() == Backend::Sqlite {
        // The servers of one file have no channel between them; their
        // rows serve the fleet view (recovery is the lock file's).
        assert!(matches!(
            store.publish(&[(NoticeChannel::Control, "x".into())]).await,
            Err(StoreError::Unsupported("notifications"))
        ));
        assert!(matches!(
            store.listen(&[NoticeChannel::Control]).await,
            Err(StoreError::Unsupported("notifications"))
        ));
        store
            .register_server(&info("a", 2), now, now + lease)
            .await
            .expect("register");
        assert_eq!(
            store.live_servers(now).await.expect("live"),
            [store.server_id()]
        );
        assert!(
            store
                .live_servers(now + lease + 1)
                .await
                .expect("live")
                .is_empty(),
            "a row whose heartbeats stopped has expired"
        );
        store.deregister_server().await.expect("leave");
        assert!(store.live_servers(now).await.expect("live").is_empty());
        return;
    }
    // Notifications reach every listener of their channel, the sender's
    // own included, in the order sent; a listener hears no other channel.
    let mut heard = store
        .listen(&[NoticeChannel::Control, NoticeChannel::Events])
        .await
        .expect("listen");
    let mut control = store
        .listen(&[NoticeChannel::Control])
        .await
        .expect("listen");
    let other = fixture.open_again().await;
    other
        .publish(&[
            (NoticeChannel::Control, "one".into()),
            (NoticeChannel::Events, "two".into()),
            (NoticeChannel::Control, "three".into()),
        ])
        .await
        .expect("publish");
    for (listener, expected) in [
        (&mut heard, &["one", "two", "three"][..]),
        (&mut control, &["one", "three"][..]),
    ] {
        for expected in expected {
            let notice = tokio::time::timeout(Duration::from_secs(10), listener.recv())
                .await
                .expect("in time")
                .expect("a notice");
            assert_eq!(notice, Notice::Payload((*expected).into()));
        }
    }

    // Two live servers; each claims a job.
    store
        .register_server(&info("a", 2), now, now + lease)
        .await
        .expect("register");
    other
        .register_server(&info("b", 2), now, now + lease)
        .await
        .expect("register");
    assert_eq!(store.live_servers(now).await.expect("live").len(), 2);
    for id in ["mine", "theirs"] {
        created(
            store
                .insert_job(job(id, "h", None), 1)
                .await
                .expect("insert"),
        );
    }
    let mine = claim1(store, now, now + lease).await.expect("mine");
    let theirs = claim1(&other, now, now + lease).await.expect("theirs");
    assert_eq!(
        (mine.job_id.as_str(), theirs.job_id.as_str()),
        ("mine", "theirs")
    );
    // Nothing is reaped while both live and their leases hold.
    assert_eq!(
        store.requeue_expired(now, 3, "{}").await.expect("reap"),
        Expired::default()
    );
    // The other server dies without leaving: its session lock goes with
    // its connections, and its task is requeued at once, lease or not.
    other.close().await;
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    let expired = loop {
        let expired = store.requeue_expired(now, 3, "{}").await.expect("reap");
        if !expired.requeued.is_empty() || std::time::Instant::now() > deadline {
            break expired;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert_eq!(expired.requeued, ["theirs"]);
    assert_eq!(expired.requeued_tasks, [("theirs".to_string(), 0)]);
    assert_eq!(store.live_servers(now).await.expect("live").len(), 1);
    assert_eq!(
        store
            .get_job("mine")
            .await
            .expect("get")
            .expect("row")
            .status,
        JobStatus::Running,
        "a live server's job stays"
    );
    // A server whose heartbeat row expired is dead too, lock or not.
    assert!(
        store
            .live_servers(now + lease + 1)
            .await
            .expect("live")
            .is_empty()
    );
    // A clean exit leaves the table; what it still ran goes back at once.
    store.deregister_server().await.expect("leave");
    let expired = store.requeue_expired(now, 3, "{}").await.expect("reap");
    assert_eq!(expired.requeued, ["mine"]);
}

/// Gathers a stage: records what it saw, returns what the test set.
struct Recorder {
    seen: std::sync::Mutex<Vec<StageInput>>,
    outcome: fn(&StageInput) -> StageOutcome,
}

impl Recorder {
    fn new(outcome: fn(&StageInput) -> StageOutcome) -> Recorder {
        Recorder {
            seen: std::sync::Mutex::new(Vec::new()),
            outcome,
        }
    }

    fn calls(&self) -> usize {
        self.seen.lock().expect("lock").len()
    }
}

impl Gather for Recorder {
    async fn gather(&self, input: StageInput) -> Result<StageOutcome, StoreError> {
        let outcome = (self.outcome)(&input);
        self.seen.lock().expect("lock").push(input);
        Ok(outcome)
    }
}

/// A shard's end with the units it computed (each unit's JSON its index).
fn units_done<'a>(t: TaskRef<'a>, data: &'a [String], first: i64) -> TaskDone<'a> {
    TaskDone {
        units: data
            .iter()
            .enumerate()
            .map(|(i, d)| PointRecord {
                task: t,
                index: first + i as i64,
                data: d,
            })
            .collect(),
        units_restored: Some(0),
        units_computed: Some(data.len() as i64),
        wall_time_us: 10,
        steps: 0,
        result: None,
        worker: "w1",
    }
}

fn unit_data(first: i64, count: i64) -> Vec<String> {
    (first..first + count).map(|i| format!("{i}")).collect()
}

async fn a_job_in_shards_is_gathered_by_the_completion_of_its_last_shard(fixture: Fixture) {
    let store = &fixture.store;
    created(
        store
            .insert_job(sharded("g", 3, "h"), 1)
            .await
            .expect("insert"),
    );
    let claimed = store.claim(&request(2, 1000, 5)).await.expect("claim");
    assert_eq!(
        claimed
            .iter()
            .map(|c| (c.task, c.first, c.count, c.stage))
            .collect::<Vec<_>>(),
        [(0, 0, 4, 0), (1, 4, 4, 0), (2, 8, 4, 0)]
    );
    assert_eq!(
        claimed.iter().filter(|c| c.job_started).count(),
        1,
        "one claim started the job"
    );
    let next_stage = Recorder::new(|input| StageOutcome::Next {
        state: format!("after {}", input.stage),
        tasks: vec![NewTask {
            kind: "finish",
            first: 12,
            count: 0,
        }],
    });
    // The last shard first, then the first: no gather while one is left.
    for c in [&claimed[2], &claimed[0]] {
        let data = unit_data(c.first, c.count);
        let done = store
            .complete_task(
                &TaskCompleteParams {
                    task: c.task_ref(),
                    done: &units_done(c.task_ref(), &data, c.first),
                    units: 0..12,
                    now: 3,
                },
                &next_stage,
            )
            .await
            .expect("complete");
        assert_eq!(done, Completion::Recorded);
    }
    assert_eq!(next_stage.calls(), 0);
    let row = store.get_job("g").await.expect("get").expect("row");
    assert_eq!(
        (row.status, row.progress_done, row.shards_done),
        (JobStatus::Running, 8, 2)
    );
    let c = &claimed[1];
    let data = unit_data(c.first, c.count);
    assert_eq!(
        store
            .complete_task(
                &TaskCompleteParams {
                    task: c.task_ref(),
                    done: &units_done(c.task_ref(), &data, c.first),
                    units: 0..12,
                    now: 4
                },
                &next_stage
            )
            .await
            .expect("complete"),
        Completion::NextStage { tasks: 1 }
    );
    {
        let seen = next_stage.seen.lock().expect("lock");
        assert_eq!(seen.len(), 1);
        assert_eq!((seen[0].stage, seen[0].state.as_deref()), (0, None));
        assert_eq!(
            seen[0].units,
            (0..12).map(|i| (i, format!("{i}"))).collect::<Vec<_>>(),
            "every unit of the stage, in index order"
        );
    }
    // The next stage starts from the state the gather returned.
    let finish = claim1(store, 5, 1000).await.expect("the finishing task");
    assert_eq!(
        (
            finish.task,
            finish.stage,
            finish.task_kind.as_str(),
            finish.state.as_deref()
        ),
        (3, 1, "finish", Some("after 0"))
    );
    assert!(!finish.job_started, "the job was running already");
    assert_eq!(
        complete(store, finish.task_ref(), b"{\"L\":[]}", 6).await,
        Completion::Succeeded
    );
    let row = store.get_job("g").await.expect("get").expect("row");
    assert_eq!(
        (
            row.status,
            row.attempts,
            row.progress_done,
            row.shards_total,
            row.shards_done
        ),
        (JobStatus::Succeeded, 1, 12, 4, 4)
    );
    assert_eq!(shard_workers(&row), serde_json::json!({ "w1": 4 }));
    assert_eq!(
        (row.points_restored, row.points_computed, row.wall_time_us),
        (Some(2), Some(15), Some(1264)),
        "sums over the shards"
    );
    assert!(store.sweep_points("g").await.expect("points").is_empty());

    // A gather may fail the job instead.
    created(
        store
            .insert_job(sharded("f", 1, "h"), 7)
            .await
            .expect("insert"),
    );
    let f = claim1(store, 8, 1000).await.expect("f");
    let fails = Recorder::new(|_| StageOutcome::Failed(r#"{"title":"every point failed"}"#.into()));
    let data = unit_data(0, 4);
    assert_eq!(
        store
            .complete_task(
                &TaskCompleteParams {
                    task: f.task_ref(),
                    done: &units_done(f.task_ref(), &data, 0),
                    units: 0..4,
                    now: 9
                },
                &fails
            )
            .await
            .expect("complete"),
        Completion::Failed(r#"{"title":"every point failed"}"#.into())
    );
    let row = store.get_job("f").await.expect("get").expect("row");
    assert_eq!(
        (row.status, row.error.as_deref()),
        (JobStatus::Failed, Some(r#"{"title":"every point failed"}"#))
    );
}

async fn shards_completing_at_once_gather_their_stage_exactly_once(fixture: Fixture) {
    const SHARDS: i64 = 16;
    let other = fixture.open_again().await;
    let stores = [fixture.store.clone(), other];
    created(
        stores[0]
            .insert_job(sharded("race", SHARDS, "h"), 1)
            .await
            .expect("insert"),
    );
    let mut claimed = Vec::new();
    for i in 0..SHARDS {
        claimed.push(
            claim1(&stores[(i % 2) as usize], 2, 100_000)
                .await
                .expect("task"),
        );
    }
    let gather = Arc::new(Recorder::new(|input| {
        assert_eq!(input.units.len() as i64, 4 * SHARDS, "every unit is there");
        StageOutcome::Succeeded(StoredResult::encode(b"{}".to_vec()).expect("encodes"))
    }));
    let mut tasks = tokio::task::JoinSet::new();
    for (i, c) in claimed.into_iter().enumerate() {
        let store = stores[i % 2].clone();
        let gather = gather.clone();
        tasks.spawn(async move {
            let data = unit_data(c.first, c.count);
            store
                .complete_task(
                    &TaskCompleteParams {
                        task: c.task_ref(),
                        done: &units_done(c.task_ref(), &data, c.first),
                        units: 0..4 * SHARDS,
                        now: 3,
                    },
                    &*gather,
                )
                .await
                .expect("complete")
        });
    }
    let mut outcomes = Vec::new();
    while let Some(outcome) = tasks.join_next().await {
        outcomes.push(outcome.expect("task"));
    }
    assert_eq!(gather.calls(), 1, "one gather: {outcomes:?}");
    assert_eq!(
        outcomes
            .iter()
            .filter(|o| **o == Completion::Succeeded)
            .count(),
        1
    );
    assert_eq!(
        outcomes
            .iter()
            .filter(|o| **o == Completion::Recorded)
            .count() as i64,
        SHARDS - 1
    );
    let row = stores[0].get_job("race").await.expect("get").expect("row");
    assert_eq!(
        (row.status, row.shards_done),
        (JobStatus::Succeeded, SHARDS)
    );
}

async fn claims_interleave_the_shards_of_concurrent_jobs(fixture: Fixture) {
    let store = &fixture.store;
    // A long job first, a short one after: the short one's only shard goes
    // before the long one's second.
    created(
        store
            .insert_job(sharded("long", 3, "h"), 1)
            .await
            .expect("insert"),
    );
    created(
        store
            .insert_job(job("short", "h", None), 2)
            .await
            .expect("insert"),
    );
    let mut order = Vec::new();
    while let Some(c) = claim1(store, 3, 1000).await {
        order.push((c.job_id, c.task));
    }
    assert_eq!(
        order,
        [
            ("long".to_string(), 0),
            ("short".to_string(), 0),
            ("long".to_string(), 1),
            ("long".to_string(), 2)
        ]
    );
    // Excluded jobs are skipped (a server that would not run two shards
    // of one job side by side).
    created(
        store
            .insert_job(sharded("x", 2, "h"), 4)
            .await
            .expect("insert"),
    );
    created(
        store
            .insert_job(job("y", "h", None), 5)
            .await
            .expect("insert"),
    );
    let exclude = ["x"];
    let claimed = store
        .claim(&TaskClaimParams {
            exclude_jobs: &exclude,
            ..request(6, 1000, 10)
        })
        .await
        .expect("claim");
    assert_eq!(
        claimed
            .iter()
            .map(|c| c.job_id.as_str())
            .collect::<Vec<_>>(),
        ["y"]
    );
}

async fn cancel_and_failure_stop_every_shard_of_the_job(fixture: Fixture) {
    let store = &fixture.store;
    created(
        store
            .insert_job(sharded("c", 3, "h"), 1)
            .await
            .expect("insert"),
    );
    let running = store.claim(&request(2, 1000, 2)).await.expect("claim");
    assert_eq!(running.len(), 2);
    assert!(matches!(
        store.cancel_job("c", 3).await.expect("cancel"),
        Cancellation::Cancelled(_)
    ));
    let refs: Vec<TaskRef<'_>> = running.iter().map(Claimed::task_ref).collect();
    assert_eq!(
        store
            .heartbeat(&TaskHeartbeatParams {
                tasks: &refs,
                now: 4,
                lease_until: 1000,
                units_done: 0
            })
            .await
            .expect("heartbeat"),
        vec![false, false],
        "every running shard learns of it at its next heartbeat"
    );
    assert_eq!(
        claim1(store, 5, 1000).await,
        None,
        "the queued shard is gone"
    );
    assert!(
        store
            .tasks("c")
            .await
            .expect("tasks")
            .iter()
            .all(|t| t.status == "cancelled")
    );
    // A shard that fails its job stops the others too.
    created(
        store
            .insert_job(sharded("f", 3, "h"), 6)
            .await
            .expect("insert"),
    );
    let f = store.claim(&request(7, 1000, 2)).await.expect("claim");
    assert!(
        store
            .fail_job(f[1].task_ref(), "{}", 8)
            .await
            .expect("fail")
    );
    assert_eq!(
        store
            .heartbeat(&TaskHeartbeatParams {
                tasks: &[f[0].task_ref()],
                now: 9,
                lease_until: 1000,
                units_done: 0
            })
            .await
            .expect("heartbeat"),
        vec![false]
    );
    assert_eq!(claim1(store, 10, 1000).await, None);
    assert_eq!(
        store.get_job("f").await.expect("get").expect("row").status,
        JobStatus::Failed
    );
}

async fn a_job_stays_running_while_any_of_its_shards_runs(fixture: Fixture) {
    let store = &fixture.store;
    created(
        store
            .insert_job(sharded("r", 2, "h"), 1)
            .await
            .expect("insert"),
    );
    let c = store.claim(&request(2, 10, 2)).await.expect("claim");
    // One lease runs out; the other is renewed.
    assert_eq!(
        store
            .heartbeat(&TaskHeartbeatParams {
                tasks: &[c[1].task_ref()],
                now: 5,
                lease_until: 1000,
                units_done: 0
            })
            .await
            .expect("heartbeat"),
        vec![true]
    );
    let expired = store.requeue_expired(20, 3, "{}").await.expect("reap");
    assert_eq!(expired.requeued_tasks, [("r".to_string(), 0)]);
    assert!(expired.requeued.is_empty(), "a shard of it still runs");
    assert_eq!(
        store.get_job("r").await.expect("get").expect("row").status,
        JobStatus::Running
    );
    let again = claim1(store, 21, 1000).await.expect("shard 0 again");
    assert_eq!((again.task, again.attempt), (0, 2));
    assert!(again.job_started, "attempt 2 raises the job's attempts");
    assert_eq!(
        store
            .get_job("r")
            .await
            .expect("get")
            .expect("row")
            .attempts,
        2
    );
    // Shutdown puts both back uncounted: the job is queued again.
    assert_eq!(
        store
            .requeue_interrupted(again.task_ref(), 22)
            .await
            .expect("requeue"),
        Some(false)
    );
    assert_eq!(
        store
            .requeue_interrupted(c[1].task_ref(), 22)
            .await
            .expect("requeue"),
        Some(true)
    );
    let row = store.get_job("r").await.expect("get").expect("row");
    assert_eq!((row.status, row.attempts), (JobStatus::Queued, 1));
}

async fn workers_are_the_live_processes_that_compute_with_their_shards(fixture: Fixture) {
    let store = &fixture.store;
    let other = fixture.open_again().await;
    let api = fixture.open_again().await;
    let now = now_micros();
    let lease = 60_000_000;
    store
        .register_server(&info("w-a", 2), now, now + lease)
        .await
        .expect("register");
    other
        .register_server(&info("w-b", 1), now, now + lease)
        .await
        .expect("register");
    api.register_server(&info("api", 0), now, now + lease)
        .await
        .expect("register");
    created(
        store
            .insert_job(sharded("s", 3, "h"), 1)
            .await
            .expect("insert"),
    );
    let mine = store
        .claim(&request(now, now + lease, 2))
        .await
        .expect("claim");
    let theirs = claim1(&other, now, now + lease).await.expect("claim");
    store
        .record_progress(
            &[],
            &[ProgressUpdate {
                task: mine[0].task_ref(),
                done: 3,
            }],
            now,
        )
        .await
        .expect("progress");
    store
        .heartbeat(&TaskHeartbeatParams {
            tasks: &[],
            now: now + 1,
            lease_until: now + lease,
            units_done: 17,
        })
        .await
        .expect("heartbeat");
    let workers = store.workers(now + 2).await.expect("workers");
    assert_eq!(
        workers
            .iter()
            .map(|w| (w.name.as_str(), w.threads, w.tasks.len()))
            .collect::<Vec<_>>(),
        [("w-a", 2, 2), ("w-b", 1, 1)],
        "API nodes are not workers"
    );
    let a = &workers[0];
    assert_eq!(
        (
            a.role.as_str(),
            a.host.as_str(),
            a.pid,
            a.units_done,
            a.heartbeat_at
        ),
        ("worker", "lab-1", 4242, 17, now + 1)
    );
    assert_eq!(
        a.tasks
            .iter()
            .map(|t| (t.task, t.units_done, t.worker.as_deref()))
            .collect::<Vec<_>>(),
        [(0, 3, Some("w1")), (1, 0, Some("w1"))]
    );
    assert_eq!(workers[1].tasks[0].task, theirs.task);
    other.deregister_server().await.expect("leave");
    assert_eq!(store.workers(now + 3).await.expect("workers").len(), 1);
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
    let connect = || async {
        sqlx::sqlite::SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(
                sqlx::sqlite::SqliteConnectOptions::new()
                    .filename(&path)
                    .create_if_missing(true),
            )
            .await
            .expect("connects")
    };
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
}
