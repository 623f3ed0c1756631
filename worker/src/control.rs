//! Cooperative cancellation, step budgets and progress reporting.
//!
//! Long computations are step-wise and check a [`CancelToken`] between steps
//! (an atomic load, cheap enough for every integration step), so a cancelled
//! job stops within a fraction of a second wherever it is. A [`StepBudget`]
//! is the same kind of stop condition for work that cannot be counted
//! before it runs (an adaptive integrator's steps): every simulation of a
//! job charges one shared counter at the same points where it looks at the
//! cancel token, and stops once the job as a whole has spent its budget.
//! Progress goes to a [`Progress`] sink as (done, total) units of work;
//! [`RateLimited`] keeps a chatty computation from flooding whoever listens
//! (a database, a terminal).

use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// A flag shared between whoever may cancel a job and the job itself.
#[derive(Debug, Clone, Default)]
pub struct CancelToken(Arc<AtomicBool>);

impl CancelToken {
    /// A token that has not been cancelled.
    pub fn new() -> Self {
        Self::default()
    }

    /// Asks the job to stop.
    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    /// Whether cancellation was asked for.
    #[inline]
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}

/// Steps a whole job may still take, shared by all of its simulations (and
/// threads). Charging is one atomic addition, done every few dozen steps.
#[derive(Debug)]
pub struct StepBudget {
    limit: u64,
    used: AtomicU64,
}

impl StepBudget {
    /// A budget of `limit` steps.
    pub fn new(limit: u64) -> Self {
        StepBudget {
            limit,
            used: AtomicU64::new(0),
        }
    }

    /// No limit at all (a single simulation, whose own cap suffices).
    pub fn unlimited() -> Self {
        Self::new(u64::MAX)
    }

    /// Records `steps` more; `false` once the total has passed the limit.
    #[inline]
    pub fn charge(&self, steps: u64) -> bool {
        let before = self.used.fetch_add(steps, Ordering::Relaxed);
        before.saturating_add(steps) <= self.limit
    }

    pub fn limit(&self) -> u64 {
        self.limit
    }

    /// Steps charged so far.
    pub fn used(&self) -> u64 {
        self.used.load(Ordering::Relaxed)
    }

    /// Whether more than the limit has been charged: what stopped a job
    /// was its budget, not a cancel.
    pub fn is_spent(&self) -> bool {
        self.used() > self.limit
    }
}

/// Receives progress as (done, total) units of work. Called from worker
/// threads, hence `Sync`.
pub trait Progress: Sync {
    fn report(&self, done: u64, total: u64);
}

/// Discards progress.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoProgress;

impl Progress for NoProgress {
    fn report(&self, _done: u64, _total: u64) {}
}

impl<F: Fn(u64, u64) + Sync> Progress for F {
    fn report(&self, done: u64, total: u64) {
        self(done, total)
    }
}

/// Forwards progress at most once per `interval`, always forwarding the
/// final report (done == total), and never a value lower than one already
/// forwarded: parallel workers may finish out of order, but the reported
/// progress must not go backwards.
pub struct RateLimited<'a> {
    inner: &'a dyn Progress,
    interval: Duration,
    last: Mutex<Option<Instant>>,
    highest: AtomicU64,
}

impl std::fmt::Debug for RateLimited<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RateLimited")
            .field("interval", &self.interval)
            .finish_non_exhaustive()
    }
}

impl<'a> RateLimited<'a> {
    pub fn new(inner: &'a dyn Progress, interval: Duration) -> Self {
        RateLimited {
            inner,
            interval,
            last: Mutex::new(None),
            highest: AtomicU64::new(0),
        }
    }
}

impl Progress for RateLimited<'_> {
    fn report(&self, done: u64, total: u64) {
        let final_report = done >= total;
        let mut last = match self.last.lock() {
            Ok(guard) => guard,
            Err(poisoned) => poisoned.into_inner(),
        };
        if done < self.highest.load(Ordering::Relaxed) {
            return;
        }
        let now = Instant::now();
        let due = last.is_none_or(|t| now.duration_since(t) >= self.interval);
        if due || final_report {
            self.highest.store(done, Ordering::Relaxed);
            *last = Some(now);
            self.inner.report(done, total);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_budget_runs_out_once_for_all_its_users() {
        let budget = StepBudget::new(100);
        assert!(budget.charge(60));
        assert!(budget.charge(40), "exactly the limit is still within it");
        assert!(!budget.charge(1));
        assert_eq!(budget.used(), 101);
        let unlimited = StepBudget::unlimited();
        assert!(unlimited.charge(u64::MAX / 2) && unlimited.charge(u64::MAX / 2));
    }
}
