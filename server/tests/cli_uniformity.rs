//! `chaoslab uniformity`, black-box: the real binary on temporary point
//! files, good and bad. A bad file must cost exactly one line on stderr
//! naming the line at fault, and exit status 2.

use std::io::Write;
use std::process::{Command, Output, Stdio};

fn chaoslab(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_chaoslab"))
        .arg("uniformity")
        .args(args)
        .output()
        .expect("the binary starts")
}

fn file_with(text: &str) -> tempfile::NamedTempFile {
    let mut file = tempfile::NamedTempFile::new().expect("a temporary file");
    file.write_all(text.as_bytes()).expect("written");
    file
}

fn run_on(text: &str, extra: &[&str]) -> Output {
    let file = file_with(text);
    let path = file.path().to_str().expect("a UTF-8 temporary path");
    let mut args = vec![path];
    args.extend_from_slice(extra);
    chaoslab(&args)
}

/// The JSON on stdout of a successful run.
fn success(output: &Output) -> serde_json::Value {
    assert!(
        output.status.success(),
        "status {:?}, stderr: {}",
        output.status,
        String::from_utf8_lossy(&output.stderr)
    );
    serde_json::from_slice(&output.stdout).expect("JSON on stdout")
}

/// The single stderr line of a run rejected as bad input.
fn rejection(output: &Output) -> String {
    assert_eq!(output.status.code(), Some(2), "bad input exits with 2");
    assert!(output.stdout.is_empty(), "no result on stdout");
    let stderr = String::from_utf8(output.stderr.clone()).expect("UTF-8 stderr");
    assert_eq!(stderr.lines().count(), 1, "one line on stderr: {stderr:?}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    stderr
}

/// A 3 x 3 lattice, spacing 0.5: L = (3/2)^2 exactly.
const LATTICE: &str = "0,0\n0.5,0\n1,0\n0,0.5\n0.5,0.5\n1,0.5\n0,1\n0.5,1\n1,1\n";

fn l_of(json: &serde_json::Value) -> f64 {
    json["L"].as_f64().expect("L is a number")
}

#[test]
fn good_csv_file() {
    let json = success(&run_on(LATTICE, &[]));
    assert!((l_of(&json) - 2.25).abs() < 1e-12, "{json}");
    assert_eq!(json["points"], 9);
    assert_eq!(json["dimension"], 2);
    assert_eq!(json["box_volume"], 1.0);
    assert_eq!(json["degenerate"], false);
    assert_eq!(json["scale"], "raw");
}

#[test]
fn header_comments_and_blank_lines_are_skipped() {
    let text = format!("# lattice\nx,y\n\n{LATTICE}\n# end\n");
    let json = success(&run_on(&text, &[]));
    assert_eq!(json["points"], 9);
    assert!((l_of(&json) - 2.25).abs() < 1e-12);
}

#[test]
fn whitespace_separated_file() {
    let text = "x y\n0 0\n2\t0\n0   2\n2 2\n";
    let json = success(&run_on(text, &[]));
    assert_eq!(json["points"], 4);
    // M = 2 everywhere, box 2 x 2: L = 4 * 4 / 4.
    assert!((l_of(&json) - 4.0).abs() < 1e-12);
}

#[test]
fn unit_scale_removes_the_units() {
    // The lattice stretched to 1000 x 1 units: raw L changes, unit L not.
    let stretched: String = LATTICE
        .lines()
        .map(|row| {
            let (x, y) = row.split_once(',').expect("two cells");
            format!("{},{y}\n", 1000.0 * x.parse::<f64>().expect("a number"))
        })
        .collect();
    let unit = success(&run_on(&stretched, &["--scale", "unit"]));
    assert!((l_of(&unit) - 2.25).abs() < 1e-12, "{unit}");
    assert_eq!(unit["scale"], "unit");
    assert_eq!(unit["box_volume"], 1000.0);
    let raw = success(&run_on(&stretched, &["--scale", "raw"]));
    assert!((l_of(&raw) - 2.25).abs() > 0.1);
}

#[test]
fn resolution_flags_merge_close_points() {
    let text = "0,0\n0.001,0\n1,1\n1,0\n";
    let coarse = success(&run_on(text, &["--resolution", "0.01"]));
    assert_eq!(coarse["coincident"], 2);
    let fine = success(&run_on(text, &["--relative-resolution", "1e-9"]));
    assert_eq!(fine["coincident"], 0);
    let both = run_on(
        text,
        &["--resolution", "0.01", "--relative-resolution", "1e-9"],
    );
    assert_eq!(both.status.code(), Some(2), "clap rejects both");
    let negative = rejection(&run_on(text, &["--resolution=-1"]));
    assert!(negative.contains("resolution"), "{negative}");
}

#[test]
fn standard_input() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_chaoslab"))
        .args(["uniformity", "-"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("the binary starts");
    child
        .stdin
        .take()
        .expect("piped")
        .write_all(LATTICE.as_bytes())
        .expect("written");
    let json = success(&child.wait_with_output().expect("exits"));
    assert!((l_of(&json) - 2.25).abs() < 1e-12);
}

#[test]
fn bad_cell_names_its_line() {
    let line = rejection(&run_on("x,y\n0,0\n1,1\n0.5,oops\n", &[]));
    assert!(line.contains("line 4"), "{line}");
    assert!(line.contains("oops"), "{line}");
}

#[test]
fn non_finite_cell_names_its_line() {
    let line = rejection(&run_on("0 0\n1 inf\n", &[]));
    assert!(line.contains("line 2") && line.contains("finite"), "{line}");
}

#[test]
fn ragged_row_names_its_line() {
    let line = rejection(&run_on("0,0\n1,1\n\n2,2,2\n", &[]));
    assert!(line.contains("line 4"), "{line}");
    assert!(line.contains("3 columns"), "{line}");
}

#[test]
fn too_few_points() {
    let line = rejection(&run_on("x,y\n0.5,0.5\n", &[]));
    assert!(line.contains("at least 2 points"), "{line}");
    let empty = rejection(&run_on("# nothing here\n", &[]));
    assert!(empty.contains("no points"), "{empty}");
}

#[test]
fn missing_file() {
    let line = rejection(&chaoslab(&["/nonexistent/points.csv"]));
    assert!(line.contains("/nonexistent/points.csv"), "{line}");
}
