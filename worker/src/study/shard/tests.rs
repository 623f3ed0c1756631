//! Shards gathered from anywhere give the bytes of one piece: sweeps cut
//! every which way, interrupted and resumed; swarms whose state crosses a
//! serialisation between every generation; a panicking point named; a
//! graceful stop that lets running points finish.

use super::*;
use crate::control::NoProgress;
use crate::study::{Limits, RunContext, SweepCheckpoint, parse, run};
use serde_json::{Value, json};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

/// The default limits with no floor on a shard's work: these tests cut
/// cheap jobs into many shards on purpose (the floor has its own test).
fn unfloored() -> Limits {
    Limits {
        min_shard_seconds: 0.0,
        ..Limits::default()
    }
}

fn in_pool<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("pool")
        .install(f)
}

fn whole(spec: &Value, threads: usize) -> Vec<u8> {
    let job = parse(spec, &unfloored()).expect("valid");
    let cancel = CancelToken::new();
    let out = in_pool(threads, || {
        run(
            &job,
            RunContext {
                progress: &NoProgress,
                cancel: &cancel,
                checkpoint: None,
            },
        )
    })
    .expect("runs");
    serde_json::to_vec(&out.result).expect("json")
}

/// A store of units as the server keeps them: JSON by index.
#[derive(Default)]
struct Units(Mutex<Vec<(u64, String)>>);

impl Units {
    fn put<T: Serialize>(&self, index: usize, unit: &T) {
        let data = serde_json::to_string(unit).expect("json");
        let mut units = self.0.lock().expect("lock");
        if !units.iter().any(|(i, _)| *i == index as u64) {
            units.push((index as u64, data));
        }
    }

    fn range(&self, range: Range<u64>) -> Vec<(u64, String)> {
        let mut units: Vec<(u64, String)> = self
            .0
            .lock()
            .expect("lock")
            .iter()
            .filter(|(i, _)| range.contains(i))
            .cloned()
            .collect();
        units.sort_by_key(|(i, _)| *i);
        units
    }
}

impl SweepCheckpoint for Units {
    fn completed(&self) -> Vec<(usize, SweepPoint)> {
        self.range(0..u64::MAX)
            .into_iter()
            .map(|(i, d)| (i as usize, serde_json::from_str(&d).expect("point")))
            .collect()
    }
    fn record(&self, index: usize, point: &SweepPoint) {
        self.put(index, point);
    }
}

fn small_sweep(shard_points: Option<usize>) -> Value {
    let mut spec = json!({
        "kind": "sweep",
        "base": { "model": { "type": "duffing" }, "integrator": { "method": "rk4", "step": 0.0628 },
                  "time": { "transient": 100, "duration": 200 }, "sampling": { "count": 500 } },
        "axes": [ { "param": "F", "from": 0.3, "to": 0.5, "count": 7 },
                  { "param": "w", "values": [1.0, 1.2] } ],
        "bifurcation": { "observable": "x", "max_points": 20 }
    });
    if let Some(n) = shard_points {
        spec["shard_points"] = json!(n);
    }
    spec
}

/// Runs every shard of the sweep (each on its own pool, in an order of
/// the caller's choosing) and gathers the result.
fn sharded_sweep(spec: &Value, order: &[usize], threads: usize) -> Vec<u8> {
    let job = parse(spec, &unfloored()).expect("valid");
    let Job::Sweep(plan) = &job else {
        panic!("a sweep")
    };
    let shards = first_stage(&job);
    let units = Units::default();
    let cancel = CancelToken::new();
    for &s in order {
        let shard = shards[s % shards.len()];
        // In lanes, as the server's shards run.
        let budget = crate::control::StepBudget::new(plan.max_job_steps);
        in_pool(threads, || {
            crate::study::sweep::run_points_batched(
                plan,
                shard.range(),
                &RunContext {
                    progress: &NoProgress,
                    cancel: &cancel,
                    checkpoint: Some(&units),
                },
                &CancelToken::new(),
                crate::study::sweep::points_per_task(plan, shard.range().len()),
                &|i, c| crate::study::sweep::evaluate_point(plan, i, c, &budget),
                &|indices, c, batch| {
                    crate::study::sweep::evaluate_points(plan, indices, c, &budget, batch)
                },
            )
        })
        .expect("shard runs");
    }
    let Ok(NextStage::Result(result)) =
        after_stage(&job, 0, None, &units.range(stage_units(&job, 0)))
    else {
        panic!("the sweep gathers")
    };
    serde_json::to_vec(&*result).expect("json")
}

#[test]
fn a_sweep_gathered_from_shards_in_any_order_is_the_sweep_in_one_piece() {
    let reference = whole(&small_sweep(None), 1);
    for (shard_points, order, threads) in [
        (1, (0..14).rev().collect::<Vec<_>>(), 1),
        (3, vec![4, 0, 2, 1, 3], 2),
        (5, vec![2, 1, 0], 1),
        (14, vec![0], 2),
    ] {
        let spec = small_sweep(Some(shard_points));
        let job = parse(&spec, &unfloored()).expect("valid");
        let shards = first_stage(&job);
        assert_eq!(shards.len(), 14usize.div_ceil(shard_points));
        assert_eq!(shards.iter().map(|s| s.count).sum::<u64>(), 14);
        let got = sharded_sweep(&spec, &order, threads);
        assert!(
            got == reference,
            "shards of {shard_points} on {threads} thread(s) gave other bytes"
        );
    }
}

#[test]
fn a_sweep_with_indicators_gathered_from_shards_is_the_sweep_in_one_piece() {
    // Every indicator travels through the checkpoint and the gather.
    let with_indicators = |shard_points: Option<usize>| {
        let mut spec = small_sweep(shard_points);
        spec["base"]["indicators"] = json!({
            "lyapunov": { "exponents": 2 }, "zero_one": {}, "permutation_entropy": {}
        });
        spec
    };
    let reference = whole(&with_indicators(None), 2);
    assert!(String::from_utf8_lossy(&reference).contains("permutation_entropy"));
    for (shard_points, order) in [(3, vec![4, 2, 0, 3, 1]), (14, vec![0])] {
        let got = sharded_sweep(&with_indicators(Some(shard_points)), &order, 1);
        assert!(
            got == reference,
            "shards of {shard_points} gave other bytes"
        );
    }
}

#[test]
fn a_stopped_shard_keeps_its_finished_points_and_its_successor_restores_them() {
    let spec = small_sweep(Some(14));
    let job = parse(&spec, &unfloored()).expect("valid");
    let Job::Sweep(plan) = &job else {
        panic!("a sweep")
    };
    let units = Units::default();
    let stop = CancelToken::new();
    let started = AtomicU64::new(0);
    let cancel = CancelToken::new();
    // The stop comes while the fourth point runs: it finishes, no other starts.
    let first = in_pool(1, || {
        crate::study::sweep::run_points(
            plan,
            0..14,
            &RunContext {
                progress: &NoProgress,
                cancel: &cancel,
                checkpoint: Some(&units),
            },
            &stop,
            &|i, c| {
                if started.fetch_add(1, Ordering::SeqCst) == 3 {
                    stop.cancel();
                }
                crate::study::sweep::evaluate_point(
                    plan,
                    i,
                    c,
                    &crate::control::StepBudget::new(plan.max_job_steps),
                )
            },
        )
    });
    assert_eq!(first, Err(JobError::Cancelled));
    assert_eq!(started.load(Ordering::SeqCst), 4);
    assert_eq!(units.range(0..14).len(), 4, "the running point was kept");
    let computed = AtomicU64::new(0);
    in_pool(2, || {
        crate::study::sweep::run_points(
            plan,
            0..14,
            &RunContext {
                progress: &NoProgress,
                cancel: &cancel,
                checkpoint: Some(&units),
            },
            &CancelToken::new(),
            &|i, c| {
                computed.fetch_add(1, Ordering::SeqCst);
                crate::study::sweep::evaluate_point(
                    plan,
                    i,
                    c,
                    &crate::control::StepBudget::new(plan.max_job_steps),
                )
            },
        )
    })
    .expect("resumes");
    assert_eq!(
        computed.load(Ordering::SeqCst),
        10,
        "saved points are not redone"
    );
    let Ok(NextStage::Result(result)) = after_stage(&job, 0, None, &units.range(0..14)) else {
        panic!("gathers")
    };
    assert!(serde_json::to_vec(&*result).expect("json") == whole(&small_sweep(None), 2));
}

#[test]
fn a_point_that_panics_fails_the_shard_with_the_point_named() {
    let spec = small_sweep(None);
    let job = parse(&spec, &unfloored()).expect("valid");
    let Job::Sweep(plan) = &job else {
        panic!("a sweep")
    };
    let cancel = CancelToken::new();
    let ran = AtomicU64::new(0);
    let outcome = in_pool(1, || {
        crate::study::sweep::run_points(
            plan,
            0..14,
            &RunContext {
                progress: &NoProgress,
                cancel: &cancel,
                checkpoint: None,
            },
            &CancelToken::new(),
            &|i, c| {
                ran.fetch_add(1, Ordering::SeqCst);
                assert!(i != 5, "injected failure");
                crate::study::sweep::evaluate_point(
                    plan,
                    i,
                    c,
                    &crate::control::StepBudget::new(plan.max_job_steps),
                )
            },
        )
    });
    let Err(JobError::Failed { reason }) = outcome else {
        panic!("{outcome:?}")
    };
    assert!(
        reason.contains("sweep point 5 (F = ")
            && reason.contains("w = 1.2")
            && reason.contains("injected failure"),
        "{reason}"
    );
    assert!(
        ran.load(Ordering::SeqCst) < 14,
        "the points after the panic did not start"
    );
    // A missing point is damage the gather reports, never a short result.
    let units = Units::default();
    units.put(
        0,
        &crate::study::sweep::evaluate_point(
            plan,
            0,
            &cancel,
            &crate::control::StepBudget::new(plan.max_job_steps),
        )
        .expect("point"),
    );
    assert!(matches!(
        after_stage(&job, 0, None, &units.range(0..14)),
        Err(StageError::Damaged { .. })
    ));
}

fn small_swarm(shard_points: Option<usize>) -> Value {
    let mut spec = json!({
        "kind": "optimize",
        "base": { "model": { "type": "duffing" }, "integrator": { "method": "rk4", "step": 0.0628 },
                  "time": { "transient": 100, "duration": 100 }, "sampling": { "count": 300 } },
        "parameters": [ { "param": "F", "min": 0.3, "max": 0.6 }, { "param": "w", "min": 0.9, "max": 1.3 } ],
        "goal": "maximize",
        "swarm": { "particles": 7, "iterations": 4, "seed": 11 }
    });
    if let Some(n) = shard_points {
        spec["shard_points"] = json!(n);
    }
    spec
}

/// A swarm run shard by shard, its state serialised between generations
/// as it travels between processes.
fn sharded_swarm(spec: &Value, threads: usize) -> Vec<u8> {
    let job = parse(spec, &unfloored()).expect("valid");
    let Job::Optimize(plan) = &job else {
        panic!("a swarm")
    };
    let units = Units::default();
    let cancel = CancelToken::new();
    let mut state: Option<String> = None;
    let mut shards = first_stage(&job);
    let mut stage = 0;
    loop {
        if shards[0].kind == ShardKind::Finish {
            let all = units.range(stage_units(&job, stage));
            let result = in_pool(threads, || {
                finish_swarm(plan, state.as_deref(), &all, &cancel)
            })
            .expect("finishes");
            return serde_json::to_vec(&result).expect("json");
        }
        // Last shard first: the order shards finish in must not matter.
        for shard in shards.iter().rev() {
            let swarm = swarm_state(plan, state.as_deref()).expect("state");
            in_pool(threads, || {
                run_generation(
                    plan,
                    &swarm,
                    shard.range(),
                    &HashMap::new(),
                    &NoProgress,
                    &cancel,
                    &CancelToken::new(),
                    plan.particles_per_task(shard.range().len()),
                    &|x, c| {
                        plan.score(x, c, &crate::control::StepBudget::new(plan.max_job_steps()))
                    },
                    &|positions, c, batch| {
                        let budget = crate::control::StepBudget::new(plan.max_job_steps());
                        plan.score_batch(positions, c, &budget, batch)
                    },
                    &|i, s| units.put(i, s),
                )
            })
            .expect("generation shard runs");
        }
        match after_stage(
            &job,
            stage,
            state.as_deref(),
            &units.range(stage_units(&job, stage)),
        )
        .expect("absorbs")
        {
            NextStage::Shards {
                state: next,
                shards: more,
            } => {
                state = Some(next);
                shards = more;
                stage += 1;
            }
            NextStage::Result(_) => panic!("a swarm ends in its finishing shard"),
        }
    }
}

#[test]
fn a_swarm_in_shards_carried_between_processes_is_the_swarm_on_one_thread() {
    let reference = whole(&small_swarm(None), 1);
    for (shard_points, threads) in [(1, 1), (3, 2), (7, 1)] {
        let spec = small_swarm(Some(shard_points));
        let job = parse(&spec, &unfloored()).expect("valid");
        assert_eq!(first_stage(&job).len(), 7usize.div_ceil(shard_points));
        assert!(
            sharded_swarm(&spec, threads) == reference,
            "shards of {shard_points} on {threads} thread(s) gave other bytes"
        );
    }
}

#[test]
fn a_swarm_on_an_indicator_in_shards_is_the_swarm_on_one_thread() {
    let mut spec = small_swarm(None);
    spec["base"]["indicators"] = json!({ "lyapunov": {} });
    spec["objective"] = json!({ "indicator": "lyapunov" });
    let reference = whole(&spec, 1);
    assert!(String::from_utf8_lossy(&reference).contains("\"objective\""));
    spec["shard_points"] = json!(3);
    assert!(sharded_swarm(&spec, 2) == reference);
}

#[test]
fn the_swarm_state_survives_json_exactly() {
    let spec = small_swarm(None);
    let job = parse(&spec, &unfloored()).expect("valid");
    let Job::Optimize(plan) = &job else {
        panic!("a swarm")
    };
    let mut swarm = SwarmState::start(&plan.bounds(), &plan.swarm);
    let outcomes = (0..7).map(|p| Ok((p as f64 * 0.1, ()))).collect();
    swarm.absorb(plan.goal, outcomes);
    swarm.advance(&plan.bounds(), &plan.swarm);
    let back: SwarmState =
        serde_json::from_str(&serde_json::to_string(&swarm).expect("json")).expect("reads");
    assert_eq!(back, swarm);
    let (mut a, mut b) = (swarm, back);
    a.advance(&plan.bounds(), &plan.swarm);
    b.advance(&plan.bounds(), &plan.swarm);
    assert_eq!(a, b, "the random stream resumes where it was");
}

#[test]
fn shards_are_sized_to_seconds_of_work_unless_the_spec_says() {
    let count = |spec: Value| {
        let job = parse(&spec, &unfloored()).expect("valid");
        first_stage(&job)
    };
    // 241 logistic points of microseconds each: one shard.
    let cheap = count(json!({
        "kind": "sweep", "base": { "model": { "type": "logistic" }, "time": { "transient": 1000, "duration": 2000 } },
        "axes": [ { "param": "r", "from": 2.8, "to": 4.0, "count": 241 } ] }));
    assert_eq!(cheap.len(), 1);
    // Five-bar points of about a second (RK4, 1e-5 s steps, 8 s): a few
    // per shard, and every point in exactly one shard.
    let five_bar = |count: usize, indicators: Value| {
        json!({
            "kind": "sweep",
            "base": { "model": { "type": "five_bar" }, "integrator": { "method": "rk4", "step": 1e-5 },
                      "time": { "transient": 2.0, "duration": 6.0 }, "sampling": { "count": 1000 },
                      "indicators": indicators },
            "axes": [ { "param": "omega_rpm", "from": 100, "to": 400, "count": count } ] })
    };
    let dear = count(five_bar(400, json!({})));
    assert!(
        dear.len() >= 80 && dear.len() <= 400,
        "{} shards",
        dear.len()
    );
    let mut next = 0;
    for shard in &dear {
        assert_eq!((shard.kind, shard.first), (ShardKind::Units, next));
        next += shard.count;
    }
    assert_eq!(next, 400);
    // Lyapunov exponents multiply the work, so the same grid takes more
    // shards of fewer points.
    let dearer = count(five_bar(400, json!({ "lyapunov": { "exponents": 2 } })));
    assert!(dearer.len() > dear.len(), "{} shards", dearer.len());
    // A simulation is one whole shard over its progress units.
    let one = count(json!({ "kind": "simulate", "model": { "type": "logistic" },
                             "time": { "transient": 10, "duration": 50 } }));
    assert_eq!(one.len(), 1);
    assert_eq!(one[0].kind, ShardKind::Whole);
    // The spec's own size wins, and 0 is refused at the field.
    assert_eq!(count(small_sweep(Some(4))).len(), 4);
    let zero = parse(&small_sweep(Some(0)), &unfloored()).expect_err("refused");
    assert_eq!(zero.errors[0].pointer, "/shard_points");
}

/// A spec's `shard_points` is a request: shards of microseconds are given
/// at least `--min-shard-seconds` of work by the model (unless the job is
/// smaller), and no job is cut into more than `--max-shards-per-job`.
#[test]
fn shard_points_is_held_to_the_floor_and_the_cap_of_the_limits() {
    let shards = |spec: &Value, limits: &Limits| {
        let job = parse(spec, limits).expect("valid");
        first_stage(&job)
    };
    // 10,000 logistic points of about 10 us each by the model (60
    // iterations, 50 samples), one per shard asked: at least 0.1 s per
    // shard, so two shards of some 9,800 points, not 10,000 shards.
    let tiny = json!({
        "kind": "sweep", "base": { "model": { "type": "logistic" }, "time": { "transient": 10, "duration": 50 } },
        "axes": [ { "param": "r", "from": 3.0, "to": 4.0, "count": 10000 } ], "shard_points": 1 });
    let floored = shards(&tiny, &Limits::default());
    let Job::Sweep(plan) = parse(&tiny, &Limits::default()).expect("valid") else {
        panic!("a sweep")
    };
    let seconds = estimated_seconds(&plan.points[0].plan);
    assert!(
        floored.len() > 1,
        "a job larger than the floor is still cut"
    );
    let (last, full) = floored.split_last().expect("shards");
    for shard in full {
        assert!(shard.count as f64 * seconds >= 0.1, "{shard:?}");
        assert!((shard.count as f64 - 1.0) * seconds < 0.1, "{shard:?}");
    }
    assert_eq!(last.first + last.count, 10_000);
    // Without the floor, the cap: 1,000 shards of 10 points.
    let capped = shards(&tiny, &unfloored());
    assert_eq!(capped.len(), 1_000);
    assert!(capped.iter().all(|s| s.count == 10), "{:?}", capped[0]);
    let few = Limits {
        max_shards_per_job: 7,
        ..unfloored()
    };
    assert_eq!(shards(&tiny, &few).len(), 7);
    // A job smaller than the floor is one shard; a swarm's generations
    // are held alike, in their first stage and in every next one.
    assert_eq!(shards(&small_sweep(Some(1)), &Limits::default()).len(), 1);
    let swarm = small_swarm(Some(1));
    assert_eq!(shards(&swarm, &unfloored()).len(), 7);
    assert_eq!(shards(&swarm, &Limits::default()).len(), 1);
    let two = Limits {
        max_shards_per_job: 2,
        ..unfloored()
    };
    assert_eq!(shards(&swarm, &two).len(), 2);
}

/// A sweep of a minute's work (the Figure 7 grid) is cut into at least
/// [`MIN_SHARDS`] shards, so that two workers share it nearly evenly, each
/// a whole number of lane sets and none under [`MIN_SHARD_SECONDS`]; a
/// sweep of many times [`MIN_SHARDS`] shards gets shards of
/// [`SHARD_SECONDS`].
#[test]
fn a_short_sweep_is_cut_into_enough_shards_of_whole_lane_sets() {
    let fig7: Value = serde_json::from_str(include_str!(
        "../../../../examples/fig7-five-bar-sweep.json"
    ))
    .expect("example spec");
    let Job::Sweep(plan) = parse(&fig7, &unfloored()).expect("valid") else {
        panic!("a sweep");
    };
    let seconds = estimated_seconds(&plan.points[0].plan);
    let shards = first_stage(&Job::Sweep(plan.clone()));
    assert!(shards.len() >= MIN_SHARDS, "{} shards", shards.len());
    let (last, full) = shards.split_last().expect("shards");
    for shard in full {
        assert_eq!(shard.count as usize % LANES, 0, "{shard:?}");
        assert_eq!(shard.count, full[0].count, "{shard:?}");
        assert!(
            shard.count as f64 * seconds >= MIN_SHARD_SECONDS,
            "{shard:?}"
        );
    }
    assert_eq!(full[0].count as usize % LANE_TASK_UNITS, 0, "{:?}", full[0]);
    assert!(last.count <= full[0].count);
    assert_eq!(last.first + last.count, plan.points.len() as u64);
    // The same points ten times as long: shards of about SHARD_SECONDS.
    let mut long = fig7.clone();
    long["base"]["time"]["duration"] = json!(1000);
    let Job::Sweep(plan) = parse(&long, &unfloored()).expect("valid") else {
        panic!("a sweep");
    };
    let seconds = estimated_seconds(&plan.points[0].plan);
    let shards = first_stage(&Job::Sweep(plan));
    let per_shard = shards[0].count as f64 * seconds;
    assert!(
        per_shard <= SHARD_SECONDS && per_shard > SHARD_SECONDS - LANES as f64 * seconds,
        "{per_shard} s per shard"
    );
}

/// One task per thread on a pool of one (nothing to balance, every task
/// a drain of the lanes), two per thread otherwise; always at least a set
/// of lanes and at most [`LANE_TASK_UNITS`].
#[test]
fn lane_tasks_are_one_per_thread_on_one_thread_and_two_per_thread_on_more() {
    let sizes =
        |threads: usize| in_pool(threads, || [1, 6, 12, 16, 24, 407].map(units_per_lane_task));
    assert_eq!(sizes(1), [LANES, 6, 12, 16, 16, 16]);
    assert_eq!(sizes(2), [LANES, LANES, LANES, LANES, 6, 16]);
    assert_eq!(sizes(3), [LANES, LANES, LANES, LANES, LANES, 16]);
}

/// A checkpoint that sets `stop` once it holds `after` points, and counts
/// the points recorded.
struct StopAfter<'a> {
    units: Units,
    after: usize,
    stop: &'a CancelToken,
}

impl SweepCheckpoint for StopAfter<'_> {
    fn completed(&self) -> Vec<(usize, SweepPoint)> {
        self.units.completed()
    }
    fn record(&self, index: usize, point: &SweepPoint) {
        self.units.put(index, point);
        if self.units.range(0..u64::MAX).len() >= self.after {
            self.stop.cancel();
        }
    }
}

/// The lane batches of a shard checkpoint each point as its lane ends it,
/// not when the batch does: a stop that comes with the second point lets
/// the lanes in flight finish and starts no other point of the batch.
#[test]
fn lane_batches_checkpoint_each_point_as_it_finishes_and_stop_starts_no_more() {
    let spec = small_sweep(Some(14));
    let job = parse(&spec, &unfloored()).expect("valid");
    let Job::Sweep(plan) = &job else {
        panic!("a sweep")
    };
    let stop = CancelToken::new();
    let checkpoint = StopAfter {
        units: Units::default(),
        after: 2,
        stop: &stop,
    };
    let cancel = CancelToken::new();
    let budget = crate::control::StepBudget::new(plan.max_job_steps);
    let batches = Mutex::new(Vec::new());
    let first = in_pool(1, || {
        let batch = crate::study::sweep::points_per_task(plan, 14);
        assert!(batch >= LANES);
        crate::study::sweep::run_points_batched(
            plan,
            0..14,
            &RunContext {
                progress: &NoProgress,
                cancel: &cancel,
                checkpoint: Some(&checkpoint),
            },
            &stop,
            batch,
            &|i, c| crate::study::sweep::evaluate_point(plan, i, c, &budget),
            &|indices, c, batch| {
                batches.lock().expect("lock").push(indices.len());
                crate::study::sweep::evaluate_points(plan, indices, c, &budget, batch)
            },
        )
    });
    assert_eq!(first, Err(JobError::Cancelled));
    assert!(batches.lock().expect("lock")[0] > 1, "{batches:?}");
    let kept = checkpoint.units.range(0..14).len();
    // The second point and the lanes beside it, at most a full set.
    assert!((2..2 + LANES).contains(&kept), "{kept} points kept");
    // The rest, resumed, gives the bytes of the sweep in one piece.
    in_pool(2, || {
        crate::study::sweep::run_points_batched(
            plan,
            0..14,
            &RunContext {
                progress: &NoProgress,
                cancel: &cancel,
                checkpoint: Some(&checkpoint.units),
            },
            &CancelToken::new(),
            crate::study::sweep::points_per_task(plan, 14),
            &|i, c| crate::study::sweep::evaluate_point(plan, i, c, &budget),
            &|indices, c, batch| {
                crate::study::sweep::evaluate_points(plan, indices, c, &budget, batch)
            },
        )
    })
    .expect("resumes");
    let Ok(NextStage::Result(result)) = after_stage(&job, 0, None, &checkpoint.units.range(0..14))
    else {
        panic!("gathers")
    };
    assert!(serde_json::to_vec(&*result).expect("json") == whole(&small_sweep(None), 2));
}

/// A batch that panics keeps the points it finished, and the point that
/// panics is found by computing the unfinished ones alone.
#[test]
fn a_batch_that_panics_keeps_its_finished_points_and_names_the_point() {
    let spec = small_sweep(Some(14));
    let job = parse(&spec, &unfloored()).expect("valid");
    let Job::Sweep(plan) = &job else {
        panic!("a sweep")
    };
    let units = Units::default();
    let cancel = CancelToken::new();
    let budget = crate::control::StepBudget::new(plan.max_job_steps);
    let alone = Mutex::new(Vec::new());
    let outcome = in_pool(1, || {
        crate::study::sweep::run_points_batched(
            plan,
            0..14,
            &RunContext {
                progress: &NoProgress,
                cancel: &cancel,
                checkpoint: Some(&units),
            },
            &CancelToken::new(),
            14,
            &|i, c| {
                alone.lock().expect("lock").push(i);
                assert!(i != 9, "injected failure");
                crate::study::sweep::evaluate_point(plan, i, c, &budget)
            },
            &|indices, c, batch| {
                let Batch { start, finish } = batch;
                let mut finish = |i: usize, point| {
                    assert!(i != 9, "injected failure in the batch");
                    finish(i, point)
                };
                crate::study::sweep::evaluate_points(
                    plan,
                    indices,
                    c,
                    &budget,
                    &mut Batch {
                        start: &mut **start,
                        finish: &mut finish,
                    },
                )
            },
        )
    });
    let Err(JobError::Failed { reason }) = outcome else {
        panic!("{outcome:?}")
    };
    assert!(
        reason.contains("sweep point 9 (F = ") && reason.contains("injected failure"),
        "{reason}"
    );
    let kept: Vec<u64> = units.range(0..14).iter().map(|(i, _)| *i).collect();
    let alone = alone.lock().expect("lock").clone();
    assert!(
        kept.len() >= 6,
        "points finished before the panic: {kept:?}"
    );
    assert!(!kept.contains(&9));
    assert!(alone.contains(&9));
    assert!(
        alone.iter().all(|i| !kept.contains(&(*i as u64))),
        "only unfinished points are computed again: {alone:?} after {kept:?}"
    );
}

/// One attempt's view of the saved units, as a queue gives it to
/// [`run_shard`]: those of its restore range, and the shared store.
struct AttemptUnits<'a> {
    saved: Vec<(i64, String)>,
    store: &'a Units,
}

impl ShardUnits for AttemptUnits<'_> {
    fn restored(&self) -> &[(i64, String)] {
        &self.saved
    }

    fn record(&self, index: usize, data: String) {
        let mut units = self.store.0.lock().expect("lock");
        if !units.iter().any(|(i, _)| *i == index as u64) {
            units.push((index as u64, data));
        }
    }

    fn damaged(&self, index: usize, error: &str) {
        panic!("unit {index} damaged: {error}");
    }
}

/// Counts the units in flight, as a slot does.
#[derive(Default)]
struct InFlight(std::sync::atomic::AtomicI64);

impl UnitLoad for InFlight {
    fn begin(&self) {
        self.0.fetch_add(1, Ordering::SeqCst);
    }

    fn end(&self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

/// Every stage of a job run through nothing but the calls a queue makes:
/// [`first_stage`], then per shard [`units_to_restore`] and [`run_shard`]
/// (last shard first), then [`after_stage`].
fn through_run_shard(spec: &Value, threads: usize) -> Vec<u8> {
    let job = parse(spec, &unfloored()).expect("valid");
    let store = Units::default();
    let load = InFlight::default();
    let cancel = CancelToken::new();
    let mut state: Option<String> = None;
    let mut shards = first_stage(&job);
    let mut stage = 0;
    loop {
        for shard in shards.iter().rev() {
            let range = shard.first as i64..(shard.first + shard.count) as i64;
            let restore = units_to_restore(&job, shard.kind, range, 0);
            let saved = restore
                .map(|r| store.range(r.start as u64..r.end as u64))
                .unwrap_or_default()
                .into_iter()
                .map(|(i, d)| (i as i64, d))
                .collect();
            let units = AttemptUnits {
                saved,
                store: &store,
            };
            let budget = crate::control::StepBudget::new(job_step_limit(&job).unwrap_or(u64::MAX));
            let context = ShardContext {
                executor: &StudyExecutor,
                units: &units,
                load: &load,
                progress: &NoProgress,
                cancel: &cancel,
                stop: &CancelToken::new(),
                budget: &budget,
            };
            let ran = in_pool(threads, || {
                run_shard(&job, shard.kind, shard.range(), state.as_deref(), &context)
            })
            .expect("the shard runs");
            assert_eq!(load.0.load(Ordering::SeqCst), 0, "no unit left in flight");
            if let Some(result) = ran {
                return serde_json::to_vec(&result).expect("json");
            }
        }
        match after_stage(
            &job,
            stage,
            state.as_deref(),
            &store.range(stage_units(&job, stage)),
        )
        .expect("the stage gathers")
        {
            NextStage::Result(result) => return serde_json::to_vec(&*result).expect("json"),
            NextStage::Shards {
                state: next,
                shards: more,
            } => {
                state = Some(next);
                shards = more;
                stage += 1;
            }
        }
    }
}

#[test]
fn a_job_run_shard_by_shard_through_the_queue_calls_is_the_job_in_one_piece() {
    let sweep = small_sweep(Some(3));
    assert_eq!(through_run_shard(&sweep, 2), whole(&sweep, 1), "sweep");
    let swarm = small_swarm(Some(4));
    assert_eq!(through_run_shard(&swarm, 2), whole(&swarm, 1), "swarm");
}

/// A unit run alone leaves the load when it ends, and when it panics.
#[test]
fn a_unit_that_panics_leaves_no_unit_in_flight() {
    let load = InFlight::default();
    assert_eq!(run::counted_one(&load, || load.0.load(Ordering::SeqCst)), 1);
    let panicked = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        run::counted_one(&load, || panic!("a unit panics"))
    }));
    assert!(panicked.is_err());
    assert_eq!(load.0.load(Ordering::SeqCst), 0);
}
