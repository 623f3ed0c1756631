-- Jobs fan out into tasks: the unit that a worker (an embedded one of
-- `chaoslab serve`, or `chaoslab worker` on another machine) claims,
-- leases, heartbeats, checkpoints and completes. A simulation or an
-- analysis is one `whole` task; a sweep is `units` tasks over ranges of
-- its points; a swarm is one stage of `units` tasks per generation (its
-- evaluations) and a `finish` task. The task that completes a stage
-- gathers it in the same transaction: the job's result, or the next
-- stage's tasks and state.
--
-- Every write of a task's attempt is fenced as the job's were: matched on
-- (job_id, task), its attempt number, status = 'running' and an unexpired
-- lease. Claims go by (rank, job_created_at): rank is the task's position
-- within its stage, so the first shard of a new job goes before the
-- second shard of an older one, and shards of concurrent jobs interleave.
-- Finished points of every task are in sweep_points (its name predates
-- the swarm's evaluations, which are kept there too), one row per unit.
--
-- The jobs' own lease columns are left unused from here on; the job row
-- keeps its status, progress (the sum of its tasks') and attempts (the
-- highest of its tasks').

CREATE TABLE tasks (
    job_id           TEXT    NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    -- 0, 1, ... within the job, over all its stages
    task             INTEGER NOT NULL,
    stage            INTEGER NOT NULL,
    rank             INTEGER NOT NULL,
    kind             TEXT    NOT NULL CHECK (kind IN ('whole', 'units', 'finish')),
    first_unit       INTEGER NOT NULL,
    unit_count       INTEGER NOT NULL,
    status           TEXT    NOT NULL CHECK (status IN ('queued', 'running', 'done', 'cancelled')),
    attempts         INTEGER NOT NULL DEFAULT 0,
    job_created_at   INTEGER NOT NULL,
    started_at       INTEGER,
    finished_at      INTEGER,
    lease_expires_at INTEGER,
    heartbeat_at     INTEGER,
    -- the process (servers.id) holding it, and the worker's name
    server_id        TEXT,
    worker           TEXT,
    claim_token      TEXT,
    -- progress in the job's units; restored / computed by the last attempt
    units_done       INTEGER NOT NULL DEFAULT 0,
    units_restored   INTEGER,
    units_computed   INTEGER,
    wall_time_us     INTEGER,
    PRIMARY KEY (job_id, task)
) STRICT, WITHOUT ROWID;

CREATE INDEX tasks_queue   ON tasks (rank, job_created_at, job_id, task) WHERE status = 'queued';
CREATE INDEX tasks_running ON tasks (lease_expires_at) WHERE status = 'running';

ALTER TABLE jobs ADD COLUMN stage INTEGER NOT NULL DEFAULT 0;
-- the state the current stage started from (a swarm's, JSON)
ALTER TABLE jobs ADD COLUMN stage_state TEXT;
ALTER TABLE jobs ADD COLUMN shards_total INTEGER NOT NULL DEFAULT 0;
ALTER TABLE jobs ADD COLUMN shards_done INTEGER NOT NULL DEFAULT 0;
-- shards completed per worker name (JSON object)
ALTER TABLE jobs ADD COLUMN shard_workers TEXT;

-- Jobs queued or left running under the job-at-a-time queue: one whole
-- task each, queued (a running one's server is gone by now).
INSERT INTO tasks (job_id, task, stage, rank, kind, first_unit, unit_count, status, attempts, job_created_at)
    SELECT id, 0, 0, 0, 'whole', 0, progress_total, 'queued', attempts, created_at
    FROM jobs WHERE status IN ('queued', 'running');
UPDATE jobs SET shards_total = 1 WHERE status IN ('queued', 'running');
UPDATE jobs SET status = 'queued', started_at = NULL, lease_expires_at = NULL WHERE status = 'running';

-- The processes that use this database and what they run, for
-- `GET /v1/workers`. On SQLite liveness for recovery stays the lock file
-- beside the database (server/src/instance.rs); a row here expires with
-- its heartbeats. PostgreSQL's `servers` table gets the same columns.
CREATE TABLE servers (
    id           TEXT    NOT NULL PRIMARY KEY,
    started_at   INTEGER NOT NULL,
    heartbeat_at INTEGER NOT NULL,
    expires_at   INTEGER NOT NULL,
    -- 'serve' or 'worker'
    role         TEXT    NOT NULL,
    name         TEXT    NOT NULL,
    host         TEXT    NOT NULL,
    pid          INTEGER NOT NULL,
    -- compute threads (0: an API node)
    threads      INTEGER NOT NULL,
    -- units this process has completed
    units_done   INTEGER NOT NULL DEFAULT 0
) STRICT, WITHOUT ROWID;
