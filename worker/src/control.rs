//! Cooperative cancellation and progress reporting.
//!
//! Long computations are step-wise and check a [`CancelToken`] between steps
//! (an atomic load, cheap enough for every integration step), so a cancelled
//! job stops within a fraction of a second wherever it is. Progress goes to a
//! [`Progress`] sink as (done, total) units of work; [`RateLimited`] keeps a
//! chatty computation from flooding whoever listens (a database, a terminal).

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
