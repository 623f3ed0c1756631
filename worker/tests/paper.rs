//! The paper's logistic and Duffing results, through the public job API
//! (docs/model.md sections 2 and 3 give the reference values used here).

use chaoslab_worker::control::{CancelToken, NoProgress};
use chaoslab_worker::study::{JobResult, Limits, RunContext, parse, run};
use serde_json::{Value, json};
use std::f64::consts::PI;

fn l_of(spec: Value) -> f64 {
    let job = parse(&spec, &Limits::default()).expect("valid spec");
    let cancel = CancelToken::new();
    let out = run(
        &job,
        RunContext {
            progress: &NoProgress,
            cancel: &cancel,
            checkpoint: None,
        },
    )
    .expect("runs");
    match out.result {
        JobResult::Simulate(s) => s.uniformity.l,
        _ => panic!("not a simulation"),
    }
}

fn logistic(r: f64) -> f64 {
    l_of(json!({
        "kind": "simulate",
        "model": { "type": "logistic", "r": r },
        "time": { "transient": 1000, "duration": 2000 }
    }))
}

#[test]
fn logistic_periodic_window_and_chaotic_bands() {
    let periodic = logistic(3.83);
    assert!(periodic < 1e-3, "L(3.83) = {periodic}");
    // docs/model.md: 0.48 at r = 3.9, 0.51 at r = 4.0.
    for r in [3.9, 4.0] {
        let l = logistic(r);
        assert!(l > 0.3, "L({r}) = {l}");
        assert!(l < 0.7, "L({r}) = {l}: a 1-D chaotic band scores about 1/2");
    }
}

#[test]
fn logistic_delay_embedding_lies_on_a_curve() {
    // (x_n, x_{n+1}) sits on the parabola: small L even in chaos (~0.002).
    let l = l_of(json!({
        "kind": "simulate",
        "model": { "type": "logistic", "r": 4.0 },
        "time": { "transient": 1000, "duration": 2000 },
        "portrait": { "x": "x", "y": "x_next" }
    }));
    assert!(l > 0.0 && l < 0.02, "L = {l}");
}

fn duffing(f: f64, transient_periods: f64) -> f64 {
    let h = PI / 50.0;
    l_of(json!({
        "kind": "simulate",
        "model": { "type": "duffing", "F": f },
        "integrator": { "method": "rk4", "step": h },
        "time": { "transient": transient_periods * 2.0 * PI, "duration": 3999.0 * h },
        "sampling": { "every": h }
    }))
}

#[test]
fn duffing_suppression_and_enhancement() {
    // F = 0.465 is a period-3 orbit whose Floquet multiplier is about 0.995
    // per forcing period: after docs/model.md's 300-period transient successive
    // loops still differ by ~1e-5, so L is small but not 0 (measured
    // 1.297e-6; scipy DOP853 at rtol 1e-12 gives 1.310e-6 on the same
    // samples). After 3000 periods the loops coincide to ~1e-12, and L
    // is exactly 0.
    let early = duffing(0.465, 300.0);
    assert!(early < 1e-5, "L(0.465, 300 periods) = {early}");
    assert_eq!(duffing(0.465, 3000.0), 0.0);
    let chaotic = duffing(0.493, 300.0);
    // docs/model.md: between 0.17 and 0.28 depending on the integrator.
    assert!(chaotic > 0.1, "L(0.493) = {chaotic}");
    assert!(chaotic < 0.4, "L(0.493) = {chaotic}");
}

#[test]
fn duffing_from_rest_is_closest_to_the_papers_numbers() {
    // The first 4000 steps from rest (no transient): docs/model.md measured
    // L = 0.011 at F = 0.465 (paper 0.01517) and 0.30 at F = 0.493
    // (paper 0.262).
    let h = PI / 50.0;
    let from_rest = |f: f64| {
        l_of(json!({
            "kind": "simulate",
            "model": { "type": "duffing", "F": f, "x0": 0.0, "y0": 0.0 },
            "integrator": { "method": "rk4", "step": h },
            "time": { "transient": 0.0, "duration": 3999.0 * h },
            "sampling": { "every": h }
        }))
    };
    let suppressed = from_rest(0.465);
    let enhanced = from_rest(0.493);
    assert!(
        (0.008..0.015).contains(&suppressed),
        "L(0.465) = {suppressed}"
    );
    assert!((0.25..0.35).contains(&enhanced), "L(0.493) = {enhanced}");
}

#[test]
fn stroboscopic_samples_of_chaos_are_sparse() {
    // docs/model.md: 2000 Poincare points of the chaotic attractor score ~0.007.
    let l = l_of(json!({
        "kind": "simulate",
        "model": { "type": "duffing", "F": 0.493 },
        "time": { "transient": 600.0 * PI, "duration": 2000.0 * 2.0 * PI },
        "sampling": { "poincare": true }
    }));
    assert!(l > 0.001 && l < 0.05, "L = {l}");
}

#[test]
fn a_periodic_orbit_scores_zero_with_either_integrator() {
    let h = PI / 50.0;
    for integrator in [
        json!({ "method": "rk4", "step": h }),
        json!({ "method": "dopri5", "rtol": 1e-10, "atol": 1e-10 }),
    ] {
        let l = l_of(json!({
            "kind": "simulate",
            "model": { "type": "duffing", "F": 0.47 },
            "integrator": integrator,
            "time": { "transient": 600.0 * PI, "duration": 3999.0 * h },
            "sampling": { "every": h }
        }));
        assert_eq!(l, 0.0, "{integrator}");
    }
}
