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
//!
//! Lyapunov exponents, when asked for, come from the same run: a map's
//! tangent vectors are carried by its tangent map iteration by iteration, a
//! flow's by its variational equations integrated with the trajectory
//! ([`crate::integrate::Variational`]), both from the start so that the
//! vectors are aligned with the dominant directions by the time the
//! averaging window (the `duration` after the `transient`) opens. The
//! trajectory, its samples and its diagnostics other than the evaluation
//! count are bit-for-bit those of the run without tangents.
//!
//! This module picks what a model needs and gathers the result; the
//! pieces are its children: `drive` (the loop every flow shares), `flow`
//! (a flow with or without its tangents), `map` (a map's iterations) and
//! `lanes` (many simulations stepped together through the same pieces).

mod drive;
mod flow;
pub mod lanes;
mod map;
mod sampling;

pub use drive::{Charge, DriveEnd, drive, drive_steps};
pub use flow::{FlowRun, integrate};
pub use sampling::{SampleGrid, Sampling, TimeWindow, map_grid};

use drive::{Driving, step_weight};
use map::{MAP_CHECK_EVERY, run_map};

use crate::control::{CancelToken, NoProgress, Progress, StepBudget};
use crate::integrate::{IntegrateError, LaneMap, Method, StepStats, SystemError, TangentSystem};
use crate::metric::lyapunov::{LyapunovError, LyapunovEstimate};
use crate::model::five_bar::state;
use crate::model::{Duffing, FiveBar, Henon, Logistic, Lorenz};
use serde::{Deserialize, Serialize};
use std::time::{Duration, Instant};

/// A validated model, ready to simulate.
#[derive(Debug, Clone, PartialEq)]
#[expect(
    clippy::large_enum_variant,
    reason = "a model is built once per simulation and read on every right-hand side: \
              a box would add a pointer chase there to save bytes nobody counts"
)]
pub enum Model {
    FiveBar(FiveBar),
    Duffing(Duffing),
    Logistic(Logistic),
    Henon(Henon),
    Lorenz(Lorenz),
}

impl Model {
    /// Observable names this model offers.
    pub fn observables(&self) -> &'static [&'static str] {
        match self {
            Model::FiveBar(_) => FiveBar::OBSERVABLES,
            Model::Duffing(_) => Duffing::OBSERVABLES,
            Model::Logistic(_) => Logistic::OBSERVABLES,
            Model::Henon(_) => Henon::OBSERVABLES,
            Model::Lorenz(_) => Lorenz::OBSERVABLES,
        }
    }

    /// The period of the stroboscopic section: the crank revolution or the
    /// forcing period; `None` for maps and autonomous flows.
    pub fn section_period(&self) -> Option<f64> {
        match self {
            Model::FiveBar(m) => Some(m.crank_period()),
            Model::Duffing(m) => Some(m.forcing_period()),
            Model::Logistic(_) | Model::Henon(_) | Model::Lorenz(_) => None,
        }
    }

    /// Whether time is continuous (a flow) rather than iterations (a map).
    pub fn is_flow(&self) -> bool {
        !matches!(self, Model::Logistic(_) | Model::Henon(_))
    }

    /// The dimension of the motion's phase space: the most Lyapunov
    /// exponents there are (the five-bar has one degree of freedom after
    /// its drive, so two).
    pub fn phase_dimension(&self) -> usize {
        match self {
            Model::FiveBar(m) => m.exponent_count(),
            Model::Duffing(m) => m.exponent_count(),
            Model::Lorenz(m) => m.exponent_count(),
            Model::Logistic(_) => 1,
            Model::Henon(_) => 2,
        }
    }
}

/// Lyapunov exponents to compute beside the trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LyapunovSpec {
    /// k, the number of exponents (tangent vectors), 1 to the phase
    /// dimension.
    pub exponents: usize,
    /// Accepted steps (flows) or iterations (maps) between
    /// re-orthonormalisations.
    pub renormalise_every: u64,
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
    /// Lyapunov exponents to carry along, if any.
    pub lyapunov: Option<LyapunovSpec>,
}

/// One sampled observable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Series {
    pub name: String,
    pub values: Vec<f64>,
}

/// How far the mechanism strayed from its constraints over the run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ConstraintDrift {
    /// max |Phi1|, |Phi2| over all steps (m).
    pub max_position_residual_m: f64,
    /// max |Phi1'|, |Phi2'| over all steps (m/s).
    pub max_velocity_residual_m_per_s: f64,
    /// max |th1 - w t| over all steps (rad).
    pub max_drive_residual_rad: f64,
}

/// The energy balance T(t) - T(0) = W_motor + W_torques + W_friction.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Diagnostics {
    /// Integrator work (zeros for maps, whose work is `iterations`).
    #[serde(flatten)]
    pub stats: StepStats,
    /// How far the model ran: map iterations, or the end time the flow
    /// reached in the model's clock (s for the five-bar, dimensionless for
    /// Duffing and Lorenz).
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
    /// The Lyapunov exponents, when the spec asked for them.
    pub lyapunov: Option<LyapunovEstimate>,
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
    #[error("Lyapunov exponents at t = {t}: {source}")]
    Lyapunov {
        t: f64,
        #[source]
        source: LyapunovError,
    },
}

/// How often the driver looks at the cancel token and reports progress (in
/// accepted steps). Checking is an atomic load; every 64 steps keeps a
/// five-bar RK4 run within ~0.1 ms of a cancel.
const CHECK_EVERY: u64 = 64;
const PROGRESS_EVERY: u64 = 4096;
/// Progress of a single simulation is reported in thousandths.
pub const PROGRESS_TOTAL: u64 = 1000;

/// Runs `$system` through [`integrate`] with tangent storage M = N + k D
/// for the k the spec asks for (`$n` is N; the arms list k => M). Without a
/// Lyapunov spec the k = 1 instance runs, without tangents.
macro_rules! by_exponent_count {
    ($spec:expr, $system:expr, $args:expr, $n:literal, [$($k:literal => $m:literal),+ $(,)?]) => {{
        let (spec, y0, grid, cancel, budget, progress, on_step, on_sample) = $args;
        match $spec.lyapunov.map_or(1, |l| l.exponents) {
            $($k => integrate::<$n, $m, _>($system, spec, y0, grid, cancel, budget, progress, on_step, on_sample),)+
            k => Err(SimulateError::Lyapunov {
                t: 0.0,
                source: LyapunovError::TooManyExponents { asked: k },
            }),
        }
    }};
}

/// Runs a simulation to completion, or until cancelled.
pub fn simulate(
    spec: &SimulationSpec,
    cancel: &CancelToken,
    progress: &dyn Progress,
) -> Result<Simulation, SimulateError> {
    simulate_within(spec, cancel, &StepBudget::unlimited(), progress)
}

/// Runs a simulation that charges its steps (map iterations; each weighted
/// 1 + k when k tangent vectors ride along) to a job's shared `budget`,
/// stopping with [`SimulateError::OverBudget`] once the job has spent it.
pub fn simulate_within(
    spec: &SimulationSpec,
    cancel: &CancelToken,
    budget: &StepBudget,
    progress: &dyn Progress,
) -> Result<Simulation, SimulateError> {
    let started = Instant::now();
    check_observables(spec)?;
    let mut columns: Vec<Vec<f64>> = vec![Vec::new(); spec.observables.len()];
    let (diagnostics, lyapunov) = match &spec.model {
        Model::Logistic(map) => run_map(
            map,
            spec,
            &mut columns,
            cancel,
            budget,
            progress,
            |name, n, x| map.observe(name, n, x),
        )?,
        Model::Henon(map) => run_map(
            map,
            spec,
            &mut columns,
            cancel,
            budget,
            progress,
            |name, n, x| map.observe(name, n, x),
        )?,
        Model::Duffing(duffing) => {
            let period = Some(duffing.forcing_period());
            let grid = SampleGrid::new(&spec.window, &spec.sampling, period)?;
            let observe = recorder(&mut columns, &spec.observables, Duffing::observable);
            let y0 = duffing.initial_state();
            let args = (
                spec,
                y0,
                &grid,
                cancel,
                budget,
                progress,
                |_: f64, _: &[f64; 2]| {},
                observe,
            );
            by_exponent_count!(spec, duffing, args, 2, [1 => 4, 2 => 6])?.plain_diagnostics()
        }
        Model::Lorenz(lorenz) => {
            let grid = SampleGrid::new(&spec.window, &spec.sampling, None)?;
            let observe = recorder(&mut columns, &spec.observables, Lorenz::observable);
            let y0 = lorenz.initial_state();
            let args = (
                spec,
                y0,
                &grid,
                cancel,
                budget,
                progress,
                |_: f64, _: &[f64; 3]| {},
                observe,
            );
            by_exponent_count!(spec, lorenz, args, 3, [1 => 6, 2 => 9, 3 => 12])?
                .plain_diagnostics()
        }
        Model::FiveBar(mechanism) => {
            run_five_bar(mechanism, spec, &mut columns, cancel, budget, progress)?
        }
    };
    finish(spec, columns, diagnostics, lyapunov, started)
}

/// Refuses observables the model does not have.
fn check_observables(spec: &SimulationSpec) -> Result<(), SimulateError> {
    for name in &spec.observables {
        if !spec.model.observables().contains(&name.as_str()) {
            return Err(SimulateError::UnknownObservable {
                name: name.clone(),
                known: spec.model.observables().join(", "),
            });
        }
    }
    Ok(())
}

/// The simulation from its sampled columns, refusing a non-finite sample.
fn finish(
    spec: &SimulationSpec,
    columns: Vec<Vec<f64>>,
    diagnostics: Diagnostics,
    lyapunov: Option<LyapunovEstimate>,
    started: Instant,
) -> Result<Simulation, SimulateError> {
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
        lyapunov,
        wall_time: started.elapsed(),
    })
}

/// A sampler that pushes each named observable of (t, y) onto its column.
fn recorder<'a, const N: usize>(
    columns: &'a mut [Vec<f64>],
    names: &'a [String],
    observable: fn(&str, f64, &[f64; N]) -> Option<f64>,
) -> impl FnMut(f64, &[f64; N]) -> Result<(), SystemError> + 'a {
    move |t, y| {
        for (column, name) in columns.iter_mut().zip(names) {
            column.push(observable(name, t, y).unwrap_or(f64::NAN));
        }
        Ok(())
    }
}

/// Runs with no cancellation and no progress: for tests and examples.
pub fn simulate_simple(spec: &SimulationSpec) -> Result<Simulation, SimulateError> {
    simulate(spec, &CancelToken::new(), &NoProgress)
}

fn run_five_bar(
    mechanism: &FiveBar,
    spec: &SimulationSpec,
    columns: &mut [Vec<f64>],
    cancel: &CancelToken,
    budget: &StepBudget,
    progress: &dyn Progress,
) -> Result<(Diagnostics, Option<LyapunovEstimate>), SimulateError> {
    let grid = SampleGrid::new(&spec.window, &spec.sampling, Some(mechanism.crank_period()))?;
    let y0 = mechanism.initial_state();
    let mut monitor = FiveBarMonitor::new(mechanism, &y0);
    let mut sampler = FiveBarSampler::new(mechanism, spec, columns);
    let args = (
        spec,
        y0,
        &grid,
        cancel,
        budget,
        progress,
        |t: f64, y: &[f64; state::LEN]| monitor.record(t, y),
        |t: f64, y: &[f64; state::LEN]| sampler.sample(t, y),
    );
    let run = by_exponent_count!(spec, mechanism, args, 12, [1 => 20, 2 => 28])?;
    Ok((monitor.diagnostics(run.stats, run.t, &run.y), run.lyapunov))
}

/// The five-bar's checks on every accepted step: constraint drift and the
/// energy balance, from one evaluation of the sines and cosines.
#[derive(Debug, Clone)]
struct FiveBarMonitor<'a> {
    mechanism: &'a FiveBar,
    t0_energy: f64,
    drift: ConstraintDrift,
    max_residual: f64,
}

impl<'a> FiveBarMonitor<'a> {
    /// Starts at the initial state (which it checks).
    fn new(mechanism: &'a FiveBar, y0: &[f64; state::LEN]) -> Self {
        let mut monitor = FiveBarMonitor {
            mechanism,
            t0_energy: mechanism.kinetic_energy(y0),
            drift: ConstraintDrift {
                max_position_residual_m: 0.0,
                max_velocity_residual_m_per_s: 0.0,
                max_drive_residual_rad: 0.0,
            },
            max_residual: 0.0,
        };
        monitor.record(0.0, y0);
        monitor
    }

    fn record(&mut self, t: f64, y: &[f64; state::LEN]) {
        self.record_checks(self.mechanism.checks(t, y), y);
    }

    /// [`FiveBarMonitor::record`] with the checks of y already computed
    /// (by lanes, four states at once).
    fn record_checks(
        &mut self,
        (phi, rate, kinetic): ([f64; 3], [f64; 3], f64),
        y: &[f64; state::LEN],
    ) {
        let drift = &mut self.drift;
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
        let residual = kinetic - self.t0_energy - work;
        self.max_residual = self.max_residual.max(residual.abs());
    }

    /// The run's diagnostics, from its end.
    fn diagnostics(&self, stats: StepStats, t_end: f64, y_end: &[f64; state::LEN]) -> Diagnostics {
        let exchanged = y_end[state::E_EXCHANGED];
        let energy = EnergyBalance {
            initial_kinetic_j: self.t0_energy,
            final_kinetic_j: self.mechanism.kinetic_energy(y_end),
            work_motor_j: y_end[state::W_MOTOR],
            work_torques_j: y_end[state::W_TORQUES],
            work_friction_j: y_end[state::W_FRICTION],
            exchanged_j: exchanged,
            max_residual_j: self.max_residual,
            relative_residual: if exchanged > 0.0 {
                self.max_residual / exchanged
            } else {
                0.0
            },
        };
        Diagnostics {
            stats,
            simulated: t_end,
            constraints: Some(self.drift),
            energy: Some(energy),
        }
    }
}

/// Pushes the five-bar's observables at each sample onto their columns.
#[derive(Debug)]
struct FiveBarSampler<'a> {
    mechanism: &'a FiveBar,
    observables: &'a [String],
    needs_dynamics: bool,
    columns: &'a mut [Vec<f64>],
}

impl<'a> FiveBarSampler<'a> {
    fn new(mechanism: &'a FiveBar, spec: &'a SimulationSpec, columns: &'a mut [Vec<f64>]) -> Self {
        FiveBarSampler {
            mechanism,
            observables: &spec.observables,
            needs_dynamics: spec
                .observables
                .iter()
                .any(|n| FiveBar::observable_needs_dynamics(n)),
            columns,
        }
    }

    fn sample(&mut self, t: f64, y: &[f64; state::LEN]) -> Result<(), SystemError> {
        let dynamics = if self.needs_dynamics {
            Some(self.mechanism.dynamics(t, y)?)
        } else {
            None
        };
        for (col, name) in self.columns.iter_mut().zip(self.observables) {
            col.push(
                self.mechanism
                    .observable(name, t, y, dynamics.as_ref())
                    .unwrap_or(f64::NAN),
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests;
