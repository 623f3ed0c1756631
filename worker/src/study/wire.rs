//! Wire types whose size is bounded while they are read, not after.
//!
//! A spec arrives as up to tens of megabytes of JSON. Read into a
//! `serde_json::Value`, every number costs 32 bytes plus its array's slot,
//! so a 60 MB upload of points became about a gigabyte before any check
//! could look at it. The big parts of a spec are therefore kept as raw
//! JSON text (`&RawValue`, borrowed from the body) while the rest is
//! checked, then read with a limit in hand straight into compact buffers:
//! [`read_numbers`] into a `Vec<f64>`, [`read_points`] into one flat
//! coordinate array with the dimension checked point by point, both
//! stopping at the first value over the limit. The small parts that stay
//! loose have fixed bounds: [`Capped`] lists and the [`ModelObject`], a map
//! of at most [`MAX_MODEL_FIELDS`] scalars, kept as JSON because sweeps and
//! swarms set its parameters by name.

use super::error::{SpecError, deserialize_seed_slice, echo};
use super::work::count;
use schemars::{JsonSchema, Schema, SchemaGenerator, json_schema};
use serde::de::{self, DeserializeSeed, Deserializer, MapAccess, SeqAccess, Visitor};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use serde_json::value::RawValue;
use std::fmt;
use std::marker::PhantomData;

/// A list of at most `N` items: longer ones are refused while reading.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(transparent)]
pub struct Capped<T, const N: usize>(pub Vec<T>);

impl<'de, T: Deserialize<'de>, const N: usize> Deserialize<'de> for Capped<T, N> {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct Items<T, const N: usize>(PhantomData<T>);
        impl<'de, T: Deserialize<'de>, const N: usize> Visitor<'de> for Items<T, N> {
            type Value = Capped<T, N>;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                write!(f, "a list of at most {N} items")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
                let mut items = Vec::new();
                while let Some(item) = seq.next_element()? {
                    if items.len() == N {
                        return Err(de::Error::custom(format!("at most {N} items")));
                    }
                    items.push(item);
                }
                Ok(Capped(items))
            }
        }
        deserializer.deserialize_seq(Items(PhantomData))
    }
}

/// Fields a model object may have at most (every model has fewer than 20).
pub const MAX_MODEL_FIELDS: usize = 64;

/// A model object: `type` and parameters, every value a scalar.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ModelObject(pub serde_json::Map<String, Value>);

/// A list's schema: its items', at most `N` of them (a field may narrow
/// the bound with `#[schemars(length(...))]`, as its parser does).
impl<T: JsonSchema, const N: usize> JsonSchema for Capped<T, N> {
    fn inline_schema() -> bool {
        true
    }
    fn schema_name() -> std::borrow::Cow<'static, str> {
        format!("Capped{N}_{}", T::schema_name()).into()
    }
    fn json_schema(generator: &mut SchemaGenerator) -> Schema {
        json_schema!({
            "type": "array",
            "items": generator.subschema_for::<T>(),
            "maxItems": N,
        })
    }
}

/// The model object's schema: one alternative per model, each its
/// parameter struct's own schema (the struct `plan_simulation` reads the
/// object into) with `type` fixed to the model's name.
impl JsonSchema for ModelObject {
    fn schema_name() -> std::borrow::Cow<'static, str> {
        "Model".into()
    }
    fn json_schema(generator: &mut SchemaGenerator) -> Schema {
        use super::model_type::ModelType;
        use crate::model::{Duffing, FiveBarConfig, Henon, Logistic, Lorenz};
        let alternatives: Vec<Schema> = ModelType::ALL
            .into_iter()
            .map(|model| {
                let mut schema = match model {
                    ModelType::FiveBar => FiveBarConfig::json_schema(generator),
                    ModelType::Duffing => Duffing::json_schema(generator),
                    ModelType::Logistic => Logistic::json_schema(generator),
                    ModelType::Henon => Henon::json_schema(generator),
                    ModelType::Lorenz => Lorenz::json_schema(generator),
                };
                super::schema_parts::add_const_property(&mut schema, "type", model.name());
                schema
            })
            .collect();
        json_schema!({
            "description": "A model and any of its parameters; parameters left out take their defaults (GET /v1/models).",
            "oneOf": alternatives,
        })
    }
}

/// One scalar of a model object.
struct Scalar(Value);

impl<'de> Deserialize<'de> for Scalar {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct ScalarVisitor;
        impl<'de> Visitor<'de> for ScalarVisitor {
            type Value = Scalar;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a number (or the model's `type`)")
            }
            fn visit_bool<E: de::Error>(self, v: bool) -> Result<Scalar, E> {
                Ok(Scalar(Value::Bool(v)))
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<Scalar, E> {
                Ok(Scalar(Value::from(v)))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<Scalar, E> {
                Ok(Scalar(Value::from(v)))
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<Scalar, E> {
                Ok(Scalar(Value::from(v)))
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<Scalar, E> {
                Ok(Scalar(Value::String(v.to_owned())))
            }
            fn visit_unit<E: de::Error>(self) -> Result<Scalar, E> {
                Ok(Scalar(Value::Null))
            }
        }
        deserializer.deserialize_any(ScalarVisitor)
    }
}

impl<'de> Deserialize<'de> for ModelObject {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct Fields;
        impl<'de> Visitor<'de> for Fields {
            type Value = ModelObject;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("an object with a `type`")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<ModelObject, A::Error> {
                let mut fields = serde_json::Map::new();
                while let Some(key) = map.next_key::<String>()? {
                    if fields.len() == MAX_MODEL_FIELDS {
                        return Err(de::Error::custom(format!(
                            "a model has at most {MAX_MODEL_FIELDS} fields"
                        )));
                    }
                    let Scalar(value) = map.next_value()?;
                    fields.insert(key, value);
                }
                Ok(ModelObject(fields))
            }
        }
        deserializer.deserialize_map(Fields)
    }
}

/// Reads a JSON array of numbers, at most `cap` of them, into a buffer.
///
/// # Errors
/// A field error under `pointer`: not an array, an element that is not a
/// finite number (at its index), or more than `cap` elements (`limit`
/// names them and the flag that sets the cap: `samples (--max-...)`).
pub fn read_numbers(
    raw: &RawValue,
    pointer: &str,
    cap: usize,
    limit: &str,
) -> Result<Vec<f64>, SpecError> {
    deserialize_seed_slice(raw.get().as_bytes(), pointer, Numbers { cap, limit })
}

struct Numbers<'a> {
    cap: usize,
    limit: &'a str,
}

impl<'de> DeserializeSeed<'de> for Numbers<'_> {
    type Value = Vec<f64>;
    fn deserialize<D: Deserializer<'de>>(self, deserializer: D) -> Result<Vec<f64>, D::Error> {
        deserializer.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for Numbers<'_> {
    type Value = Vec<f64>;
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("an array of numbers")
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<f64>, A::Error> {
        let mut values = Vec::new();
        while let Some(v) = seq.next_element::<f64>()? {
            if values.len() == self.cap {
                return Err(de::Error::custom(format!(
                    "more than the limit of {} {}",
                    count(self.cap as u64),
                    self.limit
                )));
            }
            if !v.is_finite() {
                return Err(de::Error::custom("must be finite"));
            }
            values.push(v);
        }
        values.shrink_to_fit();
        Ok(values)
    }
}

/// Points read into one row-major coordinate buffer.
#[derive(Debug, Clone, PartialEq)]
pub struct FlatPoints {
    pub dim: usize,
    pub coords: Vec<f64>,
}

impl FlatPoints {
    pub fn len(&self) -> usize {
        self.coords.len().checked_div(self.dim).unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.coords.is_empty()
    }
}

/// Reads a JSON array of points (arrays of numbers, all of one length), at
/// most `cap` of them, into one flat buffer.
///
/// # Errors
/// A field error under `pointer`: not an array, a point that is not an
/// array of finite numbers or has another length than the first (at its
/// index), an empty first point, or more than `cap` points.
pub fn read_points(
    raw: &RawValue,
    pointer: &str,
    cap: usize,
    limit: &str,
) -> Result<FlatPoints, SpecError> {
    let text = raw.get().as_bytes();
    // Every point opens a bracket (and nothing else in an array of points
    // does): the buffer is sized once, not grown by doubling, which for a
    // million points left copies of up to twice the set behind in the
    // allocator's arenas of the threads that check uploads.
    let expected = text
        .iter()
        .filter(|&&b| b == b'[')
        .count()
        .saturating_sub(1);
    let expected = expected.min(cap);
    // A number takes a character and a separator at least: what the text
    // can hold bounds the buffer, whatever the first point claims.
    let numbers = text.len() / 2;
    deserialize_seed_slice(
        text,
        pointer,
        Points {
            cap,
            limit,
            expected,
            numbers,
        },
    )
}

struct Points<'a> {
    cap: usize,
    limit: &'a str,
    /// Points the text holds, as its brackets count them.
    expected: usize,
    /// Numbers the text can hold at most.
    numbers: usize,
}

impl<'de> DeserializeSeed<'de> for Points<'_> {
    type Value = FlatPoints;
    fn deserialize<D: Deserializer<'de>>(self, deserializer: D) -> Result<FlatPoints, D::Error> {
        deserializer.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for Points<'_> {
    type Value = FlatPoints;
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("an array of points")
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<FlatPoints, A::Error> {
        let mut out = FlatPoints {
            dim: 0,
            coords: Vec::new(),
        };
        let mut points = 0usize;
        loop {
            if points == self.cap {
                if seq.next_element::<de::IgnoredAny>()?.is_some() {
                    return Err(de::Error::custom(format!(
                        "more than the limit of {} {}",
                        count(self.cap as u64),
                        self.limit
                    )));
                }
                break;
            }
            let first = points == 0;
            let seed = Point {
                coords: &mut out.coords,
                dim: if first { None } else { Some(out.dim) },
            };
            let Some(dim) = seq.next_element_seed(seed)? else {
                break;
            };
            if first {
                out.dim = dim;
                let rest = self.expected.saturating_sub(1).saturating_mul(dim);
                out.coords.reserve_exact(rest.min(self.numbers));
            }
            points += 1;
        }
        out.coords.shrink_to_fit();
        Ok(out)
    }
}

/// One point, appended to the shared buffer; yields its length.
struct Point<'a> {
    coords: &'a mut Vec<f64>,
    /// The first point's length, which every other must have.
    dim: Option<usize>,
}

impl<'de> DeserializeSeed<'de> for Point<'_> {
    type Value = usize;
    fn deserialize<D: Deserializer<'de>>(self, deserializer: D) -> Result<usize, D::Error> {
        deserializer.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for Point<'_> {
    type Value = usize;
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("a point: an array of numbers")
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<usize, A::Error> {
        let mut n = 0usize;
        while let Some(v) = seq.next_element::<f64>()? {
            if self.dim.is_some_and(|dim| n == dim) {
                // Count the rest for the message, without keeping them.
                let mut found = n + 1;
                while seq.next_element::<de::IgnoredAny>()?.is_some() {
                    found += 1;
                }
                return Err(self.mismatch(found));
            }
            if !v.is_finite() {
                return Err(de::Error::custom("coordinates must be finite"));
            }
            self.coords.push(v);
            n += 1;
        }
        match self.dim {
            None if n == 0 => Err(de::Error::custom("a point needs at least one coordinate")),
            Some(dim) if n != dim => Err(self.mismatch(n)),
            _ => Ok(n),
        }
    }
}

impl Point<'_> {
    fn mismatch<E: de::Error>(&self, found: usize) -> E {
        E::custom(format!(
            "has {found} coordinates, the first point has {}",
            self.dim.unwrap_or(0)
        ))
    }
}

/// The kind a spec names, read without building anything else: the first
/// pass over a body, which also finds any syntax error in all of it.
#[derive(Debug, Clone, PartialEq)]
pub enum KindField {
    /// The body is valid JSON but not an object.
    NotAnObject,
    Missing,
    NotAString,
    Named(String),
}

impl<'de> Deserialize<'de> for KindField {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct Probe;
        impl<'de> Visitor<'de> for Probe {
            type Value = KindField;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a job spec")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<KindField, A::Error> {
                let mut kind = KindField::Missing;
                while let Some(key) = map.next_key::<std::borrow::Cow<'de, str>>()? {
                    if key == "kind" {
                        kind = match map.next_value::<KindValue>()? {
                            KindValue(Some(name)) => KindField::Named(name),
                            KindValue(None) => KindField::NotAString,
                        };
                    } else {
                        map.next_value::<de::IgnoredAny>()?;
                    }
                }
                Ok(kind)
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<KindField, A::Error> {
                while seq.next_element::<de::IgnoredAny>()?.is_some() {}
                Ok(KindField::NotAnObject)
            }
            fn visit_bool<E: de::Error>(self, _: bool) -> Result<KindField, E> {
                Ok(KindField::NotAnObject)
            }
            fn visit_i64<E: de::Error>(self, _: i64) -> Result<KindField, E> {
                Ok(KindField::NotAnObject)
            }
            fn visit_u64<E: de::Error>(self, _: u64) -> Result<KindField, E> {
                Ok(KindField::NotAnObject)
            }
            fn visit_f64<E: de::Error>(self, _: f64) -> Result<KindField, E> {
                Ok(KindField::NotAnObject)
            }
            fn visit_str<E: de::Error>(self, _: &str) -> Result<KindField, E> {
                Ok(KindField::NotAnObject)
            }
            fn visit_unit<E: de::Error>(self) -> Result<KindField, E> {
                Ok(KindField::NotAnObject)
            }
        }
        deserializer.deserialize_any(Probe)
    }
}

/// `kind`'s value: a string, or anything else skipped unread.
struct KindValue(Option<String>);

impl<'de> Deserialize<'de> for KindValue {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct Value;
        impl<'de> Visitor<'de> for Value {
            type Value = KindValue;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a string")
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<KindValue, E> {
                Ok(KindValue(Some(echo(v))))
            }
            fn visit_bool<E: de::Error>(self, _: bool) -> Result<KindValue, E> {
                Ok(KindValue(None))
            }
            fn visit_i64<E: de::Error>(self, _: i64) -> Result<KindValue, E> {
                Ok(KindValue(None))
            }
            fn visit_u64<E: de::Error>(self, _: u64) -> Result<KindValue, E> {
                Ok(KindValue(None))
            }
            fn visit_f64<E: de::Error>(self, _: f64) -> Result<KindValue, E> {
                Ok(KindValue(None))
            }
            fn visit_unit<E: de::Error>(self) -> Result<KindValue, E> {
                Ok(KindValue(None))
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<KindValue, A::Error> {
                while seq.next_element::<de::IgnoredAny>()?.is_some() {}
                Ok(KindValue(None))
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<KindValue, A::Error> {
                while map
                    .next_entry::<de::IgnoredAny, de::IgnoredAny>()?
                    .is_some()
                {}
                Ok(KindValue(None))
            }
        }
        deserializer.deserialize_any(Value)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::study::error::deserialize_slice;

    fn raw(text: &str) -> Box<RawValue> {
        RawValue::from_string(text.to_owned()).expect("JSON")
    }

    #[test]
    fn numbers_are_read_compactly_and_stop_at_the_cap() {
        assert_eq!(
            read_numbers(&raw("[1, 2.5, -3e2]"), "/x", 10, "--max").expect("ok"),
            [1.0, 2.5, -300.0]
        );
        let e = read_numbers(&raw("[1, 2, 3, 4]"), "/series/t", 3, "--max-analyze-points")
            .expect_err("over");
        assert_eq!(e.errors[0].pointer, "/series/t");
        assert!(e.errors[0].reason.contains("limit of 3"), "{e}");
        let e = read_numbers(&raw("[1, \"a\"]"), "/series/x", 3, "--max").expect_err("bad");
        assert_eq!(e.errors[0].pointer, "/series/x/1");
        let e = read_numbers(&raw("{}"), "/series/x", 3, "--max").expect_err("bad");
        assert_eq!(e.errors[0].pointer, "/series/x");
    }

    #[test]
    fn points_are_flat_and_checked_point_by_point() {
        let p = read_points(&raw("[[0, 1], [2, 3], [4, 5]]"), "/points", 10, "--m").expect("ok");
        assert_eq!((p.dim, p.len()), (2, 3));
        assert_eq!(p.coords, [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        for (text, pointer, words) in [
            (
                "[[0, 1], [2]]",
                "/points/1",
                "has 1 coordinates, the first point has 2",
            ),
            ("[[0, 1], [2, 3, 4, 5]]", "/points/1", "has 4 coordinates"),
            ("[[]]", "/points/0", "at least one coordinate"),
            ("[[0], 3]", "/points/1", "invalid type"),
            ("[[0], [1], [2]]", "/points", "limit of 2"),
        ] {
            let e = read_points(&raw(text), "/points", 2, "--m").expect_err(text);
            assert_eq!(e.errors[0].pointer, pointer, "{text}: {e}");
            assert!(e.errors[0].reason.contains(words), "{text}: {e}");
        }
    }

    #[test]
    fn capped_lists_and_model_objects_refuse_what_is_too_big() {
        let ok: Capped<String, 2> = deserialize_slice(br#"["a", "b"]"#, "/o").expect("ok");
        assert_eq!(ok.0, ["a", "b"]);
        let e =
            deserialize_slice::<Capped<String, 2>>(br#"["a", "b", "c"]"#, "/o").expect_err("over");
        assert_eq!(e.errors[0].pointer, "/o");
        let model: ModelObject =
            deserialize_slice(br#"{"type": "duffing", "F": 0.4}"#, "/model").expect("ok");
        assert_eq!(model.0["F"], 0.4);
        let e = deserialize_slice::<ModelObject>(br#"{"type": "duffing", "F": [1, 2]}"#, "/model")
            .expect_err("not a scalar");
        assert_eq!(e.errors[0].pointer, "/model/F");
        let many: String = (0..=MAX_MODEL_FIELDS)
            .map(|i| format!("\"p{i}\": 1"))
            .collect::<Vec<_>>()
            .join(",");
        let e = deserialize_slice::<ModelObject>(format!("{{{many}}}").as_bytes(), "/model")
            .expect_err("too many");
        assert!(e.errors[0].reason.contains("at most"), "{e}");
    }

    #[test]
    fn the_kind_probe_reads_only_the_kind() {
        let probe = |text: &str| deserialize_slice::<KindField>(text.as_bytes(), "");
        assert_eq!(
            probe(r#"{"points": [[1, 2]], "kind": "analyze"}"#).expect("ok"),
            KindField::Named("analyze".into())
        );
        assert_eq!(probe(r#"{"model": {}}"#).expect("ok"), KindField::Missing);
        assert_eq!(
            probe(r#"{"kind": [1]}"#).expect("ok"),
            KindField::NotAString
        );
        assert_eq!(probe("[1, 2]").expect("ok"), KindField::NotAnObject);
        assert!(probe(r#"{"kind": "simulate","#).is_err());
        assert!(probe(r#"{} x"#).is_err(), "trailing characters");
    }
}
