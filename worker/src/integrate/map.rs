//! Maps: the systems that advance in discrete time, x_{n+1} = F(x_n), the
//! counterpart of [`super::OdeSystem`] for flows.
//!
//! A map needs no solver (an iteration is the step), but it is advanced,
//! sampled and given tangent vectors by the same simulation layer as a
//! flow, so its traits sit beside the flows' in the solver layer, below
//! the models that implement them: [`IteratedMap`] is the map and its
//! tangent map, [`LaneMap`] the same iteration written once over
//! [`Real`] for several maps in SIMD lanes (as
//! [`super::lanes::LaneModel`] is for flows).

use crate::lanes::Real;

/// A map x_{n+1} = F(x_n) of N variables, with its tangent map.
pub trait IteratedMap<const N: usize> {
    /// x_0.
    fn initial_state(&self) -> [f64; N];
    /// F(x).
    fn iterate_state(&self, x: &[f64; N]) -> [f64; N];
    /// DF(x) v, the Jacobian-vector product that carries a tangent vector
    /// from x_n to x_{n+1}.
    fn tangent_map(&self, x: &[f64; N], v: &[f64; N]) -> [f64; N];
}

/// A map whose iteration is written once over [`Real`], reading its
/// coefficients from a record of `L`s (as [`super::lanes::LaneModel`]
/// for flows): its scalar [`IteratedMap::iterate_state`] is
/// [`LaneMap::iterate_real`] at `f64`, so a sweep's maps iterated in lanes
/// give each lane the scalar bits.
pub trait LaneMap<const N: usize>: IteratedMap<N> + Clone {
    /// The coefficients the iteration reads.
    type Coefficients<L: Real>: Copy + std::fmt::Debug;

    /// The coefficients of `maps`, lane i from `maps[i]` (`maps.len()` is
    /// `L::WIDTH`).
    fn coefficients<L: Real>(maps: &[&Self]) -> Self::Coefficients<L>;

    /// F(x) lane by lane.
    fn iterate_real<L: Real>(coefficients: &Self::Coefficients<L>, x: &[L; N]) -> [L; N];

    /// The named observable at iterate n (NaN for an unknown name): what
    /// a simulation samples.
    fn observe(&self, name: &str, n: u64, x: &[f64; N]) -> f64;
}
