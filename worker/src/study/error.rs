//! Field-level errors in job specs.
//!
//! A spec is checked completely before any work starts, and every problem is
//! reported with the JSON Pointer (RFC 6901) of the field that caused it, so
//! a client can highlight the exact input and the server can put the list
//! straight into an RFC 9457 problem body.

use serde::Serialize;

/// One problem with one field.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, schemars::JsonSchema)]
pub struct FieldError {
    /// JSON Pointer to the offending field, e.g. `/model/l3`.
    pub pointer: String,
    /// What is wrong, in words a researcher understands.
    pub reason: String,
}

/// Everything wrong with a spec (at least one entry).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{}", .errors.iter().map(|e| format!("{}: {}", if e.pointer.is_empty() { "/" } else { &e.pointer }, e.reason)).collect::<Vec<_>>().join("; "))]
pub struct SpecError {
    pub errors: Vec<FieldError>,
}

impl SpecError {
    pub fn new(pointer: impl Into<String>, reason: impl Into<String>) -> Self {
        SpecError {
            errors: vec![FieldError {
                pointer: pointer.into(),
                reason: reason.into(),
            }],
        }
    }
}

/// Appends a reference token to a JSON Pointer, escaping as RFC 6901 says.
pub fn join(pointer: &str, token: impl std::fmt::Display) -> String {
    let token = token.to_string().replace('~', "~0").replace('/', "~1");
    format!("{pointer}/{token}")
}

/// Longest piece of client text (a field name, an unknown value) quoted in
/// a message or a pointer: a spec's own strings are bounded by the body
/// only, and an error must never echo megabytes back.
pub const MAX_ECHO: usize = 64;

/// `text`, cut to [`MAX_ECHO`] characters (with `...` when cut).
pub fn echo(text: &str) -> String {
    match text.char_indices().nth(MAX_ECHO) {
        None => text.to_owned(),
        Some((end, _)) => format!("{}...", &text[..end]),
    }
}

/// Deserialises `value` into `T`, turning serde's error into a field error
/// whose pointer is `prefix` plus the path serde had reached (and, for an
/// unknown field, the field itself).
pub fn deserialize<T: serde::de::DeserializeOwned>(
    value: &serde_json::Value,
    prefix: &str,
) -> Result<T, SpecError> {
    serde_path_to_error::deserialize::<_, T>(value).map_err(|e| field_error(e, prefix))
}

/// [`deserialize`] straight from JSON text: no `Value` is built, so a large
/// part of a spec can go into a compact buffer (and may borrow from the
/// text, as `&RawValue` does).
pub fn deserialize_slice<'de, T: serde::Deserialize<'de>>(
    json: &'de [u8],
    prefix: &str,
) -> Result<T, SpecError> {
    deserialize_seed_slice(json, prefix, std::marker::PhantomData::<T>)
}

/// [`deserialize_slice`] with a seed (which carries a limit, say).
pub fn deserialize_seed_slice<'de, S: serde::de::DeserializeSeed<'de>>(
    json: &'de [u8],
    prefix: &str,
    seed: S,
) -> Result<S::Value, SpecError> {
    let mut track = serde_path_to_error::Track::new();
    let mut inner = serde_json::Deserializer::from_slice(json);
    let value = seed
        .deserialize(serde_path_to_error::Deserializer::new(
            &mut inner, &mut track,
        ))
        .and_then(|value| inner.end().map(|()| value));
    value.map_err(|e| field_error(serde_path_to_error::Error::new(track.path(), e), prefix))
}

fn field_error<E: std::fmt::Display>(e: serde_path_to_error::Error<E>, prefix: &str) -> SpecError {
    let mut pointer = prefix.to_string();
    for segment in e.path().iter() {
        use serde_path_to_error::Segment;
        match segment {
            Segment::Seq { index } => pointer = join(&pointer, index),
            Segment::Map { key } | Segment::Enum { variant: key } => {
                pointer = join(&pointer, echo(key))
            }
            Segment::Unknown => {}
        }
    }
    let message = e.into_inner().to_string();
    // serde names an unknown field only in its message.
    if let Some(rest) = message.strip_prefix("unknown field `")
        && let Some(field) = rest.split('`').next()
        && !pointer.ends_with(&join("", echo(field)))
    {
        pointer = join(&pointer, echo(field));
    }
    let reason = match message.find(" at line ") {
        Some(i) => message[..i].to_string(),
        None => message,
    };
    SpecError::new(pointer, bounded(&reason))
}

/// A message, cut where it would quote too much of the client's text.
fn bounded(reason: &str) -> String {
    const MAX: usize = 4 * MAX_ECHO + 200;
    match reason.char_indices().nth(MAX) {
        None => reason.to_owned(),
        Some((end, _)) => format!("{}...", &reason[..end]),
    }
}
