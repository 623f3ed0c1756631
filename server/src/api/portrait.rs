//! `GET /v1/jobs/{id}/portrait`: the points a job's L was computed on,
//! thinned to at most `max_points` by an even stride.
//!
//! The job service finds the portrait (stored, or recomputed for one
//! sweep point and cached); this module only parses the query and decides
//! how much of it to send.

use super::AppState;
use super::extract::ApiQuery;
use crate::error::ApiError;
use crate::jobs::JobId;
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};

#[derive(Debug, Deserialize)]
pub struct PortraitParams {
    max_points: Option<usize>,
    point: Option<usize>,
}

#[derive(Debug, Serialize)]
struct PortraitOut {
    job_id: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    point: Option<usize>,
    axes: Vec<String>,
    units: Vec<String>,
    /// Points in the full portrait.
    total_points: usize,
    /// Every `stride`-th point is returned, starting with the first.
    stride: usize,
    points: Vec<Vec<f64>>,
}

/// Every `stride`-th point, with the stride that keeps at most `max`.
pub fn decimate(points: &[Vec<f64>], max: Option<usize>) -> (usize, Vec<Vec<f64>>) {
    match max {
        Some(max) if max > 0 && points.len() > max => {
            let stride = points.len().div_ceil(max);
            (stride, points.iter().step_by(stride).cloned().collect())
        }
        _ => (1, points.to_vec()),
    }
}

/// `GET /v1/jobs/{id}/portrait`
pub async fn portrait(
    State(state): State<AppState>,
    id: JobId,
    ApiQuery(params): ApiQuery<PortraitParams>,
) -> Result<Response, ApiError> {
    if params.max_points == Some(0) {
        return Err(ApiError::BadRequest("max_points must be at least 1".into()));
    }
    let portrait = state.jobs.portrait(&id, params.point).await?;
    let total_points = portrait.points.len();
    let (stride, points) = decimate(&portrait.points, params.max_points);
    let out = PortraitOut {
        job_id: id.into_string(),
        point: params.point,
        axes: portrait.axes.clone(),
        units: portrait.units.clone(),
        total_points,
        stride,
        points,
    };
    Ok((StatusCode::OK, axum::Json(out)).into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimation_is_an_even_stride() {
        let points: Vec<Vec<f64>> = (0..10).map(|i| vec![f64::from(i)]).collect();
        assert_eq!(decimate(&points, None), (1, points.clone()));
        assert_eq!(decimate(&points, Some(20)).1.len(), 10);
        let (stride, kept) = decimate(&points, Some(4));
        assert_eq!(stride, 3);
        assert_eq!(kept, vec![vec![0.0], vec![3.0], vec![6.0], vec![9.0]]);
        assert_eq!(decimate(&points, Some(1)).1, vec![vec![0.0]]);
    }
}
