//! A 16-point five-bar sweep in SIMD lanes against the plain C loop of
//! `benches/anchor/five_bar_rk4.c` (the paper's 7 x 7 system, Gaussian
//! elimination with partial pivoting at every RK4 stage, `-O3
//! -march=native`) running the same 16 simulations one after another: RK4
//! h = 1e-5, the paper's Baumgarte constants, 1 s per point at 300 r/min,
//! l3 from 0.1 to 0.165 m (l2 = 0.48 - l3), one thread.
//!
//! Each run is seconds of work and the machine is shared, so this is a
//! plain timed run, not a criterion sampling loop: the contenders take
//! turns, round after round, and the fastest of each is compared, so that
//! a burst of load hits them alike. The C file is built here (with `cc`,
//! or `$CC`) and not by a build script, so that `cargo test` never needs a
//! C compiler. The bench also checks that lanes and scalar agree bit for
//! bit and that the C loop lands on the same final slider positions (to
//! 1e-9 m: the same equations, other rounding).
//!
//! The lanes and the sweep job run twice per round, side by side: on the
//! baseline x86-64 copy of the lane kernels (SSE2) and on the AVX2 copy
//! that `lanes::dispatch` runs where the CPU has it (the same bytes,
//! asserted); without AVX2 both rows are the baseline. Beside each best
//! wall time the bench prints the best CPU time (this process's, the C
//! loop's as a waited-for child, from `/proc/self/stat`; Linux only, 10 ms
//! ticks), which a shared machine inflates far less than wall time.
//!
//! `cargo bench -p chaoslab-worker --bench lanes`

use chaoslab_worker::control::{CancelToken, NoProgress};
use chaoslab_worker::integrate::lanes::step_rk4;
use chaoslab_worker::integrate::{Method, Solver};
use chaoslab_worker::lanes::dispatch::{Simd, set_simd, vectorised};
use chaoslab_worker::model::FiveBar;
use chaoslab_worker::model::five_bar::{FiveBarConfig, FiveBarLanes, Stabilisation, state};
use chaoslab_worker::study::{Limits, RunContext, parse, run};
use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

const POINTS: usize = 16;
const STEPS: u64 = 100_000;
const H: f64 = 1e-5;
const RPM: f64 = 300.0;
const L3_FROM: f64 = 0.1;
const L3_TO: f64 = 0.165;
const ROUNDS: usize = 3;

fn l3(point: usize) -> f64 {
    L3_FROM + (L3_TO - L3_FROM) * point as f64 / (POINTS - 1) as f64
}

fn mechanisms() -> Vec<FiveBar> {
    (0..POINTS)
        .map(|p| {
            let config = FiveBarConfig {
                l3: Some(l3(p)),
                total_length: Some(0.48),
                omega_rpm: Some(RPM),
                ..FiveBarConfig::default()
            };
            FiveBar::new(config.resolve(Stabilisation::paper(H)).expect("valid")).expect("valid")
        })
        .collect()
}

/// Final states of the 16 simulations, one after another.
fn scalar(mechanisms: &[FiveBar]) -> Vec<[f64; state::LEN]> {
    mechanisms
        .iter()
        .map(|m| {
            let mut s =
                Solver::new(m, Method::Rk4 { step: H }, 0.0, m.initial_state()).expect("start");
            for _ in 0..STEPS {
                s.step(m).expect("step");
            }
            *s.y()
        })
        .collect()
}

/// The same in lanes of W, W points at a time.
fn lanes<const W: usize>(mechanisms: &[FiveBar]) -> Vec<[f64; state::LEN]> {
    let mut finals = Vec::with_capacity(mechanisms.len());
    for batch in mechanisms.chunks(W) {
        let mut system = FiveBarLanes::<W>::default();
        let mut solvers: [Option<Solver<{ state::LEN }>>; W] = std::array::from_fn(|_| None);
        for (lane, m) in batch.iter().enumerate() {
            system.set(lane, m.clone());
            solvers[lane] = Some(
                Solver::new(m, Method::Rk4 { step: H }, 0.0, m.initial_state()).expect("start"),
            );
        }
        for _ in 0..STEPS {
            for outcome in vectorised(
                #[inline(always)]
                || step_rk4(&system, &mut solvers),
            ) {
                outcome.expect("step");
            }
        }
        finals.extend(solvers.iter().flatten().map(|s| *s.y()));
    }
    finals
}

/// The same 16 points as a sweep job (portraits, L and all), one thread.
fn sweep_job() -> serde_json::Value {
    serde_json::json!({
        "kind": "sweep",
        "base": {
            "model": { "type": "five_bar", "total_length": 0.48, "omega_rpm": RPM },
            "integrator": {
                "method": "rk4", "step": H,
                "stabilisation": { "type": "baumgarte", "preset": "paper" }
            },
            "time": { "transient": 0.0, "duration": 1.0 },
            "sampling": { "count": 2000 },
            "portrait": { "x": "x4_dm", "y": "x4_dot" }
        },
        "axes": [ { "param": "l3", "from": L3_FROM, "to": L3_TO, "count": POINTS } ]
    })
}

fn build_anchor() -> Option<PathBuf> {
    let source = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/anchor/five_bar_rk4.c");
    let binary = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("five_bar_rk4");
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".to_string());
    let built = Command::new(&cc)
        .args(["-O3", "-march=native", "-o"])
        .arg(&binary)
        .arg(source)
        .arg("-lm")
        .status();
    match built {
        Ok(status) if status.success() => Some(binary),
        outcome => {
            println!("C anchor not built ({cc}: {outcome:?}); timing chaoslab alone");
            None
        }
    }
}

/// The C loop's own timing of its 16 simulations, and its final x4s.
fn anchor(binary: &PathBuf) -> (f64, Vec<f64>) {
    let output = Command::new(binary)
        .args([
            POINTS.to_string(),
            STEPS.to_string(),
            H.to_string(),
            RPM.to_string(),
            L3_FROM.to_string(),
            L3_TO.to_string(),
        ])
        .output()
        .expect("the C anchor runs");
    assert!(output.status.success(), "the C anchor failed");
    let text = String::from_utf8(output.stdout).expect("text");
    let mut lines = text.lines();
    let seconds = lines.next().and_then(|l| l.parse().ok()).expect("a time");
    let x4 = lines
        .map(|l| {
            l.split_whitespace()
                .nth(1)
                .and_then(|v| v.parse().ok())
                .expect("x4")
        })
        .collect();
    (seconds, x4)
}

/// CPU seconds (user + system) of this process and of its waited-for
/// children, NaN where `/proc/self/stat` is not there.
fn cpu_seconds() -> (f64, f64) {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return (f64::NAN, f64::NAN);
    };
    // The fields after the command name: utime, stime, cutime, cstime are
    // the 12th to the 15th, in ticks of 1/100 s (USER_HZ).
    let after = stat.rsplit(')').next().unwrap_or_default();
    let field = |i: usize| -> f64 {
        after
            .split_whitespace()
            .nth(i)
            .and_then(|v| v.parse::<f64>().ok())
            .map_or(f64::NAN, |ticks| ticks / 100.0)
    };
    (field(11) + field(12), field(13) + field(14))
}

/// Wall and CPU seconds of `f`, and its answer.
fn timed<T>(f: impl FnOnce() -> T) -> ((f64, f64), T) {
    let (cpu, _) = cpu_seconds();
    let started = Instant::now();
    let out = f();
    let wall = started.elapsed().as_secs_f64();
    ((wall, cpu_seconds().0 - cpu), out)
}

/// Keeps the best wall and CPU times.
fn keep(best: &mut (f64, f64), (wall, cpu): (f64, f64)) {
    best.0 = best.0.min(wall);
    best.1 = best.1.min(cpu);
}

fn main() {
    let mechanisms = mechanisms();
    let anchor_binary = build_anchor();
    let job = parse(&sweep_job(), &Limits::default()).expect("valid sweep");
    let pool = |threads| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool")
    };
    let pools = [pool(1), pool(2)];
    let avx2 = set_simd(Simd::Avx2) == Simd::Avx2;
    let names = [
        "C anchor",
        "scalar",
        "lanes W=4, baseline",
        "lanes W=4, AVX2",
        "lanes W=8, baseline",
        "lanes W=8, AVX2",
        "sweep job, 1 thread, baseline",
        "sweep job, 1 thread, AVX2",
        "sweep job, 2 threads, AVX2",
    ];
    let mut best = [(f64::INFINITY, f64::INFINITY); 9];
    let mut sweep_bytes: Option<Vec<u8>> = None;
    for round in 0..ROUNDS {
        if let Some(binary) = &anchor_binary {
            let (_, children) = cpu_seconds();
            let (seconds, x4) = anchor(binary);
            keep(&mut best[0], (seconds, cpu_seconds().1 - children));
            if round == 0 {
                let ours = scalar(&mechanisms[..1]);
                let gap = (ours[0][state::X4] - x4[0]).abs();
                assert!(gap < 1e-9, "C and chaoslab disagree on x4 by {gap:e} m");
            }
        }
        let (seconds, reference) = timed(|| scalar(&mechanisms));
        keep(&mut best[1], seconds);
        let bits = |v: &[[f64; state::LEN]]| -> Vec<u64> {
            v.iter().flatten().map(|x| x.to_bits()).collect()
        };
        for (slot, simd) in [(2, Simd::Baseline), (3, Simd::Avx2)] {
            set_simd(simd);
            let (seconds, four) = timed(|| lanes::<4>(&mechanisms));
            keep(&mut best[slot], seconds);
            let (seconds, eight) = timed(|| lanes::<8>(&mechanisms));
            keep(&mut best[slot + 2], seconds);
            assert!(
                bits(&four) == bits(&reference) && bits(&eight) == bits(&reference),
                "lanes ({simd:?}) differ from scalar"
            );
        }
        for (slot, simd, pool) in [
            (6, Simd::Baseline, &pools[0]),
            (7, Simd::Avx2, &pools[0]),
            (8, Simd::Avx2, &pools[1]),
        ] {
            set_simd(simd);
            let cancel = CancelToken::new();
            let (seconds, out) = timed(|| {
                pool.install(|| {
                    run(
                        &job,
                        RunContext {
                            progress: &NoProgress,
                            cancel: &cancel,
                            checkpoint: None,
                        },
                    )
                })
                .expect("sweep")
            });
            keep(&mut best[slot], seconds);
            let bytes = serde_json::to_vec(&out.result).expect("json");
            assert!(
                sweep_bytes.as_ref().is_none_or(|b| *b == bytes),
                "sweep bytes changed between rounds, copies or thread counts"
            );
            sweep_bytes = Some(bytes);
        }
        println!("round {round}: done");
    }
    println!(
        "{POINTS} five-bar points, RK4 h = {H}, paper Baumgarte, 1 s each (best of {ROUNDS}; \
         AVX2 {}):",
        if avx2 {
            "on this CPU"
        } else {
            "absent, both copies baseline"
        }
    );
    println!(
        "  (wall time, of C; CPU time, of C's CPU time; the 2-thread CPU time is both threads')"
    );
    let (c_wall, c_cpu) = best[0];
    for (name, (wall, cpu)) in names.iter().zip(best) {
        if wall.is_finite() {
            let of = |t: f64, c: f64| {
                if c.is_finite() {
                    format!(" ({:.2})", t / c)
                } else {
                    String::new()
                }
            };
            println!(
                "  {name:<30} {wall:.3} s{}, CPU {cpu:.2} s{}",
                of(wall, c_wall),
                of(cpu, c_cpu)
            );
        }
    }
    let gain = |b: usize, a: usize| best[b].0 / best[a].0;
    let gain_cpu = |b: usize, a: usize| best[b].1 / best[a].1;
    println!(
        "  AVX2 over baseline (wall / CPU): lanes W=4 {:.2}x / {:.2}x, W=8 {:.2}x / {:.2}x, \
         sweep job {:.2}x / {:.2}x",
        gain(2, 3),
        gain_cpu(2, 3),
        gain(4, 5),
        gain_cpu(4, 5),
        gain(6, 7),
        gain_cpu(6, 7)
    );
    println!(
        "  sweep speed-up 1 -> 2 threads: {:.2}x (identical bytes)",
        gain(7, 8)
    );
}
