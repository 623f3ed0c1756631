//! The closed-chain under-actuated five-bar mechanism (docs/model.md section 4).
//!
//! Crank OB (l1) is driven at constant speed; links BC (l2) and CD (l3)
//! follow; D rides a slider on the x-axis at x4. Generalised coordinates
//! q = (th1, th2, th3, x4) carry two loop constraints and one driving
//! constraint, so the equations of motion are an index-3 DAE. We solve them
//! the way the paper does, as the Lagrange equations of the first kind with
//! the constraints differentiated twice:
//!
//! ```text
//! M q'' + Phi_q^T mu = Q - h
//! Phi_q q''          = gamma - 2 alpha Phi' - beta^2 Phi
//! ```
//!
//! and never through explicit formulas that divide by cos th3 (link 3 turns
//! full circles for every l3 of the paper's range). The 7 x 7 saddle-point
//! system is solved by its range-space form: M is symmetric positive
//! definite (a kinetic energy), so q'' = M^-1 (Q - h - Phi_q^T mu) and the
//! multipliers come from the 3 x 3 Schur complement Phi_q M^-1 Phi_q^T, which
//! is positive definite exactly while the loop is away from a locking
//! position. Both factorisations are explicit LDL^T decompositions of
//! 3 x 3 matrices, written once over a lane type in [`kernel`] so that a
//! sweep's points in SIMD lanes get the bits one simulation gets; a
//! failing Schur factorisation is how a lock is detected.
//!
//! The state carries, besides q and q', the work integrals that the energy
//! balance needs (motor, applied torques, friction) and the total energy
//! exchanged, integrated by the same Runge-Kutta stages as the motion so
//! the balance is checked to the integrator's own accuracy rather than to a
//! quadrature's.
//!
//! Drift control is a parameter ([`Stabilisation`]): none, Baumgarte (the
//! paper's stiff values are [`Stabilisation::paper`]) or projection of
//! positions and velocities onto the constraint manifold after every step,
//! mass-weighted so the velocity correction changes the kinetic energy least.
//!
//! The parameters as a job states them and as the mechanism takes them are
//! in `config`, the tangent dynamics of the Lyapunov exponents in
//! `tangent`, and the lanes that integrate several mechanisms at once in
//! `lanes`: each reads the mechanism's private solve, so they are child
//! modules of this one rather than separate models.

use super::{ModelError, finite, non_negative, positive};
use crate::integrate::{OdeSystem, SystemError};
use kernel::{Consts, Ldl3, SCHUR_FLOOR};
use std::f64::consts::PI;

mod config;
mod lanes;
mod tangent;

pub use config::{FiveBarConfig, FiveBarParams, ParameterInfo, Stabilisation};
pub use lanes::FiveBarLanes;

/// Converts a crank speed from revolutions per minute to rad/s.
pub fn rpm_to_rad_per_s(rpm: f64) -> f64 {
    rpm * 2.0 * PI / 60.0
}

/// Indices into the five-bar state vector.
pub mod state {
    /// Crank angle (rad).
    pub const TH1: usize = 0;
    /// Link 2 angle (rad).
    pub const TH2: usize = 1;
    /// Link 3 angle (rad).
    pub const TH3: usize = 2;
    /// Slider position (m).
    pub const X4: usize = 3;
    /// Angular rates (rad/s) and slider velocity (m/s) follow at +4.
    pub const W1: usize = 4;
    pub const W2: usize = 5;
    pub const W3: usize = 6;
    pub const V4: usize = 7;
    /// Work done by the motor, integral of tau th1' dt (J).
    pub const W_MOTOR: usize = 8;
    /// Work done by the applied torques Mr2, Mr3 (J).
    pub const W_TORQUES: usize = 9;
    /// Work done by friction, slider and joints (J, never positive).
    pub const W_FRICTION: usize = 10;
    /// Energy exchanged: integral of |P_motor| + |P_torques| + |P_friction|
    /// (J), the scale against which the energy residual is judged.
    pub const E_EXCHANGED: usize = 11;
    /// Length of the state vector.
    pub const LEN: usize = 12;
}
/// Accelerations and multipliers at one state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dynamics {
    /// q'' = (th1'', th2'', th3'', x4'').
    pub qdd: [f64; 4],
    /// Lagrange multipliers of (loop x, loop y, drive).
    pub mu: [f64; 3],
    /// Motor torque holding the crank at constant speed, tau = -mu3 (N m).
    pub motor_torque: f64,
    /// Power of the applied torques Mr2, Mr3 (W).
    pub torque_power: f64,
    /// Power of friction (W, never positive).
    pub friction_power: f64,
}

/// The mechanism, built from checked parameters, ready to integrate.
#[derive(Debug, Clone, PartialEq)]
pub struct FiveBar {
    params: FiveBarParams,
    /// Crank speed (rad/s).
    omega: f64,
    m11: f64,
    m22: f64,
    m33: f64,
    a12: f64,
    a13: f64,
    a23: f64,
    /// 2 alpha and beta^2 of the Baumgarte term (0 when not in use).
    two_alpha: f64,
    beta_sq: f64,
    /// The same constants as the lane-generic equations take them.
    kernel: Consts<f64>,
}

/// Sines and cosines of one state's angles.
type Trig = kernel::Trig<f64>;

impl FiveBar {
    /// Checks the parameters and precomputes the constant mass terms.
    ///
    /// Geometry: the loop closes for every crank angle only if
    /// l1 <= l2 + l3, and the constraint Jacobian loses rank only when links
    /// 2 and 3 are both vertical, which some crank angle reaches exactly when
    /// l1 >= |l2 - l3|. Both are rejected, so a valid mechanism never locks.
    pub fn new(params: FiveBarParams) -> Result<Self, ModelError> {
        let p = params;
        positive("l1", p.l1)?;
        positive("l2", p.l2)?;
        positive("l3", p.l3)?;
        positive("m1", p.m1)?;
        positive("m2", p.m2)?;
        positive("m3", p.m3)?;
        positive("m4", p.m4)?;
        positive("j1", p.j1)?;
        positive("j2", p.j2)?;
        positive("j3", p.j3)?;
        positive("omega_rpm", p.omega_rpm)?;
        finite("torque2", p.torque2)?;
        finite("torque3", p.torque3)?;
        non_negative("slider_viscous", p.slider_viscous)?;
        non_negative("slider_coulomb", p.slider_coulomb)?;
        positive("coulomb_velocity", p.coulomb_velocity)?;
        non_negative("joint_viscous", p.joint_viscous)?;
        if p.l1 > p.l2 + p.l3 {
            return Err(ModelError::LoopCannotClose {
                l1: p.l1,
                l2: p.l2,
                l3: p.l3,
            });
        }
        let gap = (p.l2 - p.l3).abs();
        if p.l1 >= gap {
            return Err(ModelError::LoopCanLock {
                l1: p.l1,
                l2: p.l2,
                l3: p.l3,
                gap,
            });
        }
        let (two_alpha, beta_sq) = match p.stabilisation {
            Stabilisation::Baumgarte { alpha, beta } => {
                non_negative("alpha", alpha)?;
                non_negative("beta", beta)?;
                (2.0 * alpha, beta * beta)
            }
            Stabilisation::None | Stabilisation::Projection => (0.0, 0.0),
        };
        let kernel = Consts {
            l1: p.l1,
            l2: p.l2,
            l3: p.l3,
            m4: p.m4,
            omega: rpm_to_rad_per_s(p.omega_rpm),
            m11: p.m1 * p.l1 * p.l1 / 4.0 + p.j1 + (p.m2 + p.m3) * p.l1 * p.l1,
            m22: p.m2 * p.l2 * p.l2 / 4.0 + p.j2 + p.m3 * p.l2 * p.l2,
            m33: p.m3 * p.l3 * p.l3 / 4.0 + p.j3,
            a12: (p.m2 / 2.0 + p.m3) * p.l1 * p.l2,
            a13: (p.m3 / 2.0) * p.l1 * p.l3,
            a23: (p.m3 / 2.0) * p.l2 * p.l3,
            two_alpha,
            beta_sq,
            baumgarte: if matches!(p.stabilisation, Stabilisation::Baumgarte { .. }) {
                1.0
            } else {
                0.0
            },
            torque2: p.torque2,
            torque3: p.torque3,
            slider_viscous: p.slider_viscous,
            slider_coulomb: p.slider_coulomb,
            coulomb_velocity: p.coulomb_velocity,
            joint_viscous: p.joint_viscous,
        };
        Ok(FiveBar {
            params,
            omega: kernel.omega,
            m11: kernel.m11,
            m22: kernel.m22,
            m33: kernel.m33,
            a12: kernel.a12,
            a13: kernel.a13,
            a23: kernel.a23,
            two_alpha,
            beta_sq,
            kernel,
        })
    }

    /// The parameters it was built from.
    pub fn params(&self) -> &FiveBarParams {
        &self.params
    }

    /// Crank speed (rad/s).
    pub fn omega(&self) -> f64 {
        self.omega
    }

    /// One crank revolution (s).
    pub fn crank_period(&self) -> f64 {
        2.0 * PI / self.omega
    }

    /// The paper's initial state (Fig. 6): all links along the x-axis, crank
    /// at full speed, th3' = -l1 w / l3 so that Phi' = 0; work integrals 0.
    pub fn initial_state(&self) -> [f64; state::LEN] {
        let p = &self.params;
        let mut y = [0.0; state::LEN];
        y[state::X4] = p.l1 + p.l2 + p.l3;
        y[state::W1] = self.omega;
        y[state::W3] = -p.l1 * self.omega / p.l3;
        y
    }

    /// The symmetric 3 x 3 angular block of the mass matrix M(q) (the slider
    /// entry M44 = m4 is decoupled).
    fn angular_mass(&self, trig: &Trig) -> [[f64; 3]; 3] {
        self.kernel.angular_mass(trig)
    }

    /// The full 4 x 4 mass matrix M(q), row-major.
    pub fn mass_matrix(&self, q: &[f64; 4]) -> [[f64; 4]; 4] {
        let trig = Trig::new(q);
        let a = self.angular_mass(&trig);
        let mut m = [[0.0; 4]; 4];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = a[i][j];
            }
        }
        m[3][3] = self.params.m4;
        m
    }

    /// The velocity terms h(q, q') (Coriolis and centripetal).
    pub fn velocity_terms(&self, q: &[f64; 4], qd: &[f64; 4]) -> [f64; 4] {
        self.velocity_terms_trig(&Trig::new(q), qd)
    }

    /// Kinetic energy T = q'^T M q' / 2 (J).
    pub fn kinetic_energy(&self, y: &[f64; state::LEN]) -> f64 {
        self.kinetic_energy_trig(&Trig::of(y), y)
    }

    fn kinetic_energy_trig(&self, trig: &Trig, y: &[f64]) -> f64 {
        let a = self.angular_mass(trig);
        let w = [y[state::W1], y[state::W2], y[state::W3]];
        let v4 = y[state::V4];
        let aw = |i: usize| a[i][0] * w[0] + a[i][1] * w[1] + a[i][2] * w[2];
        let w_aw = w[0] * aw(0) + w[1] * aw(1) + w[2] * aw(2);
        0.5 * (w_aw + self.params.m4 * v4 * v4)
    }

    /// Constraint residuals Phi(q, t): loop x (m), loop y (m), drive (rad).
    pub fn constraints(&self, t: f64, y: &[f64]) -> [f64; 3] {
        self.constraints_trig(&Trig::of(y), t, y)
    }

    fn constraints_trig(&self, trig: &Trig, t: f64, y: &[f64]) -> [f64; 3] {
        let p = &self.params;
        [
            p.l1 * trig.s1 + p.l2 * trig.s2 + p.l3 * trig.s3,
            p.l1 * trig.c1 + p.l2 * trig.c2 + p.l3 * trig.c3 - y[state::X4],
            y[state::TH1] - self.omega * t,
        ]
    }

    /// Constraint velocity residuals Phi' = Phi_q q' + Phi_t.
    pub fn constraint_rates(&self, y: &[f64]) -> [f64; 3] {
        self.constraint_rates_trig(&Trig::of(y), y)
    }

    fn constraint_rates_trig(&self, trig: &Trig, y: &[f64]) -> [f64; 3] {
        let g = self.jacobian(trig);
        let qd = [y[4], y[5], y[6], y[7]];
        let mut r = [0.0; 3];
        for (i, row) in g.iter().enumerate() {
            r[i] = row.iter().zip(&qd).map(|(a, b)| a * b).sum();
        }
        r[2] -= self.omega;
        r
    }

    /// Constraint residuals, their rates and the kinetic energy at once,
    /// from one evaluation of the sines and cosines: the per-step check of
    /// drift and energy balance, which runs after every accepted step.
    /// (Written once over the lane type: sweeps in lanes check four
    /// states at once, [`FiveBarLanes::checks`].)
    pub fn checks(&self, t: f64, y: &[f64; state::LEN]) -> ([f64; 3], [f64; 3], f64) {
        self.kernel.checks(t, y)
    }

    /// Phi_q, the 3 x 4 constraint Jacobian.
    fn jacobian(&self, t: &Trig) -> [[f64; 4]; 3] {
        self.kernel.jacobian(t)
    }

    /// M^-1 Phi_q^T (4 x 3, column c = M^-1 times row c of Phi_q), the
    /// factor of M's angular block and the Schur complement
    /// Phi_q M^-1 Phi_q^T.
    fn reduced(&self, mass: &[[f64; 3]; 3], g: &[[f64; 4]; 3]) -> Result<Reduced, SystemError> {
        let r = self.kernel.reduced(mass, g);
        if r.ok == 0 {
            return Err(SystemError::SingularConstraints);
        }
        Ok((r.chol, r.minv_gt, r.schur))
    }

    /// Solves the Lagrange equations of the first kind at (t, y).
    pub fn dynamics(&self, t: f64, y: &[f64; state::LEN]) -> Result<Dynamics, SystemError> {
        Ok(self.solve(t, y)?.dynamics)
    }

    /// The dynamics at (t, y) with the factorisations that produced them,
    /// which the tangent dynamics reuse.
    fn solve(&self, t: f64, y: &[f64; state::LEN]) -> Result<Solved, SystemError> {
        let (solved, ok) = self.kernel.solve(t, y);
        if ok == 0 {
            return Err(SystemError::SingularConstraints);
        }
        Ok(Solved {
            dynamics: Dynamics {
                qdd: solved.qdd,
                mu: solved.mu,
                motor_torque: -solved.mu[2],
                torque_power: solved.torque_power,
                friction_power: solved.friction_power,
            },
            trig: solved.trig,
            g: solved.g,
            chol: solved.chol,
            minv_gt: solved.minv_gt,
            schur_chol: solved.schur_chol,
        })
    }

    /// The right-hand side from solved dynamics (shared by `rhs` and the
    /// tangent dynamics, so both give the same bits).
    fn fill_rhs(y: &[f64; state::LEN], d: &Dynamics, dydt: &mut [f64; state::LEN]) {
        dydt[..4].copy_from_slice(&y[4..8]);
        dydt[4..8].copy_from_slice(&d.qdd);
        let motor_power = d.motor_torque * y[state::W1];
        dydt[state::W_MOTOR] = motor_power;
        dydt[state::W_TORQUES] = d.torque_power;
        dydt[state::W_FRICTION] = d.friction_power;
        dydt[state::E_EXCHANGED] =
            motor_power.abs() + d.torque_power.abs() + d.friction_power.abs();
    }

    /// The linearised accelerations: for a tangent (dq, dv) at a state with
    /// solved dynamics, d(q'') from differentiating both rows of the
    /// saddle-point system,
    ///
    /// ```text
    /// M dq'' + Phi_q^T dmu = dQ - dh - (dM) q'' - (dPhi_q)^T mu
    /// Phi_q dq''           = dgamma - (dPhi_q) q'' - 2 alpha dPhi' - beta^2 dPhi
    /// ```
    ///
    /// solved with the factorisations of the state's own solve (docs/model.md,
    /// "Chaos indicators", derives it).
    fn tangent_accelerations(
        &self,
        solved: &Solved,
        y: &[f64; state::LEN],
        dq: &[f64],
        dv: &[f64],
    ) -> [f64; 4] {
        let p = &self.params;
        let t = &solved.trig;
        let g = &solved.g;
        let a = solved.dynamics.qdd;
        let mu = solved.dynamics.mu;
        let (w1, w2, w3, v4) = (y[state::W1], y[state::W2], y[state::W3], y[state::V4]);
        let (d12, d13, d23) = (dq[0] - dq[1], dq[0] - dq[2], dq[1] - dq[2]);
        // (dM) q'': only the couplings M12, M13, M23 depend on q.
        let dm12 = -self.a12 * t.s12 * d12;
        let dm13 = -self.a13 * t.s13 * d13;
        let dm23 = -self.a23 * t.s23 * d23;
        let dma = [
            dm12 * a[1] + dm13 * a[2],
            dm12 * a[0] + dm23 * a[2],
            dm13 * a[0] + dm23 * a[1],
        ];
        // dh, from h1 = a12 s12 w2^2 + a13 s13 w3^2 and its two siblings.
        let dh = [
            self.a12 * (t.c12 * d12 * w2 * w2 + 2.0 * t.s12 * w2 * dv[1])
                + self.a13 * (t.c13 * d13 * w3 * w3 + 2.0 * t.s13 * w3 * dv[2]),
            -self.a12 * (t.c12 * d12 * w1 * w1 + 2.0 * t.s12 * w1 * dv[0])
                + self.a23 * (t.c23 * d23 * w3 * w3 + 2.0 * t.s23 * w3 * dv[2]),
            -self.a13 * (t.c13 * d13 * w1 * w1 + 2.0 * t.s13 * w1 * dv[0])
                - self.a23 * (t.c23 * d23 * w2 * w2 + 2.0 * t.s23 * w2 * dv[1]),
        ];
        // dQ: the friction forces are linear in the rates except the
        // smoothed Coulomb term F tanh(v / v_c).
        let c = p.joint_viscous;
        let (rel_b, rel_c) = (dv[1] - dv[0], dv[2] - dv[1]);
        let sech = 1.0 / (v4 / p.coulomb_velocity).cosh();
        let d_slider =
            -(p.slider_viscous + p.slider_coulomb * sech * sech / p.coulomb_velocity) * dv[3];
        let dfriction = [
            -c * dv[0] + c * rel_b,
            -c * rel_b + c * rel_c,
            -c * rel_c - c * dv[2],
            d_slider,
        ];
        // dPhi_q: rows 1 and 2 of Phi_q depend on the angles, row 3 does not.
        let (ls1, ls2, ls3) = (p.l1 * t.s1, p.l2 * t.s2, p.l3 * t.s3);
        let (lc1, lc2, lc3) = (p.l1 * t.c1, p.l2 * t.c2, p.l3 * t.c3);
        let dg0 = [-ls1 * dq[0], -ls2 * dq[1], -ls3 * dq[2], 0.0];
        let dg1 = [-lc1 * dq[0], -lc2 * dq[1], -lc3 * dq[2], 0.0];
        let mut r1 = [0.0; 4];
        for j in 0..4 {
            let coupling = if j < 3 { dma[j] + dh[j] } else { 0.0 };
            r1[j] = dfriction[j] - coupling - (dg0[j] * mu[0] + dg1[j] * mu[1]);
        }
        let dot = |row: &[f64; 4], v: &[f64]| -> f64 { (0..4).map(|j| row[j] * v[j]).sum() };
        let (w1s, w2s, w3s) = (w1 * w1, w2 * w2, w3 * w3);
        let dgamma = [
            lc1 * dq[0] * w1s
                + lc2 * dq[1] * w2s
                + lc3 * dq[2] * w3s
                + 2.0 * (ls1 * w1 * dv[0] + ls2 * w2 * dv[1] + ls3 * w3 * dv[2]),
            -ls1 * dq[0] * w1s - ls2 * dq[1] * w2s - ls3 * dq[2] * w3s
                + 2.0 * (lc1 * w1 * dv[0] + lc2 * w2 * dv[1] + lc3 * w3 * dv[2]),
        ];
        let mut r2 = [dgamma[0] - dot(&dg0, &a), dgamma[1] - dot(&dg1, &a), 0.0];
        if self.two_alpha != 0.0 || self.beta_sq != 0.0 {
            let qd = [w1, w2, w3, v4];
            let dg = [dg0, dg1, [0.0; 4]];
            for i in 0..3 {
                let d_rate = dot(&dg[i], &qd) + dot(&g[i], dv);
                let d_phi = dot(&g[i], dq);
                r2[i] -= self.two_alpha * d_rate + self.beta_sq * d_phi;
            }
        }
        let u_ang = solved.chol.solve([r1[0], r1[1], r1[2]]);
        let u = [u_ang[0], u_ang[1], u_ang[2], r1[3] / p.m4];
        let mut b = [0.0; 3];
        for i in 0..3 {
            b[i] = dot(&g[i], &u) - r2[i];
        }
        let dmu = solved.schur_chol.solve(b);
        let mut out = [0.0; 4];
        for j in 0..4 {
            out[j] = u[j] - (0..3).map(|c| solved.minv_gt[c][j] * dmu[c]).sum::<f64>();
        }
        out
    }

    /// The direction of the constraint manifold at fixed time: the null
    /// vector of Phi_q, (0, l3 cos th3, -l2 cos th2, l2 l3 sin(th3 - th2)).
    /// It vanishes only where links 2 and 3 are both vertical, which
    /// [`FiveBar::new`] rules out.
    fn constraint_direction(&self, t: &Trig) -> [f64; 4] {
        let p = &self.params;
        [0.0, p.l3 * t.c3, -p.l2 * t.c2, -p.l2 * p.l3 * t.s23]
    }

    /// A basis (b1, b2) of the tangent space of the constraint manifold at
    /// y: b1 moves along the manifold's direction t_q with the velocity
    /// change that keeps Phi' = 0 (the mass-weighted least one), b2 changes
    /// only the rate along t_q. 8 components each.
    fn tangent_basis(&self, y: &[f64; state::LEN]) -> Result<[[f64; 8]; 2], SystemError> {
        let trig = Trig::of(y);
        let g = self.jacobian(&trig);
        let (_, minv_gt, schur) = self.reduced(&self.angular_mass(&trig), &g)?;
        let schur_chol = checked_cholesky(&schur)?;
        let tq = self.constraint_direction(&trig);
        let mut b1 = [0.0; 8];
        b1[..4].copy_from_slice(&tq);
        self.project_rates(&trig, &g, &minv_gt, &schur_chol, y, &mut b1);
        let mut b2 = [0.0; 8];
        b2[4..].copy_from_slice(&tq);
        Ok([b1, b2])
    }

    /// Makes the rate part dv of a tangent (dq, dv), whose dq already
    /// satisfies Phi_q dq = 0, satisfy the differentiated velocity
    /// constraint Phi_q dv + (dPhi_q) q' = 0, changing dv least in the
    /// mass-weighted sense.
    fn project_rates(
        &self,
        trig: &Trig,
        g: &[[f64; 4]; 3],
        minv_gt: &[[f64; 4]; 3],
        schur_chol: &Ldl3<f64>,
        y: &[f64; state::LEN],
        tangent: &mut [f64],
    ) {
        let p = &self.params;
        let (dq, dv) = tangent.split_at_mut(4);
        let qd = [y[state::W1], y[state::W2], y[state::W3], y[state::V4]];
        let dg0 = [
            -p.l1 * trig.s1 * dq[0],
            -p.l2 * trig.s2 * dq[1],
            -p.l3 * trig.s3 * dq[2],
            0.0,
        ];
        let dg1 = [
            -p.l1 * trig.c1 * dq[0],
            -p.l2 * trig.c2 * dq[1],
            -p.l3 * trig.c3 * dq[2],
            0.0,
        ];
        let dot = |row: &[f64; 4], v: &[f64]| -> f64 { (0..4).map(|j| row[j] * v[j]).sum() };
        let residual = [
            dot(&g[0], dv) + dot(&dg0, &qd),
            dot(&g[1], dv) + dot(&dg1, &qd),
            dot(&g[2], dv),
        ];
        let lambda = schur_chol.solve(residual);
        for j in 0..4 {
            dv[j] -= (0..3).map(|c| minv_gt[c][j] * lambda[c]).sum::<f64>();
        }
    }

    /// The symplectic area Omega(u, v) = dq_u . dp_v - dq_v . dp_u of two
    /// tangents, with dp = M dv + (dM dq) q' the change of the momenta
    /// p = M q'. On the tangent space of the constraint manifold it is the
    /// canonical area of the one-degree-of-freedom motion, which the
    /// frictionless flow preserves.
    fn symplectic_area(&self, y: &[f64; state::LEN], u: &[f64], v: &[f64]) -> f64 {
        let trig = Trig::of(y);
        let mass = self.mass_matrix(&[y[0], y[1], y[2], y[3]]);
        let qd = [y[state::W1], y[state::W2], y[state::W3], y[state::V4]];
        let momentum_change = |t: &[f64]| -> [f64; 4] {
            let (dq, dv) = (&t[..4], &t[4..]);
            let dm12 = -self.a12 * trig.s12 * (dq[0] - dq[1]);
            let dm13 = -self.a13 * trig.s13 * (dq[0] - dq[2]);
            let dm23 = -self.a23 * trig.s23 * (dq[1] - dq[2]);
            let mut dp = [0.0; 4];
            for i in 0..4 {
                dp[i] = (0..4).map(|j| mass[i][j] * dv[j]).sum();
            }
            dp[0] += dm12 * qd[1] + dm13 * qd[2];
            dp[1] += dm12 * qd[0] + dm23 * qd[2];
            dp[2] += dm13 * qd[0] + dm23 * qd[1];
            dp
        };
        let (pu, pv) = (momentum_change(u), momentum_change(v));
        (0..4).map(|i| u[i] * pv[i] - v[i] * pu[i]).sum()
    }

    fn velocity_terms_trig(&self, t: &Trig, qd: &[f64; 4]) -> [f64; 4] {
        self.kernel.velocity_terms(t, qd)
    }

    /// Observable names of the v1 contract.
    pub const OBSERVABLES: &'static [&'static str] = &[
        "t",
        "theta1",
        "theta2",
        "theta3",
        "theta1_dot",
        "theta2_dot",
        "theta3_dot",
        "x4",
        "x4_dm",
        "x4_dot",
        "torque",
        "energy",
    ];

    /// Whether an observable needs the multipliers (a dynamics solve).
    pub fn observable_needs_dynamics(name: &str) -> bool {
        name == "torque"
    }

    /// The named observable; `dynamics` must be supplied for `torque`.
    pub fn observable(
        &self,
        name: &str,
        t: f64,
        y: &[f64; state::LEN],
        dynamics: Option<&Dynamics>,
    ) -> Option<f64> {
        Some(match name {
            "t" => t,
            "theta1" => y[state::TH1],
            "theta2" => y[state::TH2],
            "theta3" => y[state::TH3],
            "theta1_dot" => y[state::W1],
            "theta2_dot" => y[state::W2],
            "theta3_dot" => y[state::W3],
            "x4" => y[state::X4],
            "x4_dm" => 10.0 * y[state::X4],
            "x4_dot" => y[state::V4],
            "torque" => dynamics?.motor_torque,
            "energy" => self.kinetic_energy(y),
            _ => return None,
        })
    }

    /// Mass-weighted Newton projection of positions onto Phi = 0, then the
    /// linear projection of velocities onto Phi' = 0 (written once over the
    /// lane type, [`project`]).
    fn project_state(&self, t: f64, y: &mut [f64; state::LEN]) -> Result<(), SystemError> {
        let outcome = self.kernel.project(t, y);
        if outcome.singular != 0 {
            return Err(SystemError::SingularConstraints);
        }
        if outcome.failed != 0 {
            return Err(SystemError::ProjectionFailed {
                residual: outcome.residual,
            });
        }
        if outcome.singular_velocity != 0 {
            return Err(SystemError::SingularConstraints);
        }
        Ok(())
    }
}

/// The factor of M's angular block, M^-1 Phi_q^T, and the Schur
/// complement Phi_q M^-1 Phi_q^T (lower triangle).
type Reduced = (Ldl3<f64>, [[f64; 4]; 3], [[f64; 3]; 3]);

/// One solve of the equations of motion and the factorisations behind it.
#[derive(Debug, Clone)]
struct Solved {
    dynamics: Dynamics,
    trig: Trig,
    g: [[f64; 4]; 3],
    chol: Ldl3<f64>,
    minv_gt: [[f64; 4]; 3],
    schur_chol: Ldl3<f64>,
}

/// The factored Schur complement, refusing a numerically singular one: a
/// pivot below 1e-12 of the largest diagonal entry means the constraint
/// Jacobian has (nearly) lost rank, i.e. a locking position.
fn checked_cholesky(schur: &[[f64; 3]; 3]) -> Result<Ldl3<f64>, SystemError> {
    match Ldl3::factor(schur, SCHUR_FLOOR) {
        (factor, 1) => Ok(factor),
        _ => Err(SystemError::SingularConstraints),
    }
}

impl Trig {
    /// Of the angles at the head of a state vector.
    #[inline]
    fn of(y: &[f64]) -> Self {
        Self::new(&[y[0], y[1], y[2], y[3]])
    }
}

impl OdeSystem<{ state::LEN }> for FiveBar {
    #[inline]
    fn rhs(
        &self,
        t: f64,
        y: &[f64; state::LEN],
        dydt: &mut [f64; state::LEN],
    ) -> Result<(), SystemError> {
        match self.kernel.rhs(t, y, dydt) {
            0 => Err(SystemError::SingularConstraints),
            _ => Ok(()),
        }
    }

    fn project(&self, t: f64, y: &mut [f64; state::LEN]) -> Result<bool, SystemError> {
        match self.params.stabilisation {
            Stabilisation::Projection => {
                self.project_state(t, y)?;
                Ok(true)
            }
            Stabilisation::None | Stabilisation::Baumgarte { .. } => Ok(false),
        }
    }

    /// The absolute-power integral is not smooth (|P| has kinks where P
    /// changes sign) and only scales the energy residual: keep it out of
    /// error control.
    fn error_controlled(&self) -> usize {
        state::E_EXCHANGED
    }
}

pub(crate) mod kernel;
mod project;
#[cfg(test)]
mod tests;
