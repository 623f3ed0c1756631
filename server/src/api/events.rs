//! `GET /v1/jobs/{id}/events` and `GET /v1/events`: live progress as
//! server-sent events, fed by the in-process hub (`chaoslab_queue::events`).
//!
//! A stream is a small state machine over one hub subscription: a queue of
//! events ready to send, the live receiver, and a cursor (the newest hub id
//! it has dealt with) that drops anything already sent, so a replay that
//! overlaps the live feed never shows twice. A job's stream starts with
//! the job's state (a `status` and a `progress` event, or `progress` and
//! `final` for a finished job) and ends after its `final` event. With
//! `Last-Event-ID` it replays what the client missed instead; an id the
//! ring buffer no longer holds (or another process's) gets a `resync` event
//! with the current state from the store. A client that asks again after
//! the final event it already saw gets `204 No Content`, which tells an
//! `EventSource` to stop reconnecting. Each event's `id` is the hub's, so
//! ids grow along a stream; snapshot events carry the hub's head (or no id),
//! never an id of their own. Streams end when the server shuts down, since
//! an open stream would otherwise hold the graceful shutdown forever.
//!
//! A stream holds a permit of [`AppState::event_streams`] until it ends; a
//! request that finds none is answered 503 with Retry-After before it
//! subscribes, so streams can never take the connections that ordinary
//! requests need (see the listener's caps).
//!
//! A job may run on another server of the same database. On PostgreSQL its
//! events arrive as notifications, which are hints: when the hub reports a
//! gap every stream resyncs. And every job stream reads its job from the
//! store every [`POLL`], sending the progress the store has when no event
//! brought it and the final event when the job finished unannounced: so a
//! job stream ends even if every notification about its job was lost, and
//! on SQLite, whose servers have no channel between them, shows a job
//! running on another server at that pace. (The global stream shows the
//! jobs of this server and, on PostgreSQL, of the others.)

use super::AppState;
use crate::error::ApiError;
use crate::jobs::{JobId, MAX_PAGE_SIZE};
use axum::extract::State;
use axum::http::{HeaderMap, HeaderName, HeaderValue, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use chaoslab_queue::events::{self, EventHub, EventType, JobState, Replay, Subscription};
use chaoslab_queue::store::{JobListParams, JobRow, JobStatus, Store};
use std::collections::VecDeque;
use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::broadcast::error::RecvError;
use tokio::sync::{OwnedSemaphorePermit, broadcast, watch};

/// How often a job stream reads its job from the store.
pub const POLL: Duration = Duration::from_secs(1);

/// What a client over the stream cap is told to wait, in seconds.
pub const STREAMS_RETRY_AFTER_SECONDS: u32 = 5;

/// A stream's permit, or the 503 that says the streams are all taken.
fn stream_permit(state: &AppState) -> Result<OwnedSemaphorePermit, ApiError> {
    state
        .event_streams
        .clone()
        .try_acquire_owned()
        .map_err(|_| ApiError::Busy {
            detail: "every event stream this server allows is open (--max-event-streams)",
            retry_after: STREAMS_RETRY_AFTER_SECONDS,
        })
}

/// The header an `EventSource` resumes with.
pub static LAST_EVENT_ID: HeaderName = HeaderName::from_static("last-event-id");

fn last_event_id(headers: &HeaderMap) -> Result<Option<u64>, ApiError> {
    let Some(value) = headers.get(&LAST_EVENT_ID) else {
        return Ok(None);
    };
    let text = value.to_str().map(str::trim).unwrap_or("-");
    if text.is_empty() {
        return Ok(None);
    }
    text.parse().map(Some).map_err(|_| {
        ApiError::BadRequest("Last-Event-ID must be the id of an event this server sent".into())
    })
}

fn state_of(row: &JobRow) -> JobState {
    JobState {
        kind: Some(row.kind),
        status: row.status,
        attempt: (row.attempts > 0).then_some(row.attempts),
        progress: Some((row.progress_done, row.progress_total)),
    }
}

fn sse(kind: &str, id: Option<u64>, data: &str) -> Event {
    let event = Event::default().event(kind).data(data);
    match id {
        Some(id) => event.id(id.to_string()),
        None => event,
    }
}

/// `status` or `final`, as the state says.
fn status_type(status: JobStatus) -> &'static str {
    if status.is_finished() {
        EventType::Final.name()
    } else {
        EventType::Status.name()
    }
}

/// One client's stream.
struct Feed {
    hub: EventHub,
    store: Store,
    /// The job a job stream follows (`None`: every job).
    job: Option<Arc<str>>,
    live: broadcast::Receiver<Arc<events::Event>>,
    closed: watch::Receiver<bool>,
    gaps: watch::Receiver<u64>,
    queue: VecDeque<Event>,
    /// The newest hub id dealt with.
    cursor: u64,
    /// Nothing more after the queue (a job's final event was queued).
    ended: bool,
    /// A job stream's store poll, and the last progress it sent.
    poll: Option<tokio::time::Interval>,
    last_progress: Option<(i64, i64)>,
    /// Held until the stream ends.
    _permit: OwnedSemaphorePermit,
}

impl Feed {
    fn new(
        hub: EventHub,
        store: Store,
        job: Option<Arc<str>>,
        subscribed: (
            broadcast::Receiver<Arc<events::Event>>,
            watch::Receiver<bool>,
            watch::Receiver<u64>,
        ),
        permit: OwnedSemaphorePermit,
    ) -> Feed {
        let (live, closed, gaps) = subscribed;
        Feed {
            hub,
            store,
            job,
            live,
            closed,
            gaps,
            queue: VecDeque::new(),
            cursor: 0,
            ended: false,
            poll: None,
            last_progress: None,
            _permit: permit,
        }
    }

    /// Makes a job stream poll its job.
    fn polling(mut self) -> Feed {
        let mut interval = tokio::time::interval_at(tokio::time::Instant::now() + POLL, POLL);
        interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        self.poll = Some(interval);
        self
    }

    fn accept(&mut self, event: &events::Event) {
        if event.id <= self.cursor || self.ended {
            return;
        }
        self.cursor = event.id;
        if let Some(job) = &self.job {
            if *event.job != **job {
                return;
            }
            if event.kind == EventType::Final {
                self.ended = true;
            }
            if event.kind == EventType::Progress
                && let Ok(p) = serde_json::from_str::<serde_json::Value>(&event.data)
                && let (Some(done), Some(total)) = (p["done"].as_i64(), p["total"].as_i64())
            {
                self.last_progress = Some((done, total));
            }
        }
        self.queue
            .push_back(sse(event.kind.name(), Some(event.id), &event.data));
    }

    /// Queues the current state from the store, as of hub id `head`.
    async fn resync(&mut self, head: u64) {
        self.cursor = self.cursor.max(head);
        match &self.job {
            Some(job) => match self.store.get_job(job).await {
                Ok(Some(row)) => {
                    let state = state_of(&row);
                    let data = events::status_data(job, &state, row.error.as_deref());
                    self.queue.push_back(sse("resync", Some(head), &data));
                    if row.status.is_finished() {
                        self.queue
                            .push_back(sse(EventType::Final.name(), None, &data));
                        self.ended = true;
                    }
                }
                Ok(None) => self.ended = true,
                Err(e) => {
                    // The client reconnects and tries again.
                    tracing::warn!(error = %e, job = %job, "resync failed; closing the stream");
                    self.ended = true;
                }
            },
            None => match self.unfinished().await {
                Ok(data) => self.queue.push_back(sse("resync", Some(head), &data)),
                Err(e) => {
                    tracing::warn!(error = %e, "resync failed; closing the stream");
                    self.ended = true;
                }
            },
        }
    }

    /// `{"jobs": [...]}`: every queued and running job, as status data.
    async fn unfinished(&self) -> Result<String, chaoslab_queue::store::StoreError> {
        let mut jobs = Vec::new();
        for status in [JobStatus::Running, JobStatus::Queued] {
            let rows = self
                .store
                .list_jobs(&JobListParams {
                    status: Some(status),
                    limit: MAX_PAGE_SIZE,
                    ..JobListParams::default()
                })
                .await?;
            jobs.extend(
                rows.iter()
                    .map(|row| events::status_data(&row.id, &state_of(row), None)),
            );
        }
        Ok(format!("{{\"jobs\":[{}]}}", jobs.join(",")))
    }

    /// Sends what the store knows of the job and no event brought: its
    /// progress, or its end.
    async fn poll_job(&mut self) {
        let Some(job) = self.job.clone() else {
            return;
        };
        match self.store.get_job(&job).await {
            Ok(Some(row)) if row.status.is_finished() => {
                let head = self.hub.head();
                self.resync(head).await;
            }
            Ok(Some(row)) => {
                let progress = (row.progress_done, row.progress_total);
                // Only for a job this server hears nothing of (running on
                // another SQLite server, or its notifications lost): a job
                // the hub follows gets its progress, numbered, from there.
                if row.status == JobStatus::Running
                    && self.last_progress != Some(progress)
                    && !self.hub.follows(&job)
                {
                    self.last_progress = Some(progress);
                    self.queue.push_back(sse(
                        EventType::Progress.name(),
                        None,
                        &events::progress_data(&job, progress.0, progress.1),
                    ));
                }
            }
            Ok(None) => self.ended = true,
            // The store is away for a moment: the next poll tries again.
            Err(e) => tracing::debug!(error = %e, job = %job, "polling a job stream's job failed"),
        }
    }

    async fn catch_up(&mut self) {
        match self.hub.replay(self.cursor) {
            Replay::Events(missed) => {
                for event in &missed {
                    self.accept(event);
                }
            }
            Replay::Gap => {
                let head = self.hub.head();
                self.resync(head).await;
            }
        }
    }

    async fn next(&mut self) -> Option<Event> {
        loop {
            if let Some(event) = self.queue.pop_front() {
                return Some(event);
            }
            if self.ended {
                return None;
            }
            enum Woken {
                Closed,
                Received(Result<Arc<events::Event>, RecvError>),
                Gap,
                Poll,
            }
            let woken = tokio::select! {
                biased;
                _ = self.closed.wait_for(|closed| *closed) => Woken::Closed,
                received = self.live.recv() => Woken::Received(received),
                Ok(()) = self.gaps.changed() => Woken::Gap,
                _ = tick(&mut self.poll) => Woken::Poll,
            };
            let received = match woken {
                Woken::Closed => return None,
                Woken::Received(received) => received,
                Woken::Gap => {
                    let head = self.hub.head();
                    self.resync(head).await;
                    continue;
                }
                Woken::Poll => {
                    self.poll_job().await;
                    continue;
                }
            };
            match received {
                Ok(event) => self.accept(&event),
                Err(RecvError::Lagged(_)) => self.catch_up().await,
                Err(RecvError::Closed) => return None,
            }
        }
    }
}

/// The next tick of a poll, or never without one.
async fn tick(poll: &mut Option<tokio::time::Interval>) {
    match poll {
        Some(interval) => {
            interval.tick().await;
        }
        None => std::future::pending().await,
    }
}

fn respond(feed: Feed, keep_alive: Duration) -> Response {
    let stream = futures_util::stream::unfold(feed, |mut feed| async move {
        feed.next()
            .await
            .map(|event| (Ok::<_, Infallible>(event), feed))
    });
    let mut response = Sse::new(stream)
        .keep_alive(KeepAlive::new().interval(keep_alive))
        .into_response();
    // Reverse proxies must pass events on as they come.
    response.headers_mut().insert(
        HeaderName::from_static("x-accel-buffering"),
        HeaderValue::from_static("no"),
    );
    response
}

/// `GET /v1/jobs/{id}/events`
pub async fn job_events(
    State(state): State<AppState>,
    id: JobId,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let id = id.into_string();
    let after = last_event_id(&headers)?;
    let permit = stream_permit(&state)?;
    let hub = state.dispatcher.events().clone();
    // Subscribe before reading the store: whatever happens after the read
    // is on the live feed.
    let Subscription {
        live,
        head,
        replay,
        state: seen,
        finished,
        closed,
        gaps,
    } = hub.subscribe(after, Some(&id));
    let row = state
        .store
        .get_job(&id)
        .await?
        .ok_or_else(|| ApiError::JobNotFound { id: id.clone() })?;
    let mut feed = Feed::new(
        hub,
        state.store.clone(),
        Some(Arc::from(id.as_str())),
        (live, closed, gaps),
        permit,
    )
    .polling();
    match (after, replay) {
        (None, _) => {
            // The hub's state is exactly as of `head`; the store's (a job
            // this process has not seen change) may be a moment newer.
            let snapshot = seen.unwrap_or_else(|| state_of(&row));
            let (done, total) = snapshot
                .progress
                .unwrap_or((row.progress_done, row.progress_total));
            feed.last_progress = Some((done, total));
            let progress = events::progress_data(&id, done, total);
            if snapshot.status.is_finished() {
                let data = events::status_data(&id, &snapshot, row.error.as_deref());
                feed.queue
                    .push_back(sse(EventType::Progress.name(), None, &progress));
                feed.queue
                    .push_back(sse(EventType::Final.name(), Some(head), &data));
                feed.ended = true;
            } else {
                let data = events::status_data(&id, &snapshot, None);
                feed.queue
                    .push_back(sse(status_type(snapshot.status), None, &data));
                feed.queue
                    .push_back(sse(EventType::Progress.name(), Some(head), &progress));
            }
        }
        (Some(_), Replay::Events(missed)) => {
            if missed.is_empty() && seen.is_none() && row.status.is_finished() {
                if finished {
                    // It saw the final event; tell EventSource to stop.
                    return Ok(StatusCode::NO_CONTENT.into_response());
                }
                // Finished, and its final event not (yet) published here.
                let data = events::status_data(&id, &state_of(&row), row.error.as_deref());
                feed.queue
                    .push_back(sse(EventType::Final.name(), None, &data));
                feed.ended = true;
            }
            for event in &missed {
                feed.accept(event);
            }
        }
        (Some(_), Replay::Gap) => feed.resync(head).await,
    }
    feed.cursor = feed.cursor.max(head);
    Ok(respond(feed, state.sse_keep_alive))
}

/// `GET /v1/events`
pub async fn all_events(
    State(state): State<AppState>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let after = last_event_id(&headers)?;
    let permit = stream_permit(&state)?;
    let hub = state.dispatcher.events().clone();
    let Subscription {
        live,
        head,
        replay,
        closed,
        gaps,
        ..
    } = hub.subscribe(after, None);
    let mut feed = Feed::new(hub, state.store.clone(), None, (live, closed, gaps), permit);
    match (after, replay) {
        // An id without data fires no event but sets the client's last
        // event id, so even a reconnect before the first event resumes.
        (None, _) => feed
            .queue
            .push_back(Event::default().id(head.to_string()).comment("live")),
        (Some(_), Replay::Events(missed)) => {
            for event in &missed {
                feed.accept(event);
            }
        }
        (Some(_), Replay::Gap) => feed.resync(head).await,
    }
    feed.cursor = feed.cursor.max(head);
    Ok(respond(feed, state.sse_keep_alive))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn last_event_ids_are_numbers() {
        let mut h = HeaderMap::new();
        assert_eq!(last_event_id(&h).expect("none"), None);
        h.insert(&LAST_EVENT_ID, HeaderValue::from_static(" 42 "));
        assert_eq!(last_event_id(&h).expect("some"), Some(42));
        h.insert(&LAST_EVENT_ID, HeaderValue::from_static(""));
        assert_eq!(last_event_id(&h).expect("empty"), None);
        h.insert(&LAST_EVENT_ID, HeaderValue::from_static("x1"));
        assert!(last_event_id(&h).is_err());
    }
}
