//! The forced Duffing oscillator (docs/model.md section 3):
//! x' = y, y' = -r y + k x - s x^3 + F cos(w t).
//!
//! Every coefficient is a parameter, with the paper's values as defaults
//! (r = 1, k = 1, s = 5, w = 1: a damped double well); the forcing amplitude
//! F is what the paper sweeps. The forcing period 2 pi / w defines the
//! stroboscopic (Poincare) section.

use super::five_bar::ParameterInfo;
use super::{ModelError, finite, non_negative, positive};
use crate::integrate::lanes::{LaneModel, ModelLanes};
use crate::integrate::{OdeSystem, SystemError, TangentSystem};
use crate::lanes::Real;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// The Duffing oscillator's coefficients and initial state; as a job states
/// it, every field optional with the paper's defaults.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Duffing {
    /// Damping coefficient r.
    pub r: f64,
    /// Linear stiffness k (k > 0: a double well).
    pub k: f64,
    /// Cubic stiffness s.
    pub s: f64,
    /// Forcing amplitude F.
    #[serde(rename = "F")]
    pub f: f64,
    /// Forcing angular frequency w (rad per time unit).
    pub w: f64,
    /// Initial displacement.
    pub x0: f64,
    /// Initial velocity.
    pub y0: f64,
}

impl Default for Duffing {
    fn default() -> Self {
        Self::PAPER
    }
}

impl Duffing {
    /// The paper's coefficients (r = 1, k = 1, s = 5, w = 1), its
    /// suppression case F = 0.465, starting at rest: the one place the
    /// defaults are written ([`Duffing::PARAMETERS`] reads them here).
    pub const PAPER: Duffing = Duffing {
        r: 1.0,
        k: 1.0,
        s: 5.0,
        f: 0.465,
        w: 1.0,
        x0: 0.0,
        y0: 0.0,
    };

    /// The parameters a job may set (and a sweep or swarm may vary).
    pub const PARAMETERS: &'static [ParameterInfo] = &[
        ParameterInfo {
            name: "r",
            unit: "1",
            default: Some(Self::PAPER.r),
            description: "damping coefficient",
        },
        ParameterInfo {
            name: "k",
            unit: "1",
            default: Some(Self::PAPER.k),
            description: "linear stiffness (k > 0: double well)",
        },
        ParameterInfo {
            name: "s",
            unit: "1",
            default: Some(Self::PAPER.s),
            description: "cubic stiffness",
        },
        ParameterInfo {
            name: "F",
            unit: "1",
            default: Some(Self::PAPER.f),
            description: "forcing amplitude",
        },
        ParameterInfo {
            name: "w",
            unit: "rad per time unit",
            default: Some(Self::PAPER.w),
            description: "forcing frequency",
        },
        ParameterInfo {
            name: "x0",
            unit: "1",
            default: Some(Self::PAPER.x0),
            description: "initial displacement",
        },
        ParameterInfo {
            name: "y0",
            unit: "1",
            default: Some(Self::PAPER.y0),
            description: "initial velocity",
        },
    ];

    /// Checks the coefficients: all finite, damping not negative, forcing
    /// frequency positive (it defines the Poincare period).
    pub fn validated(self) -> Result<Self, ModelError> {
        non_negative("r", self.r)?;
        finite("k", self.k)?;
        finite("s", self.s)?;
        finite("F", self.f)?;
        positive("w", self.w)?;
        finite("x0", self.x0)?;
        finite("y0", self.y0)?;
        Ok(self)
    }

    /// The forcing period 2 pi / w.
    pub fn forcing_period(&self) -> f64 {
        2.0 * PI / self.w
    }

    /// The initial state (x, y).
    pub fn initial_state(&self) -> [f64; 2] {
        [self.x0, self.y0]
    }

    /// Observable names of the v1 contract.
    pub const OBSERVABLES: &'static [&'static str] = &["t", "x", "y"];

    /// The named observable at (t, state), `None` for an unknown name.
    pub fn observable(name: &str, t: f64, y: &[f64; 2]) -> Option<f64> {
        match name {
            "t" => Some(t),
            "x" => Some(y[0]),
            "y" => Some(y[1]),
            _ => None,
        }
    }
}

impl OdeSystem<2> for Duffing {
    #[inline]
    fn rhs(&self, t: f64, y: &[f64; 2], dydt: &mut [f64; 2]) -> Result<(), SystemError> {
        Self::rhs_real(&Self::coefficients(&[self]), t, y, dydt);
        Ok(())
    }
}

/// The Duffing oscillator's coefficients as its equations read them, for
/// one oscillator or several in SIMD lanes.
#[derive(Debug, Clone, Copy)]
pub struct DuffingCoefficients<L> {
    r: L,
    k: L,
    s: L,
    f: L,
    w: L,
}

/// Duffing oscillators in SIMD lanes (a sweep over F, say).
pub type DuffingLanes<const W: usize> = ModelLanes<Duffing, 2, W>;

impl LaneModel<2> for Duffing {
    type Coefficients<L: Real> = DuffingCoefficients<L>;

    #[inline(always)]
    fn coefficients<L: Real>(models: &[&Self]) -> DuffingCoefficients<L> {
        DuffingCoefficients {
            r: L::from_fn(|i| models[i].r),
            k: L::from_fn(|i| models[i].k),
            s: L::from_fn(|i| models[i].s),
            f: L::from_fn(|i| models[i].f),
            w: L::from_fn(|i| models[i].w),
        }
    }

    /// The forcing's cosine is [`crate::lanes::sin_cos`]'s, not the C
    /// library's, on the scalar path too: one function, one rounding.
    #[inline(always)]
    fn rhs_real<L: Real>(c: &DuffingCoefficients<L>, t: L, y: &[L; 2], dydt: &mut [L; 2]) -> u32 {
        let x = y[0];
        let (_, forcing) = (c.w * t).sin_cos();
        dydt[0] = y[1];
        dydt[1] = -c.r * y[1] + c.k * x - c.s * x * x * x + c.f * forcing;
        L::all_mask()
    }
}

impl TangentSystem<2> for Duffing {
    /// J v with J = [[0, 1], [k - 3 s x^2, -r]]: the trace is -r
    /// everywhere, so the two exponents sum to -r.
    #[inline]
    fn tangent_rhs(
        &self,
        _t: f64,
        y: &[f64; 2],
        tangents: &[f64],
        out: &mut [f64],
    ) -> Result<(), SystemError> {
        let stiffness = self.k - 3.0 * self.s * y[0] * y[0];
        let k = tangents.len() / 2;
        let (dx, dy) = tangents.split_at(k);
        let (ox, oy) = out.split_at_mut(k);
        for j in 0..k {
            ox[j] = dy[j];
            oy[j] = stiffness * dx[j] - self.r * dy[j];
        }
        Ok(())
    }
}
