//! The result document: what `raceline optimize --json` prints and what the service returns.

use serde::{Deserialize, Serialize};

use crate::metrics::Metrics;

/// A cubic B-spline as data. Periodic (closed tracks): `knots` has S+1 increasing values
/// `t_0..t_S`, the period is `t_S − t_0`, and basis i (control point i) is supported on
/// `[t_i, t_{i+4}]` with the knots extended periodically (`t_{k+S} = t_k + period`). Clamped
/// (open tracks, `periodic: false`): S+4 knots with the first and last repeated four times;
/// the curve starts at the first control point and ends at the last. The parameter is in
/// metres of the reference line's chord length, so `|T'| ≈ 1`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SplineDoc {
    /// Always 3.
    pub degree: usize,
    /// Whether the spline is periodic (closed track).
    pub periodic: bool,
    /// Knot vector (see the type's docs), m.
    pub knots: Vec<f64>,
    /// Control points `[x_m, y_m]`.
    pub control_points: Vec<[f64; 2]>,
}

/// A discretized line, one entry per station, in TUM's names and conventions.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Path {
    /// Arc length from the start, m.
    pub s_m: Vec<f64>,
    /// x, m.
    pub x_m: Vec<f64>,
    /// y, m.
    pub y_m: Vec<f64>,
    /// Heading in TUM's convention: 0 = north (+y), positive counter-clockwise, in (−π, π].
    pub psi_rad: Vec<f64>,
    /// Curvature, positive in left turns, rad/m.
    pub kappa_radpm: Vec<f64>,
    /// Speed, m/s.
    pub vx_mps: Vec<f64>,
    /// Longitudinal acceleration towards the next station, m/s².
    pub ax_mps2: Vec<f64>,
    /// Signed lateral offset from the track's centre line, positive left, m.
    pub n_m: Vec<f64>,
}

impl Path {
    /// Every column with its name, in the order of the fields.
    pub fn columns(&self) -> [(&'static str, &[f64]); 8] {
        [
            ("path.s_m", &self.s_m),
            ("path.x_m", &self.x_m),
            ("path.y_m", &self.y_m),
            ("path.psi_rad", &self.psi_rad),
            ("path.kappa_radpm", &self.kappa_radpm),
            ("path.vx_mps", &self.vx_mps),
            ("path.ax_mps2", &self.ax_mps2),
            ("path.n_m", &self.n_m),
        ]
    }
}

/// The reference (centre) line's result, for comparison.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Reference {
    /// Metrics of the fitted centre line under the same vehicle.
    pub metrics: Metrics,
}

/// What the solver did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SolverReport {
    /// `solved`, or `max_iterations` when the iteration cap stopped it.
    pub status: String,
    /// QP solves, screening rounds included.
    pub qp_count: usize,
    /// Gauss–Newton iterations (re-linearizations).
    pub iterations: usize,
    /// QP decision variables.
    pub variables: usize,
    /// Track-limit rows in the last QP (after screening; trust-region rows not counted).
    pub constraints: usize,
    /// Candidate track-limit rows (stations × 2 sides + dense-check cuts).
    pub candidate_constraints: usize,
    /// True `∫κ² ds` after each accepted iteration, the reference first.
    pub objective_history: Vec<f64>,
    /// Wall-clock of each QP (assembly, solver setup and solve), ms.
    pub qp_solve_ms: Vec<f64>,
}

/// Wall-clock per stage, ms.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Timings {
    /// Reference fit, knot placement and stations.
    pub fit: f64,
    /// All QP formulation, solves and dense checks.
    pub qp: f64,
    /// Resampling, velocity profiles and metrics.
    pub qss: f64,
    /// Everything.
    pub total: f64,
}

/// The result of `optimize`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Solution {
    /// The optimized spline.
    pub spline: SplineDoc,
    /// The optimized line, resampled at `step_m`.
    pub path: Path,
    /// Metrics of the optimized line.
    pub metrics: Metrics,
    /// The reference line's metrics.
    pub reference: Reference,
    /// Solver report.
    pub solver: SolverReport,
    /// Stage timings.
    pub timings_ms: Timings,
    /// Largest amount by which the final spline enters the band of half the vehicle width
    /// plus the margin along the input edges, on a dense (0.1 m) check; 0 when it holds.
    pub max_track_limit_violation_m: f64,
    /// Smallest distance from the line to an input edge on the same check, m.
    pub min_edge_distance_m: f64,
    /// With `options.limits`: the largest excursion beyond the custom ranges, m, on a 0.5 m
    /// check of the final spline over their sections (0 when they hold).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_custom_limit_violation_m: Option<f64>,
}

/// The result of `evaluate`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    /// The line resampled at `step_m`.
    pub path: Path,
    /// Its metrics.
    pub metrics: Metrics,
    /// Stage timings (`fit` is the interpolating spline).
    pub timings_ms: Timings,
    /// As in [`Solution`], when a track was given.
    pub max_track_limit_violation_m: Option<f64>,
    /// As in [`Solution`], when a track was given.
    pub min_edge_distance_m: Option<f64>,
}
