//! Black-box tests of `chaoslab serve`: every test starts the real binary
//! on port 0 with its own database and talks HTTP to it, once on SQLite
//! and once on PostgreSQL (`support::backends!`).
//!
//! One test binary (zero-to-production's layout), so the binary is built
//! once and the tests share its start-up cost; `support` holds the harness.

mod bad_input;
mod cancel;
mod citations;
mod clocks;
mod concurrency;
mod crash;
mod events;
mod hardening;
mod hostile;
mod jobs;
mod netns;
mod openapi;
mod outage;
mod pictures;
use chaoslab_test_postgres as postgres;
mod remote;
mod scopes;
mod servers;
mod shards;
mod support;
mod tls;
mod workers;
