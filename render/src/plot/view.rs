//! Stored results read back through the worker's own result types.
//!
//! The server stores results as JSON; plots and CSV tables need them typed.
//! There is one definition of a result, chaoslab-worker's
//! (`study::JobResult` and its parts, `Serialize` to write and
//! `Deserialize` to read back), so a field the worker adds is seen here
//! with nothing to edit; this module only names those types for the
//! figures and tables, reads a result with the JSON Pointer of the first
//! wrong field when it does not have the worker's shape, and checks the
//! consistency the types cannot express (grid shape against the L list, a
//! point's index within the grid, series of one length), so the figures
//! and the tables can index without looking twice. What a result is comes
//! from its typed fields: its `kind` picks the type, and its `model`'s
//! clock (`ModelType::clock`) says whether it is a map and what its time
//! is; nothing here looks at a model's or a series' name.

use chaoslab_worker::study::JobKind;
pub(crate) use chaoslab_worker::study::JobResult as ResultView;
pub(crate) use chaoslab_worker::study::analyze::AnalyzeResult as Analyze;
pub(crate) use chaoslab_worker::study::indicators::{Indicator, LyapunovOut};
pub(crate) use chaoslab_worker::study::optimize::{
    ObjectiveOut as Objective, OptimizeResult as Optimize,
};
pub(crate) use chaoslab_worker::study::pso::Generation;
pub(crate) use chaoslab_worker::study::simulate::{
    Portrait, SeriesOut as Series, SimulateResult as Simulate,
};
pub(crate) use chaoslab_worker::study::sweep::{
    IndicatorGrids, PointStatus, SweepPoint, SweepResult as Sweep,
};
use serde_json::Value;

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

/// Grid arithmetic of a sweep result.
pub(crate) trait Grid {
    /// The unit of the Lyapunov exponents, from the first point that has
    /// them.
    fn exponent_unit(&self) -> String;
    /// Row-major strides: `flat = sum(index[k] * strides[k])`.
    fn strides(&self) -> Vec<usize>;
    /// The grid index of a flat point number.
    fn unflatten(&self, flat: usize) -> Vec<usize>;
    fn flatten(&self, index: &[usize]) -> usize;
    fn succeeded(&self, flat: usize) -> bool;
}

impl Grid for Sweep {
    fn exponent_unit(&self) -> String {
        self.points
            .iter()
            .find_map(|p| Some(p.indicators.as_ref()?.lyapunov.as_ref()?.unit.clone()))
            .unwrap_or_else(|| "1".to_string())
    }

    fn strides(&self) -> Vec<usize> {
        let mut strides = vec![1; self.shape.len()];
        for k in (0..self.shape.len().saturating_sub(1)).rev() {
            strides[k] = strides[k + 1] * self.shape[k + 1];
        }
        strides
    }

    fn unflatten(&self, flat: usize) -> Vec<usize> {
        self.strides()
            .iter()
            .zip(&self.shape)
            .map(|(stride, size)| (flat / stride) % size)
            .collect()
    }

    fn flatten(&self, index: &[usize]) -> usize {
        index.iter().zip(self.strides()).map(|(i, s)| i * s).sum()
    }

    fn succeeded(&self, flat: usize) -> bool {
        self.points[flat].status == PointStatus::Succeeded
    }
}

/// The objective's name on an axis: "largest Lyapunov exponent (1/s)".
pub(crate) fn objective_label(objective: Option<&Objective>) -> String {
    match objective {
        None => "uniformity L".to_string(),
        Some(o) => {
            let name = match o.indicator {
                Indicator::Lyapunov => "largest Lyapunov exponent",
                Indicator::ZeroOne => "0-1 test K",
                Indicator::PermutationEntropy => "permutation entropy",
                Indicator::Uniformity => "uniformity L",
            };
            if o.unit == "1" {
                name.to_string()
            } else {
                format!("{name} ({})", o.unit)
            }
        }
    }
}

/// The objective's short name in a note or a legend: "L", "lyapunov", ...
pub(crate) fn objective_short(objective: Option<&Objective>) -> &'static str {
    objective.map_or("L", |o| o.indicator.name())
}

/// Reads and checks a result.
pub(crate) fn parse(result: &Value) -> Result<ResultView, Malformed> {
    let kind: JobKind = result
        .get("kind")
        .ok_or_else(|| Malformed::new("/kind", "missing"))?
        .as_str()
        .ok_or_else(|| Malformed::new("/kind", "must be a string"))?
        .parse()
        .map_err(|e: chaoslab_worker::study::UnknownKind| Malformed::new("/kind", e.to_string()))?;
    let mut track = serde_path_to_error::Track::new();
    let view = ResultView::deserialize_as(
        kind,
        serde_path_to_error::Deserializer::new(result, &mut track),
    )
    .map_err(|e| malformed(&track.path(), &e))?;
    Ok(match view {
        ResultView::Simulate(view) => {
            check_series(&view.series)?;
            check_portrait(&view.portrait, "/portrait")?;
            if let Some(l) = view.indicators.as_ref().and_then(|i| i.lyapunov.as_ref()) {
                check_lyapunov(l, "/indicators/lyapunov")?;
            }
            ResultView::Simulate(view)
        }
        ResultView::Sweep(view) => ResultView::Sweep(check_sweep(view)?),
        ResultView::Optimize(view) => {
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
        ResultView::Analyze(view) => {
            if let Some(portrait) = &view.portrait {
                check_portrait(portrait, "/portrait")?;
            }
            ResultView::Analyze(view)
        }
    })
}

/// serde_path_to_error writes `series[1].values`; a JSON Pointer is what
/// every other chaoslab error carries.
fn malformed(path: &serde_path_to_error::Path, e: &serde_json::Error) -> Malformed {
    let path = path.to_string();
    let pointer = if path == "." {
        String::new()
    } else {
        path.split(['.', '['])
            .filter(|s| !s.is_empty())
            .map(|s| format!("/{}", s.trim_end_matches(']')))
            .collect()
    };
    Malformed::new(pointer, e.to_string())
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

fn check_lyapunov(l: &LyapunovOut, pointer: &str) -> Result<(), Malformed> {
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
