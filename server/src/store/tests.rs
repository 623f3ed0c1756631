//! The store conformance suite: every test runs against both backends, a
//! real SQLite file and a real PostgreSQL database (never a mock), from one
//! source. Each test is written once against [`Store`] and instantiated per
//! backend by [`suite!`], each on a database of its own; a test branches on
//! the backend only where a capability differs, and then asserts the exact
//! `Unsupported` error. Times are passed in (`now` in every lease-related
//! call), so leases expire by the test's clock, not the wall's.

use super::*;
use std::collections::HashSet;

#[path = "../../../tests/support/postgres.rs"]
#[expect(
    dead_code,
    reason = "the private clusters are for the black-box outage test"
)]
mod harness;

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
            crate::config::database(dir.path().join("t.db").to_str().expect("utf-8"))
                .expect("options");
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
        let (database, _) = crate::config::database(&db.url).expect("options");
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
    large_specs_and_results_go_in_and_out_whole,
);

fn job(id: &str, hash: &str, key: Option<&str>) -> NewJob {
    NewJob {
        id: id.into(),
        kind: "analyze",
        spec: format!(r#"{{"kind":"analyze","points":[[0],[1]],"tag":"{id}"}}"#),
        spec_hash: hash.into(),
        idempotency_key: key.map(Into::into),
        progress_total: 1,
    }
}

fn created(i: Insertion) -> JobRow {
    match i {
        Insertion::Created(row) => row,
        other => panic!("expected a new job, got {other:?}"),
    }
}

fn success(body: &[u8]) -> Success {
    Success {
        result: StoredResult::encode(body.to_vec()).expect("encodes"),
        wall_time_us: 1234,
        points_restored: Some(2),
        points_computed: Some(3),
    }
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
            row.created_at
        ),
        (0, 0, 1, 10)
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
    let a = store.claim(100, 1000).await.expect("claim").expect("a job");
    assert_eq!(
        (a.id.as_str(), a.attempts, a.kind.as_str()),
        ("a", 1, "analyze")
    );
    // The spec comes with the claim (read beside the claiming UPDATE).
    assert_eq!(a.spec, job("a", "h", None).spec);
    let b = store.claim(100, 1000).await.expect("claim").expect("b job");
    assert_eq!(b.id, "b");
    assert_eq!(
        store.claim(100, 1000).await.expect("claim"),
        None,
        "queue empty"
    );

    // A stale attempt cannot complete; the current one can, once.
    assert!(
        !store
            .complete_succeeded("a", 7, &success(b"{}"), 300)
            .await
            .expect("complete")
    );
    assert!(
        store
            .complete_succeeded("a", 1, &success(b"{\"L\":1}"), 300)
            .await
            .expect("complete")
    );
    assert!(
        !store
            .complete_succeeded("a", 1, &success(b"{}"), 301)
            .await
            .expect("complete")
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

    assert!(!store.complete_failed("b", 2, "{}", 5).await.expect("fail"));
    assert!(
        store
            .complete_failed("b", 1, r#"{"title":"x"}"#, 5)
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
    let a = store.claim(10, 20).await.expect("claim").expect("a");
    let b = store.claim(10, 20).await.expect("claim").expect("b");
    let held = store
        .heartbeat(&[("a", a.attempts), ("b", 99)], 15, 1000)
        .await
        .expect("heartbeat");
    assert_eq!(held, vec![true, false]);
    // b's lease (20) ran out at 30; a's was renewed to 1000.
    let expired = store.requeue_expired(30, 3, "{}").await.expect("requeue");
    assert_eq!(
        expired,
        Expired {
            requeued: vec!["b".into()],
            failed: vec![]
        }
    );
    let row = store.get_job("b").await.expect("get").expect("row");
    assert_eq!((row.status, row.started_at), (JobStatus::Queued, None));
    // The lost attempt is fenced out; the next claim is attempt 2.
    assert!(
        !store
            .complete_succeeded("b", b.attempts, &success(b"{}"), 31)
            .await
            .expect("complete")
    );
    let b2 = store.claim(40, 50).await.expect("claim").expect("b again");
    assert_eq!((b2.id.as_str(), b2.attempts), ("b", 2));
    // With max_attempts = 2 an expired second attempt fails for good.
    let expired = store
        .requeue_expired(60, 2, r#"{"title":"lease"}"#)
        .await
        .expect("requeue");
    assert_eq!(
        expired,
        Expired {
            requeued: vec![],
            failed: vec!["b".into()]
        }
    );
    let row = store.get_job("b").await.expect("get").expect("row");
    assert_eq!(
        (row.status, row.finished_at, row.error.as_deref()),
        (JobStatus::Failed, Some(60), Some(r#"{"title":"lease"}"#))
    );
}

async fn progress_and_points_are_fenced_and_cleared_on_success(fixture: Fixture) {
    let store = &fixture.store;
    created(
        store
            .insert_job(job("s", "h", None), 1)
            .await
            .expect("insert"),
    );
    let s = store.claim(1, 1000).await.expect("claim").expect("s");
    let points = [
        PointRecord {
            job_id: "s",
            attempt: s.attempts,
            index: 0,
            data: r#"{"i":0}"#,
        },
        PointRecord {
            job_id: "s",
            attempt: s.attempts,
            index: 2,
            data: r#"{"i":2}"#,
        },
        PointRecord {
            job_id: "s",
            attempt: 42,
            index: 1,
            data: r#"{"stale":1}"#,
        },
        PointRecord {
            job_id: "s",
            attempt: s.attempts,
            index: 0,
            data: r#"{"dup":0}"#,
        },
    ];
    let progress = [
        ProgressUpdate {
            job_id: "s",
            attempt: s.attempts,
            done: 2,
            total: 12,
        },
        ProgressUpdate {
            job_id: "s",
            attempt: 42,
            done: 11,
            total: 12,
        },
    ];
    store
        .record_progress(&points, &progress, 2)
        .await
        .expect("record");
    assert_eq!(
        store.sweep_points("s").await.expect("points"),
        vec![(0, r#"{"i":0}"#.to_string()), (2, r#"{"i":2}"#.to_string())]
    );
    assert_eq!(
        store.sweep_point_attempts("s").await.expect("attempts"),
        vec![(0, 1), (2, 1)]
    );
    let row = store.get_job("s").await.expect("get").expect("row");
    assert_eq!((row.progress_done, row.progress_total), (2, 12));
    assert!(
        store
            .complete_succeeded("s", s.attempts, &success(b"[]"), 5)
            .await
            .expect("complete")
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
    let first = store.claim(1, 100).await.expect("claim").expect("p");
    assert_eq!(
        store
            .release_failed_attempt("p", 9, 2, "{}", 2)
            .await
            .expect("release"),
        Release::Stale
    );
    assert_eq!(
        store
            .release_failed_attempt("p", first.attempts, 2, "{}", 2)
            .await
            .expect("release"),
        Release::Requeued
    );
    let row = store.get_job("p").await.expect("get").expect("row");
    assert_eq!(
        (row.status, row.error, row.finished_at),
        (JobStatus::Queued, None, None)
    );
    let second = store.claim(3, 100).await.expect("claim").expect("p");
    assert_eq!(second.attempts, 2);
    assert_eq!(
        store
            .release_failed_attempt("p", second.attempts, 2, r#"{"title":"panic"}"#, 4)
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
    let claimed = store.claim(1, 100).await.expect("claim").expect("i");
    assert!(!store.requeue_interrupted("i", 5, 2).await.expect("requeue"));
    assert!(
        store
            .requeue_interrupted("i", claimed.attempts, 2)
            .await
            .expect("requeue")
    );
    let row = store.get_job("i").await.expect("get").expect("row");
    assert_eq!((row.status, row.attempts), (JobStatus::Queued, 0));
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
    let r = store.claim(7, 100).await.expect("claim").expect("r");
    assert!(
        store
            .complete_succeeded("r", r.attempts, &success(b"{}"), 8)
            .await
            .expect("complete")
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
    let c = store.claim(1, 100).await.expect("claim").expect("c");
    assert!(matches!(
        store.cancel_job("c", 2).await.expect("cancel"),
        Cancellation::Cancelled(_)
    ));
    assert!(
        !store
            .complete_succeeded("c", c.attempts, &success(b"{}"), 3)
            .await
            .expect("complete")
    );
    assert_eq!(
        store
            .heartbeat(&[("c", c.attempts)], 3, 200)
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
            j.kind = "sweep";
        }
        created(store.insert_job(j, i / 2).await.expect("insert"));
    }
    let mut seen = Vec::new();
    let mut before = None;
    loop {
        let page = store
            .list_jobs(&ListQuery {
                before: before.clone(),
                limit: 3,
                ..ListQuery::default()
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
        .list_jobs(&ListQuery {
            spec_hash: Some("odd".into()),
            limit: 10,
            ..ListQuery::default()
        })
        .await
        .expect("list");
    assert_eq!(
        odd.iter().map(|r| r.id.as_str()).collect::<Vec<_>>(),
        ["j5", "j3", "j1"]
    );
    let sweeps = store
        .list_jobs(&ListQuery {
            kind: Some("sweep".into()),
            limit: 10,
            ..ListQuery::default()
        })
        .await
        .expect("list");
    assert_eq!(sweeps.len(), 1);
    let j0 = store.claim(10, 100).await.expect("claim").expect("oldest");
    assert_eq!(j0.id, "j0");
    let running = store
        .list_jobs(&ListQuery {
            status: Some(JobStatus::Running),
            limit: 10,
            ..ListQuery::default()
        })
        .await
        .expect("list");
    assert_eq!(
        running.iter().map(|r| r.id.as_str()).collect::<Vec<_>>(),
        ["j0"]
    );
    assert!(
        store
            .complete_succeeded("j0", 1, &success(b"{}"), 11)
            .await
            .expect("complete")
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
        .list_jobs(&ListQuery {
            limit: 100,
            ..ListQuery::default()
        })
        .await
        .expect("list");
    assert_eq!(all.len(), 8);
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
    let other = fixture.open_again().await;
    let stores = [fixture.store.clone(), other];
    let mut tasks = tokio::task::JoinSet::new();
    for claimer in 0..8 {
        let store = stores[claimer % 2].clone();
        tasks.spawn(async move {
            let mut mine = Vec::new();
            while let Some(claimed) = store.claim(1_000, 100_000).await.expect("claim") {
                assert_eq!(claimed.attempts, 1);
                mine.push(claimed.id);
            }
            mine
        });
    }
    let mut seen = HashSet::new();
    while let Some(mine) = tasks.join_next().await {
        for id in mine.expect("task") {
            assert!(seen.insert(id.clone()), "{id} claimed twice");
        }
    }
    assert_eq!(seen.len(), JOBS, "every job claimed");
}

async fn writes_of_an_attempt_whose_lease_ran_out_are_refused(fixture: Fixture) {
    let store = &fixture.store;
    created(
        store
            .insert_job(job("l", "h", None), 1)
            .await
            .expect("insert"),
    );
    let l = store.claim(10, 20).await.expect("claim").expect("l");
    // Nobody reaped it yet, but the lease is over at 21: every write of
    // the attempt is refused, as after a requeue.
    assert_eq!(
        store
            .heartbeat(&[("l", l.attempts)], 21, 100)
            .await
            .expect("heartbeat"),
        vec![false]
    );
    store
        .record_progress(
            &[PointRecord {
                job_id: "l",
                attempt: l.attempts,
                index: 0,
                data: "{}",
            }],
            &[ProgressUpdate {
                job_id: "l",
                attempt: l.attempts,
                done: 1,
                total: 1,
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
    assert!(
        !store
            .complete_succeeded("l", l.attempts, &success(b"{}"), 21)
            .await
            .expect("complete")
    );
    assert!(
        !store
            .complete_failed("l", l.attempts, "{}", 21)
            .await
            .expect("fail")
    );
    assert_eq!(
        store
            .release_failed_attempt("l", l.attempts, 3, "{}", 21)
            .await
            .expect("release"),
        Release::Stale
    );
    assert!(
        !store
            .requeue_interrupted("l", l.attempts, 21)
            .await
            .expect("requeue")
    );
    // At the lease's last microsecond the attempt still holds the job.
    assert!(
        store
            .complete_succeeded("l", l.attempts, &success(b"{}"), 20)
            .await
            .expect("complete")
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
        let claimed = store.claim(100, 1000).await.expect("claim").expect("a job");
        assert_eq!(&claimed.id, id);
        assert_eq!(&claimed.spec, spec, "{id}'s spec, claimed");
    }
    let json = format!(r#"{{"points":[{}0]}}"#, "0.5,".repeat(100_000)).into_bytes();
    let result = StoredResult::encode(json.clone()).expect("encodes");
    assert_eq!(result.encoding, Encoding::Gzip);
    let blob = result.data.len() as i64;
    let done = Success {
        result,
        ..success(b"")
    };
    assert!(
        store
            .complete_succeeded("a", 1, &done, 200)
            .await
            .expect("complete")
    );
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
        let c = store.claim(2, 100).await.expect("claim").expect("job");
        assert!(
            store
                .complete_succeeded(&c.id, c.attempts, &success(b"{}"), 3)
                .await
                .expect("complete")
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

async fn live_servers_and_notifications(fixture: Fixture) {
    let store = &fixture.store;
    if store.backend() == Backend::Sqlite {
        // SQLite has neither: a lock file tells who is alive, and the
        // servers of one file have no channel between them.
        assert!(matches!(
            store.register_server(1, 2).await,
            Err(StoreError::Unsupported("a table of live servers"))
        ));
        assert!(matches!(
            store.live_servers(1).await,
            Err(StoreError::Unsupported("a table of live servers"))
        ));
        assert!(matches!(
            store.publish(&["x".into()]).await,
            Err(StoreError::Unsupported("notifications"))
        ));
        assert!(matches!(
            store.listen().await,
            Err(StoreError::Unsupported("notifications"))
        ));
        return;
    }
    let now = now_micros();
    let lease = 60_000_000;
    // Notifications reach every listener, the sender's own included.
    let mut heard = store.listen().await.expect("listen");
    let other = fixture.open_again().await;
    other
        .publish(&["one".into(), "two".into()])
        .await
        .expect("publish");
    for expected in ["one", "two"] {
        let notice = tokio::time::timeout(Duration::from_secs(10), heard.recv())
            .await
            .expect("in time")
            .expect("a notice");
        assert_eq!(notice, Notice::Payload(expected.into()));
    }

    // Two live servers; each claims a job.
    store
        .register_server(now, now + lease)
        .await
        .expect("register");
    other
        .register_server(now, now + lease)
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
    let mine = store
        .claim(now, now + lease)
        .await
        .expect("claim")
        .expect("mine");
    let theirs = other
        .claim(now, now + lease)
        .await
        .expect("claim")
        .expect("theirs");
    assert_eq!((mine.id.as_str(), theirs.id.as_str()), ("mine", "theirs"));
    // Nothing is reaped while both live and their leases hold.
    assert_eq!(
        store.requeue_expired(now, 3, "{}").await.expect("reap"),
        Expired::default()
    );
    // The other server dies without leaving: its session lock goes with
    // its connections, and its job is requeued at once, lease or not.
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
