-- The deletion counter (as on SQLite) and the database's own view of the
-- servers that share it.
--
-- Every server has a row here while it runs: it renews `expires_at` on
-- every heartbeat, and it holds a session-level advisory lock
-- (pg_advisory_lock(1667787874, lock_key)) on a connection of its own,
-- which PostgreSQL drops the moment that connection dies with the process.
-- A server is dead when its row expired, or when its lock is gone though
-- it was taken since the database last started (`locked_at` later than
-- pg_postmaster_start_time(): a restart of PostgreSQL drops every lock and
-- must not make every server look dead). The jobs it was running carry its
-- id in `server_id` and go back to the queue at once, without waiting for
-- their leases.

CREATE TABLE counters (
    name  TEXT   NOT NULL PRIMARY KEY,
    value BIGINT NOT NULL
);

INSERT INTO counters (name, value) VALUES ('deletions', 0);

CREATE TABLE servers (
    id           TEXT COLLATE "C" NOT NULL PRIMARY KEY,
    lock_key     SERIAL NOT NULL UNIQUE,
    started_at   BIGINT NOT NULL,
    heartbeat_at BIGINT NOT NULL,
    expires_at   BIGINT NOT NULL,
    -- when this server last took its advisory lock, by the database's clock
    locked_at    TIMESTAMPTZ
);

ALTER TABLE jobs ADD COLUMN server_id TEXT COLLATE "C";

-- A random token per claim, so that a claim whose answer was lost with
-- its connection (the database restarted at the commit) is found again
-- and run, instead of sitting claimed by nobody until its lease runs out.
ALTER TABLE jobs ADD COLUMN claim_token TEXT COLLATE "C";
