-- The tasks of finished jobs are deleted once their job has been
-- finished for --task-history-seconds (the job row keeps its shard
-- counts and who ran them; the result and the checkpoints are their own
-- tables): a job's tasks are only needed while it runs, and for a while
-- after to tell what happened. This index holds the finished tasks only
-- (done or cancelled, of running jobs too), so the periodic sweep that
-- finds them reads the recent ones, not the whole history.
CREATE INDEX tasks_finished ON tasks (job_id) WHERE status IN ('done', 'cancelled');
