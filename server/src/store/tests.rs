//! Every statement of the store against a real SQLite file: the queue's
//! claim order, fencing by attempt, lease expiry, idempotency, pagination.

use super::*;

async fn store() -> (tempfile::TempDir, Store) {
    let dir = tempfile::tempdir().expect("tempdir");
    let options = crate::config::database_options(dir.path().join("t.db").to_str().expect("utf-8"))
        .expect("options");
    let store = Store::open(options, 2).await.expect("opens");
    (dir, store)
}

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

#[tokio::test]
async fn insert_get_and_reopen() {
    let (dir, store) = store().await;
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
    // Both checkpoint statements (the background task runs them too).
    store
        .checkpoint(0)
        .await
        .expect("passive and restart checkpoints");
    store
        .checkpoint(i64::MAX)
        .await
        .expect("passive checkpoint");
    assert!(store.get_job("a").await.expect("get").is_some());
    store.close().await;
    // Durable across a reopen, and migrations run only once.
    let options = crate::config::database_options(dir.path().join("t.db").to_str().expect("utf-8"))
        .expect("options");
    let again = Store::open(options, 1).await.expect("reopens");
    assert_eq!(again.get_job("a").await.expect("get"), Some(row));
}

#[tokio::test]
async fn idempotency_keys_replay_or_conflict() {
    let (_dir, store) = store().await;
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

#[tokio::test]
async fn claims_oldest_first_and_fences_completion() {
    let (_dir, store) = store().await;
    for (i, id) in ["a", "b"].iter().enumerate() {
        created(
            store
                .insert_job(job(id, "h", None), i as i64)
                .await
                .expect("insert"),
        );
    }
    let a = store.claim(100, 200).await.expect("claim").expect("a job");
    assert_eq!(
        (a.id.as_str(), a.attempts, a.kind.as_str()),
        ("a", 1, "analyze")
    );
    let b = store.claim(100, 200).await.expect("claim").expect("b job");
    assert_eq!(b.id, "b");
    assert_eq!(
        store.claim(100, 200).await.expect("claim"),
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
    assert_eq!(stored.decode().expect("decodes"), b"{\"L\":1}");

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

#[tokio::test]
async fn heartbeats_renew_only_held_leases_and_expired_ones_are_requeued() {
    let (_dir, store) = store().await;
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

#[tokio::test]
async fn progress_and_points_are_fenced_and_cleared_on_success() {
    let (_dir, store) = store().await;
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
        .record_progress(&points, &progress)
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

#[tokio::test]
async fn failed_attempts_are_retried_until_the_budget_is_spent() {
    let (_dir, store) = store().await;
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

#[tokio::test]
async fn interrupted_attempts_go_back_uncounted() {
    let (_dir, store) = store().await;
    created(
        store
            .insert_job(job("i", "h", None), 1)
            .await
            .expect("insert"),
    );
    let claimed = store.claim(1, 100).await.expect("claim").expect("i");
    assert!(!store.requeue_interrupted("i", 5).await.expect("requeue"));
    assert!(
        store
            .requeue_interrupted("i", claimed.attempts)
            .await
            .expect("requeue")
    );
    let row = store.get_job("i").await.expect("get").expect("row");
    assert_eq!((row.status, row.attempts), (JobStatus::Queued, 0));
}

#[tokio::test]
async fn cancel_and_delete_follow_the_status() {
    let (_dir, store) = store().await;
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

#[tokio::test]
async fn cancelling_a_running_job_fences_its_attempt() {
    let (_dir, store) = store().await;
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

#[tokio::test]
async fn lists_paginate_newest_first_and_filter() {
    let (_dir, store) = store().await;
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
