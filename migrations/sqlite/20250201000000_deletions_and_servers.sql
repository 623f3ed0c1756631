-- The version a cache of finished jobs is checked against: every deletion
-- adds one (a finished job changes in no other way), so a server that
-- caches finished jobs knows with one indexed read whether any server
-- deleted one since it last looked.
-- SQLite keeps no table of live servers: a lock file beside the database
-- tells a server whether it is alone (see server/src/instance.rs); the
-- number is shared with PostgreSQL's migration that adds one.

CREATE TABLE counters (
    name  TEXT    NOT NULL PRIMARY KEY,
    value INTEGER NOT NULL
) STRICT, WITHOUT ROWID;

INSERT INTO counters (name, value) VALUES ('deletions', 0);
