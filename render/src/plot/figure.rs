//! A figure as data, and the one routine that draws any figure.
//!
//! Every plot chaoslab makes is a title with notes over one or more panels
//! stacked on a shared x axis, each panel a few layers of marks, with an
//! optional colour bar on the right. Building that description from a
//! result (the other modules) is plain data work that can fail with a
//! [`PlotError`](super::PlotError) before anything is drawn; drawing it
//! (here) is generic over the plotters backend, so the SVG and the PNG of a
//! figure come from the same code and differ only in the pixels. Sizes
//! (fonts, margins, marks) scale with the smaller image side, so a
//! 4000-pixel figure looks like an enlarged 800-pixel one.

use super::svg::{FAMILY, MarkClass};
use super::ticks::Ticks;
use plotters::coord::Shift;
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

pub(crate) const INK: RGBColor = RGBColor(0x22, 0x22, 0x22);
pub(crate) const MUTED: RGBColor = RGBColor(0x55, 0x55, 0x55);
pub(crate) const GRID: RGBColor = RGBColor(0xe6, 0xe6, 0xe6);
pub(crate) const BLUE: RGBColor = RGBColor(0x1f, 0x77, 0xb4);
pub(crate) const ORANGE: RGBColor = RGBColor(0xff, 0x7f, 0x0e);
pub(crate) const GREEN: RGBColor = RGBColor(0x2c, 0xa0, 0x2c);
pub(crate) const PURPLE: RGBColor = RGBColor(0x94, 0x67, 0xbd);
pub(crate) const FAILED: RGBColor = RGBColor(0xd6, 0x27, 0x28);
pub(crate) const SELECTED: RGBColor = RGBColor(0x88, 0x88, 0x88);

#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Figure {
    pub title: String,
    /// Smaller lines under the title: fixed parameters, what was thinned.
    pub notes: Vec<String>,
    /// Top to bottom; all share the x range of the first.
    pub panels: Vec<Panel>,
    pub colorbar: Option<ColorBar>,
}

#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Panel {
    pub x: Axis,
    pub y: Axis,
    /// Relative height among the panels.
    pub weight: f64,
    pub grid: bool,
    pub layers: Vec<Layer>,
}

#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Axis {
    pub label: String,
    pub range: (f64, f64),
    pub integer: bool,
}

impl Axis {
    pub fn new(label: impl Into<String>, range: (f64, f64)) -> Self {
        Self {
            label: label.into(),
            range,
            integer: false,
        }
    }

    pub fn integer(mut self) -> Self {
        self.integer = true;
        self
    }
}

#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Layer {
    /// Filled circles, one element per point.
    Dots {
        class: &'static str,
        color: RGBColor,
        /// Radius at the 600-pixel reference size.
        radius: f64,
        points: Vec<(f64, f64)>,
        legend: Option<String>,
    },
    /// Polylines, one element per path.
    Lines {
        class: &'static str,
        color: RGBColor,
        /// Stroke width at the 600-pixel reference size. Dense zig-zag
        /// curves want 1: plotters' bitmap backend joins wider strokes
        /// with mitres, which spike at sharp turns.
        width: f64,
        paths: Vec<Vec<(f64, f64)>>,
        legend: Option<String>,
    },
    /// Triangles standing on the bottom of the panel at each x: where
    /// a value is missing because its computation failed.
    Failures {
        class: &'static str,
        xs: Vec<f64>,
        legend: Option<String>,
    },
    /// Filled rectangles, one element per cell.
    Cells(Vec<Cell>),
    /// A vertical rule across the panel, or a cell outline: the point a
    /// request asked about.
    Rule {
        x: f64,
    },
    Outline {
        x: (f64, f64),
        y: (f64, f64),
    },
}

#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Cell {
    pub x: (f64, f64),
    pub y: (f64, f64),
    pub color: RGBColor,
    pub class: &'static str,
}

#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ColorBar {
    pub label: String,
    pub range: (f64, f64),
    /// A swatch of this colour with this label under the bar.
    pub failed: Option<(RGBColor, String)>,
}

/// The viridis colour map (matplotlib's, eight stops interpolated
/// linearly): perceptually uniform and readable in grey and by colour-blind
/// readers, which a chaos-intensity map over a parameter plane needs.
pub(crate) fn viridis(t: f64) -> RGBColor {
    const STOPS: [(u8, u8, u8); 8] = [
        (68, 1, 84),
        (70, 50, 127),
        (54, 92, 141),
        (39, 127, 143),
        (31, 162, 136),
        (74, 194, 110),
        (160, 219, 57),
        (254, 232, 37),
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let scaled = t * (STOPS.len() - 1) as f64;
    let i = (scaled.floor() as usize).min(STOPS.len() - 2);
    let f = scaled - i as f64;
    let mix = |a: u8, b: u8| (f64::from(a) + (f64::from(b) - f64::from(a)) * f).round() as u8;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// The size factor of an image: its smaller side over 600 px, kept where
/// text stays readable (8 px tick labels at the smallest).
pub(crate) fn scale_for(size: (u32, u32)) -> f64 {
    (f64::from(size.0.min(size.1)) / 600.0).clamp(0.6, 6.0)
}

/// Sizes for one image, all from the smaller side (600 px = 1).
#[derive(Debug, Clone, Copy)]
struct Theme {
    scale: f64,
}

impl Theme {
    fn new(size: (u32, u32)) -> Self {
        Self {
            scale: scale_for(size),
        }
    }

    fn px(&self, reference: f64) -> i32 {
        (reference * self.scale).round().max(1.0) as i32
    }

    fn font(&self, reference: f64) -> TextStyle<'static> {
        TextStyle::from((FAMILY, reference * self.scale).into_font()).color(&INK)
    }

    fn label(&self) -> TextStyle<'static> {
        self.font(16.0)
    }
    fn tick(&self) -> TextStyle<'static> {
        self.font(14.0)
    }
    fn tick_size(&self) -> i32 {
        self.px(5.0)
    }
}

/// A linear axis whose ticks we chose (plotters' `WithKeyPoints` keeps
/// the inner range's formatting rules, which refuse a custom formatter).
struct Ticked {
    inner: RangedCoordf64,
    ticks: Vec<f64>,
}

impl Ticked {
    fn new(range: (f64, f64), ticks: &[f64]) -> Self {
        Self {
            inner: (range.0..range.1).into(),
            ticks: ticks.to_vec(),
        }
    }
}

impl Ranged for Ticked {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        self.inner.map(value, limit)
    }

    fn key_points<H: KeyPointHint>(&self, hint: H) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            Vec::new()
        } else {
            self.ticks.clone()
        }
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.inner.range()
    }
}

type Chart<'a, DB> = ChartContext<'a, DB, Cartesian2d<Ticked, Ticked>>;
type DrawResult<DB> = Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

/// Draws `figure` on `root`, tagging data marks through `marks`.
pub(crate) fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    figure: &Figure,
    marks: &MarkClass,
) -> DrawResult<DB> {
    let theme = Theme::new(root.dim_in_pixel());
    let (width, _) = root.dim_in_pixel();
    root.fill(&WHITE)?;
    let margin = theme.px(14.0);
    let header = draw_header(root, figure, &theme, margin)?;
    let (_, body) = root.split_vertically(header + theme.px(6.0));

    // Label areas are sized from the labels they hold, and the y area is
    // the same for every panel so stacked plotting areas line up.
    let tick = theme.tick();
    let label = theme.label();
    let label_h = line_height(root, &label);
    let tick_h = line_height(root, &tick);
    let tick_size = theme.tick_size();
    let x_area = 2 * tick_size + tick_h + theme.px(8.0) + label_h;

    let (plots, bar) = match &figure.colorbar {
        Some(colorbar) => {
            let (_, body_h) = body.dim_in_pixel();
            let ticks = colorbar_ticks(colorbar, body_h, &theme);
            let widest = ticks
                .labels
                .iter()
                .map(|l| text_width(root, l, &tick))
                .max()
                .unwrap_or(0);
            let labels = 2 * tick_size + widest + theme.px(8.0) + label_h;
            let bar_width = theme.px(8.0) + theme.px(18.0) + labels + margin;
            let (plots, bar) = body.split_horizontally(width as i32 - bar_width);
            (plots, Some((bar, ticks, labels)))
        }
        None => (body, None),
    };

    let (heights, breaks) = panel_heights(figure, &plots, &theme, x_area, margin);
    let ticks: Vec<(Ticks, Ticks)> = figure
        .panels
        .iter()
        .zip(&heights)
        .map(|(p, h)| {
            let x_target = (f64::from(width) / 110.0 / theme.scale).round() as usize;
            let y_target = (h / 60.0 / theme.scale).round() as usize;
            (
                Ticks::new(p.x.range.0, p.x.range.1, x_target.clamp(3, 10), p.x.integer),
                Ticks::new(p.y.range.0, p.y.range.1, y_target.clamp(3, 8), p.y.integer),
            )
        })
        .collect();
    let widest_tick = ticks
        .iter()
        .flat_map(|(_, y)| &y.labels)
        .map(|l| text_width(root, l, &tick))
        .max()
        .unwrap_or(0);
    let frame = PanelFrame {
        theme: &theme,
        margin,
        x_area,
        y_area: label_h + theme.px(8.0) + widest_tick + 2 * tick_size,
        shared_x: figure
            .panels
            .first()
            .map(|p| p.x.range)
            .unwrap_or((0.0, 1.0)),
        last: figure.panels.len().saturating_sub(1),
        tick,
        label,
    };
    let areas = plots.split_by_breakpoints::<i32, i32, _, _>([], breaks);
    for (i, ((panel, area), (x_ticks, y_ticks))) in
        figure.panels.iter().zip(&areas).zip(&ticks).enumerate()
    {
        // Every panel shares the first one's x axis.
        let x_ticks = if i == 0 { x_ticks } else { &ticks[0].0 };
        let axes = (x_ticks, y_ticks);
        draw_panel(root, area, panel, i, axes, heights[i], &frame, marks)?;
    }

    if let (Some((area, ticks, labels)), Some(colorbar)) = (bar, &figure.colorbar) {
        draw_colorbar(&area, colorbar, &ticks, &theme, (x_area, labels), margin)?;
    }
    root.present()?;
    Ok(())
}

/// The title, shrunk to fit the width, and the notes under it; returns
/// where the header ends.
fn draw_header<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    figure: &Figure,
    theme: &Theme,
    margin: i32,
) -> Result<i32, DrawingAreaErrorKind<DB::ErrorType>> {
    let (width, _) = root.dim_in_pixel();
    let usable = f64::from((width as i32 - 2 * margin).max(1));
    let fit = |reference: f64, text: &str| {
        let wide = f64::from(text_width(root, text, &theme.font(reference)));
        if wide > usable {
            reference * usable / wide
        } else {
            reference
        }
    };
    let mut y = margin;
    let title = theme.font(fit(20.0, &figure.title));
    root.draw_text(
        &figure.title,
        &title.pos(Pos::new(HPos::Center, VPos::Top)),
        (width as i32 / 2, y),
    )?;
    y += line_height(root, &title) + theme.px(6.0);
    for note in &figure.notes {
        let style = theme.font(fit(14.0, note)).color(&MUTED);
        root.draw_text(
            note,
            &style.pos(Pos::new(HPos::Center, VPos::Top)),
            (width as i32 / 2, y),
        )?;
        y += line_height(root, &style) + theme.px(3.0);
    }
    Ok(y)
}

/// The panels' plotting heights and the breakpoints between their areas.
/// Panels share the height so that their plotting areas (not their areas,
/// which differ by the bottom panel's x labels) follow the weights.
fn panel_heights<DB: DrawingBackend>(
    figure: &Figure,
    plots: &DrawingArea<DB, Shift>,
    theme: &Theme,
    x_area: i32,
    margin: i32,
) -> (Vec<f64>, Vec<i32>) {
    let (_, plots_h) = plots.dim_in_pixel();
    let last = figure.panels.len().saturating_sub(1);
    let overhead = |i: usize| {
        let top = theme.px(if i == 0 { 4.0 } else { 10.0 });
        if i == last {
            top + x_area + margin
        } else {
            top + theme.tick_size()
        }
    };
    let fixed: i32 = (0..figure.panels.len()).map(overhead).sum();
    let free = f64::from((plots_h as i32 - fixed).max(1));
    let total = total_weight(figure);
    let heights: Vec<f64> = figure
        .panels
        .iter()
        .map(|p| free * p.weight / total)
        .collect();
    let mut breaks = Vec::new();
    let mut acc = 0.0;
    for (i, h) in heights[..last].iter().enumerate() {
        acc += h + f64::from(overhead(i));
        breaks.push(acc.round() as i32);
    }
    (heights, breaks)
}

/// What every panel of a figure is drawn with.
struct PanelFrame<'a> {
    theme: &'a Theme,
    margin: i32,
    /// The bottom panel's x label area, and every panel's y label area.
    x_area: i32,
    y_area: i32,
    /// The x range all panels share.
    shared_x: (f64, f64),
    /// The bottom panel's index.
    last: usize,
    tick: TextStyle<'static>,
    label: TextStyle<'static>,
}

/// Draws panel `i` of a figure on its `area`: its mesh and ticks (x
/// labels on the bottom panel only), its layers, frame and legend.
#[expect(
    clippy::too_many_arguments,
    reason = "the panel's own parts beside the frame they share"
)]
fn draw_panel<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    area: &DrawingArea<DB, Shift>,
    panel: &Panel,
    i: usize,
    (x_ticks, y_ticks): (&Ticks, &Ticks),
    height: f64,
    frame_of: &PanelFrame<'_>,
    marks: &MarkClass,
) -> DrawResult<DB> {
    let PanelFrame {
        theme,
        margin,
        x_area,
        y_area,
        shared_x,
        last,
        ref tick,
        ref label,
    } = *frame_of;
    let tick_size = theme.tick_size();
    let bottom = i == last;
    let mut chart = ChartBuilder::on(area)
        .margin_top(theme.px(if i == 0 { 4.0 } else { 10.0 }))
        .margin_right(margin + theme.px(6.0))
        .margin_left(margin)
        .margin_bottom(if bottom { margin } else { 0 })
        .x_label_area_size(if bottom { x_area } else { tick_size })
        .y_label_area_size(y_area)
        .build_cartesian_2d(
            Ticked::new(shared_x, &x_ticks.values),
            Ticked::new(panel.y.range, &y_ticks.values),
        )?;
    let x_format = |v: &f64| {
        if bottom {
            x_ticks.label(*v)
        } else {
            String::new()
        }
    };
    let y_format = |v: &f64| y_ticks.label(*v);
    let mut mesh = chart.configure_mesh();
    mesh.bold_line_style(GRID)
        .light_line_style(TRANSPARENT)
        .axis_style(INK)
        .set_all_tick_mark_size(tick_size)
        .label_style(tick.clone())
        .axis_desc_style(fitted(root, label, &panel.y.label, height, theme))
        .x_label_formatter(&x_format)
        .y_label_formatter(&y_format)
        .y_desc(panel.y.label.clone());
    if bottom {
        mesh.x_desc(panel.x.label.clone());
    }
    if !panel.grid {
        mesh.disable_mesh();
    }
    mesh.draw()?;
    draw_layers(&mut chart, panel, theme, marks)?;
    frame(&mut chart, shared_x, panel.y.range)?;
    if panel.layers.iter().any(has_legend) {
        chart
            .configure_series_labels()
            .position(legend_corner(panel))
            .margin(theme.px(8.0))
            .background_style(WHITE.mix(0.9))
            .border_style(GRID)
            .label_font(tick.clone())
            .draw()?;
    }
    Ok(())
}

/// The axis-title style, shrunk if the (rotated) title is longer than its
/// panel is high.
fn fitted<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    style: &TextStyle<'static>,
    text: &str,
    room: f64,
    theme: &Theme,
) -> TextStyle<'static> {
    let wide = f64::from(text_width(root, text, style));
    if wide > room && wide > 0.0 {
        theme.font(16.0 * (room / wide).max(0.5))
    } else {
        style.clone()
    }
}

fn total_weight(figure: &Figure) -> f64 {
    figure
        .panels
        .iter()
        .map(|p| p.weight)
        .sum::<f64>()
        .max(f64::MIN_POSITIVE)
}

fn text_width<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    text: &str,
    style: &TextStyle,
) -> i32 {
    root.estimate_text_size(text, style)
        .map(|(w, _)| w as i32)
        .unwrap_or(0)
}

fn colorbar_ticks(colorbar: &ColorBar, height: u32, theme: &Theme) -> Ticks {
    let target = (f64::from(height) / 70.0 / theme.scale) as usize;
    Ticks::new(
        colorbar.range.0,
        colorbar.range.1,
        target.clamp(2, 8),
        false,
    )
}

fn line_height<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, style: &TextStyle) -> i32 {
    root.estimate_text_size("Mg", style)
        .map(|(_, h)| h as i32)
        .unwrap_or(12)
        .max(1)
}

fn has_legend(layer: &Layer) -> bool {
    matches!(
        layer,
        Layer::Dots {
            legend: Some(_),
            ..
        } | Layer::Lines {
            legend: Some(_),
            ..
        } | Layer::Failures {
            legend: Some(_),
            ..
        }
    )
}

/// The corner of a panel where the legend hides the fewest marks.
fn legend_corner(panel: &Panel) -> SeriesLabelPosition {
    let (x0, x1) = panel.x.range;
    let (y0, y1) = panel.y.range;
    let fx = |x: f64| (x - x0) / (x1 - x0);
    let fy = |y: f64| (y - y0) / (y1 - y0);
    let mut points: Vec<(f64, f64)> = Vec::new();
    for layer in &panel.layers {
        match layer {
            Layer::Dots { points: p, .. } => points.extend(p.iter().map(|&(x, y)| (fx(x), fy(y)))),
            Layer::Lines { paths, .. } => {
                points.extend(paths.iter().flatten().map(|&(x, y)| (fx(x), fy(y))))
            }
            _ => {}
        }
    }
    let hidden = |right: bool, top: bool| {
        points
            .iter()
            .filter(|&&(x, y)| {
                (if right { x > 0.6 } else { x < 0.4 }) && (if top { y > 0.75 } else { y < 0.25 })
            })
            .count()
    };
    [
        (SeriesLabelPosition::UpperRight, hidden(true, true)),
        (SeriesLabelPosition::UpperLeft, hidden(false, true)),
        (SeriesLabelPosition::LowerRight, hidden(true, false)),
        (SeriesLabelPosition::LowerLeft, hidden(false, false)),
    ]
    .into_iter()
    .min_by_key(|(_, n)| *n)
    .map_or(SeriesLabelPosition::UpperRight, |(corner, _)| corner)
}

fn frame<DB: DrawingBackend>(
    chart: &mut Chart<'_, DB>,
    x: (f64, f64),
    y: (f64, f64),
) -> DrawResult<DB> {
    chart.draw_series(std::iter::once(PathElement::new(
        vec![(x.0, y.1), (x.1, y.1), (x.1, y.0)],
        INK,
    )))?;
    Ok(())
}

fn draw_layers<'a, DB: DrawingBackend + 'a>(
    chart: &mut Chart<'a, DB>,
    panel: &Panel,
    theme: &Theme,
    marks: &MarkClass,
) -> DrawResult<DB> {
    for layer in &panel.layers {
        match layer {
            Layer::Dots {
                class,
                color,
                radius,
                points,
                legend,
            } => {
                let r = (radius * theme.scale).round().max(1.0) as u32;
                let style = color.filled();
                marks.set(Some(class));
                let series = chart.draw_series(points.iter().map(|&p| Circle::new(p, r, style)))?;
                marks.set(None);
                if let Some(text) = legend {
                    series.label(text.clone()).legend(move |(x, y)| {
                        EmptyElement::at((x + 8, y))
                            + PathElement::new(vec![(-8, 0), (8, 0)], style.stroke_width(2))
                            + Circle::new((0, 0), r.max(3), style)
                    });
                }
            }
            Layer::Lines {
                class,
                color,
                width,
                paths,
                legend,
            } => {
                let style = color.stroke_width(theme.px(*width) as u32);
                marks.set(Some(class));
                let mut last = None;
                for path in paths {
                    last = Some(
                        chart
                            .draw_series(std::iter::once(PathElement::new(path.clone(), style)))?,
                    );
                }
                marks.set(None);
                if let (Some(text), Some(series)) = (legend, last) {
                    series
                        .label(text.clone())
                        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], style));
                }
            }
            Layer::Failures { class, xs, legend } => {
                let size = theme.px(5.0);
                let y0 = panel.y.range.0;
                let style = FAILED.filled();
                marks.set(Some(class));
                let series = chart.draw_series(xs.iter().map(|&x| {
                    EmptyElement::at((x, y0)) + TriangleMarker::new((0, -size), size, style)
                }))?;
                marks.set(None);
                if let Some(text) = legend {
                    series
                        .label(text.clone())
                        .legend(move |(x, y)| TriangleMarker::new((x + 8, y), size, style));
                }
            }
            Layer::Cells(cells) => {
                for cell in cells {
                    marks.set(Some(cell.class));
                    chart.draw_series(std::iter::once(Rectangle::new(
                        [(cell.x.0, cell.y.0), (cell.x.1, cell.y.1)],
                        cell.color.filled(),
                    )))?;
                }
                marks.set(None);
            }
            Layer::Rule { x } => {
                marks.set(Some("selected"));
                chart.draw_series(std::iter::once(PathElement::new(
                    vec![(*x, panel.y.range.0), (*x, panel.y.range.1)],
                    SELECTED.stroke_width(theme.px(1.5) as u32),
                )))?;
                marks.set(None);
            }
            Layer::Outline { x, y } => {
                marks.set(Some("selected"));
                chart.draw_series(std::iter::once(Rectangle::new(
                    [(x.0, y.0), (x.1, y.1)],
                    WHITE.stroke_width(theme.px(2.5) as u32),
                )))?;
                marks.set(None);
            }
        }
    }
    Ok(())
}

fn draw_colorbar<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    colorbar: &ColorBar,
    ticks: &Ticks,
    theme: &Theme,
    (x_area, y_area): (i32, i32),
    margin: i32,
) -> DrawResult<DB> {
    let (lo, hi) = colorbar.range;
    let mut chart = ChartBuilder::on(area)
        .margin_top(theme.px(4.0))
        .margin_left(theme.px(8.0))
        .margin_right(margin)
        .margin_bottom(margin)
        .x_label_area_size(x_area)
        .set_label_area_size(LabelAreaPosition::Right, y_area)
        .build_cartesian_2d(
            Ticked::new((0.0, 1.0), &[]),
            Ticked::new((lo, hi), &ticks.values),
        )?;
    let format = |v: &f64| ticks.label(*v);
    chart
        .configure_mesh()
        .disable_mesh()
        .axis_style(INK)
        .set_all_tick_mark_size(theme.tick_size())
        .label_style(theme.tick())
        .axis_desc_style(theme.label())
        .y_label_formatter(&format)
        .y_desc(colorbar.label.clone())
        .draw()?;
    let steps = 128;
    let span = hi - lo;
    chart.draw_series((0..steps).map(|i| {
        let (a, b) = (
            f64::from(i) / f64::from(steps),
            f64::from(i + 1) / f64::from(steps),
        );
        Rectangle::new(
            [(0.0, lo + a * span), (1.0, lo + b * span)],
            viridis((a + b) / 2.0).filled(),
        )
    }))?;
    chart.draw_series(std::iter::once(PathElement::new(
        vec![(0.0, lo), (0.0, hi), (1.0, hi), (1.0, lo), (0.0, lo)],
        INK,
    )))?;
    if let Some((color, text)) = &colorbar.failed {
        // A swatch under the bar, in the room of its (empty) x labels.
        let (bar_x, bar_y) = chart.plotting_area().get_pixel_range();
        let (area_x, area_y) = area.get_pixel_range();
        let swatch = theme.px(16.0);
        let left = bar_x.start - area_x.start;
        let top = bar_y.end - area_y.start + theme.px(12.0);
        area.draw(&Rectangle::new(
            [(left, top), (left + swatch, top + swatch)],
            color.filled(),
        ))?;
        area.draw_text(
            text,
            &theme.tick().pos(Pos::new(HPos::Left, VPos::Center)),
            (left + swatch + theme.px(6.0), top + swatch / 2),
        )?;
    }
    Ok(())
}

/// The stride that keeps at most `cap` of `n` marks (1: keep all).
pub(crate) fn stride(n: usize, cap: usize) -> usize {
    n.div_ceil(cap.max(1)).max(1)
}

/// The note a thinned figure carries: "every 3rd of 100000 points shown".
pub(crate) fn thinned(stride: usize, total: usize, what: &str) -> String {
    let suffix = match (stride % 10, stride % 100) {
        (1, r) if r != 11 => "st",
        (2, r) if r != 12 => "nd",
        (3, r) if r != 13 => "rd",
        _ => "th",
    };
    format!("every {stride}{suffix} of {total} {what} shown")
}
