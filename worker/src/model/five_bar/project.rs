//! The five-bar's projection onto the constraint manifold (its default
//! stabilisation) written once over a [`Real`], like the equations of
//! [`super::kernel`]: the scalar [`super::FiveBar`] projects at `f64`, a
//! sweep's Dormand-Prince lanes project four states at once, and both do
//! the same operations in the same order.
//!
//! The Newton iteration stops at a different iteration in each lane; a
//! lane that has converged (or failed) keeps its state while the others
//! iterate, so each lane ends exactly where it would alone. Failures are
//! masks, not errors, so that one failing lane never stops the others: the
//! scalar caller turns them into the errors the projection has always
//! named, in the order it meets them.

use super::kernel::{Consts, Position, Trig};
use crate::lanes::Real;

/// Newton iterations before the position projection gives up.
const ITERATIONS: usize = 10;
/// Loop residuals below 1e-14 m are at the round-off of coordinates of
/// order 0.5 m; the drive residual is judged relative to w t.
const TOL_LOOP: f64 = 1e-14;
const TOL_DRIVE: f64 = 1e-15;
/// A position projection that has not converged is accepted when its loop
/// residual is at most this (m).
const ACCEPTED_RESIDUAL: f64 = 1e-10;

/// How a projection went, lane by lane (a clear bit everywhere: it
/// succeeded).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Projection<L> {
    /// A factorisation was singular during the position iteration.
    pub singular: u32,
    /// The position iteration did not converge and its residual (below)
    /// exceeds the accepted one.
    pub failed: u32,
    /// The loop residual of lanes that did not converge.
    pub residual: L,
    /// A factorisation was singular in the velocity projection.
    pub singular_velocity: u32,
}

impl<L> Projection<L> {
    /// The lanes the projection failed in, for any reason.
    pub fn failures(&self) -> u32 {
        self.singular | self.failed | self.singular_velocity
    }
}

/// Bit `i` set where lane `i` of `a` is at most `b` (false for NaN).
#[inline(always)]
fn le_mask<L: Real>(a: L, b: L) -> u32 {
    let mut mask = 0;
    for i in 0..L::WIDTH {
        mask |= u32::from(a.lane(i) <= b.lane(i)) << i;
    }
    mask
}

/// `y[j] - (m[0][j] l[0] + m[1][j] l[1] + m[2][j] l[2])` where `active`,
/// else `y[j]`.
#[inline(always)]
fn correct<L: Real>(active: u32, y: &mut [L], minv_gt: &[[L; 4]; 3], lambda: &[L; 3]) {
    for (j, v) in y.iter_mut().enumerate() {
        let step =
            minv_gt[0][j] * lambda[0] + minv_gt[1][j] * lambda[1] + minv_gt[2][j] * lambda[2];
        *v = L::select(active, *v - step, *v);
    }
}

impl<L: Real> Consts<L> {
    /// Phi(q, t): loop x (m), loop y (m), drive (rad).
    #[inline(always)]
    pub fn constraints(&self, trig: &Trig<L>, t: L, y: &[L; 12]) -> [L; 3] {
        [
            self.l1 * trig.s1 + self.l2 * trig.s2 + self.l3 * trig.s3,
            self.l1 * trig.c1 + self.l2 * trig.c2 + self.l3 * trig.c3 - y[super::state::X4],
            y[super::state::TH1] - self.omega * t,
        ]
    }

    /// Mass-weighted Newton projection of the positions onto Phi = 0, then
    /// the linear projection of the velocities onto Phi' = 0, in place.
    /// A lane's numbers are meaningless where [`Projection::failures`] has
    /// its bit set.
    #[inline(always)]
    pub fn project(&self, t: L, y: &mut [L; 12]) -> Projection<L> {
        self.project_at(t, y, L::all_mask()).0
    }

    /// [`Consts::project`], with the factorisations at the projected
    /// positions (those of the velocity projection), from which the
    /// derivative at the projected state can be solved without computing
    /// them again ([`Consts::solve_at`]). Only the lanes in `lanes` take
    /// part in the Newton iteration: the others (a lane that rejected its
    /// step, holding a copy of another lane's state, which its own
    /// mechanism may never converge on) would otherwise keep every lane
    /// iterating to the limit. Their numbers are meaningless.
    #[inline(always)]
    pub fn project_at(&self, t: L, y: &mut [L; 12], lanes: u32) -> (Projection<L>, Position<L>) {
        let all = L::all_mask();
        let tol_loop = L::splat(TOL_LOOP);
        let tol_drive = L::splat(TOL_DRIVE) * (self.omega * t).abs().max(L::splat(1.0));
        let mut active = all & lanes;
        let mut singular = 0;
        // The sines and cosines of the current positions: computed once
        // per correction, and after the loop they are the final ones.
        let mut trig = Trig::new(&[y[0], y[1], y[2], y[3]]);
        for _ in 0..ITERATIONS {
            let phi = self.constraints(&trig, t, y);
            let converged = le_mask(phi[0].abs(), tol_loop)
                & le_mask(phi[1].abs(), tol_loop)
                & le_mask(phi[2].abs(), tol_drive);
            active &= !converged;
            if active == 0 {
                break;
            }
            let reduced = self.reduced(&self.angular_mass(&trig), &self.jacobian(&trig));
            let (schur, schur_ok) =
                super::kernel::Ldl3::factor(&reduced.schur, super::kernel::SCHUR_FLOOR);
            let fails = active & !(reduced.ok & schur_ok);
            singular |= fails;
            active &= !fails;
            let lambda = schur.solve(phi);
            correct(active, &mut y[..4], &reduced.minv_gt, &lambda);
            trig = Trig::new(&[y[0], y[1], y[2], y[3]]);
        }
        // Lanes still active ran every iteration without converging.
        let unconverged = active;
        let residual = {
            let phi = self.constraints(&trig, t, y);
            phi[0].abs().max(phi[1].abs())
        };
        let failed = unconverged & !le_mask(residual, L::splat(ACCEPTED_RESIDUAL));
        let position = self.position(trig);
        let g = &position.g;
        let qd = [y[4], y[5], y[6], y[7]];
        let rate = [
            super::kernel::dot4(&g[0], &qd),
            super::kernel::dot4(&g[1], &qd),
            super::kernel::dot4(&g[2], &qd) - self.omega,
        ];
        let singular_velocity = all & !position.ok & !(singular | failed);
        let lambda = position.schur_chol.solve(rate);
        correct(all, &mut y[4..8], &position.reduced.minv_gt, &lambda);
        let projection = Projection {
            singular,
            failed,
            residual,
            singular_velocity,
        };
        (projection, position)
    }
}
