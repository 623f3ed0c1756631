//! Jobs as submitted, listed, cancelled and deleted: what a client sees of
//! the store before and after any attempt runs.

use super::*;

pub(super) async fn insert_get_and_reopen(fixture: Fixture) {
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

pub(super) async fn idempotency_keys_replay_or_conflict(fixture: Fixture) {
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

pub(super) async fn a_burst_of_submissions_with_shared_keys_is_one_job_per_key(fixture: Fixture) {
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

pub(super) async fn cancel_and_delete_follow_the_status(fixture: Fixture) {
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

pub(super) async fn deletions_are_counted_for_every_handle(fixture: Fixture) {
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

pub(super) async fn lists_paginate_newest_first_and_filter(fixture: Fixture) {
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

/// Specs above the insert batch's byte budget, submitted at once, are
/// each stored whole (in batches of their own, in parts of a MiB) and
/// read back whole: with the claim when they are one part, by
/// `get_spec` (as the dispatcher does) when they are more; a spec of
/// characters of several bytes is cut between them. A compressed
/// result's stored size is its blob's, not its JSON's.
pub(super) async fn large_specs_and_results_go_in_and_out_whole(fixture: Fixture) {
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
        NewJob {
            spec: format!(r#"{{"kind":"analyze","pad":"{}"}}"#, "€".repeat(700_000)),
            ..job("e", "e", None)
        },
    ];
    let specs: Vec<String> = jobs.iter().map(|j| j.spec.clone()).collect();
    let inserts = jobs
        .into_iter()
        .enumerate()
        .map(|(i, j)| store.insert_job(j, i as i64));
    for outcome in futures_util::future::join_all(inserts).await {
        created(outcome.expect("insert"));
    }
    for (id, spec) in ["a", "b", "c", "d", "e"].iter().zip(&specs) {
        assert!(
            store.get_spec(id).await.expect("spec").as_ref() == Some(spec),
            "{id}'s spec, read"
        );
        let claimed = claim1(store, 100, 1000).await.expect("a job");
        assert_eq!(&claimed.job_id, id);
        let with_the_claim = spec.len() <= (1 << 20);
        assert!(
            claimed.spec.as_deref() == with_the_claim.then_some(spec),
            "{id}'s spec, claimed: {} bytes",
            claimed.spec.map_or(0, |s| s.len())
        );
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

/// The tasks of a job finished before the sweep's time are deleted, in
/// full; the job row keeps its figures; a job still running and one
/// finished since keep theirs.
pub(super) async fn finished_jobs_lose_their_tasks_after_the_history(fixture: Fixture) {
    let store = &fixture.store;
    for (i, id) in ["done", "late", "running"].iter().enumerate() {
        created(
            store
                .insert_job(job(id, id, None), i as i64)
                .await
                .expect("insert"),
        );
    }
    for (id, now) in [("done", 100), ("late", 300)] {
        let claimed = claim1(store, now - 1, 10_000).await.expect("a job");
        assert_eq!(claimed.job_id, id);
        let done = whole_done(b"{}");
        let completed = store
            .complete_task(
                &TaskCompleteParams {
                    task: task(id, 0, 1),
                    done: &done,
                    units: 0..0,
                    now,
                },
                &NoGather,
            )
            .await
            .expect("complete");
        assert_eq!(completed, Completion::Succeeded);
    }
    assert_eq!(
        claim1(store, 400, 10_000).await.expect("a job").job_id,
        "running"
    );
    assert_eq!(store.drop_finished_tasks(100).await.expect("sweep"), 0);
    assert_eq!(store.drop_finished_tasks(200).await.expect("sweep"), 1);
    assert!(store.tasks("done").await.expect("tasks").is_empty());
    assert_eq!(store.tasks("late").await.expect("tasks").len(), 1);
    assert_eq!(store.tasks("running").await.expect("tasks").len(), 1);
    let row = store.get_job("done").await.expect("get").expect("row");
    assert_eq!(
        (row.status, row.shards_done, row.shards_total),
        (JobStatus::Succeeded, 1, 1)
    );
    assert!(store.result("done").await.expect("result").is_some());
    assert_eq!(store.drop_finished_tasks(i64::MAX).await.expect("sweep"), 1);
    assert_eq!(store.tasks("running").await.expect("tasks").len(), 1);
}
