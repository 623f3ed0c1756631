//! The logistic map x_{n+1} = r x_n (1 - x_n) (docs/model.md section 2; the
//! paper calls r "k"). A map, not a flow: it is iterated, not integrated.

use super::five_bar::ParameterInfo;
use super::{ModelError, finite};
use crate::integrate::{IteratedMap, LaneMap};
use crate::lanes::Real;
use serde::{Deserialize, Serialize};

/// The logistic map's growth rate and starting value; as a job states it,
/// both optional with the paper's defaults.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Logistic {
    /// Growth rate r, in [0, 4] so that [0, 1] maps into itself.
    pub r: f64,
    /// Starting value x_0 in [0, 1].
    pub x0: f64,
}

impl Default for Logistic {
    fn default() -> Self {
        Self::PAPER
    }
}

impl Logistic {
    /// The paper's x0 = 0.1, and r = 3.83 (where it sees the period-3
    /// window open): the one place the defaults are written.
    pub const PAPER: Logistic = Logistic { r: 3.83, x0: 0.1 };

    /// The parameters a job may set (and a sweep or swarm may vary).
    pub const PARAMETERS: &'static [ParameterInfo] = &[
        ParameterInfo {
            name: "r",
            unit: "1",
            default: Some(Self::PAPER.r),
            description: "growth rate (the paper's k)",
        },
        ParameterInfo {
            name: "x0",
            unit: "1",
            default: Some(Self::PAPER.x0),
            description: "starting value",
        },
    ];

    /// Checks r in [0, 4] and x0 in [0, 1]: outside them the iterates escape
    /// to infinity, which is not the logistic map anyone studies.
    pub fn validated(self) -> Result<Self, ModelError> {
        finite("r", self.r)?;
        finite("x0", self.x0)?;
        if !(0.0..=4.0).contains(&self.r) {
            return Err(ModelError::InvalidParameter {
                name: "r",
                value: self.r,
                reason: "must lie in [0, 4] (outside it the iterates escape [0, 1])",
            });
        }
        if !(0.0..=1.0).contains(&self.x0) {
            return Err(ModelError::InvalidParameter {
                name: "x0",
                value: self.x0,
                reason: "must lie in [0, 1]",
            });
        }
        Ok(self)
    }

    /// One iteration.
    #[inline]
    pub fn next(&self, x: f64) -> f64 {
        Self::iterate_real(&Self::coefficients(&[self]), &[x])[0]
    }

    /// The derivative r (1 - 2x): the tangent map, and the factor by which
    /// one iteration stretches a small interval at x.
    #[inline]
    pub fn derivative(&self, x: f64) -> f64 {
        self.r * (1.0 - 2.0 * x)
    }

    /// Observable names of the v1 contract.
    /// `x_next` is x_{n+1}, for the delay embedding (x_n, x_{n+1}).
    pub const OBSERVABLES: &'static [&'static str] = &["n", "x", "x_next"];

    /// Iterates: drops `transient` iterates after x0, then calls `sample`
    /// with (n, x_n) for the next `count` iterates.
    pub fn iterate(&self, transient: u64, count: u64, mut sample: impl FnMut(u64, f64)) {
        let mut x = self.x0;
        for _ in 0..transient {
            x = self.next(x);
        }
        for i in 0..count {
            sample(transient + i, x);
            x = self.next(x);
        }
    }
}

impl IteratedMap<1> for Logistic {
    fn initial_state(&self) -> [f64; 1] {
        [self.x0]
    }

    #[inline]
    fn iterate_state(&self, x: &[f64; 1]) -> [f64; 1] {
        Self::iterate_real(&Self::coefficients(&[self]), x)
    }

    #[inline]
    fn tangent_map(&self, x: &[f64; 1], v: &[f64; 1]) -> [f64; 1] {
        [self.derivative(x[0]) * v[0]]
    }
}

/// The logistic map's growth rate as its iteration reads it, for one map
/// or several in SIMD lanes.
#[derive(Debug, Clone, Copy)]
pub struct LogisticCoefficients<L> {
    r: L,
}

impl LaneMap<1> for Logistic {
    type Coefficients<L: Real> = LogisticCoefficients<L>;

    #[inline(always)]
    fn coefficients<L: Real>(maps: &[&Self]) -> LogisticCoefficients<L> {
        LogisticCoefficients {
            r: L::from_fn(|i| maps[i].r),
        }
    }

    #[inline(always)]
    fn iterate_real<L: Real>(c: &LogisticCoefficients<L>, x: &[L; 1]) -> [L; 1] {
        [c.r * x[0] * (L::splat(1.0) - x[0])]
    }

    fn observe(&self, name: &str, n: u64, x: &[f64; 1]) -> f64 {
        match name {
            "n" => n as f64,
            "x_next" => self.next(x[0]),
            _ => x[0],
        }
    }
}
