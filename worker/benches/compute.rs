//! Benchmarks of the compute core: five-bar RK4 stepping, and Dormand-Prince
//! against RK4 at equal accuracy.
//!
//! `cargo bench -p chaoslab-worker --bench compute`

use chaoslab_worker::control::{CancelToken, NoProgress};
use chaoslab_worker::integrate::{Dopri5Options, Method, Solver};
use chaoslab_worker::model::five_bar::state;
use chaoslab_worker::model::{FiveBar, FiveBarParams, Stabilisation};
use chaoslab_worker::simulate::{SampleGrid, Sampling, TimeWindow, drive};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use std::hint::black_box;

fn five_bar_rk4(c: &mut Criterion) {
    let mut group = c.benchmark_group("five_bar_rk4");
    const STEPS: u64 = 10_000;
    group.throughput(Throughput::Elements(STEPS));
    for (name, stabilisation) in [
        ("none", Stabilisation::None),
        ("paper_baumgarte", Stabilisation::paper(1e-5)),
        ("projection", Stabilisation::Projection),
    ] {
        let m = FiveBar::new(FiveBarParams {
            stabilisation,
            ..FiveBarParams::default()
        })
        .expect("table 1");
        group.bench_function(name, |b| {
            b.iter(|| {
                let mut s = Solver::new(&m, Method::Rk4 { step: 1e-5 }, 0.0, m.initial_state())
                    .expect("start");
                for _ in 0..STEPS {
                    s.step(&m).expect("step");
                }
                black_box(s.y()[3])
            })
        });
    }
    group.finish();
}

/// x4 every millisecond over the first 0.5 s at 300 r/min.
fn x4_series(method: Method) -> (Vec<f64>, u64) {
    let m = FiveBar::new(FiveBarParams::default()).expect("table 1");
    let grid = SampleGrid::new(
        &TimeWindow {
            transient: 0.0,
            duration: 0.5,
        },
        &Sampling::Every(0.001),
        None,
    )
    .expect("grid");
    let mut x4 = Vec::with_capacity(501);
    let (stats, _) = drive(
        &m,
        method,
        m.initial_state(),
        0.5,
        &grid,
        &CancelToken::new(),
        &NoProgress,
        |_, _| {},
        |_, y| {
            x4.push(y[state::X4]);
            Ok(())
        },
    )
    .expect("run");
    (x4, stats.rhs_evaluations)
}

fn dopri(tol: f64) -> Method {
    Method::Dopri5(Dopri5Options {
        rtol: tol,
        atol: tol,
        ..Dopri5Options::default()
    })
}

fn equal_accuracy(c: &mut Criterion) {
    // The reference: Dormand-Prince at 1e-14, tighter than any contender.
    let (reference, _) = x4_series(dopri(1e-14));
    let error = |x: &[f64]| {
        x.iter()
            .zip(&reference)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max)
    };
    // Pairs of settings at matched accuracy: RK4's error falls as h^4,
    // Dormand-Prince's with its tolerance.
    let rk4_steps = [1e-4, 3e-5, 1e-5];
    let tolerances = [1e-9, 1e-11, 1e-13];
    for h in rk4_steps {
        let (x, evals) = x4_series(Method::Rk4 { step: h });
        eprintln!(
            "rk4 h={h:e}: max |x4 - ref| = {:.2e} m, {evals} evaluations",
            error(&x)
        );
    }
    for tol in tolerances {
        let (x, evals) = x4_series(dopri(tol));
        eprintln!(
            "dopri5 tol={tol:e}: max |x4 - ref| = {:.2e} m, {evals} evaluations",
            error(&x)
        );
    }
    let mut group = c.benchmark_group("five_bar_0.5s_300rpm");
    group.sample_size(10);
    for h in rk4_steps {
        group.bench_function(format!("rk4_h{h:e}"), |b| {
            b.iter(|| black_box(x4_series(Method::Rk4 { step: h })))
        });
    }
    for tol in tolerances {
        group.bench_function(format!("dopri5_tol{tol:e}"), |b| {
            b.iter(|| black_box(x4_series(dopri(tol))))
        });
    }
    group.finish();
}

criterion_group!(benches, five_bar_rk4, equal_accuracy);
criterion_main!(benches);
