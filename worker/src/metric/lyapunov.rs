//! Lyapunov exponents from tangent vectors (Benettin, Galgani, Giorgilli
//! and Strelcyn 1980; Shimada and Nagashima 1979).
//!
//! k tangent vectors are carried by the linearised dynamics (the tangent
//! map of a map, the variational equations of a flow, both elsewhere);
//! every so often they are re-orthonormalised by a QR factorisation V = Q R
//! (modified Gram-Schmidt, applied twice so that orthogonality holds to
//! round-off however stretched V has become), Q replaces them, and ln R_ii
//! is added to the i-th sum. Over a window of length T the i-th exponent is
//! that sum over T: the growth rate of the i-dimensional volume, less the
//! rates of the i - 1 before it. The sum of the first i logs is exactly the
//! log of the volume growth of the i-parallelepiped, because det Q = +-1:
//! that is why the exponents of the Henon map sum to ln b to round-off.
//!
//! Tangents come component-major, as the integrators carry them
//! (component i of vector j at `i * k + j`), and the QR works on them in
//! place.
//!
//! This module only accumulates; it never sees a model. Two model-given
//! ingredients enter: the weights of the inner product (any fixed metric
//! gives the same limit), and a conformal factor ln c(t, y) by which a
//! constrained model makes the metric's area element its invariant one
//! (see `TangentSystem::log_volume_factor`); the estimates are corrected by
//! (ln c(now) - ln c(start)) / T, which telescopes over the
//! re-orthonormalisations. A vector that collapses to zero (a map with a
//! zero derivative on the orbit, whose exponent is minus infinity) is
//! counted with ln of the smallest normal double and replaced by a fresh
//! orthogonal unit vector, and the result says so: the exponent stays a
//! finite number, never NaN.

use serde::{Deserialize, Serialize};

/// The log counted when a tangent vector collapses: ln f64::MIN_POSITIVE.
pub const COLLAPSE_LOG: f64 = -708.396_418_532_264_1;

/// Running estimates kept for a convergence plot, at most this many.
pub const MAX_RECORDS: usize = 200;

/// Why the accumulation stopped.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LyapunovError {
    #[error(
        "a tangent vector overflowed between two re-orthonormalisations (norm {norm:e}): renormalise more often"
    )]
    Overflow { norm: f64 },
    #[error("the averaging window holds no step after the transient")]
    EmptyWindow,
    #[error("{asked} exponents asked for, more than the phase space has dimensions")]
    TooManyExponents { asked: usize },
}

/// The running estimates over the window, for a plot: `exponents[i]` is the
/// estimate of every exponent at time (or iterate) `t[i]`, counted from the
/// start of the run.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Convergence {
    pub t: Vec<f64>,
    pub exponents: Vec<Vec<f64>>,
}

/// What a Lyapunov run found.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LyapunovEstimate {
    /// The k largest exponents, largest first (in the order the tangents
    /// were orthonormalised, which sorts them in the limit).
    pub exponents: Vec<f64>,
    /// Length of the averaging window actually covered (time units of the
    /// model, or iterations).
    pub averaged_over: f64,
    /// Re-orthonormalisations inside the window.
    pub renormalisations: u64,
    /// A tangent vector collapsed to zero at least once: the true exponent
    /// is minus infinity and the reported one counts each collapse as
    /// ln f64::MIN_POSITIVE.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub collapsed: bool,
    /// The running estimates (left out of sweep points, to keep grids
    /// small).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub convergence: Option<Convergence>,
}

/// The accumulation of one Lyapunov run.
#[derive(Debug, Clone)]
pub struct Spectrum {
    vectors: usize,
    dimension: usize,
    weights: Vec<f64>,
    sums: Vec<f64>,
    /// (time, ln c) at the start of the window.
    start: Option<(f64, f64)>,
    /// Expected window length, for spacing the records.
    duration: f64,
    records: Convergence,
    renormalisations: u64,
    collapsed: bool,
    /// ln R_ii of the last QR (kept to spare an allocation per QR).
    logs: Vec<f64>,
}

impl Spectrum {
    /// `vectors` tangents of `dimension` components, orthonormalised in
    /// the inner product with `weights`; records spaced over a window of
    /// about `duration`.
    pub fn new(vectors: usize, dimension: usize, weights: Vec<f64>, duration: f64) -> Self {
        Spectrum {
            vectors,
            dimension,
            weights,
            sums: vec![0.0; vectors],
            start: None,
            duration,
            records: Convergence::default(),
            renormalisations: 0,
            collapsed: false,
            logs: vec![0.0; vectors],
        }
    }

    /// Whether the averaging window has begun.
    pub fn started(&self) -> bool {
        self.start.is_some()
    }

    /// QR of the (component-major) tangents in place: they become Q, and
    /// `logs[i]` ln R_ii. The shapes the models have are spelled out, so
    /// that each gets a copy of [`qr`] with its sizes known and its loops
    /// unrolled (this runs every `renormalise_every` steps).
    fn orthonormalise_into(
        &mut self,
        tangents: &mut [f64],
        logs: &mut [f64],
    ) -> Result<(), LyapunovError> {
        let w = &self.weights;
        let c = &mut self.collapsed;
        match (self.vectors, self.dimension) {
            (1, 1) => qr(1, 1, w, tangents, logs, c),
            (1, 2) => qr(1, 2, w, tangents, logs, c),
            (2, 2) => qr(2, 2, w, tangents, logs, c),
            (1, 3) => qr(1, 3, w, tangents, logs, c),
            (2, 3) => qr(2, 3, w, tangents, logs, c),
            (3, 3) => qr(3, 3, w, tangents, logs, c),
            (1, 8) => qr(1, 8, w, tangents, logs, c),
            (2, 8) => qr(2, 8, w, tangents, logs, c),
            (k, d) => qr(k, d, w, tangents, logs, c),
        }
    }

    /// Orthonormalises without counting (the starting vectors, and the
    /// transient, where growth must be tamed but not averaged).
    pub fn orthonormalise(&mut self, tangents: &mut [f64]) -> Result<(), LyapunovError> {
        let mut logs = std::mem::take(&mut self.logs);
        let outcome = self.orthonormalise_into(tangents, &mut logs);
        self.logs = logs;
        outcome
    }

    /// Starts the averaging window at `t`, where ln c = `log_factor`:
    /// orthonormalises and forgets all growth so far.
    pub fn begin(
        &mut self,
        t: f64,
        log_factor: f64,
        tangents: &mut [f64],
    ) -> Result<(), LyapunovError> {
        self.orthonormalise(tangents)?;
        self.start = Some((t, log_factor));
        self.sums.fill(0.0);
        self.renormalisations = 0;
        self.records = Convergence::default();
        self.collapsed = false;
        Ok(())
    }

    /// Re-orthonormalises; inside the window the logs are counted.
    pub fn renormalise(&mut self, tangents: &mut [f64]) -> Result<(), LyapunovError> {
        self.orthonormalise(tangents)?;
        if self.start.is_some() {
            for (s, l) in self.sums.iter_mut().zip(&self.logs) {
                *s += l;
            }
            self.renormalisations += 1;
        }
        Ok(())
    }

    fn estimates(&self, t: f64, log_factor: f64) -> Option<Vec<f64>> {
        let (t0, c0) = self.start?;
        let span = t - t0;
        (span > 0.0).then(|| {
            self.sums
                .iter()
                .map(|s| (s + log_factor - c0) / span)
                .collect()
        })
    }

    /// Whether a running estimate is due at `t` (records are spaced evenly
    /// over the window, at most [`MAX_RECORDS`]).
    pub fn record_due(&self, t: f64) -> bool {
        match self.start {
            Some((t0, _)) => {
                let next = (self.records.t.len() + 1) as f64 * self.duration / MAX_RECORDS as f64;
                self.records.t.len() < MAX_RECORDS - 1 && t - t0 >= next
            }
            None => false,
        }
    }

    /// Keeps the running estimate at `t` (after a renormalisation there).
    pub fn record(&mut self, t: f64, log_factor: f64) {
        if let Some(estimates) = self.estimates(t, log_factor) {
            self.records.t.push(t);
            self.records.exponents.push(estimates);
        }
    }

    /// Ends the window at `t`: counts the growth since the last
    /// re-orthonormalisation and returns the exponents.
    pub fn finish(
        mut self,
        t: f64,
        log_factor: f64,
        tangents: &mut [f64],
    ) -> Result<LyapunovEstimate, LyapunovError> {
        let Some((t0, _)) = self.start else {
            return Err(LyapunovError::EmptyWindow);
        };
        self.renormalise(tangents)?;
        let exponents = self
            .estimates(t, log_factor)
            .ok_or(LyapunovError::EmptyWindow)?;
        self.records.t.push(t);
        self.records.exponents.push(exponents.clone());
        Ok(LyapunovEstimate {
            exponents,
            averaged_over: t - t0,
            renormalisations: self.renormalisations,
            collapsed: self.collapsed,
            convergence: Some(self.records),
        })
    }
}

/// Modified Gram-Schmidt on the `k` vectors of `d` components in
/// `tangents` (component-major), applied twice (the second pass restores
/// orthogonality lost to cancellation when a vector was nearly in the span
/// of those before it), indexing the layout directly.
#[inline(always)]
fn qr(
    k: usize,
    d: usize,
    weights: &[f64],
    tangents: &mut [f64],
    logs: &mut [f64],
    collapsed: &mut bool,
) -> Result<(), LyapunovError> {
    let weights = &weights[..d];
    let t = &mut tangents[..k * d];
    for (i, log) in logs.iter_mut().enumerate().take(k) {
        for _pass in 0..2 {
            for j in 0..i {
                let mut projection = 0.0;
                for (c, w) in weights.iter().enumerate() {
                    projection += w * t[c * k + i] * t[c * k + j];
                }
                for c in 0..d {
                    t[c * k + i] -= projection * t[c * k + j];
                }
            }
        }
        let mut square = 0.0;
        for (c, w) in weights.iter().enumerate() {
            square += w * t[c * k + i] * t[c * k + i];
        }
        let norm = square.sqrt();
        if !norm.is_finite() {
            return Err(LyapunovError::Overflow { norm });
        }
        if norm >= f64::MIN_POSITIVE {
            for c in 0..d {
                t[c * k + i] /= norm;
            }
            *log = norm.ln();
        } else {
            *collapsed = true;
            *log = COLLAPSE_LOG;
            replace_collapsed(weights, t, k, i);
        }
    }
    Ok(())
}

/// Replaces vector `i` of the `k` in `t` (component-major, the vectors
/// before it orthonormal) by a unit vector orthogonal to them, from the
/// first coordinate axis that is not (nearly) in their span.
fn replace_collapsed(weights: &[f64], t: &mut [f64], k: usize, i: usize) {
    let d = weights.len();
    let inner = |t: &[f64], a: usize, b: usize| -> f64 {
        (0..d)
            .map(|c| weights[c] * t[c * k + a] * t[c * k + b])
            .sum()
    };
    for axis in 0..d {
        for c in 0..d {
            t[c * k + i] = if c == axis { 1.0 } else { 0.0 };
        }
        let before = inner(t, i, i).sqrt();
        for _pass in 0..2 {
            for j in 0..i {
                let projection = inner(t, i, j);
                for c in 0..d {
                    t[c * k + i] -= projection * t[c * k + j];
                }
            }
        }
        let norm = inner(t, i, i).sqrt();
        if norm > 0.5 * before {
            for c in 0..d {
                t[c * k + i] /= norm;
            }
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_constant_linear_map_gives_the_logs_of_its_singular_growth() {
        // v <- A v with A = diag(3, 0.5): exponents ln 3 and ln 0.5 exactly,
        // whatever the (generic) starting vectors.
        let mut spectrum = Spectrum::new(2, 2, vec![1.0, 1.0], 100.0);
        // Component-major: (x of both vectors, y of both): v1 = (1, 1),
        // v2 = (1, -0.5).
        let mut v = vec![1.0, 1.0, 1.0, -0.5];
        spectrum.begin(0.0, 0.0, &mut v).expect("begin");
        for n in 1..=100 {
            v[0] *= 3.0;
            v[1] *= 3.0;
            v[2] *= 0.5;
            v[3] *= 0.5;
            if n % 5 == 0 && n < 100 {
                spectrum.renormalise(&mut v).expect("renormalise");
            }
        }
        let e = spectrum.finish(100.0, 0.0, &mut v).expect("finish");
        // The first vector starts 45 degrees off the stretching axis: its
        // norm lags by ln sqrt 2 for ever, 3.5e-3 over T = 100.
        assert!((e.exponents[0] - 3f64.ln()).abs() < 3.6e-3, "{e:?}");
        // The sum is the log-determinant exactly (det Q = +-1).
        let sum = e.exponents[0] + e.exponents[1];
        assert!((sum - 1.5f64.ln()).abs() < 1e-14, "{sum}");
        assert_eq!(e.renormalisations, 20);
        assert!(!e.collapsed);
    }

    #[test]
    fn a_collapsing_vector_is_counted_finitely_and_flagged() {
        let mut spectrum = Spectrum::new(1, 1, vec![1.0], 10.0);
        let mut v = vec![1.0];
        spectrum.begin(0.0, 0.0, &mut v).expect("begin");
        v[0] = 0.0;
        spectrum.renormalise(&mut v).expect("renormalise");
        assert_eq!(v, [1.0], "replaced by a unit vector");
        let e = spectrum.finish(10.0, 0.0, &mut v).expect("finish");
        assert!(e.collapsed);
        assert!(e.exponents[0].is_finite());
        assert!((e.exponents[0] - COLLAPSE_LOG / 10.0).abs() < 1e-12);
        assert_eq!(COLLAPSE_LOG, f64::MIN_POSITIVE.ln());
    }

    #[test]
    fn an_overflowing_vector_is_an_error_and_the_window_must_exist() {
        let mut spectrum = Spectrum::new(1, 1, vec![1.0], 10.0);
        let mut v = vec![f64::INFINITY];
        assert!(matches!(
            spectrum.renormalise(&mut v),
            Err(LyapunovError::Overflow { .. })
        ));
        let spectrum = Spectrum::new(1, 1, vec![1.0], 10.0);
        assert_eq!(
            spectrum.finish(1.0, 0.0, &mut [1.0]),
            Err(LyapunovError::EmptyWindow)
        );
    }
}
