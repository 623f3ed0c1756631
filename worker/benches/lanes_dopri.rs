//! The Figure 7-sized sweep of `benches/sweep_scaling.rs` (407 five-bar
//! points, Dormand-Prince 1e-9 with the default projection, 0.5 s
//! transient, 1 s sampled at 2000 points, each scored by L) on one thread,
//! twice side by side: on the scalar path (every point evaluated alone,
//! one after another, as the server's shard path does) and as the sweep
//! job runs it (the points in Dormand-Prince lanes,
//! `integrate::lanes_dopri`). The bench asserts that both give the same
//! result bytes.
//!
//! Each run is seconds of work and the machine may be shared, so this is
//! a plain timed run: the two take turns, round after round, and the
//! fastest of each is compared, so that a burst of load hits them alike.
//!
//! `cargo bench -p chaoslab-worker --bench lanes_dopri`; with
//! `CHAOSLAB_BENCH_ONLY=scalar` (or `lanes`) the binary runs one half
//! alone, for a profiler.

use chaoslab_worker::control::{CancelToken, NoProgress, StepBudget};
use chaoslab_worker::study::{Job, JobResult, Limits, RunContext, parse, run, sweep};
use std::time::Instant;

#[path = "common/fig7.rs"]
mod fig7;

/// Rounds unless `CHAOSLAB_BENCH_ROUNDS` says otherwise (more, on a busy
/// machine).
const ROUNDS: usize = 2;

fn main() {
    let spec = fig7::sized_sweep();
    let job = parse(&spec, &Limits::default()).expect("valid");
    let Job::Sweep(plan) = &job else {
        panic!("not a sweep")
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    let cancel = CancelToken::new();
    let scalar = || {
        let budget = StepBudget::unlimited();
        let points = (0..plan.points.len())
            .map(|i| sweep::evaluate_point(plan, i, &cancel, &budget).expect("point"))
            .collect();
        serde_json::to_vec(&JobResult::Sweep(sweep::assemble(plan, points))).expect("json")
    };
    let lanes = || {
        let context = RunContext {
            progress: &NoProgress,
            cancel: &cancel,
            checkpoint: None,
        };
        let out = run(&job, context).expect("sweep");
        serde_json::to_vec(&out.result).expect("json")
    };
    let only = std::env::var("CHAOSLAB_BENCH_ONLY").ok();
    let rounds = std::env::var("CHAOSLAB_BENCH_ROUNDS")
        .ok()
        .and_then(|r| r.parse().ok())
        .unwrap_or(ROUNDS);
    let mut best = [f64::INFINITY; 2];
    let mut bytes: [Vec<u8>; 2] = [Vec::new(), Vec::new()];
    for round in 1..=rounds {
        for (which, name) in ["scalar path, point after point", "Dormand-Prince lanes"]
            .into_iter()
            .enumerate()
        {
            if only
                .as_deref()
                .is_some_and(|o| o != ["scalar", "lanes"][which])
            {
                continue;
            }
            let started = Instant::now();
            let out = pool.install(|| if which == 0 { scalar() } else { lanes() });
            let seconds = started.elapsed().as_secs_f64();
            println!("round {round}: {name}, 1 thread: {seconds:.2} s");
            best[which] = best[which].min(seconds);
            bytes[which] = out;
        }
        if only.is_none() {
            assert!(bytes[0] == bytes[1], "lanes differ from the scalar path");
        }
    }
    println!(
        "fig7-sized sweep (407 points), 1 thread, best of {rounds}: scalar {:.2} s, lanes {:.2} s: \
         {:.2}x (identical result bytes)",
        best[0],
        best[1],
        best[0] / best[1]
    );
}
