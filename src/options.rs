//! Optimizer options: discretization, control points, parameterization, iterations.
//! [`OptionsParams`] is the raw, defaulted input; [`Options`] is the checked type.

use std::ops::RangeInclusive;

use serde::{Deserialize, Serialize};

use crate::error::{mm_below, Error, Result};
use crate::schema::{params, unbounded, wire_enum, Bounded, Kind, Params};
use crate::solution::SplineDoc;
use crate::spline::Knots;
use crate::track::MAX_LENGTH_M;

wire_enum! {
    /// How the knots of the reference spline are placed (FORMULATION.md §2).
    pub enum KnotPlacement {
        /// Dense where the centre line curves, sparse on straights (the default).
        Adaptive = "adaptive",
        /// Equal spacing in chord length (leaves metres of fit error at ~100 control points).
        Uniform = "uniform",
    } default Adaptive
}

wire_enum! {
    /// Which degrees of freedom the QP has (FORMULATION.md §4).
    pub enum Parameterization {
        /// Each control point moves only along the reference normal at its Greville abscissa:
        /// S variables, no tangential sliding (the default).
        Normal = "normal",
        /// The paper's free x/y control points (2S variables) with a tangential trust region.
        FreeXy = "free_xy",
    } default Normal
}

wire_enum! {
    /// How curvature is linearized at each iterate (FORMULATION.md §4).
    pub enum Linearization {
        /// Gauss–Newton on the full Jacobian of `sqrt(w) κ`, first derivatives and arc-length
        /// weights included (the default).
        Full = "full",
        /// The paper's: first derivatives and weights frozen at the iterate.
        Frozen = "frozen",
    } default Full
}

wire_enum! {
    /// What the optimizer minimizes (FORMULATION.md §4 and §9).
    pub enum Objective {
        /// `∫κ² ds`, the paper's minimum-curvature line (the default).
        Curvature = "curvature",
        /// The QSS lap time under the vehicle's limits: the minimum-curvature line first, then
        /// a sequence of QPs over the same control points along the lap time's gradient.
        LapTime = "lap_time",
    } default Curvature
}

unbounded!(Section, SplineDoc);

/// The most custom limits (`options.limits`) one request may carry. Each is checked against
/// the base line and the track's edges at every station of its section, and each section is
/// checked densely after every QP, so their count multiplies a job's work; where they overlap,
/// the narrowest range at a station is the one the QP holds.
pub const MAX_LIMITS: usize = 100;

impl Bounded for Vec<LimitOverride> {
    fn check_bound(&self, field: &str, kind: &Kind) -> Result<()> {
        match kind {
            Kind::Limits { max } if self.len() > *max => Err(Error::invalid(
                field,
                format!("at most {max} custom limits, got {}", self.len()),
            )),
            _ => Ok(()),
        }
    }
}

const fn metres(range: RangeInclusive<f64>) -> Kind {
    Kind::Number {
        unit: "m",
        range: Some(range),
    }
}

params! {
    /// Raw optimizer options with their defaults; every field is optional on input.
    pub struct OptionsParams in "options" {
        /// Station spacing along the line, m. Default: 3 m on a full-size circuit, times the
        /// track's length scale on a scaled-down one, and fine enough for 3 stations per control
        /// point on a very small one.
        step_m: Option<f64> = None, metres(STEP_RANGE_M);
        /// Number of spline control points. Default: one per 30 m of centre line, times the
        /// track's length scale. Exclusive with control_spacing_m.
        control_points: Option<usize> = None, Kind::Count { range: CONTROL_POINT_RANGE };
        /// Mean control-point spacing instead of a count, m.
        control_spacing_m: Option<f64> = None, metres(CONTROL_SPACING_RANGE_M);
        /// Knot placement of the reference spline.
        knots: KnotPlacement = KnotPlacement::Adaptive, Kind::Choice(KnotPlacement::NAMES);
        /// QP degrees of freedom.
        parameterization: Parameterization = Parameterization::Normal, Kind::Choice(Parameterization::NAMES);
        /// Curvature linearization.
        linearization: Linearization = Linearization::Full, Kind::Choice(Linearization::NAMES);
        /// What to minimize: curvature, or the lap time (starting from the curvature line).
        objective: Objective = Objective::Curvature, Kind::Choice(Objective::NAMES);
        /// Maximum Gauss-Newton iterations (QP re-linearizations).
        iterations: usize = 6, Kind::Count { range: ITERATION_RANGE };
        /// With the lap-time objective: maximum lap-time iterations after the curvature line
        /// (each one or more QPs).
        lap_time_iterations: usize = 30, Kind::Count { range: ITERATION_RANGE }, only "lap_time";
        /// With the lap-time objective: how many starts to run, each the curvature line and
        /// the lap-time iterations at another control-point count (1, 1.2, 0.9 and 1.1 times
        /// the given or default count); the answer is the fastest line that holds the limits,
        /// ranked by its lap at four times finer stations.
        /// The lap-time line is a local optimum, and which one depends on the spline. A
        /// section or an initial spline fixes the control points: one start.
        lap_time_starts: usize = 3, Kind::Count { range: LAP_TIME_START_RANGE }, only "lap_time";
        /// With the lap-time objective: lap-time iterations after each start, from its line
        /// with a knot at the middle of every span (the same line, twice the control points),
        /// at half the station step where that line's stations do not resolve it; the
        /// refined line is the start's if it is faster within the limits. 0 skips the
        /// refinement, as do a section and an initial spline (their control points are
        /// fixed).
        lap_time_refine_iterations: usize = 60, Kind::Count { range: REFINE_ITERATION_RANGE }, only "lap_time";
        /// Stop when the curvature integral falls by less than this fraction in an iteration.
        tolerance: f64 = 1e-4, Kind::Number { unit: "fraction", range: Some(TOLERANCE_RANGE) };
        /// Tangential trust region for free_xy, m.
        trust_region_m: f64 = 0.5, metres(TRUST_REGION_RANGE_M);
        /// Optimize only this section of the lap: every control point whose support misses it
        /// stays exactly where it was (FORMULATION.md §6).
        section: Option<Section> = None, Kind::Section;
        /// Per-section overrides of the admissible lateral range; they narrow the track limits,
        /// never widen them.
        limits: Vec<LimitOverride> = Vec::new(), Kind::Limits { max: MAX_LIMITS };
        /// Start from this spline (e.g. a previous result's spline) instead of the centre-line
        /// fit: its knots, control points and normals become the base of the optimization.
        initial_spline: Option<SplineDoc> = None, Kind::Spline;
        /// Open tracks: the speed at the start, m/s. Default: a flying start at the top speed,
        /// capped by the first corner's limit.
        start_speed_mps: Option<f64> = None, Kind::Number { unit: "m/s", range: Some(END_SPEED_RANGE_MPS) };
        /// Open tracks: the speed to reach at the end, m/s. Default: free.
        end_speed_mps: Option<f64> = None, Kind::Number { unit: "m/s", range: Some(END_SPEED_RANGE_MPS) };
    }
}

params! {
    /// Options of `evaluate`: how finely to sample the line.
    pub struct EvaluateParams in "options" {
        /// Station spacing along the line, m. Default: 3 m on a full-size line, times its length
        /// scale on a scaled-down one.
        step_m: Option<f64> = None, metres(STEP_RANGE_M);
    }
}

/// A stretch of the lap between two stations along the base line (the centre-line fit, or
/// the initial spline), m. `s_start_m > s_end_m` wraps past the start line.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Section {
    /// Where the section starts, m along the base line.
    pub s_start_m: f64,
    /// Where it ends, m along the base line.
    pub s_end_m: f64,
}

/// An admissible lateral range over a section: offsets from the track's centre line,
/// positive left, `right_m < left_m` (e.g. `left_m: 1.0, right_m: -4.0` keeps the car's
/// centre from 4 m right to 1 m left of the centre line).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LimitOverride {
    /// Where the override starts, m along the base line.
    pub s_start_m: f64,
    /// Where it ends, m along the base line (wraps when below `s_start_m`).
    pub s_end_m: f64,
    /// Largest offset to the left of the centre line, m.
    pub left_m: f64,
    /// Smallest offset (to the right when negative), m.
    pub right_m: f64,
}

impl Section {
    /// Whether station `s` (in `[0, length)`) lies in the section.
    pub fn contains(&self, s: f64) -> bool {
        if self.s_start_m <= self.s_end_m {
            (self.s_start_m..=self.s_end_m).contains(&s)
        } else {
            s >= self.s_start_m || s <= self.s_end_m
        }
    }

    /// Check the section against a lap of `length_m`, or, before the lap is known (`None`,
    /// when the options are checked on their own), against no upper end; `field` names it
    /// in errors.
    pub fn check(&self, field: &str, length_m: Option<f64>) -> Result<()> {
        for (name, v) in [("s_start_m", self.s_start_m), ("s_end_m", self.s_end_m)] {
            if !(v.is_finite() && v >= 0.0 && length_m.is_none_or(|l| v <= l)) {
                let bound = match length_m {
                    Some(l) => format!("between 0 and the lap length {:.3} m", mm_below(l)),
                    None => "of at least 0 m".to_string(),
                };
                return Err(Error::invalid(
                    format!("{field}.{name}"),
                    format!("must be a station {bound}, got {v}"),
                ));
            }
        }
        if self.s_start_m == self.s_end_m {
            return Err(Error::invalid(
                field,
                format!("is empty: s_start_m = s_end_m = {}", self.s_start_m),
            ));
        }
        Ok(())
    }
}

impl LimitOverride {
    /// The override's stretch as a [`Section`].
    pub fn section(&self) -> Section {
        Section {
            s_start_m: self.s_start_m,
            s_end_m: self.s_end_m,
        }
    }
}

/// Check a spline document (`field` names it in errors): cubic, periodic, valid knots, one
/// control point per span, all finite.
pub fn check_spline(doc: &SplineDoc, field: &str) -> Result<()> {
    let f = field;
    if doc.degree != 3 {
        return Err(Error::invalid(
            format!("{f}.degree"),
            format!("must be 3 (cubic), got {}", doc.degree),
        ));
    }
    let (check, extra, kind) = if doc.periodic {
        (Knots::check(&doc.knots), 1, "periodic")
    } else {
        (Knots::check_clamped(&doc.knots), 4, "clamped")
    };
    check.map_err(|e| Error::invalid(format!("{f}.knots"), e.to_string()))?;
    if doc.control_points.len() + extra != doc.knots.len() {
        return Err(Error::invalid(
            format!("{f}.control_points"),
            format!(
                "a {kind} spline with {} knots has {} control points, got {}",
                doc.knots.len(),
                doc.knots.len() - extra,
                doc.control_points.len()
            ),
        ));
    }
    for (i, c) in doc.control_points.iter().enumerate() {
        if let Some(j) = c.iter().position(|v| !v.is_finite()) {
            return Err(Error::not_finite(
                format!("{f}.control_points[{i}][{j}]"),
                c[j],
            ));
        }
    }
    let n = doc.control_points.len();
    if n > *CONTROL_POINT_RANGE.end() {
        return Err(Error::invalid(
            format!("{f}.control_points"),
            format!(
                "has {n} control points, at most {} are accepted",
                CONTROL_POINT_RANGE.end()
            ),
        ));
    }
    for (i, c) in doc.control_points.iter().enumerate() {
        for v in c {
            crate::track::check_coordinate(|| format!("{f}.control_points[{i}]"), *v)?;
        }
    }
    // The parameter is metres of arc length (|T'| ≈ 1): the knots' span sets the work of
    // every sampling of the spline, and the control polygon bounds its length.
    let (first, last) = (doc.knots[0], doc.knots[doc.knots.len() - 1]);
    crate::track::check_coordinate(|| format!("{f}.knots[0]"), first)?;
    if last - first > MAX_LENGTH_M {
        return Err(Error::invalid(
            format!("{f}.knots"),
            format!(
                "span {:.1} km of parameter, at most {:.0} km: the parameter is metres along the line",
                (last - first) / 1e3,
                MAX_LENGTH_M / 1e3
            ),
        ));
    }
    if let Some(i) = doc
        .knots
        .windows(2)
        .position(|w| w[1] > w[0] && w[1] - w[0] < MIN_KNOT_SPACING_M)
    {
        return Err(Error::invalid(
            format!("{f}.knots[{}]", i + 1),
            format!(
                "is {:e} m of parameter after knot {i}; distinct knots must be at least \
                 {MIN_KNOT_SPACING_M:e} m apart (the parameter is metres along the line)",
                doc.knots[i + 1] - doc.knots[i]
            ),
        ));
    }
    let polygon = control_polygon_length(doc);
    if polygon > MAX_LENGTH_M {
        return Err(Error::invalid(
            format!("{f}.control_points"),
            format!(
                "the control polygon is {:.1} km long, at most {:.0} km is accepted \
                 (coordinates are metres)",
                polygon / 1e3,
                MAX_LENGTH_M / 1e3
            ),
        ));
    }
    Ok(())
}

/// The control polygon's length of a checked spline document, m: an upper bound of the
/// curve's length (a B-spline is a limit of corner cutting of its control polygon).
pub fn control_polygon_length(doc: &SplineDoc) -> f64 {
    crate::track::polyline_length(&doc.control_points, doc.periodic)
}

/// The smallest gap between two distinct knots of a spline document, m of parameter.
pub const MIN_KNOT_SPACING_M: f64 = 1e-4;

/// The accepted range of `options.control_points`.
pub const CONTROL_POINT_RANGE: RangeInclusive<usize> = 8..=5000;

/// The accepted range of `options.control_spacing_m`, m.
pub const CONTROL_SPACING_RANGE_M: RangeInclusive<f64> = 1.0..=1000.0;

/// The accepted range of `options.iterations`.
pub const ITERATION_RANGE: RangeInclusive<usize> = 1..=100;
/// The accepted range of `options.lap_time_refine_iterations` (0: no refinement).
pub const REFINE_ITERATION_RANGE: RangeInclusive<usize> = 0..=*ITERATION_RANGE.end();

/// The accepted range of `options.lap_time_starts`: one start per entry of
/// [`LAP_TIME_START_CONTROL_FACTORS`].
pub const LAP_TIME_START_RANGE: RangeInclusive<usize> = 1..=LAP_TIME_START_CONTROL_FACTORS.len();

/// The control-point count of each lap-time start, as a factor of the given or default
/// count, in start order (measured on the 20 circuits with all four, docs/lap-time.md: 1.2
/// times the count gave the fastest line on 9 of them, 0.9 times on 6, 1.1 times on 1).
pub const LAP_TIME_START_CONTROL_FACTORS: [f64; 4] = [1.0, 1.2, 0.9, 1.1];

/// The accepted range of `options.tolerance` (a fraction; 0 runs every iteration).
pub const TOLERANCE_RANGE: RangeInclusive<f64> = 0.0..=0.999;

/// Mean centre-line length per control point of the default count on a full-size track
/// (193 on Monza; the paper's 102 is one per 56.8 m and misses the 1% bar against TUM on 11
/// of the 20 circuits, see the README).
pub const DEFAULT_CONTROL_SPACING_M: f64 = 30.0;

/// Station step on a full-size track, m.
pub const DEFAULT_STEP_M: f64 = 3.0;

/// The range of a station step, m.
pub const STEP_RANGE_M: RangeInclusive<f64> = 0.1..=50.0;

/// The range of the open-track start and end speeds, m/s (0: a standing start or stop).
pub const END_SPEED_RANGE_MPS: RangeInclusive<f64> = 0.0..=1000.0;

/// The range of the tangential trust region of `free_xy`, m.
pub const TRUST_REGION_RANGE_M: RangeInclusive<f64> = 0.001..=100.0;

/// Check a station step given as `options.step_m`.
pub fn check_step(step_m: f64) -> Result<()> {
    if step_m.is_finite() && STEP_RANGE_M.contains(&step_m) {
        Ok(())
    } else {
        Err(Error::invalid(
            "options.step_m",
            format!(
                "must be between {} and {} m, got {step_m}",
                STEP_RANGE_M.start(),
                STEP_RANGE_M.end()
            ),
        ))
    }
}

/// The station step: `given`, or [`DEFAULT_STEP_M`] times the length `scale` (at least the
/// smallest step allowed).
pub fn step_or_default(given: Option<f64>, scale: f64) -> f64 {
    given.unwrap_or_else(|| (DEFAULT_STEP_M * scale).max(*STEP_RANGE_M.start()))
}

/// The fewest stations per control point an optimization accepts (the default on a
/// full-size circuit is 10: a 3 m step and one control point per 30 m).
pub const MIN_STATIONS_PER_CONTROL_POINT: f64 = 3.0;

/// Checked options.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Options {
    params: OptionsParams,
}

impl Options {
    /// Check `params`; the only way to get [`Options`].
    pub fn new(params: OptionsParams) -> Result<Options> {
        let p = &params;
        p.check_bounds()?;
        if p.control_points.is_some() && p.control_spacing_m.is_some() {
            return Err(Error::invalid(
                "options.control_points",
                "give either control_points or control_spacing_m, not both",
            ));
        }
        if let Some(sec) = &p.section {
            sec.check("options.section", None)?;
        }
        for (k, l) in p.limits.iter().enumerate() {
            let f = format!("options.limits[{k}]");
            l.section().check(&f, None)?;
            for (name, value) in [("left_m", l.left_m), ("right_m", l.right_m)] {
                if !value.is_finite() {
                    return Err(Error::not_finite(format!("{f}.{name}"), value));
                }
            }
            if l.right_m >= l.left_m {
                return Err(Error::invalid(
                    f,
                    format!("empty range: right_m ({}) must be below left_m ({}); offsets are positive left", l.right_m, l.left_m),
                ));
            }
        }
        if let Some(doc) = &p.initial_spline {
            check_spline(doc, "options.initial_spline")?;
        }
        Ok(Options { params })
    }

    /// The checked parameters.
    pub fn params(&self) -> &OptionsParams {
        &self.params
    }

    /// The station step on `track`: the given one, or [`DEFAULT_STEP_M`] times its length
    /// scale, and on a track so small that the smallest control-point count applies, fine
    /// enough for [`MIN_STATIONS_PER_CONTROL_POINT`] (a 1 m circle: 0.26 m, not 0.375 m).
    pub fn step_m(&self, track: &crate::Track) -> f64 {
        let scale = track.length_scale();
        self.params.step_m.unwrap_or_else(|| {
            let length = track.centre_length_m();
            let count = self.control_point_count(length, scale) as f64;
            step_or_default(None, scale)
                .min(length / (MIN_STATIONS_PER_CONTROL_POINT * count))
                .max(*STEP_RANGE_M.start())
        })
    }

    /// The control-point count for a centre line of `length_m` and length scale `scale`, at
    /// least 8.
    pub fn control_point_count(&self, length_m: f64, scale: f64) -> usize {
        match self.params.control_points {
            Some(n) => n,
            None => ((length_m / self.control_spacing_m(scale)).round() as usize).max(8),
        }
    }

    /// The control-point spacing when no count is given: `control_spacing_m`, or
    /// [`DEFAULT_CONTROL_SPACING_M`] times the length scale `scale`.
    pub fn control_spacing_m(&self, scale: f64) -> f64 {
        self.params
            .control_spacing_m
            .unwrap_or(DEFAULT_CONTROL_SPACING_M * scale)
    }
}
