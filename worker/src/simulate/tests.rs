//! Lyapunov exponents of the calibration systems against their exact
//! identities and textbook values; the tangent dynamics against finite
//! differences of the right-hand sides and of the flows; and the promise
//! that carrying tangents never changes the trajectory.
//!
//! Tolerances: the sums are exact identities (Henon: ln b; Lorenz:
//! -(sigma + 1 + beta); Duffing: -r; the frictionless five-bar: 0) and are
//! held to 1e-6 at settings where the integrator's own error in the volume
//! growth is far below that; the single exponents are finite-time estimates
//! whose tolerances come from the convergence study at the end of this file
//! (`cargo test -p chaoslab-worker --lib -- --ignored --nocapture
//! lyapunov_convergence_study`), whose output docs/model.md quotes.

use super::*;
use crate::control::StepBudget;
use crate::integrate::variational::checks::tangent_rhs_gap;
use crate::integrate::variational::{split, vector};
use crate::integrate::{Dopri5Options, Solver, Variational};
use crate::model::{FiveBarParams, Stabilisation};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn spec(model: Model, method: Method, transient: f64, duration: f64, k: usize) -> SimulationSpec {
    let map = !model.is_flow();
    SimulationSpec {
        model,
        method,
        window: TimeWindow {
            transient,
            duration,
        },
        sampling: Sampling::Count(10),
        observables: vec![if map { "n" } else { "t" }.to_string()],
        lyapunov: Some(LyapunovSpec {
            exponents: k,
            renormalise_every: 10,
        }),
    }
}

fn exponents(spec: &SimulationSpec) -> Vec<f64> {
    simulate_simple(spec)
        .expect("runs")
        .lyapunov
        .expect("exponents")
        .exponents
}

fn rk4(step: f64) -> Method {
    Method::Rk4 { step }
}

fn dopri(tol: f64) -> Method {
    Method::Dopri5(Dopri5Options {
        rtol: tol,
        atol: tol,
        ..Dopri5Options::default()
    })
}

fn lorenz() -> Model {
    Model::Lorenz(Lorenz::default())
}

fn henon() -> Model {
    Model::Henon(Henon::default())
}

fn duffing(f: f64) -> Model {
    Model::Duffing(Duffing {
        f,
        ..Duffing::default()
    })
}

fn five_bar(p: FiveBarParams) -> Model {
    Model::FiveBar(FiveBar::new(p).expect("valid mechanism"))
}

fn sum(e: &[f64]) -> f64 {
    e.iter().sum()
}

// --- exact identities --------------------------------------------------

#[test]
fn henon_exponents_sum_to_ln_b_and_the_largest_is_textbook() {
    let e = exponents(&spec(henon(), rk4(1.0), 1000.0, 1e6, 2));
    // det J = -b at every point and det Q = +-1: exact but for the
    // round-off of separating the contracting direction from the
    // expanding one every 10 iterations (the study: 6e-11 at 1e6
    // iterations).
    assert!((sum(&e) - 0.3f64.ln()).abs() < 1e-6, "{e:?}");
    // 0.41922 (Sprott, Chaos and Time-Series Analysis, 2003); the study
    // puts the spread of 1e6-iteration estimates over starting points at
    // 3.5e-4: four of them.
    assert!((e[0] - 0.41922).abs() < 1.4e-3, "{e:?}");
}

#[test]
fn logistic_exponent_is_ln_2_at_r_4_and_the_orbits_own_in_a_window() {
    let logistic = |r: f64| {
        Model::Logistic(Logistic {
            r,
            ..Logistic::default()
        })
    };
    let e = exponents(&spec(logistic(4.0), rk4(1.0), 1000.0, 1e6, 1));
    // Statistical: the study puts the spread of 1e6-iteration estimates
    // below 5e-6 (9e-5 at 1e4 iterations).
    assert!((e[0] - 2f64.ln()).abs() < 1e-4, "{e:?}");
    // r = 3.83: the period-3 orbit. Its exponent is the mean of
    // ln |r (1 - 2 x)| over the cycle, computed here from the cycle itself.
    let map = Logistic {
        r: 3.83,
        ..Logistic::default()
    };
    let mut x = map.x0;
    for _ in 0..100_000 {
        x = map.next(x);
    }
    let mut cycle = 0.0;
    for _ in 0..3 {
        cycle += map.derivative(x).abs().ln();
        x = map.next(x);
    }
    cycle /= 3.0;
    assert!(cycle < 0.0);
    let e = exponents(&spec(logistic(3.83), rk4(1.0), 100_000.0, 30_000.0, 1));
    assert!((e[0] - cycle).abs() < 1e-9, "{e:?} vs the cycle's {cycle}");
}

#[test]
fn lorenz_spectrum_sums_to_the_divergence_and_matches_the_textbook() {
    let divergence = Lorenz::default().divergence();
    // RK4 at h = 0.001: its error in the volume growth is O(h^4), measured
    // 9.7e-9 (the study: 1.0e-4 at h = 0.01, 6.2e-6 at the benchmark's
    // 0.005, 3.8e-7 at 0.0025).
    let e = exponents(&spec(lorenz(), rk4(0.001), 100.0, 500.0, 3));
    assert!((sum(&e) - divergence).abs() < 1e-6, "{e:?}");
    // Dormand-Prince with step control blind to the tangents, tolerance
    // 1e-10: the tangents ride on steps chosen for the trajectory alone and
    // still keep the identity (the study: 1.6e-8; 2.0e-6 at 1e-8, 1.5e-10
    // at 1e-12).
    let e = exponents(&spec(lorenz(), dopri(1e-10), 100.0, 500.0, 3));
    assert!((sum(&e) - divergence).abs() < 1e-6, "{e:?}");
    // Textbook values (Sprott 2003: 0.9056, 0, -14.5723). The study's
    // spread of 2000-unit estimates over starting points is 0.0040, 0.0003
    // and 0.0040 (falling as 1/sqrt(T)): five of them.
    let e = exponents(&spec(lorenz(), rk4(0.005), 100.0, 2000.0, 3));
    assert!((e[0] - 0.9056).abs() < 0.02, "{e:?}");
    assert!(e[1].abs() < 0.0015, "{e:?}");
    assert!((e[2] - -14.5723).abs() < 0.02, "{e:?}");
}

#[test]
fn duffing_exponents_sum_to_minus_the_damping() {
    // The divergence is -r everywhere; RK4 at h = pi/500 and
    // Dormand-Prince at 1e-10 hold it to 1e-6 (the study: 2.5e-10 and
    // 9.6e-10; the paper's pi/50 gives 2.4e-6).
    for f in [0.465, 0.493] {
        for method in [rk4(PI_OVER_50 / 10.0), dopri(1e-10)] {
            let e = exponents(&spec(duffing(f), method, 300.0 * TAU, 300.0 * TAU, 2));
            assert!((sum(&e) + 1.0).abs() < 1e-6, "F = {f}, {method:?}: {e:?}");
        }
    }
    // docs/model.md section 3: periodic at F = 0.465 (largest exponent < 0), chaotic at
    // 0.493 (about +0.1).
    // At 0.465 the period-3 orbit's Floquet multiplier is about 0.995 per
    // forcing period (docs/model.md section 3), an exponent of ln(0.995) / (2 pi) =
    // -8.0e-4 per time unit.
    let e = exponents(&spec(
        duffing(0.465),
        rk4(PI_OVER_50),
        300.0 * TAU,
        300.0 * TAU,
        2,
    ));
    assert!(e[0] < -5e-4 && e[0] > -1.2e-3, "{e:?}");
    let e = exponents(&spec(
        duffing(0.493),
        rk4(PI_OVER_50),
        300.0 * TAU,
        1000.0 * TAU,
        2,
    ));
    assert!(e[0] > 0.05 && e[0] < 0.2, "{e:?}");
}

const PI_OVER_50: f64 = std::f64::consts::PI / 50.0;
const TAU: f64 = std::f64::consts::TAU;

fn frictionless(rpm: f64) -> FiveBarParams {
    FiveBarParams {
        omega_rpm: rpm,
        ..FiveBarParams::default()
    }
}

#[test]
fn frictionless_five_bar_exponents_sum_to_zero_and_friction_makes_it_negative() {
    // One degree of freedom, Hamiltonian without friction: the symplectic
    // area is preserved, so the two exponents sum to 0 (the study: below
    // 3e-10 1/s with RK4, 9e-9 with Dormand-Prince, against exponents of
    // 6 to 9 1/s).
    let period = 0.2; // one crank revolution at 300 r/min
    for (method, name) in [(rk4(1e-5), "rk4"), (dopri(1e-10), "dopri5")] {
        let e = exponents(&spec(
            five_bar(frictionless(300.0)),
            method,
            2.0,
            40.0 * period,
            2,
        ));
        assert!(sum(&e).abs() < 1e-6, "{name}: {e:?}");
        assert!(e[0] > 0.0, "{name}: chaotic, {e:?}");
    }
    // Viscous slider friction contracts areas.
    let damped = FiveBarParams {
        slider_viscous: 0.5,
        ..frictionless(300.0)
    };
    let e = exponents(&spec(five_bar(damped), dopri(1e-10), 2.0, 40.0 * period, 2));
    assert!(sum(&e) < -1e-3, "{e:?}");
}

#[test]
fn five_bar_exponents_per_second_scale_with_the_crank_speed() {
    // Without friction a change of speed only rescales time. Doubling the
    // speed and halving the step (both exact in binary) makes every
    // operation of the run an exact power-of-two rescaling of the slow one,
    // and the tangent metric (rates per radian of crank) maps onto itself:
    // the exponents per second double to the last bit or so.
    let run = |rpm: f64, h: f64| {
        let m = FiveBar::new(frictionless(rpm)).expect("valid");
        let period = m.crank_period();
        exponents(&spec(
            Model::FiveBar(m),
            rk4(h),
            10.0 * period,
            30.0 * period,
            2,
        ))
    };
    let slow = run(300.0, 2e-5);
    let fast = run(600.0, 1e-5);
    for (s, f) in slow.iter().zip(&fast) {
        assert!((f / s - 2.0).abs() < 1e-12, "{slow:?} vs {fast:?}");
    }
    // With friction the speed sets a time scale of its own and the ratio
    // is no longer 2.
    let damped = |rpm: f64, h: f64| {
        let m = FiveBar::new(FiveBarParams {
            slider_viscous: 0.5,
            ..frictionless(rpm)
        })
        .expect("valid");
        let period = m.crank_period();
        exponents(&spec(
            Model::FiveBar(m),
            rk4(h),
            10.0 * period,
            30.0 * period,
            2,
        ))
    };
    let (slow, fast) = (damped(300.0, 2e-5), damped(600.0, 1e-5));
    assert!(
        (fast[0] / slow[0] - 2.0).abs() > 1e-3,
        "{slow:?} vs {fast:?}"
    );
}

// --- the trajectory is not touched ---------------------------------------

#[test]
fn carrying_tangents_leaves_the_trajectory_bit_for_bit() {
    let cases = [
        (
            lorenz(),
            rk4(0.005),
            10.0,
            20.0,
            3,
            vec!["t", "x", "y", "z"],
        ),
        (lorenz(), dopri(1e-9), 10.0, 20.0, 2, vec!["t", "x", "z"]),
        (
            duffing(0.493),
            dopri(1e-8),
            50.0,
            50.0,
            2,
            vec!["t", "x", "y"],
        ),
        (
            five_bar(frictionless(1200.0)),
            dopri(1e-9),
            0.2,
            0.3,
            2,
            vec!["t", "x4", "x4_dot", "torque", "energy"],
        ),
        (
            five_bar(FiveBarParams {
                stabilisation: Stabilisation::paper(1e-5),
                slider_viscous: 0.1,
                ..frictionless(300.0)
            }),
            rk4(1e-5),
            0.05,
            0.05,
            1,
            vec!["t", "x4", "x4_dot"],
        ),
        (henon(), rk4(1.0), 100.0, 500.0, 2, vec!["n", "x", "y"]),
    ];
    for (model, method, transient, duration, k, observables) in cases {
        let mut with = spec(model, method, transient, duration, k);
        with.sampling = Sampling::Count(200);
        with.observables = observables.into_iter().map(String::from).collect();
        let mut without = with.clone();
        without.lyapunov = None;
        let a = simulate_simple(&with).expect("with tangents");
        let b = simulate_simple(&without).expect("without");
        assert!(a.series == b.series, "{:?}: the samples moved", with.model);
        let (mut da, db) = (a.diagnostics.clone(), b.diagnostics.clone());
        assert_eq!(da.stats.steps, db.stats.steps);
        assert_eq!(da.stats.rejected_steps, db.stats.rejected_steps);
        // Only the work counters differ: one more evaluation per
        // re-orthonormalisation, and the tangents' projection counts as a
        // projection where the state itself is not projected (Baumgarte).
        da.stats.rhs_evaluations = db.stats.rhs_evaluations;
        da.stats.projections = db.stats.projections;
        // A map runs on to the window's end for its exponents, past the
        // last sample.
        if !with.model.is_flow() {
            assert_eq!(da.simulated, transient + duration);
            da.simulated = db.simulated;
        }
        assert!(da == db, "{da:?} vs {db:?}");
        assert!(a.lyapunov.is_some() && b.lyapunov.is_none());
    }
}

// --- tangent dynamics against finite differences -------------------------

#[test]
fn tangent_right_hand_sides_match_finite_differences() {
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let mut random = |n: usize, scale: f64| -> Vec<f64> {
        (0..n).map(|_| rng.random_range(-scale..scale)).collect()
    };
    let l = Lorenz::default();
    for _ in 0..20 {
        let y: [f64; 3] = random(3, 20.0).try_into().expect("3");
        let v = random(9, 1.0);
        // Lorenz is quadratic: central differences are exact up to round-off.
        let gap = tangent_rhs_gap(&l, 0.0, &y, &v, 1e-3);
        assert!(gap < 1e-10, "lorenz {gap:e}");
    }
    let d = Duffing {
        f: 0.5,
        ..Duffing::default()
    };
    for _ in 0..20 {
        let y: [f64; 2] = random(2, 1.5).try_into().expect("2");
        // The cubic's central difference errs by eps^2 s v^3 exactly.
        let gap = tangent_rhs_gap(&d, 1.3, &y, &random(4, 1.0), 1e-5);
        assert!(gap < 1e-8, "duffing {gap:e}");
    }
    // The five-bar with every term of its linearisation switched on:
    // Coulomb and viscous friction, joint friction, torques, Baumgarte.
    let variants = [
        FiveBarParams::default(),
        FiveBarParams {
            slider_viscous: 0.3,
            slider_coulomb: 0.7,
            coulomb_velocity: 0.5,
            joint_viscous: 0.01,
            torque2: 0.05,
            torque3: -0.02,
            ..FiveBarParams::default()
        },
        FiveBarParams {
            stabilisation: Stabilisation::Baumgarte {
                alpha: 50.0,
                beta: 30.0,
            },
            slider_viscous: 0.1,
            ..FiveBarParams::default()
        },
    ];
    for p in variants {
        let m = FiveBar::new(p).expect("valid");
        for _ in 0..30 {
            let mut y = [0.0; state::LEN];
            let q = random(4, 3.0);
            y[..3].copy_from_slice(&q[..3]);
            y[3] = 0.3 + 0.1 * q[3];
            let qd = random(4, 30.0);
            y[4..8].copy_from_slice(&qd);
            let v = random(16, 1.0);
            // Relative central-difference error O(eps^2) ~ 1e-12 plus
            // round-off ~ 1e-16 / eps ~ 1e-10 of the accelerations.
            let gap = tangent_rhs_gap(&m, 0.37, &y, &v, 1e-6);
            assert!(gap < 1e-6, "five-bar {p:?}: {gap:e}");
        }
    }
}

/// Tangents integrated by RK4 beside the trajectory against central
/// differences of two trajectories from y0 +- eps v, without any
/// re-orthonormalisation: RK4 applied to the variational equations is the
/// derivative of the RK4 map, so only the difference quotient's own error
/// separates them.
fn flow_gap<const N: usize, const M: usize, S: TangentSystem<N>>(
    system: &S,
    t0: f64,
    y0: [f64; N],
    h: f64,
    steps: u64,
    eps: f64,
) -> f64 {
    let augmented = Variational::<S, N, M>::new(system).expect("storage");
    let start = augmented.initial_state(t0, &y0).expect("tangents");
    let d = system.phase_dimension();
    let run = |y: [f64; N]| -> [f64; N] {
        let mut s = Solver::new(system, rk4(h), t0, y).expect("start");
        for _ in 0..steps {
            s.step(system).expect("step");
        }
        *s.y()
    };
    let mut s = Solver::new(&augmented, rk4(h), t0, start).expect("start");
    for _ in 0..steps {
        s.step(&augmented).expect("step");
    }
    let (_, tangents) = split::<N, M>(s.y());
    let (_, initial) = split::<N, M>(&start);
    let k = (M - N) / d;
    let mut worst: f64 = 0.0;
    for j in 0..k {
        let (mut v0, mut v) = (vec![0.0; d], vec![0.0; d]);
        vector(initial, k, j, &mut v0);
        vector(tangents, k, j, &mut v);
        let (mut plus, mut minus) = (y0, y0);
        for i in 0..d {
            plus[i] += eps * v0[i];
            minus[i] -= eps * v0[i];
        }
        let (a, b) = (run(plus), run(minus));
        let scale = v.iter().fold(0.0_f64, |m, x| m.max(x.abs()));
        for i in 0..d {
            let fd = (a[i] - b[i]) / (2.0 * eps);
            worst = worst.max((fd - v[i]).abs() / scale);
        }
    }
    worst
}

#[test]
fn tangents_match_finite_differences_of_the_flows() {
    // Lorenz over 2 time units (the tangents grow about sixfold).
    let gap = flow_gap::<3, 12, _>(&Lorenz::default(), 0.0, [1.0, 2.0, 20.0], 0.005, 400, 1e-6);
    assert!(gap < 1e-6, "lorenz {gap:e}");
    // Duffing over one forcing period.
    let gap = flow_gap::<2, 6, _>(&Duffing::default(), 0.0, [0.3, -0.2], PI_OVER_50, 50, 1e-6);
    assert!(gap < 1e-6, "duffing {gap:e}");
    // The five-bar with projection over 20 ms at 300 r/min (eps larger,
    // since its perturbations of the rates are small against rates of
    // tens of rad/s), from a state
    // on the manifold and tangents in its tangent space: the perturbed
    // starts are projected back by the solver, and the tangents by
    // project_tangent, the linearisation of that projection.
    for p in [
        frictionless(300.0),
        FiveBarParams {
            slider_viscous: 0.3,
            joint_viscous: 0.002,
            ..frictionless(300.0)
        },
    ] {
        let m = FiveBar::new(p).expect("valid");
        let mut s = Solver::new(&m, rk4(1e-5), 0.0, m.initial_state()).expect("start");
        for _ in 0..5000 {
            s.step(&m).expect("step");
        }
        let gap = flow_gap::<12, 28, _>(&m, s.t(), *s.y(), 1e-5, 2000, 1e-5);
        // Measured 1.6e-8 and 5.1e-8.
        assert!(gap < 1e-6, "five-bar {gap:e}");
    }
}

#[test]
fn five_bar_tangents_stay_in_the_tangent_space_of_the_constraints() {
    let m = FiveBar::new(frictionless(1200.0)).expect("valid");
    let augmented = Variational::<FiveBar, 12, 28>::new(&m).expect("storage");
    let start = augmented
        .initial_state(0.0, &m.initial_state())
        .expect("tangents");
    let mut s = Solver::new(&augmented, rk4(1e-5), 0.0, start).expect("start");
    for _ in 0..3000 {
        s.step(&augmented).expect("step");
    }
    let (y, tangents) = split::<12, 28>(s.y());
    let p = m.params();
    for j in 0..2 {
        let mut v = [0.0; 8];
        vector(tangents, 2, j, &mut v);
        let (dq, dv) = (&v[..4], &v[4..]);
        let (s1, c1) = y[0].sin_cos();
        let (s2, c2) = y[1].sin_cos();
        let (s3, c3) = y[2].sin_cos();
        let g0 = [p.l1 * c1, p.l2 * c2, p.l3 * c3, 0.0];
        let g1 = [-p.l1 * s1, -p.l2 * s2, -p.l3 * s3, -1.0];
        let dot = |a: &[f64], b: &[f64]| -> f64 { a.iter().zip(b).map(|(x, y)| x * y).sum() };
        let size = dot(dq, dq).sqrt() + dot(dv, dv).sqrt() / m.omega();
        // Phi_q dq = 0: the drive row keeps the crank, the loop rows the loop.
        assert!(dq[0].abs() < 1e-12 * size && dv[0].abs() < 1e-12 * size * m.omega());
        assert!(dot(&g0, dq).abs() < 1e-12 * size);
        assert!(dot(&g1, dq).abs() < 1e-12 * size);
        // Phi_q dv + (dPhi_q dq) q' = 0.
        let dg0 = [
            -p.l1 * s1 * dq[0],
            -p.l2 * s2 * dq[1],
            -p.l3 * s3 * dq[2],
            0.0,
        ];
        let rate = dot(&g0, dv) + dot(&dg0, &y[4..8]);
        assert!(rate.abs() < 1e-10 * size * m.omega(), "{rate:e}");
    }
}

// --- the convergence study -------------------------------------------------

/// Prints the finite-time estimates against run length and step, and
/// their spread over starting points: the evidence behind the tolerances
/// above. Slow (a few minutes); quoted in docs/model.md.
#[test]
#[ignore = "a measurement, run by hand"]
fn lyapunov_convergence_study() {
    let spread = |values: &[f64]| -> (f64, f64) {
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
        (mean, var.sqrt())
    };
    println!("Lorenz, RK4 h = 0.005, transient 100, 8 starting points x0 = 1 + 0.1 i:");
    for duration in [250.0, 500.0, 1000.0, 2000.0, 4000.0] {
        let mut columns = vec![Vec::new(); 4];
        for i in 0..8 {
            let model = Model::Lorenz(Lorenz {
                x0: 1.0 + 0.1 * f64::from(i),
                ..Lorenz::default()
            });
            let e = exponents(&spec(model, rk4(0.005), 100.0, duration, 3));
            columns[0].push(e[0]);
            columns[1].push(e[1]);
            columns[2].push(e[2]);
            columns[3].push(sum(&e) - Lorenz::default().divergence());
        }
        let s: Vec<(f64, f64)> = columns.iter().map(|c| spread(c)).collect();
        println!(
            "  T = {duration:>6}: l1 = {:.5} +- {:.5}, l2 = {:+.5} +- {:.5}, l3 = {:.4} +- {:.4}, sum error {:+.2e}",
            s[0].0, s[0].1, s[1].0, s[1].1, s[2].0, s[2].1, s[3].0
        );
    }
    println!("Lorenz sum error against the step (T = 500):");
    for (name, method) in [
        ("rk4 0.01", rk4(0.01)),
        ("rk4 0.005", rk4(0.005)),
        ("rk4 0.0025", rk4(0.0025)),
        ("rk4 0.001", rk4(0.001)),
        ("dopri5 1e-8", dopri(1e-8)),
        ("dopri5 1e-10", dopri(1e-10)),
        ("dopri5 1e-12", dopri(1e-12)),
    ] {
        let e = exponents(&spec(lorenz(), method, 100.0, 500.0, 3));
        println!(
            "  {name:>12}: l1 = {:.5}, sum error {:+.2e}",
            e[0],
            sum(&e) - Lorenz::default().divergence()
        );
    }
    println!("Henon and logistic r = 4, 8 starting points:");
    for duration in [1e4, 1e5, 1e6] {
        let (mut h, mut hs, mut l) = (Vec::new(), Vec::new(), Vec::new());
        for i in 0..8 {
            let model = Model::Henon(Henon {
                x0: 0.01 * f64::from(i),
                ..Henon::default()
            });
            let e = exponents(&spec(model, rk4(1.0), 1000.0, duration, 2));
            h.push(e[0]);
            hs.push(sum(&e) - 0.3f64.ln());
            let model = Model::Logistic(Logistic {
                r: 4.0,
                x0: 0.1 + 0.05 * f64::from(i),
            });
            l.push(exponents(&spec(model, rk4(1.0), 1000.0, duration, 1))[0]);
        }
        let (hm, hsd) = spread(&h);
        let (lm, lsd) = spread(&l);
        let worst = hs.iter().fold(0.0_f64, |a, b| a.max(b.abs()));
        println!(
            "  N = {duration:>8}: henon l1 = {hm:.5} +- {hsd:.5} (sum error {worst:.1e}), logistic = {lm:.5} +- {lsd:.5} (ln 2 = 0.69315)"
        );
    }
    println!("Duffing sum error and l1 (300 periods transient, 300 kept):");
    for f in [0.465, 0.493] {
        for (name, method) in [
            ("rk4 pi/50", rk4(PI_OVER_50)),
            ("rk4 pi/500", rk4(PI_OVER_50 / 10.0)),
            ("dopri5 1e-8", dopri(1e-8)),
            ("dopri5 1e-10", dopri(1e-10)),
        ] {
            let e = exponents(&spec(duffing(f), method, 300.0 * TAU, 300.0 * TAU, 2));
            println!(
                "  F = {f} {name:>12}: l = {e:?}, sum error {:+.2e}",
                sum(&e) + 1.0
            );
        }
    }
    println!("Five-bar, frictionless, 300 r/min, 2 s transient:");
    for revolutions in [10.0, 40.0, 160.0] {
        for (name, method) in [("rk4 1e-5", rk4(1e-5)), ("dopri5 1e-10", dopri(1e-10))] {
            let e = exponents(&spec(
                five_bar(frictionless(300.0)),
                method,
                2.0,
                revolutions * 0.2,
                2,
            ));
            println!(
                "  {revolutions:>4} rev {name:>12}: l = {e:?}, sum {:+.2e} 1/s",
                sum(&e)
            );
        }
    }
    println!("0-1 test, 100 frequencies from seed 0, N = 5000 (and its cost at N = 4000):");
    let c = crate::metric::zero_one::frequencies(100, 0);
    let logistic = |r: f64, n: usize| {
        let mut x = 0.1;
        for _ in 0..1000 {
            x = r * x * (1.0 - x);
        }
        (0..n)
            .map(|_| {
                x = r * x * (1.0 - x);
                x
            })
            .collect::<Vec<f64>>()
    };
    for r in [4.0, 3.83] {
        let k = crate::metric::zero_one::zero_one_test(&logistic(r, 5000), &c).k;
        println!("  logistic r = {r}: K = {k:.4}");
    }
    let series = logistic(3.9, 4000);
    let started = Instant::now();
    let k = crate::metric::zero_one::zero_one_test(&series, &c).k;
    println!(
        "  N = 4000, 100 frequencies: {:.1} ms (K = {k:.3})",
        started.elapsed().as_secs_f64() * 1e3
    );
}

/// Simulations run together (five-bar RK4 runs in lanes, refilled as they
/// finish, the others on the scalar path) answer exactly what each gives
/// alone: series, diagnostics and errors, bit for bit.
#[test]
fn many_simulations_in_lanes_are_each_simulation_alone() {
    let mut rng = ChaCha8Rng::seed_from_u64(14);
    let mut specs = Vec::new();
    for i in 0..21 {
        let h = rng.random_range(5e-5..2e-4);
        let stabilisation = match i % 3 {
            0 => Stabilisation::paper(h),
            1 => Stabilisation::None,
            _ => Stabilisation::Projection,
        };
        let l3 = rng.random_range(0.1..0.165);
        let params = FiveBarParams {
            l3,
            l2: 0.48 - l3,
            omega_rpm: rng.random_range(100.0..1200.0),
            slider_viscous: rng.random_range(0.0..1.0),
            slider_coulomb: if i % 4 == 0 { 0.2 } else { 0.0 },
            stabilisation,
            ..FiveBarParams::default()
        };
        let observables = match i % 5 {
            0 => vec!["t", "x4", "torque"],
            1 => vec!["energy", "theta3_dot"],
            // An unknown observable: the run is refused before it starts.
            2 if i == 7 => vec!["x4", "no_such_observable"],
            _ => vec!["x4_dm", "x4_dot"],
        };
        specs.push(SimulationSpec {
            model: Model::FiveBar(FiveBar::new(params).expect("valid")),
            method: rk4(h),
            window: TimeWindow {
                transient: if i % 2 == 0 { 0.0 } else { 0.003 },
                // Different lengths, so lanes finish and refill at
                // different steps.
                duration: rng.random_range(0.002..0.03),
            },
            sampling: Sampling::Count(rng.random_range(1..60)),
            observables: observables.into_iter().map(String::from).collect(),
            lyapunov: None,
        });
    }
    // An adaptive run (in Dormand-Prince lanes of its own), one lanes do
    // not take (with tangents), and another model's, which runs in lanes
    // of its own.
    let mut adaptive = specs[3].clone();
    adaptive.method = dopri(1e-8);
    let mut tangents = specs[4].clone();
    tangents.lyapunov = Some(LyapunovSpec {
        exponents: 1,
        renormalise_every: 10,
    });
    let mut other = spec(duffing(0.3), rk4(0.01), 0.0, 5.0, 1);
    other.lyapunov = None;
    specs.splice(5..5, [adaptive, tangents, other]);
    assert!(specs.iter().filter(|s| lanes::runs_in_lanes(s)).count() > 2 * lanes::LANES);

    let refs: Vec<&SimulationSpec> = specs.iter().collect();
    let cancel = CancelToken::new();
    let budget = StepBudget::unlimited();
    let together = lanes::simulate_many_within(&refs, &cancel, &budget);
    assert_eq!(together.len(), specs.len());
    let bits = |r: &Result<Simulation, SimulateError>| match r {
        Ok(s) => Ok(format!(
            "{:?} {:?} {:?}",
            s.series, s.diagnostics, s.lyapunov
        )),
        Err(e) => Err(e.clone()),
    };
    let mut failed = 0;
    for (spec, answer) in specs.iter().zip(&together) {
        let alone = simulate_within(spec, &cancel, &budget, &NoProgress);
        assert_eq!(bits(answer), bits(&alone));
        failed += usize::from(alone.is_err());
    }
    assert_eq!(failed, 1, "only the unknown observable fails");
}

/// A random simulation of Duffing, Lorenz, the logistic map or the Henon
/// map that lanes serve (or, one in seven, one they do not), with its own
/// parameters, window, sampling and observables.
fn random_other_spec(rng: &mut ChaCha8Rng, i: usize) -> SimulationSpec {
    let pick = |rng: &mut ChaCha8Rng, names: &[&str]| -> Vec<String> {
        let k = rng.random_range(1..=names.len());
        (0..k)
            .map(|_| names[rng.random_range(0..names.len())].to_string())
            .collect()
    };
    let (model, method, window, observables) = match i % 4 {
        0 => {
            let m = Duffing {
                r: rng.random_range(0.0..1.5),
                k: rng.random_range(-1.0..2.0),
                s: rng.random_range(0.0..6.0),
                f: rng.random_range(-1.0..1.0),
                w: rng.random_range(0.2..3.0),
                x0: rng.random_range(-1.0..1.0),
                y0: rng.random_range(-1.0..1.0),
            };
            let window = TimeWindow {
                transient: rng.random_range(0.0..5.0),
                duration: rng.random_range(0.5..40.0),
            };
            let observables = pick(rng, Duffing::OBSERVABLES);
            let method = if rng.random_bool(0.4) {
                dopri(10f64.powf(rng.random_range(-11.0..-4.0)))
            } else {
                rk4(rng.random_range(0.005..0.05))
            };
            (Model::Duffing(m), method, window, observables)
        }
        1 => {
            let m = Lorenz {
                sigma: rng.random_range(1.0..15.0),
                rho: rng.random_range(0.5..50.0),
                beta: rng.random_range(0.5..4.0),
                x0: rng.random_range(-5.0..5.0),
                y0: rng.random_range(-5.0..5.0),
                z0: rng.random_range(0.0..30.0),
            };
            let window = TimeWindow {
                transient: rng.random_range(0.0..2.0),
                duration: rng.random_range(0.1..10.0),
            };
            let observables = pick(rng, Lorenz::OBSERVABLES);
            let method = if rng.random_bool(0.4) {
                dopri(10f64.powf(rng.random_range(-11.0..-4.0)))
            } else {
                rk4(rng.random_range(0.001..0.01))
            };
            (Model::Lorenz(m), method, window, observables)
        }
        2 => {
            let m = Logistic {
                r: rng.random_range(2.5..4.0),
                x0: rng.random_range(0.0..1.0),
            };
            let window = TimeWindow {
                transient: rng.random_range(0..70_000) as f64,
                duration: rng.random_range(1..140_000) as f64,
            };
            let observables = pick(rng, Logistic::OBSERVABLES);
            (Model::Logistic(m), rk4(1.0), window, observables)
        }
        _ => {
            // Some of these escape to infinity: a divergence, at the
            // iterate the scalar path reports.
            let m = Henon {
                a: rng.random_range(0.5..1.5),
                b: rng.random_range(-0.4..0.4),
                x0: rng.random_range(-1.5..1.5),
                y0: rng.random_range(-0.5..0.5),
            };
            let window = TimeWindow {
                transient: rng.random_range(0..70_000) as f64,
                duration: rng.random_range(1..140_000) as f64,
            };
            let observables = pick(rng, Henon::OBSERVABLES);
            (Model::Henon(m), rk4(1.0), window, observables)
        }
    };
    let sampling = if model.is_flow() || rng.random_bool(0.5) {
        Sampling::Count(rng.random_range(1..window.duration.clamp(1.0, 300.0) as u64 + 1))
    } else {
        Sampling::Every(rng.random_range(1..2000) as f64)
    };
    let mut spec = SimulationSpec {
        model,
        method,
        window,
        sampling,
        observables,
        lyapunov: None,
    };
    if i % 7 == 6 {
        // Not for lanes: with an exponent.
        spec.lyapunov = Some(LyapunovSpec {
            exponents: 1,
            renormalise_every: 10,
        });
    }
    if i % 13 == 5 {
        spec.observables.push("no_such_observable".to_string());
    }
    spec
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(8))]

    /// Duffing and Lorenz (RK4 and Dormand-Prince) and both maps in lanes,
    /// mixed in one batch: each
    /// simulation's series, diagnostics and error are those it gives alone,
    /// bit for bit.
    #[test]
    fn other_models_in_lanes_are_each_simulation_alone(seed in proptest::prelude::any::<u64>()) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let specs: Vec<SimulationSpec> = (0..28).map(|i| random_other_spec(&mut rng, i)).collect();
        proptest::prop_assert!(specs.iter().filter(|s| lanes::runs_in_lanes(s)).count() > 20);
        let refs: Vec<&SimulationSpec> = specs.iter().collect();
        let cancel = CancelToken::new();
        let budget = StepBudget::unlimited();
        let together = lanes::simulate_many_within(&refs, &cancel, &budget);
        proptest::prop_assert_eq!(together.len(), specs.len());
        for (spec, answer) in specs.iter().zip(&together) {
            let alone = simulate_within(spec, &cancel, &budget, &NoProgress);
            let show = |r: &Result<Simulation, SimulateError>| match r {
                Ok(s) => Ok(format!("{:?} {:?} {:?}", s.series, s.diagnostics, s.lyapunov)),
                Err(e) => Err(e.clone()),
            };
            proptest::prop_assert_eq!(show(answer), show(&alone), "{:?}", spec);
        }
    }
}

/// A job's budget runs out in lanes as it does alone: at the same look,
/// with the same error.
#[test]
fn maps_in_lanes_stop_at_the_budget_as_alone() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for i in [2, 3] {
        let mut spec = random_other_spec(&mut rng, i);
        spec.window.duration = 300_000.0;
        spec.observables = vec!["x".to_string()];
        let cancel = CancelToken::new();
        let together = lanes::simulate_many_within(&[&spec], &cancel, &StepBudget::new(100_000));
        let alone = simulate_within(&spec, &cancel, &StepBudget::new(100_000), &NoProgress);
        assert!(
            matches!(
                alone,
                Err(SimulateError::OverBudget { .. }) | Err(SimulateError::Integrate(_))
            ),
            "{alone:?}"
        );
        assert_eq!(together[0], alone);
    }
}

/// A five-bar simulation for lanes: RK4 or Dormand-Prince, with any drift
/// control, friction and sampling.
fn random_five_bar_spec(rng: &mut ChaCha8Rng, i: usize) -> SimulationSpec {
    let h = rng.random_range(5e-5..2e-4);
    let stabilisation = match i % 3 {
        0 => Stabilisation::paper(h),
        1 => Stabilisation::None,
        _ => Stabilisation::Projection,
    };
    let l3 = rng.random_range(0.05..0.165);
    let params = FiveBarParams {
        l3,
        l2: 0.48 - l3,
        omega_rpm: rng.random_range(60.0..1200.0),
        slider_viscous: rng.random_range(0.0..1.0),
        slider_coulomb: if i.is_multiple_of(4) { 0.2 } else { 0.0 },
        joint_viscous: rng.random_range(0.0..0.01),
        stabilisation,
        ..FiveBarParams::default()
    };
    let observables = match i % 3 {
        0 => vec!["t", "x4", "torque"],
        1 => vec!["energy", "theta3_dot"],
        _ => vec!["x4_dm", "x4_dot"],
    };
    SimulationSpec {
        model: Model::FiveBar(FiveBar::new(params).expect("valid")),
        method: if i.is_multiple_of(2) {
            rk4(h)
        } else {
            dopri(10f64.powf(rng.random_range(-10.0..-6.0)))
        },
        window: TimeWindow {
            transient: if i.is_multiple_of(5) { 0.002 } else { 0.0 },
            duration: rng.random_range(0.002..0.02),
        },
        sampling: Sampling::Count(rng.random_range(1..40)),
        observables: observables.into_iter().map(String::from).collect(),
        lyapunov: None,
    }
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(4))]

    /// The lane kernels' AVX2 copy and their baseline copy
    /// (`lanes::dispatch`) give the same bytes: one batch of every model
    /// and both integrators, five-bar RK4 and Dormand-Prince among them,
    /// run through each copy. Where the CPU lacks AVX2 both runs take the
    /// baseline copy and the comparison is moot; this machine and CI's
    /// have it (the test says which ran).
    #[test]
    fn avx2_and_baseline_lanes_give_the_same_bytes(seed in proptest::prelude::any::<u64>()) {
        use crate::lanes::dispatch::{Simd, set_simd, simd};
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut specs: Vec<SimulationSpec> =
            (0..12).map(|i| random_five_bar_spec(&mut rng, i)).collect();
        specs.extend((0..16).map(|i| random_other_spec(&mut rng, i)));
        proptest::prop_assert!(specs.iter().filter(|s| lanes::runs_in_lanes(s)).count() > 20);
        let refs: Vec<&SimulationSpec> = specs.iter().collect();
        let cancel = CancelToken::new();
        let budget = StepBudget::unlimited();
        let show = |answers: &[Result<Simulation, SimulateError>]| -> Vec<String> {
            answers
                .iter()
                .map(|r| match r {
                    Ok(s) => {
                        let bits: Vec<Vec<u64>> = s
                            .series
                            .iter()
                            .map(|c| c.values.iter().map(|v| v.to_bits()).collect())
                            .collect();
                        format!("{bits:?} {:?}", s.diagnostics)
                    }
                    Err(e) => format!("{e:?}"),
                })
                .collect()
        };
        let _serial = crate::lanes::dispatch::SWITCH_IN_TESTS.lock();
        let before = simd();
        set_simd(Simd::Baseline);
        let baseline = show(&lanes::simulate_many_within(&refs, &cancel, &budget));
        let dispatched = set_simd(Simd::Avx2);
        let avx2 = show(&lanes::simulate_many_within(&refs, &cancel, &budget));
        set_simd(before);
        println!("compared the baseline copy with {dispatched:?}");
        proptest::prop_assert_eq!(dispatched == Simd::Avx2, crate::lanes::dispatch::avx2_available());
        for (i, (b, a)) in baseline.iter().zip(&avx2).enumerate() {
            proptest::prop_assert_eq!(b, a, "{:?}", specs[i]);
        }
    }
}
