//! Benchmarks of the uniformity L: i.i.d. uniform points in the plane from
//! 10^4 to 10^7 (the growth per decade shows whether the search stays
//! O(k log k) once the data leave the caches), 10^6 points of the Henon
//! attractor (fractal and curve-like, the case the data-sized grid is built
//! for), and a converged period-2 orbit (10^6 points in two clusters of
//! round-off size, which must not go quadratic). Sample sizes are small so
//! the whole file runs in about two minutes.
//!
//! `cargo bench -p chaoslab-worker --bench uniformity`

use std::hint::black_box;
use std::time::Duration;

use chaoslab_worker::metric::uniformity::{PointSet, UniformityOptions, uniformity};
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn uniform_2d(k: usize) -> PointSet {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    PointSet::new(2, (0..2 * k).map(|_| rng.random::<f64>()).collect()).expect("finite")
}

/// The Henon map, a = 1.4, b = 0.3, after a transient of 1000 iterates.
fn henon(k: usize) -> PointSet {
    let (mut x, mut y) = (0.1, 0.1);
    let mut coords = Vec::with_capacity(2 * k);
    for step in 0..k + 1000 {
        (x, y) = (1.0 - 1.4 * x * x + y, 0.3 * x);
        if step >= 1000 {
            coords.extend([x, y]);
        }
    }
    PointSet::new(2, coords).expect("a bounded orbit")
}

/// Two points visited alternately, with relative round-off of 1e-14.
fn period_two(k: usize) -> PointSet {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut coords = Vec::with_capacity(2 * k);
    for i in 0..k {
        let (x, y): (f64, f64) = if i % 2 == 0 { (0.3, 0.7) } else { (0.9, -0.2) };
        for v in [x, y] {
            coords.push(v * (1.0 + 1e-14 * (rng.random::<f64>() - 0.5)));
        }
    }
    PointSet::new(2, coords).expect("finite")
}

fn uniform_growth(c: &mut Criterion) {
    let options = UniformityOptions::default();
    let mut group = c.benchmark_group("uniformity_uniform_2d");
    for k in [10_000, 100_000, 1_000_000, 10_000_000] {
        let points = uniform_2d(k);
        group.throughput(Throughput::Elements(k as u64));
        if k >= 1_000_000 {
            group.sample_size(10);
            group.measurement_time(Duration::from_secs(if k > 1_000_000 { 30 } else { 5 }));
        }
        group.bench_with_input(BenchmarkId::from_parameter(k), &points, |b, points| {
            b.iter(|| black_box(uniformity(points, &options).expect("valid")))
        });
    }
    group.finish();
}

fn attractors(c: &mut Criterion) {
    let options = UniformityOptions::default();
    let mut group = c.benchmark_group("uniformity_2d_1e6");
    group.sample_size(20);
    group.measurement_time(Duration::from_secs(5));
    group.throughput(Throughput::Elements(1_000_000));
    for (name, points) in [
        ("henon", henon(1_000_000)),
        ("period_two", period_two(1_000_000)),
    ] {
        group.bench_with_input(BenchmarkId::from_parameter(name), &points, |b, points| {
            b.iter(|| black_box(uniformity(points, &options).expect("valid")))
        });
    }
    group.finish();
}

criterion_group!(benches, uniform_growth, attractors);
criterion_main!(benches);
