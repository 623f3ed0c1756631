//! Maps in SIMD lanes: each lane is where the scalar `run_map` stands
//! between two iterations, and between two events of any lane (a sample,
//! an end, a look at the cancel token and the budget) every lane iterates
//! with nothing but the map's [`LaneMap::iterate_real`] and a divergence
//! mask.
//!
//! A lane that diverges replays its last stretch alone to find the
//! iterate where it did, so its error is the scalar path's error too.

use super::super::{
    Diagnostics, MAP_CHECK_EVERY, SimulateError, Simulation, SimulationSpec, StepStats,
    check_observables, finish, map_grid, step_weight,
};
use super::{Answers, LANES};
use crate::control::{CancelToken, StepBudget};
use crate::integrate::{DIVERGENCE_LIMIT, IntegrateError, LaneMap};
use crate::lanes::dispatch::vectorised;
use crate::lanes::{Lanes, Real};
use std::collections::VecDeque;
use std::time::Instant;

/// One map in a lane: where `run_map` stands between two iterations.
struct MapRun<'a, const N: usize, F> {
    index: usize,
    spec: &'a SimulationSpec,
    map: &'a F,
    transient: u64,
    stride: u64,
    count: u64,
    last: u64,
    /// The iterate reached, and the samples taken.
    n: u64,
    j: u64,
    x: [f64; N],
    columns: Vec<Vec<f64>>,
    started: Instant,
}

impl<'a, const N: usize, F: LaneMap<N>> MapRun<'a, N, F> {
    fn start(index: usize, spec: &'a SimulationSpec, map: &'a F) -> Result<Self, SimulateError> {
        let started = Instant::now();
        check_observables(spec)?;
        let (transient, stride, count) = map_grid(&spec.window, &spec.sampling)?;
        Ok(MapRun {
            index,
            spec,
            map,
            transient,
            stride,
            count,
            last: transient + stride * count.saturating_sub(1),
            n: 0,
            j: 0,
            x: map.initial_state(),
            columns: vec![Vec::new(); spec.observables.len()],
            started,
        })
    }

    /// The top of `run_map`'s loop at iterate n: the sample due there;
    /// whether the run goes on.
    fn visit(&mut self) -> bool {
        if self.j < self.count && self.n == self.transient + self.j * self.stride {
            for (col, name) in self.columns.iter_mut().zip(&self.spec.observables) {
                col.push(self.map.observe(name, self.n, &self.x));
            }
            self.j += 1;
        }
        self.n < self.last
    }

    /// Iterations to the next event: a sample, the end or a look at the
    /// cancel token and the budget.
    fn to_next_event(&self) -> u64 {
        let sample = if self.j < self.count {
            self.transient + self.j * self.stride
        } else {
            self.last
        };
        let check = (self.n / MAP_CHECK_EVERY + 1) * MAP_CHECK_EVERY;
        sample.min(self.last).min(check) - self.n
    }

    /// `run_map`'s checks after reaching iterate n (by `iterations` from
    /// `from`, which a diverged lane replays alone to find where).
    fn arrive(
        &mut self,
        from: &[f64; N],
        iterations: u64,
        bounded: bool,
        cancel: &CancelToken,
        budget: &StepBudget,
    ) -> Result<(), SimulateError> {
        if !bounded {
            let mut x = *from;
            for k in 1..=iterations {
                x = self.map.iterate_state(&x);
                if let Some((component, &value)) = x
                    .iter()
                    .enumerate()
                    .find(|(_, v)| !(v.abs() <= DIVERGENCE_LIMIT))
                {
                    return Err(SimulateError::Integrate(IntegrateError::Diverged {
                        t: (self.n - iterations + k) as f64,
                        component,
                        value,
                    }));
                }
            }
        }
        if self.n.is_multiple_of(MAP_CHECK_EVERY) {
            let n = self.n;
            if cancel.is_cancelled() {
                return Err(SimulateError::Cancelled { t: n as f64 });
            }
            if !budget.charge(MAP_CHECK_EVERY * step_weight(self.spec)) {
                return Err(SimulateError::OverBudget {
                    t: n as f64,
                    limit: budget.limit(),
                });
            }
        }
        Ok(())
    }

    /// The finished simulation, as `run_map` assembles it.
    fn finish(self, budget: &StepBudget) -> Result<Simulation, SimulateError> {
        budget.charge(self.n % MAP_CHECK_EVERY * step_weight(self.spec));
        let diagnostics = Diagnostics {
            stats: StepStats::default(),
            simulated: self.n as f64,
            constraints: None,
            energy: None,
        };
        finish(self.spec, self.columns, diagnostics, None, self.started)
    }
}

/// Maps in lanes: between two events of any lane (a sample, an end, a
/// look at the cancel token) every lane iterates with nothing but the
/// map's arithmetic and a divergence mask.
pub(super) fn run_map_lanes<'a, const N: usize, F: LaneMap<N>>(
    specs: &[&'a SimulationSpec],
    mut queue: VecDeque<(usize, &'a F)>,
    cancel: &CancelToken,
    budget: &StepBudget,
    answers: &mut Answers<'_>,
) {
    if queue.is_empty() {
        return;
    }
    let mut runs: [Option<MapRun<'a, N, F>>; LANES] = std::array::from_fn(|_| None);
    let mut coefficients: Option<F::Coefficients<Lanes<LANES>>> = None;
    loop {
        let mut refilled = false;
        for slot in &mut runs {
            while slot.is_none() {
                let Some((index, map)) = answers.next(&mut queue) else {
                    break;
                };
                match MapRun::start(index, specs[index], map) {
                    Ok(mut run) => {
                        if run.visit() {
                            *slot = Some(run);
                            refilled = true;
                        } else {
                            answers.put(index, run.finish(budget));
                        }
                    }
                    Err(e) => answers.put(index, Err(e)),
                }
            }
        }
        let Some(first) = runs.iter().flatten().next() else {
            return;
        };
        if refilled || coefficients.is_none() {
            // Empty lanes iterate the first lane's map and state.
            let maps: [&F; LANES] =
                std::array::from_fn(|i| runs[i].as_ref().map_or(first.map, |r| r.map));
            coefficients = Some(F::coefficients(&maps));
        }
        let Some(c) = &coefficients else {
            return;
        };
        let iterations = runs
            .iter()
            .flatten()
            .map(MapRun::to_next_event)
            .min()
            .unwrap_or(1);
        let from: [[f64; N]; LANES] =
            std::array::from_fn(|i| runs[i].as_ref().map_or(first.x, |r| r.x));
        let mut x: [Lanes<LANES>; N] = std::array::from_fn(|k| Lanes::from_fn(|i| from[i][k]));
        let bounded = vectorised(
            #[inline(always)]
            || {
                let mut bounded = Lanes::<LANES>::all_mask();
                for _ in 0..iterations {
                    x = F::iterate_real(c, &x);
                    for component in &x {
                        bounded &= component.bounded_mask(DIVERGENCE_LIMIT);
                    }
                }
                bounded
            },
        );
        for lane in 0..LANES {
            let Some(run) = &mut runs[lane] else {
                continue;
            };
            run.x = std::array::from_fn(|k| x[k].0[lane]);
            run.n += iterations;
            let outcome = run.arrive(
                &from[lane],
                iterations,
                bounded >> lane & 1 != 0,
                cancel,
                budget,
            );
            let answer = match outcome {
                Err(e) => Err(e),
                Ok(()) if run.visit() => continue,
                Ok(()) => Ok(()),
            };
            let Some(run) = runs[lane].take() else {
                continue;
            };
            let index = run.index;
            answers.put(index, answer.and_then(|()| run.finish(budget)));
        }
    }
}
