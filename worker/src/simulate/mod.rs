//! One simulation: a model advanced in time, sampled, and checked.
//!
//! The driver owns the integration loop (the solvers are step-wise), which is
//! where cancellation is checked and progress reported, and where the
//! sample grid is laid: samples are an arithmetic progression of times (or
//! iterates, for maps) fixed before the run starts, filled from each step's
//! dense output, so an adaptive solver's step choice never moves a sample.
//! Diagnostics are gathered on every accepted step, not only at samples,
//! because constraint drift and energy errors between samples are exactly
//! what a researcher needs to know about before trusting a portrait.
//!
//! The result carries no wall-clock time: results must be byte-identical
//! whenever the spec is, so wall time travels beside them
//! ([`Simulation::wall_time`]).

mod sampling;

pub use sampling::{SampleGrid, Sampling, TimeWindow, map_grid};

use crate::control::{CancelToken, NoProgress, Progress, StepBudget};
use crate::integrate::{IntegrateError, Method, OdeSystem, Solver, StepStats};
use crate::model::five_bar::state;
use crate::model::{Duffing, FiveBar, Logistic, ModelError};
use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};

/// A validated model, ready to simulate.
#[derive(Debug, Clone, PartialEq)]
pub enum Model {
    FiveBar(FiveBar),
    Duffing(Duffing),
    Logistic(Logistic),
}

impl Model {
    /// Observable names this model offers.
    pub fn observables(&self) -> &'static [&'static str] {
        match self {
            Model::FiveBar(_) => FiveBar::OBSERVABLES,
            Model::Duffing(_) => Duffing::OBSERVABLES,
            Model::Logistic(_) => Logistic::OBSERVABLES,
        }
    }

    /// The period of the stroboscopic section: the crank revolution or the
    /// forcing period; `None` for maps.
    pub fn section_period(&self) -> Option<f64> {
        match self {
            Model::FiveBar(m) => Some(m.crank_period()),
            Model::Duffing(m) => Some(m.forcing_period()),
            Model::Logistic(_) => None,
        }
    }

    /// Whether time is continuous (a flow) rather than iterations (a map).
    pub fn is_flow(&self) -> bool {
        !matches!(self, Model::Logistic(_))
    }
}

/// Everything one simulation needs, already checked.
#[derive(Debug, Clone, PartialEq)]
pub struct SimulationSpec {
    pub model: Model,
    /// Ignored for maps.
    pub method: Method,
    pub window: TimeWindow,
    pub sampling: Sampling,
    /// Observable names, each one of `model.observables()`.
    pub observables: Vec<String>,
}

/// One sampled observable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Series {
    pub name: String,
    pub values: Vec<f64>,
}

/// How far the mechanism strayed from its constraints over the run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ConstraintDrift {
    /// max |Phi1|, |Phi2| over all steps (m).
    pub max_position_residual_m: f64,
    /// max |Phi1'|, |Phi2'| over all steps (m/s).
    pub max_velocity_residual_m_per_s: f64,
    /// max |th1 - w t| over all steps (rad).
    pub max_drive_residual_rad: f64,
}

/// The energy balance T(t) - T(0) = W_motor + W_torques + W_friction.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EnergyBalance {
    /// Kinetic energy at the start and at the end (J).
    pub initial_kinetic_j: f64,
    pub final_kinetic_j: f64,
    /// Work done by the motor, the applied torques and friction (J).
    pub work_motor_j: f64,
    pub work_torques_j: f64,
    pub work_friction_j: f64,
    /// Integral of the absolute powers: the energy that changed hands (J).
    pub exchanged_j: f64,
    /// max over all steps of |T(t) - T(0) - W(t)| (J).
    pub max_residual_j: f64,
    /// max_residual_j / exchanged_j (0 when nothing was exchanged).
    pub relative_residual: f64,
}

/// What every simulation reports about its own trustworthiness.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Diagnostics {
    /// Integrator work (zeros for maps, whose work is `iterations`).
    #[serde(flatten)]
    pub stats: StepStats,
    /// Map iterations, or flow end time reached (s).
    pub simulated: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub constraints: Option<ConstraintDrift>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub energy: Option<EnergyBalance>,
}

/// A finished simulation.
#[derive(Debug, Clone, PartialEq)]
pub struct Simulation {
    /// One series per requested observable, in the requested order.
    pub series: Vec<Series>,
    pub diagnostics: Diagnostics,
    /// Wall-clock time spent; kept out of the deterministic result.
    pub wall_time: Duration,
}

impl Simulation {
    /// The series of the named observable.
    pub fn series(&self, name: &str) -> Option<&[f64]> {
        self.series
            .iter()
            .find(|s| s.name == name)
            .map(|s| s.values.as_slice())
    }
}

/// Why a simulation did not finish.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimulateError {
    #[error(transparent)]
    Integrate(#[from] IntegrateError),
    #[error("cancelled at t = {t}")]
    Cancelled { t: f64 },
    /// The job's shared step budget ran out (see [`StepBudget`]).
    #[error("the job's budget of {limit} steps ran out at t = {t}")]
    OverBudget { t: f64, limit: u64 },
    #[error("unknown observable `{name}` for this model (known: {known})")]
    UnknownObservable { name: String, known: String },
    #[error("invalid sampling: {reason}")]
    InvalidSampling { reason: String },
    #[error("sample {index} of `{name}` is not finite")]
    NonFiniteSample { name: String, index: usize },
}

/// How often the driver looks at the cancel token and reports progress (in
/// accepted steps). Checking is an atomic load; every 64 steps keeps a
/// five-bar RK4 run within ~0.1 ms of a cancel.
const CHECK_EVERY: u64 = 64;
const PROGRESS_EVERY: u64 = 4096;
/// Progress of a single simulation is reported in thousandths.
pub const PROGRESS_TOTAL: u64 = 1000;

/// Runs a simulation to completion, or until cancelled.
pub fn simulate(
    spec: &SimulationSpec,
    cancel: &CancelToken,
    progress: &dyn Progress,
) -> Result<Simulation, SimulateError> {
    simulate_within(spec, cancel, &StepBudget::unlimited(), progress)
}

/// Runs a simulation that charges its steps (map iterations) to a job's
/// shared `budget`, stopping with [`SimulateError::OverBudget`] once the job
/// has spent it.
pub fn simulate_within(
    spec: &SimulationSpec,
    cancel: &CancelToken,
    budget: &StepBudget,
    progress: &dyn Progress,
) -> Result<Simulation, SimulateError> {
    let started = Instant::now();
    for name in &spec.observables {
        if !spec.model.observables().contains(&name.as_str()) {
            return Err(SimulateError::UnknownObservable {
                name: name.clone(),
                known: spec.model.observables().join(", "),
            });
        }
    }
    let mut columns: Vec<Vec<f64>> = vec![Vec::new(); spec.observables.len()];
    let diagnostics = match &spec.model {
        Model::Logistic(map) => run_map(map, spec, &mut columns, cancel, budget, progress)?,
        Model::Duffing(duffing) => {
            let grid =
                SampleGrid::new(&spec.window, &spec.sampling, Some(duffing.forcing_period()))?;
            let observe = |t: f64, y: &[f64; 2], out: &mut Vec<Vec<f64>>| {
                for (col, name) in out.iter_mut().zip(&spec.observables) {
                    col.push(Duffing::observable(name, t, y).unwrap_or(f64::NAN));
                }
                Ok(())
            };
            let (stats, t_end) = drive_within(
                duffing,
                spec.method,
                duffing.initial_state(),
                spec.window.end(),
                &grid,
                cancel,
                budget,
                progress,
                |_, _| {},
                |t, y| observe(t, y, &mut columns),
            )?;
            Diagnostics {
                stats,
                simulated: t_end,
                constraints: None,
                energy: None,
            }
        }
        Model::FiveBar(mechanism) => {
            run_five_bar(mechanism, spec, &mut columns, cancel, budget, progress)?
        }
    };
    let series: Vec<Series> = spec
        .observables
        .iter()
        .zip(columns)
        .map(|(name, values)| Series {
            name: name.clone(),
            values,
        })
        .collect();
    for s in &series {
        if let Some(j) = s.values.iter().position(|v| !v.is_finite()) {
            return Err(SimulateError::NonFiniteSample {
                name: s.name.clone(),
                index: j,
            });
        }
    }
    Ok(Simulation {
        series,
        diagnostics,
        wall_time: started.elapsed(),
    })
}

/// Runs with no cancellation and no progress: for tests and examples.
pub fn simulate_simple(spec: &SimulationSpec) -> Result<Simulation, SimulateError> {
    simulate(spec, &CancelToken::new(), &NoProgress)
}

/// Map iterations between two looks at the cancel token and the budget.
const MAP_CHECK_EVERY: u64 = 1 << 16;

fn run_map(
    map: &Logistic,
    spec: &SimulationSpec,
    columns: &mut [Vec<f64>],
    cancel: &CancelToken,
    budget: &StepBudget,
    progress: &dyn Progress,
) -> Result<Diagnostics, SimulateError> {
    let (transient, stride, count) = map_grid(&spec.window, &spec.sampling)?;
    let mut x = map.x0;
    let mut n: u64 = 0;
    let last = transient + stride * count.saturating_sub(1);
    for target in (0..count).map(|j| transient + j * stride) {
        while n < target {
            x = map.next(x);
            n += 1;
            if n.is_multiple_of(MAP_CHECK_EVERY) {
                if cancel.is_cancelled() {
                    return Err(SimulateError::Cancelled { t: n as f64 });
                }
                if !budget.charge(MAP_CHECK_EVERY) {
                    return Err(SimulateError::OverBudget {
                        t: n as f64,
                        limit: budget.limit(),
                    });
                }
                progress.report(n * PROGRESS_TOTAL / last.max(1), PROGRESS_TOTAL);
            }
        }
        for (col, name) in columns.iter_mut().zip(&spec.observables) {
            col.push(match name.as_str() {
                "n" => n as f64,
                "x_next" => map.next(x),
                _ => x,
            });
        }
    }
    budget.charge(n % MAP_CHECK_EVERY);
    progress.report(PROGRESS_TOTAL, PROGRESS_TOTAL);
    Ok(Diagnostics {
        stats: StepStats::default(),
        simulated: n as f64,
        constraints: None,
        energy: None,
    })
}

fn run_five_bar(
    mechanism: &FiveBar,
    spec: &SimulationSpec,
    columns: &mut [Vec<f64>],
    cancel: &CancelToken,
    budget: &StepBudget,
    progress: &dyn Progress,
) -> Result<Diagnostics, SimulateError> {
    let grid = SampleGrid::new(&spec.window, &spec.sampling, Some(mechanism.crank_period()))?;
    let y0 = mechanism.initial_state();
    let t0_energy = mechanism.kinetic_energy(&y0);
    let mut drift = ConstraintDrift {
        max_position_residual_m: 0.0,
        max_velocity_residual_m_per_s: 0.0,
        max_drive_residual_rad: 0.0,
    };
    let mut max_residual: f64 = 0.0;
    let needs_dynamics = spec
        .observables
        .iter()
        .any(|n| FiveBar::observable_needs_dynamics(n));
    let mut monitor = |t: f64, y: &[f64; state::LEN]| {
        let (phi, rate, kinetic) = mechanism.checks(t, y);
        drift.max_position_residual_m = drift
            .max_position_residual_m
            .max(phi[0].abs())
            .max(phi[1].abs());
        drift.max_velocity_residual_m_per_s = drift
            .max_velocity_residual_m_per_s
            .max(rate[0].abs())
            .max(rate[1].abs());
        drift.max_drive_residual_rad = drift.max_drive_residual_rad.max(phi[2].abs());
        let work = y[state::W_MOTOR] + y[state::W_TORQUES] + y[state::W_FRICTION];
        let residual = kinetic - t0_energy - work;
        max_residual = max_residual.max(residual.abs());
    };
    monitor(0.0, &y0);
    let mut sample = |t: f64, y: &[f64; state::LEN]| -> Result<(), ModelError> {
        let dynamics = if needs_dynamics {
            Some(mechanism.dynamics(t, y)?)
        } else {
            None
        };
        for (col, name) in columns.iter_mut().zip(&spec.observables) {
            col.push(
                mechanism
                    .observable(name, t, y, dynamics.as_ref())
                    .unwrap_or(f64::NAN),
            );
        }
        Ok(())
    };
    let mut y_end = y0;
    let (stats, t_end) = drive_within(
        mechanism,
        spec.method,
        y0,
        spec.window.end(),
        &grid,
        cancel,
        budget,
        progress,
        |t, y| {
            monitor(t, y);
            y_end = *y;
        },
        &mut sample,
    )?;
    let exchanged = y_end[state::E_EXCHANGED];
    let energy = EnergyBalance {
        initial_kinetic_j: t0_energy,
        final_kinetic_j: mechanism.kinetic_energy(&y_end),
        work_motor_j: y_end[state::W_MOTOR],
        work_torques_j: y_end[state::W_TORQUES],
        work_friction_j: y_end[state::W_FRICTION],
        exchanged_j: exchanged,
        max_residual_j: max_residual,
        relative_residual: if exchanged > 0.0 {
            max_residual / exchanged
        } else {
            0.0
        },
    };
    Ok(Diagnostics {
        stats,
        simulated: t_end,
        constraints: Some(drift),
        energy: Some(energy),
    })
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
    on_sample: impl FnMut(f64, &[f64; N]) -> Result<(), ModelError>,
) -> Result<(StepStats, f64), SimulateError> {
    drive_within(
        system,
        method,
        y0,
        t_end,
        grid,
        cancel,
        &StepBudget::unlimited(),
        progress,
        on_step,
        on_sample,
    )
}

/// [`drive`], charging every accepted step to a job's shared `budget`.
#[expect(
    clippy::too_many_arguments,
    reason = "the loop's inputs are all distinct"
)]
pub fn drive_within<const N: usize, S: OdeSystem<N>>(
    system: &S,
    method: Method,
    y0: [f64; N],
    t_end: f64,
    grid: &SampleGrid,
    cancel: &CancelToken,
    budget: &StepBudget,
    progress: &dyn Progress,
    mut on_step: impl FnMut(f64, &[f64; N]),
    mut on_sample: impl FnMut(f64, &[f64; N]) -> Result<(), ModelError>,
) -> Result<(StepStats, f64), SimulateError> {
    let mut solver = Solver::new(system, method, 0.0, y0)?;
    // Adaptive steps may overshoot t_end; the grid never extends past it.
    let t_last = t_end.max(grid.last_time().unwrap_or(0.0));
    let mut j = 0;
    let sample_err =
        |t| move |source| SimulateError::Integrate(IntegrateError::Model { t, source });
    // Samples at the start time (no transient) need no step.
    while j < grid.count && grid.time(j) <= 0.0 {
        on_sample(0.0, solver.y()).map_err(sample_err(0.0))?;
        j += 1;
    }
    let mut steps: u64 = 0;
    while j < grid.count || solver.t() < t_last * (1.0 - 1e-12) {
        solver.step(system)?;
        steps += 1;
        let (t_prev, t) = (solver.t_prev(), solver.t());
        on_step(t, solver.y());
        let tolerance = 1e-9 * (t - t_prev);
        while j < grid.count && grid.time(j) <= t + tolerance {
            let ts = grid.time(j);
            if (ts - t).abs() <= tolerance {
                on_sample(t, solver.y()).map_err(sample_err(t))?;
            } else {
                let mut y = solver.interpolate(ts);
                system.project(ts, &mut y).map_err(sample_err(ts))?;
                on_sample(ts, &y).map_err(sample_err(ts))?;
            }
            j += 1;
        }
        if steps.is_multiple_of(CHECK_EVERY) {
            if cancel.is_cancelled() {
                return Err(SimulateError::Cancelled { t });
            }
            if !budget.charge(CHECK_EVERY) {
                return Err(SimulateError::OverBudget {
                    t,
                    limit: budget.limit(),
                });
            }
        }
        if steps.is_multiple_of(PROGRESS_EVERY) {
            let done = ((t / t_last).min(1.0) * PROGRESS_TOTAL as f64) as u64;
            progress.report(done.min(PROGRESS_TOTAL - 1), PROGRESS_TOTAL);
        }
    }
    budget.charge(steps % CHECK_EVERY);
    progress.report(PROGRESS_TOTAL, PROGRESS_TOTAL);
    Ok((solver.stats(), solver.t()))
}

#[cfg(test)]
mod tests;
