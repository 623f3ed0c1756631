//! What a simulation spec gets for what it leaves out, per model: the one
//! place these defaults are written (docs/model.md section 7).
//!
//! A model's physical defaults live with the model (`Duffing::PAPER`,
//! `FiveBarParams::TABLE_1`, read by each `PARAMETERS` table); the
//! defaults here are the study's: which integrator and step, which time
//! window, how the run is sampled and which portrait is scored. The
//! planner (`spec::plan_simulation`) and the work model's blame message
//! both read them from here, so a default cannot differ between the run
//! and the explanation of its cost.

use super::model_type::ModelType;
use crate::integrate::{Dopri5Options, Method};
use crate::model::Stabilisation;
use crate::simulate::{Model, Sampling, TimeWindow};
use std::f64::consts::PI;

/// The paper's RK4 step for Duffing, pi/50 (docs/model.md section 3).
pub const DUFFING_STEP: f64 = PI / 50.0;

/// RK4's step for the five-bar when a job picks rk4 without a step: the
/// paper's 1e-5 s.
pub const FIVE_BAR_RK4_STEP: f64 = 1e-5;

/// RK4's default step for Lorenz: 0.005, the step of the cost benchmark
/// (RK4's error in the largest exponent is then below 1e-4).
pub const LORENZ_STEP: f64 = 0.005;

/// Samples a flow keeps by default when its step does not set the grid.
pub const DEFAULT_SAMPLE_COUNT: u64 = 4000;

/// RK4's step when a job names rk4 but gives no step (a map's "step" is
/// one iteration).
pub fn rk4_step(model_type: ModelType) -> f64 {
    match model_type {
        ModelType::FiveBar => FIVE_BAR_RK4_STEP,
        ModelType::Lorenz => LORENZ_STEP,
        ModelType::Duffing => DUFFING_STEP,
        ModelType::Logistic | ModelType::Henon => 1.0,
    }
}

/// The integrator and drift control of a spec without `integrator`: the
/// paper's RK4 step for Duffing; for the five-bar, Dormand-Prince at a
/// tolerance that agrees with RK4 h = 1e-5 to 1e-7 m at a twentieth of the
/// work, bounded by the per-simulation step limit, with projection.
pub fn integrator(model_type: ModelType, max_steps: u64) -> (Method, Stabilisation) {
    match model_type {
        ModelType::FiveBar => (
            Method::Dopri5(Dopri5Options {
                rtol: 1e-9,
                atol: 1e-9,
                max_steps,
                ..Dopri5Options::default()
            }),
            Stabilisation::Projection,
        ),
        other => (
            Method::Rk4 {
                step: rk4_step(other),
            },
            Stabilisation::None,
        ),
    }
}

/// The five-bar's drift control when an integrator is given without one.
pub const STABILISATION: Stabilisation = Stabilisation::Projection;

/// The time window of a spec without `time`.
pub fn window(model: &Model) -> TimeWindow {
    match model {
        // Discard 2 s, then 100 crank revolutions.
        Model::FiveBar(m) => TimeWindow {
            transient: 2.0,
            duration: 100.0 * m.crank_period(),
        },
        // 300 forcing periods, then 4000 steps of pi/50.
        Model::Duffing(d) => TimeWindow {
            transient: 300.0 * d.forcing_period(),
            duration: 4000.0 * DUFFING_STEP,
        },
        // The paper iterates 2000 times per r; Henon alike.
        Model::Logistic(_) | Model::Henon(_) => TimeWindow {
            transient: 1000.0,
            duration: 2000.0,
        },
        // 100 time units onto the attractor, then 1000 (some 900
        // e-foldings of the largest exponent).
        Model::Lorenz(_) => TimeWindow {
            transient: 100.0,
            duration: 1000.0,
        },
    }
}

/// The sampling of a spec without `sampling`: every iterate of a map,
/// every RK4 step of Duffing (the paper's portraits), else a fixed count.
pub fn sampling(model_type: ModelType, method: &Method) -> Sampling {
    match (model_type, method) {
        (ModelType::Logistic | ModelType::Henon, _) => Sampling::Every(1.0),
        (ModelType::Duffing, Method::Rk4 { step }) => Sampling::Every(*step),
        _ => Sampling::Count(DEFAULT_SAMPLE_COUNT),
    }
}

/// The observables a spec without `observables` samples beside its
/// portrait's axes: the time (or the iterate's index).
pub fn clock(model_type: ModelType) -> &'static str {
    if model_type.is_map() { "n" } else { "t" }
}
