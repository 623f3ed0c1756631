//! The simulate job: one simulation, its portrait, its uniformity and the
//! chaos indicators beside it.
//!
//! The first of the job kinds, beneath the other three: a sweep's points
//! and a swarm's evaluations are [`Evaluation`]s made here, and an
//! analysis reports its points as a [`Portrait`]. It reads none of them.

use super::indicators::{IndicatorResults, evaluate as evaluate_indicators};
use super::job::{JobError, JobKind, RunContext};
use super::model_type::ModelType;
use super::spec::{PortraitPlan, SimulationPlan};
use crate::control::{CancelToken, NoProgress, Progress, StepBudget};
use crate::metric::uniformity::{PointSet, Uniformity, uniformity};
use crate::simulate::lanes::{LANES, simulate_many_reporting};
use crate::simulate::{Diagnostics, SimulateError, Simulation, SimulationSpec, simulate_within};
use serde::{Deserialize, Serialize};

/// A sampled observable with its unit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SeriesOut {
    pub name: String,
    pub unit: String,
    pub values: Vec<f64>,
}

/// The phase portrait: one point per sample, coordinates in axis order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[schemars(rename = "PhasePortrait")]
pub struct Portrait {
    pub axes: Vec<String>,
    pub units: Vec<String>,
    pub points: Vec<Vec<f64>>,
}

/// The result of a simulate job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SimulateResult {
    #[schemars(schema_with = "super::schema_parts::simulate_result_kind")]
    pub kind: JobKind,
    #[schemars(schema_with = "super::schema_parts::model_name")]
    pub model: ModelType,
    pub uniformity: Uniformity,
    pub series: Vec<SeriesOut>,
    pub portrait: Portrait,
    pub diagnostics: Diagnostics,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub indicators: Option<IndicatorResults>,
}

impl SimulateResult {
    /// The sampled series of the model's time (`t` or `n`), if the spec
    /// asked for it.
    pub fn time_series(&self) -> Option<&SeriesOut> {
        let time = self.model.clock().observable();
        self.series.iter().find(|s| s.name == time)
    }
}

/// Why one evaluation (a simulation and its score) failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EvaluationError {
    #[error(transparent)]
    Simulate(#[from] SimulateError),
    #[error("the portrait cannot be scored: {0}")]
    Metric(#[from] crate::metric::uniformity::MetricError),
}

impl EvaluationError {
    /// Converts to a job error: cancellation stays cancellation, and a
    /// spent budget names the limit.
    pub fn into_job_error(self) -> JobError {
        match self {
            EvaluationError::Simulate(SimulateError::Cancelled { .. }) => JobError::Cancelled,
            EvaluationError::Simulate(SimulateError::OverBudget { limit, .. }) => {
                JobError::Failed {
                    reason: super::work::over_budget(limit),
                }
            }
            other => JobError::Failed {
                reason: other.to_string(),
            },
        }
    }

    /// Whether the job's shared step budget ran out: the whole job stops,
    /// not only this evaluation.
    pub fn is_over_budget(&self) -> bool {
        matches!(
            self,
            EvaluationError::Simulate(SimulateError::OverBudget { .. })
        )
    }

    pub fn is_cancelled(&self) -> bool {
        matches!(
            self,
            EvaluationError::Simulate(SimulateError::Cancelled { .. })
        )
    }
}

/// The portrait points of a finished simulation.
pub fn portrait_of(simulation: &Simulation, plan: &PortraitPlan, model: ModelType) -> Portrait {
    let columns: Vec<&[f64]> = plan
        .axes
        .iter()
        .map(|a| simulation.series(a).unwrap_or(&[]))
        .collect();
    let n = columns.iter().map(|c| c.len()).min().unwrap_or(0);
    Portrait {
        axes: plan.axes.clone(),
        units: plan
            .axes
            .iter()
            .map(|a| model.unit(a).to_string())
            .collect(),
        points: (0..n)
            .map(|i| columns.iter().map(|c| c[i]).collect())
            .collect(),
    }
}

/// L of a portrait.
pub fn score(portrait: &Portrait, plan: &PortraitPlan) -> Result<Uniformity, EvaluationError> {
    let dim = portrait.axes.len();
    let coords: Vec<f64> = portrait.points.iter().flatten().copied().collect();
    let set = PointSet::new(dim, coords)?;
    Ok(uniformity(&set, &plan.options)?)
}

/// One simulation with everything computed from it: the unit of work of
/// sweeps and swarms.
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation {
    pub simulation: Simulation,
    pub portrait: Portrait,
    pub uniformity: Uniformity,
    pub indicators: Option<IndicatorResults>,
}

/// Simulates, scores and computes the indicators.
pub fn evaluate(
    plan: &SimulationPlan,
    cancel: &CancelToken,
    progress: &dyn Progress,
) -> Result<Evaluation, EvaluationError> {
    evaluate_within(plan, cancel, &StepBudget::unlimited(), progress)
}

/// [`evaluate`], charging the steps (and the series indicators' work) to a
/// job's shared budget.
pub fn evaluate_within(
    plan: &SimulationPlan,
    cancel: &CancelToken,
    budget: &StepBudget,
    progress: &dyn Progress,
) -> Result<Evaluation, EvaluationError> {
    let simulation = simulate_within(&plan.spec, cancel, budget, progress)?;
    evaluated(plan, simulation, budget)
}

/// Everything computed from a finished simulation: its portrait, L and
/// the indicators (their work charged to `budget`).
fn evaluated(
    plan: &SimulationPlan,
    mut simulation: Simulation,
    budget: &StepBudget,
) -> Result<Evaluation, EvaluationError> {
    if !budget.charge(plan.work.after_run()) {
        return Err(EvaluationError::Simulate(SimulateError::OverBudget {
            t: simulation.diagnostics.simulated,
            limit: budget.limit(),
        }));
    }
    let portrait = portrait_of(&simulation, &plan.portrait, plan.model_type);
    let uniformity = score(&portrait, &plan.portrait)?;
    let indicators = plan.indicators.as_ref().map(|indicators| {
        let lyapunov = simulation.lyapunov.take();
        evaluate_indicators(indicators, lyapunov, |name| simulation.series(name))
    });
    Ok(Evaluation {
        simulation,
        portrait,
        uniformity,
        indicators,
    })
}

pub(super) fn run(
    plan: &SimulationPlan,
    context: &RunContext<'_>,
) -> Result<SimulateResult, JobError> {
    let evaluation = evaluate(plan, context.cancel, context.progress)
        .map_err(EvaluationError::into_job_error)?;
    let series = evaluation
        .simulation
        .series
        .into_iter()
        .map(|s| SeriesOut {
            unit: plan.model_type.unit(&s.name).to_string(),
            name: s.name,
            values: s.values,
        })
        .collect();
    Ok(SimulateResult {
        kind: JobKind::Simulate,
        model: plan.model_type,
        uniformity: evaluation.uniformity,
        series,
        portrait: evaluation.portrait,
        diagnostics: evaluation.simulation.diagnostics,
        indicators: evaluation.indicators,
    })
}

/// Evaluates without progress, for sweeps and swarms (which report progress
/// per evaluation instead).
pub fn evaluate_quietly(
    plan: &SimulationPlan,
    cancel: &CancelToken,
    budget: &StepBudget,
) -> Result<Evaluation, EvaluationError> {
    evaluate_within(plan, cancel, budget, &NoProgress)
}

/// [`evaluate_quietly`] for several plans at once, the five-bar's RK4 runs
/// in SIMD lanes ([`crate::simulate::lanes`]): each answer is bit for bit
/// the one `evaluate_quietly` gives for that plan alone.
pub fn evaluate_many_quietly(
    plans: &[&SimulationPlan],
    cancel: &CancelToken,
    budget: &StepBudget,
) -> Vec<Result<Evaluation, EvaluationError>> {
    let mut answers: Vec<Option<Result<Evaluation, EvaluationError>>> =
        plans.iter().map(|_| None).collect();
    evaluate_many_reporting(plans, cancel, budget, &mut || true, &mut |i, answer| {
        answers[i] = Some(answer)
    });
    answers
        .into_iter()
        .map(|a| {
            // Every plan started, so every one was answered.
            a.unwrap_or_else(|| {
                Err(EvaluationError::Simulate(SimulateError::InvalidSampling {
                    reason: "the simulation was never run".to_string(),
                }))
            })
        })
        .collect()
}

/// [`evaluate_many_quietly`], each evaluation handed to `done` (with its
/// index in `plans`) as it finishes and `start` asked before each starts,
/// as [`simulate_many_reporting`] does for simulations.
pub fn evaluate_many_reporting(
    plans: &[&SimulationPlan],
    cancel: &CancelToken,
    budget: &StepBudget,
    start: &mut dyn FnMut() -> bool,
    done: &mut dyn FnMut(usize, Result<Evaluation, EvaluationError>),
) {
    if plans.len() < LANES {
        // Fewer than a set of lanes (a shard of one long point, say): the
        // empty lanes would cost as much as full ones, so these run alone,
        // with the same bits.
        for (i, plan) in plans.iter().enumerate() {
            if !start() {
                return;
            }
            done(i, evaluate_quietly(plan, cancel, budget));
        }
        return;
    }
    let specs: Vec<&SimulationSpec> = plans.iter().map(|p| &p.spec).collect();
    simulate_many_reporting(&specs, cancel, budget, start, &mut |i, simulation| {
        done(
            i,
            simulation
                .map_err(EvaluationError::from)
                .and_then(|s| evaluated(plans[i], s, budget)),
        )
    });
}
