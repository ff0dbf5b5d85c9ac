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
use crate::limits::{dense_check, station_rows, Hints};
use crate::metrics::{self, Metrics};
use crate::options::{LimitOverride, Options, Parameterization};
use crate::qp::formulate::{exact_cost, linearize, row_value};
use crate::qp::{solve, Dof, LimitRow, Qp, QpStatus};
use crate::reference;
use crate::solution::{
    Evaluation, Path, Reference as RefDoc, Solution, SolverReport, SplineDoc, Timings,
};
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

/// Rows whose slack at the current iterate is below this join the QP up front, m.
const SCREEN_SLACK_M: f64 = 0.005;
/// On the first QP, every k-th station row joins too, so the first step stays bounded.
const FIRST_STRIDE: usize = 8;
/// Screening rounds of the first iteration (later ones screen until no row is violated).
const FIRST_ITERATION_ROUNDS: usize = 2;
/// A row whose dual exceeds this (objective scaled to a unit diagonal) is active.
const DUAL_ACTIVE: f64 = 1e-9;
/// A row a step violates joins with this many station rows on either side (same edge).
const SCREEN_NEIGHBOURS: usize = 3;
/// A row is violated by a QP step when its slack is below this, m.
const ROW_TOL_M: f64 = 1e-6;
/// After the iteration cap, at most this many extra iterations repair dense-check violations.
const REPAIR_ITERATIONS: usize = 4;
/// While repairing a dense-check violation, a step may raise `∫κ² ds` by this fraction.
const REPAIR_COST_SLACK: f64 = 0.05;
/// Dense-check violations below this are accepted as converged, m.
const DENSE_TOL_M: f64 = 1e-2;
/// Relative Levenberg–Marquardt damping of every QP after the first: it bounds steps along
/// the directions the Gauss–Newton model barely sees (measured on the 20 circuits: the same
/// lines within 0.01% of ∫κ², one QP fewer on Monza, and no stride rows needed).
const DAMPING_LM: f64 = 1e-3;
/// Relative damping ε of the normal-only QP and the free x/y QP.
const DAMPING_NORMAL: f64 = 1e-7;
const DAMPING_FREE_XY: f64 = 1e-4;

/// Optimize with no deadline.
pub fn optimize(problem: &Problem) -> Result<Solution> {
    optimize_until(problem, None)
}

struct Clock {
    start: Instant,
    deadline: Option<Instant>,
}

impl Clock {
    fn ms(&self) -> f64 {
        self.start.elapsed().as_secs_f64() * 1e3
    }
    fn remaining_s(&self) -> Result<Option<f64>> {
        match self.deadline {
            None => Ok(None),
            Some(d) => {
                let now = Instant::now();
                if now >= d {
                    Err(self.exceeded())
                } else {
                    Ok(Some((d - now).as_secs_f64()))
                }
            }
        }
    }
    fn exceeded(&self) -> Error {
        let limit = self
            .deadline
            .map(|d| (d - self.start).as_secs_f64() * 1e3)
            .unwrap_or(f64::INFINITY);
        Error::DeadlineExceeded {
            elapsed_ms: self.ms(),
            limit_ms: limit,
        }
    }
}

/// The optimized spline before discretization, with what the solver did.
#[derive(Debug, Clone)]
pub struct OptimizedLine {
    /// The optimized spline.
    pub spline: Spline,
    /// The fitted reference spline.
    pub reference: Spline,
    /// The track's edges.
    pub geometry: TrackGeometry,
    /// Solver report.
    pub report: SolverReport,
    /// Smallest clearance on the final dense check, m.
    pub min_clearance_m: f64,
    /// Largest excursion beyond the custom limits, m (when there are any).
    pub max_custom_limit_violation_m: Option<f64>,
    /// Largest distance from an input point to the reference fit, m.
    pub fit_residual_max_m: f64,
    /// ms spent fitting and in the QP loop.
    pub fit_ms: f64,
    /// ms spent in the QP loop.
    pub qp_ms: f64,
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
    let m = problem.vehicle.clearance_m();
    let (mut path, length) = discretize(&line.spline, opts.step_m, Some(&line.geometry), None)?;
    let ends = Ends::of(problem.track.is_closed(), opts, &problem.vehicle);
    let metrics_opt = path_metrics(&mut path, length, &problem.vehicle, ends);
    let (mut ref_path, ref_len) = discretize(&line.reference, opts.step_m, None, None)?;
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

/// Run the fit and the QP iterations of [`optimize`] without discretizing the result.
pub fn optimize_line_until(problem: &Problem, deadline: Option<Instant>) -> Result<OptimizedLine> {
    optimize_line(
        problem,
        &Clock {
            start: Instant::now(),
            deadline,
        },
    )
}

fn optimize_line(problem: &Problem, clock: &Clock) -> Result<OptimizedLine> {
    let opts = problem.options.params();
    let m = problem.vehicle.clearance_m();
    let geo = TrackGeometry::new(&problem.track);
    let refl = reference::build(&problem.track, &problem.options)?;
    let knots = refl.spline.knots.clone();
    let s_of_u = |u: f64| refl.arc.s_at(knots.wrap(u));
    let stride = ((6.0 / opts.step_m).round() as usize).max(1);
    let limit_us: Vec<f64> = refl.stations.iter().step_by(stride).map(|s| s.u).collect();
    let mut rows = station_rows(&refl.spline, &limit_us, &geo, m, s_of_u)?;
    let n_station_rows = rows.len();
    let length = refl.arc.length();
    let closed = problem.track.is_closed();
    if let Some(sec) = &opts.section {
        sec.check("options.section", length)?;
        if !closed && sec.s_start_m > sec.s_end_m {
            return Err(Error::invalid(
                "options.section",
                "an open track's section cannot wrap: s_start_m must be below s_end_m",
            ));
        }
    }
    if let Some(doc) = &opts.initial_spline {
        if doc.periodic != closed {
            return Err(Error::invalid(
                "options.initial_spline.periodic",
                format!(
                    "must be {closed} for {} track",
                    if closed { "a closed" } else { "an open" }
                ),
            ));
        }
    }
    let overrides = custom_rows(&refl, &opts.limits, &geo, m)?;
    rows.extend(overrides.iter().flat_map(|o| o.rows.iter().cloned()));
    let t_fit = clock.ms();
    clock.remaining_s()?;

    let c0 = refl.spline.ctrl.clone();
    let s = c0.len();
    let dof = match opts.parameterization {
        Parameterization::Normal => Dof::normal(
            (0..s)
                .map(|i| refl.spline.eval(knots.greville(i)).normal())
                .collect(),
        ),
        Parameterization::FreeXy => Dof::free_xy(s),
    };
    let mut free = match &opts.section {
        Some(sec) => refl.free_in(sec),
        None => vec![true; s],
    };
    if !closed {
        // an open segment holds its end points and headings: T(start) = c_0 and T'(start) ∝
        // c_1 − c_0, likewise at the end
        for i in [0, 1, s - 2, s - 1] {
            free[i] = false;
        }
    }
    let dof = dof.with_free(free);
    let n = dof.n_vars();
    let damping = match opts.parameterization {
        Parameterization::Normal => DAMPING_NORMAL,
        Parameterization::FreeXy => DAMPING_FREE_XY,
    };
    let frozen_w: Vec<f64> = refl
        .stations
        .iter()
        .map(|st| refl.spline.eval_basis(st.span, &st.b).speed() * st.du)
        .collect();
    let tangents: Vec<[f64; 2]> = refl
        .stations
        .iter()
        .step_by(stride)
        .map(|st| refl.spline.eval_basis(st.span, &st.b).tangent())
        .collect();

    let mut z = vec![0.0; n];
    let mut ctrl = c0.clone();
    let mut cost = exact_cost(&refl.stations, &knots, &ctrl);
    let mut history = vec![cost];
    let mut active = vec![false; rows.len()];
    let mut tight: Vec<bool> = Vec::new();
    let mut qp_count = 0;
    let mut qp_ms = Vec::new();
    let mut iterations = 0;
    let mut last_rows;
    let mut repairing = false;
    let mut status = "max_iterations";
    let mut check;
    let mut max_custom;
    loop {
        iterations += 1;
        let lin = linearize(
            &refl.stations,
            &knots,
            &ctrl,
            &dof,
            opts.linearization,
            &frozen_w,
        );
        let values: Vec<f64> = rows.iter().map(|r| row_value(r, &knots, &ctrl)).collect();
        // the screened set: rows near the current line, every cut, and a sparse subset of the
        // stations that keeps every step inside the track (the GN model is nearly flat in
        // some directions, and without rows nothing bounds a step along them)
        // only the first QP, from the centre line, needs a sparse subset of station rows to
        // keep its step bounded; later steps are bounded by the Levenberg–Marquardt damping
        // and by the rows they lean on
        let first = iterations == 1;
        for (i, r) in rows.iter().enumerate() {
            active[i] = tight.get(i).copied().unwrap_or(false)
                || values[i] - r.bound < SCREEN_SLACK_M
                || (first && i < n_station_rows && (i / 2) % FIRST_STRIDE == 0);
        }
        // screening rounds: solve with the active rows, add any others the step violates
        let mut rounds = 0;
        let step = loop {
            rounds += 1;
            let tq = Instant::now();
            let damp = if first {
                damping
            } else {
                damping.max(DAMPING_LM)
            };
            let mut qp = Qp::objective(&lin, n, damp);
            let mut qp_rows = Vec::new();
            for (i, r) in rows.iter().enumerate() {
                if active[i] && qp.push_limit(r, &knots, &dof, values[i]) {
                    qp_rows.push(i);
                }
            }
            if opts.parameterization == Parameterization::FreeXy {
                let dl = opts.trust_region_m;
                for (st, t) in refl.stations.iter().step_by(stride).zip(&tangents) {
                    qp.push_band(st, *t, dl, &knots, &dof);
                }
            }
            last_rows = active.iter().filter(|&&a| a).count();
            let out = solve(&qp, clock.remaining_s()?);
            qp_ms.push(tq.elapsed().as_secs_f64() * 1e3);
            qp_count += 1;
            match out.status {
                QpStatus::Solved => {}
                QpStatus::Infeasible => {
                    return Err(Error::Infeasible {
                        message: format!(
                            "no line with {s} control points keeps {m:.2} m from both edges (QP {qp_count} reported {}); the reference fit is off the centre line by up to {:.2} m: use more control points or adaptive knots, or the track is too narrow for the vehicle",
                            out.raw_status, refl.fit_residual_max_m
                        ),
                    })
                }
                QpStatus::TimeLimit => return Err(clock.exceeded()),
                QpStatus::Failed => {
                    return Err(Error::Solver {
                        message: format!("QP {qp_count} (iteration {iterations}) ended with status {}", out.raw_status),
                    })
                }
            }
            let trial: Vec<f64> = z.iter().zip(&out.x).map(|(a, b)| a + b).collect();
            let trial_ctrl = dof.apply(&c0, &trial);
            let mut added = 0;
            for (i, r) in rows.iter().enumerate() {
                if !active[i]
                    && touches_free(r, &knots, &dof)
                    && row_value(r, &knots, &trial_ctrl) - r.bound < -ROW_TOL_M
                {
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
            }
            // the first iteration's step is only a start: its few remaining violations are
            // taken up by the next iteration (they are screened in, being violated)
            if added == 0 || (iterations == 1 && rounds >= FIRST_ITERATION_ROUNDS) {
                // remember the rows the step leans on: the next iteration starts from them
                tight = vec![false; rows.len()];
                for (k, &i) in qp_rows.iter().enumerate() {
                    tight[i] = out.z[k] > DUAL_ACTIVE
                        || row_value(&rows[i], &knots, &trial_ctrl) - rows[i].bound < 1e-4;
                }
                break out.x;
            }
        };
        // accept on the true objective (or unconditionally while repairing violations)
        let mut accepted = false;
        for alpha in [1.0, 0.5, 0.25, 0.125] {
            let trial: Vec<f64> = z.iter().zip(&step).map(|(a, b)| a + alpha * b).collect();
            let trial_ctrl = dof.apply(&c0, &trial);
            let trial_cost = exact_cost(&refl.stations, &knots, &trial_ctrl);
            let admissible = trial_cost.is_finite()
                && (trial_cost < cost
                    || (repairing && trial_cost < cost * (1.0 + REPAIR_COST_SLACK)));
            if admissible {
                z = trial;
                ctrl = trial_ctrl;
                accepted = true;
                let rel = (cost - trial_cost) / cost;
                cost = trial_cost;
                history.push(cost);
                if rel < opts.tolerance && !repairing {
                    status = "solved";
                }
                break;
            }
        }
        if !accepted {
            status = "solved";
        }
        clock.remaining_s()?;
        check = dense_check(
            &Spline::new(knots.clone(), ctrl.clone()),
            &geo,
            m,
            Hints::Parameter,
        );
        let mut new_cuts = 0;
        let spline_now = Spline::new(knots.clone(), ctrl.clone());
        let (custom_violation, custom_cuts) = custom_check(&spline_now, &overrides, &geo);
        check.cuts.extend(custom_cuts);
        for cut in check
            .cuts
            .drain(..)
            .filter(|c| touches_free(c, &knots, &dof))
        {
            let dup = rows[n_station_rows..]
                .iter()
                .any(|r| r.left == cut.left && (r.u - cut.u).abs() < 0.2);
            if !dup {
                rows.push(cut);
                active.push(true);
                new_cuts += 1;
            }
        }
        let violated = check.min_clearance_m < m - DENSE_TOL_M || custom_violation > DENSE_TOL_M;
        max_custom = custom_violation;
        repairing = violated && new_cuts > 0;
        if status == "solved" && !violated {
            break;
        }
        if iterations >= opts.iterations && !repairing {
            break;
        }
        if iterations >= opts.iterations + REPAIR_ITERATIONS {
            break;
        }
        if !violated {
            status = "max_iterations";
        }
    }
    let t_qp = clock.ms();
    Ok(OptimizedLine {
        spline: Spline::new(knots, ctrl),
        reference: refl.spline,
        geometry: geo,
        report: SolverReport {
            status: status.to_string(),
            qp_count,
            iterations,
            variables: n,
            constraints: last_rows,
            candidate_constraints: rows.len(),
            objective_history: history,
            qp_solve_ms: qp_ms,
        },
        min_clearance_m: check.min_clearance_m,
        max_custom_limit_violation_m: (!opts.limits.is_empty()).then_some(max_custom),
        fit_residual_max_m: refl.fit_residual_max_m,
        fit_ms: t_fit,
        qp_ms: t_qp - t_fit,
    })
}

/// Whether a row involves any control point that may move.
fn touches_free(row: &LimitRow, knots: &Knots, dof: &Dof) -> bool {
    (0..4).any(|k| dof.is_free(knots.ctrl_index(row.span, k)))
}

/// A custom lateral range over a section, with its rows.
struct Override {
    limit: LimitOverride,
    u_range: (f64, f64),
    rows: Vec<LimitRow>,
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

/// The custom limits' rows at every cost station of their sections; a range that misses the
/// track's own admissible range somewhere is an error naming the override.
fn custom_rows(
    refl: &reference::Reference,
    limits: &[LimitOverride],
    geo: &TrackGeometry,
    m: f64,
) -> Result<Vec<Override>> {
    let length = refl.arc.length();
    limits
        .iter()
        .enumerate()
        .map(|(k, l)| {
            let field = format!("options.limits[{k}]");
            l.section().check(&field, length)?;
            let mut rows = Vec::new();
            for st in &refl.stations {
                let s = refl.arc.s_at(st.u);
                if !l.section().contains(s) {
                    continue;
                }
                let q = refl.spline.eval_basis(st.span, &st.b).p;
                let (_, wl, wr) = geo.offset(q, geo.hint(st.u));
                let (lo, hi) = (-(wr - m), wl - m);
                if l.left_m < lo || l.right_m > hi {
                    return Err(Error::invalid(
                        field,
                        format!(
                            "the range [{}, {}] m conflicts with the track edges at s = {s:.0} m, where the car's centre can only be in [{lo:.2}, {hi:.2}] m (offsets positive left)",
                            l.right_m, l.left_m
                        ),
                    ));
                }
                rows.extend(offset_rows(&refl.spline, geo, st.u, q, l));
            }
            Ok(Override { limit: *l, u_range: refl.u_range(&l.section()), rows })
        })
        .collect()
}

/// The largest excursion of `spline` beyond the custom ranges, sampled every 0.5 m of
/// parameter over each section, and cut rows at the local maxima of excursion above −1 cm.
fn custom_check(
    spline: &Spline,
    overrides: &[Override],
    geo: &TrackGeometry,
) -> (f64, Vec<LimitRow>) {
    let mut worst = 0.0f64;
    let mut cuts = Vec::new();
    for o in overrides {
        let (ua, ub) = o.u_range;
        let n = ((ub - ua) / 0.5).ceil().max(1.0) as usize;
        let samples: Vec<(f64, [f64; 2], f64)> = (0..=n)
            .map(|i| {
                let u = ua + (ub - ua) * i as f64 / n as f64;
                let q = spline.eval(u).p;
                let off = geo.offset(q, geo.hint(u)).0;
                (u, q, (off - o.limit.left_m).max(o.limit.right_m - off))
            })
            .collect();
        for j in 0..samples.len() {
            let v = samples[j].2;
            worst = worst.max(v);
            let lo = j == 0 || samples[j - 1].2 <= v;
            let hi = j + 1 == samples.len() || samples[j + 1].2 < v;
            if lo && hi && v > -0.01 {
                let (u, q, _) = samples[j];
                let u = spline.knots.wrap(u);
                cuts.extend(offset_rows(spline, geo, u, q, &o.limit));
            }
        }
    }
    (worst, cuts)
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
    let arc = ArcTable::new(spline);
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
    for &u in &us {
        let c = poly.eval(u);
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
    let (mut path, length) = discretize(
        &refl.spline,
        problem.options.params().step_m,
        Some(&geo),
        None,
    )?;
    let ends = Ends::of(
        problem.track.is_closed(),
        problem.options.params(),
        &problem.vehicle,
    );
    path_metrics(&mut path, length, &problem.vehicle, ends);
    Ok(path)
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
    check_step(step_m)?;
    crate::options::check_spline(doc, "spline")?;
    let clock = Clock {
        start: Instant::now(),
        deadline: None,
    };
    let spline = Spline::from_parts(doc.knots.clone(), doc.periodic, doc.control_points.clone());
    evaluate_built(&spline, track, vehicle, step_m, &clock)
}

fn check_step(step_m: f64) -> Result<()> {
    if step_m.is_finite() && (0.1..=50.0).contains(&step_m) {
        Ok(())
    } else {
        Err(Error::invalid(
            "options.step_m",
            format!("must be between 0.1 and 50 m, got {step_m}"),
        ))
    }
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
    check_step(step_m)?;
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
