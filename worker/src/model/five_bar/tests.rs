//! The five-bar's equations checked against first principles: the kinetic
//! energy written from the links' velocities (not from M), Lagrange's
//! equations by finite differences, conservation of energy, the constraint
//! manifold, and the crank-speed symmetry of docs/model.md section 4.

use super::*;
use crate::control::CancelToken;
use crate::control::NoProgress;
use crate::integrate::{Dopri5Options, Method};
use crate::simulate::{SampleGrid, Sampling, TimeWindow, drive};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// T from the velocities of the links' centres of mass, independent of the
/// mass-matrix formulas under test.
fn kinetic_energy_first_principles(p: &FiveBarParams, q: &[f64; 4], qd: &[f64; 4]) -> f64 {
    let dir = |th: f64, w: f64| [-th.sin() * w, th.cos() * w];
    let (d1, d2, d3) = (dir(q[0], qd[0]), dir(q[1], qd[1]), dir(q[2], qd[2]));
    let add = |a: [f64; 2], b: [f64; 2], s: f64| [a[0] + s * b[0], a[1] + s * b[1]];
    let zero = [0.0, 0.0];
    let v_c1 = add(zero, d1, p.l1 / 2.0);
    let v_b = add(zero, d1, p.l1);
    let v_c2 = add(v_b, d2, p.l2 / 2.0);
    let v_c = add(v_b, d2, p.l2);
    let v_c3 = add(v_c, d3, p.l3 / 2.0);
    let sq = |v: [f64; 2]| v[0] * v[0] + v[1] * v[1];
    0.5 * (p.m1 * sq(v_c1) + p.m2 * sq(v_c2) + p.m3 * sq(v_c3) + p.m4 * qd[3] * qd[3])
        + 0.5 * (p.j1 * qd[0] * qd[0] + p.j2 * qd[1] * qd[1] + p.j3 * qd[2] * qd[2])
}

fn random_state(rng: &mut ChaCha8Rng) -> ([f64; 4], [f64; 4]) {
    let q = [
        rng.random_range(-PI..PI),
        rng.random_range(-PI..PI),
        rng.random_range(-PI..PI),
        rng.random_range(0.2..0.6),
    ];
    let qd = [
        rng.random_range(-40.0..40.0),
        rng.random_range(-40.0..40.0),
        rng.random_range(-80.0..80.0),
        rng.random_range(-10.0..10.0),
    ];
    (q, qd)
}

fn relative_error(a: f64, b: f64, scale: f64) -> f64 {
    (a - b).abs() / scale
}

#[test]
fn mass_matrix_is_the_hessian_of_the_kinetic_energy() {
    let p = FiveBarParams::default();
    let m = FiveBar::new(p).expect("table 1");
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for _ in 0..50 {
        let (q, qd) = random_state(&mut rng);
        let mass = m.mass_matrix(&q);
        let scale = mass.iter().flatten().fold(0.0_f64, |a, b| a.max(b.abs()));
        let delta = 1e-3;
        for i in 0..4 {
            for j in 0..4 {
                let t = |si: f64, sj: f64| {
                    let mut v = qd;
                    v[i] += si * delta;
                    v[j] += sj * delta;
                    kinetic_energy_first_principles(&p, &q, &v)
                };
                let hessian = (t(1.0, 1.0) - t(1.0, -1.0) - t(-1.0, 1.0) + t(-1.0, -1.0))
                    / (4.0 * delta * delta);
                let e = relative_error(hessian, mass[i][j], scale);
                assert!(
                    e <= 1e-6,
                    "M[{i}][{j}] = {} vs FD {hessian}: {e:e}",
                    mass[i][j]
                );
            }
        }
        // And T itself agrees with q'^T M q' / 2.
        let mut y = [0.0; state::LEN];
        y[..4].copy_from_slice(&q);
        y[4..8].copy_from_slice(&qd);
        let t0 = kinetic_energy_first_principles(&p, &q, &qd);
        assert!(relative_error(m.kinetic_energy(&y), t0, t0) < 1e-12);
    }
}

#[test]
fn velocity_terms_close_lagranges_equations() {
    // Along q(t) = q + q' t + q'' t^2 / 2, d/dt(dT/dq') - dT/dq = M q'' + h.
    let p = FiveBarParams::default();
    let m = FiveBar::new(p).expect("table 1");
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let t_of = |q: &[f64; 4], qd: &[f64; 4]| kinetic_energy_first_principles(&p, q, qd);
    // dT/dq'_i by central differences (T is quadratic in q': exact but for
    // round-off).
    let dt_dqd = |q: &[f64; 4], qd: &[f64; 4], i: usize| {
        let d = 1e-4;
        let (mut a, mut b) = (*qd, *qd);
        a[i] += d;
        b[i] -= d;
        (t_of(q, &a) - t_of(q, &b)) / (2.0 * d)
    };
    for _ in 0..50 {
        let (q, qd) = random_state(&mut rng);
        let qdd: [f64; 4] = std::array::from_fn(|_| rng.random_range(-500.0..500.0));
        let at = |tau: f64| {
            let qt: [f64; 4] =
                std::array::from_fn(|k| q[k] + qd[k] * tau + 0.5 * qdd[k] * tau * tau);
            let qdt: [f64; 4] = std::array::from_fn(|k| qd[k] + qdd[k] * tau);
            (qt, qdt)
        };
        let h = m.velocity_terms(&q, &qd);
        let mass = m.mass_matrix(&q);
        let mut scale: f64 = 1e-12;
        let mut fd_h = [0.0; 4];
        for i in 0..4 {
            let tau = 1e-5;
            let (qa, qda) = at(tau);
            let (qb, qdb) = at(-tau);
            let ddt = (dt_dqd(&qa, &qda, i) - dt_dqd(&qb, &qdb, i)) / (2.0 * tau);
            let dq = 1e-6;
            let (mut qa, mut qb) = (q, q);
            qa[i] += dq;
            qb[i] -= dq;
            let dt_dq = (t_of(&qa, &qd) - t_of(&qb, &qd)) / (2.0 * dq);
            let mqdd: f64 = (0..4).map(|j| mass[i][j] * qdd[j]).sum();
            fd_h[i] = ddt - dt_dq - mqdd;
            scale = scale.max(ddt.abs()).max(mqdd.abs());
        }
        for i in 0..4 {
            let e = relative_error(fd_h[i], h[i], scale);
            assert!(e <= 1e-6, "h[{i}] = {} vs FD {}: {e:e}", h[i], fd_h[i]);
        }
    }
}

/// Runs Table 1 (with `tweak`) for `seconds` and returns the diagnostics.
fn run(
    tweak: impl FnOnce(&mut FiveBarParams),
    method: Method,
    seconds: f64,
) -> crate::simulate::Diagnostics {
    let mut p = FiveBarParams::default();
    tweak(&mut p);
    let spec = crate::simulate::SimulationSpec {
        model: crate::simulate::Model::FiveBar(FiveBar::new(p).expect("valid")),
        method,
        window: TimeWindow {
            transient: 0.0,
            duration: seconds,
        },
        sampling: Sampling::Count(10),
        observables: vec!["x4".into()],
        lyapunov: None,
    };
    crate::simulate::simulate_simple(&spec)
        .expect("simulation")
        .diagnostics
}

const RK4_PAPER: Method = Method::Rk4 { step: 1e-5 };

#[test]
fn energy_balance_and_drift_over_one_second_at_300_rpm() {
    let cases = [
        ("none", Stabilisation::None, 1e-8),
        ("paper Baumgarte", Stabilisation::paper(1e-5), 1e-8),
        ("projection", Stabilisation::Projection, 1e-12),
    ];
    for (name, stabilisation, drift_bound) in cases {
        let d = run(|p| p.stabilisation = stabilisation, RK4_PAPER, 1.0);
        let c = d.constraints.expect("drift");
        let e = d.energy.expect("energy");
        assert!(
            c.max_position_residual_m <= drift_bound,
            "{name}: max |Phi| = {:e} m",
            c.max_position_residual_m
        );
        assert!(
            e.relative_residual <= 1e-6,
            "{name}: energy residual {:e} of {} J exchanged",
            e.relative_residual,
            e.exchanged_j
        );
        assert!(e.exchanged_j > 1.0, "{name}: the drive exchanges energy");
        assert_eq!(e.work_friction_j, 0.0);
    }
}

#[test]
fn friction_work_closes_the_balance() {
    for stabilisation in [Stabilisation::None, Stabilisation::Projection] {
        let d = run(
            |p| {
                p.stabilisation = stabilisation;
                p.slider_viscous = 0.5;
                p.slider_coulomb = 0.2;
                p.joint_viscous = 1e-4;
            },
            RK4_PAPER,
            1.0,
        );
        let e = d.energy.expect("energy");
        // Friction dissipates a visible share of what the motor puts in...
        assert!(e.work_friction_j < -0.01 * e.exchanged_j, "{e:?}");
        // ...and the balance, friction included, still closes.
        assert!(e.relative_residual <= 1e-6, "{e:?}");
        // Without the friction term it would not.
        let kinetic_change = e.final_kinetic_j - e.initial_kinetic_j;
        let without = (kinetic_change - e.work_motor_j - e.work_torques_j).abs();
        assert!(without > 1e3 * e.max_residual_j, "{e:?}");
    }
}

/// x4 sampled at `samples` evenly spaced crank angles over `revolutions`.
fn x4_over_crank_angle(p: FiveBarParams, revolutions: f64, samples: usize) -> Vec<f64> {
    let m = FiveBar::new(p).expect("valid");
    let duration = revolutions * m.crank_period();
    let grid = SampleGrid::new(
        &TimeWindow {
            transient: 0.0,
            duration,
        },
        &Sampling::Count(samples as u64),
        None,
    )
    .expect("grid");
    let method = Method::Dopri5(Dopri5Options {
        rtol: 1e-13,
        atol: 1e-13,
        ..Dopri5Options::default()
    });
    let mut x4 = Vec::new();
    drive(
        &m,
        method,
        m.initial_state(),
        duration,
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
    x4
}

#[test]
fn crank_speed_only_rescales_time_without_friction() {
    let at = |rpm: f64, friction: f64| {
        let p = FiveBarParams {
            omega_rpm: rpm,
            slider_viscous: friction,
            ..FiveBarParams::default()
        };
        x4_over_crank_angle(p, 2.0, 400)
    };
    let slow = at(300.0, 0.0);
    let fast = at(1200.0, 0.0);
    let gap = slow
        .iter()
        .zip(&fast)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(
        gap <= 1e-9,
        "x4(300 r/min, t) vs x4(1200 r/min, t/4): {gap:e} m"
    );

    let slow = at(300.0, 0.5);
    let fast = at(1200.0, 0.5);
    let gap = slow
        .iter()
        .zip(&fast)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(
        gap > 1e-6,
        "friction sets a time scale, yet the gap is {gap:e} m"
    );
}

#[test]
fn dopri5_matches_rk4_with_far_fewer_evaluations() {
    let x4_and_work = |method: Method| {
        let m = FiveBar::new(FiveBarParams::default()).expect("valid");
        let grid = SampleGrid::new(
            &TimeWindow {
                transient: 0.0,
                duration: 0.5,
            },
            &Sampling::Every(0.001),
            None,
        )
        .expect("grid");
        let mut x4 = Vec::new();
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
        (x4, stats)
    };
    let (rk4, rk4_stats) = x4_and_work(RK4_PAPER);
    let (dp, dp_stats) = x4_and_work(Method::Dopri5(Dopri5Options {
        rtol: 1e-10,
        atol: 1e-10,
        ..Dopri5Options::default()
    }));
    assert_eq!(rk4.len(), 501);
    let gap = rk4
        .iter()
        .zip(&dp)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(gap <= 1e-7, "x4 gap {gap:e} m");
    let ratio = rk4_stats.rhs_evaluations as f64 / dp_stats.rhs_evaluations as f64;
    assert!(
        ratio >= 10.0,
        "RK4 {} vs Dopri5 {} evaluations",
        rk4_stats.rhs_evaluations,
        dp_stats.rhs_evaluations
    );
}

#[test]
fn impossible_geometry_is_rejected_with_its_reason() {
    let with = |f: fn(&mut FiveBarParams)| {
        let mut p = FiveBarParams::default();
        f(&mut p);
        FiveBar::new(p)
    };
    assert!(matches!(
        with(|p| p.l3 = 0.2),
        Err(ModelError::LoopCanLock { .. })
    ));
    assert!(matches!(
        with(|p| p.l1 = 0.5),
        Err(ModelError::LoopCannotClose { .. })
    ));
    assert!(matches!(
        with(|p| p.l2 = -0.1),
        Err(ModelError::InvalidParameter { name: "l2", .. })
    ));
    assert!(matches!(
        with(|p| p.m4 = 0.0),
        Err(ModelError::InvalidParameter { name: "m4", .. })
    ));
    assert!(matches!(
        with(|p| p.omega_rpm = f64::NAN),
        Err(ModelError::InvalidParameter {
            name: "omega_rpm",
            ..
        })
    ));
    // The paper's whole optimisation range is valid: l2 = 0.48 - l3.
    for l3 in [0.01, 0.06, 0.151, 0.16] {
        let p = FiveBarParams {
            l3,
            l2: 0.48 - l3,
            ..FiveBarParams::default()
        };
        assert!(FiveBar::new(p).is_ok(), "l3 = {l3}");
    }
}

#[test]
fn initial_state_satisfies_the_constraints() {
    let m = FiveBar::new(FiveBarParams::default()).expect("valid");
    let y = m.initial_state();
    assert!(m.constraints(0.0, &y).iter().all(|v| v.abs() < 1e-15));
    assert!(m.constraint_rates(&y).iter().all(|v| v.abs() < 1e-13));
    // The motor torque is finite and the accelerations satisfy Phi_q q'' = gamma.
    let d = m.dynamics(0.0, &y).expect("dynamics");
    assert!(d.motor_torque.is_finite());
    assert_eq!(d.qdd[0], 0.0, "the crank turns at constant speed");
}
