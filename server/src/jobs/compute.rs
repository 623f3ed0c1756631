//! One bounded, cancellable pool for the computations requests ask for:
//! a sweep point's portrait recomputed, a plot drawn, a CSV table written.
//!
//! The work runs on the dispatcher's request pool (rayon, never a tokio
//! thread). At most `--max-request-tasks` run or wait there at once; one
//! more waits at most [`SLOT_WAIT`] for a slot (a dashboard asks for a
//! few figures at once) and is then answered 503 with `Retry-After`,
//! instead of queueing without bound behind work whose clients may long
//! be gone. The slot is
//! held by the work itself, so it is only free again once the work has
//! stopped, and the work's cancel token fires when the request's future is
//! dropped (the client hung up): a simulation notices within its next
//! check, far inside a second.

use super::JobService;
use crate::error::ApiError;
use chaoslab_worker::control::CancelToken;
use std::sync::Arc;
use tokio::sync::Semaphore;

/// Seconds a client is asked to wait when the pool is full.
pub const RETRY_AFTER_SECONDS: u32 = 2;

/// How long a request waits for a free slot before it is answered 503.
pub const SLOT_WAIT: std::time::Duration = std::time::Duration::from_secs(1);

/// The slots of the pool (cheap to clone).
#[derive(Debug, Clone)]
pub struct RequestTasks {
    slots: Arc<Semaphore>,
}

impl RequestTasks {
    pub fn new(slots: usize) -> Self {
        RequestTasks {
            slots: Arc::new(Semaphore::new(slots.max(1))),
        }
    }

    /// Slots free right now.
    pub fn available(&self) -> usize {
        self.slots.available_permits()
    }
}

/// Runs `work` on the request pool, or answers 503 when the pool is full.
/// `what` names the work in the error a panic becomes.
pub async fn compute<T, F>(state: &JobService, what: &'static str, work: F) -> Result<T, ApiError>
where
    T: Send + 'static,
    F: FnOnce(&CancelToken) -> Result<T, ApiError> + Send + 'static,
{
    let busy = || ApiError::Busy {
        detail: "every slot for request-path computations (portraits, plots, CSV) is taken",
        retry_after: RETRY_AFTER_SECONDS,
    };
    let slot = tokio::time::timeout(SLOT_WAIT, state.tasks.slots.clone().acquire_owned())
        .await
        .map_err(|_| busy())?
        .map_err(|_| busy())?;
    state
        .dispatcher
        .run_cpu_cancellable(move |cancel| {
            let result = work(cancel);
            drop(slot);
            result
        })
        .await
        .ok_or_else(|| ApiError::Internal(format!("{what} panicked")))?
}
