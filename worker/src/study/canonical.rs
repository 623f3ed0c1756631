//! The spec hash, computed from the spec's text.
//!
//! `spec_hash` is the SHA-256 of the spec's canonical JSON: object keys
//! sorted at every level, no whitespace, numbers and strings as
//! `serde_json` writes them. It used to be computed from a
//! `serde_json::Value` of the whole body, which for a 60 MB upload of
//! points cost about a gigabyte. Here objects are read as maps of raw
//! (borrowed, unparsed) values and written in key order, arrays are
//! walked element by element, and only scalars are parsed, so the bytes
//! fed to the hash are the same as before while nothing proportional to
//! the body is built: a stored `spec_hash` and one computed now agree.
//! The spec has passed validation before it is hashed, so its objects are
//! small and its depth is bounded by the parser's recursion limit.
//!
//! It lives in the compute library, beside the spec's reading, and not in
//! the server: serde_json's reader is instantiated here for this walk, and
//! this crate is the one the test build optimises (the server's code is
//! built unoptimised there, which made hashing a 26 MB upload take 5 s).

use serde::de::{SeqAccess, Visitor};
use serde_json::Value;
use serde_json::value::RawValue;
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::fmt;
use std::io::{self, Write};

/// Writes the canonical form of the JSON text `json` to `out`.
///
/// # Errors
/// The text is not JSON, or `out` failed.
pub fn write_canonical(json: &[u8], out: &mut dyn Write) -> Result<(), serde_json::Error> {
    let raw: &RawValue = serde_json::from_slice(json)?;
    write_raw(raw, out)
}

fn write_raw(raw: &RawValue, out: &mut dyn Write) -> Result<(), serde_json::Error> {
    let text = raw.get().trim_start();
    match text.as_bytes().first() {
        Some(b'{') => {
            // Duplicate keys: the last one wins, as in a `Value`.
            let entries: BTreeMap<String, &RawValue> = serde_json::from_str(text)?;
            out.write_all(b"{").map_err(serde_json::Error::io)?;
            for (i, (key, value)) in entries.into_iter().enumerate() {
                if i > 0 {
                    out.write_all(b",").map_err(serde_json::Error::io)?;
                }
                serde_json::to_writer(&mut *out, &key)?;
                out.write_all(b":").map_err(serde_json::Error::io)?;
                write_raw(value, out)?;
            }
            out.write_all(b"}").map_err(serde_json::Error::io)
        }
        Some(b'[') => {
            out.write_all(b"[").map_err(serde_json::Error::io)?;
            let mut de = serde_json::Deserializer::from_str(text);
            serde::Deserializer::deserialize_seq(&mut de, Elements { out })?;
            out.write_all(b"]").map_err(serde_json::Error::io)
        }
        _ => {
            let scalar: Value = serde_json::from_str(text)?;
            serde_json::to_writer(out, &scalar)
        }
    }
}

/// Writes each element of an array as it is reached.
struct Elements<'o> {
    out: &'o mut dyn Write,
}

impl<'de> Visitor<'de> for Elements<'_> {
    type Value = ();

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("an array")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<(), A::Error> {
        let mut first = true;
        while let Some(element) = seq.next_element::<&'de RawValue>()? {
            if !first {
                self.out.write_all(b",").map_err(serde::de::Error::custom)?;
            }
            first = false;
            write_raw(element, self.out).map_err(serde::de::Error::custom)?;
        }
        Ok(())
    }
}

/// Feeds what is written into a SHA-256.
struct HashWriter(Sha256);

impl Write for HashWriter {
    fn write(&mut self, bytes: &[u8]) -> io::Result<usize> {
        self.0.update(bytes);
        Ok(bytes.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

/// SHA-256 of the canonical form of the JSON text `json` (the server
/// prints it in hex as the `spec_hash`).
///
/// # Errors
/// The text is not JSON.
pub fn spec_digest(json: &[u8]) -> Result<[u8; 32], serde_json::Error> {
    let mut hasher = HashWriter(Sha256::new());
    write_canonical(json, &mut hasher)?;
    Ok(hasher.0.finalize().into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_hash_ignores_key_order_and_whitespace() {
        let a = br#"{"kind":"analyze","points":[[1,2],[3,4]],"scale":"raw"}"#;
        let b = br#"{ "scale": "raw", "points": [[1, 2], [3, 4]], "kind": "analyze" }"#;
        let c = br#"{"kind":"analyze","points":[[1,2],[3,5]],"scale":"raw"}"#;
        let hash = |json: &[u8]| spec_digest(json).expect("JSON");
        assert_eq!(hash(a), hash(b));
        assert_ne!(hash(a), hash(c));
    }

    /// The canonical form as it was computed before, through a `Value`.
    fn through_value(value: &Value, out: &mut Vec<u8>) {
        match value {
            Value::Object(map) => {
                let mut entries: Vec<(&String, &Value)> = map.iter().collect();
                entries.sort_by(|a, b| a.0.cmp(b.0));
                out.push(b'{');
                for (i, (key, v)) in entries.into_iter().enumerate() {
                    if i > 0 {
                        out.push(b',');
                    }
                    serde_json::to_writer(&mut *out, key).expect("key");
                    out.push(b':');
                    through_value(v, out);
                }
                out.push(b'}');
            }
            Value::Array(items) => {
                out.push(b'[');
                for (i, v) in items.iter().enumerate() {
                    if i > 0 {
                        out.push(b',');
                    }
                    through_value(v, out);
                }
                out.push(b']');
            }
            scalar => serde_json::to_writer(&mut *out, scalar).expect("scalar"),
        }
    }

    #[test]
    fn the_text_and_the_value_give_the_same_bytes() {
        for text in [
            r#"{"kind":"analyze","points":[[1,2],[3,4]],"scale":"raw"}"#,
            r#" { "scale" : "raw", "points": [ [1, 2], [3, 4] ], "kind": "analyze" } "#,
            r#"{"b": {"d": 1, "c": [true, null, -0.0, 1e5, 1.0, 12345678901234567890, -3]}, "a": "x\u00e9\n\"q\""}"#,
            r#"{"dup": 1, "dup": 2, "z": [], "y": {}, "x": [[[]]]}"#,
            r#"[1, {"b": 2, "a": 1}, "s", 1.5e-300, 3.141592653589793]"#,
            r#""just a string""#,
            "42",
            r#"{"\u0041": 1, "A": 2, "é": 3, "e": 4}"#,
        ] {
            let value: Value = serde_json::from_str(text).expect("JSON");
            let mut expected = Vec::new();
            through_value(&value, &mut expected);
            let mut got = Vec::new();
            write_canonical(text.as_bytes(), &mut got).expect("canonical");
            assert_eq!(
                String::from_utf8(got).expect("utf-8"),
                String::from_utf8(expected.clone()).expect("utf-8"),
                "{text}"
            );
            assert_eq!(
                spec_digest(text.as_bytes()).expect("hash"),
                <[u8; 32]>::from(Sha256::digest(&expected))
            );
        }
        assert!(spec_digest(b"{").is_err());
    }
}
