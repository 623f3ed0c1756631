//! The cost of Lyapunov exponents beside the trajectory: the Lorenz system,
//! RK4 with h = 0.005 over 2,000 time units (400,000 steps), plain and with
//! the full spectrum of 3 exponents (the variational equations on 9 more
//! components), measured side by side in one process; and the same for the
//! five-bar (2 exponents) and for a whole simulate job with its samples.
//!
//! `cargo bench -p chaoslab-worker --bench lyapunov`
//!
//! On a shared machine, count instructions instead: with
//! `CHAOSLAB_BENCH_ONCE=<case>` the binary runs one case once and exits,
//! for `valgrind --tool=callgrind`:
//!
//! ```sh
//! bin=$(ls -t target/release/deps/lyapunov-* | grep -v '\.d$' | head -1)
//! for case in lorenz_plain lorenz_lyapunov3; do
//!   CHAOSLAB_BENCH_ONCE=$case valgrind --tool=callgrind \
//!     --callgrind-out-file=/tmp/cg.$case "$bin" 2>&1 | grep 'refs'
//! done
//! ```
//!
//! and with `CHAOSLAB_BENCH_AB=<rounds>` it times the plain and the
//! spectrum runs alternately, round after round, and prints the median of
//! the per-round ratios: a load that drifts during the measurement then
//! weighs on both sides alike.

use chaoslab_worker::control::{CancelToken, NoProgress, StepBudget};
use chaoslab_worker::integrate::Method;
use chaoslab_worker::metric::zero_one::{frequencies, zero_one_test};
use chaoslab_worker::model::{FiveBar, FiveBarParams, Lorenz};
use chaoslab_worker::simulate::{
    LyapunovSpec, Model, SampleGrid, Sampling, SimulationSpec, TimeWindow, integrate,
    simulate_simple,
};
use criterion::{Criterion, criterion_group};
use std::hint::black_box;

const STEP: f64 = 0.005;
const DURATION: f64 = 2000.0;

fn lorenz_spec(exponents: Option<usize>, sampling: Sampling) -> SimulationSpec {
    SimulationSpec {
        model: Model::Lorenz(Lorenz::default()),
        method: Method::Rk4 { step: STEP },
        window: TimeWindow {
            transient: 0.0,
            duration: DURATION,
        },
        sampling,
        observables: vec!["t".into(), "x".into(), "y".into(), "z".into()],
        lyapunov: exponents.map(|k| LyapunovSpec {
            exponents: k,
            renormalise_every: 10,
        }),
    }
}

/// The integration alone: 400,000 RK4 steps, one sample at the end.
fn lorenz_trajectory(exponents: Option<usize>) -> f64 {
    let spec = lorenz_spec(exponents, Sampling::Count(1));
    let grid = SampleGrid::new(&spec.window, &spec.sampling, None).expect("grid");
    let lorenz = Lorenz::default();
    let (cancel, y0) = (CancelToken::new(), lorenz.initial_state());
    let run = match exponents {
        Some(1) => integrate::<3, 6, _>(
            &lorenz,
            &spec,
            y0,
            &grid,
            &cancel,
            &StepBudget::unlimited(),
            &NoProgress,
            |_, _| {},
            |_, _| Ok(()),
        ),
        _ => integrate::<3, 12, _>(
            &lorenz,
            &spec,
            y0,
            &grid,
            &cancel,
            &StepBudget::unlimited(),
            &NoProgress,
            |_, _| {},
            |_, _| Ok(()),
        ),
    }
    .expect("runs");
    run.y[0] + run.lyapunov.map_or(0.0, |l| l.exponents[0])
}

/// The five-bar at 300 r/min over 0.1 s (10,000 RK4 steps of 1e-5 s).
fn five_bar(exponents: Option<usize>) -> f64 {
    let mechanism = FiveBar::new(FiveBarParams::default()).expect("table 1");
    let spec = SimulationSpec {
        model: Model::FiveBar(mechanism.clone()),
        method: Method::Rk4 { step: 1e-5 },
        window: TimeWindow {
            transient: 0.0,
            duration: 0.1,
        },
        sampling: Sampling::Count(1),
        observables: vec!["t".into()],
        lyapunov: exponents.map(|k| LyapunovSpec {
            exponents: k,
            renormalise_every: 10,
        }),
    };
    let grid = SampleGrid::new(&spec.window, &spec.sampling, None).expect("grid");
    let run = integrate::<12, 28, _>(
        &mechanism,
        &spec,
        mechanism.initial_state(),
        &grid,
        &CancelToken::new(),
        &StepBudget::unlimited(),
        &NoProgress,
        |_, _| {},
        |_, _| Ok(()),
    )
    .expect("runs");
    run.y[3] + run.lyapunov.map_or(0.0, |l| l.exponents[0])
}

/// A whole simulation as a job runs it: 4000 samples of t, x, y, z.
fn lorenz_job(exponents: Option<usize>) -> usize {
    let spec = lorenz_spec(exponents, Sampling::Count(4000));
    simulate_simple(&spec).expect("runs").series[1].values.len()
}

/// The 0-1 test of 4000 samples at the default 100 frequencies.
fn zero_one_4000() -> f64 {
    let mut x = 0.1;
    let series: Vec<f64> = (0..4000)
        .map(|_| {
            x = 3.9 * x * (1.0 - x);
            x
        })
        .collect();
    zero_one_test(&series, &frequencies(100, 0)).k
}

fn run_once(case: &str) {
    match case {
        "lorenz_plain" => drop(black_box(lorenz_trajectory(None))),
        "lorenz_lyapunov1" => drop(black_box(lorenz_trajectory(Some(1)))),
        "lorenz_lyapunov3" => drop(black_box(lorenz_trajectory(Some(3)))),
        "lorenz_job_plain" => drop(black_box(lorenz_job(None))),
        "lorenz_job_lyapunov3" => drop(black_box(lorenz_job(Some(3)))),
        "five_bar_plain" => drop(black_box(five_bar(None))),
        "five_bar_lyapunov2" => drop(black_box(five_bar(Some(2)))),
        "zero_one_4000" => drop(black_box(zero_one_4000())),
        "none" => {}
        other => {
            eprintln!("unknown case `{other}`");
            std::process::exit(2);
        }
    }
}

fn lorenz(c: &mut Criterion) {
    let mut group = c.benchmark_group("lorenz_rk4_h0.005_2000");
    group.sample_size(20);
    group.bench_function("plain", |b| b.iter(|| black_box(lorenz_trajectory(None))));
    group.bench_function("lyapunov1", |b| {
        b.iter(|| black_box(lorenz_trajectory(Some(1))))
    });
    group.bench_function("lyapunov3", |b| {
        b.iter(|| black_box(lorenz_trajectory(Some(3))))
    });
    group.bench_function("job_plain", |b| b.iter(|| black_box(lorenz_job(None))));
    group.bench_function("job_lyapunov3", |b| {
        b.iter(|| black_box(lorenz_job(Some(3))))
    });
    group.finish();
    c.bench_function("zero_one_4000_samples_100_frequencies", |b| {
        b.iter(|| black_box(zero_one_4000()))
    });
    let mut group = c.benchmark_group("five_bar_rk4_1e-5_0.1s");
    group.sample_size(20);
    group.bench_function("plain", |b| b.iter(|| black_box(five_bar(None))));
    group.bench_function("lyapunov2", |b| b.iter(|| black_box(five_bar(Some(2)))));
    group.finish();
}

criterion_group!(benches, lorenz);

/// A comparison: its name, the plain run and the run with exponents.
type Pair = (&'static str, fn() -> f64, fn() -> f64);

/// Alternating timings of each pair (plain, with exponents); the median
/// of the per-round ratios.
fn alternate(rounds: usize) {
    let pairs: [Pair; 3] = [
        (
            "lorenz, 3 exponents / trajectory",
            || lorenz_trajectory(None),
            || lorenz_trajectory(Some(3)),
        ),
        (
            "lorenz job, 3 exponents / plain job",
            || lorenz_job(None) as f64,
            || lorenz_job(Some(3)) as f64,
        ),
        (
            "five-bar, 2 exponents / trajectory",
            || five_bar(None),
            || five_bar(Some(2)),
        ),
    ];
    for (name, plain, spectrum) in pairs {
        let time = |f: fn() -> f64| {
            let started = std::time::Instant::now();
            black_box(f());
            started.elapsed().as_secs_f64()
        };
        let (mut ratios, mut plains, mut spectra) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..rounds {
            let (a, b) = (time(plain), time(spectrum));
            ratios.push(b / a);
            plains.push(a);
            spectra.push(b);
        }
        let median = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        println!(
            "{name}: median ratio {:.2} (min {:.2}, max {:.2}); median {:.1} ms vs {:.1} ms over {rounds} rounds",
            median(&mut ratios),
            ratios[0],
            ratios[ratios.len() - 1],
            median(&mut plains) * 1e3,
            median(&mut spectra) * 1e3,
        );
    }
}

fn main() {
    if let Ok(case) = std::env::var("CHAOSLAB_BENCH_ONCE") {
        run_once(&case);
        return;
    }
    if let Some(rounds) = std::env::var("CHAOSLAB_BENCH_AB")
        .ok()
        .and_then(|r| r.parse().ok())
    {
        alternate(rounds);
        return;
    }
    benches();
    Criterion::default().configure_from_args().final_summary();
}
