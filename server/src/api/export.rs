//! `GET /v1/jobs/{id}/result` in its two representations: the stored JSON
//! (the jobs module serves it, byte for byte what `chaoslab run` prints)
//! and a CSV table of it for spreadsheets, R and pandas.
//!
//! CSV is chosen with `?format=csv` (a link can carry that) or by `Accept:
//! text/csv`; `?table=` picks one of the result's tables, the default being
//! the one most wanted for its kind. This module only decides which
//! representation a request gets and hands JSON on unchanged, so the JSON
//! path keeps its validators and gzip. A CSV table is derived from the
//! result alone, so its ETag is the result's SHA-256 with the table, and a
//! conditional request never reads the blob; writing the table is CPU work
//! on the request pool (the job service's `compute`), for results up to
//! `--max-render-bytes`,
//! with an estimate of its memory reserved against the budget.

use super::AppState;
use super::extract::ApiQuery;
use super::media;
use super::result::with_result;
use crate::conditional::etag_of;
use crate::error::ApiError;
use crate::jobs::JobId;
use axum::extract::State;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use chaoslab_render::export::{self, CsvTable, ExportError};
use serde::Deserialize;

#[derive(Debug, Deserialize)]
pub struct ResultParams {
    /// `json` (the default) or `csv`.
    format: Option<String>,
    /// CSV only: which table.
    table: Option<String>,
}

fn export_error(id: &str, e: ExportError) -> ApiError {
    match e {
        ExportError::UnknownTable { .. } => ApiError::BadRequest(e.to_string()),
        ExportError::TableNotAvailable { .. } => ApiError::Unprocessable {
            slug: "table-not-available",
            title: "The result has no such table",
            detail: e.to_string(),
        },
        ExportError::Malformed { .. } => {
            ApiError::Internal(format!("exporting job {id}'s result: {e}"))
        }
    }
}

/// Whether the request asks for CSV (an error: the query is malformed).
fn wants_csv(params: &ResultParams, headers: &HeaderMap) -> Result<bool, ApiError> {
    let csv = match params.format.as_deref() {
        Some("csv") => true,
        Some("json") => false,
        Some(other) => {
            return Err(ApiError::BadRequest(format!(
                "format `{other}`: json or csv"
            )));
        }
        None => media::preferred(headers, &["application/json", "text/csv"]) == Some("text/csv"),
    };
    if !csv && params.table.is_some() {
        return Err(ApiError::BadRequest(
            "`table` applies to CSV: add format=csv or send Accept: text/csv".into(),
        ));
    }
    Ok(csv)
}

/// `GET /v1/jobs/{id}/result`
pub async fn result(
    State(state): State<AppState>,
    id: JobId,
    ApiQuery(params): ApiQuery<ResultParams>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let csv = wants_csv(&params, &headers)?;
    let table = match params.table.as_deref() {
        None => None,
        Some(name) => Some(
            name.parse::<CsvTable>()
                .map_err(|e| ApiError::BadRequest(e.to_string()))?,
        ),
    };
    let mut response = if csv {
        csv_result(state, id, table, &headers).await?
    } else {
        super::result::json(State(state), id, headers).await?
    };
    response
        .headers_mut()
        .append(header::VARY, HeaderValue::from_static("accept"));
    Ok(response)
}

async fn csv_result(
    state: AppState,
    id: JobId,
    table: Option<CsvTable>,
    headers: &HeaderMap,
) -> Result<Response, ApiError> {
    let etag = |_, sha: String| {
        etag_of(format!("csv\n{sha}\n{}", table.map_or("default", CsvTable::name)).as_bytes())
    };
    with_result(&state, &id, headers, None, etag, |held, mut out| async {
        let task_id = id.clone();
        let (text, name) = state
            .jobs
            .with_result_json(&id, held, "writing CSV", move |value| {
                let name = match table {
                    Some(t) => t,
                    None => export::tables(value)
                        .map_err(|e| export_error(task_id.as_str(), e))?
                        .first()
                        .copied()
                        .unwrap_or(CsvTable::Portrait),
                };
                let text =
                    export::to_csv(value, table).map_err(|e| export_error(task_id.as_str(), e))?;
                Ok((text, name))
            })
            .await?;
        out.insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static(export::CONTENT_TYPE),
        );
        if let Ok(value) = HeaderValue::from_str(&format!(
            "attachment; filename=\"{id}-{}.csv\"",
            name.name()
        )) {
            out.insert(header::CONTENT_DISPOSITION, value);
        }
        Ok((StatusCode::OK, out, text).into_response())
    })
    .await
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(format: Option<&str>, table: Option<&str>) -> ResultParams {
        ResultParams {
            format: format.map(str::to_owned),
            table: table.map(str::to_owned),
        }
    }

    #[test]
    fn the_query_wins_over_accept_and_table_needs_csv() {
        let mut csv = HeaderMap::new();
        csv.insert(header::ACCEPT, HeaderValue::from_static("text/csv"));
        let none = HeaderMap::new();
        assert!(!wants_csv(&params(None, None), &none).expect("ok"));
        assert!(wants_csv(&params(None, None), &csv).expect("ok"));
        assert!(wants_csv(&params(Some("csv"), Some("grid")), &none).expect("ok"));
        assert!(!wants_csv(&params(Some("json"), None), &csv).expect("ok"));
        assert!(wants_csv(&params(None, Some("grid")), &csv).expect("ok"));
        assert!(wants_csv(&params(Some("xml"), None), &none).is_err());
        assert!(wants_csv(&params(None, Some("grid")), &none).is_err());
        assert!(wants_csv(&params(Some("json"), Some("grid")), &none).is_err());
    }
}
