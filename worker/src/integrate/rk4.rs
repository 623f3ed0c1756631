//! The classical fourth-order Runge-Kutta method with a fixed step.
//!
//! This is the paper's integrator. Time is computed as t0 + n h rather than
//! accumulated, so that after a million steps the sample grid has not
//! drifted and stroboscopic samples stay on the forcing phase. The derivative
//! at the end of a step is the first stage of the next, so a step costs
//! four right-hand-side evaluations and the cubic Hermite dense output comes
//! for free.

use super::{IntegrateError, OdeSystem, Solver, combine};
use crate::lanes::Real;

/// The end point of one step from (t, y) with first stage k1 = f(t, y):
/// the arithmetic of a step, shared by the scalar solver and the lanes.
#[inline(always)]
pub(super) fn advance<L: Real, const N: usize, E>(
    mut rhs: impl FnMut(L, &[L; N], &mut [L; N]) -> Result<(), E>,
    t: L,
    y: &[L; N],
    k1: &[L; N],
    h: L,
) -> Result<[L; N], E> {
    let zero = L::splat(0.0);
    let mut k2 = [zero; N];
    let mut k3 = [zero; N];
    let mut k4 = [zero; N];
    let half = L::splat(0.5) * h;
    rhs(t + half, &combine(y, half, [1.0], [k1]), &mut k2)?;
    rhs(t + half, &combine(y, half, [1.0], [&k2]), &mut k3)?;
    rhs(t + h, &combine(y, h, [1.0], [&k3]), &mut k4)?;
    Ok(combine(
        y,
        h,
        [1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0],
        [k1, &k2, &k3, &k4],
    ))
}

/// t0 + n h, not t + h: no accumulated round-off in the time grid.
#[inline(always)]
pub(super) fn end_time<const N: usize>(solver: &Solver<N>, h: f64) -> f64 {
    solver.t0 + (solver.stats.steps + 1) as f64 * h
}

pub(super) fn step<const N: usize, S: OdeSystem<N>>(
    solver: &mut Solver<N>,
    system: &S,
    h: f64,
) -> Result<(), IntegrateError> {
    let t = solver.t;
    // Borrowed, not copied: the state is read until the step is combined.
    let (y, k1) = (solver.y(), solver.derivative());
    let y_new = advance(|t, y, f| system.rhs(t, y, f), t, y, k1, h)
        .map_err(|source| IntegrateError::Model { t, source })?;
    solver.stats.rhs_evaluations += 3;
    let t_new = end_time(solver, h);
    // The derivative at the (projected) end point is evaluated by `accept`;
    // it is the next step's first stage and the Hermite end slope.
    solver.accept(system, t_new, y_new, None, None)
}
