//! The values that cross the store's boundary on behalf of running
//! attempts: a claimed task, the reference that fences every write of its
//! attempt, the progress and units it records, what it hands in when it
//! finishes, and what the store answers (a completion, the leases the
//! reaper found expired). Kept apart from the `Store` handle so that the
//! handle's file holds its operations and the dispatcher's types read in
//! one place.

use super::{NewTask, StoredResult};
use chaoslab_worker::study::JobKind;

/// A claimed task with what it needs from its job, ready to run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Claimed {
    pub job_id: String,
    /// The job's kind (`sweep`, ...).
    pub kind: JobKind,
    /// The spec as submitted; `None` when the claim named the job among
    /// those whose plan the claimer has already ([`super::TaskClaimParams::known_jobs`]).
    /// Shared by the tasks of one job in one claim: a 60 MB spec is read
    /// once and never copied.
    pub spec: Option<std::sync::Arc<String>>,
    /// The limits the accepting server checked the spec against (JSON);
    /// `None` for a job stored before they were kept.
    pub limits: Option<String>,
    pub task: i64,
    pub stage: i64,
    /// `whole`, `units` or `finish`.
    pub task_kind: String,
    pub first: i64,
    pub count: i64,
    /// The task's attempt number: the fencing token of every write that
    /// follows.
    pub attempt: i64,
    /// The job's total units of work.
    pub progress_total: i64,
    /// The state the job's current stage started from.
    pub state: Option<String>,
    /// The job's attempts (its tasks' highest) after this claim.
    pub job_attempts: i64,
    /// Whether this claim started the job (or raised its attempts), so a
    /// `started` event is due.
    pub job_started: bool,
    /// Steps the job's completed tasks took (the job's `--max-job-steps`
    /// budget is shared by all its tasks, wherever they run).
    pub steps_used: i64,
}

impl Claimed {
    pub fn task_ref(&self) -> TaskRef<'_> {
        TaskRef {
            job_id: &self.job_id,
            task: self.task,
            attempt: self.attempt,
        }
    }
}

/// An attempt of a task: the key of every fenced write.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct TaskRef<'a> {
    pub job_id: &'a str,
    pub task: i64,
    pub attempt: i64,
}

/// A task as stored.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TaskRow {
    pub job_id: String,
    pub task: i64,
    pub stage: i64,
    pub kind: String,
    pub first_unit: i64,
    pub unit_count: i64,
    pub status: String,
    pub attempts: i64,
    pub worker: Option<String>,
    pub server_id: Option<String>,
    pub units_done: i64,
    pub units_restored: Option<i64>,
    pub units_computed: Option<i64>,
}

/// What releasing a failed attempt did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Release {
    /// The task is queued again; `job_queued`: and the job too, as no other
    /// task of it runs.
    Requeued { job_queued: bool },
    /// It had used up its attempts: the job failed.
    Failed,
    /// The attempt no longer held the task.
    Stale,
}

/// Progress of one attempt of a task, in the job's units.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ProgressUpdate<'a> {
    pub task: TaskRef<'a>,
    pub done: i64,
}

/// A finished unit (a sweep point, a swarm evaluation) of one attempt.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PointRecord<'a> {
    pub task: TaskRef<'a>,
    pub index: i64,
    /// The unit's JSON.
    pub data: &'a str,
}

/// A job's progress as a write left it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JobProgress {
    pub job_id: String,
    /// The job's attempts (its tasks' highest).
    pub attempts: i64,
    pub done: i64,
    pub total: i64,
}

/// How an attempt of a task ends well: one value from the attempt that
/// computed it, through the progress writer when it carries the job's
/// result, to the store.
#[derive(Debug, Clone, Default)]
pub struct TaskDone {
    /// Units this attempt computed (index, JSON), written again with the
    /// completion (a checkpoint write may still be in flight): the stage
    /// gathered in the same transaction sees every unit.
    pub units: Vec<(i64, std::sync::Arc<str>)>,
    pub units_restored: Option<i64>,
    pub units_computed: Option<i64>,
    pub wall_time_us: i64,
    /// Integration steps this attempt took, added to its job's total.
    pub steps: i64,
    /// A task that produced the job's result itself (a whole job, a
    /// swarm's finish): the job succeeds with it.
    pub result: Option<StoredResult>,
    /// The worker's name, counted among the job's shard workers.
    pub worker: std::sync::Arc<str>,
}

impl TaskDone {
    /// The units as the rows of `task`.
    pub fn records<'a>(&'a self, task: TaskRef<'a>) -> Vec<PointRecord<'a>> {
        self.units
            .iter()
            .map(|(index, data)| PointRecord {
                task,
                index: *index,
                data,
            })
            .collect()
    }
}

/// What the attempt completing a stage's last task is given to gather.
#[derive(Debug, Clone)]
pub struct StageInput {
    pub stage: i64,
    /// Steps the job's completed tasks took, this one's included.
    pub steps_used: i64,
    pub state: Option<String>,
    /// The stage's units, by index.
    pub units: Vec<(i64, String)>,
}

/// What a gathered stage comes to.
#[derive(Debug, Clone)]
pub enum StageOutcome {
    /// The job's result.
    Succeeded(StoredResult),
    /// The next stage: its state and tasks.
    Next { state: String, tasks: Vec<NewTask> },
    /// The job fails with this problem (JSON).
    Failed(String),
}

/// What completing a task did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Completion {
    /// The attempt no longer held the task: nothing was written.
    Fenced,
    /// Recorded; other tasks of the stage are still to finish. With the
    /// job's progress after it when known (a completion moves it as the
    /// progress writer does, and may be the only write that does: a
    /// shard whose units all finish at once), for the event hub.
    Recorded {
        progress: Option<JobProgress>,
    },
    /// The stage was gathered into the next one, of this many tasks.
    NextStage {
        tasks: usize,
    },
    Succeeded,
    /// The gathered stage failed the job with this problem.
    Failed(String),
}

/// Expired leases handled by [`super::Store::requeue_expired`].
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Expired {
    /// Tasks back in the queue, (job, task).
    pub requeued_tasks: Vec<(String, i64)>,
    /// Jobs back in the queue (no task of them runs any more).
    pub requeued: Vec<String>,
    /// Jobs failed: a task of theirs had used up its attempts.
    pub failed: Vec<String>,
}
