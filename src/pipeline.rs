//! The one core entry point: [`optimize`] (and [`evaluate`] for a given line). Sync, pure,
//! no I/O: adapters convert, call, convert back.
//!
//! `optimize` runs: the cross-field checks of [`Problem::check`] (which adapters also run
//! before queueing a job) → reference fit with adaptive knots and stations → the checks
//! against that base line (section, custom limits) → edge-matched limit rows →
//! Gauss–Newton iterations (`iterate`), each a sparse QP over the control points
//! solved with constraint screening, a step accepted on the true `∫κ² ds`, and a dense limit
//! check whose cuts join the rows → the final spline resampled at the step → QSS → metrics,
//! for the optimized line and the reference line.

use std::sync::{Arc, OnceLock};
use std::time::Instant;

use crate::clock::Clock;
use crate::error::{Error, Result};
use crate::geometry::TrackGeometry;
use crate::iterate::{self, optimize_line_from, CurvatureEnd};
use crate::laptime::Ends;
use crate::limits::{dense_check, Hints, NearEdges};
use crate::metrics::{self, Metrics};
use crate::options::{
    Options, LAP_TIME_START_CONTROL_FACTORS, MIN_STATIONS_PER_CONTROL_POINT, STEP_RANGE_M,
};
use crate::reference::{self, Reference};
use crate::solution::{
    Evaluation, Excursion, LapTimeStart, LeftOutStart, Path, Reference as RefDoc, Solution,
    SplineDoc, Timings, TrackView, LAP_RANKING_SUBDIVISION, LIMIT_TOLERANCE_M,
};
use crate::spline::arclength::ArcTable;
use crate::spline::fit::interpolating_spline;
use crate::spline::{PolySpline, Spline};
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

/// The most stations (line length / station step) one job may have by default: 100 km at
/// 0.5 m, Monza at 3 cm. The service's `--max-stations` sets it per replica.
pub const DEFAULT_MAX_STATIONS: usize = 200_000;

/// The work a job may imply, checked before it starts ([`Problem::check`],
/// [`check_evaluation`]): the stations of the line (length / step), which bound every other
/// stage's samples, rows and memory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Budget {
    /// The most stations of one job.
    pub max_stations: usize,
}

impl Default for Budget {
    fn default() -> Budget {
        Budget {
            max_stations: DEFAULT_MAX_STATIONS,
        }
    }
}

impl Budget {
    /// Refuse a line of `length_m` sampled every `step_m` beyond [`Budget::max_stations`];
    /// `what` names the line in the message.
    fn check_stations(&self, what: &str, length_m: f64, step_m: f64) -> Result<()> {
        // the step against the shortest the budget allows, the bound the advice names
        let shortest = length_m / self.max_stations as f64;
        if step_m >= shortest {
            return Ok(());
        }
        Err(Error::invalid(
            "options.step_m",
            format!(
                "{what} of {length_m:.1} m at a {} m step needs {:.0} stations, more \
                 than the limit of {}; use a step of at least {:.3} m",
                crate::error::num_mm(step_m),
                length_m / step_m,
                self.max_stations,
                crate::error::mm_above(shortest)
            ),
        ))
    }
}

impl Problem {
    /// A checked problem with the default [`Budget`]: see [`Problem::with_budget`].
    pub fn new(track: Track, vehicle: Vehicle, options: Options) -> Result<Problem> {
        Problem::with_budget(track, vehicle, options, &Budget::default())
    }

    /// A problem whose parts agree with each other and whose work fits `budget`
    /// ([`Problem::check`]); every adapter builds its problem here, before a job is queued.
    pub fn with_budget(
        track: Track,
        vehicle: Vehicle,
        options: Options,
        budget: &Budget,
    ) -> Result<Problem> {
        let problem = Problem {
            track,
            vehicle,
            options,
        };
        problem.check(budget)?;
        Ok(problem)
    }

    /// The spline's control points: `options.control_points`, or the count its spacing
    /// gives on the centre line.
    pub fn control_point_count(&self) -> usize {
        self.options
            .control_point_count(self.track.centre_length_m(), self.track.length_scale())
    }

    /// Whether the centre line at the station step has [`MIN_STATIONS_PER_CONTROL_POINT`]
    /// stations for each of `count` control points ([`Problem::stations_refusal`]).
    fn has_stations_for(&self, count: usize) -> bool {
        // the step against the longest that gives them, the expression the default step
        // takes for many control points ([`Options::step_m`]), so that step passes exactly:
        // `length / step >= 3 count` rounded below `3 count` for one count in 17 or so
        // (Norisring's 341 control points were refused their own default step, 2.244 m)
        self.step_m()
            <= self.track.centre_length_m() / (MIN_STATIONS_PER_CONTROL_POINT * count as f64)
    }

    /// The refusal of `count` control points at the station step: too few stations per
    /// control point ([`MIN_STATIONS_PER_CONTROL_POINT`]) for [`Problem::check`], and for a
    /// lap-time refinement's finer spline ([`refined`]); the error names the field its advice
    /// changes. None when the stations suffice.
    fn stations_refusal(&self, count: usize) -> Option<Error> {
        if self.has_stations_for(count) {
            return None;
        }
        let step = self.step_m();
        let length = self.track.centre_length_m();
        let params = self.options.params();
        let stations = length / step;
        let needs = format!(
            "a {} m step gives {stations:.0} stations on the {length:.3} m centre \
             line for {count} control points; the optimization needs at least \
             {MIN_STATIONS_PER_CONTROL_POINT} stations per control point",
            crate::error::num_mm(step)
        );
        let (min_step, fewest) = (
            *crate::options::STEP_RANGE_M.start(),
            *crate::options::CONTROL_POINT_RANGE.start(),
        );
        let step_for = |n: usize| length / (MIN_STATIONS_PER_CONTROL_POINT * n as f64);
        // the field is the one the advice changes
        let (field, fix) = if step_for(count) >= min_step {
            let fewer = if params.control_points.is_some() {
                "control_points"
            } else {
                "control_points or control_spacing_m"
            };
            (
                "options.step_m",
                format!(
                    "use a step of at most {:.3} m, or fewer control points ({fewer})",
                    crate::error::mm_below(step_for(count))
                ),
            )
        } else if step_for(fewest) >= min_step {
            let most = (length / (MIN_STATIONS_PER_CONTROL_POINT * min_step)) as usize;
            (
                "options.control_points",
                format!("use at most {most} control points (control_points)"),
            )
        } else {
            (
                "track.points",
                format!(
                    "the track is too short for any step: {fewest} control points at \
                     the smallest step, {min_step} m, need a centre line of {:.1} m \
                     (coordinates are metres)",
                    MIN_STATIONS_PER_CONTROL_POINT * fewest as f64 * min_step
                ),
            )
        };
        Some(Error::invalid(field, format!("{needs}: {fix}")))
    }

    /// The cross-field checks that need no fit, made before a job is queued: the stations
    /// within `budget`, an initial spline that is periodic exactly when the track is closed
    /// and no longer than the budget allows, enough stations per control point, and a
    /// section that does not wrap on an open track. What needs the base line (the section
    /// and the custom limits against its length and the track's edges) is checked as soon
    /// as the job has fitted it, with the same messages.
    pub fn check(&self, budget: &Budget) -> Result<()> {
        let step = self.step_m();
        let length = self.track.centre_length_m();
        budget.check_stations("the centre line", length, step)?;
        let params = self.options.params();
        if let Some(sec) = &params.section {
            if !self.track.is_closed() && sec.s_start_m > sec.s_end_m {
                return Err(Error::invalid(
                    "options.section",
                    "an open track's section cannot wrap: s_start_m must be below s_end_m",
                ));
            }
        }
        if params.initial_spline.is_none() && params.control_points.is_none() {
            self.check_spacing_count(length)?;
        }
        if params.initial_spline.is_none() {
            // the QP sees curvature only at the stations: with fewer than a few per control
            // point the spline wiggles between them (Monza's 193 control points at a 15 m
            // step: a line 35% slower than the centre line), or no step keeps it inside
            if let Some(e) = self.stations_refusal(self.control_point_count()) {
                return Err(e);
            }
        }
        if let Some(doc) = &params.initial_spline {
            let closed = self.track.is_closed();
            if doc.periodic != closed {
                let kind = if closed { "a closed" } else { "an open" };
                return Err(Error::invalid(
                    "options.initial_spline.periodic",
                    format!("must be {closed} for {kind} track"),
                ));
            }
            let polygon = crate::options::control_polygon_length(doc);
            budget.check_stations("the initial spline", polygon, step)?;
        }
        Ok(())
    }

    /// A count of control points made from a spacing (given, or the default times the
    /// track's length scale) within the bound a given count has ([`CONTROL_POINT_RANGE`]):
    /// a spacing of 1 m on a 31 km track made 31 287 control points, a line no later request
    /// could take as its `initial_spline`, and six times the work of the most a count may ask.
    ///
    /// [`CONTROL_POINT_RANGE`]: crate::options::CONTROL_POINT_RANGE
    fn check_spacing_count(&self, length: f64) -> Result<()> {
        let count = self.control_point_count();
        let most = *crate::options::CONTROL_POINT_RANGE.end();
        if count <= most {
            return Ok(());
        }
        let scale = self.track.length_scale();
        let h = crate::error::num_mm(self.options.control_spacing_m(scale));
        let spacing = match self.options.params().control_spacing_m {
            Some(_) => format!("a spacing of {h} m"),
            None => format!(
                "the default spacing of {h} m ({} m times the track's length scale {})",
                crate::options::DEFAULT_CONTROL_SPACING_M,
                crate::error::num_mm(scale),
            ),
        };
        Err(Error::invalid(
            "options.control_spacing_m",
            format!(
                "{spacing} gives {count} control points on the {length:.3} m centre line, \
                 at most {most} are accepted; use a spacing of at least {} m (or give \
                 control_points)",
                crate::error::mm_above(length / most as f64)
            ),
        ))
    }

    /// The cross-field checks against the base line (the centre-line fit, or the initial
    /// spline), which a job makes once it has fitted it: the section and each custom limit
    /// lie on the base line, and each custom range leaves the car room between the track's
    /// edges at every station of its section.
    fn check_base(&self, base: &Reference, geo: &TrackGeometry, clock: &Clock) -> Result<()> {
        let params = self.options.params();
        let length = base.arc.length();
        if let Some(sec) = &params.section {
            sec.check("options.section", Some(length))?;
        }
        if params.limits.is_empty() {
            return Ok(());
        }
        let m = self.vehicle.clearance_m();
        // where a station lies, and the car's room there, once whatever the limits' overlap
        let s_at = base
            .stations
            .iter()
            .enumerate()
            .map(|(i, st)| clock.check_every(i).map(|()| base.arc.s_at(st.u)))
            .collect::<Result<Vec<f64>>>()?;
        let mut room: Vec<Option<(f64, f64)>> = vec![None; base.stations.len()];
        let mut visited = 0usize;
        for (k, l) in params.limits.iter().enumerate() {
            let field = format!("options.limits[{k}]");
            l.section().check(&field, Some(length))?;
            for (i, st) in base.stations.iter().enumerate() {
                let s = s_at[i];
                if !l.section().contains(s) {
                    continue;
                }
                visited += 1;
                clock.check_every(visited)?;
                let (lo, hi) = *room[i].get_or_insert_with(|| {
                    let q = base.spline.eval_basis(st.span, &st.b).p;
                    let (_, wl, wr) = geo.offset(q, geo.hint(st.u));
                    (-(wr - m), wl - m)
                });
                if l.left_m < lo || l.right_m > hi {
                    return Err(Error::invalid(
                        field,
                        format!(
                            "the range [{}, {}] m conflicts with the track edges at s = {s:.0} m, \
                             where the car's centre can only be in [{lo:.2}, {hi:.2}] m (offsets \
                             positive left)",
                            l.right_m, l.left_m
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The base line and the edges of a checked problem, checked against each other
    /// (`check_base`): what the iterations start from.
    fn loop_input(&self, clock: &Clock) -> Result<iterate::Input<'_>> {
        let geometry = TrackGeometry::new(&self.track, clock)?;
        let base = reference::build(&self.track, &self.options, clock)?;
        self.check_base(&base, &geometry, clock)?;
        Ok(iterate::Input {
            options: self.options.params(),
            base,
            geometry,
            clearance_m: self.vehicle.clearance_m(),
            length_scale: self.track.length_scale(),
            step_m: self.step_m(),
            vehicle: &self.vehicle,
            ends: Ends::of(self.track.is_closed(), self.options.params(), &self.vehicle),
        })
    }

    /// The station step: the given one, or the default for this track's length scale.
    pub fn step_m(&self) -> f64 {
        self.options.step_m(&self.track)
    }
}

/// Refuse an evaluation whose line (its points' polyline, or a spline's control polygon,
/// which bounds the curve's length) needs more stations at `step_m` than `budget` allows.
pub fn check_evaluation(what: &Evaluand, step_m: f64, budget: &Budget) -> Result<()> {
    crate::options::check_step(step_m)?;
    if let Evaluand::Spline(doc) = what {
        crate::options::check_spline(doc, "spline")?;
    }
    let length = match what {
        Evaluand::Points(line) => line.length_m(),
        Evaluand::Spline(doc) => crate::options::control_polygon_length(doc),
    };
    budget.check_stations("the line", length, step_m)
}

/// The first QP [`optimize`] solves on `problem` (the first iteration's first screening
/// round) and the accuracy it solves it to, built by the pipeline's own code: for the
/// benchmark of one QP (`benches/pipeline.rs`), not a stable API.
#[doc(hidden)]
pub fn first_qp(problem: &Problem) -> Result<(crate::qp::Qp, crate::qp::Accuracy)> {
    let clock = Clock::new(None);
    problem.check(&Budget::default())?;
    iterate::first_qp(problem.loop_input(&clock)?, &clock)
}

/// Optimize with no deadline.
pub fn optimize(problem: &Problem) -> Result<Solution> {
    optimize_until(problem, None)
}

/// Optimize, abandoning the job with [`Error::DeadlineExceeded`] past `deadline` (enforced
/// through the QP solver's time limit and between stages), within the default [`Budget`].
pub fn optimize_until(problem: &Problem, deadline: Option<Instant>) -> Result<Solution> {
    optimize_within(problem, deadline, &Budget::default())
}

/// [`optimize_until`] within `budget` (the service's `--max-stations`): [`line_stage`], then
/// [`speed_stage`].
pub fn optimize_within(
    problem: &Problem,
    deadline: Option<Instant>,
    budget: &Budget,
) -> Result<Solution> {
    let line = line_stage(problem, deadline, budget)?;
    speed_stage(problem, &line, deadline)
}

/// The line stage of an optimization: the checks, the reference fit, the knots, stations and
/// limit rows, the QP loop, up to the optimized spline, and both lines resampled at the
/// stations with the optimized line's excursions. Under the curvature objective it
/// reads of the vehicle only its clearance (half the width plus the margin), so variants of
/// one line in acceleration limits or top speed share it ([`speed_stage`] each).
#[derive(Debug, Clone)]
pub struct LineStage {
    line: iterate::OptimizedLine,
    /// Under the curvature objective, where its loop ended: what a lap-time problem on the
    /// same track, clearance and options starts from ([`line_stage_from`]).
    start: Option<Arc<CurvatureEnd>>,
    /// Whether this (lap-time) stage continued from another stage's curvature end.
    continued: bool,
    /// Both lines at the stations, without their speed profiles (which the vehicle's
    /// acceleration limits shape): what the speed stage starts from.
    stations: Stations,
    /// The track as drawn, made by the first answer that needs it and shared by every result
    /// on this stage ([`LineStage::track_view`]).
    view: OnceLock<Arc<TrackView>>,
}

/// The optimized and the reference line resampled at the stations (their speed columns
/// empty) and the optimized line's excursions: everything of the speed stage that depends
/// only on the line, the track, the clearance and the step, all in a [`LineStage`]'s key.
#[derive(Debug, Clone)]
struct Stations {
    path: Path,
    length: f64,
    reference: Path,
    reference_length: f64,
    excursions: Vec<Excursion>,
    ms: f64,
}

impl LineStage {
    /// The track as drawn (its points and the edges the limits are measured against) for
    /// `track`, the track of this stage's problem, from the edges the stage already built;
    /// made once per stage, so every variant on it shares one copy.
    pub fn track_view(&self, track: &Track) -> Arc<TrackView> {
        Arc::clone(
            self.view
                .get_or_init(|| Arc::new(view_of(track, &self.line.geometry))),
        )
    }

    /// Approximate heap size, bytes (for a byte-bounded cache): the splines, the arc table,
    /// the track's three polylines and its view.
    pub fn weight_bytes(&self) -> usize {
        let l = &self.line;
        let spline = |s: &crate::spline::Spline| 24 * (s.ctrl.len() + s.knots.len() + 4);
        let g = &l.geometry;
        // the arc table: three columns per piece and the reference's power form (8 numbers
        // per span and axis)
        spline(&l.spline)
            + spline(&l.reference)
            + 24 * l.reference_arc.u.len()
            + 128 * l.reference.ctrl.len()
            + 80 * (g.centre.pts.len() + g.left.pts.len() + g.right.pts.len())
            // the track view once made: a track point per centre point, both edges
            + 32 * g.centre.pts.len()
            + 16 * (g.left.pts.len() + g.right.pts.len())
            + 8 * (l.report.objective_history.len() + l.report.qp_solve_ms.len())
            + 48 * l.report.lap_time_starts.len()
            + 64 * (self.stations.path.s_m.len() + self.stations.reference.s_m.len())
            + 48 * self.stations.excursions.len()
            + self.start.as_ref().map_or(0, |e| e.weight_bytes())
            + 512
    }

    /// The line's largest excursion beyond `clearance_m` to an edge on the final dense check,
    /// m (0 inside): a result's `max_track_limit_violation_m`.
    pub fn max_track_limit_violation_m(&self, clearance_m: f64) -> f64 {
        (clearance_m - self.line.min_clearance_m).max(0.0)
    }

    /// The time of the work that made this stage, ms: its fit, its loop and its resampling.
    fn job_ms(&self) -> f64 {
        self.line.fit_ms + self.line.qp_ms + self.stations.ms
    }

    /// Make `ms` this stage's whole time ([`LineStage::job_ms`]), the difference counted
    /// as loop time (`timings_ms.qp`): the time of the starts and runs it was chosen from.
    fn set_job_ms(&mut self, ms: f64) {
        self.line.qp_ms = ms - self.line.fit_ms - self.stations.ms;
    }

    /// Whether a refinement of this lap-time start (of the chosen one, after the choice) ran
    /// (`solver.lap_time_refine`, [`refine_problem`]), whichever line answers.
    pub fn refinement_ran(&self) -> bool {
        self.line.report.lap_time_refine.is_some()
    }

    /// Whether this stage continued from another stage's curvature end ([`line_stage_from`])
    /// instead of running the curvature loop itself (with several lap-time starts: every
    /// start did).
    pub fn continued(&self) -> bool {
        self.continued
    }

    /// What `solver.reused` lists for an answer on this stage, `reused` saying whether the
    /// stage itself came from a cache: [`REUSED_LINE`]; else, for a lap-time stage that
    /// continued from a cached curvature stage, [`REUSED_CURVATURE_LINE`]; else nothing.
    pub fn reused(&self, reused: bool, start_reused: bool) -> Vec<String> {
        if reused {
            vec![REUSED_LINE.to_string()]
        } else if self.continued && start_reused {
            vec![REUSED_CURVATURE_LINE.to_string()]
        } else {
            Vec::new()
        }
    }
}

/// `solver.reused`: the line stage came from the stage cache (an earlier request that
/// differed only in what the line does not depend on).
pub const REUSED_LINE: &str = "line";
/// `solver.reused`: the lap-time loop continued from the cached minimum-curvature line of
/// the same track, clearance and options.
pub const REUSED_CURVATURE_LINE: &str = "curvature_line";
/// Every name `solver.reused` can list.
pub const REUSED_STAGES: [&str; 2] = [REUSED_LINE, REUSED_CURVATURE_LINE];

/// Under the lap-time objective, the same problem under the curvature objective (with the
/// default of every option declared `only "lap_time"`, so its stage is a plain curvature
/// request's): its line stage is where the lap-time loop starts ([`line_stage_from`]);
/// `None` otherwise.
pub fn curvature_problem(problem: &Problem) -> Option<Problem> {
    use crate::options::{Objective, OptionsParams};
    if problem.options.params().objective != Objective::LapTime {
        return None;
    }
    let options = Options::new(OptionsParams {
        objective: Objective::Curvature,
        ..problem
            .options
            .params()
            .read_under(Objective::Curvature.as_str())
    })
    .ok()?;
    Some(Problem {
        track: problem.track.clone(),
        vehicle: problem.vehicle.clone(),
        options,
    })
}

/// Under the lap-time objective, the [`curvature_problem`] of each of `problem`'s
/// [`start_problems`], in start order: their line stages, given to [`line_stage_from`] in
/// this order, are where the starts' lap-time loops begin. Empty otherwise.
pub fn curvature_problems(problem: &Problem) -> Vec<Problem> {
    start_problems(problem)
        .iter()
        .filter_map(curvature_problem)
        .collect()
}

/// Under the lap-time objective, the problem each start's loop solves, in start order:
/// `problem` itself, then its further [`lap_time_starts`]. Each start's line is
/// [`start_line_stage`] of its problem, and [`chosen_start`] makes the stage of `problem`
/// from them: so an adapter may compute the starts one after another ([`line_stage_from`])
/// or side by side (the service, the CLI), with the same line. Empty under the curvature
/// objective.
pub fn start_problems(problem: &Problem) -> Vec<Problem> {
    if problem.options.params().objective != crate::options::Objective::LapTime {
        return Vec::new();
    }
    std::iter::once(problem.clone())
        .chain(lap_time_starts(problem))
        .collect()
}

/// What an optimization's line reads of its vehicle ([`line_reads`]): variants equal in it
/// share one [`LineStage`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LineReads<'a> {
    /// Under the curvature objective: the clearance (half the width plus the margin), m.
    Clearance(f64),
    /// Under the lap-time objective: the whole vehicle, whose limits shape the line.
    Vehicle(&'a Vehicle),
}

/// What the line stage of `vehicle` under `options` reads of the vehicle: the one statement
/// of it, for the stage cache's key and the sweeps' grouping.
pub fn line_reads<'a>(vehicle: &'a Vehicle, options: &Options) -> LineReads<'a> {
    match options.params().objective {
        crate::options::Objective::Curvature => LineReads::Clearance(vehicle.clearance_m()),
        crate::options::Objective::LapTime => LineReads::Vehicle(vehicle),
    }
}

/// [`LineStage`] of `problem`, abandoned past `deadline`.
pub fn line_stage(
    problem: &Problem,
    deadline: Option<Instant>,
    budget: &Budget,
) -> Result<LineStage> {
    line_stage_from(problem, &[], deadline, budget)
}

/// [`line_stage`], for a lap-time `problem` whose starts continue from `starts`, the line
/// stages of its [`curvature_problems`] in their order (or fewer: a start without one runs
/// its curvature loop): the curvature loop is not run again, and the line is the one
/// [`line_stage`] gives (each lap-time loop continues from a copy of where its curvature
/// loop ended). A stage without a curvature end (another objective's stage), or of
/// another shape (another track's, another start's), is ignored.
///
/// The starts ([`start_problems`]) run one after another, and [`chosen_start`] makes the
/// stage from their lines; the first error that is not a start's to leave out ends the job
/// at once, and when no start gives a line the request's own start's error is the answer.
pub fn line_stage_from(
    problem: &Problem,
    starts: &[&LineStage],
    deadline: Option<Instant>,
    budget: &Budget,
) -> Result<LineStage> {
    let problems = start_problems(problem);
    let Some((own, further)) = problems.split_first() else {
        return start_line_stage(problem, starts.first().copied(), deadline, budget);
    };
    let first = start_line_stage(own, starts.first().copied(), deadline, budget);
    if matches!(&first, Err(e) if !start_left_out(e)) {
        return first;
    }
    let mut lines = Vec::with_capacity(further.len());
    for (k, start) in further.iter().enumerate() {
        let line = start_line_stage(start, starts.get(k + 1).copied(), deadline, budget);
        let ends = matches!(&line, Err(e) if !start_left_out(e));
        lines.push(line);
        if ends {
            break;
        }
    }
    chosen_start(problem, first, lines, deadline)
}

/// Whether the error `e` of a lap-time start ([`start_problems`], the request's own
/// included, when there are more than one) leaves that start out instead of ending the job:
/// no line fits at its control-point count (infeasible), a check refuses its problem (a
/// budget, or too few stations per control point on a small track), or its QP failed (a
/// narrow custom range at one count can stall a QP that another count solves). The answer
/// lists it (`solver.lap_time_starts_left_out`), and is the request's own start's error
/// when no start gives a line. Any other error (the deadline) ends the job.
pub fn start_left_out(e: &Error) -> bool {
    // exhaustive, so that a new kind of error is a decision here (and a line of
    // `left_out_codes`), not a silent `false`
    match e {
        Error::Infeasible { .. } | Error::InvalidInput { .. } | Error::Solver { .. } => true,
        Error::DeadlineExceeded { .. } => false,
    }
}

/// The codes ([`Error::code`]) of the errors that leave a lap-time start out
/// ([`start_left_out`]): what `solver.lap_time_starts_left_out[].error` may say, for the
/// schema.
pub fn left_out_codes() -> Vec<&'static str> {
    // one error of each kind
    let every = [
        Error::invalid("options", ""),
        Error::Infeasible {
            message: String::new(),
        },
        Error::Solver {
            message: String::new(),
        },
        Error::DeadlineExceeded {
            elapsed_ms: 0.0,
            limit_ms: 0.0,
        },
    ];
    every
        .iter()
        .filter(|e| start_left_out(e))
        .map(Error::code)
        .collect()
}

/// The line stage of a lap-time `problem` from the outcome of its first start, `first` (the
/// request's own), and `further`, the outcomes of the further [`start_problems`]'
/// [`start_line_stage`]s in their order (the list may end early at an error). The first
/// error in start order that is not [`start_left_out`] is the answer. With one start,
/// `first` is the answer. With more, the stage is the fastest start's line within the
/// limits ([`LIMIT_TOLERANCE_M`]), a start's line being its refinement where that answered
/// ([`start_line_stage`]), its report listing every start that gave a line
/// (`solver.lap_time_starts`) and every one left out (`solver.lap_time_starts_left_out`, the
/// request's own included: its count is one the starts try, as 1.2 times it is), and its
/// `timings_ms.qp` the other starts' time too; when no start gives a line, the answer is
/// the first start's error. Ranking the starts (a QSS at finer stations each) honours
/// `deadline`.
pub fn chosen_start(
    problem: &Problem,
    first: Result<LineStage>,
    further: Vec<Result<LineStage>>,
    deadline: Option<Instant>,
) -> Result<LineStage> {
    if further.is_empty() {
        return first;
    }
    let left = |start: &Problem, e: &Error| LeftOutStart::new(start.control_point_count(), e);
    let mut stages = Vec::with_capacity(1 + further.len());
    // the first start is `problem` itself
    let first_error = match first {
        Ok(stage) => {
            stages.push(stage);
            None
        }
        Err(e) if start_left_out(&e) => Some(e),
        Err(e) => return Err(e),
    };
    let mut left_out: Vec<LeftOutStart> = first_error.iter().map(|e| left(problem, e)).collect();
    // the further starts' problems, for the control points of those left out
    let problems = start_problems(problem);
    for (line, start) in further.into_iter().zip(problems.iter().skip(1)) {
        match line {
            Ok(stage) => stages.push(stage),
            Err(e) if start_left_out(&e) => left_out.push(left(start, &e)),
            Err(e) => return Err(e),
        }
    }
    if let Some(e) = first_error.filter(|_| stages.is_empty()) {
        // no start gave a line: the request's own start's error is the answer's
        return Err(e);
    }
    // the job continued from curvature stages if every start did
    let continued = stages.iter().all(|s| s.continued);
    let clock = Clock::new(deadline);
    let mut starts: Vec<LapTimeStart> = stages
        .iter()
        .map(|s| start_summary(problem, s, &clock))
        .collect::<Result<_>>()?;
    let all_ms: f64 = stages.iter().map(LineStage::job_ms).sum();
    let chosen = fastest_within_limits(&starts);
    starts[chosen].chosen = true;
    let mut stage = stages.swap_remove(chosen);
    stage.set_job_ms(all_ms);
    stage.continued = continued;
    stage.line.report.lap_time_starts = starts;
    stage.line.report.lap_time_starts_left_out = left_out;
    Ok(stage)
}

/// What `solver.lap_time_starts` (or `lap_time_refine`) says of `stage`, a line of
/// `problem`'s: its control points, the lap the speed stage gives it and its lap at
/// [`LAP_RANKING_SUBDIVISION`] times finer stations, its excursion and QPs. Fails only past
/// the deadline of `clock`.
fn start_summary(problem: &Problem, stage: &LineStage, clock: &Clock) -> Result<LapTimeStart> {
    let ends = Ends::of(
        problem.track.is_closed(),
        problem.options.params(),
        &problem.vehicle,
    );
    let st = &stage.stations;
    // the metrics the speed stage gives this line (without keeping its profile)
    let (_, lap) = profiled(&st.path, st.length, &problem.vehicle, ends, false);
    let fine_step = (problem.step_m() / LAP_RANKING_SUBDIVISION).max(*STEP_RANGE_M.start());
    let (fine, length, _) =
        discretize(&stage.line.spline, fine_step, None, Hints::Parameter, clock)?;
    let (_, fine_lap) = profiled(&fine, length, &problem.vehicle, ends, false);
    Ok(LapTimeStart {
        control_points: stage.line.spline.ctrl.len(),
        lap_time_s: lap.lap_time_s,
        fine_lap_time_s: fine_lap.lap_time_s,
        max_track_limit_violation_m: stage
            .max_track_limit_violation_m(problem.vehicle.clearance_m()),
        qp_count: stage.line.report.qp_count,
        chosen: false,
    })
}

/// The spline the lap-time refinement of `problem` starts from ([`refine_problem`]):
/// `start`'s line (the line of that lap-time start, [`start_problems`]) with a knot at the
/// middle of every span (the same curve, [`Spline::with_halved_spans`]). None for the
/// curvature objective, with 0 refinement iterations, and where the control points are
/// fixed (a section, an initial spline). The refinement then holds its control points to
/// [`MIN_STATIONS_PER_CONTROL_POINT`] stations each, and is left out where they have fewer.
pub fn refinable(problem: &Problem, start: &LineStage) -> Option<Spline> {
    refines(problem).then(|| start.line.spline.with_halved_spans())
}

/// The lap-time refinement of `problem` from `fine` ([`refinable`]): the same problem from
/// that spline, run for `options.lap_time_refine_iterations` lap-time iterations and no
/// curvature loop, at the station step `step_m` (an error where that is out of range).
pub fn refine_problem(problem: &Problem, fine: Spline, step_m: f64) -> Result<Problem> {
    use crate::options::OptionsParams;
    let p = problem.options.params();
    let options = Options::new(OptionsParams {
        control_points: None,
        control_spacing_m: None,
        step_m: Some(step_m),
        lap_time_iterations: p.lap_time_refine_iterations,
        lap_time_starts: 1,
        lap_time_refine_iterations: 0,
        initial_spline: Some(spline_doc(&fine)),
        ..p.clone()
    })?;
    Ok(Problem {
        track: problem.track.clone(),
        vehicle: problem.vehicle.clone(),
        options,
    })
}

/// Whether a lap-time start `problem` may refine its line
/// ([`refine_problem`]): under the lap-time objective, with refinement iterations, and free
/// control points.
fn refines(problem: &Problem) -> bool {
    lap_time_control_points_free(problem) && problem.options.params().lap_time_refine_iterations > 0
}

/// Whether `problem` is a lap-time problem whose control points are free to move: what
/// further starts ([`lap_time_starts`]) and the refinement ([`refine_problem`]) need. A
/// section fixes the rest of the line, and an initial spline's control points are the base.
fn lap_time_control_points_free(problem: &Problem) -> bool {
    let p = problem.options.params();
    p.objective == crate::options::Objective::LapTime
        && p.section.is_none()
        && p.initial_spline.is_none()
}

/// `start` (the line of the lap-time start `problem`), or its refinement
/// ([`refine_problem`]) where that is faster within the limits ([`fastest_within_limits`];
/// the start's own line wins a tie), `solver.lap_time_refine` saying which. Each start is
/// refined, as each may reach another optimum at twice its control points, and so the
/// refinements run side by side where the starts do. The refinement runs at the start's
/// step, or at half of it where the start's line is not resolved by its stations
/// ([`UNRESOLVED_LAP_EXCESS`]), and a refined line that answers is then at that step. A
/// refinement whose finer spline has too few stations per control point at the start's step
/// (with fewer the loop's line wiggles between its stations: at four times the control
/// points Austin's loop saw a lap of 108.6 s on its own stations for a line the speed stage
/// gave 152.5 s), at which no line fits, or whose QP fails is left out, as a further start
/// is ([`start_left_out`]): the start's line answers, and `solver.lap_time_refine_left_out`
/// says why instead of `solver.lap_time_refine`. Any other error (the deadline) ends the
/// job. The answer
/// keeps the start's reference line and its fit time; its loop time and QPs (`qp_count`,
/// `qp_fallbacks`, `qp_solve_ms`) are both runs' whichever line answers, and a refined
/// answer's report goes on from the start's (`iterations` and the histories both runs';
/// `lap_time_refine.qp_count` the refinement's own).
fn refined(
    problem: &Problem,
    start: LineStage,
    deadline: Option<Instant>,
    budget: &Budget,
) -> Result<LineStage> {
    let Some(fine) = refinable(problem, &start) else {
        return Ok(start);
    };
    let count = fine.ctrl.len();
    let left_out = |mut start: LineStage, e: &Error| {
        start.line.report.lap_time_refine_left_out = Some(LeftOutStart::new(count, e));
        start
    };
    // the checks first: the start's summary is for choosing the refinement's step
    if let Some(e) = problem.stations_refusal(count) {
        return Ok(left_out(start, &e));
    }
    let clock = Clock::new(deadline);
    let own = start_summary(problem, &start, &clock)?;
    let step = problem.step_m();
    let unresolved = own.fine_lap_time_s > own.lap_time_s * (1.0 + UNRESOLVED_LAP_EXCESS);
    let step = if unresolved {
        (0.5 * step).max(*STEP_RANGE_M.start())
    } else {
        step
    };
    let outcome = refine_problem(problem, fine, step)
        .and_then(|p| line_stage_of(&p, None, true, deadline, budget));
    match outcome {
        Ok(fine_stage) => settled(problem, (start, own), fine_stage, deadline),
        Err(e) if start_left_out(&e) => Ok(left_out(start, &e)),
        Err(e) => Err(e),
    }
}

/// A lap-time start's line whose lap at [`LAP_RANKING_SUBDIVISION`] times finer stations
/// exceeds its lap at its own by more than this fraction is not resolved by its stations
/// (a hairpin tighter between them than they say), and its refinement runs at half the
/// step ([`refined`]). No start's line passes it on the 20 circuits, nor on the
/// F1TENTH copies but Yas Marina's, where every start's line was 0.7–1.3% out.
const UNRESOLVED_LAP_EXCESS: f64 = 2.5e-3;

/// Which of `start` (the line of the lap-time start `problem`, with `own`, its
/// [`start_summary`]) and `fine_stage` (its refinement's) answers, as [`refined`] says, with
/// the report and times of both runs.
fn settled(
    problem: &Problem,
    (start, own): (LineStage, LapTimeStart),
    mut fine_stage: LineStage,
    deadline: Option<Instant>,
) -> Result<LineStage> {
    let clock = Clock::new(deadline);
    let mut summaries = [own, start_summary(problem, &fine_stage, &clock)?];
    let wins = fastest_within_limits(&summaries) == 1;
    summaries[1].chosen = wins;
    let all_ms = start.job_ms() + fine_stage.line.qp_ms + fine_stage.stations.ms;
    let mut stage = if wins {
        let c = start;
        let line = &mut fine_stage.line;
        // the reference line, its stations and the fit are the start's: the refinement's
        // base was the start's line
        line.reference = c.line.reference;
        line.reference_arc = c.line.reference_arc;
        line.fit_ms = c.line.fit_ms;
        // the report goes on from the start's: its QPs and iterations, then the
        // refinement's, and their histories after that start's (the refinement's first
        // entry, that start's line on the finer spline's cost stations, left out)
        let (r, from) = (&mut line.report, c.line.report);
        (r.qp_count, r.qp_fallbacks, r.qp_solve_ms) = joined_qps(&from, r);
        r.iterations += from.iterations;
        for (own, before) in [
            (&mut r.objective_history, from.objective_history),
            (&mut r.lap_time_history_s, from.lap_time_history_s),
        ] {
            let after = own.split_off(own.len().min(1));
            *own = before;
            own.extend(after);
        }
        fine_stage.stations.reference = c.stations.reference;
        fine_stage.stations.reference_length = c.stations.reference_length;
        fine_stage.continued = c.continued;
        fine_stage
    } else {
        // the start's line answers; its QPs count the refinement's too, as its time does
        let mut c = start;
        let r = &mut c.line.report;
        (r.qp_count, r.qp_fallbacks, r.qp_solve_ms) = joined_qps(r, &fine_stage.line.report);
        c
    };
    stage.set_job_ms(all_ms);
    let [_, refine] = summaries;
    stage.line.report.lap_time_refine = Some(refine);
    Ok(stage)
}

/// The QP work of two runs of one job, `earlier` then `later`: their QPs, their fallbacks
/// and each QP's time in order (`qp_count`, `qp_fallbacks`, `qp_solve_ms`).
fn joined_qps(
    earlier: &crate::solution::SolverReport,
    later: &crate::solution::SolverReport,
) -> (usize, usize, Vec<f64>) {
    (
        earlier.qp_count + later.qp_count,
        earlier.qp_fallbacks + later.qp_fallbacks,
        [earlier.qp_solve_ms.as_slice(), &later.qp_solve_ms].concat(),
    )
}

/// Which of `starts` (not empty) answers: the fastest line within [`LIMIT_TOLERANCE_M`] of
/// the limits (the solver's tolerance), by its lap at the finer stations
/// (`fine_lap_time_s`, [`LAP_RANKING_SUBDIVISION`]); when none is, the least outside (a
/// line outside is often faster for the corner it cuts: on Sepang with two lap-time
/// iterations, a start 18.5 cm outside was 0.49 s faster than one 1.9 cm outside); the
/// first of equals.
fn fastest_within_limits(starts: &[LapTimeStart]) -> usize {
    let rank = |s: &LapTimeStart| {
        let outside = s.max_track_limit_violation_m > LIMIT_TOLERANCE_M;
        (
            outside,
            if outside {
                s.max_track_limit_violation_m
            } else {
                0.0
            },
            s.fine_lap_time_s,
        )
    };
    (1..starts.len()).fold(0, |best, k| {
        if rank(&starts[k]) < rank(&starts[best]) {
            k
        } else {
            best
        }
    })
}

/// The further starts of a lap-time `problem` (`options.lap_time_starts`, after the first,
/// which is `problem` itself): the same problem with one start, at the station step of
/// `problem` and the control-point count [`LAP_TIME_START_CONTROL_FACTORS`] gives, counts
/// the first or an earlier start already has left out. None for the curvature objective, and
/// where the control points are fixed: a section (the rest of the line must stay as it is)
/// or an initial spline (its control points are the base).
pub fn lap_time_starts(problem: &Problem) -> Vec<Problem> {
    use crate::options::{OptionsParams, CONTROL_POINT_RANGE};
    let p = problem.options.params();
    if !lap_time_control_points_free(problem) || p.lap_time_starts <= 1 {
        return Vec::new();
    }
    let track = &problem.track;
    let n0 = problem.control_point_count();
    let mut counts = vec![n0];
    let mut out = Vec::new();
    for f in LAP_TIME_START_CONTROL_FACTORS
        .iter()
        .take(p.lap_time_starts)
        .skip(1)
    {
        let n = ((n0 as f64 * f).round() as usize)
            .clamp(*CONTROL_POINT_RANGE.start(), *CONTROL_POINT_RANGE.end());
        if counts.contains(&n) {
            continue;
        }
        counts.push(n);
        let Ok(options) = Options::new(OptionsParams {
            control_points: Some(n),
            control_spacing_m: None,
            step_m: Some(problem.step_m()),
            lap_time_starts: 1,
            ..p.clone()
        }) else {
            continue;
        };
        out.push(Problem {
            track: track.clone(),
            vehicle: problem.vehicle.clone(),
            options,
        });
    }
    out
}

/// The line of one start ([`start_problems`]): `problem`'s checks and loop, continued from
/// `start`'s curvature end where it has one of the same shape, and its stations, then its
/// refinement ([`refine_problem`]), which answers where it is faster within the limits;
/// under the curvature objective, the whole line stage.
pub fn start_line_stage(
    problem: &Problem,
    start: Option<&LineStage>,
    deadline: Option<Instant>,
    budget: &Budget,
) -> Result<LineStage> {
    let line = line_stage_of(problem, start, false, deadline, budget)?;
    refined(problem, line, deadline, budget)
}

/// [`start_line_stage`]; with `from_base`, under the lap-time objective, the lap-time loop
/// starts from the base line (the initial spline) itself, without a curvature loop.
fn line_stage_of(
    problem: &Problem,
    start: Option<&LineStage>,
    from_base: bool,
    deadline: Option<Instant>,
    budget: &Budget,
) -> Result<LineStage> {
    let clock = Clock::new(deadline);
    problem.check(budget)?;
    let end = start.and_then(|s| s.start.as_deref());
    let (line, kept, continued) =
        optimize_line_from(problem.loop_input(&clock)?, end, from_base, &clock)?;
    let t0 = clock.ms();
    let step_m = problem.step_m();
    let (path, length, us) = discretize(
        &line.spline,
        step_m,
        Some(&line.geometry),
        Hints::Parameter,
        &clock,
    )?;
    // with the edges, so the reference path (`include=reference_path`) has its offsets too
    let (reference, reference_length, _) = discretize_with(
        &line.reference,
        &line.reference_arc,
        step_m,
        Some(&line.geometry),
        Hints::Parameter,
        &clock,
    )?;
    let excursions = excursions(
        &path,
        (&us, Hints::Parameter),
        &line.near_edges,
        &line.geometry,
        problem.vehicle.clearance_m(),
        problem.track.is_closed(),
    );
    let ms = clock.ms() - t0;
    Ok(LineStage {
        line,
        start: kept.map(Arc::new),
        continued,
        stations: Stations {
            path,
            length,
            reference,
            reference_length,
            excursions,
            ms,
        },
        view: OnceLock::new(),
    })
}

/// The speed stage: both lines' QSS profiles and metrics, on the stations the [`LineStage`]
/// resampled (a stage of the same track, clearance and options and, under the lap-time
/// objective, vehicle), abandoned past `deadline`. `timings_ms.fit` and `qp` are the line
/// stage's; `qss` is its resampling plus this stage's own time, and `total` their sum.
pub fn speed_stage(
    problem: &Problem,
    stage: &LineStage,
    deadline: Option<Instant>,
) -> Result<Solution> {
    speed_stage_of(problem, &problem.vehicle, stage, deadline, Detail::ALL)
}

/// Which of a [`Solution`]'s larger members [`speed_stage_of`] fills: a sweep's variant
/// builds only those it answers with. A member left out is empty (`path`, `reference_path`,
/// the spline's lists) or zero (`reference.metrics`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Detail {
    /// `path`: the optimized line's stations with their profile.
    pub path: bool,
    /// `reference.metrics`: the reference line's own QSS profile (half the stage's cost).
    pub reference: bool,
    /// `reference_path`: the reference line's stations with their profile.
    pub reference_path: bool,
    /// `spline`: the optimized spline's knots and control points.
    pub spline: bool,
}

impl Detail {
    /// Every member.
    pub const ALL: Detail = Detail {
        path: true,
        reference: true,
        reference_path: true,
        spline: true,
    };
    /// None of them: the optimized line's metrics (a sweep's default answer).
    pub const METRICS: Detail = Detail {
        path: false,
        reference: false,
        reference_path: false,
        spline: false,
    };

    /// The members, in the field order.
    pub fn members(&self) -> [bool; 4] {
        let Detail {
            path,
            reference,
            reference_path,
            spline,
        } = *self;
        [path, reference, reference_path, spline]
    }
}

/// [`speed_stage`] of `vehicle` (which must read as `problem`'s does to the line stage:
/// [`line_reads`]), filling only the members `detail` names.
pub fn speed_stage_of(
    problem: &Problem,
    vehicle: &Vehicle,
    stage: &LineStage,
    deadline: Option<Instant>,
    detail: Detail,
) -> Result<Solution> {
    let clock = Clock::new(deadline);
    clock.check()?;
    let line = &stage.line;
    let st = &stage.stations;
    let opts = problem.options.params();
    let m = vehicle.clearance_m();
    let ends = Ends::of(problem.track.is_closed(), opts, vehicle);
    let (path, metrics_opt) = profiled(&st.path, st.length, vehicle, ends, detail.path);
    let (ref_path, metrics_ref) = if detail.reference || detail.reference_path {
        profiled(
            &st.reference,
            st.reference_length,
            vehicle,
            ends,
            detail.reference_path,
        )
    } else {
        (Path::default(), Metrics::default())
    };
    let t_qp = line.fit_ms + line.qp_ms;
    let total = t_qp + st.ms + clock.ms();
    let solution = Solution {
        spline: if detail.spline {
            spline_doc(&line.spline)
        } else {
            SplineDoc {
                degree: 3,
                periodic: line.spline.knots.is_periodic(),
                knots: Vec::new(),
                control_points: Vec::new(),
            }
        },
        path,
        metrics: metrics_opt,
        reference: RefDoc {
            metrics: metrics_ref,
        },
        solver: line.report.clone(),
        timings_ms: Timings {
            fit: line.fit_ms,
            qp: line.qp_ms,
            qss: total - t_qp,
            total,
        },
        max_track_limit_violation_m: stage.max_track_limit_violation_m(m),
        max_custom_limit_violation_m: line.max_custom_limit_violation_m,
        min_edge_distance_m: line.min_clearance_m,
        track_limit_excursions: st.excursions.clone(),
        reference_path: ref_path,
    };
    check_solution(&solution)?;
    Ok(solution)
}

/// A result must carry finite numbers only (serde would write a non-finite `f64` as `null`):
/// with every input bounded this holds, so a non-finite number is a bug, reported as
/// [`Error::Solver`] instead of being sent as a success. `parts` are the result's members:
/// the large columns are scanned as they are, the small records through serde.
fn finite(
    what: &str,
    columns: &[(&str, &[f64])],
    records: &[(&str, serde_json::Value)],
) -> Result<()> {
    fn has_null(v: &serde_json::Value) -> bool {
        match v {
            serde_json::Value::Null => true,
            serde_json::Value::Array(items) => items.iter().any(has_null),
            serde_json::Value::Object(map) => map.values().any(has_null),
            _ => false,
        }
    }
    let bad = columns
        .iter()
        .find(|(_, c)| c.iter().any(|x| !x.is_finite()))
        .map(|(name, _)| *name)
        .or_else(|| {
            records
                .iter()
                .find(|(_, v)| has_null(v))
                .map(|(name, _)| *name)
        });
    match bad {
        None => Ok(()),
        Some(name) => Err(Error::Solver {
            message: format!("{what} has a non-finite number in `{name}`"),
        }),
    }
}

/// [`finite`] over a solution.
fn check_solution(s: &Solution) -> Result<()> {
    let ctrl: Vec<f64> = s.spline.control_points.iter().flatten().copied().collect();
    let mut columns = s.path.columns().to_vec();
    columns.extend([
        ("spline.knots", &s.spline.knots[..]),
        ("spline.control_points", &ctrl[..]),
        ("solver.objective_history", &s.solver.objective_history[..]),
        (
            "max_track_limit_violation_m",
            std::slice::from_ref(&s.max_track_limit_violation_m),
        ),
        (
            "min_edge_distance_m",
            std::slice::from_ref(&s.min_edge_distance_m),
        ),
    ]);
    let custom: Vec<f64> = s.max_custom_limit_violation_m.into_iter().collect();
    columns.push(("max_custom_limit_violation_m", &custom));
    let excess: Vec<f64> = s.solver.status.excess_m().into_iter().collect();
    columns.push(("solver.excess_m", &excess));
    finite(
        "the optimized line",
        &columns,
        &[
            ("metrics", record(&s.metrics)),
            ("reference.metrics", record(&s.reference.metrics)),
            ("timings_ms", record(&s.timings_ms)),
        ],
    )
}

/// [`finite`] over an evaluation.
fn check_evaluation_result(e: &Evaluation) -> Result<()> {
    let limits: Vec<f64> = e
        .max_track_limit_violation_m
        .into_iter()
        .chain(e.min_edge_distance_m)
        .collect();
    let mut columns = e.path.columns().to_vec();
    columns.push(("track limits", &limits));
    finite(
        "the evaluated line",
        &columns,
        &[
            ("metrics", record(&e.metrics)),
            ("timings_ms", record(&e.timings_ms)),
        ],
    )
}

/// A small record as a JSON value (`null` if it cannot be encoded).
fn record<T: serde::Serialize>(value: &T) -> serde_json::Value {
    serde_json::to_value(value).unwrap_or(serde_json::Value::Null)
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

/// Resample `spline` at ~`step_m` of arc length (at least 8 stations); with a track, the
/// lateral offsets `n_m`, found along the track as `hints` says. Returns the path, the
/// line's length and the stations' parameters. Fails only past the deadline.
fn discretize(
    spline: &Spline,
    step_m: f64,
    geo: Option<&TrackGeometry>,
    hints: Hints,
    clock: &Clock,
) -> Result<(Path, f64, Vec<f64>)> {
    discretize_with(spline, &ArcTable::new(spline), step_m, geo, hints, clock)
}

/// [`discretize`] with the spline's arc-length table at hand.
fn discretize_with(
    spline: &Spline,
    arc: &ArcTable,
    step_m: f64,
    geo: Option<&TrackGeometry>,
    hints: Hints,
    clock: &Clock,
) -> Result<(Path, f64, Vec<f64>)> {
    clock.check()?;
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
    for (i, &u) in us.iter().enumerate() {
        clock.check_every(i)?;
        let c = poly.eval_from(u, &mut cursor);
        path.x_m.push(c.p[0]);
        path.y_m.push(c.p[1]);
        path.psi_rad.push(psi_tum(c.tangent()));
        path.kappa_radpm.push(c.curvature());
        if let Some(g) = geo {
            let hint = match hints {
                Hints::Parameter => g.hint(u),
                Hints::Follow => {
                    let h = g.locate(c.p, prev);
                    prev = Some(h);
                    h
                }
            };
            path.n_m.push(g.offset(c.p, hint).0);
        }
    }
    Ok((path, length, us))
}

/// The metrics of `stations` (a line without its profile) for `vehicle`, and, when `keep`,
/// the stations with their profile (else an empty path: no copy of the columns).
fn profiled(
    stations: &Path,
    length: f64,
    vehicle: &Vehicle,
    ends: Ends,
    keep: bool,
) -> (Path, Metrics) {
    if keep {
        let mut path = stations.clone();
        let metrics = path_metrics(&mut path, length, vehicle, ends);
        (path, metrics)
    } else {
        let profile = profile(stations, length, vehicle, ends);
        let metrics = metrics::compute(&stations.s_m, &stations.kappa_radpm, length, &profile);
        (Path::default(), metrics)
    }
}

fn profile(path: &Path, length: f64, vehicle: &Vehicle, ends: Ends) -> velocity::Profile {
    match ends {
        Ends::Closed => velocity::closed_profile(&path.s_m, &path.kappa_radpm, length, vehicle),
        Ends::Open { start_mps, end_mps } => {
            velocity::open_profile(&path.s_m, &path.kappa_radpm, start_mps, end_mps, vehicle)
        }
    }
}

/// Fill the profile into `path` and compute its metrics.
fn path_metrics(path: &mut Path, length: f64, vehicle: &Vehicle, ends: Ends) -> Metrics {
    let profile = profile(path, length, vehicle, ends);
    let metrics = metrics::compute(&path.s_m, &path.kappa_radpm, length, &profile);
    path.vx_mps = profile.vx_mps;
    path.ax_mps2 = profile.ax_mps2;
    metrics
}

/// The reference (centre-line fit) of `problem` as [`optimize`] fits it, discretized at
/// `step_m` with its velocity profile and lateral offsets: the line the optimized one is
/// compared with, e.g. for a picture. Re-runs the fit, so it costs a few ms.
pub fn reference_path(problem: &Problem) -> Result<Path> {
    let clock = Clock::new(None);
    let refl = reference::build(&problem.track, &problem.options, &clock)?;
    let geo = TrackGeometry::new(&problem.track, &clock)?;
    let (mut path, length, _) = discretize(
        &refl.spline,
        problem.step_m(),
        Some(&geo),
        Hints::Parameter,
        &clock,
    )?;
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
    evaluate_until(what, track, vehicle, step_m, None)
}

/// [`evaluate_any`], abandoned with [`Error::DeadlineExceeded`] past `deadline` (checked in
/// every stage), after [`check_evaluation`] with the default [`Budget`].
pub fn evaluate_until(
    what: &Evaluand,
    track: Option<&Track>,
    vehicle: &Vehicle,
    step_m: f64,
    deadline: Option<Instant>,
) -> Result<Evaluation> {
    evaluate_within(what, track, vehicle, step_m, deadline, &Budget::default())
}

/// [`evaluate_until`] within `budget` (the service's `--max-stations`).
pub fn evaluate_within(
    what: &Evaluand,
    track: Option<&Track>,
    vehicle: &Vehicle,
    step_m: f64,
    deadline: Option<Instant>,
    budget: &Budget,
) -> Result<Evaluation> {
    let clock = Clock::new(deadline);
    check_evaluation(what, step_m, budget)?;
    let evaluation = match what {
        Evaluand::Points(line) => evaluate_line(line, track, vehicle, step_m, budget, &clock),
        Evaluand::Spline(doc) => evaluate_doc(doc, track, vehicle, step_m, &clock),
    }?;
    check_evaluation_result(&evaluation)?;
    Ok(evaluation)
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
    evaluate_until(&Evaluand::Spline(doc.clone()), track, vehicle, step_m, None)
}

fn evaluate_doc(
    doc: &SplineDoc,
    track: Option<&Track>,
    vehicle: &Vehicle,
    step_m: f64,
    clock: &Clock,
) -> Result<Evaluation> {
    // checked by check_evaluation
    let spline = Spline::from_parts(doc.knots.clone(), doc.periodic, doc.control_points.clone());
    evaluate_built(&spline, track, vehicle, step_m, clock)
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
    evaluate_until(
        &Evaluand::Points(line.clone()),
        track,
        vehicle,
        step_m,
        None,
    )
}

fn evaluate_line(
    line: &Line,
    track: Option<&Track>,
    vehicle: &Vehicle,
    step_m: f64,
    budget: &Budget,
    clock: &Clock,
) -> Result<Evaluation> {
    let spline =
        interpolating_spline(line.points()).map_err(|e| Error::invalid("line", e.to_string()))?;
    check_line_spline(line, &spline, step_m, budget)?;
    evaluate_built(&spline, track, vehicle, step_m, clock)
}

/// The bounds of a spline document ([`MAX_LENGTH_M`] of control polygon) and the station
/// budget, on the spline through a line's points, before it is resampled: [`check_evaluation`]
/// bounds the points' polyline, but a spline through unevenly spaced points swings far
/// beyond it (30 points 1 m apart but one 5.6 km away: an 11 km polyline, a 1 983 km
/// spline, 2 million stations at 1 m and a 240 MB answer).
///
/// [`MAX_LENGTH_M`]: crate::track::MAX_LENGTH_M
fn check_line_spline(line: &Line, spline: &Spline, step_m: f64, budget: &Budget) -> Result<()> {
    use crate::track::{polyline_length, MAX_LENGTH_M};
    let polygon = polyline_length(&spline.ctrl, true);
    if polygon > MAX_LENGTH_M {
        return Err(Error::invalid(
            "line.points",
            format!(
                "the spline through the line's points is {:.1} km long (their polyline {:.1} \
                 km), at most {:.0} km is accepted: points spaced very unevenly make it swing \
                 wide; space them evenly",
                polygon / 1e3,
                line.length_m() / 1e3,
                MAX_LENGTH_M / 1e3
            ),
        ));
    }
    budget.check_stations("the spline through the line's points", polygon, step_m)
}

fn evaluate_built(
    spline: &Spline,
    track: Option<&Track>,
    vehicle: &Vehicle,
    step_m: f64,
    clock: &Clock,
) -> Result<Evaluation> {
    clock.check()?;
    let t_fit = clock.ms();
    let geo = track.map(|t| TrackGeometry::new(t, clock)).transpose()?;
    let (mut path, length, us) = discretize(spline, step_m, geo.as_ref(), Hints::Follow, clock)?;
    let ends = Ends::of(spline.knots.is_periodic(), &Default::default(), vehicle);
    let metrics = path_metrics(&mut path, length, vehicle, ends);
    let (viol, min_edge, outside) = match &geo {
        Some(g) => {
            let m = vehicle.clearance_m();
            let c = dense_check(spline, g, m, Hints::Follow, clock)?;
            (
                Some((m - c.min_clearance_m).max(0.0)),
                Some(c.min_clearance_m),
                excursions(
                    &path,
                    (&us, Hints::Follow),
                    &c.near,
                    g,
                    m,
                    spline.knots.is_periodic(),
                ),
            )
        }
        None => (None, None, Vec::new()),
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
        track_limit_excursions: outside,
    })
}

/// The stretches of `path` (its stations, at the spline parameters `us`, found along the
/// track as `hints` says) whose clearance to the edges of `geo` falls short of `m` by more
/// than [`LIMIT_TOLERANCE_M`], in order, measured where the line's dense check found it
/// `near` an edge; on a `closed` line a stretch over the start line is one, listed first,
/// ending below where it starts.
fn excursions(
    path: &Path,
    (us, hints): (&[f64], Hints),
    near: &NearEdges,
    geo: &TrackGeometry,
    m: f64,
    closed: bool,
) -> Vec<Excursion> {
    let mut runs: Vec<(usize, usize, f64)> = Vec::new();
    let mut prev = None;
    let mut open: Option<(usize, f64)> = None;
    let n = path.s_m.len();
    for j in 0..n {
        let q = [path.x_m[j], path.y_m[j]];
        // a foreign line is followed at every station (a hint left behind loses it); where
        // the line's dense check keeps it m + CUT_BAND_M from both edges, no station is
        // closer than m: the clearance is not measured again there
        let followed = match hints {
            Hints::Follow => {
                prev = Some(geo.locate(q, prev));
                prev
            }
            Hints::Parameter => None,
        };
        let excess = if near.may_be_near(us[j]) {
            let hint = followed.unwrap_or_else(|| geo.hint(us[j]));
            m - geo.clearance(q, hint).min()
        } else {
            f64::NEG_INFINITY
        };
        match (&mut open, excess > LIMIT_TOLERANCE_M) {
            (Some((_, worst)), true) => *worst = worst.max(excess),
            (None, true) => open = Some((j, excess)),
            (Some((start, worst)), false) => {
                runs.push((*start, j - 1, *worst));
                open = None;
            }
            (None, false) => {}
        }
    }
    if let Some((start, worst)) = open {
        match runs.first_mut() {
            // the run at the end joins the one at the start across the start line
            Some(first) if closed && first.0 == 0 => {
                first.0 = start;
                first.2 = first.2.max(worst);
            }
            _ => runs.push((start, n - 1, worst)),
        }
    }
    runs.into_iter()
        .map(|(a, b, worst)| Excursion {
            s_start_m: path.s_m[a],
            s_end_m: path.s_m[b],
            max_excess_m: worst,
        })
        .collect()
}

/// The track as drawn: its points and the edges the limits are measured against.
fn view_of(track: &Track, geo: &TrackGeometry) -> TrackView {
    TrackView {
        closed: track.is_closed(),
        points: track.points().to_vec(),
        left_edge: geo.left.pts.clone(),
        right_edge: geo.right.pts.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::options::{LimitOverride, OptionsParams, Section};
    use crate::track::TrackPoint;

    fn options(params: OptionsParams) -> Options {
        Options::new(params).unwrap()
    }

    fn demo(params: OptionsParams) -> Problem {
        Problem {
            track: crate::demo::demo_track(),
            vehicle: Vehicle::default(),
            options: options(params),
        }
    }

    /// Lap-time options: `starts` starts, `iterations` lap-time iterations and `refine`
    /// refinement iterations.
    fn lap_params(starts: usize, iterations: usize, refine: usize) -> OptionsParams {
        OptionsParams {
            objective: crate::options::Objective::LapTime,
            lap_time_starts: starts,
            lap_time_iterations: iterations,
            lap_time_refine_iterations: refine,
            ..Default::default()
        }
    }

    /// Every result on one line stage shares the stage's one track view: a sweep's or a
    /// speed-only request's result does not copy the track's points and edges again.
    #[test]
    fn the_results_on_one_line_stage_share_one_track_view() {
        let p = demo(OptionsParams::default());
        let stage = line_stage(&p, None, &Budget::default()).unwrap();
        let first = stage.track_view(&p.track);
        assert!(Arc::ptr_eq(&first, &stage.track_view(&p.track)));
        assert_eq!(first.points, p.track.points());
        assert_eq!(first.left_edge, stage.line.geometry.left.pts);
    }

    /// Under `lap_time_starts = 3` the demo runs three starts at 1, 1.2 and 0.9 times the
    /// default control-point count; each listed start is, bit for bit, the one-start run at
    /// its count (and the same station step), its refinement included, the answer is the
    /// chosen start's line, and the chosen start is the fastest within the limits.
    #[test]
    fn the_fastest_lap_time_start_answers_and_each_start_is_its_own_one_start_run() {
        let lap = demo(lap_params(3, 8, 4));
        let budget = Budget::default();
        let stage = line_stage(&lap, None, &budget).unwrap();
        let starts = &stage.line.report.lap_time_starts;
        let n0 = lap.control_point_count();
        let counts: Vec<usize> = LAP_TIME_START_CONTROL_FACTORS[..3]
            .iter()
            .map(|f| (n0 as f64 * f).round() as usize)
            .collect();
        assert_eq!(starts.len(), counts.len());
        let mut refined_wins = 0;
        for (s, &count) in starts.iter().zip(&counts) {
            let one = demo(OptionsParams {
                control_points: Some(count),
                step_m: Some(lap.step_m()),
                ..lap_params(1, 8, 4)
            });
            let alone = line_stage(&one, None, &budget).unwrap();
            assert!(alone.line.report.lap_time_starts.is_empty());
            let answer = speed_stage(&one, &alone, None).unwrap();
            assert_eq!(answer.metrics.lap_time_s, s.lap_time_s, "{s:?}");
            assert_eq!(alone.line.report.qp_count, s.qp_count);
            // the start's line, its refinement where that answered; its QPs count the
            // refinement's either way, each with its time
            assert_eq!(alone.line.spline.ctrl.len(), s.control_points);
            let r = &alone.line.report;
            assert_eq!(r.qp_solve_ms.len(), r.qp_count);
            let refine = alone.line.report.lap_time_refine.as_ref().unwrap();
            if refine.chosen {
                refined_wins += 1;
                assert_eq!(s.control_points, 2 * count);
            } else {
                assert_eq!(s.control_points, count);
            }
            if s.chosen {
                assert_eq!(alone.line.spline.ctrl, stage.line.spline.ctrl);
                assert_eq!(
                    alone.line.report.lap_time_history_s,
                    stage.line.report.lap_time_history_s
                );
            }
        }
        let chosen: Vec<usize> = (0..starts.len()).filter(|&k| starts[k].chosen).collect();
        assert_eq!(chosen, vec![fastest_within_limits(starts)]);
        let answer = speed_stage(&lap, &stage, None).unwrap();
        assert_eq!(answer.metrics.lap_time_s, starts[chosen[0]].lap_time_s);
        // on the demo the starts differ, and the first is not the fastest
        assert!(starts
            .iter()
            .all(|s| s.max_track_limit_violation_m <= LIMIT_TOLERANCE_M));
        assert!(
            starts[chosen[0]].lap_time_s < starts[0].lap_time_s,
            "{starts:?}"
        );
        assert!(refined_wins > 0, "every start's refinement ran: {starts:?}");
    }

    /// The demo under three lap-time starts (two lap-time iterations, no refinement), and
    /// its starts' problems.
    fn demo_starts() -> (Problem, Vec<Problem>) {
        let lap = demo(lap_params(3, 2, 0));
        let problems = start_problems(&lap);
        (lap, problems)
    }

    /// The line of one of [`demo_starts`].
    fn start_line(start: &Problem) -> LineStage {
        start_line_stage(start, None, None, &Budget::default()).unwrap()
    }

    /// A further start whose QP fails is left out as an infeasible one is: the request's
    /// own start has a line, which answers, and the answer names the start left out, its
    /// control points and its error. The deadline still ends the job.
    #[test]
    fn a_further_start_whose_qp_fails_is_left_out_and_listed() {
        let (lap, problems) = demo_starts();
        let first = start_line(&problems[0]);
        let third = start_line(&problems[2]);
        let failed = || Error::Solver {
            message: "QP 3 (iteration 2) ended with status InsufficientProgress".into(),
        };
        let stage = chosen_start(
            &lap,
            Ok(first.clone()),
            vec![Err(failed()), Ok(third.clone())],
            None,
        )
        .unwrap();
        let r = &stage.line.report;
        let ran: Vec<usize> = r.lap_time_starts.iter().map(|s| s.control_points).collect();
        assert_eq!(
            ran,
            [
                problems[0].control_point_count(),
                problems[2].control_point_count()
            ]
        );
        assert_eq!(
            r.lap_time_starts_left_out,
            [LeftOutStart {
                control_points: problems[1].control_point_count(),
                error: "solver_failed".into(),
                message: failed().to_string(),
            }]
        );
        let all = chosen_start(&lap, Ok(first.clone()), vec![Ok(third.clone())], None).unwrap();
        assert!(all.line.report.lap_time_starts_left_out.is_empty());
        let late = Error::DeadlineExceeded {
            elapsed_ms: 1.0,
            limit_ms: 1.0,
        };
        assert!(matches!(
            chosen_start(&lap, Ok(first), vec![Err(late), Ok(third)], None),
            Err(Error::DeadlineExceeded { .. })
        ));
    }

    /// The request's own start is left out as a further one is when another start gives a
    /// line (its count is one the starts try, as 1.2 times it is); when none does, its error
    /// is the answer, and the deadline ends the job from any start.
    #[test]
    fn the_requests_own_start_is_left_out_when_another_start_gives_a_line() {
        let (lap, problems) = demo_starts();
        let third = start_line(&problems[2]);
        let infeasible = |n: usize| Error::Infeasible {
            message: format!("no line with {n} control points keeps 1.00 m from both edges"),
        };
        let own = lap.control_point_count();
        let stage = chosen_start(
            &lap,
            Err(infeasible(own)),
            vec![
                Err(infeasible(problems[1].control_point_count())),
                Ok(third.clone()),
            ],
            None,
        )
        .unwrap();
        let r = &stage.line.report;
        assert_eq!(r.lap_time_starts.len(), 1);
        assert!(r.lap_time_starts[0].chosen);
        let left: Vec<(usize, &str)> = r
            .lap_time_starts_left_out
            .iter()
            .map(|l| (l.control_points, l.error.as_str()))
            .collect();
        assert_eq!(
            left,
            [
                (own, "infeasible"),
                (problems[1].control_point_count(), "infeasible")
            ]
        );
        assert_eq!(stage.line.spline, third.line.spline);
        // no start gives a line: the request's own error
        let none = chosen_start(&lap, Err(infeasible(own)), vec![Err(infeasible(1))], None);
        assert!(matches!(&none, Err(e) if *e == infeasible(own)), "{none:?}");
        let late = Error::DeadlineExceeded {
            elapsed_ms: 1.0,
            limit_ms: 1.0,
        };
        assert!(matches!(
            chosen_start(&lap, Err(late), vec![Ok(third)], None),
            Err(Error::DeadlineExceeded { .. })
        ));
    }

    /// The refinement continues from the start's line at twice its control points (the same
    /// curve to begin with): on the demo it is faster within the limits, so it answers, with
    /// the start's reference line; without refinement iterations the start's line answers,
    /// and no refinement is listed.
    #[test]
    fn the_refinement_of_a_starts_line_answers_when_faster_within_the_limits() {
        let params = |refine: usize| lap_params(1, 8, refine);
        let budget = Budget::default();
        let (plain, lap) = (demo(params(0)), demo(params(8)));
        let unrefined = line_stage(&plain, None, &budget).unwrap();
        assert_eq!(unrefined.line.report.lap_time_refine, None);
        let stage = line_stage(&lap, None, &budget).unwrap();
        let refine = stage.line.report.lap_time_refine.clone().unwrap();
        assert_eq!(refine.control_points, 2 * unrefined.line.spline.ctrl.len());
        assert_eq!(stage.line.spline.ctrl.len(), refine.control_points);
        let (before, after) = (
            speed_stage(&plain, &unrefined, None).unwrap(),
            speed_stage(&lap, &stage, None).unwrap(),
        );
        assert!(refine.chosen);
        assert_eq!(after.metrics.lap_time_s, refine.lap_time_s);
        assert!(after.metrics.lap_time_s < before.metrics.lap_time_s);
        assert!(after.max_track_limit_violation_m <= LIMIT_TOLERANCE_M);
        assert_eq!(after.reference, before.reference);
        // its report goes on from the start's, and its loop began where that start's line
        // ended: its first accepted lap is no slower than that line's (a refinement from
        // the centre line or the curvature line would be seconds slower)
        let (h, before_h) = (
            &stage.line.report.lap_time_history_s,
            &unrefined.line.report.lap_time_history_s,
        );
        assert_eq!(h[..before_h.len()], before_h[..]);
        let (next, start_end) = (h[before_h.len()], before_h[before_h.len() - 1]);
        assert!(next < start_end * (1.0 + 1e-4), "{next} {start_end}");
        assert_eq!(
            stage.line.report.qp_count,
            unrefined.line.report.qp_count + refine.qp_count
        );
    }

    /// A refinement slower than its start loses: the start's line answers, unchanged, its
    /// QPs and time counting the refinement's too, and `lap_time_refine` lists the slower
    /// line, not chosen (on the demo and the 20 circuits a refinement wins, so the slower
    /// run here is the curvature line, whose lap is the lap-time line's start).
    #[test]
    fn a_refinement_slower_than_its_start_leaves_the_starts_line_and_counts_both_runs() {
        let lap = demo(lap_params(1, 8, 0));
        let budget = Budget::default();
        let start = line_stage(&lap, None, &budget).unwrap();
        let slower = line_stage(&demo(OptionsParams::default()), None, &budget).unwrap();
        let (start_lap, slower_lap) = (
            speed_stage(&lap, &start, None).unwrap().metrics.lap_time_s,
            speed_stage(&lap, &slower, None).unwrap().metrics.lap_time_s,
        );
        assert!(slower_lap > start_lap, "{slower_lap} {start_lap}");
        let (own, other) = (start.line.report.clone(), slower.line.report.clone());
        let (start_ms, slower_ms) = (start.job_ms(), slower.line.qp_ms + slower.stations.ms);
        let summary = start_summary(&lap, &start, &Clock::new(None)).unwrap();
        let stage = settled(&lap, (start.clone(), summary), slower, None).unwrap();
        assert_eq!(stage.line.spline.ctrl, start.line.spline.ctrl);
        assert_eq!(
            speed_stage(&lap, &stage, None).unwrap().metrics.lap_time_s,
            start_lap
        );
        let refine = stage.line.report.lap_time_refine.clone().unwrap();
        assert!(!refine.chosen);
        assert_eq!(refine.lap_time_s, slower_lap);
        assert_eq!(refine.qp_count, other.qp_count);
        let r = &stage.line.report;
        assert_eq!(r.qp_count, own.qp_count + other.qp_count);
        assert_eq!(r.qp_solve_ms, [own.qp_solve_ms, other.qp_solve_ms].concat());
        assert_eq!(r.qp_solve_ms.len(), r.qp_count);
        // the start's own history: the slower line's loop is not the answer's
        assert_eq!(r.lap_time_history_s, own.lap_time_history_s);
        assert_eq!(r.iterations, own.iterations);
        assert!((stage.job_ms() - (start_ms + slower_ms)).abs() < 1e-9);
    }

    /// A refinement whose finer spline would have fewer than three stations per control
    /// point (the bound every problem without an initial spline is held to) does not run:
    /// it is listed left out with the stations check's error, and the start's line answers;
    /// with twice the stations it runs. It was once left out without a word.
    #[test]
    fn a_refinement_with_too_few_stations_per_fine_control_point_is_left_out_and_listed() {
        let at = |step_m: Option<f64>| {
            demo(OptionsParams {
                step_m,
                ..lap_params(1, 4, 4)
            })
        };
        let p = at(None);
        let (length, n) = (p.track.centre_length_m(), p.control_point_count());
        let report = |step_m: f64| {
            line_stage(&at(Some(step_m)), None, &Budget::default())
                .unwrap()
                .line
                .report
        };
        // four stations per control point: enough for the starts, too few for twice the points
        let few = report(length / (4.0 * n as f64));
        assert_eq!(few.lap_time_refine, None);
        let left = few.lap_time_refine_left_out.unwrap();
        assert_eq!(
            (left.control_points, &*left.error),
            (2 * n, "invalid_input")
        );
        let says = format!(
            "for {} control points; the optimization needs at least 3",
            2 * n
        );
        assert!(
            left.message.starts_with("invalid options.step_m: ") && left.message.contains(&says),
            "{}",
            left.message
        );
        let enough = report(length / (8.0 * n as f64));
        assert!(enough.lap_time_refine.is_some());
        assert_eq!(enough.lap_time_refine_left_out, None);
    }

    /// The answer is the fastest start within the limits: a faster one outside loses, and
    /// when every start is outside, the least outside wins, faster or not; the first of
    /// equals.
    #[test]
    fn a_faster_lap_time_start_outside_the_limits_loses_to_a_slower_one_inside() {
        let start = |lap_time_s: f64, violation: f64| LapTimeStart {
            control_points: 10,
            lap_time_s,
            fine_lap_time_s: lap_time_s,
            max_track_limit_violation_m: violation,
            qp_count: 1,
            chosen: false,
        };
        let inside = LIMIT_TOLERANCE_M;
        let outside = 2.0 * LIMIT_TOLERANCE_M;
        assert_eq!(
            fastest_within_limits(&[start(80.0, 0.0), start(79.0, outside)]),
            0
        );
        assert_eq!(
            fastest_within_limits(&[
                start(80.0, outside),
                start(79.5, inside),
                start(79.0, outside)
            ]),
            1
        );
        assert_eq!(
            fastest_within_limits(&[start(80.0, outside), start(79.0, outside)]),
            1
        );
        assert_eq!(
            fastest_within_limits(&[start(80.0, outside), start(79.0, 2.0 * outside)]),
            0
        );
        assert_eq!(
            fastest_within_limits(&[start(79.0, 0.0), start(79.0, 0.0)]),
            0
        );
        assert_eq!(fastest_within_limits(&[start(79.0, 0.0)]), 0);
    }

    /// Starts are ranked by their lap at the finer stations: one that is faster only at its
    /// own stations (where a hairpin tighter between them goes unseen) loses.
    #[test]
    fn a_start_faster_only_at_its_own_stations_loses_to_one_faster_at_finer_ones() {
        let start = |lap_time_s: f64, fine_lap_time_s: f64| LapTimeStart {
            control_points: 10,
            lap_time_s,
            fine_lap_time_s,
            max_track_limit_violation_m: 0.0,
            qp_count: 1,
            chosen: false,
        };
        let coarse_fast = start(23.747, 23.937);
        let resolved = start(23.820, 23.837);
        assert_eq!(
            fastest_within_limits(&[coarse_fast.clone(), resolved.clone()]),
            1
        );
        assert_eq!(fastest_within_limits(&[resolved, coarse_fast]), 0);
    }

    /// Starts vary the control points, so only a lap-time problem whose control points are
    /// free has further starts: not a section's (its rest must stay), not an initial
    /// spline's, not the curvature objective's, not one start's.
    #[test]
    fn only_a_lap_time_problem_with_free_control_points_has_further_starts() {
        let lap = OptionsParams {
            objective: crate::options::Objective::LapTime,
            ..Default::default()
        };
        assert_eq!(lap.lap_time_starts, 3, "the default");
        let others = lap_time_starts(&demo(lap.clone()));
        assert_eq!(others.len(), 2);
        assert!(others
            .iter()
            .all(|p| p.options.params().lap_time_starts == 1));
        let section = OptionsParams {
            section: Some(crate::options::Section {
                s_start_m: 100.0,
                s_end_m: 300.0,
            }),
            ..lap.clone()
        };
        assert!(lap_time_starts(&demo(section.clone())).is_empty());
        let stage = line_stage(&demo(section), None, &Budget::default()).unwrap();
        assert!(stage.line.report.lap_time_starts.is_empty());
        let plain = demo(OptionsParams::default());
        let spline = spline_doc(
            &line_stage(&plain, None, &Budget::default())
                .unwrap()
                .line
                .spline,
        );
        let from_spline = OptionsParams {
            initial_spline: Some(spline),
            ..lap.clone()
        };
        assert!(lap_time_starts(&demo(from_spline)).is_empty());
        assert!(lap_time_starts(&plain).is_empty());
        let one = OptionsParams {
            lap_time_starts: 1,
            ..lap
        };
        assert!(lap_time_starts(&demo(one)).is_empty());
    }

    /// A lap-time problem with a different vehicle from the curvature stage's (same
    /// clearance): the lap-time loop continues from that stage's curvature end and gives, bit
    /// for bit, the line computed from scratch.
    #[test]
    fn a_lap_time_line_from_a_cached_curvature_stage_is_the_line_from_scratch() {
        let mut lap = demo(OptionsParams {
            objective: crate::options::Objective::LapTime,
            ..Default::default()
        });
        lap.vehicle = Vehicle::new(crate::vehicle::VehicleParams {
            accel_mps2: 8.0,
            ..Default::default()
        })
        .unwrap();
        let budget = Budget::default();
        let cold = line_stage(&lap, None, &budget).unwrap();
        assert!(!cold.continued());
        let curvature = curvature_problem(&lap).unwrap();
        assert_eq!(
            curvature.options.params().objective,
            crate::options::Objective::Curvature
        );
        let start = line_stage(&curvature, None, &budget).unwrap();
        // the first start's curvature line alone: the further starts run their own
        let warm = line_stage_from(&lap, &[&start], None, &budget).unwrap();
        assert!(!warm.continued());
        assert_eq!(warm.line.spline.ctrl, cold.line.spline.ctrl);
        assert_eq!(
            warm.line.report.lap_time_history_s,
            cold.line.report.lap_time_history_s
        );
        assert_eq!(warm.line.report.qp_count, cold.line.report.qp_count);
        assert!(warm.line.report.lap_time_history_s.len() > 1);
        // every start from its own cached curvature line, and from the lines of other
        // starts (their shapes differ: ignored), is the same line again
        let curvatures: Vec<LineStage> = curvature_problems(&lap)
            .iter()
            .map(|c| line_stage(c, None, &budget).unwrap())
            .collect();
        assert_eq!(curvatures.len(), 3);
        let mut refs: Vec<&LineStage> = curvatures.iter().collect();
        for aligned in [true, false] {
            let warmer = line_stage_from(&lap, &refs, None, &budget).unwrap();
            assert_eq!(warmer.continued(), aligned);
            assert_eq!(warmer.line.spline.ctrl, cold.line.spline.ctrl);
            assert_eq!(
                warmer.line.report.lap_time_starts,
                cold.line.report.lap_time_starts
            );
            refs.reverse();
        }
        // the start is the curvature line's own loop: its line is the curvature stage's
        assert!(start.start.is_some() && cold.start.is_none());
        // the line with `first` as the first start's curvature stage, the others their own
        let with_first = |first: &LineStage| {
            line_stage_from(
                &lap,
                &[first, &curvatures[1], &curvatures[2]],
                None,
                &budget,
            )
            .unwrap()
        };
        // a lap-time stage has no curvature end to give: a start from it is ignored
        let again = with_first(&cold);
        assert!(!again.continued());
        assert_eq!(again.line.spline.ctrl, cold.line.spline.ctrl);
        // a curvature line of another clearance is not this line's start
        let mut wider = curvature.clone();
        wider.vehicle = Vehicle::new(crate::vehicle::VehicleParams {
            vehicle_width_m: 2.5,
            ..Default::default()
        })
        .unwrap();
        let wide_start = line_stage(&wider, None, &budget).unwrap();
        let ignored = with_first(&wide_start);
        assert!(!ignored.continued());
        assert_eq!(ignored.line.spline.ctrl, cold.line.spline.ctrl);
        // and a curvature problem never continues
        assert!(!line_stage_from(&curvature, &[&start], None, &budget)
            .unwrap()
            .continued());
        assert!(curvature_problem(&curvature).is_none());
        // (that the options only the lap-time loop reads leave its key alone is
        // `cache::tests::only_the_options_the_curvature_objective_reads_key_a_lap_time_requests_curvature_line`)
    }

    /// A section run from an initial spline that leaves the track elsewhere: the fixed rest
    /// stays outside, and the answer lists it. Its stations are measured where the final
    /// check of the whole line (not the section's check of its live spans) found the line
    /// near an edge, and they give the excursions of measuring every station.
    #[test]
    fn a_sections_fixed_rest_off_the_track_is_listed_as_measuring_every_station_lists_it() {
        let plain = demo(OptionsParams::default());
        let stage = line_stage(&plain, None, &Budget::default()).unwrap();
        assert!(
            stage.stations.excursions.is_empty(),
            "the optimized line holds"
        );
        // push one control point 12 m outwards, far from the section
        let mut doc = spline_doc(&stage.line.spline);
        let k = doc.control_points.len() / 2;
        let [x, y] = doc.control_points[k];
        let count = doc.control_points.len() as f64;
        let (cx, cy) = doc
            .control_points
            .iter()
            .fold((0.0, 0.0), |(a, b), p| (a + p[0] / count, b + p[1] / count));
        let r = (x - cx).hypot(y - cy);
        doc.control_points[k] = [
            cx + (x - cx) * (r + 12.0) / r,
            cy + (y - cy) * (r + 12.0) / r,
        ];
        let pushed = demo(OptionsParams {
            initial_spline: Some(doc),
            section: Some(Section {
                s_start_m: 0.0,
                s_end_m: 150.0,
            }),
            ..Default::default()
        });
        let stage = line_stage(&pushed, None, &Budget::default()).unwrap();
        let listed = &stage.stations.excursions;
        assert_eq!(listed.len(), 1, "{listed:?}");
        let (_, _, us) = discretize(
            &stage.line.spline,
            pushed.step_m(),
            Some(&stage.line.geometry),
            Hints::Parameter,
            &Clock::new(None),
        )
        .unwrap();
        let everywhere = excursions(
            &stage.stations.path,
            (&us, Hints::Parameter),
            &NearEdges::default(),
            &stage.line.geometry,
            pushed.vehicle.clearance_m(),
            true,
        );
        assert_eq!(listed, &everywhere);
        assert!(stage.line.near_edges != NearEdges::default());
    }

    /// The demo circuit's first 200 points as an open segment.
    fn open_demo(params: OptionsParams) -> Problem {
        let points: Vec<TrackPoint> = crate::demo::demo_track().points()[..200].to_vec();
        Problem {
            track: Track::new_open(points).unwrap(),
            ..demo(params)
        }
    }

    fn invalid(result: Result<()>) -> (String, String) {
        match result {
            Err(Error::InvalidInput { field, reason }) => (field.to_string(), reason.to_string()),
            other => panic!("{other:?}"),
        }
    }

    /// A periodic spline document: 12 control points on a circle of radius 100 m.
    fn circle_doc() -> SplineDoc {
        let s = 12;
        let period = std::f64::consts::TAU * 100.0;
        SplineDoc {
            degree: 3,
            periodic: true,
            knots: (0..=s).map(|i| period * i as f64 / s as f64).collect(),
            control_points: (0..s)
                .map(|i| {
                    let a = std::f64::consts::TAU * i as f64 / s as f64;
                    [100.0 * a.cos(), 100.0 * a.sin()]
                })
                .collect(),
        }
    }

    #[test]
    fn an_open_tracks_section_that_wraps_is_refused_before_a_job_is_queued() {
        let wrapping = OptionsParams {
            section: Some(Section {
                s_start_m: 600.0,
                s_end_m: 100.0,
            }),
            ..Default::default()
        };
        let (field, message) = invalid(open_demo(wrapping.clone()).check(&Budget::default()));
        assert_eq!(field, "options.section");
        assert!(message.contains("cannot wrap"), "{message}");
        // on a closed track a wrapping section is a stretch across the start line
        demo(wrapping).check(&Budget::default()).unwrap();
    }

    #[test]
    fn an_initial_spline_must_be_periodic_exactly_when_the_track_is_closed() {
        let given = OptionsParams {
            initial_spline: Some(circle_doc()),
            ..Default::default()
        };
        let (field, message) = invalid(open_demo(given.clone()).check(&Budget::default()));
        assert_eq!(field, "options.initial_spline.periodic");
        assert_eq!(message, "must be false for an open track");
        demo(given).check(&Budget::default()).unwrap();
    }

    #[test]
    fn a_spacing_that_makes_more_control_points_than_a_count_may_ask_is_refused_before_work() {
        // the demo at twice its size: 7.8 km, where 1 m makes 7 800 control points
        let points: Vec<TrackPoint> = crate::demo::demo_track()
            .points()
            .iter()
            .map(|p| TrackPoint {
                x_m: 2.0 * p.x_m,
                y_m: 2.0 * p.y_m,
                ..*p
            })
            .collect();
        let twice = |spacing: f64| Problem {
            track: Track::new(points.clone()).unwrap(),
            ..demo(OptionsParams {
                control_spacing_m: Some(spacing),
                ..Default::default()
            })
        };
        let (field, message) = invalid(twice(1.0).check(&Budget::default()));
        assert_eq!(field, "options.control_spacing_m");
        assert!(message.starts_with("a spacing of 1 m gives 7"), "{message}");
        let advised: f64 = message
            .split("a spacing of at least ")
            .nth(1)
            .and_then(|rest| rest.split(' ').next())
            .and_then(|m| m.parse().ok())
            .unwrap_or_else(|| panic!("{message}"));
        let at = twice(advised);
        // the advice to the millimetre above: the most control points, or a few fewer
        assert!((4990..=5000).contains(&at.control_point_count()));
        at.check(&Budget::default()).unwrap();
    }

    #[test]
    fn fewer_than_three_stations_per_control_point_are_refused_naming_the_step() {
        let coarse = demo(OptionsParams {
            step_m: Some(12.0),
            ..Default::default()
        });
        let (field, message) = invalid(coarse.check(&Budget::default()));
        assert_eq!(field, "options.step_m");
        assert!(message.contains("stations per control point"), "{message}");
        assert!(message.contains("use a step of at most 10.02"), "{message}");
        assert!(
            message.contains("(control_points or control_spacing_m)"),
            "{message}"
        );
        // a step the default count's spacing made is printed to the millimetre, and a
        // request's own count is the one the advice names
        let pinned = demo(OptionsParams {
            step_m: Some(2.0 + 1.0 / 3.0),
            control_points: Some(600),
            ..Default::default()
        });
        let (field, message) = invalid(pinned.check(&Budget::default()));
        assert_eq!(field, "options.step_m");
        assert!(message.starts_with("a 2.333 m step gives"), "{message}");
        assert!(
            message.ends_with("fewer control points (control_points)"),
            "{message}"
        );
        demo(OptionsParams::default())
            .check(&Budget::default())
            .unwrap();
    }

    /// Every control-point count the bounds allow passes the stations check at its default
    /// step wherever that step is above the finest accepted: the default shrinks the step to
    /// `length / (3 count)` for many control points, and the check once computed
    /// `length / step` and found it just below `3 count`: 268 of the demo's 4 563 such counts
    /// were refused.
    #[test]
    fn every_count_passes_the_stations_check_at_its_own_default_step() {
        let min_step = *crate::options::STEP_RANGE_M.start();
        let mut shrunk = 0;
        for count in crate::options::CONTROL_POINT_RANGE {
            let p = demo(OptionsParams {
                control_points: Some(count),
                ..Default::default()
            });
            if p.step_m() <= min_step {
                continue;
            }
            shrunk += usize::from(p.step_m() < crate::options::DEFAULT_STEP_M);
            p.check(&Budget::default())
                .unwrap_or_else(|e| panic!("{count} control points, step {}: {e}", p.step_m()));
        }
        assert!(shrunk > 1000, "{shrunk} counts with a shrunk default step");
    }

    /// The refusal's advice is one the bounds allow: a step no finer than the finest
    /// accepted, else fewer control points, else a track in metres (a 1 mm circle was told
    /// to use "a step of at most 0.00 m", below the 0.1 m bound).
    #[test]
    fn too_few_stations_per_control_point_are_refused_with_advice_the_bounds_allow() {
        let circle = |radius_m: f64| {
            let rows: String = (0..40)
                .map(|i| {
                    let a = std::f64::consts::TAU * i as f64 / 40.0;
                    let (x, y) = (radius_m * a.cos(), radius_m * a.sin());
                    format!("{x},{y},{h},{h}\n", h = radius_m / 4.0)
                })
                .collect();
            Track::from_csv(&rows).unwrap()
        };
        let refusal = |radius_m: f64, control_points: Option<usize>| {
            let options = Options::new(OptionsParams {
                control_points,
                ..Default::default()
            })
            .unwrap();
            let vehicle = Vehicle::new(crate::vehicle::VehicleParams {
                vehicle_width_m: 0.01,
                margin_m: 0.0,
                ..Default::default()
            })
            .unwrap();
            match Problem::new(circle(radius_m), vehicle, options) {
                Err(Error::InvalidInput { field, reason }) => {
                    (field.to_string(), reason.to_string())
                }
                other => panic!("{radius_m} m: {other:?}"),
            }
        };
        // the field named is the one the advice changes
        let (field, fewer) = refusal(2.0, Some(100));
        assert!(fewer.contains("use at most 41 control points"), "{fewer}");
        assert_eq!(field, "options.control_points");
        let (field, tiny) = refusal(0.001, None);
        assert!(tiny.contains("too short for any step"), "{tiny}");
        assert!(!tiny.contains("at most 0.0"), "{tiny}");
        assert_eq!(field, "track.points");
    }

    #[test]
    fn the_budget_names_the_smallest_step_it_would_accept() {
        let budget = Budget { max_stations: 100 };
        budget.check_stations("the line", 1000.0, 10.0).unwrap();
        let (field, message) = invalid(budget.check_stations("the line", 1000.0, 5.0));
        assert_eq!(field, "options.step_m");
        assert!(
            message.contains("needs 200 stations") && message.contains("at least 10.000 m"),
            "{message}"
        );
    }

    /// The step a refusal advises, as printed, is accepted: the stations budget's shortest
    /// step to the millimetre above, and the stations-per-control-point check's longest to
    /// the millimetre below (rounded to the nearest, some of these were refused again).
    #[test]
    fn the_step_a_refusal_advises_is_accepted() {
        let advised = |message: &str, after: &str| -> f64 {
            let rest = &message
                [message.find(after).unwrap_or_else(|| panic!("{message}")) + after.len()..];
            rest.split(' ').next().unwrap().parse().unwrap()
        };
        for length in [1000.0, 1234.5678, 5790.511, 4569.582] {
            for max_stations in [7, 100, 333, 1001] {
                let budget = Budget { max_stations };
                let (_, message) = invalid(budget.check_stations("the line", length, 0.5));
                let step = advised(&message, "use a step of at least ");
                budget
                    .check_stations("the line", length, step)
                    .unwrap_or_else(|e| {
                        panic!("{length} m, {max_stations} stations, step {step}: {e}")
                    });
            }
        }
        for count in [300, 341, 457, 1000, 1999] {
            let coarse = demo(OptionsParams {
                control_points: Some(count),
                step_m: Some(10.0),
                ..Default::default()
            });
            let (_, message) = invalid(coarse.check(&Budget::default()));
            let step = advised(&message, "use a step of at most ");
            demo(OptionsParams {
                control_points: Some(count),
                step_m: Some(step),
                ..Default::default()
            })
            .check(&Budget::default())
            .unwrap_or_else(|e| panic!("{count} control points, step {step}: {e}"));
        }
    }

    /// The demo's base line and edges, and `check_base` of `params` against them.
    fn check_base(params: OptionsParams) -> (Result<()>, f64) {
        let problem = demo(params);
        let clock = Clock::new(None);
        let base = reference::build(&problem.track, &problem.options, &clock).unwrap();
        let geo = TrackGeometry::new(&problem.track, &clock).unwrap();
        (
            problem.check_base(&base, &geo, &Clock::new(None)),
            base.arc.length(),
        )
    }

    /// Each custom limit is checked against the edges at every station of its section, so
    /// with many limits that check is long, and it honours the job's deadline.
    #[test]
    fn the_custom_limits_check_against_the_edges_stops_at_an_expired_deadline() {
        let problem = demo(OptionsParams {
            limits: vec![
                LimitOverride {
                    s_start_m: 100.0,
                    s_end_m: 900.0,
                    left_m: 1.0,
                    right_m: -1.0,
                };
                3
            ],
            ..Default::default()
        });
        let clock = Clock::new(None);
        let base = reference::build(&problem.track, &problem.options, &clock).unwrap();
        let geo = TrackGeometry::new(&problem.track, &clock).unwrap();
        assert!(problem.check_base(&base, &geo, &clock).is_ok());
        let expired = Clock::new(Some(std::time::Instant::now()));
        assert!(matches!(
            problem.check_base(&base, &geo, &expired),
            Err(Error::DeadlineExceeded { .. })
        ));
    }

    #[test]
    fn a_section_or_a_limit_beyond_the_base_line_is_refused_with_its_length() {
        let (result, length) = check_base(OptionsParams {
            section: Some(Section {
                s_start_m: 100.0,
                s_end_m: 1e5,
            }),
            ..Default::default()
        });
        let (field, message) = invalid(result);
        assert_eq!(field, "options.section.s_end_m");
        // the length to the millimetre below: a section that ends there is accepted
        let shown = format!("{:.3}", crate::error::mm_below(length));
        assert!(
            message.contains(&format!("the lap length {shown} m")),
            "{message}"
        );
        let (to_the_end, _) = check_base(OptionsParams {
            section: Some(Section {
                s_start_m: 100.0,
                s_end_m: shown.parse().unwrap(),
            }),
            ..Default::default()
        });
        to_the_end.unwrap();
        let inside = LimitOverride {
            s_start_m: 100.0,
            s_end_m: 300.0,
            left_m: 1.0,
            right_m: -1.0,
        };
        let (result, _) = check_base(OptionsParams {
            limits: vec![
                inside,
                LimitOverride {
                    s_start_m: length + 1.0,
                    ..inside
                },
            ],
            ..Default::default()
        });
        assert_eq!(invalid(result).0, "options.limits[1].s_start_m");
        let (result, _) = check_base(OptionsParams {
            limits: vec![inside],
            ..Default::default()
        });
        result.unwrap();
    }

    #[test]
    fn a_station_below_zero_is_refused_before_the_lap_is_known_without_naming_a_lap_length() {
        let inside = LimitOverride {
            s_start_m: 100.0,
            s_end_m: 300.0,
            left_m: 1.0,
            right_m: -1.0,
        };
        for (params, field) in [
            (
                OptionsParams {
                    section: Some(Section {
                        s_start_m: -52.9,
                        s_end_m: 400.0,
                    }),
                    ..Default::default()
                },
                "options.section.s_start_m",
            ),
            (
                OptionsParams {
                    limits: vec![LimitOverride {
                        s_end_m: -2.5,
                        ..inside
                    }],
                    ..Default::default()
                },
                "options.limits[0].s_end_m",
            ),
        ] {
            let (got, message) = invalid(Options::new(params).map(|_| ()));
            assert_eq!(got, field);
            assert!(
                message.contains("a station of at least 0 m") && !message.contains("lap length"),
                "{message}"
            );
        }
    }

    #[test]
    fn a_custom_range_the_car_cannot_keep_between_the_edges_is_refused() {
        let (result, _) = check_base(OptionsParams {
            limits: vec![LimitOverride {
                s_start_m: 100.0,
                s_end_m: 300.0,
                left_m: 40.0,
                right_m: 30.0,
            }],
            ..Default::default()
        });
        let (field, message) = invalid(result);
        assert_eq!(field, "options.limits[0]");
        assert!(
            message.starts_with("the range [30, 40] m conflicts with the track edges at s = ")
                && message.contains("where the car's centre can only be in ["),
            "{message}"
        );
    }

    #[test]
    fn optimize_makes_the_checks_against_the_base_line() {
        let problem = demo(OptionsParams {
            section: Some(Section {
                s_start_m: 0.0,
                s_end_m: 1e5,
            }),
            ..Default::default()
        });
        problem.check(&Budget::default()).unwrap();
        assert_eq!(
            optimize(&problem).unwrap_err().field(),
            Some("options.section.s_end_m")
        );
    }

    #[test]
    fn the_benchmarks_first_qp_is_the_pipelines() {
        let problem = demo(OptionsParams::default());
        let (qp, accuracy) = first_qp(&problem).unwrap();
        let solution = optimize(&problem).unwrap();
        assert_eq!(qp.n, solution.solver.variables);
        assert_eq!(accuracy, crate::qp::Accuracy::Coarse);
        assert!(!qp.a.is_empty());
        let out = crate::qp::solve_to(&qp, None, accuracy);
        assert_eq!(out.status, crate::qp::QpStatus::Solved);
    }

    #[test]
    fn psi_is_tums_heading_north_zero_counter_clockwise() {
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(psi_tum([0.0, 1.0]), 0.0));
        assert!(close(psi_tum([-1.0, 0.0]), std::f64::consts::FRAC_PI_2));
        assert!(close(psi_tum([1.0, 0.0]), -std::f64::consts::FRAC_PI_2));
        // south is +π, not −π: the range is (−π, π]
        assert!(close(psi_tum([0.0, -1.0]), std::f64::consts::PI));
    }

    #[test]
    fn discretize_samples_at_the_step_and_never_fewer_than_eight_stations() {
        let doc = circle_doc();
        let spline = Spline::from_parts(doc.knots, true, doc.control_points);
        let clock = Clock::new(None);
        let (path, length, _) = discretize(&spline, 3.0, None, Hints::Parameter, &clock).unwrap();
        assert_eq!(path.s_m.len(), (length / 3.0).round() as usize);
        assert!(path
            .s_m
            .windows(2)
            .all(|w| (w[1] - w[0] - length / path.s_m.len() as f64).abs() < 1e-6));
        assert!(path.n_m.is_empty(), "no track, no offsets");
        let (few, _, _) = discretize(&spline, 200.0, None, Hints::Parameter, &clock).unwrap();
        assert_eq!(few.s_m.len(), 8);
    }

    #[test]
    fn a_non_finite_number_is_a_solver_error_naming_where() {
        finite(
            "x",
            &[("a", &[1.0, 2.0])],
            &[("r", serde_json::json!({"v": 1.0}))],
        )
        .unwrap();
        let bad = finite("the line", &[("a", &[1.0]), ("b", &[f64::NAN])], &[]);
        assert_eq!(
            bad.unwrap_err(),
            Error::Solver {
                message: "the line has a non-finite number in `b`".into()
            }
        );
        let null = finite("x", &[], &[("metrics", serde_json::json!({"v": null}))]);
        assert!(null.unwrap_err().to_string().contains("`metrics`"));
    }

    #[test]
    fn an_evaluand_is_exactly_one_of_a_line_and_a_spline() {
        let pts: Vec<[f64; 2]> = (0..60)
            .map(|i| {
                let a = std::f64::consts::TAU * i as f64 / 60.0;
                [100.0 * a.cos(), 100.0 * a.sin()]
            })
            .collect();
        assert!(matches!(
            Evaluand::one_of(Some(pts.clone()), None),
            Ok(Evaluand::Points(_))
        ));
        assert!(matches!(
            Evaluand::one_of(None, Some(circle_doc())),
            Ok(Evaluand::Spline(_))
        ));
        let both = Evaluand::one_of(Some(pts), Some(circle_doc())).unwrap_err();
        assert_eq!(both.field(), Some("spline"));
        assert_eq!(
            Evaluand::one_of(None, None).unwrap_err().field(),
            Some("line")
        );
    }

    /// A zig-zag of 30 points 1 m apart but one `spike` m away: a polyline within every
    /// bound, whose spline swings far beyond it.
    fn spiked_line(spike: f64) -> Line {
        let mut pts: Vec<[f64; 2]> = (0..30).map(|i| [i as f64, (i * i % 7) as f64]).collect();
        pts[15][0] = spike;
        Line::new(pts).unwrap()
    }

    #[test]
    fn a_line_whose_spline_swings_far_beyond_its_points_is_refused_before_it_is_resampled() {
        let vehicle = Vehicle::default();
        // an 11 km polyline, a 4 656 km control polygon: past the length of any spline
        let line = spiked_line(5632.0);
        assert!(line.length_m() < crate::track::MAX_LENGTH_M);
        let (field, reason) = match evaluate(&line, None, &vehicle, 1.0) {
            Err(Error::InvalidInput { field, reason }) => (field.to_string(), reason.to_string()),
            // its metrics, not its 2 million stations
            other => panic!("not refused: {:?}", other.map(|e| e.metrics)),
        };
        assert_eq!(field, "line.points");
        assert!(
            reason.starts_with(
                "the spline through the line's points is 4656.0 km long (their polyline 11.3 km)"
            ),
            "{reason}"
        );
        // within the length, past the stations: the budget counts the spline's, not the
        // polyline's (which needs 1 306 at 1 m)
        let line = spiked_line(600.0);
        let what = Evaluand::Points(line);
        let budget = Budget {
            max_stations: 20_000,
        };
        assert!(check_evaluation(&what, 1.0, &budget).is_ok());
        let refused = match evaluate_within(&what, None, &vehicle, 1.0, None, &budget) {
            Err(e) => e,
            Ok(e) => panic!("not refused: {:?}", e.metrics),
        };
        assert_eq!(refused.field(), Some("options.step_m"));
        assert!(
            refused
                .to_string()
                .contains("the spline through the line's points of"),
            "{refused}"
        );
        // at a step within the budget, the same line is evaluated
        assert!(evaluate_within(&what, None, &vehicle, 50.0, None, &budget).is_ok());
    }
}
