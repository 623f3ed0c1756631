//! The Henon map (Henon 1976): x_{n+1} = 1 - a x_n^2 + y_n,
//! y_{n+1} = b x_n.
//!
//! The two-dimensional map every toolkit checks its Lyapunov spectrum
//! against: its Jacobian [[-2 a x, 1], [b, 0]] has determinant -b
//! everywhere, so the two exponents sum to ln |b| exactly, and at the
//! classical a = 1.4, b = 0.3 the largest is about 0.419 per iteration.
//! Unlike the logistic map it can escape to infinity from some starting
//! points; the iteration reports that as a divergence.

use super::five_bar::ParameterInfo;
use super::{ModelError, finite};
use crate::integrate::{IteratedMap, LaneMap};
use crate::lanes::Real;
use serde::{Deserialize, Serialize};

/// The Henon map's coefficients and starting point; as a job states it,
/// every field optional with the classical values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Henon {
    pub a: f64,
    pub b: f64,
    pub x0: f64,
    pub y0: f64,
}

impl Default for Henon {
    fn default() -> Self {
        Self::CLASSIC
    }
}

impl Henon {
    /// Henon's own values (a = 1.4, b = 0.3) from the origin: the one
    /// place the defaults are written ([`Henon::PARAMETERS`] reads them).
    pub const CLASSIC: Henon = Henon {
        a: 1.4,
        b: 0.3,
        x0: 0.0,
        y0: 0.0,
    };

    /// The parameters a job may set (and a sweep or swarm may vary).
    pub const PARAMETERS: &'static [ParameterInfo] = &[
        ParameterInfo {
            name: "a",
            unit: "1",
            default: Some(Self::CLASSIC.a),
            description: "nonlinearity",
        },
        ParameterInfo {
            name: "b",
            unit: "1",
            default: Some(Self::CLASSIC.b),
            description: "contraction (the Jacobian determinant is -b)",
        },
        ParameterInfo {
            name: "x0",
            unit: "1",
            default: Some(Self::CLASSIC.x0),
            description: "starting x",
        },
        ParameterInfo {
            name: "y0",
            unit: "1",
            default: Some(Self::CLASSIC.y0),
            description: "starting y",
        },
    ];

    /// Checks that every coefficient is finite.
    pub fn validated(self) -> Result<Self, ModelError> {
        finite("a", self.a)?;
        finite("b", self.b)?;
        finite("x0", self.x0)?;
        finite("y0", self.y0)?;
        Ok(self)
    }

    /// Observable names of the v1 contract.
    pub const OBSERVABLES: &'static [&'static str] = &["n", "x", "y"];

    /// The named observable at iterate n, `None` for an unknown name.
    pub fn observable(name: &str, n: u64, state: &[f64; 2]) -> Option<f64> {
        match name {
            "n" => Some(n as f64),
            "x" => Some(state[0]),
            "y" => Some(state[1]),
            _ => None,
        }
    }
}

impl IteratedMap<2> for Henon {
    fn initial_state(&self) -> [f64; 2] {
        [self.x0, self.y0]
    }

    #[inline]
    fn iterate_state(&self, s: &[f64; 2]) -> [f64; 2] {
        Self::iterate_real(&Self::coefficients(&[self]), s)
    }

    /// J v with J = [[-2 a x, 1], [b, 0]].
    #[inline]
    fn tangent_map(&self, s: &[f64; 2], v: &[f64; 2]) -> [f64; 2] {
        [-2.0 * self.a * s[0] * v[0] + v[1], self.b * v[0]]
    }
}

/// The Henon map's coefficients as its iteration reads them, for one map
/// or several in SIMD lanes.
#[derive(Debug, Clone, Copy)]
pub struct HenonCoefficients<L> {
    a: L,
    b: L,
}

impl LaneMap<2> for Henon {
    type Coefficients<L: Real> = HenonCoefficients<L>;

    #[inline(always)]
    fn coefficients<L: Real>(maps: &[&Self]) -> HenonCoefficients<L> {
        HenonCoefficients {
            a: L::from_fn(|i| maps[i].a),
            b: L::from_fn(|i| maps[i].b),
        }
    }

    #[inline(always)]
    fn iterate_real<L: Real>(c: &HenonCoefficients<L>, s: &[L; 2]) -> [L; 2] {
        [L::splat(1.0) - c.a * s[0] * s[0] + s[1], c.b * s[0]]
    }

    fn observe(&self, name: &str, n: u64, x: &[f64; 2]) -> f64 {
        Henon::observable(name, n, x).unwrap_or(f64::NAN)
    }
}
