//! The dynamical systems chaoslab studies (docs/model.md sections 2 to 4).
//!
//! Each model is a plain struct of physical parameters, checked when it is
//! built ([`FiveBar::new`] and friends return structured errors), so the
//! integrators and the studies never see an impossible mechanism. Flows
//! implement [`crate::integrate::OdeSystem`]; the logistic map is iterated
//! directly. Observables are looked up by the names of the v1 contract.

pub mod duffing;
pub mod five_bar;
pub mod logistic;

pub use duffing::Duffing;
pub use five_bar::{FiveBar, FiveBarConfig, FiveBarParams, ParameterInfo, Stabilisation};
pub use logistic::Logistic;

/// Why a model cannot be built or evaluated.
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
    #[error("the constraint Jacobian is singular (the mechanism is at a locking position)")]
    SingularConstraints,
    #[error("projection onto the constraints did not converge (|Phi| = {residual:e} m)")]
    ProjectionFailed { residual: f64 },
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
