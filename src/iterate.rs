//! The Gauss–Newton iterations of FORMULATION.md §4–5 over the QP of [`crate::qp`], with
//! constraint screening and the dense limit check. The pieces it starts from (the base line,
//! the edges, the checked options) come from [`crate::pipeline`], which checks them against
//! each other first.
//!
//! Each iteration linearizes `√w κ` at the current control points; solves the QP with only
//! the rows near the line (screening: rows within 2 cm of their bound, which takes in the
//! last check's cuts, the rows the previous step leaned on, and on the first QP every 8th
//! station), adding any rows the step violates together with their neighbours and solving
//! again; accepts the step on the true `∫κ² ds` with backtracking (or, while repairing a
//! dense-check violation, with up to 5% more: the check found the line outside and rows
//! hold it there, its new cuts or the violated earlier cuts a new one would duplicate); and
//! then checks the spline densely, adding cut rows where it comes within the clearance or
//! leaves a custom range (a cut duplicates only an earlier cut of its kind, edge or custom,
//! on its side within 0.2 m times the track's length scale). The first iteration, from the
//! centre line, is only a start: two screening rounds solved to a 1e-3 gap, its remaining
//! violations left to the next.
//!
//! The loop ends with a [`SolverStatus`]: once the objective settles (an accepted step
//! changes it by less than the tolerance, or no step length is admissible) and the dense
//! check is clean, or once repair steps stop shrinking the excursion; else at the iteration
//! cap, which a repair under way may exceed by four iterations.

use std::time::Instant;

use crate::clock::Clock;
use crate::error::{Error, Result};
use crate::geometry::TrackGeometry;
use crate::laptime::{self, Ends};
use crate::limits::{dense_check, dense_check_spans, on_live_span, station_rows, Hints, NearEdges};
use crate::options::{LimitOverride, Objective, OptionsParams, Parameterization};
use crate::qp::formulate::{
    dot, exact_cost, linearize, low_rank_times_add, row_value, Linearized, UpperCsc,
};
use crate::qp::{solve_to, Accuracy, Dof, LimitRow, Qp, QpMethod, QpOutcome, QpStatus};
use crate::reference::{self, Reference};
use crate::solution::{SolverReport, SolverStatus, LIMIT_TOLERANCE_M};
use crate::spline::arclength::ArcTable;
use crate::spline::{Knots, Spline};
use crate::vehicle::Vehicle;

/// Rows whose slack at the current iterate is below this join the QP up front, m (2 cm:
/// on the 20 circuits, 152 QPs in all against 158 at 5 mm, for the same lines; one QP
/// fewer on Monza, whose last step no longer meets a row just outside the screen).
const SCREEN_SLACK_M: f64 = 0.02;
/// On the first QP, every k-th station row joins too, so the first step stays bounded.
const FIRST_STRIDE: usize = 8;
/// Screening rounds of the first iteration (later ones screen until no row is violated).
const FIRST_ITERATION_ROUNDS: usize = 2;
/// A row whose dual exceeds this (objective scaled to a unit diagonal) is active.
const DUAL_ACTIVE: f64 = 1e-9;
/// After a coarse solve (the first iteration's), a row whose dual exceeds this fraction
/// of the largest is active: an interior point stopped at a 1e-3 gap leaves duals of that
/// order on rows far from their bound.
const DUAL_ACTIVE_COARSE: f64 = 1e-4;
/// A row a step violates joins with this many station rows on either side (same edge).
const SCREEN_NEIGHBOURS: usize = 3;
/// A row is violated by a QP step when its slack is below this, m.
const ROW_TOL_M: f64 = 1e-6;
/// After the iteration cap, at most this many extra iterations repair dense-check violations.
const REPAIR_ITERATIONS: usize = 4;
/// While repairing a dense-check violation, a step may raise `∫κ² ds` by this fraction.
const REPAIR_COST_SLACK: f64 = 0.05;
/// Repair steps of a converged line go on while each shrinks the excursion beyond the
/// clearance to at most this fraction of the previous one.
const STALL_RATIO: f64 = 0.75;
/// A cut farther than this from every cut of the check before, in parameter (m, times the
/// track's length scale), marks a fresh excursion: the stall rule compares only excursions at
/// one place. Against every earlier cut instead, an excursion beside a cut that still held
/// the line counted as a stall (Budapest, Spa and Yas Marina under `free_xy`, 1.5–2.2 cm).
const FRESH_CUT_M: f64 = 10.0;
/// A QP that neither solver finishes is solved once more with every step within this many
/// track widths (the widest place's). A line inside the track has its control points within
/// a few widths of the centre line (at a knot, a cubic B-spline is `(P₋ + 4P + P₊)/6`, whose
/// inverse around a closed loop is bounded by 3), so no step that keeps the line's rows is
/// longer: infeasible rows within the bound are infeasible rows. Measured: on Hockenheim
/// with a 0.3 m custom range (`--limit 2781:3158:2.2:1.9`) the rows held only with steps of
/// 10⁵ m and more, the interior point stalled (`InsufficientProgress`), and the answer was
/// an internal error; within the bound they are infeasible, which the answer now says.
const STEP_BOUND_WIDTHS: f64 = 10.0;
/// Relative Levenberg–Marquardt damping of every QP after the first: it bounds steps along
/// the directions the Gauss–Newton model barely sees (measured on the 20 circuits: the same
/// lines within 0.01% of ∫κ², one QP fewer on Monza, and no stride rows needed).
const DAMPING_LM: f64 = 1e-3;
/// Relative damping ε of the normal-only QP and the free x/y QP.
const DAMPING_NORMAL: f64 = 1e-7;
const DAMPING_FREE_XY: f64 = 1e-4;

/// The lap-time iterations stop when an accepted step lowers the lap time by less than this
/// fraction (FORMULATION.md §9), if the step was conclusive ([`LT_CONCLUSIVE_RATIO`]).
const LT_TOLERANCE: f64 = 1e-5;
/// A lap-time step is conclusive (its small decrease ends the iterations) when it was the
/// iteration's first try, taken at full length, and lowered the lap time by at least this
/// fraction of the model's prediction. Before, any small decrease ended them, also one
/// from a step shortened by a stiffer metric after a rejected try: measured on 6 cyclic
/// rotations of the points of each of Suzuka, Monza, Spielberg, São Paulo and Budapest,
/// the mean laps fell by 0.02-0.10 s and their spread from 0.09-0.45 to 0.05-0.15 s, for
/// 29% more QPs. Most runs on the 20 circuits now end at `options.lap_time_iterations`
/// (`max_iterations`): their laps were still falling where the old rule stopped.
const LT_CONCLUSIVE_RATIO: f64 = 0.25;
/// The lap-time step's metric is `λ P_κ` (P_κ the curvature Gauss–Newton matrix scaled to a
/// unit mean diagonal, the gradient scaled to a unit largest entry): λ starts here and adapts
/// by the ratio of the actual to the predicted decrease, within these bounds.
const LT_LAMBDA_START: f64 = 1.0;
const LT_LAMBDA_MIN: f64 = 1e-3;
const LT_LAMBDA_MAX: f64 = 1e6;
/// The lap-time step's trust region `|Δ_i| ≤ ρ` (m along a control point's normal) starts
/// at this, and stays within these bounds.
const LT_BOX_START_M: f64 = 1.0;
const LT_BOX_MIN_M: f64 = 0.05;
const LT_BOX_MAX_M: f64 = 4.0;
/// Steps tried per lap-time iteration (λ ×4 and ρ ×½ after each rejected one) before the
/// iteration counts as finding no descent.
const LT_TRIES: usize = 4;
/// The step lengths tried along each lap-time step before a new QP with a stiffer metric
/// (the rows are linear, so every shorter step holds them too).
const LT_STEP_LENGTHS: [f64; 3] = [1.0, 0.5, 0.25];
/// The weighted-curvature metric's weight where the lap time does not see curvature
/// (straights at top speed), as a fraction of the largest weight.
const LT_WEIGHT_FLOOR: f64 = 1e-2;
/// While repairing a dense-check violation, a lap-time step may lengthen the lap by this
/// fraction.
const LT_REPAIR_SLACK: f64 = 1e-3;
/// How many of the last accepted lap-time steps (each with its gradient's change) correct
/// the step's metric by damped BFGS updates ([`quasi_newton`]).
const LT_QN_MEMORY: usize = 10;

/// The optimized spline before discretization, with what the solver did.
#[derive(Debug, Clone)]
pub(crate) struct OptimizedLine {
    /// The optimized spline.
    pub spline: Spline,
    /// The fitted reference spline.
    pub reference: Spline,
    /// Its arc-length table (for resampling it without integrating again).
    pub reference_arc: ArcTable,
    /// The track's edges.
    pub geometry: TrackGeometry,
    /// Solver report.
    pub report: SolverReport,
    /// Smallest clearance on the final dense check, m.
    pub min_clearance_m: f64,
    /// Where the final dense check (of the whole line) found it may come near an edge.
    pub near_edges: NearEdges,
    /// Largest excursion beyond the custom limits, m (when there are any).
    pub max_custom_limit_violation_m: Option<f64>,
    /// ms from the start of the job to the end of the setup: the fit, the stations, the limit
    /// and custom rows (not the loop).
    pub fit_ms: f64,
    /// ms in the loop (QPs, acceptance, dense checks and cuts), and for a section the final
    /// full-lap dense check.
    pub qp_ms: f64,
}

/// What stays fixed over the iterations.
struct Setup<'a> {
    opts: &'a OptionsParams,
    vehicle: &'a Vehicle,
    ends: Ends,
    refl: Reference,
    geo: TrackGeometry,
    knots: Knots,
    dof: Dof,
    /// Control points of the base line (the QP's `z = 0`).
    c0: Vec<[f64; 2]>,
    /// Clearance to the edges, m.
    m: f64,
    /// Station rows come first in the candidate rows, left and right alternating.
    n_station_rows: usize,
    /// The station rows and the custom limits' rows: the cuts follow them.
    n_fixed_rows: usize,
    overrides: Vec<Override>,
    /// Frozen weights of the paper's linearization.
    frozen_w: Vec<f64>,
    /// Reference tangents at the constraint stations (free x/y trust region).
    tangents: Vec<[f64; 2]>,
    /// Cost stations per constraint station.
    stride: usize,
    /// With a section: the knot spans the free control points can move (the rest of the
    /// spline is fixed, so only these are checked and constrained during the iterations).
    live: Option<Vec<bool>>,
    /// The cost stations on live spans (all of them without a section): the others have a
    /// zero Jacobian row and add only a constant to the cost.
    live_stations: Vec<crate::qp::Station>,
    /// The index of each live station among all of them.
    live_index: Vec<usize>,
    /// `∫κ² ds` of the stations on spans no free control point reaches (constant).
    dead_cost: f64,
    damping: f64,
    /// A new cut within this much parameter of an old one of its kind on the same side
    /// duplicates it ([`duplicated`]): 0.2 m times the track's length scale.
    dup_u: f64,
    /// A new cut farther than this from every cut of the check before is at a fresh place:
    /// [`FRESH_CUT_M`] times the track's length scale.
    fresh_u: f64,
}

/// What the iterations change.
#[derive(Debug, Clone)]
struct State {
    z: Vec<f64>,
    ctrl: Vec<[f64; 2]>,
    cost: f64,
    history: Vec<f64>,
    /// Candidate rows: station rows, custom rows, then cuts as the dense check adds them.
    rows: Vec<LimitRow>,
    /// For each cut (`rows[n_fixed_rows..]`): whether it holds a custom range (else an edge).
    custom_cut: Vec<bool>,
    /// Rows in the current QP.
    active: Vec<bool>,
    /// Rows the last step leaned on (active dual or zero slack).
    tight: Vec<bool>,
    qp_count: usize,
    /// QPs the banded method handed to Clarabel.
    qp_fallbacks: usize,
    qp_ms: Vec<f64>,
    last_rows: usize,
    /// Where the last dense check found the line may come near an edge.
    near: NearEdges,
    /// The parameters of the cuts the last dense check added or replaced.
    last_cut_us: Vec<f64>,
}

impl State {
    /// At the base line (`z = 0`) with the candidate `rows`, none of them active yet.
    fn start(setup: &Setup<'_>, rows: Vec<LimitRow>) -> State {
        let ctrl = setup.c0.clone();
        let cost = setup.cost(&ctrl);
        State {
            z: vec![0.0; setup.dof.n_vars()],
            ctrl,
            cost,
            history: vec![cost],
            active: vec![false; rows.len()],
            rows,
            custom_cut: Vec::new(),
            tight: Vec::new(),
            qp_count: 0,
            qp_fallbacks: 0,
            qp_ms: Vec::new(),
            last_rows: 0,
            near: NearEdges::default(),
            last_cut_us: Vec::new(),
        }
    }
}

/// Why the objective counts as settled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Settled {
    /// An accepted step changed it by less than the tolerance.
    Converged,
    /// No step length was admissible.
    NoDescent,
}

/// What an iteration's dense check found.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Check {
    /// The line leaves the limits by more than [`LIMIT_TOLERANCE_M`].
    violated: bool,
    /// Rows that hold the line where the check found it outside: the cut rows it added
    /// (new, or in place of a stale cut nearby), and the earlier cuts it found violated
    /// where a new one would have duplicated them (after a step shortened by the
    /// backtracking, say).
    holding: usize,
    /// The excursion beyond the clearance or a custom range, m (negative: inside).
    excess_m: f64,
    /// A cut it added lies farther than [`FRESH_CUT_M`] from every cut of the check before:
    /// the line left the limits at a place the last repair did not work on.
    fresh: bool,
}

impl Check {
    /// Whether the next iteration repairs: the line is outside and rows hold it there
    /// (its step may then raise `∫κ² ds` by [`REPAIR_COST_SLACK`]).
    fn repairing(&self) -> bool {
        self.violated && self.holding > 0
    }
}

/// The loop's stopping rule: the objective settles (converged, or no admissible step), then
/// the loop ends once the dense check is clean, or once repair steps stop shrinking the
/// excursion (the stall rule); else at the iteration cap, which repairs under way may
/// exceed by [`REPAIR_ITERATIONS`].
#[derive(Debug, Clone)]
struct Stopping {
    /// `options.iterations`.
    cap: usize,
    /// `options.tolerance`.
    tolerance: f64,
    /// Why the objective settled, once it has (an excursion after it keeps it settled).
    settled: Option<Settled>,
    /// The previous check's excursion when it was violated, else infinite.
    prev_excess_m: f64,
}

impl Stopping {
    fn new(cap: usize, tolerance: f64) -> Stopping {
        Stopping {
            cap,
            tolerance,
            settled: None,
            prev_excess_m: f64::INFINITY,
        }
    }

    /// Record an iteration's acceptance: its relative decrease, or `None` when no step
    /// length was admissible. A decrease below the tolerance settles the objective only
    /// from a `conclusive` step: every curvature step is; a lap-time step is when its model
    /// predicted it (the first try, at full length, with at least a quarter of the
    /// predicted decrease), not when it is short because the metric was just stiffened.
    fn settle(&mut self, accepted: Option<f64>, conclusive: bool) {
        match accepted {
            Some(rel) if conclusive && rel.abs() < self.tolerance => {
                self.settled = Some(Settled::Converged)
            }
            Some(_) => {}
            None => self.settled = Some(Settled::NoDescent),
        }
    }

    /// After iteration `iterations` (from 1) and its dense `check`: the outcome when the
    /// loop ends here, `None` to go on.
    fn after(&mut self, iterations: usize, check: &Check) -> Option<SolverStatus> {
        // a settled line whose repair steps stopped shrinking the excursion: more cuts only
        // zig-zag around an edge vertex (measured: 200 control points on Monza spent six
        // more iterations at 1.1 cm, until stale cuts gave way to cuts at the line; Suzuka
        // at 380 still settles 1.15 cm outside, within 10 m of the last check's cuts); only
        // against a previous excursion: a fresh one after a clean check is repaired
        let stalled = self.settled.is_some()
            && !check.fresh
            && check.excess_m > STALL_RATIO * self.prev_excess_m;
        self.prev_excess_m = if check.violated {
            check.excess_m
        } else {
            f64::INFINITY
        };
        let excess_m = check.excess_m;
        match self.settled {
            Some(Settled::Converged) if !check.violated => return Some(SolverStatus::Converged),
            Some(Settled::NoDescent) if !check.violated => return Some(SolverStatus::NoDescent),
            Some(_) if stalled => return Some(SolverStatus::StalledRepair { excess_m }),
            _ => {}
        }
        if iterations >= self.cap + REPAIR_ITERATIONS
            || (iterations >= self.cap && !check.repairing())
        {
            // a line outside says so, settled or not (a clean settled line ended above):
            // `max_iterations` is a line within the limits
            return Some(if check.violated {
                SolverStatus::RepairUnfinished { excess_m }
            } else {
                SolverStatus::MaxIterations
            });
        }
        None
    }
}

/// What the iterations need of a problem: its options, the base line with its stations and
/// the track's edges, every cross-field check already made by [`crate::pipeline`] (the base
/// line is periodic exactly when the track is closed, the section and the custom limits lie
/// on it and fit between the edges).
pub(crate) struct Input<'a> {
    /// The checked options.
    pub options: &'a OptionsParams,
    /// The base line (the centre-line fit, or the initial spline) and its cost stations.
    pub base: Reference,
    /// The track's raw edges.
    pub geometry: TrackGeometry,
    /// Half the vehicle width plus the margin, m.
    pub clearance_m: f64,
    /// The track's length scale (1 on a full-size circuit).
    pub length_scale: f64,
    /// The station step, m.
    pub step_m: f64,
    /// The vehicle (the lap-time objective's QSS).
    pub vehicle: &'a Vehicle,
    /// How the QSS treats the line's ends.
    pub ends: Ends,
}

/// Build the limit rows and the degrees of freedom on the base line of `input`.
fn prepare<'a>(input: Input<'a>, clock: &Clock) -> Result<(Setup<'a>, Vec<LimitRow>)> {
    let Input {
        options: opts,
        base: refl,
        geometry: geo,
        clearance_m: m,
        length_scale: scale,
        step_m,
        vehicle,
        ends,
    } = input;
    let knots = refl.spline.knots.clone();
    // the base line is periodic exactly when the track is closed (a checked problem's)
    let closed = knots.is_periodic();
    let s = refl.spline.ctrl.len();
    let mut free = match &opts.section {
        Some(sec) => refl.free_in(sec),
        None => vec![true; s],
    };
    if !closed {
        // an open segment holds its end points and headings: T(start) = c_0 and
        // T'(start) ∝ c_1 − c_0, likewise at the end
        for i in [0, 1, s - 2, s - 1] {
            free[i] = false;
        }
    }
    // the spans a free control point reaches; with every point free, all of them
    let live: Option<Vec<bool>> = opts.section.is_some().then(|| {
        let mut live = vec![false; knots.as_slice().len()];
        for span in knots.spans() {
            live[span] = (0..4).any(|r| free[knots.ctrl_index(span, r)]);
        }
        live
    });
    let is_live = |u: f64| on_live_span(live.as_deref(), &knots, u);
    // without a section a copy of every station (21 MB and 11-14 ms at 174 000): checked as
    // it goes
    let mut live_stations = Vec::with_capacity(match live {
        None => refl.stations.len(),
        Some(_) => 0,
    });
    for (i, st) in refl.stations.iter().enumerate() {
        clock.check_every(i)?;
        if is_live(st.u) {
            live_stations.push(st.clone());
        }
    }
    clock.check()?;
    let live_index: Vec<usize> = (0..refl.stations.len())
        .filter(|&j| is_live(refl.stations[j].u))
        .collect();
    let dead: Vec<crate::qp::Station> = refl
        .stations
        .iter()
        .filter(|st| !is_live(st.u))
        .cloned()
        .collect();
    let dead_cost = exact_cost(&dead, &knots, &refl.spline.ctrl);
    clock.check()?;
    // a row pair every ~6 m (times the length scale) of the stations
    let stride = ((6.0 * scale / step_m).round() as usize).max(1);
    let limit_us: Vec<f64> = refl
        .stations
        .iter()
        .step_by(stride)
        .map(|s| s.u)
        .filter(|&u| is_live(u))
        .collect();
    let mut rows = station_rows(
        &refl.spline,
        &limit_us,
        &geo,
        m,
        |u| refl.arc.s_at(knots.wrap(u)),
        clock,
    )?;
    let n_station_rows = rows.len();
    let overrides = custom_rows(&refl, &opts.limits, &geo, clock)?;
    rows.extend(overrides.iter().flat_map(|o| o.rows.iter().cloned()));
    let n_fixed_rows = rows.len();

    let dof = match opts.parameterization {
        Parameterization::Normal => Dof::normal(
            (0..s)
                .map(|i| refl.spline.eval(knots.greville(i)).normal())
                .collect(),
        ),
        Parameterization::FreeXy => Dof::free_xy(s),
    };
    let damping = match opts.parameterization {
        Parameterization::Normal => DAMPING_NORMAL,
        Parameterization::FreeXy => DAMPING_FREE_XY,
    };
    let frozen_w = live_stations
        .iter()
        .map(|st| refl.spline.eval_basis(st.span, &st.b).speed() * st.du)
        .collect();
    let tangents = refl
        .stations
        .iter()
        .step_by(stride)
        .map(|st| refl.spline.eval_basis(st.span, &st.b).tangent())
        .collect();
    let c0 = refl.spline.ctrl.clone();
    let setup = Setup {
        opts,
        vehicle,
        ends,
        dof: dof.with_free(free),
        c0,
        knots,
        geo,
        m,
        n_station_rows,
        n_fixed_rows,
        overrides,
        frozen_w,
        tangents,
        stride,
        live,
        live_stations,
        live_index,
        dead_cost,
        damping,
        refl,
        dup_u: 0.2 * scale,
        fresh_u: FRESH_CUT_M * scale,
    };
    Ok((setup, rows))
}

impl Setup<'_> {
    /// The true `∫κ² ds` at `ctrl`: over the live stations, plus the fixed rest's constant.
    fn cost(&self, ctrl: &[[f64; 2]]) -> f64 {
        self.dead_cost + exact_cost(&self.live_stations, &self.knots, ctrl)
    }

    /// The objective of an iteration's QPs, from the linearization `lin`.
    fn objective(&self, lin: &Linearized, first: bool) -> Qp {
        let damp = if first {
            self.damping
        } else {
            self.damping.max(DAMPING_LM)
        };
        Qp::objective(lin, self.dof.n_vars(), damp)
    }

    /// The QP of one screening round: the iteration's objective and the active rows.
    fn qp(
        &self,
        objective: &Qp,
        st: &State,
        values: &[f64],
        box_m: Option<f64>,
    ) -> (Qp, Vec<usize>) {
        let mut qp = objective.clone();
        let mut qp_rows = Vec::new();
        for (i, r) in st.rows.iter().enumerate() {
            if st.active[i] && qp.push_limit(r, &self.knots, &self.dof, values[i]) {
                qp_rows.push(i);
            }
        }
        if self.opts.parameterization == Parameterization::FreeXy {
            for (station, t) in self
                .refl
                .stations
                .iter()
                .step_by(self.stride)
                .zip(&self.tangents)
            {
                qp.push_band(
                    station,
                    *t,
                    self.opts.trust_region_m,
                    &self.knots,
                    &self.dof,
                );
            }
        }
        if let Some(half_width) = box_m {
            qp.push_box(half_width);
        }
        (qp, qp_rows)
    }

    /// Turn a solve's status into an error, or pass.
    fn check(
        &self,
        out: &QpOutcome,
        qp_count: usize,
        iteration: usize,
        clock: &Clock,
    ) -> Result<()> {
        match out.status {
            QpStatus::Solved => Ok(()),
            QpStatus::Infeasible => {
                // with custom limits, their ranges may be what no line of this spline keeps
                let (within, wider) = match self.opts.limits.len() {
                    0 => (String::new(), ""),
                    n => (
                        format!(
                            " and within the {n} custom limit{}",
                            if n == 1 { "" } else { "s" }
                        ),
                        ", wider custom ranges",
                    ),
                };
                Err(Error::Infeasible {
                    message: format!(
                        "no line with {} control points keeps {:.2} m from both edges{within} (QP {qp_count} reported {}); the reference fit is off the centre line by up to {:.2} m: use more control points or adaptive knots{wider}, or the track is too narrow for the vehicle",
                        self.c0.len(),
                        self.m,
                        out.raw_status,
                        self.refl.fit_residual_max_m
                    ),
                })
            }
            QpStatus::TimeLimit => Err(clock.exceeded()),
            QpStatus::Failed => Err(Error::Solver {
                message: format!(
                    "QP {qp_count} (iteration {iteration}) ended with status {}",
                    out.raw_status
                ),
            }),
        }
    }

    /// Activate every inactive row that `trial_ctrl` violates, with its neighbouring station
    /// rows on the same edge ([`activate_violated`]); returns how many rows joined.
    fn activate_violated_by(&self, st: &mut State, trial_ctrl: &[[f64; 2]]) -> usize {
        let (rows, knots, dof) = (&st.rows, &self.knots, &self.dof);
        activate_violated(&mut st.active, self.n_station_rows, |i| {
            let r = &rows[i];
            touches_free(r, knots, dof) && row_value(r, knots, trial_ctrl) - r.bound < -ROW_TOL_M
        })
    }

    /// The linearization of `√w κ` at the current control points.
    fn linearize(&self, st: &State, clock: &Clock) -> Result<Linearized> {
        linearize(
            &self.live_stations,
            &self.knots,
            &st.ctrl,
            &self.dof,
            self.opts.linearization,
            &self.frozen_w,
            clock,
        )
    }

    /// Every candidate row's value `g · T(u)` at the current control points.
    fn row_values(&self, st: &State) -> Vec<f64> {
        st.rows
            .iter()
            .map(|r| row_value(r, &self.knots, &st.ctrl))
            .collect()
    }

    /// The rows an iteration's QP starts with (the screen): the rows the previous step
    /// leaned on, the rows within [`SCREEN_SLACK_M`] of their bound at the current control
    /// points (`values`), and on the first iteration every [`FIRST_STRIDE`]-th station.
    fn screen(&self, st: &mut State, values: &[f64], first: bool) {
        // only the first QP, from the centre line, needs a sparse subset of station rows to
        // keep its step bounded; later steps are bounded by the Levenberg–Marquardt damping
        // and by the rows they lean on
        for (i, r) in st.rows.iter().enumerate() {
            st.active[i] = st.tight.get(i).copied().unwrap_or(false)
                || values[i] - r.bound < SCREEN_SLACK_M
                || (first && i < self.n_station_rows && (i / 2) % FIRST_STRIDE == 0);
        }
    }

    /// One Gauss–Newton step: the screened QP at the current control points, solved until no
    /// further row is violated (the first iteration stops after [`FIRST_ITERATION_ROUNDS`]).
    fn screened_step(&self, st: &mut State, iteration: usize, clock: &Clock) -> Result<Vec<f64>> {
        // each a pass over every station (12 and 15 ms at 200 000): the linearization checks
        // the clock as it goes, the objective after it
        let lin = self.linearize(st, clock)?;
        let first = iteration == 1;
        let objective = self.objective(&lin, first);
        clock.check()?;
        self.screened_solve(st, &objective, None, first, iteration, clock)
    }

    /// Solve `objective` with the screened rows (and, with `box_m`, the trust region
    /// `|Δ_i| ≤ box_m`) until no further row is violated (the first iteration stops after
    /// [`FIRST_ITERATION_ROUNDS`]); returns the step.
    fn screened_solve(
        &self,
        st: &mut State,
        objective: &Qp,
        box_m: Option<f64>,
        first: bool,
        iteration: usize,
        clock: &Clock,
    ) -> Result<Vec<f64>> {
        let (knots, dof) = (&self.knots, &self.dof);
        let values = self.row_values(st);
        self.screen(st, &values, first);
        let mut rounds = 0;
        loop {
            rounds += 1;
            let tq = Instant::now();
            let (qp, qp_rows) = self.qp(objective, st, &values, box_m);
            st.last_rows = st.active.iter().filter(|&&a| a).count();
            let accuracy = accuracy(first);
            let mut out = solve_to(&qp, clock.remaining_s()?, accuracy);
            if out.status == QpStatus::Failed && box_m.is_none() {
                out = self.bounded_solve(qp, &out.raw_status, accuracy, clock)?;
            }
            st.qp_ms.push(tq.elapsed().as_secs_f64() * 1e3);
            st.qp_count += 1;
            st.qp_fallbacks += usize::from(out.method == QpMethod::Clarabel);
            self.check(&out, st.qp_count, iteration, clock)?;
            let trial: Vec<f64> = st.z.iter().zip(&out.x).map(|(a, b)| a + b).collect();
            let trial_ctrl = dof.apply(&self.c0, &trial);
            let added = self.activate_violated_by(st, &trial_ctrl);
            // the first iteration's step is only a start: its few remaining violations are
            // taken up by the next iteration (they are screened in, being violated)
            if added == 0 || (first && rounds >= FIRST_ITERATION_ROUNDS) {
                // remember the rows the step leans on: the next iteration starts from them
                st.tight = vec![false; st.rows.len()];
                let dual_active = match accuracy {
                    Accuracy::Full => DUAL_ACTIVE,
                    Accuracy::Coarse => {
                        DUAL_ACTIVE_COARSE * out.z.iter().cloned().fold(0.0f64, f64::max)
                    }
                };
                for (k, &i) in qp_rows.iter().enumerate() {
                    st.tight[i] = out.z[k] > dual_active
                        || row_value(&st.rows[i], knots, &trial_ctrl) - st.rows[i].bound < 1e-4;
                }
                return Ok(out.x);
            }
        }
    }

    /// `qp`, which neither solver finished (its status `failed`), solved once more with
    /// every step within [`STEP_BOUND_WIDTHS`] times the track's widest place: its rows
    /// infeasible there are infeasible rows; a step that reaches the bound is still a failure
    /// (the bound is not the problem's), and one inside it is the problem's solution
    /// ([`within_bound`]).
    fn bounded_solve(
        &self,
        mut qp: Qp,
        failed: &str,
        accuracy: Accuracy,
        clock: &Clock,
    ) -> Result<QpOutcome> {
        let widest =
            (self.geo.w_left.iter().zip(&self.geo.w_right)).fold(0.0f64, |w, (l, r)| w.max(l + r));
        let (bound, rows) = (STEP_BOUND_WIDTHS * widest, qp.a.len());
        qp.push_box(bound);
        let out = solve_to(&qp, clock.remaining_s()?, accuracy);
        Ok(within_bound(failed, out, rows, bound))
    }

    /// Accept `step` on the true objective ([`backtrack`]) and move the state there; returns
    /// the relative decrease, or `None` when no step length was admissible.
    fn accept(&self, st: &mut State, step: &[f64], repairing: bool) -> Option<f64> {
        let (z, cost, ctrl) = backtrack(&st.z, step, st.cost, repairing, |trial| {
            let ctrl = self.dof.apply(&self.c0, trial);
            (self.cost(&ctrl), ctrl)
        })?;
        let rel = (st.cost - cost) / st.cost;
        st.z = z;
        st.ctrl = ctrl;
        st.cost = cost;
        st.history.push(cost);
        Some(rel)
    }

    /// Check the current spline densely (edges and custom limits) and add cut rows where it
    /// comes within the clearance (in place of an earlier cut nearby where the line is
    /// outside: that cut, linearized at an earlier line, no longer holds it); returns the
    /// smallest clearance, the largest custom-limit excursion and how many rows hold the
    /// line where it is outside ([`Check::holding`]).
    fn cut(&self, st: &mut State, clock: &Clock) -> Result<(f64, f64, usize, bool)> {
        let spline = Spline::new(self.knots.clone(), st.ctrl.clone());
        let check = dense_check_spans(
            &spline,
            &self.geo,
            self.m,
            Hints::Parameter,
            self.live.as_deref(),
            clock,
        )?;
        let (custom_violation, custom_cuts) = custom_check(
            &spline,
            &self.overrides,
            &self.geo,
            self.live.as_deref(),
            clock,
        )?;
        st.near = check.near;
        let edge_cuts = check.cuts.into_iter().map(|c| (c, false));
        let mut holding = 0;
        let n_earlier = st.rows.len();
        let mut fresh = false;
        let mut replaced = Vec::new();
        for (cut, custom) in edge_cuts
            .chain(custom_cuts.into_iter().map(|c| (c, true)))
            .filter(|(c, _)| touches_free(c, &self.knots, &self.dof))
        {
            let cuts = &st.rows[self.n_fixed_rows..];
            let mut dup = false;
            let mut violated = false;
            // the duplicated cut nearest in parameter, its index among the cuts
            let mut nearest: Option<usize> = None;
            // a cut of this check (added or replacing) stays: the new one duplicates it
            let mut of_this_check = false;
            for k in duplicated(cuts, &st.custom_cut, &cut, custom, self.dup_u) {
                let r = &cuts[k];
                dup = true;
                of_this_check |= self.n_fixed_rows + k >= n_earlier || replaced.contains(&k);
                violated |= row_value(r, &self.knots, &st.ctrl) - r.bound < -ROW_TOL_M;
                if nearest.is_none_or(|j| (r.u - cut.u).abs() < (cuts[j].u - cut.u).abs()) {
                    nearest = Some(k);
                }
            }
            // the line leaves the limits where the new cut lies, beyond what the check
            // accepts, so the earlier cuts nearby (each linearized at the line of its own
            // iteration, at its own parameter) do not hold it here: the nearest of them is
            // replaced by the new cut, one row for one
            let outside = row_value(&cut, &self.knots, &st.ctrl) - cut.bound < -LIMIT_TOLERANCE_M;
            if let (true, false, Some(k)) = (outside, of_this_check, nearest) {
                let i = self.n_fixed_rows + k;
                st.rows[i] = cut;
                st.active[i] = true;
                replaced.push(k);
                holding += 1;
            } else if !dup {
                fresh |= st
                    .last_cut_us
                    .iter()
                    .all(|u| (u - cut.u).abs() > self.fresh_u);
                st.rows.push(cut);
                st.active.push(true);
                st.custom_cut.push(custom);
                holding += 1;
            } else if violated {
                // the duplicated row is violated, so the next screen takes it in
                holding += 1;
            }
        }
        st.last_cut_us = st.rows[n_earlier..]
            .iter()
            .chain(replaced.iter().map(|&k| &st.rows[self.n_fixed_rows + k]))
            .map(|r| r.u)
            .collect();
        Ok((check.min_clearance_m, custom_violation, holding, fresh))
    }

    /// The dense check of the current line as a [`Check`], cutting where it comes within the
    /// clearance; also returns the smallest clearance and the largest custom excursion.
    fn check_line(&self, st: &mut State, clock: &Clock) -> Result<(Check, f64, f64)> {
        let (min_clearance, custom_violation, holding, fresh) = self.cut(st, clock)?;
        let check = Check {
            violated: min_clearance < self.m - LIMIT_TOLERANCE_M
                || custom_violation > LIMIT_TOLERANCE_M,
            holding,
            excess_m: (self.m - min_clearance).max(custom_violation),
            fresh,
        };
        Ok((check, min_clearance, custom_violation))
    }

    /// The QSS at `ctrl` on the cost stations (the whole lap: a section's fixed rest still
    /// takes time): its lap time, and the gradient there without a second solve.
    fn lap_time(&self, ctrl: &[[f64; 2]]) -> laptime::AtLine {
        laptime::AtLine::new(
            &self.refl.stations,
            &self.knots,
            ctrl,
            self.ends,
            self.vehicle,
        )
    }

    /// The lap time at `ctrl` and its gradient in the decision variables, from `at`, the QSS
    /// of that line.
    fn lap_gradient(&self, at: laptime::AtLine, ctrl: &[[f64; 2]]) -> laptime::LapGradient {
        let g = laptime::gradient_at(
            at,
            &self.refl.stations,
            &self.knots,
            &self.dof,
            self.vehicle,
        );
        // the crate's own tests hold the loop to handing in the QSS of `ctrl`: the gradient
        // computed afresh there is the same, bit for bit
        #[cfg(test)]
        {
            let fresh = laptime::gradient(
                &self.refl.stations,
                &self.knots,
                ctrl,
                &self.dof,
                self.ends,
                self.vehicle,
            );
            assert_eq!(fresh.g, g.g, "a gradient from another line's QSS");
        }
        #[cfg(not(test))]
        let _ = ctrl;
        g
    }

    /// One lap-time QP (FORMULATION.md §9): `min qᵀΔ + ½ Δᵀ λ(P + C) Δ` with `q` the lap
    /// time's gradient `g` scaled to a unit largest entry, `P` the weighted-curvature
    /// Gauss–Newton matrix at the current line (unit mean diagonal), `C` the quasi-Newton
    /// correction from `metric.steps` ([`quasi_newton`]), the screened limit rows and
    /// `|Δ_i| ≤ metric.box_m`. Returns the step and the decrease of the lap time the model
    /// predicts, s.
    fn lap_time_step(
        &self,
        st: &mut State,
        grad: &laptime::LapGradient,
        metric: LapMetric<'_>,
        iteration: usize,
        clock: &Clock,
    ) -> Result<(Vec<f64>, f64, f64)> {
        let LapMetric {
            lambda,
            box_m,
            steps,
        } = metric;
        let g = &grad.g;
        let mut lin = self.linearize(st, clock)?;
        let w = grad.curvature_weights(LT_WEIGHT_FLOOR);
        for (row, &j) in lin.g.iter_mut().zip(&self.live_index) {
            let f = w[j].sqrt();
            row.0[..row.1].iter_mut().for_each(|e| e.1 *= f);
        }
        let mut qp = Qp::objective(&lin, self.dof.n_vars(), self.damping.max(DAMPING_LM));
        clock.check()?;
        let scale = g.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        if scale == 0.0 {
            return Ok((vec![0.0; g.len()], 0.0, 0.0));
        }
        qp.low_rank = quasi_newton(&qp.p, scale, lambda, steps);
        qp.p.nzval.iter_mut().for_each(|v| *v *= lambda);
        qp.q = g.iter().map(|x| x / scale).collect();
        let step = match self.screened_solve(st, &qp, Some(box_m), false, iteration, clock) {
            // a line outside its limits by more than the box can reach: let the metric alone
            // bound the step
            Err(Error::Infeasible { .. }) => {
                self.screened_solve(st, &qp, None, false, iteration, clock)?
            }
            other => other?,
        };
        let linear: f64 = qp.q.iter().zip(&step).map(|(a, b)| a * b).sum();
        let quad = qp.model(&step) - linear;
        Ok((step, scale * linear, scale * quad))
    }

    /// The lap-time iterations from the current (minimum-curvature) line, with `check` its
    /// last dense check: each iteration solves [`Setup::lap_time_step`] at the gradient of
    /// the lap time with the metric corrected by the last `memory` accepted steps
    /// ([`quasi_newton`]), accepts on the true QSS lap time (adapting λ and the box by the
    /// ratio of actual to predicted decrease, up to [`LT_TRIES`] steps), and checks the line
    /// densely, cutting where it leaves the limits. Ends by the same [`Stopping`] rule as
    /// the curvature loop, over `options.lap_time_iterations` and [`LT_TOLERANCE`], where
    /// only a conclusive step's small decrease settles the lap time
    /// ([`conclusive_lap_time_step`]).
    fn lap_time_loop(
        &self,
        st: &mut State,
        mut check: Check,
        memory: usize,
        clock: &Clock,
    ) -> Result<LapTimeRun> {
        let mut stop = Stopping::new(self.opts.lap_time_iterations, LT_TOLERANCE);
        let mut g = self.lap_gradient(self.lap_time(&st.ctrl), &st.ctrl);
        let mut t = g.lap_time_s;
        let mut history = vec![t];
        let (mut lambda, mut box_m) = (LT_LAMBDA_START, LT_BOX_START_M);
        let mut iterations = 0;
        // the last accepted steps and their gradients' changes, for the quasi-Newton metric
        let mut steps: Vec<(Vec<f64>, Vec<f64>)> = Vec::new();
        loop {
            iterations += 1;
            let repairing = check.repairing();
            let mut accepted = None;
            let mut conclusive = false;
            // the QSS of the accepted line: the next gradient is taken from it
            let mut at_accepted = None;
            let z_before = st.z.clone();
            'tries: for first_try in (0..LT_TRIES).map(|k| k == 0) {
                let metric = LapMetric {
                    lambda,
                    box_m,
                    steps: &steps,
                };
                let (step, linear, quad) = self.lap_time_step(st, &g, metric, iterations, clock)?;
                for alpha in LT_STEP_LENGTHS {
                    let trial: Vec<f64> =
                        st.z.iter().zip(&step).map(|(a, b)| a + alpha * b).collect();
                    let ctrl = self.dof.apply(&self.c0, &trial);
                    let at = self.lap_time(&ctrl);
                    let t_new = at.lap_time_s();
                    let predicted = -(alpha * linear + alpha * alpha * quad);
                    // a line that turns between the cost stations more than their
                    // curvature says (a cusp) has a lap time the QSS there does not give
                    let admissible = t_new.is_finite()
                        && (t_new < t || (repairing && t_new < t * (1.0 + LT_REPAIR_SLACK)))
                        && at.unresolved_turn(&self.knots, &ctrl).is_none();
                    if !admissible {
                        continue;
                    }
                    let ratio = (t - t_new) / predicted.max(f64::MIN_POSITIVE);
                    if alpha < 1.0 || ratio < 0.25 {
                        lambda = (2.0 * lambda).min(LT_LAMBDA_MAX);
                    } else if ratio > 0.75 {
                        lambda = (0.5 * lambda).max(LT_LAMBDA_MIN);
                        box_m = (2.0 * box_m).min(LT_BOX_MAX_M);
                    }
                    accepted = Some((t - t_new) / t);
                    conclusive = conclusive_lap_time_step(first_try, alpha, ratio);
                    st.cost = self.cost(&ctrl);
                    st.history.push(st.cost);
                    st.z = trial;
                    st.ctrl = ctrl;
                    t = t_new;
                    history.push(t);
                    at_accepted = Some(at);
                    break 'tries;
                }
                lambda = (4.0 * lambda).min(LT_LAMBDA_MAX);
                box_m = (0.5 * box_m).max(LT_BOX_MIN_M);
                clock.remaining_s()?;
            }
            stop.settle(accepted, conclusive);
            clock.remaining_s()?;
            let (next, min_clearance, custom_violation) = self.check_line(st, clock)?;
            check = next;
            if let Some(status) = stop.after(iterations, &check) {
                return Ok(LapTimeRun {
                    status,
                    iterations,
                    history,
                    min_clearance,
                    custom_violation,
                });
            }
            if let Some(at) = at_accepted {
                let before = std::mem::replace(&mut g, self.lap_gradient(at, &st.ctrl));
                if memory > 0 {
                    if steps.len() == memory {
                        steps.remove(0);
                    }
                    let dz = st.z.iter().zip(&z_before).map(|(a, b)| a - b).collect();
                    let dg = g.g.iter().zip(&before.g).map(|(a, b)| a - b).collect();
                    steps.push((dz, dg));
                }
            }
        }
    }
}

/// What shapes a lap-time step besides the gradient: the metric's factor λ, the trust
/// region's half-width (m), and the last accepted steps with their gradients' changes.
#[derive(Clone, Copy)]
struct LapMetric<'a> {
    lambda: f64,
    box_m: f64,
    steps: &'a [(Vec<f64>, Vec<f64>)],
}

/// The quasi-Newton correction of a lap-time step's metric, as the QP's low-rank part: from
/// `B = scale · p` (the weighted-curvature metric `p` in the lap time's units, `scale` the
/// gradient's largest entry), each `(s, y)` of `steps` in turn (a step and the change of the
/// lap time's gradient over it) updates `B += r rᵀ / sᵀr − (Bs)(Bs)ᵀ / sᵀBs` with Powell's
/// damping `r = θ y + (1 − θ) Bs`, θ the largest in `(0, 1]` that keeps `sᵀr ≥ 0.2 sᵀBs` (so
/// `B` stays positive definite where the lap time is not convex). The terms come scaled by
/// `λ / scale`, the QP's units. The weighted metric alone sees only where curvature costs
/// time; the updates add what the steps showed of the rest (braking points, exits).
fn quasi_newton(
    p: &UpperCsc,
    scale: f64,
    lambda: f64,
    steps: &[(Vec<f64>, Vec<f64>)],
) -> Vec<(f64, Vec<f64>)> {
    let mut terms: Vec<(f64, Vec<f64>)> = Vec::with_capacity(2 * steps.len());
    for (s, y) in steps {
        let mut bs: Vec<f64> = p.sym_times(s).iter().map(|v| scale * v).collect();
        low_rank_times_add(&terms, s, &mut bs);
        let (sbs, sy) = (dot(s, &bs), dot(s, y));
        let theta = if sy >= 0.2 * sbs {
            1.0
        } else {
            0.8 * sbs / (sbs - sy)
        };
        let r: Vec<f64> = y
            .iter()
            .zip(&bs)
            .map(|(yi, bi)| theta * yi + (1.0 - theta) * bi)
            .collect();
        let sr = dot(s, &r);
        if sbs > 0.0 && sr > 0.0 {
            let (fr, fb) = (sr.sqrt().recip(), sbs.sqrt().recip());
            terms.push((1.0, r.iter().map(|v| v * fr).collect()));
            terms.push((-1.0, bs.iter().map(|v| v * fb).collect()));
        }
    }
    let f = (lambda / scale).sqrt();
    for (_, u) in &mut terms {
        u.iter_mut().for_each(|v| *v *= f);
    }
    terms
}

/// Whether an accepted lap-time step may end the iterations with a small decrease: the
/// iteration's first try, at full length `alpha`, lowering the lap time by at least
/// [`LT_CONCLUSIVE_RATIO`] of the model's prediction (`ratio`, actual over predicted).
fn conclusive_lap_time_step(first_try: bool, alpha: f64, ratio: f64) -> bool {
    first_try && alpha == 1.0 && ratio >= LT_CONCLUSIVE_RATIO
}

/// How the lap-time iterations ended.
struct LapTimeRun {
    status: SolverStatus,
    iterations: usize,
    /// The QSS lap time on the cost stations: the curvature line's, then each accepted
    /// iteration's, s.
    history: Vec<f64>,
    min_clearance: f64,
    custom_violation: f64,
}

/// Where the minimum-curvature loop ended: the line, its rows and cuts, and what the
/// lap-time objective continues from. The loop reads the vehicle only through the clearance,
/// so one end serves every lap-time problem with the same track, clearance and options
/// (the objective aside).
#[derive(Debug, Clone)]
pub(crate) struct CurvatureEnd {
    st: State,
    /// The clearance the loop kept, m.
    m: f64,
    iterations: usize,
    status: SolverStatus,
    min_clearance: f64,
    max_custom: f64,
    last_check: Check,
}

impl CurvatureEnd {
    /// Approximate heap size, bytes: the rows dominate.
    pub(crate) fn weight_bytes(&self) -> usize {
        let st = &self.st;
        st.rows.len() * (std::mem::size_of::<LimitRow>() + 2)
            + (st.z.len()
                + 2 * st.ctrl.len()
                + st.history.len()
                + st.qp_ms.len()
                + st.last_cut_us.len())
                * 8
            + st.near.weight_bytes()
    }
}

/// The minimum-curvature loop from the start of `setup`.
fn curvature_loop(setup: &Setup<'_>, rows: Vec<LimitRow>, clock: &Clock) -> Result<CurvatureEnd> {
    let opts = setup.opts;
    let mut st = State::start(setup, rows);
    clock.check()?;
    let mut stop = Stopping::new(opts.iterations, opts.tolerance);
    let (mut iterations, mut repairing) = (0, false);
    loop {
        iterations += 1;
        let step = setup.screened_step(&mut st, iterations, clock)?;
        stop.settle(setup.accept(&mut st, &step, repairing), true);
        clock.remaining_s()?;
        let (check, min_clearance, max_custom) = setup.check_line(&mut st, clock)?;
        repairing = check.repairing();
        if let Some(status) = stop.after(iterations, &check) {
            return Ok(CurvatureEnd {
                st,
                m: setup.m,
                iterations,
                status,
                min_clearance,
                max_custom,
                last_check: check,
            });
        }
    }
}

/// The optimized line of `input`; for the curvature objective also the loop's end (what a
/// lap-time problem on the same track, clearance and options starts from); and whether
/// `start` was used. With `start`, such an end of an earlier run, the curvature loop is not
/// run again: the lap-time loop continues from a copy of it, so the line is the one the run
/// without `start` gives. A `start` whose clearance or shape does not match this problem's
/// (another width, another track) is ignored, as is any `start` under the curvature
/// objective. With `from_base` (under the lap-time objective) neither is run: the lap-time
/// loop starts from the base line itself (an initial spline that is already a lap-time
/// line: [`crate::pipeline`]'s refinement).
pub(crate) fn optimize_line_from(
    input: Input<'_>,
    start: Option<&CurvatureEnd>,
    from_base: bool,
    clock: &Clock,
) -> Result<(OptimizedLine, Option<CurvatureEnd>, bool)> {
    let (setup, rows) = prepare(input, clock)?;
    let t_fit = clock.ms();
    clock.remaining_s()?;
    let opts = setup.opts;
    let fits = |e: &&CurvatureEnd| {
        e.m == setup.m
            && e.st.z.len() == setup.dof.n_vars()
            && e.st.ctrl.len() == setup.c0.len()
            && e.st.rows.len() >= rows.len()
    };
    let start = start.filter(|e| opts.objective == Objective::LapTime && fits(e));
    let continued = start.is_some();
    let mut end = match start {
        Some(end) => end.clone(),
        None if from_base && opts.objective == Objective::LapTime => {
            let mut st = State::start(&setup, rows);
            let (last_check, min_clearance, max_custom) = setup.check_line(&mut st, clock)?;
            CurvatureEnd {
                st,
                m: setup.m,
                iterations: 0,
                status: SolverStatus::Converged,
                min_clearance,
                max_custom,
                last_check,
            }
        }
        None => curvature_loop(&setup, rows, clock)?,
    };
    let mut lap_time_history = Vec::new();
    if opts.objective == Objective::LapTime {
        let run = setup.lap_time_loop(&mut end.st, end.last_check, LT_QN_MEMORY, clock)?;
        end.iterations += run.iterations;
        end.status = run.status;
        end.min_clearance = run.min_clearance;
        end.max_custom = run.custom_violation;
        lap_time_history = run.history;
    }
    let st = &end.st;
    // a section run checked only the spans it can move; the report covers the whole line
    let (min_clearance, near_edges, max_custom) = if setup.live.is_some() {
        let spline = Spline::new(setup.knots.clone(), st.ctrl.clone());
        let check = dense_check(&spline, &setup.geo, setup.m, Hints::Parameter, clock)?;
        let (custom, _) = custom_check(&spline, &setup.overrides, &setup.geo, None, clock)?;
        (check.min_clearance_m, check.near, custom)
    } else {
        (end.min_clearance, st.near.clone(), end.max_custom)
    };
    let t_qp = clock.ms();
    let line = OptimizedLine {
        spline: Spline::new(setup.knots.clone(), st.ctrl.clone()),
        report: SolverReport {
            status: end.status,
            qp_count: st.qp_count,
            qp_fallbacks: st.qp_fallbacks,
            iterations: end.iterations,
            variables: setup.dof.n_vars(),
            constraints: st.last_rows,
            candidate_constraints: st.rows.len(),
            objective: opts.objective,
            objective_history: st.history.clone(),
            lap_time_history_s: lap_time_history,
            qp_solve_ms: st.qp_ms.clone(),
            reused: Vec::new(),
            lap_time_starts: Vec::new(),
            lap_time_starts_left_out: Vec::new(),
            lap_time_refine: None,
            lap_time_refine_left_out: None,
        },
        min_clearance_m: min_clearance,
        near_edges,
        max_custom_limit_violation_m: (!opts.limits.is_empty()).then_some(max_custom),
        fit_ms: t_fit,
        qp_ms: t_qp - t_fit,
        reference: setup.refl.spline,
        reference_arc: setup.refl.arc,
        geometry: setup.geo,
    };
    // the curvature loop's end is kept (moved, not copied) for lap-time problems to start from
    let kept = (opts.objective == Objective::Curvature).then_some(end);
    Ok((line, kept, continued))
}

/// The accuracy of an iteration's QPs: the first iteration's step is only a start (it
/// stops with violations left), so a coarse solve is enough.
fn accuracy(first: bool) -> Accuracy {
    if first {
        Accuracy::Coarse
    } else {
        Accuracy::Full
    }
}

/// The earlier cuts (`cuts`, of kinds `custom_cut`) that a new `cut` of kind `custom`
/// duplicates: cuts of its kind on its side within `dup_u` of parameter. Only cuts: the rows
/// of the stations are linearized at the base line, and a cut at the current line is what
/// holds it where they do not. Only its kind: an edge's row does not hold a narrower custom
/// range, nor a custom range's row an edge's clearance.
fn duplicated<'r>(
    cuts: &'r [LimitRow],
    custom_cut: &'r [bool],
    cut: &'r LimitRow,
    custom: bool,
    dup_u: f64,
) -> impl Iterator<Item = usize> + 'r {
    cuts.iter()
        .zip(custom_cut)
        .enumerate()
        .filter(move |&(_, (r, &kind))| {
            kind == custom && r.left == cut.left && (r.u - cut.u).abs() < dup_u
        })
        .map(|(k, _)| k)
}

/// The screening rule: every inactive row that `violated(i)` says a trial step violates
/// joins the QP, with the station rows on the same edge within [`SCREEN_NEIGHBOURS`]
/// stations of it (station rows come first, left and right alternating, so a row's
/// same-edge neighbours are two indices apart). Rows are visited in order, and `violated` is
/// asked only of rows still inactive. Returns how many rows joined.
fn activate_violated(
    active: &mut [bool],
    n_station_rows: usize,
    mut violated: impl FnMut(usize) -> bool,
) -> usize {
    let mut added = 0;
    for i in 0..active.len() {
        if active[i] || !violated(i) {
            continue;
        }
        let lo = if i >= 2 * SCREEN_NEIGHBOURS {
            i - 2 * SCREEN_NEIGHBOURS
        } else {
            i % 2
        };
        for k in (lo..=i + 2 * SCREEN_NEIGHBOURS).step_by(2) {
            if k < n_station_rows && !active[k] {
                active[k] = true;
                added += 1;
            }
        }
        if !active[i] {
            active[i] = true;
            added += 1;
        }
    }
    added
}

/// The step lengths [`backtrack`] tries, longest first.
const STEP_LENGTHS: [f64; 4] = [1.0, 0.5, 0.25, 0.125];

/// Acceptance on the true objective: the first trial point `z + α·step` (α in
/// [`STEP_LENGTHS`]) whose cost, from `cost_of`, is finite and below `cost`, or while
/// `repairing` below `cost · (1 + REPAIR_COST_SLACK)`; returns it with its cost and what else
/// `cost_of` computed, or `None` when no step length is admissible.
fn backtrack<T>(
    z: &[f64],
    step: &[f64],
    cost: f64,
    repairing: bool,
    mut cost_of: impl FnMut(&[f64]) -> (f64, T),
) -> Option<(Vec<f64>, f64, T)> {
    for alpha in STEP_LENGTHS {
        let trial: Vec<f64> = z.iter().zip(step).map(|(a, b)| a + alpha * b).collect();
        let (trial_cost, extra) = cost_of(&trial);
        let admissible = trial_cost.is_finite()
            && (trial_cost < cost || (repairing && trial_cost < cost * (1.0 + REPAIR_COST_SLACK)));
        if admissible {
            return Some((trial, trial_cost, extra));
        }
    }
    None
}

/// The first QP [`optimize_line`] solves on `input` (the first screening round of the first
/// iteration, built by the same code) and the accuracy it is solved to: what the benchmark
/// of one QP measures.
pub(crate) fn first_qp(input: Input<'_>, clock: &Clock) -> Result<(Qp, Accuracy)> {
    let (setup, rows) = prepare(input, clock)?;
    let mut st = State::start(&setup, rows);
    let lin = setup.linearize(&st, clock)?;
    let values = setup.row_values(&st);
    setup.screen(&mut st, &values, true);
    let objective = setup.objective(&lin, true);
    Ok((setup.qp(&objective, &st, &values, None).0, accuracy(true)))
}

/// The outcome of a QP that neither solver finished (its status `failed`) from `out`, its solve with
/// every step within `bound` (the rows after the first `rows` are the bound's): solved
/// inside the bound, it is the problem's solution (a convex QP's optimum inside the box is
/// the optimum without it); solved only at the bound, it is still a failure; infeasible
/// there, the problem's rows are infeasible ([`STEP_BOUND_WIDTHS`]). The status names both
/// solves.
fn within_bound(failed: &str, mut out: QpOutcome, rows: usize, bound: f64) -> QpOutcome {
    // the bound's rows are not the problem's: their duals go
    out.z.truncate(rows);
    let at_bound = out.x.iter().any(|x| x.abs() > 0.999 * bound);
    out.raw_status = match out.status {
        QpStatus::Solved if !at_bound => return out,
        QpStatus::Solved => {
            out.status = QpStatus::Failed;
            format!("{failed}, and with every step within {bound:.0} m a solution at that bound")
        }
        QpStatus::Infeasible | QpStatus::Failed | QpStatus::TimeLimit => format!(
            "{failed}, and {} with every step within {bound:.0} m",
            out.raw_status
        ),
    };
    out
}

/// Whether a row involves any control point that may move.
fn touches_free(row: &LimitRow, knots: &Knots, dof: &Dof) -> bool {
    (0..4).any(|k| dof.is_free(knots.ctrl_index(row.span, k)))
}

/// How near a section's end a custom check's sample counts as on it: above the rounding of
/// a station's place through the arc length and back.
const SAMPLE_TOL_M: f64 = 1e-6;

/// A custom lateral range over a section: its rows, and where the dense check samples it.
struct Override {
    rows: Vec<LimitRow>,
    /// The section's samples every 0.5 m of parameter that no earlier limit covers, in runs
    /// of consecutive samples, each with the narrowest range there.
    runs: Vec<Vec<(f64, LimitOverride)>>,
}

/// At station `s`, which limit `k` covers: `None` where an earlier one covers it too (the
/// station is that one's), else `limits[k]`'s range narrowed by every later one that covers
/// it (where they overlap, the car must keep within each). A section covers `s` within
/// `tol_m` of its ends.
fn narrowest(limits: &[LimitOverride], k: usize, s: f64, tol_m: f64) -> Option<LimitOverride> {
    let covered_before = limits[..k].iter().any(|l| covers(l, s, tol_m));
    (!covered_before).then(|| narrowed(limits, k, s, tol_m))
}

/// Whether `l`'s section covers station `s` within `tol_m` of its ends.
fn covers(l: &LimitOverride, s: f64, tol_m: f64) -> bool {
    let sec = l.section();
    [s, s - tol_m, s + tol_m].iter().any(|&x| sec.contains(x))
}

/// `limits[k]`'s range narrowed by every later limit that covers `s` (within `tol_m`).
fn narrowed(limits: &[LimitOverride], k: usize, s: f64, tol_m: f64) -> LimitOverride {
    limits[k + 1..]
        .iter()
        .filter(|l| covers(l, s, tol_m))
        .fold(limits[k], |a, b| LimitOverride {
            left_m: a.left_m.min(b.left_m),
            right_m: a.right_m.max(b.right_m),
            ..a
        })
}

/// Rows `right_m ≤ ν_c · (T(u) − p_c) ≤ left_m` with `p_c`, `ν_c` the nearest centre-line point
/// and its segment's left normal, at `u` on `spline`.
fn offset_rows(
    spline: &Spline,
    geo: &TrackGeometry,
    u: f64,
    q: [f64; 2],
    l: &LimitOverride,
) -> [LimitRow; 2] {
    let c = geo.centre.nearest(q, geo.hint(u), geo.window);
    let (a, b) = (
        geo.centre.pts[c.seg],
        geo.centre.pts[(c.seg + 1) % geo.centre.pts.len()],
    );
    let d = [b[0] - a[0], b[1] - a[1]];
    let len = d[0].hypot(d[1]);
    let nu = [-d[1] / len, d[0] / len];
    let base = nu[0] * c.point[0] + nu[1] * c.point[1];
    let (span, bs) = spline.knots.basis(u);
    [
        LimitRow {
            u,
            span,
            b0: bs[0],
            g: [-nu[0], -nu[1]],
            bound: -(l.left_m + base),
            left: true,
        },
        LimitRow {
            u,
            span,
            b0: bs[0],
            g: nu,
            bound: l.right_m + base,
            left: false,
        },
    ]
}

/// The custom limits' rows at every cost station of their sections (each range checked
/// against the base line's length and the track's edges with the problem), and their dense
/// check's samples. A station or sample that several sections cover is the first's, with the
/// narrowest range there: overlapping limits add no rows and no samples, so their count does
/// not multiply the QP's or the checks' work.
fn custom_rows(
    refl: &reference::Reference,
    limits: &[LimitOverride],
    geo: &TrackGeometry,
    clock: &Clock,
) -> Result<Vec<Override>> {
    let mut overrides: Vec<Override> = limits
        .iter()
        .map(|_| Override {
            rows: Vec::new(),
            runs: Vec::new(),
        })
        .collect();
    for (i, st) in refl.stations.iter().enumerate() {
        clock.check_every(i)?;
        let s = refl.arc.s_at(st.u);
        let Some(first) = limits.iter().position(|l| covers(l, s, 0.0)) else {
            continue;
        };
        let range = narrowed(limits, first, s, 0.0);
        let q = refl.spline.eval_basis(st.span, &st.b).p;
        let rows = offset_rows(&refl.spline, geo, st.u, q, &range);
        overrides[first].rows.extend(rows);
    }
    let knots = &refl.spline.knots;
    for (k, (l, o)) in limits.iter().zip(&mut overrides).enumerate() {
        let (ua, ub) = refl.u_range(&l.section());
        let n = ((ub - ua) / 0.5).ceil().max(1.0) as usize;
        let mut run = Vec::new();
        for i in 0..=n {
            clock.check_every(i)?;
            let u = ua + (ub - ua) * i as f64 / n as f64;
            // the sample is on `l`'s section by construction, whatever the rounding of `s`;
            // where an earlier section ends at the same station, the rounding must not
            // give the sample to both
            match narrowest(limits, k, refl.arc.s_at(knots.wrap(u)), SAMPLE_TOL_M) {
                Some(range) => run.push((u, range)),
                None if !run.is_empty() => o.runs.push(std::mem::take(&mut run)),
                None => {}
            }
        }
        if !run.is_empty() {
            o.runs.push(run);
        }
    }
    Ok(overrides)
}

/// The largest excursion of `spline` beyond the custom ranges, sampled every 0.5 m of
/// parameter over each section, and cut rows at the local maxima of excursion above −1 cm.
/// With `live` (a section run's movable knot spans), only samples on live spans count: the
/// fixed rest of the line is what it is, and no step can repair it (the report measures it
/// with `live` absent).
fn custom_check(
    spline: &Spline,
    overrides: &[Override],
    geo: &TrackGeometry,
    live: Option<&[bool]>,
    clock: &Clock,
) -> Result<(f64, Vec<LimitRow>)> {
    let dead = |u: f64| !on_live_span(live, &spline.knots, u);
    let mut worst = 0.0f64;
    let mut cuts = Vec::new();
    for run in overrides.iter().flat_map(|o| &o.runs) {
        let samples = run
            .iter()
            .enumerate()
            .map(|(i, &(u, range))| {
                clock.check_every(i)?;
                let q = spline.eval(u).p;
                let v = if dead(u) {
                    f64::NEG_INFINITY
                } else {
                    let off = geo.offset(q, geo.hint(u)).0;
                    (off - range.left_m).max(range.right_m - off)
                };
                Ok((u, q, v, range))
            })
            .collect::<Result<Vec<(f64, [f64; 2], f64, LimitOverride)>>>()?;
        for j in 0..samples.len() {
            let v = samples[j].2;
            worst = worst.max(v);
            let lo = j == 0 || samples[j - 1].2 <= v;
            let hi = j + 1 == samples.len() || samples[j + 1].2 < v;
            if lo && hi && v > -0.01 {
                let (u, q, _, range) = samples[j];
                let u = spline.knots.wrap(u);
                cuts.extend(offset_rows(spline, geo, u, q, &range));
            }
        }
    }
    Ok((worst, cuts))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::options::Options;
    use crate::track::Track;

    /// A tridiagonal positive definite metric on `n` variables, as an upper triangle.
    fn tridiagonal(n: usize) -> UpperCsc {
        let (mut colptr, mut rowval, mut nzval) = (vec![0], Vec::new(), Vec::new());
        for c in 0..n {
            if c > 0 {
                rowval.push(c - 1);
                nzval.push(-0.5);
            }
            rowval.push(c);
            nzval.push(2.0);
            colptr.push(rowval.len());
        }
        UpperCsc {
            colptr,
            rowval,
            nzval,
        }
    }

    /// `B x` for the corrected metric: `scale · p` plus the terms (returned at λ = scale,
    /// so unscaled).
    fn corrected_times(p: &UpperCsc, scale: f64, terms: &[(f64, Vec<f64>)], x: &[f64]) -> Vec<f64> {
        let mut y: Vec<f64> = p.sym_times(x).iter().map(|v| scale * v).collect();
        low_rank_times_add(terms, x, &mut y);
        y
    }

    /// A QP outcome of `status` at `x`, with one dual per row of `z`.
    fn outcome(status: QpStatus, raw: &str, x: Vec<f64>, z: Vec<f64>) -> QpOutcome {
        QpOutcome {
            status,
            raw_status: raw.to_string(),
            x,
            iterations: 10,
            z,
            method: QpMethod::Clarabel,
        }
    }

    #[test]
    fn a_failed_qp_solved_inside_the_step_bound_is_the_problems_solution() {
        // two rows of the problem, then four of the bound
        let out = outcome(
            QpStatus::Solved,
            "Solved",
            vec![3.0, -40.0],
            vec![0.5, 0.0, 0.0, 0.0, 0.0, 0.0],
        );
        let got = within_bound("InsufficientProgress", out, 2, 50.0);
        assert_eq!(got.status, QpStatus::Solved);
        assert_eq!(got.x, vec![3.0, -40.0]);
        assert_eq!(got.z, vec![0.5, 0.0], "the bound's duals are dropped");
    }

    #[test]
    fn a_failed_qp_solved_only_at_the_step_bound_stays_a_failure_naming_both_solves() {
        let out = outcome(QpStatus::Solved, "Solved", vec![3.0, -50.0], vec![0.5; 6]);
        let got = within_bound("InsufficientProgress", out, 2, 50.0);
        assert_eq!(got.status, QpStatus::Failed);
        assert_eq!(
            got.raw_status,
            "InsufficientProgress, and with every step within 50 m a solution at that bound"
        );
    }

    #[test]
    fn a_failed_qp_infeasible_within_the_step_bound_is_infeasible_naming_both_solves() {
        let out = outcome(
            QpStatus::Infeasible,
            "PrimalInfeasible",
            vec![0.0; 2],
            vec![0.0; 6],
        );
        let got = within_bound("InsufficientProgress", out, 2, 184.0);
        assert_eq!(got.status, QpStatus::Infeasible);
        assert_eq!(
            got.raw_status,
            "InsufficientProgress, and PrimalInfeasible with every step within 184 m"
        );
    }

    #[test]
    fn the_quasi_newton_metric_maps_the_last_step_to_its_gradient_change() {
        let (n, scale) = (6, 2.5);
        let p = tridiagonal(n);
        let steps: Vec<(Vec<f64>, Vec<f64>)> = (0..3)
            .map(|k| {
                let s: Vec<f64> = (0..n).map(|i| ((i * 7 + k * 3) % 5) as f64 - 1.5).collect();
                // a gradient change of positive curvature, unlike the metric's
                let y: Vec<f64> = s
                    .iter()
                    .enumerate()
                    .map(|(i, v)| (4.0 + i as f64) * v + 0.3 * k as f64)
                    .collect();
                (s, y)
            })
            .collect();
        let terms = quasi_newton(&p, scale, scale, &steps);
        assert_eq!(terms.len(), 6);
        let (s, y) = steps.last().unwrap();
        let bs = corrected_times(&p, scale, &terms, s);
        for (a, b) in bs.iter().zip(y) {
            assert!(
                (a - b).abs() < 1e-9 * (1.0 + b.abs()),
                "B s = {bs:?}, y = {y:?}"
            );
        }
        // and the terms come in the QP's units, λ / scale of these
        let half = quasi_newton(&p, scale, 0.5 * scale, &steps);
        let ratio = dot(&half[0].1, &half[0].1) / dot(&terms[0].1, &terms[0].1);
        assert!((ratio - 0.5).abs() < 1e-12);
    }

    #[test]
    fn a_step_of_negative_curvature_leaves_the_quasi_newton_metric_positive_definite() {
        let (n, scale) = (5, 1.0);
        let p = tridiagonal(n);
        let s: Vec<f64> = vec![1.0, -0.5, 0.25, 0.0, 0.75];
        // the lap time's gradient fell along the step: sᵀy < 0
        let y: Vec<f64> = s.iter().map(|v| -0.8 * v).collect();
        let terms = quasi_newton(&p, scale, scale, &[(s.clone(), y)]);
        assert_eq!(terms.len(), 2);
        // Powell's damping keeps sᵀBs at a fifth of the metric's own (an undamped update
        // would give sᵀy < 0)
        let sbs = dot(&s, &corrected_times(&p, scale, &terms, &s));
        let own = dot(&s, &p.sym_times(&s));
        assert!((sbs - 0.2 * own).abs() < 1e-12 * own, "{sbs} vs {own}");
        for k in 0..40 {
            let x: Vec<f64> = (0..n)
                .map(|i| ((i * 13 + k * 7) % 11) as f64 - 5.0)
                .collect();
            if dot(&x, &x) > 0.0 {
                assert!(dot(&x, &corrected_times(&p, scale, &terms, &x)) > 0.0);
            }
        }
    }

    /// A dense check's finding: outside by `excess_m` (with `holding` rows holding it), or
    /// clean.
    fn outside(excess_m: f64, holding: usize) -> Check {
        Check {
            violated: true,
            holding,
            excess_m,
            fresh: false,
        }
    }

    fn clean() -> Check {
        Check {
            violated: false,
            holding: 0,
            excess_m: -0.5,
            fresh: false,
        }
    }

    /// Runs the stopping rule over `iterations`, each the acceptance's relative decrease (or
    /// `None`) and the check; returns the outcome and the iteration it came at.
    fn run(cap: usize, iterations: &[(Option<f64>, Check)]) -> Option<(usize, SolverStatus)> {
        let mut stop = Stopping::new(cap, 1e-4);
        for (k, (accepted, check)) in iterations.iter().enumerate() {
            stop.settle(*accepted, true);
            if let Some(status) = stop.after(k + 1, check) {
                return Some((k + 1, status));
            }
        }
        None
    }

    #[test]
    fn a_small_decrease_from_an_inconclusive_step_does_not_settle_the_objective() {
        let mut stop = Stopping::new(30, 1e-5);
        stop.settle(Some(0.01), true);
        stop.settle(Some(5e-6), false);
        assert_eq!(
            stop.after(2, &clean()),
            None,
            "a shortened step settles nothing"
        );
        stop.settle(Some(5e-6), true);
        assert_eq!(stop.after(3, &clean()), Some(SolverStatus::Converged));
    }

    #[test]
    fn only_a_first_full_and_well_predicted_lap_time_step_is_conclusive() {
        assert!(conclusive_lap_time_step(true, 1.0, 0.9));
        assert!(conclusive_lap_time_step(true, 1.0, LT_CONCLUSIVE_RATIO));
        assert!(
            !conclusive_lap_time_step(false, 1.0, 0.9),
            "after a rejected try"
        );
        assert!(
            !conclusive_lap_time_step(true, 0.5, 0.9),
            "a shortened step"
        );
        assert!(
            !conclusive_lap_time_step(true, 1.0, 0.1),
            "a poorly predicted step"
        );
    }

    #[test]
    fn a_small_decrease_with_a_clean_check_is_converged() {
        assert_eq!(
            run(6, &[(Some(0.5), clean()), (Some(5e-5), clean())]),
            Some((2, SolverStatus::Converged))
        );
        // a small increase (a repair step's) settles it too: the change is what counts
        assert_eq!(
            run(6, &[(Some(-5e-5), clean())]),
            Some((1, SolverStatus::Converged))
        );
        // a large decrease does not, however clean the check
        assert_eq!(run(6, &[(Some(0.5), clean()), (Some(1e-3), clean())]), None);
    }

    #[test]
    fn no_admissible_step_with_a_clean_check_is_no_descent() {
        assert_eq!(
            run(6, &[(Some(0.5), clean()), (None, clean())]),
            Some((2, SolverStatus::NoDescent))
        );
    }

    #[test]
    fn a_settled_line_whose_repairs_stop_shrinking_the_excursion_is_a_stalled_repair() {
        // settled with a fresh excursion: repaired, not stalled (nothing to compare with)
        assert_eq!(run(6, &[(Some(1e-5), outside(0.020, 3))]), None);
        // each repair step must bring the excursion below ¾ of the previous one
        let shrinking = [
            (Some(1e-5), outside(0.020, 3)),
            (Some(-0.01), outside(0.0149, 2)),
        ];
        assert_eq!(run(6, &shrinking), None);
        let stalling = [
            (Some(1e-5), outside(0.020, 3)),
            (Some(-0.01), outside(0.0149, 2)),
            (Some(-0.01), outside(0.0112, 2)),
        ];
        assert_eq!(
            run(6, &stalling),
            Some((3, SolverStatus::StalledRepair { excess_m: 0.0112 }))
        );
        // a clean check in between makes the next excursion fresh again
        let fresh = [
            (Some(0.5), outside(0.020, 3)),
            (Some(0.1), clean()),
            (Some(1e-5), outside(0.030, 3)),
        ];
        assert_eq!(run(6, &fresh), None);
        // an unsettled line is not stalled, however its excursion goes
        let unsettled = [
            (Some(0.5), outside(0.020, 3)),
            (Some(0.1), outside(0.030, 3)),
        ];
        assert_eq!(run(6, &unsettled), None);
    }

    #[test]
    fn a_repair_that_finds_the_line_outside_at_a_fresh_place_is_not_a_stall() {
        // the third excursion is larger than ¾ of the second, but at a place no cut has
        // held yet: repaired (measured: Yas Marina with a ±2 m range stalled 1.8 cm out)
        let elsewhere = [
            (Some(1e-5), outside(0.020, 3)),
            (Some(-0.01), outside(0.0149, 2)),
            (
                Some(-0.01),
                Check {
                    fresh: true,
                    ..outside(0.0176, 1)
                },
            ),
        ];
        assert_eq!(run(6, &elsewhere), None);
        // and the excursion after it is compared with the fresh one
        let then_stalling = [
            elsewhere[0],
            elsewhere[1],
            elsewhere[2],
            (Some(-0.01), outside(0.0150, 1)),
        ];
        assert_eq!(
            run(6, &then_stalling),
            Some((4, SolverStatus::StalledRepair { excess_m: 0.0150 }))
        );
    }

    #[test]
    fn the_cap_ends_an_unsettled_loop_inside_with_max_iterations() {
        let falling = [(Some(0.5), clean()), (Some(0.1), clean())];
        assert_eq!(run(2, &falling), Some((2, SolverStatus::MaxIterations)));
        // a repair under way (outside, new cuts) may go on for REPAIR_ITERATIONS more, and
        // ends inside
        let mut repaired = vec![(Some(0.1), outside(0.05, 2)); REPAIR_ITERATIONS];
        repaired.push((Some(0.1), clean()));
        assert_eq!(
            run(1, &repaired),
            Some((1 + REPAIR_ITERATIONS, SolverStatus::MaxIterations))
        );
    }

    /// An unsettled line the cap leaves outside is `repair_unfinished` with its excursion,
    /// not `max_iterations`, which a client may take for a line within the limits (a
    /// lap-time line on Sepang once ended so 18.5 cm outside).
    #[test]
    fn the_cap_ends_an_unsettled_loop_outside_with_repair_unfinished() {
        let repairing = vec![(Some(0.1), outside(0.05, 2)); 1 + REPAIR_ITERATIONS];
        assert_eq!(
            run(1, &repairing),
            Some((
                1 + REPAIR_ITERATIONS,
                SolverStatus::RepairUnfinished { excess_m: 0.05 }
            ))
        );
        // outside with nothing new to add: no repair, the cap holds
        assert_eq!(
            run(1, &[(Some(0.1), outside(0.05, 0))]),
            Some((1, SolverStatus::RepairUnfinished { excess_m: 0.05 }))
        );
    }

    #[test]
    fn the_cap_ends_a_settled_repair_that_still_shrinks_with_repair_unfinished() {
        let mut shrinking = vec![(Some(1e-5), outside(0.08, 3))];
        let mut e = 0.08;
        for _ in 0..REPAIR_ITERATIONS {
            e *= 0.5;
            shrinking.push((Some(-0.01), outside(e, 2)));
        }
        assert_eq!(
            run(1, &shrinking),
            Some((
                1 + REPAIR_ITERATIONS,
                SolverStatus::RepairUnfinished { excess_m: e }
            ))
        );
        // settled and outside with no new cut at the cap: the repair cannot go on
        assert_eq!(
            run(2, &[(Some(0.5), clean()), (None, outside(0.05, 0))]),
            Some((2, SolverStatus::RepairUnfinished { excess_m: 0.05 }))
        );
    }

    /// Station rows of `stations` stations (left, right alternating), then `cuts` more.
    fn screening(stations: usize, cuts: usize, violated: &[usize]) -> (Vec<bool>, usize) {
        let mut active = vec![false; 2 * stations + cuts];
        let added = activate_violated(&mut active, 2 * stations, |i| violated.contains(&i));
        (active, added)
    }

    fn on(active: &[bool]) -> Vec<usize> {
        (0..active.len()).filter(|&i| active[i]).collect()
    }

    #[test]
    fn a_violated_row_joins_with_three_station_rows_each_side_on_its_edge() {
        // station 10's left row is 20: its left neighbours are 14, 16, 18 and 22, 24, 26
        let (active, added) = screening(20, 0, &[20]);
        assert_eq!(on(&active), vec![14, 16, 18, 20, 22, 24, 26]);
        assert_eq!(added, 7);
        // a right row takes right rows
        let (active, _) = screening(20, 0, &[21]);
        assert_eq!(on(&active), vec![15, 17, 19, 21, 23, 25, 27]);
        // at the start of the list, only the neighbours that exist
        let (active, _) = screening(20, 0, &[2]);
        assert_eq!(on(&active), vec![0, 2, 4, 6, 8]);
        let (active, _) = screening(20, 0, &[39]);
        assert_eq!(on(&active), vec![33, 35, 37, 39]);
        // a violated cut joins itself (its neighbours by index are station rows, not cuts)
        let (active, _) = screening(20, 4, &[42]);
        assert!(active[42] && !active[41] && !active[43]);
    }

    #[test]
    fn screening_counts_only_rows_that_join_and_asks_only_about_inactive_ones() {
        let mut active = vec![false; 40];
        active[16] = true;
        let mut asked = Vec::new();
        let added = activate_violated(&mut active, 40, |i| {
            asked.push(i);
            i == 20
        });
        assert_eq!(added, 6, "row 16 was active already");
        assert!(!asked.contains(&16));
        assert!(
            !asked.contains(&22),
            "row 22 joined as a neighbour before its turn"
        );
        // nothing violated: nothing joins
        let (active, added) = screening(20, 2, &[]);
        assert_eq!((on(&active), added), (vec![], 0));
    }

    /// `(z − 1)²` in one variable.
    fn bowl(z: &[f64]) -> (f64, ()) {
        ((z[0] - 1.0).powi(2), ())
    }

    #[test]
    fn a_step_that_raises_the_true_objective_is_shrunk_until_it_lowers_it() {
        // from z = 0 (cost 1), a step of 4 lands at cost 9, 2 at cost 1 (not lower), 1 at 0
        let (z, cost, ()) = backtrack(&[0.0], &[4.0], 1.0, false, bowl).unwrap();
        assert_eq!((z, cost), (vec![1.0], 0.0));
        // a step that lowers it is taken whole
        let (z, _, ()) = backtrack(&[0.0], &[1.5], 1.0, false, bowl).unwrap();
        assert_eq!(z, vec![1.5]);
        // uphill at every length: refused
        assert!(backtrack(&[0.0], &[-1.0], 1.0, false, bowl).is_none());
        // so is a step whose every length only keeps the cost (strict decrease)
        assert!(backtrack(&[0.0], &[16.0], 1.0, false, |z| (1.0 + 0.0 * z[0], ())).is_none());
        // a non-finite cost is never admissible
        assert!(backtrack(&[0.0], &[1.0], 1.0, true, |_| (f64::NAN, ())).is_none());
    }

    #[test]
    fn while_repairing_a_step_may_raise_the_true_objective_by_less_than_five_per_cent() {
        let raise = |f: f64| move |_: &[f64]| (f, ());
        assert!(backtrack(&[0.0], &[1.0], 1.0, true, raise(1.04)).is_some());
        assert!(backtrack(&[0.0], &[1.0], 1.0, false, raise(1.04)).is_none());
        assert!(backtrack(&[0.0], &[1.0], 1.0, true, raise(1.06)).is_none());
    }

    /// The loop's setup on the demo circuit, with the default options.
    fn demo_setup(options: &Options) -> (Setup<'_>, Vec<LimitRow>) {
        let track: Track = crate::demo::demo_track();
        let clock = Clock::new(None);
        let input = Input {
            options: options.params(),
            base: reference::build(&track, options, &clock).unwrap(),
            geometry: TrackGeometry::new(&track, &clock).unwrap(),
            clearance_m: crate::vehicle::Vehicle::default().clearance_m(),
            length_scale: track.length_scale(),
            step_m: options.step_m(&track),
            vehicle: Box::leak(Box::default()),
            ends: Ends::Closed,
        };
        prepare(input, &clock).unwrap()
    }

    /// The demo's base line and edges, for the custom limits' rows.
    fn demo_base() -> (reference::Reference, TrackGeometry) {
        let track: Track = crate::demo::demo_track();
        let clock = Clock::new(None);
        let base = reference::build(&track, &Options::default(), &clock).unwrap();
        (base, TrackGeometry::new(&track, &clock).unwrap())
    }

    fn limit(s_start_m: f64, s_end_m: f64, left_m: f64, right_m: f64) -> LimitOverride {
        LimitOverride {
            s_start_m,
            s_end_m,
            left_m,
            right_m,
        }
    }

    /// Options with a custom range on the demo that its centre line is 2 m right of, all lap.
    fn left_of_the_line() -> Options {
        Options::new(OptionsParams {
            limits: vec![limit(0.0, 3899.0, 3.0, 2.0)],
            ..Default::default()
        })
        .unwrap()
    }

    #[test]
    fn a_check_whose_cuts_duplicate_violated_cuts_counts_those_as_holding_the_line() {
        let options = left_of_the_line();
        let (setup, rows) = demo_setup(&options);
        let (clock, mut st) = (Clock::new(None), State::start(&setup, rows));
        let (first, ..) = setup.check_line(&mut st, &clock).unwrap();
        let added = st.rows.len() - setup.n_fixed_rows;
        assert!(first.violated && first.holding == added && added > 0);
        // the line has not moved (as after a step shortened to nothing): every cut is a
        // duplicate of one the line still violates, and the next step is still a repair
        let (again, ..) = setup.check_line(&mut st, &clock).unwrap();
        assert_eq!(
            st.rows.len() - setup.n_fixed_rows,
            added,
            "no cut added twice"
        );
        assert!(again.violated && again.repairing(), "{again:?}");
    }

    /// An earlier cut near a place where the line leaves the limits, but one the line keeps
    /// (linearized at another line, at its own parameter), is replaced by the cut at the
    /// line's place: the stale cut let a repair stall at 1.1–1.2 cm outside (Austin and
    /// Budapest with the defaults, Monza at 200 control points).
    #[test]
    fn a_stale_cut_where_the_line_is_outside_is_replaced_by_the_new_cut() {
        let options = left_of_the_line();
        let (setup, rows) = demo_setup(&options);
        let (clock, mut st) = (Clock::new(None), State::start(&setup, rows));
        setup.check_line(&mut st, &clock).unwrap();
        let fresh: Vec<LimitRow> = st.rows[setup.n_fixed_rows..].to_vec();
        assert!(!fresh.is_empty());
        // make every cut stale: half the duplicate distance away, and kept by the line
        for r in &mut st.rows[setup.n_fixed_rows..] {
            r.u += 0.5 * setup.dup_u;
            r.bound -= 10.0;
        }
        let stale: Vec<LimitRow> = st.rows[setup.n_fixed_rows..].to_vec();
        let (again, ..) = setup.check_line(&mut st, &clock).unwrap();
        let cuts = &st.rows[setup.n_fixed_rows..];
        assert_eq!(cuts.len(), fresh.len(), "one row for one");
        let mut replaced = 0;
        for ((have, want), old) in cuts.iter().zip(&fresh).zip(&stale) {
            let outside = row_value(want, &setup.knots, &st.ctrl) - want.bound < -LIMIT_TOLERANCE_M;
            // where the line is inside (the range's other side), the earlier cut stays
            let expected = if outside { want } else { old };
            assert_eq!(
                (have.u, have.bound),
                (expected.u, expected.bound),
                "{outside}"
            );
            replaced += usize::from(outside);
        }
        assert!(replaced > 0);
        assert!(again.violated && again.repairing(), "{again:?}");
        assert_eq!(again.holding, replaced);
    }

    /// A cut is at a fresh place when it lies farther than `fresh_u` from every cut of the
    /// check before, however near older cuts are: those held the line where the repair
    /// worked, and an excursion beside them is a new one, not a stall.
    #[test]
    fn a_cut_far_from_the_last_checks_cuts_is_fresh_even_beside_older_cuts() {
        let options = left_of_the_line();
        let (setup, rows) = demo_setup(&options);
        let clock = Clock::new(None);
        // with the earlier cuts moved a quarter of `fresh_u` off (no duplicates, but near),
        // whether the next check is fresh when the last check made them (`last`) or none
        let fresh_after = |last: bool| {
            let mut st = State::start(&setup, rows.clone());
            setup.check_line(&mut st, &clock).unwrap();
            assert!(st.rows.len() > setup.n_fixed_rows, "no cuts");
            for r in &mut st.rows[setup.n_fixed_rows..] {
                r.u += 0.25 * setup.fresh_u;
            }
            st.last_cut_us = if last {
                st.rows[setup.n_fixed_rows..].iter().map(|r| r.u).collect()
            } else {
                Vec::new()
            };
            let (check, ..) = setup.check_line(&mut st, &clock).unwrap();
            check.fresh
        };
        assert!(
            !fresh_after(true),
            "the last check cut beside them: no fresh place"
        );
        assert!(
            fresh_after(false),
            "the last check cut nowhere: a fresh place, older cuts beside it or not"
        );
    }

    #[test]
    fn a_cut_duplicates_only_an_earlier_cut_of_its_kind_on_its_side_nearby() {
        let row = |u: f64, left: bool| LimitRow {
            u,
            span: 3,
            b0: [0.0; 4],
            g: [0.0, 1.0],
            bound: 0.0,
            left,
        };
        // an edge cut and a custom cut on the left at 10 m, a custom cut on the right at 20 m
        let cuts = [row(10.0, true), row(10.0, true), row(20.0, false)];
        let kinds = [false, true, true];
        let dups = |cut: LimitRow, custom: bool| -> Vec<usize> {
            duplicated(&cuts, &kinds, &cut, custom, 0.2).collect()
        };
        assert_eq!(
            dups(row(10.1, true), true),
            vec![1],
            "custom: the custom cut only"
        );
        assert_eq!(
            dups(row(10.1, true), false),
            vec![0],
            "edge: the edge cut only"
        );
        assert_eq!(
            dups(row(10.3, true), true),
            Vec::<usize>::new(),
            "beyond dup_u"
        );
        assert_eq!(
            dups(row(10.0, false), true),
            Vec::<usize>::new(),
            "the other side"
        );
        assert_eq!(dups(row(19.9, false), true), vec![2]);
        assert_eq!(dups(row(19.9, false), false), Vec::<usize>::new());
    }

    /// Where custom limits overlap, a station has one pair of rows, of the narrowest range
    /// there, and one dense-check sample: a hundred limits over one stretch cost what one
    /// does (before, each added its rows and samples: 100 full-lap limits at a 0.1 m step
    /// took 15 s and 2.3 GB).
    #[test]
    fn overlapping_custom_limits_add_one_pair_of_rows_per_station_of_the_narrowest_range() {
        let (base, geo) = demo_base();
        let clock = Clock::new(None);
        let (wide, narrow) = (
            limit(500.0, 900.0, 2.0, -2.0),
            limit(600.0, 800.0, 1.0, -1.5),
        );
        let rows_of = |limits: &[LimitOverride]| -> Vec<Vec<(f64, f64)>> {
            custom_rows(&base, limits, &geo, &clock)
                .unwrap()
                .iter()
                .map(|o| o.rows.iter().map(|r| (r.u, r.bound)).collect())
                .collect()
        };
        let alone = |l: LimitOverride| rows_of(&[l]).remove(0);
        let both = rows_of(&[wide, narrow]);
        assert!(
            both[1].is_empty(),
            "the narrow limit's stations are the wide one's"
        );
        assert_eq!(
            both[0].len(),
            alone(wide).len(),
            "one pair of rows per station"
        );
        // inside the narrow stretch the rows are the narrow limit's, elsewhere the wide one's
        let (wide_rows, narrow_rows) = (alone(wide), alone(narrow));
        let inside: Vec<_> = both[0]
            .iter()
            .filter(|r| narrow_rows.iter().any(|n| n.0 == r.0))
            .copied()
            .collect();
        assert_eq!(inside, narrow_rows);
        let outside: Vec<_> = both[0].iter().filter(|r| !inside.contains(r)).collect();
        assert!(outside.iter().all(|r| wide_rows.contains(r)));

        let copies = vec![narrow; crate::options::MAX_LIMITS];
        let overrides = custom_rows(&base, &copies, &geo, &clock).unwrap();
        let single = custom_rows(&base, &[narrow], &geo, &clock).unwrap();
        let samples = |o: &[Override]| o.iter().flat_map(|o| &o.runs).map(Vec::len).sum::<usize>();
        assert_eq!(samples(&overrides), samples(&single));
        assert_eq!(
            overrides.iter().map(|o| o.rows.len()).sum::<usize>(),
            single[0].rows.len()
        );
        // and the narrow limit's samples inside the wide one are checked at its range
        let overrides = custom_rows(&base, &[wide, narrow], &geo, &clock).unwrap();
        let ranges: Vec<f64> = overrides[0]
            .runs
            .iter()
            .flatten()
            .map(|s| s.1.left_m)
            .collect();
        assert!(ranges.contains(&1.0) && ranges.contains(&2.0), "{ranges:?}");
        assert!(overrides[1].runs.is_empty());
    }

    #[test]
    fn the_custom_limits_rows_and_their_check_stop_at_an_expired_deadline() {
        let (base, geo) = demo_base();
        let limits = [limit(500.0, 900.0, 2.0, -2.0)];
        let expired = Clock::new(Some(Instant::now()));
        let is_deadline = |e: &Error| matches!(e, Error::DeadlineExceeded { .. });
        assert!(custom_rows(&base, &limits, &geo, &expired)
            .err()
            .is_some_and(|e| is_deadline(&e)));
        let overrides = custom_rows(&base, &limits, &geo, &Clock::new(None)).unwrap();
        assert!(custom_check(&base.spline, &overrides, &geo, None, &expired)
            .err()
            .is_some_and(|e| is_deadline(&e)));
    }

    /// The memory of the quasi-Newton metric is what makes the lap-time line faster than
    /// the weighted-curvature metric alone, from the same curvature line (fails with the
    /// correction left out of the step).
    #[test]
    fn the_quasi_newton_memory_makes_the_lap_time_line_faster_than_the_metric_alone() {
        let options = Options::new(OptionsParams {
            objective: Objective::LapTime,
            ..Default::default()
        })
        .unwrap();
        let (setup, rows) = demo_setup(&options);
        let clock = Clock::new(None);
        let end = curvature_loop(&setup, rows, &clock).unwrap();
        let lap = |memory| {
            let mut end = end.clone();
            let run = setup
                .lap_time_loop(&mut end.st, end.last_check, memory, &clock)
                .unwrap();
            *run.history.last().unwrap()
        };
        let (plain, learned) = (lap(0), lap(LT_QN_MEMORY));
        assert!(
            learned < plain,
            "{learned} s with the memory, {plain} s without"
        );
    }

    #[test]
    fn acceptance_never_raises_the_true_objective_whatever_the_step() {
        let options = Options::default();
        let (setup, rows) = demo_setup(&options);
        let clock = Clock::new(None);
        let mut st = State::start(&setup, rows);
        let gn = setup.screened_step(&mut st, 1, &clock).unwrap();
        let cost0 = st.cost;
        // the Gauss–Newton step and multiples of it, some far too long, one uphill
        for k in [1.0, 2.5, 4.0, 10.0, -1.0] {
            let step: Vec<f64> = gn.iter().map(|x| k * x).collect();
            let mut trial = State::start(&setup, st.rows.clone());
            let full = setup.cost(&setup.dof.apply(&setup.c0, &step));
            match setup.accept(&mut trial, &step, false) {
                Some(rel) => {
                    assert!(trial.cost < cost0, "k = {k}: {} ≥ {cost0}", trial.cost);
                    assert_eq!(
                        trial.cost,
                        setup.cost(&trial.ctrl),
                        "k = {k}: the exact cost"
                    );
                    assert_eq!(rel, (cost0 - trial.cost) / cost0);
                    assert_eq!(trial.history, vec![cost0, trial.cost]);
                    if full >= cost0 {
                        assert_ne!(trial.z, step, "k = {k}: a step that raises ∫κ² is shrunk");
                    }
                }
                None => {
                    assert!(full >= cost0, "k = {k}");
                    assert_eq!(
                        (trial.cost, trial.z.iter().all(|&z| z == 0.0)),
                        (cost0, true)
                    );
                }
            }
        }
        let mut trial = State::start(&setup, st.rows.clone());
        let uphill: Vec<f64> = gn.iter().map(|x| -x).collect();
        assert!(
            setup.accept(&mut trial, &uphill, false).is_none(),
            "the reverse of a descent step lowers nothing"
        );
    }

    #[test]
    fn a_later_iterations_step_violates_no_candidate_row() {
        let options = Options::default();
        let (setup, rows) = demo_setup(&options);
        let clock = Clock::new(None);
        let mut st = State::start(&setup, rows);
        let mut rounds_with_additions = 0;
        for iteration in 1..=3 {
            let qps = st.qp_count;
            let step = setup.screened_step(&mut st, iteration, &clock).unwrap();
            rounds_with_additions += st.qp_count - qps - 1;
            if iteration > 1 {
                let trial: Vec<f64> = st.z.iter().zip(&step).map(|(a, b)| a + b).collect();
                let ctrl = setup.dof.apply(&setup.c0, &trial);
                for r in &st.rows {
                    let slack = row_value(r, &setup.knots, &ctrl) - r.bound;
                    assert!(slack >= -ROW_TOL_M, "iteration {iteration}: slack {slack}");
                }
            }
            setup.accept(&mut st, &step, false);
            setup.cut(&mut st, &clock).unwrap();
        }
        assert!(
            rounds_with_additions > 0,
            "some step must have violated a row outside the screen for this to mean anything"
        );
    }
}
