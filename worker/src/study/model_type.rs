//! The model types of the v1 contract and what a job may ask of each:
//! its name, its parameters, its observables and their units, its default
//! portrait.
//!
//! The table every part of a spec is checked against (the model object,
//! a sweep's axes, a swarm's bounds, the portrait's axes, the indicators'
//! observables), and what a result names its model by; so it sits beneath
//! the spec and the job kinds, reading nothing of the study but the
//! models' own tables. How a model's time is counted is beside it, in
//! `clock`.

use crate::model::{Duffing, FiveBar, FiveBarConfig, Henon, Logistic, Lorenz, ParameterInfo};
use serde::{Deserialize, Serialize};

/// The model types of the v1 contract.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelType {
    FiveBar,
    Duffing,
    Logistic,
    Henon,
    Lorenz,
}

impl ModelType {
    pub const ALL: [ModelType; 5] = [
        ModelType::FiveBar,
        ModelType::Duffing,
        ModelType::Logistic,
        ModelType::Henon,
        ModelType::Lorenz,
    ];

    pub fn name(self) -> &'static str {
        match self {
            ModelType::FiveBar => "five_bar",
            ModelType::Duffing => "duffing",
            ModelType::Logistic => "logistic",
            ModelType::Henon => "henon",
            ModelType::Lorenz => "lorenz",
        }
    }

    /// The model type named `name` (as `type` states it).
    pub(crate) fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.name() == name)
    }

    /// Whether the model is a map (iterated, time in iterations).
    pub fn is_map(self) -> bool {
        matches!(self, ModelType::Logistic | ModelType::Henon)
    }

    /// The unit of Lyapunov exponents: per second, per (dimensionless)
    /// time unit, or per iteration.
    pub fn exponent_unit(self) -> &'static str {
        match self {
            ModelType::FiveBar => "1/s",
            ModelType::Duffing | ModelType::Lorenz => "1/time unit",
            ModelType::Logistic | ModelType::Henon => "1/iteration",
        }
    }

    /// Every model's name, for messages: `five_bar, duffing, ...`.
    pub(crate) fn names() -> String {
        Self::ALL.map(Self::name).join(", ")
    }

    /// The numeric parameters a job may set, sweep or optimise.
    pub fn parameters(self) -> &'static [ParameterInfo] {
        match self {
            ModelType::FiveBar => FiveBarConfig::PARAMETERS,
            ModelType::Duffing => Duffing::PARAMETERS,
            ModelType::Logistic => Logistic::PARAMETERS,
            ModelType::Henon => Henon::PARAMETERS,
            ModelType::Lorenz => Lorenz::PARAMETERS,
        }
    }

    /// Observable names.
    pub fn observables(self) -> &'static [&'static str] {
        match self {
            ModelType::FiveBar => FiveBar::OBSERVABLES,
            ModelType::Duffing => Duffing::OBSERVABLES,
            ModelType::Logistic => Logistic::OBSERVABLES,
            ModelType::Henon => Henon::OBSERVABLES,
            ModelType::Lorenz => Lorenz::OBSERVABLES,
        }
    }

    /// The unit of an observable, for labels and CSV headers.
    pub fn unit(self, observable: &str) -> &'static str {
        match (self, observable) {
            (ModelType::FiveBar, "t") => "s",
            (ModelType::FiveBar, "theta1" | "theta2" | "theta3") => "rad",
            (ModelType::FiveBar, "theta1_dot" | "theta2_dot" | "theta3_dot") => "rad/s",
            (ModelType::FiveBar, "x4") => "m",
            (ModelType::FiveBar, "x4_dm") => "dm",
            (ModelType::FiveBar, "x4_dot") => "m/s",
            (ModelType::FiveBar, "torque") => "N m",
            (ModelType::FiveBar, "energy") => "J",
            _ => "1",
        }
    }

    /// The default phase portrait: the paper's (x4 in dm, x4'), Duffing's
    /// (x, y), the logistic map's 1-D iterates (docs/model.md section 2),
    /// the Henon attractor in its plane and Lorenz's butterfly in (x, z).
    pub fn default_portrait(self) -> &'static [&'static str] {
        match self {
            ModelType::FiveBar => &["x4_dm", "x4_dot"],
            ModelType::Duffing => &["x", "y"],
            ModelType::Logistic => &["x"],
            ModelType::Henon => &["x", "y"],
            ModelType::Lorenz => &["x", "z"],
        }
    }
}
