//! The dispatcher's retry policy, concurrency bound, cancellation and
//! shutdown, with executors that misbehave on purpose.

use super::*;
use crate::store::{Insertion, JobRow, JobStatus, NewJob, NewTask, now_micros};
use chaoslab_worker::control::StepBudget;
use chaoslab_worker::study::optimize::{OptimizePlan, Scored};
use chaoslab_worker::study::shard::Batch;
use chaoslab_worker::study::sweep::{self, SweepPlan, SweepPoint};
use chaoslab_worker::study::{self, JobError, JobKind, JobOutput, RunContext, shard, work};
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicUsize};
use std::time::Instant;

const SPEC: &str = r#"{"kind":"analyze","points":[[0.1],[0.5],[0.9]]}"#;

async fn store() -> (tempfile::TempDir, Store) {
    let dir = tempfile::tempdir().expect("tempdir");
    let (database, _) = crate::store::url::parse(dir.path().join("d.db").to_str().expect("utf-8"))
        .expect("options");
    let store = Store::open(&database, crate::store::OpenOptions::default())
        .await
        .expect("opens");
    (dir, store)
}

fn config(workers: usize, max_attempts: u32) -> DispatchConfig {
    DispatchConfig {
        workers,
        threads: None,
        name: "test".into(),
        // A whole job never stops at a unit's end: shutdown stops it then.
        grace: Duration::from_millis(200),
        lease: Duration::from_secs(30),
        heartbeat: Duration::from_millis(100),
        poll: Duration::from_millis(50),
        task_history: Duration::from_secs(600),
        max_attempts,
        worker_nice: 10,
        worker_idle: false,
        prefetch: DEFAULT_PREFETCH,
        // No floor on a shard's work: these tests cut jobs of milliseconds
        // into several shards on purpose.
        limits: Limits {
            min_shard_seconds: 0.0,
            ..Limits::default()
        },
    }
}

async fn submit(store: &Store, n: usize) -> Vec<String> {
    let mut ids = Vec::new();
    for i in 0..n {
        let id = format!("job-{i:03}");
        let job = NewJob {
            id: id.clone(),
            kind: JobKind::Analyze,
            spec: SPEC.into(),
            spec_hash: "h".into(),
            limits: None,
            idempotency_key: None,
            submitted_by: None,
            progress_total: 1,
            tasks: NewTask::whole(1),
        };
        assert!(matches!(
            store.insert_job(job, i as i64).await.expect("insert"),
            Insertion::Created(_)
        ));
        ids.push(id);
    }
    ids
}

async fn row(store: &Store, id: &str) -> JobRow {
    store.get_job(id).await.expect("get").expect("row")
}

async fn wait_for(store: &Store, id: &str, what: impl Fn(&JobRow) -> bool) -> JobRow {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let row = store.get_job(id).await.expect("get").expect("exists");
        if what(&row) {
            return row;
        }
        assert!(Instant::now() < deadline, "job {id} stuck at {row:?}");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

/// Panics a given number of times, then runs the job for real.
struct Flaky {
    panics_left: AtomicU32,
}

impl Executor for Flaky {
    fn execute(&self, job: &Job, context: RunContext<'_>) -> Result<JobOutput, JobError> {
        if self.panics_left.load(Ordering::SeqCst) > 0 {
            self.panics_left.fetch_sub(1, Ordering::SeqCst);
            panic!("injected failure");
        }
        study::run(job, context)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panic_is_retried_and_then_succeeds() {
    let (_dir, store) = store().await;
    let (dispatcher, _) = Dispatcher::start(
        store.clone(),
        config(1, 3),
        Arc::new(Flaky {
            panics_left: AtomicU32::new(1),
        }),
    )
    .expect("starts");
    let ids = submit(&store, 1).await;
    dispatcher.wake();
    let row = wait_for(&store, &ids[0], |r| r.status.is_finished()).await;
    assert_eq!((row.status, row.attempts), (JobStatus::Succeeded, 2));
    assert!(store.result_meta(&ids[0]).await.expect("meta").is_some());
    dispatcher.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn panics_exhaust_the_attempts_and_fail_the_job() {
    let (_dir, store) = store().await;
    let (dispatcher, _) = Dispatcher::start(
        store.clone(),
        config(1, 3),
        Arc::new(Flaky {
            panics_left: AtomicU32::new(99),
        }),
    )
    .expect("starts");
    let ids = submit(&store, 1).await;
    let row = wait_for(&store, &ids[0], |r| r.status.is_finished()).await;
    assert_eq!((row.status, row.attempts), (JobStatus::Failed, 3));
    let problem: Problem =
        serde_json::from_str(row.error.as_deref().expect("error")).expect("problem");
    assert_eq!(problem.status, 500);
    assert!(
        problem.problem_type.ends_with("/job-internal-error"),
        "{problem:?}"
    );
    assert!(
        !problem.detail.contains("injected"),
        "panic messages stay in the log"
    );
    dispatcher.shutdown().await;
}

struct FailsComputation;

impl Executor for FailsComputation {
    fn execute(&self, _: &Job, _: RunContext<'_>) -> Result<JobOutput, JobError> {
        Err(JobError::Failed {
            reason: "the integration diverged at t = 1.5 s".into(),
        })
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_computation_is_not_retried() {
    let (_dir, store) = store().await;
    let (dispatcher, _) =
        Dispatcher::start(store.clone(), config(1, 3), Arc::new(FailsComputation)).expect("starts");
    let ids = submit(&store, 1).await;
    let row = wait_for(&store, &ids[0], |r| r.status.is_finished()).await;
    assert_eq!((row.status, row.attempts), (JobStatus::Failed, 1));
    let problem: Problem =
        serde_json::from_str(row.error.as_deref().expect("error")).expect("problem");
    assert_eq!(problem.detail, "the integration diverged at t = 1.5 s");
    dispatcher.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_invalid_stored_spec_fails_for_good() {
    let (_dir, store) = store().await;
    let (dispatcher, _) =
        Dispatcher::start(store.clone(), config(1, 3), Arc::new(StudyExecutor)).expect("starts");
    // Valid when stored under other limits, say; the worker refuses it now.
    let job = NewJob {
        id: "bad".into(),
        kind: JobKind::Analyze,
        spec: r#"{"kind":"analyze","points":[[1.0]]}"#.into(),
        spec_hash: "h".into(),
        limits: None,
        idempotency_key: None,
        submitted_by: None,
        progress_total: 1,
        tasks: NewTask::whole(1),
    };
    store.insert_job(job, 1).await.expect("insert");
    dispatcher.wake();
    let row = wait_for(&store, "bad", |r| r.status.is_finished()).await;
    assert_eq!((row.status, row.attempts), (JobStatus::Failed, 1));
    let problem: Problem =
        serde_json::from_str(row.error.as_deref().expect("error")).expect("problem");
    assert_eq!(problem.errors[0].pointer, "/points");
    dispatcher.shutdown().await;
}

/// Runs until cancelled, counting how many run at once.
#[derive(Default)]
struct UntilCancelled {
    now: AtomicUsize,
    peak: AtomicUsize,
    started: AtomicUsize,
}

impl Executor for UntilCancelled {
    fn execute(&self, _: &Job, context: RunContext<'_>) -> Result<JobOutput, JobError> {
        let n = self.now.fetch_add(1, Ordering::SeqCst) + 1;
        self.peak.fetch_max(n, Ordering::SeqCst);
        self.started.fetch_add(1, Ordering::SeqCst);
        while !context.cancel.is_cancelled() {
            std::thread::sleep(Duration::from_millis(2));
        }
        self.now.fetch_sub(1, Ordering::SeqCst);
        Err(JobError::Cancelled)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn at_most_workers_jobs_run_and_cancel_frees_a_slot() {
    let (_dir, store) = store().await;
    let executor = Arc::new(UntilCancelled::default());
    let (dispatcher, _) =
        Dispatcher::start(store.clone(), config(2, 3), executor.clone()).expect("starts");
    let ids = submit(&store, 4).await;
    dispatcher.wake();
    wait_for(&store, &ids[1], |r| r.status == JobStatus::Running).await;
    // Give the claim loop every chance to overreach.
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert_eq!(row(&store, &ids[2]).await.status, JobStatus::Queued);
    assert_eq!(executor.peak.load(Ordering::SeqCst), 2);
    assert_eq!(dispatcher.running(), 2);

    // The API's cancel: the store first, then the token.
    assert!(matches!(
        store
            .cancel_job(&ids[0], now_micros())
            .await
            .expect("cancel"),
        crate::store::Cancellation::Cancelled(_)
    ));
    dispatcher.cancel(&ids[0]);
    wait_for(&store, &ids[2], |r| r.status == JobStatus::Running).await;
    assert_eq!(row(&store, &ids[0]).await.status, JobStatus::Cancelled);

    // Shutdown interrupts the rest and puts them back uncounted.
    dispatcher.shutdown().await;
    assert_eq!(dispatcher.running(), 0);
    for id in &ids[1..3] {
        let job = row(&store, id).await;
        assert_eq!((job.status, job.attempts), (JobStatus::Queued, 0), "{id}");
    }
    assert_eq!(row(&store, &ids[3]).await.status, JobStatus::Queued);
    assert_eq!(executor.peak.load(Ordering::SeqCst), 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_heartbeat_that_finds_the_job_gone_stops_the_attempt() {
    let (_dir, store) = store().await;
    let executor = Arc::new(UntilCancelled::default());
    let (dispatcher, _) =
        Dispatcher::start(store.clone(), config(1, 3), executor.clone()).expect("starts");
    let ids = submit(&store, 1).await;
    wait_for(&store, &ids[0], |r| r.status == JobStatus::Running).await;
    // Cancelled behind the dispatcher's back (another process, say): only
    // the heartbeat can notice.
    store
        .cancel_job(&ids[0], now_micros())
        .await
        .expect("cancel");
    let deadline = Instant::now() + Duration::from_secs(10);
    while dispatcher.running() > 0 {
        assert!(
            Instant::now() < deadline,
            "the heartbeat never stopped the attempt"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert_eq!(executor.now.load(Ordering::SeqCst), 0);
    dispatcher.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cpu_work_runs_on_its_pool_and_panics_are_contained() {
    let (_dir, store) = store().await;
    let (dispatcher, _) =
        Dispatcher::start(store, config(1, 3), Arc::new(StudyExecutor)).expect("starts");
    let name = dispatcher
        .run_cpu(|| std::thread::current().name().map(str::to_owned))
        .await;
    assert_eq!(name, Some(Some("chaoslab-cpu-0".to_owned())));
    #[cfg(target_os = "linux")]
    {
        let nice = dispatcher
            .run_cpu(|| rustix::process::getpriority_process(Some(rustix::thread::gettid())))
            .await;
        let nice = nice.and_then(Result::ok).expect("a priority");
        assert!(
            nice >= 10,
            "job threads run at nice 10 or lower priority, not {nice}"
        );
    }
    let panicked: Option<()> = dispatcher.run_cpu(|| panic!("contained")).await;
    assert_eq!(panicked, None);
    dispatcher.shutdown().await;
}

/// The first job spreads over every thread of its pool, as a sweep does,
/// until the test lets it go; every job then runs for real.
#[derive(Default)]
struct Hog {
    calls: AtomicUsize,
    /// The first job's pool size, once it runs.
    threads: AtomicUsize,
    hogging: AtomicUsize,
    released: AtomicBool,
}

impl Executor for Hog {
    fn execute(&self, job: &Job, context: RunContext<'_>) -> Result<JobOutput, JobError> {
        if self.calls.fetch_add(1, Ordering::SeqCst) == 0 {
            self.threads
                .store(rayon::current_num_threads(), Ordering::SeqCst);
            rayon::broadcast(|_| {
                self.hogging.fetch_add(1, Ordering::SeqCst);
                while !self.released.load(Ordering::SeqCst) {
                    std::thread::sleep(Duration::from_millis(1));
                }
            });
        }
        study::run(job, context)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_beside_one_that_fills_its_pool_still_runs() {
    let (_dir, store) = store().await;
    let executor = Arc::new(Hog::default());
    let (dispatcher, _) =
        Dispatcher::start(store.clone(), config(2, 3), executor.clone()).expect("starts");
    let ids = submit(&store, 1).await;
    dispatcher.wake();
    let deadline = Instant::now() + Duration::from_secs(20);
    let filled = |h: &Hog| {
        let threads = h.threads.load(Ordering::SeqCst);
        threads > 0 && h.hogging.load(Ordering::SeqCst) == threads
    };
    while !filled(&executor) {
        assert!(
            Instant::now() < deadline,
            "the first job never filled its pool"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    // Every thread the first job's pool has is busy with it; the next job
    // runs on a pool of its own.
    let beside = NewJob {
        id: "job-beside".into(),
        kind: JobKind::Analyze,
        spec: SPEC.into(),
        spec_hash: "h".into(),
        limits: None,
        idempotency_key: None,
        submitted_by: None,
        progress_total: 1,
        tasks: NewTask::whole(1),
    };
    store.insert_job(beside, 100).await.expect("insert");
    dispatcher.wake();
    wait_for(&store, "job-beside", |r| r.status == JobStatus::Succeeded).await;
    let first = row(&store, &ids[0]).await;
    assert_eq!(first.status, JobStatus::Running);

    executor.released.store(true, Ordering::SeqCst);
    wait_for(&store, &ids[0], |r| r.status == JobStatus::Succeeded).await;
    dispatcher.shutdown().await;
}

/// Records the scheduling policy of the thread that runs the job.
#[cfg(target_os = "linux")]
#[derive(Default)]
struct Policy {
    seen: Mutex<Option<thread_priority::unix::ThreadSchedulePolicy>>,
}

#[cfg(target_os = "linux")]
impl Executor for Policy {
    fn execute(&self, job: &Job, context: RunContext<'_>) -> Result<JobOutput, JobError> {
        *lock(&self.seen) = thread_priority::unix::thread_schedule_policy().ok();
        study::run(job, context)
    }
}

#[cfg(target_os = "linux")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn worker_idle_runs_jobs_under_sched_idle_but_not_request_work() {
    use thread_priority::unix::{NormalThreadSchedulePolicy, ThreadSchedulePolicy};
    let (_dir, store) = store().await;
    let executor = Arc::new(Policy::default());
    let mut idle = config(1, 3);
    idle.worker_idle = true;
    let (dispatcher, _) = Dispatcher::start(store.clone(), idle, executor.clone()).expect("starts");
    let ids = submit(&store, 1).await;
    wait_for(&store, &ids[0], |r| r.status == JobStatus::Succeeded).await;
    assert_eq!(
        *lock(&executor.seen),
        Some(ThreadSchedulePolicy::Normal(
            NormalThreadSchedulePolicy::Idle
        ))
    );
    let request_work = dispatcher
        .run_cpu(|| thread_priority::unix::thread_schedule_policy().ok())
        .await
        .flatten();
    assert_eq!(
        request_work,
        Some(ThreadSchedulePolicy::Normal(
            NormalThreadSchedulePolicy::Other
        ))
    );
    dispatcher.shutdown().await;
}

#[test]
fn slot_pools_are_bounded_by_cores_and_by_the_thread_budget() {
    assert_eq!(threads_per_slot(2, 2), 2);
    assert_eq!(threads_per_slot(1, 8), 1);
    assert_eq!(threads_per_slot(8, 2), 2, "never more threads than cores");
    assert_eq!(threads_per_slot(16, 16), 16);
    assert_eq!(threads_per_slot(64, 64), 32, "64 x 32 = 2 048 threads");
    assert_eq!(threads_per_slot(4096, 64), 1);
    assert_eq!(threads_per_slot(0, 0), 1);
}

/// Every sweep point takes `STEPS_PER_POINT` steps of the job's budget.
struct CountedSteps;

const STEPS_PER_POINT: u64 = 100;

impl Executor for CountedSteps {
    fn execute(&self, job: &Job, context: RunContext<'_>) -> Result<JobOutput, JobError> {
        study::run(job, context)
    }

    fn point(
        &self,
        plan: &SweepPlan,
        index: usize,
        _cancel: &CancelToken,
        budget: &StepBudget,
    ) -> Result<SweepPoint, JobError> {
        if !budget.charge(STEPS_PER_POINT) {
            return Err(JobError::Failed {
                reason: work::over_budget(budget.limit()),
            });
        }
        Ok(SweepPoint {
            index: plan.points[index].index.clone(),
            params: plan.points[index].params.clone(),
            status: sweep::PointStatus::Failed,
            uniformity: None,
            diagnostics: None,
            error: Some("not computed: the test's step-counting executor".into()),
            bifurcation: None,
            indicators: None,
        })
    }
}

/// A sweep of 8 points in 4 shards of 2 (200 steps a shard, 800 the job).
async fn submit_sharded_sweep(store: &Store, id: &str, limits: &Limits) {
    let spec = r#"{"kind":"sweep","base":{"model":{"type":"duffing"},"integrator":{"method":"dopri5"},"time":{"duration":10},"sampling":{"count":10}},"axes":[{"param":"F","from":0.3,"to":0.5,"count":8}],"shard_points":2}"#;
    let job = study::parse_json(spec.as_bytes(), limits)
        .expect("accepted: adaptive steps are counted as taken");
    let tasks: Vec<NewTask> = shard::first_stage(&job).iter().map(new_task).collect();
    assert_eq!(tasks.len(), 4, "{tasks:?}");
    let job = NewJob {
        id: id.into(),
        kind: JobKind::Sweep,
        spec: spec.into(),
        spec_hash: id.into(),
        limits: None,
        idempotency_key: None,
        submitted_by: None,
        progress_total: 8,
        tasks,
    };
    store.insert_job(job, 1).await.expect("insert");
}

/// Runs that sweep on two single-thread slots under `--max-job-steps`
/// `limit` to its end.
async fn sharded_sweep_under(limit: u64) -> JobRow {
    let (_dir, store) = store().await;
    let mut config = config(2, 3);
    config.threads = Some(1);
    config.limits.max_job_steps = limit;
    let (dispatcher, _) =
        Dispatcher::start(store.clone(), config.clone(), Arc::new(CountedSteps)).expect("starts");
    submit_sharded_sweep(&store, "sweep", &config.limits).await;
    dispatcher.wake();
    let row = wait_for(&store, "sweep", |r| r.status.is_finished()).await;
    dispatcher.shutdown().await;
    row
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_step_budget_bounds_a_job_not_each_of_its_shards() {
    // 500 steps: more than any shard takes (200), less than the job (800).
    // When each shard had a budget of its own, this job succeeded.
    let over = sharded_sweep_under(500).await;
    assert_eq!(over.status, JobStatus::Failed, "{over:?}");
    let problem = over.error.unwrap_or_default();
    assert!(problem.contains("--max-job-steps 500"), "{problem}");
    // Within the budget the same job runs.
    let within = sharded_sweep_under(800).await;
    assert_eq!(within.status, JobStatus::Succeeded, "{within:?}");
}

/// The worker's own computation, noting the largest batch of sweep points
/// and of swarm evaluations a shard handed it.
#[derive(Default)]
struct Batching {
    points: AtomicUsize,
    scores: AtomicUsize,
}

impl Executor for Batching {
    fn execute(&self, job: &Job, context: RunContext<'_>) -> Result<JobOutput, JobError> {
        StudyExecutor.execute(job, context)
    }

    fn points(
        &self,
        plan: &SweepPlan,
        indices: &[usize],
        cancel: &CancelToken,
        budget: &StepBudget,
        batch: &mut Batch<'_, SweepPoint>,
    ) {
        self.points.fetch_max(indices.len(), Ordering::SeqCst);
        StudyExecutor.points(plan, indices, cancel, budget, batch);
    }

    fn scores(
        &self,
        plan: &OptimizePlan,
        positions: &[&[f64]],
        cancel: &CancelToken,
        budget: &StepBudget,
        batch: &mut Batch<'_, Scored>,
    ) {
        self.scores.fetch_max(positions.len(), Ordering::SeqCst);
        StudyExecutor.scores(plan, positions, cancel, budget, batch);
    }
}

/// Queues `spec` as the server does (its first stage's shards) and runs
/// it to the end on one slot of two threads; its result's bytes.
async fn run_sharded(executor: Arc<Batching>, spec: &str, kind: JobKind) -> Vec<u8> {
    let (_dir, store) = store().await;
    let mut config = config(1, 3);
    config.threads = Some(2);
    let (dispatcher, _) =
        Dispatcher::start(store.clone(), config.clone(), executor).expect("starts");
    let job = study::parse_json(spec.as_bytes(), &config.limits).expect("valid");
    let tasks: Vec<NewTask> = shard::first_stage(&job).iter().map(new_task).collect();
    assert!(tasks.len() > 1, "{tasks:?}");
    let new = NewJob {
        id: "job".into(),
        kind,
        spec: spec.into(),
        spec_hash: "job".into(),
        limits: None,
        idempotency_key: None,
        submitted_by: None,
        progress_total: job.work_units() as i64,
        tasks,
    };
    store.insert_job(new, 1).await.expect("insert");
    dispatcher.wake();
    let row = wait_for(&store, "job", |r| r.status.is_finished()).await;
    assert_eq!(row.status, JobStatus::Succeeded, "{row:?}");
    let result = store.result("job").await.expect("read").expect("a result");
    dispatcher.shutdown().await;
    result.decode().expect("decodes")
}

/// `chaoslab run`'s bytes for `spec`.
fn in_one_piece(spec: &str) -> Vec<u8> {
    let job = study::parse_json(spec.as_bytes(), &Limits::default()).expect("valid");
    let cancel = CancelToken::new();
    let out = study::run(
        &job,
        RunContext {
            progress: &chaoslab_worker::control::NoProgress,
            cancel: &cancel,
            checkpoint: None,
        },
    )
    .expect("runs");
    serde_json::to_vec(&out.result).expect("json")
}

/// A shard's points and a swarm generation's evaluations reach the
/// executor in batches (the SIMD lanes'), not one by one as before, and
/// the result is still `chaoslab run`'s byte for byte.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shards_hand_their_points_and_particles_to_the_lanes_in_batches() {
    let sweep = r#"{"kind":"sweep","base":{"model":{"type":"duffing"},"integrator":{"method":"rk4","step":0.0628},"time":{"transient":20,"duration":30},"sampling":{"count":100}},"axes":[{"param":"F","from":0.3,"to":0.5,"count":8},{"param":"w","values":[1.0,1.2]}],"shard_points":8}"#;
    let executor = Arc::new(Batching::default());
    let got = run_sharded(executor.clone(), sweep, JobKind::Sweep).await;
    assert!(
        executor.points.load(Ordering::SeqCst) > 1,
        "a sweep shard's points were computed one at a time"
    );
    assert!(
        got == in_one_piece(sweep),
        "the sharded sweep's bytes differ"
    );

    let swarm = r#"{"kind":"optimize","base":{"model":{"type":"duffing"},"integrator":{"method":"rk4","step":0.0628},"time":{"transient":20,"duration":30},"sampling":{"count":100}},"parameters":[{"param":"F","min":0.3,"max":0.6},{"param":"w","min":0.9,"max":1.3}],"goal":"maximize","swarm":{"particles":16,"iterations":3,"seed":5},"shard_points":8}"#;
    let executor = Arc::new(Batching::default());
    let got = run_sharded(executor.clone(), swarm, JobKind::Optimize).await;
    assert!(
        executor.scores.load(Ordering::SeqCst) > 1,
        "a generation's evaluations were scored one at a time"
    );
    assert!(
        got == in_one_piece(swarm),
        "the sharded swarm's bytes differ"
    );
}

/// A batch's units count in the slot's load from their start to their
/// finish, one by one, and a batch that panics leaves none in flight.
#[test]
fn a_batch_counts_each_unit_in_the_load_while_it_runs() {
    let load = Load {
        unstarted: AtomicI64::new(4),
        in_flight: AtomicI64::new(0),
    };
    let wake = Notify::new();
    let finished = std::cell::RefCell::new(Vec::new());
    let (mut start, mut finish) = (
        || true,
        |i: usize, unit: Result<usize, JobError>| finished.borrow_mut().push((i, unit)),
    );
    let mut outer = Batch {
        start: &mut start,
        finish: &mut finish,
    };
    let panicked = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        let slot_load = compute::SlotLoad {
            load: &load,
            wake: &wake,
        };
        shard::counted(&slot_load, &mut outer, &mut |batch| {
            for _ in 0..3 {
                assert!((batch.start)());
            }
            assert_eq!(load.in_flight.load(Ordering::SeqCst), 3);
            (batch.finish)(7, Ok(7));
            assert_eq!(load.in_flight.load(Ordering::SeqCst), 2);
            panic!("a lane panics with two units in flight");
        })
    }));
    assert!(panicked.is_err());
    assert_eq!(load.in_flight.load(Ordering::SeqCst), 0);
    assert_eq!(load.unstarted.load(Ordering::SeqCst), 1);
    assert_eq!(*finished.borrow(), vec![(7, Ok(7))]);
}
