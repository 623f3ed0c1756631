//! chaoslab-server: the I/O side of chaoslab, behind the `chaoslab` binary.
//!
//! The HTTP interface (`api`) and the durable queue (`store`) never run a
//! computation: the `dispatch` module takes claimed jobs to a sized rayon
//! pool and writes their progress and results back, so a slow or failing
//! job can never stall a request, and a bad request can never touch a job.
//! `config` turns flags into checked settings, `listener` accepts and times
//! out connections, `serve` wires the pieces together and shuts them down
//! in order, and `cli` is the command line.
//! `events` carries every job's state changes to the live (SSE) streams,
//! and `dashboard` is the web page the binary serves at `/`; `relay` and
//! `instance` are how servers sharing one database learn of each other;
//! `worker` is `chaoslab worker`, the same dispatcher without the HTTP side.
//! Everything CPU-bound comes from chaoslab-worker, which knows nothing of
//! HTTP or SQL.

pub mod api;
pub mod auth;
pub mod budget;
pub mod cli;
pub mod conditional;
pub mod config;
pub mod dashboard;
pub mod error;
pub mod flags;
pub mod jobs;
#[cfg(test)]
mod layering;
pub mod listener;
pub mod serve;
pub mod worker;
