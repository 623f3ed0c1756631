//! The live servers: registration, the fleet view of the processes that
//! compute, and notifications between servers.

use super::*;

fn info(name: &str, threads: i64) -> ServerInfo {
    ServerInfo {
        role: if threads > 0 { "worker" } else { "serve" },
        name: name.into(),
        host: "lab-1".into(),
        pid: 4242,
        threads,
    }
}

pub(super) async fn live_servers_and_notifications(fixture: Fixture) {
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

pub(super) async fn workers_are_the_live_processes_that_compute_with_their_shards(
    fixture: Fixture,
) {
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
