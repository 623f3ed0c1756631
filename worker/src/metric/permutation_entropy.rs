//! Permutation entropy (Bandt and Pompe, Phys. Rev. Lett. 88, 2002).
//!
//! Every window (x_t, x_{t+tau}, ..., x_{t+(m-1) tau}) of a series has an
//! ordinal pattern, the ranks of its m values; the Shannon entropy of the
//! patterns' frequencies over all N - (m - 1) tau windows, divided by
//! ln m! (its largest possible value), is 0 for a monotone series and 1
//! when every pattern is equally likely. Equal values are ranked by order
//! of appearance (the earlier one is the smaller), as Bandt and Pompe
//! prescribe, so a constant stretch reads as increasing.
//!
//! Patterns are coded as numbers sum_i rank_i m^i (below 10^10 for the
//! largest order, 10, so they fit in a u64), sorted and counted in runs:
//! memory grows with the series, never with m!, and the sum runs in one
//! fixed order, so the value is reproducible to the bit.

use serde::{Deserialize, Serialize};

/// The orders the estimator accepts: 2 (the smallest with two patterns)
/// to 10 (3.6 million patterns).
pub const ORDERS: std::ops::RangeInclusive<usize> = 2..=10;

/// What the estimate found.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PermutationEntropy {
    /// H / ln(order!), in [0, 1].
    pub value: f64,
    /// Windows counted, N - (order - 1) delay.
    pub patterns: usize,
    /// Different ordinal patterns among them.
    pub distinct: usize,
}

/// order!, the number of possible patterns.
pub fn pattern_count(order: usize) -> usize {
    (1..=order).product()
}

/// Windows of a series of `samples` values (0 if it is too short for one).
pub fn windows(samples: usize, order: usize, delay: usize) -> usize {
    samples.saturating_sub((order - 1).saturating_mul(delay))
}

/// The ordinal pattern of one window: rank of each value, ties by order
/// of appearance, coded in base `order`.
fn pattern_code(series: &[f64], start: usize, order: usize, delay: usize) -> u64 {
    let value = |i: usize| series[start + i * delay];
    let mut code = 0u64;
    let mut place = 1u64;
    for i in 0..order {
        let v = value(i);
        let rank = (0..order)
            .filter(|&j| {
                let w = value(j);
                w < v || (w == v && j < i)
            })
            .count() as u64;
        code += rank * place;
        place *= order as u64;
    }
    code
}

/// The normalised permutation entropy of `series`. The caller checks the
/// order (in [`ORDERS`]), the delay (at least 1) and that the series has
/// at least one window; with none the value is 0.
pub fn permutation_entropy(series: &[f64], order: usize, delay: usize) -> PermutationEntropy {
    let patterns = windows(series.len(), order, delay);
    let mut codes: Vec<u64> = (0..patterns)
        .map(|start| pattern_code(series, start, order, delay))
        .collect();
    codes.sort_unstable();
    let mut entropy = 0.0;
    let mut distinct = 0;
    let total = patterns as f64;
    let mut i = 0;
    while i < codes.len() {
        let run = codes[i..].iter().take_while(|&&c| c == codes[i]).count();
        let p = run as f64 / total;
        entropy -= p * p.ln();
        distinct += 1;
        i += run;
    }
    let normaliser = (2..=order).map(|k| (k as f64).ln()).sum::<f64>();
    PermutationEntropy {
        value: if patterns > 0 {
            (entropy / normaliser).clamp(0.0, 1.0)
        } else {
            0.0
        },
        patterns,
        distinct,
    }
}

/// Operations of one estimate, for the job work model: order^2
/// comparisons per window, then a sort.
pub fn operations(samples: usize, order: usize, delay: usize) -> u64 {
    let w = windows(samples, order, delay) as u64;
    let log = u64::from(usize::BITS - w.max(1).leading_zeros());
    w.saturating_mul((order * order) as u64 + log)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bandt_and_pompes_own_example() {
        // Their paper's series (4, 7, 9, 10, 6, 11, 3). Order 3: the windows
        // (4,7,9) and (7,9,10) rank (0,1,2), (9,10,6) and (6,11,3) rank
        // (1,2,0), (10,6,11) ranks (1,0,2): frequencies 2/5, 2/5, 1/5, which
        // they quote as H(3) = 1.52 bits.
        let series = [4.0, 7.0, 9.0, 10.0, 6.0, 11.0, 3.0];
        let pe = permutation_entropy(&series, 3, 1);
        let h = -2.0 * 0.4 * 0.4f64.ln() - 0.2 * 0.2f64.ln();
        assert!((h / std::f64::consts::LN_2 - 1.5219).abs() < 1e-4, "{h}");
        assert!((pe.value - h / 6f64.ln()).abs() < 1e-15, "{pe:?}");
        assert_eq!((pe.patterns, pe.distinct), (5, 3));
        // Order 2: 4 of the 6 pairs rise, H(2) = 0.918 bits.
        let pe = permutation_entropy(&series, 2, 1);
        let h = -(4.0 / 6.0) * (4.0f64 / 6.0).ln() - (2.0 / 6.0) * (2.0f64 / 6.0).ln();
        assert!((h / std::f64::consts::LN_2 - 0.918).abs() < 1e-3, "{h}");
        assert!((pe.value - h / 2f64.ln()).abs() < 1e-15, "{pe:?}");
    }

    #[test]
    fn ties_are_ranked_by_order_of_appearance() {
        // A constant series reads as increasing: one pattern, entropy 0.
        let flat = permutation_entropy(&[1.0; 20], 4, 1);
        assert_eq!((flat.value, flat.distinct), (0.0, 1));
        // (2, 2, 1): the first 2 ranks below the second, so the pattern is
        // (1, 2, 0), the same as (2, 3, 1); (1, 2, 2) is (0, 1, 2).
        assert_eq!(
            pattern_code(&[2.0, 2.0, 1.0], 0, 3, 1),
            pattern_code(&[2.0, 3.0, 1.0], 0, 3, 1)
        );
        assert_eq!(
            pattern_code(&[1.0, 2.0, 2.0], 0, 3, 1),
            pattern_code(&[1.0, 2.0, 3.0], 0, 3, 1)
        );
        // By hand, order 2 on (1, 1, 0, 0, 1): pairs (1,1) up, (1,0) down,
        // (0,0) up, (0,1) up: 3 ups and 1 down, H = -(3/4) ln(3/4) -
        // (1/4) ln(1/4), over ln 2.
        let pe = permutation_entropy(&[1.0, 1.0, 0.0, 0.0, 1.0], 2, 1);
        let h = -0.75 * 0.75f64.ln() - 0.25 * 0.25f64.ln();
        assert!((pe.value - h / 2f64.ln()).abs() < 1e-15, "{pe:?}");
    }

    #[test]
    fn the_delay_skips_samples() {
        // Order 2, delay 2 on (0, 5, 1, 4, 2, 3): pairs (0,1), (5,4),
        // (1,2), (4,3): two up, two down, entropy 1 exactly.
        let pe = permutation_entropy(&[0.0, 5.0, 1.0, 4.0, 2.0, 3.0], 2, 2);
        assert_eq!(pe.patterns, 4);
        assert!((pe.value - 1.0).abs() < 1e-15, "{pe:?}");
        // Monotone: entropy 0 at any order and delay.
        let ramp: Vec<f64> = (0..50).map(f64::from).collect();
        assert_eq!(permutation_entropy(&ramp, 5, 3).value, 0.0);
    }

    #[test]
    fn white_noise_approaches_one_and_a_sine_stays_low() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let noise: Vec<f64> = (0..100_000).map(|_| rng.random::<f64>()).collect();
        // 120 patterns, 1e5 windows: the plug-in entropy falls short of 1
        // by about (120 - 1) / (2 N ln 120) = 1.2e-4.
        let v = permutation_entropy(&noise, 5, 1).value;
        assert!(v > 0.999 && v <= 1.0, "{v}");
        let sine: Vec<f64> = (0..10_000).map(|j| (0.05 * j as f64).sin()).collect();
        let v = permutation_entropy(&sine, 5, 1).value;
        assert!(v < 0.3, "{v}");
    }

    #[test]
    fn counts_and_windows() {
        assert_eq!(pattern_count(5), 120);
        assert_eq!(pattern_count(10), 3_628_800);
        assert_eq!(windows(10, 3, 2), 6);
        assert_eq!(windows(3, 3, 2), 0);
    }
}
