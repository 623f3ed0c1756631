//! Fixed-step RK4 for several independent trajectories in SIMD lanes.
//!
//! Each lane is an ordinary scalar [`Solver`] (its own system, state, step
//! size, step count and dense output); a lane step gathers the lanes'
//! states, evaluates the right-hand side of all of them at once through a
//! [`LaneSystem`], and hands each lane its new state back through the same
//! `settle` / `commit` halves of `accept` that the scalar step uses. Both
//! paths share the stage arithmetic ([`super::rk4::advance`] over
//! [`Real`]) and the model's equations are written once over [`Real`] too,
//! so a lane's trajectory is bit for bit the one the scalar solver computes
//! alone. Whatever is not the common case (a lane whose solve failed,
//! a projection) is done by that lane's scalar system, with the same bits,
//! and a lane whose stages failed replays its step on the scalar path, so
//! errors are the scalar path's errors too.

use super::{IntegrateError, Method, OdeSystem, Solver, rk4};
use crate::lanes::{Lanes, Real};

/// W copies of a system with different parameters, evaluated together.
pub trait LaneSystem<const N: usize, const W: usize> {
    /// One lane's system, which does everything but the lane-parallel
    /// right-hand side.
    type Scalar: OdeSystem<N>;

    /// f(t, y) lane by lane; bit i of the answer is set where lane i's
    /// evaluation succeeded (a cleared bit's numbers are meaningless).
    fn rhs_lanes(&self, t: Lanes<W>, y: &[Lanes<W>; N], dydt: &mut [Lanes<W>; N]) -> u32;

    /// Lane `lane`'s system, if the lane is occupied.
    fn member(&self, lane: usize) -> Option<&Self::Scalar>;

    /// Projects the lanes whose bit is set in `lanes` as each lane's
    /// [`OdeSystem::project`] would, bit for bit, and answers (done,
    /// changed, evaluated): the lanes projected here; of those, the ones
    /// whose state the projection changed; and of those, the ones whose
    /// derivative at the projected state it wrote into `dydt` (bit for bit
    /// [`LaneSystem::rhs_lanes`]'s there, which a projection that ends
    /// with the factorisations the derivative needs gets almost for free).
    /// A lane left out of `done` is projected by its scalar system (which
    /// also names its error). The default leaves every lane to its scalar
    /// system.
    fn project_lanes(
        &self,
        _t: Lanes<W>,
        _y: &mut [Lanes<W>; N],
        _lanes: u32,
        _dydt: &mut [Lanes<W>; N],
    ) -> (u32, u32, u32) {
        (0, 0, 0)
    }

    /// Projects states without their derivatives, lane i's (if bit i of
    /// `lanes` is set) as member `members[i]`'s [`OdeSystem::project`]
    /// would, bit for bit, so that any states of any members fill the
    /// lanes (a step's interpolated samples). Answers the lanes projected
    /// here, whether it changed them or not; the others are left to the
    /// members' scalar systems. The default leaves every lane to them.
    fn project_states(
        &self,
        _t: Lanes<W>,
        _y: &mut [Lanes<W>; N],
        _lanes: u32,
        _members: [usize; W],
    ) -> u32 {
        0
    }
}

/// A model whose right-hand side is written once over [`Real`], reading
/// its coefficients from a record of `L`s: `f64` for one simulation, a
/// [`Lanes`] per coefficient for W of them. Its scalar
/// [`OdeSystem::rhs`] is [`LaneModel::rhs_real`] at `f64`, so
/// [`ModelLanes`] of it give each lane the scalar bits.
pub trait LaneModel<const N: usize>: OdeSystem<N> + Clone {
    /// The coefficients the equations read.
    type Coefficients<L: Real>: Copy + std::fmt::Debug;

    /// The coefficients of `models`, lane i from `models[i]`
    /// (`models.len()` is `L::WIDTH`).
    fn coefficients<L: Real>(models: &[&Self]) -> Self::Coefficients<L>;

    /// f(t, y) lane by lane, and the mask of lanes whose evaluation
    /// succeeded.
    fn rhs_real<L: Real>(
        coefficients: &Self::Coefficients<L>,
        t: L,
        y: &[L; N],
        dydt: &mut [L; N],
    ) -> u32;
}

/// W models of one kind side by side: the [`LaneSystem`] of any
/// [`LaneModel`]. Lanes are filled with [`ModelLanes::set`] and emptied
/// with [`ModelLanes::clear`], as a batch driver refills them; an empty
/// lane computes with the first occupied lane's coefficients, so that it
/// meets no arithmetic the others do not.
#[derive(Debug, Clone)]
pub struct ModelLanes<M: LaneModel<N>, const N: usize, const W: usize> {
    members: [Option<M>; W],
    coefficients: Option<M::Coefficients<Lanes<W>>>,
}

impl<M: LaneModel<N>, const N: usize, const W: usize> Default for ModelLanes<M, N, W> {
    fn default() -> Self {
        ModelLanes {
            members: std::array::from_fn(|_| None),
            coefficients: None,
        }
    }
}

impl<M: LaneModel<N>, const N: usize, const W: usize> ModelLanes<M, N, W> {
    /// Puts `model` into lane `lane` (0 <= lane < W).
    pub fn set(&mut self, lane: usize, model: M) {
        self.members[lane] = Some(model);
        self.gather();
    }

    /// Empties lane `lane` (its numbers stay, and are ignored).
    pub fn clear(&mut self, lane: usize) {
        self.members[lane] = None;
    }

    fn gather(&mut self) {
        let Some(first) = self.members.iter().flatten().next() else {
            return;
        };
        let models: [&M; W] = std::array::from_fn(|i| self.members[i].as_ref().unwrap_or(first));
        self.coefficients = Some(M::coefficients(&models));
    }
}

impl<M: LaneModel<N>, const N: usize, const W: usize> LaneSystem<N, W> for ModelLanes<M, N, W> {
    type Scalar = M;

    #[inline(always)]
    fn rhs_lanes(&self, t: Lanes<W>, y: &[Lanes<W>; N], dydt: &mut [Lanes<W>; N]) -> u32 {
        match &self.coefficients {
            Some(coefficients) => M::rhs_real(coefficients, t, y, dydt),
            None => 0,
        }
    }

    #[inline(always)]
    fn member(&self, lane: usize) -> Option<&M> {
        self.members.get(lane)?.as_ref()
    }
}

/// Lane `lane` of every component.
#[inline(always)]
pub(super) fn lane_of<const N: usize, const W: usize>(
    values: &[Lanes<W>; N],
    lane: usize,
) -> [f64; N] {
    std::array::from_fn(|i| values[i].0[lane])
}

#[inline(always)]
pub(super) fn set_lane<const N: usize, const W: usize>(
    values: &mut [Lanes<W>; N],
    lane: usize,
    v: &[f64; N],
) {
    for (component, x) in values.iter_mut().zip(v) {
        component.0[lane] = *x;
    }
}

/// Takes one RK4 step in every lane whose solver is `Some` (each solver
/// must have been started with [`Method::Rk4`] on that lane's
/// [`LaneSystem::member`]). The answer is each lane's outcome, exactly the
/// one [`Solver::step`] would have given; empty lanes answer `Ok`.
/// Always inlined, as is what it calls down to the arithmetic, so that it
/// compiles into the AVX2 copy when run inside
/// [`crate::lanes::dispatch::vectorised`].
#[inline(always)]
pub fn step_rk4<const N: usize, const W: usize, S: LaneSystem<N, W>>(
    system: &S,
    solvers: &mut [Option<Solver<N>>; W],
) -> [Result<(), IntegrateError>; W] {
    step_rk4_with_end(
        system,
        solvers,
        #[inline(always)]
        |t, y, f| system.rhs_lanes(t, y, f),
    )
    .0
}

/// [`step_rk4`], with the right-hand side at the steps' end points (the
/// next steps' first stages) evaluated by `end_rhs`, which must give
/// [`LaneSystem::rhs_lanes`]'s bits and may keep what else it computes
/// there (the five-bar's per-step checks). The mask says which lanes'
/// new current state is the one `end_rhs` saw (a lane that replayed its
/// step alone, failed, or is empty is not in it). Always inlined, as
/// [`step_rk4`].
#[inline(always)]
pub fn step_rk4_with_end<const N: usize, const W: usize, S: LaneSystem<N, W>>(
    system: &S,
    solvers: &mut [Option<Solver<N>>; W],
    mut end_rhs: impl FnMut(Lanes<W>, &[Lanes<W>; N], &mut [Lanes<W>; N]) -> u32,
) -> ([Result<(), IntegrateError>; W], u32) {
    let mut seen = 0;
    let mut outcome: [Result<(), IntegrateError>; W] = std::array::from_fn(|_| Ok(()));
    let occupied = |lane: usize, solvers: &[Option<Solver<N>>; W]| {
        solvers[lane].is_some() && system.member(lane).is_some()
    };
    let Some(first) = (0..W).find(|&lane| occupied(lane, solvers)) else {
        return (outcome, seen);
    };
    let zero = Lanes::splat(0.0);
    let (mut t, mut h) = ([0.0; W], [0.0; W]);
    let (mut y, mut k1) = ([zero; N], [zero; N]);
    for lane in 0..W {
        // Empty lanes compute on a copy of the first lane's numbers, so
        // that no lane meets arithmetic the others do not.
        let source = if occupied(lane, solvers) { lane } else { first };
        let Some(solver) = &solvers[source] else {
            continue;
        };
        let step = match solver.method {
            Method::Rk4 { step } => step,
            Method::Dopri5(_) => f64::NAN,
        };
        t[lane] = solver.t;
        h[lane] = step;
        set_lane(&mut y, lane, solver.y());
        set_lane(&mut k1, lane, solver.derivative());
    }
    let mut stages_ok = Lanes::<W>::all_mask();
    let Ok(y_new) = rk4::advance(
        // Inlined, like everything the lane step calls (`step_rk4`).
        #[inline(always)]
        |t, y, f| {
            stages_ok &= system.rhs_lanes(t, y, f);
            Ok::<(), std::convert::Infallible>(())
        },
        Lanes(t),
        &y,
        &k1,
        Lanes(h),
    );
    // Settle each lane's new state (divergence check, projection) on its
    // own; lanes whose stages failed replay the step alone.
    let mut settled: [Option<(f64, [f64; N], bool)>; W] = [None; W];
    for lane in 0..W {
        let (Some(solver), Some(member)) = (&mut solvers[lane], system.member(lane)) else {
            continue;
        };
        if !h[lane].is_finite() || stages_ok >> lane & 1 == 0 {
            outcome[lane] = solver.step(member);
            continue;
        }
        solver.stats.rhs_evaluations += 3;
        let t_new = rk4::end_time(solver, h[lane]);
        match Solver::settle(member, t_new, lane_of(&y_new, lane)) {
            Ok((y, projected)) => settled[lane] = Some((t_new, y, projected)),
            Err(e) => outcome[lane] = Err(e),
        }
    }
    let Some(first) = settled.iter().position(Option::is_some) else {
        return (outcome, seen);
    };
    // The derivatives at every settled state at once: the next step's
    // first stages.
    let (mut t_end, mut y_end) = ([0.0; W], [zero; N]);
    for lane in 0..W {
        let Some((t_new, y, _)) = &settled[lane].or(settled[first]) else {
            continue;
        };
        t_end[lane] = *t_new;
        set_lane(&mut y_end, lane, y);
    }
    let mut f_end = [zero; N];
    let end_ok = end_rhs(Lanes(t_end), &y_end, &mut f_end);
    for lane in 0..W {
        let (Some(solver), Some(member), Some((t_new, y, projected))) =
            (&mut solvers[lane], system.member(lane), settled[lane])
        else {
            continue;
        };
        solver.stats.rhs_evaluations += 1;
        let f = if end_ok >> lane & 1 != 0 {
            lane_of(&f_end, lane)
        } else {
            let mut f = [0.0; N];
            if let Err(source) = member.rhs(t_new, &y, &mut f) {
                outcome[lane] = Err(IntegrateError::Model { t: t_new, source });
                continue;
            }
            f
        };
        outcome[lane] = solver.commit(member, t_new, y, f, projected, None);
        if outcome[lane].is_ok() && end_ok >> lane & 1 != 0 {
            seen |= 1 << lane;
        }
    }
    (outcome, seen)
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;
    use crate::model::duffing::DuffingLanes;
    use crate::model::five_bar::{FiveBarConfig, FiveBarLanes, Stabilisation};
    use crate::model::lorenz::LorenzLanes;
    use crate::model::{Duffing, FiveBar, Lorenz};
    use proptest::prelude::*;

    const W: usize = 4;

    /// A mechanism of the paper's family (l2 = 0.48 - l3) with the given
    /// friction (slider viscous, slider Coulomb, joint viscous) and drift
    /// control; the lane tests here and in `lanes_dopri` draw them at
    /// random.
    pub(in crate::integrate) fn paper_family(
        l3: f64,
        rpm: f64,
        friction: (f64, f64, f64),
        stabilisation: Stabilisation,
    ) -> FiveBar {
        let config = FiveBarConfig {
            l3: Some(l3),
            total_length: Some(0.48),
            omega_rpm: Some(rpm),
            slider_viscous: Some(friction.0),
            slider_coulomb: Some(friction.1),
            joint_viscous: Some(friction.2),
            ..FiveBarConfig::default()
        };
        let params = config.resolve(stabilisation).expect("a valid five-bar");
        FiveBar::new(params).expect("a valid five-bar")
    }

    /// [`paper_family`] with the drift control picked by `control`: the
    /// paper's Baumgarte constants for step `h`, none, or projection.
    fn mechanism(l3: f64, rpm: f64, friction: (f64, f64, f64), control: u8, h: f64) -> FiveBar {
        let stabilisation = match control % 3 {
            0 => Stabilisation::paper(h),
            1 => Stabilisation::None,
            _ => Stabilisation::Projection,
        };
        paper_family(l3, rpm, friction, stabilisation)
    }

    fn bits<const N: usize>(v: &[f64; N]) -> [u64; N] {
        v.map(f64::to_bits)
    }

    /// [`step_rk4`] behind a call the optimiser keeps, for the reason
    /// `lanes_dopri`'s tests give for theirs: inlined into a test's loop,
    /// the `#[inline(always)]` lane step makes that one test function
    /// some thousands of LLVM loops to unroll.
    #[inline(never)]
    fn lane_step<const N: usize, S: LaneSystem<N, W>>(
        system: &S,
        solvers: &mut [Option<Solver<N>>; W],
    ) -> [Result<(), IntegrateError>; W] {
        step_rk4(system, solvers)
    }

    /// Steps `models` in lanes from `y0` (lane i from `head_start[i]`
    /// scalar steps in, with step `h[i]`, as a refilled lane is) and each
    /// alone, and
    /// checks that every lane's outcome, state, derivative, counters, time
    /// and dense output equal the scalar solver's after every lane step.
    fn lanes_equal_alone<const N: usize, S: LaneSystem<N, W>>(
        lanes: &S,
        models: &[S::Scalar; W],
        y0: [[f64; N]; W],
        h: [f64; W],
        head_start: [usize; W],
        steps: usize,
    ) -> Result<(), TestCaseError>
    where
        S::Scalar: Clone,
    {
        let mut laned: [Option<Solver<N>>; W] = std::array::from_fn(|_| None);
        let mut alone = Vec::new();
        for lane in 0..W {
            let m = &models[lane];
            let mut solver =
                Solver::new(m, Method::Rk4 { step: h[lane] }, 0.0, y0[lane]).expect("starts");
            for _ in 0..head_start[lane] {
                solver.step(m).expect("steps");
            }
            alone.push(solver.clone());
            laned[lane] = Some(solver);
        }
        for _ in 0..steps {
            let outcome = lane_step(lanes, &mut laned);
            for lane in 0..W {
                let scalar = &mut alone[lane];
                prop_assert_eq!(&outcome[lane], &scalar.step(&models[lane]));
                let solver = laned[lane].as_ref().expect("occupied");
                prop_assert_eq!(bits(solver.y()), bits(scalar.y()));
                prop_assert_eq!(bits(solver.derivative()), bits(scalar.derivative()));
                prop_assert_eq!(solver.stats(), scalar.stats());
                prop_assert_eq!(solver.t().to_bits(), scalar.t().to_bits());
                let mid = 0.5 * (solver.t() + solver.t_prev());
                prop_assert_eq!(
                    bits(&solver.interpolate(mid)),
                    bits(&scalar.interpolate(mid))
                );
            }
        }
        Ok(())
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]

        /// Every lane's state, derivative and counters after each lane
        /// step are those of the scalar solver stepping that mechanism
        /// alone, for lanes that started at different step counts (as a
        /// refilled lane does) with their own step sizes.
        #[test]
        fn five_bar_lanes_equal_the_scalar_path_bit_for_bit(
            l3 in proptest::array::uniform4(0.1f64..0.165),
            rpm in proptest::array::uniform4(60.0f64..900.0),
            h in proptest::array::uniform4(2e-6f64..2e-4),
            control in proptest::array::uniform4(0u8..3),
            viscous in proptest::array::uniform4(0.0f64..2.0),
            coulomb in proptest::array::uniform4(prop_oneof![Just(0.0), 0.0f64..0.5]),
            joint in proptest::array::uniform4(0.0f64..1e-3),
            head_start in proptest::array::uniform4(0usize..5),
        ) {
            let models: [FiveBar; W] = std::array::from_fn(|lane| mechanism(
                l3[lane], rpm[lane], (viscous[lane], coulomb[lane], joint[lane]),
                control[lane], h[lane],
            ));
            let mut lanes = FiveBarLanes::<W>::default();
            for (lane, m) in models.iter().enumerate() {
                lanes.set(lane, m.clone());
            }
            lanes_equal_alone(&lanes, &models, models.clone().map(|m| m.initial_state()), h, head_start, 150)?;
        }

        /// The same for Duffing oscillators over their whole parameter
        /// range, far enough (t up to some 40 periods) that the forcing's
        /// argument crosses many quadrants.
        #[test]
        fn duffing_lanes_equal_the_scalar_path_bit_for_bit(
            r in proptest::array::uniform4(0.0f64..2.0),
            k in proptest::array::uniform4(-2.0f64..2.0),
            s in proptest::array::uniform4(-1.0f64..10.0),
            f in proptest::array::uniform4(-2.0f64..2.0),
            w in proptest::array::uniform4(0.05f64..5.0),
            x0 in proptest::array::uniform4(-1.5f64..1.5),
            h in proptest::array::uniform4(1e-3f64..0.05),
            head_start in proptest::array::uniform4(0usize..5),
        ) {
            let models: [Duffing; W] = std::array::from_fn(|i| Duffing {
                r: r[i], k: k[i], s: s[i], f: f[i], w: w[i], x0: x0[i], y0: -x0[i],
            });
            let mut lanes = DuffingLanes::<W>::default();
            for (lane, m) in models.iter().enumerate() {
                lanes.set(lane, *m);
            }
            lanes_equal_alone(&lanes, &models, models.map(|m| m.initial_state()), h, head_start, 2000)?;
        }

        /// The same for Lorenz systems, chaotic and not.
        #[test]
        fn lorenz_lanes_equal_the_scalar_path_bit_for_bit(
            sigma in proptest::array::uniform4(0.5f64..20.0),
            rho in proptest::array::uniform4(0.0f64..60.0),
            beta in proptest::array::uniform4(0.1f64..5.0),
            start in proptest::array::uniform3(-10.0f64..10.0),
            h in proptest::array::uniform4(1e-4f64..0.01),
            head_start in proptest::array::uniform4(0usize..5),
        ) {
            let models: [Lorenz; W] = std::array::from_fn(|i| Lorenz {
                sigma: sigma[i], rho: rho[i], beta: beta[i],
                x0: start[0], y0: start[1], z0: start[2] + i as f64,
            });
            let mut lanes = LorenzLanes::<W>::default();
            for (lane, m) in models.iter().enumerate() {
                lanes.set(lane, *m);
            }
            lanes_equal_alone(&lanes, &models, models.map(|m| m.initial_state()), h, head_start, 2000)?;
        }
    }

    #[test]
    fn empty_lanes_are_left_alone_and_answer_ok() {
        let m = mechanism(0.16, 300.0, (0.0, 0.0, 0.0), 0, 1e-5);
        let mut lanes = FiveBarLanes::<W>::default();
        lanes.set(2, m.clone());
        let method = Method::Rk4 { step: 1e-5 };
        let mut laned: [Option<Solver<12>>; W] = std::array::from_fn(|_| None);
        laned[2] = Some(Solver::new(&m, method, 0.0, m.initial_state()).expect("starts"));
        let mut scalar = Solver::new(&m, method, 0.0, m.initial_state()).expect("starts");
        for _ in 0..10 {
            let outcome = lane_step(&lanes, &mut laned);
            assert!(outcome.iter().all(Result::is_ok));
            scalar.step(&m).expect("steps");
        }
        assert!(laned[0].is_none() && laned[1].is_none() && laned[3].is_none());
        let solver = laned[2].as_ref().expect("occupied");
        assert_eq!(bits(solver.y()), bits(scalar.y()));
        lanes.clear(2);
        let before = solver.clone();
        let outcome = lane_step(&lanes, &mut laned);
        assert!(outcome.iter().all(Result::is_ok));
        assert_eq!(bits(laned[2].as_ref().expect("kept").y()), bits(before.y()));
    }
}
