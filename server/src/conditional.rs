//! Validators and conditional requests (RFC 9110 section 13): strong
//! ETags computed from the bytes sent, and the `If-None-Match` test.
//!
//! Every representation the server caches on the client side (job
//! resources, results, CSV tables, plots, the dashboard's assets) uses
//! these two helpers, so they sit in a module of their own that depends
//! on nothing but the digest: the dashboard and the API both use it
//! without importing each other.

use axum::http::{HeaderMap, HeaderValue, header};
use chaoslab_queue::digest::{hex, sha256};

/// A strong ETag for response bytes.
pub fn etag_of(bytes: &[u8]) -> HeaderValue {
    let digest = sha256(bytes);
    quoted(&hex(&digest[..16]))
}

/// `"tag"` as a header value.
pub fn quoted(tag: &str) -> HeaderValue {
    HeaderValue::from_str(&format!("\"{tag}\""))
        .unwrap_or_else(|_| HeaderValue::from_static("\"\""))
}

/// Whether `If-None-Match` matches `etag` (weak comparison, RFC 9110 13.1.2).
pub fn not_modified(headers: &HeaderMap, etag: &HeaderValue) -> bool {
    let Ok(ours) = etag.to_str() else {
        return false;
    };
    let ours = ours.trim_start_matches("W/");
    headers
        .get_all(header::IF_NONE_MATCH)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .any(|list| {
            list.split(',')
                .map(str::trim)
                .any(|tag| tag == "*" || tag.trim_start_matches("W/") == ours)
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn if_none_match_lists_and_weak_tags() {
        let tag = quoted("abc");
        let mut h = HeaderMap::new();
        assert!(!not_modified(&h, &tag));
        h.insert(
            header::IF_NONE_MATCH,
            HeaderValue::from_static("\"x\", W/\"abc\""),
        );
        assert!(not_modified(&h, &tag));
        h.insert(header::IF_NONE_MATCH, HeaderValue::from_static("\"abcd\""));
        assert!(!not_modified(&h, &tag));
        h.insert(header::IF_NONE_MATCH, HeaderValue::from_static("*"));
        assert!(not_modified(&h, &tag));
    }
}
