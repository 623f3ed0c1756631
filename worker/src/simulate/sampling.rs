//! Where samples fall.
//!
//! A flow is sampled on an arithmetic progression of times fixed before the
//! run: `start + j * spacing` for `j < count`, computed by multiplication so
//! that the millionth sample is as well placed as the first. The three v1
//! modes all reduce to that:
//!
//! - `every: dt`: from the end of the transient, every dt, up to and
//!   including the end of the window;
//! - `count: n`: n samples spaced duration / n, the first at the end of the
//!   transient (the same grid as `every: duration / n`, without its end
//!   point, so "4000 samples" means 4000);
//! - `poincare`: the stroboscopic section t = j T at whole forcing periods
//!   or crank revolutions (the phase of the forcing, not of the transient's
//!   end), for every such t inside the window.
//!
//! A map is sampled at iterates: `transient` iterates dropped, then every
//! `stride`-th of the next `duration`.

use super::SimulateError;
use serde::{Deserialize, Serialize};

/// The part of the trajectory that is kept: the first `transient` units are
/// integrated and discarded, the next `duration` sampled. Seconds for flows,
/// iterations for maps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TimeWindow {
    pub transient: f64,
    pub duration: f64,
}

impl TimeWindow {
    /// The end of the window.
    pub fn end(&self) -> f64 {
        self.transient + self.duration
    }
}

/// How samples are laid over the window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sampling {
    /// Every `interval` time units (or iterates, for maps).
    Every(f64),
    /// `count` evenly spaced samples.
    Count(u64),
    /// Once per forcing period or crank revolution.
    Poincare,
}

/// An arithmetic progression of sample times.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleGrid {
    pub start: f64,
    pub spacing: f64,
    pub count: usize,
}

/// More samples than any limit could allow, and than f64 counts exactly:
/// a grid this large is refused before its size is turned into an integer.
pub const MAX_GRID_SAMPLES: f64 = 4_503_599_627_370_496.0; // 2^52

/// A sample count computed in floating point, as an integer, or an error
/// when it is too large to be meant (never a saturated or wrapped cast).
fn grid_count(count: f64) -> Result<usize, SimulateError> {
    if count.is_finite() && count < MAX_GRID_SAMPLES {
        usize::try_from(count as u64).map_err(|_| invalid("too many samples for this machine"))
    } else {
        Err(invalid(format!(
            "the window holds more than {MAX_GRID_SAMPLES:e} samples"
        )))
    }
}

fn invalid(reason: impl Into<String>) -> SimulateError {
    SimulateError::InvalidSampling {
        reason: reason.into(),
    }
}

impl SampleGrid {
    /// The grid of a flow; `period` is the section period for `Poincare`.
    pub fn new(
        window: &TimeWindow,
        sampling: &Sampling,
        period: Option<f64>,
    ) -> Result<Self, SimulateError> {
        let TimeWindow {
            transient,
            duration,
        } = *window;
        if !(transient.is_finite() && transient >= 0.0) {
            return Err(invalid("the transient must be a non-negative finite time"));
        }
        if !(duration.is_finite() && duration > 0.0) {
            return Err(invalid("the duration must be a positive finite time"));
        }
        let end = transient + duration;
        match *sampling {
            Sampling::Every(dt) => {
                if !(dt.is_finite() && dt > 0.0) {
                    return Err(invalid("`every` must be a positive finite interval"));
                }
                // Round-off must not drop the end point of a window that is
                // a whole number of intervals.
                let count = grid_count((duration / dt * (1.0 + 1e-12)).floor() + 1.0)?;
                Ok(SampleGrid {
                    start: transient,
                    spacing: dt,
                    count,
                })
            }
            Sampling::Count(n) => {
                if n < 1 {
                    return Err(invalid("`count` must be at least 1"));
                }
                Ok(SampleGrid {
                    start: transient,
                    spacing: duration / n as f64,
                    count: grid_count(n as f64)?,
                })
            }
            Sampling::Poincare => {
                let period = period.ok_or_else(|| invalid("this model has no Poincare section"))?;
                let first = (transient / period * (1.0 - 1e-12)).ceil();
                let last = (end / period * (1.0 + 1e-12)).floor();
                if last < first {
                    return Err(invalid(format!(
                        "the window [{transient}, {end}] holds no whole period of {period}"
                    )));
                }
                Ok(SampleGrid {
                    start: first * period,
                    spacing: period,
                    count: grid_count(last - first + 1.0)?,
                })
            }
        }
    }

    /// The j-th sample time.
    #[inline]
    pub fn time(&self, j: usize) -> f64 {
        self.start + j as f64 * self.spacing
    }

    /// The last sample time, if any.
    pub fn last_time(&self) -> Option<f64> {
        self.count.checked_sub(1).map(|j| self.time(j))
    }
}

/// The grid of a map: (iterates dropped, stride, samples kept).
pub fn map_grid(
    window: &TimeWindow,
    sampling: &Sampling,
) -> Result<(u64, u64, u64), SimulateError> {
    let whole = |v: f64, what: &str| {
        if v.is_finite() && v >= 0.0 && v.fract() == 0.0 && v < 1e15 {
            Ok(v as u64)
        } else {
            Err(invalid(format!(
                "{what} must be a whole number of iterations"
            )))
        }
    };
    let transient = whole(window.transient, "the transient")?;
    let duration = whole(window.duration, "the duration")?;
    if duration == 0 {
        return Err(invalid("the duration must be at least one iteration"));
    }
    let (stride, count) = match *sampling {
        Sampling::Every(k) => {
            let k = whole(k, "`every`")?.max(1);
            (k, duration.div_ceil(k))
        }
        Sampling::Count(n) => {
            if n == 0 || n > duration {
                return Err(invalid("`count` must lie between 1 and the duration"));
            }
            (duration / n, n)
        }
        Sampling::Poincare => return Err(invalid("a map has no Poincare section")),
    };
    Ok((transient, stride, count))
}
