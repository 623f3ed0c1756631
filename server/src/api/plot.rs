//! `GET /v1/jobs/{id}/plot`: a succeeded job's result drawn as SVG or PNG.
//!
//! The picture is a pure function of the stored result and the query, so
//! its ETag is the result's SHA-256 combined with the canonical query, and
//! a conditional request is answered from the result's metadata alone,
//! without reading the blob or drawing anything. Drawing is CPU work (a
//! large PNG takes a while): it runs on the bounded request pool
//! (the job service's `compute`), never on the async workers, for results up to
//! `--max-render-bytes`, so a burst of requests gets 503 instead of
//! piling up threads and frame buffers. The query
//! is checked before the job is looked up, so a malformed request is a 400
//! whatever state the job is in; a result that cannot be drawn as asked
//! (a kind it lacks, a sweep point out of range) is a 422 naming what it
//! has.

use super::AppState;
use super::extract::ApiQuery;
use super::media;
use super::result::with_result;
use crate::conditional::etag_of;
use crate::error::ApiError;
use crate::jobs::JobId;
use crate::jobs::result::HeldResult;
use axum::extract::State;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use chaoslab_render::plot::{self, PlotError, PlotFormat, PlotKind, PlotRequest};
use serde::Deserialize;

/// The content security policy of a served SVG: it may style itself and
/// do nothing else, even when opened on its own.
const SVG_POLICY: &str = "default-src 'none'; style-src 'unsafe-inline'";

#[derive(Debug, Deserialize)]
pub struct PlotParams {
    kind: Option<String>,
    format: Option<String>,
    width: Option<u32>,
    height: Option<u32>,
    point: Option<usize>,
    x_axis: Option<usize>,
    y_axis: Option<usize>,
    /// Comma-separated observables (time series only).
    series: Option<String>,
}

fn bad(e: &PlotError) -> ApiError {
    ApiError::BadRequest(e.to_string())
}

/// The request a query makes, `Accept` choosing the format when the
/// query does not.
fn request(params: PlotParams, headers: &HeaderMap) -> Result<PlotRequest, ApiError> {
    let kind = match params.kind.as_deref() {
        None => None,
        Some(name) => Some(name.parse::<PlotKind>().map_err(|e| bad(&e))?),
    };
    let format = match params.format.as_deref() {
        Some(name) => name.parse::<PlotFormat>().map_err(|e| bad(&e))?,
        None => match media::preferred(headers, &["image/svg+xml", "image/png"]) {
            Some("image/png") => PlotFormat::Png,
            _ => PlotFormat::Svg,
        },
    };
    let series = match params.series.as_deref() {
        None => None,
        Some(list) => {
            let names: Vec<String> = list
                .split(',')
                .map(str::trim)
                .filter(|s| !s.is_empty())
                .map(str::to_owned)
                .collect();
            if names.is_empty() {
                return Err(ApiError::BadRequest(
                    "series must name at least one observable".into(),
                ));
            }
            Some(names)
        }
    };
    let request = PlotRequest {
        kind,
        format,
        width: params.width.unwrap_or(plot::DEFAULT_WIDTH),
        height: params.height.unwrap_or(plot::DEFAULT_HEIGHT),
        point: params.point,
        x_axis: params.x_axis,
        y_axis: params.y_axis,
        series,
    };
    let side = plot::MIN_SIDE..=plot::MAX_SIDE;
    if !side.contains(&request.width) || !side.contains(&request.height) {
        return Err(bad(&PlotError::SizeOutOfRange {
            width: request.width,
            height: request.height,
            min: plot::MIN_SIDE,
            max: plot::MAX_SIDE,
        }));
    }
    Ok(request)
}

/// What `render` refuses, as the client sees it.
fn plot_error(id: &str, e: PlotError) -> ApiError {
    match e {
        PlotError::UnknownKind { .. }
        | PlotError::UnknownFormat { .. }
        | PlotError::SizeOutOfRange { .. } => bad(&e),
        PlotError::KindNotAvailable { .. }
        | PlotError::NothingToPlot { .. }
        | PlotError::OptionNotApplicable { .. }
        | PlotError::PointOutOfRange { .. }
        | PlotError::AxisOutOfRange { .. }
        | PlotError::SameAxis { .. }
        | PlotError::UnknownSeries { .. }
        | PlotError::TooManyPanels { .. } => ApiError::Unprocessable {
            slug: "plot-not-available",
            title: "The result cannot be drawn as asked",
            detail: e.to_string(),
        },
        PlotError::Malformed { .. }
        | PlotError::Render { .. }
        | PlotError::UnknownExtension { .. }
        | PlotError::Write { .. } => ApiError::Internal(format!("plotting job {id}: {e}")),
    }
}

/// Everything that selects the picture, in a fixed order.
fn canonical(request: &PlotRequest) -> String {
    let number = |n: Option<usize>| n.map_or(String::new(), |n| n.to_string());
    format!(
        "kind={}&format={}&width={}&height={}&point={}&x_axis={}&y_axis={}&series={}",
        request.kind.map_or("main", PlotKind::name),
        request.format.extension(),
        request.width,
        request.height,
        number(request.point),
        number(request.x_axis),
        number(request.y_axis),
        request
            .series
            .as_deref()
            .map(|s| s.join(","))
            .unwrap_or_default(),
    )
}

/// `GET /v1/jobs/{id}/plot`
pub async fn plot(
    State(state): State<AppState>,
    id: JobId,
    ApiQuery(params): ApiQuery<PlotParams>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let request = request(params, &headers)?;
    let etag = |_, sha: String| etag_of(format!("plot\n{sha}\n{}", canonical(&request)).as_bytes());
    with_result(&state, &id, &headers, Some("accept"), etag, |held, out| {
        draw(&state, &id, request.clone(), held, out)
    })
    .await
}

/// Draws a result read for `plot` and sends it with its headers.
async fn draw(
    state: &AppState,
    id: &JobId,
    request: PlotRequest,
    held: HeldResult,
    mut out: HeaderMap,
) -> Result<Response, ApiError> {
    let task_id = id.clone();
    let task_request = request.clone();
    let drawn = state
        .jobs
        .with_result_json(id, held, "drawing a plot", move |value| {
            plot::render(value, &task_request).map_err(|e| plot_error(task_id.as_str(), e))
        })
        .await?;
    let name = request.kind.map_or("plot", PlotKind::name);
    let disposition = format!(
        "inline; filename=\"{id}-{name}.{}\"",
        request.format.extension()
    );
    out.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static(drawn.content_type),
    );
    if let Ok(value) = HeaderValue::from_str(&disposition) {
        out.insert(header::CONTENT_DISPOSITION, value);
    }
    out.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    if request.format == PlotFormat::Svg {
        out.insert(
            header::CONTENT_SECURITY_POLICY,
            HeaderValue::from_static(SVG_POLICY),
        );
    }
    Ok((StatusCode::OK, out, drawn.bytes).into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(query: &str) -> PlotParams {
        let uri: axum::http::Uri = format!("/p?{query}").parse().expect("uri");
        axum::extract::Query::<PlotParams>::try_from_uri(&uri)
            .expect("query")
            .0
    }

    #[test]
    fn queries_become_requests_and_bad_ones_are_refused() {
        let none = HeaderMap::new();
        let r = request(params("kind=series&series=x,%20y&width=300"), &none).expect("ok");
        assert_eq!(r.kind, Some(PlotKind::TimeSeries));
        assert_eq!(r.series, Some(vec!["x".to_owned(), "y".to_owned()]));
        assert_eq!((r.width, r.height), (300, plot::DEFAULT_HEIGHT));
        assert_eq!(r.format, PlotFormat::Svg);
        let mut png = HeaderMap::new();
        png.insert(header::ACCEPT, HeaderValue::from_static("image/png"));
        assert_eq!(
            request(params(""), &png).expect("ok").format,
            PlotFormat::Png
        );
        assert_eq!(
            request(params("format=svg"), &png).expect("ok").format,
            PlotFormat::Svg
        );
        for bad in [
            "kind=pie",
            "format=gif",
            "width=10",
            "height=5000",
            "series=,",
        ] {
            assert!(
                matches!(request(params(bad), &none), Err(ApiError::BadRequest(_))),
                "{bad}"
            );
        }
    }

    #[test]
    fn the_canonical_query_tells_pictures_apart() {
        let none = HeaderMap::new();
        let a = canonical(&request(params("kind=portrait"), &none).expect("ok"));
        let b = canonical(&request(params("kind=portrait&width=800"), &none).expect("ok"));
        let c = canonical(&request(params("kind=portrait&format=png"), &none).expect("ok"));
        let d = canonical(&request(params(""), &none).expect("ok"));
        assert_eq!(a, b, "the default width is the same picture");
        assert_ne!(a, c);
        assert_ne!(a, d, "the main plot is named apart from an explicit kind");
    }

    #[test]
    fn unplottable_requests_are_unprocessable_and_faults_internal() {
        let e = plot_error(
            "j",
            PlotError::PointOutOfRange {
                point: 9,
                points: 3,
            },
        );
        assert_eq!(e.status(), StatusCode::UNPROCESSABLE_ENTITY);
        assert!(e.problem().detail.contains("9"));
        let e = plot_error(
            "j",
            PlotError::Render {
                message: "x".into(),
            },
        );
        assert_eq!(e.status(), StatusCode::INTERNAL_SERVER_ERROR);
    }
}
