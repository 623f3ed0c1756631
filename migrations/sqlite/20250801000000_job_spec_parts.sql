-- A job's spec in a table of its own, cut into parts of at most a MiB
-- (at UTF-8 boundaries; part 0 first), written once when the job is
-- queued and read when its plan is made. As a column of `jobs` it was
-- part of the row that every claim, progress report and completion
-- rewrites (SQLite writes a row whole, its large values included), and
-- as one value it was copied whole by every statement that wrote or read
-- it (the bound parameter, SQLite's own copy, the record, the row read
-- back): a 60 MB analysis upload cost 4.1 times its size to queue and
-- 6.9 times over its life. In parts no copy is larger than a part.
-- Deleting a job deletes its spec (the foreign key).

CREATE TABLE job_spec_parts (
    job_id TEXT    NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    part   INTEGER NOT NULL,
    -- the submitted JSON, byte for byte once the parts are joined
    chunk  TEXT    NOT NULL,
    PRIMARY KEY (job_id, part)
);

INSERT INTO job_spec_parts (job_id, part, chunk) SELECT id, 0, spec FROM jobs;
ALTER TABLE jobs DROP COLUMN spec;
