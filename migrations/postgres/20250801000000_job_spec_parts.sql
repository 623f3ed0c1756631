-- A job's spec in a table of its own, cut into parts of at most a MiB,
-- as in migrations/sqlite/ under the same number (see there for why):
-- the job rows stay small, and no statement binds or reads a spec whole.
-- A spec stored before this migration is one part, whatever its size.

CREATE TABLE job_spec_parts (
    job_id TEXT COLLATE "C" NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    part   BIGINT NOT NULL,
    -- the submitted JSON, byte for byte once the parts are joined
    chunk  TEXT   NOT NULL,
    PRIMARY KEY (job_id, part)
);

INSERT INTO job_spec_parts (job_id, part, chunk) SELECT id, 0, spec FROM jobs;
ALTER TABLE jobs DROP COLUMN spec;
