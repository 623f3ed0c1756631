//! The five-bar's parameters: as a job states them ([`FiveBarConfig`],
//! every one optional, with the couplings of lengths, masses and
//! inertias), as the mechanism takes them ([`FiveBarParams`], checked by
//! [`super::FiveBar::new`]), and the drift control ([`Stabilisation`]).
//!
//! Apart from the equations because they are read without them: the
//! parameter table is what `/v1/models` lists and what sweeps and swarms
//! vary by name, and Table 1 is written here once for all of them.

use crate::model::{ModelError, finite};
use serde::{Deserialize, Serialize};

/// How the constraint drift of the index-reduced equations is controlled.
/// (A job states it as `integrator.stabilisation`; `study::spec` reads that
/// form, including the named preset, into this one.)
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Stabilisation {
    /// Plain index-1 equations: drift grows with the integration error.
    None,
    /// Phi'' = -2 alpha Phi' - beta^2 Phi (alpha in 1/s, beta in 1/s).
    Baumgarte { alpha: f64, beta: f64 },
    /// Newton projection of positions, then of velocities, onto the
    /// constraint manifold after every accepted step.
    Projection,
}

impl Stabilisation {
    /// The paper's values for RK4 with step `h`: Phi'' = -(2/h) Phi' - (1/h)
    /// Phi, i.e. alpha = 1/h and beta^2 = 1/h. They only suit fixed-step RK4
    /// near that h (the fast mode sits at -2/h, inside RK4's stability
    /// interval only while h stays the same).
    pub fn paper(h: f64) -> Self {
        Stabilisation::Baumgarte {
            alpha: 1.0 / h,
            beta: (1.0 / h).sqrt(),
        }
    }
}

/// Every physical parameter of the mechanism, in SI units except the crank
/// speed, which is given in r/min as researchers state it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FiveBarParams {
    /// Link lengths (m).
    pub l1: f64,
    pub l2: f64,
    pub l3: f64,
    /// Link and slider masses (kg).
    pub m1: f64,
    pub m2: f64,
    pub m3: f64,
    pub m4: f64,
    /// Link moments of inertia about their centres of mass (kg m^2).
    pub j1: f64,
    pub j2: f64,
    pub j3: f64,
    /// Crank speed (r/min).
    pub omega_rpm: f64,
    /// Constant torques on links 2 and 3, Mr2 and Mr3 (N m).
    pub torque2: f64,
    pub torque3: f64,
    /// Viscous friction on the slider (N s/m).
    pub slider_viscous: f64,
    /// Coulomb friction force on the slider (N), smoothed as
    /// F tanh(v / coulomb_velocity) so that the right-hand side stays smooth.
    pub slider_coulomb: f64,
    /// Speed below which Coulomb friction is smoothed (m/s).
    pub coulomb_velocity: f64,
    /// Viscous friction in each of the four revolute joints (N m s).
    pub joint_viscous: f64,
    /// Constraint-drift control.
    pub stabilisation: Stabilisation,
}

impl FiveBarParams {
    /// Table 1 of the paper at 300 r/min, frictionless, with projection:
    /// the one place the five-bar's defaults are written.
    /// [`FiveBarConfig::PARAMETERS`] and [`FiveBarConfig::resolve`] both
    /// read them from here.
    pub const TABLE_1: FiveBarParams = FiveBarParams {
        l1: 0.14,
        l2: 0.32,
        l3: 0.16,
        m1: 0.131,
        m2: 0.3,
        m3: 0.15,
        m4: 0.698,
        j1: 4.684e-5,
        j2: 1.0706e-4,
        j3: 5.353e-5,
        omega_rpm: 300.0,
        torque2: 0.0,
        torque3: 0.0,
        slider_viscous: 0.0,
        slider_coulomb: 0.0,
        coulomb_velocity: 0.01,
        joint_viscous: 0.0,
        stabilisation: Stabilisation::Projection,
    };
}

impl Default for FiveBarParams {
    fn default() -> Self {
        Self::TABLE_1
    }
}

/// The five-bar as a job states it: every parameter optional, defaults from
/// Table 1. A link's mass and inertia follow its length unless they are
/// given, each in proportion to that link's own Table 1 values
/// (m_i = m_i,table * l_i / l_i,table): the per-metre figures are nearly but
/// not quite shared (links 2 and 3 carry 0.9375 kg/m, link 1
/// 0.131 / 0.14 = 0.9357 kg/m), so no single density is assumed.
/// `total_length` couples l2 = total_length - l3, the paper's
/// l2 = 0.48 - l3.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FiveBarConfig {
    pub l1: Option<f64>,
    pub l2: Option<f64>,
    pub l3: Option<f64>,
    pub m1: Option<f64>,
    pub m2: Option<f64>,
    pub m3: Option<f64>,
    pub m4: Option<f64>,
    pub j1: Option<f64>,
    pub j2: Option<f64>,
    pub j3: Option<f64>,
    pub omega_rpm: Option<f64>,
    pub torque2: Option<f64>,
    pub torque3: Option<f64>,
    pub slider_viscous: Option<f64>,
    pub slider_coulomb: Option<f64>,
    pub coulomb_velocity: Option<f64>,
    pub joint_viscous: Option<f64>,
    pub total_length: Option<f64>,
}

/// A model parameter as `/v1/models` describes it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ParameterInfo {
    pub name: &'static str,
    pub unit: &'static str,
    /// `None` where the default is derived (a mass from its length...).
    pub default: Option<f64>,
    pub description: &'static str,
}

impl FiveBarConfig {
    /// The parameters a job may set (and a sweep or swarm may vary).
    pub const PARAMETERS: &'static [ParameterInfo] = &[
        ParameterInfo {
            name: "l1",
            unit: "m",
            default: Some(FiveBarParams::TABLE_1.l1),
            description: "crank length",
        },
        ParameterInfo {
            name: "l2",
            unit: "m",
            default: Some(FiveBarParams::TABLE_1.l2),
            description: "coupler length (total_length - l3 when total_length is given)",
        },
        ParameterInfo {
            name: "l3",
            unit: "m",
            default: Some(FiveBarParams::TABLE_1.l3),
            description: "rocker length",
        },
        ParameterInfo {
            name: "m1",
            unit: "kg",
            default: None,
            description: "crank mass (unless given, follows l1 in proportion to Table 1)",
        },
        ParameterInfo {
            name: "m2",
            unit: "kg",
            default: None,
            description: "coupler mass (unless given, follows l2 in proportion to Table 1)",
        },
        ParameterInfo {
            name: "m3",
            unit: "kg",
            default: None,
            description: "rocker mass (unless given, follows l3 in proportion to Table 1)",
        },
        ParameterInfo {
            name: "m4",
            unit: "kg",
            default: Some(FiveBarParams::TABLE_1.m4),
            description: "slider mass",
        },
        ParameterInfo {
            name: "j1",
            unit: "kg m^2",
            default: None,
            description: "crank inertia about its centre (unless given, follows l1 in proportion to Table 1)",
        },
        ParameterInfo {
            name: "j2",
            unit: "kg m^2",
            default: None,
            description: "coupler inertia about its centre (unless given, follows l2 in proportion to Table 1)",
        },
        ParameterInfo {
            name: "j3",
            unit: "kg m^2",
            default: None,
            description: "rocker inertia about its centre (unless given, follows l3 in proportion to Table 1)",
        },
        ParameterInfo {
            name: "omega_rpm",
            unit: "r/min",
            default: Some(FiveBarParams::TABLE_1.omega_rpm),
            description: "crank speed",
        },
        ParameterInfo {
            name: "torque2",
            unit: "N m",
            default: Some(FiveBarParams::TABLE_1.torque2),
            description: "constant torque Mr2 on link 2",
        },
        ParameterInfo {
            name: "torque3",
            unit: "N m",
            default: Some(FiveBarParams::TABLE_1.torque3),
            description: "constant torque Mr3 on link 3",
        },
        ParameterInfo {
            name: "slider_viscous",
            unit: "N s/m",
            default: Some(FiveBarParams::TABLE_1.slider_viscous),
            description: "viscous friction on the slider",
        },
        ParameterInfo {
            name: "slider_coulomb",
            unit: "N",
            default: Some(FiveBarParams::TABLE_1.slider_coulomb),
            description: "Coulomb friction on the slider, smoothed as F tanh(v / coulomb_velocity)",
        },
        ParameterInfo {
            name: "coulomb_velocity",
            unit: "m/s",
            default: Some(FiveBarParams::TABLE_1.coulomb_velocity),
            description: "speed below which Coulomb friction is smoothed",
        },
        ParameterInfo {
            name: "joint_viscous",
            unit: "N m s",
            default: Some(FiveBarParams::TABLE_1.joint_viscous),
            description: "viscous friction in each revolute joint",
        },
        ParameterInfo {
            name: "total_length",
            unit: "m",
            default: None,
            description: "when given, l2 = total_length - l3",
        },
    ];

    /// Resolves the defaults and builds the mechanism's parameters
    /// (validated by [`super::FiveBar::new`]).
    pub fn resolve(&self, stabilisation: Stabilisation) -> Result<FiveBarParams, ModelError> {
        let table = FiveBarParams::TABLE_1;
        let l1 = self.l1.unwrap_or(table.l1);
        let l3 = self.l3.unwrap_or(table.l3);
        let l2 = match (self.l2, self.total_length) {
            (Some(_), Some(total)) => {
                return Err(ModelError::InvalidParameter {
                    name: "total_length",
                    value: total,
                    reason: "give either l2 or total_length (which sets l2 = total_length - l3), not both",
                });
            }
            (Some(l2), None) => l2,
            (None, Some(total)) => {
                let l2 = finite("total_length", total)? - l3;
                if !(l2 > 0.0) {
                    return Err(ModelError::InvalidParameter {
                        name: "total_length",
                        value: total,
                        reason: "must exceed l3 (l2 = total_length - l3 must be positive)",
                    });
                }
                l2
            }
            (None, None) => table.l2,
        };
        // In proportion to Table 1, so the defaults are Table 1 exactly.
        let follow = |given: Option<f64>, table_value: f64, length: f64, table_length: f64| {
            given.unwrap_or(table_value * length / table_length)
        };
        Ok(FiveBarParams {
            l1,
            l2,
            l3,
            m1: follow(self.m1, table.m1, l1, table.l1),
            m2: follow(self.m2, table.m2, l2, table.l2),
            m3: follow(self.m3, table.m3, l3, table.l3),
            m4: self.m4.unwrap_or(table.m4),
            j1: follow(self.j1, table.j1, l1, table.l1),
            j2: follow(self.j2, table.j2, l2, table.l2),
            j3: follow(self.j3, table.j3, l3, table.l3),
            omega_rpm: self.omega_rpm.unwrap_or(table.omega_rpm),
            torque2: self.torque2.unwrap_or(table.torque2),
            torque3: self.torque3.unwrap_or(table.torque3),
            slider_viscous: self.slider_viscous.unwrap_or(table.slider_viscous),
            slider_coulomb: self.slider_coulomb.unwrap_or(table.slider_coulomb),
            coulomb_velocity: self.coulomb_velocity.unwrap_or(table.coulomb_velocity),
            joint_viscous: self.joint_viscous.unwrap_or(table.joint_viscous),
            stabilisation,
        })
    }
}
