//! The optimize job: a particle swarm over bounded model parameters that
//! minimises or maximises L (the paper's section 4), or any chaos indicator
//! the base computes (`"objective": {"indicator": "lyapunov"}` pushes the
//! largest exponent; L stays the default, and then the result has exactly
//! its former shape).
//!
//! Each evaluation is a full simulation of the base spec with the
//! particle's parameters set, scored by L; the evaluations of one
//! generation run in parallel (see [`super::pso`] for why the result is
//! still reproducible). Only small per-evaluation records are kept; the
//! best point's portrait is recomputed at the end (simulations are
//! deterministic, so this is the same portrait), which keeps memory flat
//! for large swarms.
//!
//! The pieces of [`run`] are public for a swarm whose generations are
//! split into shards across machines: [`OptimizePlan::objective`] is one
//! evaluation, [`Scored`] its outcome as it is checkpointed and carried
//! between them, and [`OptimizePlan::finish`] the result from the swarm's
//! outcome; [`super::pso::SwarmState`] carries the swarm between
//! generations. `run` is those pieces in a loop, so both give the same
//! bytes.

use super::batch::{Batch, check_shard_points, units_per_lane_task};
use super::error::{SpecError, deserialize_slice, join};
use super::indicators::{Indicator, IndicatorResults};
use super::job::{JobError, JobKind, RunContext};
use super::limits::Limits;
use super::model_type::ModelType;
use super::pso::{Generation, Goal, SwarmError, SwarmOptions, SwarmOutcome, optimise_batched};
use super::simulate::{
    Evaluation, EvaluationError, Portrait, evaluate_many_quietly, evaluate_many_reporting,
    evaluate_quietly,
};
use super::spec::{
    SimulationPlan, SimulationWire, find_parameter, plan_simulation, set_model_parameter,
};
use super::wire::Capped;
use super::work;
use crate::control::{CancelToken, StepBudget};
use crate::metric::uniformity::Uniformity;
use crate::simulate::Diagnostics;
use crate::simulate::lanes::runs_in_lanes;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(rename = "ParameterBound")]
struct BoundWire {
    param: String,
    min: f64,
    max: f64,
}

#[derive(Debug, Clone, Default, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(rename = "SwarmSpec")]
struct SwarmWire {
    particles: Option<usize>,
    iterations: Option<usize>,
    inertia: Option<f64>,
    c1: Option<f64>,
    c2: Option<f64>,
    seed: Option<u64>,
}

/// Parameters a swarm may list while it is read (eight are allowed).
const MAX_PARAMETERS_LISTED: usize = 16;

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(rename = "Objective")]
struct ObjectiveWire {
    indicator: Indicator,
}

#[derive(Debug, Clone, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(rename = "OptimizeSpec", transform = super::schema_parts::optimize_kind)]
pub(crate) struct OptimizeWire {
    #[serde(default, rename = "kind")]
    #[schemars(skip)]
    _kind: Option<serde::de::IgnoredAny>,
    base: SimulationWire,
    #[schemars(length(min = 1, max = 8))]
    parameters: Capped<BoundWire, MAX_PARAMETERS_LISTED>,
    goal: Goal,
    swarm: Option<SwarmWire>,
    shard_points: Option<usize>,
    objective: Option<ObjectiveWire>,
}

/// A bounded parameter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Bound {
    pub param: String,
    pub unit: String,
    pub min: f64,
    pub max: f64,
}

/// A checked optimisation.
#[derive(Debug, Clone, PartialEq)]
pub struct OptimizePlan {
    pub model_type: ModelType,
    /// The base simulation, into whose model each particle's parameters go.
    base: SimulationWire,
    limits: Limits,
    pub parameters: Vec<Bound>,
    pub goal: Goal,
    pub swarm: SwarmOptions,
    /// What is minimised or maximised.
    pub objective: Indicator,
    /// The unit of the objective ("1" for L and K).
    objective_unit: &'static str,
    /// Evaluations per shard when a generation is split between workers
    /// (`None`: sized from the work model). Never changes the result.
    pub shard_points: Option<usize>,
}

/// One evaluation's outcome: L with its score and diagnostics, or why it
/// failed. Serialisable, so that a shard's evaluations can be checkpointed
/// and absorbed by whichever process finishes the generation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scored {
    pub position: Vec<f64>,
    pub outcome: Result<(f64, Payload), String>,
}

impl OptimizePlan {
    pub fn evaluations(&self) -> usize {
        self.swarm.particles * self.swarm.iterations
    }

    /// How finely a generation may be cut, whatever `shard_points` asks.
    pub fn shard_limits(&self) -> super::limits::ShardLimits {
        self.limits.shards()
    }

    /// The search box, one (min, max) per parameter.
    pub fn bounds(&self) -> Vec<(f64, f64)> {
        self.parameters.iter().map(|b| (b.min, b.max)).collect()
    }

    /// The objective at `position`: its value and what the result keeps, or why
    /// it could not be computed (`Err(None)`: cancelled).
    pub fn objective(
        &self,
        position: &[f64],
        cancel: &CancelToken,
        budget: &StepBudget,
    ) -> Result<(f64, Payload), Option<String>> {
        let sim = self.plan_at(position).map_err(|e| Some(e.to_string()))?;
        self.objective_of(evaluate_quietly(&sim, cancel, budget))
    }

    /// [`OptimizePlan::objective`] at several positions at once, the
    /// five-bar's RK4 runs in SIMD lanes: each answer is the one
    /// `objective` gives alone.
    pub fn objectives(
        &self,
        positions: &[Vec<f64>],
        cancel: &CancelToken,
        budget: &StepBudget,
    ) -> Vec<Result<(f64, Payload), Option<String>>> {
        let plans: Vec<Result<SimulationPlan, String>> = positions
            .iter()
            .map(|p| self.plan_at(p).map_err(|e| e.to_string()))
            .collect();
        let runnable: Vec<&SimulationPlan> = plans.iter().flatten().collect();
        let mut evaluations = evaluate_many_quietly(&runnable, cancel, budget).into_iter();
        plans
            .iter()
            .map(|plan| match plan {
                Err(reason) => Err(Some(reason.clone())),
                Ok(_) => match evaluations.next() {
                    Some(evaluation) => self.objective_of(evaluation),
                    None => Err(None),
                },
            })
            .collect()
    }

    /// Particles per rayon task: a batch of lanes when the swarm's
    /// simulations run in them (as [`super::sweep::points_per_task`]
    /// sizes a sweep's), else one.
    /// `particles` is how many a call evaluates: the generation's, or a
    /// shard's share of it.
    pub fn particles_per_task(&self, particles: usize) -> usize {
        let centre: Vec<f64> = self
            .bounds()
            .iter()
            .map(|(lo, hi)| 0.5 * (lo + hi))
            .collect();
        match self.plan_at(&centre) {
            Ok(plan) if runs_in_lanes(&plan.spec) => units_per_lane_task(particles),
            _ => 1,
        }
    }

    /// The objective from one evaluation.
    fn objective_of(
        &self,
        evaluation: Result<Evaluation, EvaluationError>,
    ) -> Result<(f64, Payload), Option<String>> {
        match evaluation {
            Ok(e) => {
                let indicators = e.indicators.map(IndicatorResults::without_convergence);
                let value = self
                    .objective
                    .value(&e.uniformity, indicators.as_ref())
                    .ok_or_else(|| Some(format!("no {} computed", self.objective.name())))?;
                Ok((value, (e.uniformity, e.simulation.diagnostics, indicators)))
            }
            // A spent budget stops the swarm as a cancel would; the
            // caller tells the two apart by the budget ([`stopped`]).
            Err(e) if e.is_cancelled() || e.is_over_budget() => Err(None),
            Err(e) => Err(Some(e.to_string())),
        }
    }

    /// The steps all of the swarm's evaluations may take together
    /// (`--max-job-steps`).
    pub fn max_job_steps(&self) -> u64 {
        self.limits.max_job_steps
    }

    /// [`OptimizePlan::objective`] as a checkpointable record; only
    /// cancellation and a spent budget are errors.
    pub fn score(
        &self,
        position: &[f64],
        cancel: &CancelToken,
        budget: &StepBudget,
    ) -> Result<Scored, JobError> {
        self.scored(position, self.objective(position, cancel, budget), budget)
    }

    /// [`OptimizePlan::score`] at several positions at once, in SIMD lanes
    /// where the simulations run in them: each position that `batch`
    /// lets start is answered through it (by its place in `positions`) as
    /// its evaluation finishes, with what `score` gives for it alone.
    pub fn score_batch(
        &self,
        positions: &[&[f64]],
        cancel: &CancelToken,
        budget: &StepBudget,
        batch: &mut Batch<'_, Scored>,
    ) {
        let mut runnable = Vec::with_capacity(positions.len());
        let mut at = Vec::with_capacity(positions.len());
        let plans: Vec<Result<SimulationPlan, SpecError>> =
            positions.iter().map(|p| self.plan_at(p)).collect();
        for (k, plan) in plans.iter().enumerate() {
            match plan {
                Ok(plan) => {
                    runnable.push(plan);
                    at.push(k);
                }
                Err(e) if (batch.start)() => {
                    let scored = self.scored(positions[k], Err(Some(e.to_string())), budget);
                    (batch.finish)(k, scored);
                }
                Err(_) => return,
            }
        }
        let Batch { start, finish } = batch;
        evaluate_many_reporting(
            &runnable,
            cancel,
            budget,
            &mut **start,
            &mut |j, evaluation| {
                let k = at[j];
                finish(
                    k,
                    self.scored(positions[k], self.objective_of(evaluation), budget),
                );
            },
        );
    }

    /// A position's objective as a checkpointable record.
    fn scored(
        &self,
        position: &[f64],
        objective: Result<(f64, Payload), Option<String>>,
        budget: &StepBudget,
    ) -> Result<Scored, JobError> {
        match objective {
            // As the swarm records it; a non-finite number would not
            // survive the trip through JSON either.
            Ok(value) if value.0.is_finite() => Ok(Scored {
                position: position.to_vec(),
                outcome: Ok(value),
            }),
            Ok(_) => Ok(Scored {
                position: position.to_vec(),
                outcome: Err(super::pso::NOT_FINITE.to_string()),
            }),
            Err(Some(reason)) => Ok(Scored {
                position: position.to_vec(),
                outcome: Err(reason),
            }),
            Err(None) => Err(stopped(budget)),
        }
    }

    /// The simulation at one position of the swarm.
    pub(super) fn plan_at(&self, position: &[f64]) -> Result<SimulationPlan, SpecError> {
        let mut spec = self.base.clone();
        for (i, (bound, value)) in self.parameters.iter().zip(position).enumerate() {
            set_model_parameter(
                &mut spec,
                &bound.param,
                *value,
                &join(&join("/parameters", i), "param"),
            )?;
        }
        plan_simulation(&spec, "/base", &self.limits)
    }
}

/// One evaluation as the result reports it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct EvaluationOut {
    pub iteration: usize,
    pub particle: usize,
    /// Parameter values in the order of `parameters`.
    pub params: Vec<f64>,
    #[serde(rename = "L", skip_serializing_if = "Option::is_none")]
    pub l: Option<f64>,
    /// The objective's value, when it is not L.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub value: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// The best point found.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct BestOut {
    pub params: BTreeMap<String, f64>,
    #[serde(rename = "L")]
    pub l: f64,
    pub iteration: usize,
    pub particle: usize,
    pub uniformity: Uniformity,
    pub diagnostics: Diagnostics,
    pub portrait: Portrait,
    /// The objective's value, when it is not L.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub value: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub indicators: Option<IndicatorResults>,
}

/// The objective of a swarm that does not optimise L.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ObjectiveOut {
    pub indicator: Indicator,
    pub unit: String,
}

/// The result of an optimize job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct OptimizeResult {
    #[schemars(schema_with = "super::schema_parts::optimize_result_kind")]
    pub kind: JobKind,
    #[schemars(schema_with = "super::schema_parts::model_name")]
    pub model: ModelType,
    pub goal: Goal,
    pub parameters: Vec<Bound>,
    pub swarm: SwarmOptions,
    /// Absent when the objective is L; `history` and every evaluation's
    /// `value` are the objective's.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub objective: Option<ObjectiveOut>,
    pub best: BestOut,
    pub history: Vec<Generation>,
    pub evaluations: Vec<EvaluationOut>,
}

pub(super) fn parse(json: &[u8], limits: &Limits) -> Result<OptimizePlan, SpecError> {
    let wire: OptimizeWire = deserialize_slice(json, "")?;
    let base_wire = wire.base.into_base("/base")?;
    let base = plan_simulation(&base_wire, "/base", limits)?;
    let model_type = base.model_type;
    let parameters = parse_bounds(&wire.parameters.0, model_type)?;
    let swarm = parse_swarm(wire.swarm.as_ref(), limits)?;
    let evaluations = swarm.particles.saturating_mul(swarm.iterations);
    // Each evaluation costs what the base does when its steps are known in
    // advance (a parameter can change that, say the crank speed in periods:
    // the shared budget then stops the job at the same limit).
    if let Some(cost) = base.work.cost() {
        work::check_job(
            base.work.unit,
            "evaluation",
            evaluations as u64 + 1,
            cost * (evaluations as f64 + 1.0),
            cost,
            limits,
            "/swarm",
        )?;
    }
    let shard_points = check_shard_points(wire.shard_points)?;
    let objective = wire
        .objective
        .as_ref()
        .map_or(Indicator::Uniformity, |o| o.indicator);
    if !objective.computed_by(base.indicators.as_ref()) {
        return Err(SpecError::new(
            "/objective/indicator",
            format!(
                "the base computes no `{0}`: add \"indicators\": {{\"{0}\": {{}}}} to it",
                objective.name()
            ),
        ));
    }
    let objective_unit = match objective {
        Indicator::Lyapunov => model_type.exponent_unit(),
        _ => "1",
    };
    let plan = OptimizePlan {
        model_type,
        base: base_wire,
        limits: *limits,
        parameters,
        goal: wire.goal,
        swarm,
        shard_points,
        objective,
        objective_unit,
    };
    // Every corner of the box must be a valid model (a length range that
    // reaches a locking geometry is a spec error, not a run-time surprise).
    let dim = plan.parameters.len();
    for corner in 0..(1usize << dim) {
        let position: Vec<f64> = plan
            .parameters
            .iter()
            .enumerate()
            .map(|(i, b)| if corner >> i & 1 == 1 { b.max } else { b.min })
            .collect();
        plan.plan_at(&position).map_err(|e| {
            let at: Vec<String> = plan
                .parameters
                .iter()
                .zip(&position)
                .map(|(b, v)| format!("{} = {v}", b.param))
                .collect();
            let blame = plan
                .parameters
                .iter()
                .position(|b| e.errors[0].pointer.ends_with(&format!("/{}", b.param)))
                .unwrap_or(0);
            SpecError::new(
                join("/parameters", blame),
                format!("at the corner {}: {}", at.join(", "), e.errors[0].reason),
            )
        })?;
    }
    Ok(plan)
}

/// The swarm's `parameters`: one to eight of the model's, each once, with
/// finite bounds.
fn parse_bounds(
    wire_parameters: &[BoundWire],
    model_type: ModelType,
) -> Result<Vec<Bound>, SpecError> {
    if wire_parameters.is_empty() || wire_parameters.len() > 8 {
        return Err(SpecError::new(
            "/parameters",
            "give one to eight parameters",
        ));
    }
    let mut parameters = Vec::new();
    for (i, b) in wire_parameters.iter().enumerate() {
        let pointer = join("/parameters", i);
        let info = find_parameter(model_type, &b.param, &join(&pointer, "param"))?;
        if parameters.iter().any(|p: &Bound| p.param == b.param) {
            return Err(SpecError::new(
                join(&pointer, "param"),
                "each parameter may appear once",
            ));
        }
        if !(b.min.is_finite() && b.max.is_finite() && b.min < b.max) {
            return Err(SpecError::new(
                join(&pointer, "max"),
                "need finite bounds with min < max",
            ));
        }
        parameters.push(Bound {
            param: b.param.clone(),
            unit: info.unit.to_string(),
            min: b.min,
            max: b.max,
        });
    }
    Ok(parameters)
}

/// The swarm's settings, the defaults filled in, and its evaluations
/// against `--max-evaluations`.
fn parse_swarm(wire: Option<&SwarmWire>, limits: &Limits) -> Result<SwarmOptions, SpecError> {
    let s = wire.cloned().unwrap_or_default();
    let d = SwarmOptions::default();
    let swarm = SwarmOptions {
        particles: s.particles.unwrap_or(d.particles),
        iterations: s.iterations.unwrap_or(d.iterations),
        inertia: s.inertia.unwrap_or(d.inertia),
        c1: s.c1.unwrap_or(d.c1),
        c2: s.c2.unwrap_or(d.c2),
        seed: s.seed.unwrap_or(d.seed),
    };
    if swarm.particles < 1 {
        return Err(SpecError::new("/swarm/particles", "must be at least 1"));
    }
    if swarm.iterations < 1 {
        return Err(SpecError::new("/swarm/iterations", "must be at least 1"));
    }
    if !(0.0..=1.5).contains(&swarm.inertia) {
        return Err(SpecError::new("/swarm/inertia", "must lie in [0, 1.5]"));
    }
    for (name, c) in [("c1", swarm.c1), ("c2", swarm.c2)] {
        if !(0.0..=4.0).contains(&c) {
            return Err(SpecError::new(
                join("/swarm", name),
                "must lie in [0, 4] (the paper's range)",
            ));
        }
    }
    let evaluations = swarm.particles.saturating_mul(swarm.iterations);
    if evaluations > limits.max_evaluations {
        return Err(SpecError::new(
            "/swarm",
            format!(
                "{} evaluations (particles x iterations) exceed the limit of {} (--max-evaluations)",
                work::count(evaluations as u64),
                work::count(limits.max_evaluations as u64)
            ),
        ));
    }
    Ok(swarm)
}

/// Why evaluations stopped without an error of their own: the job's step
/// budget ran out (the job fails with the limit named), or it was cancelled.
fn stopped(budget: &StepBudget) -> JobError {
    if budget.is_spent() {
        JobError::Failed {
            reason: work::over_budget(budget.limit()),
        }
    } else {
        JobError::Cancelled
    }
}

/// What an evaluation keeps for the result.
pub type Payload = (Uniformity, Diagnostics, Option<IndicatorResults>);

pub(super) fn run(
    plan: &OptimizePlan,
    context: &RunContext<'_>,
) -> Result<OptimizeResult, JobError> {
    let total = plan.evaluations() as u64;
    context.progress.report(0, total);
    let budget = StepBudget::new(plan.limits.max_job_steps);
    let on_evaluated = |done: usize| context.progress.report(done as u64, total);
    let outcome = optimise_batched(
        &plan.bounds(),
        plan.goal,
        &plan.swarm,
        context.cancel,
        plan.particles_per_task(plan.swarm.particles),
        |positions: &[Vec<f64>]| plan.objectives(positions, context.cancel, &budget),
        &on_evaluated,
    )
    .map_err(|SwarmError::Cancelled| stopped(&budget))?;
    let result = plan.finish(outcome, context.cancel, &budget)?;
    context.progress.report(total, total);
    Ok(result)
}

impl OptimizePlan {
    /// The result from the swarm's outcome: the best point's portrait is
    /// computed again (a simulation is deterministic, so it is the portrait
    /// that point had), and every evaluation is listed in order.
    pub fn finish(
        &self,
        outcome: SwarmOutcome<Payload>,
        cancel: &CancelToken,
        budget: &StepBudget,
    ) -> Result<OptimizeResult, JobError> {
        let plan = self;
        let Some(best_index) = outcome.best else {
            let first = outcome
                .evaluations
                .iter()
                .find_map(|e| e.outcome.as_ref().err())
                .cloned()
                .unwrap_or_default();
            return Err(JobError::Failed {
                reason: format!("every evaluation failed; the first: {first}"),
            });
        };
        let best = &outcome.evaluations[best_index];
        let Ok((value, (uniformity, diagnostics, _))) = &best.outcome else {
            return Err(JobError::Failed {
                reason: "the best evaluation has no value".to_string(),
            });
        };
        let best_plan = plan.plan_at(&best.position).map_err(JobError::Invalid)?;
        let again = evaluate_quietly(&best_plan, cancel, budget).map_err(|e| e.into_job_error())?;
        let optimises_l = plan.objective == Indicator::Uniformity;
        Ok(OptimizeResult {
            kind: JobKind::Optimize,
            model: plan.model_type,
            goal: plan.goal,
            parameters: plan.parameters.clone(),
            swarm: plan.swarm,
            objective: (!optimises_l).then_some(ObjectiveOut {
                indicator: plan.objective,
                unit: plan.objective_unit.to_owned(),
            }),
            best: BestOut {
                params: plan
                    .parameters
                    .iter()
                    .map(|b| b.param.clone())
                    .zip(best.position.iter().copied())
                    .collect(),
                l: uniformity.l,
                iteration: best.iteration,
                particle: best.particle,
                uniformity: uniformity.clone(),
                diagnostics: diagnostics.clone(),
                portrait: again.portrait,
                value: (!optimises_l).then_some(*value),
                indicators: again.indicators,
            },
            history: outcome.history,
            evaluations: outcome
                .evaluations
                .iter()
                .map(|e| EvaluationOut {
                    iteration: e.iteration,
                    particle: e.particle,
                    params: e.position.clone(),
                    l: e.outcome.as_ref().ok().map(|o| o.1.0.l),
                    value: e
                        .outcome
                        .as_ref()
                        .ok()
                        .filter(|_| !optimises_l)
                        .map(|o| o.0),
                    error: e.outcome.as_ref().err().cloned(),
                })
                .collect(),
        })
    }
}
