//! Swarm convergence: the best and the mean L per iteration (Figures 10b
//! and 11b).
//!
//! The best curve shows what the optimisation found and when; the mean
//! shows whether the swarm as a whole moved or only one particle got lucky,
//! so both are drawn on one axis with a legend. An iteration whose
//! evaluations all failed has no mean (and no best, before any success):
//! its curve breaks there rather than joining across the gap, and the note
//! counts the failures.

use super::figure::{Axis, BLUE, Figure, Layer, ORANGE, Panel};
use super::portrait::with_unit;
use super::ticks::{bounds, padded, significant};
use super::view::Optimize;

pub(crate) fn figure(result: &Optimize) -> Figure {
    let history = &result.history;
    let pick = |f: fn(&super::view::Generation) -> Option<f64>| -> Vec<Option<(f64, f64)>> {
        history
            .iter()
            .map(|g| {
                f(g).filter(|v| v.is_finite())
                    .map(|v| (g.iteration as f64, v))
            })
            .collect()
    };
    let best = pick(|g| g.best);
    let mean = pick(|g| g.mean);
    let curve = |points: &[Option<(f64, f64)>]| -> Vec<Vec<(f64, f64)>> {
        points
            .split(Option::is_none)
            .filter(|run| !run.is_empty())
            .map(|run| run.iter().flatten().copied().collect())
            .collect()
    };
    let all = best.iter().chain(&mean).flatten();
    let (lo, hi) = bounds(all.map(|p| p.1)).unwrap_or((0.0, 1.0));
    let (lo, hi) = (lo.min(0.0), if hi > lo.min(0.0) { hi } else { 1.0 });
    let last = history.iter().map(|g| g.iteration).max().unwrap_or(0) as f64;
    let failed: usize = history.iter().map(|g| g.failed).sum();

    let best_params = result
        .parameters
        .iter()
        .filter_map(|b| {
            let v = result.best.params.get(&b.param)?;
            Some(format!(
                "{} = {}",
                b.param,
                with_unit(significant(*v), &b.unit)
            ))
        })
        .collect::<Vec<_>>()
        .join(", ");
    let best_l = result.best.l.map_or("undefined".to_string(), significant);
    let mut notes = vec![format!(
        "best L = {best_l} at {best_params} (iteration {}, particle {})",
        result.best.iteration, result.best.particle
    )];
    notes.push(format!(
        "{} evaluations over {} iterations{}",
        result.evaluations.len(),
        history.len(),
        if failed > 0 {
            format!(", {failed} failed")
        } else {
            String::new()
        }
    ));
    Figure {
        title: format!("{}: swarm convergence ({} L)", result.model, result.goal),
        notes,
        panels: vec![Panel {
            x: Axis::new("iteration", padded(0.0, last.max(1.0), 0.04)).integer(),
            y: Axis::new("uniformity L", legend_room(padded(lo, hi, 0.05))),
            weight: 1.0,
            grid: true,
            layers: vec![
                Layer::Lines {
                    class: "mean-line",
                    color: ORANGE,
                    width: 2.0,
                    paths: curve(&mean),
                    legend: None,
                },
                Layer::Dots {
                    class: "mean",
                    color: ORANGE,
                    radius: 3.0,
                    points: mean.iter().flatten().copied().collect(),
                    legend: Some("mean L of the swarm".to_string()),
                },
                Layer::Lines {
                    class: "best-line",
                    color: BLUE,
                    width: 2.0,
                    paths: curve(&best),
                    legend: None,
                },
                Layer::Dots {
                    class: "best",
                    color: BLUE,
                    radius: 3.0,
                    points: best.iter().flatten().copied().collect(),
                    legend: Some("best L so far".to_string()),
                },
            ],
        }],
        colorbar: None,
    }
}

/// Head room over the curves for the legend.
fn legend_room((lo, hi): (f64, f64)) -> (f64, f64) {
    (lo, hi + (hi - lo) * 0.2)
}
