//! Attempts of whole jobs: claims, leases and their fencing, progress,
//! completion, and the ways an attempt ends other than well.

use super::*;

pub(super) async fn claims_oldest_first_and_fences_completion(fixture: Fixture) {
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

pub(super) async fn concurrent_claims_take_each_job_once(fixture: Fixture) {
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

pub(super) async fn heartbeats_renew_only_held_leases_and_expired_ones_are_requeued(
    fixture: Fixture,
) {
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

pub(super) async fn writes_of_an_attempt_whose_lease_ran_out_are_refused(fixture: Fixture) {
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

pub(super) async fn progress_and_points_are_fenced_and_cleared_on_success(fixture: Fixture) {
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

pub(super) async fn failed_attempts_are_retried_until_the_budget_is_spent(fixture: Fixture) {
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

pub(super) async fn interrupted_attempts_go_back_uncounted(fixture: Fixture) {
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

pub(super) async fn cancelling_a_running_job_fences_its_attempt(fixture: Fixture) {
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
