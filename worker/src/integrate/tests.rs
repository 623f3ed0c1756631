//! Convergence-order tests on problems with known solutions.

use super::*;

/// y1' = y2, y2' = -y1 (a harmonic oscillator) and y3' = y3 cos t, whose
/// solutions from (1, 0, 1) at t = 0 are cos t, -sin t and exp(sin t).
struct Known;

impl OdeSystem<3> for Known {
    fn rhs(&self, t: f64, y: &[f64; 3], dydt: &mut [f64; 3]) -> Result<(), SystemError> {
        dydt[0] = y[1];
        dydt[1] = -y[0];
        dydt[2] = y[2] * t.cos();
        Ok(())
    }
}

fn exact(t: f64) -> [f64; 3] {
    [t.cos(), -t.sin(), t.sin().exp()]
}

fn max_error(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// Integrates to t_end = 2 with a fixed step h and returns the error there.
fn error_at_end(method: Method, h: f64) -> f64 {
    let t_end = 2.0;
    let mut solver = Solver::new(&Known, method, 0.0, exact(0.0)).expect("valid start");
    let steps = (t_end / h).round() as u64;
    for _ in 0..steps {
        solver.step(&Known).expect("step");
    }
    assert!((solver.t() - t_end).abs() < 1e-12);
    max_error(solver.y(), &exact(t_end))
}

/// Dopri5 forced to a fixed step: a tolerance no error can exceed and the
/// step pinned by initial and maximum step.
fn fixed_dopri(h: f64) -> Method {
    Method::Dopri5(Dopri5Options {
        rtol: 0.5,
        atol: 1e6,
        initial_step: Some(h),
        max_step: h,
        ..Dopri5Options::default()
    })
}

#[test]
fn rk4_is_fourth_order() {
    let mut previous = None;
    for h in [0.1, 0.05, 0.025, 0.0125] {
        let e = error_at_end(Method::Rk4 { step: h }, h);
        if let Some(p) = previous {
            let order = f64::log2(p / e);
            assert!(
                (3.85..4.15).contains(&order),
                "h = {h}: observed order {order}"
            );
        }
        previous = Some(e);
    }
}

#[test]
fn dopri5_is_fifth_order() {
    let mut previous = None;
    for h in [0.2, 0.1, 0.05, 0.025] {
        let e = error_at_end(fixed_dopri(h), h);
        if let Some(p) = previous {
            let order = f64::log2(p / e);
            assert!(
                (4.8..5.3).contains(&order),
                "h = {h}: observed order {order}"
            );
        }
        previous = Some(e);
    }
}

#[test]
fn dopri5_meets_its_tolerance_and_counts_its_work() {
    for rtol in [1e-6, 1e-9, 1e-12] {
        let method = Method::Dopri5(Dopri5Options {
            rtol,
            atol: rtol,
            ..Dopri5Options::default()
        });
        let mut solver = Solver::new(&Known, method, 0.0, exact(0.0)).expect("start");
        while solver.t() < 10.0 {
            solver.step(&Known).expect("step");
        }
        let e = max_error(solver.y(), &exact(solver.t()));
        // Global error over ~1.6 periods stays within a small multiple of
        // the local tolerance.
        assert!(e < 50.0 * rtol, "rtol {rtol}: error {e}");
        let s = solver.stats();
        // FSAL: six new evaluations per attempted step, plus the initial
        // derivative and the initial-step probe.
        assert_eq!(s.rhs_evaluations, 6 * (s.steps + s.rejected_steps) + 2);
    }
}

#[test]
fn dense_output_is_accurate_inside_steps() {
    let method = Method::Dopri5(Dopri5Options {
        rtol: 1e-10,
        atol: 1e-10,
        ..Dopri5Options::default()
    });
    let mut solver = Solver::new(&Known, method, 0.0, exact(0.0)).expect("start");
    let mut worst: f64 = 0.0;
    while solver.t() < 5.0 {
        solver.step(&Known).expect("step");
        let (a, b) = (solver.t_prev(), solver.t());
        for k in 1..10 {
            let t = a + (b - a) * k as f64 / 10.0;
            worst = worst.max(max_error(&solver.interpolate(t), &exact(t)));
        }
        assert_eq!(solver.interpolate(b), *solver.y());
    }
    assert!(worst < 1e-8, "dense output error {worst}");

    // RK4's Hermite interpolant is third order: halving h divides the
    // mid-step error by about 16 (the h^4 local term dominates).
    let mid_error = |h: f64| {
        let mut s = Solver::new(&Known, Method::Rk4 { step: h }, 0.0, exact(0.0)).expect("start");
        s.step(&Known).expect("step");
        max_error(&s.interpolate(0.5 * h), &exact(0.5 * h))
    };
    let ratio = mid_error(0.1) / mid_error(0.05);
    assert!((12.0..20.0).contains(&ratio), "Hermite ratio {ratio}");
}

/// Blows up in finite time: y' = y^2 from y(0) = 1 has y = 1 / (1 - t).
struct Blowup;

impl OdeSystem<1> for Blowup {
    fn rhs(&self, _t: f64, y: &[f64; 1], dydt: &mut [f64; 1]) -> Result<(), SystemError> {
        dydt[0] = y[0] * y[0];
        Ok(())
    }
}

#[test]
fn divergence_is_an_error_not_a_nan() {
    let mut solver = Solver::new(&Blowup, Method::Rk4 { step: 0.01 }, 0.0, [1.0]).expect("start");
    let err = loop {
        if let Err(e) = solver.step(&Blowup) {
            break e;
        }
        assert!(solver.t() < 10.0, "never diverged");
    };
    assert!(matches!(err, IntegrateError::Diverged { .. }), "{err}");

    let mut adaptive = Solver::new(
        &Blowup,
        Method::Dopri5(Dopri5Options::default()),
        0.0,
        [1.0],
    )
    .expect("start");
    let err = loop {
        if let Err(e) = adaptive.step(&Blowup) {
            break e;
        }
    };
    match err {
        IntegrateError::StepSizeUnderflow { t, .. } | IntegrateError::Diverged { t, .. } => {
            assert!((t - 1.0).abs() < 1e-3, "stopped at {t}")
        }
        other => panic!("unexpected {other}"),
    }
}

#[test]
fn invalid_settings_are_rejected() {
    let err = Solver::new(&Known, Method::Rk4 { step: 0.0 }, 0.0, exact(0.0)).unwrap_err();
    assert!(matches!(
        err,
        IntegrateError::InvalidSetting { name: "step", .. }
    ));
    let bad = Method::Dopri5(Dopri5Options {
        rtol: f64::NAN,
        ..Dopri5Options::default()
    });
    let err = Solver::new(&Known, bad, 0.0, exact(0.0)).unwrap_err();
    assert!(matches!(
        err,
        IntegrateError::InvalidSetting { name: "rtol", .. }
    ));
}
