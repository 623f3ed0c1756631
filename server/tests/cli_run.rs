//! `chaoslab run`, black-box: the real binary on the repository's example
//! specs, on bad input, on stdin, and interrupted.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn chaoslab() -> Command {
    Command::new(env!("CARGO_BIN_EXE_chaoslab"))
}

fn examples() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples")
}

fn run_file(path: &Path, extra: &[&str]) -> Output {
    chaoslab()
        .arg("run")
        .arg(path)
        .args(extra)
        .output()
        .expect("the binary starts")
}

/// The examples that take about a second or less; the README lists the
/// runtimes of all of them (the five-bar sweeps and swarms take from several
/// seconds to half a minute).
const SMALL_EXAMPLES: &[&str] = &[
    "fig2-logistic-sweep.json",
    "fig3-duffing-bifurcation.json",
    "fig3-duffing-uniformity.json",
    "fig4-duffing-F0.465.json",
    "fig4-duffing-F0.493.json",
    "fig8-five-bar-1200rpm-l3-0.06.json",
    "fig8-five-bar-1200rpm-l3-0.151.json",
    "analyze-points.json",
    "analyze-measured-series.json",
];

#[test]
fn every_example_is_a_valid_spec_and_the_small_ones_run() {
    let mut names: Vec<String> = std::fs::read_dir(examples())
        .expect("examples/")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".json"))
        .collect();
    names.sort();
    assert!(names.len() >= 10, "{names:?}");
    for name in &names {
        let spec: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(examples().join(name)).expect("read"))
                .expect("JSON");
        chaoslab_worker::study::parse(&spec, &chaoslab_worker::study::Limits::default())
            .unwrap_or_else(|e| panic!("{name}: {e}"));
    }
    for name in SMALL_EXAMPLES {
        assert!(
            names.iter().any(|n| n == name),
            "{name} is listed but missing"
        );
        let out = run_file(&examples().join(name), &[]);
        assert!(
            out.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let result: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON result");
        assert!(result["kind"].is_string(), "{name}");
        assert!(result["uniformity"]["L"].is_f64() || result["L"].is_array());
    }
}

#[test]
fn output_is_the_library_result_byte_for_byte_on_any_thread_count() {
    let path = examples().join("fig2-logistic-sweep.json");
    let spec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).expect("read")).expect("JSON");
    let job = chaoslab_worker::study::parse(&spec, &Default::default()).expect("valid");
    let cancel = chaoslab_worker::control::CancelToken::new();
    let expected = chaoslab_worker::study::run(
        &job,
        chaoslab_worker::study::RunContext {
            progress: &chaoslab_worker::control::NoProgress,
            cancel: &cancel,
            checkpoint: None,
        },
    )
    .expect("runs");
    let mut expected = serde_json::to_vec(&expected.result).expect("json");
    expected.push(b'\n');
    for threads in ["1", "2"] {
        let out = run_file(&path, &["--threads", threads]);
        assert!(out.status.success());
        assert!(
            out.stdout == expected,
            "{threads} thread(s) differ from the library"
        );
    }
}

#[test]
fn reads_the_spec_from_stdin() {
    let mut child = chaoslab()
        .args(["run", "-"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("starts");
    child
        .stdin
        .take()
        .expect("stdin")
        .write_all(br#"{"kind": "simulate", "model": {"type": "logistic", "r": 3.9}}"#)
        .expect("write");
    let out = child.wait_with_output().expect("finishes");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let result: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert!(result["uniformity"]["L"].as_f64().expect("L") > 0.3);
}

fn one_error_line(out: &Output) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    let lines: Vec<&str> = stderr.lines().collect();
    assert_eq!(lines.len(), 1, "expected one line, got {stderr:?}");
    assert!(out.stdout.is_empty());
    lines[0].to_string()
}

#[test]
fn bad_specs_get_one_line_naming_the_field_and_exit_2() {
    let dir = tempfile::tempdir().expect("tempdir");
    let cases = [
        (
            r#"{"kind": "simulate", "model": {"type": "five_bar", "l3": 0.3}}"#,
            "/model/l1",
        ),
        (
            r#"{"kind": "simulate", "model": {"type": "duffing", "F": "x"}}"#,
            "/model/F",
        ),
        (r#"{"kind": "teleport"}"#, "/kind"),
        (r#"{"kind": "simulate", "#, "not JSON"),
    ];
    for (i, (text, expected)) in cases.iter().enumerate() {
        let path = dir.path().join(format!("bad{i}.json"));
        std::fs::write(&path, text).expect("write");
        let out = run_file(&path, &[]);
        assert_eq!(out.status.code(), Some(2), "{text}");
        let line = one_error_line(&out);
        assert!(line.contains(expected), "{text}: {line}");
    }
    let out = run_file(&dir.path().join("missing.json"), &[]);
    assert_eq!(out.status.code(), Some(2));
    assert!(one_error_line(&out).contains("missing.json"));
}

#[test]
fn interrupt_cancels_cleanly() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("long.json");
    // Minutes of RK4 work: only the interrupt can end it in time.
    std::fs::write(
        &path,
        r#"{"kind": "simulate", "model": {"type": "five_bar"},
            "integrator": {"method": "rk4", "step": 1e-5},
            "time": {"transient": 100.0, "duration": 100.0}}"#,
    )
    .expect("write");
    let child = chaoslab()
        .arg("run")
        .arg(&path)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("starts");
    std::thread::sleep(Duration::from_millis(500));
    let sent = Instant::now();
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .expect("kill");
    assert!(status.success());
    let out = child.wait_with_output().expect("exits");
    assert!(
        sent.elapsed() < Duration::from_secs(2),
        "took {:?}",
        sent.elapsed()
    );
    assert_eq!(out.status.code(), Some(130));
    assert_eq!(one_error_line(&out), "chaoslab: cancelled");
}

#[test]
fn plot_flag_writes_the_main_figure() {
    let dir = tempfile::tempdir().expect("tempdir");
    for name in ["portrait.svg", "portrait.png"] {
        let plot = dir.path().join(name);
        let out = run_file(
            &examples().join("fig8-five-bar-1200rpm-l3-0.06.json"),
            &["--plot", plot.to_str().expect("utf-8 path")],
        );
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let bytes = std::fs::read(&plot).expect("plot written");
        if name.ends_with(".svg") {
            let text = String::from_utf8(bytes).expect("SVG is text");
            assert!(text.contains("<svg") && text.contains("x4_dot (m/s)"));
        } else {
            assert!(bytes.starts_with(b"\x89PNG"));
        }
    }
    let bad = run_file(
        &examples().join("analyze-points.json"),
        &["--plot", "/tmp/x.gif"],
    );
    assert_eq!(bad.status.code(), Some(1));
}
