//! The memory budget: bytes of request bodies and stored results held by
//! requests at once, over all clients.
//!
//! A body is reserved against the budget from its `Content-Length` before
//! a byte of it is read (a body sent without one grows its reservation as
//! it arrives), and the reservation lives until the spec has been checked
//! and stored; a large stored result is reserved while it is held to be
//! streamed out. Uploads that do not fit are refused at once with 503 and
//! `Retry-After`: their client is still sending, and a queue of waiting
//! bodies would be the very pile of memory this bounds. Result reads may
//! wait a little for room, since their client is only waiting. The budget
//! counts in KiB, the semaphore's unit, so a 4 GiB budget still fits.

use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// Seconds a client is asked to wait when the memory budget is full.
pub const BUSY_RETRY_SECONDS: u32 = 2;

/// The budget (cheap to clone).
#[derive(Debug, Clone)]
pub struct MemoryBudget {
    permits: Arc<Semaphore>,
    total_kib: u32,
}

/// Bytes held against the budget, given back when dropped.
#[derive(Debug)]
pub struct Reservation {
    permit: Option<OwnedSemaphorePermit>,
    kib: u32,
}

fn kib(bytes: usize) -> u32 {
    u32::try_from(bytes.div_ceil(1024)).unwrap_or(u32::MAX)
}

impl MemoryBudget {
    pub fn new(bytes: usize) -> Self {
        let total_kib = kib(bytes).clamp(1, u32::MAX >> 4);
        MemoryBudget {
            permits: Arc::new(Semaphore::new(total_kib as usize)),
            total_kib,
        }
    }

    /// What may be reserved at most: a larger request takes all of it.
    fn clamp(&self, bytes: usize) -> u32 {
        kib(bytes).clamp(1, self.total_kib)
    }

    /// Reserves `bytes` now, or `None` when they do not fit.
    pub fn try_reserve(&self, bytes: usize) -> Option<Reservation> {
        let kib = self.clamp(bytes);
        let permit = self.permits.clone().try_acquire_many_owned(kib).ok()?;
        Some(Reservation {
            permit: Some(permit),
            kib,
        })
    }

    /// Reserves `bytes`, waiting up to `wait` for room.
    pub async fn reserve_within(&self, bytes: usize, wait: Duration) -> Option<Reservation> {
        let kib = self.clamp(bytes);
        let permit = tokio::time::timeout(wait, self.permits.clone().acquire_many_owned(kib))
            .await
            .ok()?
            .ok()?;
        Some(Reservation {
            permit: Some(permit),
            kib,
        })
    }

    /// Bytes free right now (for tests and logs).
    pub fn available(&self) -> usize {
        self.permits.available_permits() * 1024
    }
}

impl Reservation {
    /// Bytes this reservation holds.
    pub fn bytes(&self) -> usize {
        self.kib as usize * 1024
    }

    /// Grows the reservation to at least `bytes`; `false` when the budget
    /// has no room for the difference.
    pub fn grow_to(&mut self, budget: &MemoryBudget, bytes: usize) -> bool {
        let want = budget.clamp(bytes);
        if want <= self.kib {
            return true;
        }
        match budget
            .permits
            .clone()
            .try_acquire_many_owned(want - self.kib)
        {
            Ok(more) => {
                match &mut self.permit {
                    Some(permit) => permit.merge(more),
                    None => self.permit = Some(more),
                }
                self.kib = want;
                true
            }
            Err(_) => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn reservations_hold_their_bytes_until_dropped() {
        let budget = MemoryBudget::new(10 * 1024);
        let mut a = budget.try_reserve(4 * 1024).expect("fits");
        assert!(budget.try_reserve(7 * 1024).is_none(), "only 6 KiB left");
        assert!(a.grow_to(&budget, 9 * 1024));
        assert_eq!(a.bytes(), 9 * 1024);
        assert!(a.grow_to(&budget, 11 * 1024), "clamped to the whole budget");
        assert_eq!(a.bytes(), 10 * 1024);
        assert!(
            budget
                .reserve_within(2 * 1024, Duration::from_millis(20))
                .await
                .is_none()
        );
        drop(a);
        assert_eq!(budget.available(), 10 * 1024);
        let all = budget
            .try_reserve(1 << 40)
            .expect("a huge request takes the whole budget");
        assert_eq!(all.bytes(), 10 * 1024);
    }
}
