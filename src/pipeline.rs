//! The one core entry point: [`optimize`] (and [`evaluate`] for a given line). Sync, pure,
//! no I/O: adapters convert, call, convert back.
//!
//! `optimize` runs: reference fit with adaptive knots → stations → edge-matched limit rows →
//! Gauss–Newton iterations, each a sparse QP over the control points solved with constraint
//! screening, a step accepted on the true `∫κ² ds`, and a dense limit check whose cuts join
//! the rows → the final spline resampled at the step → QSS → metrics, for the optimized line
//! and the reference line.

use std::time::Instant;

use crate::error::{Error, Result};
use crate::geometry::TrackGeometry;
use crate::iterate::{optimize_line, Clock};
pub use crate::iterate::{optimize_line_until, OptimizedLine};
use crate::limits::{dense_check, Hints};
use crate::metrics::{self, Metrics};
use crate::options::Options;
use crate::reference;
use crate::solution::{Evaluation, Path, Reference as RefDoc, Solution, SplineDoc, Timings};
use crate::spline::arclength::ArcTable;
use crate::spline::fit::{chord_params, fit_spline};
use crate::spline::{Knots, PolySpline, Spline};
use crate::track::{Line, Track};
use crate::vehicle::Vehicle;
use crate::velocity;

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

impl Problem {
    /// The station step: the given one, or the default for this track's length scale.
    pub fn step_m(&self) -> f64 {
        self.options.step_m(self.track.length_scale())
    }
}

/// Optimize with no deadline.
pub fn optimize(problem: &Problem) -> Result<Solution> {
    optimize_until(problem, None)
}

/// Optimize, abandoning the job with [`Error::DeadlineExceeded`] past `deadline` (enforced
/// through the QP solver's time limit and between stages).
pub fn optimize_until(problem: &Problem, deadline: Option<Instant>) -> Result<Solution> {
    let clock = Clock {
        start: Instant::now(),
        deadline,
    };
    let line = optimize_line(problem, &clock)?;
    let opts = problem.options.params();
    let step_m = problem.step_m();
    let m = problem.vehicle.clearance_m();
    let (mut path, length) = discretize(&line.spline, step_m, Some(&line.geometry), None)?;
    let ends = Ends::of(problem.track.is_closed(), opts, &problem.vehicle);
    let metrics_opt = path_metrics(&mut path, length, &problem.vehicle, ends);
    let (mut ref_path, ref_len) =
        discretize_with(&line.reference, &line.reference_arc, step_m, None, None)?;
    let metrics_ref = path_metrics(&mut ref_path, ref_len, &problem.vehicle, ends);
    let total = clock.ms();
    let t_qp = line.fit_ms + line.qp_ms;
    Ok(Solution {
        spline: spline_doc(&line.spline),
        path,
        metrics: metrics_opt,
        reference: RefDoc {
            metrics: metrics_ref,
        },
        solver: line.report,
        timings_ms: Timings {
            fit: line.fit_ms,
            qp: line.qp_ms,
            qss: total - t_qp,
            total,
        },
        max_track_limit_violation_m: (m - line.min_clearance_m).max(0.0),
        max_custom_limit_violation_m: line.max_custom_limit_violation_m,
        min_edge_distance_m: line.min_clearance_m,
    })
}

fn spline_doc(spline: &Spline) -> SplineDoc {
    SplineDoc {
        degree: 3,
        periodic: spline.knots.is_periodic(),
        knots: spline.knots.as_slice().to_vec(),
        control_points: spline.ctrl.clone(),
    }
}

/// TUM's heading convention: 0 = north, positive counter-clockwise, in (−π, π].
fn psi_tum(tangent: [f64; 2]) -> f64 {
    let mut psi = tangent[1].atan2(tangent[0]) - std::f64::consts::FRAC_PI_2;
    if psi <= -std::f64::consts::PI {
        psi += std::f64::consts::TAU;
    }
    psi
}

/// Resample `spline` at ~`step_m` of arc length; with a track, the lateral offsets `n_m`
/// (hinted by parameter when `follow` is `None`, else by following the line along the track).
fn discretize(
    spline: &Spline,
    step_m: f64,
    geo: Option<&TrackGeometry>,
    follow: Option<()>,
) -> Result<(Path, f64)> {
    discretize_with(spline, &ArcTable::new(spline), step_m, geo, follow)
}

/// [`discretize`] with the spline's arc-length table at hand.
fn discretize_with(
    spline: &Spline,
    arc: &ArcTable,
    step_m: f64,
    geo: Option<&TrackGeometry>,
    follow: Option<()>,
) -> Result<(Path, f64)> {
    let length = arc.length();
    let m = ((length / step_m).round() as usize).max(8);
    let (us, s) = if spline.knots.is_periodic() {
        arc.uniform(m)
    } else {
        arc.uniform_open(m)
    };
    let mut path = Path {
        s_m: s,
        ..Path::default()
    };
    let mut prev = None;
    let poly = PolySpline::new(spline);
    let mut cursor = spline.knots.spans().start;
    for &u in &us {
        let c = poly.eval_from(u, &mut cursor);
        path.x_m.push(c.p[0]);
        path.y_m.push(c.p[1]);
        path.psi_rad.push(psi_tum(c.tangent()));
        path.kappa_radpm.push(c.curvature());
        if let Some(g) = geo {
            let hint = match follow {
                None => g.hint(u),
                Some(()) => {
                    let h = g.locate(c.p, prev);
                    prev = Some(h);
                    h
                }
            };
            path.n_m.push(g.offset(c.p, hint).0);
        }
    }
    Ok((path, length))
}

/// How the velocity profile treats the ends of a line.
#[derive(Debug, Clone, Copy)]
enum Ends {
    /// A lap: the end meets the start.
    Closed,
    /// A segment from a given start speed, optionally to a given end speed.
    Open {
        start_mps: f64,
        end_mps: Option<f64>,
    },
}

impl Ends {
    fn of(closed: bool, options: &crate::options::OptionsParams, vehicle: &Vehicle) -> Ends {
        if closed {
            Ends::Closed
        } else {
            Ends::Open {
                start_mps: options
                    .start_speed_mps
                    .unwrap_or(vehicle.params().v_max_mps),
                end_mps: options.end_speed_mps,
            }
        }
    }
}

/// Fill the profile into `path` and compute its metrics.
fn path_metrics(path: &mut Path, length: f64, vehicle: &Vehicle, ends: Ends) -> Metrics {
    let profile = match ends {
        Ends::Closed => velocity::closed_profile(&path.s_m, &path.kappa_radpm, length, vehicle),
        Ends::Open { start_mps, end_mps } => {
            velocity::open_profile(&path.s_m, &path.kappa_radpm, start_mps, end_mps, vehicle)
        }
    };
    let metrics = metrics::compute(&path.s_m, &path.kappa_radpm, length, &profile);
    path.vx_mps = profile.vx_mps;
    path.ax_mps2 = profile.ax_mps2;
    metrics
}

/// The reference (centre-line fit) of `problem` as [`optimize`] fits it, discretized at
/// `step_m` with its velocity profile and lateral offsets: the line the optimized one is
/// compared with, e.g. for a picture. Re-runs the fit, so it costs a few ms.
pub fn reference_path(problem: &Problem) -> Result<Path> {
    let refl = reference::build(&problem.track, &problem.options)?;
    let geo = TrackGeometry::new(&problem.track);
    let (mut path, length) = discretize(&refl.spline, problem.step_m(), Some(&geo), None)?;
    let ends = Ends::of(
        problem.track.is_closed(),
        problem.options.params(),
        &problem.vehicle,
    );
    path_metrics(&mut path, length, &problem.vehicle, ends);
    Ok(path)
}

/// What `evaluate` takes: points of a closed line (from another tool), or a spline as
/// `optimize` returns it (possibly edited).
#[derive(Debug, Clone, PartialEq)]
pub enum Evaluand {
    /// Points of a closed line, interpolated by a periodic cubic spline.
    Points(Line),
    /// A spline document.
    Spline(SplineDoc),
}

impl Evaluand {
    /// Exactly one of a line's points or a spline, as the adapters receive them; errors name
    /// `line` or `spline`.
    pub fn one_of(line: Option<Vec<[f64; 2]>>, spline: Option<SplineDoc>) -> Result<Evaluand> {
        match (line, spline) {
            (Some(points), None) => Ok(Evaluand::Points(Line::new(points)?)),
            (None, Some(doc)) => Ok(Evaluand::Spline(doc)),
            (Some(_), Some(_)) => Err(Error::invalid(
                "spline",
                "give either line or spline, not both",
            )),
            (None, None) => Err(Error::invalid(
                "line",
                "missing; send line.points or a spline",
            )),
        }
    }
}

/// [`evaluate`] or [`evaluate_spline`], as `what` says.
pub fn evaluate_any(
    what: &Evaluand,
    track: Option<&Track>,
    vehicle: &Vehicle,
    step_m: f64,
) -> Result<Evaluation> {
    match what {
        Evaluand::Points(line) => evaluate(line, track, vehicle, step_m),
        Evaluand::Spline(doc) => evaluate_spline(doc, track, vehicle, step_m),
    }
}

/// Evaluate a spline as returned in a result's `spline` (possibly edited: dragged control
/// points, moved knots): re-discretized at `step_m`, QSS and metrics, and with a track the
/// dense limit check. The round trip optimize → `spline` → here gives the same metrics.
pub fn evaluate_spline(
    doc: &SplineDoc,
    track: Option<&Track>,
    vehicle: &Vehicle,
    step_m: f64,
) -> Result<Evaluation> {
    crate::options::check_step(step_m)?;
    crate::options::check_spline(doc, "spline")?;
    let clock = Clock {
        start: Instant::now(),
        deadline: None,
    };
    let spline = Spline::from_parts(doc.knots.clone(), doc.periodic, doc.control_points.clone());
    evaluate_built(&spline, track, vehicle, step_m, &clock)
}

/// The step `evaluate` uses: `given`, or the default for the length scale of the track if
/// there is one, else of the line's points (3 m for full-size ones).
pub fn evaluate_step_m(given: Option<f64>, what: &Evaluand, track: Option<&Track>) -> f64 {
    let scale = match (track, what) {
        (Some(t), _) => t.length_scale(),
        (None, Evaluand::Points(line)) => crate::track::length_scale(line.points(), true),
        (None, Evaluand::Spline(doc)) => {
            crate::track::length_scale(&doc.control_points, doc.periodic)
        }
    };
    crate::options::step_or_default(given, scale)
}

/// Evaluate a given closed line: periodic interpolating cubic spline through its points (knots
/// at their chord-length parameters), resampled at `step_m`, QSS and metrics; with a track,
/// also the dense limit check and the lateral offsets.
pub fn evaluate(
    line: &Line,
    track: Option<&Track>,
    vehicle: &Vehicle,
    step_m: f64,
) -> Result<Evaluation> {
    crate::options::check_step(step_m)?;
    let clock = Clock {
        start: Instant::now(),
        deadline: None,
    };
    let pts = line.points();
    let (u, period) = chord_params(pts);
    let mut knots = u.clone();
    knots.push(period);
    let spline =
        fit_spline(Knots::new(knots), &u, pts, 0.0).map_err(|e| Error::invalid("line", e.0))?;
    evaluate_built(&spline, track, vehicle, step_m, &clock)
}

fn evaluate_built(
    spline: &Spline,
    track: Option<&Track>,
    vehicle: &Vehicle,
    step_m: f64,
    clock: &Clock,
) -> Result<Evaluation> {
    let t_fit = clock.ms();
    let geo = track.map(TrackGeometry::new);
    let (mut path, length) = discretize(spline, step_m, geo.as_ref(), Some(()))?;
    let ends = Ends::of(spline.knots.is_periodic(), &Default::default(), vehicle);
    let metrics = path_metrics(&mut path, length, vehicle, ends);
    let (viol, min_edge) = match &geo {
        Some(g) => {
            let m = vehicle.clearance_m();
            let c = dense_check(spline, g, m, Hints::Follow);
            (
                Some((m - c.min_clearance_m).max(0.0)),
                Some(c.min_clearance_m),
            )
        }
        None => (None, None),
    };
    let total = clock.ms();
    Ok(Evaluation {
        path,
        metrics,
        timings_ms: Timings {
            fit: t_fit,
            qp: 0.0,
            qss: total - t_fit,
            total,
        },
        max_track_limit_violation_m: viol,
        min_edge_distance_m: min_edge,
    })
}
