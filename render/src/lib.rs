//! chaoslab-render: results as pictures and tables, the same for the HTTP
//! API and the command line.
//!
//! `plot` draws a result (a portrait, a sweep's map, a convergence curve)
//! as PNG or SVG with an embedded font, so nothing on the host is needed;
//! `export` writes a result's data as CSV. Both take the compute crate's
//! result types and return bytes: no I/O, no HTTP, no store, which is why
//! they are a crate of their own (plotters and the PNG encoder are built
//! and tested without the server).

pub mod export;
pub mod plot;
