//! The sweep job: one simulation per point of a grid over one to three
//! model parameters, run in parallel, each scored by L.
//!
//! Every point is parsed and checked before the first one runs (a sweep
//! into a locking geometry is a spec error, reported at the axis that
//! caused it). The grid's size is multiplied out, with overflow checked,
//! before any axis is laid out, and the points' steps are summed against
//! `--max-job-steps`; an adaptive integrator's steps, unknown until they
//! are taken, are charged to one budget shared by every point instead. A
//! point that fails at run time (divergence) is recorded as failed with its
//! reason and the sweep goes on. The chaos indicators of the base are
//! computed at every point and gathered into grids shaped like L
//! (`indicators.<name>`), without the Lyapunov running estimates, which
//! would multiply a grid's size. A sweep whose points run in SIMD lanes
//! (RK4 flows and maps, [`crate::simulate::lanes`]) hands each rayon
//! task a batch of points ([`points_per_task`]); a point's bytes are the
//! same whichever batch or lane computed it. Finished points go to the
//! [`SweepCheckpoint`](super::point::SweepCheckpoint) as their lanes finish them
//! (not when the whole batch is done), and points an
//! earlier attempt finished are taken from it rather than recomputed; the
//! result is assembled by index, so neither the thread count nor an
//! interruption changes a byte of it.
//!
//! The same pieces serve a sweep cut into shards that run on many
//! machines: [`evaluate_point`] computes one point, [`evaluate_points`] a
//! batch in lanes, [`run_points_batched`] a range of them (checkpointing
//! each as it finishes), and [`assemble`] builds the
//! result from every point in index order, so a sweep gathered from shards
//! is byte for byte the one [`run`] computes in one piece. A point that
//! panics fails the job naming that point, rather than the whole attempt
//! being retried into the same panic.

use super::batch::{Batch, BatchFn, check_shard_points, run_unit_batches, units_per_lane_task};
use super::error::{SpecError, deserialize_slice, join};
use super::indicators::{IndicatorPlan, IndicatorResults};
use super::job::{JobError, JobKind, RunContext};
use super::limits::{Limits, ShardLimits};
use super::model_type::ModelType;
use super::simulate::{Evaluation, EvaluationError, evaluate_many_reporting, evaluate_quietly};
use super::spec::{
    SimulationPlan, SimulationWire, find_parameter, plan_simulation, set_model_parameter,
};
use super::wire::{Capped, read_numbers};
use super::work;
use crate::control::{CancelToken, StepBudget};
use crate::simulate::lanes::runs_in_lanes;
use serde::{Deserialize, Serialize};
use serde_json::value::RawValue;
use std::collections::HashMap;
use std::ops::Range;

pub use super::point::{PointStatus, SweepPoint};

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(rename = "SweepAxis")]
struct AxisWire<'a> {
    param: String,
    from: Option<f64>,
    to: Option<f64>,
    count: Option<u64>,
    /// Read with the sweep's limit in hand (see `wire`).
    #[serde(borrow)]
    #[schemars(with = "Option<Vec<f64>>")]
    values: Option<&'a RawValue>,
}

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(rename = "BifurcationSpec")]
struct BifurcationWire {
    observable: String,
    max_points: Option<usize>,
}

/// Axes a sweep may list while it is read (three are allowed).
const MAX_AXES_LISTED: usize = 8;

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(rename = "SweepSpec", transform = super::schema_parts::sweep_kind)]
pub(crate) struct SweepWire<'a> {
    #[serde(default, rename = "kind")]
    #[schemars(skip)]
    _kind: Option<serde::de::IgnoredAny>,
    base: SimulationWire,
    #[serde(borrow)]
    #[schemars(length(min = 1, max = 3))]
    axes: Capped<AxisWire<'a>, MAX_AXES_LISTED>,
    bifurcation: Option<BifurcationWire>,
    shard_points: Option<usize>,
}

/// One swept parameter and its values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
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
    /// How finely the sweep may be cut, whatever `shard_points` asks
    /// (`--min-shard-seconds`, `--max-shards-per-job`).
    pub shard_limits: ShardLimits,
    /// The steps all points may take together (`--max-job-steps`).
    pub max_job_steps: u64,
    /// The indicators every point computes (the base's).
    pub indicators: Option<IndicatorPlan>,
}

/// Each indicator the base computes as a grid shaped like `L`: row-major,
/// null where the point failed. The Lyapunov grid holds each point's list
/// of exponents, largest first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct BifurcationOut {
    pub observable: String,
    pub unit: String,
    pub max_points: usize,
}

/// The result of a sweep job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SweepResult {
    #[schemars(schema_with = "super::schema_parts::sweep_result_kind")]
    pub kind: JobKind,
    #[schemars(schema_with = "super::schema_parts::model_name")]
    pub model: ModelType,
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

/// An axis as given: its values, or the grid that lays them out.
enum AxisGiven {
    Values(Vec<f64>),
    Grid { from: f64, to: f64, count: u64 },
}

impl AxisGiven {
    fn len(&self) -> u64 {
        match self {
            AxisGiven::Values(values) => values.len() as u64,
            AxisGiven::Grid { count, .. } => *count,
        }
    }

    /// The values; only called once the grid's size is known to be
    /// within the limits.
    fn values(self) -> Vec<f64> {
        match self {
            AxisGiven::Values(values) => values,
            AxisGiven::Grid { from, count: 1, .. } => vec![from],
            AxisGiven::Grid { from, to, count } => {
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
    }
}

fn axis_given(axis: &AxisWire<'_>, pointer: &str, limits: &Limits) -> Result<AxisGiven, SpecError> {
    match (&axis.values, axis.from, axis.to, axis.count) {
        (Some(raw), None, None, None) => {
            let values = read_numbers(
                raw,
                &join(pointer, "values"),
                limits.max_sweep_points,
                "points per sweep (--max-sweep-points)",
            )?;
            if values.is_empty() {
                return Err(SpecError::new(join(pointer, "values"), "must not be empty"));
            }
            Ok(AxisGiven::Values(values))
        }
        (None, Some(from), Some(to), Some(count)) => {
            if count == 0 {
                return Err(SpecError::new(join(pointer, "count"), "must be at least 1"));
            }
            if !from.is_finite() || !to.is_finite() {
                return Err(SpecError::new(pointer, "`from` and `to` must be finite"));
            }
            Ok(AxisGiven::Grid { from, to, count })
        }
        _ => Err(SpecError::new(
            pointer,
            "give either `values` or all of `from`, `to` and `count`",
        )),
    }
}

pub(super) fn parse(json: &[u8], limits: &Limits) -> Result<SweepPlan, SpecError> {
    let wire: SweepWire<'_> = deserialize_slice(json, "")?;
    let base_wire = wire.base.into_base("/base")?;
    let base = plan_simulation(&base_wire, "/base", limits)?;
    let model_type = base.model_type;
    let axes_wire = &wire.axes.0;
    if axes_wire.is_empty() || axes_wire.len() > 3 {
        return Err(SpecError::new("/axes", "a sweep has one to three axes"));
    }
    let mut given = Vec::new();
    for (a, axis) in axes_wire.iter().enumerate() {
        let pointer = join("/axes", a);
        find_parameter(model_type, &axis.param, &join(&pointer, "param"))?;
        if axes_wire[..a].iter().any(|x| x.param == axis.param) {
            return Err(SpecError::new(
                join(&pointer, "param"),
                "each parameter may be swept once",
            ));
        }
        given.push(axis_given(axis, &pointer, limits)?);
    }
    // The grid's size before any of it is laid out.
    let total = given
        .iter()
        .try_fold(1u64, |acc, axis| acc.checked_mul(axis.len()));
    let total = match total.and_then(|t| usize::try_from(t).ok()) {
        Some(t) if t <= limits.max_sweep_points => t,
        _ => {
            let product: f64 = given.iter().map(|a| a.len() as f64).product();
            return Err(SpecError::new(
                "/axes",
                format!(
                    "{} points exceed the limit of {} per sweep (--max-sweep-points)",
                    work::amount(product),
                    work::count(limits.max_sweep_points as u64)
                ),
            ));
        }
    };
    let mut axes = Vec::new();
    for (axis, given) in axes_wire.iter().zip(given) {
        let info = find_parameter(model_type, &axis.param, "/axes")?;
        axes.push(Axis {
            param: axis.param.clone(),
            unit: info.unit.to_string(),
            values: given.values(),
        });
    }
    let bifurcation = bifurcation_of(wire.bifurcation.as_ref(), model_type, limits)?;
    let shard_points = check_shard_points(wire.shard_points)?;
    let points = point_plans(&base_wire, &axes, total, bifurcation.as_ref(), limits)?;
    // Known step counts are summed now; adaptive ones are charged as they
    // are taken.
    let costs: Option<Vec<f64>> = points.iter().map(|p| p.plan.work.cost()).collect();
    if let Some(costs) = costs {
        let largest = costs.iter().copied().fold(0.0, f64::max);
        work::check_job(
            base.work.unit,
            "point",
            points.len() as u64,
            costs.iter().sum(),
            largest,
            limits,
            "/axes",
        )?;
    }
    Ok(SweepPlan {
        model_type,
        axes,
        points,
        bifurcation,
        shard_points,
        shard_limits: limits.shards(),
        max_job_steps: limits.max_job_steps,
        indicators: base.indicators,
    })
}

/// The bifurcation a sweep keeps per point: its observable (one the model
/// has) and how many values at most.
fn bifurcation_of(
    bifurcation: Option<&BifurcationWire>,
    model_type: ModelType,
    limits: &Limits,
) -> Result<Option<(String, usize)>, SpecError> {
    match bifurcation {
        None => Ok(None),
        Some(b) => {
            if !model_type.observables().contains(&b.observable.as_str()) {
                return Err(SpecError::new(
                    "/bifurcation/observable",
                    format!(
                        "unknown observable `{}` for {}",
                        super::error::echo(&b.observable),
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
            Ok(Some((b.observable.clone(), max_points)))
        }
    }
}

/// The grid's points in flat order (the last axis fastest), each the base
/// spec with the axes' values set and parsed again, so couplings behave as
/// if the varied spec had been written by hand.
fn point_plans(
    base_wire: &SimulationWire,
    axes: &[Axis],
    total: usize,
    bifurcation: Option<&(String, usize)>,
    limits: &Limits,
) -> Result<Vec<PointPlan>, SpecError> {
    let mut points = Vec::with_capacity(total);
    for flat in 0..total {
        let mut index = vec![0; axes.len()];
        let mut rest = flat;
        for (a, axis) in axes.iter().enumerate().rev() {
            index[a] = rest % axis.values.len();
            rest /= axis.values.len();
        }
        let params: Vec<f64> = index.iter().zip(axes).map(|(&i, a)| a.values[i]).collect();
        let mut spec = base_wire.clone();
        for (a, (axis, value)) in axes.iter().zip(&params).enumerate() {
            set_model_parameter(
                &mut spec,
                &axis.param,
                *value,
                &join(&join("/axes", a), "param"),
            )?;
        }
        if let Some((observable, _)) = bifurcation {
            // The bifurcation observable must be sampled.
            spec.observe(observable);
        }
        let plan = plan_simulation(&spec, "/base", limits).map_err(|e| {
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
    Ok(points)
}

/// Computes point `index` of the grid: its simulation, scored by L. A
/// simulation that fails (diverges) is a failed point, not an error; only
/// cancellation and a spent `budget` (the steps the points computed by one
/// process may take together, `--max-job-steps`) are.
pub fn evaluate_point(
    plan: &SweepPlan,
    index: usize,
    cancel: &CancelToken,
    budget: &StepBudget,
) -> Result<SweepPoint, JobError> {
    let point = &plan.points[index];
    point_of(plan, index, evaluate_quietly(&point.plan, cancel, budget))
}

/// [`evaluate_point`] for several points at once, in SIMD lanes where
/// their simulations run in them: each point that `batch` lets start is
/// handed to it as it finishes, the one `evaluate_point` gives alone.
pub fn evaluate_points(
    plan: &SweepPlan,
    indices: &[usize],
    cancel: &CancelToken,
    budget: &StepBudget,
    batch: &mut Batch<'_, SweepPoint>,
) {
    let plans: Vec<&SimulationPlan> = indices.iter().map(|&i| &plan.points[i].plan).collect();
    let Batch { start, finish } = batch;
    evaluate_many_reporting(
        &plans,
        cancel,
        budget,
        &mut **start,
        &mut |k, evaluation| {
            finish(indices[k], point_of(plan, indices[k], evaluation));
        },
    );
}

/// Point `index` from its evaluation.
fn point_of(
    plan: &SweepPlan,
    index: usize,
    evaluation: Result<Evaluation, EvaluationError>,
) -> Result<SweepPoint, JobError> {
    let point = &plan.points[index];
    Ok(match evaluation {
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
        Err(e) if e.is_cancelled() || e.is_over_budget() => return Err(e.into_job_error()),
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
    run_points_batched(
        plan,
        range,
        context,
        stop,
        1,
        evaluate,
        &|indices, cancel, batch| batch.one_by_one(indices, |i| evaluate(i, cancel)),
    )
}

/// Points per rayon task when `points` of the sweep (all of them, or a
/// shard's) run in lanes: [`units_per_lane_task`]. 1 when the points do
/// not run in lanes, so that a sweep of adaptive runs keeps its finest
/// load balance.
pub fn points_per_task(plan: &SweepPlan, points: usize) -> usize {
    match plan.points.first() {
        Some(point) if runs_in_lanes(&point.plan.spec) => units_per_lane_task(points),
        _ => 1,
    }
}

/// What computes several points at once: [`evaluate_points`], or the
/// points one by one ([`Batch::one_by_one`]).
pub type PointsFn<'a> = BatchFn<'a, SweepPoint>;

/// [`run_points`], each rayon task computing `batch` points with
/// `evaluate_batch` (so that lanes can run them side by side), each point
/// checkpointed as its lane finishes it; `evaluate` recomputes a batch's
/// unfinished points one by one to name the one that panicked.
pub fn run_points_batched(
    plan: &SweepPlan,
    range: Range<usize>,
    context: &RunContext<'_>,
    stop: &CancelToken,
    batch: usize,
    evaluate: &PointFn<'_>,
    evaluate_batch: &PointsFn<'_>,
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
    run_unit_batches(
        range,
        &restored,
        context.progress,
        context.cancel,
        stop,
        batch,
        evaluate,
        evaluate_batch,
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
        kind: JobKind::Sweep,
        model: plan.model_type,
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
    let budget = StepBudget::new(plan.max_job_steps);
    let points = run_points_batched(
        plan,
        0..plan.points.len(),
        context,
        &CancelToken::new(),
        points_per_task(plan, plan.points.len()),
        &|i, cancel| evaluate_point(plan, i, cancel, &budget),
        &|indices, cancel, batch| evaluate_points(plan, indices, cancel, &budget, batch),
    )?;
    Ok(assemble(plan, points))
}
