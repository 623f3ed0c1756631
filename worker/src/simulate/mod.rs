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

pub mod lanes;
mod sampling;

pub use sampling::{SampleGrid, Sampling, TimeWindow, map_grid};

use crate::control::{CancelToken, NoProgress, Progress, StepBudget};
use crate::integrate::variational::{set_vector, split, split_mut, vector};
use crate::integrate::{
    DIVERGENCE_LIMIT, IntegrateError, Method, OdeSystem, Solver, StepStats, TangentSystem,
    Variational,
};
use crate::lanes::LaneMap;
use crate::metric::lyapunov::{LyapunovError, LyapunovEstimate, Spectrum};
use crate::model::five_bar::state;
use crate::model::{Duffing, FiveBar, Henon, IteratedMap, Logistic, Lorenz, ModelError};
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
) -> impl FnMut(f64, &[f64; N]) -> Result<(), ModelError> + 'a {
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

/// Map iterations between two looks at the cancel token and the budget.
const MAP_CHECK_EVERY: u64 = 1 << 16;

/// Iterates a map: samples at the grid's iterates and, with a Lyapunov
/// spec, carries tangent vectors through the tangent map from x_0 up to
/// iterate transient + duration, averaging over the last `duration`.
fn run_map<const N: usize, F: IteratedMap<N>>(
    map: &F,
    spec: &SimulationSpec,
    columns: &mut [Vec<f64>],
    cancel: &CancelToken,
    budget: &StepBudget,
    progress: &dyn Progress,
    observe: impl Fn(&str, u64, &[f64; N]) -> f64,
) -> Result<(Diagnostics, Option<LyapunovEstimate>), SimulateError> {
    let (transient, stride, count) = map_grid(&spec.window, &spec.sampling)?;
    let last_sample = transient + stride * count.saturating_sub(1);
    let window_end = transient + spec.window.duration as u64;
    let mut tangents = spec.lyapunov.map(|l| MapTangents::new(l, N, spec));
    let weight = step_weight(spec);
    let last = match tangents {
        Some(_) => window_end,
        None => last_sample,
    };
    let lyapunov_err = |n: u64| {
        move |source| SimulateError::Lyapunov {
            t: n as f64,
            source,
        }
    };
    let mut x = map.initial_state();
    let mut j = 0;
    let mut n: u64 = 0;
    loop {
        if j < count && n == transient + j * stride {
            for (col, name) in columns.iter_mut().zip(&spec.observables) {
                col.push(observe(name, n, &x));
            }
            j += 1;
        }
        if let Some(t) = &mut tangents {
            t.at(n, transient).map_err(lyapunov_err(n))?;
        }
        if n >= last {
            break;
        }
        if let Some(t) = &mut tangents {
            t.advance(map, &x);
        }
        x = map.iterate_state(&x);
        n += 1;
        if let Some((component, &value)) = x
            .iter()
            .enumerate()
            .find(|(_, v)| !(v.abs() <= DIVERGENCE_LIMIT))
        {
            return Err(SimulateError::Integrate(IntegrateError::Diverged {
                t: n as f64,
                component,
                value,
            }));
        }
        if n.is_multiple_of(MAP_CHECK_EVERY) {
            if cancel.is_cancelled() {
                return Err(SimulateError::Cancelled { t: n as f64 });
            }
            if !budget.charge(MAP_CHECK_EVERY * weight) {
                return Err(SimulateError::OverBudget {
                    t: n as f64,
                    limit: budget.limit(),
                });
            }
            progress.report(n * PROGRESS_TOTAL / last.max(1), PROGRESS_TOTAL);
        }
    }
    budget.charge(n % MAP_CHECK_EVERY * weight);
    progress.report(PROGRESS_TOTAL, PROGRESS_TOTAL);
    let lyapunov = match tangents {
        Some(t) => Some(t.finish(n).map_err(lyapunov_err(n))?),
        None => None,
    };
    Ok((
        Diagnostics {
            stats: StepStats::default(),
            simulated: n as f64,
            constraints: None,
            energy: None,
        },
        lyapunov,
    ))
}

/// A map's tangent vectors and their accumulation.
struct MapTangents {
    spectrum: Spectrum,
    vectors: Vec<f64>,
    dimension: usize,
    every: u64,
    since: u64,
}

impl MapTangents {
    fn new(lyapunov: LyapunovSpec, dimension: usize, spec: &SimulationSpec) -> Self {
        let k = lyapunov.exponents;
        // Component-major, as Spectrum takes them: unit vectors e_1..e_k.
        let mut vectors = vec![0.0; k * dimension];
        for j in 0..k {
            vectors[j * k + j] = 1.0;
        }
        MapTangents {
            spectrum: Spectrum::new(k, dimension, vec![1.0; dimension], spec.window.duration),
            vectors,
            dimension,
            every: lyapunov.renormalise_every,
            since: 0,
        }
    }

    /// At iterate n: opens the window at the transient's end, and
    /// re-orthonormalises every `every` iterations (counting inside the
    /// window only).
    fn at(&mut self, n: u64, transient: u64) -> Result<(), LyapunovError> {
        if n == transient {
            self.since = 0;
            return self.spectrum.begin(n as f64, 0.0, &mut self.vectors);
        }
        if self.since >= self.every {
            self.since = 0;
            self.spectrum.renormalise(&mut self.vectors)?;
            if self.spectrum.record_due(n as f64) {
                self.spectrum.record(n as f64, 0.0);
            }
        }
        Ok(())
    }

    /// Carries every vector from x_n to x_{n+1}.
    fn advance<const N: usize, F: IteratedMap<N>>(&mut self, map: &F, x: &[f64; N]) {
        let k = self.vectors.len() / self.dimension;
        for j in 0..k {
            let mut tangent = [0.0; N];
            vector(&self.vectors, k, j, &mut tangent);
            set_vector(&mut self.vectors, k, j, &map.tangent_map(x, &tangent));
        }
        self.since += 1;
    }

    fn finish(mut self, n: u64) -> Result<LyapunovEstimate, LyapunovError> {
        self.spectrum.finish(n as f64, 0.0, &mut self.vectors)
    }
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

    fn sample(&mut self, t: f64, y: &[f64; state::LEN]) -> Result<(), ModelError> {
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
    on_sample: impl FnMut(f64, &[f64; N]) -> Result<(), ModelError>,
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
fn step_weight(spec: &SimulationSpec) -> u64 {
    1 + spec.lyapunov.map_or(0, |l| l.exponents as u64)
}

/// [`drive`] with the final state in the answer.
#[expect(
    clippy::too_many_arguments,
    reason = "the loop's inputs are all distinct"
)]
fn drive_plain<const N: usize, S: OdeSystem<N>>(
    system: &S,
    method: Method,
    y0: [f64; N],
    t_end: f64,
    grid: &SampleGrid,
    cancel: &CancelToken,
    charge: Charge<'_>,
    progress: &dyn Progress,
    mut on_step: impl FnMut(f64, &[f64; N]),
    on_sample: impl FnMut(f64, &[f64; N]) -> Result<(), ModelError>,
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
    mut on_step: impl FnMut(f64, &[f64; N]) -> Result<Option<[f64; N]>, ModelError>,
    mut on_sample: impl FnMut(f64, &[f64; N]) -> Result<(), ModelError>,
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
/// step; the lanes of [`lanes`] run many side by side, stepping them
/// together, through the same three calls.
#[derive(Debug, Clone, Copy)]
struct Driving {
    t_last: f64,
    j: usize,
    steps: u64,
}

impl Driving {
    /// Takes the samples at the start time (no transient), which need no
    /// step.
    fn begin<const N: usize>(
        solver: &Solver<N>,
        t_end: f64,
        grid: &SampleGrid,
        on_sample: &mut impl FnMut(f64, &[f64; N]) -> Result<(), ModelError>,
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
    fn wants_step<const N: usize>(&self, solver: &Solver<N>, grid: &SampleGrid) -> bool {
        self.j < grid.count || solver.t() < self.t_last * (1.0 - 1e-12)
    }

    /// After each accepted step: `on_step`, the samples the step covers,
    /// the looks at the cancel token and the budget, progress.
    #[expect(
        clippy::too_many_arguments,
        reason = "the loop's inputs are all distinct"
    )]
    fn after_step<const N: usize, S: OdeSystem<N>>(
        &mut self,
        system: &S,
        solver: &mut Solver<N>,
        grid: &SampleGrid,
        cancel: &CancelToken,
        charge: Charge<'_>,
        progress: &dyn Progress,
        on_step: &mut impl FnMut(f64, &[f64; N]) -> Result<Option<[f64; N]>, ModelError>,
        on_sample: &mut impl FnMut(f64, &[f64; N]) -> Result<(), ModelError>,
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
    fn interpolated_times<'g, const N: usize>(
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
    fn after_step_with<const N: usize, S: OdeSystem<N>>(
        &mut self,
        system: &S,
        solver: &mut Solver<N>,
        grid: &SampleGrid,
        (cancel, charge, progress): (&CancelToken, Charge<'_>, &dyn Progress),
        on_step: &mut impl FnMut(f64, &[f64; N]) -> Result<Option<[f64; N]>, ModelError>,
        at: &mut impl FnMut(f64, &Solver<N>) -> Result<[f64; N], ModelError>,
        on_sample: &mut impl FnMut(f64, &[f64; N]) -> Result<(), ModelError>,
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
    fn end<const N: usize>(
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

/// A sampling callback's model error, as the integration error at `t`.
fn sample_err(t: f64) -> impl Fn(ModelError) -> SimulateError {
    move |source| SimulateError::Integrate(IntegrateError::Model { t, source })
}

/// A flow run's end, with its exponents when it carried tangents.
#[derive(Debug, Clone)]
pub struct FlowRun<const N: usize> {
    pub stats: StepStats,
    pub t: f64,
    pub y: [f64; N],
    pub lyapunov: Option<LyapunovEstimate>,
}

impl<const N: usize> FlowRun<N> {
    /// Diagnostics of a flow without constraints.
    fn plain_diagnostics(self) -> (Diagnostics, Option<LyapunovEstimate>) {
        (
            Diagnostics {
                stats: self.stats,
                simulated: self.t,
                constraints: None,
                energy: None,
            },
            self.lyapunov,
        )
    }
}

/// A flow from its initial state over the spec's window: plain, or with
/// k = (M - N) / D tangent vectors when the spec asks for exponents.
/// `on_step` and `on_sample` see the state only, never the tangents.
#[expect(
    clippy::too_many_arguments,
    reason = "the loop's inputs are all distinct"
)]
pub fn integrate<const N: usize, const M: usize, S: TangentSystem<N>>(
    system: &S,
    spec: &SimulationSpec,
    y0: [f64; N],
    grid: &SampleGrid,
    cancel: &CancelToken,
    budget: &StepBudget,
    progress: &dyn Progress,
    mut on_step: impl FnMut(f64, &[f64; N]),
    mut on_sample: impl FnMut(f64, &[f64; N]) -> Result<(), ModelError>,
) -> Result<FlowRun<N>, SimulateError> {
    let t_end = spec.window.end();
    let charge = Charge {
        budget,
        weight: step_weight(spec),
    };
    let Some(lyapunov) = spec.lyapunov else {
        let end = drive_plain(
            system,
            spec.method,
            y0,
            t_end,
            grid,
            cancel,
            charge,
            progress,
            on_step,
            on_sample,
        )?;
        return Ok(FlowRun {
            stats: end.stats,
            t: end.t,
            y: end.y,
            lyapunov: None,
        });
    };
    let model_err = |t| move |source| SimulateError::Integrate(IntegrateError::Model { t, source });
    let lyapunov_err = |t| move |source| SimulateError::Lyapunov { t, source };
    let augmented = Variational::<S, N, M>::new(system).map_err(model_err(0.0))?;
    let mut weights = vec![0.0; augmented.dimension()];
    system.tangent_weights(&mut weights);
    let mut spectrum = Spectrum::new(
        augmented.vectors(),
        augmented.dimension(),
        weights,
        spec.window.duration,
    );
    let mut y = augmented.initial_state(0.0, &y0).map_err(model_err(0.0))?;
    let transient = spec.window.transient;
    {
        let (state, tangents) = split_mut::<N, M>(&mut y);
        if transient <= 0.0 {
            let factor = system
                .log_volume_factor(0.0, state)
                .map_err(model_err(0.0))?;
            spectrum
                .begin(0.0, factor, tangents)
                .map_err(lyapunov_err(0.0))?;
        } else {
            spectrum
                .orthonormalise(tangents)
                .map_err(lyapunov_err(0.0))?;
        }
    }
    let every = lyapunov.renormalise_every;
    let mut since = 0;
    let mut failure = None;
    let run = drive_steps(
        &augmented,
        spec.method,
        y,
        t_end,
        grid,
        cancel,
        charge,
        progress,
        |t, y| {
            on_step(t, split::<N, M>(y).0);
            since += 1;
            let opens = !spectrum.started() && t >= transient * (1.0 - 1e-12);
            if !opens && since < every {
                return Ok(None);
            }
            since = 0;
            let mut next = *y;
            let (state, tangents) = split_mut::<N, M>(&mut next);
            let outcome = if opens {
                let factor = system.log_volume_factor(t, state)?;
                spectrum.begin(t, factor, tangents)
            } else {
                let outcome = spectrum.renormalise(tangents);
                if outcome.is_ok() && spectrum.record_due(t) {
                    spectrum.record(t, system.log_volume_factor(t, state)?);
                }
                outcome
            };
            match outcome {
                Ok(()) => Ok(Some(next)),
                Err(e) => {
                    // Stop at once: the run cannot give exponents.
                    failure = Some((t, e));
                    Err(ModelError::InvalidParameter {
                        name: "renormalise_every",
                        value: every as f64,
                        reason: "the tangent vectors could not be re-orthonormalised",
                    })
                }
            }
        },
        |t, y| on_sample(t, split::<N, M>(y).0),
    );
    let run = match (run, failure) {
        (_, Some((t, source))) => return Err(SimulateError::Lyapunov { t, source }),
        (run, None) => run?,
    };
    let (state, tangents) = split::<N, M>(&run.y);
    let mut tangents = tangents.to_vec();
    let factor = system
        .log_volume_factor(run.t, state)
        .map_err(model_err(run.t))?;
    let estimate = spectrum
        .finish(run.t, factor, &mut tangents)
        .map_err(lyapunov_err(run.t))?;
    Ok(FlowRun {
        stats: run.stats,
        t: run.t,
        y: *state,
        lyapunov: Some(estimate),
    })
}

#[cfg(test)]
mod tests;
