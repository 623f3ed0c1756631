//! All nearest neighbours on a line.
//!
//! In one dimension the nearest neighbour of a point is one of the two
//! points next to it in sorted order, so a single radix sort of the
//! coordinates answers every query with no search structure at all.
//! Distances are formed exactly as the brute-force oracle forms them
//! (`(a - b)^2`), so both give bit-identical results.

use super::Nearest;
use super::radix;

/// Squared distance from every point of `xs` to its nearest neighbour, in
/// sorted order. `xs` has at least two points.
pub(super) fn nearest_squared(xs: &[f64]) -> Nearest {
    let mut keyed: Vec<(u64, u32)> = xs
        .iter()
        .enumerate()
        .map(|(i, &x)| (radix::order_key(x), i as u32))
        .collect();
    radix::sort_keyed(&mut keyed);
    let sorted: Vec<f64> = keyed.iter().map(|&(_, i)| xs[i as usize]).collect();
    let gap = |m: usize| {
        let d = sorted[m + 1] - sorted[m];
        d * d
    };
    let last = sorted.len() - 1;
    let squared = (0..sorted.len())
        .map(|m| match m {
            0 => gap(0),
            _ if m == last => gap(last - 1),
            _ => gap(m - 1).min(gap(m)),
        })
        .collect();
    Nearest {
        squared,
        order: Some(keyed.into_iter().map(|(_, i)| i).collect()),
    }
}
