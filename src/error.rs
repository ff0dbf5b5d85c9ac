//! The one error type of the core. Messages are lower-case, name what failed and the
//! offending value, and where they can, say how to fix it (STYLE.md, principle 4).
//!
//! Adapters (CLI, REST, gRPC) map [`Error`] to their own status codes with one exhaustive
//! `match` each; [`Error::field`] names the offending input field for a `{error: {field}}` body.

use thiserror::Error as ThisError;

/// Everything that can go wrong between raw input and a [`crate::Solution`].
#[derive(Debug, Clone, ThisError, PartialEq)]
pub enum Error {
    /// The input is malformed or out of range; `field` is where, as a path
    /// (`track.points[17].x_m`, `vehicle.accel_mps2`), `reason` what is wrong with it.
    #[error("invalid {field}: {reason}")]
    InvalidInput {
        /// Which input field is wrong, e.g. `options.step_m`.
        field: FieldPath,
        /// What is wrong with it, including the value.
        reason: Invalid,
    },
    /// No line fits: somewhere the track is narrower than the vehicle width plus twice the
    /// margin, or no line of the spline keeps the clearance there (or within the custom
    /// ranges); the message says where and why.
    #[error("infeasible: {message}")]
    Infeasible {
        /// Where and by how much.
        message: String,
    },
    /// The QP solver did not reach a usable solution.
    #[error("solver failed: {message}")]
    Solver {
        /// The solver status and context.
        message: String,
    },
    /// The job ran past its deadline (the solver's time limit fired).
    #[error("deadline exceeded after {elapsed_ms:.1} ms (limit {limit_ms:.1} ms)")]
    DeadlineExceeded {
        /// Time spent when the job was abandoned.
        elapsed_ms: f64,
        /// The deadline that was given.
        limit_ms: f64,
    },
}

/// One step of a [`FieldPath`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Segment {
    /// A member of an object: `vehicle`, `accel_mps2`.
    Key(String),
    /// An element of a list: `[17]`.
    Index(usize),
}

/// Where in a request an input error is, e.g. `track.points[17].x_m`: typed, so that an
/// adapter reads the point index ([`FieldPath::point`]) instead of parsing a string.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct FieldPath {
    segments: Vec<Segment>,
    /// The path written out, kept with the segments (adapters put it in every error answer).
    text: String,
}

impl FieldPath {
    /// The path of the member `name` of the request (`track`, `options`).
    pub fn root(name: &str) -> FieldPath {
        FieldPath::default().key(name)
    }

    /// This path, then the member `name`.
    pub fn key(mut self, name: &str) -> FieldPath {
        if !self.text.is_empty() {
            self.text.push('.');
        }
        self.text.push_str(name);
        self.segments.push(Segment::Key(name.to_string()));
        self
    }

    /// This path, then element `i`.
    pub fn index(mut self, i: usize) -> FieldPath {
        self.text.push_str(&format!("[{i}]"));
        self.segments.push(Segment::Index(i));
        self
    }

    /// The segments.
    pub fn segments(&self) -> &[Segment] {
        &self.segments
    }

    /// The path written out: `track.points[17].x_m`.
    pub fn as_str(&self) -> &str {
        &self.text
    }

    /// The index of the point the path is in (`…points[i]…`), if it is in one.
    pub fn point(&self) -> Option<usize> {
        self.segments.windows(2).find_map(|w| match w {
            [Segment::Key(k), Segment::Index(i)] if k == "points" => Some(*i),
            _ => None,
        })
    }

    /// Whether the path is empty (the whole request).
    pub fn is_empty(&self) -> bool {
        self.segments.is_empty()
    }
}

impl std::fmt::Display for FieldPath {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.text)
    }
}

/// A path written as text, as the code names its fields (`options.limits[2]`): split into
/// its members and indices.
impl From<&str> for FieldPath {
    fn from(text: &str) -> FieldPath {
        let mut path = FieldPath::default();
        for part in text.split('.').filter(|p| !p.is_empty()) {
            let mut rest = part;
            if let Some(open) = rest.find('[') {
                path = path.key(&rest[..open]);
                rest = &rest[open..];
                while let Some(stripped) = rest.strip_prefix('[') {
                    let close = stripped.find(']').unwrap_or(stripped.len());
                    match stripped[..close].parse() {
                        Ok(i) => path = path.index(i),
                        Err(_) => path = path.key(&stripped[..close]),
                    }
                    rest = stripped.get(close + 1..).unwrap_or("");
                }
            } else {
                path = path.key(rest);
            }
        }
        path
    }
}

impl From<String> for FieldPath {
    fn from(text: String) -> FieldPath {
        FieldPath::from(text.as_str())
    }
}

impl From<&String> for FieldPath {
    fn from(text: &String) -> FieldPath {
        FieldPath::from(text.as_str())
    }
}

/// What is wrong with an input field.
#[derive(Debug, Clone, PartialEq)]
pub enum Invalid {
    /// A number outside its accepted range (or not finite).
    OutOfRange {
        /// The value given.
        value: f64,
        /// The smallest accepted value.
        min: f64,
        /// The largest accepted value.
        max: f64,
        /// Its unit (empty for counts).
        unit: &'static str,
    },
    /// A number that is NaN or infinite, where every number must be finite (a JSON document
    /// cannot hold one; a CSV line, a gRPC double and a flag can).
    NotFinite {
        /// The value given.
        value: f64,
    },
    /// A field the request section does not have.
    UnknownField {
        /// The name given.
        name: String,
        /// The section's fields.
        expected: Vec<&'static str>,
    },
    /// Anything else, in words (including the value).
    Other(String),
}

impl std::fmt::Display for Invalid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Invalid::OutOfRange {
                value,
                min,
                max,
                unit,
            } => {
                let unit = if unit.is_empty() {
                    String::new()
                } else {
                    format!(" {unit}")
                };
                write!(
                    f,
                    "must be between {min} and {max}{unit}, got {}",
                    num(*value)
                )
            }
            Invalid::NotFinite { value } => write!(f, "must be finite, got {value}"),
            Invalid::UnknownField { name, expected } => write!(
                f,
                "unknown field `{name}`, expected one of {}",
                expected.join(", ")
            ),
            Invalid::Other(message) => f.write_str(message),
        }
    }
}

impl Error {
    /// [`Error::InvalidInput`] for a non-finite `value` at `field` (`Invalid::NotFinite`).
    pub fn not_finite(field: impl Into<FieldPath>, value: f64) -> Error {
        Error::InvalidInput {
            field: field.into(),
            reason: Invalid::NotFinite { value },
        }
    }

    /// Shorthand for [`Error::InvalidInput`] with a reason in words.
    pub fn invalid(field: impl Into<FieldPath>, message: impl Into<String>) -> Error {
        Error::InvalidInput {
            field: field.into(),
            reason: Invalid::Other(message.into()),
        }
    }

    /// The input field the error is about, written as a path, if it is about one.
    pub fn field(&self) -> Option<&str> {
        match self {
            Error::InvalidInput { field, .. } => Some(field.as_str()),
            Error::Infeasible { .. } | Error::Solver { .. } | Error::DeadlineExceeded { .. } => {
                None
            }
        }
    }

    /// A stable machine-readable code: `invalid_input`, `infeasible`, `solver_failed`,
    /// `deadline_exceeded`.
    pub fn code(&self) -> &'static str {
        match self {
            Error::InvalidInput { .. } => "invalid_input",
            Error::Infeasible { .. } => "infeasible",
            Error::Solver { .. } => "solver_failed",
            Error::DeadlineExceeded { .. } => "deadline_exceeded",
        }
    }
}

/// `x` to the millimetre below, for a message's upper bound: the value a client copies from
/// it is then accepted (rounded to the nearest, Hockenheim's lap of 4569.582 m read
/// 4569.6 m, which was refused).
pub(crate) fn mm_below(x: f64) -> f64 {
    (x * 1e3).floor() / 1e3
}

/// `x` to the millimetre above, for a message's lower bound ([`mm_below`]).
pub(crate) fn mm_above(x: f64) -> f64 {
    (x * 1e3).ceil() / 1e3
}

/// `value` finite and in `range`, else an error naming `field` with the range and `unit`.
pub(crate) fn in_range(
    field: &str,
    value: f64,
    range: &std::ops::RangeInclusive<f64>,
    unit: &'static str,
) -> Result<()> {
    if value.is_finite() && range.contains(&value) {
        Ok(())
    } else {
        Err(Error::InvalidInput {
            field: field.into(),
            reason: Invalid::OutOfRange {
                value,
                min: *range.start(),
                max: *range.end(),
                unit,
            },
        })
    }
}

/// A number for a message: as written for ordinary magnitudes, in exponent form beyond
/// them (`1e308`, not three hundred digits).
pub fn num(value: f64) -> String {
    let a = value.abs();
    if value.is_finite() && a != 0.0 && !(1e-4..1e7).contains(&a) {
        format!("{value:e}")
    } else {
        format!("{value}")
    }
}

/// `x` to the millimetre for a message, without trailing zeros (`2.704`, `3`): a derived
/// value such as a step made from a length, which would print seventeen digits.
pub(crate) fn num_mm(x: f64) -> String {
    let text = format!("{x:.3}");
    text.trim_end_matches('0').trim_end_matches('.').to_string()
}

/// Result with the core's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_field_path_is_typed_and_reads_its_point_index() {
        let typed = FieldPath::root("track").key("points").index(3).key("x_m");
        assert_eq!(typed.as_str(), "track.points[3].x_m");
        assert_eq!(typed.point(), Some(3));
        assert_eq!(FieldPath::from("track.points[3].x_m"), typed);
        assert_eq!(FieldPath::from("options.limits[2]").point(), None);
        assert_eq!(FieldPath::root("vehicle").key("accel_mps2").point(), None);
    }

    #[test]
    fn an_out_of_range_value_carries_its_bound_and_the_adapters_format_it() {
        let e = in_range("vehicle.v_max_mps", 2000.0, &(0.1..=1000.0), "m/s").unwrap_err();
        let Error::InvalidInput { field, reason } = &e else {
            panic!("{e}")
        };
        assert_eq!(field.as_str(), "vehicle.v_max_mps");
        assert_eq!(
            reason,
            &Invalid::OutOfRange {
                value: 2000.0,
                min: 0.1,
                max: 1000.0,
                unit: "m/s"
            }
        );
        assert_eq!(
            e.to_string(),
            "invalid vehicle.v_max_mps: must be between 0.1 and 1000 m/s, got 2000"
        );
    }
}
