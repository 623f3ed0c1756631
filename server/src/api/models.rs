//! `GET /v1/models`: the models, their parameters, units and defaults.
//!
//! The answer is the worker's own description of its models (the same
//! tables its spec parser checks against), so the API can never advertise
//! a parameter the worker does not accept. It never changes while the
//! server runs, so it is rendered once.

use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};
use chaoslab_worker::model::ParameterInfo;
use chaoslab_worker::study::ModelType;
use serde::Serialize;
use std::sync::OnceLock;

#[derive(Debug, Serialize)]
struct Observable {
    name: &'static str,
    unit: &'static str,
}

#[derive(Debug, Serialize)]
struct ModelOut {
    #[serde(rename = "type")]
    model_type: &'static str,
    parameters: &'static [ParameterInfo],
    observables: Vec<Observable>,
    default_portrait: &'static [&'static str],
}

#[derive(Debug, Serialize)]
struct Models {
    models: Vec<ModelOut>,
}

fn render() -> Vec<u8> {
    let models = Models {
        models: ModelType::ALL
            .into_iter()
            .map(|m| ModelOut {
                model_type: m.name(),
                parameters: m.parameters(),
                observables: m
                    .observables()
                    .iter()
                    .map(|&name| Observable {
                        name,
                        unit: m.unit(name),
                    })
                    .collect(),
                default_portrait: m.default_portrait(),
            })
            .collect(),
    };
    serde_json::to_vec(&models).unwrap_or_default()
}

/// `GET /v1/models`
pub async fn list() -> Response {
    static BODY: OnceLock<Vec<u8>> = OnceLock::new();
    let body = BODY.get_or_init(render).clone();
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/json"),
        )],
        body,
    )
        .into_response()
}

#[cfg(test)]
mod tests {
    #[test]
    fn every_model_is_described_with_units() {
        let value: serde_json::Value = serde_json::from_slice(&super::render()).expect("json");
        let models = value["models"].as_array().expect("array");
        let names: Vec<&str> = models.iter().filter_map(|m| m["type"].as_str()).collect();
        assert_eq!(
            names,
            ["five_bar", "duffing", "logistic", "henon", "lorenz"]
        );
        let five_bar = &models[0];
        assert!(
            five_bar["parameters"]
                .as_array()
                .expect("parameters")
                .iter()
                .any(|p| p["name"] == "l3" && p["unit"] == "m")
        );
        assert!(
            five_bar["observables"]
                .as_array()
                .expect("observables")
                .iter()
                .any(|o| o["name"] == "x4_dm" && o["unit"] == "dm")
        );
        assert_eq!(models[2]["default_portrait"], serde_json::json!(["x"]));
        let lorenz = &models[4];
        assert_eq!(
            lorenz["observables"]
                .as_array()
                .expect("observables")
                .iter()
                .filter_map(|o| o["name"].as_str())
                .collect::<Vec<_>>(),
            ["t", "x", "y", "z"]
        );
        assert!(
            lorenz["parameters"]
                .as_array()
                .expect("parameters")
                .iter()
                .any(|p| p["name"] == "beta"
                    && (p["default"].as_f64().expect("default") - 8.0 / 3.0).abs() < 1e-15)
        );
        assert!(
            models[3]["parameters"]
                .as_array()
                .expect("parameters")
                .iter()
                .any(|p| p["name"] == "b" && p["default"] == 0.3)
        );
    }
}
