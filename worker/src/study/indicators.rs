//! The chaos indicators beside L: Lyapunov exponents, the 0-1 test and
//! permutation entropy, as a spec asks for them and a result reports them.
//!
//! `"indicators"` may appear in a simulate spec, in a sweep's or a swarm's
//! `base`, and (the two series-based ones) in an analyze spec. This module
//! is the whole of their wire shape, their checks and their output, so the
//! spec parsers call it once each: [`parse`] turns the wire struct into an
//! [`IndicatorPlan`] with every problem reported at its JSON Pointer, given
//! a [`Context`] that says what the series will be (its observables, its
//! length, the phase-space dimension of the model that makes it); and
//! [`evaluate`] computes the series-based indicators from the sampled
//! series once the run is over. The Lyapunov exponents are computed inside
//! the run (the tangents ride with the trajectory); only their spec and
//! their output live here.
//!
//! Cost, for the job work model: [`IndicatorPlan::step_cost_factor`]
//! multiplies a simulation's integration work and
//! [`IndicatorPlan::series_operations`] adds the series indicators' work.
//!
//! Nothing here reads the spec the indicators are part of: the
//! [`Context`] says all they need to know of it, so the spec, the work
//! model, the sweep point and the results all build on this module.

use super::error::{SpecError, join};
use crate::metric::lyapunov::{Convergence, LyapunovEstimate};
use crate::metric::permutation_entropy::{self, ORDERS, pattern_count, windows};
use crate::metric::uniformity::Uniformity;
use crate::metric::zero_one::{self, MIN_SAMPLES};
use crate::simulate::LyapunovSpec;
use serde::{Deserialize, Serialize};

/// The most tangent re-orthonormalisation intervals: beyond 1000 steps a
/// strongly expanding flow can overflow its tangents between two QRs.
pub const MAX_RENORMALISE_EVERY: u64 = 1000;
/// The most frequencies the 0-1 test may draw.
pub const MAX_C_COUNT: usize = 1000;
const DEFAULT_RENORMALISE_EVERY: u64 = 10;
const DEFAULT_C_COUNT: usize = 100;
const DEFAULT_ORDER: usize = 5;

/// `indicators` as a spec writes it.
#[derive(Debug, Clone, Default, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(rename = "Indicators")]
pub struct IndicatorsWire {
    lyapunov: Option<LyapunovWire>,
    zero_one: Option<ZeroOneWire>,
    permutation_entropy: Option<PermutationEntropyWire>,
}

#[derive(Debug, Clone, Default, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(rename = "LyapunovSpec")]
struct LyapunovWire {
    exponents: Option<usize>,
    renormalise_every: Option<u64>,
}

#[derive(Debug, Clone, Default, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(rename = "ZeroOneSpec")]
struct ZeroOneWire {
    observable: Option<String>,
    c_count: Option<usize>,
    seed: Option<u64>,
}

#[derive(Debug, Clone, Default, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(rename = "PermutationEntropySpec")]
struct PermutationEntropyWire {
    observable: Option<String>,
    order: Option<usize>,
    delay: Option<usize>,
}

/// The checked 0-1 test.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ZeroOnePlan {
    pub observable: String,
    pub c_count: usize,
    pub seed: u64,
}

/// The checked permutation entropy.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PermutationEntropyPlan {
    pub observable: String,
    pub order: usize,
    pub delay: usize,
}

/// The checked indicators of one simulation or analysis.
#[derive(Debug, Clone, PartialEq)]
pub struct IndicatorPlan {
    pub lyapunov: Option<LyapunovSpec>,
    /// "1/s", "1/time unit" or "1/iteration".
    pub lyapunov_unit: &'static str,
    pub zero_one: Option<ZeroOnePlan>,
    pub permutation_entropy: Option<PermutationEntropyPlan>,
}

impl IndicatorPlan {
    /// The observables the series-based indicators read (which the
    /// simulation must sample).
    pub fn series_observables(&self) -> Vec<&str> {
        let mut out = Vec::new();
        if let Some(z) = &self.zero_one {
            out.push(z.observable.as_str());
        }
        if let Some(p) = &self.permutation_entropy
            && !out.contains(&p.observable.as_str())
        {
            out.push(p.observable.as_str());
        }
        out
    }

    /// The factor by which the indicators multiply a simulation's
    /// integration work: a Lyapunov run advances k tangent vectors beside
    /// the state, each costing at most about one more evaluation of the
    /// right-hand side, so 1 + k (an upper bound: measured in instructions
    /// 2.9 for Lorenz with k = 3, 1.8 with k = 1, and 2.3 for the five-bar
    /// with k = 2, which shares one solve of its equations of motion
    /// between state and tangents; docs/BENCHMARKS.md). 1 without Lyapunov
    /// exponents.
    pub fn step_cost_factor(&self) -> f64 {
        self.lyapunov.map_or(1.0, |l| 1.0 + l.exponents as f64)
    }

    /// Arithmetic operations the series-based indicators add after the
    /// run, for a series of `samples` values: the 0-1 test's c_count FFT
    /// pairs and permutation entropy's order^2 comparisons per window.
    pub fn series_operations(&self, samples: usize) -> u64 {
        let zero_one = self
            .zero_one
            .as_ref()
            .map_or(0, |z| zero_one::operations(samples, z.c_count));
        let entropy = self.permutation_entropy.as_ref().map_or(0, |p| {
            permutation_entropy::operations(samples, p.order, p.delay)
        });
        zero_one.saturating_add(entropy)
    }
}

/// What [`parse`] needs to know about the series the indicators will see.
#[derive(Debug, Clone, Copy)]
pub struct Context<'a> {
    /// JSON Pointer of the spec that holds `indicators`.
    pub pointer: &'a str,
    /// The model's name, or "analyze", for messages.
    pub subject: &'a str,
    /// Names a series-based indicator may read.
    pub observables: &'a [&'a str],
    /// The one they read when the spec names none.
    pub default_observable: &'a str,
    /// Length of every series.
    pub samples: usize,
    /// The phase-space dimension of the model; `None` where there is no
    /// model (analyze), which rules out Lyapunov exponents.
    pub phase_dimension: Option<usize>,
    pub lyapunov_unit: &'static str,
    /// The averaging window and, for fixed-step RK4, its step: a window
    /// shorter than one step holds no step to average over.
    pub duration: f64,
    pub fixed_step: Option<f64>,
}

fn observable(
    given: &Option<String>,
    context: &Context<'_>,
    pointer: &str,
) -> Result<String, SpecError> {
    let name = given.as_deref().unwrap_or(context.default_observable);
    if context.observables.contains(&name) {
        Ok(name.to_string())
    } else {
        Err(SpecError::new(
            join(pointer, "observable"),
            format!(
                "unknown observable `{name}` for {}: one of {}",
                context.subject,
                context.observables.join(", ")
            ),
        ))
    }
}

/// Checks `indicators` (`None`: the spec has none).
pub fn parse(
    wire: Option<&IndicatorsWire>,
    context: &Context<'_>,
) -> Result<Option<IndicatorPlan>, SpecError> {
    let Some(wire) = wire else {
        return Ok(None);
    };
    let base = join(context.pointer, "indicators");
    let lyapunov = wire
        .lyapunov
        .as_ref()
        .map(|l| lyapunov_of(l, context, join(&base, "lyapunov")))
        .transpose()?;
    let zero_one = match &wire.zero_one {
        None => None,
        Some(z) => {
            let at = join(&base, "zero_one");
            let observable = observable(&z.observable, context, &at)?;
            let c_count = z.c_count.unwrap_or(DEFAULT_C_COUNT);
            if !(1..=MAX_C_COUNT).contains(&c_count) {
                return Err(SpecError::new(
                    join(&at, "c_count"),
                    format!("must lie between 1 and {MAX_C_COUNT}"),
                ));
            }
            if context.samples < MIN_SAMPLES {
                return Err(SpecError::new(
                    at,
                    format!(
                        "the series is too short: the 0-1 test needs at least {MIN_SAMPLES} samples, this one has {}",
                        context.samples
                    ),
                ));
            }
            Some(ZeroOnePlan {
                observable,
                c_count,
                seed: z.seed.unwrap_or(0),
            })
        }
    };
    let permutation_entropy = match &wire.permutation_entropy {
        None => None,
        Some(p) => {
            let at = join(&base, "permutation_entropy");
            let observable = observable(&p.observable, context, &at)?;
            let order = p.order.unwrap_or(DEFAULT_ORDER);
            if !ORDERS.contains(&order) {
                return Err(SpecError::new(
                    join(&at, "order"),
                    format!("must lie between {} and {}", ORDERS.start(), ORDERS.end()),
                ));
            }
            let delay = p.delay.unwrap_or(1);
            if delay < 1 {
                return Err(SpecError::new(join(&at, "delay"), "must be at least 1"));
            }
            let needed = pattern_count(order);
            let have = windows(context.samples, order, delay);
            if have < needed {
                return Err(SpecError::new(
                    at,
                    format!(
                        "the series is too short: order {order} needs at least {needed} ordinal patterns, so that every one can occur ({} samples at delay {delay}); this one has {} samples",
                        needed.saturating_add((order - 1).saturating_mul(delay)),
                        context.samples
                    ),
                ));
            }
            Some(PermutationEntropyPlan {
                observable,
                order,
                delay,
            })
        }
    };
    Ok(Some(IndicatorPlan {
        lyapunov,
        lyapunov_unit: context.lyapunov_unit,
        zero_one,
        permutation_entropy,
    }))
}

/// Checks the Lyapunov part: exponents within the phase space, a
/// renormalisation interval within bounds, an averaging window of at
/// least one step; `at` is its pointer.
fn lyapunov_of(
    l: &LyapunovWire,
    context: &Context<'_>,
    at: String,
) -> Result<LyapunovSpec, SpecError> {
    let Some(dimension) = context.phase_dimension else {
        return Err(SpecError::new(
            at,
            "needs the equations of motion: an analysis has only data (use zero_one or permutation_entropy)",
        ));
    };
    let exponents = l.exponents.unwrap_or(1);
    if exponents < 1 || exponents > dimension {
        return Err(SpecError::new(
            join(&at, "exponents"),
            format!(
                "must lie between 1 and {dimension}, the dimension of the phase space of {}",
                context.subject
            ),
        ));
    }
    let renormalise_every = l.renormalise_every.unwrap_or(DEFAULT_RENORMALISE_EVERY);
    if !(1..=MAX_RENORMALISE_EVERY).contains(&renormalise_every) {
        return Err(SpecError::new(
            join(&at, "renormalise_every"),
            format!("must lie between 1 and {MAX_RENORMALISE_EVERY}"),
        ));
    }
    if let Some(h) = context.fixed_step
        && context.duration < h
    {
        return Err(SpecError::new(
            at,
            format!(
                "the averaging window (duration {}) is shorter than one step ({h})",
                context.duration
            ),
        ));
    }
    Ok(LyapunovSpec {
        exponents,
        renormalise_every,
    })
}

/// The Lyapunov exponents as a result reports them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct LyapunovOut {
    /// The k largest exponents, largest first.
    pub exponents: Vec<f64>,
    /// "1/s" for the five-bar, "1/time unit" for the other flows,
    /// "1/iteration" for maps.
    pub unit: String,
    pub renormalise_every: u64,
    /// The averaging window covered (s, time units or iterations).
    pub averaged_over: f64,
    pub renormalisations: u64,
    /// A tangent vector collapsed to zero (an exponent of minus infinity,
    /// reported finite): see `metric::lyapunov`.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub collapsed: bool,
    /// Running estimates over the window (left out of sweep points).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub convergence: Option<Convergence>,
}

/// The 0-1 test as a result reports it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ZeroOneOut {
    #[serde(rename = "K")]
    pub k: f64,
    pub observable: String,
    pub samples: usize,
    pub lags: usize,
    pub c_count: usize,
    pub seed: u64,
}

/// Permutation entropy as a result reports it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct PermutationEntropyOut {
    /// Normalised by ln(order!), in [0, 1].
    pub value: f64,
    pub observable: String,
    pub order: usize,
    pub delay: usize,
    pub patterns: usize,
    pub distinct: usize,
}

/// `indicators` in a result: the ones the spec asked for.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct IndicatorResults {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lyapunov: Option<LyapunovOut>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub zero_one: Option<ZeroOneOut>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub permutation_entropy: Option<PermutationEntropyOut>,
}

impl IndicatorResults {
    /// Without the running estimates (for sweep points).
    pub fn without_convergence(mut self) -> Self {
        if let Some(l) = &mut self.lyapunov {
            l.convergence = None;
        }
        self
    }
}

/// The indicators of a finished run: the exponents it carried, and the
/// series-based ones computed now from the series `series` looks up.
pub fn evaluate<'a>(
    plan: &IndicatorPlan,
    lyapunov: Option<LyapunovEstimate>,
    series: impl Fn(&str) -> Option<&'a [f64]>,
) -> IndicatorResults {
    let lyapunov = match (plan.lyapunov, lyapunov) {
        (Some(spec), Some(e)) => Some(LyapunovOut {
            exponents: e.exponents,
            unit: plan.lyapunov_unit.to_string(),
            renormalise_every: spec.renormalise_every,
            averaged_over: e.averaged_over,
            renormalisations: e.renormalisations,
            collapsed: e.collapsed,
            convergence: e.convergence,
        }),
        _ => None,
    };
    let zero_one = plan.zero_one.as_ref().map(|z| {
        let values = series(&z.observable).unwrap_or(&[]);
        let test = zero_one::zero_one_test(values, &zero_one::frequencies(z.c_count, z.seed));
        ZeroOneOut {
            k: test.k,
            observable: z.observable.clone(),
            samples: test.samples,
            lags: test.lags,
            c_count: test.c_count,
            seed: z.seed,
        }
    });
    let permutation_entropy = plan.permutation_entropy.as_ref().map(|p| {
        let values = series(&p.observable).unwrap_or(&[]);
        let e = permutation_entropy::permutation_entropy(values, p.order, p.delay);
        PermutationEntropyOut {
            value: e.value,
            observable: p.observable.clone(),
            order: p.order,
            delay: p.delay,
            patterns: e.patterns,
            distinct: e.distinct,
        }
    });
    IndicatorResults {
        lyapunov,
        zero_one,
        permutation_entropy,
    }
}

/// What a swarm optimises.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum Indicator {
    /// The uniformity L (the default).
    #[default]
    #[serde(rename = "L")]
    Uniformity,
    /// The largest Lyapunov exponent.
    Lyapunov,
    /// The 0-1 test's K.
    ZeroOne,
    /// Normalised permutation entropy.
    PermutationEntropy,
}

impl Indicator {
    pub fn name(self) -> &'static str {
        match self {
            Indicator::Uniformity => "L",
            Indicator::Lyapunov => "lyapunov",
            Indicator::ZeroOne => "zero_one",
            Indicator::PermutationEntropy => "permutation_entropy",
        }
    }

    /// Whether `plan` computes this indicator.
    pub fn computed_by(self, plan: Option<&IndicatorPlan>) -> bool {
        match self {
            Indicator::Uniformity => true,
            Indicator::Lyapunov => plan.is_some_and(|p| p.lyapunov.is_some()),
            Indicator::ZeroOne => plan.is_some_and(|p| p.zero_one.is_some()),
            Indicator::PermutationEntropy => plan.is_some_and(|p| p.permutation_entropy.is_some()),
        }
    }

    /// Its value in a finished evaluation.
    pub fn value(
        self,
        uniformity: &Uniformity,
        indicators: Option<&IndicatorResults>,
    ) -> Option<f64> {
        match self {
            Indicator::Uniformity => Some(uniformity.l),
            Indicator::Lyapunov => indicators?.lyapunov.as_ref()?.exponents.first().copied(),
            Indicator::ZeroOne => indicators?.zero_one.as_ref().map(|z| z.k),
            Indicator::PermutationEntropy => {
                indicators?.permutation_entropy.as_ref().map(|p| p.value)
            }
        }
    }
}
