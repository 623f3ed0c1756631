//! Chaos indicators computed from point sets.

pub mod point_file;
pub mod uniformity;
