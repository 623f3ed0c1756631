//! Results of real, small jobs for the plot and export tests.
//!
//! Plots and tables are tested on what chaoslab-worker really writes, not on
//! hand-made JSON that could drift from it: each fixture runs a job through
//! `study::parse` and `study::run` once per test binary (they take well
//! under a second together) and hands out its result JSON. Failed sweep
//! points are the one thing a small, fast job does not produce on demand,
//! so [`with_failed_point`] turns a real point into a failed one exactly as
//! the worker writes it.

use chaoslab_worker::control::{CancelToken, NoProgress};
use chaoslab_worker::study::{Limits, RunContext, parse, run};
use serde_json::{Value, json};
use std::sync::OnceLock;

pub(crate) fn run_job(spec: &Value) -> Value {
    let job = parse(spec, &Limits::default()).expect("valid spec");
    let cancel = CancelToken::new();
    let context = RunContext {
        progress: &NoProgress,
        cancel: &cancel,
        checkpoint: None,
    };
    let output = run(&job, context).expect("the job runs");
    serde_json::to_value(&output.result).expect("results serialise")
}

macro_rules! fixture {
    ($name:ident, $spec:expr) => {
        pub(crate) fn $name() -> &'static Value {
            static RESULT: OnceLock<Value> = OnceLock::new();
            RESULT.get_or_init(|| run_job(&$spec))
        }
    };
}

fixture!(
    five_bar_simulate,
    json!({
        "kind": "simulate",
        "model": { "type": "five_bar", "total_length": 0.48, "l3": 0.06 },
        "time": { "transient": 0.1, "duration": 0.2 },
        "sampling": { "count": 500 },
        "observables": ["t", "x4_dm", "x4_dot", "torque"]
    })
);

fixture!(
    five_bar_every_observable,
    json!({
        "kind": "simulate",
        "model": { "type": "five_bar", "total_length": 0.48 },
        "time": { "transient": 0.05, "duration": 0.1 },
        "sampling": { "count": 100 },
        "observables": ["t", "theta1", "theta2", "theta3", "theta1_dot", "theta2_dot",
                        "theta3_dot", "x4", "x4_dm", "x4_dot", "torque", "energy"]
    })
);

fixture!(
    duffing_simulate,
    json!({
        "kind": "simulate",
        "model": { "type": "duffing", "F": 0.5 },
        "time": { "transient": 50.0, "duration": 400.0 },
        "sampling": { "count": 10000 }
    })
);

fixture!(
    logistic_simulate,
    json!({
        "kind": "simulate",
        "model": { "type": "logistic", "r": 3.9 },
        "time": { "transient": 100, "duration": 300 }
    })
);

// More points than an SVG may hold, to see the thinning said out loud.
fixture!(
    long_logistic_simulate,
    json!({
        "kind": "simulate",
        "model": { "type": "logistic", "r": 3.9 },
        "time": { "transient": 100, "duration": 70000 }
    })
);

fixture!(
    logistic_sweep,
    json!({
        "kind": "sweep",
        "base": { "model": { "type": "logistic" }, "time": { "transient": 300, "duration": 200 } },
        "axes": [ { "param": "r", "from": 2.8, "to": 4.0, "count": 25 } ],
        "bifurcation": { "observable": "x", "max_points": 40 }
    })
);

fixture!(
    five_bar_sweep,
    json!({
        "kind": "sweep",
        "base": {
            "model": { "type": "five_bar", "total_length": 0.48 },
            "time": { "transient": 0.1, "duration": 0.2 },
            "sampling": { "count": 200 }
        },
        "axes": [ { "param": "omega_rpm", "values": [200, 300] },
                  { "param": "l3", "values": [0.03, 0.06, 0.151] } ]
    })
);

fixture!(
    duffing_sweep_3d,
    json!({
        "kind": "sweep",
        "base": { "model": { "type": "duffing" }, "time": { "transient": 20.0, "duration": 40.0 },
                  "sampling": { "count": 200 } },
        "axes": [ { "param": "F", "values": [0.3, 0.5] },
                  { "param": "r", "values": [0.5, 1.0, 1.5] },
                  { "param": "k", "values": [0.5, 1.0] } ]
    })
);

fixture!(
    five_bar_optimize,
    json!({
        "kind": "optimize",
        "base": {
            "model": { "type": "five_bar", "total_length": 0.48 },
            "time": { "transient": 0.1, "duration": 0.2 },
            "sampling": { "count": 200 }
        },
        "parameters": [ { "param": "omega_rpm", "min": 40, "max": 400 },
                        { "param": "l3", "min": 0.01, "max": 0.16 } ],
        "goal": "maximize",
        "swarm": { "particles": 4, "iterations": 2, "seed": 5 }
    })
);

// Chaos indicators: a logistic sweep through periodic windows and
// chaotic bands, with its bifurcation diagram.
fixture!(
    logistic_sweep_indicators,
    json!({
        "kind": "sweep",
        "base": { "model": { "type": "logistic" }, "time": { "transient": 500, "duration": 1000 },
                  "indicators": { "lyapunov": {}, "zero_one": { "c_count": 20 },
                                  "permutation_entropy": { "order": 4 } } },
        "axes": [ { "param": "r", "from": 3.5, "to": 4.0, "count": 11 } ],
        "bifurcation": { "observable": "x", "max_points": 30 }
    })
);

fixture!(
    duffing_sweep_indicators,
    json!({
        "kind": "sweep",
        "base": { "model": { "type": "duffing" }, "time": { "transient": 20.0, "duration": 40.0 },
                  "sampling": { "count": 200 }, "indicators": { "lyapunov": { "exponents": 2 } } },
        "axes": [ { "param": "F", "values": [0.3, 0.5] }, { "param": "r", "values": [0.5, 1.0, 1.5] } ]
    })
);

fixture!(
    henon_simulate_lyapunov,
    json!({
        "kind": "simulate",
        "model": { "type": "henon" },
        "time": { "transient": 100, "duration": 2000 },
        "indicators": { "lyapunov": { "exponents": 2 } }
    })
);

fixture!(
    logistic_optimize_lyapunov,
    json!({
        "kind": "optimize",
        "base": { "model": { "type": "logistic" }, "time": { "transient": 100, "duration": 500 },
                  "indicators": { "lyapunov": {} } },
        "parameters": [ { "param": "r", "min": 3.5, "max": 4.0 } ],
        "goal": "maximize",
        "objective": { "indicator": "lyapunov" },
        "swarm": { "particles": 4, "iterations": 3, "seed": 1 }
    })
);

fixture!(analyze_series, {
    let t: Vec<f64> = (0..800).map(|i| f64::from(i) * 0.01).collect();
    let x: Vec<f64> = t
        .iter()
        .map(|t| (2.0 * t).sin() + 0.4 * (5.3 * t).cos())
        .collect();
    json!({ "kind": "analyze", "series": { "t": t, "x": x } })
});

fixture!(
    analyze_points,
    json!({ "kind": "analyze", "points": [[0.1, 0.2], [0.3, 0.5], [0.7, 0.1], [0.9, 0.8]] })
);

/// A copy of a sweep result with grid point `flat` failed, as the worker
/// writes a failed point: status, error, no uniformity, diagnostics,
/// bifurcation or indicators, a null L and null indicator grid cells, and
/// the failure counted.
pub(crate) fn with_failed_point(result: &Value, flat: usize, error: &str) -> Value {
    let mut result = result.clone();
    let point = &mut result["points"][flat];
    let object = point.as_object_mut().expect("a point is an object");
    for key in ["uniformity", "diagnostics", "bifurcation", "indicators"] {
        object.remove(key);
    }
    object.insert("status".into(), json!("failed"));
    object.insert("error".into(), json!(error));
    result["L"][flat] = Value::Null;
    if let Some(grids) = result.get_mut("indicators").and_then(Value::as_object_mut) {
        for grid in grids.values_mut() {
            grid[flat] = Value::Null;
        }
    }
    let failed = result["failed"].as_u64().expect("a count") + 1;
    result["failed"] = json!(failed);
    result
}
