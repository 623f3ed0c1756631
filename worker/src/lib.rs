//! chaoslab-worker: the pure compute side of chaoslab.
//!
//! Everything here is deterministic CPU work with no I/O: models of nonlinear
//! mechanisms (`model`), the integrators that advance them (`integrate`), the
//! uniformity metric that scores a phase portrait (`metric`), and the studies
//! built from them (`simulate`, `study`). The server crate depends on this
//! one and never the other way round, so everything can be tested here
//! without HTTP or SQL.

pub mod control;
pub mod integrate;
pub mod lanes;
pub mod metric;
pub mod model;
pub mod simulate;
pub mod study;
