//! The one core entry point: [`optimize`] (and [`evaluate`] for a given line). Sync, pure,
//! no I/O: adapters convert, call, convert back.

use std::time::Instant;

use crate::error::Result;
use crate::options::Options;
use crate::solution::{Evaluation, Solution};
use crate::track::{Line, Track};
use crate::vehicle::Vehicle;

/// A checked optimization problem.
#[derive(Debug, Clone, PartialEq)]
pub struct Problem {
    /// The track.
    pub track: Track,
    /// The vehicle.
    pub vehicle: Vehicle,
    /// The options.
    pub options: Options,
}

/// Optimize with no deadline.
pub fn optimize(problem: &Problem) -> Result<Solution> {
    optimize_until(problem, None)
}

/// Optimize, abandoning the job with [`crate::Error::DeadlineExceeded`] past `deadline`
/// (enforced through the QP solver's time limit and between stages).
pub fn optimize_until(problem: &Problem, deadline: Option<Instant>) -> Result<Solution> {
    let _ = (problem, deadline);
    todo!()
}

/// Evaluate a given closed line: periodic interpolating cubic spline through its points,
/// resampled at `step_m`, QSS and metrics; with a track, also the dense limit check.
pub fn evaluate(
    line: &Line,
    track: Option<&Track>,
    vehicle: &Vehicle,
    step_m: f64,
) -> Result<Evaluation> {
    let _ = (line, track, vehicle, step_m);
    todo!()
}
