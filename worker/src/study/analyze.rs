//! The analyze job: L of measured data, so a lab's phase portrait is scored
//! exactly like a simulation's.
//!
//! Either the points are given, or a displacement series x(t) is, and the
//! velocity is estimated from it. The estimator is a local polynomial
//! least-squares fit (a Savitzky-Golay filter generalised to uneven time
//! stamps): around each sample, a polynomial of degree 2 (by default) is
//! fitted to the `window` nearest samples in time order, in the samples'
//! own time stamps, and its derivative is taken at the sample's time. Lab
//! data have uneven stamps (a grating ruler read by a polling loop) and
//! noise: a finite difference amplifies noise by 1/dt and assumes even
//! spacing, whereas the fit uses the true stamps and averages the noise
//! over the window, while a quadratic keeps the estimate unbiased where the
//! motion curves. Near the ends the window is shifted inwards so that it
//! keeps its size.
//!
//! The points and series are the one part of a spec that runs to tens of
//! megabytes, so they are read from the body's text into flat buffers,
//! with the point limit checked as they are read (see `wire`).
//!
//! The series-based chaos indicators (the 0-1 test, permutation entropy)
//! apply to measured data too: they read the displacement `x` or the
//! estimated velocity `x_dot` of a series, or a column of the points by
//! its index (`"0"`, `"1"`, ...), in the order given. Lyapunov exponents
//! need the equations of motion and are refused here. Their work is
//! checked against `--max-job-steps` before the job is queued.

use super::error::{SpecError, deserialize_slice, join};
use super::indicators::{self, IndicatorPlan, IndicatorResults, IndicatorsWire};
use super::job::{JobError, JobKind, RunContext};
use super::limits::Limits;
use super::simulate::Portrait;
use super::wire::{read_numbers, read_points};
use super::work;
use crate::metric::uniformity::{
    AxisScale, PointSet, Resolution, Uniformity, UniformityOptions, uniformity,
};
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};
use serde_json::value::RawValue;

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(rename = "Series")]
struct SeriesWire<'a> {
    #[serde(borrow)]
    #[schemars(with = "Vec<f64>")]
    t: &'a RawValue,
    #[serde(borrow)]
    #[schemars(with = "Vec<f64>")]
    x: &'a RawValue,
}

#[derive(Debug, Clone, Default, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(rename = "VelocitySpec")]
struct VelocityWire {
    window: Option<usize>,
    degree: Option<usize>,
}

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(rename = "AnalyzeSpec", transform = super::schema_parts::analyze_kind)]
pub(crate) struct AnalyzeWire<'a> {
    #[serde(default, rename = "kind")]
    #[schemars(skip)]
    _kind: Option<serde::de::IgnoredAny>,
    #[serde(borrow)]
    #[schemars(with = "Option<Vec<Vec<f64>>>")]
    points: Option<&'a RawValue>,
    #[serde(borrow)]
    series: Option<SeriesWire<'a>>,
    velocity: Option<VelocityWire>,
    scale: Option<AxisScale>,
    resolution: Option<f64>,
    indicators: Option<IndicatorsWire>,
}

/// The velocity estimators there are (one, so far).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum VelocityMethod {
    /// A least-squares polynomial over a centred window, differentiated.
    LocalPolynomial,
}

/// How velocities are estimated from a displacement series.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct VelocityEstimator {
    pub method: VelocityMethod,
    /// Samples per local fit (odd).
    pub window: usize,
    /// Degree of the local polynomial.
    pub degree: usize,
}

/// What is scored.
#[derive(Debug, Clone, PartialEq)]
pub enum AnalyzeInput {
    /// Checked as the metric takes them when the spec is read, so that the
    /// run borrows them rather than copying a set of a million points.
    Points(PointSet),
    Series {
        t: Vec<f64>,
        x: Vec<f64>,
        estimator: VelocityEstimator,
    },
}

/// A checked analysis.
#[derive(Debug, Clone, PartialEq)]
pub struct AnalyzePlan {
    pub input: AnalyzeInput,
    pub options: UniformityOptions,
    pub indicators: Option<IndicatorPlan>,
}

/// The estimated velocity series.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct VelocityOut {
    pub estimator: VelocityEstimator,
    pub values: Vec<f64>,
}

/// The result of an analyze job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct AnalyzeResult {
    #[schemars(schema_with = "super::schema_parts::analyze_result_kind")]
    pub kind: JobKind,
    pub uniformity: Uniformity,
    /// For a series: the (x, v) portrait that was scored.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub portrait: Option<Portrait>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub velocity: Option<VelocityOut>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub indicators: Option<IndicatorResults>,
}

pub(super) fn parse(json: &[u8], limits: &Limits) -> Result<AnalyzePlan, SpecError> {
    let wire: AnalyzeWire<'_> = deserialize_slice(json, "")?;
    let resolution = match wire.resolution {
        None => Resolution::default(),
        Some(r) if r.is_finite() && r > 0.0 => Resolution::Absolute(r),
        Some(_) => {
            return Err(SpecError::new(
                "/resolution",
                "must be a positive finite number",
            ));
        }
    };
    let options = UniformityOptions {
        scale: wire.scale.unwrap_or(AxisScale::Raw),
        resolution,
    };
    let input = match (wire.points, wire.series) {
        (Some(points), None) => {
            if wire.velocity.is_some() {
                return Err(SpecError::new(
                    "/velocity",
                    "applies to a `series`, not to `points`",
                ));
            }
            let points = read_points(
                points,
                "/points",
                limits.max_analyze_points,
                "points per analysis (--max-analyze-points)",
            )?;
            if points.len() < 2 {
                return Err(SpecError::new("/points", "needs at least 2 points"));
            }
            AnalyzeInput::Points(
                PointSet::new(points.dim, points.coords)
                    .map_err(|e| SpecError::new("/points", e.to_string()))?,
            )
        }
        (None, Some(series)) => series_input(series, wire.velocity, limits)?,
        _ => {
            return Err(SpecError::new(
                "",
                "give exactly one of `points` or `series`",
            ));
        }
    };
    let columns: Vec<String> = match &input {
        AnalyzeInput::Points(set) => (0..set.dimension()).map(|i| i.to_string()).collect(),
        AnalyzeInput::Series { .. } => vec!["x".to_string(), "x_dot".to_string()],
    };
    let names: Vec<&str> = columns.iter().map(String::as_str).collect();
    let samples = match &input {
        AnalyzeInput::Points(set) => set.len(),
        AnalyzeInput::Series { t, .. } => t.len(),
    };
    let indicators = indicators::parse(
        wire.indicators.as_ref(),
        &indicators::Context {
            pointer: "",
            subject: "analyze",
            observables: &names,
            default_observable: names[0],
            samples,
            phase_dimension: None,
            lyapunov_unit: "",
            duration: 0.0,
            fixed_step: None,
        },
    )?;
    work::check_series(
        work::series_steps(samples, indicators.as_ref()),
        samples,
        limits,
        "/indicators",
    )?;
    Ok(AnalyzePlan {
        input,
        options,
        indicators,
    })
}

/// A series to analyse: time stamps that increase strictly, the values
/// beside them, and the velocity estimator's window and degree checked
/// against them.
fn series_input(
    series: SeriesWire<'_>,
    velocity: Option<VelocityWire>,
    limits: &Limits,
) -> Result<AnalyzeInput, SpecError> {
    let samples = "samples per analysis (--max-analyze-points)";
    let t = read_numbers(series.t, "/series/t", limits.max_analyze_points, samples)?;
    let x = read_numbers(series.x, "/series/x", limits.max_analyze_points, samples)?;
    let n = t.len();
    if x.len() != n {
        return Err(SpecError::new(
            "/series/x",
            format!("has {} values, `t` has {n}", x.len()),
        ));
    }
    for i in 1..n {
        if !(t[i] > t[i - 1]) {
            return Err(SpecError::new(
                join("/series/t", i),
                "time stamps must increase strictly",
            ));
        }
    }
    let v = velocity.unwrap_or_default();
    let degree = v.degree.unwrap_or(2);
    if !(1..=4).contains(&degree) {
        return Err(SpecError::new(
            "/velocity/degree",
            "must lie between 1 and 4",
        ));
    }
    let window = v.window.unwrap_or(7);
    if window.is_multiple_of(2) || window <= degree {
        return Err(SpecError::new(
            "/velocity/window",
            "must be odd and larger than the degree",
        ));
    }
    if n < window.max(2) {
        return Err(SpecError::new(
            "/series/t",
            format!(
                "needs at least {} samples for a window of {window}",
                window.max(2)
            ),
        ));
    }
    Ok(AnalyzeInput::Series {
        t,
        x,
        estimator: VelocityEstimator {
            method: VelocityMethod::LocalPolynomial,
            window,
            degree,
        },
    })
}

/// The derivative of x at every t by local polynomial least squares.
pub fn estimate_velocity(t: &[f64], x: &[f64], window: usize, degree: usize) -> Vec<f64> {
    let n = t.len();
    let half = window / 2;
    (0..n)
        .map(|i| {
            let start = i.saturating_sub(half).min(n - window);
            let t0 = t[i];
            // Time relative to the sample and scaled by the window's span
            // keeps the normal equations well conditioned.
            let span = (t[start + window - 1] - t[start]).max(f64::MIN_POSITIVE);
            let a = DMatrix::from_fn(window, degree + 1, |r, c| {
                ((t[start + r] - t0) / span).powi(c as i32)
            });
            let b = DVector::from_fn(window, |r, _| x[start + r]);
            // Least squares through the SVD: robust to clustered stamps.
            match a.svd(true, true).solve(&b, 1e-12) {
                Ok(coef) => coef[1] / span,
                Err(_) => 0.0,
            }
        })
        .collect()
}

pub(super) fn run(plan: &AnalyzePlan, context: &RunContext<'_>) -> Result<AnalyzeResult, JobError> {
    let failed = |e: crate::metric::uniformity::MetricError| JobError::Failed {
        reason: e.to_string(),
    };
    let result = match &plan.input {
        AnalyzeInput::Points(set) => {
            let (dim, coords) = (set.dimension(), set.coords());
            AnalyzeResult {
                kind: JobKind::Analyze,
                uniformity: uniformity(set, &plan.options).map_err(failed)?,
                portrait: None,
                velocity: None,
                indicators: plan.indicators.as_ref().map(|i| {
                    let column = |name: &str| -> Option<Vec<f64>> {
                        let c: usize = name.parse().ok()?;
                        Some(coords.iter().skip(c).step_by(dim).copied().collect())
                    };
                    let read: Vec<(&str, Vec<f64>)> = i
                        .series_observables()
                        .into_iter()
                        .filter_map(|name| Some((name, column(name)?)))
                        .collect();
                    indicators::evaluate(i, None, |name| {
                        read.iter()
                            .find(|(n, _)| *n == name)
                            .map(|(_, v)| v.as_slice())
                    })
                }),
            }
        }
        AnalyzeInput::Series { t, x, estimator } => {
            let v = estimate_velocity(t, x, estimator.window, estimator.degree);
            let coords: Vec<f64> = x.iter().zip(&v).flat_map(|(a, b)| [*a, *b]).collect();
            let set = PointSet::new(2, coords).map_err(failed)?;
            AnalyzeResult {
                kind: JobKind::Analyze,
                uniformity: uniformity(&set, &plan.options).map_err(failed)?,
                portrait: Some(Portrait {
                    axes: vec!["x".into(), "x_dot".into()],
                    units: vec!["1".into(), "1/s".into()],
                    points: x.iter().zip(&v).map(|(a, b)| vec![*a, *b]).collect(),
                }),
                indicators: plan.indicators.as_ref().map(|i| {
                    indicators::evaluate(i, None, |name| match name {
                        "x" => Some(x.as_slice()),
                        "x_dot" => Some(v.as_slice()),
                        _ => None,
                    })
                }),
                velocity: Some(VelocityOut {
                    estimator: *estimator,
                    values: v,
                }),
            }
        }
    };
    context.progress.report(1, 1);
    Ok(result)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn velocity_of_a_sine_with_uneven_stamps_and_noise() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut t = vec![0.0];
        for _ in 1..2000 {
            let last = *t.last().expect("non-empty");
            t.push(last + 0.004 + 0.004 * rng.random::<f64>());
        }
        let clean: Vec<f64> = t.iter().map(|s| (2.0 * s).sin()).collect();
        // Exact data: the quadratic fit's error is O(h^2) relative.
        let v = estimate_velocity(&t, &clean, 7, 2);
        let worst = t[10..1990]
            .iter()
            .zip(&v[10..1990])
            .map(|(s, e)| (e - 2.0 * (2.0 * s).cos()).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-3, "exact data: {worst}");
        // Noise of 1e-4 on a unit signal: a central difference over ~6 ms
        // would err by ~1e-4 / 6e-3 ~ 2e-2; a 21-sample fit averages it down.
        let noisy: Vec<f64> = clean
            .iter()
            .map(|x| x + 1e-4 * (rng.random::<f64>() - 0.5) * 3.46)
            .collect();
        let v = estimate_velocity(&t, &noisy, 21, 2);
        let rms = (t[20..1980]
            .iter()
            .zip(&v[20..1980])
            .map(|(s, e)| (e - 2.0 * (2.0 * s).cos()).powi(2))
            .sum::<f64>()
            / 1960.0)
            .sqrt();
        assert!(rms < 3e-3, "noisy data: rms error {rms}");
    }
}
