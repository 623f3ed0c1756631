-- Jobs fan out into tasks, as in migrations/sqlite/ under the same number
-- (see there for the model). Claims walk the partial index of queued
-- tasks with FOR UPDATE SKIP LOCKED; the jobs' own lease, server and
-- claim-token columns are left unused from here on (the tasks carry
-- them), and the index of queued jobs goes.

CREATE TABLE tasks (
    job_id           TEXT COLLATE "C" NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    task             BIGINT  NOT NULL,
    stage            BIGINT  NOT NULL,
    rank             BIGINT  NOT NULL,
    kind             TEXT    NOT NULL CHECK (kind IN ('whole', 'units', 'finish')),
    first_unit       BIGINT  NOT NULL,
    unit_count       BIGINT  NOT NULL,
    status           TEXT    NOT NULL CHECK (status IN ('queued', 'running', 'done', 'cancelled')),
    attempts         BIGINT  NOT NULL DEFAULT 0,
    job_created_at   BIGINT  NOT NULL,
    started_at       BIGINT,
    finished_at      BIGINT,
    lease_expires_at BIGINT,
    heartbeat_at     BIGINT,
    server_id        TEXT COLLATE "C",
    worker           TEXT,
    claim_token      TEXT COLLATE "C",
    units_done       BIGINT  NOT NULL DEFAULT 0,
    units_restored   BIGINT,
    units_computed   BIGINT,
    wall_time_us     BIGINT,
    PRIMARY KEY (job_id, task)
);

CREATE INDEX tasks_queue   ON tasks (rank, job_created_at, job_id, task) WHERE status = 'queued';
CREATE INDEX tasks_running ON tasks (lease_expires_at) WHERE status = 'running';
CREATE INDEX tasks_claim_token ON tasks (claim_token) WHERE status = 'running';
DROP INDEX jobs_queue;

ALTER TABLE jobs ADD COLUMN stage BIGINT NOT NULL DEFAULT 0;
ALTER TABLE jobs ADD COLUMN stage_state TEXT;
ALTER TABLE jobs ADD COLUMN shards_total BIGINT NOT NULL DEFAULT 0;
ALTER TABLE jobs ADD COLUMN shards_done BIGINT NOT NULL DEFAULT 0;
ALTER TABLE jobs ADD COLUMN shard_workers TEXT;

INSERT INTO tasks (job_id, task, stage, rank, kind, first_unit, unit_count, status, attempts, job_created_at)
    SELECT id, 0, 0, 0, 'whole', 0, progress_total, 'queued', attempts, created_at
    FROM jobs WHERE status IN ('queued', 'running');
UPDATE jobs SET shards_total = 1 WHERE status IN ('queued', 'running');
UPDATE jobs SET status = 'queued', started_at = NULL, lease_expires_at = NULL, server_id = NULL
    WHERE status = 'running';

-- What each process is, for `GET /v1/workers`.
ALTER TABLE servers ADD COLUMN role TEXT NOT NULL DEFAULT 'serve';
ALTER TABLE servers ADD COLUMN name TEXT NOT NULL DEFAULT '';
ALTER TABLE servers ADD COLUMN host TEXT NOT NULL DEFAULT '';
ALTER TABLE servers ADD COLUMN pid BIGINT NOT NULL DEFAULT 0;
ALTER TABLE servers ADD COLUMN threads BIGINT NOT NULL DEFAULT 0;
ALTER TABLE servers ADD COLUMN units_done BIGINT NOT NULL DEFAULT 0;
