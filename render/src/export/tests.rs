//! CSV export of real results, read back with the `csv` crate as a
//! spreadsheet would: headers name every column with its unit, there is a
//! row per sample, grid point, iteration or evaluation, and every number
//! reads back as the very `f64` of the result.

use super::*;
use crate::plot::fixtures::*;
use serde_json::Value;

/// The header and rows of a CSV document.
fn read(text: &str) -> (Vec<String>, Vec<Vec<String>>) {
    assert!(!text.contains("NaN") && !text.contains("inf"), "{text}");
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(true)
        .from_reader(text.as_bytes());
    let header = reader
        .headers()
        .expect("a header")
        .iter()
        .map(String::from)
        .collect();
    let rows = reader
        .records()
        .map(|r| r.expect("a record").iter().map(String::from).collect())
        .collect();
    (header, rows)
}

fn f64s(value: &Value) -> Vec<f64> {
    value
        .as_array()
        .expect("an array")
        .iter()
        .map(|v| v.as_f64().expect("a number"))
        .collect()
}

#[test]
fn a_simulation_exports_one_column_per_observable_with_its_unit() {
    let result = five_bar_simulate();
    let (header, rows) = read(&to_csv(result, None).expect("exports"));
    assert_eq!(
        header,
        ["t (s)", "x4_dm (dm)", "x4_dot (m/s)", "torque (N m)"]
    );
    assert_eq!(rows.len(), 500);
    for (column, series) in result["series"]
        .as_array()
        .expect("series")
        .iter()
        .enumerate()
    {
        let values = f64s(&series["values"]);
        for (row, value) in rows.iter().zip(values) {
            assert_eq!(row[column].parse::<f64>().expect("a number"), value);
        }
    }
    let (header, rows) = read(&to_csv(result, Some(CsvTable::Portrait)).expect("exports"));
    assert_eq!(header, ["x4_dm (dm)", "x4_dot (m/s)"]);
    assert_eq!(rows.len(), 500);
}

#[test]
fn a_sweep_grid_has_a_row_per_point_with_status_and_diagnostics() {
    let result = five_bar_sweep();
    let (header, rows) = read(&to_csv(result, None).expect("exports"));
    assert_eq!(
        header,
        [
            "omega_rpm (r/min)",
            "l3 (m)",
            "L",
            "points",
            "status",
            "error",
            "steps",
            "rejected_steps",
            "rhs_evaluations",
            "simulated (s)",
            "relative_energy_residual",
            "max_position_residual (m)",
        ]
    );
    assert_eq!(rows.len(), 6);
    let l = f64s(&result["L"]);
    for (i, row) in rows.iter().enumerate() {
        assert_eq!(row[2].parse::<f64>().expect("L"), l[i]);
        assert_eq!(row[4], "succeeded");
        assert_eq!(row[5], "");
        assert!(row[6].parse::<u64>().expect("steps") > 0);
        assert_eq!(
            row[10].parse::<f64>().expect("a residual"),
            result["points"][i]["diagnostics"]["energy"]["relative_residual"]
                .as_f64()
                .expect("a residual")
        );
    }
    assert_eq!(rows[5][..2], ["300", "0.151"]);

    let failed = with_failed_point(result, 4, "locks at \"t = 0.1 s\", theta2 = 1.57");
    let (_, rows) = read(&to_csv(&failed, Some(CsvTable::Grid)).expect("exports"));
    assert_eq!(rows.len(), 6);
    assert_eq!(
        rows[4][2..6],
        ["", "", "failed", "locks at \"t = 0.1 s\", theta2 = 1.57"]
    );
    assert!(rows[4][6..].iter().all(String::is_empty));
}

#[test]
fn a_sweeps_simulated_time_is_labelled_in_its_models_clock() {
    // Duffing's and Lorenz's time is dimensionless; it was once labelled
    // in seconds, as the five-bar's is.
    for (name, result, label) in [
        ("duffing", duffing_sweep_3d(), "simulated (1)"),
        ("five_bar", five_bar_sweep(), "simulated (s)"),
        ("logistic", logistic_sweep(), "iterations"),
    ] {
        let (header, rows) = read(&to_csv(result, Some(CsvTable::Grid)).expect("exports"));
        let times: Vec<&String> = header
            .iter()
            .filter(|h| h.starts_with("simulated") || *h == "iterations")
            .collect();
        assert_eq!(times, [label], "{name}: {header:?}");
        let column = header.iter().position(|h| h == label).expect("the column");
        let simulated = result["points"][0]["diagnostics"]["simulated"]
            .as_f64()
            .expect("a simulated time");
        assert_eq!(rows[0][column].parse::<f64>().expect("a number"), simulated);
    }
}

#[test]
fn a_map_sweep_counts_iterations_and_exports_its_bifurcation_values() {
    let result = logistic_sweep();
    let (header, rows) = read(&to_csv(result, None).expect("exports"));
    assert_eq!(
        header,
        [
            "r (1)",
            "L",
            "points",
            "status",
            "error",
            "steps",
            "rejected_steps",
            "rhs_evaluations",
            "iterations"
        ]
    );
    assert_eq!(rows.len(), 25);
    assert_eq!(rows[24][0], "4");
    let (header, rows) = read(&to_csv(result, Some(CsvTable::Bifurcation)).expect("exports"));
    assert_eq!(header, ["r (1)", "x (1)"]);
    assert_eq!(rows.len(), 25 * 40);
    let first = f64s(&result["points"][0]["bifurcation"]);
    assert_eq!(rows[0][1].parse::<f64>().expect("x"), first[0]);
    assert_eq!(rows[39][1].parse::<f64>().expect("x"), first[39]);
}

#[test]
fn a_swarm_exports_its_history_and_every_evaluation() {
    let result = five_bar_optimize();
    let (header, rows) = read(&to_csv(result, None).expect("exports"));
    assert_eq!(header, ["iteration", "best_L", "mean_L", "failed"]);
    assert_eq!(rows.len(), 2);
    assert_eq!(
        rows[1][1].parse::<f64>().expect("best"),
        result["history"][1]["best"].as_f64().expect("best")
    );
    let (header, rows) = read(&to_csv(result, Some(CsvTable::Evaluations)).expect("exports"));
    assert_eq!(
        header,
        [
            "iteration",
            "particle",
            "omega_rpm (r/min)",
            "l3 (m)",
            "L",
            "error"
        ]
    );
    assert_eq!(rows.len(), 8);
    assert_eq!(rows[7][..2], ["1", "3"]);
    let (header, rows) = read(&to_csv(result, Some(CsvTable::Portrait)).expect("exports"));
    assert_eq!(header, ["x4_dm (dm)", "x4_dot (m/s)"]);
    assert_eq!(
        rows.len(),
        result["best"]["portrait"]["points"]
            .as_array()
            .expect("points")
            .len()
    );
}

#[test]
fn an_analysis_exports_its_portrait_with_the_estimated_velocity() {
    let result = analyze_series();
    let (header, rows) = read(&to_csv(result, None).expect("exports"));
    assert_eq!(header, ["x (1)", "x_dot (1/s)"]);
    assert_eq!(rows.len(), 800);
    let velocity = f64s(&result["velocity"]["values"]);
    assert_eq!(rows[17][1].parse::<f64>().expect("velocity"), velocity[17]);
}

#[test]
fn tables_a_result_lacks_are_refused_with_the_ones_it_has() {
    assert_eq!(
        to_csv(five_bar_simulate(), Some(CsvTable::History)),
        Err(ExportError::TableNotAvailable {
            table: CsvTable::History,
            result: "simulate",
            available: vec![CsvTable::Series, CsvTable::Portrait],
        })
    );
    assert!(matches!(
        to_csv(five_bar_sweep(), Some(CsvTable::Bifurcation)),
        Err(ExportError::TableNotAvailable { .. })
    ));
    assert!(matches!(
        to_csv(analyze_points(), None),
        Err(ExportError::TableNotAvailable { ref available, .. }) if available.is_empty()
    ));
    assert_eq!(
        "pie".parse::<CsvTable>(),
        Err(ExportError::UnknownTable { name: "pie".into() })
    );
    assert_eq!("evaluations".parse::<CsvTable>(), Ok(CsvTable::Evaluations));
    assert_eq!(
        tables(logistic_sweep()).expect("tables"),
        [CsvTable::Grid, CsvTable::Bifurcation]
    );
    let mut broken = five_bar_sweep().clone();
    broken["L"].as_array_mut().expect("L").pop();
    assert!(matches!(
        to_csv(&broken, None),
        Err(ExportError::Malformed { ref pointer, .. }) if pointer == "/L"
    ));
}

#[test]
fn indicators_are_columns_beside_l() {
    let result = logistic_sweep_indicators();
    let (header, rows) = read(&to_csv(result, Some(CsvTable::Grid)).expect("exports"));
    assert_eq!(
        &header[..5],
        [
            "r (1)",
            "L",
            "lambda_1 (1/iteration)",
            "K",
            "permutation_entropy"
        ]
    );
    assert_eq!(rows.len(), 11);
    let grids = &result["indicators"];
    for (i, row) in rows.iter().enumerate() {
        assert_eq!(
            row[2].parse::<f64>().expect("lambda"),
            grids["lyapunov"][i][0].as_f64().expect("number")
        );
        assert_eq!(
            row[3].parse::<f64>().expect("K"),
            grids["zero_one"][i].as_f64().expect("number")
        );
        assert_eq!(
            row[4].parse::<f64>().expect("pe"),
            grids["permutation_entropy"][i].as_f64().expect("number")
        );
    }
    // Two exponents get two columns; a failed point leaves them empty.
    let failed = with_failed_point(duffing_sweep_indicators(), 2, "diverged");
    let (header, rows) = read(&to_csv(&failed, None).expect("exports"));
    assert_eq!(
        &header[..5],
        [
            "F (1)",
            "r (1)",
            "L",
            "lambda_1 (1/time unit)",
            "lambda_2 (1/time unit)"
        ]
    );
    assert_eq!((rows[2][3].as_str(), rows[2][4].as_str()), ("", ""));
    assert!(rows[1][3].parse::<f64>().is_ok());
    // A simulation's running estimates.
    let result = henon_simulate_lyapunov();
    assert!(
        tables(result)
            .expect("tables")
            .contains(&CsvTable::Convergence)
    );
    let (header, rows) = read(&to_csv(result, Some(CsvTable::Convergence)).expect("exports"));
    assert_eq!(
        header,
        ["n", "lambda_1 (1/iteration)", "lambda_2 (1/iteration)"]
    );
    let last = rows.last().expect("rows");
    let exponents = &result["indicators"]["lyapunov"]["exponents"];
    assert_eq!(
        last[1].parse::<f64>().expect("number"),
        exponents[0].as_f64().expect("l1")
    );
    // A swarm that optimised an indicator names it.
    let result = logistic_optimize_lyapunov();
    let (header, rows) = read(&to_csv(result, Some(CsvTable::Evaluations)).expect("exports"));
    assert_eq!(
        header,
        [
            "iteration",
            "particle",
            "r (1)",
            "L",
            "lyapunov (1/iteration)",
            "error"
        ]
    );
    assert_eq!(rows.len(), 12);
    let (header, _) = read(&to_csv(result, Some(CsvTable::History)).expect("exports"));
    assert_eq!(
        header,
        ["iteration", "best_lyapunov", "mean_lyapunov", "failed"]
    );
}
