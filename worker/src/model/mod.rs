//! The dynamical systems chaoslab studies (docs/model.md sections 2 to 4, and 9 for the tangent dynamics).
//!
//! Each model is a plain struct of physical parameters, checked when it is
//! built ([`FiveBar::new`] and friends return structured errors), so the
//! integrators and the studies never see an impossible mechanism. Flows
//! implement [`crate::integrate::OdeSystem`] and, beside their right-hand
//! side, its Jacobian-vector product
//! ([`crate::integrate::TangentSystem`]); maps implement [`IteratedMap`],
//! the map and its tangent map (and, for SIMD lanes,
//! [`crate::integrate::LaneMap`]). Those traits, and the error a model
//! raises while it is evaluated ([`crate::integrate::SystemError`]), belong
//! to the solver layer, which this module depends on and which never names
//! a model. Observables are looked up by the names of
//! the v1 contract. The logistic map (docs/model.md section 2), Duffing
//! (section 3) and the five-bar (section 4) are the paper's; the Henon map
//! and the Lorenz system are the calibration systems of the chaos
//! indicators (their Lyapunov spectra are textbook values).

pub mod duffing;
pub mod five_bar;
pub mod henon;
pub mod logistic;
pub mod lorenz;

pub use duffing::Duffing;
pub use five_bar::{FiveBar, FiveBarConfig, FiveBarParams, ParameterInfo, Stabilisation};
pub use henon::Henon;
pub use logistic::Logistic;
pub use lorenz::Lorenz;

// The maps' trait lives in the solver layer, beside the flows'.
pub use crate::integrate::IteratedMap;

/// Why a model cannot be built. (What fails once it is built, while it is
/// evaluated, is the solver layer's [`crate::integrate::SystemError`].)
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    #[error("parameter `{name}` = {value}: {reason}")]
    InvalidParameter {
        name: &'static str,
        value: f64,
        reason: &'static str,
    },
    #[error(
        "the loop cannot close: the crank (l1 = {l1} m) is longer than links 2 and 3 together ({l2} m + {l3} m)"
    )]
    LoopCannotClose { l1: f64, l2: f64, l3: f64 },
    #[error(
        "the loop can lock: with l1 = {l1} m >= |l2 - l3| = {gap} m links 2 and 3 can both stand vertical, where the constraint Jacobian loses rank"
    )]
    LoopCanLock { l1: f64, l2: f64, l3: f64, gap: f64 },
}

/// Checks that a parameter is finite and strictly positive.
pub(crate) fn positive(name: &'static str, value: f64) -> Result<f64, ModelError> {
    if value.is_finite() && value > 0.0 {
        Ok(value)
    } else {
        Err(ModelError::InvalidParameter {
            name,
            value,
            reason: "must be a positive finite number",
        })
    }
}

/// Checks that a parameter is finite.
pub(crate) fn finite(name: &'static str, value: f64) -> Result<f64, ModelError> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(ModelError::InvalidParameter {
            name,
            value,
            reason: "must be a finite number",
        })
    }
}

/// Checks that a parameter is finite and not negative.
pub(crate) fn non_negative(name: &'static str, value: f64) -> Result<f64, ModelError> {
    if value.is_finite() && value >= 0.0 {
        Ok(value)
    } else {
        Err(ModelError::InvalidParameter {
            name,
            value,
            reason: "must be a non-negative finite number",
        })
    }
}
