//! Point files: one point per row, as lab software and spreadsheets write
//! them.
//!
//! Cells are separated by commas (a row containing a comma) or by
//! whitespace; an optional header row, blank lines and `#` comments are
//! skipped. [`parse_points`] works on the whole file in memory with the
//! standard library's float parser, which keeps 10^6 points well under a
//! second end to end, and its error names the 1-based line (and column)
//! of the first problem, quoting at most 40 characters of a bad cell.
//!
//! A first row is a header when none of its cells is a number; a first row
//! with some numbers and some text is reported as a bad cell instead of
//! being silently dropped as a header. It lives in the worker, beside the
//! metric it feeds, so that `chaoslab uniformity` and the fuzzer share it.

use super::uniformity::PointSet;

/// What is wrong with a point file. Lines and columns are 1-based.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PointFileError {
    #[error("line {line}: not UTF-8 text")]
    Encoding { line: usize },
    #[error("line {line}, column {column}: empty cell")]
    EmptyCell { line: usize, column: usize },
    #[error("line {line}, column {column}: `{cell}` is not a number")]
    NotANumber {
        line: usize,
        column: usize,
        cell: String,
    },
    #[error("line {line}, column {column}: `{cell}` is not a finite number")]
    NonFinite {
        line: usize,
        column: usize,
        cell: String,
    },
    #[error("line {line}: {found} columns, but line {first_line} has {expected}")]
    Ragged {
        line: usize,
        expected: usize,
        found: usize,
        first_line: usize,
    },
    #[error("no points: expected one point per row")]
    Empty,
}

/// The points of a point file (see the module docs for the format).
///
/// # Errors
/// The first bad line: a cell that is empty, not a number or not finite, a
/// row whose column count differs from the first row's (or the header's),
/// text that is not UTF-8, or no rows at all.
pub fn parse_points(bytes: &[u8]) -> Result<PointSet, PointFileError> {
    let text = std::str::from_utf8(bytes).map_err(|e| PointFileError::Encoding {
        line: 1 + bytes[..e.valid_up_to()]
            .iter()
            .filter(|&&b| b == b'\n')
            .count(),
    })?;
    let mut coords: Vec<f64> = Vec::new();
    // Columns per row, and the line that fixed them.
    let mut shape: Option<(usize, usize)> = None;
    for (index, raw) in text.split('\n').enumerate() {
        let line = index + 1;
        let row = raw.trim();
        if row.is_empty() || row.starts_with('#') {
            continue;
        }
        let first_row = shape.is_none();
        if first_row && is_header(row) {
            shape = Some((cells(row).count(), line));
            continue;
        }
        let before = coords.len();
        for (c, cell) in cells(row).enumerate() {
            coords.push(number(cell, line, c + 1)?);
        }
        let found = coords.len() - before;
        match shape {
            None => shape = Some((found, line)),
            Some((expected, first_line)) if found != expected => {
                return Err(PointFileError::Ragged {
                    line,
                    expected,
                    found,
                    first_line,
                });
            }
            Some(_) => {}
        }
    }
    let Some((dimension, _)) = shape else {
        return Err(PointFileError::Empty);
    };
    // A header alone is no points either (found by the point_file fuzzer).
    if coords.is_empty() {
        return Err(PointFileError::Empty);
    }
    // Rows are complete and every value is finite: this cannot fail.
    PointSet::new(dimension, coords).map_err(|_| PointFileError::Empty)
}

/// The cells of a row: comma separated if it has a comma, else whitespace.
fn cells(row: &str) -> impl Iterator<Item = &str> {
    let (commas, spaces) = if row.contains(',') {
        (Some(row.split(',').map(str::trim)), None)
    } else {
        (None, Some(row.split_ascii_whitespace()))
    };
    commas
        .into_iter()
        .flatten()
        .chain(spaces.into_iter().flatten())
}

/// A header names its columns: none of its cells is a number.
fn is_header(row: &str) -> bool {
    cells(row).all(|cell| cell.parse::<f64>().is_err())
}

fn number(cell: &str, line: usize, column: usize) -> Result<f64, PointFileError> {
    if cell.is_empty() {
        return Err(PointFileError::EmptyCell { line, column });
    }
    match cell.parse::<f64>() {
        Ok(x) if x.is_finite() => Ok(x),
        Ok(_) => Err(PointFileError::NonFinite {
            line,
            column,
            cell: cell.chars().take(40).collect(),
        }),
        Err(_) => Err(PointFileError::NotANumber {
            line,
            column,
            cell: cell.chars().take(40).collect(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<PointSet, PointFileError> {
        parse_points(text.as_bytes())
    }

    #[test]
    fn reads_csv_whitespace_headers_and_comments() {
        let csv = parse("x, y\n0.1, 0.2\r\n\n# a comment\n0.3,0.5\n").expect("valid");
        assert_eq!(
            (csv.dimension(), csv.coords()),
            (2, &[0.1, 0.2, 0.3, 0.5][..])
        );
        let spaced = parse("  1 2 3\n4\t5 6\n").expect("valid");
        assert_eq!((spaced.dimension(), spaced.len()), (3, 2));
        let single = parse("t\n1\n2\n3").expect("valid");
        assert_eq!(single.coords(), &[1.0, 2.0, 3.0]);
    }

    #[test]
    fn names_the_line_of_each_problem() {
        assert_eq!(
            parse("1,2\n3,abc\n"),
            Err(PointFileError::NotANumber {
                line: 2,
                column: 2,
                cell: "abc".into()
            })
        );
        assert_eq!(
            parse("x,y\n1,2\n\n3,4,5\n"),
            Err(PointFileError::Ragged {
                line: 4,
                expected: 2,
                found: 3,
                first_line: 1
            })
        );
        assert_eq!(
            parse("1 2\nnan 3\n"),
            Err(PointFileError::NonFinite {
                line: 2,
                column: 1,
                cell: "nan".into()
            })
        );
        assert_eq!(
            parse("1,,2\n"),
            Err(PointFileError::EmptyCell { line: 1, column: 2 })
        );
        assert_eq!(
            parse("1, two\n"),
            Err(PointFileError::NotANumber {
                line: 1,
                column: 2,
                cell: "two".into()
            }),
            "a half-numeric first row is an error, not a header"
        );
        assert_eq!(parse("# nothing\n\n"), Err(PointFileError::Empty));
        // Fuzzer regression: a header row with no data was an empty set.
        assert_eq!(parse("1e999 L1, two\n"), Err(PointFileError::Empty));
        assert_eq!(parse("x,y\n"), Err(PointFileError::Empty));
        assert_eq!(
            parse_points(b"1 2\n\xff\n"),
            Err(PointFileError::Encoding { line: 2 })
        );
    }
}
