//! Any bytes as a point file: never a panic; what is accepted is a point
//! set of finite coordinates, and a refusal names a line of the file.
#![no_main]

use chaoslab_worker::metric::point_file::{PointFileError, parse_points};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    match parse_points(data) {
        Ok(points) => {
            assert!(points.dimension() >= 1 && !points.is_empty());
            assert!(points.coords().iter().all(|x| x.is_finite()));
            assert_eq!(points.coords().len(), points.len() * points.dimension());
        }
        Err(PointFileError::Empty) => {}
        Err(e) => {
            let line = match &e {
                PointFileError::Encoding { line }
                | PointFileError::EmptyCell { line, .. }
                | PointFileError::NotANumber { line, .. }
                | PointFileError::NonFinite { line, .. }
                | PointFileError::Ragged { line, .. } => *line,
                PointFileError::Empty => unreachable!(),
            };
            let lines = data.iter().filter(|&&b| b == b'\n').count() + 1;
            assert!(line >= 1 && line <= lines, "{e} in a file of {lines} lines");
            assert!(e.to_string().len() < 256, "the message echoes too much");
        }
    }
});
