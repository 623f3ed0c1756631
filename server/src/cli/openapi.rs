//! `chaoslab openapi`: the OpenAPI document the server serves, on stdout.
//!
//! The committed `openapi/openapi.json` is this command's output
//! (`chaoslab openapi > openapi/openapi.json`), so regenerating it after a
//! change to a spec, result or route needs no running server.

use crate::api::openapi;
use std::io::Write;

/// `chaoslab openapi` takes no arguments.
#[derive(Debug, clap::Args)]
pub struct OpenApiArgs {}

/// Why the document could not be written.
#[derive(Debug, thiserror::Error)]
pub enum OpenApiError {
    #[error("cannot generate the document: {0}")]
    Generate(#[from] openapi::DocumentError),
    #[error("cannot write the document: {0}")]
    Write(#[from] std::io::Error),
}

impl OpenApiError {
    /// Exit status: 1, for a fault of the program or of its output.
    pub fn exit_code(&self) -> u8 {
        1
    }
}

/// Writes the document to `out`.
///
/// # Errors
/// [`OpenApiError`] when it cannot be generated or written.
pub fn run(_: &OpenApiArgs, out: &mut impl Write) -> Result<(), OpenApiError> {
    out.write_all(openapi::text()?.as_bytes())?;
    out.flush()?;
    Ok(())
}
