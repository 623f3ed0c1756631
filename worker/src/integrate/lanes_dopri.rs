//! Dormand-Prince 5(4) for several independent trajectories in SIMD lanes.
//!
//! Each lane is an ordinary scalar [`Solver`] with its own step size,
//! error norm, controller memory, counters and dense output. A lane step
//! makes one *attempt* in every lane at once: the six stages of all lanes
//! are evaluated together through a [`LaneSystem`] (the scalar path's own
//! stage arithmetic, [`super::dopri5::stages`], over [`Lanes`]), and so
//! are the error estimates and the dense output's coefficients (the scalar
//! path's `error_sum`, `finite_mask` and `dense_output`, written over
//! [`Real`] for this): only the verdict is a lane's own, the scalar step's
//! [`super::dopri5::decide`] (accept or reject, the step-size control and
//! its two `powf`). A lane that rejects keeps its smaller step for the next
//! lane step while the others move on, so one stiff point never holds the
//! others to its step; the driver refills a lane as soon as its run ends.
//! The accepted lanes stay in lane layout through their projection
//! ([`LaneSystem::project_lanes`], the five-bar's default stabilisation)
//! and the derivatives at the projected states, and each lane's numbers
//! leave the lanes once, into its scalar `commit`. A lane whose stages
//! failed replays its attempt on the scalar path, a lane the system cannot
//! project is projected by its own scalar system, so errors and counters
//! are exactly the scalar solver's and a lane's trajectory is bit for bit
//! the one the scalar solver computes alone.

use super::dopri5::{self, Attempt};
use super::lanes::{LaneSystem, lane_of, set_lane};
use super::{DIVERGENCE_LIMIT, IntegrateError, Method, OdeSystem, Solver, check_finite};
use crate::lanes::{Lanes, Real};

/// A Dormand-Prince solver in a lane, with where its current step stands
/// between lane steps.
#[derive(Debug, Clone)]
pub struct DopriLane<const N: usize> {
    solver: Solver<N>,
    /// The attempt in progress (`None`: the next lane step starts a step).
    attempt: Option<Attempt>,
}

impl<const N: usize> DopriLane<N> {
    /// A lane for `solver`, between two steps.
    pub fn new(solver: Solver<N>) -> Self {
        DopriLane {
            solver,
            attempt: None,
        }
    }

    pub fn solver(&self) -> &Solver<N> {
        &self.solver
    }

    pub fn solver_mut(&mut self) -> &mut Solver<N> {
        &mut self.solver
    }

    pub fn into_solver(self) -> Solver<N> {
        self.solver
    }
}

/// What one lane step did in a lane.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Attempted {
    /// A step was accepted: the solver moved (its dense output covers it).
    Accepted,
    /// The attempt was rejected: the solver is where it was and retries
    /// with a smaller step at the next lane step.
    Rejected,
}

/// Makes one attempt in every lane whose solver is `Some` (each started
/// with [`Method::Dopri5`] on that lane's [`LaneSystem::member`]; a lane
/// of another method takes a whole scalar step and answers `Accepted`).
/// The answer is each lane's outcome; a run of lane steps gives every lane
/// the accepted steps, rejections, errors and bits that [`Solver::step`]
/// gives it alone. Empty lanes answer `Rejected` and are left alone.
/// Always inlined, down to the arithmetic, so that it compiles into the
/// AVX2 copy when run inside [`crate::lanes::dispatch::vectorised`].
#[inline(always)]
pub fn step_dopri5<const N: usize, const W: usize, S: LaneSystem<N, W>>(
    system: &S,
    lanes: &mut [Option<DopriLane<N>>; W],
) -> [Result<Attempted, IntegrateError>; W] {
    step_dopri5_with(system, lanes, |t, y, mask, f| {
        system.project_lanes(t, y, mask, f)
    })
    .0
}

/// [`step_dopri5`], with the accepted lanes projected by `project`, which
/// must do what [`LaneSystem::project_lanes`] does, bit for bit, and may
/// keep what else it computes at the projected states (the five-bar's
/// per-step checks). The mask says which lanes' new current state is the
/// one `project` projected and evaluated. Always inlined, as
/// [`step_dopri5`] is.
#[inline(always)]
pub fn step_dopri5_with<const N: usize, const W: usize, S: LaneSystem<N, W>>(
    system: &S,
    lanes: &mut [Option<DopriLane<N>>; W],
    mut project: impl FnMut(Lanes<W>, &mut [Lanes<W>; N], u32, &mut [Lanes<W>; N]) -> (u32, u32, u32),
) -> ([Result<Attempted, IntegrateError>; W], u32) {
    let mut outcome: [Result<Attempted, IntegrateError>; W] =
        std::array::from_fn(|_| Ok(Attempted::Rejected));
    // The lanes attempting together, with their options and components.
    let mut batch = 0u32;
    let mut options = [None; W];
    let mut components = [(0, 0); W];
    for lane in 0..W {
        let (Some(run), Some(member)) = (&mut lanes[lane], system.member(lane)) else {
            continue;
        };
        let Method::Dopri5(o) = run.solver.method else {
            outcome[lane] = run.solver.step(member).map(|()| Attempted::Accepted);
            continue;
        };
        let attempt = *run
            .attempt
            .get_or_insert_with(|| Attempt::start(&run.solver, &o));
        if let Err(e) = dopri5::guard(&run.solver, &attempt, &o) {
            run.attempt = None;
            outcome[lane] = Err(e);
            continue;
        }
        options[lane] = Some(o);
        components[lane] = dopri5::components(member);
        batch |= 1 << lane;
    }
    if batch == 0 {
        return (outcome, 0);
    }
    let first = batch.trailing_zeros() as usize;
    let zero = Lanes::splat(0.0);
    let (mut t, mut h) = ([0.0; W], [0.0; W]);
    let (mut atol, mut rtol) = ([0.0; W], [0.0; W]);
    let (mut y, mut k1) = ([zero; N], [zero; N]);
    for lane in 0..W {
        // Lanes outside the batch compute on a copy of the first batched
        // lane's numbers, so that no lane meets arithmetic the others do
        // not.
        let source = if batch >> lane & 1 != 0 { lane } else { first };
        let (Some(run), Some(o)) = (&lanes[source], options[source]) else {
            continue;
        };
        t[lane] = run.solver.t;
        h[lane] = run.attempt.map_or(f64::NAN, |a| a.h);
        (atol[lane], rtol[lane]) = (o.atol, o.rtol);
        set_lane(&mut y, lane, run.solver.y());
        set_lane(&mut k1, lane, run.solver.derivative());
    }
    let mut stages_ok = Lanes::<W>::all_mask();
    let mut k = [[zero; N]; 6];
    let Ok(y_new) = dopri5::stages(
        #[inline(always)]
        |t, y, f| {
            stages_ok &= system.rhs_lanes(t, y, f);
            Ok::<(), std::convert::Infallible>(())
        },
        Lanes(t),
        &y,
        &k1,
        Lanes(h),
        &mut k,
    );
    // The error estimates of every lane at once, for the first batched
    // lane's components; a lane with other components (none of today's
    // systems has them) estimates alone, with the same operations.
    let (controlled, checked) = components[first];
    let finite = dopri5::finite_mask(checked, &y_new, &k[5]);
    let bounded = y_new[..checked]
        .iter()
        .fold(Lanes::<W>::all_mask(), |mask, v| {
            mask & v.bounded_mask(DIVERGENCE_LIMIT)
        });
    let sum = dopri5::error_sum(
        controlled,
        (Lanes(atol), Lanes(rtol)),
        Lanes(h),
        (&y, &y_new),
        &k1,
        &k,
    );
    // Each lane's verdict on its own; lanes whose stages failed replay
    // their attempt alone.
    let mut accepted = 0u32;
    for lane in 0..W {
        let (Some(run), Some(member), Some(o)) =
            (&mut lanes[lane], system.member(lane), options[lane])
        else {
            continue;
        };
        let Some(attempt) = &mut run.attempt else {
            continue;
        };
        if stages_ok >> lane & 1 == 0 {
            outcome[lane] = dopri5::attempt(&mut run.solver, member, &o, attempt).map(|accepted| {
                if accepted {
                    Attempted::Accepted
                } else {
                    Attempted::Rejected
                }
            });
            if outcome[lane] != Ok(Attempted::Rejected) {
                run.attempt = None;
            }
            continue;
        }
        let estimate = if components[lane] == (controlled, checked) {
            (
                finite >> lane & 1 != 0,
                dopri5::error_norm(sum.0[lane], controlled),
            )
        } else {
            let (controlled, checked) = components[lane];
            let (y, y_new, k1) = (lane_of(&y, lane), lane_of(&y_new, lane), lane_of(&k1, lane));
            let k = std::array::from_fn(|stage| lane_of(&k[stage], lane));
            let sum =
                dopri5::error_sum(controlled, (o.atol, o.rtol), h[lane], (&y, &y_new), &k1, &k);
            (
                dopri5::finite_mask(checked, &y_new, &k[5]) != 0,
                dopri5::error_norm(sum, controlled),
            )
        };
        match dopri5::decide(&mut run.solver, attempt, &o, Ok(estimate)) {
            Ok(true) => {
                run.attempt = None;
                // The first half of settling: the divergence check (alone
                // where the lanes' check fails, which names the component).
                if components[lane].1 == checked && bounded >> lane & 1 != 0 {
                    accepted |= 1 << lane;
                    continue;
                }
                let y_lane = lane_of(&y_new, lane);
                match check_finite(t[lane] + h[lane], &y_lane, member.divergence_checked()) {
                    Ok(()) => accepted |= 1 << lane,
                    Err(e) => outcome[lane] = Err(e),
                }
            }
            // Rejected: the next lane step retries with the smaller step.
            Ok(false) => {}
            Err(e) => {
                run.attempt = None;
                outcome[lane] = Err(e);
            }
        }
    }
    if accepted == 0 {
        return (outcome, 0);
    }
    let end = End {
        t: Lanes(t) + Lanes(h),
        y: y_new,
        k7: k[5],
        dense: dopri5::dense_output(Lanes(h), (&y, &y_new), &k1, &k),
    };
    let seen = settle_and_commit(system, lanes, accepted, &end, &mut outcome, &mut project);
    (outcome, seen)
}

/// The lanes' accepted attempts, in lane layout: the new time, the
/// fifth-order end point, the derivative there (the seventh stage) and
/// the dense output's coefficients (meaningful in the accepted lanes).
struct End<const N: usize, const W: usize> {
    t: Lanes<W>,
    y: [Lanes<W>; N],
    k7: [Lanes<W>; N],
    dense: [[Lanes<W>; N]; 5],
}

/// `values` where bit i of `mask` is set, elsewhere lane `from`'s
/// numbers (lanes outside a mask compute on a copy of one inside).
#[inline(always)]
fn spread<const N: usize, const W: usize>(
    values: &[Lanes<W>; N],
    mask: u32,
    from: usize,
) -> [Lanes<W>; N] {
    values.map(|v| Real::select(mask, v, Lanes::splat(v.0[from])))
}

/// The accepted lanes' second half of settling (the projection, in lanes
/// where the system can, with the derivatives there), the derivatives at
/// the other projected states in lanes, and each lane's commit. Answers
/// the lanes committed with what `project` computed.
#[inline(always)]
fn settle_and_commit<const N: usize, const W: usize, S: LaneSystem<N, W>>(
    system: &S,
    lanes: &mut [Option<DopriLane<N>>; W],
    accepted: u32,
    end: &End<N, W>,
    outcome: &mut [Result<Attempted, IntegrateError>; W],
    project: &mut impl FnMut(Lanes<W>, &mut [Lanes<W>; N], u32, &mut [Lanes<W>; N]) -> (u32, u32, u32),
) -> u32 {
    let first = accepted.trailing_zeros() as usize;
    let t_end = Lanes::select(accepted, end.t, Lanes::splat(end.t.0[first]));
    let mut y_end = spread(&end.y, accepted, first);
    let mut f_end = [Lanes::splat(0.0); N];
    let (done, changed, evaluated) = project(t_end, &mut y_end, accepted, &mut f_end);
    // Each accepted lane's settled state: projected here, projected by
    // its own system, or the end point itself.
    let here = accepted & done & changed;
    let mut settled = end.y;
    for (component, projected) in settled.iter_mut().zip(&y_end) {
        *component = Real::select(here, *projected, *component);
    }
    let mut accepted = accepted;
    let mut projected = here;
    let alone = accepted & !done;
    for lane in (0..W).filter(|lane| alone >> lane & 1 != 0) {
        let Some(member) = system.member(lane) else {
            continue;
        };
        let t_new = end.t.0[lane];
        let mut y = lane_of(&end.y, lane);
        match member.project(t_new, &mut y) {
            Ok(changed) => {
                projected |= u32::from(changed) << lane;
                set_lane(&mut settled, lane, &y);
            }
            Err(source) => {
                outcome[lane] = Err(IntegrateError::Model { t: t_new, source });
                accepted &= !(1 << lane);
            }
        }
    }
    // The derivative at every other projected state at once (the next
    // step's first stage); unprojected lanes keep their seventh stage.
    let reevaluate = accepted & projected & !(here & evaluated);
    let mut f_other = [Lanes::splat(0.0); N];
    let mut f_ok = 0u32;
    if reevaluate != 0 {
        let from = reevaluate.trailing_zeros() as usize;
        let t_other = Lanes::select(reevaluate, end.t, Lanes::splat(end.t.0[from]));
        let y_other = spread(&settled, reevaluate, from);
        f_ok = reevaluate & system.rhs_lanes(t_other, &y_other, &mut f_other);
    }
    let mut seen = 0;
    for lane in (0..W).filter(|lane| accepted >> lane & 1 != 0) {
        let (Some(run), Some(member)) = (&mut lanes[lane], system.member(lane)) else {
            continue;
        };
        let solver = &mut run.solver;
        let (t_new, y) = (end.t.0[lane], lane_of(&settled, lane));
        let is_projected = projected >> lane & 1 != 0;
        let f = if !is_projected {
            lane_of(&end.k7, lane)
        } else {
            solver.stats.rhs_evaluations += 1;
            if (here & evaluated) >> lane & 1 != 0 {
                lane_of(&f_end, lane)
            } else if f_ok >> lane & 1 != 0 {
                lane_of(&f_other, lane)
            } else {
                let mut f = [0.0; N];
                if let Err(source) = member.rhs(t_new, &y, &mut f) {
                    outcome[lane] = Err(IntegrateError::Model { t: t_new, source });
                    continue;
                }
                f
            }
        };
        let dense = std::array::from_fn(|row| lane_of(&end.dense[row], lane));
        outcome[lane] = solver
            .commit(member, t_new, y, f, is_projected, Some(&dense))
            .map(|()| Attempted::Accepted);
        if outcome[lane].is_ok() && evaluated >> lane & 1 != 0 {
            seen |= 1 << lane;
        }
    }
    seen
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::integrate::Dopri5Options;
    use crate::integrate::lanes::tests::paper_family;
    use crate::model::duffing::DuffingLanes;
    use crate::model::five_bar::{FiveBarLanes, Stabilisation};
    use crate::model::lorenz::LorenzLanes;
    use crate::model::{Duffing, FiveBar, Lorenz};
    use proptest::prelude::*;
    use proptest::test_runner::TestCaseError;

    const W: usize = 4;

    fn bits<const N: usize>(v: &[f64; N]) -> [u64; N] {
        v.map(f64::to_bits)
    }

    /// [`step_dopri5`] behind a call the optimiser keeps. The lane step is
    /// `#[inline(always)]` so that it compiles into the AVX2 copy of the
    /// kernels; inlined into the tests' loops it made each test function
    /// thousands of LLVM loops, and one instance of
    /// [`lanes_equal_the_scalar_path`] alone was the largest function of
    /// the worker's test build (docs/BENCHMARKS.md, "CI time"). The bits
    /// are the same either way: the lane step is the same code.
    #[inline(never)]
    fn lane_step<const N: usize, const WIDTH: usize, S: LaneSystem<N, WIDTH>>(
        system: &S,
        lanes: &mut [Option<DopriLane<N>>; WIDTH],
    ) -> [Result<Attempted, IntegrateError>; WIDTH] {
        step_dopri5(system, lanes)
    }

    /// Steps `solvers` (lane i on `system.member(i)`) in Dormand-Prince
    /// lanes until every lane has accepted `steps` steps or failed, and
    /// checks after every lane step that each lane is the scalar solver
    /// stepping alone: outcome, state, derivative, counters, time, the
    /// next step size and the dense output, bit for bit. Generic over the
    /// lane system, so that every model with lanes can have an instance.
    pub(crate) fn lanes_equal_the_scalar_path<
        const N: usize,
        const WIDTH: usize,
        S: LaneSystem<N, WIDTH>,
    >(
        system: &S,
        solvers: [Option<Solver<N>>; WIDTH],
        steps: u64,
    ) -> Result<(), TestCaseError>
    where
        S::Scalar: Clone,
    {
        let mut alone: [Option<(S::Scalar, Solver<N>)>; WIDTH] = std::array::from_fn(|lane| {
            Some((system.member(lane)?.clone(), solvers[lane].clone()?))
        });
        let mut lanes = solvers.map(|s| s.map(DopriLane::new));
        // Every lane step makes progress in some lane; the bound only
        // keeps a broken step from looping for ever.
        for _ in 0..20 * steps * WIDTH as u64 + 100 {
            if lanes.iter().all(Option::is_none) {
                break;
            }
            let outcome = lane_step(system, &mut lanes);
            for lane in 0..WIDTH {
                let (Some(run), Some((m, scalar))) = (&lanes[lane], &mut alone[lane]) else {
                    continue;
                };
                match &outcome[lane] {
                    Ok(Attempted::Rejected) => continue,
                    Ok(Attempted::Accepted) => prop_assert_eq!(scalar.step(m), Ok(())),
                    Err(e) => {
                        prop_assert_eq!(&scalar.step(m), &Err(e.clone()));
                        lanes[lane] = None;
                        continue;
                    }
                }
                let solver = run.solver();
                prop_assert_eq!(bits(solver.y()), bits(scalar.y()));
                prop_assert_eq!(bits(solver.derivative()), bits(scalar.derivative()));
                prop_assert_eq!(solver.stats(), scalar.stats());
                prop_assert_eq!(solver.t().to_bits(), scalar.t().to_bits());
                prop_assert_eq!(solver.t_prev().to_bits(), scalar.t_prev().to_bits());
                prop_assert_eq!(solver.h_next.to_bits(), scalar.h_next.to_bits());
                prop_assert_eq!(solver.err_prev.to_bits(), scalar.err_prev.to_bits());
                for theta in [0.25, 0.5, 0.9] {
                    let at = solver.t_prev() + theta * (solver.t() - solver.t_prev());
                    prop_assert_eq!(bits(&solver.interpolate(at)), bits(&scalar.interpolate(at)));
                }
                if solver.stats().steps >= steps {
                    lanes[lane] = None;
                }
            }
        }
        prop_assert!(lanes.iter().all(Option::is_none), "lanes still running");
        Ok(())
    }

    /// A mechanism of the paper's family with the drift control picked by
    /// `control`: projection (the default), none, or Baumgarte.
    fn mechanism(l3: f64, rpm: f64, friction: (f64, f64, f64), control: u8) -> FiveBar {
        let stabilisation = match control % 3 {
            0 => Stabilisation::Projection,
            1 => Stabilisation::None,
            _ => Stabilisation::paper(1e-4),
        };
        paper_family(l3, rpm, friction, stabilisation)
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]

        /// Five-bar lanes of random mechanisms, tolerances, first steps
        /// (large ones force rejections) and stabilisations, from
        /// different step counts as refilled lanes are, give each lane the
        /// scalar solver's bits.
        #[test]
        fn five_bar_dopri_lanes_equal_the_scalar_path_bit_for_bit(
            l3 in proptest::array::uniform4(0.01f64..0.165),
            rpm in proptest::array::uniform4(40.0f64..900.0),
            rtol_exp in proptest::array::uniform4(-11.0f64..-4.0),
            atol_exp in proptest::array::uniform4(-12.0f64..-5.0),
            first in proptest::array::uniform4(prop_oneof![Just(None), (1e-4f64..0.2).prop_map(Some)]),
            control in proptest::array::uniform4(0u8..3),
            viscous in proptest::array::uniform4(0.0f64..2.0),
            coulomb in proptest::array::uniform4(prop_oneof![Just(0.0), 0.0f64..0.5]),
            joint in proptest::array::uniform4(0.0f64..1e-3),
            head_start in proptest::array::uniform4(0usize..4),
            max_steps in prop_oneof![Just(100_000_000u64), 5u64..60],
        ) {
            let models: [FiveBar; W] = std::array::from_fn(|lane| mechanism(
                l3[lane], rpm[lane], (viscous[lane], coulomb[lane], joint[lane]),
                control[lane],
            ));
            let mut lanes = FiveBarLanes::<W>::default();
            for (lane, m) in models.iter().enumerate() {
                lanes.set(lane, m.clone());
            }
            let options = std::array::from_fn(|i| options(rtol_exp[i], atol_exp[i], first[i], max_steps));
            let solvers = started(&models, FiveBar::initial_state, options, head_start);
            lanes_equal_the_scalar_path(&lanes, solvers, 60)?;
        }
    }

    /// Dormand-Prince options from a tolerance exponent pair, a first
    /// step and a step limit, as the proptests draw them.
    fn options(rtol_exp: f64, atol_exp: f64, first: Option<f64>, max_steps: u64) -> Dopri5Options {
        Dopri5Options {
            rtol: 10f64.powf(rtol_exp),
            atol: 10f64.powf(atol_exp),
            initial_step: first,
            max_steps,
            ..Dopri5Options::default()
        }
    }

    /// Solvers for `models` (lane i with `options[i]`), each `head_start[i]`
    /// steps in, as refilled lanes are.
    fn started<const N: usize, M: OdeSystem<N>>(
        models: &[M; W],
        y0: impl Fn(&M) -> [f64; N],
        options: [Dopri5Options; W],
        head_start: [usize; W],
    ) -> [Option<Solver<N>>; W] {
        std::array::from_fn(|lane| {
            let m = &models[lane];
            let mut solver =
                Solver::new(m, Method::Dopri5(options[lane]), 0.0, y0(m)).expect("starts");
            for _ in 0..head_start[lane] {
                if solver.step(m).is_err() {
                    break;
                }
            }
            Some(solver)
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]

        /// Duffing oscillators over their whole parameter range (some
        /// diverge, which is an error in their lane only), with random
        /// tolerances, first steps (large ones force rejections), step
        /// limits and head starts: each lane is the scalar solver alone,
        /// bit for bit, over far enough (400 accepted steps) that the
        /// forcing's argument crosses many quadrants.
        #[test]
        fn duffing_dopri_lanes_equal_the_scalar_path_bit_for_bit(
            r in proptest::array::uniform4(0.0f64..2.0),
            k in proptest::array::uniform4(-2.0f64..2.0),
            s in proptest::array::uniform4(-1.0f64..10.0),
            f in proptest::array::uniform4(-2.0f64..2.0),
            w in proptest::array::uniform4(0.05f64..5.0),
            x0 in proptest::array::uniform4(-1.5f64..1.5),
            rtol_exp in proptest::array::uniform4(-12.0f64..-3.0),
            atol_exp in proptest::array::uniform4(-12.0f64..-3.0),
            first in proptest::array::uniform4(prop_oneof![Just(None), (1e-3f64..5.0).prop_map(Some)]),
            head_start in proptest::array::uniform4(0usize..4),
            max_steps in prop_oneof![Just(100_000_000u64), 5u64..300],
        ) {
            let models: [Duffing; W] = std::array::from_fn(|i| Duffing {
                r: r[i], k: k[i], s: s[i], f: f[i], w: w[i], x0: x0[i], y0: -x0[i],
            });
            let mut lanes = DuffingLanes::<W>::default();
            for (lane, m) in models.iter().enumerate() {
                lanes.set(lane, *m);
            }
            let options = std::array::from_fn(|i| options(rtol_exp[i], atol_exp[i], first[i], max_steps));
            let solvers = started(&models, Duffing::initial_state, options, head_start);
            lanes_equal_the_scalar_path(&lanes, solvers, 400)?;
        }

        /// The same for Lorenz systems, chaotic and not.
        #[test]
        fn lorenz_dopri_lanes_equal_the_scalar_path_bit_for_bit(
            sigma in proptest::array::uniform4(0.5f64..20.0),
            rho in proptest::array::uniform4(0.0f64..60.0),
            beta in proptest::array::uniform4(0.1f64..5.0),
            start in proptest::array::uniform3(-10.0f64..10.0),
            rtol_exp in proptest::array::uniform4(-12.0f64..-3.0),
            atol_exp in proptest::array::uniform4(-12.0f64..-3.0),
            first in proptest::array::uniform4(prop_oneof![Just(None), (1e-4f64..1.0).prop_map(Some)]),
            head_start in proptest::array::uniform4(0usize..4),
            max_steps in prop_oneof![Just(100_000_000u64), 5u64..300],
        ) {
            let models: [Lorenz; W] = std::array::from_fn(|i| Lorenz {
                sigma: sigma[i], rho: rho[i], beta: beta[i],
                x0: start[0], y0: start[1], z0: start[2] + i as f64,
            });
            let mut lanes = LorenzLanes::<W>::default();
            for (lane, m) in models.iter().enumerate() {
                lanes.set(lane, *m);
            }
            let options = std::array::from_fn(|i| options(rtol_exp[i], atol_exp[i], first[i], max_steps));
            let solvers = started(&models, Lorenz::initial_state, options, head_start);
            lanes_equal_the_scalar_path(&lanes, solvers, 400)?;
        }
    }

    #[test]
    fn rejections_retry_in_their_lane_while_the_others_move_on() {
        let mut lanes = FiveBarLanes::<W>::default();
        let mut solvers: [Option<Solver<12>>; W] = std::array::from_fn(|_| None);
        for (lane, solver) in solvers.iter_mut().enumerate() {
            let m = mechanism(0.16, 300.0, (0.0, 0.0, 0.0), 0);
            // Lane 1 starts with far too large a step and must reject.
            let options = Dopri5Options {
                rtol: 1e-9,
                atol: 1e-9,
                initial_step: Some(if lane == 1 { 0.5 } else { 1e-4 }),
                ..Dopri5Options::default()
            };
            *solver = Some(
                Solver::new(&m, Method::Dopri5(options), 0.0, m.initial_state()).expect("starts"),
            );
            lanes.set(lane, m);
        }
        let mut laned = solvers.clone().map(|s| s.map(DopriLane::new));
        let outcome = lane_step(&lanes, &mut laned);
        assert_eq!(outcome[1], Ok(Attempted::Rejected));
        assert_eq!(outcome[0], Ok(Attempted::Accepted));
        let stuck = laned[1].as_ref().expect("occupied").solver();
        assert_eq!((stuck.stats().steps, stuck.stats().rejected_steps), (0, 1));
        assert!(laned[0].as_ref().expect("occupied").solver().t() > 0.0);
        lanes_equal_the_scalar_path(&lanes, solvers, 40).expect("lanes equal the scalar path");
    }

    #[test]
    fn empty_lanes_are_left_alone() {
        let m = mechanism(0.16, 300.0, (0.0, 0.0, 0.0), 0);
        let mut lanes = FiveBarLanes::<W>::default();
        lanes.set(2, m.clone());
        let method = Method::Dopri5(Dopri5Options::default());
        let mut solvers: [Option<Solver<12>>; W] = std::array::from_fn(|_| None);
        solvers[2] = Some(Solver::new(&m, method, 0.0, m.initial_state()).expect("starts"));
        lanes_equal_the_scalar_path(&lanes, solvers, 30).expect("lanes equal the scalar path");
    }
}
