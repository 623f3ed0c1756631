//! Study-level tests: the paper's sweeps, reproducibility across thread
//! counts, cancellation and progress, and field-level validation.

use super::*;
use crate::control::{CancelToken, Progress};
use serde_json::json;
use std::sync::Mutex;
use std::time::{Duration, Instant};

fn run_quietly(spec: &Value) -> JobResult {
    let job = parse(spec, &Limits::default()).expect("valid spec");
    let cancel = CancelToken::new();
    let context = RunContext {
        progress: &crate::control::NoProgress,
        cancel: &cancel,
        checkpoint: None,
    };
    run(&job, context).expect("runs").result
}

fn sweep_l(result: &JobResult) -> (&[f64], Vec<Option<f64>>) {
    let JobResult::Sweep(s) = result else {
        panic!("not a sweep")
    };
    (&s.axes[0].values, s.l.clone())
}

#[test]
fn logistic_sweep_finds_the_period_three_window() {
    let spec = json!({
        "kind": "sweep",
        "base": { "model": { "type": "logistic" }, "time": { "transient": 1000, "duration": 2000 } },
        "axes": [ { "param": "r", "from": 2.8, "to": 4.0, "count": 241 } ]
    });
    let result = run_quietly(&spec);
    let (r, l) = sweep_l(&result);
    assert_eq!(r.len(), 241);
    assert_eq!(r[240], 4.0);
    let mut inside = 0;
    for (r, l) in r.iter().zip(&l) {
        let l = l.expect("every point succeeds");
        if (3.8285..=3.8415).contains(r) {
            inside += 1;
            assert!(l < 1e-3, "L({r}) = {l} inside the period-3 window");
        }
    }
    assert!(inside >= 2, "the grid has points in the window");
    assert!(l[240].expect("r = 4") > 0.3, "L(4.0) = {:?}", l[240]);
}

#[test]
fn duffing_sweep_separates_periodic_from_chaotic_forcing() {
    let spec = json!({
        "kind": "sweep",
        "base": {
            "model": { "type": "duffing" },
            "integrator": { "method": "rk4", "step": std::f64::consts::PI / 50.0 },
            "time": { "transient": 300.0 * 2.0 * std::f64::consts::PI, "duration": 3999.0 * std::f64::consts::PI / 50.0 },
            "sampling": { "every": std::f64::consts::PI / 50.0 }
        },
        "axes": [ { "param": "F", "from": 0.40, "to": 0.60, "count": 41 } ]
    });
    let result = run_quietly(&spec);
    let JobResult::Sweep(s) = &result else {
        panic!()
    };
    assert_eq!(
        s.points[0].uniformity.as_ref().map(|u| u.points),
        Some(4000)
    );
    let (f, l) = sweep_l(&result);
    for (f, l) in f.iter().zip(&l) {
        let l = l.expect("succeeds");
        if (f - 0.465).abs() < 1e-9 {
            // A period-3 orbit whose Floquet multiplier is ~0.995 per
            // forcing period: after 300 periods successive loops still
            // differ by ~1e-5, far above the 1e-9 resolution. Measured
            // L = 1.297e-6 here; scipy's DOP853 at 1e-12 gives 1.310e-6 on
            // the same samples. L = 0 needs a longer transient (3000
            // periods, docs/model.md section 3, and
            // `duffing_suppression_and_enhancement` in worker/tests/paper.rs).
            assert!(
                l < 1e-5,
                "F = {f}: slowly converging period-3 orbit, got {l}"
            );
        } else if *f <= 0.48 + 1e-9 {
            // Exactly 0 for every F but 0.48, a period-9 orbit whose
            // earliest kept loops still differ by a few 1e-9 (one pair just
            // above the resolution: L = 3.7e-18).
            assert!(l <= 1e-15, "F = {f}: periodic motion scores 0, got {l}");
        } else if (0.485 - 1e-9..=0.56 + 1e-9).contains(f) {
            assert!(l > 0.1, "F = {f}: chaotic motion, got L = {l}");
        }
    }
}

fn in_pool<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("pool")
        .install(f)
}

#[test]
fn results_are_byte_identical_on_one_and_two_threads() {
    let sweep = json!({
        "kind": "sweep",
        "base": {
            "model": { "type": "five_bar", "total_length": 0.48, "slider_viscous": 0.1 },
            "time": { "transient": 0.2, "duration": 0.4 },
            "sampling": { "count": 400 }
        },
        "axes": [ { "param": "omega_rpm", "values": [200, 300, 400] },
                  { "param": "l3", "values": [0.06, 0.151] } ],
        "bifurcation": { "observable": "x4_dm", "max_points": 50 }
    });
    let optimize = json!({
        "kind": "optimize",
        "base": {
            "model": { "type": "duffing" },
            "time": { "transient": 100.0, "duration": 100.0 }
        },
        "parameters": [ { "param": "F", "min": 0.3, "max": 0.6 }, { "param": "r", "min": 0.5, "max": 1.5 } ],
        "goal": "maximize",
        "swarm": { "particles": 6, "iterations": 4, "seed": 42 }
    });
    for spec in [sweep, optimize] {
        let one = in_pool(1, || serde_json::to_vec(&run_quietly(&spec)).expect("json"));
        let two = in_pool(2, || serde_json::to_vec(&run_quietly(&spec)).expect("json"));
        assert!(
            one == two,
            "{} differs between 1 and 2 threads",
            spec["kind"]
        );
        assert!(!String::from_utf8_lossy(&one).contains("NaN"));
    }
}

#[test]
fn swarm_best_is_the_best_of_its_evaluations_on_the_five_bar() {
    for goal in ["minimize", "maximize"] {
        let spec = json!({
            "kind": "optimize",
            "base": {
                "model": { "type": "five_bar", "total_length": 0.48 },
                "time": { "transient": 0.3, "duration": 0.6 },
                "sampling": { "count": 600 }
            },
            "parameters": [ { "param": "omega_rpm", "min": 40, "max": 400 },
                            { "param": "l3", "min": 0.01, "max": 0.16 } ],
            "goal": goal,
            "swarm": { "particles": 6, "iterations": 3, "seed": 7 }
        });
        let JobResult::Optimize(result) = run_quietly(&spec) else {
            panic!()
        };
        let values: Vec<f64> = result.evaluations.iter().filter_map(|e| e.l).collect();
        assert_eq!(values.len(), 18, "every evaluation succeeds");
        let extreme = if goal == "minimize" {
            values.iter().copied().fold(f64::INFINITY, f64::min)
        } else {
            values.iter().copied().fold(f64::NEG_INFINITY, f64::max)
        };
        assert_eq!(result.best.l, extreme, "{goal}");
        assert_eq!(result.best.uniformity.l, extreme);
        assert_eq!(result.history.len(), 3);
        assert_eq!(result.history[2].best, Some(extreme));
        assert!(!result.best.portrait.points.is_empty());
        // The recomputed portrait is the one that was scored.
        assert_eq!(
            result.best.portrait.points.len(),
            result.best.uniformity.points
        );
    }
}

struct Recorder(Mutex<Vec<(u64, u64)>>);

impl Progress for Recorder {
    fn report(&self, done: u64, total: u64) {
        self.0.lock().expect("lock").push((done, total));
    }
}

#[test]
fn progress_reaches_its_total_and_never_goes_backwards() {
    let spec = json!({
        "kind": "sweep",
        "base": { "model": { "type": "duffing" }, "time": { "transient": 50.0, "duration": 50.0 } },
        "axes": [ { "param": "F", "from": 0.3, "to": 0.5, "count": 24 } ]
    });
    let job = parse(&spec, &Limits::default()).expect("valid");
    let recorder = Recorder(Mutex::new(Vec::new()));
    let cancel = CancelToken::new();
    run(
        &job,
        RunContext {
            progress: &recorder,
            cancel: &cancel,
            checkpoint: None,
        },
    )
    .expect("runs");
    let reports = recorder.0.into_inner().expect("lock");
    assert_eq!(reports.last(), Some(&(24, 24)));
    for pair in reports.windows(2) {
        assert!(pair[1].0 >= pair[0].0, "progress went back: {pair:?}");
    }
}

#[test]
fn a_running_sweep_stops_promptly_when_cancelled() {
    // Each point is seconds of five-bar RK4: far longer than the test.
    let spec = json!({
        "kind": "sweep",
        "base": {
            "model": { "type": "five_bar" },
            "integrator": { "method": "rk4", "step": 1e-5 },
            "time": { "transient": 10.0, "duration": 10.0 }
        },
        "axes": [ { "param": "omega_rpm", "from": 100, "to": 400, "count": 8 } ]
    });
    let job = parse(&spec, &Limits::default()).expect("valid");
    let cancel = CancelToken::new();
    let canceller = cancel.clone();
    let handle = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(300));
        canceller.cancel();
        Instant::now()
    });
    let outcome = run(
        &job,
        RunContext {
            progress: &crate::control::NoProgress,
            cancel: &cancel,
            checkpoint: None,
        },
    );
    let stopped = Instant::now();
    let cancelled_at = handle.join().expect("thread");
    assert_eq!(outcome.map(|_| ()), Err(JobError::Cancelled));
    let latency = stopped.duration_since(cancelled_at);
    assert!(
        latency < Duration::from_millis(500),
        "stopped {latency:?} after the cancel"
    );
}

/// Parses a spec that must fail and returns the first error's pointer.
fn pointer_of(spec: Value) -> String {
    pointer_with(spec, &Limits::default())
}

fn pointer_with(spec: Value, limits: &Limits) -> String {
    match parse(&spec, limits) {
        Ok(_) => panic!("accepted: {spec}"),
        Err(e) => {
            assert!(!e.errors[0].reason.is_empty());
            e.errors[0].pointer.clone()
        }
    }
}

#[test]
fn validation_errors_name_the_field() {
    let sim = |extra: Value| {
        let mut base = json!({ "kind": "simulate", "model": { "type": "duffing" } });
        for (k, v) in extra.as_object().expect("object") {
            base[k] = v.clone();
        }
        base
    };
    // Unknown kind, model, parameter, observable.
    assert_eq!(pointer_of(json!({ "kind": "bake" })), "/kind");
    assert_eq!(pointer_of(json!({ "model": {} })), "/kind");
    assert_eq!(
        pointer_of(sim(json!({ "model": { "type": "pendulum" } }))),
        "/model/type"
    );
    assert_eq!(
        pointer_of(sim(json!({ "model": { "type": "duffing", "G": 1 } }))),
        "/model/G"
    );
    assert_eq!(
        pointer_of(sim(json!({ "observables": ["t", "z"] }))),
        "/observables/1"
    );
    assert_eq!(
        pointer_of(sim(json!({ "portrait": { "x": "x", "y": "q" } }))),
        "/portrait/y"
    );
    assert_eq!(pointer_of(sim(json!({ "colour": "red" }))), "/colour");
    // Wrong types.
    assert_eq!(
        pointer_of(sim(json!({ "model": { "type": "duffing", "F": "big" } }))),
        "/model/F"
    );
    assert_eq!(
        pointer_of(sim(json!({ "time": { "duration": [1] } }))),
        "/time/duration"
    );
    // Out of range and non-finite values.
    assert_eq!(
        pointer_of(json!({ "kind": "simulate", "model": { "type": "logistic", "r": 4.5 } })),
        "/model/r"
    );
    assert_eq!(
        pointer_of(json!({ "kind": "simulate", "model": { "type": "five_bar", "l3": 0.2 } })),
        "/model/l1"
    );
    assert_eq!(
        pointer_of(json!({ "kind": "simulate", "model": { "type": "five_bar", "m2": -1 } })),
        "/model/m2"
    );
    assert_eq!(
        pointer_of(sim(json!({ "time": { "duration": -1 } }))),
        "/time/duration"
    );
    assert_eq!(
        pointer_of(sim(json!({ "integrator": { "method": "rk4", "step": 0 } }))),
        "/integrator/step"
    );
    assert_eq!(
        pointer_of(sim(json!({ "integrator": { "method": "euler" } }))),
        "/integrator/method"
    );
    assert_eq!(
        pointer_of(sim(json!({ "sampling": { "every": 1, "count": 3 } }))),
        "/sampling"
    );
    // Sweep and swarm fields.
    let sweep = |axes: Value| json!({ "kind": "sweep", "base": { "model": { "type": "five_bar", "total_length": 0.48 } }, "axes": axes });
    assert_eq!(
        pointer_of(sweep(json!([{ "param": "colour", "values": [1] }]))),
        "/axes/0/param"
    );
    assert_eq!(
        pointer_of(sweep(json!([{ "param": "l3", "from": 0.1 }]))),
        "/axes/0"
    );
    assert_eq!(
        pointer_of(sweep(json!([{ "param": "l3", "values": [0.1, 0.19] }]))),
        "/axes/0/values"
    );
    let optimize = |swarm: Value| {
        json!({
        "kind": "optimize", "base": { "model": { "type": "duffing" } },
        "parameters": [ { "param": "F", "min": 0.2, "max": 0.6 } ], "goal": "minimize", "swarm": swarm })
    };
    assert_eq!(pointer_of(optimize(json!({ "c1": 5 }))), "/swarm/c1");
    assert_eq!(
        pointer_of(optimize(json!({ "particles": 0 }))),
        "/swarm/particles"
    );
    let mut bad_goal = optimize(json!({}));
    bad_goal["goal"] = json!("sideways");
    assert_eq!(pointer_of(bad_goal), "/goal");
    // Analyze.
    assert_eq!(
        pointer_of(json!({ "kind": "analyze", "points": [[0, 1], [1]] })),
        "/points/1"
    );
    assert_eq!(
        pointer_of(
            json!({ "kind": "analyze", "series": { "t": [0, 1, 1, 2, 3, 4, 5, 6], "x": [0, 1, 2, 3, 4, 5, 6, 7] } })
        ),
        "/series/t/2"
    );
}

#[test]
fn work_above_the_limits_is_refused_with_the_limit_named() {
    let limits = Limits {
        max_sweep_points: 10,
        max_steps_per_simulation: 1000,
        max_samples: 100,
        max_evaluations: 20,
        ..Limits::default()
    };
    let sweep = json!({ "kind": "sweep", "base": { "model": { "type": "logistic" }, "time": { "duration": 50 } },
                        "axes": [ { "param": "r", "from": 3, "to": 4, "count": 11 } ] });
    assert_eq!(pointer_with(sweep.clone(), &limits), "/axes");
    let err = parse(&sweep, &limits).expect_err("too big");
    assert!(err.errors[0].reason.contains("limit of 10"), "{err}");
    let steps = json!({ "kind": "simulate", "model": { "type": "duffing" },
                        "integrator": { "method": "rk4", "step": 0.01 }, "time": { "duration": 20 }, "sampling": { "count": 50 } });
    assert_eq!(pointer_with(steps, &limits), "/integrator/step");
    let samples =
        json!({ "kind": "simulate", "model": { "type": "logistic" }, "time": { "duration": 500 } });
    assert_eq!(pointer_with(samples, &limits), "/sampling");
    let swarm = json!({ "kind": "optimize", "base": { "model": { "type": "logistic" }, "time": { "duration": 50 } },
                        "parameters": [ { "param": "r", "min": 3, "max": 4 } ], "goal": "maximize",
                        "swarm": { "particles": 5, "iterations": 5 } });
    assert_eq!(pointer_with(swarm, &limits), "/swarm");
}

#[test]
fn a_diverging_point_fails_alone() {
    // Negative damping makes the Duffing oscillator blow up; the sweep
    // records those points as failed and finishes the rest.
    let spec = json!({
        "kind": "sweep",
        "base": { "model": { "type": "duffing", "s": -5.0, "k": 1.0 }, "time": { "transient": 0, "duration": 200.0 },
                  "sampling": { "count": 100 } },
        "axes": [ { "param": "F", "values": [0.0, 0.5] }, { "param": "x0", "values": [0.0, 2.0] } ]
    });
    let JobResult::Sweep(result) = run_quietly(&spec) else {
        panic!()
    };
    assert!(result.failed >= 1, "{:?}", result.l);
    assert!(result.failed < 4);
    for p in &result.points {
        match p.status {
            sweep::PointStatus::Failed => {
                assert!(p.error.as_deref().is_some_and(|e| e.contains("diverged")))
            }
            sweep::PointStatus::Succeeded => assert!(p.uniformity.is_some()),
        }
    }
}

/// The first error of a spec that must be refused.
fn refusal(spec: &Value, limits: &Limits) -> FieldError {
    parse(spec, limits)
        .expect_err("refused")
        .errors
        .into_iter()
        .next()
        .expect("one error")
}

#[test]
fn sizes_are_refused_before_anything_is_laid_out() {
    let limits = Limits::default();
    // 1e10 axis values would be 80 GB; 9e18 overflowed a capacity.
    for count in [10_000_000_000u64, 9_000_000_000_000_000_000, u64::MAX] {
        let spec = json!({ "kind": "sweep", "base": { "model": { "type": "logistic" } },
                           "axes": [ { "param": "r", "from": 2.8, "to": 4, "count": count } ] });
        let started = Instant::now();
        let e = refusal(&spec, &limits);
        assert!(started.elapsed() < Duration::from_secs(1));
        assert_eq!(e.pointer, "/axes");
        assert!(
            e.reason.contains("exceed the limit of 10,000 per sweep"),
            "{}",
            e.reason
        );
    }
    // Three axes whose product overflows u64.
    let axis = |param: &str| json!({ "param": param, "from": 0.1, "to": 0.2, "count": u64::MAX });
    let spec = json!({ "kind": "sweep", "base": { "model": { "type": "duffing" } },
                       "axes": [ axis("F"), axis("w"), axis("r") ] });
    assert_eq!(refusal(&spec, &limits).pointer, "/axes");
    // A sample grid of 9e18 samples.
    let spec = json!({ "kind": "simulate", "model": { "type": "duffing" },
                       "sampling": { "count": 9_000_000_000_000_000_000u64 } });
    let e = refusal(&spec, &limits);
    assert_eq!(e.pointer, "/sampling");
    let spec = json!({ "kind": "simulate", "model": { "type": "duffing" },
                       "time": { "duration": 1e300 }, "sampling": { "every": 1e-300 } });
    assert_eq!(refusal(&spec, &limits).pointer, "/sampling");
}

#[test]
fn maps_count_their_iterations_like_every_other_model() {
    let limits = Limits::default();
    // The issue's day-long logistic run.
    let spec = json!({ "kind": "simulate", "model": { "type": "logistic" },
                       "time": { "transient": 999_999_999_999_999u64, "duration": 2000 },
                       "sampling": { "every": 1 } });
    let e = refusal(&spec, &limits);
    assert_eq!(e.pointer, "/time/transient");
    assert!(
        e.reason.starts_with("1.0e15 iterations per simulation")
            && e.reason.contains("> --max-steps 5e7"),
        "{}",
        e.reason
    );
    // A sweep of affordable points that adds up to too much.
    let spec = json!({ "kind": "sweep",
                       "base": { "model": { "type": "logistic" }, "time": { "transient": 1.0e7, "duration": 1.0e7 },
                                 "sampling": { "count": 1000 } },
                       "axes": [ { "param": "r", "from": 2.8, "to": 4, "count": 10000 } ] });
    let limits = Limits {
        max_job_steps: 10_000_000_000,
        ..Limits::default()
    };
    let e = refusal(&spec, &limits);
    assert_eq!(e.pointer, "/axes");
    assert_eq!(
        e.reason,
        "2.0e7 iterations per point x 10,000 points = 2.0e11 > --max-job-steps 1e10"
    );
}

#[test]
fn step_limits_blame_the_field_that_asked_for_the_steps() {
    let limits = Limits::default();
    let duffing = |time: Value, integrator: Value| {
        json!({ "kind": "simulate", "model": { "type": "duffing" }, "time": time,
                "integrator": integrator, "sampling": { "count": 100 } })
    };
    let rk4 = json!({ "method": "rk4", "step": 0.0628 });
    // A huge duration is the duration's fault, not the step's.
    let e = refusal(&duffing(json!({ "duration": 1e15 }), rk4.clone()), &limits);
    assert_eq!(e.pointer, "/time/duration");
    assert!(!e.reason.contains("inf"), "{}", e.reason);
    assert!(e.reason.len() < 200, "{}", e.reason);
    let e = refusal(
        &duffing(json!({ "transient": 1e15, "duration": 10 }), rk4),
        &limits,
    );
    assert_eq!(e.pointer, "/time/transient");
    // A tiny step is the step's.
    let e = refusal(
        &duffing(
            json!({ "duration": 100 }),
            json!({ "method": "rk4", "step": 1e-9 }),
        ),
        &limits,
    );
    assert_eq!(e.pointer, "/integrator/step");
    // Numbers past f64's range are refused, not printed 300 digits long.
    let e = refusal(
        &duffing(
            json!({ "transient": 1e308, "duration": 1e308 }),
            json!({ "method": "rk4" }),
        ),
        &limits,
    );
    assert_eq!(e.pointer, "/time/duration");
    let e = refusal(
        &duffing(
            json!({ "duration": 1e300 }),
            json!({ "method": "rk4", "step": 1e-300 }),
        ),
        &limits,
    );
    assert!(
        !e.reason.contains("inf") && e.reason.len() < 200,
        "{}",
        e.reason
    );
}

#[test]
fn adaptive_sweeps_stop_at_the_job_budget() {
    // Dormand-Prince steps are not known in advance: the spec is accepted
    // and the job fails once its points together pass the limit.
    let spec = json!({ "kind": "sweep",
                       "base": { "model": { "type": "duffing" }, "integrator": { "method": "dopri5" },
                                 "time": { "duration": 2000 }, "sampling": { "count": 100 } },
                       "axes": [ { "param": "F", "from": 0.3, "to": 0.5, "count": 8 } ] });
    let limits = Limits {
        max_job_steps: 5_000,
        ..Limits::default()
    };
    let job = parse(&spec, &limits).expect("accepted");
    let cancel = CancelToken::new();
    let outcome = run(
        &job,
        RunContext {
            progress: &crate::control::NoProgress,
            cancel: &cancel,
            checkpoint: None,
        },
    );
    match outcome {
        Err(JobError::Failed { reason }) => {
            assert!(reason.contains("--max-job-steps 5000"), "{reason}")
        }
        other => panic!("expected a budget failure, got {other:?}"),
    }
    // The same sweep within its budget runs.
    let job = parse(&spec, &Limits::default()).expect("accepted");
    assert!(
        run(
            &job,
            RunContext {
                progress: &crate::control::NoProgress,
                cancel: &cancel,
                checkpoint: None,
            },
        )
        .is_ok()
    );
}

/// The work model with chaos indicators: a step that carries k tangent
/// vectors counts 1 + k steps, the Henon map counts its iterations like
/// the logistic map, and the series indicators' arithmetic counts too, in
/// a simulation, a sweep and an analysis alike.
#[test]
fn indicators_and_the_new_models_are_counted_in_the_work_model() {
    // 2,000 time units at RK4 h = 0.005: 400,000 steps, 1.6e6 with three
    // tangent vectors, so --max-steps 1e6 admits the first only.
    let lorenz = |indicators: Value| {
        json!({ "kind": "simulate", "model": { "type": "lorenz" },
                "time": { "transient": 0, "duration": 2000 }, "sampling": { "count": 100 },
                "indicators": indicators })
    };
    let limits = Limits {
        max_steps_per_simulation: 1_000_000,
        ..Limits::default()
    };
    assert!(parse(&lorenz(json!({})), &limits).is_ok());
    let e = refusal(&lorenz(json!({ "lyapunov": { "exponents": 3 } })), &limits);
    assert_eq!(e.pointer, "/time/duration");
    assert_eq!(
        e.reason,
        "1.6e6 RK4 steps per simulation ((0 + 2,000) / step 0.005 x 4 (3 Lyapunov tangent vectors)) > --max-steps 1e6"
    );
    // Henon is a map: its iterations are steps.
    let henon = json!({ "kind": "sweep",
                        "base": { "model": { "type": "henon" }, "time": { "transient": 1.0e6, "duration": 1.0e6 },
                                  "sampling": { "count": 100 } },
                        "axes": [ { "param": "a", "from": 1.0, "to": 1.4, "count": 10000 } ] });
    let e = refusal(&henon, &Limits::default());
    assert_eq!(
        (e.pointer.as_str(), e.reason.as_str()),
        (
            "/axes",
            "2.0e6 iterations per point x 10,000 points = 2.0e10 > --max-job-steps 1e10"
        )
    );
    // The 0-1 test on every point of a sweep: 4,000 samples and 1,000
    // frequencies are 2.2e8 operations, 1.4e7 steps a point.
    let zero_one = json!({ "kind": "sweep",
                           "base": { "model": { "type": "logistic" }, "time": { "transient": 0, "duration": 4000 },
                                     "indicators": { "zero_one": { "c_count": 1000 } } },
                           "axes": [ { "param": "r", "from": 3.5, "to": 4, "count": 1000 } ] });
    let e = refusal(&zero_one, &Limits::default());
    assert_eq!(e.pointer, "/axes");
    assert!(
        e.reason.contains("iterations per point x 1,000 points")
            && e.reason.ends_with("> --max-job-steps 1e10"),
        "{}",
        e.reason
    );
    // An analysis whose series indicators alone are too much.
    let series = |n: usize| {
        let t: Vec<f64> = (0..n).map(|i| i as f64 * 0.01).collect();
        let x: Vec<f64> = t.iter().map(|s| s.sin()).collect();
        json!({ "kind": "analyze", "series": { "t": t, "x": x },
                "indicators": { "zero_one": { "c_count": 1000 } } })
    };
    let tight = Limits {
        max_job_steps: 10_000_000,
        ..Limits::default()
    };
    assert!(parse(&series(2_000), &tight).is_ok());
    let e = refusal(&series(20_000), &tight);
    assert_eq!(e.pointer, "/indicators");
    assert!(
        e.reason
            .starts_with("the series indicators on 20,000 samples take")
            && e.reason.ends_with("> --max-job-steps 1e7"),
        "{}",
        e.reason
    );
}

/// What a run charges to a job's budget: each of its steps 1 + k times.
#[test]
fn a_run_with_tangents_charges_its_budget_per_tangent() {
    let spec = json!({ "kind": "simulate", "model": { "type": "lorenz" },
                       "integrator": { "method": "dopri5" },
                       "time": { "transient": 0, "duration": 20 }, "sampling": { "count": 100 },
                       "indicators": { "lyapunov": { "exponents": 2 } } });
    let Job::Simulate(plan) = parse(&spec, &Limits::default()).expect("valid") else {
        panic!("a simulate job")
    };
    let budget = crate::control::StepBudget::new(u64::MAX);
    let simulation = crate::simulate::simulate_within(
        &plan.spec,
        &CancelToken::new(),
        &budget,
        &crate::control::NoProgress,
    )
    .expect("runs");
    assert_eq!(budget.used(), 3 * simulation.diagnostics.stats.steps);
    // And a budget smaller than that stops it.
    let small = crate::control::StepBudget::new(simulation.diagnostics.stats.steps);
    let stopped = crate::simulate::simulate_within(
        &plan.spec,
        &CancelToken::new(),
        &small,
        &crate::control::NoProgress,
    );
    assert!(
        matches!(
            stopped,
            Err(crate::simulate::SimulateError::OverBudget { .. })
        ),
        "{stopped:?}"
    );
}

#[test]
fn echoed_client_text_is_bounded() {
    let long = "k".repeat(100_000);
    let spec = json!({ "kind": "simulate", "model": { "type": long.clone() } });
    let e = refusal(&spec, &Limits::default());
    assert!(e.reason.len() < 300, "{} bytes", e.reason.len());
    let mut spec = json!({ "kind": "simulate", "model": { "type": "duffing" } });
    spec[long.as_str()] = json!(1);
    let e = refusal(&spec, &Limits::default());
    assert!(e.pointer.len() < 100 && e.reason.len() < 1000, "{e:?}");
    assert!(e.pointer.starts_with('/'));
}

// --- the chaos indicators through the job API ------------------------------

#[test]
fn indicator_settings_out_of_range_name_their_field() {
    let sim = |model: &str, indicators: Value| json!({ "kind": "simulate", "model": { "type": model }, "indicators": indicators });
    let cases = [
        // More exponents than the phase space has dimensions.
        (
            sim("lorenz", json!({ "lyapunov": { "exponents": 4 } })),
            "/indicators/lyapunov/exponents",
        ),
        (
            sim("five_bar", json!({ "lyapunov": { "exponents": 3 } })),
            "/indicators/lyapunov/exponents",
        ),
        (
            sim("logistic", json!({ "lyapunov": { "exponents": 2 } })),
            "/indicators/lyapunov/exponents",
        ),
        (
            sim("henon", json!({ "lyapunov": { "exponents": 0 } })),
            "/indicators/lyapunov/exponents",
        ),
        (
            sim("duffing", json!({ "lyapunov": { "renormalise_every": 0 } })),
            "/indicators/lyapunov/renormalise_every",
        ),
        (
            sim("duffing", json!({ "lyapunov": { "exponents": 1.5 } })),
            "/indicators/lyapunov/exponents",
        ),
        // Orders outside 2..=10.
        (
            sim("logistic", json!({ "permutation_entropy": { "order": 1 } })),
            "/indicators/permutation_entropy/order",
        ),
        (
            sim(
                "logistic",
                json!({ "permutation_entropy": { "order": 11 } }),
            ),
            "/indicators/permutation_entropy/order",
        ),
        (
            sim("logistic", json!({ "permutation_entropy": { "delay": 0 } })),
            "/indicators/permutation_entropy/delay",
        ),
        // Unknown observables.
        (
            sim("duffing", json!({ "zero_one": { "observable": "x4" } })),
            "/indicators/zero_one/observable",
        ),
        (
            sim(
                "henon",
                json!({ "permutation_entropy": { "observable": "z" } }),
            ),
            "/indicators/permutation_entropy/observable",
        ),
        (
            sim("duffing", json!({ "zero_one": { "c_count": 0 } })),
            "/indicators/zero_one/c_count",
        ),
        // Unknown indicators and settings.
        (sim("duffing", json!({ "hurst": {} })), "/indicators/hurst"),
        (
            sim("duffing", json!({ "zero_one": { "colour": 1 } })),
            "/indicators/zero_one/colour",
        ),
    ];
    for (spec, pointer) in cases {
        assert_eq!(pointer_of(spec.clone()), pointer, "{spec}");
    }
    // Too short a series: 50 samples for the 0-1 test (at least 100), and
    // 119 windows where order 5 needs 120.
    let short = json!({ "kind": "simulate", "model": { "type": "logistic" },
        "time": { "transient": 10, "duration": 50 }, "indicators": { "zero_one": {} } });
    assert_eq!(pointer_of(short), "/indicators/zero_one");
    let short = json!({ "kind": "simulate", "model": { "type": "logistic" },
        "time": { "transient": 10, "duration": 123 }, "indicators": { "permutation_entropy": {} } });
    assert_eq!(pointer_of(short.clone()), "/indicators/permutation_entropy");
    let err = parse(&short, &Limits::default()).expect_err("short");
    assert!(err.errors[0].reason.contains("120"), "{err}");
    let mut long_enough = short;
    long_enough["time"]["duration"] = json!(124);
    assert!(parse(&long_enough, &Limits::default()).is_ok());
    // An RK4 window shorter than one step has nothing to average.
    let tiny = json!({ "kind": "simulate", "model": { "type": "lorenz" },
        "integrator": { "method": "rk4", "step": 0.01 }, "time": { "transient": 1, "duration": 0.005 },
        "sampling": { "count": 2 }, "indicators": { "lyapunov": {} } });
    assert_eq!(pointer_of(tiny), "/indicators/lyapunov");
    // In a sweep's and a swarm's base the pointer starts at /base.
    let sweep = json!({ "kind": "sweep",
        "base": { "model": { "type": "duffing" }, "indicators": { "lyapunov": { "exponents": 3 } } },
        "axes": [ { "param": "F", "values": [0.4] } ] });
    assert_eq!(pointer_of(sweep), "/base/indicators/lyapunov/exponents");
    // Analyze: only the series-based indicators, on its own columns.
    let series = json!({ "t": (0..200).collect::<Vec<_>>(), "x": (0..200).map(|i| (f64::from(i) * 0.3).sin()).collect::<Vec<_>>() });
    let analyze = |indicators: Value| json!({ "kind": "analyze", "series": series, "indicators": indicators });
    assert_eq!(
        pointer_of(analyze(json!({ "lyapunov": {} }))),
        "/indicators/lyapunov"
    );
    assert_eq!(
        pointer_of(analyze(json!({ "zero_one": { "observable": "y" } }))),
        "/indicators/zero_one/observable"
    );
    assert!(
        parse(
            &analyze(json!({ "zero_one": { "observable": "x_dot" } })),
            &Limits::default()
        )
        .is_ok()
    );
    let points = json!({ "kind": "analyze", "points": [[0, 1], [1, 0], [0.5, 0.5]],
        "indicators": { "zero_one": { "observable": "1" } } });
    assert_eq!(pointer_of(points), "/indicators/zero_one");
    // A swarm may only push an indicator its base computes.
    let swarm = |objective: Value, indicators: Value| {
        json!({ "kind": "optimize", "base": { "model": { "type": "duffing" }, "indicators": indicators },
        "parameters": [ { "param": "F", "min": 0.4, "max": 0.6 } ], "goal": "maximize", "objective": objective })
    };
    assert_eq!(
        pointer_of(swarm(json!({ "indicator": "lyapunov" }), json!({}))),
        "/objective/indicator"
    );
    assert_eq!(
        pointer_of(swarm(json!({ "indicator": "hurst" }), json!({}))),
        "/objective/indicator"
    );
    assert!(
        parse(
            &swarm(
                json!({ "indicator": "lyapunov" }),
                json!({ "lyapunov": {} })
            ),
            &Limits::default()
        )
        .is_ok()
    );
}

#[test]
fn a_simulation_reports_every_indicator_beside_l() {
    let spec = json!({
        "kind": "simulate",
        "model": { "type": "henon" },
        "time": { "transient": 1000, "duration": 20000 },
        "indicators": {
            "lyapunov": { "exponents": 2, "renormalise_every": 1 },
            "zero_one": { "observable": "x", "c_count": 50, "seed": 3 },
            "permutation_entropy": { "observable": "y", "order": 4 }
        }
    });
    let JobResult::Simulate(result) = run_quietly(&spec) else {
        panic!()
    };
    let value = serde_json::to_value(&result).expect("json");
    let i = &value["indicators"];
    let exponents = i["lyapunov"]["exponents"].as_array().expect("list");
    assert_eq!(exponents.len(), 2);
    let (l1, l2) = (
        exponents[0].as_f64().expect("number"),
        exponents[1].as_f64().expect("number"),
    );
    assert!((l1 + l2 - 0.3f64.ln()).abs() < 1e-6);
    assert_eq!(i["lyapunov"]["unit"], "1/iteration");
    let convergence = &i["lyapunov"]["convergence"];
    let times = convergence["t"].as_array().expect("t");
    assert!(times.len() > 100 && times.len() <= 200, "{}", times.len());
    assert_eq!(
        convergence["exponents"][times.len() - 1],
        i["lyapunov"]["exponents"]
    );
    // The Henon map is chaotic: K near 1.
    assert!(i["zero_one"]["K"].as_f64().expect("K") > 0.9, "{i}");
    assert_eq!(i["zero_one"]["samples"], 20000);
    let pe = i["permutation_entropy"]["value"].as_f64().expect("value");
    assert!(pe > 0.3 && pe < 1.0, "{pe}");
    // The indicators' observables are sampled, whether listed or not.
    assert!(result.series.iter().any(|s| s.name == "y"));
    // A spec without indicators has no such field at all.
    let JobResult::Simulate(plain) =
        run_quietly(&json!({ "kind": "simulate", "model": { "type": "henon" } }))
    else {
        panic!()
    };
    assert!(
        serde_json::to_value(&plain)
            .expect("json")
            .get("indicators")
            .is_none()
    );
}

#[test]
fn a_sweep_grids_its_indicators_like_l_and_a_swarm_can_push_one() {
    let sweep = json!({
        "kind": "sweep",
        "base": {
            "model": { "type": "logistic" },
            "time": { "transient": 1000, "duration": 4000 },
            "indicators": { "lyapunov": {}, "zero_one": {}, "permutation_entropy": {} }
        },
        "axes": [ { "param": "r", "values": [3.5, 3.83, 3.9, 4.0] } ]
    });
    let JobResult::Sweep(result) = run_quietly(&sweep) else {
        panic!()
    };
    let grids = result.indicators.as_ref().expect("grids");
    let lyapunov = grids.lyapunov.as_ref().expect("lyapunov");
    let k = grids.zero_one.as_ref().expect("K");
    let pe = grids.permutation_entropy.as_ref().expect("pe");
    assert_eq!((lyapunov.len(), k.len(), pe.len()), (4, 4, 4));
    let largest: Vec<f64> = lyapunov
        .iter()
        .map(|e| e.as_ref().expect("ok")[0])
        .collect();
    // Periodic at 3.5 (period 4) and 3.83 (period 3): negative exponent, K
    // near 0; chaotic at 3.9 and 4: positive, K near 1. L agrees.
    for (i, periodic) in [true, true, false, false].into_iter().enumerate() {
        let (l, kk) = (result.l[i].expect("L"), k[i].expect("K"));
        if periodic {
            assert!(
                largest[i] < 0.0 && kk < 0.1 && l < 1e-3,
                "point {i}: {largest:?} {k:?}"
            );
        } else {
            assert!(
                largest[i] > 0.4 && kk > 0.9 && l > 0.3,
                "point {i}: {largest:?} {k:?}"
            );
        }
    }
    // The points carry the same numbers, without the running estimates.
    for (p, e) in result.points.iter().zip(lyapunov) {
        let l = p
            .indicators
            .as_ref()
            .and_then(|i| i.lyapunov.as_ref())
            .expect("point");
        assert_eq!(Some(&l.exponents), e.as_ref());
        assert!(l.convergence.is_none());
    }
    // The swarm that maximises the largest exponent over r lands in the
    // chaotic band, and its best is the best of its evaluations.
    let swarm = json!({
        "kind": "optimize",
        "base": { "model": { "type": "logistic" }, "time": { "transient": 500, "duration": 2000 },
                  "indicators": { "lyapunov": {} } },
        "parameters": [ { "param": "r", "min": 3.4, "max": 4.0 } ],
        "goal": "maximize",
        "objective": { "indicator": "lyapunov" },
        "swarm": { "particles": 6, "iterations": 4, "seed": 2 }
    });
    let JobResult::Optimize(result) = run_quietly(&swarm) else {
        panic!()
    };
    let values: Vec<f64> = result.evaluations.iter().filter_map(|e| e.value).collect();
    assert_eq!(values.len(), 24);
    let best = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    assert_eq!(result.best.value, Some(best));
    assert_eq!(result.history[3].best, Some(best));
    assert!(best > 0.5, "{best}");
    let json = serde_json::to_value(&result).expect("json");
    assert_eq!(
        json["objective"],
        json!({ "indicator": "lyapunov", "unit": "1/iteration" })
    );
    assert_eq!(
        json["best"]["indicators"]["lyapunov"]["exponents"][0].as_f64(),
        Some(best)
    );
}

#[test]
fn an_analysis_scores_a_measured_series_with_the_series_indicators() {
    let t: Vec<f64> = (0..2000).map(|i| f64::from(i) * 0.05).collect();
    let x: Vec<f64> = t.iter().map(|s| (1.3 * s).sin()).collect();
    let spec = json!({ "kind": "analyze", "series": { "t": t, "x": x },
        "indicators": { "zero_one": { "observable": "x" }, "permutation_entropy": { "observable": "x_dot", "order": 3 } } });
    let JobResult::Analyze(result) = run_quietly(&spec) else {
        panic!()
    };
    let i = result.indicators.expect("indicators");
    // A sine is as regular as it gets.
    assert!(i.zero_one.expect("K").k < 0.1);
    let pe = i.permutation_entropy.expect("pe");
    assert_eq!(pe.observable, "x_dot");
    assert!(pe.value < 0.5, "{pe:?}");
    // Points: a column by its index.
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(4);
    let points: Vec<[f64; 2]> = (0..500)
        .map(|_| {
            [
                rand::Rng::random::<f64>(&mut rng),
                rand::Rng::random::<f64>(&mut rng),
            ]
        })
        .collect();
    let spec = json!({ "kind": "analyze", "points": points,
        "indicators": { "zero_one": { "observable": "1" } } });
    let JobResult::Analyze(result) = run_quietly(&spec) else {
        panic!()
    };
    // Independent noise is no regular motion: K near 1.
    assert!(result.indicators.expect("i").zero_one.expect("K").k > 0.8);
}

#[test]
fn results_with_indicators_are_byte_identical_on_one_and_two_threads() {
    let sweep = json!({
        "kind": "sweep",
        "base": {
            "model": { "type": "duffing" },
            "time": { "transient": 100.0, "duration": 100.0 },
            "indicators": { "lyapunov": { "exponents": 2 }, "zero_one": { "c_count": 20 },
                            "permutation_entropy": { "order": 4 } }
        },
        "axes": [ { "param": "F", "values": [0.40, 0.465, 0.493, 0.52] } ]
    });
    let optimize = json!({
        "kind": "optimize",
        "base": {
            "model": { "type": "five_bar", "total_length": 0.48, "slider_viscous": 0.1 },
            "time": { "transient": 0.1, "duration": 0.2 },
            "sampling": { "count": 200 },
            "indicators": { "lyapunov": { "exponents": 2 } }
        },
        "parameters": [ { "param": "l3", "min": 0.05, "max": 0.15 } ],
        "goal": "maximize",
        "objective": { "indicator": "lyapunov" },
        "swarm": { "particles": 4, "iterations": 2, "seed": 9 }
    });
    for spec in [sweep, optimize] {
        let one = in_pool(1, || serde_json::to_vec(&run_quietly(&spec)).expect("json"));
        let two = in_pool(2, || serde_json::to_vec(&run_quietly(&spec)).expect("json"));
        assert!(
            one == two,
            "{} differs between 1 and 2 threads",
            spec["kind"]
        );
        let text = String::from_utf8_lossy(&one);
        assert!(!text.contains("NaN") && text.contains("\"indicators\""));
    }
}

/// A short five-bar run on RK4 with the given stabilisation, as result
/// bytes. `step: None` leaves the step to the default (the paper's 1e-5).
fn five_bar_rk4_bytes(step: Option<f64>, stabilisation: Value) -> Vec<u8> {
    let mut integrator = json!({ "method": "rk4", "stabilisation": stabilisation });
    if let Some(h) = step {
        integrator["step"] = json!(h);
    }
    let spec = json!({
        "kind": "simulate",
        "model": { "type": "five_bar", "omega_rpm": 1200, "l3": 0.151, "total_length": 0.48 },
        "integrator": integrator,
        "time": { "transient": 0.0, "duration": 0.05 },
        "sampling": { "count": 500 },
        "observables": ["t", "x4", "x4_dot", "torque", "energy"]
    });
    serde_json::to_vec(&run_quietly(&spec)).expect("serialises")
}

#[test]
fn the_paper_preset_is_the_papers_constants_byte_for_byte() {
    for h in [1e-5, 2e-5] {
        let preset = five_bar_rk4_bytes(Some(h), json!({ "type": "baumgarte", "preset": "paper" }));
        // alpha = 1/h and beta = sqrt(1/h) as a user computes and writes them.
        let explicit = five_bar_rk4_bytes(
            Some(h),
            json!({ "type": "baumgarte", "alpha": 1.0 / h, "beta": (1.0 / h).sqrt() }),
        );
        assert!(
            preset == explicit,
            "h = {h}: the preset differs from its constants"
        );
        let projected = five_bar_rk4_bytes(Some(h), json!({ "type": "projection" }));
        assert!(
            preset != projected,
            "h = {h}: the stabilisation was ignored"
        );
    }
    // Without a step the preset follows the default step, the paper's 1e-5.
    let default_step = five_bar_rk4_bytes(None, json!({ "type": "baumgarte", "preset": "paper" }));
    let paper_step = five_bar_rk4_bytes(
        Some(1e-5),
        json!({ "type": "baumgarte", "preset": "paper" }),
    );
    assert!(
        default_step == paper_step,
        "the preset did not follow the default step"
    );
}

#[test]
fn the_paper_preset_is_refused_where_it_has_no_meaning() {
    let with = |integrator: Value| json!({ "kind": "simulate", "model": { "type": "five_bar" }, "integrator": integrator });
    let preset = json!({ "type": "baumgarte", "preset": "paper" });
    // dopri5 has no fixed step for alpha = 1/h to follow.
    assert_eq!(
        pointer_of(with(json!({ "method": "dopri5", "stabilisation": preset }))),
        "/integrator/stabilisation/preset"
    );
    // A preset and constants at once.
    assert_eq!(
        pointer_of(with(json!({ "method": "rk4", "stabilisation":
            { "type": "baumgarte", "preset": "paper", "beta": 1.0 } }))),
        "/integrator/stabilisation/beta"
    );
    // Constants missing, or a preset that does not exist.
    assert_eq!(
        pointer_of(with(
            json!({ "method": "rk4", "stabilisation": { "type": "baumgarte", "alpha": 1.0 } })
        )),
        "/integrator/stabilisation/beta"
    );
    assert_eq!(
        pointer_of(with(
            json!({ "method": "rk4", "stabilisation": { "type": "baumgarte", "preset": "stiff" } })
        )),
        "/integrator/stabilisation/preset"
    );
    assert_eq!(
        pointer_of(with(
            json!({ "method": "rk4", "stabilisation": { "type": "baumgarte", "alpha": -1.0, "beta": 1.0 } })
        )),
        "/integrator/stabilisation/alpha"
    );
}

/// The five-bar's resolved parameters as numbers, for comparisons that
/// allow for the rounding of l2 = total_length - l3.
fn five_bar_numbers(model: &crate::simulate::Model) -> Vec<f64> {
    let crate::simulate::Model::FiveBar(m) = model else {
        panic!("not a five-bar")
    };
    let p = m.params();
    vec![
        p.l1,
        p.l2,
        p.l3,
        p.m1,
        p.m2,
        p.m3,
        p.m4,
        p.j1,
        p.j2,
        p.j3,
        p.omega_rpm,
        p.torque2,
        p.torque3,
        p.slider_viscous,
        p.slider_coulomb,
        p.coulomb_velocity,
        p.joint_viscous,
    ]
}

#[test]
fn every_listed_default_is_the_default_the_model_uses() {
    use crate::model::{Duffing, FiveBarConfig, FiveBarParams, Henon, Logistic, Lorenz};
    let table = FiveBarParams::TABLE_1;
    for model_type in ModelType::ALL {
        let base = json!({ "model": { "type": model_type.name() } });
        let plain = spec::parse_simulation(&base, "", &Limits::default()).expect("defaults run");
        for info in model_type.parameters() {
            // Derived defaults: what the Table 1 geometry gives.
            let value = info.default.unwrap_or_else(|| match info.name {
                "m1" => table.m1,
                "m2" => table.m2,
                "m3" => table.m3,
                "j1" => table.j1,
                "j2" => table.j2,
                "j3" => table.j3,
                "total_length" => table.l2 + table.l3,
                other => panic!("{other} has no default and no rule for one"),
            });
            let mut given = base.clone();
            given["model"][info.name] = json!(value);
            let explicit = spec::parse_simulation(&given, "", &Limits::default())
                .unwrap_or_else(|e| panic!("{} = {value}: {e}", info.name));
            if model_type == ModelType::FiveBar {
                let (a, b) = (
                    five_bar_numbers(&plain.spec.model),
                    five_bar_numbers(&explicit.spec.model),
                );
                for (x, y) in a.iter().zip(&b) {
                    assert!(
                        (x - y).abs() <= 1e-15 * x.abs(),
                        "five_bar {} = {value}: {a:?} != {b:?}",
                        info.name
                    );
                }
            } else {
                assert_eq!(
                    plain.spec.model,
                    explicit.spec.model,
                    "{} {}",
                    model_type.name(),
                    info.name
                );
            }
        }
    }
    // The listed names are exactly the fields a job may give, and the
    // serialised defaults of the small models are the listed ones.
    let names = |list: &[crate::model::ParameterInfo]| -> Vec<String> {
        let mut v: Vec<String> = list.iter().map(|p| p.name.to_string()).collect();
        v.sort();
        v
    };
    let keys = |value: Value| -> Vec<String> {
        let mut v: Vec<String> = value.as_object().expect("object").keys().cloned().collect();
        v.sort();
        v
    };
    let config = serde_json::to_value(FiveBarConfig::default()).expect("serialises");
    assert_eq!(keys(config), names(FiveBarConfig::PARAMETERS));
    for (list, defaults) in [
        (
            Duffing::PARAMETERS,
            serde_json::to_value(Duffing::default()).expect("json"),
        ),
        (
            Logistic::PARAMETERS,
            serde_json::to_value(Logistic::default()).expect("json"),
        ),
        (
            Henon::PARAMETERS,
            serde_json::to_value(Henon::default()).expect("json"),
        ),
        (
            Lorenz::PARAMETERS,
            serde_json::to_value(Lorenz::default()).expect("json"),
        ),
    ] {
        assert_eq!(keys(defaults.clone()), names(list));
        for info in list {
            assert_eq!(defaults[info.name].as_f64(), info.default, "{}", info.name);
        }
    }
}

/// A five-bar RK4 sweep runs its points in SIMD lanes, batched per rayon
/// task: its bytes are the same on any thread count and are those of
/// every point computed alone on the scalar path.
#[test]
fn a_sweep_in_lanes_is_its_points_alone_on_any_thread_count() {
    sweep_in_lanes_is_its_points_alone(&json!({
        "kind": "sweep",
        "base": {
            "model": { "type": "five_bar", "total_length": 0.48, "slider_viscous": 0.2 },
            "integrator": {
                "method": "rk4", "step": 1e-4,
                "stabilisation": { "type": "baumgarte", "preset": "paper" }
            },
            "time": { "transient": 0.01, "duration": 0.03 },
            "sampling": { "count": 50 }
        },
        "axes": [ { "param": "omega_rpm", "values": [100, 300, 600, 1200] },
                  { "param": "l3", "from": 0.1, "to": 0.165, "count": 5 } ],
        "bifurcation": { "observable": "torque", "max_points": 20 }
    }));
}

/// The same with Dormand-Prince lanes and the five-bar's default
/// projection, over the paper's Figure 7 ranges (whose points take very
/// different numbers of steps, so lanes refill at different times).
#[test]
fn a_dopri_sweep_in_lanes_is_its_points_alone_on_any_thread_count() {
    sweep_in_lanes_is_its_points_alone(&json!({
        "kind": "sweep",
        "base": {
            "model": { "type": "five_bar", "total_length": 0.48 },
            "integrator": { "method": "dopri5", "rtol": 1e-9, "atol": 1e-9 },
            "time": { "transient": 0.02, "duration": 0.05 },
            "sampling": { "count": 40 },
            "portrait": { "x": "x4_dm", "y": "x4_dot" }
        },
        "axes": [ { "param": "omega_rpm", "from": 40, "to": 400, "count": 4 },
                  { "param": "l3", "from": 0.01, "to": 0.16, "count": 5 } ]
    }));
}

/// The same for the other models' sweeps: Duffing and Lorenz in RK4
/// lanes (the softening springs, s = -5, escape), both maps iterated in
/// lanes (the Henon points from x0 = 2 escape to infinity).
#[test]
fn sweeps_of_every_model_in_lanes_are_their_points_alone() {
    let duffing = json!({
        "kind": "sweep",
        "base": { "model": { "type": "duffing" }, "integrator": { "method": "rk4", "step": 0.02 },
                  "time": { "transient": 20, "duration": 60 }, "sampling": { "count": 200 } },
        "axes": [ { "param": "F", "from": 0.2, "to": 0.6, "count": 9 },
                  { "param": "s", "values": [5.0, 1.0, -5.0] } ]
    });
    let lorenz = json!({
        "kind": "sweep",
        "base": { "model": { "type": "lorenz" }, "integrator": { "method": "rk4", "step": 0.005 },
                  "time": { "transient": 2, "duration": 8 }, "sampling": { "count": 300 },
                  "portrait": { "x": "x", "y": "z" } },
        "axes": [ { "param": "rho", "from": 10, "to": 40, "count": 13 } ]
    });
    let logistic = json!({
        "kind": "sweep",
        "base": { "model": { "type": "logistic" }, "time": { "transient": 1000, "duration": 70000 },
                  "sampling": { "count": 500 } },
        "axes": [ { "param": "r", "from": 2.8, "to": 4.0, "count": 23 } ]
    });
    let henon = json!({
        "kind": "sweep",
        "base": { "model": { "type": "henon" }, "time": { "transient": 100, "duration": 3000 },
                  "sampling": { "count": 300 } },
        "axes": [ { "param": "a", "from": 1.0, "to": 1.6, "count": 7 },
                  { "param": "x0", "values": [0.0, 0.5, 2.0] } ]
    });
    for spec in [duffing, lorenz, logistic, henon] {
        sweep_in_lanes_is_its_points_alone(&spec);
    }
}

/// A sweep whose points run in lanes gives, on 1, 2 and 3 threads (so in
/// other batches and lanes), the bytes of every point computed alone on
/// the scalar path.
fn sweep_in_lanes_is_its_points_alone(spec: &Value) {
    let job = parse(spec, &Limits::default()).expect("valid spec");
    let Job::Sweep(plan) = &job else {
        panic!("not a sweep")
    };
    assert!(crate::simulate::lanes::runs_in_lanes(
        &plan.points[0].plan.spec
    ));
    let cancel = CancelToken::new();
    let budget = crate::control::StepBudget::unlimited();
    let alone: Vec<sweep::SweepPoint> = (0..plan.points.len())
        .map(|i| sweep::evaluate_point(plan, i, &cancel, &budget).expect("point"))
        .collect();
    let alone = serde_json::to_vec(&JobResult::Sweep(sweep::assemble(plan, alone))).expect("json");
    for threads in [1, 2, 3] {
        let bytes = in_pool(threads, || {
            assert!(
                sweep::points_per_task(plan, plan.points.len()) >= crate::simulate::lanes::LANES
            );
            serde_json::to_vec(&run_quietly(spec)).expect("json")
        });
        assert!(
            bytes == alone,
            "{threads} thread(s): lanes differ from the points alone: {spec}"
        );
    }
}

/// A five-bar RK4 swarm evaluates each generation's particles in lanes:
/// its bytes are the same on any thread count (the batches differ), and
/// every evaluation's L is the one its position gives alone.
#[test]
fn a_swarm_in_lanes_is_its_evaluations_alone() {
    let spec = json!({
        "kind": "optimize",
        "base": {
            "model": { "type": "five_bar", "total_length": 0.48 },
            "integrator": { "method": "rk4", "step": 1e-4, "stabilisation": { "type": "none" } },
            "time": { "transient": 0.01, "duration": 0.03 },
            "sampling": { "count": 60 }
        },
        "parameters": [ { "param": "omega_rpm", "min": 40, "max": 1200 },
                        { "param": "l3", "min": 0.1, "max": 0.165 } ],
        "goal": "maximize",
        "swarm": { "particles": 10, "iterations": 2, "seed": 14 }
    });
    let job = parse(&spec, &Limits::default()).expect("valid spec");
    let Job::Optimize(plan) = &job else {
        panic!("not a swarm")
    };
    assert!(plan.particles_per_task(plan.swarm.particles) >= crate::simulate::lanes::LANES);
    let one = in_pool(1, || run_quietly(&spec));
    let three = in_pool(3, || run_quietly(&spec));
    let bytes = |r: &JobResult| serde_json::to_vec(r).expect("json");
    assert!(
        bytes(&one) == bytes(&three),
        "the swarm differs between 1 and 3 threads"
    );
    let JobResult::Optimize(result) = &one else {
        panic!("not a swarm")
    };
    let cancel = CancelToken::new();
    let budget = crate::control::StepBudget::unlimited();
    assert_eq!(result.evaluations.len(), 20);
    for evaluation in &result.evaluations {
        let alone = plan
            .objective(&evaluation.params, &cancel, &budget)
            .expect("runs");
        assert_eq!(evaluation.l.map(f64::to_bits), Some(alone.1.0.l.to_bits()));
    }
}
