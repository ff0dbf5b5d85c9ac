//! The quasi-steady-state lap time of a spline as a function of its control points, and its
//! gradient by one reverse (adjoint) sweep through the QSS passes (FORMULATION.md §9).
//!
//! On the cost stations (parameters `u_j` fixed, as for `∫κ² ds`) the line has curvature
//! `κ_j = (x'y'' − y'x'') / |T'|³` and speed `σ_j = |T'(u_j)|`; segment j, from station j to
//! the next, is `Δs_j = ½ (σ_j + σ_{j+1}) (u_{j+1} − u_j)` long (trapezoid). The lap time is
//! [`crate::velocity`]'s profile on those: speed limits, a forward pass under the
//! acceleration limit and a backward one under the braking limit, each starting at the
//! bottleneck on a closed line, and `T = Σ 2 Δs_j / (v_j + v_{j+1})`.
//!
//! Every speed is the active branch of a `min`: its own limit `v_lim(κ_j)`, or the pass's
//! recursion, the trapezoidal rule on `w = v²` of [`crate::velocity`]:
//! `w_{j+1} = w_j + Δs_j (a(f_j, κ_j) + a(f_{j+1}, κ_{j+1}))`, whose partials come from the
//! implicit function theorem on that equation. [`Qss`] records which branch each
//! station took; [`Qss::adjoint`] holds those choices (and the bottleneck) and accumulates
//! `∂T/∂κ_j` and `∂T/∂Δs_j` backwards through both passes in O(M). [`gradient`] chains them
//! through the spline derivatives to the decision variables. The result is the exact
//! derivative of the lap time wherever no branch switches (checked against finite
//! differences in the tests).

use crate::qp::formulate::derivs;
use crate::qp::{Dof, Station};
use crate::spline::Knots;
use crate::vehicle::{Traction, Vehicle};
use crate::velocity::{reachable_mps, speed_limit_mps};

/// How the velocity profile treats the ends of a line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Ends {
    /// A lap: the end meets the start.
    Closed,
    /// A segment from a given start speed, optionally to a given end speed.
    Open {
        /// Speed at the first station (capped by its limit), m/s.
        start_mps: f64,
        /// Speed to reach at the last station (at most), m/s.
        end_mps: Option<f64>,
    },
}

impl Ends {
    /// A closed line's, or an open one's from the options' start and end speeds (a flying
    /// start at the top speed by default).
    pub fn of(closed: bool, options: &crate::options::OptionsParams, vehicle: &Vehicle) -> Ends {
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

/// `1 − r²` below which the ellipse's derivative in `r` is taken at this floor: the
/// derivative grows without bound as a speed reaches its own limit (where `a_x,avail`
/// vanishes), and a step against it is bounded by the trust region anyway.
const ELLIPSE_FLOOR: f64 = 1e-8;

/// One pass's step: `v[to] = min(v_lim[to], reach(v[from], κ[from], Δs[seg]))`.
#[derive(Debug, Clone, Copy)]
struct Step {
    from: usize,
    to: usize,
    seg: usize,
}

/// A QSS profile with the branch each speed took, for the adjoint.
#[derive(Debug, Clone)]
pub struct Qss {
    /// Lap time, s.
    pub lap_time_s: f64,
    /// Speed at each station, m/s.
    pub v_mps: Vec<f64>,
    v_lim: Vec<f64>,
    fwd: Pass,
    bwd: Pass,
    /// Segments `(a, b, seg)` of the time sum.
    segments: Vec<Step>,
}

#[derive(Debug, Clone)]
struct Pass {
    v: Vec<f64>,
    /// Whether station j's speed is its own limit (else the recursion from its predecessor).
    at_limit: Vec<bool>,
    steps: Vec<Step>,
    /// The station the pass starts from.
    start: usize,
    /// The longitudinal limit of the pass, m/s².
    a_lim: f64,
}

/// The longitudinal acceleration left at speed `f` on curvature `k` and its partials in `f`
/// and `k`; `own_limit` marks a speed that is its station's own (sub-`v_max`) limit, where the
/// ratio `r` stays 1 whatever `κ` does, so `a` stays 0 and so do its partials.
fn avail(a_lim: f64, f: f64, k: f64, own_limit: bool, vehicle: &Vehicle) -> (f64, f64, f64) {
    let ay = vehicle.lat_limit_mps2(k);
    let r = f * f * k.abs() / ay;
    let (a, da_dr) = match vehicle.params().traction {
        Traction::Ellipse => {
            let q = 1.0 - r * r;
            if q <= 0.0 {
                (0.0, 0.0)
            } else {
                (a_lim * q.sqrt(), -a_lim * r / q.max(ELLIPSE_FLOOR).sqrt())
            }
        }
        Traction::Diamond => {
            if r >= 1.0 {
                (0.0, 0.0)
            } else {
                (a_lim * (1.0 - r), -a_lim)
            }
        }
    };
    if own_limit {
        return (a, 0.0, 0.0);
    }
    let dr_df = 2.0 * f * k.abs() / ay;
    let dr_dk = f * f * k.signum() / ay;
    (a, da_dr * dr_df, da_dr * dr_dk)
}

/// Partials of one pass step's speed `r = sqrt(w)` (see [`step_partials`]).
struct StepPartials {
    from: f64,
    k_from: f64,
    k_to: f64,
    ds: f64,
}

/// The partials of the step from speed `f` to `r` (the speed the step reached, the
/// trapezoidal rule's `sqrt(w)` with `w − c = d·g(k w)`, `c = f² + Δs a(f, κ_from)`,
/// `d = Δs a_lim`, `k = |κ_to| / a_y,lim(κ_to)`, and `g(x) = sqrt(1 − x²)` (ellipse) or
/// `1 − x` (diamond)) in `f`, both curvatures and `Δs`, by the implicit function theorem;
/// `own` as in [`avail`].
fn step_partials(
    f: f64,
    r: f64,
    (k_from, k_to): (f64, f64),
    ds: f64,
    a_lim: f64,
    own: bool,
    vehicle: &Vehicle,
) -> StepPartials {
    let zero = StepPartials {
        from: 0.0,
        k_from: 0.0,
        k_to: 0.0,
        ds: 0.0,
    };
    if r <= 0.0 {
        return zero;
    }
    let (a_f, da_df, da_dkf) = avail(a_lim, f, k_from, own, vehicle);
    let c = f * f + ds * a_f;
    let d = ds * a_lim;
    let ay = vehicle.lat_limit_mps2(k_to);
    let k = k_to.abs() / ay;
    let dk_dkt = k_to.signum() / ay;
    let w = r * r;
    // dw/dc, dw/dd, dw/dk
    let (wc, wd, wk) = if k == 0.0 {
        (1.0, 1.0, 0.0)
    } else if c * k >= 1.0 {
        (1.0, 0.0, 0.0)
    } else {
        match vehicle.params().traction {
            Traction::Ellipse => {
                let q = 1.0 - k * k * w * w;
                let sq = q.max(ELLIPSE_FLOOR).sqrt();
                let fw = 1.0 + d * k * k * w / sq;
                (1.0 / fw, q.max(0.0).sqrt() / fw, -(d * k * w * w / sq) / fw)
            }
            Traction::Diamond => {
                let fw = 1.0 + d * k;
                (1.0 / fw, (1.0 - k * w) / fw, -d * w / fw)
            }
        }
    };
    let half = 0.5 / r;
    StepPartials {
        from: half * wc * (2.0 * f + ds * da_df),
        k_from: half * wc * ds * da_dkf,
        k_to: half * wk * dk_dkt,
        ds: half * (wc * a_f + wd * a_lim),
    }
}

/// `dv_lim/dκ`: `−v_lim / (2κ)` below `v_max`, 0 at it.
fn dlimit(k: f64, v_lim: f64, vehicle: &Vehicle) -> f64 {
    if k != 0.0 && v_lim < vehicle.params().v_max_mps {
        -v_lim / (2.0 * k)
    } else {
        0.0
    }
}

/// Whether station j's own limit is below `v_max` (its speed there is lateral-limited).
fn lateral_limited(v_lim: f64, vehicle: &Vehicle) -> bool {
    v_lim < vehicle.params().v_max_mps
}

impl Pass {
    fn empty(a_lim: f64) -> Pass {
        Pass {
            v: Vec::new(),
            at_limit: Vec::new(),
            steps: Vec::new(),
            start: 0,
            a_lim,
        }
    }

    /// The forward and the backward pass (`steps`, `start` and `a_lim` of each), side by
    /// side: each is a chain of square roots and divisions through the speed it carries, so
    /// run together one hides the other's latency (each computes what it computes alone).
    fn run_both(
        v_lim: &[f64],
        kappa: &[f64],
        ds: &[f64],
        steps: [Vec<Step>; 2],
        start: [(usize, f64); 2],
        a_lim: [f64; 2],
        vehicle: &Vehicle,
    ) -> [Pass; 2] {
        let begin = |(s, v0): (usize, f64)| {
            let mut v = v_lim.to_vec();
            let mut at_limit = vec![true; v.len()];
            if v0 < v[s] {
                v[s] = v0;
                at_limit[s] = false;
            }
            (v, at_limit)
        };
        let (mut fv, mut fl) = begin(start[0]);
        let (mut bv, mut bl) = begin(start[1]);
        let reach = |v: &[f64], st: &Step, a: f64| {
            reachable_mps(
                v[st.from],
                kappa[st.from],
                kappa[st.to],
                ds[st.seg].max(0.0),
                a,
                vehicle,
            )
        };
        for (f, b) in steps[0].iter().zip(&steps[1]) {
            let (rf, rb) = (reach(&fv, f, a_lim[0]), reach(&bv, b, a_lim[1]));
            if rf < fv[f.to] {
                fv[f.to] = rf;
                fl[f.to] = false;
            }
            if rb < bv[b.to] {
                bv[b.to] = rb;
                bl[b.to] = false;
            }
        }
        let [fs, bs] = steps;
        [
            Pass {
                v: fv,
                at_limit: fl,
                steps: fs,
                start: start[0].0,
                a_lim: a_lim[0],
            },
            Pass {
                v: bv,
                at_limit: bl,
                steps: bs,
                start: start[1].0,
                a_lim: a_lim[1],
            },
        ]
    }

    /// Propagate `vbar` (∂T/∂v of this pass's speeds, consumed) back to `kbar`, `dsbar`.
    fn adjoint(
        &self,
        mut vbar: Vec<f64>,
        v_lim: &[f64],
        kappa: &[f64],
        ds: &[f64],
        vehicle: &Vehicle,
        (kbar, dsbar): (&mut [f64], &mut [f64]),
    ) {
        for st in self.steps.iter().rev() {
            let g = vbar[st.to];
            if g == 0.0 {
                continue;
            }
            if self.at_limit[st.to] {
                kbar[st.to] += g * dlimit(kappa[st.to], v_lim[st.to], vehicle);
                continue;
            }
            let own = self.at_limit[st.from] && lateral_limited(v_lim[st.from], vehicle);
            let p = step_partials(
                self.v[st.from],
                self.v[st.to],
                (kappa[st.from], kappa[st.to]),
                ds[st.seg].max(0.0),
                self.a_lim,
                own,
                vehicle,
            );
            vbar[st.from] += g * p.from;
            kbar[st.from] += g * p.k_from;
            kbar[st.to] += g * p.k_to;
            if ds[st.seg] > 0.0 {
                dsbar[st.seg] += g * p.ds;
            }
        }
        let s = self.start;
        if self.at_limit[s] {
            kbar[s] += vbar[s] * dlimit(kappa[s], v_lim[s], vehicle);
        }
    }
}

impl Qss {
    /// The profile on stations with curvature `kappa` and segment lengths `ds` (closed: one
    /// per station, the last back to the first; open: one fewer).
    pub fn new(kappa: &[f64], ds: &[f64], ends: Ends, vehicle: &Vehicle) -> Qss {
        let n = kappa.len();
        let v_lim: Vec<f64> = kappa.iter().map(|&k| speed_limit_mps(k, vehicle)).collect();
        let p = vehicle.params();
        let (fwd_steps, bwd_steps, fwd_start, bwd_start, segments): (
            Vec<Step>,
            Vec<Step>,
            _,
            _,
            Vec<Step>,
        );
        match ends {
            Ends::Closed => {
                let b = (0..n)
                    .min_by(|&a, &b| v_lim[a].total_cmp(&v_lim[b]))
                    .unwrap_or(0);
                fwd_steps = (0..n.saturating_sub(1))
                    .map(|k| {
                        let j = (b + k) % n;
                        Step {
                            from: j,
                            to: (j + 1) % n,
                            seg: j,
                        }
                    })
                    .collect();
                bwd_steps = (0..n.saturating_sub(1))
                    .map(|k| {
                        let j = (b + n - k) % n;
                        let prev = (j + n - 1) % n;
                        Step {
                            from: j,
                            to: prev,
                            seg: prev,
                        }
                    })
                    .collect();
                fwd_start = (b, f64::INFINITY);
                bwd_start = (b, f64::INFINITY);
                segments = (0..n)
                    .map(|j| Step {
                        from: j,
                        to: (j + 1) % n,
                        seg: j,
                    })
                    .collect::<Vec<_>>();
            }
            Ends::Open { start_mps, end_mps } => {
                fwd_steps = (0..n.saturating_sub(1))
                    .map(|j| Step {
                        from: j,
                        to: j + 1,
                        seg: j,
                    })
                    .collect();
                bwd_steps = (1..n)
                    .rev()
                    .map(|j| Step {
                        from: j,
                        to: j - 1,
                        seg: j - 1,
                    })
                    .collect();
                fwd_start = (0, start_mps.max(0.0));
                bwd_start = (
                    n.saturating_sub(1),
                    end_mps.map_or(f64::INFINITY, |v| v.max(0.0)),
                );
                segments = fwd_steps.clone();
            }
        }
        if n == 0 {
            return Qss {
                lap_time_s: 0.0,
                v_mps: Vec::new(),
                v_lim,
                fwd: Pass::empty(p.accel_mps2),
                bwd: Pass::empty(p.brake_mps2),
                segments: Vec::new(),
            };
        }
        // both passes have n − 1 steps
        let [fwd, bwd] = Pass::run_both(
            &v_lim,
            kappa,
            ds,
            [fwd_steps, bwd_steps],
            [fwd_start, bwd_start],
            [p.accel_mps2, p.brake_mps2],
            vehicle,
        );
        let v: Vec<f64> = fwd.v.iter().zip(&bwd.v).map(|(f, b)| f.min(*b)).collect();
        let lap_time_s = segments
            .iter()
            .map(|s| {
                let (sum, d) = (v[s.from] + v[s.to], ds[s.seg]);
                if d > 0.0 && sum > 0.0 {
                    2.0 * d / sum
                } else {
                    0.0
                }
            })
            .sum();
        Qss {
            lap_time_s,
            v_mps: v,
            v_lim,
            fwd,
            bwd,
            segments,
        }
    }

    /// `(∂T/∂κ_j, ∂T/∂Δs_j)` with every branch choice held: one reverse sweep.
    pub fn adjoint(&self, kappa: &[f64], ds: &[f64], vehicle: &Vehicle) -> (Vec<f64>, Vec<f64>) {
        let n = self.v_mps.len();
        let v = &self.v_mps;
        let mut vbar = vec![0.0; n];
        let mut dsbar = vec![0.0; ds.len()];
        for s in &self.segments {
            let (sum, d) = (v[s.from] + v[s.to], ds[s.seg]);
            if d > 0.0 && sum > 0.0 {
                dsbar[s.seg] += 2.0 / sum;
                let t = -2.0 * d / (sum * sum);
                vbar[s.from] += t;
                vbar[s.to] += t;
            }
        }
        // the profile is the smaller of the passes (the forward one on a tie)
        let (mut fbar, mut bbar) = (vec![0.0; n], vec![0.0; n]);
        for j in 0..n {
            if self.fwd.v[j] <= self.bwd.v[j] {
                fbar[j] = vbar[j];
            } else {
                bbar[j] = vbar[j];
            }
        }
        let mut kbar = vec![0.0; n];
        self.fwd.adjoint(
            fbar,
            &self.v_lim,
            kappa,
            ds,
            vehicle,
            (&mut kbar, &mut dsbar),
        );
        self.bwd.adjoint(
            bbar,
            &self.v_lim,
            kappa,
            ds,
            vehicle,
            (&mut kbar, &mut dsbar),
        );
        (kbar, dsbar)
    }
}

/// The line at the cost stations: curvature, speed `|T'|`, first and second derivatives.
struct Sampled {
    /// Each station's parameter and knot span.
    u: Vec<f64>,
    span: Vec<usize>,
    kappa: Vec<f64>,
    speed: Vec<f64>,
    d1: Vec<[f64; 2]>,
    d2: Vec<[f64; 2]>,
    /// `u_{j+1} − u_j` per segment (closed: the last wraps by the period).
    du: Vec<f64>,
    ds: Vec<f64>,
}

/// A line turns between two cost stations by at most [`RESOLVED_TURN_FACTOR`] times what its
/// curvature there says (the trapezoid `½(|κ_j| + |κ_{j+1}|) Δs_j`), plus this, where the
/// stations resolve it ([`AtLine::unresolved_turn`]). On the paths of the 20 circuits'
/// lap-time lines and of their F1TENTH copies' curvature lines, the tangent turns by at
/// most 0.063 rad more than that; the cusps the lap-time loop once took
/// between stations turned by 1.2–2.7 rad more (docs/lap-time.md).
const RESOLVED_TURN_SLACK_RAD: f64 = 0.2;
/// See [`RESOLVED_TURN_SLACK_RAD`].
const RESOLVED_TURN_FACTOR: f64 = 1.5;

impl Sampled {
    /// The first segment over which the tangent of the spline `(knots, ctrl)` (the one
    /// sampled) turns by more than the curvature at its two stations accounts for
    /// ([`RESOLVED_TURN_SLACK_RAD`]). The turn is the curve's whole turn, a full loop between
    /// two stations included, not only the angle between the tangents at the two.
    fn unresolved_turn(&self, knots: &Knots, ctrl: &[[f64; 2]]) -> Option<usize> {
        let n = self.d1.len();
        (0..self.ds.len()).find(|&j| {
            let k = (j + 1) % n;
            let resolved = 0.5 * (self.kappa[j].abs() + self.kappa[k].abs()) * self.ds[j];
            let allowed = RESOLVED_TURN_FACTOR * resolved + RESOLVED_TURN_SLACK_RAD;
            // |T''| on the segment: at its ends and at the knots between (it is linear on a
            // knot span)
            let (u0, u1) = (self.u[j], self.u[j] + self.du[j]);
            let mut d2_max = norm(self.d2[j]).max(norm(self.d2[k]));
            for t in knots_between(knots, self.span[j], u1) {
                d2_max = d2_max.max(norm(derivs_at(knots, ctrl, t).1));
            }
            let bound = turn_bound(self.speed[j], self.speed[k], d2_max, self.du[j]);
            if bound <= allowed {
                // most segments: the bound alone shows them resolved
                false
            } else if bound < std::f64::consts::PI {
                // less than half a turn: the angle between the end tangents is the turn
                angle(self.d1[j], self.d1[k]).abs() > allowed
            } else {
                exact_turn(knots, ctrl, self.span[j], u0, u1).is_none_or(|t| t.abs() > allowed)
            }
        })
    }

    /// The segments that share station j: the one after it and the one before it (an open
    /// line's end stations have only one).
    fn around(&self, j: usize) -> impl Iterator<Item = usize> {
        let (n, segs) = (self.kappa.len(), self.ds.len());
        let before = if j > 0 {
            Some(j - 1)
        } else {
            (segs == n && n > 0).then(|| n - 1)
        };
        (j < segs).then_some(j).into_iter().chain(before)
    }
}

/// The signed angle from `a` to `b`, rad, in `(−π, π]`.
fn angle(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] * b[1] - a[1] * b[0]).atan2(a[0] * b[0] + a[1] * b[1])
}

fn norm(v: [f64; 2]) -> f64 {
    v[0].hypot(v[1])
}

/// `(T'(u), T''(u))` of the spline `(knots, ctrl)` at any `u` (wrapped onto the spline).
fn derivs_at(knots: &Knots, ctrl: &[[f64; 2]], u: f64) -> ([f64; 2], [f64; 2]) {
    let u = knots.wrap(u);
    let (span, b) = knots.basis(u);
    derivs(
        knots,
        ctrl,
        &Station {
            u,
            du: 0.0,
            span,
            b,
        },
    )
}

/// The knots after the start of `span` and before `u1` (periodically continued): where a
/// segment from a station on `span` to `u1` passes from one span to the next.
fn knots_between(knots: &Knots, span: usize, u1: f64) -> impl Iterator<Item = f64> + '_ {
    // a segment never passes a whole period of knots
    (span as isize + 1..span as isize + 1 + knots.as_slice().len() as isize)
        .map(|i| knots.knot(i))
        .take_while(move |&t| t < u1)
}

/// A bound of the tangent's turn over `du` of parameter where `|T'|` is `s0` and `s1` at the
/// ends and `|T''| ≤ d2_max`: the turn is `∫ |T' × T''| / |T'|² du ≤ d2_max du / min |T'|`,
/// and `|T'|` stays above `(s0 + s1 − d2_max du) / 2` (it changes no faster than `d2_max`).
/// Infinite where that is no bound (the tangent may vanish).
fn turn_bound(s0: f64, s1: f64, d2_max: f64, du: f64) -> f64 {
    let low = 0.5 * (s0 + s1 - d2_max * du);
    if low > 0.0 {
        d2_max * du / low
    } else {
        f64::INFINITY
    }
}

/// How many times [`exact_turn`] may halve a piece: far below rounding on any segment.
const TURN_BISECTIONS: usize = 48;

/// The tangent's whole (signed) turn over `[u0, u1]`, rad, `u0` a parameter on knot `span`:
/// the sum over pieces, split at the knots and halved until [`turn_bound`] keeps each below
/// half a turn, of the angles between their end tangents (the tangent of a piece that turns
/// by less than π turns by the angle between its end tangents). None where the tangent
/// vanishes (a cusp: no piece gets small enough).
fn exact_turn(knots: &Knots, ctrl: &[[f64; 2]], span: usize, u0: f64, u1: f64) -> Option<f64> {
    fn piece(knots: &Knots, ctrl: &[[f64; 2]], a: f64, b: f64, depth: usize) -> Option<f64> {
        let ((ta, sa), (tb, sb)) = (derivs_at(knots, ctrl, a), derivs_at(knots, ctrl, b));
        let bound = turn_bound(norm(ta), norm(tb), norm(sa).max(norm(sb)), b - a);
        if bound < std::f64::consts::PI {
            return Some(angle(ta, tb));
        }
        let mid = 0.5 * (a + b);
        if depth == 0 || mid <= a || mid >= b {
            return None;
        }
        Some(piece(knots, ctrl, a, mid, depth - 1)? + piece(knots, ctrl, mid, b, depth - 1)?)
    }
    let ends: Vec<f64> = std::iter::once(u0)
        .chain(knots_between(knots, span, u1))
        .chain(std::iter::once(u1))
        .collect();
    ends.windows(2)
        .map(|w| piece(knots, ctrl, w[0], w[1], TURN_BISECTIONS))
        .sum()
}

fn sample(stations: &[Station], knots: &Knots, ctrl: &[[f64; 2]], closed: bool) -> Sampled {
    let n = stations.len();
    let mut out = Sampled {
        u: Vec::with_capacity(n),
        span: Vec::with_capacity(n),
        kappa: Vec::with_capacity(n),
        speed: Vec::with_capacity(n),
        d1: Vec::with_capacity(n),
        d2: Vec::with_capacity(n),
        du: Vec::with_capacity(n),
        ds: Vec::with_capacity(n),
    };
    for st in stations {
        out.u.push(st.u);
        out.span.push(st.span);
        let (d1, d2) = derivs(knots, ctrl, st);
        let sp = d1[0].hypot(d1[1]);
        out.kappa
            .push((d1[0] * d2[1] - d1[1] * d2[0]) / (sp * sp * sp));
        out.speed.push(sp);
        out.d1.push(d1);
        out.d2.push(d2);
    }
    let segs = if closed { n } else { n.saturating_sub(1) };
    for j in 0..segs {
        let next = (j + 1) % n;
        let mut du = stations[next].u - stations[j].u;
        if next == 0 {
            du += knots.period();
        }
        out.du.push(du);
        out.ds.push(0.5 * (out.speed[j] + out.speed[next]) * du);
    }
    out
}

/// The QSS of the spline `(knots, ctrl)` on `stations`: its samples and both passes, all
/// that [`gradient_at`] needs besides the adjoint sweep. A loop that accepts a trial line on
/// its lap time takes the gradient there without sampling and solving the QSS again.
pub struct AtLine {
    s: Sampled,
    qss: Qss,
}

impl AtLine {
    /// The QSS of the spline `(knots, ctrl)` on `stations`.
    pub fn new(
        stations: &[Station],
        knots: &Knots,
        ctrl: &[[f64; 2]],
        ends: Ends,
        vehicle: &Vehicle,
    ) -> AtLine {
        let s = sample(stations, knots, ctrl, ends == Ends::Closed);
        let qss = Qss::new(&s.kappa, &s.ds, ends, vehicle);
        AtLine { s, qss }
    }

    /// The lap time, s.
    pub fn lap_time_s(&self) -> f64 {
        self.qss.lap_time_s
    }

    /// The first segment between cost stations (from station `j` to the next) over which the
    /// line turns by more than its curvature at those stations accounts for: a cusp, a kink
    /// or a whole loop between them, where the curve's curvature, which the QSS sees only at
    /// the stations, is far higher. A lap time over such a segment is not the curve's. None
    /// where the stations resolve the line. `(knots, ctrl)` is the spline [`AtLine::new`]
    /// sampled.
    pub fn unresolved_turn(&self, knots: &Knots, ctrl: &[[f64; 2]]) -> Option<usize> {
        self.s.unresolved_turn(knots, ctrl)
    }
}

/// The QSS lap time of the spline `(knots, ctrl)` on `stations`.
pub fn lap_time(
    stations: &[Station],
    knots: &Knots,
    ctrl: &[[f64; 2]],
    ends: Ends,
    vehicle: &Vehicle,
) -> f64 {
    AtLine::new(stations, knots, ctrl, ends, vehicle).lap_time_s()
}

/// The lap time at a line and its gradient ([`gradient`]).
#[derive(Debug, Clone)]
pub struct LapGradient {
    /// Lap time, s.
    pub lap_time_s: f64,
    /// `∂T/∂z` in the decision variables.
    pub g: Vec<f64>,
    /// `∂T/∂κ_j` per station, s·m/rad.
    pub dt_dkappa: Vec<f64>,
    /// Curvature at each station, rad/m.
    pub kappa: Vec<f64>,
    /// Each station's share of the length (half of each segment beside it), m.
    pub ds_m: Vec<f64>,
}

impl LapGradient {
    /// The weights of the weighted-curvature model of the lap time (FORMULATION.md §9):
    /// `w_j κ_j² Δs_j` has the lap time's derivative in κ_j where `w_j = (∂T/∂κ_j) / (2 κ_j
    /// Δs_j)` is positive; elsewhere (straights, and the few stations where tightening speeds
    /// the lap) `w_j` is `floor` times the largest weight.
    pub fn curvature_weights(&self, floor: f64) -> Vec<f64> {
        let raw: Vec<f64> = (0..self.kappa.len())
            .map(|j| {
                let (k, d) = (self.kappa[j], self.ds_m[j]);
                if k != 0.0 && d > 0.0 {
                    self.dt_dkappa[j] / (2.0 * k * d)
                } else {
                    0.0
                }
            })
            .collect();
        let top = raw
            .iter()
            .copied()
            .filter(|w| w.is_finite())
            .fold(0.0f64, f64::max);
        let min = floor * top;
        raw.into_iter()
            .map(|w| if w.is_finite() { w.max(min) } else { min })
            .collect()
    }
}

/// The QSS lap time and its gradient in the decision variables of `dof` (fixed control
/// points have none).
pub fn gradient(
    stations: &[Station],
    knots: &Knots,
    ctrl: &[[f64; 2]],
    dof: &Dof,
    ends: Ends,
    vehicle: &Vehicle,
) -> LapGradient {
    let at = AtLine::new(stations, knots, ctrl, ends, vehicle);
    gradient_at(at, stations, knots, dof, vehicle)
}

/// [`gradient`] from the QSS `at` of the same line on the same `stations`.
pub fn gradient_at(
    at: AtLine,
    stations: &[Station],
    knots: &Knots,
    dof: &Dof,
    vehicle: &Vehicle,
) -> LapGradient {
    let AtLine { s, qss } = at;
    let (kbar, dsbar) = qss.adjoint(&s.kappa, &s.ds, vehicle);
    let n = stations.len();
    let mut g = vec![0.0; dof.n_vars()];
    for (j, st) in stations.iter().enumerate() {
        // ∂T/∂σ_j through the segments that share station j
        let sbar: f64 = s.around(j).map(|k| 0.5 * dsbar[k] * s.du[k]).sum();
        let ([x1, y1], [x2, y2]) = (s.d1[j], s.d2[j]);
        let (sp, k) = (s.speed[j], s.kappa[j]);
        let d = sp * sp;
        let d32 = 1.0 / (d * sp);
        // ∂κ/∂(x', y', x'', y'') and ∂σ/∂(x', y')
        let kx1 = y2 * d32 - 3.0 * k * x1 / d;
        let ky1 = -x2 * d32 - 3.0 * k * y1 / d;
        let kx2 = -y1 * d32;
        let ky2 = x1 * d32;
        let t1 = [
            kbar[j] * kx1 + sbar * x1 / sp,
            kbar[j] * ky1 + sbar * y1 / sp,
        ];
        let t2 = [kbar[j] * kx2, kbar[j] * ky2];
        for r in 0..4 {
            let i = knots.ctrl_index(st.span, r);
            if !dof.is_free(i) {
                continue;
            }
            let (cols, nc) = dof.cols(i);
            for &(col, dir) in &cols[..nc] {
                g[col] += (t1[0] * dir[0] + t1[1] * dir[1]) * st.b[1][r]
                    + (t2[0] * dir[0] + t2[1] * dir[1]) * st.b[2][r];
            }
        }
    }
    let ds_m = (0..n)
        .map(|j| s.around(j).map(|k| 0.5 * s.ds[k]).sum())
        .collect();
    LapGradient {
        lap_time_s: qss.lap_time_s,
        g,
        dt_dkappa: kbar,
        kappa: s.kappa,
        ds_m,
    }
}

#[cfg(test)]
mod tests {
    use std::f64::consts::TAU;

    use super::*;
    use crate::velocity::{closed_profile, open_profile};

    /// Smoothly varying curvature with straights at `v_max`, corners of both signs and
    /// combined braking and turning: every branch of the QSS occurs.
    fn wavy(n: usize) -> (Vec<f64>, Vec<f64>) {
        let kappa = (0..n)
            .map(|j| {
                let x = TAU * j as f64 / n as f64;
                0.03 * (3.0 * x).sin().powi(5) + 0.004 * (7.0 * x).cos()
            })
            .collect();
        let ds = (0..n)
            .map(|j| 3.0 + 0.5 * (TAU * j as f64 / n as f64).sin())
            .collect();
        (kappa, ds)
    }

    fn stations_of(ds: &[f64], closed: bool) -> (Vec<f64>, f64) {
        let n = if closed { ds.len() } else { ds.len() + 1 };
        let mut s = Vec::with_capacity(n);
        let mut acc = 0.0;
        for j in 0..n {
            s.push(acc);
            if j < ds.len() {
                acc += ds[j];
            }
        }
        (s, acc)
    }

    /// A periodic uniform cubic spline of `ctrl` and stations at the middle of every span:
    /// the turn check there.
    fn turn_check(ctrl: Vec<[f64; 2]>) -> Option<usize> {
        turn_check_every(ctrl, 1, 0.5)
    }

    /// [`turn_check`] with stations `spans` spans apart, the first at `first`.
    fn turn_check_every(ctrl: Vec<[f64; 2]>, spans: usize, first: f64) -> Option<usize> {
        let n = ctrl.len();
        let knots = Knots::new((0..=n).map(|i| i as f64).collect());
        let stations: Vec<Station> = (0..n / spans)
            .map(|j| {
                let u = first + (j * spans) as f64;
                let (span, b) = knots.basis(u);
                Station {
                    u,
                    du: 1.0,
                    span,
                    b,
                }
            })
            .collect();
        AtLine::new(&stations, &knots, &ctrl, Ends::Closed, &Vehicle::default())
            .unresolved_turn(&knots, &ctrl)
    }

    /// A smooth line turns between stations as its curvature there says; a cusp between two
    /// stations (a control point sticking out, its neighbours made one point, so that the
    /// tangent vanishes at the knot between) turns by about π there, which the curvature at
    /// the stations misses: the check names that segment.
    #[test]
    fn a_cusp_between_cost_stations_is_an_unresolved_turn() {
        let n = 40;
        let circle: Vec<[f64; 2]> = (0..n)
            .map(|i| {
                let a = TAU * i as f64 / n as f64;
                [100.0 * a.cos(), 100.0 * a.sin()]
            })
            .collect();
        assert_eq!(turn_check(circle.clone()), None);
        let mut cusp = circle;
        cusp[21] = cusp[19];
        cusp[20] = [130.0 * cusp[20][0] / 100.0, 130.0 * cusp[20][1] / 100.0];
        let at = turn_check(cusp).expect("the cusp is found");
        assert!(
            (18..=22).contains(&at),
            "segment {at}, the spike at control point 20"
        );
    }

    /// A loop between two stations turns the tangent by a whole turn more than the curvature
    /// at the stations says, while the angle between the tangents there is small: two control
    /// points of a circle crossed over each other, with stations two spans apart, make a loop
    /// of 5.99 rad (measured by sampling) between the stations at u = 21.5 and 23.5, whose end
    /// tangents are 0.30 rad apart (the curvature there allows 0.82). The check names that
    /// segment, and only it.
    #[test]
    fn a_whole_loop_between_cost_stations_is_an_unresolved_turn() {
        let n = 40;
        let at = |i: usize| TAU * i as f64 / n as f64;
        let circle: Vec<[f64; 2]> = (0..n)
            .map(|i| [100.0 * at(i).cos(), 100.0 * at(i).sin()])
            .collect();
        assert_eq!(turn_check_every(circle.clone(), 2, 1.5), None);
        let mut looped = circle;
        // along the circle's tangent (ahead, behind) and 10 m towards its centre
        for (i, along) in [(20, 20.0), (21, -20.0)] {
            let (s, c) = at(i).sin_cos();
            looped[i][0] += -along * s - 10.0 * c;
            looped[i][1] += along * c - 10.0 * s;
        }
        assert_eq!(
            turn_check_every(looped, 2, 1.5),
            Some(10),
            "the segment from u = 21.5"
        );
    }

    /// The default car, a diamond-traction one and one with unequal lateral limits.
    fn three_cars() -> [Vehicle; 3] {
        [
            Vehicle::default(),
            Vehicle::with(|p| p.traction = Traction::Diamond),
            Vehicle::with(|p| {
                p.lat_left_mps2 = 20.0;
                p.lat_right_mps2 = 9.0;
            }),
        ]
    }

    #[test]
    fn the_taped_profile_is_the_velocity_modules_profile() {
        for car in three_cars() {
            let (kappa, ds) = wavy(900);
            let (s, length) = stations_of(&ds, true);
            let want = closed_profile(&s, &kappa, length, &car);
            let got = Qss::new(&kappa, &ds, Ends::Closed, &car);
            assert!((got.lap_time_s - want.lap_time_s).abs() < 1e-9 * want.lap_time_s);
            for (a, b) in got.v_mps.iter().zip(&want.vx_mps) {
                assert!((a - b).abs() < 1e-9);
            }
            let open_ds = &ds[..ds.len() - 1];
            let (s, _) = stations_of(open_ds, false);
            let want = open_profile(&s, &kappa, 30.0, Some(20.0), &car);
            let ends = Ends::Open {
                start_mps: 30.0,
                end_mps: Some(20.0),
            };
            let got = Qss::new(&kappa, open_ds, ends, &car);
            assert!((got.lap_time_s - want.lap_time_s).abs() < 1e-9 * want.lap_time_s);
        }
    }

    /// Central differences of the lap time in each κ_j and Δs_j (every 7th), skipping the
    /// few where a branch switches inside the difference: there the central differences at
    /// `h` and `h/2` disagree. Returns how many partials were compared.
    fn check_adjoint(kappa: &[f64], ds: &[f64], ends: Ends, car: &Vehicle) -> usize {
        let qss = Qss::new(kappa, ds, ends, car);
        let (kbar, dsbar) = qss.adjoint(kappa, ds, car);
        let mut checked = 0;
        let mut compare = |an: f64, t: &dyn Fn(f64) -> f64, h: f64, what: String| {
            let central = |h: f64| (t(h) - t(-h)) / (2.0 * h);
            let (fd, fd_half) = (central(h), central(0.5 * h));
            if (fd - fd_half).abs() > 1e-4 * fd.abs() + 1e-9 {
                return; // a branch switch within ±h
            }
            assert!(
                (an - fd).abs() <= 1e-3 * fd.abs() + 1e-7,
                "{what}: adjoint {an}, finite difference {fd}"
            );
            checked += 1;
        };
        for j in (0..kappa.len()).step_by(7) {
            let t = |h: f64| {
                let mut k = kappa.to_vec();
                k[j] += h;
                Qss::new(&k, ds, ends, car).lap_time_s
            };
            compare(kbar[j], &t, 1e-7, format!("κ_{j}"));
        }
        for j in (0..ds.len()).step_by(7) {
            let t = |h: f64| {
                let mut d = ds.to_vec();
                d[j] += h;
                Qss::new(kappa, &d, ends, car).lap_time_s
            };
            compare(dsbar[j], &t, 1e-5, format!("Δs_{j}"));
        }
        checked
    }

    #[test]
    fn the_adjoint_matches_finite_differences_of_the_lap_time() {
        let (kappa, ds) = wavy(900);
        for car in three_cars() {
            let checked = check_adjoint(&kappa, &ds, Ends::Closed, &car);
            assert!(checked > 180, "only {checked} partials away from switches");
            let ends = Ends::Open {
                start_mps: 25.0,
                end_mps: Some(15.0),
            };
            let checked = check_adjoint(&kappa, &ds[..ds.len() - 1], ends, &car);
            assert!(checked > 180, "only {checked} partials away from switches");
        }
    }

    #[test]
    fn tightening_the_slowest_apex_slows_the_lap() {
        // the sign at the bottleneck: tightening the slowest apex slows the lap
        let (kappa, ds) = wavy(900);
        let car = Vehicle::default();
        let qss = Qss::new(&kappa, &ds, Ends::Closed, &car);
        let (kbar, dsbar) = qss.adjoint(&kappa, &ds, &car);
        assert!(dsbar.iter().sum::<f64>() > 0.0);
        let apex = (0..kappa.len())
            .min_by(|&a, &b| qss.v_lim[a].total_cmp(&qss.v_lim[b]))
            .unwrap();
        assert!(kbar[apex] * kappa[apex].signum() > 0.0);
    }
}
