//! The integration loop every flow shares: a step-wise solver stepped
//! from t = 0 to the window's end, the samples of the grid filled from
//! each step's dense output, the cancel token, the budget and progress
//! looked at between steps.
//!
//! [`drive_steps`] runs one flow; [`Driving`] is where it stands between
//! two steps, in three calls (begin, after each step, end) that the lanes
//! make for many flows stepped together, so a flow's samples and checks
//! are the same whichever ran it.

use super::{
    CHECK_EVERY, PROGRESS_EVERY, PROGRESS_TOTAL, SampleGrid, SimulateError, SimulationSpec,
};
use crate::control::{CancelToken, Progress, StepBudget};
use crate::integrate::{IntegrateError, Method, OdeSystem, Solver, StepStats, SystemError};

/// Where a driven integration ended.
#[derive(Debug, Clone, Copy)]
pub struct DriveEnd<const N: usize> {
    pub stats: StepStats,
    /// The end of the last step, at or just past `t_end`.
    pub t: f64,
    /// The state there.
    pub y: [f64; N],
}

/// The integration loop shared by every flow: steps from t = 0 until
/// `t_end`, calls `on_step` after every accepted step and `on_sample` at
/// every grid time (interpolated from the dense output and, for constrained
/// systems, projected). Returns the solver's work and the time reached
/// (the end of the last step, at or just past `t_end`).
#[expect(
    clippy::too_many_arguments,
    reason = "the loop's inputs are all distinct"
)]
pub fn drive<const N: usize, S: OdeSystem<N>>(
    system: &S,
    method: Method,
    y0: [f64; N],
    t_end: f64,
    grid: &SampleGrid,
    cancel: &CancelToken,
    progress: &dyn Progress,
    on_step: impl FnMut(f64, &[f64; N]),
    on_sample: impl FnMut(f64, &[f64; N]) -> Result<(), SystemError>,
) -> Result<(StepStats, f64), SimulateError> {
    let unlimited = StepBudget::unlimited();
    let charge = Charge {
        budget: &unlimited,
        weight: 1,
    };
    let end = drive_plain(
        system, method, y0, t_end, grid, cancel, charge, progress, on_step, on_sample,
    )?;
    Ok((end.stats, end.t))
}

/// Where a flow's steps are charged: a job's shared budget, at `weight`
/// plain steps per step (1 + k with k tangent vectors).
#[derive(Debug, Clone, Copy)]
pub struct Charge<'a> {
    pub budget: &'a StepBudget,
    pub weight: u64,
}

/// Plain steps one step of `spec`'s run costs: 1, plus one per tangent
/// vector (the work model's weight, see `study::work`).
pub(super) fn step_weight(spec: &SimulationSpec) -> u64 {
    1 + spec.lyapunov.map_or(0, |l| l.exponents as u64)
}

/// [`drive`] with the final state in the answer.
#[expect(
    clippy::too_many_arguments,
    reason = "the loop's inputs are all distinct"
)]
pub(super) fn drive_plain<const N: usize, S: OdeSystem<N>>(
    system: &S,
    method: Method,
    y0: [f64; N],
    t_end: f64,
    grid: &SampleGrid,
    cancel: &CancelToken,
    charge: Charge<'_>,
    progress: &dyn Progress,
    mut on_step: impl FnMut(f64, &[f64; N]),
    on_sample: impl FnMut(f64, &[f64; N]) -> Result<(), SystemError>,
) -> Result<DriveEnd<N>, SimulateError> {
    drive_steps(
        system,
        method,
        y0,
        t_end,
        grid,
        cancel,
        charge,
        progress,
        |t, y| {
            on_step(t, y);
            Ok(None)
        },
        on_sample,
    )
}

/// [`drive`], with an `on_step` that may hand back a replacement for the
/// state just reached (the Lyapunov driver's re-orthonormalised tangents;
/// the solver re-evaluates the derivative there), and the final state in
/// the answer.
#[expect(
    clippy::too_many_arguments,
    reason = "the loop's inputs are all distinct"
)]
pub fn drive_steps<const N: usize, S: OdeSystem<N>>(
    system: &S,
    method: Method,
    y0: [f64; N],
    t_end: f64,
    grid: &SampleGrid,
    cancel: &CancelToken,
    charge: Charge<'_>,
    progress: &dyn Progress,
    mut on_step: impl FnMut(f64, &[f64; N]) -> Result<Option<[f64; N]>, SystemError>,
    mut on_sample: impl FnMut(f64, &[f64; N]) -> Result<(), SystemError>,
) -> Result<DriveEnd<N>, SimulateError> {
    let mut solver = Solver::new(system, method, 0.0, y0)?;
    let mut driving = Driving::begin(&solver, t_end, grid, &mut on_sample)?;
    while driving.wants_step(&solver, grid) {
        solver.step(system)?;
        driving.after_step(
            system,
            &mut solver,
            grid,
            cancel,
            charge,
            progress,
            &mut on_step,
            &mut on_sample,
        )?;
    }
    Ok(driving.end(&solver, charge, progress))
}

/// Where the driver of one flow stands between two steps: the next sample
/// of the grid and the steps taken. [`drive_steps`] runs it step after
/// step; the lanes of [`super::lanes`] run many side by side, stepping them
/// together, through the same three calls.
#[derive(Debug, Clone, Copy)]
pub(super) struct Driving {
    t_last: f64,
    j: usize,
    steps: u64,
}

impl Driving {
    /// Takes the samples at the start time (no transient), which need no
    /// step.
    pub(super) fn begin<const N: usize>(
        solver: &Solver<N>,
        t_end: f64,
        grid: &SampleGrid,
        on_sample: &mut impl FnMut(f64, &[f64; N]) -> Result<(), SystemError>,
    ) -> Result<Self, SimulateError> {
        // Adaptive steps may overshoot t_end; the grid never extends past it.
        let t_last = t_end.max(grid.last_time().unwrap_or(0.0));
        let mut j = 0;
        while j < grid.count && grid.time(j) <= 0.0 {
            on_sample(0.0, solver.y()).map_err(sample_err(0.0))?;
            j += 1;
        }
        Ok(Driving {
            t_last,
            j,
            steps: 0,
        })
    }

    /// Whether the run needs another step.
    pub(super) fn wants_step<const N: usize>(&self, solver: &Solver<N>, grid: &SampleGrid) -> bool {
        self.j < grid.count || solver.t() < self.t_last * (1.0 - 1e-12)
    }

    /// After each accepted step: `on_step`, the samples the step covers,
    /// the looks at the cancel token and the budget, progress.
    #[expect(
        clippy::too_many_arguments,
        reason = "the loop's inputs are all distinct"
    )]
    pub(super) fn after_step<const N: usize, S: OdeSystem<N>>(
        &mut self,
        system: &S,
        solver: &mut Solver<N>,
        grid: &SampleGrid,
        cancel: &CancelToken,
        charge: Charge<'_>,
        progress: &dyn Progress,
        on_step: &mut impl FnMut(f64, &[f64; N]) -> Result<Option<[f64; N]>, SystemError>,
        on_sample: &mut impl FnMut(f64, &[f64; N]) -> Result<(), SystemError>,
    ) -> Result<(), SimulateError> {
        let (steps, samples) = (on_step, on_sample);
        let mut at = |t: f64, solver: &Solver<N>| {
            let mut y = solver.interpolate(t);
            system.project(t, &mut y)?;
            Ok(y)
        };
        self.after_step_with(
            system,
            solver,
            grid,
            (cancel, charge, progress),
            steps,
            &mut at,
            samples,
        )
    }

    /// The grid times the next [`Driving::after_step`] interpolates the
    /// step at (and projects there), in order: what lanes project for
    /// several runs at once before their `after_step`s.
    pub(super) fn interpolated_times<'g, const N: usize>(
        &self,
        solver: &Solver<N>,
        grid: &'g SampleGrid,
    ) -> impl Iterator<Item = f64> + 'g {
        let (t_prev, t) = (solver.t_prev(), solver.t());
        let tolerance = 1e-9 * (t - t_prev);
        (self.j..grid.count)
            .map(|j| grid.time(j))
            .take_while(move |&ts| ts <= t + tolerance)
            .filter(move |&ts| (ts - t).abs() > tolerance)
    }

    /// [`Driving::after_step`] with the state at each grid time inside
    /// the step given by `at` (which must give the solver's interpolant
    /// there projected by the system's [`OdeSystem::project`], bit for
    /// bit: lanes hand over the samples they projected together).
    #[expect(
        clippy::too_many_arguments,
        reason = "the loop's inputs are all distinct"
    )]
    pub(super) fn after_step_with<const N: usize, S: OdeSystem<N>>(
        &mut self,
        system: &S,
        solver: &mut Solver<N>,
        grid: &SampleGrid,
        (cancel, charge, progress): (&CancelToken, Charge<'_>, &dyn Progress),
        on_step: &mut impl FnMut(f64, &[f64; N]) -> Result<Option<[f64; N]>, SystemError>,
        at: &mut impl FnMut(f64, &Solver<N>) -> Result<[f64; N], SystemError>,
        on_sample: &mut impl FnMut(f64, &[f64; N]) -> Result<(), SystemError>,
    ) -> Result<(), SimulateError> {
        self.steps += 1;
        let steps = self.steps;
        let (t_prev, t) = (solver.t_prev(), solver.t());
        if let Some(replacement) = on_step(t, solver.y()).map_err(sample_err(t))? {
            solver.replace_state(system, replacement)?;
        }
        let tolerance = 1e-9 * (t - t_prev);
        while self.j < grid.count && grid.time(self.j) <= t + tolerance {
            let ts = grid.time(self.j);
            if (ts - t).abs() <= tolerance {
                on_sample(t, solver.y()).map_err(sample_err(t))?;
            } else {
                let y = at(ts, solver).map_err(sample_err(ts))?;
                on_sample(ts, &y).map_err(sample_err(ts))?;
            }
            self.j += 1;
        }
        if steps.is_multiple_of(CHECK_EVERY) {
            if cancel.is_cancelled() {
                return Err(SimulateError::Cancelled { t });
            }
            if !charge.budget.charge(CHECK_EVERY * charge.weight) {
                return Err(SimulateError::OverBudget {
                    t,
                    limit: charge.budget.limit(),
                });
            }
        }
        if steps.is_multiple_of(PROGRESS_EVERY) {
            let done = ((t / self.t_last).min(1.0) * PROGRESS_TOTAL as f64) as u64;
            progress.report(done.min(PROGRESS_TOTAL - 1), PROGRESS_TOTAL);
        }
        Ok(())
    }

    /// Charges the steps not yet charged and reports completion.
    pub(super) fn end<const N: usize>(
        &self,
        solver: &Solver<N>,
        charge: Charge<'_>,
        progress: &dyn Progress,
    ) -> DriveEnd<N> {
        charge
            .budget
            .charge(self.steps % CHECK_EVERY * charge.weight);
        progress.report(PROGRESS_TOTAL, PROGRESS_TOTAL);
        DriveEnd {
            stats: solver.stats(),
            t: solver.t(),
            y: *solver.y(),
        }
    }
}

/// A system's error at `t` (raised by a sampling callback, or by an
/// evaluation outside the solver), as the integration error there.
pub(super) fn sample_err(t: f64) -> impl Fn(SystemError) -> SimulateError {
    move |source| SimulateError::Integrate(IntegrateError::Model { t, source })
}
