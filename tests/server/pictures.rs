//! Pictures and tables of results, and the dashboard that shows them:
//! `GET /v1/jobs/{id}/plot` (SVG and PNG, by query or `Accept`), the CSV
//! variant of `GET /v1/jobs/{id}/result`, their validators and problems,
//! and the embedded page served without a token under a strict policy.

use crate::cancel::long_sweep;
use crate::jobs::{duffing_simulate, logistic_sweep};
use crate::support::{Backend, Options, Server, assert_problem};
use serde_json::Value;
use std::time::Duration;

const LONG: Duration = Duration::from_secs(60);

async fn get_with(server: &Server, path: &str, header: (&str, &str)) -> reqwest::Response {
    server
        .request(reqwest::Method::GET, path)
        .header(header.0, header.1)
        .send()
        .await
        .expect("sent")
}

fn header(response: &reqwest::Response, name: &str) -> String {
    response
        .headers()
        .get(name)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_owned()
}

/// Width and height from a PNG's IHDR chunk.
fn png_size(bytes: &[u8]) -> (u32, u32) {
    assert!(bytes.starts_with(b"\x89PNG\r\n\x1a\n"), "not a PNG");
    assert_eq!(&bytes[12..16], b"IHDR");
    let be =
        |at: usize| u32::from_be_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]]);
    (be(16), be(20))
}

/// A CSV body as (header, rows).
fn read_csv(text: &str) -> (Vec<String>, Vec<Vec<String>>) {
    let mut reader = csv::Reader::from_reader(text.as_bytes());
    let head = reader
        .headers()
        .expect("a header")
        .iter()
        .map(str::to_owned)
        .collect();
    let rows = reader
        .records()
        .map(|r| r.expect("a row").iter().map(str::to_owned).collect())
        .collect();
    (head, rows)
}

async fn plots_and_tables_of_results_with_their_validators_and_problems(backend: Backend) {
    let server = Server::start(backend, Options::default()).await;
    let blocker = server.submit(&long_sweep()).await;
    let simulate = server.submit(&duffing_simulate()).await;
    let sweep = server.submit(&logistic_sweep(5)).await;

    // Not finished: the same conflict as the result's.
    for path in [
        format!("/v1/jobs/{blocker}/plot"),
        format!("/v1/jobs/{blocker}/result?format=csv"),
    ] {
        assert_problem(server.get(&path).await, 409, "job-not-finished").await;
    }
    let unknown = "0190c0c0-0000-7000-8000-000000000000";
    for path in [
        format!("/v1/jobs/{unknown}/plot"),
        format!("/v1/jobs/{unknown}/result?format=csv"),
    ] {
        assert_problem(server.get(&path).await, 404, "job-not-found").await;
    }
    // A sweep spreads over the whole pool: stop it so the others can run.
    let cancelled = server.cancel(&blocker).await;
    assert_eq!(cancelled.status(), 200);
    assert_problem(
        server.get(&format!("/v1/jobs/{blocker}/plot")).await,
        409,
        "no-result",
    )
    .await;
    for id in [&simulate, &sweep] {
        assert_eq!(server.finish(id, LONG).await["status"], "succeeded");
    }
    let result: Value =
        serde_json::from_slice(&server.result_bytes(&simulate).await).expect("JSON");

    // SVG by default: the main plot, with a validator and a tight policy.
    let svg = server.get(&format!("/v1/jobs/{simulate}/plot")).await;
    assert_eq!(svg.status(), 200);
    assert_eq!(header(&svg, "content-type"), "image/svg+xml");
    assert!(header(&svg, "content-security-policy").starts_with("default-src 'none'"));
    assert!(header(&svg, "vary").contains("accept"));
    let etag = header(&svg, "etag");
    assert!(etag.starts_with('"'), "{etag}");
    let text = svg.text().await.expect("body");
    assert!(
        text.contains("<svg") && text.contains("class=\"pt\""),
        "a portrait's points"
    );
    let again = get_with(
        &server,
        &format!("/v1/jobs/{simulate}/plot"),
        ("if-none-match", &etag),
    )
    .await;
    assert_eq!(again.status(), 304);
    assert_eq!(header(&again, "etag"), etag);
    let series = server
        .get(&format!("/v1/jobs/{simulate}/plot?kind=series&format=svg"))
        .await;
    assert_eq!(series.status(), 200);
    assert_ne!(
        header(&series, "etag"),
        etag,
        "another picture, another tag"
    );
    assert!(
        series
            .text()
            .await
            .expect("body")
            .contains("class=\"series\"")
    );

    // PNG by query or by Accept, at the size asked for.
    let png = server
        .get(&format!(
            "/v1/jobs/{simulate}/plot?format=png&width=640&height=480"
        ))
        .await;
    assert_eq!(png.status(), 200);
    assert_eq!(header(&png, "content-type"), "image/png");
    assert!(header(&png, "content-disposition").ends_with("-plot.png\""));
    assert_eq!(png_size(&png.bytes().await.expect("body")), (640, 480));
    let negotiated = get_with(
        &server,
        &format!("/v1/jobs/{simulate}/plot?kind=portrait&width=300&height=200"),
        ("accept", "image/png"),
    )
    .await;
    assert_eq!(header(&negotiated, "content-type"), "image/png");
    assert_eq!(
        png_size(&negotiated.bytes().await.expect("body")),
        (300, 200)
    );

    // Malformed requests are 400; requests this result cannot answer, 422.
    for query in [
        "kind=pie",
        "format=gif",
        "width=10",
        "height=99999",
        "width=wide",
    ] {
        let path = format!("/v1/jobs/{simulate}/plot?{query}");
        assert_problem(server.get(&path).await, 400, "bad-request").await;
    }
    for query in [
        "kind=heatmap",
        "kind=series&series=nope",
        "kind=portrait&point=1",
    ] {
        let path = format!("/v1/jobs/{simulate}/plot?{query}");
        let problem = assert_problem(server.get(&path).await, 422, "plot-not-available").await;
        assert!(!problem["detail"].as_str().expect("detail").is_empty());
    }
    let sweep_main = server.get(&format!("/v1/jobs/{sweep}/plot")).await;
    assert_eq!(sweep_main.status(), 200);
    assert!(
        sweep_main
            .text()
            .await
            .expect("body")
            .contains("class=\"pt\""),
        "bifurcation dots"
    );
    let point = server
        .get(&format!("/v1/jobs/{sweep}/plot?kind=uniformity&point=2"))
        .await;
    assert_eq!(point.status(), 200);
    assert!(
        point
            .text()
            .await
            .expect("body")
            .contains("class=\"selected\"")
    );
    let out_of_range = server
        .get(&format!("/v1/jobs/{sweep}/plot?kind=uniformity&point=99"))
        .await;
    assert_problem(out_of_range, 422, "plot-not-available").await;

    // CSV: the result's default table, columns named with their units.
    let csv = server
        .get(&format!("/v1/jobs/{simulate}/result?format=csv"))
        .await;
    assert_eq!(csv.status(), 200);
    assert_eq!(header(&csv, "content-type"), "text/csv; charset=utf-8");
    assert_eq!(
        header(&csv, "content-disposition"),
        format!("attachment; filename=\"{simulate}-series.csv\"")
    );
    let csv_etag = header(&csv, "etag");
    let csv_text = csv.text().await.expect("body");
    let (head, rows) = read_csv(&csv_text);
    let columns: Vec<String> = result["series"]
        .as_array()
        .expect("series")
        .iter()
        .map(|s| {
            format!(
                "{} ({})",
                s["name"].as_str().expect("name"),
                s["unit"].as_str().expect("unit")
            )
        })
        .collect();
    assert_eq!(head, columns);
    assert_eq!(
        rows.len(),
        result["series"][0]["values"]
            .as_array()
            .expect("values")
            .len()
    );
    assert_eq!(
        rows[0][1].parse::<f64>().ok(),
        result["series"][1]["values"][0].as_f64()
    );
    let accepted = get_with(
        &server,
        &format!("/v1/jobs/{simulate}/result"),
        ("accept", "text/csv"),
    )
    .await;
    assert_eq!(header(&accepted, "content-type"), "text/csv; charset=utf-8");
    assert_eq!(accepted.text().await.expect("body"), csv_text);
    let unchanged = get_with(
        &server,
        &format!("/v1/jobs/{simulate}/result?format=csv"),
        ("if-none-match", &csv_etag),
    )
    .await;
    assert_eq!(unchanged.status(), 304);
    let portrait = server
        .get(&format!(
            "/v1/jobs/{simulate}/result?format=csv&table=portrait"
        ))
        .await;
    assert_ne!(header(&portrait, "etag"), csv_etag);
    let (head, rows) = read_csv(&portrait.text().await.expect("body"));
    assert_eq!(head.len(), 2);
    assert!(
        head[0].starts_with("x (") && head[1].starts_with("y ("),
        "{head:?}"
    );
    assert_eq!(
        rows.len(),
        result["portrait"]["points"]
            .as_array()
            .expect("points")
            .len()
    );
    let grid = server
        .get(&format!("/v1/jobs/{sweep}/result?format=csv"))
        .await;
    let (head, rows) = read_csv(&grid.text().await.expect("body"));
    assert_eq!(&head[..2], ["r (1)", "L"]);
    assert_eq!(rows.len(), 5);

    // The JSON representation is untouched, and says it varies on Accept.
    let json = server.get(&format!("/v1/jobs/{simulate}/result")).await;
    assert_eq!(header(&json, "content-type"), "application/json");
    assert!(header(&json, "vary").contains("accept"));
    let same = get_with(
        &server,
        &format!("/v1/jobs/{simulate}/result?format=json"),
        ("accept", "text/csv"),
    )
    .await;
    assert_eq!(header(&same, "content-type"), "application/json");

    let table = server
        .get(&format!("/v1/jobs/{simulate}/result?format=csv&table=grid"))
        .await;
    assert_problem(table, 422, "table-not-available").await;
    for query in ["format=csv&table=bogus", "format=xml", "table=series"] {
        let path = format!("/v1/jobs/{simulate}/result?{query}");
        assert_problem(server.get(&path).await, 400, "bad-request").await;
    }
}

async fn the_dashboard_is_public_self_contained_and_strict(backend: Backend) {
    let server = Server::start(
        backend,
        Options::default().env("CHAOSLAB_TOKEN", "dashboard-secret"),
    )
    .await;
    let page = server.http.get(server.url("/")).send().await.expect("sent");
    assert_eq!(page.status(), 200, "the page needs no token");
    assert_eq!(header(&page, "content-type"), "text/html; charset=utf-8");
    let policy = header(&page, "content-security-policy");
    for directive in [
        "default-src 'none'",
        "script-src 'self'",
        "connect-src 'self'",
        "frame-ancestors 'none'",
    ] {
        assert!(policy.contains(directive), "{policy}");
    }
    assert!(
        !policy.contains("unsafe") && !policy.contains("http"),
        "{policy}"
    );
    let etag = header(&page, "etag");
    let html = page.text().await.expect("body");
    assert!(html.contains("<script src=\"/dashboard/app.js\""));
    assert!(!html.contains("<script>"), "no inline script");
    for example in
        std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../examples")).expect("examples")
    {
        let name = example
            .expect("entry")
            .file_name()
            .into_string()
            .expect("utf-8");
        // Specs only: examples/python and examples/shell are client scripts.
        let Some(stem) = name.strip_suffix(".json") else {
            continue;
        };
        assert!(
            html.contains(&format!("\"name\":\"{stem}\"")),
            "{stem} is offered"
        );
    }
    let cached = server
        .http
        .get(server.url("/"))
        .header("if-none-match", &etag)
        .send()
        .await
        .expect("sent");
    assert_eq!(cached.status(), 304);
    for (path, content_type) in [
        ("/dashboard/app.js", "text/javascript; charset=utf-8"),
        ("/dashboard/style.css", "text/css; charset=utf-8"),
    ] {
        let asset = server
            .http
            .get(server.url(path))
            .send()
            .await
            .expect("sent");
        assert_eq!(asset.status(), 200, "{path}");
        assert_eq!(header(&asset, "content-type"), content_type);
        assert_eq!(header(&asset, "x-content-type-options"), "nosniff");
    }

    // Everything with data still needs the token, the live streams included.
    let id = "0190c0c0-0000-7000-8000-000000000000";
    for path in [
        "/v1/events".to_owned(),
        format!("/v1/jobs/{id}/events"),
        format!("/v1/jobs/{id}/plot"),
    ] {
        let anonymous = server
            .http
            .get(server.url(&path))
            .send()
            .await
            .expect("sent");
        assert_problem(anonymous, 401, "unauthorized").await;
    }
    let live = server
        .request(reqwest::Method::GET, "/v1/events")
        .send()
        .await
        .expect("sent");
    assert_eq!(live.status(), 200);
    assert_eq!(header(&live, "content-type"), "text/event-stream");
}

crate::backends!(
    plots_and_tables_of_results_with_their_validators_and_problems,
    the_dashboard_is_public_self_contained_and_strict,
);
