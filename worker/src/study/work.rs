//! The work model: what a job costs, counted in one unit for every model.
//!
//! The unit is the step: one integration step of a flow, one iteration of
//! a map. A simulation's steps are known before it runs for the fixed-step
//! methods (RK4: the window over the step; a map: transient plus
//! duration), so those are checked against `--max-steps` when the spec is
//! parsed, and a sweep's or a swarm's total (points x steps, evaluations x
//! steps) against `--max-job-steps` before anything is queued. An adaptive
//! integrator's steps are not known in advance (its `max_steps` is only a
//! cap, and points x cap would refuse every ordinary sweep), so its jobs
//! run under a shared [`StepBudget`](crate::control::StepBudget) instead,
//! which fails the job with the same limit named once it has spent it.
//!
//! [`SimulationWork::weight`] is the cost of one step relative to a plain
//! one: 1, or 1 + k for a run that carries k Lyapunov tangent vectors
//! beside its state ([`IndicatorPlan::step_cost_factor`]); the budget is
//! charged at the same rate. The series indicators (the 0-1 test,
//! permutation entropy) run once the simulation is over; their arithmetic
//! ([`IndicatorPlan::series_operations`]) is counted in steps too, at
//! [`OPERATIONS_PER_STEP`] operations a step, as [`SimulationWork::after`].
//! An analysis with series indicators is that work alone.
//!
//! [`IndicatorPlan::step_cost_factor`]: super::indicators::IndicatorPlan::step_cost_factor
//! [`IndicatorPlan::series_operations`]: super::indicators::IndicatorPlan::series_operations
//!
//! Every number in a message is written by [`amount`], [`count`] or
//! [`flag_value`]: plain digits while they are short, one-decimal
//! scientific notation beyond, never `inf` or a 300-digit expansion.

use super::error::SpecError;
use super::indicators::IndicatorPlan;
use super::limits::Limits;
use crate::integrate::Method;

/// Series-indicator operations counted as one step. The step taken as the
/// unit is the cheapest flow's: a Lorenz RK4 step costs about 260
/// instructions (105 M for 400,000 steps), and one counted operation of the
/// 0-1 test about 17 (370 M instructions for its 21.7 M operations at 4,000
/// samples and 100 frequencies; docs/BENCHMARKS.md), so 16 operations make
/// a step.
pub const OPERATIONS_PER_STEP: u64 = 16;

/// How many steps one simulation takes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Steps {
    /// Known before the run (RK4, maps). A float: a window can ask for more
    /// than 2^64 steps, and that must be refused, not wrapped.
    Exact(f64),
    /// An adaptive integrator's cap: the run stops there with an error.
    AtMost(u64),
}

/// The cost of one simulation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimulationWork {
    pub steps: Steps,
    /// Plain steps one step costs (1 + k with k tangent vectors).
    pub weight: u64,
    /// Steps' worth of work after the run: the series indicators.
    pub after: f64,
    /// What a step is, for messages: `iterations`, `RK4 steps`, ...
    pub unit: &'static str,
}

impl SimulationWork {
    /// The work of a simulation of `method` over `end` time units (or
    /// iterations, for a map), with `samples` samples and the chaos
    /// `indicators` it computes.
    pub fn of(
        method: &Method,
        end: f64,
        is_map: bool,
        samples: usize,
        indicators: Option<&IndicatorPlan>,
    ) -> SimulationWork {
        let (steps, unit) = match method {
            _ if is_map => (Steps::Exact(end), "iterations"),
            Method::Rk4 { step } => (Steps::Exact((end / step).ceil()), "RK4 steps"),
            Method::Dopri5(options) => (Steps::AtMost(options.max_steps), "Dormand-Prince steps"),
        };
        SimulationWork {
            steps,
            weight: indicators.map_or(1, |i| i.step_cost_factor() as u64),
            after: series_steps(samples, indicators),
            unit,
        }
    }

    /// Plain steps, when known in advance.
    pub fn cost(&self) -> Option<f64> {
        match self.steps {
            Steps::Exact(n) => Some(n * self.weight as f64 + self.after),
            Steps::AtMost(_) => None,
        }
    }

    /// What is charged to the budget once the run is over.
    pub fn after_run(&self) -> u64 {
        self.after as u64
    }

    /// How the weight and the after-work add to `steps`, for messages: ``,
    /// ` x 3 (2 tangent vectors)`, ` + 1.4e6 for the series indicators`.
    fn terms(&self) -> String {
        let mut out = String::new();
        if self.weight > 1 {
            out.push_str(&format!(
                " x {} ({} Lyapunov tangent vectors)",
                self.weight,
                self.weight - 1
            ));
        }
        if self.after > 0.0 {
            out.push_str(&format!(
                " + {} for the series indicators",
                amount(self.after)
            ));
        }
        out
    }
}

/// The series indicators' work on `samples` values, in steps.
pub fn series_steps(samples: usize, indicators: Option<&IndicatorPlan>) -> f64 {
    indicators.map_or(0.0, |i| {
        (i.series_operations(samples) as f64 / OPERATIONS_PER_STEP as f64).ceil()
    })
}

/// A step count or other large quantity in plain words: `10,000`, `2.0e7`.
pub fn amount(x: f64) -> String {
    if !x.is_finite() {
        return format!("more than {:.1e}", f64::MAX);
    }
    if x.abs() < 1e6 && x.fract() == 0.0 {
        return count(x.abs() as u64);
    }
    if x.abs() < 1e6 {
        // Shortest form that still says what was meant (0.0628, 1,900.5).
        let text = format!("{x:.4}");
        return text.trim_end_matches('0').trim_end_matches('.').to_owned();
    }
    format!("{x:.1e}")
}

/// A whole number with thousands separated (`10,000`), or scientific
/// notation from a billion on.
pub fn count(n: u64) -> String {
    if n >= 1_000_000_000 {
        return format!("{:.1e}", n as f64);
    }
    let digits = n.to_string();
    let mut out = String::with_capacity(digits.len() + digits.len() / 3);
    for (i, c) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}

/// A limit as it would be typed after its flag: `10000`, `5e7`, `1e10`.
pub fn flag_value(n: u64) -> String {
    if n < 1_000_000 {
        n.to_string()
    } else {
        format!("{:e}", n as f64)
    }
}

/// Checks one simulation against `--max-steps`; `explain` says where the
/// count came from (`(1,900 + 1.0e15) / 0.0628`), `pointer` is the field
/// to blame.
pub fn check_simulation(
    work: &SimulationWork,
    limits: &Limits,
    pointer: &str,
    explain: &str,
) -> Result<(), SpecError> {
    let limit = limits.max_steps_per_simulation;
    if let Some(cost) = work.cost()
        && !(cost <= limit as f64)
    {
        return Err(SpecError::new(
            pointer,
            format!(
                "{} {} per simulation ({explain}{}) > --max-steps {}",
                amount(cost),
                work.unit,
                work.terms(),
                flag_value(limit)
            ),
        ));
    }
    Ok(())
}

/// Checks a job of `items` simulations (sweep points, swarm evaluations,
/// named by `what`) whose known costs sum to `total`, the largest being
/// `largest`, against `--max-job-steps`.
pub fn check_job(
    unit: &str,
    what: &str,
    items: u64,
    total: f64,
    largest: f64,
    limits: &Limits,
    pointer: &str,
) -> Result<(), SpecError> {
    let limit = limits.max_job_steps;
    if total <= limit as f64 {
        return Ok(());
    }
    let uniform = largest * items as f64 == total;
    let reason = if uniform {
        format!(
            "{} {unit} per {what} x {} {what}s = {} > --max-job-steps {}",
            amount(largest),
            count(items),
            amount(total),
            flag_value(limit)
        )
    } else {
        format!(
            "{} {unit} over {} {what}s (up to {} per {what}) > --max-job-steps {}",
            amount(total),
            count(items),
            amount(largest),
            flag_value(limit)
        )
    };
    Err(SpecError::new(pointer, reason))
}

/// Checks an analysis's series indicators (`steps` of work on `samples`
/// values) against `--max-job-steps`.
pub fn check_series(
    steps: f64,
    samples: usize,
    limits: &Limits,
    pointer: &str,
) -> Result<(), SpecError> {
    let limit = limits.max_job_steps;
    if steps <= limit as f64 {
        return Ok(());
    }
    Err(SpecError::new(
        pointer,
        format!(
            "the series indicators on {} samples take {} steps ({OPERATIONS_PER_STEP} operations a step) > --max-job-steps {}",
            count(samples as u64),
            amount(steps),
            flag_value(limit)
        ),
    ))
}

/// The reason a job fails with when its shared budget ran out.
pub fn over_budget(limit: u64) -> String {
    format!(
        "the job took more than --max-job-steps {} steps (adaptive steps are counted as they are taken): \
         lower `max_steps`, the window or the number of points",
        flag_value(limit)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_are_plain() {
        assert_eq!(count(10_000), "10,000");
        assert_eq!(count(999), "999");
        assert_eq!(count(1_234_567), "1,234,567");
        assert_eq!(count(10_000_000_000), "1.0e10");
        assert_eq!(amount(2.0e7), "2.0e7");
        assert_eq!(amount(2.0e11), "2.0e11");
        assert_eq!(amount(1900.0), "1,900");
        assert_eq!(amount(0.0628), "0.0628");
        assert_eq!(amount(f64::INFINITY), "more than 1.8e308");
        assert_eq!(amount(1e300), "1.0e300");
        assert_eq!(flag_value(10_000_000_000), "1e10");
        assert_eq!(flag_value(50_000_000), "5e7");
        assert_eq!(flag_value(10_000), "10000");
    }

    #[test]
    fn the_issue_s_sweep_reads_as_the_issue_wrote_it() {
        let limits = Limits {
            max_job_steps: 10_000_000_000,
            ..Limits::default()
        };
        let e = check_job(
            "iterations",
            "point",
            10_000,
            2.0e11,
            2.0e7,
            &limits,
            "/axes",
        )
        .expect_err("over");
        assert_eq!(
            e.errors[0].reason,
            "2.0e7 iterations per point x 10,000 points = 2.0e11 > --max-job-steps 1e10"
        );
        assert!(check_job("iterations", "point", 10, 100.0, 10.0, &limits, "/axes").is_ok());
    }

    #[test]
    fn a_simulation_s_steps_are_known_for_fixed_steps_only() {
        let rk4 = SimulationWork::of(&Method::Rk4 { step: 0.5 }, 10.0, false, 10, None);
        assert_eq!(rk4.cost(), Some(20.0));
        let map = SimulationWork::of(&Method::Rk4 { step: 1.0 }, 3000.0, true, 10, None);
        assert_eq!((map.cost(), map.unit), (Some(3000.0), "iterations"));
        let adaptive = SimulationWork::of(
            &Method::Dopri5(crate::integrate::Dopri5Options::default()),
            10.0,
            false,
            10,
            None,
        );
        assert_eq!(adaptive.cost(), None);
        let huge = SimulationWork::of(&Method::Rk4 { step: 1e-300 }, 1e300, false, 10, None);
        let e = check_simulation(&huge, &Limits::default(), "/time/duration", "x")
            .expect_err("refused");
        assert!(
            !e.errors[0].reason.contains("inf") && e.errors[0].reason.len() < 120,
            "{}",
            e.errors[0].reason
        );
    }
}
