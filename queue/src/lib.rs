//! chaoslab-queue: the durable job queue every process that runs jobs
//! shares, with no HTTP in it.
//!
//! `store` is the only place SQL lives (SQLite, the embedded default, and
//! PostgreSQL, which a fleet shares); `dispatch` claims the tasks of stored
//! jobs, runs them on sized rayon pools through the compute crate, and
//! writes their progress and outcomes back under each attempt's fence and
//! lease; `events` is the hub of every job's state changes, `relay` carries
//! them (and cancellations and wake-ups) between the processes of one
//! database, and `instance` is each process's row and liveness lock there;
//! `lifecycle` is the one order in which a process that runs jobs starts
//! and stops them all.
//! `problem` is the RFC 9457 document stored with a failed job, which the
//! HTTP server renders as it is.
//!
//! The crate is its own so that the compiler keeps the HTTP stack out of it
//! (its manifest has no axum, hyper or tower): `chaoslab serve` and
//! `chaoslab worker` both run it, and a worker needs none of the API.

pub mod digest;
pub mod dispatch;
pub mod events;
pub mod instance;
pub mod lifecycle;
pub mod problem;
pub mod relay;
pub mod store;
