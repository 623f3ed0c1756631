-- Results of up to about 8 KB stay inline in their row, uncompressed.
-- The server gzips results above 64 KiB itself (store/result.rs); below
-- that PostgreSQL's default sends any row over 2 KB through TOAST, which
-- pglz-compresses it first: for the small results that most jobs have (a
-- tiny simulation's JSON is 2.7 KB) that compression was about 6% of the
-- database's CPU per job, for a row read back whole by its key anyway.
-- Larger results are compressed and moved out of line as before.
ALTER TABLE results SET (toast_tuple_target = 8160);
