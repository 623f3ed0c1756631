//! Several five-bar mechanisms integrated together in SIMD lanes: the
//! [`LaneSystem`] whose right-hand side is [`super::kernel`]'s equations
//! over [`Lanes`], each lane otherwise its own [`FiveBar`].
//!
//! The projection and the per-step checks are done for all lanes at once
//! here too, from the same kernel, so a lane's numbers are the ones its
//! mechanism computes alone, bit for bit.

use super::{FiveBar, Stabilisation, kernel, state};
use crate::integrate::lanes::LaneSystem;
use crate::lanes::{Lanes, Real};
use kernel::Consts;

/// Up to `W` mechanisms, one per SIMD lane, integrated together by
/// [`crate::integrate::lanes`]: the lanes' right-hand side is the
/// equations of [`kernel`] over [`Lanes`], everything else each lane's own
/// [`FiveBar`].
#[derive(Debug, Clone)]
pub struct FiveBarLanes<const W: usize> {
    consts: Option<Consts<Lanes<W>>>,
    members: [Option<FiveBar>; W],
}

impl<const W: usize> Default for FiveBarLanes<W> {
    fn default() -> Self {
        FiveBarLanes {
            consts: None,
            members: std::array::from_fn(|_| None),
        }
    }
}

impl<const W: usize> FiveBarLanes<W> {
    /// Puts `mechanism` into lane `lane` (0 <= lane < W).
    pub fn set(&mut self, lane: usize, mechanism: FiveBar) {
        match &mut self.consts {
            Some(consts) => consts.set_lane(lane, &mechanism.kernel),
            // The first mechanism fills every lane, so that empty lanes
            // compute with a valid mechanism's numbers.
            None => self.consts = Some(Consts::splat(&mechanism.kernel)),
        }
        self.members[lane] = Some(mechanism);
    }

    /// Empties lane `lane` (its numbers stay, and are ignored).
    pub fn clear(&mut self, lane: usize) {
        self.members[lane] = None;
    }
}

impl<const W: usize> LaneSystem<{ state::LEN }, W> for FiveBarLanes<W> {
    type Scalar = FiveBar;

    #[inline(always)]
    fn rhs_lanes(
        &self,
        t: Lanes<W>,
        y: &[Lanes<W>; state::LEN],
        dydt: &mut [Lanes<W>; state::LEN],
    ) -> u32 {
        match &self.consts {
            Some(consts) => consts.rhs(t, y, dydt),
            None => 0,
        }
    }

    #[inline(always)]
    fn member(&self, lane: usize) -> Option<&FiveBar> {
        self.members.get(lane)?.as_ref()
    }

    /// Lanes with [`Stabilisation::Projection`] are projected together,
    /// the others need none; lanes whose projection fails are left to
    /// their own mechanism, which names the error.
    #[inline(always)]
    fn project_lanes(
        &self,
        t: Lanes<W>,
        y: &mut [Lanes<W>; state::LEN],
        lanes: u32,
        dydt: &mut [Lanes<W>; state::LEN],
    ) -> (u32, u32, u32) {
        let (done, changed, evaluated, _) = self.project_rhs_and_checks(t, y, lanes, dydt);
        (done, changed, evaluated)
    }

    #[inline(always)]
    fn project_states(
        &self,
        t: Lanes<W>,
        y: &mut [Lanes<W>; state::LEN],
        lanes: u32,
        members: [usize; W],
    ) -> u32 {
        let Some(consts) = &self.consts else {
            return 0;
        };
        let (occupied, projecting) = self.occupied_and_projecting(lanes, members);
        if projecting == 0 {
            return occupied;
        }
        let consts = consts.gathered(members);
        let mut projected = *y;
        let (outcome, _) = consts.project_at(t, &mut projected, projecting);
        let done = projecting & !outcome.failures();
        for (component, value) in y.iter_mut().zip(projected) {
            *component = Real::select(done, value, *component);
        }
        (occupied & !projecting) | done
    }
}

impl<const W: usize> FiveBarLanes<W> {
    /// Of `lanes` (lane i holding member `members[i]`'s state), those
    /// whose member is there, and of those the ones whose mechanism
    /// projects.
    #[inline(always)]
    fn occupied_and_projecting(&self, lanes: u32, members: [usize; W]) -> (u32, u32) {
        let (mut occupied, mut projecting) = (0u32, 0u32);
        for (lane, &member) in members.iter().enumerate() {
            if let Some(Some(m)) = self.members.get(member) {
                occupied |= 1 << lane;
                if m.params.stabilisation == Stabilisation::Projection {
                    projecting |= 1 << lane;
                }
            }
        }
        (lanes & occupied, lanes & projecting)
    }

    /// [`LaneSystem::project_lanes`], and the per-step checks
    /// ([`FiveBarLanes::checks`]) at the projected states, from the
    /// projection's last factorisations: meaningful in the lanes
    /// `evaluated`.
    #[inline(always)]
    pub fn project_rhs_and_checks(
        &self,
        t: Lanes<W>,
        y: &mut [Lanes<W>; state::LEN],
        lanes: u32,
        dydt: &mut [Lanes<W>; state::LEN],
    ) -> (u32, u32, u32, kernel::Checks<Lanes<W>>) {
        let zero = Lanes([0.0; W]);
        let none = ([zero; 3], [zero; 3], zero);
        let Some(consts) = &self.consts else {
            return (0, 0, 0, none);
        };
        let (lanes, projecting) = self.occupied_and_projecting(lanes, std::array::from_fn(|i| i));
        if projecting == 0 {
            return (lanes, 0, 0, none);
        }
        let mut projected = *y;
        let (outcome, position) = consts.project_at(t, &mut projected, projecting);
        let done = projecting & !outcome.failures();
        for (component, value) in y.iter_mut().zip(projected) {
            *component = Real::select(done, value, *component);
        }
        // The derivative at the projected states from the velocity
        // projection's factorisations, which are the ones a solve there
        // computes (the same positions, the same operations).
        let (solved, ok) = consts.solve_at(&position, t, &projected);
        Consts::fill_rhs(&projected, &solved, dydt);
        let checks = consts.checks_from(t, &projected, &position.trig, &position.g);
        ((lanes & !projecting) | done, done, done & ok, checks)
    }
}

impl<const W: usize> FiveBarLanes<W> {
    /// [`FiveBar::checks`] of every lane's state at once (bit for bit each
    /// lane's own; meaningless in empty lanes).
    #[inline(always)]
    pub fn checks(
        &self,
        t: Lanes<W>,
        y: &[Lanes<W>; state::LEN],
    ) -> ([Lanes<W>; 3], [Lanes<W>; 3], Lanes<W>) {
        match &self.consts {
            Some(consts) => consts.checks(t, y),
            None => ([Lanes([0.0; W]); 3], [Lanes([0.0; W]); 3], Lanes([0.0; W])),
        }
    }

    /// [`LaneSystem::rhs_lanes`] and [`FiveBarLanes::checks`] at the same
    /// states, from one solve: a lane step's end points, where the
    /// per-step checks read the trigonometry the next first stage needs.
    #[inline(always)]
    pub fn rhs_and_checks(
        &self,
        t: Lanes<W>,
        y: &[Lanes<W>; state::LEN],
        dydt: &mut [Lanes<W>; state::LEN],
    ) -> (u32, ([Lanes<W>; 3], [Lanes<W>; 3], Lanes<W>)) {
        match &self.consts {
            Some(consts) => consts.rhs_and_checks(t, y, dydt),
            None => (0, self.checks(t, y)),
        }
    }
}
