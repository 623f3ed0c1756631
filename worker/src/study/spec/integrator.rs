//! The integrator part of a simulation spec: which method advances the
//! model, with which settings, and the five-bar's drift control.
//!
//! Each method takes only its own fields (RK4 a fixed `step`, dopri5 its
//! tolerances and bounds), the model's defaults fill in what is left out
//! (`defaults`), and the paper's Baumgarte preset is resolved here, once
//! the step it is tied to is known. A child of the spec because only
//! [`super::plan_simulation`] reads it.

use super::positive;
use crate::integrate::{Dopri5Options, Method};
use crate::model::Stabilisation;
use crate::study::defaults;
use crate::study::error::{SpecError, join};
use crate::study::limits::Limits;
use crate::study::model_type::ModelType;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
#[schemars(rename = "Method")]
pub(super) enum MethodName {
    Rk4,
    Dopri5,
}

#[derive(Debug, Clone, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(rename = "Integrator")]
pub(super) struct IntegratorWire {
    method: MethodName,
    pub(super) step: Option<f64>,
    rtol: Option<f64>,
    atol: Option<f64>,
    min_step: Option<f64>,
    max_step: Option<f64>,
    max_steps: Option<u64>,
    stabilisation: Option<StabilisationWire>,
}

/// The five-bar's drift control as a job states it. Baumgarte takes either
/// both constants or a named preset, which is resolved once the step is
/// known ([`resolve_stabilisation`]).
#[derive(Debug, Clone, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
#[schemars(rename = "Stabilisation")]
enum StabilisationWire {
    None,
    Baumgarte {
        alpha: Option<f64>,
        beta: Option<f64>,
        /// A named set of constants; the one there is, `paper`, is the
        /// paper's Phi'' = -(2/h) Phi' - (1/h) Phi for RK4 with step h.
        #[schemars(schema_with = "crate::study::schema_parts::preset")]
        preset: Option<String>,
    },
    Projection,
}

/// The stabilisation a checked spec asks for. The paper's preset is tied
/// to a fixed step: with RK4 it is [`Stabilisation::paper`] of the step in
/// use (given or default); dopri5 has no fixed step, so the preset is
/// refused there rather than guessed from a tolerance.
fn resolve_stabilisation(
    wire: &StabilisationWire,
    method: &Method,
    pointer: &str,
) -> Result<Stabilisation, SpecError> {
    Ok(match *wire {
        StabilisationWire::None => Stabilisation::None,
        StabilisationWire::Projection => Stabilisation::Projection,
        StabilisationWire::Baumgarte {
            alpha,
            beta,
            preset: None,
        } => {
            let constant = |name: &str, value: Option<f64>| match value {
                Some(v) if v.is_finite() && v >= 0.0 => Ok(v),
                Some(_) => Err(SpecError::new(
                    join(pointer, name),
                    "must be a non-negative finite number",
                )),
                None => Err(SpecError::new(
                    join(pointer, name),
                    "missing: give `alpha` and `beta` (1/s), or `\"preset\": \"paper\"`",
                )),
            };
            Stabilisation::Baumgarte {
                alpha: constant("alpha", alpha)?,
                beta: constant("beta", beta)?,
            }
        }
        StabilisationWire::Baumgarte {
            alpha,
            beta,
            preset: Some(ref preset),
        } => {
            if preset != "paper" {
                return Err(SpecError::new(
                    join(pointer, "preset"),
                    format!("unknown preset `{preset}`: the one preset is `paper`"),
                ));
            }
            if let Some(name) = [("alpha", alpha), ("beta", beta)]
                .into_iter()
                .find_map(|(name, v)| v.map(|_| name))
            {
                return Err(SpecError::new(
                    join(pointer, name),
                    "give either a `preset` or the constants `alpha` and `beta`, not both",
                ));
            }
            match *method {
                Method::Rk4 { step } => Stabilisation::paper(step),
                Method::Dopri5(_) => {
                    return Err(SpecError::new(
                        join(pointer, "preset"),
                        "the paper's constants (alpha = 1/h, beta = sqrt(1/h)) belong to RK4's fixed \
                         step h; dopri5 has none: use rk4, or give `alpha` and `beta`",
                    ));
                }
            }
        }
    })
}

/// The integrator and the drift control: the model's defaults without an
/// `integrator`, else the method given with only the fields that method
/// takes.
pub(super) fn plan_integrator(
    wire: Option<&IntegratorWire>,
    model_type: ModelType,
    pointer: &str,
    limits: &Limits,
) -> Result<(Method, Stabilisation), SpecError> {
    let Some(i) = wire else {
        return Ok(defaults::integrator(
            model_type,
            limits.max_steps_per_simulation,
        ));
    };
    if model_type.is_map() {
        return Err(SpecError::new(
            pointer,
            format!(
                "the {} map is iterated, not integrated: leave the integrator out",
                model_type.name()
            ),
        ));
    }
    let at = |field| join(pointer, field);
    if i.stabilisation.is_some() && model_type != ModelType::FiveBar {
        return Err(SpecError::new(
            at("stabilisation"),
            "only a constrained model (five_bar) has constraints to stabilise",
        ));
    }
    let method = match i.method {
        MethodName::Rk4 => {
            for (name, given) in [
                ("rtol", i.rtol.is_some()),
                ("atol", i.atol.is_some()),
                ("min_step", i.min_step.is_some()),
                ("max_step", i.max_step.is_some()),
                ("max_steps", i.max_steps.is_some()),
            ] {
                if given {
                    return Err(SpecError::new(
                        at(name),
                        "applies to dopri5 only; rk4 takes a fixed `step`",
                    ));
                }
            }
            let step = match i.step {
                Some(h) => positive(h, &at("step"))?,
                None => defaults::rk4_step(model_type),
            };
            Method::Rk4 { step }
        }
        MethodName::Dopri5 => {
            if i.step.is_some() {
                return Err(SpecError::new(
                    at("step"),
                    "dopri5 chooses its own steps: give rtol and atol (and optionally max_step)",
                ));
            }
            let defaults = Dopri5Options::default();
            let max_steps = i.max_steps.unwrap_or(limits.max_steps_per_simulation);
            if max_steps > limits.max_steps_per_simulation {
                return Err(SpecError::new(
                    at("max_steps"),
                    format!(
                        "exceeds the limit of {} steps per simulation",
                        limits.max_steps_per_simulation
                    ),
                ));
            }
            let options = Dopri5Options {
                rtol: i.rtol.unwrap_or(defaults.rtol),
                atol: i.atol.unwrap_or(defaults.atol),
                initial_step: None,
                min_step: i.min_step.unwrap_or(defaults.min_step),
                max_step: i.max_step.unwrap_or(defaults.max_step),
                max_steps,
            };
            options
                .check()
                .map_err(|(name, reason)| SpecError::new(at(name), reason))?;
            Method::Dopri5(options)
        }
    };
    let stabilisation = match &i.stabilisation {
        None => defaults::STABILISATION,
        Some(wire) => resolve_stabilisation(wire, &method, &at("stabilisation"))?,
    };
    Ok((method, stabilisation))
}
