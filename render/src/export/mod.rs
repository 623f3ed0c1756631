//! Results as CSV tables, for spreadsheets, R and pandas.
//!
//! A result holds several tables (a simulation's samples and its portrait,
//! a sweep's grid and its bifurcation values, a swarm's history and every
//! evaluation), so [`to_csv`] takes the [`CsvTable`] to write and defaults
//! to the one a researcher most likely wants for that kind of result. The
//! shapes are fixed by the result, not by options: one row per sample, grid
//! point, iteration or evaluation, a header naming each column with its
//! unit (`x4_dot (m/s)`, unit `1` for dimensionless), so a file read back
//! without chaoslab still says what its numbers are. Numbers are written
//! with Rust's shortest round-trip formatting (`{}`, `{:e}` for very small
//! or large magnitudes), so reading a value back gives the same `f64`; a
//! missing value (a failed point's L) is an empty field, never `NaN`. A
//! result with chaos indicators has them as columns too: a sweep's grid
//! gets `lambda_1 (1/s)`..., `K` and `permutation_entropy` beside `L`, a
//! simulation's running exponent estimates are the `convergence` table,
//! and a swarm that optimised an indicator names it in its columns. The
//! result is parsed with the same typed views as the plots
//! (`plot::view`), so both refuse a malformed result alike.

use crate::plot::view::{self, Grid as _, PointStatus, Portrait, ResultView};
use chaoslab_worker::simulate::Diagnostics;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::fmt::{self, Write as _};
use std::str::FromStr;

/// The tables a result can be exported as.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CsvTable {
    /// Simulate: one column per sampled observable, one row per sample.
    Series,
    /// Simulate and analyze: the portrait points L was computed on;
    /// optimize: the best point's portrait.
    Portrait,
    /// Sweep: one row per grid point with its parameters, L, status, error
    /// and key diagnostics.
    Grid,
    /// Sweep with bifurcation data: one row per sampled value.
    Bifurcation,
    /// Optimize: best and mean L per iteration.
    History,
    /// Optimize: every particle's evaluation.
    Evaluations,
    /// Simulate with Lyapunov exponents: their running estimates.
    Convergence,
}

impl CsvTable {
    pub const ALL: [CsvTable; 7] = [
        CsvTable::Series,
        CsvTable::Portrait,
        CsvTable::Grid,
        CsvTable::Bifurcation,
        CsvTable::History,
        CsvTable::Evaluations,
        CsvTable::Convergence,
    ];

    pub fn name(self) -> &'static str {
        match self {
            CsvTable::Series => "series",
            CsvTable::Portrait => "portrait",
            CsvTable::Grid => "grid",
            CsvTable::Bifurcation => "bifurcation",
            CsvTable::History => "history",
            CsvTable::Evaluations => "evaluations",
            CsvTable::Convergence => "convergence",
        }
    }
}

impl fmt::Display for CsvTable {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for CsvTable {
    type Err = ExportError;

    fn from_str(name: &str) -> Result<Self, ExportError> {
        CsvTable::ALL
            .into_iter()
            .find(|t| t.name() == name)
            .ok_or_else(|| ExportError::UnknownTable {
                name: name.to_string(),
            })
    }
}

/// The content type to serve CSV with.
pub const CONTENT_TYPE: &str = "text/csv; charset=utf-8";

/// Why a table could not be written. `UnknownTable` is a malformed request
/// (400), `TableNotAvailable` a request this result cannot answer (422),
/// `Malformed` our own fault (500).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ExportError {
    #[error(
        "unknown table `{name}`: one of series, portrait, grid, bifurcation, history, evaluations, convergence"
    )]
    UnknownTable { name: String },
    #[error("a {result} result has no {table} table; it has: {}", list(available))]
    TableNotAvailable {
        table: CsvTable,
        result: &'static str,
        available: Vec<CsvTable>,
    },
    #[error("malformed result at `{pointer}`: {message}")]
    Malformed { pointer: String, message: String },
}

impl From<view::Malformed> for ExportError {
    fn from(e: view::Malformed) -> Self {
        ExportError::Malformed {
            pointer: e.pointer,
            message: e.message,
        }
    }
}

fn list(tables: &[CsvTable]) -> String {
    if tables.is_empty() {
        return "none".to_string();
    }
    tables
        .iter()
        .map(|t| t.name())
        .collect::<Vec<_>>()
        .join(", ")
}

/// The tables a result has, its default first.
pub fn tables(result: &Value) -> Result<Vec<CsvTable>, ExportError> {
    Ok(tables_of(&view::parse(result)?))
}

fn tables_of(view: &ResultView) -> Vec<CsvTable> {
    match view {
        ResultView::Simulate(s) => {
            let mut tables = vec![CsvTable::Series, CsvTable::Portrait];
            let lyapunov = s.indicators.as_ref().and_then(|i| i.lyapunov.as_ref());
            if lyapunov.is_some_and(|l| l.convergence.is_some()) {
                tables.push(CsvTable::Convergence);
            }
            tables
        }
        ResultView::Sweep(s) if s.bifurcation.is_some() => {
            vec![CsvTable::Grid, CsvTable::Bifurcation]
        }
        ResultView::Sweep(_) => vec![CsvTable::Grid],
        ResultView::Optimize(_) => {
            vec![CsvTable::History, CsvTable::Evaluations, CsvTable::Portrait]
        }
        ResultView::Analyze(a) if a.portrait.is_some() => vec![CsvTable::Portrait],
        ResultView::Analyze(_) => Vec::new(),
    }
}

/// Writes one table of a result (`None`: the result's default table).
pub fn to_csv(result: &Value, table: Option<CsvTable>) -> Result<String, ExportError> {
    let view = view::parse(result)?;
    let available = tables_of(&view);
    let not_available = |table| ExportError::TableNotAvailable {
        table,
        result: view.kind().name(),
        available: available.clone(),
    };
    let table = match table.or(available.first().copied()) {
        Some(t) => t,
        // An analysis of bare points: nothing but its L, which is no table.
        None => return Err(not_available(CsvTable::Portrait)),
    };
    if !available.contains(&table) {
        return Err(not_available(table));
    }
    let mut csv = Csv::default();
    match (&view, table) {
        (ResultView::Simulate(s), CsvTable::Series) => {
            csv.header(s.series.iter().map(|s| column(&s.name, &s.unit)));
            let rows = s.series.first().map_or(0, |s| s.values.len());
            for i in 0..rows {
                csv.row(s.series.iter().map(|s| number(s.values[i])));
            }
        }
        (ResultView::Simulate(s), CsvTable::Portrait) => portrait(&mut csv, &s.portrait),
        (ResultView::Simulate(s), CsvTable::Convergence) => {
            let Some(l) = s.indicators.as_ref().and_then(|i| i.lyapunov.as_ref()) else {
                return Err(not_available(table));
            };
            let Some(c) = &l.convergence else {
                return Err(not_available(table));
            };
            // A map's iterate count has no unit to name.
            let clock = s.model.clock();
            let time = if clock.is_map() {
                clock.observable().to_string()
            } else {
                column(clock.observable(), clock.unit())
            };
            csv.header(
                std::iter::once(time).chain(
                    (1..=l.exponents.len()).map(|i| column(&format!("lambda_{i}"), &l.unit)),
                ),
            );
            for (t, e) in c.t.iter().zip(&c.exponents) {
                csv.row(std::iter::once(number(*t)).chain(e.iter().map(|v| number(*v))));
            }
        }
        (ResultView::Analyze(a), CsvTable::Portrait) => {
            if let Some(p) = &a.portrait {
                portrait(&mut csv, p);
            }
        }
        (ResultView::Optimize(o), CsvTable::Portrait) => portrait(&mut csv, &o.best.portrait),
        (ResultView::Sweep(s), CsvTable::Grid) => grid(&mut csv, s),
        (ResultView::Sweep(s), CsvTable::Bifurcation) => {
            let Some(b) = &s.bifurcation else {
                return Err(not_available(table));
            };
            csv.header(
                s.axes
                    .iter()
                    .map(|a| column(&a.param, &a.unit))
                    .chain([column(&b.observable, &b.unit)]),
            );
            for point in &s.points {
                for v in point.bifurcation.iter().flatten() {
                    csv.row(point.params.iter().chain([v]).map(|x| number(*x)));
                }
            }
        }
        (ResultView::Optimize(o), CsvTable::History) => {
            let name = view::objective_short(o.objective.as_ref());
            csv.header([
                "iteration".to_string(),
                format!("best_{name}"),
                format!("mean_{name}"),
                "failed".to_string(),
            ]);
            for g in &o.history {
                csv.row([
                    g.iteration.to_string(),
                    optional(g.best),
                    optional(g.mean),
                    g.failed.to_string(),
                ]);
            }
        }
        (ResultView::Optimize(o), CsvTable::Evaluations) => {
            let objective: Vec<String> = o
                .objective
                .iter()
                .map(|ob| column(ob.indicator.name(), &ob.unit))
                .collect();
            csv.header(
                ["iteration".to_string(), "particle".to_string()]
                    .into_iter()
                    .chain(o.parameters.iter().map(|b| column(&b.param, &b.unit)))
                    .chain(["L".to_string()])
                    .chain(objective.iter().cloned())
                    .chain(["error".to_string()]),
            );
            for e in &o.evaluations {
                csv.row(
                    [e.iteration.to_string(), e.particle.to_string()]
                        .into_iter()
                        .chain(e.params.iter().map(|p| number(*p)))
                        .chain([optional(e.l)])
                        .chain(objective.iter().map(|_| optional(e.value)))
                        .chain([e.error.clone().unwrap_or_default()]),
                );
            }
        }
        _ => return Err(not_available(table)),
    }
    Ok(csv.out)
}

fn portrait(csv: &mut Csv, p: &Portrait) {
    csv.header(p.axes.iter().zip(&p.units).map(|(a, u)| column(a, u)));
    for point in &p.points {
        csv.row(point.iter().map(|x| number(*x)));
    }
}

/// A diagnostic's cell: one field of a point's diagnostics, if it has it.
type Cell = fn(&Diagnostics) -> Option<String>;

/// Diagnostics worth a column: those every model has, then the five-bar's
/// energy and constraint checks when any point carries them.
fn grid(csv: &mut Csv, s: &view::Sweep) {
    let diagnostics = |p: &view::SweepPoint, cell: Cell| p.diagnostics.as_ref().and_then(cell);
    // The simulated time in the model's own clock: iterations of a map,
    // seconds of the five-bar, the dimensionless time of Duffing and Lorenz.
    let clock = s.model.clock();
    let simulated = if clock.is_map() {
        "iterations".to_string()
    } else {
        column("simulated", clock.unit())
    };
    let mut extra: Vec<(String, Cell)> = vec![
        ("steps".to_string(), |d| Some(d.stats.steps.to_string())),
        ("rejected_steps".to_string(), |d| {
            Some(d.stats.rejected_steps.to_string())
        }),
        ("rhs_evaluations".to_string(), |d| {
            Some(d.stats.rhs_evaluations.to_string())
        }),
        (simulated, |d| Some(number(d.simulated))),
    ];
    let optional_columns: [(String, Cell); 2] = [
        ("relative_energy_residual".to_string(), |d| {
            d.energy.map(|e| number(e.relative_residual))
        }),
        (column("max_position_residual", "m"), |d| {
            d.constraints.map(|c| number(c.max_position_residual_m))
        }),
    ];
    for (name, cell) in optional_columns {
        if s.points.iter().any(|p| diagnostics(p, cell).is_some()) {
            extra.push((name, cell));
        }
    }
    // The indicators, right after L: one column per exponent, then K and
    // permutation entropy.
    let grids = s.indicators.as_ref();
    let exponents = grids
        .and_then(|g| g.lyapunov.as_ref())
        .map_or(0, |l| l.iter().flatten().map(Vec::len).max().unwrap_or(0));
    let unit = s.exponent_unit();
    let has_k = grids.is_some_and(|g| g.zero_one.is_some());
    let has_pe = grids.is_some_and(|g| g.permutation_entropy.is_some());
    let indicator_columns: Vec<String> = (1..=exponents)
        .map(|i| column(&format!("lambda_{i}"), &unit))
        .chain(has_k.then(|| "K".to_string()))
        .chain(has_pe.then(|| "permutation_entropy".to_string()))
        .collect();
    csv.header(
        s.axes
            .iter()
            .map(|a| column(&a.param, &a.unit))
            .chain(["L".to_string()])
            .chain(indicator_columns)
            .chain(["points", "status", "error"].map(String::from))
            .chain(extra.iter().map(|(name, _)| name.clone())),
    );
    for (flat, p) in s.points.iter().enumerate() {
        let lambdas = grids
            .and_then(|g| g.lyapunov.as_ref())
            .and_then(|l| l[flat].as_ref());
        let indicators: Vec<String> = (0..exponents)
            .map(|i| optional(lambdas.and_then(|e| e.get(i).copied())))
            .chain(has_k.then(|| {
                optional(
                    grids
                        .and_then(|g| g.zero_one.as_ref())
                        .and_then(|k| k[flat]),
                )
            }))
            .chain(has_pe.then(|| {
                optional(
                    grids
                        .and_then(|g| g.permutation_entropy.as_ref())
                        .and_then(|v| v[flat]),
                )
            }))
            .collect();
        csv.row(
            p.params
                .iter()
                .map(|x| number(*x))
                .chain([optional(s.l[flat])])
                .chain(indicators)
                .chain([
                    p.uniformity
                        .as_ref()
                        .map_or(String::new(), |u| u.points.to_string()),
                    status_name(p.status).to_string(),
                    p.error.clone().unwrap_or_default(),
                ])
                .chain(
                    extra
                        .iter()
                        .map(|(_, cell)| diagnostics(p, *cell).unwrap_or_default()),
                ),
        );
    }
}

/// A point's status as the result spells it.
fn status_name(status: PointStatus) -> &'static str {
    match status {
        PointStatus::Succeeded => "succeeded",
        PointStatus::Failed => "failed",
    }
}

/// `name (unit)`: every column says what its numbers are.
fn column(name: &str, unit: &str) -> String {
    format!("{name} ({unit})")
}

/// The shortest text that reads back as the same `f64`.
fn number(x: f64) -> String {
    if !x.is_finite() {
        // JSON cannot hold these; a hand-edited result could only give null.
        return String::new();
    }
    let magnitude = x.abs();
    if x != 0.0 && !(1e-5..1e16).contains(&magnitude) {
        format!("{x:e}")
    } else {
        format!("{x}")
    }
}

fn optional(x: Option<f64>) -> String {
    x.map_or(String::new(), number)
}

/// A CSV document in RFC 4180 quoting, with `\n` line ends.
#[derive(Debug, Default)]
struct Csv {
    out: String,
}

impl Csv {
    fn header(&mut self, fields: impl IntoIterator<Item = String>) {
        self.row(fields);
    }

    fn row(&mut self, fields: impl IntoIterator<Item = String>) {
        for (i, field) in fields.into_iter().enumerate() {
            if i > 0 {
                self.out.push(',');
            }
            if field.contains([',', '"', '\n', '\r']) {
                let _ = write!(self.out, "\"{}\"", field.replace('"', "\"\""));
            } else {
                self.out.push_str(&field);
            }
        }
        self.out.push('\n');
    }
}

#[cfg(test)]
mod tests;

#[cfg(test)]
mod format_tests {
    use super::*;

    #[test]
    fn numbers_read_back_exactly_and_stay_short() {
        for x in [
            0.0,
            -0.0,
            1.0,
            0.1,
            1.0 / 3.0,
            2.903_592_386_980_520_4e-6,
            6.2e-9,
            252_109.306_154_020_48,
            1e300,
            -4.972_675_356_423_856,
            f64::MIN_POSITIVE,
        ] {
            let text = number(x);
            assert_eq!(text.parse::<f64>().expect("parses"), x, "{text}");
            assert!(text.len() <= 24, "{text}");
        }
        assert_eq!(number(0.5), "0.5");
        assert_eq!(number(6.2e-9), "6.2e-9");
        assert_eq!(number(f64::NAN), "");
    }

    #[test]
    fn fields_with_separators_are_quoted() {
        let mut csv = Csv::default();
        csv.row(["plain", "a,b", "say \"no\"", "two\nlines"].map(String::from));
        assert_eq!(csv.out, "plain,\"a,b\",\"say \"\"no\"\"\",\"two\nlines\"\n");
    }
}
