//! The job service: what a request about jobs does, between the HTTP
//! handlers and the store, the dispatcher, the event hub and the caches.
//!
//! Handlers (`api::jobs`, `api::result`, `api::portrait`, `api::export`,
//! `api::plot`) parse the request into typed values ([`JobId`], a
//! [`ListFilter`], a [`Submission`]), call one method here and render what
//! it returns; every step that coordinates the pieces lives here, once:
//! a submission is checked, stored, announced on the event hub and wakes
//! the dispatcher; a cancellation fires the running attempt's token and
//! publishes; a deletion forgets the job in both caches; a read of a
//! finished job goes through the cache that other servers' deletions keep
//! true. Nothing here knows about headers or status codes beyond the
//! [`ApiError`] a failure becomes, so the same calls would serve another
//! front end.
//!
//! The submodules hold one concern each: [`id`] (job ids parsed once),
//! [`page`] (the list's paging token), [`submit`] (a spec checked before
//! it is stored, its hash from the compute library's `study::canonical`),
//! [`resource`] (the job as
//! clients see it), [`cache`] (finished jobs and sweep-point portraits in
//! memory), [`result`] (stored results read within the memory budget),
//! [`portrait`] (a job's portrait, recomputed for a sweep point) and
//! [`compute`] (the bounded request pool).

pub mod cache;
pub mod compute;
pub mod id;
pub mod page;
pub mod portrait;
pub mod resource;
pub mod result;
pub mod submit;

pub use id::{InvalidJobId, JobId};
pub use page::{DEFAULT_PAGE_SIZE, MAX_PAGE_SIZE, PageToken};

use crate::auth::{Caller, Scope};
use crate::budget::{MemoryBudget, Reservation};
use crate::config::Config;
use crate::error::ApiError;
use cache::{JobCache, PortraitCache, Rendered};
use chaoslab_queue::dispatch::Dispatcher;
use chaoslab_queue::store::{
    Cancellation, Deletion, Insertion, JobListParams, JobRow, JobStatus, NewJob, Store,
};
use chaoslab_worker::study::{JobKind, Limits};
use resource::JobResource;
use serde::Serialize;
use std::sync::Arc;

/// The service (cheap to clone: every part is shared).
#[derive(Debug, Clone)]
pub struct JobService {
    pub store: Store,
    pub dispatcher: Dispatcher,
    pub limits: Limits,
    /// Rendered resources of finished jobs.
    pub cache: JobCache,
    /// Recomputed sweep-point portraits.
    pub portraits: PortraitCache,
    /// Bytes of bodies and held results requests may hold at once.
    pub budget: MemoryBudget,
    /// The request-path CPU pool's slots.
    pub tasks: compute::RequestTasks,
    /// Largest result drawn or written as CSV.
    pub max_render_bytes: usize,
}

/// A submission as the handler parsed it.
#[derive(Debug)]
pub struct Submission {
    /// The body as sent, not yet checked.
    pub body: Vec<u8>,
    /// The body's share of the memory budget, held until it is stored.
    pub reservation: Reservation,
    /// As stored: scoped by the caller ([`crate::auth::Caller::scoped_key`]).
    pub idempotency_key: Option<String>,
    /// Return an earlier succeeded job with the same spec instead.
    pub reuse: bool,
    /// The name of the token that submits it.
    pub submitted_by: Option<String>,
}

/// What a submission did.
#[derive(Debug)]
pub enum Submitted {
    /// A new job, queued.
    Created(JobRow),
    /// An existing job: the same Idempotency-Key again, or (`reuse`) an
    /// earlier success with the same spec.
    Existing(JobRow),
}

/// The filters and position of a job listing, parsed.
#[derive(Debug, Clone, Default)]
pub struct ListFilter {
    pub status: Option<JobStatus>,
    pub kind: Option<JobKind>,
    pub spec_hash: Option<String>,
    /// Within `1..=MAX_PAGE_SIZE`; `None`: the default.
    pub page_size: Option<u32>,
    pub page_token: Option<PageToken>,
}

/// One page of the job list.
#[derive(Debug, Serialize)]
pub struct Page {
    pub jobs: Vec<JobResource>,
    pub next_page_token: Option<String>,
}

/// A job resource as read: its status and the rendered bytes.
#[derive(Debug)]
pub struct Read {
    pub status: JobStatus,
    pub rendered: Arc<Rendered>,
}

impl JobService {
    /// The service of a server with `config`, around its store and
    /// dispatcher.
    pub fn new(store: Store, dispatcher: Dispatcher, config: &Config) -> JobService {
        JobService {
            store,
            dispatcher,
            limits: config.limits,
            cache: JobCache::default(),
            portraits: PortraitCache::new(config.http.portrait_cache_bytes),
            budget: MemoryBudget::new(config.http.max_inflight_body_bytes),
            tasks: compute::RequestTasks::new(config.http.max_request_tasks),
            max_render_bytes: config.http.max_render_bytes,
        }
    }

    /// Checks, stores and announces a submission.
    pub async fn submit(&self, submission: Submission) -> Result<Submitted, ApiError> {
        let Submission {
            body,
            reservation,
            idempotency_key,
            reuse,
            submitted_by,
        } = submission;
        let checked = submit::check(&self.dispatcher, body, self.limits).await?;
        if reuse && let Some(row) = self.store.find_succeeded(&checked.hash).await? {
            return Ok(Submitted::Existing(row));
        }
        let new = NewJob {
            id: JobId::generate().into_string(),
            kind: checked.kind,
            spec: checked.spec,
            spec_hash: checked.hash,
            // Stored with the job so that whichever process runs it
            // applies these limits, not its own (docs/architecture.md).
            limits: serde_json::to_string(&self.limits).ok(),
            idempotency_key,
            submitted_by,
            progress_total: i64::try_from(checked.total).unwrap_or(i64::MAX),
            tasks: checked.tasks,
        };
        let inserted = self.store.insert_job(new, self.store.now()).await?;
        drop(reservation);
        match inserted {
            Insertion::Created(row) => {
                self.dispatcher
                    .events()
                    .created(&row.id, row.kind, row.progress_total);
                self.dispatcher.wake();
                Ok(Submitted::Created(row))
            }
            Insertion::Replayed(row) => Ok(Submitted::Existing(row)),
            Insertion::KeyConflict => Err(ApiError::Unprocessable {
                slug: "idempotency-key-reused",
                title: "Idempotency-Key reused",
                detail: "this Idempotency-Key was used for a different job spec".into(),
            }),
        }
    }

    /// One page of jobs, newest first.
    pub async fn list(&self, filter: ListFilter) -> Result<Page, ApiError> {
        let page_size = filter.page_size.unwrap_or(DEFAULT_PAGE_SIZE);
        if !(1..=MAX_PAGE_SIZE).contains(&page_size) {
            return Err(ApiError::BadRequest(format!(
                "page_size must lie between 1 and {MAX_PAGE_SIZE}"
            )));
        }
        let mut rows = self
            .store
            .list_jobs(&JobListParams {
                status: filter.status,
                kind: filter.kind,
                spec_hash: filter.spec_hash,
                before: filter.page_token.map(|t| (t.created_at, t.id)),
                limit: page_size + 1,
            })
            .await?;
        let next_page_token = if rows.len() > page_size as usize {
            rows.truncate(page_size as usize);
            rows.last().map(|r| {
                PageToken {
                    created_at: r.created_at,
                    id: r.id.clone(),
                }
                .encode()
            })
        } else {
            None
        };
        Ok(Page {
            jobs: rows.into_iter().map(JobResource::from_row).collect(),
            next_page_token,
        })
    }

    /// A job's resource: a finished job from memory once it has been read
    /// (after the check against other servers' deletions), any other from
    /// the store.
    pub async fn get(&self, id: &JobId) -> Result<Read, ApiError> {
        let id = id.as_str();
        if let Some(rendered) = self.cache.get(id, &self.store).await? {
            // Only finished jobs are cached, and a finished job's status
            // is all a caller needs of it (no Retry-After).
            return Ok(Read {
                status: JobStatus::Succeeded,
                rendered,
            });
        }
        // Taken before the row is read: a deletion after this point that
        // the cache learns of first keeps this row out of it.
        let epoch = self.cache.epoch();
        let row = self
            .store
            .get_job(id)
            .await?
            .ok_or_else(|| ApiError::JobNotFound { id: id.to_owned() })?;
        let status = row.status;
        let rendered = resource::render(row)?;
        if status.is_finished() {
            if epoch.is_some() {
                self.cache.insert(id, rendered.clone(), epoch);
            } else {
                // The first finished job this server reads: learn the
                // counter, for the next read to be served from memory.
                self.cache.prime(&self.store).await?;
            }
        }
        Ok(Read { status, rendered })
    }

    /// Refuses `caller` a change of job `id` that is not theirs to make
    /// (an admin's is always; no read is needed for it).
    async fn check_owner(&self, id: &str, caller: &Caller) -> Result<(), ApiError> {
        if caller.scope == Scope::Admin {
            return Ok(());
        }
        let row = self
            .store
            .get_job(id)
            .await?
            .ok_or_else(|| ApiError::JobNotFound { id: id.to_owned() })?;
        caller.may_change(row.submitted_by.as_deref())
    }

    /// Cancels a queued or running job (its attempt here stops at its
    /// next check; one elsewhere at its next heartbeat), if `caller` may.
    pub async fn cancel(&self, id: &JobId, caller: &Caller) -> Result<JobRow, ApiError> {
        let id = id.as_str();
        self.check_owner(id, caller).await?;
        match self.store.cancel_job(id, self.store.now()).await? {
            Cancellation::Cancelled(row) => {
                self.dispatcher.cancel(id);
                self.dispatcher
                    .events()
                    .finished(id, JobStatus::Cancelled, None);
                Ok(row)
            }
            Cancellation::Finished(row) => Err(ApiError::Conflict {
                slug: "job-finished",
                title: "The job has already finished",
                detail: format!(
                    "job {id} is {}; only queued or running jobs can be cancelled",
                    row.status
                ),
            }),
            Cancellation::NotFound => Err(ApiError::JobNotFound { id: id.to_owned() }),
        }
    }

    /// Deletes a finished job, its result and what this server keeps of
    /// it, if `caller` may.
    pub async fn delete(&self, id: &JobId, caller: &Caller) -> Result<(), ApiError> {
        let id = id.as_str();
        self.check_owner(id, caller).await?;
        match self.store.delete_job(id).await? {
            Deletion::Deleted => {
                self.cache.remove(id);
                self.portraits.remove_job(id);
                Ok(())
            }
            Deletion::NotFinished => Err(ApiError::Conflict {
                slug: "job-not-finished",
                title: "The job has not finished",
                detail: format!("job {id} is queued or running; cancel it first"),
            }),
            Deletion::NotFound => Err(ApiError::JobNotFound { id: id.to_owned() }),
        }
    }

    /// The job, which must have succeeded.
    pub async fn succeeded(&self, id: &JobId) -> Result<JobRow, ApiError> {
        let id = id.as_str();
        let row = self
            .store
            .get_job(id)
            .await?
            .ok_or_else(|| ApiError::JobNotFound { id: id.to_owned() })?;
        match row.status {
            JobStatus::Succeeded => Ok(row),
            JobStatus::Queued | JobStatus::Running => Err(ApiError::Conflict {
                slug: "job-not-finished",
                title: "The job has not finished",
                detail: format!("job {id} is {}; poll it until it succeeds", row.status),
            }),
            JobStatus::Failed | JobStatus::Cancelled => Err(ApiError::Conflict {
                slug: "no-result",
                title: "The job has no result",
                detail: format!("job {id} {}; see its `error`", row.status),
            }),
        }
    }

    /// Runs `work` on the bounded request pool (503 when it is full).
    pub async fn compute<T, F>(&self, what: &'static str, work: F) -> Result<T, ApiError>
    where
        T: Send + 'static,
        F: FnOnce(&chaoslab_worker::control::CancelToken) -> Result<T, ApiError> + Send + 'static,
    {
        compute::compute(self, what, work).await
    }
}
