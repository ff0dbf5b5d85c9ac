//! The request schema, defined once: every field of [`VehicleParams`](crate::VehicleParams),
//! [`OptionsParams`](crate::OptionsParams) and [`EvaluateParams`](crate::options::EvaluateParams)
//! is declared in one `params!` block with its type, default, documentation, kind and bound.
//! From that one declaration come the struct (with serde), its `Default`, its range checks and
//! its [`Field`] table; the CLI flags, the query string, the OpenAPI document and the
//! documentation tests are built from the table, and every wire decodes into the struct with
//! serde ([`decode`]), so a field, a default or a bound lives in one place.
//!
//! Adding an option: one line in the `params!` block of `options.rs` (plus its use in the
//! core, and its line in `proto/raceline/v1/raceline.proto`, which a test compares with the
//! table). An option that only one objective reads is declared with `only "<objective>"`
//! (its [`Field::only`]): a problem under another objective reads its default instead
//! (`read_under`), so that option is no part of the other problem's stage-cache key.

use std::ops::RangeInclusive;

use serde::de::DeserializeOwned;
use serde_json::{Map, Value};

use crate::error::{in_range, Error, FieldPath, Invalid, Result};

/// How a field is written, checked and parsed from text (a CLI flag, a query parameter).
#[derive(Debug, Clone, PartialEq)]
pub enum Kind {
    /// A real number in `unit`, inside `range` when it has one.
    Number {
        /// The unit (`m`, `m/s`, `m/s²`, `fraction`).
        unit: &'static str,
        /// The accepted values; `None` when the bound depends on other fields (documented).
        range: Option<RangeInclusive<f64>>,
    },
    /// A non-negative count inside `range`.
    Count {
        /// The accepted values.
        range: RangeInclusive<usize>,
    },
    /// One of a fixed set of names (a snake_case enum).
    Choice(&'static [&'static str]),
    /// A stretch of the lap, `{s_start_m, s_end_m}`; as text `START:END` (metres).
    Section,
    /// A list of at most `max` limit overrides `{s_start_m, s_end_m, left_m, right_m}`; as
    /// text one `START:END:LEFT:RIGHT` per occurrence (the CLI's repeatable `--limit`).
    Limits {
        /// The most overrides one request may carry.
        max: usize,
    },
    /// A spline document (`{degree, periodic, knots, control_points}`); as text the path of
    /// a file holding one (CLI only).
    Spline,
}

/// One field of a request section.
#[derive(Debug, Clone, PartialEq)]
pub struct Field {
    /// The name on every wire (JSON member, query parameter, CLI flag with `-` for `_`).
    pub name: &'static str,
    /// Its documentation (the doc comment of the struct field).
    pub doc: &'static str,
    /// How it is written and checked.
    pub kind: Kind,
    /// The wire name of the only objective that reads it (`only "lap_time"` in its
    /// declaration), if one alone does: a problem under another objective sets it to its
    /// default (`read_under`), so it is no part of that problem's stage-cache key.
    pub only: Option<&'static str>,
}

impl Field {
    /// The documentation as one line of text.
    pub fn text(&self) -> String {
        let lines: Vec<&str> = self.doc.lines().map(str::trim).collect();
        lines.join(" ").trim().to_string()
    }

    /// The first sentence of the documentation, for a one-line help.
    pub fn summary(&self) -> String {
        let text = self.text();
        match text.find(". ") {
            Some(i) => text[..i].to_string(),
            None => text.trim_end_matches('.').to_string(),
        }
    }

    /// The accepted values in words (`between 0.01 and 1000 m/s²`), if the kind has a bound.
    pub fn bound(&self) -> Option<String> {
        match &self.kind {
            Kind::Number {
                unit,
                range: Some(r),
            } => Some(format!("{} to {} {unit}", r.start(), r.end())),
            Kind::Count { range } => Some(format!("{} to {}", range.start(), range.end())),
            Kind::Choice(names) => Some(names.join(" | ")),
            Kind::Limits { max } => Some(format!("at most {max}")),
            _ => None,
        }
    }

    /// The field's value from `text` (a CLI flag or a query parameter): a number, a count, a
    /// name, `START:END` or `START:END:LEFT:RIGHT`; a spline is the path of its file.
    pub fn parse_text(&self, text: &str) -> std::result::Result<Value, String> {
        let number = |p: &str, form: &str| match p.trim().parse::<f64>() {
            Ok(x) if x.is_finite() => Ok(x),
            // `nan`, `inf`: numbers to Rust, refused in the words of every non-finite input
            Ok(x) => Err(Invalid::NotFinite { value: x }.to_string()),
            Err(_) => Err(expected(form, format_args!("{p:?}"))),
        };
        let numbers = |count: usize, form: &str| -> std::result::Result<Vec<f64>, String> {
            let parts: Vec<&str> = text.split(':').collect();
            if parts.len() != count {
                return Err(expected(form, format_args!("{text:?}")));
            }
            parts.iter().map(|p| number(p, form)).collect()
        };
        match &self.kind {
            Kind::Number { .. } => number(text, NUMBER).map(Value::from),
            Kind::Count { .. } => text
                .trim()
                .parse::<u64>()
                .map(Value::from)
                .map_err(|_| expected(COUNT, format_args!("{text:?}"))),
            Kind::Choice(names) => {
                if names.contains(&text) {
                    Ok(Value::from(text))
                } else {
                    Err(unknown_choice(format_args!("{text:?}"), names))
                }
            }
            Kind::Section => {
                let v = numbers(2, SECTION_TEXT)?;
                Ok(serde_json::json!({ "s_start_m": v[0], "s_end_m": v[1] }))
            }
            Kind::Limits { .. } => {
                let v = numbers(4, LIMIT_TEXT)?;
                Ok(serde_json::json!({
                    "s_start_m": v[0], "s_end_m": v[1], "left_m": v[2], "right_m": v[3]
                }))
            }
            Kind::Spline => Ok(Value::from(text)),
        }
    }

    /// Whether `value`, the field's member in a JSON request (REST, gRPC's proto3 JSON), is
    /// of the field's kind, refused in [`Field::parse_text`]'s words: a flag, a query
    /// parameter and a JSON member given the wrong kind of value read alike, and no Rust
    /// type (`usize`, `struct Section`) reaches a client. `null` is the default, as serde
    /// reads it; the bounds are the checked type's ([`Params::check_bounds`]), and a
    /// spline document's members are its own check's.
    pub fn check_json(&self, value: &Value) -> std::result::Result<(), String> {
        let takes = |fits: bool, form: &str| match fits || value.is_null() {
            true => Ok(()),
            false => Err(expected(form, value)),
        };
        match &self.kind {
            Kind::Number { .. } => takes(value.is_number(), NUMBER),
            Kind::Count { .. } => takes(value.is_u64(), COUNT),
            Kind::Choice(names) => match value.as_str() {
                Some(name) if !names.contains(&name) => Err(unknown_choice(value, names)),
                Some(_) => Ok(()),
                None => takes(false, &format!("one of {}", names.join(", "))),
            },
            Kind::Section => takes(value.is_object(), "an object {s_start_m, s_end_m}"),
            Kind::Limits { .. } => takes(
                value.is_array(),
                "a list of {s_start_m, s_end_m, left_m, right_m}",
            ),
            Kind::Spline => takes(
                value.is_object(),
                "a spline document {degree, periodic, knots, control_points}",
            ),
        }
    }
}

/// What a number field takes, in a refusal.
const NUMBER: &str = "a number";
/// What a count field takes, in a refusal.
const COUNT: &str = "a whole number";
/// What a section takes as text, in a refusal.
const SECTION_TEXT: &str = "START:END in metres";
/// What a limit override takes as text, in a refusal.
const LIMIT_TEXT: &str = "START:END:LEFT:RIGHT in metres";

/// The refusal of a value of the wrong kind, on every wire: `expected {form}, got {got}`.
fn expected(form: &str, got: impl std::fmt::Display) -> String {
    format!("expected {form}, got {got}")
}

/// The refusal of a name that is not one of a choice's `names`.
fn unknown_choice(got: impl std::fmt::Display, names: &[&str]) -> String {
    format!("unknown value {got}; use one of {}", names.join(", "))
}

/// A request section declared with `params!`: its wire name and its field table.
pub trait Params: Default + serde::Serialize + DeserializeOwned {
    /// The section's name in a request (`vehicle`, `options`), the prefix of its error fields.
    const SECTION: &'static str;
    /// Every field, in declaration order.
    const FIELDS: &'static [Field];

    /// Check every field against its declared bound (the cross-field checks are the checked
    /// type's own).
    fn check_bounds(&self) -> Result<()>;

    /// The field called `name`, if there is one.
    fn field(name: &str) -> Option<&'static Field> {
        Self::FIELDS.iter().find(|f| f.name == name)
    }

    /// The default of every field as JSON (`null` where the default depends on the track).
    fn defaults() -> Map<String, Value> {
        match serde_json::to_value(Self::default()) {
            Ok(Value::Object(map)) => map,
            _ => Map::new(),
        }
    }
}

/// A field value that `params!` checks against its [`Kind`]'s bound.
pub trait Bounded {
    /// Check `self` against `kind`'s bound; `field` names it in the error.
    fn check_bound(&self, field: &str, kind: &Kind) -> Result<()>;
}

impl Bounded for f64 {
    fn check_bound(&self, field: &str, kind: &Kind) -> Result<()> {
        match kind {
            Kind::Number {
                unit,
                range: Some(r),
            } => in_range(field, *self, r, unit),
            _ if !self.is_finite() => Err(Error::not_finite(field, *self)),
            _ => Ok(()),
        }
    }
}

impl Bounded for usize {
    fn check_bound(&self, field: &str, kind: &Kind) -> Result<()> {
        match kind {
            Kind::Count { range } if !range.contains(self) => Err(Error::InvalidInput {
                field: field.into(),
                reason: Invalid::OutOfRange {
                    value: *self as f64,
                    min: *range.start() as f64,
                    max: *range.end() as f64,
                    unit: "",
                },
            }),
            _ => Ok(()),
        }
    }
}

impl<T: Bounded> Bounded for Option<T> {
    fn check_bound(&self, field: &str, kind: &Kind) -> Result<()> {
        match self {
            Some(v) => v.check_bound(field, kind),
            None => Ok(()),
        }
    }
}

/// Values whose checks are not a range (enums, sections, lists, splines): checked by their
/// own types.
macro_rules! unbounded {
    ($($t:ty),*) => { $(impl $crate::schema::Bounded for $t {
        fn check_bound(&self, _: &str, _: &$crate::schema::Kind) -> $crate::error::Result<()> {
            Ok(())
        }
    })* };
}
pub(crate) use unbounded;

/// Declare a request section once: the struct (serde, `default`, unknown fields refused), its
/// `Default`, its [`Field`] table and its bound checks ([`Params`]).
///
/// ```text
/// params! {
///     /// docs of the struct
///     pub struct VehicleParams in "vehicle" {
///         /// docs of the field (its help and OpenAPI description)
///         accel_mps2: f64 = 10.0, Kind::Number { unit: "m/s²", range: Some(ACCEL_RANGE_MPS2) };
///     }
/// }
/// ```
macro_rules! params {
    (
        $(#[$meta:meta])*
        pub struct $name:ident in $section:literal {
            $(
                $(#[doc = $doc:literal])*
                $field:ident : $ty:ty = $default:expr, $kind:expr $(, only $only:literal)?;
            )*
        }
    ) => {
        $(#[$meta])*
        #[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
        #[serde(default, deny_unknown_fields)]
        pub struct $name {
            $(
                $(#[doc = $doc])*
                pub $field: $ty,
            )*
        }

        impl Default for $name {
            fn default() -> Self {
                $name { $($field: $default,)* }
            }
        }

        impl $name {
            /// A copy with every field declared `only` under another objective than
            /// `objective` (a wire name) set to its default: what a problem under `objective`
            /// reads of these options, so one that differs only in the other objective's
            /// options has the same key.
            #[allow(unused_variables, unused_mut)]
            pub fn read_under(&self, objective: &str) -> Self {
                let mut read = self.clone();
                $($(
                    if $only != objective {
                        read.$field = $default;
                    }
                )?)*
                read
            }
        }

        impl $crate::schema::Params for $name {
            const SECTION: &'static str = $section;
            const FIELDS: &'static [$crate::schema::Field] = &[
                $($crate::schema::Field {
                    name: stringify!($field),
                    doc: concat!($($doc, "\n",)*),
                    kind: $kind,
                    only: $crate::schema::only!($($only)?),
                },)*
            ];

            fn check_bounds(&self) -> $crate::error::Result<()> {
                use $crate::schema::Bounded;
                $(
                    self.$field.check_bound(
                        concat!($section, ".", stringify!($field)),
                        &$kind,
                    )?;
                )*
                Ok(())
            }
        }
    };
}
pub(crate) use params;

/// A field's [`Field::only`], from its optional `only` clause.
macro_rules! only {
    () => {
        None
    };
    ($objective:literal) => {
        Some($objective)
    };
}
pub(crate) use only;

/// Declare a wire enum once: its variants with their snake_case names, its default, serde,
/// `Display` (the name) and the list of names for the [`Field`] table.
macro_rules! wire_enum {
    (
        $(#[$meta:meta])*
        pub enum $name:ident {
            $(
                $(#[doc = $doc:literal])*
                $variant:ident = $wire:literal,
            )*
        } default $default:ident
    ) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
        pub enum $name {
            $(
                $(#[doc = $doc])*
                #[serde(rename = $wire)]
                $variant,
            )*
        }

        impl $name {
            /// Every value's wire name.
            pub const NAMES: &'static [&'static str] = &[$($wire),*];

            /// The wire name.
            pub fn as_str(&self) -> &'static str {
                match self { $($name::$variant => $wire,)* }
            }
        }

        impl Default for $name {
            fn default() -> Self {
                $name::$default
            }
        }

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.as_str())
            }
        }

        $crate::schema::unbounded!($name);
    };
}
pub(crate) use wire_enum;

/// Decode `T` from a JSON value, naming the offending field (`prefix` + path) on error; the
/// one decoder of every wire (REST body and query, gRPC via proto3 JSON, CLI flags).
pub fn decode<T: DeserializeOwned>(prefix: &str, value: Value) -> Result<T> {
    decode_with(prefix, value)
}

/// [`decode`] over any serde_json deserializer (a byte slice or a value).
pub fn decode_with<'de, T, D>(prefix: &str, de: D) -> Result<T>
where
    T: serde::Deserialize<'de>,
    D: serde::Deserializer<'de, Error = serde_json::Error>,
{
    serde_path_to_error::deserialize(de).map_err(|e| {
        let mut field = if prefix.is_empty() {
            FieldPath::default()
        } else {
            FieldPath::from(prefix)
        };
        for segment in e.path().iter() {
            field = match segment {
                serde_path_to_error::Segment::Seq { index } => field.index(*index),
                serde_path_to_error::Segment::Map { key } => field.key(key),
                serde_path_to_error::Segment::Enum { variant } => field.key(variant),
                serde_path_to_error::Segment::Unknown => field,
            };
        }
        let inner = e.into_inner();
        if inner.is_syntax() || inner.is_eof() {
            return Error::invalid("body", format!("malformed JSON: {inner}"));
        }
        let message = inner.to_string();
        // serde_json names a missing or repeated key only in its message (our own tables refuse
        // unknown ones before serde sees them): add it to the path.
        for marker in ["unknown field `", "missing field `", "duplicate field `"] {
            if let Some(rest) = message.split(marker).nth(1) {
                let name = rest.split('`').next().unwrap_or("");
                let last = field.segments().last();
                if !name.is_empty() && last != Some(&crate::error::Segment::Key(name.into())) {
                    field = field.key(name);
                }
            }
        }
        if field.is_empty() {
            field = FieldPath::root("body");
        }
        let message = match message.rfind(" at line ") {
            Some(i) => message[..i].to_string(),
            None => message,
        };
        Error::invalid(field, plain(message))
    })
}

/// serde's refusal of a value of the wrong type (`invalid type: string "a", expected f64`)
/// in the words of [`expected`] (`expected a number, got "a"`), as a member a table does not
/// describe (a track point's `x_m`, a section's `s_start_m`) is refused: a client reads no
/// Rust type. Any other message is kept as serde wrote it.
fn plain(message: String) -> String {
    let Some((got, want)) = message
        .strip_prefix("invalid type: ")
        .or_else(|| message.strip_prefix("invalid value: "))
        .and_then(|rest| rest.split_once(", expected "))
    else {
        return message;
    };
    let want = match want {
        "f64" | "f32" => NUMBER,
        "usize" | "u64" | "u32" | "u16" | "u8" | "isize" | "i64" | "i32" => COUNT,
        "a sequence" => "a list",
        "a boolean" => "true or false",
        w if w.starts_with("struct ") => "an object",
        w => w,
    };
    let quoted = |kind: &str| {
        got.strip_prefix(kind)
            .and_then(|g| g.strip_prefix('`'))
            .and_then(|g| g.strip_suffix('`'))
    };
    let got = match got {
        "map" => "an object",
        "sequence" => "a list",
        g => g
            .strip_prefix("string ")
            .or_else(|| quoted("integer "))
            .or_else(|| quoted("floating point "))
            .or_else(|| quoted("boolean "))
            .unwrap_or(g),
    };
    expected(want, got)
}

/// Decode a request section declared with `params!`: an unknown field is refused by the
/// table (naming every field it has), a value of the wrong kind by its field
/// ([`Field::check_json`]), then serde decodes the types; the bounds are the checked type's
/// to check ([`Params::check_bounds`]). `None` is the defaults.
pub fn decode_section<P: Params>(value: Option<Value>) -> Result<P> {
    let Some(value) = value else {
        return Ok(P::default());
    };
    let Value::Object(map) = &value else {
        let form = format!("an object of {} fields", P::SECTION);
        return Err(Error::invalid(P::SECTION, expected(&form, &value)));
    };
    for (k, v) in map {
        let Some(field) = P::field(k) else {
            return Err(Error::InvalidInput {
                field: FieldPath::root(P::SECTION).key(k),
                reason: Invalid::UnknownField {
                    name: k.clone(),
                    expected: P::FIELDS.iter().map(|f| f.name).collect(),
                },
            });
        };
        field
            .check_json(v)
            .map_err(|why| Error::invalid(FieldPath::root(P::SECTION).key(k), why))?;
    }
    decode(P::SECTION, value)
}

/// A field's name in a query string and on the command line: `limit` (repeatable) for
/// `limits`, else the field's name.
pub fn text_name(field: &Field) -> &'static str {
    if matches!(field.kind, Kind::Limits { .. }) {
        "limit"
    } else {
        field.name
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::options::OptionsParams;
    use crate::vehicle::VehicleParams;
    use serde_json::json;

    fn refusal(result: Result<impl std::fmt::Debug>) -> (String, String) {
        match result {
            Err(Error::InvalidInput { field, reason }) => (field.to_string(), reason.to_string()),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_value_of_the_wrong_kind_reads_alike_as_a_flag_and_as_a_json_member() {
        let fields = VehicleParams::FIELDS.iter().chain(OptionsParams::FIELDS);
        let mut checked = 0;
        for field in fields {
            let (text, member) = match field.kind {
                Kind::Number { .. } => ("east", json!("east")),
                Kind::Choice(_) => ("circle", json!("circle")),
                // a count's text is quoted, its JSON member a number
                Kind::Count { .. } => ("-1", json!(-1)),
                _ => continue,
            };
            let flag = field.parse_text(text).unwrap_err();
            let json = field.check_json(&member).unwrap_err();
            assert_eq!(
                flag.replace('"', ""),
                json.replace('"', ""),
                "{}",
                field.name
            );
            assert!(field.check_json(&Value::Null).is_ok(), "{}", field.name);
            checked += 1;
        }
        assert!(checked > 10, "{checked} fields");
    }

    #[test]
    fn a_non_finite_flag_is_refused_in_the_words_of_every_non_finite_input() {
        // Rust parses `nan` and `inf` as numbers: the refusal is the core's, not "expected
        // a number", which a CLI user had typed
        let fields = VehicleParams::FIELDS.iter().chain(OptionsParams::FIELDS);
        let mut checked = 0;
        for field in fields {
            let (texts, said): (&[&str], &[&str]) = match field.kind {
                Kind::Number { .. } => (&["nan", "inf", "-infinity"], &["NaN", "inf", "-inf"]),
                Kind::Section => (&["nan:10"], &["NaN"]),
                Kind::Limits { .. } => (&["0:10:inf:-1"], &["inf"]),
                _ => continue,
            };
            for (text, value) in texts.iter().zip(said) {
                assert_eq!(
                    field.parse_text(text),
                    Err(format!("must be finite, got {value}")),
                    "{} {text}",
                    field.name
                );
            }
            checked += 1;
        }
        assert!(checked > 10, "{checked} fields");
    }

    #[test]
    fn a_section_that_is_no_object_or_a_member_of_the_wrong_kind_is_refused_by_its_field() {
        let (field, message) = refusal(decode_section::<VehicleParams>(Some(json!(5))));
        assert_eq!(field, "vehicle");
        assert_eq!(message, "expected an object of vehicle fields, got 5");
        let given = json!({ "iterations": 1.5 });
        let (field, message) = refusal(decode_section::<OptionsParams>(Some(given)));
        assert_eq!(field, "options.iterations");
        assert_eq!(message, "expected a whole number, got 1.5");
        let given = json!({ "section": [0, 10] });
        let (field, message) = refusal(decode_section::<OptionsParams>(Some(given)));
        assert_eq!(field, "options.section");
        assert_eq!(
            message,
            "expected an object {s_start_m, s_end_m}, got [0,10]"
        );
    }

    #[test]
    fn serdes_refusal_of_a_member_no_table_describes_names_no_rust_type() {
        #[derive(Debug, serde::Deserialize)]
        #[allow(dead_code)]
        struct Point {
            x_m: f64,
            count: usize,
            on: bool,
            inner: Option<Inner>,
        }
        #[derive(Debug, serde::Deserialize)]
        #[allow(dead_code)]
        struct Inner {
            a: f64,
        }
        let point = |edit: Value| {
            let mut p = json!({ "x_m": 1.0, "count": 2, "on": true });
            p.as_object_mut()
                .unwrap()
                .extend(edit.as_object().unwrap().clone());
            refusal(decode::<Vec<Point>>("points", json!([p])))
        };
        for (edit, field, message) in [
            (
                json!({"x_m": "east"}),
                "x_m",
                r#"expected a number, got "east""#,
            ),
            (
                json!({"x_m": {}}),
                "x_m",
                "expected a number, got an object",
            ),
            (
                json!({"count": -1}),
                "count",
                "expected a whole number, got -1",
            ),
            (
                json!({"count": 2.5}),
                "count",
                "expected a whole number, got 2.5",
            ),
            (json!({"on": 1}), "on", "expected true or false, got 1"),
            (
                json!({"count": [1]}),
                "count",
                "expected a whole number, got a list",
            ),
            (json!({"inner": 5}), "inner", "expected an object, got 5"),
        ] {
            assert_eq!(point(edit), (format!("points[0].{field}"), message.into()));
        }
        // another refusal is serde's own
        let (_, message) = point(json!({"x_m": null, "extra": 1}));
        assert!(message.contains("null"), "{message}");
    }
}
