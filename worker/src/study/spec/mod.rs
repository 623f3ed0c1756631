//! The v1 simulation spec: wire shape in, checked plan out.
//!
//! Parsing happens in two stages. Serde turns the JSON into wire structs
//! whose fields are mostly optional (so the error for a wrong type names the
//! field); then [`parse_simulation`] fills in the defaults (docs/model.md
//! section 7), builds the model (which checks the physics), lays the
//! sample grid, and checks the work against the [`Limits`]. Only the plan,
//! never the wire struct, reaches the numerics.
//!
//! The model stays a JSON object until that second stage because sweeps and
//! swarms vary model parameters by name: they set one field of the base's
//! model object and plan the result again, so couplings (l2 from
//! total_length, masses from lengths) behave exactly as if the user had
//! written the varied spec by hand. Every list in the wire shape has a
//! fixed bound and the model object holds scalars only (see `wire`), so a
//! simulation's wire form stays small whatever the body held; the work it
//! asks for is counted by the `work` model before any buffer is laid out.
//!
//! The spec reads only what lies beneath it (the model table, the limits,
//! the defaults, the indicators, the work model and the bounded wire
//! readers), never a job kind: the kinds all read it. The integrator's
//! part of it, which has wire types of its own, is the child `integrator`.

use super::defaults;
use super::error::{SpecError, deserialize, echo, join};
use super::indicators::{self, IndicatorPlan, IndicatorsWire};
use super::limits::Limits;
use super::model_type::ModelType;
use super::wire::{Capped, ModelObject};
use super::work::{self, SimulationWork, amount};
use crate::integrate::Method;
use crate::metric::uniformity::{AxisScale, Resolution, UniformityOptions};
use crate::model::{
    Duffing, FiveBar, FiveBarConfig, Henon, Logistic, Lorenz, ParameterInfo, Stabilisation,
};
use crate::simulate::{Model, SampleGrid, Sampling, SimulationSpec, TimeWindow};
use serde::Deserialize;
use serde_json::Value;

mod integrator;

use integrator::{IntegratorWire, plan_integrator};

/// The unit of `transient` and `duration`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
enum TimeUnit {
    /// Seconds for flows (time units for Duffing), iterations for maps.
    #[default]
    Seconds,
    /// Crank revolutions or forcing periods: a sweep over crank speed then
    /// samples the same number of revolutions at every speed.
    Periods,
}

#[derive(Debug, Clone, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(rename = "Time")]
struct TimeWire {
    transient: Option<f64>,
    duration: f64,
    #[serde(default)]
    unit: TimeUnit,
}

#[derive(Debug, Clone, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(rename = "Sampling")]
struct SamplingWire {
    every: Option<f64>,
    count: Option<u64>,
    poincare: Option<bool>,
}

#[derive(Debug, Clone, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(rename = "PortraitSpec")]
struct PortraitWire {
    x: Option<String>,
    y: Option<String>,
    z: Option<String>,
    /// For n-D portraits: the axes in order (instead of x, y, z).
    axes: Option<Capped<String, MAX_LISTED>>,
    scale: Option<AxisScale>,
    /// Absolute resolution in the portrait's raw units (default: 1e-9 of
    /// each axis's largest magnitude).
    resolution: Option<f64>,
}

/// Names a list in a spec may hold at most (observables, portrait axes):
/// far more than any model has, far less than a body could.
pub const MAX_LISTED: usize = 64;

/// One simulation as sent: a simulate job (whose `kind` is accepted and
/// ignored here) or a sweep's or swarm's `base` (which must not have one).
#[derive(Debug, Clone, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(rename = "Simulation")]
pub struct SimulationWire {
    #[serde(default)]
    #[schemars(skip)]
    kind: Option<serde::de::IgnoredAny>,
    model: ModelObject,
    integrator: Option<IntegratorWire>,
    time: Option<TimeWire>,
    sampling: Option<SamplingWire>,
    observables: Option<Capped<String, MAX_LISTED>>,
    portrait: Option<PortraitWire>,
    indicators: Option<IndicatorsWire>,
}

impl SimulationWire {
    /// The `base` of a sweep or swarm, which is a simulation without `kind`.
    pub(crate) fn into_base(self, pointer: &str) -> Result<SimulationWire, SpecError> {
        if self.kind.is_some() {
            return Err(SpecError::new(
                join(pointer, "kind"),
                "a base is a simulation spec without `kind`",
            ));
        }
        Ok(self)
    }

    /// Makes sure `observable` is sampled (a sweep's bifurcation data).
    pub(crate) fn observe(&mut self, observable: &str) {
        let list = &mut self.observables.get_or_insert_with(|| Capped(Vec::new())).0;
        if !list.iter().any(|o| o == observable) {
            list.push(observable.to_owned());
        }
    }
}

/// The portrait on which L is computed.
#[derive(Debug, Clone, PartialEq)]
pub struct PortraitPlan {
    pub axes: Vec<String>,
    pub options: UniformityOptions,
}

/// A checked simulation, ready to run.
#[derive(Debug, Clone, PartialEq)]
pub struct SimulationPlan {
    pub model_type: ModelType,
    pub spec: SimulationSpec,
    pub portrait: PortraitPlan,
    /// The sample grid's size, checked against the limits.
    pub samples: usize,
    /// The chaos indicators beside L, if any (their Lyapunov part is also
    /// in `spec.lyapunov`, where the simulation reads it).
    pub indicators: Option<IndicatorPlan>,
    /// What it costs, indicators included, checked against `--max-steps`.
    pub work: SimulationWork,
}

impl SimulationPlan {
    /// The same simulation without its indicators: the trajectory, the
    /// samples and L are bit-for-bit the same (the tangents never steer the
    /// steps), at the plain run's cost. For recomputing a portrait.
    pub fn without_indicators(&self) -> Self {
        let mut plan = self.clone();
        plan.indicators = None;
        plan.spec.lyapunov = None;
        plan.work.weight = 1;
        plan.work.after = 0.0;
        plan
    }
}

/// The type of the model object at `pointer` (which must hold `type`).
pub fn model_type(model: &Value, pointer: &str) -> Result<ModelType, SpecError> {
    match model.as_object() {
        Some(fields) => model_type_in(fields, pointer),
        None => Err(SpecError::new(pointer, "must be an object with a `type`")),
    }
}

/// [`model_type`] of a model object's fields.
fn model_type_in(
    fields: &serde_json::Map<String, Value>,
    pointer: &str,
) -> Result<ModelType, SpecError> {
    let type_pointer = join(pointer, "type");
    match fields.get("type") {
        None => Err(SpecError::new(
            type_pointer,
            format!("missing: one of {}", ModelType::names()),
        )),
        Some(Value::String(name)) => ModelType::from_name(name).ok_or_else(|| {
            SpecError::new(
                type_pointer,
                format!(
                    "unknown model `{}`: one of {}",
                    echo(name),
                    ModelType::names()
                ),
            )
        }),
        Some(_) => Err(SpecError::new(type_pointer, "must be a string")),
    }
}

fn model_error(pointer: &str, e: crate::model::ModelError) -> SpecError {
    use crate::model::ModelError as E;
    let field = match &e {
        E::InvalidParameter { name, .. } => join(pointer, name),
        E::LoopCanLock { .. } | E::LoopCannotClose { .. } => join(pointer, "l1"),
    };
    SpecError::new(field, e.to_string())
}

fn positive(value: f64, pointer: &str) -> Result<f64, SpecError> {
    if value.is_finite() && value > 0.0 {
        Ok(value)
    } else {
        Err(SpecError::new(pointer, "must be a positive finite number"))
    }
}

/// Parses and checks one simulation (a simulate job without `kind`, or a
/// sweep's or swarm's base) found at `pointer`.
pub fn parse_simulation(
    value: &Value,
    pointer: &str,
    limits: &Limits,
) -> Result<SimulationPlan, SpecError> {
    let wire: SimulationWire = deserialize(value, pointer)?;
    plan_simulation(&wire, pointer, limits)
}

/// Checks one simulation's wire form (found at `pointer`) into a plan.
///
/// One step per part of the spec, in the order each needs the last: the
/// integrator (whose step the stabilisation preset reads), the model
/// (built with that stabilisation), the time window (in the model's
/// periods), the sampling (on that window), the portrait and observables
/// (of that model), the indicators (on those samples), and last the work
/// of it all against the limits. Defaults come from `defaults`.
pub fn plan_simulation(
    wire: &SimulationWire,
    pointer: &str,
    limits: &Limits,
) -> Result<SimulationPlan, SpecError> {
    let model_pointer = join(pointer, "model");
    let model_type = model_type_in(&wire.model.0, &model_pointer)?;
    let (method, stabilisation) = plan_integrator(
        wire.integrator.as_ref(),
        model_type,
        &join(pointer, "integrator"),
        limits,
    )?;
    let model = build_model(&wire.model, model_type, stabilisation, &model_pointer)?;
    let time_pointer = join(pointer, "time");
    let window = plan_window(wire.time.as_ref(), &model, model_type, &time_pointer)?;
    let sampling_pointer = join(pointer, "sampling");
    let (sampling, samples) = plan_sampling(
        wire.sampling.as_ref(),
        &model,
        model_type,
        &method,
        &window,
        &sampling_pointer,
        limits,
    )?;
    let (axes, options) = plan_portrait(
        wire.portrait.as_ref(),
        model_type,
        &join(pointer, "portrait"),
    )?;
    if samples < 2 {
        return Err(SpecError::new(
            sampling_pointer,
            "the portrait needs at least 2 samples to score",
        ));
    }
    let mut observables = plan_observables(
        wire.observables.as_ref(),
        model_type,
        &axes,
        &join(pointer, "observables"),
    )?;
    let indicators = indicators::parse(
        wire.indicators.as_ref(),
        &indicators::Context {
            pointer,
            subject: model_type.name(),
            observables: model_type.observables(),
            default_observable: &axes[0],
            samples,
            phase_dimension: Some(model.phase_dimension()),
            lyapunov_unit: model_type.exponent_unit(),
            duration: window.duration,
            fixed_step: match method {
                Method::Rk4 { step } if !model_type.is_map() => Some(step),
                _ => None,
            },
        },
    )?;
    if let Some(plan) = &indicators {
        for name in plan.series_observables() {
            if !observables.iter().any(|o| o == name) {
                observables.push(name.to_owned());
            }
        }
    }
    let simulation_work = SimulationWork::of(
        &method,
        window.end(),
        model_type.is_map(),
        samples,
        indicators.as_ref(),
    );
    let (blame, explain) = work_blame(wire, pointer, &window, method, model_type);
    work::check_simulation(&simulation_work, limits, &blame, &explain)?;
    Ok(SimulationPlan {
        model_type,
        spec: SimulationSpec {
            model,
            method,
            window,
            sampling,
            observables,
            lyapunov: indicators.as_ref().and_then(|i| i.lyapunov),
        },
        portrait: PortraitPlan { axes, options },
        samples,
        indicators,
        work: simulation_work,
    })
}

/// The model object read into its parameter struct and built, which
/// checks the physics.
fn build_model(
    object: &ModelObject,
    model_type: ModelType,
    stabilisation: Stabilisation,
    pointer: &str,
) -> Result<Model, SpecError> {
    let mut fields = object.0.clone();
    fields.remove("type");
    let fields = Value::Object(fields);
    let invalid = |e| model_error(pointer, e);
    Ok(match model_type {
        ModelType::FiveBar => {
            let config: FiveBarConfig = deserialize(&fields, pointer)?;
            let params = config.resolve(stabilisation).map_err(invalid)?;
            Model::FiveBar(FiveBar::new(params).map_err(invalid)?)
        }
        ModelType::Duffing => {
            let d: Duffing = deserialize(&fields, pointer)?;
            Model::Duffing(d.validated().map_err(invalid)?)
        }
        ModelType::Logistic => {
            let l: Logistic = deserialize(&fields, pointer)?;
            Model::Logistic(l.validated().map_err(invalid)?)
        }
        ModelType::Henon => {
            let h: Henon = deserialize(&fields, pointer)?;
            Model::Henon(h.validated().map_err(invalid)?)
        }
        ModelType::Lorenz => {
            let l: Lorenz = deserialize(&fields, pointer)?;
            Model::Lorenz(l.validated().map_err(invalid)?)
        }
    })
}

/// The time window in the model's own time (seconds, time units or
/// iterations), `periods` converted; whole numbers for a map.
fn plan_window(
    wire: Option<&TimeWire>,
    model: &Model,
    model_type: ModelType,
    pointer: &str,
) -> Result<TimeWindow, SpecError> {
    let window = match wire {
        None => defaults::window(model),
        Some(t) => {
            let transient = t.transient.unwrap_or(0.0);
            if !(transient.is_finite() && transient >= 0.0) {
                return Err(SpecError::new(
                    join(pointer, "transient"),
                    "must be a non-negative finite number",
                ));
            }
            positive(t.duration, &join(pointer, "duration"))?;
            let scale = match (t.unit, model.section_period()) {
                (TimeUnit::Seconds, _) => 1.0,
                (TimeUnit::Periods, Some(period)) => period,
                (TimeUnit::Periods, None) => {
                    return Err(SpecError::new(
                        join(pointer, "unit"),
                        "a map has no period: its time is counted in iterations",
                    ));
                }
            };
            let window = TimeWindow {
                transient: transient * scale,
                duration: t.duration * scale,
            };
            if !window.end().is_finite() {
                return Err(SpecError::new(
                    join(pointer, "duration"),
                    "transient + duration is too long to represent",
                ));
            }
            window
        }
    };
    if !window.end().is_finite() {
        return Err(SpecError::new(
            pointer,
            "the default window (in crank revolutions or forcing periods) is too long to represent: give `time`",
        ));
    }
    if model_type.is_map() {
        for (name, v) in [
            ("transient", window.transient),
            ("duration", window.duration),
        ] {
            if v.fract() != 0.0 {
                return Err(SpecError::new(
                    join(pointer, name),
                    "a map counts iterations: must be a whole number",
                ));
            }
        }
    }
    Ok(window)
}

/// The sampling and the number of samples it lays on the window, checked
/// against `--max-samples`.
fn plan_sampling(
    wire: Option<&SamplingWire>,
    model: &Model,
    model_type: ModelType,
    method: &Method,
    window: &TimeWindow,
    pointer: &str,
    limits: &Limits,
) -> Result<(Sampling, usize), SpecError> {
    let sampling = match wire {
        None => defaults::sampling(model_type, method),
        Some(s) => {
            let given = [
                s.every.is_some(),
                s.count.is_some(),
                s.poincare == Some(true),
            ];
            if given.iter().filter(|g| **g).count() != 1 {
                return Err(SpecError::new(
                    pointer,
                    "give exactly one of `every`, `count` or `\"poincare\": true`",
                ));
            }
            if let Some(every) = s.every {
                Sampling::Every(positive(every, &join(pointer, "every"))?)
            } else if let Some(count) = s.count {
                Sampling::Count(count)
            } else {
                Sampling::Poincare
            }
        }
    };
    let samples = if model_type.is_map() {
        let (_, _, count) = crate::simulate::map_grid(window, &sampling)
            .map_err(|e| SpecError::new(pointer, e.to_string()))?;
        count as usize
    } else {
        SampleGrid::new(window, &sampling, model.section_period())
            .map_err(|e| SpecError::new(pointer, e.to_string()))?
            .count
    };
    if samples > limits.max_samples {
        return Err(SpecError::new(
            pointer,
            format!(
                "{} samples exceed the limit of {} per simulation (--max-samples)",
                work::count(samples as u64),
                work::count(limits.max_samples as u64)
            ),
        ));
    }
    Ok((sampling, samples))
}

/// The portrait's axes (the model's default without `portrait`) and how
/// L is computed on them.
fn plan_portrait(
    wire: Option<&PortraitWire>,
    model_type: ModelType,
    pointer: &str,
) -> Result<(Vec<String>, UniformityOptions), SpecError> {
    let default_axes = || -> Vec<String> {
        model_type
            .default_portrait()
            .iter()
            .map(|s| s.to_string())
            .collect()
    };
    let (axes, options) = match wire {
        None => (default_axes(), UniformityOptions::default()),
        Some(p) => {
            let named: Vec<String> = [&p.x, &p.y, &p.z].into_iter().flatten().cloned().collect();
            let axes = match (&p.axes, named.is_empty()) {
                (Some(_), false) => {
                    return Err(SpecError::new(
                        join(pointer, "axes"),
                        "give either `axes` or `x`/`y`/`z`, not both",
                    ));
                }
                (Some(axes), true) => axes.0.clone(),
                (None, false) => named,
                (None, true) => default_axes(),
            };
            let resolution = match p.resolution {
                None => Resolution::default(),
                Some(r) => Resolution::Absolute(positive(r, &join(pointer, "resolution"))?),
            };
            (
                axes,
                UniformityOptions {
                    scale: p.scale.unwrap_or(AxisScale::Raw),
                    resolution,
                },
            )
        }
    };
    if axes.is_empty() {
        return Err(SpecError::new(pointer, "needs at least one axis"));
    }
    let known = model_type.observables();
    for (i, axis) in axes.iter().enumerate() {
        if !known.contains(&axis.as_str()) {
            let field = match (wire, i) {
                (Some(p), _) if p.axes.is_some() => join(&join(pointer, "axes"), i),
                (_, 0) => join(pointer, "x"),
                (_, 1) => join(pointer, "y"),
                _ => join(pointer, "z"),
            };
            return Err(unknown_observable(field, axis, model_type));
        }
    }
    Ok((axes, options))
}

/// The observables sampled: those listed (or the clock), then the
/// portrait's axes, each once.
fn plan_observables(
    wire: Option<&Capped<String, MAX_LISTED>>,
    model_type: ModelType,
    axes: &[String],
    pointer: &str,
) -> Result<Vec<String>, SpecError> {
    let listed: Vec<String> = match wire {
        Some(list) => {
            for (i, name) in list.0.iter().enumerate() {
                if !model_type.observables().contains(&name.as_str()) {
                    return Err(unknown_observable(join(pointer, i), name, model_type));
                }
            }
            list.0.clone()
        }
        None => vec![defaults::clock(model_type).to_owned()],
    };
    let mut observables: Vec<String> = Vec::with_capacity(listed.len() + axes.len());
    for name in listed.into_iter().chain(axes.iter().cloned()) {
        if !observables.contains(&name) {
            observables.push(name);
        }
    }
    Ok(observables)
}

fn unknown_observable(field: String, name: &str, model_type: ModelType) -> SpecError {
    SpecError::new(
        field,
        format!(
            "unknown observable `{}` for {}: one of {}",
            echo(name),
            model_type.name(),
            model_type.observables().join(", ")
        ),
    )
}

/// The field a simulation's step count is blamed on, and how the count
/// came about. A step well below the model's default (under half of it) is
/// the cause; otherwise it
/// is the longer of the transient and the duration (or the default window,
/// when no `time` was given).
fn work_blame(
    wire: &SimulationWire,
    pointer: &str,
    window: &TimeWindow,
    method: Method,
    model_type: ModelType,
) -> (String, String) {
    let time_pointer = join(pointer, "time");
    let time_field = match &wire.time {
        None => time_pointer,
        Some(t) if t.transient.unwrap_or(0.0) > t.duration => join(&time_pointer, "transient"),
        Some(_) => join(&time_pointer, "duration"),
    };
    let window_text = format!("{} + {}", amount(window.transient), amount(window.duration));
    match method {
        _ if model_type.is_map() => (time_field, format!("transient + duration = {window_text}")),
        Method::Rk4 { step } => {
            let default_step = defaults::rk4_step(model_type);
            let given_step = wire.integrator.as_ref().and_then(|i| i.step).is_some();
            let field = if given_step && step < 0.5 * default_step {
                join(&join(pointer, "integrator"), "step")
            } else {
                time_field
            };
            (field, format!("({window_text}) / step {}", amount(step)))
        }
        Method::Dopri5(_) => (
            join(&join(pointer, "integrator"), "max_steps"),
            "max_steps".to_owned(),
        ),
    }
}

/// The model's parameter named `name`, or a field error at `pointer`
/// listing the parameters there are.
pub fn find_parameter(
    model_type: ModelType,
    name: &str,
    pointer: &str,
) -> Result<&'static ParameterInfo, SpecError> {
    model_type
        .parameters()
        .iter()
        .find(|p| p.name == name)
        .ok_or_else(|| {
            let known: Vec<&str> = model_type.parameters().iter().map(|p| p.name).collect();
            SpecError::new(
                pointer,
                format!(
                    "unknown parameter `{}` for {}: one of {}",
                    echo(name),
                    model_type.name(),
                    known.join(", ")
                ),
            )
        })
}

/// Sets `param` of the model object of a simulation to `value`, checking
/// that the model has such a parameter.
pub fn set_model_parameter(
    simulation: &mut SimulationWire,
    param: &str,
    value: f64,
    pointer: &str,
) -> Result<(), SpecError> {
    let model_type = model_type_in(&simulation.model.0, "/model")?;
    find_parameter(model_type, param, pointer)?;
    let number = serde_json::Number::from_f64(value)
        .ok_or_else(|| SpecError::new(pointer, "must be a finite number"))?;
    simulation
        .model
        .0
        .insert(param.to_string(), Value::Number(number));
    Ok(())
}
