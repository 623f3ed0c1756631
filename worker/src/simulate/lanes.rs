//! Many simulations at once: the flows and the maps run in SIMD lanes.
//!
//! A sweep or a swarm generation hands a task several simulations. Those
//! that lanes serve ([`runs_in_lanes`]: a flow, with RK4 or
//! Dormand-Prince, or a map, without tangent vectors) run [`LANES`] at a
//! time, grouped by model and integrator: RK4 flows stepped together by
//! [`crate::integrate::lanes::step_rk4`], Dormand-Prince flows by
//! [`step_dopri5`] (one attempt per lane, accepted or rejected per lane),
//! maps iterated together through
//! [`crate::integrate::LaneMap::iterate_real`] (in `lanes_maps.rs`). Every lane
//! has its own parameters, step size, sample grid, checks and step count,
//! and a lane that finishes (or fails) is refilled with the next
//! simulation of its queue at once, so one long run never holds the
//! others back. A flow's lane goes through the scalar driver's own pieces
//! (`Driving`, the model's monitor and sampler), a map's lane through the
//! same events as `run_map` (samples, divergence, the cancel and budget
//! looks), and the arithmetic is the scalar path's bit for bit, so a
//! simulation's result does not depend on which lane, batch or thread ran
//! it: [`simulate_many_within`] answers exactly what [`simulate_within`]
//! answers for each spec alone. Every other simulation runs on the scalar
//! path, one after another. [`simulate_many_reporting`] hands each answer
//! over the moment its lane finishes and asks before it fills a lane, so a
//! shard checkpoints a lane's point as it ends and a shard told to stop
//! finishes the lanes it has without starting more.
//!
//! The samples the lanes interpolate at a lane step are projected (where
//! the model projects) four at a time, whichever lanes they come from,
//! before each lane's `after_step` takes them in order.
//!
//! Both integrators share one flow driver; what differs between the flows
//! (the five-bar's per-step drift and energy checks, which it computes for
//! all lanes at once, and its samples, which may need a solve) is the
//! small [`LaneFlow`] trait, and what differs between the integrators (a
//! Dormand-Prince lane may reject its attempt and stay put) is
//! [`LaneStep`].

use super::{
    Charge, Diagnostics, Driving, FiveBarMonitor, FiveBarSampler, Model, SimulateError, Simulation,
    SimulationSpec, StepStats, check_observables, finish, simulate_within, step_weight,
};
use crate::control::{CancelToken, NoProgress, StepBudget};
use crate::integrate::lanes::{LaneSystem, ModelLanes, step_rk4, step_rk4_with_end};
use crate::integrate::lanes_dopri::{Attempted, DopriLane, step_dopri5, step_dopri5_with};
use crate::integrate::{IntegrateError, Method, OdeSystem, Solver, SystemError};
use crate::lanes::Lanes;
use crate::lanes::dispatch::vectorised;
use crate::model::five_bar::{FiveBarLanes, Stabilisation, state};
use crate::model::{Duffing, FiveBar, Lorenz};
use crate::simulate::SampleGrid;
use std::collections::VecDeque;
use std::time::Instant;

#[path = "lanes_dopri.rs"]
mod dopri;
#[path = "lanes_maps.rs"]
mod maps;

use maps::run_map_lanes;

/// Simulations stepped together: four five-bar lanes measured faster than
/// eight (whose working set spills registers) on the machine of
/// docs/BENCHMARKS.md, with the baseline x86-64 target's SSE2 ("Sweeps in
/// SIMD lanes") and with AVX2 ("AVX2 at run time": 0.41 s of CPU against
/// 0.52 s).
pub const LANES: usize = 4;

/// Where a batch's answers go, each as its simulation finishes, and what
/// lets the next simulation start (a shard that is stopping starts no
/// more, and one whose points are checkpointed keeps each as it ends).
pub(super) struct Answers<'f> {
    start: &'f mut dyn FnMut() -> bool,
    done: &'f mut dyn FnMut(usize, Result<Simulation, SimulateError>),
}

impl Answers<'_> {
    /// The next simulation of `queue`, if there is one and it may start.
    pub(super) fn next<Q>(&mut self, queue: &mut VecDeque<Q>) -> Option<Q> {
        if queue.is_empty() || !(self.start)() {
            return None;
        }
        queue.pop_front()
    }

    /// Simulation `index` (of the batch's specs) is over.
    pub(super) fn put(&mut self, index: usize, answer: Result<Simulation, SimulateError>) {
        (self.done)(index, answer);
    }
}

/// Whether `spec` runs in lanes: any flow (RK4 or Dormand-Prince) or map,
/// without Lyapunov exponents (whose tangents and re-orthonormalisation
/// stay on the scalar path).
pub fn runs_in_lanes(spec: &SimulationSpec) -> bool {
    spec.lyapunov.is_none()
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
    simulate_many_reporting(specs, cancel, budget, &mut || true, &mut |i, answer| {
        answers[i] = Some(answer)
    });
    answers
        .into_iter()
        .map(|a| {
            // Every spec started and was answered; this is never reached,
            // and is an error rather than a panic if it were.
            a.unwrap_or_else(|| {
                Err(SimulateError::InvalidSampling {
                    reason: "the simulation was never run".to_string(),
                })
            })
        })
        .collect()
}

/// [`simulate_many_within`], each answer handed to `done` (with its
/// index in `specs`) as its simulation finishes, and `start` asked before
/// each simulation starts: once it says no, no other starts, and those
/// not started get no answer. Every simulation that started gets exactly
/// one.
pub fn simulate_many_reporting(
    specs: &[&SimulationSpec],
    cancel: &CancelToken,
    budget: &StepBudget,
    start: &mut dyn FnMut() -> bool,
    done: &mut dyn FnMut(usize, Result<Simulation, SimulateError>),
) {
    let mut answers = Answers { start, done };
    // One queue per model and integrator, since lanes step together.
    let (mut five_bars, mut duffings, mut lorenzes) =
        (VecDeque::new(), VecDeque::new(), VecDeque::new());
    let (mut five_bars_dopri, mut duffings_dopri, mut lorenzes_dopri) =
        (VecDeque::new(), VecDeque::new(), VecDeque::new());
    let (mut logistics, mut henons) = (VecDeque::new(), VecDeque::new());
    for (i, spec) in specs.iter().enumerate() {
        if !runs_in_lanes(spec) {
            if (answers.start)() {
                answers.put(i, simulate_within(spec, cancel, budget, &NoProgress));
            }
            continue;
        }
        let adaptive = matches!(spec.method, Method::Dopri5(_));
        match &spec.model {
            Model::FiveBar(m) if adaptive => five_bars_dopri.push_back((i, m)),
            Model::FiveBar(m) => five_bars.push_back((i, m)),
            Model::Duffing(m) if adaptive => duffings_dopri.push_back((i, m)),
            Model::Duffing(m) => duffings.push_back((i, m)),
            Model::Lorenz(m) if adaptive => lorenzes_dopri.push_back((i, m)),
            Model::Lorenz(m) => lorenzes.push_back((i, m)),
            Model::Logistic(m) => logistics.push_back((i, m)),
            Model::Henon(m) => henons.push_back((i, m)),
        }
    }
    run_flow_lanes::<12, FiveBar, Rk4Lanes>(specs, five_bars, cancel, budget, &mut answers);
    run_flow_lanes::<12, FiveBar, DopriLanes>(specs, five_bars_dopri, cancel, budget, &mut answers);
    run_flow_lanes::<2, Duffing, Rk4Lanes>(specs, duffings, cancel, budget, &mut answers);
    run_flow_lanes::<2, Duffing, DopriLanes>(specs, duffings_dopri, cancel, budget, &mut answers);
    run_flow_lanes::<3, Lorenz, Rk4Lanes>(specs, lorenzes, cancel, budget, &mut answers);
    run_flow_lanes::<3, Lorenz, DopriLanes>(specs, lorenzes_dopri, cancel, budget, &mut answers);
    run_map_lanes(specs, logistics, cancel, budget, &mut answers);
    run_map_lanes(specs, henons, cancel, budget, &mut answers);
}

/// What a flow model brings to the lanes beyond its equations: its lane
/// system, its per-step monitor, its samples and its diagnostics, each as
/// the scalar driver (`simulate_within`) has them.
trait LaneFlow<const N: usize>: OdeSystem<N> + Clone + Sized + 'static {
    /// Whether its samples are projected (so worth projecting in lanes).
    fn projects_samples(&self) -> bool;
    type System: LaneSystem<N, LANES, Scalar = Self> + Default;
    /// Whatever the run records after every step.
    type Monitor<'a>;

    fn put(system: &mut Self::System, lane: usize, model: &Self);
    fn take(system: &mut Self::System, lane: usize);
    fn initial_state(&self) -> [f64; N];
    fn monitor(&self, y0: &[f64; N]) -> Self::Monitor<'_>;
    /// One RK4 step of every occupied lane; each lane that stepped records
    /// its new state in its monitor (`monitors[i]` is lane i's run's).
    /// Run inside [`vectorised`], so implementations are
    /// `#[inline(always)]` down to the arithmetic.
    fn step(
        system: &Self::System,
        solvers: &mut [Option<Solver<N>>; LANES],
        monitors: [Option<&mut Self::Monitor<'_>>; LANES],
    ) -> [Result<(), IntegrateError>; LANES];
    /// One Dormand-Prince attempt in every occupied lane
    /// ([`step_dopri5`]); each lane that accepted records its new state in
    /// its monitor. Run inside [`vectorised`] as [`LaneFlow::step`] is.
    fn step_dopri(
        system: &Self::System,
        lanes: &mut [Option<DopriLane<N>>; LANES],
        monitors: [Option<&mut Self::Monitor<'_>>; LANES],
    ) -> [Result<Attempted, IntegrateError>; LANES];
    /// Pushes the spec's observables at (t, y) onto `columns`.
    fn sample(
        &self,
        spec: &SimulationSpec,
        columns: &mut [Vec<f64>],
        t: f64,
        y: &[f64; N],
    ) -> Result<(), SystemError>;
    fn diagnostics(
        monitor: &Self::Monitor<'_>,
        stats: StepStats,
        t: f64,
        y: &[f64; N],
    ) -> Diagnostics;
}

impl LaneFlow<{ state::LEN }> for FiveBar {
    type System = FiveBarLanes<LANES>;
    type Monitor<'a> = FiveBarMonitor<'a>;

    fn put(system: &mut Self::System, lane: usize, model: &Self) {
        system.set(lane, model.clone());
    }
    fn take(system: &mut Self::System, lane: usize) {
        system.clear(lane);
    }
    fn initial_state(&self) -> [f64; state::LEN] {
        FiveBar::initial_state(self)
    }
    fn monitor(&self, y0: &[f64; state::LEN]) -> FiveBarMonitor<'_> {
        FiveBarMonitor::new(self, y0)
    }
    fn projects_samples(&self) -> bool {
        self.params().stabilisation == Stabilisation::Projection
    }

    /// The checks of every lane's new state come out of the step's last
    /// solve, at the end points (the next steps' first stages), which has
    /// the trigonometry, the Jacobian and the mass matrix they read; a lane
    /// that stepped alone checks alone, with the same bits.
    #[inline(always)]
    fn step(
        system: &Self::System,
        solvers: &mut [Option<Solver<{ state::LEN }>>; LANES],
        monitors: [Option<&mut FiveBarMonitor<'_>>; LANES],
    ) -> [Result<(), IntegrateError>; LANES] {
        let mut checks = None;
        let (outcomes, seen) = step_rk4_with_end(
            system,
            solvers,
            #[inline(always)]
            |t, y, f| {
                let (ok, at_end) = system.rhs_and_checks(t, y, f);
                checks = Some(at_end);
                ok
            },
        );
        for (lane, monitor) in monitors.into_iter().enumerate() {
            let (Some(monitor), Some(solver), Ok(())) = (monitor, &solvers[lane], &outcomes[lane])
            else {
                continue;
            };
            match &checks {
                Some((phi, rate, kinetic)) if seen >> lane & 1 != 0 => {
                    let lane_checks = (
                        phi.map(|v| v.0[lane]),
                        rate.map(|v| v.0[lane]),
                        kinetic.0[lane],
                    );
                    monitor.record_checks(lane_checks, solver.y());
                }
                _ => monitor.record(solver.t(), solver.y()),
            }
        }
        outcomes
    }

    #[inline(always)]
    fn step_dopri(
        system: &Self::System,
        lanes: &mut [Option<DopriLane<{ state::LEN }>>; LANES],
        monitors: [Option<&mut FiveBarMonitor<'_>>; LANES],
    ) -> [Result<Attempted, IntegrateError>; LANES] {
        let mut checks = None;
        let (outcomes, seen) = step_dopri5_with(
            system,
            lanes,
            #[inline(always)]
            |t, y, mask, f| {
                let (done, changed, evaluated, at_end) =
                    system.project_rhs_and_checks(t, y, mask, f);
                checks = Some(at_end);
                (done, changed, evaluated)
            },
        );
        dopri::record_checks(
            system,
            lanes,
            &outcomes,
            monitors,
            checks.map(|c| (c, seen)),
        );
        outcomes
    }

    fn sample(
        &self,
        spec: &SimulationSpec,
        columns: &mut [Vec<f64>],
        t: f64,
        y: &[f64; state::LEN],
    ) -> Result<(), SystemError> {
        FiveBarSampler::new(self, spec, columns).sample(t, y)
    }

    fn diagnostics(
        monitor: &FiveBarMonitor<'_>,
        stats: StepStats,
        t: f64,
        y: &[f64; state::LEN],
    ) -> Diagnostics {
        monitor.diagnostics(stats, t, y)
    }
}

/// The flows without per-step checks: Duffing's and Lorenz's.
macro_rules! plain_lane_flow {
    ($model:ty, $n:literal) => {
        impl LaneFlow<$n> for $model {
            type System = ModelLanes<$model, $n, LANES>;
            type Monitor<'a> = ();

            fn put(system: &mut Self::System, lane: usize, model: &Self) {
                system.set(lane, *model);
            }
            fn take(system: &mut Self::System, lane: usize) {
                system.clear(lane);
            }
            fn initial_state(&self) -> [f64; $n] {
                <$model>::initial_state(self)
            }
            fn monitor(&self, _y0: &[f64; $n]) {}
            fn projects_samples(&self) -> bool {
                false
            }
            #[inline(always)]
            fn step(
                system: &Self::System,
                solvers: &mut [Option<Solver<$n>>; LANES],
                _monitors: [Option<&mut ()>; LANES],
            ) -> [Result<(), IntegrateError>; LANES] {
                step_rk4(system, solvers)
            }
            #[inline(always)]
            fn step_dopri(
                system: &Self::System,
                lanes: &mut [Option<DopriLane<$n>>; LANES],
                _monitors: [Option<&mut ()>; LANES],
            ) -> [Result<Attempted, IntegrateError>; LANES] {
                step_dopri5(system, lanes)
            }
            fn sample(
                &self,
                spec: &SimulationSpec,
                columns: &mut [Vec<f64>],
                t: f64,
                y: &[f64; $n],
            ) -> Result<(), SystemError> {
                for (column, name) in columns.iter_mut().zip(&spec.observables) {
                    column.push(<$model>::observable(name, t, y).unwrap_or(f64::NAN));
                }
                Ok(())
            }
            fn diagnostics(_monitor: &(), stats: StepStats, t: f64, _y: &[f64; $n]) -> Diagnostics {
                Diagnostics {
                    stats,
                    simulated: t,
                    constraints: None,
                    energy: None,
                }
            }
        }
    };
}

plain_lane_flow!(Duffing, 2);
plain_lane_flow!(Lorenz, 3);

/// One flow in a lane: everything of the scalar driver but the step.
struct LaneRun<'a, const N: usize, F: LaneFlow<N>> {
    index: usize,
    spec: &'a SimulationSpec,
    model: &'a F,
    grid: SampleGrid,
    driving: Driving,
    monitor: F::Monitor<'a>,
    columns: Vec<Vec<f64>>,
    started: Instant,
}

impl<'a, const N: usize, F: LaneFlow<N>> LaneRun<'a, N, F> {
    /// Everything [`super::simulate_within`] does before the first step;
    /// `Err` when the run is over before it (an error, or nothing to step).
    fn start(
        index: usize,
        spec: &'a SimulationSpec,
        model: &'a F,
    ) -> Result<(Self, Solver<N>), Box<Result<Simulation, SimulateError>>> {
        let started = Instant::now();
        let over = |e: SimulateError| Box::new(Err(e));
        check_observables(spec).map_err(over)?;
        let grid = SampleGrid::new(&spec.window, &spec.sampling, spec.model.section_period())
            .map_err(over)?;
        let y0 = model.initial_state();
        let monitor = model.monitor(&y0);
        let mut columns = vec![Vec::new(); spec.observables.len()];
        let solver = Solver::new(model, spec.method, 0.0, y0).map_err(|e| over(e.into()))?;
        let driving = Driving::begin(&solver, spec.window.end(), &grid, &mut |t, y| {
            model.sample(spec, &mut columns, t, y)
        })
        .map_err(over)?;
        let run = LaneRun {
            index,
            spec,
            model,
            grid,
            driving,
            monitor,
            columns,
            started,
        };
        Ok((run, solver))
    }

    /// After a lane step (whose monitor record is done): the scalar
    /// driver's `after_step`.
    /// The interpolated samples are projected by `projected`, which holds
    /// them in order, projected in lanes, or on the scalar path where it
    /// runs out.
    fn after_step(
        &mut self,
        solver: &mut Solver<N>,
        cancel: &CancelToken,
        charge: Charge<'_>,
        projected: &mut Projected<N>,
    ) -> Result<(), SimulateError> {
        let (model, spec, columns) = (self.model, self.spec, &mut self.columns);
        self.driving.after_step_with(
            model,
            solver,
            &self.grid,
            (cancel, charge, &NoProgress),
            &mut |_, _| Ok(None),
            &mut |t, solver| match projected.pop_front() {
                Some((ts, answer)) if ts.to_bits() == t.to_bits() => answer,
                _ => {
                    let mut y = solver.interpolate(t);
                    model.project(t, &mut y)?;
                    Ok(y)
                }
            },
            &mut |t, y| model.sample(spec, columns, t, y),
        )
    }

    /// The finished simulation, as the scalar path assembles it.
    fn finish(self, solver: &Solver<N>, charge: Charge<'_>) -> Result<Simulation, SimulateError> {
        let end = self.driving.end(solver, charge, &NoProgress);
        let diagnostics = F::diagnostics(&self.monitor, end.stats, end.t, &end.y);
        finish(self.spec, self.columns, diagnostics, None, self.started)
    }
}

fn charge_of<'b>(budget: &'b StepBudget, spec: &SimulationSpec) -> Charge<'b> {
    Charge {
        budget,
        weight: step_weight(spec),
    }
}

/// How a flow's lanes step: fixed-step RK4, where every lane moves at
/// every lane step, or Dormand-Prince, where a lane may reject its attempt
/// and stay where it is while the others move on.
trait LaneStep<const N: usize> {
    /// What a lane holds: its solver (and, for Dormand-Prince, the attempt
    /// in progress).
    type Slot;
    fn slot(solver: Solver<N>) -> Self::Slot;
    fn solver(slot: &Self::Slot) -> &Solver<N>;
    fn solver_mut(slot: &mut Self::Slot) -> &mut Solver<N>;
    /// One lane step of every occupied lane: `Ok(true)` where the lane
    /// accepted a step (and recorded it in its monitor), `Ok(false)` where
    /// it rejected one.
    fn step<F: LaneFlow<N>>(
        system: &F::System,
        slots: &mut [Option<Self::Slot>; LANES],
        monitors: [Option<&mut F::Monitor<'_>>; LANES],
    ) -> [Result<bool, IntegrateError>; LANES];
}

/// Fixed-step RK4 lanes ([`step_rk4`]).
struct Rk4Lanes;

impl<const N: usize> LaneStep<N> for Rk4Lanes {
    type Slot = Solver<N>;
    fn slot(solver: Solver<N>) -> Solver<N> {
        solver
    }
    fn solver(slot: &Solver<N>) -> &Solver<N> {
        slot
    }
    fn solver_mut(slot: &mut Solver<N>) -> &mut Solver<N> {
        slot
    }
    #[inline(always)]
    fn step<F: LaneFlow<N>>(
        system: &F::System,
        slots: &mut [Option<Solver<N>>; LANES],
        monitors: [Option<&mut F::Monitor<'_>>; LANES],
    ) -> [Result<bool, IntegrateError>; LANES] {
        F::step(system, slots, monitors).map(|outcome| outcome.map(|()| true))
    }
}

/// Dormand-Prince lanes ([`step_dopri5`]), which accept and reject per
/// lane.
struct DopriLanes;

impl<const N: usize> LaneStep<N> for DopriLanes {
    type Slot = DopriLane<N>;
    fn slot(solver: Solver<N>) -> DopriLane<N> {
        DopriLane::new(solver)
    }
    fn solver(slot: &DopriLane<N>) -> &Solver<N> {
        slot.solver()
    }
    fn solver_mut(slot: &mut DopriLane<N>) -> &mut Solver<N> {
        slot.solver_mut()
    }
    #[inline(always)]
    fn step<F: LaneFlow<N>>(
        system: &F::System,
        slots: &mut [Option<DopriLane<N>>; LANES],
        monitors: [Option<&mut F::Monitor<'_>>; LANES],
    ) -> [Result<bool, IntegrateError>; LANES] {
        F::step_dopri(system, slots, monitors)
            .map(|outcome| outcome.map(|attempted| attempted == Attempted::Accepted))
    }
}

/// Runs the queued specs of one flow model and one integrator (`(index
/// into specs, model)`) in lanes, refilling a lane as soon as its run ends
/// or fails, and writes each answer at its index. A lane that rejected its
/// attempt takes no samples and no checks and retries at the next lane
/// step.
fn run_flow_lanes<'a, const N: usize, F: LaneFlow<N>, K: LaneStep<N>>(
    specs: &[&'a SimulationSpec],
    mut queue: VecDeque<(usize, &'a F)>,
    cancel: &CancelToken,
    budget: &StepBudget,
    answers: &mut Answers<'_>,
) {
    if queue.is_empty() {
        return;
    }
    let mut system = F::System::default();
    let mut solvers: [Option<K::Slot>; LANES] = std::array::from_fn(|_| None);
    let mut due: [Vec<(f64, [f64; N])>; LANES] = std::array::from_fn(|_| Vec::new());
    let mut projected: [Projected<N>; LANES] = std::array::from_fn(|_| VecDeque::new());
    let mut runs: [Option<LaneRun<'a, N, F>>; LANES] = std::array::from_fn(|_| None);
    loop {
        // Refill the empty lanes with the next simulations that need steps.
        for lane in 0..LANES {
            while runs[lane].is_none() {
                let Some((index, model)) = answers.next(&mut queue) else {
                    break;
                };
                let spec = specs[index];
                match LaneRun::start(index, spec, model) {
                    Ok((run, solver)) if run.driving.wants_step(&solver, &run.grid) => {
                        F::put(&mut system, lane, model);
                        solvers[lane] = Some(K::slot(solver));
                        runs[lane] = Some(run);
                    }
                    Ok((run, solver)) => {
                        answers.put(index, run.finish(&solver, charge_of(budget, spec)));
                    }
                    Err(answer) => answers.put(index, *answer),
                }
            }
        }
        if runs.iter().all(Option::is_none) {
            return;
        }
        let outcomes = {
            let mut occupied = runs.iter_mut();
            let monitors =
                std::array::from_fn(|_| occupied.next()?.as_mut().map(|r| &mut r.monitor));
            vectorised(
                #[inline(always)]
                || K::step::<F>(&system, &mut solvers, monitors),
            )
        };
        project_samples::<N, F, K>(
            &system,
            &solvers,
            &runs,
            &outcomes,
            &mut due,
            &mut projected,
        );
        for (lane, outcome) in outcomes.into_iter().enumerate() {
            let (Some(run), Some(slot)) = (&mut runs[lane], &mut solvers[lane]) else {
                continue;
            };
            let solver = K::solver_mut(slot);
            let charge = charge_of(budget, run.spec);
            let outcome = match outcome {
                Ok(false) => continue,
                Ok(true) => run.after_step(solver, cancel, charge, &mut projected[lane]),
                Err(e) => Err(SimulateError::from(e)),
            };
            let done = match outcome {
                Err(e) => Some(Err(e)),
                Ok(()) if !run.driving.wants_step(solver, &run.grid) => None,
                Ok(()) => continue,
            };
            let (Some(run), Some(solver)) = (runs[lane].take(), solvers[lane].take()) else {
                continue;
            };
            F::take(&mut system, lane);
            let index = run.index;
            answers.put(
                index,
                match done {
                    Some(error) => error,
                    None => run.finish(K::solver(&solver), charge),
                },
            );
        }
    }
}

/// The samples each lane that accepted a step interpolates next (what
/// its `after_step` will project), projected in lanes: all of them, in
/// order, [`LANES`] at a time, each with its own lane's mechanism
/// whichever slot it has, and a sample the system cannot project is
/// projected alone. Empty for runs whose samples need no projection;
/// `due` is room for the samples.
fn project_samples<'a, const N: usize, F: LaneFlow<N>, K: LaneStep<N>>(
    system: &F::System,
    slots: &[Option<K::Slot>; LANES],
    runs: &[Option<LaneRun<'a, N, F>>; LANES],
    outcomes: &[Result<bool, IntegrateError>; LANES],
    due: &mut [Vec<(f64, [f64; N])>; LANES],
    out: &mut [Projected<N>; LANES],
) {
    for lane in 0..LANES {
        due[lane].clear();
        out[lane].clear();
        let (Some(run), Some(slot), Ok(true)) = (&runs[lane], &slots[lane], &outcomes[lane]) else {
            continue;
        };
        if !run.model.projects_samples() {
            continue;
        }
        let solver = K::solver(slot);
        due[lane].extend(
            run.driving
                .interpolated_times(solver, &run.grid)
                .map(|ts| (ts, solver.interpolate(ts))),
        );
    }
    // Every due sample of every lane, in order, LANES at a time: slot i
    // of a batch projects with its own lane's mechanism.
    let mut batch = [(0, 0); LANES];
    let mut filled = 0;
    for lane in 0..LANES {
        for k in 0..due[lane].len() {
            batch[filled] = (lane, k);
            filled += 1;
            if filled == LANES {
                project_batch::<N, F>(system, &batch, due, out);
                filled = 0;
            }
        }
    }
    if filled > 0 {
        project_batch::<N, F>(system, &batch[..filled], due, out);
    }
}

/// Projects the due samples `batch` names (lane, index), one per slot
/// (the last repeated into the slots beyond it), and appends each to its
/// lane's projected samples.
fn project_batch<const N: usize, F: LaneFlow<N>>(
    system: &F::System,
    batch: &[(usize, usize)],
    due: &[Vec<(f64, [f64; N])>; LANES],
    out: &mut [Projected<N>; LANES],
) {
    {
        let pick = |slot: usize| batch[slot.min(batch.len() - 1)];
        let members: [usize; LANES] = std::array::from_fn(|slot| pick(slot).0);
        let (mut t, mut y) = ([0.0; LANES], [Lanes([0.0; LANES]); N]);
        for (slot, t) in t.iter_mut().enumerate() {
            let (lane, k) = pick(slot);
            let (ts, state) = due[lane][k];
            *t = ts;
            for (component, value) in y.iter_mut().zip(state) {
                component.0[slot] = value;
            }
        }
        let mask = (1u32 << batch.len()) - 1;
        let done = vectorised(
            #[inline(always)]
            || system.project_states(Lanes(t), &mut y, mask, members),
        );
        for (slot, &(lane, k)) in batch.iter().enumerate() {
            let (ts, mut state) = due[lane][k];
            let answer = if done >> slot & 1 != 0 {
                Ok(std::array::from_fn(|i| y[i].0[slot]))
            } else {
                match system.member(lane) {
                    Some(member) => member.project(ts, &mut state).map(|_| state),
                    None => continue,
                }
            };
            out[lane].push_back((ts, answer));
        }
    }
}

/// A lane's interpolated samples, projected, in order.
type Projected<const N: usize> = VecDeque<(f64, Result<[f64; N], SystemError>)>;
