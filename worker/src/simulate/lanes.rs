//! Many simulations at once, the five-bar's RK4 runs in SIMD lanes.
//!
//! A sweep or a swarm generation hands a task several simulations. Those
//! that lanes serve (the five-bar with fixed-step RK4 and no tangent
//! vectors: the paper's formulation) run [`LANES`] at a time, stepped
//! together by [`crate::integrate::lanes::step_rk4`]; every lane has its
//! own mechanism, step size, sample grid, checks and step count, and a
//! lane that finishes (or fails) is refilled with the next simulation at
//! once, so one long run never holds the others back. Each lane goes
//! through the scalar driver's own pieces (`Driving`, the five-bar's
//! monitor and sampler), and its arithmetic is the scalar path's bit for
//! bit, so a simulation's result does not depend on which lane, batch or
//! thread ran it: [`simulate_many_within`] answers exactly what
//! [`simulate_within`] answers for each spec alone. Every other
//! simulation runs on the scalar path, one after another.

use super::{
    Charge, Driving, FiveBarMonitor, FiveBarSampler, Model, SimulateError, Simulation,
    SimulationSpec, check_observables, finish, simulate_within, step_weight,
};
use crate::control::{CancelToken, NoProgress, StepBudget};
use crate::integrate::lanes::step_rk4;
use crate::integrate::{Method, Solver};
use crate::lanes::Lanes;
use crate::model::FiveBar;
use crate::model::five_bar::{FiveBarLanes, state};
use crate::simulate::SampleGrid;
use std::collections::VecDeque;
use std::time::Instant;

#[path = "lanes_dopri.rs"]
mod dopri;

/// Simulations stepped together: four five-bar lanes measured faster than
/// eight (whose working set spills registers) on the Xeon of
/// docs/BENCHMARKS.md ("Sweeps in SIMD lanes"), with the baseline x86-64
/// target's SSE2.
pub const LANES: usize = 4;

/// Whether `spec` runs in lanes: the five-bar, RK4 or Dormand-Prince
/// ([`dopri`]), no Lyapunov exponents.
pub fn runs_in_lanes(spec: &SimulationSpec) -> bool {
    matches!(
        (&spec.model, spec.method, spec.lyapunov),
        (
            Model::FiveBar(_),
            Method::Rk4 { .. } | Method::Dopri5(_),
            None
        )
    )
}

/// Runs every spec, without progress (sweeps and swarms report progress
/// per simulation instead), charging steps to `budget`: the answers, in
/// the specs' order, are those of [`simulate_within`] for each alone.
pub fn simulate_many_within(
    specs: &[&SimulationSpec],
    cancel: &CancelToken,
    budget: &StepBudget,
) -> Vec<Result<Simulation, SimulateError>> {
    let mut answers: Vec<Option<Result<Simulation, SimulateError>>> =
        specs.iter().map(|_| None).collect();
    let (mut queue, mut dopri_queue) = (VecDeque::new(), VecDeque::new());
    for (i, spec) in specs.iter().enumerate() {
        match (&spec.model, spec.method) {
            (Model::FiveBar(mechanism), Method::Dopri5(_)) if runs_in_lanes(spec) => {
                dopri_queue.push_back((i, mechanism))
            }
            (Model::FiveBar(mechanism), _) if runs_in_lanes(spec) => {
                queue.push_back((i, mechanism))
            }
            _ => answers[i] = Some(simulate_within(spec, cancel, budget, &NoProgress)),
        }
    }
    run_lanes(specs, queue, cancel, budget, &mut answers);
    dopri::run_lanes(specs, dopri_queue, cancel, budget, &mut answers);
    answers
        .into_iter()
        .map(|a| {
            // Every spec was answered above or by a lane; this is never
            // reached, and is an error rather than a panic if it were.
            a.unwrap_or_else(|| {
                Err(SimulateError::InvalidSampling {
                    reason: "the simulation was never run".to_string(),
                })
            })
        })
        .collect()
}

/// One simulation in a lane: everything of the scalar driver but the step.
struct LaneRun<'a> {
    index: usize,
    spec: &'a SimulationSpec,
    mechanism: &'a FiveBar,
    grid: SampleGrid,
    driving: Driving,
    monitor: FiveBarMonitor<'a>,
    columns: Vec<Vec<f64>>,
    started: Instant,
}

impl<'a> LaneRun<'a> {
    /// Everything [`super::simulate_within`] does before the first step;
    /// `Err` when the run is over before it (an error, or nothing to step).
    fn start(
        index: usize,
        spec: &'a SimulationSpec,
        mechanism: &'a FiveBar,
    ) -> Result<(Self, Solver<{ state::LEN }>), Box<Result<Simulation, SimulateError>>> {
        let started = Instant::now();
        let over = |e: SimulateError| Box::new(Err(e));
        check_observables(spec).map_err(over)?;
        let grid = SampleGrid::new(&spec.window, &spec.sampling, Some(mechanism.crank_period()))
            .map_err(over)?;
        let y0 = mechanism.initial_state();
        let monitor = FiveBarMonitor::new(mechanism, &y0);
        let mut columns = vec![Vec::new(); spec.observables.len()];
        let solver = Solver::new(mechanism, spec.method, 0.0, y0).map_err(|e| over(e.into()))?;
        let driving = {
            let mut sampler = FiveBarSampler::new(mechanism, spec, &mut columns);
            Driving::begin(&solver, spec.window.end(), &grid, &mut |t, y| {
                sampler.sample(t, y)
            })
            .map_err(over)?
        };
        let run = LaneRun {
            index,
            spec,
            mechanism,
            grid,
            driving,
            monitor,
            columns,
            started,
        };
        Ok((run, solver))
    }

    /// After a lane step: the scalar driver's `after_step`, with the
    /// monitor's checks of the new state computed by the lanes.
    fn after_step(
        &mut self,
        solver: &mut Solver<{ state::LEN }>,
        checks: ([f64; 3], [f64; 3], f64),
        cancel: &CancelToken,
        charge: Charge<'_>,
    ) -> Result<(), SimulateError> {
        let monitor = &mut self.monitor;
        let mut sampler = FiveBarSampler::new(self.mechanism, self.spec, &mut self.columns);
        self.driving.after_step(
            self.mechanism,
            solver,
            &self.grid,
            cancel,
            charge,
            &NoProgress,
            &mut |_, y| {
                monitor.record_checks(checks, y);
                Ok(None)
            },
            &mut |t, y| sampler.sample(t, y),
        )
    }

    /// The finished simulation, as the scalar path assembles it.
    fn finish(
        self,
        solver: &Solver<{ state::LEN }>,
        charge: Charge<'_>,
    ) -> Result<Simulation, SimulateError> {
        let end = self.driving.end(solver, charge, &NoProgress);
        let diagnostics = self.monitor.diagnostics(end.stats, end.t, &end.y);
        finish(self.spec, self.columns, diagnostics, None, self.started)
    }
}

fn run_lanes<'a>(
    specs: &[&'a SimulationSpec],
    mut queue: VecDeque<(usize, &'a FiveBar)>,
    cancel: &CancelToken,
    budget: &StepBudget,
    answers: &mut [Option<Result<Simulation, SimulateError>>],
) {
    let charge = |spec: &SimulationSpec| Charge {
        budget,
        weight: step_weight(spec),
    };
    let mut system = FiveBarLanes::<LANES>::default();
    let mut solvers: [Option<Solver<{ state::LEN }>>; LANES] = std::array::from_fn(|_| None);
    let mut runs: [Option<LaneRun<'a>>; LANES] = std::array::from_fn(|_| None);
    loop {
        // Refill the empty lanes with the next simulations that need steps.
        for lane in 0..LANES {
            while runs[lane].is_none() {
                let Some((index, mechanism)) = queue.pop_front() else {
                    break;
                };
                let spec = specs[index];
                match LaneRun::start(index, spec, mechanism) {
                    Ok((run, solver)) if run.driving.wants_step(&solver, &run.grid) => {
                        system.set(lane, mechanism.clone());
                        solvers[lane] = Some(solver);
                        runs[lane] = Some(run);
                    }
                    Ok((run, solver)) => {
                        answers[index] = Some(run.finish(&solver, charge(spec)));
                    }
                    Err(answer) => answers[index] = Some(*answer),
                }
            }
        }
        if runs.iter().all(Option::is_none) {
            return;
        }
        let outcomes = step_rk4(&system, &mut solvers);
        // The per-step checks of every lane's new state at once (the
        // monitor's share of the step, which is scalar trigonometry
        // otherwise); stepped lanes' states, the others' are not read.
        let (mut t, mut y) = ([0.0; LANES], [Lanes([0.0; LANES]); state::LEN]);
        for (lane, solver) in solvers.iter().enumerate() {
            if let Some(solver) = solver {
                t[lane] = solver.t();
                for (component, value) in y.iter_mut().zip(solver.y()) {
                    component.0[lane] = *value;
                }
            }
        }
        let (phi, rate, kinetic) = system.checks(Lanes(t), &y);
        for (lane, outcome) in outcomes.into_iter().enumerate() {
            let (Some(run), Some(solver)) = (&mut runs[lane], &mut solvers[lane]) else {
                continue;
            };
            let charge = charge(run.spec);
            let checks = (
                phi.map(|v| v.0[lane]),
                rate.map(|v| v.0[lane]),
                kinetic.0[lane],
            );
            let outcome = outcome
                .map_err(SimulateError::from)
                .and_then(|()| run.after_step(solver, checks, cancel, charge));
            let done = match outcome {
                Err(e) => Some(Err(e)),
                Ok(()) if !run.driving.wants_step(solver, &run.grid) => None,
                Ok(()) => continue,
            };
            let (Some(run), Some(solver)) = (runs[lane].take(), solvers[lane].take()) else {
                continue;
            };
            system.clear(lane);
            let index = run.index;
            answers[index] = Some(match done {
                Some(error) => error,
                None => run.finish(&solver, charge),
            });
        }
    }
}
