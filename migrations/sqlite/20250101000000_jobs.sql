-- Jobs, their results, and the checkpoints of running sweeps.
-- Forward-only: never edit a migration once applied; add a new one.
-- Times are microseconds since the Unix epoch (UTC), so that keyset
-- pagination and lease comparisons are plain integer comparisons.
-- Every index is paid for on each write of the queue, so there are few:
-- jobs is clustered by id (WITHOUT ROWID), the Idempotency-Key index holds
-- only the jobs that have a key, and no index contains a column that
-- changes while a job runs except the status index the queue needs.

CREATE TABLE jobs (
    id               TEXT    NOT NULL PRIMARY KEY,
    kind             TEXT    NOT NULL CHECK (kind IN ('simulate', 'sweep', 'optimize', 'analyze')),
    status           TEXT    NOT NULL CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    -- the submitted JSON, byte for byte
    spec             TEXT    NOT NULL,
    -- SHA-256 of the spec's canonical JSON (sorted keys), hex
    spec_hash        TEXT    NOT NULL,
    idempotency_key  TEXT,
    progress_done    INTEGER NOT NULL DEFAULT 0,
    progress_total   INTEGER NOT NULL,
    -- claims that counted; also the fencing token of the running attempt
    attempts         INTEGER NOT NULL DEFAULT 0,
    created_at       INTEGER NOT NULL,
    started_at       INTEGER,
    finished_at      INTEGER,
    lease_expires_at INTEGER,
    heartbeat_at     INTEGER,
    -- RFC 9457 problem JSON of a failed job
    error            TEXT,
    wall_time_us     INTEGER,
    -- sweeps: points taken from the checkpoint / computed by the last attempt
    points_restored  INTEGER,
    points_computed  INTEGER
) STRICT, WITHOUT ROWID;

-- Listing newest first, and the queue (oldest queued first) per status.
CREATE INDEX jobs_newest        ON jobs (created_at DESC, id DESC);
CREATE INDEX jobs_status_newest ON jobs (status, created_at DESC, id DESC);
-- Reuse of identical specs and `?spec_hash=`.
CREATE INDEX jobs_spec_hash     ON jobs (spec_hash);
CREATE UNIQUE INDEX jobs_idempotency_key ON jobs (idempotency_key) WHERE idempotency_key IS NOT NULL;

CREATE TABLE results (
    job_id   TEXT    NOT NULL PRIMARY KEY REFERENCES jobs (id) ON DELETE CASCADE,
    encoding TEXT    NOT NULL CHECK (encoding IN ('identity', 'gzip')),
    -- uncompressed size in bytes
    size     INTEGER NOT NULL,
    -- SHA-256 of the uncompressed JSON, hex (the ETag)
    sha256   TEXT    NOT NULL,
    data     BLOB    NOT NULL
) STRICT;

CREATE TABLE sweep_points (
    job_id      TEXT    NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    point_index INTEGER NOT NULL,
    -- the attempt that computed the point
    attempt     INTEGER NOT NULL,
    data        TEXT    NOT NULL,
    PRIMARY KEY (job_id, point_index)
) STRICT, WITHOUT ROWID;
