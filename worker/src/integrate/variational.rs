//! The variational equations: a flow and k tangent vectors, advanced
//! together as one system.
//!
//! Lyapunov exponents measure how tangent vectors grow under the
//! linearised flow, v' = Df(t, y) v. Integrating them with the trajectory by
//! the same Runge-Kutta stages is what makes them exact for the numerical
//! map (the variational equations of a Runge-Kutta step are the same
//! Runge-Kutta step applied to the variational equations), so [`Variational`]
//! simply appends the tangents to the state and is itself an [`OdeSystem`]:
//! RK4 and Dormand-Prince stay generic and never learn that tangents exist.
//!
//! Three decisions are made here:
//!
//! - the tangent vectors come after the state and
//!   [`OdeSystem::error_controlled`] stops before them, so Dormand-Prince's
//!   step control sees only the trajectory: the trajectory, its samples and
//!   L are bit-for-bit those of the run without tangents, and the tangents
//!   are integrated on the steps the trajectory needed (tested against the
//!   exact trace identities in `metric::lyapunov`'s tests);
//! - a model's Jacobian-vector product is its own function beside its
//!   right-hand side ([`TangentSystem::tangent_rhs`]), never fused into the
//!   integrator; a model may share work between the two through
//!   [`TangentSystem::rhs_and_tangent`], which must give the same bits;
//! - constrained models confine the tangents to the tangent space of their
//!   constraint manifold after every accepted step
//!   ([`TangentSystem::project_tangent`]), as the state itself is projected;
//! - the k tangent vectors are stored component-major (component i of
//!   vector j at `i * k + j`), so that a model's Jacobian-vector product
//!   does each operation on all k vectors in its inner loop, which the
//!   compiler vectorises (Lorenz's spectrum step: 15 % fewer instructions
//!   than vector after vector). [`vector`] and [`set_vector`] read and
//!   write one vector.

use super::{OdeSystem, SystemError};

/// A flow whose linearisation is known.
///
/// Tangent vectors have [`phase_dimension`](Self::phase_dimension) = D
/// components: the leading D components of the state span the phase space,
/// and trailing ones (the five-bar's work integrals) are carried along but
/// never feed back into the motion, so their tangents are not needed.
/// k tangent vectors are passed as one slice of k D numbers,
/// component-major: component i of vector j is at `i * k + j`.
pub trait TangentSystem<const N: usize>: OdeSystem<N> {
    /// D, the dimension of the phase space (at most N).
    fn phase_dimension(&self) -> usize {
        N
    }

    /// The dimension of the phase space of the motion itself: D, or less
    /// for a constrained system whose tangents live in the tangent space of
    /// its constraint manifold. The most exponents there are.
    fn exponent_count(&self) -> usize {
        self.phase_dimension()
    }

    /// Jacobian-vector products: for every tangent vector v (D components)
    /// in `tangents`, the matching D components of `out` (same layout)
    /// become D_y f(t, y) v, restricted to the leading D components.
    fn tangent_rhs(
        &self,
        t: f64,
        y: &[f64; N],
        tangents: &[f64],
        out: &mut [f64],
    ) -> Result<(), SystemError>;

    /// The right-hand side and the Jacobian-vector products at once. The
    /// default calls the two; a model may override it to share work, as
    /// long as `dydt` gets exactly the bits [`OdeSystem::rhs`] would give.
    #[inline(always)]
    fn rhs_and_tangent(
        &self,
        t: f64,
        y: &[f64; N],
        dydt: &mut [f64; N],
        tangents: &[f64],
        out: &mut [f64],
    ) -> Result<(), SystemError> {
        self.rhs(t, y, dydt)?;
        self.tangent_rhs(t, y, tangents, out)
    }

    /// Puts the tangent vectors back into the tangent space of the system's
    /// invariant manifold at `y` (after `y` itself was projected). Returns
    /// whether anything changed. The default does nothing.
    fn project_tangent(
        &self,
        _t: f64,
        _y: &[f64; N],
        _tangents: &mut [f64],
    ) -> Result<bool, SystemError> {
        Ok(false)
    }

    /// The starting tangent vectors at (t, y): the first of a basis of the
    /// tangent space. The default is the unit vectors e_1, e_2, ...
    fn initial_tangents(
        &self,
        _t: f64,
        _y: &[f64; N],
        tangents: &mut [f64],
    ) -> Result<(), SystemError> {
        let k = tangents.len() / self.phase_dimension().max(1);
        tangents.fill(0.0);
        for j in 0..k {
            tangents[j * k + j] = 1.0;
        }
        Ok(())
    }

    /// Weights w_i of the inner product sum_i w_i u_i v_i in which the
    /// tangents are orthonormalised (default: all 1, the Euclidean one).
    /// Any fixed weights give the same exponents in the limit; a model
    /// chooses them so that its finite-time estimates respect its
    /// symmetries (the five-bar measures velocities per radian of crank).
    fn tangent_weights(&self, weights: &mut [f64]) {
        weights.fill(1.0);
    }

    /// ln c(t, y) of a conformal factor c that turns the weighted metric
    /// into one whose area element on the tangent space is the flow's own
    /// invariant one (the symplectic area of a Hamiltonian system). The
    /// exponents are corrected by (ln c(end) - ln c(start)) / T, which
    /// changes none of them in the limit but makes their sum the exact
    /// volume growth. The default, 0, is right when the state's own
    /// coordinates are the phase space (Lorenz, Duffing).
    fn log_volume_factor(&self, _t: f64, _y: &[f64; N]) -> Result<f64, SystemError> {
        Ok(0.0)
    }
}

/// A system and k tangent vectors as one system of M = N + k D
/// components: the state first, then the tangents one after another.
#[derive(Debug, Clone, Copy)]
pub struct Variational<'a, S, const N: usize, const M: usize> {
    system: &'a S,
    dimension: usize,
    vectors: usize,
}

impl<'a, S: TangentSystem<N>, const N: usize, const M: usize> Variational<'a, S, N, M> {
    /// Wraps `system`; M - N must be a positive multiple of its phase
    /// dimension D, and k = (M - N) / D at most its exponent count.
    pub fn new(system: &'a S) -> Result<Self, SystemError> {
        const { assert!(M > N, "the tangent vectors need room after the state") };
        let dimension = system.phase_dimension();
        let invalid = |reason| SystemError::InvalidParameter {
            name: "exponents",
            value: (M - N) as f64,
            reason,
        };
        if dimension == 0 || dimension > N || !(M - N).is_multiple_of(dimension) {
            return Err(invalid("tangent storage is not a whole number of vectors"));
        }
        let vectors = (M - N) / dimension;
        if vectors > system.exponent_count() {
            return Err(invalid(
                "more tangent vectors than the phase space has dimensions",
            ));
        }
        Ok(Variational {
            system,
            dimension,
            vectors,
        })
    }

    /// k, the number of tangent vectors.
    pub fn vectors(&self) -> usize {
        self.vectors
    }

    /// D, the components of each tangent vector.
    pub fn dimension(&self) -> usize {
        self.dimension
    }

    /// The system the tangents belong to.
    pub fn system(&self) -> &'a S {
        self.system
    }

    /// The augmented state: `y` followed by the system's initial tangents.
    pub fn initial_state(&self, t: f64, y: &[f64; N]) -> Result<[f64; M], SystemError> {
        let mut out = [0.0; M];
        let (state, tangents) = split_mut::<N, M>(&mut out);
        *state = *y;
        self.system.initial_tangents(t, y, tangents)?;
        Ok(out)
    }
}

/// Tangent vector `j` of the `k` in `tangents` (component-major) into
/// `out`, whose length is the vectors' dimension.
#[inline]
pub fn vector(tangents: &[f64], k: usize, j: usize, out: &mut [f64]) {
    for (i, x) in out.iter_mut().enumerate() {
        *x = tangents[i * k + j];
    }
}

/// Writes `v` as tangent vector `j` of the `k` in `tangents`.
#[inline]
pub fn set_vector(tangents: &mut [f64], k: usize, j: usize, v: &[f64]) {
    for (i, x) in v.iter().enumerate() {
        tangents[i * k + j] = *x;
    }
}

/// The state part and the tangent part of an augmented state.
#[inline]
pub fn split<const N: usize, const M: usize>(y: &[f64; M]) -> (&[f64; N], &[f64]) {
    const { assert!(M > N) };
    match y.split_first_chunk::<N>() {
        Some(parts) => parts,
        None => unreachable!("M > N is checked at compile time"),
    }
}

/// [`split`] for a mutable augmented state.
#[inline]
pub fn split_mut<const N: usize, const M: usize>(y: &mut [f64; M]) -> (&mut [f64; N], &mut [f64]) {
    const { assert!(M > N) };
    match y.split_first_chunk_mut::<N>() {
        Some(parts) => parts,
        None => unreachable!("M > N is checked at compile time"),
    }
}

impl<S: TangentSystem<N>, const N: usize, const M: usize> OdeSystem<M>
    for Variational<'_, S, N, M>
{
    /// Always inlined into the stages: then the tangent storage has a known
    /// size and a model's loop over its vectors unrolls (measured: a third
    /// of the instructions of a Lorenz spectrum step otherwise).
    #[inline(always)]
    fn rhs(&self, t: f64, y: &[f64; M], dydt: &mut [f64; M]) -> Result<(), SystemError> {
        let (state, tangents) = split::<N, M>(y);
        let (f, out) = split_mut::<N, M>(dydt);
        self.system.rhs_and_tangent(t, state, f, tangents, out)
    }

    fn project(&self, t: f64, y: &mut [f64; M]) -> Result<bool, SystemError> {
        let (state, tangents) = split_mut::<N, M>(y);
        let moved = self.system.project(t, state)?;
        let turned = self.system.project_tangent(t, state, tangents)?;
        Ok(moved || turned)
    }

    /// The trajectory's own error control, which stops before the
    /// tangents: the controller chooses the steps the trajectory needs.
    fn error_controlled(&self) -> usize {
        self.system.error_controlled().min(N)
    }

    /// The trajectory's own components: the tangents never feed back into
    /// it, and their re-orthonormalisation catches an overflow (an
    /// infinite or NaN norm) within `renormalise_every` steps.
    fn divergence_checked(&self) -> usize {
        self.system.divergence_checked().min(N)
    }
}

/// Checks of a model's tangent dynamics against finite differences, shared
/// by the models' tests.
#[cfg(test)]
pub(crate) mod checks {
    use super::*;

    /// The largest relative gap, over the tangent vectors in `tangents`,
    /// between [`TangentSystem::tangent_rhs`] and the central difference
    /// (f(y + eps v) - f(y - eps v)) / (2 eps) on the leading D components;
    /// also asserts that `rhs_and_tangent` gives `rhs`'s bits.
    pub fn tangent_rhs_gap<const N: usize, S: TangentSystem<N>>(
        system: &S,
        t: f64,
        y: &[f64; N],
        tangents: &[f64],
        eps: f64,
    ) -> f64 {
        let d = system.phase_dimension();
        let k = tangents.len() / d;
        let mut jv = vec![0.0; tangents.len()];
        system
            .tangent_rhs(t, y, tangents, &mut jv)
            .expect("tangent rhs");
        let mut f = [0.0; N];
        let mut fused = [0.0; N];
        let mut fused_jv = vec![0.0; tangents.len()];
        system.rhs(t, y, &mut f).expect("rhs");
        system
            .rhs_and_tangent(t, y, &mut fused, tangents, &mut fused_jv)
            .expect("fused");
        assert!(f == fused, "rhs_and_tangent changed the right-hand side");
        assert!(jv == fused_jv, "rhs_and_tangent changed the tangents");
        let mut worst: f64 = 0.0;
        for j in 0..k {
            let (mut v, mut jvj) = (vec![0.0; d], vec![0.0; d]);
            vector(tangents, k, j, &mut v);
            vector(&jv, k, j, &mut jvj);
            let jv = &jvj;
            let (mut plus, mut minus) = (*y, *y);
            for i in 0..d {
                plus[i] += eps * v[i];
                minus[i] -= eps * v[i];
            }
            let (mut fp, mut fm) = ([0.0; N], [0.0; N]);
            system.rhs(t, &plus, &mut fp).expect("rhs +");
            system.rhs(t, &minus, &mut fm).expect("rhs -");
            let fd: Vec<f64> = (0..d).map(|i| (fp[i] - fm[i]) / (2.0 * eps)).collect();
            let scale = fd.iter().chain(jv).fold(0.0_f64, |a, b| a.max(b.abs()));
            for i in 0..d {
                worst = worst.max((jv[i] - fd[i]).abs() / scale.max(f64::MIN_POSITIVE));
            }
        }
        worst
    }
}
