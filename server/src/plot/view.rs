//! Typed views of the result JSON that chaoslab-worker writes.
//!
//! The server stores results as JSON and hands them back as
//! `serde_json::Value`; plotting and CSV export both need the same few
//! fields with their types checked once. So a result is parsed here into
//! read-only views (unknown fields ignored, so a worker that adds fields
//! breaks nothing), with the JSON Pointer of the first wrong field when it
//! does not have the worker's shape. Consistency the types cannot express
//! (grid shape against the L list, a point's index within the grid, series
//! of one length) is checked here too, so the figures and the tables can
//! index without looking twice.

use serde::Deserialize;
use serde_json::Value;
use std::collections::BTreeMap;

/// A result that is not what the worker writes.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("malformed result at `{pointer}`: {message}")]
pub(crate) struct Malformed {
    /// JSON Pointer of the offending field ("" for the whole result).
    pub pointer: String,
    pub message: String,
}

impl Malformed {
    fn new(pointer: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            pointer: pointer.into(),
            message: message.into(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub(crate) struct Uniformity {
    #[serde(rename = "L")]
    pub l: Option<f64>,
    pub points: usize,
    pub dimension: usize,
    pub degenerate: bool,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub(crate) struct Series {
    pub name: String,
    pub unit: String,
    pub values: Vec<f64>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub(crate) struct Portrait {
    pub axes: Vec<String>,
    pub units: Vec<String>,
    pub points: Vec<Vec<f64>>,
}

/// The running estimates of the exponents.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub(crate) struct Convergence {
    pub t: Vec<f64>,
    pub exponents: Vec<Vec<f64>>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub(crate) struct Lyapunov {
    pub exponents: Vec<f64>,
    pub unit: String,
    pub convergence: Option<Convergence>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub(crate) struct ZeroOne {
    #[serde(rename = "K")]
    pub k: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub(crate) struct PermutationEntropy {
    pub value: f64,
}

/// `indicators` of a simulation, a sweep point or an analysis.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub(crate) struct Indicators {
    pub lyapunov: Option<Lyapunov>,
    pub zero_one: Option<ZeroOne>,
    pub permutation_entropy: Option<PermutationEntropy>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub(crate) struct Simulate {
    pub model: String,
    pub uniformity: Uniformity,
    pub series: Vec<Series>,
    pub portrait: Portrait,
    pub indicators: Option<Indicators>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub(crate) struct SweepAxis {
    pub param: String,
    pub unit: String,
    pub values: Vec<f64>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub(crate) struct SweepPoint {
    pub index: Vec<usize>,
    pub params: Vec<f64>,
    pub status: String,
    pub uniformity: Option<Uniformity>,
    /// Kept as JSON: its fields differ between models (energy and
    /// constraint drift exist for the five-bar only).
    pub diagnostics: Option<Value>,
    pub error: Option<String>,
    pub bifurcation: Option<Vec<f64>>,
    pub indicators: Option<Indicators>,
}

/// A sweep's indicators as grids shaped like `L`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub(crate) struct IndicatorGrids {
    /// Each point's exponents, largest first.
    pub lyapunov: Option<Vec<Option<Vec<f64>>>>,
    pub zero_one: Option<Vec<Option<f64>>>,
    pub permutation_entropy: Option<Vec<Option<f64>>>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub(crate) struct Bifurcation {
    pub observable: String,
    pub unit: String,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub(crate) struct Sweep {
    pub model: String,
    pub axes: Vec<SweepAxis>,
    pub shape: Vec<usize>,
    /// Row-major, the first axis slowest; `None` for a failed point.
    #[serde(rename = "L")]
    pub l: Vec<Option<f64>>,
    pub failed: usize,
    /// Sorted here by flat index, so `points[i]` is grid cell `i`.
    pub points: Vec<SweepPoint>,
    pub bifurcation: Option<Bifurcation>,
    pub indicators: Option<IndicatorGrids>,
}

impl Sweep {
    /// The unit of the Lyapunov exponents, from the first point that has
    /// them.
    pub fn exponent_unit(&self) -> String {
        self.points
            .iter()
            .find_map(|p| Some(p.indicators.as_ref()?.lyapunov.as_ref()?.unit.clone()))
            .unwrap_or_else(|| "1".to_string())
    }

    /// Row-major strides: `flat = sum(index[k] * strides[k])`.
    pub fn strides(&self) -> Vec<usize> {
        let mut strides = vec![1; self.shape.len()];
        for k in (0..self.shape.len().saturating_sub(1)).rev() {
            strides[k] = strides[k + 1] * self.shape[k + 1];
        }
        strides
    }

    /// The grid index of a flat point number.
    pub fn unflatten(&self, flat: usize) -> Vec<usize> {
        self.strides()
            .iter()
            .zip(&self.shape)
            .map(|(stride, size)| (flat / stride) % size)
            .collect()
    }

    pub fn flatten(&self, index: &[usize]) -> usize {
        index.iter().zip(self.strides()).map(|(i, s)| i * s).sum()
    }

    pub fn succeeded(&self, flat: usize) -> bool {
        self.points[flat].status == "succeeded"
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub(crate) struct Bound {
    pub param: String,
    pub unit: String,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub(crate) struct Best {
    pub params: BTreeMap<String, f64>,
    #[serde(rename = "L")]
    pub l: Option<f64>,
    pub iteration: usize,
    pub particle: usize,
    pub portrait: Portrait,
    /// The objective's value, when it is not L.
    pub value: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub(crate) struct Generation {
    pub iteration: usize,
    pub best: Option<f64>,
    pub mean: Option<f64>,
    pub failed: usize,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub(crate) struct Evaluation {
    pub iteration: usize,
    pub particle: usize,
    pub params: Vec<f64>,
    #[serde(rename = "L")]
    pub l: Option<f64>,
    /// The objective's value, when it is not L.
    pub value: Option<f64>,
    pub error: Option<String>,
}

/// What a swarm optimised, when it is not L.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub(crate) struct Objective {
    pub indicator: String,
    pub unit: String,
}

impl Objective {
    /// The objective's name on an axis: "largest Lyapunov exponent (1/s)".
    pub fn label(objective: Option<&Objective>) -> String {
        match objective {
            None => "uniformity L".to_string(),
            Some(o) => {
                let name = match o.indicator.as_str() {
                    "lyapunov" => "largest Lyapunov exponent",
                    "zero_one" => "0-1 test K",
                    "permutation_entropy" => "permutation entropy",
                    other => other,
                };
                if o.unit == "1" {
                    name.to_string()
                } else {
                    format!("{name} ({})", o.unit)
                }
            }
        }
    }

    /// The short name in a note or a legend: "L", "lyapunov", ...
    pub fn short(objective: Option<&Objective>) -> &str {
        objective.map_or("L", |o| o.indicator.as_str())
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub(crate) struct Optimize {
    pub model: String,
    pub goal: String,
    pub parameters: Vec<Bound>,
    pub objective: Option<Objective>,
    pub best: Best,
    pub history: Vec<Generation>,
    pub evaluations: Vec<Evaluation>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub(crate) struct Analyze {
    pub uniformity: Uniformity,
    pub portrait: Option<Portrait>,
    pub indicators: Option<Indicators>,
}

/// A parsed, checked result.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum ResultView {
    Simulate(Simulate),
    Sweep(Sweep),
    Optimize(Optimize),
    Analyze(Analyze),
}

impl ResultView {
    pub fn kind(&self) -> &'static str {
        match self {
            ResultView::Simulate(_) => "simulate",
            ResultView::Sweep(_) => "sweep",
            ResultView::Optimize(_) => "optimize",
            ResultView::Analyze(_) => "analyze",
        }
    }

    pub fn parse(result: &Value) -> Result<Self, Malformed> {
        let kind = result
            .get("kind")
            .ok_or_else(|| Malformed::new("/kind", "missing"))?
            .as_str()
            .ok_or_else(|| Malformed::new("/kind", "must be a string"))?;
        Ok(match kind {
            "simulate" => {
                let view: Simulate = typed(result)?;
                check_series(&view.series)?;
                check_portrait(&view.portrait, "/portrait")?;
                if let Some(l) = view.indicators.as_ref().and_then(|i| i.lyapunov.as_ref()) {
                    check_lyapunov(l, "/indicators/lyapunov")?;
                }
                ResultView::Simulate(view)
            }
            "sweep" => ResultView::Sweep(check_sweep(typed(result)?)?),
            "optimize" => {
                let view: Optimize = typed(result)?;
                check_portrait(&view.best.portrait, "/best/portrait")?;
                for (i, e) in view.evaluations.iter().enumerate() {
                    if e.params.len() != view.parameters.len() {
                        return Err(Malformed::new(
                            format!("/evaluations/{i}/params"),
                            format!(
                                "{} values for {} parameters",
                                e.params.len(),
                                view.parameters.len()
                            ),
                        ));
                    }
                }
                ResultView::Optimize(view)
            }
            "analyze" => {
                let view: Analyze = typed(result)?;
                if let Some(portrait) = &view.portrait {
                    check_portrait(portrait, "/portrait")?;
                }
                ResultView::Analyze(view)
            }
            other => {
                return Err(Malformed::new(
                    "/kind",
                    format!("unknown result kind `{other}`"),
                ));
            }
        })
    }
}

fn typed<'a, T: Deserialize<'a>>(value: &'a Value) -> Result<T, Malformed> {
    serde_path_to_error::deserialize(value).map_err(|e| {
        let path = e.path().to_string();
        // serde_path_to_error writes `series[1].values`; a JSON Pointer is
        // what every other chaoslab error carries.
        let pointer = if path == "." {
            String::new()
        } else {
            path.split(['.', '['])
                .filter(|s| !s.is_empty())
                .map(|s| format!("/{}", s.trim_end_matches(']')))
                .collect()
        };
        Malformed::new(pointer, e.into_inner().to_string())
    })
}

fn check_series(series: &[Series]) -> Result<(), Malformed> {
    if let Some(first) = series.first() {
        for (i, s) in series.iter().enumerate() {
            if s.values.len() != first.values.len() {
                return Err(Malformed::new(
                    format!("/series/{i}/values"),
                    format!(
                        "{} values where `{}` has {}",
                        s.values.len(),
                        first.name,
                        first.values.len()
                    ),
                ));
            }
        }
    }
    Ok(())
}

fn check_lyapunov(l: &Lyapunov, pointer: &str) -> Result<(), Malformed> {
    if l.exponents.is_empty() {
        return Err(Malformed::new(
            format!("{pointer}/exponents"),
            "no exponents",
        ));
    }
    if let Some(c) = &l.convergence {
        if c.t.len() != c.exponents.len() {
            return Err(Malformed::new(
                format!("{pointer}/convergence/exponents"),
                format!("{} estimates for {} times", c.exponents.len(), c.t.len()),
            ));
        }
        if let Some(i) = c
            .exponents
            .iter()
            .position(|e| e.len() != l.exponents.len())
        {
            return Err(Malformed::new(
                format!("{pointer}/convergence/exponents/{i}"),
                format!("{} exponents expected", l.exponents.len()),
            ));
        }
    }
    Ok(())
}

fn check_grids(grids: &IndicatorGrids, total: usize) -> Result<(), Malformed> {
    let lengths = [
        ("lyapunov", grids.lyapunov.as_ref().map(Vec::len)),
        ("zero_one", grids.zero_one.as_ref().map(Vec::len)),
        (
            "permutation_entropy",
            grids.permutation_entropy.as_ref().map(Vec::len),
        ),
    ];
    for (name, len) in lengths {
        if let Some(n) = len
            && n != total
        {
            return Err(Malformed::new(
                format!("/indicators/{name}"),
                format!("{n} values for {total} grid points"),
            ));
        }
    }
    if let Some(i) = grids
        .lyapunov
        .iter()
        .flatten()
        .position(|e| e.as_ref().is_some_and(Vec::is_empty))
    {
        return Err(Malformed::new(
            format!("/indicators/lyapunov/{i}"),
            "no exponents",
        ));
    }
    Ok(())
}

fn check_portrait(portrait: &Portrait, pointer: &str) -> Result<(), Malformed> {
    let dimension = portrait.axes.len();
    if dimension == 0 {
        return Err(Malformed::new(format!("{pointer}/axes"), "no axes"));
    }
    if portrait.units.len() != dimension {
        return Err(Malformed::new(
            format!("{pointer}/units"),
            format!("{} units for {dimension} axes", portrait.units.len()),
        ));
    }
    if let Some(i) = portrait.points.iter().position(|p| p.len() != dimension) {
        return Err(Malformed::new(
            format!("{pointer}/points/{i}"),
            format!("a point of {dimension} coordinates expected"),
        ));
    }
    Ok(())
}

fn check_sweep(mut sweep: Sweep) -> Result<Sweep, Malformed> {
    if sweep.axes.is_empty() || sweep.axes.len() != sweep.shape.len() {
        return Err(Malformed::new(
            "/shape",
            format!("{} sizes for {} axes", sweep.shape.len(), sweep.axes.len()),
        ));
    }
    for (k, (axis, size)) in sweep.axes.iter().zip(&sweep.shape).enumerate() {
        if axis.values.len() != *size || *size == 0 {
            return Err(Malformed::new(
                format!("/axes/{k}/values"),
                format!("{} values for size {size}", axis.values.len()),
            ));
        }
    }
    let total: usize = sweep.shape.iter().product();
    if sweep.l.len() != total {
        return Err(Malformed::new(
            "/L",
            format!("{} values for {total} grid points", sweep.l.len()),
        ));
    }
    if sweep.points.len() != total {
        return Err(Malformed::new(
            "/points",
            format!("{} points for {total} grid points", sweep.points.len()),
        ));
    }
    if let Some(grids) = &sweep.indicators {
        check_grids(grids, total)?;
    }
    let mut seen = vec![false; total];
    for (i, point) in sweep.points.iter().enumerate() {
        let inside = point.index.len() == sweep.shape.len()
            && point.index.iter().zip(&sweep.shape).all(|(i, n)| i < n);
        if !inside || point.params.len() != sweep.shape.len() {
            return Err(Malformed::new(
                format!("/points/{i}/index"),
                "not an index of the grid",
            ));
        }
        let flat = sweep.flatten(&point.index);
        if std::mem::replace(&mut seen[flat], true) {
            return Err(Malformed::new(
                format!("/points/{i}/index"),
                "a grid point listed twice",
            ));
        }
    }
    let strides = sweep.strides();
    sweep.points.sort_by_key(|p| {
        p.index
            .iter()
            .zip(&strides)
            .map(|(i, s)| i * s)
            .sum::<usize>()
    });
    Ok(sweep)
}
