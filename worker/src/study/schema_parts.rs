//! The hand-written pieces of the contract's JSON Schemas: what the
//! `schemars` derives of the spec and result types call for where serde's
//! attributes cannot say it (a job's `kind` fixed to its name, a model
//! named from the model table, the one stabilisation preset).
//!
//! Beneath the job kinds, which name these in their attributes, and
//! reading nothing but the kinds' and the models' names; the schemas
//! themselves are gathered above the kinds, in `schema`.

use super::job::JobKind;
use super::model_type::ModelType;
use schemars::{Schema, SchemaGenerator, json_schema};
use serde_json::{Map, Value};

/// Sets `properties.<name>` to `{"const": value}` and makes it required.
pub(crate) fn add_const_property(schema: &mut Schema, name: &str, value: &str) {
    let Some(object) = schema.as_object_mut() else {
        return;
    };
    let properties = object
        .entry("properties")
        .or_insert_with(|| Value::Object(Map::new()));
    if let Some(properties) = properties.as_object_mut() {
        // The kind goes first, where a reader looks for it.
        let mut ordered = Map::new();
        ordered.insert(name.to_owned(), serde_json::json!({ "const": value }));
        ordered.extend(std::mem::take(properties));
        *properties = ordered;
    }
    let required = object
        .entry("required")
        .or_insert_with(|| Value::Array(Vec::new()));
    if let Some(required) = required.as_array_mut()
        && !required.iter().any(|r| r == name)
    {
        required.insert(0, Value::String(name.to_owned()));
    }
}

pub(crate) fn sweep_kind(schema: &mut Schema) {
    add_const_property(schema, "kind", JobKind::Sweep.name());
}

pub(crate) fn optimize_kind(schema: &mut Schema) {
    add_const_property(schema, "kind", JobKind::Optimize.name());
}

pub(crate) fn analyze_kind(schema: &mut Schema) {
    add_const_property(schema, "kind", JobKind::Analyze.name());
}

fn constant(value: &str) -> Schema {
    json_schema!({ "type": "string", "const": value })
}

pub(crate) fn simulate_result_kind(_: &mut SchemaGenerator) -> Schema {
    constant(JobKind::Simulate.name())
}

pub(crate) fn sweep_result_kind(_: &mut SchemaGenerator) -> Schema {
    constant(JobKind::Sweep.name())
}

pub(crate) fn optimize_result_kind(_: &mut SchemaGenerator) -> Schema {
    constant(JobKind::Optimize.name())
}

pub(crate) fn analyze_result_kind(_: &mut SchemaGenerator) -> Schema {
    constant(JobKind::Analyze.name())
}

/// A model's name, as results carry it.
pub(crate) fn model_name(_: &mut SchemaGenerator) -> Schema {
    json_schema!({
        "type": "string",
        "enum": ModelType::ALL.map(ModelType::name),
    })
}

/// The Baumgarte preset: one name, `paper`, the parser's only one.
pub(crate) fn preset(_: &mut SchemaGenerator) -> Schema {
    json_schema!({
        "type": ["string", "null"],
        "enum": ["paper", null],
        "description": "The paper's constants for RK4's step h: alpha = 1/h, beta = sqrt(1/h) (instead of `alpha` and `beta`; refused with dopri5).",
    })
}
