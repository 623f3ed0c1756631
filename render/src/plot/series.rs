//! Time series: every sampled observable against time, one panel each.
//!
//! Observables of one simulation have different units (dm, m/s, N m), so
//! they get a panel each, stacked on one shared time axis, rather than one
//! axis with incomparable curves. A flow's samples are joined into a
//! curve; a map's iterates are not a curve (the line between x_n and
//! x_n+1 means nothing) and are drawn as dots. A curve of far more samples
//! than pixel columns is drawn as its per-column min/max envelope, which
//! looks the same and keeps the file small; the figure says so.

use super::figure::{Axis, BLUE, Figure, Layer, Panel, scale_for, stride, thinned};
use super::ticks::{bounds, padded, quantity};
use super::view::{Series, Simulate};
use super::{Budget, PlotError};

/// Panel height below which three tick labels collide, at the 600-px
/// scale: all twelve five-bar observables fit the default 800 x 600.
const MIN_PANEL_HEIGHT: f64 = 40.0;

pub(crate) fn figure(
    result: &Simulate,
    selected: Option<&[String]>,
    budget: Budget,
) -> Result<Figure, PlotError> {
    let time = result.time_series();
    let shown = shown_series(result, selected, time)?;
    if shown.is_empty() {
        return Err(PlotError::NothingToPlot {
            result: "simulate",
            reason: "no observable besides the time was sampled",
        });
    }
    let (width, height) = budget.size;
    let scale = scale_for(budget.size);
    // The header and the x axis take about a quarter of the height.
    let min_height = (shown.len() as f64 * MIN_PANEL_HEIGHT * scale / 0.75).ceil() as u32;
    if height < min_height {
        return Err(PlotError::TooManyPanels {
            panels: shown.len(),
            height,
            min_height,
        });
    }

    let samples = shown[0].values.len();
    let is_map = result.model.clock().is_map();
    let (x_values, x_label): (Vec<f64>, String) = match time {
        Some(t) => (t.values.clone(), quantity(&t.name, &t.unit)),
        None => (
            (0..samples).map(|k| k as f64).collect(),
            "sample".to_string(),
        ),
    };
    let x_bounds = bounds(x_values.iter().copied()).unwrap_or((0.0, 1.0));
    let x_range = padded(x_bounds.0, x_bounds.1, 0.01);

    let mut notes = vec![format!("{samples} samples")];
    let columns = width as usize;
    let envelope = !is_map && samples > 10 * columns;
    let step = stride(samples, budget.max_marks / shown.len().max(1));
    if envelope {
        notes[0] =
            format!("{samples} samples, each curve drawn as its min/max envelope per pixel column");
    } else if is_map && step > 1 {
        notes[0] = thinned(step, samples, "iterates");
    }

    let panels = shown
        .iter()
        .map(|s| {
            let pairs: Vec<(f64, f64)> = x_values
                .iter()
                .copied()
                .zip(s.values.iter().copied())
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .collect();
            let y_bounds = bounds(pairs.iter().map(|p| p.1)).unwrap_or((0.0, 1.0));
            let layer = if is_map {
                Layer::Dots {
                    class: "pt",
                    color: BLUE,
                    radius: 1.4,
                    points: pairs.into_iter().step_by(step).collect(),
                    legend: None,
                }
            } else {
                Layer::Lines {
                    class: "series",
                    color: BLUE,
                    width: 1.0,
                    paths: vec![if envelope {
                        min_max_envelope(&pairs, columns)
                    } else {
                        pairs
                    }],
                    legend: None,
                }
            };
            let mut x = Axis::new(x_label.clone(), x_range);
            if is_map {
                x = x.integer();
            }
            Panel {
                x,
                y: Axis::new(
                    quantity(&s.name, &s.unit),
                    padded(y_bounds.0, y_bounds.1, 0.06),
                ),
                weight: 1.0,
                grid: true,
                layers: vec![layer],
            }
        })
        .collect();
    Ok(Figure {
        title: format!("{}: time series", result.model.name()),
        notes,
        panels,
        colorbar: None,
    })
}

/// The series a plot shows: those asked for, by name, or every one but
/// the time.
fn shown_series<'a>(
    result: &'a Simulate,
    selected: Option<&[String]>,
    time: Option<&Series>,
) -> Result<Vec<&'a Series>, PlotError> {
    let names = || result.series.iter().map(|s| s.name.clone()).collect();
    match selected {
        Some(names_asked) => names_asked
            .iter()
            .map(|name| {
                result
                    .series
                    .iter()
                    .find(|s| &s.name == name)
                    .ok_or_else(|| PlotError::UnknownSeries {
                        name: name.clone(),
                        available: names(),
                    })
            })
            .collect(),
        None => Ok(result
            .series
            .iter()
            .filter(|s| Some(s.name.as_str()) != time.map(|t| t.name.as_str()))
            .collect()),
    }
}

/// For each of `columns` equal runs of samples: its first, lowest, highest
/// and last sample, in sample order. Drawn at one pixel per column this is
/// the same picture as every sample joined.
fn min_max_envelope(pairs: &[(f64, f64)], columns: usize) -> Vec<(f64, f64)> {
    let per_column = pairs.len().div_ceil(columns.max(1)).max(1);
    let mut out = Vec::with_capacity(4 * columns);
    for chunk in pairs.chunks(per_column) {
        let (mut lo, mut hi) = (0, 0);
        for (i, p) in chunk.iter().enumerate() {
            if p.1 < chunk[lo].1 {
                lo = i;
            }
            if p.1 > chunk[hi].1 {
                hi = i;
            }
        }
        let mut keep = vec![0, lo, hi, chunk.len() - 1];
        keep.sort_unstable();
        keep.dedup();
        out.extend(keep.into_iter().map(|i| chunk[i]));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_envelope_keeps_every_extreme_in_order() {
        let pairs: Vec<(f64, f64)> = (0..1000)
            .map(|i| (i as f64, (i as f64 * 0.37).sin()))
            .collect();
        let env = min_max_envelope(&pairs, 50);
        assert!(env.len() <= 200 && env.len() >= 100);
        assert!(env.windows(2).all(|w| w[0].0 < w[1].0), "in sample order");
        for chunk in pairs.chunks(20) {
            let hi = chunk.iter().map(|p| p.1).fold(f64::MIN, f64::max);
            let lo = chunk.iter().map(|p| p.1).fold(f64::MAX, f64::min);
            assert!(env.iter().any(|p| p.1 == hi) && env.iter().any(|p| p.1 == lo));
        }
        assert_eq!(env.first(), pairs.first());
        assert_eq!(env.last(), pairs.last());
    }
}
