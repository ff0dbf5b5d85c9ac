//! The one error type of the core. Messages are lower-case, name what failed and the
//! offending value, and where they can, say how to fix it (STYLE.md, principle 4).
//!
//! Adapters (CLI, REST, gRPC) map [`Error`] to their own status codes with one exhaustive
//! `match` each; [`Error::field`] names the offending input field for a `{error: {field}}` body.

use thiserror::Error as ThisError;

/// Everything that can go wrong between raw input and a [`crate::Solution`].
#[derive(Debug, Clone, ThisError, PartialEq)]
pub enum Error {
    /// The input is malformed or out of range; `field` is a JSON-path-like name such as
    /// `track.points[17].x_m` or `vehicle.accel_mps2`.
    #[error("invalid {field}: {message}")]
    InvalidInput {
        /// Which input field is wrong, e.g. `options.step_m`.
        field: String,
        /// What is wrong with it, including the value.
        message: String,
    },
    /// The track cannot hold the vehicle: somewhere its width is below the vehicle width plus
    /// twice the margin, so no line can stay inside the limits.
    #[error("infeasible track: {message}")]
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

impl Error {
    /// Shorthand for [`Error::InvalidInput`].
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Error {
        Error::InvalidInput {
            field: field.into(),
            message: message.into(),
        }
    }

    /// The input field the error is about, if it is about one.
    pub fn field(&self) -> Option<&str> {
        match self {
            Error::InvalidInput { field, .. } => Some(field),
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

/// `value` finite and in `range`, else an error naming `field` with the range and `unit`.
pub(crate) fn in_range(
    field: &str,
    value: f64,
    range: &std::ops::RangeInclusive<f64>,
    unit: &str,
) -> Result<()> {
    if value.is_finite() && range.contains(&value) {
        Ok(())
    } else {
        Err(Error::invalid(
            field,
            format!(
                "must be between {} and {} {unit}, got {}",
                range.start(),
                range.end(),
                num(value)
            ),
        ))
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

/// Result with the core's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
