//! Chaos indicators computed from point sets.

pub mod uniformity;
