//! The JSON Schemas of the v1 contract, derived from the types that parse
//! and produce it.
//!
//! A spec is read by hand-shaped serde wire structs (`spec`, `sweep`,
//! `optimize`, `analyze`, `indicators`) with a few bounded readers of our
//! own (`wire`: capped lists, the model object, large arrays kept as raw
//! text). Those wire structs ARE the description: each derives
//! `schemars::JsonSchema` beside `Deserialize`, so serde's own attributes
//! (`deny_unknown_fields`, renames, tags) shape both, and the few types
//! serde does not describe carry a hand-written `JsonSchema` impl next to
//! their reader (`Capped`, `ModelObject` in `wire.rs`; raw arrays say what
//! they hold with `#[schemars(with = ...)]`). Rules that only the checked
//! plan can see (a step against a limit, one of `every`/`count`/`poincare`,
//! observables of the chosen model) stay out of the schema; the tests below
//! hold the two together: every example spec parses and validates, and a
//! set of bad specs is refused by both wherever a schema can say why.
//!
//! Results are the worker's `Serialize` types, described under serde's
//! serialising contract (a field is required unless it may be skipped).
//! [`components`] gathers both sets under OpenAPI's `#/components/schemas/`
//! for the server's generated document.
//!
//! This module reads every job kind's wire struct and the whole
//! [`JobResult`], so it sits on top, beside `study` itself; the pieces
//! those types' derives call for (a `kind` made constant, a model's name)
//! are beneath the kinds, in `schema_parts`, so that no kind reads the
//! module that reads it.

use super::job::JobKind;
use super::schema_parts::add_const_property;
use super::spec::SimulationWire;
use super::{JobResult, analyze, optimize, sweep};
use schemars::generate::{Contract, SchemaSettings};
use schemars::{JsonSchema, Schema, SchemaGenerator, json_schema};
use serde_json::{Map, Value};
use std::borrow::Cow;

/// Where the definitions live in the OpenAPI document.
pub const DEFINITIONS_PATH: &str = "/components/schemas";

/// A simulate job: a [`SimulationWire`] with its `kind`.
struct SimulateSpec;

impl JsonSchema for SimulateSpec {
    fn schema_name() -> Cow<'static, str> {
        "SimulateSpec".into()
    }
    fn json_schema(generator: &mut SchemaGenerator) -> Schema {
        let mut schema = SimulationWire::json_schema(generator);
        if let Some(object) = schema.as_object_mut() {
            object.remove("title");
            object.insert(
                "description".into(),
                "One simulation: a model, how it is integrated and sampled, the portrait L is computed on, and optional chaos indicators.".into(),
            );
        }
        add_const_property(&mut schema, "kind", JobKind::Simulate.name());
        schema
    }
}

/// Any job spec: one of the four kinds, told apart by `kind`.
struct JobSpec;

impl JsonSchema for JobSpec {
    fn schema_name() -> Cow<'static, str> {
        "JobSpec".into()
    }
    fn json_schema(generator: &mut SchemaGenerator) -> Schema {
        let kinds = [
            (JobKind::Simulate, generator.subschema_for::<SimulateSpec>()),
            (
                JobKind::Sweep,
                generator.subschema_for::<sweep::SweepWire<'static>>(),
            ),
            (
                JobKind::Optimize,
                generator.subschema_for::<optimize::OptimizeWire>(),
            ),
            (
                JobKind::Analyze,
                generator.subschema_for::<analyze::AnalyzeWire<'static>>(),
            ),
        ];
        let mapping: Map<String, Value> = kinds
            .iter()
            .map(|(kind, reference)| {
                (
                    kind.name().to_owned(),
                    reference.get("$ref").cloned().unwrap_or(Value::Null),
                )
            })
            .collect();
        json_schema!({
            "description": "A job spec; checked completely before it is stored (422 with field errors otherwise).",
            "oneOf": kinds.iter().map(|(_, r)| r.clone()).collect::<Vec<_>>(),
            "discriminator": { "propertyName": "kind", "mapping": mapping },
        })
    }
}

fn generator(contract: Contract) -> SchemaGenerator {
    SchemaSettings::draft2020_12()
        .with(|s| {
            s.definitions_path = DEFINITIONS_PATH.into();
            s.contract = contract;
            s.meta_schema = None;
        })
        .into_generator()
}

/// Why two descriptions of one name could not be merged.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("the schema `{name}` is described twice, differently")]
pub struct SchemaClash {
    pub name: String,
}

/// Every schema of the contract by name: `JobSpec` (and its parts, under
/// the deserialising contract), `Result` (and its parts, under the
/// serialising one) and `FieldError`.
///
/// # Errors
/// [`SchemaClash`] when the two contracts describe one name differently:
/// a type then needs a distinct name in one of them.
pub fn components() -> Result<Map<String, Value>, SchemaClash> {
    let mut spec = generator(Contract::Deserialize);
    spec.subschema_for::<JobSpec>();
    let mut result = generator(Contract::Serialize);
    result.subschema_for::<JobResult>();
    result.subschema_for::<super::error::FieldError>();
    let mut all = spec.take_definitions(true);
    for (name, schema) in result.take_definitions(true) {
        match all.get(&name) {
            Some(existing) if *existing != schema => return Err(SchemaClash { name }),
            _ => {
                all.insert(name, schema);
            }
        }
    }
    Ok(all)
}

#[cfg(test)]
mod tests;
