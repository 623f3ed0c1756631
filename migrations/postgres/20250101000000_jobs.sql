-- Jobs, their results, and the checkpoints of running sweeps, as in
-- migrations/sqlite/ under the same number.
-- Forward-only: never edit a migration once applied; add a new one.
-- Times are microseconds since the Unix epoch (UTC) in BIGINT, as on
-- SQLite, so that keyset pagination and lease comparisons are plain integer
-- comparisons and both backends hand the server the same numbers. Text
-- keys use the "C" collation: byte order, as SQLite compares them, so the
-- keyset of a listing means the same on both.

CREATE TABLE jobs (
    id               TEXT COLLATE "C" NOT NULL PRIMARY KEY,
    kind             TEXT    NOT NULL CHECK (kind IN ('simulate', 'sweep', 'optimize', 'analyze')),
    status           TEXT    NOT NULL CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    -- the submitted JSON, byte for byte
    spec             TEXT    NOT NULL,
    -- SHA-256 of the spec's canonical JSON (sorted keys), hex
    spec_hash        TEXT    NOT NULL,
    idempotency_key  TEXT,
    progress_done    BIGINT  NOT NULL DEFAULT 0,
    progress_total   BIGINT  NOT NULL,
    -- claims that counted; also the fencing token of the running attempt
    attempts         BIGINT  NOT NULL DEFAULT 0,
    created_at       BIGINT  NOT NULL,
    started_at       BIGINT,
    finished_at      BIGINT,
    lease_expires_at BIGINT,
    heartbeat_at     BIGINT,
    -- RFC 9457 problem JSON of a failed job
    error            TEXT,
    wall_time_us     BIGINT,
    -- sweeps: points taken from the checkpoint / computed by the last attempt
    points_restored  BIGINT,
    points_computed  BIGINT
);

-- Listing newest first, per status, and the queue: the claim's
-- `ORDER BY created_at, id ... FOR UPDATE SKIP LOCKED` walks the partial
-- index of queued jobs only.
CREATE INDEX jobs_newest        ON jobs (created_at DESC, id DESC);
CREATE INDEX jobs_status_newest ON jobs (status, created_at DESC, id DESC);
CREATE INDEX jobs_queue         ON jobs (created_at, id) WHERE status = 'queued';
-- Reuse of identical specs and `?spec_hash=`.
CREATE INDEX jobs_spec_hash     ON jobs (spec_hash);
CREATE UNIQUE INDEX jobs_idempotency_key ON jobs (idempotency_key) WHERE idempotency_key IS NOT NULL;

CREATE TABLE results (
    job_id   TEXT COLLATE "C" NOT NULL PRIMARY KEY REFERENCES jobs (id) ON DELETE CASCADE,
    encoding TEXT    NOT NULL CHECK (encoding IN ('identity', 'gzip')),
    -- uncompressed size in bytes
    size     BIGINT  NOT NULL,
    -- SHA-256 of the uncompressed JSON, hex (the ETag)
    sha256   TEXT    NOT NULL,
    data     BYTEA   NOT NULL
);

CREATE TABLE sweep_points (
    job_id      TEXT COLLATE "C" NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    point_index BIGINT  NOT NULL,
    -- the attempt that computed the point
    attempt     BIGINT  NOT NULL,
    data        TEXT    NOT NULL,
    PRIMARY KEY (job_id, point_index)
);
