//! Particle swarm optimisation (docs/model.md section 5, the paper's Table 2).
//!
//! v <- w v + c1 r1 (p_best - x) + c2 r2 (g_best - x);  x <- x + v, with r1
//! and r2 uniform in [0, 1) per particle and dimension. Shaped for
//! reproducibility: every random number is drawn on the calling thread, in
//! a fixed order, from a ChaCha8 stream seeded by the spec; only the
//! objective evaluations of one iteration run in parallel, and their results
//! are folded into the personal and global bests in particle order. So the
//! same seed gives the same swarm on any number of threads.
//!
//! The swarm is step-wise ([`SwarmState`]): the positions of a generation,
//! then [`SwarmState::absorb`] of its evaluations, then
//! [`SwarmState::advance`] to the next positions. [`optimise`] runs those
//! steps in a loop on one machine; a job whose generations are split into
//! shards across machines runs the same steps, carrying the state (which
//! serialises, random stream position included) from the process that
//! finished one generation to the processes evaluating the next, so both
//! give the same swarm.
//!
//! Bounds: a coordinate that leaves its interval is clamped to the wall and
//! that velocity component is zeroed (the particle stops at the wall rather
//! than bouncing), and speeds are capped at the width of the interval so
//! one wild step cannot fling the swarm against the walls. A failed
//! evaluation (a diverging simulation) scores worst and can never become a
//! best.

use crate::control::CancelToken;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Why an evaluation whose value is NaN or infinite counts as failed.
pub const NOT_FINITE: &str = "the objective is not finite";

/// Which way the objective is pushed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Goal {
    Minimize,
    Maximize,
}

/// The swarm's settings (Table 2's names).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct SwarmOptions {
    pub particles: usize,
    /// Generations, the first being the random initial swarm.
    pub iterations: usize,
    /// Inertia factor w.
    pub inertia: f64,
    /// Acceleration towards the particle's own best.
    pub c1: f64,
    /// Acceleration towards the swarm's best.
    pub c2: f64,
    pub seed: u64,
}

impl Default for SwarmOptions {
    /// The paper's 10 particles and 10 generations, with the constriction
    /// coefficients of Clerc and Kennedy (w = 0.7298, c1 = c2 = 1.49618).
    fn default() -> Self {
        SwarmOptions {
            particles: 10,
            iterations: 10,
            inertia: 0.7298,
            c1: 1.49618,
            c2: 1.49618,
            seed: 1,
        }
    }
}

/// One objective evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation<T> {
    pub iteration: usize,
    pub particle: usize,
    pub position: Vec<f64>,
    /// The objective value, or why it could not be computed.
    pub outcome: Result<(f64, T), String>,
}

/// One generation's summary.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Generation {
    pub iteration: usize,
    /// Best value found so far (after this generation); null until a
    /// successful evaluation.
    pub best: Option<f64>,
    /// Mean of this generation's successful values.
    pub mean: Option<f64>,
    /// Evaluations of this generation that failed.
    pub failed: usize,
}

/// The swarm's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct SwarmOutcome<T> {
    /// Index into `evaluations` of the best one; `None` if all failed.
    pub best: Option<usize>,
    pub history: Vec<Generation>,
    pub evaluations: Vec<Evaluation<T>>,
}

/// Why the swarm stopped without an answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SwarmError {
    #[error("cancelled")]
    Cancelled,
}

/// The swarm between two steps: the positions of generation `iteration`
/// (evaluated or not yet), the velocities, the bests so far, the history
/// of the generations absorbed, and where the random stream stands.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SwarmState {
    /// The generation `positions` belong to (0: the random initial swarm).
    pub iteration: usize,
    pub positions: Vec<Vec<f64>>,
    velocities: Vec<Vec<f64>>,
    /// Per particle: its best (signed) score and where.
    personal_best: Vec<Option<(f64, Vec<f64>)>>,
    /// The swarm's best: (signed) score, position, evaluation index.
    global_best: Option<(f64, Vec<f64>, usize)>,
    /// One summary per absorbed generation.
    pub history: Vec<Generation>,
    seed: u64,
    /// 32-bit words drawn from the ChaCha8 stream of `seed` so far.
    words_drawn: u64,
}

impl SwarmState {
    /// The random initial swarm of `options.particles` particles.
    pub fn start(bounds: &[(f64, f64)], options: &SwarmOptions) -> SwarmState {
        let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
        let n = options.particles;
        let positions: Vec<Vec<f64>> = (0..n)
            .map(|_| {
                bounds
                    .iter()
                    .map(|&(lo, hi)| rng.random_range(lo..=hi))
                    .collect()
            })
            .collect();
        let velocities: Vec<Vec<f64>> = (0..n)
            .map(|_| {
                bounds
                    .iter()
                    .map(|&(lo, hi)| 0.1 * (hi - lo) * rng.random_range(-1.0..=1.0))
                    .collect()
            })
            .collect();
        SwarmState {
            iteration: 0,
            positions,
            velocities,
            personal_best: vec![None; n],
            global_best: None,
            history: Vec::with_capacity(options.iterations),
            seed: options.seed,
            words_drawn: words(&rng),
        }
    }

    /// Index (`iteration x particles + particle`) of the best evaluation
    /// absorbed so far; `None` while every one failed.
    pub fn best(&self) -> Option<usize> {
        self.global_best.as_ref().map(|(_, _, index)| *index)
    }

    /// Folds the current generation's evaluations (one per particle, in
    /// particle order) into the bests and the history; a value that is not
    /// finite becomes a failure. Returns the outcomes as recorded.
    pub fn absorb<T>(
        &mut self,
        goal: Goal,
        outcomes: Vec<Result<(f64, T), String>>,
    ) -> Vec<Result<(f64, T), String>> {
        let sign = sign(goal);
        let n = self.positions.len();
        let mut values = Vec::new();
        let mut failed = 0;
        let mut recorded = Vec::with_capacity(outcomes.len());
        for (p, outcome) in outcomes.into_iter().enumerate() {
            let outcome = match outcome {
                Err(reason) => {
                    failed += 1;
                    Err(reason)
                }
                Ok((value, payload)) if value.is_finite() => {
                    values.push(value);
                    let score = sign * value;
                    let x = &self.positions[p];
                    if self.personal_best[p]
                        .as_ref()
                        .is_none_or(|(b, _)| score < *b)
                    {
                        self.personal_best[p] = Some((score, x.clone()));
                    }
                    if self.global_best.as_ref().is_none_or(|(b, _, _)| score < *b) {
                        self.global_best = Some((score, x.clone(), self.iteration * n + p));
                    }
                    Ok((value, payload))
                }
                Ok(_) => {
                    failed += 1;
                    Err(NOT_FINITE.to_string())
                }
            };
            recorded.push(outcome);
        }
        self.history.push(Generation {
            iteration: self.iteration,
            best: self.global_best.as_ref().map(|(score, _, _)| sign * score),
            mean: (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64),
            failed,
        });
        recorded
    }

    /// Moves every particle to the next generation's position.
    pub fn advance(&mut self, bounds: &[(f64, f64)], options: &SwarmOptions) {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        rng.set_word_pos(u128::from(self.words_drawn));
        let n = self.positions.len();
        let dim = bounds.len();
        // Draw every random number of this generation first, in order.
        let r: Vec<Vec<(f64, f64)>> = (0..n)
            .map(|_| {
                (0..dim)
                    .map(|_| (rng.random::<f64>(), rng.random::<f64>()))
                    .collect()
            })
            .collect();
        for (p, r) in r.iter().enumerate() {
            for (d, &(r1, r2)) in r.iter().enumerate() {
                let (lo, hi) = bounds[d];
                let width = hi - lo;
                let x = self.positions[p][d];
                let to_own = self.personal_best[p]
                    .as_ref()
                    .map_or(0.0, |(_, b)| b[d] - x);
                let to_swarm = self.global_best.as_ref().map_or(0.0, |(_, b, _)| b[d] - x);
                let mut vel = options.inertia * self.velocities[p][d]
                    + options.c1 * r1 * to_own
                    + options.c2 * r2 * to_swarm;
                vel = vel.clamp(-width, width);
                let mut pos = x + vel;
                if pos < lo {
                    pos = lo;
                    vel = 0.0;
                } else if pos > hi {
                    pos = hi;
                    vel = 0.0;
                }
                self.positions[p][d] = pos;
                self.velocities[p][d] = vel;
            }
        }
        self.iteration += 1;
        self.words_drawn = words(&rng);
    }
}

fn sign(goal: Goal) -> f64 {
    match goal {
        Goal::Minimize => 1.0,
        Goal::Maximize => -1.0,
    }
}

/// The stream position; 2^64 words are never reached by a bounded swarm.
fn words(rng: &ChaCha8Rng) -> u64 {
    u64::try_from(rng.get_word_pos()).unwrap_or(u64::MAX)
}

/// Runs the swarm. `objective` returns the value (and any payload worth
/// keeping, such as a portrait) or an error string; it may also report
/// `Err(None)` for cancellation. `on_evaluated` is told the number of
/// evaluations finished so far.
pub fn optimise<T: Send, F>(
    bounds: &[(f64, f64)],
    goal: Goal,
    options: &SwarmOptions,
    cancel: &CancelToken,
    objective: F,
    on_evaluated: &(dyn Fn(usize) + Sync),
) -> Result<SwarmOutcome<T>, SwarmError>
where
    F: Fn(&[f64]) -> Result<(f64, T), Option<String>> + Sync,
{
    optimise_batched(
        bounds,
        goal,
        options,
        cancel,
        1,
        |positions: &[Vec<f64>]| positions.iter().map(|p| objective(p)).collect(),
        on_evaluated,
    )
}

/// One evaluation's outcome as the objective reports it.
type Outcome<T> = Result<(f64, T), Option<String>>;

/// [`optimise`], each rayon task evaluating `batch` particles of a
/// generation at once with `objectives` (whose answers must be, position
/// by position, those of one evaluation alone: the five-bar's SIMD lanes),
/// so the swarm is the same whatever the batch.
pub fn optimise_batched<T: Send, F>(
    bounds: &[(f64, f64)],
    goal: Goal,
    options: &SwarmOptions,
    cancel: &CancelToken,
    batch: usize,
    objectives: F,
    on_evaluated: &(dyn Fn(usize) + Sync),
) -> Result<SwarmOutcome<T>, SwarmError>
where
    F: Fn(&[Vec<f64>]) -> Vec<Outcome<T>> + Sync,
{
    let mut state = SwarmState::start(bounds, options);
    let mut evaluations: Vec<Evaluation<T>> =
        Vec::with_capacity(options.particles * options.iterations);
    let finished = std::sync::atomic::AtomicUsize::new(0);
    for iteration in 0..options.iterations {
        if iteration > 0 {
            state.advance(bounds, options);
        }
        if cancel.is_cancelled() {
            return Err(SwarmError::Cancelled);
        }
        let batches: Vec<Vec<Outcome<T>>> = state
            .positions
            .par_chunks(batch.max(1))
            .map(|positions| {
                let outcomes = objectives(positions);
                for _ in &outcomes {
                    let done = finished.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                    on_evaluated(done);
                }
                outcomes
            })
            .collect();
        let outcomes: Vec<Outcome<T>> = batches.into_iter().flatten().collect();
        let outcomes = outcomes
            .into_iter()
            .map(|o| o.map_err(|reason| reason.ok_or(SwarmError::Cancelled)))
            .map(|o| match o {
                Ok(value) => Ok(Ok(value)),
                Err(Ok(reason)) => Ok(Err(reason)),
                Err(Err(cancelled)) => Err(cancelled),
            })
            .collect::<Result<Vec<_>, _>>()?;
        let recorded = state.absorb(goal, outcomes);
        for (p, outcome) in recorded.into_iter().enumerate() {
            evaluations.push(Evaluation {
                iteration,
                particle: p,
                position: state.positions[p].clone(),
                outcome,
            });
        }
    }
    Ok(SwarmOutcome {
        best: state.best(),
        history: state.history,
        evaluations,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(
        f: fn(&[f64]) -> f64,
        bounds: &[(f64, f64)],
        goal: Goal,
        options: SwarmOptions,
    ) -> (Vec<f64>, f64) {
        let out = optimise(
            bounds,
            goal,
            &options,
            &CancelToken::new(),
            |x| Ok((f(x), ())),
            &|_| {},
        )
        .expect("not cancelled");
        let best = &out.evaluations[out.best.expect("a best")];
        (best.position.clone(), best.outcome.as_ref().expect("ok").0)
    }

    #[test]
    fn batches_of_particles_change_nothing() {
        let options = SwarmOptions {
            particles: 9,
            iterations: 5,
            ..SwarmOptions::default()
        };
        let bounds = [(-1.0, 2.0), (0.0, 3.0)];
        let swarm = |batch: usize| {
            let out = optimise_batched(
                &bounds,
                Goal::Minimize,
                &options,
                &CancelToken::new(),
                batch,
                |positions: &[Vec<f64>]| positions.iter().map(|x| Ok((rastrigin(x), ()))).collect(),
                &|_| {},
            )
            .expect("not cancelled");
            let positions: Vec<Vec<f64>> =
                out.evaluations.iter().map(|e| e.position.clone()).collect();
            (out.best, positions)
        };
        let alone = swarm(1);
        for batch in [2, 4, 9, 20] {
            assert_eq!(swarm(batch), alone, "batch {batch}");
        }
    }

    fn sphere(x: &[f64]) -> f64 {
        x.iter().map(|v| (v - 0.5) * (v - 0.5)).sum()
    }

    fn rastrigin(x: &[f64]) -> f64 {
        10.0 * x.len() as f64
            + x.iter()
                .map(|v| v * v - 10.0 * (2.0 * std::f64::consts::PI * v).cos())
                .sum::<f64>()
    }

    #[test]
    fn finds_the_minimum_of_the_sphere() {
        let options = SwarmOptions {
            particles: 20,
            iterations: 100,
            ..SwarmOptions::default()
        };
        let (x, value) = run(sphere, &[(-5.0, 5.0), (-5.0, 5.0)], Goal::Minimize, options);
        // Minimum 0 at (0.5, 0.5): the swarm converges geometrically.
        assert!(value < 1e-8, "f = {value} at {x:?}");
        assert!(x.iter().all(|v| (v - 0.5).abs() < 1e-4), "{x:?}");
    }

    #[test]
    fn finds_the_global_minimum_of_rastrigin() {
        let options = SwarmOptions {
            particles: 40,
            iterations: 100,
            seed: 3,
            ..SwarmOptions::default()
        };
        let (x, value) = run(
            rastrigin,
            &[(-5.12, 5.12), (-5.12, 5.12)],
            Goal::Minimize,
            options,
        );
        // The nearest local minima, at distance 1 from the origin, score
        // about 1: below 1e-6 means the global basin was found and resolved.
        assert!(value < 1e-6, "f = {value} at {x:?}");
        assert!(x.iter().all(|v| v.abs() < 1e-4), "{x:?}");
    }

    #[test]
    fn maximises_and_respects_bounds() {
        let options = SwarmOptions {
            particles: 10,
            iterations: 30,
            ..SwarmOptions::default()
        };
        // The sphere's maximum on the box is at a corner, on the walls.
        let (x, value) = run(sphere, &[(-1.0, 3.0), (-3.0, 1.0)], Goal::Maximize, options);
        assert!(
            (value - (2.5f64.powi(2) + 3.5f64.powi(2))).abs() < 1e-9,
            "{value} at {x:?}"
        );
        assert_eq!(x, vec![3.0, -3.0]);
    }

    #[test]
    fn history_is_monotone_and_best_is_the_best_evaluation() {
        let options = SwarmOptions {
            particles: 8,
            iterations: 12,
            seed: 9,
            ..SwarmOptions::default()
        };
        let out = optimise(
            &[(-5.12, 5.12); 2],
            Goal::Minimize,
            &options,
            &CancelToken::new(),
            |x| Ok((rastrigin(x), ())),
            &|_| {},
        )
        .expect("runs");
        assert_eq!(out.evaluations.len(), 96);
        let best = out.evaluations[out.best.expect("best")]
            .outcome
            .as_ref()
            .expect("ok")
            .0;
        let min = out
            .evaluations
            .iter()
            .filter_map(|e| e.outcome.as_ref().ok())
            .map(|o| o.0)
            .fold(f64::INFINITY, f64::min);
        assert_eq!(best, min);
        for pair in out.history.windows(2) {
            assert!(pair[1].best <= pair[0].best);
        }
        assert_eq!(out.history.last().and_then(|g| g.best), Some(best));
    }

    #[test]
    fn failed_evaluations_never_win() {
        let options = SwarmOptions {
            particles: 6,
            iterations: 5,
            ..SwarmOptions::default()
        };
        let out = optimise(
            &[(0.0, 1.0)],
            Goal::Minimize,
            &options,
            &CancelToken::new(),
            |x| {
                if x[0] < 0.5 {
                    Err(Some("diverged".to_string()))
                } else {
                    Ok((x[0], ()))
                }
            },
            &|_| {},
        )
        .expect("runs");
        let best = &out.evaluations[out.best.expect("some succeed")];
        assert!(best.position[0] >= 0.5);
        assert!(out.history.iter().map(|g| g.failed).sum::<usize>() > 0);
    }
}
