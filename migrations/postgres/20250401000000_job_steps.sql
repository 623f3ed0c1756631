-- The integration steps a job's completed tasks took: `--max-job-steps`
-- bounds a job, not each of its shards, so every completion adds its
-- attempt's steps here and every claim hands the total to the attempt,
-- which starts its budget from it.
ALTER TABLE jobs ADD COLUMN steps_used BIGINT NOT NULL DEFAULT 0;
