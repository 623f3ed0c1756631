-- The limits the accepting server checked a job against (the worker
-- crate's `Limits` as JSON), so that every process that runs its shards
-- parses and budgets it under the same limits, whatever its own flags say.
-- NULL for a job stored before this column: its runner's own limits apply.
ALTER TABLE jobs ADD COLUMN limits TEXT;
