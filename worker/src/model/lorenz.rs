//! The Lorenz system (Lorenz 1963), the flow every chaos toolkit validates
//! its Lyapunov spectrum against:
//! x' = sigma (y - x), y' = x (rho - z) - y, z' = x y - beta z.
//!
//! At the classical sigma = 10, rho = 28, beta = 8/3 the spectrum is about
//! (0.906, 0, -14.572) per time unit, and its sum is exactly
//! -(sigma + 1 + beta), the constant divergence of the flow: a calibration
//! target with one exact and two well-published values. Time is
//! dimensionless.

use super::five_bar::ParameterInfo;
use super::{ModelError, finite, positive};
use crate::integrate::lanes::{LaneModel, ModelLanes};
use crate::integrate::{OdeSystem, SystemError, TangentSystem};
use crate::lanes::Real;
use serde::{Deserialize, Serialize};

/// The Lorenz system's coefficients and initial state; as a job states it,
/// every field optional with the classical values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Lorenz {
    /// Prandtl number sigma.
    pub sigma: f64,
    /// Rayleigh number rho (relative to its critical value).
    pub rho: f64,
    /// Aspect factor beta.
    pub beta: f64,
    pub x0: f64,
    pub y0: f64,
    pub z0: f64,
}

impl Default for Lorenz {
    fn default() -> Self {
        Self::CLASSIC
    }
}

impl Lorenz {
    /// Lorenz's own values (sigma = 10, rho = 28, beta = 8/3) from
    /// (1, 1, 1): the one place the defaults are written
    /// ([`Lorenz::PARAMETERS`] reads them).
    pub const CLASSIC: Lorenz = Lorenz {
        sigma: 10.0,
        rho: 28.0,
        beta: 8.0 / 3.0,
        x0: 1.0,
        y0: 1.0,
        z0: 1.0,
    };

    /// The parameters a job may set (and a sweep or swarm may vary).
    pub const PARAMETERS: &'static [ParameterInfo] = &[
        ParameterInfo {
            name: "sigma",
            unit: "1",
            default: Some(Self::CLASSIC.sigma),
            description: "Prandtl number",
        },
        ParameterInfo {
            name: "rho",
            unit: "1",
            default: Some(Self::CLASSIC.rho),
            description: "Rayleigh number",
        },
        ParameterInfo {
            name: "beta",
            unit: "1",
            default: Some(Self::CLASSIC.beta),
            description: "geometric factor",
        },
        ParameterInfo {
            name: "x0",
            unit: "1",
            default: Some(Self::CLASSIC.x0),
            description: "initial x",
        },
        ParameterInfo {
            name: "y0",
            unit: "1",
            default: Some(Self::CLASSIC.y0),
            description: "initial y",
        },
        ParameterInfo {
            name: "z0",
            unit: "1",
            default: Some(Self::CLASSIC.z0),
            description: "initial z",
        },
    ];

    /// Checks the coefficients: sigma and beta positive (the flow is then
    /// dissipative, with divergence -(sigma + 1 + beta)), the rest finite.
    pub fn validated(self) -> Result<Self, ModelError> {
        positive("sigma", self.sigma)?;
        finite("rho", self.rho)?;
        positive("beta", self.beta)?;
        finite("x0", self.x0)?;
        finite("y0", self.y0)?;
        finite("z0", self.z0)?;
        Ok(self)
    }

    /// The initial state (x, y, z).
    pub fn initial_state(&self) -> [f64; 3] {
        [self.x0, self.y0, self.z0]
    }

    /// The divergence of the flow, -(sigma + 1 + beta): the exact sum of
    /// the Lyapunov exponents.
    pub fn divergence(&self) -> f64 {
        -(self.sigma + 1.0 + self.beta)
    }

    /// Observable names of the v1 contract.
    pub const OBSERVABLES: &'static [&'static str] = &["t", "x", "y", "z"];

    /// The named observable at (t, state), `None` for an unknown name.
    pub fn observable(name: &str, t: f64, y: &[f64; 3]) -> Option<f64> {
        match name {
            "t" => Some(t),
            "x" => Some(y[0]),
            "y" => Some(y[1]),
            "z" => Some(y[2]),
            _ => None,
        }
    }
}

impl OdeSystem<3> for Lorenz {
    #[inline]
    fn rhs(&self, t: f64, y: &[f64; 3], dydt: &mut [f64; 3]) -> Result<(), SystemError> {
        Self::rhs_real(&Self::coefficients(&[self]), t, y, dydt);
        Ok(())
    }
}

/// The Lorenz system's coefficients as its equations read them, for one
/// system or several in SIMD lanes.
#[derive(Debug, Clone, Copy)]
pub struct LorenzCoefficients<L> {
    sigma: L,
    rho: L,
    beta: L,
}

/// Lorenz systems in SIMD lanes (a sweep over rho, say).
pub type LorenzLanes<const W: usize> = ModelLanes<Lorenz, 3, W>;

impl LaneModel<3> for Lorenz {
    type Coefficients<L: Real> = LorenzCoefficients<L>;

    #[inline(always)]
    fn coefficients<L: Real>(models: &[&Self]) -> LorenzCoefficients<L> {
        LorenzCoefficients {
            sigma: L::from_fn(|i| models[i].sigma),
            rho: L::from_fn(|i| models[i].rho),
            beta: L::from_fn(|i| models[i].beta),
        }
    }

    #[inline(always)]
    fn rhs_real<L: Real>(c: &LorenzCoefficients<L>, _t: L, y: &[L; 3], dydt: &mut [L; 3]) -> u32 {
        let [x, v, z] = *y;
        dydt[0] = c.sigma * (v - x);
        dydt[1] = x * (c.rho - z) - v;
        dydt[2] = x * v - c.beta * z;
        L::all_mask()
    }
}

impl TangentSystem<3> for Lorenz {
    /// J v with J = [[-sigma, sigma, 0], [rho - z, -1, -x], [y, x, -beta]],
    /// each row for all vectors at once (the component-major layout).
    #[inline]
    fn tangent_rhs(
        &self,
        _t: f64,
        y: &[f64; 3],
        tangents: &[f64],
        out: &mut [f64],
    ) -> Result<(), SystemError> {
        let [x, v, z] = *y;
        let rz = self.rho - z;
        let k = tangents.len() / 3;
        let (dx, rest) = tangents.split_at(k);
        let (dy, dz) = rest.split_at(k);
        let (ox, rest) = out.split_at_mut(k);
        let (oy, oz) = rest.split_at_mut(k);
        for j in 0..k {
            ox[j] = self.sigma * (dy[j] - dx[j]);
            oy[j] = rz * dx[j] - dy[j] - x * dz[j];
            oz[j] = v * dx[j] + x * dy[j] - self.beta * dz[j];
        }
        Ok(())
    }
}
