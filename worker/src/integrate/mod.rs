//! Time integration of first-order systems y' = f(t, y).
//!
//! The integrators are step-wise (argmin/diffsol style): a [`Solver`] owns
//! the current state and takes one step per call, so the caller (the sampling
//! driver in `simulate`) owns the loop, checks cancellation between steps and
//! decides when to stop. Every step leaves behind a dense-output interpolant
//! valid over the step just taken, which is how samples end up evenly spaced
//! in time whatever steps the adaptive controller chose.
//!
//! Systems are fixed-size (`[f64; N]`): the models here have 1 to 12 state
//! components, and stack arrays let the compiler unroll the stage loops,
//! which matters when the five-bar mechanism is stepped a million times a
//! second.
//!
//! Constrained systems hook in through [`OdeSystem::project`], called after
//! every accepted step: the five-bar mechanism uses it to put positions and
//! velocities back on the constraint manifold.
//!
//! Lyapunov exponents need the variational equations integrated with the
//! trajectory by the same method. [`variational`] builds them as one more
//! [`OdeSystem`] (the state followed by k tangent vectors), so the
//! integrators stay generic and never learn that tangents exist; the driver
//! re-orthonormalises the tangents between steps through
//! [`Solver::replace_state`].
//!
//! Nothing here depends on the models: a system's failures are this
//! layer's own [`SystemError`], which the models raise and
//! [`IntegrateError::Model`] carries with the time it happened.

mod dopri5;
mod error;
pub mod lanes;
pub mod lanes_dopri;
pub mod map;
mod rk4;
pub mod variational;

pub use dopri5::Dopri5Options;
pub use error::{IntegrateError, SystemError};
pub use map::{IteratedMap, LaneMap};
pub use variational::{TangentSystem, Variational};

use crate::lanes::Real;
use serde::{Deserialize, Serialize};

/// A first-order system of `N` ordinary differential equations.
pub trait OdeSystem<const N: usize> {
    /// Evaluates the right-hand side f(t, y) into `dydt`.
    fn rhs(&self, t: f64, y: &[f64; N], dydt: &mut [f64; N]) -> Result<(), SystemError>;

    /// Maps a state back onto the system's invariant manifold after an
    /// accepted step. Returns `true` when the state was changed (the solver
    /// then re-evaluates the derivative there). The default does nothing.
    fn project(&self, _t: f64, _y: &mut [f64; N]) -> Result<bool, SystemError> {
        Ok(false)
    }

    /// How many leading components take part in adaptive error control.
    /// Trailing components (e.g. the integral of an absolute power, which is
    /// not smooth) are integrated but do not steer the step size.
    fn error_controlled(&self) -> usize {
        N
    }

    /// How many leading components the solver checks for divergence after
    /// every step (default: all). Trailing components that never feed back
    /// into the others may be left to whoever reads them: the tangent
    /// vectors of [`variational`], which their re-orthonormalisation checks.
    fn divergence_checked(&self) -> usize {
        N
    }
}

/// Which integration method advances the system, with its settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Method {
    /// Classical fixed-step fourth-order Runge-Kutta (the paper's method),
    /// `step` in the system's time unit.
    Rk4 { step: f64 },
    /// Dormand-Prince 5(4) with error control and dense output.
    Dopri5(Dopri5Options),
}

/// Work done by a solver so far.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema,
)]
pub struct StepStats {
    /// Accepted steps.
    pub steps: u64,
    /// Steps rejected by the error controller (always 0 for RK4).
    pub rejected_steps: u64,
    /// Right-hand-side evaluations.
    pub rhs_evaluations: u64,
    /// Accepted steps after which the projection changed the state.
    pub projections: u64,
}

/// Magnitude above which a state component counts as having overflowed.
/// Far beyond any physical value of these models, far below f64::MAX so the
/// next step's arithmetic cannot turn it into infinity unnoticed.
pub const DIVERGENCE_LIMIT: f64 = 1e100;

/// Which dense output covers the last accepted step. Its data are the
/// solver's own fields, so that a step copies nothing it need not.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Dense {
    /// No step taken yet.
    None,
    /// Cubic Hermite through the step's two end points and slopes: third
    /// order, used by RK4.
    Hermite,
    /// Dormand-Prince's own fourth-order continuous extension, whose
    /// coefficients are in `Solver::dopri`.
    Dopri,
}

/// An integration in progress: the current state, the last step's
/// interpolant and the work counters.
#[derive(Debug, Clone)]
pub struct Solver<const N: usize> {
    method: Method,
    t0: f64,
    t: f64,
    /// The state and its derivative at the end of the last step (slot
    /// `current`) and at its start (the other slot): a step writes the new
    /// pair over the old one and flips, so nothing is copied twice.
    ys: [[f64; N]; 2],
    fs: [[f64; N]; 2],
    current: usize,
    t_prev: f64,
    dense: Dense,
    dopri: [[f64; N]; 5],
    /// The step the adaptive controller proposes next.
    h_next: f64,
    /// Error norm of the last accepted step (PI controller memory).
    err_prev: f64,
    stats: StepStats,
}

impl<const N: usize> Solver<N> {
    /// Starts an integration at (t0, y0). The initial state is projected
    /// (for constrained systems) and the derivative evaluated there.
    pub fn new<S: OdeSystem<N>>(
        system: &S,
        method: Method,
        t0: f64,
        mut y0: [f64; N],
    ) -> Result<Self, IntegrateError> {
        match method {
            Method::Rk4 { step } => {
                if !(step.is_finite() && step > 0.0) {
                    return Err(IntegrateError::InvalidSetting {
                        name: "step",
                        value: step,
                        reason: "must be a positive finite number",
                    });
                }
            }
            Method::Dopri5(options) => options.validate()?,
        }
        let model_err = |source| IntegrateError::Model { t: t0, source };
        system.project(t0, &mut y0).map_err(model_err)?;
        let mut f = [0.0; N];
        system.rhs(t0, &y0, &mut f).map_err(model_err)?;
        check_finite(t0, &y0, system.divergence_checked())?;
        check_finite(t0, &f, system.divergence_checked())?;
        let mut solver = Solver {
            method,
            t0,
            t: t0,
            ys: [y0; 2],
            fs: [f; 2],
            current: 0,
            t_prev: t0,
            dense: Dense::None,
            dopri: [[0.0; N]; 5],
            h_next: 0.0,
            err_prev: 1e-4,
            stats: StepStats {
                rhs_evaluations: 1,
                ..StepStats::default()
            },
        };
        if let Method::Dopri5(options) = method {
            solver.h_next = match options.initial_step {
                Some(h) => h,
                None => dopri5::initial_step(system, &mut solver, &options)?,
            };
        }
        Ok(solver)
    }

    /// Takes one accepted step (the adaptive method may reject and retry
    /// internally). Afterwards [`Solver::interpolate`] covers
    /// `[t_prev, t]`.
    pub fn step<S: OdeSystem<N>>(&mut self, system: &S) -> Result<(), IntegrateError> {
        match self.method {
            Method::Rk4 { step } => rk4::step(self, system, step),
            Method::Dopri5(options) => dopri5::step(self, system, &options),
        }
    }

    /// The current time.
    pub fn t(&self) -> f64 {
        self.t
    }

    /// The start of the last accepted step.
    pub fn t_prev(&self) -> f64 {
        self.t_prev
    }

    /// The current state.
    pub fn y(&self) -> &[f64; N] {
        &self.ys[self.current]
    }

    /// The derivative at the current state.
    pub fn derivative(&self) -> &[f64; N] {
        &self.fs[self.current]
    }

    /// Work counters so far.
    pub fn stats(&self) -> StepStats {
        self.stats
    }

    /// Replaces the state at the current time and re-evaluates the
    /// derivative there (counted as one evaluation), so the next step starts
    /// from a consistent pair. The Lyapunov driver uses it to put
    /// re-orthonormalised tangent vectors back; the part of the state it
    /// leaves alone gets bit-for-bit the derivative it had. The last step's
    /// dense output is kept: it still interpolates every component the
    /// caller did not change (the changed ones it no longer can).
    pub fn replace_state<S: OdeSystem<N>>(
        &mut self,
        system: &S,
        y: [f64; N],
    ) -> Result<(), IntegrateError> {
        let t = self.t;
        let checked = system.divergence_checked();
        check_finite(t, &y, checked)?;
        let mut f = [0.0; N];
        system
            .rhs(t, &y, &mut f)
            .map_err(|source| IntegrateError::Model { t, source })?;
        check_finite(t, &f, checked)?;
        self.stats.rhs_evaluations += 1;
        self.ys[self.current] = y;
        self.fs[self.current] = f;
        Ok(())
    }

    /// The state at time `t` within the last step, from the dense output.
    /// At the step's end point the state itself is returned, bit for bit, so
    /// that samples aligned with the step grid carry no interpolation error.
    pub fn interpolate(&self, t: f64) -> [f64; N] {
        let h = self.t - self.t_prev;
        if self.dense == Dense::None || h <= 0.0 || (t - self.t).abs() <= 1e-9 * h {
            return *self.y();
        }
        let theta = ((t - self.t_prev) / h).clamp(0.0, 1.0);
        let mut out = [0.0; N];
        match self.dense {
            Dense::None => return *self.y(),
            Dense::Hermite => {
                let previous = 1 - self.current;
                let (y0, f0) = (&self.ys[previous], &self.fs[previous]);
                let (y1, f1) = (&self.ys[self.current], &self.fs[self.current]);
                let t2 = theta * theta;
                let t3 = t2 * theta;
                let h00 = 2.0 * t3 - 3.0 * t2 + 1.0;
                let h10 = t3 - 2.0 * t2 + theta;
                let h01 = -2.0 * t3 + 3.0 * t2;
                let h11 = t3 - t2;
                for i in 0..N {
                    out[i] = h00 * y0[i] + h10 * h * f0[i] + h01 * y1[i] + h11 * h * f1[i];
                }
            }
            Dense::Dopri => {
                let r = &self.dopri;
                let theta1 = 1.0 - theta;
                for i in 0..N {
                    out[i] = r[0][i]
                        + theta
                            * (r[1][i] + theta1 * (r[2][i] + theta * (r[3][i] + theta1 * r[4][i])));
                }
            }
        }
        out
    }

    /// Accepts a new state at `t_new`: projects it, evaluates the derivative
    /// if needed, checks it for divergence, and records the interpolant
    /// (Dormand-Prince's coefficients, or `None`: the cubic Hermite through
    /// the step's two end points).
    fn accept<S: OdeSystem<N>>(
        &mut self,
        system: &S,
        t_new: f64,
        y_new: [f64; N],
        f_new: Option<[f64; N]>,
        dopri: Option<&[[f64; N]; 5]>,
    ) -> Result<(), IntegrateError> {
        let (y_new, projected) = Self::settle(system, t_new, y_new)?;
        let f = match f_new {
            Some(f) if !projected => f,
            _ => {
                let mut f = [0.0; N];
                let outcome = system.rhs(t_new, &y_new, &mut f);
                self.stats.rhs_evaluations += 1;
                outcome.map_err(|source| IntegrateError::Model { t: t_new, source })?;
                f
            }
        };
        self.commit(system, t_new, y_new, f, projected, dopri)
    }

    /// The first half of accepting a step: the new state checked for
    /// divergence and projected (with whether the projection changed it).
    /// Lanes call it per lane, evaluate the derivatives of every lane's
    /// settled state at once, then [`Solver::commit`] per lane.
    fn settle<S: OdeSystem<N>>(
        system: &S,
        t_new: f64,
        mut y_new: [f64; N],
    ) -> Result<([f64; N], bool), IntegrateError> {
        check_finite(t_new, &y_new, system.divergence_checked())?;
        let projected = system
            .project(t_new, &mut y_new)
            .map_err(|source| IntegrateError::Model { t: t_new, source })?;
        Ok((y_new, projected))
    }

    /// The second half: the derivative there checked, the pair made
    /// current, the interpolant recorded.
    fn commit<S: OdeSystem<N>>(
        &mut self,
        system: &S,
        t_new: f64,
        y_new: [f64; N],
        f_new: [f64; N],
        projected: bool,
        dopri: Option<&[[f64; N]; 5]>,
    ) -> Result<(), IntegrateError> {
        check_finite(t_new, &f_new, system.divergence_checked())?;
        if projected {
            self.stats.projections += 1;
        }
        // The new pair goes over the start of the step just taken; only
        // after every check does it become current (a failure leaves the
        // current state as it was).
        let next = 1 - self.current;
        self.ys[next] = y_new;
        self.fs[next] = f_new;
        self.current = next;
        self.t_prev = self.t;
        self.t = t_new;
        self.dense = match dopri {
            Some(coefficients) => {
                self.dopri = *coefficients;
                Dense::Dopri
            }
            None => Dense::Hermite,
        };
        self.stats.steps += 1;
        Ok(())
    }
}

/// Checks the leading `checked` components for divergence.
fn check_finite<const N: usize>(
    t: f64,
    y: &[f64; N],
    checked: usize,
) -> Result<(), IntegrateError> {
    // One pass without an early exit vectorises (this runs twice a step);
    // `!(|v| <= limit)` also catches NaN and infinity. The offending
    // component is looked for only once there is one.
    let y = &y[..checked.min(N)];
    let bounded = y
        .iter()
        .fold(true, |ok, v| ok & (v.abs() <= DIVERGENCE_LIMIT));
    if bounded {
        return Ok(());
    }
    let (component, value) = y
        .iter()
        .copied()
        .enumerate()
        .find(|(_, v)| !(v.abs() <= DIVERGENCE_LIMIT))
        .unwrap_or((0, f64::NAN));
    Err(IntegrateError::Diverged {
        t,
        component,
        value,
    })
}

/// `out = y + h * sum_j a_j k_j`, the stage combination every explicit
/// Runge-Kutta method needs, for one trajectory or for lanes of them (the
/// same operations either way, see [`crate::lanes`]).
#[inline(always)]
fn combine<L: Real, const N: usize, const S: usize>(
    y: &[L; N],
    h: L,
    coefficients: [f64; S],
    stages: [&[L; N]; S],
) -> [L; N] {
    let mut out = *y;
    for i in 0..N {
        let mut acc = L::splat(0.0);
        for s in 0..S {
            acc = acc + L::splat(coefficients[s]) * stages[s][i];
        }
        out[i] = out[i] + h * acc;
    }
    out
}

#[cfg(test)]
mod tests;
