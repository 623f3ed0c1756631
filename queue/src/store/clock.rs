//! The clock every row is stamped with and every lease is judged by: the
//! database's, not the machine's. On PostgreSQL many machines share one
//! queue, and a lease written by one is read by the others: a worker whose
//! clock runs an hour ahead would count every live shard expired and take
//! it, and write leases of its own that outlive its death by an hour; one
//! an hour behind would write leases already expired. So each process
//! keeps its offset from the database's clock (`clock_timestamp()`),
//! measured at start-up and again with every heartbeat (the renewal of
//! its row among the live servers returns the database's time, so the
//! reading costs no round trip of its own), and stamps its
//! times as its own clock plus that offset: the leases of every process
//! then read on one clock, the database's, within half a round trip.
//!
//! A reading taken over a slow round trip says less (the database's time
//! lies somewhere in the trip), so one slower than [`TRUSTED_ROUND_TRIP`]
//! is kept only if it is the first; on SQLite the database is a file of
//! this machine and the offset stays zero.

use super::open::now_micros;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};
use std::time::Duration;

/// The slowest round trip a reading of the database's clock is trusted
/// over (its error is at most half of it, far below any lease).
pub const TRUSTED_ROUND_TRIP: Duration = Duration::from_millis(500);

/// This process's offset from the database's clock (cheap to clone; the
/// clones share it).
#[derive(Debug, Clone, Default)]
pub struct Clock {
    offset_us: Arc<AtomicI64>,
    read: Arc<AtomicBool>,
}

impl Clock {
    /// Microseconds since the Unix epoch on the database's clock.
    pub fn now(&self) -> i64 {
        now_micros().saturating_add(self.offset_us.load(Ordering::Relaxed))
    }

    /// The offset last kept, in microseconds (database minus this machine).
    pub fn offset_us(&self) -> i64 {
        self.offset_us.load(Ordering::Relaxed)
    }

    /// Takes a reading: the database said `database_us` between this
    /// machine's `sent_us` and `received_us`. Whether it was kept.
    pub fn observe(&self, sent_us: i64, database_us: i64, received_us: i64) -> bool {
        let round_trip = received_us.saturating_sub(sent_us).max(0);
        let first = !self.read.load(Ordering::Relaxed);
        if !first && round_trip > super::micros(TRUSTED_ROUND_TRIP) {
            return false;
        }
        let midpoint = sent_us.saturating_add(round_trip / 2);
        let offset = database_us.saturating_sub(midpoint);
        let before = self.offset_us.swap(offset, Ordering::Relaxed);
        self.read.store(true, Ordering::Relaxed);
        // Worth a line when it is first seen or moves by a second: a clock
        // that far off is a machine to fix, even if the queue copes.
        if (first && offset.abs() >= 1_000_000) || (offset - before).abs() >= 1_000_000 {
            tracing::warn!(
                offset_seconds = offset as f64 / 1e6,
                "this machine's clock is off the database's; leases and times follow the database's"
            );
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_offset_is_taken_at_the_middle_of_the_round_trip() {
        let clock = Clock::default();
        assert!(clock.observe(1_000, 3_600_000_000 + 1_500, 2_000));
        assert_eq!(clock.offset_us(), 3_600_000_000);
        let now = clock.now();
        assert!((now - now_micros() - 3_600_000_000).abs() < 1_000_000);
    }

    #[test]
    fn a_slow_reading_is_kept_only_when_it_is_the_first() {
        let clock = Clock::default();
        let slow = super::super::micros(TRUSTED_ROUND_TRIP) + 1;
        assert!(clock.observe(0, 10 + slow / 2, slow));
        assert_eq!(clock.offset_us(), 10);
        assert!(!clock.observe(0, 99 + slow / 2, slow));
        assert_eq!(clock.offset_us(), 10);
        assert!(clock.observe(0, -5_000 + 50, 100));
        assert_eq!(clock.offset_us(), -5_000);
    }
}
