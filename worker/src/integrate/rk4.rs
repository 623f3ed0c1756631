//! The classical fourth-order Runge-Kutta method with a fixed step.
//!
//! This is the paper's integrator. Time is computed as t0 + n h rather than
//! accumulated, so that after a million steps the sample grid has not
//! drifted and stroboscopic samples stay on the forcing phase. The derivative
//! at the end of a step is the first stage of the next, so a step costs
//! four right-hand-side evaluations and the cubic Hermite dense output comes
//! for free.

use super::{IntegrateError, OdeSystem, Solver, combine};

pub(super) fn step<const N: usize, S: OdeSystem<N>>(
    solver: &mut Solver<N>,
    system: &S,
    h: f64,
) -> Result<(), IntegrateError> {
    let t = solver.t;
    // Borrowed, not copied: the state is read until the step is combined.
    let (y, k1) = (solver.y(), solver.derivative());
    let model_err = |source| IntegrateError::Model { t, source };
    let mut k2 = [0.0; N];
    let mut k3 = [0.0; N];
    let mut k4 = [0.0; N];
    let half = 0.5 * h;
    system
        .rhs(t + half, &combine(y, half, [1.0], [k1]), &mut k2)
        .map_err(model_err)?;
    system
        .rhs(t + half, &combine(y, half, [1.0], [&k2]), &mut k3)
        .map_err(model_err)?;
    system
        .rhs(t + h, &combine(y, h, [1.0], [&k3]), &mut k4)
        .map_err(model_err)?;
    let y_new = combine(
        y,
        h,
        [1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0],
        [k1, &k2, &k3, &k4],
    );
    solver.stats.rhs_evaluations += 3;
    // t0 + n h, not t + h: no accumulated round-off in the time grid.
    let t_new = solver.t0 + (solver.stats.steps + 1) as f64 * h;
    // The derivative at the (projected) end point is evaluated by `accept`;
    // it is the next step's first stage and the Hermite end slope.
    solver.accept(system, t_new, y_new, None, None)
}
