//! The five-bar's Dormand-Prince runs of a batch, [`LANES`] at a time.
//!
//! The same driver as the RK4 lanes of [`super`] (each lane a [`LaneRun`]:
//! the scalar driver's `Driving`, monitor and sampler), stepped by
//! [`step_dopri5`], which makes one attempt per lane: a lane that rejects
//! its attempt takes no samples and no checks and retries at the next lane
//! step, while the lanes that accepted go through the scalar driver's
//! `after_step` (samples from the dense output, the per-step checks, the
//! cancel token and the budget) with the checks of every lane's new state
//! computed at once. A lane whose run ends, or fails, is refilled from the
//! queue at once. Every lane's arithmetic is the scalar path's bit for
//! bit, so a run's answer is the one it gives alone.

use super::{Answers, Charge, LANES, LaneRun, step_weight};
use crate::control::CancelToken;
use crate::control::StepBudget;
use crate::integrate::lanes_dopri::{Attempted, DopriLane, step_dopri5};
use crate::lanes::Lanes;
use crate::model::FiveBar;
use crate::model::five_bar::{FiveBarLanes, state};
use crate::simulate::{SimulateError, SimulationSpec};
use std::collections::VecDeque;

/// Runs the queued five-bar Dormand-Prince specs (`(index into specs,
/// mechanism)`), handing each answer to `answers` as its run ends.
pub(super) fn run_lanes<'a>(
    specs: &[&'a SimulationSpec],
    mut queue: VecDeque<(usize, &'a FiveBar)>,
    cancel: &CancelToken,
    budget: &StepBudget,
    answers: &mut Answers<'_>,
) {
    let charge = |spec: &SimulationSpec| Charge {
        budget,
        weight: step_weight(spec),
    };
    let mut system = FiveBarLanes::<LANES>::default();
    let mut solvers: [Option<DopriLane<{ state::LEN }>>; LANES] = std::array::from_fn(|_| None);
    let mut runs: [Option<LaneRun<'a, { state::LEN }, FiveBar>>; LANES] =
        std::array::from_fn(|_| None);
    loop {
        for lane in 0..LANES {
            while runs[lane].is_none() {
                let Some((index, mechanism)) = answers.next(&mut queue) else {
                    break;
                };
                let spec = specs[index];
                match LaneRun::start(index, spec, mechanism) {
                    Ok((run, solver)) if run.driving.wants_step(&solver, &run.grid) => {
                        system.set(lane, mechanism.clone());
                        solvers[lane] = Some(DopriLane::new(solver));
                        runs[lane] = Some(run);
                    }
                    Ok((run, solver)) => {
                        answers.put(index, run.finish(&solver, charge(spec)));
                    }
                    Err(answer) => answers.put(index, *answer),
                }
            }
        }
        if runs.iter().all(Option::is_none) {
            return;
        }
        let outcomes = step_dopri5(&system, &mut solvers);
        // The per-step checks of the lanes that accepted, at once.
        let (mut t, mut y) = ([0.0; LANES], [Lanes([0.0; LANES]); state::LEN]);
        let mut accepted = 0u32;
        for (lane, solver) in solvers.iter().enumerate() {
            if let Some(solver) = solver
                && outcomes[lane] == Ok(Attempted::Accepted)
            {
                accepted |= 1 << lane;
                t[lane] = solver.solver().t();
                for (component, value) in y.iter_mut().zip(solver.solver().y()) {
                    component.0[lane] = *value;
                }
            }
        }
        if accepted == 0 && outcomes.iter().all(Result::is_ok) {
            continue;
        }
        // Lanes that did not accept check a copy of one that did.
        if accepted != 0 {
            let first = accepted.trailing_zeros() as usize;
            for lane in (0..LANES).filter(|lane| accepted >> lane & 1 == 0) {
                t[lane] = t[first];
                for component in &mut y {
                    component.0[lane] = component.0[first];
                }
            }
        }
        let (phi, rate, kinetic) = system.checks(Lanes(t), &y);
        for (lane, outcome) in outcomes.into_iter().enumerate() {
            let (Some(run), Some(solver)) = (&mut runs[lane], &mut solvers[lane]) else {
                continue;
            };
            let charge = charge(run.spec);
            let outcome = match outcome {
                Ok(Attempted::Rejected) => continue,
                Ok(Attempted::Accepted) => {
                    let checks = (
                        phi.map(|v| v.0[lane]),
                        rate.map(|v| v.0[lane]),
                        kinetic.0[lane],
                    );
                    run.monitor.record_checks(checks, solver.solver().y());
                    run.after_step(solver.solver_mut(), cancel, charge)
                }
                Err(e) => Err(SimulateError::from(e)),
            };
            let done = match outcome {
                Err(e) => Some(Err(e)),
                Ok(()) if !run.driving.wants_step(solver.solver(), &run.grid) => None,
                Ok(()) => continue,
            };
            let (Some(run), Some(solver)) = (runs[lane].take(), solvers[lane].take()) else {
                continue;
            };
            system.clear(lane);
            let index = run.index;
            answers.put(
                index,
                match done {
                    Some(error) => error,
                    None => run.finish(solver.solver(), charge),
                },
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::{runs_in_lanes, simulate_many_within};
    use crate::control::{CancelToken, NoProgress, StepBudget};
    use crate::integrate::{Dopri5Options, Method};
    use crate::model::{FiveBar, FiveBarParams, Stabilisation};
    use crate::simulate::{
        Model, Sampling, SimulateError, Simulation, SimulationSpec, TimeWindow, simulate_within,
    };
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Dormand-Prince simulations run together (in lanes, refilled as
    /// they finish, mixed with RK4 lanes and scalar runs) answer exactly
    /// what each gives alone: series, diagnostics (step and rejection
    /// counts among them) and errors, bit for bit.
    #[test]
    fn many_dopri_simulations_in_lanes_are_each_simulation_alone() {
        let mut rng = ChaCha8Rng::seed_from_u64(1414);
        let mut specs = Vec::new();
        for i in 0..22 {
            let stabilisation = match i % 3 {
                0 | 1 => Stabilisation::Projection,
                _ if i % 2 == 0 => Stabilisation::None,
                _ => Stabilisation::paper(1e-4),
            };
            let l3 = rng.random_range(0.01..0.165);
            let params = FiveBarParams {
                l3,
                l2: 0.48 - l3,
                omega_rpm: rng.random_range(40.0..900.0),
                slider_viscous: rng.random_range(0.0..1.0),
                slider_coulomb: if i % 4 == 0 { 0.2 } else { 0.0 },
                stabilisation,
                ..FiveBarParams::default()
            };
            let tol = 10f64.powf(rng.random_range(-11.0..-6.0));
            let options = Dopri5Options {
                rtol: tol,
                atol: tol,
                // A first step far too large (rejections), and a run that
                // reaches its step limit (an error mid-batch).
                initial_step: (i % 5 == 1).then_some(0.3),
                max_steps: if i == 9 { 5 } else { 100_000_000 },
                ..Dopri5Options::default()
            };
            let observables = match i % 4 {
                0 => vec!["t", "x4", "torque"],
                1 => vec!["energy", "theta3_dot"],
                _ => vec!["x4_dm", "x4_dot"],
            };
            specs.push(SimulationSpec {
                model: Model::FiveBar(FiveBar::new(params).expect("valid")),
                method: Method::Dopri5(options),
                window: TimeWindow {
                    transient: if i % 2 == 0 { 0.0 } else { 0.01 },
                    duration: rng.random_range(0.005..0.06),
                },
                sampling: Sampling::Count(rng.random_range(1..80)),
                observables: observables.into_iter().map(String::from).collect(),
                lyapunov: None,
            });
        }
        let mut rk4 = specs[2].clone();
        rk4.method = Method::Rk4 { step: 1e-4 };
        specs.insert(6, rk4);
        assert!(specs.iter().filter(|s| runs_in_lanes(s)).count() == specs.len());

        let refs: Vec<&SimulationSpec> = specs.iter().collect();
        let cancel = CancelToken::new();
        let budget = StepBudget::unlimited();
        let together = simulate_many_within(&refs, &cancel, &budget);
        assert_eq!(together.len(), specs.len());
        let bits = |r: &Result<Simulation, SimulateError>| match r {
            Ok(s) => Ok(format!("{:?} {:?}", s.series, s.diagnostics)),
            Err(e) => Err(e.clone()),
        };
        let (mut failed, mut rejected) = (0, 0);
        for (spec, answer) in specs.iter().zip(&together) {
            let alone = simulate_within(spec, &cancel, &budget, &NoProgress);
            assert_eq!(bits(answer), bits(&alone));
            failed += usize::from(alone.is_err());
            rejected += alone.map_or(0, |s| s.diagnostics.stats.rejected_steps);
        }
        assert_eq!(failed, 1, "only the run with the step limit fails");
        assert!(rejected > 0, "some lanes rejected steps");
    }
}
