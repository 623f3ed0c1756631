//! Jobs cut into shards: the gather of a stage by the completion of its
//! last shard, claims that interleave jobs, and a job's status while any
//! of its shards runs.

use super::*;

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
fn units_done(_: TaskRef<'_>, data: &[String], first: i64) -> TaskDone {
    TaskDone {
        units: data
            .iter()
            .enumerate()
            .map(|(i, d)| (first + i as i64, Arc::from(d.as_str())))
            .collect(),
        units_restored: Some(0),
        units_computed: Some(data.len() as i64),
        wall_time_us: 10,
        steps: 0,
        result: None,
        worker: "w1".into(),
    }
}

fn unit_data(first: i64, count: i64) -> Vec<String> {
    (first..first + count).map(|i| format!("{i}")).collect()
}

pub(super) async fn a_job_in_shards_is_gathered_by_the_completion_of_its_last_shard(
    fixture: Fixture,
) {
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
    // The last shard first, then the first: no gather while one is left;
    // each completion says where it left the job's progress (the event
    // hub's progress event, when no report of the writer moved it).
    for (c, progress_done) in [(&claimed[2], 4), (&claimed[0], 8)] {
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
        let Completion::Recorded {
            progress: Some(progress),
        } = done
        else {
            panic!("recorded with its progress: {done:?}");
        };
        assert_eq!(
            (progress.job_id.as_str(), progress.done, progress.total),
            ("g", progress_done, 12)
        );
        assert_eq!(progress.attempts, 1);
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

pub(super) async fn shards_completing_at_once_gather_their_stage_exactly_once(fixture: Fixture) {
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
            .filter(|o| matches!(o, Completion::Recorded { .. }))
            .count() as i64,
        SHARDS - 1
    );
    let row = stores[0].get_job("race").await.expect("get").expect("row");
    assert_eq!(
        (row.status, row.shards_done),
        (JobStatus::Succeeded, SHARDS)
    );
}

pub(super) async fn claims_interleave_the_shards_of_concurrent_jobs(fixture: Fixture) {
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

pub(super) async fn cancel_and_failure_stop_every_shard_of_the_job(fixture: Fixture) {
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

pub(super) async fn a_job_stays_running_while_any_of_its_shards_runs(fixture: Fixture) {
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
