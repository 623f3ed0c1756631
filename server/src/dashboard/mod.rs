//! The dashboard: one HTML page, a script and a stylesheet, compiled into
//! the binary and served at `/`.
//!
//! No build step and no outside origin: the files in this directory are
//! the files the browser gets (plain HTML, CSS and JavaScript), so a
//! server on a machine without network serves the whole interface, and a
//! strict content security policy (`'self'` only, no inline script) holds.
//! The repository's example specs are compiled in too and embedded in the
//! page as a JSON data block, which the browser never executes; a test
//! checks that the list names every spec in `examples/`. The page, its
//! assets and the examples are public (they hold no data); everything the
//! page shows comes from the API with the user's token, and live progress
//! comes from `/v1/events` read with `fetch`, so the token travels in the
//! `Authorization` header and never in a URL.

use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use std::sync::OnceLock;

/// The paths the dashboard is served at (public, see `auth`).
pub const INDEX_PATH: &str = "/";
pub const SCRIPT_PATH: &str = "/dashboard/app.js";
pub const STYLE_PATH: &str = "/dashboard/style.css";

const INDEX: &str = include_str!("index.html");
const SCRIPT: &str = include_str!("app.js");
const STYLE: &str = include_str!("style.css");

/// Where the examples go in the page.
const EXAMPLES_SLOT: &str = "{{EXAMPLES}}";

/// The page may load its own script, style and images (and plots drawn
/// into blob URLs when a token is needed), talk to its own origin, and
/// nothing else.
pub const POLICY: &str = "default-src 'none'; script-src 'self'; style-src 'self'; \
     img-src 'self' blob: data:; connect-src 'self'; base-uri 'none'; \
     form-action 'none'; frame-ancestors 'none'";

/// The repository's example specs, by file stem.
pub const EXAMPLES: &[(&str, &str)] = &[
    (
        "fig8-five-bar-1200rpm-l3-0.151",
        include_str!("../../../examples/fig8-five-bar-1200rpm-l3-0.151.json"),
    ),
    (
        "fig8-five-bar-1200rpm-l3-0.06",
        include_str!("../../../examples/fig8-five-bar-1200rpm-l3-0.06.json"),
    ),
    (
        "fig2-logistic-sweep",
        include_str!("../../../examples/fig2-logistic-sweep.json"),
    ),
    (
        "fig3-duffing-bifurcation",
        include_str!("../../../examples/fig3-duffing-bifurcation.json"),
    ),
    (
        "fig3-duffing-uniformity",
        include_str!("../../../examples/fig3-duffing-uniformity.json"),
    ),
    (
        "fig4-duffing-F0.465",
        include_str!("../../../examples/fig4-duffing-F0.465.json"),
    ),
    (
        "fig4-duffing-F0.493",
        include_str!("../../../examples/fig4-duffing-F0.493.json"),
    ),
    (
        "fig7-five-bar-sweep",
        include_str!("../../../examples/fig7-five-bar-sweep.json"),
    ),
    (
        "fig7-five-bar-sweep-to-1200rpm",
        include_str!("../../../examples/fig7-five-bar-sweep-to-1200rpm.json"),
    ),
    (
        "fig10-pso-minimize",
        include_str!("../../../examples/fig10-pso-minimize.json"),
    ),
    (
        "fig11-pso-maximize",
        include_str!("../../../examples/fig11-pso-maximize.json"),
    ),
    (
        "analyze-measured-series",
        include_str!("../../../examples/analyze-measured-series.json"),
    ),
    (
        "analyze-points",
        include_str!("../../../examples/analyze-points.json"),
    ),
    (
        "indicators-lorenz-spectrum",
        include_str!("../../../examples/indicators-lorenz-spectrum.json"),
    ),
    (
        "indicators-duffing-fig3b",
        include_str!("../../../examples/indicators-duffing-fig3b.json"),
    ),
    (
        "indicators-duffing-poincare",
        include_str!("../../../examples/indicators-duffing-poincare.json"),
    ),
    (
        "indicators-five-bar-fig7",
        include_str!("../../../examples/indicators-five-bar-fig7.json"),
    ),
];

/// The examples as a JSON array of `{name, spec}`, safe inside a
/// `<script>` element (no `</` can close it early).
fn examples_json() -> String {
    let list: Vec<serde_json::Value> = EXAMPLES
        .iter()
        .map(|(name, spec)| serde_json::json!({ "name": name, "spec": spec }))
        .collect();
    serde_json::to_string(&list)
        .unwrap_or_else(|_| String::from("[]"))
        .replace("</", "<\\/")
}

/// An asset with its validator.
#[derive(Debug)]
struct Asset {
    body: String,
    etag: HeaderValue,
    content_type: &'static str,
}

impl Asset {
    fn new(body: String, content_type: &'static str) -> Asset {
        let etag = crate::conditional::etag_of(body.as_bytes());
        Asset {
            body,
            etag,
            content_type,
        }
    }

    fn respond(&self, request: &HeaderMap) -> Response {
        let mut headers = HeaderMap::new();
        headers.insert(header::ETAG, self.etag.clone());
        headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
        headers.insert(
            header::X_CONTENT_TYPE_OPTIONS,
            HeaderValue::from_static("nosniff"),
        );
        headers.insert(
            header::CONTENT_SECURITY_POLICY,
            HeaderValue::from_static(POLICY),
        );
        headers.insert(
            header::REFERRER_POLICY,
            HeaderValue::from_static("no-referrer"),
        );
        if crate::conditional::not_modified(request, &self.etag) {
            return (StatusCode::NOT_MODIFIED, headers).into_response();
        }
        headers.insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static(self.content_type),
        );
        (StatusCode::OK, headers, self.body.clone()).into_response()
    }
}

fn page() -> &'static Asset {
    static PAGE: OnceLock<Asset> = OnceLock::new();
    PAGE.get_or_init(|| {
        Asset::new(
            INDEX.replace(EXAMPLES_SLOT, &examples_json()),
            "text/html; charset=utf-8",
        )
    })
}

fn script() -> &'static Asset {
    static SCRIPT_ASSET: OnceLock<Asset> = OnceLock::new();
    SCRIPT_ASSET.get_or_init(|| Asset::new(SCRIPT.to_owned(), "text/javascript; charset=utf-8"))
}

fn style() -> &'static Asset {
    static STYLE_ASSET: OnceLock<Asset> = OnceLock::new();
    STYLE_ASSET.get_or_init(|| Asset::new(STYLE.to_owned(), "text/css; charset=utf-8"))
}

/// `GET /`
pub async fn index(headers: HeaderMap) -> Response {
    page().respond(&headers)
}

/// `GET /dashboard/app.js`
pub async fn app_js(headers: HeaderMap) -> Response {
    script().respond(&headers)
}

/// `GET /dashboard/style.css`
pub async fn style_css(headers: HeaderMap) -> Response {
    style().respond(&headers)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;

    #[test]
    fn every_example_file_is_offered_and_parses() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples");
        let on_disk: BTreeSet<String> = std::fs::read_dir(&dir)
            .expect("examples/")
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                let name = e.file_name().into_string().ok()?;
                name.strip_suffix(".json").map(str::to_owned)
            })
            .collect();
        let offered: BTreeSet<String> = EXAMPLES.iter().map(|(n, _)| (*n).to_owned()).collect();
        assert_eq!(offered, on_disk, "dashboard::EXAMPLES and examples/ differ");
        for (name, spec) in EXAMPLES {
            let value: serde_json::Value = serde_json::from_str(spec).expect(name);
            chaoslab_worker::study::parse(&value, &chaoslab_worker::study::Limits::default())
                .unwrap_or_else(|e| panic!("{name}: {e}"));
        }
    }

    #[test]
    fn the_page_embeds_the_examples_as_data() {
        let html = &page().body;
        assert!(!html.contains(EXAMPLES_SLOT));
        let start = html.find("id=\"examples\">").expect("data block") + "id=\"examples\">".len();
        let end = start + html[start..].find("</script>").expect("end of block");
        let list: Vec<serde_json::Value> =
            serde_json::from_str(&html[start..end]).expect("the block is JSON");
        assert_eq!(list.len(), EXAMPLES.len());
        assert!(list.iter().all(|e| e["spec"].is_string()));
        for needle in [SCRIPT_PATH, STYLE_PATH] {
            assert!(html.contains(needle), "{needle}");
        }
        // Nothing refers to another origin (XML namespaces name, not load).
        for (file, text) in [
            ("index.html", html.as_str()),
            ("app.js", SCRIPT),
            ("style.css", STYLE),
        ] {
            let text = text.replace("http://www.w3.org/", "");
            assert!(
                !text.contains("http://") && !text.contains("https://") && !text.contains("//cdn"),
                "{file} refers to another origin"
            );
        }
    }
}
