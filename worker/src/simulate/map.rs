//! A map iterated over a spec's window: its samples at the grid's
//! iterates and, when exponents are asked for, its tangent vectors carried
//! by the tangent map.
//!
//! Maps need no solver: an iteration is the step, and the divergence, the
//! cancel token and the budget are looked at as a flow's driver looks at
//! them. The lanes' map runs (`lanes`) go through the same events in the
//! same order, so a map's result is the same whichever path ran it.

use super::drive::step_weight;
use super::{Diagnostics, LyapunovSpec, PROGRESS_TOTAL, SimulateError, SimulationSpec, map_grid};
use crate::control::{CancelToken, Progress, StepBudget};
use crate::integrate::variational::{set_vector, vector};
use crate::integrate::{DIVERGENCE_LIMIT, IntegrateError, IteratedMap, StepStats};
use crate::metric::lyapunov::{LyapunovError, LyapunovEstimate, Spectrum};

/// Map iterations between two looks at the cancel token and the budget.
pub(super) const MAP_CHECK_EVERY: u64 = 1 << 16;

/// Iterates a map: samples at the grid's iterates and, with a Lyapunov
/// spec, carries tangent vectors through the tangent map from x_0 up to
/// iterate transient + duration, averaging over the last `duration`.
pub(super) fn run_map<const N: usize, F: IteratedMap<N>>(
    map: &F,
    spec: &SimulationSpec,
    columns: &mut [Vec<f64>],
    cancel: &CancelToken,
    budget: &StepBudget,
    progress: &dyn Progress,
    observe: impl Fn(&str, u64, &[f64; N]) -> f64,
) -> Result<(Diagnostics, Option<LyapunovEstimate>), SimulateError> {
    let (transient, stride, count) = map_grid(&spec.window, &spec.sampling)?;
    let last_sample = transient + stride * count.saturating_sub(1);
    let window_end = transient + spec.window.duration as u64;
    let mut tangents = spec.lyapunov.map(|l| MapTangents::new(l, N, spec));
    let weight = step_weight(spec);
    let last = match tangents {
        Some(_) => window_end,
        None => last_sample,
    };
    let lyapunov_err = |n: u64| {
        move |source| SimulateError::Lyapunov {
            t: n as f64,
            source,
        }
    };
    let mut x = map.initial_state();
    let mut j = 0;
    let mut n: u64 = 0;
    loop {
        if j < count && n == transient + j * stride {
            for (col, name) in columns.iter_mut().zip(&spec.observables) {
                col.push(observe(name, n, &x));
            }
            j += 1;
        }
        if let Some(t) = &mut tangents {
            t.at(n, transient).map_err(lyapunov_err(n))?;
        }
        if n >= last {
            break;
        }
        if let Some(t) = &mut tangents {
            t.advance(map, &x);
        }
        x = map.iterate_state(&x);
        n += 1;
        if let Some((component, &value)) = x
            .iter()
            .enumerate()
            .find(|(_, v)| !(v.abs() <= DIVERGENCE_LIMIT))
        {
            return Err(SimulateError::Integrate(IntegrateError::Diverged {
                t: n as f64,
                component,
                value,
            }));
        }
        if n.is_multiple_of(MAP_CHECK_EVERY) {
            if cancel.is_cancelled() {
                return Err(SimulateError::Cancelled { t: n as f64 });
            }
            if !budget.charge(MAP_CHECK_EVERY * weight) {
                return Err(SimulateError::OverBudget {
                    t: n as f64,
                    limit: budget.limit(),
                });
            }
            progress.report(n * PROGRESS_TOTAL / last.max(1), PROGRESS_TOTAL);
        }
    }
    budget.charge(n % MAP_CHECK_EVERY * weight);
    progress.report(PROGRESS_TOTAL, PROGRESS_TOTAL);
    let lyapunov = match tangents {
        Some(t) => Some(t.finish(n).map_err(lyapunov_err(n))?),
        None => None,
    };
    Ok((
        Diagnostics {
            stats: StepStats::default(),
            simulated: n as f64,
            constraints: None,
            energy: None,
        },
        lyapunov,
    ))
}

/// A map's tangent vectors and their accumulation.
struct MapTangents {
    spectrum: Spectrum,
    vectors: Vec<f64>,
    dimension: usize,
    every: u64,
    since: u64,
}

impl MapTangents {
    fn new(lyapunov: LyapunovSpec, dimension: usize, spec: &SimulationSpec) -> Self {
        let k = lyapunov.exponents;
        // Component-major, as Spectrum takes them: unit vectors e_1..e_k.
        let mut vectors = vec![0.0; k * dimension];
        for j in 0..k {
            vectors[j * k + j] = 1.0;
        }
        MapTangents {
            spectrum: Spectrum::new(k, dimension, vec![1.0; dimension], spec.window.duration),
            vectors,
            dimension,
            every: lyapunov.renormalise_every,
            since: 0,
        }
    }

    /// At iterate n: opens the window at the transient's end, and
    /// re-orthonormalises every `every` iterations (counting inside the
    /// window only).
    fn at(&mut self, n: u64, transient: u64) -> Result<(), LyapunovError> {
        if n == transient {
            self.since = 0;
            return self.spectrum.begin(n as f64, 0.0, &mut self.vectors);
        }
        if self.since >= self.every {
            self.since = 0;
            self.spectrum.renormalise(&mut self.vectors)?;
            if self.spectrum.record_due(n as f64) {
                self.spectrum.record(n as f64, 0.0);
            }
        }
        Ok(())
    }

    /// Carries every vector from x_n to x_{n+1}.
    fn advance<const N: usize, F: IteratedMap<N>>(&mut self, map: &F, x: &[f64; N]) {
        let k = self.vectors.len() / self.dimension;
        for j in 0..k {
            let mut tangent = [0.0; N];
            vector(&self.vectors, k, j, &mut tangent);
            set_vector(&mut self.vectors, k, j, &map.tangent_map(x, &tangent));
        }
        self.since += 1;
    }

    fn finish(mut self, n: u64) -> Result<LyapunovEstimate, LyapunovError> {
        self.spectrum.finish(n as f64, 0.0, &mut self.vectors)
    }
}
