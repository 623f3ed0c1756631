//! Phase portraits: the point clouds that L measures (Figures 8, 10a, 11a).
//!
//! A portrait is drawn as the cloud itself, one dot per point, on axes
//! named after its observables with their units, because the eye judges
//! uniformity from exactly that picture. Portraits are 2-D almost always;
//! a 1-D portrait (the logistic map's x) has no second coordinate, so its
//! points are drawn against their sample number, and an n-D one is shown
//! by its first two coordinates with a note saying which were left out.

use super::figure::{Axis, BLUE, Figure, Layer, Panel, stride, thinned};
use super::ticks::{bounds, padded, quantity, significant};
use super::view::{Analyze, Optimize, Portrait, Simulate};
use super::{Budget, PlotError};

pub(crate) fn simulate(result: &Simulate, budget: Budget) -> Figure {
    figure(
        &result.portrait,
        format!("{}: phase portrait", result.model.name()),
        Some(result.uniformity.l),
        Vec::new(),
        budget,
    )
}

pub(crate) fn optimize(result: &Optimize, budget: Budget) -> Figure {
    let best = &result.best;
    let params = result
        .parameters
        .iter()
        .filter_map(|b| {
            let value = best.params.get(&b.param)?;
            Some(format!(
                "{} = {}",
                b.param,
                with_unit(significant(*value), &b.unit)
            ))
        })
        .collect::<Vec<_>>()
        .join(", ");
    figure(
        &best.portrait,
        format!("{}: best phase portrait of the swarm", result.model.name()),
        Some(best.l),
        vec![format!(
            "{params} (iteration {}, particle {})",
            best.iteration, best.particle
        )],
        budget,
    )
}

pub(crate) fn analyze(result: &Analyze, budget: Budget) -> Result<Figure, PlotError> {
    let portrait = result.portrait.as_ref().ok_or(PlotError::NothingToPlot {
        result: "analyze",
        reason: "an analysis of points carries no portrait; analyse a series to get one",
    })?;
    Ok(figure(
        portrait,
        "Measured phase portrait".to_string(),
        Some(result.uniformity.l),
        Vec::new(),
        budget,
    ))
}

pub(crate) fn with_unit(value: String, unit: &str) -> String {
    if unit.is_empty() || unit == "1" {
        value
    } else {
        format!("{value} {unit}")
    }
}

fn figure(
    portrait: &Portrait,
    title: String,
    l: Option<f64>,
    mut notes: Vec<String>,
    budget: Budget,
) -> Figure {
    let total = portrait.points.len();
    let step = stride(total, budget.max_marks);
    let points: Vec<(f64, f64)> = portrait
        .points
        .iter()
        .enumerate()
        .step_by(step)
        .map(|(k, p)| match p.as_slice() {
            [x] => (k as f64, *x),
            [x, y, ..] => (*x, *y),
            [] => (k as f64, f64::NAN),
        })
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect();
    let dimension = portrait.axes.len();
    let axis = |i: usize| quantity(&portrait.axes[i], &portrait.units[i]);
    let (x_label, y_label) = if dimension == 1 {
        ("sample".to_string(), axis(0))
    } else {
        (axis(0), axis(1))
    };
    if dimension > 2 {
        notes.push(format!(
            "{dimension}-D portrait shown on its first two axes ({} not shown)",
            portrait.axes[2..].join(", ")
        ));
    }
    if dimension == 1 {
        notes.push(format!(
            "1-D portrait: {} against sample number",
            portrait.axes[0]
        ));
    }
    notes.push(if step > 1 {
        thinned(step, total, "points")
    } else {
        format!("{total} points")
    });
    let x_bounds = bounds(points.iter().map(|p| p.0)).unwrap_or((0.0, 1.0));
    let y_bounds = bounds(points.iter().map(|p| p.1)).unwrap_or((0.0, 1.0));
    let mut x = Axis::new(x_label, padded(x_bounds.0, x_bounds.1, 0.04));
    if dimension == 1 {
        x = x.integer();
    }
    let l = l.map_or("undefined".to_string(), significant);
    Figure {
        title: format!("{title}, L = {l}"),
        notes,
        panels: vec![Panel {
            x,
            y: Axis::new(y_label, padded(y_bounds.0, y_bounds.1, 0.04)),
            weight: 1.0,
            grid: true,
            layers: vec![Layer::Dots {
                class: "pt",
                color: BLUE,
                radius: if total > 20_000 { 1.0 } else { 1.6 },
                points,
                legend: None,
            }],
        }],
        colorbar: None,
    }
}
