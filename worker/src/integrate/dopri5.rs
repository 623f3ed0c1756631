//! Dormand-Prince 5(4): an embedded explicit Runge-Kutta pair with error
//! control and a fourth-order continuous extension.
//!
//! The coefficients, the PI step-size controller and the initial-step
//! heuristic follow Hairer, Norsett and Wanner, *Solving Ordinary
//! Differential Equations I* (the `dopri5` code), because their behaviour is
//! well understood and the literature's step counts can be compared with
//! ours. The solution advances with the fifth-order result (local
//! extrapolation); the seventh stage is the derivative at the new point
//! (first same as last), so an accepted step costs six evaluations unless a
//! projection moves the state.

use super::{IntegrateError, OdeSystem, Solver, SystemError, combine};
use crate::lanes::Real;

/// Settings of the adaptive integrator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dopri5Options {
    /// Relative tolerance per component.
    pub rtol: f64,
    /// Absolute tolerance per component.
    pub atol: f64,
    /// First step; `None` lets the solver choose (Hairer's heuristic).
    pub initial_step: Option<f64>,
    /// Smallest step the controller may take before giving up.
    pub min_step: f64,
    /// Largest step the controller may take.
    pub max_step: f64,
    /// Most accepted plus rejected steps before giving up.
    pub max_steps: u64,
}

impl Default for Dopri5Options {
    fn default() -> Self {
        Dopri5Options {
            rtol: 1e-8,
            atol: 1e-10,
            initial_step: None,
            min_step: 1e-14,
            max_step: f64::INFINITY,
            max_steps: 100_000_000,
        }
    }
}

impl Dopri5Options {
    /// Checks the settings; on failure names the setting and the reason.
    pub fn check(&self) -> Result<(), (&'static str, &'static str)> {
        if !(self.rtol.is_finite() && self.rtol > 0.0 && self.rtol < 1.0) {
            return Err(("rtol", "must be in (0, 1)"));
        }
        if !(self.rtol >= 1e-14) {
            return Err(("rtol", "below 1e-14 is beneath double-precision round-off"));
        }
        if !(self.atol.is_finite() && self.atol > 0.0) {
            return Err(("atol", "must be a positive finite number"));
        }
        if let Some(h) = self.initial_step
            && !(h.is_finite() && h > 0.0)
        {
            return Err(("initial_step", "must be a positive finite number"));
        }
        if !(self.min_step >= 0.0 && self.min_step.is_finite()) {
            return Err(("min_step", "must be a non-negative finite number"));
        }
        if !(self.max_step > self.min_step) {
            return Err(("max_step", "must exceed min_step"));
        }
        Ok(())
    }

    pub(super) fn validate(&self) -> Result<(), IntegrateError> {
        self.check().map_err(|(name, reason)| {
            let value = match name {
                "rtol" => self.rtol,
                "atol" => self.atol,
                "initial_step" => self.initial_step.unwrap_or(f64::NAN),
                "min_step" => self.min_step,
                _ => self.max_step,
            };
            IntegrateError::InvalidSetting {
                name,
                value,
                reason,
            }
        })
    }
}

const C2: f64 = 1.0 / 5.0;
const C3: f64 = 3.0 / 10.0;
const C4: f64 = 4.0 / 5.0;
const C5: f64 = 8.0 / 9.0;
const A21: f64 = 1.0 / 5.0;
const A31: f64 = 3.0 / 40.0;
const A32: f64 = 9.0 / 40.0;
const A41: f64 = 44.0 / 45.0;
const A42: f64 = -56.0 / 15.0;
const A43: f64 = 32.0 / 9.0;
const A51: f64 = 19372.0 / 6561.0;
const A52: f64 = -25360.0 / 2187.0;
const A53: f64 = 64448.0 / 6561.0;
const A54: f64 = -212.0 / 729.0;
const A61: f64 = 9017.0 / 3168.0;
const A62: f64 = -355.0 / 33.0;
const A63: f64 = 46732.0 / 5247.0;
const A64: f64 = 49.0 / 176.0;
const A65: f64 = -5103.0 / 18656.0;
const A71: f64 = 35.0 / 384.0;
const A73: f64 = 500.0 / 1113.0;
const A74: f64 = 125.0 / 192.0;
const A75: f64 = -2187.0 / 6784.0;
const A76: f64 = 11.0 / 84.0;
// Error estimate: fifth- minus fourth-order weights.
const E1: f64 = 71.0 / 57600.0;
const E3: f64 = -71.0 / 16695.0;
const E4: f64 = 71.0 / 1920.0;
const E5: f64 = -17253.0 / 339200.0;
const E6: f64 = 22.0 / 525.0;
const E7: f64 = -1.0 / 40.0;
// Continuous extension.
const D1: f64 = -12715105075.0 / 11282082432.0;
const D3: f64 = 87487479700.0 / 32700410799.0;
const D4: f64 = -10690763975.0 / 1880347072.0;
const D5: f64 = 701980252875.0 / 199316789632.0;
const D6: f64 = -1453857185.0 / 822651844.0;
const D7: f64 = 69997945.0 / 29380423.0;

// PI controller (Hairer's dopri5 defaults).
const SAFETY: f64 = 0.9;
const BETA: f64 = 0.04;
const EXPO1: f64 = 0.2 - BETA * 0.75;
const FAC_MIN: f64 = 0.2; // the step shrinks at most fivefold...
const FAC_MAX: f64 = 10.0; // ...and grows at most tenfold per step

/// The squared, scaled error estimate summed over the `controlled`
/// leading components (Hairer's norm before its mean and root), for one
/// trajectory or for lanes of them: the same operations in the same order
/// either way, so that lanes judge their attempts with the scalar bits.
#[inline(always)]
pub(super) fn error_sum<L: Real, const N: usize>(
    controlled: usize,
    (atol, rtol): (L, L),
    h: L,
    (y0, y1): (&[L; N], &[L; N]),
    k1: &[L; N],
    k: &[[L; N]; 6],
) -> L {
    let c = L::splat;
    let [_, k3, k4, k5, k6, k7] = k;
    let mut sum = c(0.0);
    for i in 0..controlled.min(N) {
        let err = h
            * (c(E1) * k1[i]
                + c(E3) * k3[i]
                + c(E4) * k4[i]
                + c(E5) * k5[i]
                + c(E6) * k6[i]
                + c(E7) * k7[i]);
        let scale = atol + rtol * y0[i].abs().max(y1[i].abs());
        let e = err / scale;
        sum = sum + e * e;
    }
    sum
}

/// The error norm from [`error_sum`]'s sum: the root mean square.
#[inline(always)]
pub(super) fn error_norm(sum: f64, controlled: usize) -> f64 {
    (sum / controlled.max(1) as f64).sqrt()
}

/// Bit `i` set where lane `i`'s end point and its derivative are finite
/// in the `checked` leading components.
#[inline(always)]
pub(super) fn finite_mask<L: Real, const N: usize>(
    checked: usize,
    y_new: &[L; N],
    k7: &[L; N],
) -> u32 {
    let mut mask = L::all_mask();
    for i in 0..checked.min(N) {
        // |v| < infinity: finite (clear for NaN and infinity).
        mask &= y_new[i].bounded_mask(f64::MAX) & k7[i].bounded_mask(f64::MAX);
    }
    mask
}

/// The continuous extension's coefficients of an accepted attempt from
/// (y, k1) with step h to `y_new`, for one trajectory or for lanes of
/// them (the same operations either way).
#[inline(always)]
pub(super) fn dense_output<L: Real, const N: usize>(
    h: L,
    (y, y_new): (&[L; N], &[L; N]),
    k1: &[L; N],
    k: &[[L; N]; 6],
) -> [[L; N]; 5] {
    let c = L::splat;
    let [_, k3, k4, k5, k6, k7] = k;
    let mut dense = [[c(0.0); N]; 5];
    for i in 0..N {
        let dy = y_new[i] - y[i];
        let bspl = h * k1[i] - dy;
        dense[0][i] = y[i];
        dense[1][i] = dy;
        dense[2][i] = bspl;
        dense[3][i] = dy - h * k7[i] - bspl;
        dense[4][i] = h
            * (c(D1) * k1[i]
                + c(D3) * k3[i]
                + c(D4) * k4[i]
                + c(D5) * k5[i]
                + c(D6) * k6[i]
                + c(D7) * k7[i]);
    }
    dense
}

/// Where a step stands between its attempts: the trial step size and
/// whether the last attempt was rejected (which caps the next step's
/// growth). The scalar step keeps it on the stack; a lane keeps it across
/// lane steps, so that a lane that rejects retries while the others move
/// on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Attempt {
    pub h: f64,
    pub rejected_last: bool,
}

impl Attempt {
    /// The first attempt of a step: the controller's proposal.
    pub(super) fn start<const N: usize>(solver: &Solver<N>, o: &Dopri5Options) -> Self {
        Attempt {
            h: solver.h_next.min(o.max_step),
            rejected_last: false,
        }
    }
}

/// Fails when the step cannot be attempted: too many steps, or a step
/// size below the minimum (or too small to move t).
pub(super) fn guard<const N: usize>(
    solver: &Solver<N>,
    attempt: &Attempt,
    o: &Dopri5Options,
) -> Result<(), IntegrateError> {
    let (t, h) = (solver.t, attempt.h);
    if solver.stats.steps + solver.stats.rejected_steps >= o.max_steps {
        return Err(IntegrateError::TooManySteps {
            t,
            steps: solver.stats.steps + solver.stats.rejected_steps,
        });
    }
    if h < o.min_step || t + h == t {
        return Err(IntegrateError::StepSizeUnderflow {
            t,
            step: h,
            min_step: o.min_step,
        });
    }
    Ok(())
}

/// The six new stages of one attempt from (t, y) with first stage k1 and
/// step h, for one trajectory or for lanes of them: k2 .. k7 into `k`, and
/// the fifth-order end point. k7 is the derivative there.
#[inline(always)]
pub(super) fn stages<L: Real, const N: usize, E>(
    mut rhs: impl FnMut(L, &[L; N], &mut [L; N]) -> Result<(), E>,
    t: L,
    y: &[L; N],
    k1: &[L; N],
    h: L,
    k: &mut [[L; N]; 6],
) -> Result<[L; N], E> {
    let c = L::splat;
    let [k2, k3, k4, k5, k6, k7] = k;
    rhs(t + c(C2) * h, &combine(y, h, [A21], [k1]), k2)?;
    rhs(t + c(C3) * h, &combine(y, h, [A31, A32], [k1, &*k2]), k3)?;
    rhs(
        t + c(C4) * h,
        &combine(y, h, [A41, A42, A43], [k1, &*k2, &*k3]),
        k4,
    )?;
    rhs(
        t + c(C5) * h,
        &combine(y, h, [A51, A52, A53, A54], [k1, &*k2, &*k3, &*k4]),
        k5,
    )?;
    rhs(
        t + h,
        &combine(
            y,
            h,
            [A61, A62, A63, A64, A65],
            [k1, &*k2, &*k3, &*k4, &*k5],
        ),
        k6,
    )?;
    let y_new = combine(
        y,
        h,
        [A71, A73, A74, A75, A76],
        [k1, &*k3, &*k4, &*k5, &*k6],
    );
    rhs(t + h, &y_new, k7)?;
    Ok(y_new)
}

/// The controller's verdict on an attempt whose stages gave `estimate`:
/// the evaluation that failed, or whether the end point and its
/// derivative are finite ([`finite_mask`]) with the error norm
/// ([`error_norm`]). Accepted (`true`): the solver's next step size and
/// controller memory are updated, and the caller accepts the end point
/// with [`dense_output`]. Rejected (`false`): `attempt` holds the smaller
/// step. Counts the attempt's six evaluations and, on a rejection, the
/// rejected step. The scalar step and every lane decide here, so that a
/// lane's step sizes are the scalar path's.
pub(super) fn decide<const N: usize>(
    solver: &mut Solver<N>,
    attempt: &mut Attempt,
    o: &Dopri5Options,
    estimate: Result<(bool, f64), SystemError>,
) -> Result<bool, IntegrateError> {
    let (t, h) = (solver.t, attempt.h);
    solver.stats.rhs_evaluations += 6;
    // A stage that fails or overflows on a trial step is a reason to
    // try a smaller step, not yet a divergence: only a failure at the
    // minimum step ends the integration.
    let e = match estimate {
        Ok((true, e)) => e,
        Ok(_) | Err(_) if h * FAC_MIN >= o.min_step => {
            solver.stats.rejected_steps += 1;
            attempt.h *= FAC_MIN;
            attempt.rejected_last = true;
            return Ok(false);
        }
        Ok((false, e)) => e,
        Err(source) => return Err(IntegrateError::Model { t, source }),
    };
    let fac11 = e.powf(EXPO1);
    if e <= 1.0 {
        // PI control: the previous error damps the growth.
        let mut fac = fac11 / solver.err_prev.powf(BETA);
        fac = (fac / SAFETY).clamp(1.0 / FAC_MAX, 1.0 / FAC_MIN);
        let mut h_new = (h / fac).min(o.max_step);
        if attempt.rejected_last {
            h_new = h_new.min(h);
        }
        solver.err_prev = e.max(1e-4);
        solver.h_next = h_new;
        return Ok(true);
    }
    solver.stats.rejected_steps += 1;
    attempt.h /= (fac11 / SAFETY).min(1.0 / FAC_MIN);
    attempt.rejected_last = true;
    Ok(false)
}

/// Which leading components steer the step size and which are checked for
/// divergence.
pub(super) fn components<const N: usize, S: OdeSystem<N>>(system: &S) -> (usize, usize) {
    (
        system.error_controlled().min(N),
        system.divergence_checked().min(N),
    )
}

/// One attempt on the scalar path, accepted (`true`, the solver has
/// moved) or rejected (`false`, `attempt` holds the smaller step).
pub(super) fn attempt<const N: usize, S: OdeSystem<N>>(
    solver: &mut Solver<N>,
    system: &S,
    o: &Dopri5Options,
    attempt: &mut Attempt,
) -> Result<bool, IntegrateError> {
    guard(solver, attempt, o)?;
    let (t, y, k1, h) = (solver.t, *solver.y(), *solver.derivative(), attempt.h);
    let mut k = [[0.0; N]; 6];
    let y_new = match stages(|t, y, f| system.rhs(t, y, f), t, &y, &k1, h, &mut k) {
        Ok(y_new) => y_new,
        Err(source) => {
            // Rejected, or the error: never accepted.
            decide(solver, attempt, o, Err(source))?;
            return Ok(false);
        }
    };
    let (controlled, checked) = components(system);
    let finite = finite_mask(checked, &y_new, &k[5]) != 0;
    let sum = error_sum(controlled, (o.atol, o.rtol), h, (&y, &y_new), &k1, &k);
    if !decide(
        solver,
        attempt,
        o,
        Ok((finite, error_norm(sum, controlled))),
    )? {
        return Ok(false);
    }
    let dense = dense_output(h, (&y, &y_new), &k1, &k);
    solver.accept(system, t + h, y_new, Some(k[5]), Some(&dense))?;
    Ok(true)
}

/// One accepted step: attempts until one is accepted or the step fails.
pub(super) fn step<const N: usize, S: OdeSystem<N>>(
    solver: &mut Solver<N>,
    system: &S,
    o: &Dopri5Options,
) -> Result<(), IntegrateError> {
    let mut state = Attempt::start(solver, o);
    while !attempt(solver, system, o, &mut state)? {}
    Ok(())
}

/// Hairer's initial-step heuristic: a step for which an explicit Euler step
/// would make an error of about the tolerance, refined with an estimate of
/// the second derivative.
pub(super) fn initial_step<const N: usize, S: OdeSystem<N>>(
    system: &S,
    solver: &mut Solver<N>,
    o: &Dopri5Options,
) -> Result<f64, IntegrateError> {
    let controlled = system.error_controlled().min(N).max(1);
    let (t, y, f) = (solver.t, *solver.y(), *solver.derivative());
    let scale = |i: usize| o.atol + o.rtol * y[i].abs();
    let rms = |v: &dyn Fn(usize) -> f64| {
        ((0..controlled).map(|i| v(i) * v(i)).sum::<f64>() / controlled as f64).sqrt()
    };
    let d0 = rms(&|i| y[i] / scale(i));
    let d1 = rms(&|i| f[i] / scale(i));
    let h0 = if d0 < 1e-5 || d1 < 1e-5 {
        1e-6
    } else {
        0.01 * d0 / d1
    }
    .min(o.max_step);
    let y1 = combine(&y, h0, [1.0], [&f]);
    let mut f1 = [0.0; N];
    system
        .rhs(t + h0, &y1, &mut f1)
        .map_err(|source| IntegrateError::Model { t, source })?;
    solver.stats.rhs_evaluations += 1;
    let d2 = rms(&|i| (f1[i] - f[i]) / scale(i)) / h0;
    let h1 = if d1.max(d2) <= 1e-15 {
        (h0 * 1e-3).max(1e-6)
    } else {
        (0.01 / d1.max(d2)).powf(0.2)
    };
    Ok((100.0 * h0).min(h1).min(o.max_step).max(o.min_step))
}
