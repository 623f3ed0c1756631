//! The sweep job: one simulation per point of a grid over one to three
//! model parameters, run in parallel, each scored by L.
//!
//! Every point is parsed and checked before the first one runs (a sweep
//! into a locking geometry is a spec error, reported at the axis that
//! caused it). A point that fails at run time (divergence) is recorded as
//! failed with its reason and the sweep goes on. The chaos indicators of
//! the base are computed at every point and gathered into grids shaped like
//! L (`indicators.<name>`), without the Lyapunov running estimates, which
//! would multiply a grid's size. Finished points go to the
//! [`SweepCheckpoint`](super::SweepCheckpoint) as they finish, and points an
//! earlier attempt finished are taken from it rather than recomputed; the
//! result is assembled by index, so neither the thread count nor an
//! interruption changes a byte of it.
//!
//! The same three pieces serve a sweep cut into shards that run on many
//! machines: [`evaluate_point`] computes one point, [`run_points`] a range
//! of them (checkpointing each as it finishes), and [`assemble`] builds the
//! result from every point in index order, so a sweep gathered from shards
//! is byte for byte the one [`run`] computes in one piece. A point that
//! panics fails the job naming that point, rather than the whole attempt
//! being retried into the same panic.

use super::error::{SpecError, deserialize, join};
use super::indicators::{IndicatorPlan, IndicatorResults};
use super::shard::{check_shard_points, run_units};
use super::simulate::evaluate_quietly;
use super::spec::{
    Limits, ModelType, SimulationPlan, find_parameter, parse_simulation, set_model_parameter,
};
use super::{JobError, RunContext};
use crate::control::CancelToken;
use crate::metric::uniformity::Uniformity;
use crate::simulate::Diagnostics;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::collections::HashMap;
use std::ops::Range;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct AxisWire {
    param: String,
    from: Option<f64>,
    to: Option<f64>,
    count: Option<u64>,
    values: Option<Vec<f64>>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct BifurcationWire {
    observable: String,
    max_points: Option<usize>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct SweepWire {
    base: Value,
    axes: Vec<AxisWire>,
    bifurcation: Option<BifurcationWire>,
    shard_points: Option<usize>,
}

/// One swept parameter and its values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Axis {
    pub param: String,
    pub unit: String,
    pub values: Vec<f64>,
}

/// One point of the grid, checked.
#[derive(Debug, Clone, PartialEq)]
pub struct PointPlan {
    /// Index along each axis.
    pub index: Vec<usize>,
    /// The parameter values, in axis order.
    pub params: Vec<f64>,
    pub plan: SimulationPlan,
}

/// A checked sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepPlan {
    pub model_type: ModelType,
    pub axes: Vec<Axis>,
    /// Row-major: the first axis varies slowest.
    pub points: Vec<PointPlan>,
    /// Observable and number of values kept per point.
    pub bifurcation: Option<(String, usize)>,
    /// Points per shard when the sweep is split between workers (`None`:
    /// sized from the work model, see [`super::shard`]). Never changes the
    /// result.
    pub shard_points: Option<usize>,
    /// The indicators every point computes (the base's).
    pub indicators: Option<IndicatorPlan>,
}

/// Whether a point produced a score.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PointStatus {
    Succeeded,
    Failed,
}

/// One finished point (also the unit of checkpointing).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepPoint {
    pub index: Vec<usize>,
    pub params: Vec<f64>,
    pub status: PointStatus,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub uniformity: Option<Uniformity>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub diagnostics: Option<Diagnostics>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub error: Option<String>,
    /// The first `max_points` values of the bifurcation observable.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub bifurcation: Option<Vec<f64>>,
    /// The chaos indicators (no Lyapunov running estimates).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub indicators: Option<IndicatorResults>,
}

/// Each indicator the base computes as a grid shaped like `L`: row-major,
/// null where the point failed. The Lyapunov grid holds each point's list
/// of exponents, largest first.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IndicatorGrids {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lyapunov: Option<Vec<Option<Vec<f64>>>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub zero_one: Option<Vec<Option<f64>>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub permutation_entropy: Option<Vec<Option<f64>>>,
}

impl IndicatorGrids {
    fn gather(plan: &IndicatorPlan, points: &[SweepPoint]) -> Self {
        let each = |f: &dyn Fn(&IndicatorResults) -> Option<f64>| -> Vec<Option<f64>> {
            points
                .iter()
                .map(|p| p.indicators.as_ref().and_then(f))
                .collect()
        };
        IndicatorGrids {
            lyapunov: plan.lyapunov.map(|_| {
                points
                    .iter()
                    .map(|p| {
                        let l = p.indicators.as_ref()?.lyapunov.as_ref()?;
                        Some(l.exponents.clone())
                    })
                    .collect()
            }),
            zero_one: plan
                .zero_one
                .as_ref()
                .map(|_| each(&|i| i.zero_one.as_ref().map(|z| z.k))),
            permutation_entropy: plan
                .permutation_entropy
                .as_ref()
                .map(|_| each(&|i| i.permutation_entropy.as_ref().map(|p| p.value))),
        }
    }
}

/// The bifurcation data's description (the values are per point).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BifurcationOut {
    pub observable: String,
    pub unit: String,
    pub max_points: usize,
}

/// The result of a sweep job.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SweepResult {
    pub kind: &'static str,
    pub model: &'static str,
    pub axes: Vec<Axis>,
    /// Points per axis.
    pub shape: Vec<usize>,
    /// L per point, row-major (first axis slowest); null where it failed.
    #[serde(rename = "L")]
    pub l: Vec<Option<f64>>,
    pub failed: usize,
    pub points: Vec<SweepPoint>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bifurcation: Option<BifurcationOut>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub indicators: Option<IndicatorGrids>,
}

fn axis_values(axis: &AxisWire, pointer: &str) -> Result<Vec<f64>, SpecError> {
    let values = match (&axis.values, axis.from, axis.to, axis.count) {
        (Some(values), None, None, None) => {
            if values.is_empty() {
                return Err(SpecError::new(join(pointer, "values"), "must not be empty"));
            }
            values.clone()
        }
        (None, Some(from), Some(to), Some(count)) => {
            if count == 0 {
                return Err(SpecError::new(join(pointer, "count"), "must be at least 1"));
            }
            if !from.is_finite() || !to.is_finite() {
                return Err(SpecError::new(pointer, "`from` and `to` must be finite"));
            }
            if count == 1 {
                vec![from]
            } else {
                let last = (count - 1) as f64;
                // The end points are exact (r = 4.0 stays 4.0).
                (0..count)
                    .map(|j| {
                        if j == count - 1 {
                            to
                        } else {
                            from + (to - from) * (j as f64 / last)
                        }
                    })
                    .collect()
            }
        }
        _ => {
            return Err(SpecError::new(
                pointer,
                "give either `values` or all of `from`, `to` and `count`",
            ));
        }
    };
    if let Some(j) = values.iter().position(|v| !v.is_finite()) {
        return Err(SpecError::new(
            join(&join(pointer, "values"), j),
            "must be finite",
        ));
    }
    Ok(values)
}

pub(super) fn parse(body: &Value, limits: &Limits) -> Result<SweepPlan, SpecError> {
    let wire: SweepWire = deserialize(body, "")?;
    let base = parse_simulation(&wire.base, "/base", limits)?;
    let model_type = base.model_type;
    if wire.axes.is_empty() || wire.axes.len() > 3 {
        return Err(SpecError::new("/axes", "a sweep has one to three axes"));
    }
    let mut axes = Vec::new();
    for (a, axis) in wire.axes.iter().enumerate() {
        let pointer = join("/axes", a);
        let info = find_parameter(model_type, &axis.param, &join(&pointer, "param"))?;
        if axes.iter().any(|x: &Axis| x.param == axis.param) {
            return Err(SpecError::new(
                join(&pointer, "param"),
                "each parameter may be swept once",
            ));
        }
        axes.push(Axis {
            param: axis.param.clone(),
            unit: info.unit.to_string(),
            values: axis_values(axis, &pointer)?,
        });
    }
    let total: usize = axes
        .iter()
        .map(|a| a.values.len())
        .try_fold(1usize, |acc, n| acc.checked_mul(n))
        .unwrap_or(usize::MAX);
    if total > limits.max_sweep_points {
        return Err(SpecError::new(
            "/axes",
            format!(
                "{total} points exceed the limit of {} per sweep",
                limits.max_sweep_points
            ),
        ));
    }
    let bifurcation = match &wire.bifurcation {
        None => None,
        Some(b) => {
            if !model_type.observables().contains(&b.observable.as_str()) {
                return Err(SpecError::new(
                    "/bifurcation/observable",
                    format!(
                        "unknown observable `{}` for {}",
                        b.observable,
                        model_type.name()
                    ),
                ));
            }
            let max_points = b.max_points.unwrap_or(200);
            if max_points == 0 || max_points > limits.max_bifurcation_points {
                return Err(SpecError::new(
                    "/bifurcation/max_points",
                    format!("must lie between 1 and {}", limits.max_bifurcation_points),
                ));
            }
            Some((b.observable.clone(), max_points))
        }
    };
    let shard_points = check_shard_points(wire.shard_points)?;
    let mut points = Vec::with_capacity(total);
    for flat in 0..total {
        let mut index = vec![0; axes.len()];
        let mut rest = flat;
        for (a, axis) in axes.iter().enumerate().rev() {
            index[a] = rest % axis.values.len();
            rest /= axis.values.len();
        }
        let params: Vec<f64> = index.iter().zip(&axes).map(|(&i, a)| a.values[i]).collect();
        let mut spec = wire.base.clone();
        for (a, (axis, value)) in axes.iter().zip(&params).enumerate() {
            set_model_parameter(
                &mut spec,
                &axis.param,
                *value,
                &join(&join("/axes", a), "param"),
            )?;
        }
        if let Some((observable, _)) = &bifurcation
            && let Some(object) = spec.as_object_mut()
        {
            // The bifurcation observable must be sampled.
            let list = object
                .entry("observables")
                .or_insert_with(|| Value::Array(vec![]));
            if let Value::Array(items) = list
                && !items.iter().any(|v| v.as_str() == Some(observable))
            {
                items.push(Value::String(observable.clone()));
            }
        }
        let plan = parse_simulation(&spec, "/base", limits).map_err(|e| {
            // Blame the axis whose parameter the error names, else the first.
            let first = &e.errors[0];
            let a = axes
                .iter()
                .position(|axis| first.pointer.ends_with(&format!("/{}", axis.param)))
                .unwrap_or(0);
            let at: Vec<String> = axes
                .iter()
                .zip(&params)
                .map(|(x, v)| format!("{} = {v}", x.param))
                .collect();
            SpecError::new(
                join(&join("/axes", a), "values"),
                format!("at {}: {}", at.join(", "), first.reason),
            )
        })?;
        points.push(PointPlan {
            index,
            params,
            plan,
        });
    }
    Ok(SweepPlan {
        model_type,
        axes,
        points,
        bifurcation,
        shard_points,
        indicators: base.indicators,
    })
}

/// Computes point `index` of the grid: its simulation, scored by L. A
/// simulation that fails (diverges) is a failed point, not an error; only
/// cancellation is.
pub fn evaluate_point(
    plan: &SweepPlan,
    index: usize,
    cancel: &CancelToken,
) -> Result<SweepPoint, JobError> {
    let point = &plan.points[index];
    Ok(match evaluate_quietly(&point.plan, cancel) {
        Ok(e) => SweepPoint {
            index: point.index.clone(),
            params: point.params.clone(),
            status: PointStatus::Succeeded,
            uniformity: Some(e.uniformity),
            bifurcation: plan.bifurcation.as_ref().map(|(name, max)| {
                let values = e.simulation.series(name).unwrap_or(&[]);
                values[..values.len().min(*max)].to_vec()
            }),
            diagnostics: Some(e.simulation.diagnostics),
            error: None,
            indicators: e.indicators.map(IndicatorResults::without_convergence),
        },
        Err(e) if e.is_cancelled() => return Err(JobError::Cancelled),
        Err(e) => SweepPoint {
            index: point.index.clone(),
            params: point.params.clone(),
            status: PointStatus::Failed,
            uniformity: None,
            diagnostics: None,
            error: Some(e.to_string()),
            bifurcation: None,
            indicators: None,
        },
    })
}

/// What computes one point: [`evaluate_point`], or a stand-in (a test's
/// point that panics, a benchmark's point that only sleeps).
pub type PointFn<'a> = dyn Fn(usize, &CancelToken) -> Result<SweepPoint, JobError> + Sync + 'a;

/// Runs the points `range` of the grid in parallel on the current rayon
/// pool and returns them in index order, as [`super::shard::run_units`]
/// runs units: points the checkpoint already has are taken from it, every
/// point computed here goes to it as it finishes, `stop` lets the running
/// points finish and starts no more, and a point that panics fails the
/// call with the point named.
pub fn run_points(
    plan: &SweepPlan,
    range: Range<usize>,
    context: &RunContext<'_>,
    stop: &CancelToken,
    evaluate: &PointFn<'_>,
) -> Result<Vec<SweepPoint>, JobError> {
    let range = range.start.min(plan.points.len())..range.end.min(plan.points.len());
    let restored: HashMap<usize, SweepPoint> = context
        .checkpoint
        .map(|c| {
            c.completed()
                .into_iter()
                .filter(|(i, _)| range.contains(i))
                .collect()
        })
        .unwrap_or_default();
    run_units(
        range,
        &restored,
        context.progress,
        context.cancel,
        stop,
        evaluate,
        &|i, point| {
            if let Some(checkpoint) = context.checkpoint {
                checkpoint.record(i, point);
            }
        },
        &|i| {
            let at: Vec<String> = plan
                .axes
                .iter()
                .zip(&plan.points[i].params)
                .map(|(axis, value)| format!("{} = {value}", axis.param))
                .collect();
            format!("sweep point {i} ({})", at.join(", "))
        },
    )
}

/// The sweep's result from every point of the grid, in index order.
pub fn assemble(plan: &SweepPlan, points: Vec<SweepPoint>) -> SweepResult {
    let l = points
        .iter()
        .map(|p| p.uniformity.as_ref().map(|u| u.l))
        .collect();
    let indicators = plan
        .indicators
        .as_ref()
        .map(|i| IndicatorGrids::gather(i, &points));
    SweepResult {
        kind: "sweep",
        model: plan.model_type.name(),
        shape: plan.axes.iter().map(|a| a.values.len()).collect(),
        axes: plan.axes.clone(),
        l,
        failed: points
            .iter()
            .filter(|p| p.status == PointStatus::Failed)
            .count(),
        points,
        bifurcation: plan
            .bifurcation
            .as_ref()
            .map(|(observable, max_points)| BifurcationOut {
                unit: plan.model_type.unit(observable).to_string(),
                observable: observable.clone(),
                max_points: *max_points,
            }),
        indicators,
    }
}

pub(super) fn run(plan: &SweepPlan, context: &RunContext<'_>) -> Result<SweepResult, JobError> {
    let points = run_points(
        plan,
        0..plan.points.len(),
        context,
        &CancelToken::new(),
        &|i, cancel| evaluate_point(plan, i, cancel),
    )?;
    Ok(assemble(plan, points))
}
