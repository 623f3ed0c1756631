//! The Figure 7-sized sweep the thread-scaling and Dormand-Prince-lane
//! benches both time (docs/BENCHMARKS.md): one spec, so their figures stay
//! about the same work.

/// 37 crank speeds (40 to 400 r/min) x 11 values of l3 (0.01 to 0.16 m,
/// l2 = 0.48 - l3): 407 five-bar simulations, Dormand-Prince 1e-9 with the
/// default projection, 0.5 s transient, 1 s sampled at 2000 points.
pub fn sized_sweep() -> serde_json::Value {
    serde_json::json!({
        "kind": "sweep",
        "base": {
            "model": { "type": "five_bar", "total_length": 0.48 },
            "integrator": { "method": "dopri5", "rtol": 1e-9, "atol": 1e-9 },
            "time": { "transient": 0.5, "duration": 1.0 },
            "sampling": { "count": 2000 },
            "portrait": { "x": "x4_dm", "y": "x4_dot" }
        },
        "axes": [
            { "param": "omega_rpm", "from": 40, "to": 400, "count": 37 },
            { "param": "l3", "from": 0.01, "to": 0.16, "count": 11 }
        ]
    })
}
