//! The uniformity metric on arbitrary finite point sets: never a panic,
//! never NaN, L >= 0, and the fast neighbour searches agree with the
//! O(k^2) oracle.
//!
//! The input's first byte picks the dimension (1 to 4), the scale and the
//! resolution; the rest are little-endian f64 coordinates, non-finite ones
//! dropped, at most 512 points.
#![no_main]

use chaoslab_worker::metric::uniformity::{
    AxisScale, MetricError, PointSet, Resolution, UniformityOptions, uniformity,
    uniformity_brute_force,
};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&control, rest)) = data.split_first() else {
        return;
    };
    let dimension = usize::from(control & 3) + 1;
    let scale = if control & 4 == 0 {
        AxisScale::Raw
    } else {
        AxisScale::Unit
    };
    let resolution = match (control >> 3) & 3 {
        0 => Resolution::default(),
        1 => Resolution::Relative(1e-6),
        2 => Resolution::Absolute(1e-3),
        _ => Resolution::Absolute(f64::MIN_POSITIVE),
    };
    let mut coords: Vec<f64> = rest
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
        .filter(|x| x.is_finite())
        .take(512 * dimension)
        .collect();
    coords.truncate(coords.len() / dimension * dimension);
    let Ok(points) = PointSet::new(dimension, coords) else {
        return;
    };
    let options = UniformityOptions { scale, resolution };
    match uniformity(&points, &options) {
        Ok(u) => {
            assert!(u.l.is_finite() && u.l >= 0.0, "L = {}", u.l);
            let oracle =
                uniformity_brute_force(&points, &options).expect("the oracle agrees it is valid");
            let tolerance = 1e-9 * oracle.l.abs().max(u.l.abs()) + 1e-300;
            assert!(
                (u.l - oracle.l).abs() <= tolerance,
                "fast L = {} but the oracle's is {}",
                u.l,
                oracle.l
            );
            assert_eq!(u.coincident, oracle.coincident);
        }
        Err(MetricError::Unrepresentable) => {
            assert_eq!(
                uniformity_brute_force(&points, &options),
                Err(MetricError::Unrepresentable)
            );
        }
        Err(e) => {
            // Otherwise only the documented refusal: fewer than two points.
            assert!(points.len() < 2, "refused {} points: {e}", points.len());
        }
    }
});
