//! Sweeps: L against one parameter, the bifurcation diagram over it
//! (Figures 2 and 3), and the L map over two parameters (Figure 7).
//!
//! A sweep is a grid of up to three axes, and a figure shows one or two of
//! them, so every sweep figure is a slice: the axes it does not show stay
//! at the coordinates of one grid point (the requested `point`, else the
//! first), named in a note. Failed points are never dropped quietly: they
//! break the L curve, stand as red markers on its axis, and are red cells
//! with their own swatch in the map, because where a sweep fails (a
//! locking mechanism, a divergent integration) is itself a finding.
//!
//! A sweep with chaos indicators also draws them beside L: each in a panel
//! of its own on the shared parameter axis (their units differ: L and K are
//! unitless, the exponent is per second or per iteration), under the
//! bifurcation diagram when the sweep kept one, so the eye reads down one
//! column where L, the exponent and K agree (periodic: L near 0, exponent
//! at most 0, K near 0) and where they do not.

use super::figure::{
    Axis, BLUE, Cell, ColorBar, FAILED, Figure, GREEN, GRID, INK, Layer, ORANGE, PURPLE, Panel,
    stride, thinned, viridis,
};
use super::portrait::with_unit;
use super::ticks::{bounds, padded, quantity, significant};
use super::view::{Grid as _, Sweep};
use super::{Budget, PlotError, PlotKind, PlotRequest};

/// The grid points of one axis through a base point.
struct Slice {
    axis: usize,
    /// Flat indices along the axis, in axis order.
    points: Vec<usize>,
    /// "l3 = 0.06 m" for the axes held fixed.
    fixed: Option<String>,
}

fn base_point(sweep: &Sweep, request: &PlotRequest) -> Result<Vec<usize>, PlotError> {
    match request.point {
        Some(point) if point >= sweep.points.len() => Err(PlotError::PointOutOfRange {
            point,
            points: sweep.points.len(),
        }),
        Some(point) => Ok(sweep.unflatten(point)),
        None => Ok(vec![0; sweep.axes.len()]),
    }
}

fn checked_axis(sweep: &Sweep, axis: usize) -> Result<usize, PlotError> {
    if axis < sweep.axes.len() {
        Ok(axis)
    } else {
        Err(PlotError::AxisOutOfRange {
            axis,
            axes: sweep.axes.len(),
        })
    }
}

fn fixed_note(sweep: &Sweep, base: &[usize], shown: &[usize]) -> Option<String> {
    let parts: Vec<String> = (0..sweep.axes.len())
        .filter(|k| !shown.contains(k))
        .map(|k| {
            let axis = &sweep.axes[k];
            format!(
                "{} = {}",
                axis.param,
                with_unit(significant(axis.values[base[k]]), &axis.unit)
            )
        })
        .collect();
    (!parts.is_empty()).then(|| format!("at {}", parts.join(", ")))
}

/// "point 4: omega_rpm = 300 r/min, l3 = 0.06 m, L = 0.2514" for the
/// point a request marks.
fn selected_note(sweep: &Sweep, request: &PlotRequest) -> Option<String> {
    let point = request.point?;
    let p = sweep.points.get(point)?;
    let params: Vec<String> = sweep
        .axes
        .iter()
        .zip(&p.params)
        .map(|(a, v)| format!("{} = {}", a.param, with_unit(significant(*v), &a.unit)))
        .collect();
    let l = match sweep.l[point] {
        Some(l) if sweep.succeeded(point) => format!("L = {}", significant(l)),
        _ => "failed".to_string(),
    };
    Some(format!("marked: point {point}, {}, {l}", params.join(", ")))
}

fn slice(sweep: &Sweep, request: &PlotRequest) -> Result<Slice, PlotError> {
    let axis = checked_axis(sweep, request.x_axis.unwrap_or(0))?;
    let base = base_point(sweep, request)?;
    let points = (0..sweep.shape[axis])
        .map(|i| {
            let mut index = base.clone();
            index[axis] = i;
            sweep.flatten(&index)
        })
        .collect();
    Ok(Slice {
        axis,
        points,
        fixed: fixed_note(sweep, &base, &[axis]),
    })
}

fn l_range(values: Vec<f64>) -> (f64, f64) {
    match bounds(values) {
        // L is a non-negative score: keep 0 in view so the eye can compare.
        Some((lo, hi)) => {
            let lo = lo.min(0.0);
            let hi = if hi > lo { hi } else { lo + 1.0 };
            padded(lo, hi, 0.05)
        }
        None => (0.0, 1.0),
    }
}

/// The L panel of a slice: curve segments between successful neighbours,
/// a marker per successful point, a red marker per failed one.
fn l_panel(sweep: &Sweep, slice: &Slice, x: Axis, request: &PlotRequest) -> Panel {
    let curve = Curve {
        label: "uniformity L".to_string(),
        classes: ("lline", "lpt"),
        color: BLUE,
        zero_line: false,
    };
    curve_panel(sweep, slice, x, request, &sweep.l, curve, l_range)
}

/// How one quantity over the swept parameter is drawn.
struct Curve {
    label: String,
    /// Classes of the segments and of the markers.
    classes: (&'static str, &'static str),
    color: plotters::style::RGBColor,
    /// A line at 0 (the sign of an exponent is the finding).
    zero_line: bool,
}

/// A panel of `values` (one per grid point, flat order) along a slice.
fn curve_panel(
    sweep: &Sweep,
    slice: &Slice,
    x: Axis,
    request: &PlotRequest,
    values: &[Option<f64>],
    curve: Curve,
    range: fn(Vec<f64>) -> (f64, f64),
) -> Panel {
    let params = &sweep.axes[slice.axis].values;
    let mut paths: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut current = Vec::new();
    let mut failures = Vec::new();
    let mut markers = Vec::new();
    for (i, &flat) in slice.points.iter().enumerate() {
        match values.get(flat).copied().flatten() {
            Some(v) if sweep.succeeded(flat) && v.is_finite() => {
                current.push((params[i], v));
                markers.push((params[i], v));
            }
            _ => {
                failures.push(params[i]);
                if !current.is_empty() {
                    paths.push(std::mem::take(&mut current));
                }
            }
        }
    }
    if !current.is_empty() {
        paths.push(current);
    }
    let mut layers = vec![
        Layer::Lines {
            class: curve.classes.0,
            color: curve.color,
            width: 1.5,
            paths,
            legend: None,
        },
        Layer::Dots {
            class: curve.classes.1,
            color: curve.color,
            radius: if markers.len() > 100 { 1.4 } else { 2.5 },
            points: markers.clone(),
            legend: None,
        },
    ];
    if curve.zero_line {
        layers.insert(
            0,
            Layer::Lines {
                class: "zero",
                color: GRID,
                width: 1.5,
                paths: vec![vec![(x.range.0, 0.0), (x.range.1, 0.0)]],
                legend: None,
            },
        );
    }
    if !failures.is_empty() {
        let count = failures.len();
        layers.push(Layer::Failures {
            class: "failed",
            xs: failures,
            legend: Some(format!("failed ({count})")),
        });
    }
    if let Some(point) = request.point {
        layers.insert(
            0,
            Layer::Rule {
                x: sweep.points[point].params[slice.axis],
            },
        );
    }
    Panel {
        x,
        y: Axis::new(curve.label, range(markers.iter().map(|m| m.1).collect())),
        weight: 1.0,
        grid: true,
        layers,
    }
}

/// An exponent's range: 0 always in view, with its sign the finding.
fn signed_range(values: Vec<f64>) -> (f64, f64) {
    match bounds(values) {
        Some((lo, hi)) => {
            let (lo, hi) = (lo.min(0.0), hi.max(0.0));
            let hi = if hi > lo { hi } else { lo + 1.0 };
            padded(lo, hi, 0.08)
        }
        None => (-1.0, 1.0),
    }
}

/// K and permutation entropy live in [0, 1].
fn unit_range(_values: Vec<f64>) -> (f64, f64) {
    padded(0.0, 1.0, 0.05)
}

fn x_axis_of(sweep: &Sweep, axis: usize) -> Axis {
    let a = &sweep.axes[axis];
    let (lo, hi) = bounds(a.values.iter().copied()).unwrap_or((0.0, 1.0));
    Axis::new(quantity(&a.param, &a.unit), padded(lo, hi, 0.02))
}

fn failed_note(sweep: &Sweep, slice: &Slice) -> Option<String> {
    let failed = slice
        .points
        .iter()
        .filter(|&&p| !sweep.succeeded(p))
        .count();
    (failed > 0).then(|| format!("{failed} of {} points failed", slice.points.len()))
}

pub(crate) fn uniformity(sweep: &Sweep, request: &PlotRequest) -> Result<Figure, PlotError> {
    let slice = slice(sweep, request)?;
    let param = &sweep.axes[slice.axis].param;
    let x = x_axis_of(sweep, slice.axis);
    let notes = slice
        .fixed
        .clone()
        .into_iter()
        .chain(failed_note(sweep, &slice))
        .chain(selected_note(sweep, request))
        .collect();
    Ok(Figure {
        title: format!("{}: uniformity L over {param}", sweep.model.name()),
        notes,
        panels: vec![l_panel(sweep, &slice, x, request)],
        colorbar: None,
    })
}

pub(crate) fn bifurcation(
    sweep: &Sweep,
    request: &PlotRequest,
    budget: Budget,
) -> Result<Figure, PlotError> {
    let slice = slice(sweep, request)?;
    let x = x_axis_of(sweep, slice.axis);
    let (top, mut notes) = bifurcation_panel(sweep, &slice, x.clone(), request, budget)?;
    let bottom = l_panel(sweep, &slice, x, request);
    notes.extend(failed_note(sweep, &slice));
    notes.extend(selected_note(sweep, request));
    Ok(Figure {
        title: format!(
            "{}: bifurcation diagram and uniformity L over {}",
            sweep.model.name(),
            sweep.axes[slice.axis].param
        ),
        notes,
        panels: vec![top, bottom],
        colorbar: None,
    })
}

/// The sampled values of the bifurcation observable per parameter value,
/// and the notes that say what it holds.
fn bifurcation_panel(
    sweep: &Sweep,
    slice: &Slice,
    x: Axis,
    request: &PlotRequest,
    budget: Budget,
) -> Result<(Panel, Vec<String>), PlotError> {
    let Some(observable) = &sweep.bifurcation else {
        return Err(PlotError::KindNotAvailable {
            plot: PlotKind::Bifurcation,
            result: "sweep",
            available: vec![PlotKind::Uniformity],
        });
    };
    let values = &sweep.axes[slice.axis].values;
    let columns: Vec<(f64, &[f64])> = slice
        .points
        .iter()
        .enumerate()
        .filter_map(|(i, &flat)| {
            let b = sweep.points[flat].bifurcation.as_deref()?;
            Some((values[i], b))
        })
        .collect();
    let total: usize = columns.iter().map(|(_, b)| b.len()).sum();
    let step = stride(total, budget.max_marks);
    let dots: Vec<(f64, f64)> = columns
        .iter()
        .flat_map(|(x, b)| b.iter().step_by(step).map(move |v| (*x, *v)))
        .filter(|(_, v)| v.is_finite())
        .collect();
    let (lo, hi) = bounds(dots.iter().map(|d| d.1)).unwrap_or((0.0, 1.0));
    let mut top_layers = vec![Layer::Dots {
        class: "pt",
        color: INK,
        radius: 0.8,
        points: dots,
        legend: None,
    }];
    if let Some(point) = request.point {
        top_layers.insert(
            0,
            Layer::Rule {
                x: sweep.points[point].params[slice.axis],
            },
        );
    }
    let top = Panel {
        x,
        y: Axis::new(
            quantity(&observable.observable, &observable.unit),
            padded(lo, hi, 0.04),
        ),
        weight: 2.0,
        grid: false,
        layers: top_layers,
    };
    let mut notes: Vec<String> = slice.fixed.clone().into_iter().collect();
    notes.push(if step > 1 {
        thinned(step, total, "values")
    } else {
        format!(
            "{total} sampled values of {} at {} parameter values",
            observable.observable,
            columns.len()
        )
    });
    Ok((top, notes))
}

/// L and the indicators over one swept parameter, on a shared axis.
pub(crate) fn indicators(
    sweep: &Sweep,
    request: &PlotRequest,
    budget: Budget,
) -> Result<Figure, PlotError> {
    let Some(grids) = &sweep.indicators else {
        return Err(PlotError::KindNotAvailable {
            plot: PlotKind::Indicators,
            result: "sweep",
            available: vec![PlotKind::Uniformity],
        });
    };
    let slice = slice(sweep, request)?;
    let x = x_axis_of(sweep, slice.axis);
    let mut panels = Vec::new();
    let mut notes = Vec::new();
    if sweep.bifurcation.is_some() {
        let (top, top_notes) = bifurcation_panel(sweep, &slice, x.clone(), request, budget)?;
        panels.push(top);
        notes = top_notes;
    } else {
        notes.extend(slice.fixed.clone());
    }
    // Short labels: four panels share the height, and a label longer than
    // its panel would be squeezed into the tick labels.
    let l_curve = Curve {
        label: "L".to_string(),
        classes: ("lline", "lpt"),
        color: BLUE,
        zero_line: false,
    };
    panels.push(curve_panel(
        sweep,
        &slice,
        x.clone(),
        request,
        &sweep.l,
        l_curve,
        l_range,
    ));
    let mut shown = vec!["L"];
    if let Some(lyapunov) = &grids.lyapunov {
        let largest: Vec<Option<f64>> = lyapunov
            .iter()
            .map(|e| e.as_ref().and_then(|e| e.first().copied()))
            .collect();
        let curve = Curve {
            label: quantity("λ₁", &sweep.exponent_unit()),
            classes: ("lyap-line", "lyap"),
            color: ORANGE,
            zero_line: true,
        };
        panels.push(curve_panel(
            sweep,
            &slice,
            x.clone(),
            request,
            &largest,
            curve,
            signed_range,
        ));
        shown.push("the largest Lyapunov exponent");
    }
    // K and permutation entropy live in [0, 1].
    let unitless = [
        (&grids.zero_one, "K (0-1 test)", ("k-line", "k"), GREEN, "K"),
        (
            &grids.permutation_entropy,
            "PE",
            ("pe-line", "pe"),
            PURPLE,
            "permutation entropy",
        ),
    ];
    for (grid, label, classes, color, name) in unitless {
        if let Some(values) = grid {
            let curve = Curve {
                label: label.to_string(),
                classes,
                color,
                zero_line: false,
            };
            panels.push(curve_panel(
                sweep,
                &slice,
                x.clone(),
                request,
                values,
                curve,
                unit_range,
            ));
            shown.push(name);
        }
    }
    notes.extend(failed_note(sweep, &slice));
    notes.extend(selected_note(sweep, request));
    let last = shown.pop().unwrap_or("L");
    let listed = if shown.is_empty() {
        last.to_string()
    } else {
        format!("{} and {last}", shown.join(", "))
    };
    Ok(Figure {
        title: format!(
            "{}: {listed} over {}",
            sweep.model.name(),
            sweep.axes[slice.axis].param
        ),
        notes,
        panels,
        colorbar: None,
    })
}

/// Cell edges for axis values: halfway to each neighbour, and as far again
/// beyond the ends. Values need not be sorted or evenly spaced.
fn edges(values: &[f64]) -> Vec<(f64, f64)> {
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|a, b| values[*a].total_cmp(&values[*b]));
    let sorted: Vec<f64> = order.iter().map(|&i| values[i]).collect();
    let mut out = vec![(0.0, 0.0); values.len()];
    for (rank, &i) in order.iter().enumerate() {
        let v = sorted[rank];
        let below = rank.checked_sub(1).map(|r| (v + sorted[r]) / 2.0);
        let above = sorted.get(rank + 1).map(|n| (v + n) / 2.0);
        let (lo, hi) = match (below, above) {
            (Some(lo), Some(hi)) => (lo, hi),
            (Some(lo), None) => (lo, v + (v - lo)),
            (None, Some(hi)) => (v - (hi - v), hi),
            (None, None) => padded(v, v, 0.0),
        };
        out[i] = (lo, hi);
    }
    out
}

pub(crate) fn heat_map(sweep: &Sweep, request: &PlotRequest) -> Result<Figure, PlotError> {
    let xa = checked_axis(sweep, request.x_axis.unwrap_or(0))?;
    let ya = match request.y_axis {
        Some(y) => checked_axis(sweep, y)?,
        None => (0..sweep.axes.len()).find(|&k| k != xa).unwrap_or(xa),
    };
    if xa == ya {
        return Err(PlotError::SameAxis { axis: xa });
    }
    let base = base_point(sweep, request)?;
    let (x_axis, y_axis) = (&sweep.axes[xa], &sweep.axes[ya]);
    let (x_edges, y_edges) = (edges(&x_axis.values), edges(&y_axis.values));
    let mut grid = Vec::new();
    for i in 0..sweep.shape[xa] {
        for j in 0..sweep.shape[ya] {
            let mut index = base.clone();
            index[xa] = i;
            index[ya] = j;
            grid.push((i, j, sweep.flatten(&index)));
        }
    }
    let ok = |flat: usize| sweep.l[flat].filter(|l| l.is_finite() && sweep.succeeded(flat));
    let (lo, hi) = match bounds(grid.iter().filter_map(|&(_, _, f)| ok(f))) {
        Some((lo, hi)) => {
            let lo = lo.min(0.0);
            (lo, if hi > lo { hi } else { lo + 1.0 })
        }
        None => (0.0, 1.0),
    };
    let failed = grid.iter().filter(|&&(_, _, f)| ok(f).is_none()).count();
    let cells: Vec<Cell> = grid
        .iter()
        .map(|&(i, j, flat)| match ok(flat) {
            Some(l) => Cell {
                x: x_edges[i],
                y: y_edges[j],
                color: viridis((l - lo) / (hi - lo)),
                class: "cell",
            },
            None => Cell {
                x: x_edges[i],
                y: y_edges[j],
                color: FAILED,
                class: "cell-failed",
            },
        })
        .collect();
    let mut layers = vec![Layer::Cells(cells)];
    if let Some(point) = request.point {
        let index = sweep.unflatten(point);
        layers.push(Layer::Outline {
            x: x_edges[index[xa]],
            y: y_edges[index[ya]],
        });
    }
    let span = |e: &[(f64, f64)]| {
        let lo = e.iter().map(|c| c.0).fold(f64::INFINITY, f64::min);
        let hi = e.iter().map(|c| c.1).fold(f64::NEG_INFINITY, f64::max);
        (lo, hi)
    };
    let notes = fixed_note(sweep, &base, &[xa, ya])
        .into_iter()
        .chain(std::iter::once(format!(
            "{} x {} points{}",
            sweep.shape[xa],
            sweep.shape[ya],
            if failed > 0 {
                format!(", {failed} failed")
            } else {
                String::new()
            }
        )))
        .chain(selected_note(sweep, request))
        .collect();
    Ok(Figure {
        title: format!(
            "{}: uniformity L over {} and {}",
            sweep.model.name(),
            x_axis.param,
            y_axis.param
        ),
        notes,
        panels: vec![Panel {
            x: Axis::new(quantity(&x_axis.param, &x_axis.unit), span(&x_edges)),
            y: Axis::new(quantity(&y_axis.param, &y_axis.unit), span(&y_edges)),
            weight: 1.0,
            grid: false,
            layers,
        }],
        colorbar: Some(ColorBar {
            label: "uniformity L".to_string(),
            range: (lo, hi),
            failed: (failed > 0).then(|| (FAILED, format!("failed ({failed})"))),
        }),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cells_meet_halfway_between_unevenly_spaced_values() {
        let e = edges(&[0.01, 0.06, 0.151]);
        let expected = [(-0.015, 0.035), (0.035, 0.1055), (0.1055, 0.1965)];
        for (got, want) in e.iter().zip(expected) {
            assert!(
                (got.0 - want.0).abs() < 1e-12 && (got.1 - want.1).abs() < 1e-12,
                "{e:?}"
            );
        }
        // Order of the values does not matter.
        let e = edges(&[3.0, 1.0, 2.0]);
        assert_eq!(e, [(2.5, 3.5), (0.5, 1.5), (1.5, 2.5)]);
        let one = edges(&[5.0]);
        assert!(one[0].0 < 5.0 && one[0].1 > 5.0);
    }
}
