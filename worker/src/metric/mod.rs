//! Chaos indicators: the uniformity L of a point set (the paper's), and
//! the established ones researchers check it against: Lyapunov exponents
//! (from tangent vectors the simulation carries), the Gottwald-Melbourne
//! 0-1 test and Bandt-Pompe permutation entropy (from a sampled series).

pub mod lyapunov;
pub mod permutation_entropy;
pub mod point_file;
pub mod uniformity;
pub mod zero_one;
