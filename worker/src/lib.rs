//! chaoslab-worker: the pure compute side of chaoslab.
//!
//! Everything here is deterministic CPU work with no I/O: models of nonlinear
//! mechanisms (`model`), the integrators that advance them (`integrate`), the
//! uniformity metric that scores a phase portrait (`metric`), and the studies
//! built from them (`simulate`, `study`). The server crate depends on this
//! one and never the other way round, so everything can be tested here
//! without HTTP or SQL.
//!
//! Inside, the modules are layered and no import runs back up: `lanes`
//! (arithmetic for one trajectory or several in SIMD lanes) at the bottom;
//! `integrate`, the solver layer, with the traits and the errors of the
//! systems it steps; `model`, which implements them; `metric` and
//! `control`, which need none of these; then `simulate` and `study` on top.

pub mod control;
pub mod integrate;
pub mod lanes;
pub mod metric;
pub mod model;
pub mod simulate;
pub mod study;
