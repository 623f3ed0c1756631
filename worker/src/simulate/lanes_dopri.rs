//! What the flows' Dormand-Prince lanes add to the lane driver of
//! [`super`]: the five-bar's per-step checks of the lanes that accepted.
//!
//! The driver is the RK4 lanes' own ([`super::run_flow_lanes`] with
//! [`super::DopriLanes`]): each lane a [`super::LaneRun`] (the scalar
//! driver's `Driving`, monitor and sampler), stepped by [`step_dopri5`],
//! which makes one attempt per lane. A lane that rejects its attempt takes
//! no samples and no checks and retries at the next lane step, while the
//! lanes that accepted go through the scalar driver's `after_step`
//! (samples from the dense output, the cancel token and the budget). A
//! lane whose run ends, or fails, is refilled from the queue at once.
//! Every lane's arithmetic is the scalar path's bit for bit, so a run's
//! answer is the one it gives alone.

use super::{FiveBarMonitor, LANES};
use crate::integrate::IntegrateError;
use crate::integrate::lanes_dopri::{Attempted, DopriLane};
use crate::lanes::Lanes;
use crate::lanes::dispatch::vectorised;
use crate::model::five_bar::kernel::Checks;
use crate::model::five_bar::{FiveBarLanes, state};

/// Records in its monitor the checks of every lane that accepted its
/// attempt: from `at_end` (the checks the projection computed at the
/// projected states, and the lanes whose new state that is), and for the
/// other lanes computed at once (lanes that did not accept check a copy of
/// one that did).
pub(super) fn record_checks(
    system: &FiveBarLanes<LANES>,
    lanes: &[Option<DopriLane<{ state::LEN }>>; LANES],
    outcomes: &[Result<Attempted, IntegrateError>; LANES],
    monitors: [Option<&mut FiveBarMonitor<'_>>; LANES],
    at_end: Option<(Checks<Lanes<LANES>>, u32)>,
) {
    let mut accepted = 0u32;
    for (lane, slot) in lanes.iter().enumerate() {
        if slot.is_some() && outcomes[lane] == Ok(Attempted::Accepted) {
            accepted |= 1 << lane;
        }
    }
    let (known, seen) = match at_end {
        Some((checks, seen)) => (Some(checks), seen & accepted),
        None => (None, 0),
    };
    let mut monitors = monitors;
    if let Some((phi, rate, kinetic)) = known {
        for lane in (0..LANES).filter(|lane| seen >> lane & 1 != 0) {
            let (Some(monitor), Some(slot)) = (&mut monitors[lane], &lanes[lane]) else {
                continue;
            };
            let checks = (
                phi.map(|v| v.0[lane]),
                rate.map(|v| v.0[lane]),
                kinetic.0[lane],
            );
            monitor.record_checks(checks, slot.solver().y());
        }
    }
    let accepted = accepted & !seen;
    if accepted == 0 {
        return;
    }
    // The lanes left check together, the others on a copy of the first.
    let first = accepted.trailing_zeros() as usize;
    let (mut t, mut y) = ([0.0; LANES], [Lanes([0.0; LANES]); state::LEN]);
    for (lane, t) in t.iter_mut().enumerate() {
        let source = if accepted >> lane & 1 != 0 {
            lane
        } else {
            first
        };
        if let Some(slot) = &lanes[source] {
            *t = slot.solver().t();
            for (component, value) in y.iter_mut().zip(slot.solver().y()) {
                component.0[lane] = *value;
            }
        }
    }
    let (phi, rate, kinetic) = vectorised(
        #[inline(always)]
        || system.checks(Lanes(t), &y),
    );
    for (lane, monitor) in monitors.into_iter().enumerate() {
        let (Some(monitor), Some(slot)) = (monitor, &lanes[lane]) else {
            continue;
        };
        if accepted >> lane & 1 != 0 {
            let checks = (
                phi.map(|v| v.0[lane]),
                rate.map(|v| v.0[lane]),
                kinetic.0[lane],
            );
            monitor.record_checks(checks, slot.solver().y());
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
