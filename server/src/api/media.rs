//! Content negotiation on `Accept`, for the resources with more than one
//! representation (a result as JSON or CSV, a plot as SVG or PNG).
//!
//! A query parameter (`format=`) always wins, since a link or an `<img>`
//! cannot set headers; `Accept` decides otherwise, by RFC 9110's rules: the
//! most specific range that matches a type gives its quality, the highest
//! quality wins and our own order breaks ties (so a browser's `image/*,
//! */*;q=0.8` gets SVG). A request that accepts none of them gets the
//! default rather than a 406: every client of this API can read the default.

use axum::http::{HeaderMap, header};

/// One `Accept` range: type, subtype and quality.
struct Range<'a> {
    main: &'a str,
    sub: &'a str,
    quality: f32,
}

fn ranges(headers: &HeaderMap) -> Vec<Range<'_>> {
    headers
        .get_all(header::ACCEPT)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|list| list.split(','))
        .filter_map(|item| {
            let mut parts = item.split(';').map(str::trim);
            let (main, sub) = parts.next()?.split_once('/')?;
            let quality = parts
                .filter_map(|p| p.strip_prefix("q="))
                .find_map(|q| q.trim().parse::<f32>().ok())
                .unwrap_or(1.0);
            Some(Range {
                main: main.trim(),
                sub: sub.trim(),
                quality,
            })
        })
        .collect()
}

/// The quality `Accept` gives `media` (`None`: no range matches it).
fn quality(ranges: &[Range<'_>], media: &str) -> Option<f32> {
    let (main, sub) = media.split_once('/')?;
    ranges
        .iter()
        .filter_map(|r| {
            let specificity =
                if r.main.eq_ignore_ascii_case(main) && r.sub.eq_ignore_ascii_case(sub) {
                    2
                } else if r.main.eq_ignore_ascii_case(main) && r.sub == "*" {
                    1
                } else if r.main == "*" && r.sub == "*" {
                    0
                } else {
                    return None;
                };
            Some((specificity, r.quality))
        })
        .max_by_key(|(specificity, _)| *specificity)
        .map(|(_, q)| q)
}

/// The one of `offered` the request prefers; `None` when it sends no
/// `Accept` or accepts none of them (the caller then uses its default).
pub fn preferred<'a>(headers: &HeaderMap, offered: &[&'a str]) -> Option<&'a str> {
    let ranges = ranges(headers);
    if ranges.is_empty() {
        return None;
    }
    let mut best: Option<(&'a str, f32)> = None;
    for media in offered {
        if let Some(q) = quality(&ranges, media).filter(|q| *q > 0.0)
            && best.is_none_or(|(_, top)| q > top)
        {
            best = Some((media, q));
        }
    }
    best.map(|(media, _)| media)
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::HeaderValue;

    fn with_accept(value: &'static str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert(header::ACCEPT, HeaderValue::from_static(value));
        h
    }

    #[test]
    fn qualities_then_our_order_decide() {
        let images = ["image/svg+xml", "image/png"];
        assert_eq!(preferred(&HeaderMap::new(), &images), None);
        assert_eq!(
            preferred(&with_accept("image/png"), &images),
            Some("image/png")
        );
        let browser = "image/avif,image/webp,image/apng,image/svg+xml,image/*,*/*;q=0.8";
        assert_eq!(
            preferred(&with_accept(browser), &images),
            Some("image/svg+xml")
        );
        assert_eq!(
            preferred(&with_accept("image/*;q=0.5, image/png"), &images),
            Some("image/png")
        );
        assert_eq!(
            preferred(&with_accept("image/png;q=0, */*"), &images),
            Some("image/svg+xml")
        );
        assert_eq!(preferred(&with_accept("text/html"), &images), None);
        let tables = ["application/json", "text/csv"];
        assert_eq!(
            preferred(&with_accept("Text/CSV"), &tables),
            Some("text/csv")
        );
        assert_eq!(
            preferred(&with_accept("text/csv;q=0.5, application/json"), &tables),
            Some("application/json")
        );
        assert_eq!(
            preferred(&with_accept("*/*"), &tables),
            Some("application/json")
        );
    }
}
