//! The five-bar's equations of motion written once over a [`Real`], so that
//! one simulation (`f64`) and a sweep's points in SIMD lanes
//! ([`crate::lanes::Lanes`]) do the same operations in the same order and
//! get the same bits.
//!
//! Both factorisations are explicit LDL^T decompositions of 3 x 3 symmetric
//! matrices (the angular block of M, then the Schur complement
//! Phi_q M^-1 Phi_q^T) rather than a library's Cholesky: a library's
//! operation order is its own and is not written for lanes. A pivot that is
//! not positive (or, for the Schur complement, below 1e-12 of its largest
//! diagonal entry: the Jacobian has nearly lost rank, a locking position)
//! clears that lane's bit in the returned mask instead of stopping the
//! other lanes; the scalar caller turns a cleared bit into
//! [`crate::integrate::SystemError::SingularConstraints`].

use crate::lanes::{Lanes, Real};

/// The mechanism's constants in the form the equations use: the link
/// lengths, the constant mass terms, the stabilisation and the friction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Consts<L> {
    pub l1: L,
    pub l2: L,
    pub l3: L,
    pub m4: L,
    /// Crank speed (rad/s).
    pub omega: L,
    pub m11: L,
    pub m22: L,
    pub m33: L,
    pub a12: L,
    pub a13: L,
    pub a23: L,
    /// 2 alpha and beta^2 of the Baumgarte term (0 when not in use), and
    /// whether it is in use (non-zero).
    pub two_alpha: L,
    pub beta_sq: L,
    pub baumgarte: L,
    pub torque2: L,
    pub torque3: L,
    pub slider_viscous: L,
    pub slider_coulomb: L,
    pub coulomb_velocity: L,
    pub joint_viscous: L,
}

/// Sines and cosines of the three angles and of their differences: three
/// [`Real::sin_cos`], the differences by the addition formulas.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Trig<L> {
    pub s1: L,
    pub c1: L,
    pub s2: L,
    pub c2: L,
    pub s3: L,
    pub c3: L,
    pub s12: L,
    pub c12: L,
    pub s13: L,
    pub c13: L,
    pub s23: L,
    pub c23: L,
}

impl<L: Real> Trig<L> {
    #[inline(always)]
    pub fn new(q: &[L; 4]) -> Self {
        let (s1, c1) = q[0].sin_cos();
        let (s2, c2) = q[1].sin_cos();
        let (s3, c3) = q[2].sin_cos();
        Trig {
            s1,
            c1,
            s2,
            c2,
            s3,
            c3,
            s12: s1 * c2 - c1 * s2,
            c12: c1 * c2 + s1 * s2,
            s13: s1 * c3 - c1 * s3,
            c13: c1 * c3 + s1 * s3,
            s23: s2 * c3 - c2 * s3,
            c23: c2 * c3 + s2 * s3,
        }
    }
}

/// A 3 x 3 symmetric matrix factored as L D L^T, with D inverted.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Ldl3<L> {
    l10: L,
    l20: L,
    l21: L,
    inv_d: [L; 3],
}

impl<L: Real> Ldl3<L> {
    /// Factors the symmetric `a` (only its lower triangle is read).
    /// Returns the factor, the pivots D and the mask of lanes whose pivots
    /// all exceed `floor` times the largest diagonal entry.
    #[inline(always)]
    pub fn factor(a: &[[L; 3]; 3], floor: f64) -> (Self, u32) {
        let d0 = a[0][0];
        let inv_d0 = L::splat(1.0) / d0;
        let l10 = a[1][0] * inv_d0;
        let l20 = a[2][0] * inv_d0;
        let d1 = a[1][1] - l10 * a[1][0];
        let inv_d1 = L::splat(1.0) / d1;
        let e21 = a[2][1] - l20 * a[1][0];
        let l21 = e21 * inv_d1;
        let d2 = a[2][2] - l20 * a[2][0] - l21 * e21;
        let scale = a[0][0].max(a[1][1]).max(a[2][2]) * L::splat(floor);
        let ok = d0.gt_mask(scale) & d1.gt_mask(scale) & d2.gt_mask(scale);
        (
            Ldl3 {
                l10,
                l20,
                l21,
                inv_d: [inv_d0, inv_d1, L::splat(1.0) / d2],
            },
            ok,
        )
    }

    /// x with L D L^T x = b.
    #[inline(always)]
    pub fn solve(&self, b: [L; 3]) -> [L; 3] {
        let z1 = b[1] - self.l10 * b[0];
        let z2 = b[2] - self.l20 * b[0] - self.l21 * z1;
        let x2 = z2 * self.inv_d[2];
        let x1 = z1 * self.inv_d[1] - self.l21 * x2;
        let x0 = b[0] * self.inv_d[0] - self.l10 * x1 - self.l20 * x2;
        [x0, x1, x2]
    }
}

/// Phi (loop x, loop y, drive), Phi' and the kinetic energy: the
/// per-step checks.
pub(crate) type Checks<L> = ([L; 3], [L; 3], L);

/// Pivot floor of the mass matrix's factorisation: only "positive".
pub(crate) const MASS_FLOOR: f64 = 0.0;
/// Pivot floor of the Schur complement's: a pivot below 1e-12 of the
/// largest diagonal entry means a (nearly) locking position.
pub(crate) const SCHUR_FLOOR: f64 = 1e-12;

/// `row . v` over four components, left to right.
#[inline(always)]
pub(crate) fn dot4<L: Real>(row: &[L; 4], v: &[L; 4]) -> L {
    row[0] * v[0] + row[1] * v[1] + row[2] * v[2] + row[3] * v[3]
}

/// M^-1 Phi_q^T (4 x 3, column c = M^-1 times row c of Phi_q), the
/// factor of M's angular block and the Schur complement
/// Phi_q M^-1 Phi_q^T (its lower triangle), with the mass factor's mask.
#[derive(Clone, Copy)]
pub(crate) struct Reduced<L> {
    pub chol: Ldl3<L>,
    pub minv_gt: [[L; 4]; 3],
    pub schur: [[L; 3]; 3],
    pub ok: u32,
}

/// What a solve needs of the positions alone: their sines and cosines,
/// the Jacobian, M^-1 Phi_q^T with the mass factor, and the factored
/// Schur complement, with the mask of lanes whose factorisations were
/// regular. The projection ends with exactly this at the projected
/// positions, so the derivative there can start from it.
#[derive(Clone, Copy)]
pub(crate) struct Position<L> {
    pub trig: Trig<L>,
    pub g: [[L; 4]; 3],
    pub reduced: Reduced<L>,
    pub schur_chol: Ldl3<L>,
    pub ok: u32,
}

/// One solve of the equations of motion and the factorisations behind it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Solved<L> {
    /// q'' = (th1'', th2'', th3'', x4'').
    pub qdd: [L; 4],
    /// Lagrange multipliers of (loop x, loop y, drive).
    pub mu: [L; 3],
    /// Power of the applied torques Mr2, Mr3 (W).
    pub torque_power: L,
    /// Power of friction (W, never positive).
    pub friction_power: L,
    pub trig: Trig<L>,
    pub g: [[L; 4]; 3],
    pub chol: Ldl3<L>,
    pub minv_gt: [[L; 4]; 3],
    pub schur_chol: Ldl3<L>,
}

impl<L: Real> Consts<L> {
    /// The symmetric 3 x 3 angular block of the mass matrix M(q) (the
    /// slider entry M44 = m4 is decoupled).
    #[inline(always)]
    pub fn angular_mass(&self, trig: &Trig<L>) -> [[L; 3]; 3] {
        let m12 = self.a12 * trig.c12;
        let m13 = self.a13 * trig.c13;
        let m23 = self.a23 * trig.c23;
        [
            [self.m11, m12, m13],
            [m12, self.m22, m23],
            [m13, m23, self.m33],
        ]
    }

    /// Phi_q, the 3 x 4 constraint Jacobian.
    #[inline(always)]
    pub fn jacobian(&self, t: &Trig<L>) -> [[L; 4]; 3] {
        let (zero, one) = (L::splat(0.0), L::splat(1.0));
        [
            [self.l1 * t.c1, self.l2 * t.c2, self.l3 * t.c3, zero],
            [
                -(self.l1 * t.s1),
                -(self.l2 * t.s2),
                -(self.l3 * t.s3),
                -one,
            ],
            [one, zero, zero, zero],
        ]
    }

    /// The velocity terms h(q, q') (Coriolis and centripetal).
    #[inline(always)]
    pub fn velocity_terms(&self, t: &Trig<L>, qd: &[L; 4]) -> [L; 4] {
        let (w1s, w2s, w3s) = (qd[0] * qd[0], qd[1] * qd[1], qd[2] * qd[2]);
        [
            self.a12 * t.s12 * w2s + self.a13 * t.s13 * w3s,
            -self.a12 * t.s12 * w1s + self.a23 * t.s23 * w3s,
            -self.a13 * t.s13 * w1s - self.a23 * t.s23 * w2s,
            L::splat(0.0),
        ]
    }

    /// Generalised friction forces (joint and slider) for velocities q'.
    /// The smoothed Coulomb term F tanh(v / v_c) is evaluated only where
    /// F is not zero (tanh is a library call; lanes keep their own choice).
    #[inline(always)]
    pub fn friction_forces(&self, qd: &[L; 4]) -> [L; 4] {
        let c = self.joint_viscous;
        // Joints O (ground-crank), B (1-2), C (2-3), D (3-slider); each
        // resists the relative angular rate of the two bodies it joins.
        let (w1, w2, w3) = (qd[0], qd[1], qd[2]);
        let rel_b = w2 - w1;
        let rel_c = w3 - w2;
        let viscous = -self.slider_viscous * qd[3];
        let coulomb = self.slider_coulomb.nonzero_mask();
        let slider = if coulomb == 0 {
            viscous
        } else {
            let smoothed = viscous - self.slider_coulomb * (qd[3] / self.coulomb_velocity).tanh();
            L::select(coulomb, smoothed, viscous)
        };
        [
            -c * w1 + c * rel_b,
            -c * rel_b + c * rel_c,
            -c * rel_c - c * w3,
            slider,
        ]
    }

    /// M^-1 Phi_q^T, the mass factor and the Schur complement.
    #[inline(always)]
    pub fn reduced(&self, mass: &[[L; 3]; 3], g: &[[L; 4]; 3]) -> Reduced<L> {
        let (chol, ok) = Ldl3::factor(mass, MASS_FLOOR);
        let inv_m4 = L::splat(1.0) / self.m4;
        // A function rather than a closure, so that it is always inlined
        // (into the AVX2 copy of the lane kernels too, `lanes::dispatch`).
        #[inline(always)]
        fn column<L: Real>(chol: &Ldl3<L>, g: &[L; 4], inv_m4: L) -> [L; 4] {
            let v = chol.solve([g[0], g[1], g[2]]);
            [v[0], v[1], v[2], g[3] * inv_m4]
        }
        let minv_gt = [
            column(&chol, &g[0], inv_m4),
            column(&chol, &g[1], inv_m4),
            column(&chol, &g[2], inv_m4),
        ];
        let zero = L::splat(0.0);
        let mut schur = [[zero; 3]; 3];
        for r in 0..3 {
            for c in 0..=r {
                schur[r][c] = dot4(&g[r], &minv_gt[c]);
            }
        }
        Reduced {
            chol,
            minv_gt,
            schur,
            ok,
        }
    }

    /// Solves the Lagrange equations of the first kind at (t, y) (the
    /// first eight components of y: q and q'). Lanes whose bit is clear in
    /// the returned mask met a singular factorisation; their numbers are
    /// meaningless.
    #[inline(always)]
    pub fn solve(&self, t: L, y: &[L]) -> (Solved<L>, u32) {
        let position = self.position(Trig::new(&[y[0], y[1], y[2], y[3]]));
        self.solve_at(&position, t, y)
    }

    /// The factorisations at the positions whose sines and cosines are
    /// `trig`.
    #[inline(always)]
    pub fn position(&self, trig: Trig<L>) -> Position<L> {
        let mass = self.angular_mass(&trig);
        let g = self.jacobian(&trig);
        let reduced = self.reduced(&mass, &g);
        let (schur_chol, schur_ok) = Ldl3::factor(&reduced.schur, SCHUR_FLOOR);
        Position {
            trig,
            g,
            reduced,
            schur_chol,
            ok: reduced.ok & schur_ok,
        }
    }

    /// [`Consts::solve`] at (t, y) from the factorisations at y's
    /// positions, computed already.
    #[inline(always)]
    pub fn solve_at(&self, position: &Position<L>, t: L, y: &[L]) -> (Solved<L>, u32) {
        let q = [y[0], y[1], y[2], y[3]];
        let qd = [y[4], y[5], y[6], y[7]];
        let Position {
            trig,
            g,
            reduced,
            schur_chol,
            ok,
        } = *position;
        let chol = reduced.chol;
        let minv_gt = reduced.minv_gt;

        let h = self.velocity_terms(&trig, &qd);
        let friction = self.friction_forces(&qd);
        let force = [
            friction[0] - h[0],
            self.torque2 + friction[1] - h[1],
            self.torque3 + friction[2] - h[2],
            friction[3] - h[3],
        ];
        let u_ang = chol.solve([force[0], force[1], force[2]]);
        let u = [u_ang[0], u_ang[1], u_ang[2], force[3] / self.m4];

        let (w1s, w2s, w3s) = (qd[0] * qd[0], qd[1] * qd[1], qd[2] * qd[2]);
        let mut rhs = [
            self.l1 * trig.s1 * w1s + self.l2 * trig.s2 * w2s + self.l3 * trig.s3 * w3s,
            self.l1 * trig.c1 * w1s + self.l2 * trig.c2 * w2s + self.l3 * trig.c3 * w3s,
            L::splat(0.0),
        ];
        let baumgarte = self.baumgarte.nonzero_mask();
        if baumgarte != 0 {
            let phi = [
                self.l1 * trig.s1 + self.l2 * trig.s2 + self.l3 * trig.s3,
                self.l1 * trig.c1 + self.l2 * trig.c2 + self.l3 * trig.c3 - q[3],
                q[0] - self.omega * t,
            ];
            for i in 0..3 {
                let mut rate = dot4(&g[i], &qd);
                if i == 2 {
                    rate = rate - self.omega;
                }
                let stabilised = rhs[i] - (self.two_alpha * rate + self.beta_sq * phi[i]);
                rhs[i] = L::select(baumgarte, stabilised, rhs[i]);
            }
        }
        // S mu = Phi_q u - (gamma - stabilisation)
        let b = [
            dot4(&g[0], &u) - rhs[0],
            dot4(&g[1], &u) - rhs[1],
            dot4(&g[2], &u) - rhs[2],
        ];
        let mu = schur_chol.solve(b);
        let mut qdd = u;
        for (j, a) in qdd.iter_mut().enumerate() {
            *a = u[j] - (minv_gt[0][j] * mu[0] + minv_gt[1][j] * mu[1] + minv_gt[2][j] * mu[2]);
        }
        let solved = Solved {
            qdd,
            mu,
            torque_power: self.torque2 * qd[1] + self.torque3 * qd[2],
            friction_power: dot4(&friction, &qd),
            trig,
            g,
            chol,
            minv_gt,
            schur_chol,
        };
        (solved, ok)
    }

    /// The right-hand side of the state equations from solved dynamics.
    #[inline(always)]
    pub fn fill_rhs(y: &[L; 12], d: &Solved<L>, dydt: &mut [L; 12]) {
        dydt[..4].copy_from_slice(&y[4..8]);
        dydt[4..8].copy_from_slice(&d.qdd);
        let motor_torque = -d.mu[2];
        let motor_power = motor_torque * y[super::state::W1];
        dydt[super::state::W_MOTOR] = motor_power;
        dydt[super::state::W_TORQUES] = d.torque_power;
        dydt[super::state::W_FRICTION] = d.friction_power;
        dydt[super::state::E_EXCHANGED] =
            motor_power.abs() + d.torque_power.abs() + d.friction_power.abs();
    }

    /// Phi (loop x, loop y, drive), Phi' and the kinetic energy at (t, y),
    /// from one evaluation of the sines and cosines: the per-step checks.
    #[inline(always)]
    pub fn checks(&self, t: L, y: &[L; 12]) -> Checks<L> {
        let trig = Trig::new(&[y[0], y[1], y[2], y[3]]);
        self.checks_from(t, y, &trig, &self.jacobian(&trig))
    }

    /// [`Consts::checks`] from the sines, cosines and Jacobian at y, which
    /// a solve at y has already computed (the same operations either way).
    #[inline(always)]
    pub fn checks_from(&self, t: L, y: &[L; 12], trig: &Trig<L>, g: &[[L; 4]; 3]) -> Checks<L> {
        let phi = [
            self.l1 * trig.s1 + self.l2 * trig.s2 + self.l3 * trig.s3,
            self.l1 * trig.c1 + self.l2 * trig.c2 + self.l3 * trig.c3 - y[super::state::X4],
            y[super::state::TH1] - self.omega * t,
        ];
        let qd = [y[4], y[5], y[6], y[7]];
        let rate = [
            dot4(&g[0], &qd),
            dot4(&g[1], &qd),
            dot4(&g[2], &qd) - self.omega,
        ];
        let a = self.angular_mass(trig);
        let w = [qd[0], qd[1], qd[2]];
        let aw = |i: usize| a[i][0] * w[0] + a[i][1] * w[1] + a[i][2] * w[2];
        let w_aw = w[0] * aw(0) + w[1] * aw(1) + w[2] * aw(2);
        let kinetic = L::splat(0.5) * (w_aw + self.m4 * qd[3] * qd[3]);
        (phi, rate, kinetic)
    }

    /// [`Consts::rhs`] and [`Consts::checks`] at the same (t, y), from one
    /// evaluation of the sines and cosines: a step's end point, which is
    /// the next step's first stage and what the per-step checks read.
    #[inline(always)]
    pub fn rhs_and_checks(&self, t: L, y: &[L; 12], dydt: &mut [L; 12]) -> (u32, Checks<L>) {
        let (solved, ok) = self.solve(t, y);
        Self::fill_rhs(y, &solved, dydt);
        (ok, self.checks_from(t, y, &solved.trig, &solved.g))
    }

    /// f(t, y) for every lane, and the mask of lanes whose solve succeeded.
    #[inline(always)]
    pub fn rhs(&self, t: L, y: &[L; 12], dydt: &mut [L; 12]) -> u32 {
        let (solved, ok) = self.solve(t, y);
        Self::fill_rhs(y, &solved, dydt);
        ok
    }
}

macro_rules! consts_fields {
    ($mac:ident) => {
        $mac!(
            l1,
            l2,
            l3,
            m4,
            omega,
            m11,
            m22,
            m33,
            a12,
            a13,
            a23,
            two_alpha,
            beta_sq,
            baumgarte,
            torque2,
            torque3,
            slider_viscous,
            slider_coulomb,
            coulomb_velocity,
            joint_viscous
        )
    };
}

impl<const W: usize> Consts<Lanes<W>> {
    /// One mechanism's constants in every lane.
    pub fn splat(k: &Consts<f64>) -> Self {
        macro_rules! build {
            ($($field:ident),*) => {
                Consts { $($field: Lanes([k.$field; W])),* }
            };
        }
        consts_fields!(build)
    }

    /// Lane i holds lane `lanes[i]`'s constants.
    pub fn gathered(&self, lanes: [usize; W]) -> Self {
        macro_rules! build {
            ($($field:ident),*) => {
                Consts { $($field: Lanes(lanes.map(|lane| self.$field.0[lane]))),* }
            };
        }
        consts_fields!(build)
    }

    /// Puts one mechanism's constants into lane `lane`.
    pub fn set_lane(&mut self, lane: usize, k: &Consts<f64>) {
        let target = self;
        macro_rules! assign {
            ($($field:ident),*) => {{
                $(target.$field.0[lane] = k.$field;)*
            }};
        }
        consts_fields!(assign)
    }
}
