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
    /// How many numbers the columns hold (for a cache's weight).
    pub fn numbers(&self) -> usize {
        let Path {
            s_m,
            x_m,
            y_m,
            psi_rad,
            kappa_radpm,
            vx_mps,
            ax_mps2,
            n_m,
        } = self;
        [s_m, x_m, y_m, psi_rad, kappa_radpm, vx_mps, ax_mps2, n_m]
            .iter()
            .map(|c| c.len())
            .sum()
    }

    /// The header of [`Path::tum_csv`]: TUM's raceline columns.
    pub const TUM_CSV_HEADER: &'static str = "# s_m,x_m,y_m,psi_rad,kappa_radpm,vx_mps,ax_mps2";

    /// The path in TUM's raceline CSV convention: [`Path::TUM_CSV_HEADER`] and one row per
    /// station, 7 decimals (what `raceline optimize --out` writes and the service's
    /// `format=csv` answers). Columns of different lengths are an error naming them.
    pub fn tum_csv(&self) -> Result<String, String> {
        use std::fmt::Write as _;
        let columns = [
            ("x_m", &self.x_m),
            ("y_m", &self.y_m),
            ("psi_rad", &self.psi_rad),
            ("kappa_radpm", &self.kappa_radpm),
            ("vx_mps", &self.vx_mps),
            ("ax_mps2", &self.ax_mps2),
        ];
        let n = self.s_m.len();
        if let Some((name, values)) = columns.iter().find(|(_, v)| v.len() != n) {
            return Err(format!(
                "cannot write the path: it has {n} s_m values but {} {name} values",
                values.len()
            ));
        }
        let mut csv = String::with_capacity(80 * (n + 1));
        csv.push_str(Self::TUM_CSV_HEADER);
        csv.push('\n');
        for j in 0..n {
            let _ = write!(csv, "{:.7}", self.s_m[j]);
            for (_, values) in &columns {
                let _ = write!(csv, ",{:.7}", values[j]);
            }
            csv.push('\n');
        }
        Ok(csv)
    }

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

/// How the Gauss–Newton loop ended (`iterate`): whether the line is converged or
/// the loop stopped early, and whether it holds the track limits.
///
/// In JSON the variant is `solver.status`, a snake_case string (`converged`, `no_descent`,
/// `stalled_repair`, `repair_unfinished`, `max_iterations`), and a variant's data sits next
/// to it in `solver` (`excess_m`), so the status stays a plain string.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "status", rename_all = "snake_case")]
pub enum SolverStatus {
    /// An accepted step changed the true `∫κ² ds` by less than `options.tolerance`
    /// (relative), and the line holds the limits on the dense check (within 1 cm), after any
    /// repair steps that followed: a finished line.
    Converged,
    /// No step length (1, ½, ¼ or ⅛ of the Gauss–Newton step) was admissible: none lowered
    /// the true `∫κ² ds` (or, while repairing an excursion, raised it by less than 5%); and
    /// the line holds the limits on the dense check (within 1 cm). A finished line, where
    /// the linearized model no longer finds a descent.
    NoDescent,
    /// The objective settled (as for [`SolverStatus::Converged`] or
    /// [`SolverStatus::NoDescent`]), but the line still leaves the limits, and the repair
    /// steps that add rows where it does stopped shrinking the excursion (each must bring it
    /// below ¾ of the previous one, unless it is at a fresh place, farther than 10 m from
    /// every earlier row it added): more iterations would not help. Use more control points,
    /// a smaller margin, or accept the excursion.
    StalledRepair {
        /// The excursion at the end, m: beyond the clearance to an edge, or beyond a custom
        /// range, whichever is larger.
        excess_m: f64,
    },
    /// The line still leaves the limits when the iteration cap (`options.iterations`, plus
    /// up to 4 repair iterations) ended the loop, settled or not, with the repair still
    /// shrinking the excursion or without a new row to add: more iterations may clean it.
    RepairUnfinished {
        /// The excursion at the end, m, as for [`SolverStatus::StalledRepair`].
        excess_m: f64,
    },
    /// `options.iterations` (plus up to 4 iterations of a repair under way) stopped the loop
    /// while every accepted step still changed the objective by more than the tolerance: a
    /// usable line within the limits (1 cm, [`LIMIT_TOLERANCE_M`]), not yet settled.
    MaxIterations,
}

impl SolverStatus {
    /// The snake_case name, as in JSON.
    pub fn as_str(&self) -> &'static str {
        match self {
            SolverStatus::Converged => "converged",
            SolverStatus::NoDescent => "no_descent",
            SolverStatus::StalledRepair { .. } => "stalled_repair",
            SolverStatus::RepairUnfinished { .. } => "repair_unfinished",
            SolverStatus::MaxIterations => "max_iterations",
        }
    }

    /// The excursion beyond the limits of an outcome that ended with one, m.
    pub fn excess_m(&self) -> Option<f64> {
        match self {
            SolverStatus::StalledRepair { excess_m }
            | SolverStatus::RepairUnfinished { excess_m } => Some(*excess_m),
            SolverStatus::Converged | SolverStatus::NoDescent | SolverStatus::MaxIterations => None,
        }
    }
}

impl std::fmt::Display for SolverStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What the solver did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SolverReport {
    /// How the loop ended: `status` in JSON, with `excess_m` beside it when the outcome has
    /// one.
    #[serde(flatten)]
    pub status: SolverStatus,
    /// QP solves, screening rounds included.
    pub qp_count: usize,
    /// QPs the banded interior-point method handed to Clarabel (a breakdown, no convergence,
    /// or infeasible rows, which Clarabel decides); 0 on a well-posed track.
    #[serde(default)]
    pub qp_fallbacks: usize,
    /// Gauss–Newton iterations (re-linearizations).
    pub iterations: usize,
    /// QP decision variables.
    pub variables: usize,
    /// Track-limit rows in the last QP (after screening; trust-region rows not counted).
    pub constraints: usize,
    /// Candidate track-limit rows (stations × 2 sides + dense-check cuts).
    pub candidate_constraints: usize,
    /// What the loop minimized (`options.objective`).
    pub objective: crate::options::Objective,
    /// True `∫κ² ds` after each accepted iteration, the reference first (with the lap-time
    /// objective it goes on through the lap-time iterations).
    pub objective_history: Vec<f64>,
    /// With the lap-time objective: the QSS lap time on the cost stations of the
    /// minimum-curvature line, then after each accepted lap-time iteration, s (empty for the
    /// curvature objective).
    pub lap_time_history_s: Vec<f64>,
    /// Wall-clock of each QP (assembly, solver setup and solve), ms.
    pub qp_solve_ms: Vec<f64>,
    /// Stages of the computation taken from the service's stage cache instead of computed
    /// (`line`: the optimized spline of an earlier request that differed only in what the
    /// line does not depend on; `curvature_line`: under the lap-time objective, the
    /// minimum-curvature line of the same track, clearance and options, which the lap-time
    /// iterations continued from, every further start from its own curvature line too);
    /// empty when everything was computed, and on the CLI.
    #[serde(default)]
    pub reused: Vec<String>,
    /// With the lap-time objective and more than one start (`options.lap_time_starts`):
    /// each start that ran, in start order, with its line (its refinement's where that
    /// answered: `lap_time_refine`); the one marked `chosen` answers, and the rest of this
    /// report is its own. Empty otherwise.
    #[serde(default)]
    pub lap_time_starts: Vec<LapTimeStart>,
    /// With the lap-time objective and more than one start: each start that gave no line
    /// (the request's own included, when another start gave one), in start order, and why
    /// (no line fits at its control-point count, a check refuses its problem, or its QP
    /// failed). When no start gives a line, the request's own start's error is the
    /// answer's. Empty otherwise.
    #[serde(default)]
    pub lap_time_starts_left_out: Vec<LeftOutStart>,
    /// With the lap-time objective and `options.lap_time_refine_iterations` above 0: the
    /// chosen start's refinement (every start is refined), the lap-time iterations from its
    /// line with twice its control points. It is `chosen` when its line answers (faster
    /// within the limits), and the rest of this report is then its own; otherwise the
    /// start's own line answers. Absent when no refinement ran.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lap_time_refine: Option<LapTimeStart>,
    /// With the lap-time objective and `options.lap_time_refine_iterations` above 0: the
    /// chosen start's refinement when it gave no line (too few stations per control point
    /// at twice the start's count, no line fits, or its QP failed), and why; the start's own
    /// line answers. Absent when the refinement ran, or was not asked for.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lap_time_refine_left_out: Option<LeftOutStart>,
}

/// One start of a lap-time optimization (`options.lap_time_starts`): the curvature line and
/// the lap-time iterations at one control-point count, then its refinement; or (as
/// `lap_time_refine`) that refinement alone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LapTimeStart {
    /// Spline control points of this start's line (twice the start's count when its
    /// refinement answered).
    pub control_points: usize,
    /// Its line's lap time, evaluated as `metrics.lap_time_s` is, s.
    pub lap_time_s: f64,
    /// Its line's lap time at stations [`LAP_RANKING_SUBDIVISION`] times finer than that
    /// (at least 0.1 m apart), s: the lap the starts and a refinement are ranked by, so that
    /// a line that is fast only between its stations does not win.
    pub fine_lap_time_s: f64,
    /// Its line's largest excursion beyond the clearance to an edge, m.
    pub max_track_limit_violation_m: f64,
    /// QP solves of this start, its curvature loop's and its refinement's included (of the
    /// refinement alone, as `lap_time_refine`).
    pub qp_count: usize,
    /// Whether this start's line is the answer: the fastest (by `fine_lap_time_s`) of those
    /// within 1 cm of the limits ([`LIMIT_TOLERANCE_M`]), or the least outside when none is.
    pub chosen: bool,
}

/// A lap-time start that gave no line (`solver.lap_time_starts_left_out`), or a refinement
/// (`solver.lap_time_refine_left_out`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LeftOutStart {
    /// Spline control points of the start.
    pub control_points: usize,
    /// The code of its error (`Error::code`: `infeasible`, `invalid_input` or
    /// `solver_failed`), as an answer of that start alone would carry it.
    pub error: String,
    /// Its error's message.
    pub message: String,
}

impl LeftOutStart {
    /// A start (or a refinement) of `control_points` left out for `e`.
    pub fn new(control_points: usize, e: &crate::error::Error) -> LeftOutStart {
        LeftOutStart {
            control_points,
            error: e.code().to_string(),
            message: e.to_string(),
        }
    }
}

/// Wall-clock per stage, ms.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Timings {
    /// Reference fit, knot placement, stations and the limit rows (from the start of the
    /// job).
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
    /// plus the margin along the input edges, on the dense check (1 m samples, 0.25 m where
    /// a bound lets the line come closer, 0.05 m where an edge vertex is nearest); 0 when it
    /// holds.
    pub max_track_limit_violation_m: f64,
    /// Smallest distance from the line to an input edge on the same check, m.
    pub min_edge_distance_m: f64,
    /// With `options.limits`: the largest excursion beyond the custom ranges, m, on a 0.5 m
    /// check of the final spline over their sections (0 when they hold).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_custom_limit_violation_m: Option<f64>,
    /// Where the line leaves the track limits by more than [`LIMIT_TOLERANCE_M`], at its
    /// stations (`path`), in order along the line; empty when it holds them.
    #[serde(default)]
    pub track_limit_excursions: Vec<Excursion>,
    /// The reference line discretized like `path`, with its profile and offsets: the line
    /// `reference.metrics` measures. Not in the CLI's document; the service returns it when
    /// asked (`include=reference_path`).
    #[serde(skip)]
    pub reference_path: Path,
}

/// Numbers in a result besides its columns and lists (metrics, timings, scalars), about.
const SCALAR_NUMBERS: usize = 64;

impl Solution {
    /// How many numbers the result holds, about (for a cache's weight): both paths, the
    /// spline, the excursions, the solver's histories and the scalars.
    pub fn numbers(&self) -> usize {
        let r = &self.solver;
        self.path.numbers()
            + self.reference_path.numbers()
            + self.spline.knots.len()
            + 2 * self.spline.control_points.len()
            + 3 * self.track_limit_excursions.len()
            + r.objective_history.len()
            + r.lap_time_history_s.len()
            + r.qp_solve_ms.len()
            + 5 * r.lap_time_starts.len()
            // a count and a message of a few hundred characters each
            + 16 * r.lap_time_starts_left_out.len()
            + 5 * usize::from(r.lap_time_refine.is_some())
            + SCALAR_NUMBERS
    }
}

/// The tolerance within which a line counts as holding the limits, m (1 cm): the loop
/// accepts a line whose dense check finds it no closer to an edge than the clearance less
/// this, `track_limit_excursions` lists only excursions beyond it, and a lap-time start
/// beyond it loses to one within.
pub const LIMIT_TOLERANCE_M: f64 = 0.01;

/// How many times finer than its own stations a lap-time start's line (or its refinement's)
/// is evaluated for the lap it is ranked by (`LapTimeStart::fine_lap_time_s`). The
/// lap-time loop sees curvature only at its stations, and a line can take a hairpin tighter
/// between them than they say: on the F1TENTH copy of Hockenheim the start whose lap at its
/// own stations was fastest (23.747 s) took 23.937 s at 0.1 m stations, and another start's
/// line 23.837 s. Three points inside each segment see such a turn.
pub const LAP_RANKING_SUBDIVISION: f64 = 4.0;

/// A stretch of a line outside the track limits: consecutive stations where the car's
/// centre is closer to an edge than half the vehicle width plus the margin (or beyond it) by
/// more than [`LIMIT_TOLERANCE_M`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Excursion {
    /// The first station outside, m along the line.
    pub s_start_m: f64,
    /// The last station outside, m along the line (below `s_start_m` when the stretch wraps
    /// past the start line).
    pub s_end_m: f64,
    /// The largest excess over the stretch, m.
    pub max_excess_m: f64,
}

/// The track as the service checked it, for drawing: its points (as given, or as the demo
/// defines them) and both edges as the limits are measured against (loops where an edge
/// crosses itself in a tight corner cut out). The service returns it on request
/// (`include=track`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrackView {
    /// Whether the track is a closed circuit.
    pub closed: bool,
    /// The centre-line points with their widths; send them back as `track.points`.
    pub points: Vec<crate::track::TrackPoint>,
    /// The left edge `[x_m, y_m]`.
    pub left_edge: Vec<[f64; 2]>,
    /// The right edge `[x_m, y_m]`.
    pub right_edge: Vec<[f64; 2]>,
}

impl TrackView {
    /// How many numbers the view holds (for a cache's weight).
    pub fn numbers(&self) -> usize {
        4 * self.points.len() + 2 * (self.left_edge.len() + self.right_edge.len())
    }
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
    /// As in [`Solution`]; empty without a track.
    #[serde(default)]
    pub track_limit_excursions: Vec<Excursion>,
}

impl Evaluation {
    /// How many numbers the result holds, about (for a cache's weight).
    pub fn numbers(&self) -> usize {
        self.path.numbers() + 3 * self.track_limit_excursions.len() + SCALAR_NUMBERS
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(status: SolverStatus) -> SolverReport {
        SolverReport {
            status,
            qp_count: 4,
            qp_fallbacks: 0,
            iterations: 3,
            variables: 193,
            constraints: 131,
            candidate_constraints: 2027,
            objective: crate::options::Objective::Curvature,
            objective_history: vec![0.5, 0.25],
            lap_time_history_s: Vec::new(),
            qp_solve_ms: vec![0.7],
            reused: Vec::new(),
            lap_time_starts: Vec::new(),
            lap_time_starts_left_out: Vec::new(),
            lap_time_refine: None,
            lap_time_refine_left_out: None,
        }
    }

    #[test]
    fn the_status_is_a_plain_snake_case_string_with_its_excess_beside_it() {
        let all = [
            (SolverStatus::Converged, "converged", None),
            (SolverStatus::NoDescent, "no_descent", None),
            (
                SolverStatus::StalledRepair { excess_m: 0.011 },
                "stalled_repair",
                Some(0.011),
            ),
            (
                SolverStatus::RepairUnfinished { excess_m: 0.02 },
                "repair_unfinished",
                Some(0.02),
            ),
            (SolverStatus::MaxIterations, "max_iterations", None),
        ];
        for (status, name, excess) in all {
            assert_eq!(status.to_string(), name);
            assert_eq!(status.excess_m(), excess);
            let json = serde_json::to_value(report(status)).unwrap();
            assert_eq!(json["status"], serde_json::json!(name));
            assert_eq!(json.get("excess_m").and_then(|v| v.as_f64()), excess);
            assert_eq!(json["qp_count"], 4);
            let back: SolverReport = serde_json::from_value(json).unwrap();
            assert_eq!(back, report(status));
        }
        let old: Result<SolverReport, _> = serde_json::from_value(serde_json::json!({
            "status": "solved", "qp_count": 1, "iterations": 1, "variables": 1,
            "constraints": 1, "candidate_constraints": 1, "objective_history": [],
            "qp_solve_ms": []
        }));
        assert!(old.is_err(), "the untyped `solved` is gone");
    }
}
