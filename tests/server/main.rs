//! Black-box tests of `chaoslab serve`: every test starts the real binary
//! on port 0 with its own temporary database and talks HTTP to it.
//!
//! One test binary (zero-to-production's layout), so the binary is built
//! once and the tests share its start-up cost; `support` holds the harness.

mod bad_input;
mod cancel;
mod concurrency;
mod crash;
mod events;
mod hardening;
mod jobs;
mod openapi;
mod pictures;
mod support;
