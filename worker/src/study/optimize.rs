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

use super::error::{SpecError, deserialize_slice, join};
use super::indicators::{Indicator, IndicatorResults};
use super::pso::{Generation, Goal, SwarmError, SwarmOptions, optimise};
use super::simulate::{Portrait, evaluate_quietly};
use super::spec::{
    Limits, ModelType, SimulationPlan, SimulationWire, find_parameter, plan_simulation,
    set_model_parameter,
};
use super::wire::Capped;
use super::{JobError, RunContext, work};
use crate::control::StepBudget;
use crate::metric::uniformity::Uniformity;
use crate::simulate::Diagnostics;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct BoundWire {
    param: String,
    min: f64,
    max: f64,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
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

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct ObjectiveWire {
    indicator: Indicator,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct OptimizeWire {
    #[serde(default, rename = "kind")]
    _kind: Option<serde::de::IgnoredAny>,
    base: SimulationWire,
    parameters: Capped<BoundWire, MAX_PARAMETERS_LISTED>,
    goal: Goal,
    swarm: Option<SwarmWire>,
    objective: Option<ObjectiveWire>,
}

/// A bounded parameter.
#[derive(Debug, Clone, PartialEq, Serialize)]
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
}

impl OptimizePlan {
    pub fn evaluations(&self) -> usize {
        self.swarm.particles * self.swarm.iterations
    }

    /// The simulation at one position of the swarm.
    fn plan_at(&self, position: &[f64]) -> Result<SimulationPlan, SpecError> {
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
#[derive(Debug, Clone, PartialEq, Serialize)]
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
#[derive(Debug, Clone, PartialEq, Serialize)]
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
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ObjectiveOut {
    pub indicator: Indicator,
    pub unit: &'static str,
}

/// The result of an optimize job.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OptimizeResult {
    pub kind: &'static str,
    pub model: &'static str,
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
    let wire_parameters = &wire.parameters.0;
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
    let s = wire.swarm.clone().unwrap_or_default();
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

type Payload = (Uniformity, Diagnostics, Option<IndicatorResults>);

pub(super) fn run(
    plan: &OptimizePlan,
    context: &RunContext<'_>,
) -> Result<OptimizeResult, JobError> {
    let bounds: Vec<(f64, f64)> = plan.parameters.iter().map(|b| (b.min, b.max)).collect();
    let total = plan.evaluations() as u64;
    context.progress.report(0, total);
    let budget = StepBudget::new(plan.limits.max_job_steps);
    let over_budget = AtomicBool::new(false);
    let objective = |position: &[f64]| -> Result<(f64, Payload), Option<String>> {
        let sim = plan.plan_at(position).map_err(|e| Some(e.to_string()))?;
        match evaluate_quietly(&sim, context.cancel, &budget) {
            Ok(e) => {
                let indicators = e.indicators.map(IndicatorResults::without_convergence);
                let value = plan
                    .objective
                    .value(&e.uniformity, indicators.as_ref())
                    .ok_or_else(|| Some(format!("no {} computed", plan.objective.name())))?;
                Ok((value, (e.uniformity, e.simulation.diagnostics, indicators)))
            }
            Err(e) if e.is_cancelled() => Err(None),
            Err(e) if e.is_over_budget() => {
                // Stops the swarm as a cancellation would; reported below.
                over_budget.store(true, Ordering::Relaxed);
                Err(None)
            }
            Err(e) => Err(Some(e.to_string())),
        }
    };
    let on_evaluated = |done: usize| context.progress.report(done as u64, total);
    let outcome = optimise(
        &bounds,
        plan.goal,
        &plan.swarm,
        context.cancel,
        objective,
        &on_evaluated,
    )
    .map_err(|SwarmError::Cancelled| {
        if over_budget.load(Ordering::Relaxed) {
            JobError::Failed {
                reason: work::over_budget(budget.limit()),
            }
        } else {
            JobError::Cancelled
        }
    })?;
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
    let again =
        evaluate_quietly(&best_plan, context.cancel, &budget).map_err(|e| e.into_job_error())?;
    let optimises_l = plan.objective == Indicator::Uniformity;
    context.progress.report(total, total);
    Ok(OptimizeResult {
        kind: "optimize",
        model: plan.model_type.name(),
        goal: plan.goal,
        parameters: plan.parameters.clone(),
        swarm: plan.swarm,
        objective: (!optimises_l).then_some(ObjectiveOut {
            indicator: plan.objective,
            unit: plan.objective_unit,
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
