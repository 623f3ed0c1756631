//! `chaoslab uniformity FILE`: the uniformity L of a point file.
//!
//! The file format and its reader, [`parse_points`], live in the worker
//! (`metric::point_file`), where the fuzzer can reach them without the
//! server; this module reads the file, calls them and prints L, and an
//! error names the 1-based line of the file, so a bad file costs the user
//! one precise line on stderr.

use std::io::{Read, Write};
use std::path::PathBuf;

pub use chaoslab_worker::metric::point_file::{PointFileError, parse_points};
use chaoslab_worker::metric::uniformity::{
    AxisScale, MetricError, Resolution, UniformityOptions, uniformity,
};

/// Arguments of `chaoslab uniformity`.
#[derive(Debug, Clone, clap::Args)]
pub struct UniformityArgs {
    /// The point file: CSV or whitespace separated, one point per row, an
    /// optional header row; `-` reads standard input.
    pub file: PathBuf,
    /// The units L is computed in: the points' own (`raw`, as the paper) or
    /// each axis scaled to the unit interval (`unit`, unit-free).
    #[arg(long, value_enum, default_value_t = Scale::Raw)]
    pub scale: Scale,
    /// Absolute resolution, in the points' units: points closer than its
    /// norm over the axes are the same point.
    #[arg(long, value_name = "ABS", conflicts_with = "relative_resolution")]
    pub resolution: Option<f64>,
    /// Resolution as a fraction of each axis's largest |coordinate|
    /// [default: 1e-9].
    #[arg(long, value_name = "F")]
    pub relative_resolution: Option<f64>,
}

/// `--scale`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Scale {
    Raw,
    Unit,
}

impl From<Scale> for AxisScale {
    fn from(scale: Scale) -> Self {
        match scale {
            Scale::Raw => Self::Raw,
            Scale::Unit => Self::Unit,
        }
    }
}

impl UniformityArgs {
    fn options(&self) -> UniformityOptions {
        let resolution = match (self.resolution, self.relative_resolution) {
            (Some(absolute), _) => Resolution::Absolute(absolute),
            (None, Some(relative)) => Resolution::Relative(relative),
            (None, None) => Resolution::default(),
        };
        UniformityOptions {
            scale: self.scale.into(),
            resolution,
        }
    }
}

/// Why `chaoslab uniformity` failed.
#[derive(Debug, thiserror::Error)]
pub enum UniformityError {
    #[error("cannot read {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Parse {
        path: String,
        source: PointFileError,
    },
    #[error("{path}: {source}")]
    Metric { path: String, source: MetricError },
    #[error("cannot write the result: {0}")]
    Write(std::io::Error),
}

impl UniformityError {
    /// 2 for bad input, 1 when the result cannot be written.
    pub fn exit_code(&self) -> u8 {
        match self {
            Self::Read { .. } | Self::Parse { .. } | Self::Metric { .. } => 2,
            Self::Write(_) => 1,
        }
    }
}

/// Reads the file, computes L and writes its JSON and a newline to `out`.
///
/// # Errors
/// The first problem found, naming the file and, for format errors, the
/// line.
pub fn run(args: &UniformityArgs, out: &mut impl Write) -> Result<(), UniformityError> {
    let path = args.file.display().to_string();
    let mut bytes = Vec::new();
    let read = if path == "-" {
        std::io::stdin().read_to_end(&mut bytes).map(|_| ())
    } else {
        std::fs::read(&args.file).map(|b| bytes = b)
    };
    let path = if path == "-" {
        "<stdin>".to_owned()
    } else {
        path
    };
    read.map_err(|source| UniformityError::Read {
        path: path.clone(),
        source,
    })?;
    let points = parse_points(&bytes).map_err(|source| UniformityError::Parse {
        path: path.clone(),
        source,
    })?;
    let result = uniformity(&points, &args.options())
        .map_err(|source| UniformityError::Metric { path, source })?;
    serde_json::to_writer(&mut *out, &result).map_err(|e| UniformityError::Write(e.into()))?;
    out.write_all(b"\n").map_err(UniformityError::Write)?;
    out.flush().map_err(UniformityError::Write)
}
