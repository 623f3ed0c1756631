//! Swarm convergence: the best and the mean L per iteration (Figures 10b
//! and 11b), or of the indicator the swarm optimised; and a simulation's
//! running Lyapunov exponent estimates, which show whether the averaging
//! window was long enough (the curves flatten) or not.
//!
//! The best curve shows what the optimisation found and when; the mean
//! shows whether the swarm as a whole moved or only one particle got lucky,
//! so both are drawn on one axis with a legend. An iteration whose
//! evaluations all failed has no mean (and no best, before any success):
//! its curve breaks there rather than joining across the gap, and the note
//! counts the failures.

use super::PlotError;
use super::figure::{Axis, BLUE, FAILED, Figure, GREEN, Layer, ORANGE, Panel};
use super::portrait::with_unit;
use super::ticks::{bounds, padded, quantity, significant};
use super::view::{Optimize, Simulate, objective_label, objective_short};
use chaoslab_worker::study::Clock;
use chaoslab_worker::study::pso::Goal;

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
    let objective = result.objective.as_ref();
    let name = objective_short(objective);
    let best_value = match objective {
        None => Some(result.best.l),
        Some(_) => result.best.value,
    };
    let best_value = best_value.map_or("undefined".to_string(), significant);
    let mut notes = vec![format!(
        "best {name} = {best_value} at {best_params} (iteration {}, particle {})",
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
        title: format!(
            "{}: swarm convergence ({} {name})",
            result.model.name(),
            match result.goal {
                Goal::Minimize => "minimize",
                Goal::Maximize => "maximize",
            }
        ),
        notes,
        panels: vec![Panel {
            x: Axis::new("iteration", padded(0.0, last.max(1.0), 0.04)).integer(),
            y: Axis::new(
                objective_label(objective),
                legend_room(padded(lo, hi, 0.05)),
            ),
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
                    legend: Some(format!("mean {name} of the swarm")),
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
                    legend: Some(format!("best {name} so far")),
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

/// The running estimates of a simulation's Lyapunov exponents against
/// the time (or iterate) they were taken at, one curve per exponent.
pub(crate) fn lyapunov(result: &Simulate) -> Result<Figure, PlotError> {
    let nothing = PlotError::NothingToPlot {
        result: "simulate",
        reason: "it carries no Lyapunov running estimates",
    };
    let lyapunov = result
        .indicators
        .as_ref()
        .and_then(|i| i.lyapunov.as_ref())
        .ok_or(nothing)?;
    let Some(c) = &lyapunov.convergence else {
        return Err(PlotError::NothingToPlot {
            result: "simulate",
            reason: "it carries no Lyapunov running estimates",
        });
    };
    // Dimensionless time gets no unit on its axis.
    let clock = result.model.clock();
    let time = match clock {
        Clock::Iterations | Clock::Seconds => quantity(clock.observable(), clock.unit()),
        Clock::TimeUnits => clock.observable().to_string(),
    };
    let colors = [BLUE, ORANGE, GREEN, FAILED];
    let mut layers = Vec::new();
    for (i, final_value) in lyapunov.exponents.iter().enumerate() {
        let path: Vec<(f64, f64)> =
            c.t.iter()
                .zip(&c.exponents)
                .filter_map(|(t, e)| Some((*t, *e.get(i)?)))
                .filter(|(t, v)| t.is_finite() && v.is_finite())
                .collect();
        layers.push(Layer::Lines {
            class: "exponent",
            color: colors[i % colors.len()],
            width: 1.5,
            paths: vec![path],
            legend: Some(format!(
                "exponent {} -> {}",
                i + 1,
                with_unit(significant(*final_value), &lyapunov.unit)
            )),
        });
    }
    let (x_lo, x_hi) = bounds(c.t.iter().copied()).unwrap_or((0.0, 1.0));
    let (lo, hi) = bounds(c.exponents.iter().flatten().copied()).unwrap_or((-1.0, 1.0));
    let (lo, hi) = (lo.min(0.0), hi.max(0.0));
    let hi = if hi > lo { hi } else { lo + 1.0 };
    Ok(Figure {
        title: format!(
            "{}: running Lyapunov exponent estimates",
            result.model.name()
        ),
        notes: vec![format!(
            "{} estimates over the averaging window; the last is the result",
            c.t.len()
        )],
        panels: vec![Panel {
            x: Axis::new(time, padded(x_lo, x_hi, 0.02)),
            y: Axis::new(
                quantity("Lyapunov exponent", &lyapunov.unit),
                legend_room(padded(lo, hi, 0.05)),
            ),
            weight: 1.0,
            grid: true,
            layers,
        }],
        colorbar: None,
    })
}
