//! A flow over a spec's window, plain or with Lyapunov tangent vectors:
//! the variational equations integrated with the trajectory by the same
//! driver, the tangents re-orthonormalised between steps and the spectrum
//! accumulated over the averaging window.
//!
//! The tangents ride after the state and never steer a step, so the
//! trajectory, its samples and its checks are the plain run's bit for bit;
//! `on_step` and `on_sample` never see the tangents.

use super::drive::{Charge, drive_plain, drive_steps, sample_err, step_weight};
use super::{Diagnostics, SampleGrid, SimulateError, SimulationSpec};
use crate::control::{CancelToken, Progress, StepBudget};
use crate::integrate::variational::{split, split_mut};
use crate::integrate::{StepStats, SystemError, TangentSystem, Variational};
use crate::metric::lyapunov::{LyapunovError, LyapunovEstimate, Spectrum};

/// A flow run's end, with its exponents when it carried tangents.
#[derive(Debug, Clone)]
pub struct FlowRun<const N: usize> {
    pub stats: StepStats,
    pub t: f64,
    pub y: [f64; N],
    pub lyapunov: Option<LyapunovEstimate>,
}

impl<const N: usize> FlowRun<N> {
    /// Diagnostics of a flow without constraints.
    pub(super) fn plain_diagnostics(self) -> (Diagnostics, Option<LyapunovEstimate>) {
        (
            Diagnostics {
                stats: self.stats,
                simulated: self.t,
                constraints: None,
                energy: None,
            },
            self.lyapunov,
        )
    }
}

/// A flow from its initial state over the spec's window: plain, or with
/// k = (M - N) / D tangent vectors when the spec asks for exponents.
/// `on_step` and `on_sample` see the state only, never the tangents.
#[expect(
    clippy::too_many_arguments,
    reason = "the loop's inputs are all distinct"
)]
pub fn integrate<const N: usize, const M: usize, S: TangentSystem<N>>(
    system: &S,
    spec: &SimulationSpec,
    y0: [f64; N],
    grid: &SampleGrid,
    cancel: &CancelToken,
    budget: &StepBudget,
    progress: &dyn Progress,
    mut on_step: impl FnMut(f64, &[f64; N]),
    mut on_sample: impl FnMut(f64, &[f64; N]) -> Result<(), SystemError>,
) -> Result<FlowRun<N>, SimulateError> {
    let t_end = spec.window.end();
    let charge = Charge {
        budget,
        weight: step_weight(spec),
    };
    let Some(lyapunov) = spec.lyapunov else {
        let end = drive_plain(
            system,
            spec.method,
            y0,
            t_end,
            grid,
            cancel,
            charge,
            progress,
            on_step,
            on_sample,
        )?;
        return Ok(FlowRun {
            stats: end.stats,
            t: end.t,
            y: end.y,
            lyapunov: None,
        });
    };
    let augmented = Variational::<S, N, M>::new(system).map_err(sample_err(0.0))?;
    let (mut spectrum, y) = start_tangents(system, &augmented, spec, &y0)?;
    let transient = spec.window.transient;
    let every = lyapunov.renormalise_every;
    let mut since = 0;
    let mut failure = None;
    let run = drive_steps(
        &augmented,
        spec.method,
        y,
        t_end,
        grid,
        cancel,
        charge,
        progress,
        |t, y| {
            on_step(t, split::<N, M>(y).0);
            since += 1;
            let opens = !spectrum.started() && t >= transient * (1.0 - 1e-12);
            if !opens && since < every {
                return Ok(None);
            }
            since = 0;
            let mut next = *y;
            let (state, tangents) = split_mut::<N, M>(&mut next);
            let outcome = if opens {
                let factor = system.log_volume_factor(t, state)?;
                spectrum.begin(t, factor, tangents)
            } else {
                let outcome = spectrum.renormalise(tangents);
                if outcome.is_ok() && spectrum.record_due(t) {
                    spectrum.record(t, system.log_volume_factor(t, state)?);
                }
                outcome
            };
            match outcome {
                Ok(()) => Ok(Some(next)),
                Err(e) => {
                    // Stop at once: the run cannot give exponents.
                    failure = Some((t, e));
                    Err(SystemError::InvalidParameter {
                        name: "renormalise_every",
                        value: every as f64,
                        reason: "the tangent vectors could not be re-orthonormalised",
                    })
                }
            }
        },
        |t, y| on_sample(t, split::<N, M>(y).0),
    );
    let run = match (run, failure) {
        (_, Some((t, source))) => return Err(SimulateError::Lyapunov { t, source }),
        (run, None) => run?,
    };
    let (state, tangents) = split::<N, M>(&run.y);
    let mut tangents = tangents.to_vec();
    let factor = system
        .log_volume_factor(run.t, state)
        .map_err(sample_err(run.t))?;
    let estimate = spectrum
        .finish(run.t, factor, &mut tangents)
        .map_err(lyapunov_err(run.t))?;
    Ok(FlowRun {
        stats: run.stats,
        t: run.t,
        y: *state,
        lyapunov: Some(estimate),
    })
}

/// The spectrum and the augmented initial state of a run with tangents:
/// the system's initial tangents at t = 0, orthonormalised, and the
/// averaging window opened there already when there is no transient.
fn start_tangents<const N: usize, const M: usize, S: TangentSystem<N>>(
    system: &S,
    augmented: &Variational<'_, S, N, M>,
    spec: &SimulationSpec,
    y0: &[f64; N],
) -> Result<(Spectrum, [f64; M]), SimulateError> {
    let mut weights = vec![0.0; augmented.dimension()];
    system.tangent_weights(&mut weights);
    let mut spectrum = Spectrum::new(
        augmented.vectors(),
        augmented.dimension(),
        weights,
        spec.window.duration,
    );
    let mut y = augmented.initial_state(0.0, y0).map_err(sample_err(0.0))?;
    let (state, tangents) = split_mut::<N, M>(&mut y);
    if spec.window.transient <= 0.0 {
        let factor = system
            .log_volume_factor(0.0, state)
            .map_err(sample_err(0.0))?;
        spectrum
            .begin(0.0, factor, tangents)
            .map_err(lyapunov_err(0.0))?;
    } else {
        spectrum
            .orthonormalise(tangents)
            .map_err(lyapunov_err(0.0))?;
    }
    Ok((spectrum, y))
}

/// A failure of the Lyapunov spectrum at `t`, as the simulation's error.
fn lyapunov_err(t: f64) -> impl Fn(LyapunovError) -> SimulateError {
    move |source| SimulateError::Lyapunov { t, source }
}
