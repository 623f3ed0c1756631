-- The name of the token that submitted a job (the tokens file's NAME, or
-- token- and its digest's first hex digits), which may cancel or delete it
-- besides an admin. NULL for a job submitted to a server without tokens,
-- and for a job stored before this column.
ALTER TABLE jobs ADD COLUMN submitted_by TEXT;
