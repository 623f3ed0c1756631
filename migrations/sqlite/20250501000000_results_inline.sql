-- Nothing to change on SQLite: it keeps a row's values inline (overflow
-- pages past the page size) and never compresses them, which is what the
-- PostgreSQL migration of this number sets up there (results of up to
-- about 8 KB inline and uncompressed). The file keeps both backends'
-- migrations numbered alike.
SELECT 1;
