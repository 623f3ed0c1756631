//! How the solver layer fails: a system that cannot be evaluated
//! ([`SystemError`]) and an integration that stops early
//! ([`IntegrateError`]).
//!
//! The solvers call a system's right-hand side, projection and tangent
//! dynamics and pass on whatever those raise, so the type those raise is
//! the solver layer's own: the models (in `model`, which sits above this
//! layer) report their evaluation failures in these terms (the constrained
//! mechanism's singular Jacobian or failed projection, a setting a run
//! cannot use), and the integrators never learn which model they step. A
//! model's construction errors (`model::ModelError`) stay with the model,
//! which is built and checked before any integration starts. The messages
//! are the ones users see in failed points and jobs.

/// Why a system cannot be evaluated at a state: what
/// [`OdeSystem::rhs`](super::OdeSystem::rhs),
/// [`OdeSystem::project`](super::OdeSystem::project) and the tangent
/// dynamics ([`TangentSystem`](super::TangentSystem)) may raise.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SystemError {
    /// A setting the system cannot be evaluated with (the storage of its
    /// tangent vectors, a re-orthonormalisation that failed).
    #[error("parameter `{name}` = {value}: {reason}")]
    InvalidParameter {
        name: &'static str,
        value: f64,
        reason: &'static str,
    },
    /// A constrained system whose constraint Jacobian lost rank.
    #[error("the constraint Jacobian is singular (the mechanism is at a locking position)")]
    SingularConstraints,
    /// A constrained system whose state could not be put back onto its
    /// constraint manifold.
    #[error("projection onto the constraints did not converge (|Phi| = {residual:e} m)")]
    ProjectionFailed { residual: f64 },
}

/// Why an integration stopped early.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IntegrateError {
    /// The system itself failed at time `t`.
    #[error("at t = {t}: {source}")]
    Model {
        t: f64,
        #[source]
        source: SystemError,
    },
    #[error("the solution diverged at t = {t}: state component {component} is {value}")]
    Diverged {
        t: f64,
        component: usize,
        value: f64,
    },
    #[error(
        "step size underflow at t = {t}: the controller asked for h = {step:e}, below the minimum {min_step:e}"
    )]
    StepSizeUnderflow { t: f64, step: f64, min_step: f64 },
    #[error("step limit reached at t = {t}: {steps} steps taken")]
    TooManySteps { t: f64, steps: u64 },
    #[error("invalid integrator setting `{name}` = {value}: {reason}")]
    InvalidSetting {
        name: &'static str,
        value: f64,
        reason: &'static str,
    },
}
