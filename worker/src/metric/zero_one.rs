//! The Gottwald-Melbourne 0-1 test for chaos, correlation method
//! (Gottwald and Melbourne, SIAM J. Appl. Dyn. Syst. 8, 2009; the
//! reference code is Matthews' `z1test.m`, which this follows term by
//! term).
//!
//! For a series phi_1..phi_N and a frequency c, the translation variables
//! p_c(n) + i q_c(n) = z(n) = sum_{j <= n} phi_j e^{i j c} walk like a
//! Brownian motion when phi is chaotic and stay bounded when it is regular.
//! Their mean square displacement
//! M_c(n) = mean over j = 1..N-n of |z(j + n) - z(j)|^2, for
//! n = 1..n_cut = round(N / 10), minus its oscillatory part
//! V_osc = (mean phi)^2 (1 - cos n c) / (1 - cos c) is the regularised
//! displacement D_c(n); K_c is the correlation coefficient of D_c(n) with
//! n, and K the median of K_c over c drawn uniformly in (pi/5, 4 pi/5) (a
//! seeded ChaCha8 stream, so K is reproducible). K is near 1 for chaotic
//! and near 0 for regular motion.
//!
//! The sums over j are autocorrelations: sum_j z(j + n) conj z(j) for all
//! n at once from one FFT pair of the zero-padded walk (a radix-2 FFT of
//! our own, size the next power of two of N + n_cut, so lags up to n_cut
//! never wrap), the squared terms from prefix sums. That makes a test
//! O(c_count N log N) instead of O(c_count N^2 / 10), and is checked
//! against the direct sums. A D_c whose spread is below 1e-10 of the
//! displacement itself (a constant series, where M_c equals V_osc up to
//! round-off) counts as K_c = 0: no growth is regular, and correlating
//! round-off would give any number at all.
//!
//! The test assumes the samples are not oversampled: a flow sampled at
//! every integration step moves little between samples, its walk looks
//! regular for small n, and K falls towards 0 even for chaos (Gottwald and
//! Melbourne's own caveat). Sample a flow at its Poincare section or at a
//! time step comparable to its correlation time.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// The fewest samples the test accepts: n_cut = N / 10 must leave at
/// least 10 lags to correlate.
pub const MIN_SAMPLES: usize = 100;

/// What the test found.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ZeroOne {
    /// The median of K_c: near 1 for chaos, near 0 for regular motion.
    #[serde(rename = "K")]
    pub k: f64,
    /// Samples N of the series tested.
    pub samples: usize,
    /// Lags n_cut = round(N / 10).
    pub lags: usize,
    /// How many frequencies c were drawn.
    pub c_count: usize,
}

/// `count` frequencies uniform in (pi/5, 4 pi/5) from `seed`.
pub fn frequencies(count: usize, seed: u64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..count)
        .map(|_| PI / 5.0 + rng.random::<f64>() * 3.0 * PI / 5.0)
        .collect()
}

/// The 0-1 test of `series` at the frequencies `c`. Needs at least
/// [`MIN_SAMPLES`] samples (checked by the caller; fewer gives K = 0).
pub fn zero_one_test(series: &[f64], c: &[f64]) -> ZeroOne {
    let n = series.len();
    let lags = (n as f64 / 10.0).round() as usize;
    let mut k_values: Vec<f64> = if lags < 2 {
        vec![0.0; c.len()]
    } else {
        let fft = Fft::new((n + lags).next_power_of_two());
        let mean = series.iter().sum::<f64>() / n as f64;
        let mut scratch = Workspace::new(fft.size, n);
        c.iter()
            .map(|&c| k_of(series, c, mean, lags, &fft, &mut scratch))
            .collect()
    };
    k_values.sort_by(f64::total_cmp);
    let k = match k_values.len() {
        0 => 0.0,
        m if m % 2 == 1 => k_values[m / 2],
        m => 0.5 * (k_values[m / 2 - 1] + k_values[m / 2]),
    };
    ZeroOne {
        k,
        samples: n,
        lags,
        c_count: c.len(),
    }
}

/// Buffers reused across frequencies.
struct Workspace {
    re: Vec<f64>,
    im: Vec<f64>,
    /// prefix[j] = sum of |z|^2 over the first j steps of the walk.
    prefix: Vec<f64>,
    displacement: Vec<f64>,
}

impl Workspace {
    fn new(size: usize, n: usize) -> Self {
        Workspace {
            re: vec![0.0; size],
            im: vec![0.0; size],
            prefix: vec![0.0; n + 1],
            displacement: Vec::new(),
        }
    }
}

fn k_of(series: &[f64], c: f64, mean: f64, lags: usize, fft: &Fft, w: &mut Workspace) -> f64 {
    let n = series.len();
    w.re.fill(0.0);
    w.im.fill(0.0);
    let (mut p, mut q) = (0.0, 0.0);
    // e^{i j c} by rotation, resynchronised with sin_cos every 256 samples:
    // the rotation's error grows by ~1e-16 a step, so it stays below 3e-14,
    // at a tenth of the cost of a sin_cos per sample.
    let (step_sin, step_cos) = c.sin_cos();
    let (mut s, mut co) = (step_sin, step_cos);
    for (j, &phi) in series.iter().enumerate() {
        // Matthews' indices run from 1: phi_j e^{i j c}.
        if j % 256 == 0 {
            (s, co) = ((j + 1) as f64 * c).sin_cos();
        }
        p += phi * co;
        q += phi * s;
        w.re[j] = p;
        w.im[j] = q;
        w.prefix[j + 1] = w.prefix[j] + p * p + q * q;
        (s, co) = (s * step_cos + co * step_sin, co * step_cos - s * step_sin);
    }
    // sum_j z(j + n) conj z(j) = inverse FFT of |FFT z|^2 at lag n.
    fft.transform(&mut w.re, &mut w.im, false);
    for (a, b) in w.re.iter_mut().zip(w.im.iter_mut()) {
        *a = *a * *a + *b * *b;
        *b = 0.0;
    }
    fft.transform(&mut w.re, &mut w.im, true);
    let scale = 1.0 / fft.size as f64;
    let oscillation = mean * mean / (1.0 - c.cos());
    w.displacement.clear();
    let mut largest: f64 = 0.0;
    for lag in 1..=lags {
        let terms = n - lag;
        let ahead = w.prefix[n] - w.prefix[lag];
        let behind = w.prefix[terms];
        let cross = w.re[lag] * scale;
        let m = (ahead + behind - 2.0 * cross) / terms as f64;
        largest = largest.max(m.abs());
        w.displacement
            .push(m - oscillation * (1.0 - (lag as f64 * c).cos()));
    }
    correlation_with_index(&w.displacement, largest)
}

/// The correlation coefficient of d_1..d_m with 1..m; 0 when the spread
/// of d is below 1e-10 of `scale` (round-off, not growth).
fn correlation_with_index(d: &[f64], scale: f64) -> f64 {
    let m = d.len() as f64;
    let mean_x = (m + 1.0) / 2.0;
    let mean_d = d.iter().sum::<f64>() / m;
    let (mut sxd, mut sxx, mut sdd) = (0.0, 0.0, 0.0);
    for (i, v) in d.iter().enumerate() {
        let x = (i + 1) as f64 - mean_x;
        let y = v - mean_d;
        sxd += x * y;
        sxx += x * x;
        sdd += y * y;
    }
    let noise = 1e-10 * scale;
    if !(sdd > 0.0) || !(sxx > 0.0) || (sdd / m).sqrt() <= noise {
        return 0.0;
    }
    (sxd / (sxx * sdd).sqrt()).clamp(-1.0, 1.0)
}

/// An iterative radix-2 complex FFT with precomputed twiddles, stored
/// level by level so that every butterfly pass reads its factors in order
/// (the pass over blocks of `len` uses e^{-2 pi i k / len}, k < len / 2, at
/// offset len / 2 - 1), and the bit-reversal permutation as a list of swaps.
struct Fft {
    size: usize,
    cos: Vec<f64>,
    sin: Vec<f64>,
    swaps: Vec<(usize, usize)>,
}

impl Fft {
    fn new(size: usize) -> Self {
        debug_assert!(size.is_power_of_two());
        let (mut cos, mut sin) = (Vec::with_capacity(size), Vec::with_capacity(size));
        let mut len = 2;
        while len <= size {
            for k in 0..len / 2 {
                let (s, c) = (-2.0 * PI * k as f64 / len as f64).sin_cos();
                cos.push(c);
                sin.push(s);
            }
            len *= 2;
        }
        let bits = size.trailing_zeros();
        let swaps = if bits == 0 {
            Vec::new()
        } else {
            (0..size)
                .map(|i| (i, i.reverse_bits() >> (usize::BITS - bits)))
                .filter(|(i, j)| j > i)
                .collect()
        };
        Fft {
            size,
            cos,
            sin,
            swaps,
        }
    }

    /// In place; the inverse is unscaled (divide by `size`).
    fn transform(&self, re: &mut [f64], im: &mut [f64], inverse: bool) {
        let n = self.size;
        let (re, im) = (&mut re[..n], &mut im[..n]);
        for &(i, j) in &self.swaps {
            re.swap(i, j);
            im.swap(i, j);
        }
        // Blocks of 2: the twiddle is 1.
        for (r, i) in re.chunks_exact_mut(2).zip(im.chunks_exact_mut(2)) {
            let (tr, ti) = (r[1], i[1]);
            r[1] = r[0] - tr;
            i[1] = i[0] - ti;
            r[0] += tr;
            i[0] += ti;
        }
        let sign = if inverse { -1.0 } else { 1.0 };
        let mut len = 4;
        while len <= n {
            let half = len / 2;
            let cos = &self.cos[half - 1..len - 1];
            let sin = &self.sin[half - 1..len - 1];
            for (re_block, im_block) in re.chunks_exact_mut(len).zip(im.chunks_exact_mut(len)) {
                let (a_re, b_re) = re_block.split_at_mut(half);
                let (a_im, b_im) = im_block.split_at_mut(half);
                let (b_re, b_im) = (&mut b_re[..half], &mut b_im[..half]);
                for k in 0..half {
                    let (wr, wi) = (cos[k], sign * sin[k]);
                    let tr = wr * b_re[k] - wi * b_im[k];
                    let ti = wr * b_im[k] + wi * b_re[k];
                    b_re[k] = a_re[k] - tr;
                    b_im[k] = a_im[k] - ti;
                    a_re[k] += tr;
                    a_im[k] += ti;
                }
            }
            len *= 2;
        }
    }
}

/// Operations of one test, for the job work model: per frequency, the walk
/// (N sines and cosines) and two FFTs of size L = next power of two of
/// N + n_cut (L log2 L butterflies each).
pub fn operations(samples: usize, c_count: usize) -> u64 {
    let lags = (samples as f64 / 10.0).round() as usize;
    let size = (samples + lags).next_power_of_two() as u64;
    let per_c = samples as u64 + 2 * size * u64::from(size.trailing_zeros().max(1));
    per_c.saturating_mul(c_count as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The definition with its sums written out: O(N n_cut) per c.
    fn direct_k(series: &[f64], c: f64) -> f64 {
        let n = series.len();
        let lags = (n as f64 / 10.0).round() as usize;
        let mean = series.iter().sum::<f64>() / n as f64;
        let (mut p, mut q) = (vec![0.0; n], vec![0.0; n]);
        let (mut sp, mut sq) = (0.0, 0.0);
        for j in 0..n {
            sp += series[j] * ((j + 1) as f64 * c).cos();
            sq += series[j] * ((j + 1) as f64 * c).sin();
            p[j] = sp;
            q[j] = sq;
        }
        let mut scale: f64 = 0.0;
        let d: Vec<f64> = (1..=lags)
            .map(|lag| {
                let m = (0..n - lag)
                    .map(|j| (p[j + lag] - p[j]).powi(2) + (q[j + lag] - q[j]).powi(2))
                    .sum::<f64>()
                    / (n - lag) as f64;
                scale = scale.max(m);
                m - mean * mean * (1.0 - (lag as f64 * c).cos()) / (1.0 - c.cos())
            })
            .collect();
        correlation_with_index(&d, scale)
    }

    fn logistic(r: f64, n: usize) -> Vec<f64> {
        let mut x = 0.1;
        for _ in 0..1000 {
            x = r * x * (1.0 - x);
        }
        (0..n)
            .map(|_| {
                x = r * x * (1.0 - x);
                x
            })
            .collect()
    }

    #[test]
    fn the_fft_sums_equal_the_direct_ones() {
        for (r, n) in [(4.0, 1000), (3.83, 1000), (3.7, 777)] {
            let series = logistic(r, n);
            let mean = series.iter().sum::<f64>() / n as f64;
            let lags = (n as f64 / 10.0).round() as usize;
            let fft = Fft::new((n + lags).next_power_of_two());
            let mut w = Workspace::new(fft.size, n);
            for c in frequencies(5, 3) {
                let fast = k_of(&series, c, mean, lags, &fft, &mut w);
                let slow = direct_k(&series, c);
                assert!(
                    (fast - slow).abs() < 1e-9,
                    "r = {r}, c = {c}: {fast} vs {slow}"
                );
            }
        }
    }

    #[test]
    fn chaos_scores_near_one_and_periodic_motion_near_zero() {
        let c = frequencies(100, 0);
        // Logistic map: fully chaotic at r = 4, period 3 at r = 3.83.
        // Measured K = 0.998 and -0.005 (N = 5000, the convergence study in
        // simulate's tests prints them); Gottwald and Melbourne report K
        // within 0.01 of 1 and 0 for such series.
        let chaotic = zero_one_test(&logistic(4.0, 5000), &c);
        assert!(chaotic.k > 0.95, "{chaotic:?}");
        let periodic = zero_one_test(&logistic(3.83, 5000), &c);
        assert!(periodic.k.abs() < 0.05, "{periodic:?}");
        assert_eq!(chaotic.lags, 500);
        // A quasi-periodic signal is regular too.
        let quasi: Vec<f64> = (0..5000)
            .map(|j| (j as f64 * 0.3).sin() + (j as f64 * 0.3 * 2f64.sqrt()).cos())
            .collect();
        let k = zero_one_test(&quasi, &c).k;
        assert!(k.abs() < 0.1, "quasi-periodic K = {k}");
        // A constant series has no walk at all.
        assert_eq!(zero_one_test(&[2.5; 200], &c).k, 0.0);
    }

    #[test]
    fn frequencies_are_seeded_and_inside_the_interval() {
        let a = frequencies(100, 7);
        assert_eq!(a, frequencies(100, 7));
        assert_ne!(a, frequencies(100, 8));
        assert!(a.iter().all(|c| (PI / 5.0..4.0 * PI / 5.0).contains(c)));
    }

    #[test]
    fn the_fft_is_a_dft() {
        let n = 16;
        let x: Vec<f64> = (0..n).map(|j| ((j * j) % 7) as f64 - 3.0).collect();
        let fft = Fft::new(n);
        let (mut re, mut im) = (x.clone(), vec![0.0; n]);
        fft.transform(&mut re, &mut im, false);
        for k in 0..n {
            let (mut a, mut b) = (0.0, 0.0);
            for (j, v) in x.iter().enumerate() {
                let (s, c) = (-2.0 * PI * (j * k) as f64 / n as f64).sin_cos();
                a += v * c;
                b += v * s;
            }
            assert!((re[k] - a).abs() < 1e-12 && (im[k] - b).abs() < 1e-12);
        }
        fft.transform(&mut re, &mut im, true);
        for j in 0..n {
            assert!((re[j] / n as f64 - x[j]).abs() < 1e-12 && im[j].abs() < 1e-12);
        }
    }
}
