//! The five-bar's tangent dynamics (docs/model.md section 9): the
//! Jacobian-vector products of its equations of motion, the projection of
//! tangent vectors onto the constraint manifold's tangent space, and the
//! metric and volume factor its Lyapunov exponents are measured in.
//!
//! A child of the mechanism's module because the products reuse its
//! private solve (one factorisation serves the state and every tangent);
//! nothing here changes a trajectory.

use super::{FiveBar, Solved, Trig, checked_cholesky, state};
use crate::integrate::variational::{set_vector, vector};
use crate::integrate::{SystemError, TangentSystem};

/// Components of a tangent vector: (dq, dq').
const TANGENT_DIMENSION: usize = 8;

impl TangentSystem<{ state::LEN }> for FiveBar {
    /// q and q'; the work integrals never feed back.
    fn phase_dimension(&self) -> usize {
        TANGENT_DIMENSION
    }

    /// One degree of freedom after the drive: the tangent space of the
    /// constraint manifold is two-dimensional.
    fn exponent_count(&self) -> usize {
        2
    }

    fn tangent_rhs(
        &self,
        t: f64,
        y: &[f64; state::LEN],
        tangents: &[f64],
        out: &mut [f64],
    ) -> Result<(), SystemError> {
        let solved = self.solve(t, y)?;
        self.tangents_from(&solved, y, tangents, out);
        Ok(())
    }

    /// One solve of the equations of motion serves the trajectory and every
    /// tangent: the Jacobian-vector products reuse its factorisations.
    fn rhs_and_tangent(
        &self,
        t: f64,
        y: &[f64; state::LEN],
        dydt: &mut [f64; state::LEN],
        tangents: &[f64],
        out: &mut [f64],
    ) -> Result<(), SystemError> {
        let solved = self.solve(t, y)?;
        Self::fill_rhs(y, &solved.dynamics, dydt);
        self.tangents_from(&solved, y, tangents, out);
        Ok(())
    }

    /// Mass-weighted projection onto the tangent space of the constraint
    /// manifold, the linearisation of the state's own projection: first
    /// dq onto Phi_q dq = 0, then dv onto Phi_q dv + (dPhi_q) q' = 0. Done
    /// whatever the stabilisation, because the exponents are those of the
    /// constrained motion: without it, round-off would feed the neutral
    /// directions off the manifold (Phi' constant, Phi growing linearly)
    /// into the second exponent.
    fn project_tangent(
        &self,
        _t: f64,
        y: &[f64; state::LEN],
        tangents: &mut [f64],
    ) -> Result<bool, SystemError> {
        let trig = Trig::of(y);
        let g = self.jacobian(&trig);
        let (_, minv_gt, schur) = self.reduced(&self.angular_mass(&trig), &g)?;
        let schur_chol = checked_cholesky(&schur)?;
        let k = tangents.len() / TANGENT_DIMENSION;
        for which in 0..k {
            let mut tangent = [0.0; TANGENT_DIMENSION];
            vector(tangents, k, which, &mut tangent);
            let dq = &mut tangent[..4];
            let residual = [
                (0..4).map(|j| g[0][j] * dq[j]).sum(),
                (0..4).map(|j| g[1][j] * dq[j]).sum(),
                (0..4).map(|j| g[2][j] * dq[j]).sum(),
            ];
            let lambda = schur_chol.solve(residual);
            for j in 0..4 {
                dq[j] -= (0..3).map(|c| minv_gt[c][j] * lambda[c]).sum::<f64>();
            }
            self.project_rates(&trig, &g, &minv_gt, &schur_chol, y, &mut tangent);
            set_vector(tangents, k, which, &tangent);
        }
        Ok(true)
    }

    /// b1 and b2 of [`FiveBar::tangent_basis`].
    fn initial_tangents(
        &self,
        _t: f64,
        y: &[f64; state::LEN],
        tangents: &mut [f64],
    ) -> Result<(), SystemError> {
        let basis = self.tangent_basis(y)?;
        let k = tangents.len() / TANGENT_DIMENSION;
        for (j, b) in basis.iter().enumerate().take(k) {
            set_vector(tangents, k, j, b);
        }
        Ok(())
    }

    /// Rates are measured per radian of crank (dq' / w): dimensionally they
    /// then match the angles, and the crank-speed symmetry (a change of
    /// speed only rescales time) maps the metric onto itself, so the
    /// exponents per second scale exactly with the speed.
    fn tangent_weights(&self, weights: &mut [f64]) {
        let per_radian = 1.0 / (self.omega * self.omega);
        for (i, w) in weights.iter_mut().enumerate() {
            *w = if i < 4 { 1.0 } else { per_radian };
        }
    }

    /// ln c = (ln Omega(b1, b2) / w - ln A(b1, b2)) / 2 for the basis of
    /// [`FiveBar::tangent_basis`], A its area in the weighted metric: the
    /// metric scaled by c^2 measures areas in the symplectic area (over w,
    /// so the factor is invariant under the crank-speed symmetry), and
    /// Omega(b1, b2) = t_q . M t_q > 0 never vanishes.
    fn log_volume_factor(&self, _t: f64, y: &[f64; state::LEN]) -> Result<f64, SystemError> {
        let [b1, b2] = self.tangent_basis(y)?;
        let mut weights = [0.0; TANGENT_DIMENSION];
        self.tangent_weights(&mut weights);
        let inner = |u: &[f64; 8], v: &[f64; 8]| -> f64 {
            (0..TANGENT_DIMENSION)
                .map(|i| weights[i] * u[i] * v[i])
                .sum()
        };
        let gram = inner(&b1, &b1) * inner(&b2, &b2) - inner(&b1, &b2).powi(2);
        let omega = self.symplectic_area(y, &b1, &b2) / self.omega;
        Ok(0.5 * (omega.abs().ln() - 0.5 * gram.ln()))
    }
}

impl FiveBar {
    fn tangents_from(
        &self,
        solved: &Solved,
        y: &[f64; state::LEN],
        tangents: &[f64],
        out: &mut [f64],
    ) {
        let k = tangents.len() / TANGENT_DIMENSION;
        for j in 0..k {
            let mut d = [0.0; TANGENT_DIMENSION];
            vector(tangents, k, j, &mut d);
            let (dq, dv) = d.split_at(4);
            let dqdd = self.tangent_accelerations(solved, y, dq, dv);
            let mut o = [0.0; TANGENT_DIMENSION];
            o[..4].copy_from_slice(dv);
            o[4..].copy_from_slice(&dqdd);
            set_vector(out, k, j, &o);
        }
    }
}
