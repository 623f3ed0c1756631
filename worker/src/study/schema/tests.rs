//! The schemas against the parser and the results: what one accepts the
//! other accepts, and what the worker produces the schema describes.

use super::*;
use crate::control::{CancelToken, NoProgress};
use crate::study::{Limits, ModelType, RunContext, parse, run};
use serde_json::json;
use std::f64::consts::PI;
use std::path::{Path, PathBuf};

/// One schema of the document, compiled: boon keeps what it compiles in a
/// `Schemas` and names each schema by an index into it.
struct Validator {
    schemas: boon::Schemas,
    index: boon::SchemaIndex,
}

/// Where the document is said to live; only a name for the references to
/// resolve against, as the document is handed over whole and nothing is
/// loaded.
const DOCUMENT: &str = "http://chaoslab.invalid/openapi.json";

/// A validator of `name` with every component beside it, so that the
/// `#/components/schemas/...` references resolve as in the document.
fn validator(name: &str) -> Validator {
    let document = json!({ "components": { "schemas": components().expect("no clash") } });
    let mut compiler = boon::Compiler::new();
    compiler.set_default_draft(boon::Draft::V2020_12);
    compiler
        .add_resource(DOCUMENT, document)
        .expect("the document is a schema resource");
    let mut schemas = boon::Schemas::new();
    let index = compiler
        .compile(
            &format!("{DOCUMENT}#{DEFINITIONS_PATH}/{name}"),
            &mut schemas,
        )
        .unwrap_or_else(|e| panic!("{name} is not a valid schema: {e:#}"));
    Validator { schemas, index }
}

/// Every failed keyword under `value`, each with where in `value` it
/// failed; empty when `value` satisfies the schema.
fn violations(validator: &Validator, value: &Value) -> Vec<String> {
    fn leaves(error: &boon::ValidationError<'_, '_>, out: &mut Vec<String>) {
        if error.causes.is_empty() {
            out.push(format!("{} at '{}'", error.kind, error.instance_location));
        }
        for cause in &error.causes {
            leaves(cause, out);
        }
    }
    let mut out = Vec::new();
    if let Err(error) = validator.schemas.validate(value, validator.index) {
        leaves(&error, &mut out);
    }
    out
}

fn examples_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples")
}

/// Every spec in `examples/`, by file name.
pub(crate) fn examples() -> Vec<(String, Value)> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(examples_dir()).expect("examples/") {
        let path = entry.expect("entry").path();
        if path.extension().is_some_and(|e| e == "json") {
            let text = std::fs::read_to_string(&path).expect("readable");
            let name = path
                .file_name()
                .expect("name")
                .to_string_lossy()
                .into_owned();
            out.push((name, serde_json::from_str(&text).expect("JSON")));
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    assert!(out.len() >= 10, "examples/ holds the paper's studies");
    out
}

#[test]
fn the_two_contracts_describe_every_shared_name_alike() {
    let all = components().expect("no clash");
    for name in [
        "JobSpec",
        "SimulateSpec",
        "SweepSpec",
        "OptimizeSpec",
        "AnalyzeSpec",
        "Simulation",
        "Model",
        "Time",
        "Result",
        "FieldError",
    ] {
        assert!(all.contains_key(name), "{name} missing: {:?}", all.keys());
    }
}

#[test]
fn every_example_parses_and_validates() {
    let spec = validator("JobSpec");
    for (name, example) in examples() {
        parse(&example, &Limits::default()).unwrap_or_else(|e| panic!("{name}: {e}"));
        let errors = violations(&spec, &example);
        assert!(errors.is_empty(), "{name}: {errors:#?}");
    }
}

#[test]
fn the_time_unit_and_the_stabilisation_preset_are_in_the_schema() {
    // The published contract once left these out and refused the
    // paper's own studies.
    let spec = validator("JobSpec");
    for good in [
        json!({"kind": "simulate", "model": {"type": "duffing"},
               "time": {"duration": 10, "unit": "periods"}}),
        json!({"kind": "simulate", "model": {"type": "five_bar"},
               "integrator": {"method": "rk4", "step": 1e-5,
                              "stabilisation": {"type": "baumgarte", "preset": "paper"}},
               "time": {"duration": 0.01}}),
        json!({"kind": "optimize", "base": {"model": {"type": "duffing"}},
               "parameters": [{"param": "F", "min": 0.2, "max": 0.6}], "goal": "minimize",
               "swarm": {"particles": 2, "iterations": 2, "seed": 3}}),
    ] {
        parse(&good, &Limits::default()).unwrap_or_else(|e| panic!("{good}: {e}"));
        assert!(violations(&spec, &good).is_empty(), "{good}");
    }
}

#[test]
fn bad_specs_are_refused_by_the_parser_and_the_schema_alike() {
    let spec = validator("JobSpec");
    let simulate = |patch: Value| {
        let mut s = json!({"kind": "simulate", "model": {"type": "duffing"},
                           "time": {"duration": 10}});
        for (k, v) in patch.as_object().expect("object") {
            s[k] = v.clone();
        }
        s
    };
    let base = json!({"model": {"type": "duffing"}, "time": {"duration": 10}});
    let bad = [
        json!({"model": {"type": "duffing"}}),
        json!({"kind": "simulated", "model": {"type": "duffing"}}),
        json!({"kind": 3, "model": {"type": "duffing"}}),
        json!([1, 2]),
        simulate(json!({"colour": "red"})),
        simulate(json!({"model": {"type": "pendulum"}})),
        simulate(json!({"model": {"F": 0.4}})),
        simulate(json!({"model": {"type": "duffing", "mass": 1}})),
        simulate(json!({"model": {"type": "duffing", "F": "large"}})),
        simulate(json!({"model": {"type": "duffing", "F": [1]}})),
        simulate(json!({"integrator": {"method": "euler"}})),
        simulate(json!({"integrator": {"step": 0.1}})),
        simulate(json!({"time": {"duration": 10, "unit": "hours"}})),
        simulate(json!({"time": {"transient": 1}})),
        simulate(json!({"time": {"duration": "long"}})),
        simulate(json!({"sampling": {"every": 1, "often": true}})),
        simulate(json!({"portrait": {"x": "x", "scale": "log"}})),
        simulate(json!({"observables": "x"})),
        simulate(json!({"indicators": {"fractal_dimension": {}}})),
        simulate(json!({"indicators": {"lyapunov": {"exponents": -1}}})),
        json!({"kind": "simulate", "model": {"type": "five_bar"},
               "integrator": {"method": "rk4", "stabilisation": {"type": "baumgarte", "preset": "fast"}}}),
        json!({"kind": "simulate", "model": {"type": "five_bar"},
               "integrator": {"method": "rk4", "stabilisation": {"type": "lagrange"}}}),
        json!({"kind": "sweep", "base": base.clone(), "axes": []}),
        json!({"kind": "sweep", "base": base.clone(),
               "axes": [{"param": "F", "values": [0.1]}, {"param": "r", "values": [1]},
                        {"param": "k", "values": [1]}, {"param": "s", "values": [1]}]}),
        json!({"kind": "sweep", "base": base.clone(), "axes": [{"param": "F", "values": ["a"]}]}),
        json!({"kind": "sweep", "base": base.clone(), "axes": [{"values": [0.1]}]}),
        json!({"kind": "sweep", "base": {"kind": "simulate", "model": {"type": "duffing"}},
               "axes": [{"param": "F", "values": [0.1]}]}),
        json!({"kind": "sweep", "base": base.clone(), "axes": [{"param": "F", "values": [0.1]}],
               "bifurcation": {}}),
        json!({"kind": "optimize", "base": base.clone(), "goal": "minimize", "parameters": []}),
        json!({"kind": "optimize", "base": base.clone(), "goal": "sideways",
               "parameters": [{"param": "F", "min": 0.2, "max": 0.6}]}),
        json!({"kind": "optimize", "base": base.clone(), "goal": "minimize",
               "parameters": [{"param": "F", "min": 0.2}]}),
        json!({"kind": "optimize", "base": base.clone(), "goal": "minimize",
               "parameters": [{"param": "F", "min": 0.2, "max": 0.6}], "swarm": {"particles": -2}}),
        json!({"kind": "optimize", "base": base.clone(), "goal": "minimize",
               "parameters": [{"param": "F", "min": 0.2, "max": 0.6}],
               "objective": {"indicator": "beauty"}}),
        json!({"kind": "analyze", "points": [[0, 1], ["a", 2]]}),
        json!({"kind": "analyze", "points": [[0, 1]], "scale": "log"}),
        json!({"kind": "analyze", "series": {"t": [0, 1, 2]}}),
        json!({"kind": "analyze", "points": [[0, 1]], "extra": 1}),
    ];
    for spec_value in bad {
        assert!(
            parse(&spec_value, &Limits::default()).is_err(),
            "the parser takes {spec_value}"
        );
        assert!(
            !violations(&spec, &spec_value).is_empty(),
            "the schema takes {spec_value}"
        );
    }
}

/// The spec shortened to a few milliseconds of work: the shape of its
/// result is what is checked, not its numbers.
fn shortened(spec: &Value) -> Value {
    let mut spec = spec.clone();
    let model_type = spec
        .pointer("/model/type")
        .or_else(|| spec.pointer("/base/model/type"))
        .and_then(Value::as_str)
        .map(str::to_owned);
    let simulation = if spec.get("base").is_some() {
        &mut spec["base"]
    } else {
        &mut spec
    };
    if let Some(model_type) = model_type {
        let periods = simulation.pointer("/time/unit") == Some(&json!("periods"));
        // A section keeps one sample a period: enough periods for the
        // 0-1 test's 100 samples.
        let poincare = simulation.pointer("/sampling/poincare") == Some(&json!(true));
        let duration = match model_type.as_str() {
            _ if poincare => json!(if periods { 120.0 } else { 240.0 * PI }),
            _ if periods => json!(3),
            "logistic" | "henon" => json!(300),
            "five_bar" => json!(0.5),
            _ => json!(40),
        };
        let mut time = json!({"transient": 0, "duration": duration});
        if periods {
            time["unit"] = json!("periods");
        }
        simulation["time"] = time;
        if simulation.pointer("/sampling/count").is_some() {
            simulation["sampling"] = json!({"count": 300});
        }
        if simulation.pointer("/integrator/method") == Some(&json!("dopri5")) {
            simulation["integrator"]["rtol"] = json!(1e-6);
            simulation["integrator"]["atol"] = json!(1e-6);
        }
    }
    if let Some(axes) = spec.get_mut("axes").and_then(Value::as_array_mut) {
        for axis in axes {
            if let Some(values) = axis.get_mut("values").and_then(Value::as_array_mut) {
                values.truncate(2);
            } else {
                axis["count"] = json!(2);
            }
        }
    }
    if spec.get("kind") == Some(&json!("optimize")) {
        let seed = spec.pointer("/swarm/seed").cloned().unwrap_or(json!(1));
        spec["swarm"] = json!({"particles": 2, "iterations": 2, "seed": seed});
    }
    spec
}

fn result_of(spec: &Value) -> Value {
    let job = parse(spec, &Limits::default()).unwrap_or_else(|e| panic!("{spec}: {e}"));
    let cancel = CancelToken::new();
    let context = RunContext {
        progress: &NoProgress,
        cancel: &cancel,
        checkpoint: None,
    };
    let output = run(&job, context).unwrap_or_else(|e| panic!("{spec}: {e}"));
    serde_json::to_value(&output.result).expect("serialises")
}

#[test]
fn the_results_of_every_example_and_every_model_validate() {
    let result = validator("Result");
    let mut specs: Vec<(String, Value)> = examples()
        .into_iter()
        .map(|(name, spec)| (name, shortened(&spec)))
        .collect();
    // Every model simulated with its defaults, indicators included where
    // the model has them.
    for model in ModelType::ALL {
        let mut spec = json!({"kind": "simulate", "model": {"type": model.name()}});
        spec = shortened(&spec);
        specs.push((format!("{} defaults", model.name()), spec.clone()));
        spec["indicators"] = json!({"lyapunov": {}, "permutation_entropy": {}});
        specs.push((format!("{} indicators", model.name()), spec));
    }
    let mut kinds = std::collections::BTreeSet::new();
    for (name, spec) in specs {
        let value = result_of(&spec);
        kinds.insert(value["kind"].as_str().expect("kind").to_owned());
        let errors = violations(&result, &value);
        assert!(errors.is_empty(), "{name}: {errors:#?}");
        // And the schema is not vacuous: a result without its kind's
        // required fields is refused.
        let mut broken = value.clone();
        if let Some(object) = broken.as_object_mut() {
            object.remove(if value["kind"] == "analyze" {
                "uniformity"
            } else {
                "model"
            });
        }
        assert!(
            !violations(&result, &broken).is_empty(),
            "{name}: broken result accepted"
        );
    }
    assert_eq!(
        kinds.into_iter().collect::<Vec<_>>(),
        ["analyze", "optimize", "simulate", "sweep"]
    );
}
