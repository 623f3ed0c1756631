//! Pictures of results: the figures of the paper, as SVG or PNG.
//!
//! A result is JSON written by chaoslab-worker; [`render`] turns it into one
//! figure, chosen by a [`PlotKind`] or, by default, the result's main
//! picture (a simulation's phase portrait, a sweep's bifurcation diagram or
//! L map, a swarm's convergence). Results that carry chaos indicators have
//! two more: a sweep's L beside its largest Lyapunov exponent (and K and
//! permutation entropy) over the swept parameter, and a simulation's
//! running exponent estimates. The work is split in three so each part
//! is checked on its own: the result is parsed into typed views (`view`),
//! a view becomes a [`figure::Figure`], a plain description of panels and
//! marks, where every request error is found before anything is drawn
//! (`portrait`, `series`, `sweep`, `convergence`), and one generic routine
//! draws any figure on any plotters backend (`figure`). SVG goes through
//! our own backend (`svg`), which tags every data mark with a class, so a
//! stylesheet or a test can find exactly the points, cells and lines a
//! figure shows; PNG through plotters' bitmap backend and the `png` crate.
//! Text uses DejaVu Sans compiled into the binary and registered with
//! plotters' ab_glyph support: a server on a machine without fonts draws
//! the same figures. Nothing is decimated silently: when a figure holds
//! more marks than its format can carry, it keeps a deterministic subset
//! (every k-th point, or a per-pixel-column min/max envelope for curves)
//! and says so under its title.
//!
//! Data marks carry these classes in SVG: `pt` (portrait, bifurcation and
//! map-iterate dots), `series` (a time-series curve), `lpt` and `lline` (L
//! against a parameter: markers and curve segments), `failed` (a sweep
//! point or iteration that failed), `cell` and `cell-failed` (heat-map
//! cells), `best`, `mean`, `best-line`, `mean-line` (swarm convergence),
//! `lyap`, `lyap-line`, `k`, `k-line`, `pe`, `pe-line` (the indicators
//! against a parameter), `zero` (the zero line under the exponents),
//! `exponent` (running exponent estimates) and `selected` (the requested
//! sweep point).

mod convergence;
mod figure;
#[cfg(test)]
pub(crate) mod fixtures;
mod portrait;
mod series;
mod svg;
mod sweep;
mod ticks;
pub(crate) mod view;

use figure::Figure;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::OnceLock;
use svg::MarkClass;
use view::ResultView;

/// The smallest and largest side of a plot, in pixels.
pub const MIN_SIDE: u32 = 200;
pub const MAX_SIDE: u32 = 4000;
pub const DEFAULT_WIDTH: u32 = 800;
pub const DEFAULT_HEIGHT: u32 = 600;

/// Marks one figure may hold. SVG pays some 60 bytes per mark, so its cap
/// keeps a file under a few megabytes (the paper's 241 x 200 bifurcation
/// diagram fits); a bitmap pays only drawing time.
const MAX_SVG_MARKS: usize = 60_000;
const MAX_PNG_MARKS: usize = 1_000_000;

/// The figures chaoslab draws.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlotKind {
    /// The portrait points L was computed on (simulate, analyze, and the
    /// swarm's best point); Figures 8, 10a, 11a.
    Portrait,
    /// Every sampled observable against t (or n for maps), one panel each.
    #[serde(rename = "series")]
    TimeSeries,
    /// A 1-axis sweep with bifurcation data: the sampled values of the
    /// observable per parameter value over L against the parameter;
    /// Figures 2 and 3.
    Bifurcation,
    /// L against one swept parameter.
    Uniformity,
    /// L over two swept parameters, coloured, with a colour bar; Figure 7.
    #[serde(rename = "heatmap")]
    HeatMap,
    /// The swarm's best and mean L (or objective) per iteration; Figures
    /// 10b, 11b. For a simulation with Lyapunov exponents, their running
    /// estimates over the averaging window.
    Convergence,
    /// A sweep with indicators: L, the largest Lyapunov exponent, K and
    /// permutation entropy (those it has) in panels on the shared axis of
    /// the swept parameter, under the bifurcation diagram when there is
    /// one.
    Indicators,
}

impl PlotKind {
    pub const ALL: [PlotKind; 7] = [
        PlotKind::Portrait,
        PlotKind::TimeSeries,
        PlotKind::Bifurcation,
        PlotKind::Uniformity,
        PlotKind::HeatMap,
        PlotKind::Convergence,
        PlotKind::Indicators,
    ];

    pub fn name(self) -> &'static str {
        match self {
            PlotKind::Portrait => "portrait",
            PlotKind::TimeSeries => "series",
            PlotKind::Bifurcation => "bifurcation",
            PlotKind::Uniformity => "uniformity",
            PlotKind::HeatMap => "heatmap",
            PlotKind::Convergence => "convergence",
            PlotKind::Indicators => "indicators",
        }
    }
}

impl fmt::Display for PlotKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for PlotKind {
    type Err = PlotError;

    fn from_str(name: &str) -> Result<Self, PlotError> {
        PlotKind::ALL
            .into_iter()
            .find(|k| k.name() == name)
            .ok_or_else(|| PlotError::UnknownKind {
                name: name.to_string(),
            })
    }
}

/// An image format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PlotFormat {
    #[default]
    Svg,
    Png,
}

impl PlotFormat {
    pub fn content_type(self) -> &'static str {
        match self {
            PlotFormat::Svg => "image/svg+xml",
            PlotFormat::Png => "image/png",
        }
    }

    pub fn extension(self) -> &'static str {
        match self {
            PlotFormat::Svg => "svg",
            PlotFormat::Png => "png",
        }
    }

    /// The format a file name asks for (`.svg`, `.png`, any case).
    pub fn from_path(path: &Path) -> Option<Self> {
        let extension = path.extension()?.to_str()?.to_ascii_lowercase();
        [PlotFormat::Svg, PlotFormat::Png]
            .into_iter()
            .find(|f| f.extension() == extension)
    }

    fn max_marks(self) -> usize {
        match self {
            PlotFormat::Svg => MAX_SVG_MARKS,
            PlotFormat::Png => MAX_PNG_MARKS,
        }
    }
}

impl FromStr for PlotFormat {
    type Err = PlotError;

    fn from_str(name: &str) -> Result<Self, PlotError> {
        match name {
            "svg" => Ok(PlotFormat::Svg),
            "png" => Ok(PlotFormat::Png),
            _ => Err(PlotError::UnknownFormat {
                name: name.to_string(),
            }),
        }
    }
}

/// What to draw. `Default` is the result's main plot as an 800 x 600 SVG.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PlotRequest {
    /// `None`: the result's main plot (the first of [`available`]).
    pub kind: Option<PlotKind>,
    pub format: PlotFormat,
    /// Pixels, each within [`MIN_SIDE`]`..=`[`MAX_SIDE`].
    pub width: u32,
    pub height: u32,
    /// Sweeps only: a point by its position in the result's `points` (the
    /// row-major grid order). It fixes the axes a plot does not show (the
    /// other axes of an L curve, the third axis of a heat map) and is
    /// marked in the plot. Without it those axes sit at their first value.
    pub point: Option<usize>,
    /// Sweeps only: the axis along x (default 0) of an L curve, a
    /// bifurcation diagram or a heat map.
    pub x_axis: Option<usize>,
    /// Heat maps only: the axis along y (default: the first other axis).
    pub y_axis: Option<usize>,
    /// Time series only: the observables to draw, in this order (default:
    /// all but the time).
    pub series: Option<Vec<String>>,
}

impl Default for PlotRequest {
    fn default() -> Self {
        Self {
            kind: None,
            format: PlotFormat::Svg,
            width: DEFAULT_WIDTH,
            height: DEFAULT_HEIGHT,
            point: None,
            x_axis: None,
            y_axis: None,
            series: None,
        }
    }
}

/// A rendered image.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Plot {
    pub content_type: &'static str,
    pub bytes: Vec<u8>,
}

/// Why a plot could not be made.
///
/// For the HTTP layer: `UnknownKind`, `UnknownFormat` and `SizeOutOfRange`
/// are malformed requests (400); the variants from `KindNotAvailable` to
/// `TooManyPanels` are well-formed requests this result cannot answer
/// (422, or 409 for `NothingToPlot` if one prefers to say the resource
/// lacks the data); `Malformed` and `Render` are our own faults (500, log
/// the message); `UnknownExtension` and `Write` come from [`write_plot`]
/// only.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error(
        "unknown plot kind `{name}`: one of portrait, series, bifurcation, uniformity, heatmap, convergence, indicators"
    )]
    UnknownKind { name: String },
    #[error("unknown plot format `{name}`: svg or png")]
    UnknownFormat { name: String },
    #[error("plot size {width}x{height} out of range: each side must be {min} to {max} pixels")]
    SizeOutOfRange {
        width: u32,
        height: u32,
        min: u32,
        max: u32,
    },
    #[error("a {result} result has no {plot} plot; it has: {}", list(available))]
    KindNotAvailable {
        plot: PlotKind,
        result: &'static str,
        available: Vec<PlotKind>,
    },
    #[error("this {result} result has nothing to plot: {reason}")]
    NothingToPlot {
        result: &'static str,
        reason: &'static str,
    },
    #[error("`{option}` does not apply to a {plot} plot of a {result} result")]
    OptionNotApplicable {
        option: &'static str,
        plot: PlotKind,
        result: &'static str,
    },
    #[error("sweep point {point} out of range: the sweep has {points} points")]
    PointOutOfRange { point: usize, points: usize },
    #[error("sweep axis {axis} out of range: the sweep has {axes} axes")]
    AxisOutOfRange { axis: usize, axes: usize },
    #[error("a heat map needs two different sweep axes; both are axis {axis}")]
    SameAxis { axis: usize },
    #[error("no series `{name}` in this result; it has: {}", available.join(", "))]
    UnknownSeries {
        name: String,
        available: Vec<String>,
    },
    #[error(
        "{panels} panels do not fit in {height} pixels (at least {min_height} needed): ask for fewer series or a taller plot"
    )]
    TooManyPanels {
        panels: usize,
        height: u32,
        min_height: u32,
    },
    /// The result is not what the worker writes.
    #[error("malformed result at `{pointer}`: {message}")]
    Malformed { pointer: String, message: String },
    #[error("drawing the plot failed: {message}")]
    Render { message: String },
    #[error("cannot tell an image format from `{}`: use a .svg or .png file name", path.display())]
    UnknownExtension { path: PathBuf },
    #[error("cannot write the plot to `{}`: {source}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

impl From<view::Malformed> for PlotError {
    fn from(e: view::Malformed) -> Self {
        PlotError::Malformed {
            pointer: e.pointer,
            message: e.message,
        }
    }
}

fn list(kinds: &[PlotKind]) -> String {
    if kinds.is_empty() {
        return "none".to_string();
    }
    kinds
        .iter()
        .map(|k| k.name())
        .collect::<Vec<_>>()
        .join(", ")
}

/// The plot kinds a result has, its main plot first (empty for an
/// analysis of bare points, which carries no portrait).
pub fn available(result: &Value) -> Result<Vec<PlotKind>, PlotError> {
    Ok(kinds_of(&view::parse(result)?))
}

fn kinds_of(view: &ResultView) -> Vec<PlotKind> {
    match view {
        ResultView::Simulate(s) => {
            let mut kinds = vec![PlotKind::Portrait, PlotKind::TimeSeries];
            let lyapunov = s.indicators.as_ref().and_then(|i| i.lyapunov.as_ref());
            if lyapunov.is_some_and(|l| l.convergence.is_some()) {
                kinds.push(PlotKind::Convergence);
            }
            kinds
        }
        ResultView::Sweep(s) => {
            let mut kinds = Vec::new();
            if s.axes.len() >= 2 {
                kinds.push(PlotKind::HeatMap);
            }
            if s.bifurcation.is_some() {
                kinds.push(PlotKind::Bifurcation);
            }
            kinds.push(PlotKind::Uniformity);
            if s.indicators.is_some() {
                kinds.push(PlotKind::Indicators);
            }
            kinds
        }
        ResultView::Optimize(_) => vec![PlotKind::Convergence, PlotKind::Portrait],
        ResultView::Analyze(a) if a.portrait.is_some() => vec![PlotKind::Portrait],
        ResultView::Analyze(_) => Vec::new(),
    }
}

/// Draws one plot of a result.
pub fn render(result: &Value, request: &PlotRequest) -> Result<Plot, PlotError> {
    let (width, height) = (request.width, request.height);
    let side = MIN_SIDE..=MAX_SIDE;
    if !side.contains(&width) || !side.contains(&height) {
        return Err(PlotError::SizeOutOfRange {
            width,
            height,
            min: MIN_SIDE,
            max: MAX_SIDE,
        });
    }
    let view = view::parse(result)?;
    let figure = build(&view, request)?;
    let bytes = match request.format {
        PlotFormat::Svg => draw_svg(&figure, (width, height))?.into_bytes(),
        PlotFormat::Png => draw_png(&figure, (width, height))?,
    };
    Ok(Plot {
        content_type: request.format.content_type(),
        bytes,
    })
}

/// Writes a result's main plot to `path`, in the format its extension
/// names: what `chaoslab run SPEC --plot FILE.svg` does.
pub fn write_plot(result: &Value, path: &Path) -> Result<(), PlotError> {
    let format = PlotFormat::from_path(path).ok_or_else(|| PlotError::UnknownExtension {
        path: path.to_path_buf(),
    })?;
    let plot = render(
        result,
        &PlotRequest {
            format,
            ..PlotRequest::default()
        },
    )?;
    std::fs::write(path, plot.bytes).map_err(|source| PlotError::Write {
        path: path.to_path_buf(),
        source,
    })
}

/// What a figure builder needs from the request besides its own options.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Budget {
    /// Marks one figure may hold.
    pub max_marks: usize,
    /// Image size, for envelopes and panel heights.
    pub size: (u32, u32),
}

fn build(view: &ResultView, request: &PlotRequest) -> Result<Figure, PlotError> {
    let available = kinds_of(view);
    let result = view.kind().name();
    let Some(&main) = available.first() else {
        return Err(PlotError::NothingToPlot {
            result,
            reason: "an analysis of points carries no portrait; analyse a series to get one",
        });
    };
    let plot = request.kind.unwrap_or(main);
    if !available.contains(&plot) {
        return Err(PlotError::KindNotAvailable {
            plot,
            result,
            available,
        });
    }
    let not_applicable = |option| PlotError::OptionNotApplicable {
        option,
        plot,
        result,
    };
    let sweep_options = [
        ("point", request.point.is_some()),
        ("x_axis", request.x_axis.is_some()),
        ("y_axis", request.y_axis.is_some()),
    ];
    let allowed: &[&str] = match plot {
        PlotKind::Bifurcation | PlotKind::Uniformity | PlotKind::Indicators => &["point", "x_axis"],
        PlotKind::HeatMap => &["point", "x_axis", "y_axis"],
        _ => &[],
    };
    if let Some((option, _)) = sweep_options
        .iter()
        .find(|(name, given)| *given && !allowed.contains(name))
    {
        return Err(not_applicable(option));
    }
    if request.series.is_some() && plot != PlotKind::TimeSeries {
        return Err(not_applicable("series"));
    }
    let budget = Budget {
        max_marks: request.format.max_marks(),
        size: (request.width, request.height),
    };
    Ok(match (view, plot) {
        (ResultView::Simulate(s), PlotKind::Portrait) => portrait::simulate(s, budget),
        (ResultView::Simulate(s), PlotKind::TimeSeries) => {
            series::figure(s, request.series.as_deref(), budget)?
        }
        (ResultView::Sweep(s), PlotKind::HeatMap) => sweep::heat_map(s, request)?,
        (ResultView::Sweep(s), PlotKind::Bifurcation) => sweep::bifurcation(s, request, budget)?,
        (ResultView::Sweep(s), PlotKind::Uniformity) => sweep::uniformity(s, request)?,
        (ResultView::Sweep(s), PlotKind::Indicators) => sweep::indicators(s, request, budget)?,
        (ResultView::Simulate(s), PlotKind::Convergence) => convergence::lyapunov(s)?,
        (ResultView::Optimize(o), PlotKind::Convergence) => convergence::figure(o),
        (ResultView::Optimize(o), PlotKind::Portrait) => portrait::optimize(o, budget),
        (ResultView::Analyze(a), PlotKind::Portrait) => portrait::analyze(a, budget)?,
        _ => {
            return Err(PlotError::KindNotAvailable {
                plot,
                result,
                available,
            });
        }
    })
}

/// DejaVu Sans 2.37, from Debian's fonts-dejavu-core: Bitstream Vera
/// licence with the Arev fonts licence (permissive; free to embed and
/// redistribute), see fonts/LICENSE-DejaVu.txt.
static FONT: &[u8] = include_bytes!("fonts/DejaVuSans.ttf");

fn register_font() -> Result<(), PlotError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font(svg::FAMILY, FontStyle::Normal, FONT).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(PlotError::Render {
            message: "the embedded font does not load".to_string(),
        })
    }
}

fn render_error(error: impl fmt::Display) -> PlotError {
    PlotError::Render {
        message: error.to_string(),
    }
}

fn draw_svg(figure: &Figure, size: (u32, u32)) -> Result<String, PlotError> {
    register_font()?;
    let mut out = String::new();
    let marks = MarkClass::default();
    {
        let backend = svg::SvgBackend::new(&mut out, size, marks.clone(), &figure.title);
        let root = backend.into_drawing_area();
        figure::draw(&root, figure, &marks).map_err(render_error)?;
    }
    Ok(out)
}

fn draw_png(figure: &Figure, size: (u32, u32)) -> Result<Vec<u8>, PlotError> {
    register_font()?;
    let (width, height) = size;
    let mut pixels = vec![0u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, size).into_drawing_area();
        figure::draw(&root, figure, &MarkClass::default()).map_err(render_error)?;
    }
    let mut bytes = Vec::new();
    let mut encoder = png::Encoder::new(&mut bytes, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_compression(png::Compression::Fast);
    let mut writer = encoder.write_header().map_err(render_error)?;
    writer.write_image_data(&pixels).map_err(render_error)?;
    writer.finish().map_err(render_error)?;
    Ok(bytes)
}

#[cfg(test)]
mod tests;
