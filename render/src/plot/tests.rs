//! Every plot kind drawn from real jobs: the SVG is XML with the axis
//! titles (names and units) and exactly the marks the data call for, the
//! PNG decodes at the requested size, and requests a result cannot answer
//! fail with the error that says why.

use super::fixtures::*;
use super::*;
use quick_xml::Reader;
use quick_xml::events::Event;
use serde_json::Value;
use std::collections::HashMap;
use std::time::{Duration, Instant};

/// What a test needs to know of an SVG document.
#[derive(Debug, Default)]
struct Svg {
    width: u32,
    height: u32,
    font_family: String,
    title: String,
    /// Elements per class attribute.
    classes: HashMap<String, usize>,
    /// The content of every `<text>`.
    texts: Vec<String>,
}

impl Svg {
    fn count(&self, class: &str) -> usize {
        self.classes.get(class).copied().unwrap_or(0)
    }

    fn has_text(&self, text: &str) -> bool {
        self.texts.iter().any(|t| t == text)
    }

    fn has_text_containing(&self, part: &str) -> bool {
        self.texts.iter().any(|t| t.contains(part))
    }
}

fn parse_svg(bytes: &[u8]) -> Svg {
    let text = std::str::from_utf8(bytes).expect("UTF-8");
    let mut reader = Reader::from_str(text);
    let mut svg = Svg::default();
    let mut open: Vec<String> = Vec::new();
    let mut current = String::new();
    loop {
        match reader.read_event().expect("well-formed XML") {
            Event::Start(e) | Event::Empty(e) if e.name().as_ref() == "svg" => {
                for a in e.attributes() {
                    let a = a.expect("attribute");
                    let value = a.value.to_string();
                    match a.key.as_ref() {
                        "width" => svg.width = value.parse().expect("width"),
                        "height" => svg.height = value.parse().expect("height"),
                        "font-family" => svg.font_family = value,
                        _ => {}
                    }
                }
                open.push("svg".into());
            }
            event @ (Event::Start(_) | Event::Empty(_)) => {
                let (Event::Start(e) | Event::Empty(e)) = &event else {
                    unreachable!()
                };
                for a in e.attributes() {
                    let a = a.expect("attribute");
                    if a.key.as_ref() == "class" {
                        let class = a.value.to_string();
                        *svg.classes.entry(class).or_default() += 1;
                    }
                }
                if let Event::Start(e) = &event {
                    open.push(e.name().as_ref().to_string());
                    current.clear();
                }
            }
            Event::Text(t) => current.push_str(&t.xml10_content()),
            Event::GeneralRef(r) => current.push_str(match r.into_inner().as_ref() {
                "amp" => "&",
                "lt" => "<",
                "gt" => ">",
                "quot" => "\"",
                "apos" => "'",
                other => panic!("unexpected entity {other}"),
            }),
            Event::End(_) => match open.pop().as_deref() {
                Some("text") => svg.texts.push(std::mem::take(&mut current)),
                Some("title") => svg.title = std::mem::take(&mut current),
                _ => {}
            },
            Event::Eof => break,
            _ => {}
        }
    }
    assert!(open.is_empty(), "unclosed elements: {open:?}");
    svg
}

/// Decodes a PNG: its size and how many pixels are not white.
fn decode_png(bytes: &[u8]) -> (u32, u32, usize) {
    let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut reader = decoder.read_info().expect("a PNG header");
    let mut pixels = vec![0; reader.output_buffer_size().expect("a size")];
    let frame = reader.next_frame(&mut pixels).expect("a PNG frame");
    assert_eq!(frame.color_type, png::ColorType::Rgb);
    let inked = pixels[..frame.buffer_size()]
        .chunks(3)
        .filter(|p| p != &[255, 255, 255])
        .count();
    (frame.width, frame.height, inked)
}

fn request(kind: Option<PlotKind>) -> PlotRequest {
    PlotRequest {
        kind,
        ..PlotRequest::default()
    }
}

fn svg_of(result: &Value, request: &PlotRequest) -> Svg {
    let plot = render(result, request).expect("renders");
    assert_eq!(plot.content_type, "image/svg+xml");
    parse_svg(&plot.bytes)
}

fn portrait_len(portrait: &Value) -> usize {
    portrait["points"].as_array().expect("points").len()
}

#[test]
fn a_phase_portrait_shows_every_point_on_axes_named_with_units() {
    let result = five_bar_simulate();
    let svg = svg_of(result, &PlotRequest::default());
    assert_eq!((svg.width, svg.height), (800, 600));
    assert_eq!(svg.count("pt"), 500);
    assert_eq!(portrait_len(&result["portrait"]), 500);
    assert!(
        svg.has_text("x4_dm (dm)") && svg.has_text("x4_dot (m/s)"),
        "{:?}",
        svg.texts
    );
    let l = result["uniformity"]["L"].as_f64().expect("L");
    let title = format!("five_bar: phase portrait, L = {}", ticks::significant(l));
    assert!(svg.has_text(&title), "{title} in {:?}", svg.texts);
    assert_eq!(svg.title, title);
    assert!(svg.font_family.starts_with("'DejaVu Sans'"));
    assert!(svg.has_text("500 points"));
}

#[test]
fn every_plot_of_every_result_renders_as_png_at_the_requested_size() {
    let results = [
        five_bar_simulate(),
        logistic_simulate(),
        logistic_sweep(),
        five_bar_sweep(),
        duffing_sweep_3d(),
        five_bar_optimize(),
        analyze_series(),
        logistic_sweep_indicators(),
        duffing_sweep_indicators(),
        henon_simulate_lyapunov(),
        logistic_optimize_lyapunov(),
    ];
    let mut drawn = Vec::new();
    for result in results {
        for kind in available(result).expect("kinds") {
            let plot = render(
                result,
                &PlotRequest {
                    kind: Some(kind),
                    format: PlotFormat::Png,
                    width: 640,
                    height: 480,
                    ..PlotRequest::default()
                },
            )
            .unwrap_or_else(|e| panic!("{kind} of {}: {e}", result["kind"]));
            assert_eq!(plot.content_type, "image/png");
            let (w, h, inked) = decode_png(&plot.bytes);
            assert_eq!((w, h), (640, 480), "{kind}");
            // Axes, labels and data: a blank canvas would have none.
            assert!(
                inked > 5_000,
                "{kind} of {}: only {inked} inked pixels",
                result["kind"]
            );
            drawn.push(kind);
        }
    }
    for kind in PlotKind::ALL {
        assert!(drawn.contains(&kind), "{kind} was never drawn");
    }
}

#[test]
fn png_text_comes_from_the_embedded_font() {
    // plotters is built without its system-font support (feature `ttf`),
    // so any glyph on the canvas comes from the embedded DejaVu Sans: the
    // same figure without its title and notes has visibly less ink.
    let result = five_bar_simulate();
    let png = |width| {
        let plot = render(
            result,
            &PlotRequest {
                format: PlotFormat::Png,
                width,
                ..PlotRequest::default()
            },
        )
        .expect("renders");
        decode_png(&plot.bytes)
    };
    let (_, _, wide) = png(800);
    let figure = build(
        &view::parse(result).expect("parses"),
        &PlotRequest::default(),
    )
    .expect("builds");
    let mut untitled = figure.clone();
    untitled.title.clear();
    untitled.notes.clear();
    let bytes = draw_png(&untitled, (800, 600)).expect("draws");
    let (_, _, bare) = decode_png(&bytes);
    assert!(wide > bare + 500, "title text adds ink: {wide} vs {bare}");
}

#[test]
fn time_series_get_a_panel_each_against_time_with_units() {
    let result = five_bar_simulate();
    let svg = svg_of(result, &request(Some(PlotKind::TimeSeries)));
    assert_eq!(svg.count("series"), 3, "x4_dm, x4_dot, torque");
    for label in ["t (s)", "x4_dm (dm)", "x4_dot (m/s)", "torque (N m)"] {
        assert!(svg.has_text(label), "{label} in {:?}", svg.texts);
    }
    let chosen = svg_of(
        result,
        &PlotRequest {
            kind: Some(PlotKind::TimeSeries),
            series: Some(vec!["torque".into()]),
            ..PlotRequest::default()
        },
    );
    assert_eq!(chosen.count("series"), 1);
    assert!(chosen.has_text("torque (N m)") && !chosen.has_text("x4_dm (dm)"));

    // A map's iterates are dots, one per sample, against n.
    let map = logistic_simulate();
    let svg = svg_of(map, &request(Some(PlotKind::TimeSeries)));
    assert_eq!(svg.count("pt"), 300);
    assert_eq!(svg.count("series"), 0);
    assert!(svg.has_text("n") && svg.has_text("x"));
}

#[test]
fn a_one_dimensional_portrait_is_drawn_against_the_sample_number() {
    let svg = svg_of(logistic_simulate(), &PlotRequest::default());
    assert_eq!(svg.count("pt"), 300);
    assert!(svg.has_text("sample") && svg.has_text("x"));
    assert!(svg.has_text("1-D portrait: x against sample number"));
}

#[test]
fn the_bifurcation_diagram_has_every_value_over_the_l_curve() {
    let result = logistic_sweep();
    let svg = svg_of(result, &PlotRequest::default());
    let values: usize = result["points"]
        .as_array()
        .expect("points")
        .iter()
        .map(|p| p["bifurcation"].as_array().expect("bifurcation").len())
        .sum();
    assert_eq!(values, 25 * 40);
    assert_eq!(svg.count("pt"), values);
    assert_eq!(svg.count("lpt"), 25);
    assert_eq!(svg.count("lline"), 1, "no failure breaks the curve");
    assert_eq!(svg.count("failed"), 0);
    for label in ["r", "x", "uniformity L"] {
        assert!(svg.has_text(label), "{label} in {:?}", svg.texts);
    }
}

#[test]
fn a_failed_point_breaks_the_l_curve_and_is_marked() {
    let result = with_failed_point(logistic_sweep(), 10, "diverged");
    let svg = svg_of(&result, &request(Some(PlotKind::Uniformity)));
    assert_eq!(svg.count("lpt"), 24);
    assert_eq!(svg.count("failed"), 1);
    assert_eq!(svg.count("lline"), 2);
    assert!(svg.has_text("failed (1)"));
    assert!(svg.has_text("1 of 25 points failed"));
    // The bifurcation diagram loses that column, and says why.
    let svg = svg_of(&result, &PlotRequest::default());
    assert_eq!(svg.count("pt"), 24 * 40);
    assert_eq!(svg.count("failed"), 1);
}

#[test]
fn a_sweep_without_bifurcation_data_plots_l_against_its_parameter() {
    let result = five_bar_sweep();
    let kinds = available(result).expect("kinds");
    assert_eq!(kinds, [PlotKind::HeatMap, PlotKind::Uniformity]);
    // Along l3, through grid point [1, 1] (omega_rpm = 300).
    let svg = svg_of(
        result,
        &PlotRequest {
            kind: Some(PlotKind::Uniformity),
            x_axis: Some(1),
            point: Some(4),
            ..PlotRequest::default()
        },
    );
    assert_eq!(svg.count("lpt"), 3);
    assert_eq!(svg.count("selected"), 1);
    assert!(svg.has_text("l3 (m)") && svg.has_text("uniformity L"));
    assert!(svg.has_text("at omega_rpm = 300 r/min"), "{:?}", svg.texts);
    let l = ticks::significant(result["L"][4].as_f64().expect("L"));
    let marked = format!("marked: point 4, omega_rpm = 300 r/min, l3 = 0.06 m, L = {l}");
    assert!(svg.has_text(&marked), "{marked} in {:?}", svg.texts);
}

#[test]
fn the_heat_map_colours_every_cell_and_shows_failures_apart() {
    let result = five_bar_sweep();
    let svg = svg_of(result, &PlotRequest::default());
    assert_eq!(svg.count("cell"), 6);
    assert_eq!(svg.count("cell-failed"), 0);
    for label in ["omega_rpm (r/min)", "l3 (m)", "uniformity L"] {
        assert!(svg.has_text(label), "{label} in {:?}", svg.texts);
    }
    let failed = with_failed_point(result, 2, "the mechanism locks, at t = 0.1 s");
    let svg = svg_of(&failed, &PlotRequest::default());
    assert_eq!(svg.count("cell"), 5);
    assert_eq!(svg.count("cell-failed"), 1);
    assert!(svg.has_text("failed (1)"));
    // Axes swapped: the same cells.
    let swapped = svg_of(
        result,
        &PlotRequest {
            x_axis: Some(1),
            y_axis: Some(0),
            ..PlotRequest::default()
        },
    );
    assert_eq!(swapped.count("cell"), 6);
}

#[test]
fn a_three_axis_sweep_is_mapped_through_the_requested_point() {
    let result = duffing_sweep_3d();
    let svg = svg_of(
        result,
        &PlotRequest {
            point: Some(11),
            ..PlotRequest::default()
        },
    );
    // F x r at the last k; point 11 is [1, 2, 1].
    assert_eq!(svg.count("cell"), 6);
    assert_eq!(svg.count("selected"), 1);
    assert!(svg.has_text("at k = 1"), "{:?}", svg.texts);
    let svg = svg_of(
        result,
        &PlotRequest {
            x_axis: Some(2),
            y_axis: Some(1),
            ..PlotRequest::default()
        },
    );
    assert_eq!(svg.count("cell"), 6);
    assert!(svg.has_text("at F = 0.3"), "{:?}", svg.texts);
}

#[test]
fn the_swarm_convergence_shows_best_and_mean_per_iteration() {
    let result = five_bar_optimize();
    let svg = svg_of(result, &PlotRequest::default());
    assert_eq!(svg.count("best"), 2);
    assert_eq!(svg.count("mean"), 2);
    assert_eq!(svg.count("best-line"), 1);
    assert!(svg.has_text("iteration") && svg.has_text("uniformity L"));
    assert!(svg.has_text("best L so far") && svg.has_text("mean L of the swarm"));
    assert!(svg.has_text("8 evaluations over 2 iterations"));

    let portrait = svg_of(result, &request(Some(PlotKind::Portrait)));
    assert_eq!(
        portrait.count("pt"),
        portrait_len(&result["best"]["portrait"])
    );
    assert!(portrait.has_text_containing("omega_rpm = "));
}

#[test]
fn a_measured_portrait_is_drawn_with_its_estimated_velocity() {
    let svg = svg_of(analyze_series(), &PlotRequest::default());
    assert_eq!(svg.count("pt"), 800);
    assert!(svg.has_text("x") && svg.has_text("x_dot (1/s)"));
    assert!(svg.has_text_containing("Measured phase portrait, L = "));
}

#[test]
fn large_sets_are_thinned_deterministically_and_say_so() {
    let result = long_logistic_simulate();
    let plot = render(result, &PlotRequest::default()).expect("renders");
    let svg = parse_svg(&plot.bytes);
    assert_eq!(svg.count("pt"), 35_000);
    assert!(
        svg.has_text("every 2nd of 70000 points shown"),
        "{:?}",
        svg.texts
    );
    assert_eq!(
        render(result, &PlotRequest::default()).expect("renders"),
        plot
    );
}

#[test]
fn ten_thousand_points_render_in_well_under_a_second() {
    let result = duffing_simulate();
    assert_eq!(portrait_len(&result["portrait"]), 10_000);
    for format in [PlotFormat::Svg, PlotFormat::Png] {
        let started = Instant::now();
        let plot = render(
            result,
            &PlotRequest {
                format,
                ..PlotRequest::default()
            },
        )
        .expect("renders");
        let took = started.elapsed();
        assert!(took < Duration::from_millis(500), "{format:?}: {took:?}");
        if format == PlotFormat::Svg {
            assert_eq!(parse_svg(&plot.bytes).count("pt"), 10_000);
        }
    }
}

#[test]
fn the_same_request_gives_the_same_bytes() {
    for format in [PlotFormat::Svg, PlotFormat::Png] {
        let request = PlotRequest {
            format,
            ..PlotRequest::default()
        };
        let a = render(five_bar_sweep(), &request).expect("renders");
        let b = render(five_bar_sweep(), &request).expect("renders");
        assert!(a == b, "{format:?}");
    }
}

#[test]
fn requests_a_result_cannot_answer_say_why() {
    let err = |result: &Value, request: PlotRequest| render(result, &request).expect_err("refused");
    assert!(matches!(
        err(logistic_sweep(), request(Some(PlotKind::HeatMap))),
        PlotError::KindNotAvailable { plot: PlotKind::HeatMap, result: "sweep", ref available }
            if available == &[PlotKind::Bifurcation, PlotKind::Uniformity]
    ));
    assert!(matches!(
        err(five_bar_simulate(), request(Some(PlotKind::Convergence))),
        PlotError::KindNotAvailable { .. }
    ));
    assert!(matches!(
        err(
            five_bar_simulate(),
            PlotRequest {
                width: 199,
                ..PlotRequest::default()
            }
        ),
        PlotError::SizeOutOfRange {
            width: 199,
            min: 200,
            max: 4000,
            ..
        }
    ));
    assert!(matches!(
        err(
            five_bar_simulate(),
            PlotRequest {
                height: 4001,
                ..PlotRequest::default()
            }
        ),
        PlotError::SizeOutOfRange { height: 4001, .. }
    ));
    assert!(matches!(
        err(analyze_points(), PlotRequest::default()),
        PlotError::NothingToPlot {
            result: "analyze",
            ..
        }
    ));
    assert!(matches!(
        err(
            five_bar_sweep(),
            PlotRequest {
                point: Some(6),
                ..PlotRequest::default()
            }
        ),
        PlotError::PointOutOfRange {
            point: 6,
            points: 6
        }
    ));
    assert!(matches!(
        err(
            five_bar_sweep(),
            PlotRequest {
                x_axis: Some(2),
                ..PlotRequest::default()
            }
        ),
        PlotError::AxisOutOfRange { axis: 2, axes: 2 }
    ));
    assert!(matches!(
        err(
            five_bar_sweep(),
            PlotRequest {
                x_axis: Some(1),
                y_axis: Some(1),
                ..PlotRequest::default()
            }
        ),
        PlotError::SameAxis { axis: 1 }
    ));
    assert!(matches!(
        err(
            five_bar_simulate(),
            PlotRequest {
                point: Some(0),
                ..PlotRequest::default()
            }
        ),
        PlotError::OptionNotApplicable {
            option: "point",
            plot: PlotKind::Portrait,
            result: "simulate"
        }
    ));
    assert!(matches!(
        err(
            five_bar_sweep(),
            PlotRequest {
                kind: Some(PlotKind::Uniformity),
                y_axis: Some(1),
                ..PlotRequest::default()
            }
        ),
        PlotError::OptionNotApplicable {
            option: "y_axis",
            ..
        }
    ));
    assert!(matches!(
        err(five_bar_simulate(), PlotRequest {
            kind: Some(PlotKind::TimeSeries),
            series: Some(vec!["theta9".into()]),
            ..PlotRequest::default()
        }),
        PlotError::UnknownSeries { ref name, ref available } if name == "theta9" && available.len() == 4
    ));
    // Eleven panels fit the default size, not a third of it.
    let every = five_bar_every_observable();
    assert!(render(every, &request(Some(PlotKind::TimeSeries))).is_ok());
    assert!(matches!(
        err(
            every,
            PlotRequest {
                kind: Some(PlotKind::TimeSeries),
                height: 300,
                ..PlotRequest::default()
            }
        ),
        PlotError::TooManyPanels {
            panels: 11,
            height: 300,
            ..
        }
    ));
    let mut broken = five_bar_simulate().clone();
    broken["portrait"]["points"][3] = serde_json::json!([1.0]);
    assert!(matches!(
        err(&broken, PlotRequest::default()),
        PlotError::Malformed { ref pointer, .. } if pointer == "/portrait/points/3"
    ));
    broken["series"][1]["values"][0] = serde_json::json!("x");
    assert!(matches!(
        err(&broken, PlotRequest::default()),
        PlotError::Malformed { ref pointer, .. } if pointer == "/series/1/values/0"
    ));
    assert!(
        matches!("pie".parse::<PlotKind>(), Err(PlotError::UnknownKind { ref name }) if name == "pie")
    );
    assert!(matches!(
        "gif".parse::<PlotFormat>(),
        Err(PlotError::UnknownFormat { .. })
    ));
    assert_eq!("heatmap".parse::<PlotKind>().ok(), Some(PlotKind::HeatMap));
    let message = err(logistic_sweep(), request(Some(PlotKind::HeatMap))).to_string();
    assert_eq!(
        message,
        "a sweep result has no heatmap plot; it has: bifurcation, uniformity"
    );
}

#[test]
fn write_plot_takes_the_format_from_the_file_name() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let svg = dir.path().join("portrait.svg");
    write_plot(five_bar_simulate(), &svg).expect("writes");
    assert_eq!(
        parse_svg(&std::fs::read(&svg).expect("read")).count("pt"),
        500
    );
    let png = dir.path().join("sweep.PNG");
    write_plot(logistic_sweep(), &png).expect("writes");
    assert_eq!(decode_png(&std::fs::read(&png).expect("read")).0, 800);
    let txt = dir.path().join("plot.txt");
    assert!(matches!(
        write_plot(five_bar_simulate(), &txt),
        Err(PlotError::UnknownExtension { .. })
    ));
    let missing = dir.path().join("no/such/dir/plot.svg");
    assert!(matches!(
        write_plot(five_bar_simulate(), &missing),
        Err(PlotError::Write { .. })
    ));
}

#[test]
fn l_and_the_indicators_share_the_parameter_axis_under_the_bifurcation_diagram() {
    let result = logistic_sweep_indicators();
    let kinds = available(result).expect("kinds");
    assert_eq!(
        kinds,
        [
            PlotKind::Bifurcation,
            PlotKind::Uniformity,
            PlotKind::Indicators
        ]
    );
    let svg = svg_of(result, &request(Some(PlotKind::Indicators)));
    // One marker per grid point in every panel, and the bifurcation dots.
    for class in ["lpt", "lyap", "k", "pe"] {
        assert_eq!(svg.count(class), 11, "{class}");
    }
    assert_eq!(svg.count("pt"), 11 * 30);
    assert_eq!(svg.count("zero"), 1, "the exponent's zero line");
    for label in ["L", "λ₁ (1/iteration)", "K (0-1 test)", "PE"] {
        assert!(svg.has_text(label), "{label} in {:?}", svg.texts);
    }
    assert!(
        svg.has_text_containing(
            "L, the largest Lyapunov exponent, K and permutation entropy over r"
        )
    );
    // A failed point breaks every curve and is marked in each panel.
    let failed = with_failed_point(result, 4, "diverged");
    let svg = svg_of(&failed, &request(Some(PlotKind::Indicators)));
    assert_eq!(svg.count("lyap"), 10);
    assert_eq!(svg.count("failed"), 4);
    // Two axes: a slice through the requested point, without a diagram.
    let result = duffing_sweep_indicators();
    let svg = svg_of(
        result,
        &PlotRequest {
            kind: Some(PlotKind::Indicators),
            x_axis: Some(1),
            point: Some(3),
            ..PlotRequest::default()
        },
    );
    assert_eq!(svg.count("lyap"), 3);
    assert_eq!(svg.count("pt"), 0);
    assert!(svg.has_text("λ₁ (1/time unit)"));
    assert!(svg.has_text_containing("at F = 0.5"), "{:?}", svg.texts);
    // A sweep without indicators has no such figure.
    let e = render(five_bar_sweep(), &request(Some(PlotKind::Indicators))).expect_err("none");
    assert!(matches!(e, PlotError::KindNotAvailable { .. }), "{e}");
}

#[test]
fn running_exponent_estimates_and_a_swarm_that_pushed_one() {
    let result = henon_simulate_lyapunov();
    assert_eq!(
        available(result).expect("kinds"),
        [
            PlotKind::Portrait,
            PlotKind::TimeSeries,
            PlotKind::Convergence
        ]
    );
    let svg = svg_of(result, &request(Some(PlotKind::Convergence)));
    assert_eq!(svg.count("exponent"), 2, "one curve per exponent");
    assert!(svg.has_text("Lyapunov exponent (1/iteration)"));
    assert!(svg.has_text("n (iteration)"));
    let svg = svg_of(logistic_optimize_lyapunov(), &PlotRequest::default());
    assert!(
        svg.has_text("largest Lyapunov exponent (1/iteration)"),
        "{:?}",
        svg.texts
    );
    assert!(svg.has_text("best lyapunov so far"));
    assert!(svg.has_text_containing("best lyapunov = "));
}
