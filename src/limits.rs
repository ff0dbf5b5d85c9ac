//! Track-limit rows and the dense check (FORMULATION.md §3).
//!
//! **Edge-matched rows.** At a constraint station with reference point `r` and normal `ν`,
//! start from the track's middle `q0` (from the projected centre-line offset and widths) and
//! cast a ray along `+ν` (left edge) and `−ν` (right edge) to where the clearance to the raw
//! edge polyline equals `m` (half the vehicle width plus the margin). The row is the
//! half-plane tangent to that clearance band there, `g · T(u) ≥ g · e + m`, with `e` the
//! nearest edge point and `g = (q* − e)/m` pointing into the track: the same sparsity as a
//! normal-offset row, but it follows the edge's direction instead of the interpolated widths.
//!
//! **Dense check** ([`dense_check`]). The spline is sampled every [`COARSE_M`] of parameter,
//! each edge on its own. A coarse interval is resampled only where a bound on the clearance
//! between its two samples (second order where both see the inside of one edge segment,
//! else from the Lipschitz bound and the curvature of the distance to a point) falls below
//! `m + CUT_BAND_M`: then every [`MID_M`], and every [`FINE_M`] where the nearest edge
//! point is a polyline vertex (clearance kinks there). Where an edge is far, its coarse
//! samples are skipped (up to [`MAX_SKIP`]) while the Lipschitz bound from the last one
//! keeps them clear. Each local minimum of clearance below `m + CUT_BAND_M` on the resampled
//! runs becomes a cut: the half-plane row at that parameter through the nearest edge point
//! (the loop adds the cuts to its candidate rows: rows beyond the stations exist only where
//! the line comes close to an edge).

use crate::clock::Clock;
use crate::error::{Error, Result};
use crate::geometry::{RayHit, TrackGeometry};
use crate::qp::LimitRow;
use crate::spline::{Knots, PolySpline, Spline};

/// Coarse spacing of the dense check, m of parameter.
pub const COARSE_M: f64 = 1.0;
/// Spacing of the dense check where the line is near an edge, m of parameter.
pub const MID_M: f64 = 0.25;
/// Spacing of the dense check where the nearest edge point is a polyline vertex.
pub const FINE_M: f64 = 0.05;
/// Local clearance minima below `m + CUT_BAND_M` become cut rows.
pub const CUT_BAND_M: f64 = 0.01;

/// The half-plane row at parameter `u` (knot span `span`, basis values `b0` there) through
/// the clearance band at `q`, whose nearest edge point is `edge`.
#[allow(clippy::too_many_arguments)]
fn limit_row(
    u: f64,
    span: usize,
    b0: [f64; 4],
    q: [f64; 2],
    edge: [f64; 2],
    m: f64,
    inside: bool,
    left: bool,
) -> Option<LimitRow> {
    let d = [q[0] - edge[0], q[1] - edge[1]];
    let len = d[0].hypot(d[1]);
    if len < 1e-9 {
        return None;
    }
    let s = if inside { 1.0 / len } else { -1.0 / len };
    let g = [d[0] * s, d[1] * s];
    Some(LimitRow {
        u,
        span,
        b0,
        g,
        bound: g[0] * edge[0] + g[1] * edge[1] + m,
        left,
    })
}

/// Edge-matched rows at the parameters `us` of the reference spline: left then right for
/// each parameter. Fails with [`Error::Infeasible`] where the track is too narrow.
pub fn station_rows(
    reference: &Spline,
    us: &[f64],
    geo: &TrackGeometry,
    m: f64,
    s_of_u: impl Fn(f64) -> f64,
    clock: &Clock,
) -> Result<Vec<LimitRow>> {
    let mut rows = Vec::with_capacity(2 * us.len());
    for (i, &u) in us.iter().enumerate() {
        clock.check_every(i)?;
        // one basis for the point and both rows
        let (span, b) = reference.knots.basis(u);
        let c = reference.eval_basis(span, &b);
        let (r, nu) = (c.p, c.normal());
        let hint = geo.hint(u);
        let (e, wl, wr) = geo.offset(r, hint);
        let t_mid = 0.5 * (wl - wr) - e;
        let mut q0 = [r[0] + t_mid * nu[0], r[1] + t_mid * nu[1]];
        let mut cl = geo.clearance(q0, hint);
        if cl.min() < m && cl.left + cl.right >= 2.0 * m {
            // the widths' middle is off the middle of the edges (a trimmed inner edge):
            // centre between the edges along the normal
            let shift = 0.5 * (cl.left - cl.right);
            q0 = [q0[0] + shift * nu[0], q0[1] + shift * nu[1]];
            cl = geo.clearance(q0, hint);
        }
        if cl.min() < m {
            use crate::error::{mm_below, num_mm};
            let width = cl.left + cl.right;
            // the width to the mm below, so that it never reads as what the car needs
            // (Sakhir's 11.796 m had read "11.80 m wide … needs 11.80 m")
            let place = if width < 0.0 {
                // each edge lies beyond the other (a width wider than the turn's radius
                // folds the inner edge across the centre line): not a width to print
                format!(
                    "the track's edges cross near s = {:.0} m of the centre line (they overlap \
                     by {} m: is a width there wider than the turn's radius?)",
                    s_of_u(u),
                    num_mm(-width)
                )
            } else {
                format!(
                    "the track is {} m wide near s = {:.0} m of the centre line",
                    num_mm(mm_below(width)),
                    s_of_u(u)
                )
            };
            return Err(Error::Infeasible {
                message: format!(
                    "{place}, the vehicle needs {} m (vehicle_width_m + 2 margin_m)",
                    num_mm(2.0 * m)
                ),
            });
        }
        for (left, poly, dir) in [(true, &geo.left, nu), (false, &geo.right, [-nu[0], -nu[1]])] {
            match poly.ray_within(q0, dir, m, hint, geo.window) {
                RayHit::At { t, edge } => {
                    let q = [q0[0] + t * dir[0], q0[1] + t * dir[1]];
                    let u = reference.knots.wrap(u);
                    rows.extend(limit_row(u, span, b[0], q, edge, m, true, left));
                }
                RayHit::StartsInside | RayHit::Miss => {}
            }
        }
    }
    Ok(rows)
}

/// How a dense check finds where along the track a spline point is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Hints {
    /// The spline's parameter is the centre line's chord length (splines fitted here).
    Parameter,
    /// Follow the line along the track from a global search at its start (foreign lines).
    Follow,
}

/// Result of a dense check.
#[derive(Debug, Clone)]
pub struct DenseCheck {
    /// Smallest clearance to either edge found, m (negative: outside the track).
    pub min_clearance_m: f64,
    /// Cut rows at local clearance minima below `m + CUT_BAND_M`.
    pub cuts: Vec<LimitRow>,
    /// Where the line may come within `m + CUT_BAND_M` of an edge.
    pub near: NearEdges,
}

/// Where a dense check found that its line may come within `m + CUT_BAND_M` of an edge: the
/// coarse intervals it flagged on either side. Outside them the check's bounds keep the
/// line at least that far from both edges, so nothing there is closer than `m` (within the
/// spans the check covered: a check of live spans says nothing of the others).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct NearEdges {
    /// The first coarse sample's parameter and the spacing.
    t0: f64,
    h: f64,
    closed: bool,
    /// Per coarse interval `[t0 + k h, t0 + (k + 1) h]`: flagged on either side.
    flagged: Vec<bool>,
}

impl NearEdges {
    /// Whether the line may come within `m + CUT_BAND_M` of an edge at parameter `u` (true
    /// everywhere when nothing is known, as for the default).
    pub fn may_be_near(&self, u: f64) -> bool {
        let n = self.flagged.len();
        if n == 0 {
            return true;
        }
        let x = ((u - self.t0) / self.h).floor();
        // a parameter on a coarse sample belongs to both intervals beside it
        let on_sample = (u - self.t0) / self.h == x;
        let at = |k: f64| {
            let k = if self.closed {
                k.rem_euclid(n as f64) as usize
            } else if k < 0.0 {
                0
            } else {
                (k as usize).min(n - 1)
            };
            self.flagged.get(k).copied().unwrap_or(true)
        };
        at(x) || (on_sample && at(x - 1.0))
    }

    /// Approximate heap size, bytes.
    pub fn weight_bytes(&self) -> usize {
        self.flagged.len()
    }
}

/// Segments searched on each side of the previous nearest one while following the line
/// between fine samples (the nearest edge point moves continuously except at a concave
/// vertex, where it jumps to a neighbouring segment).
const TRACK_WINDOW: usize = 2;

/// Coarse samples between full-window searches.
const RESYNC: usize = 8;
/// Segments searched on each side of the previous nearest one between coarse samples.
const COARSE_TRACK_WINDOW: usize = 3;

/// Coarse samples skipped at most after one evaluation (the nearest-segment hints must
/// still be found within the search window afterwards).
pub const MAX_SKIP: usize = 6;

/// The clearance of one spline point to one edge (0: left, 1: right).
#[derive(Debug, Clone, Copy)]
struct SideSample {
    u: f64,
    q: [f64; 2],
    /// Distance to the edge, positive inside the track (infinite: not evaluated).
    clearance: f64,
    /// Nearest edge point.
    edge: [f64; 2],
    /// Whether the nearest edge point is a vertex (where clearance can have a kink).
    at_vertex: bool,
    /// Nearest edge segment.
    seg: usize,
}

/// What a coarse sample keeps of one edge (the flagging needs no more; cuts come from the
/// resampled runs): compact, as a lap holds thousands.
#[derive(Debug, Clone, Copy)]
struct Coarse {
    /// Distance to the edge, positive inside the track (infinite: not evaluated).
    clearance: f64,
    /// Nearest edge segment.
    seg: u32,
    /// Whether the nearest edge point is a vertex.
    at_vertex: bool,
}

/// A coarse sample: both edges.
type Sample = [Coarse; 2];

/// The clearance of spline point `q` (at `u`) to edge `side` near segment `hint`.
fn side_sample(
    geo: &TrackGeometry,
    side: usize,
    u: f64,
    q: [f64; 2],
    hint: usize,
    window: usize,
) -> SideSample {
    let (edge, sign) = if side == 0 {
        (&geo.left, -1.0f64)
    } else {
        (&geo.right, 1.0)
    };
    let near = edge.nearest(q, hint, window);
    SideSample {
        u,
        q,
        clearance: sign * near.signed_left,
        edge: near.point,
        at_vertex: near.t <= 0.0 || near.t >= 1.0,
        seg: near.seg,
    }
}

/// Check `spline` densely against the raw edges with clearance `m`.
///
/// Coarse samples every [`COARSE_M`]. Between two coarse samples the clearance to one edge
/// cannot fall below a bound: where both samples see the interior of the same edge segment,
/// clearance is the distance to that segment's line, whose second derivative along the
/// spline is at most `max |T''|`, so it falls at most `max|T''| h²/8` below the lower sample;
/// elsewhere (a vertex is nearest, where clearance kinks) the Lipschitz bound
/// `(c_a + c_b − max|T'| h)/2` holds. Where one edge is far, the same Lipschitz argument
/// skips that edge's coarse samples (up to [`MAX_SKIP`] of them) whose intervals cannot
/// come below `m + CUT_BAND_M` nor below the smallest clearance found so far: the cuts
/// and the smallest clearance are those of evaluating every sample, at about half the
/// distance queries on a racing line. Only intervals whose bound is below `m + CUT_BAND_M`
/// are resampled, every [`MID_M`], and where a vertex is nearest, every [`FINE_M`]; the
/// same second-order argument bounds the error of the resampled minimum by
/// `max|T''| MID_M²/8` (< 1 mm for |T''| < 0.1 m⁻¹) where an edge segment is nearest, and by
/// `(max|T'|²/d + max|T''|) MID_M²/8` near a vertex at distance d (a resample can step over
/// the few centimetres where the vertex is nearest). Outside the track the clearance (minus
/// the distance) has kinks where the nearest segment switches, minima that the resampling
/// only brackets, to within `max|T'| MID_M/2`. `tests/it/loop_dense_check.rs` holds it to
/// these bounds against every 1 cm sample.
pub fn dense_check(
    spline: &Spline,
    geo: &TrackGeometry,
    m: f64,
    hints: Hints,
    clock: &Clock,
) -> Result<DenseCheck> {
    dense_check_spans(spline, geo, m, hints, None, clock)
}

/// Whether parameter `u` lies on a knot span that `live` flags (by span index), or `live` is
/// absent (every span is): a section optimization moves the spline only on the spans of its
/// free control points.
pub fn on_live_span(live: Option<&[bool]>, knots: &Knots, u: f64) -> bool {
    live.is_none_or(|l| l[knots.span(knots.wrap(u))])
}

/// [`dense_check`] of only the knot spans flagged in `live` (by span index), when given
/// ([`on_live_span`]).
pub fn dense_check_spans(
    spline: &Spline,
    geo: &TrackGeometry,
    m: f64,
    hints: Hints,
    live: Option<&[bool]>,
    clock: &Clock,
) -> Result<DenseCheck> {
    let poly = PolySpline::new(spline);
    let (d1_max, d2_max) = poly.derivative_bounds();
    let t0 = spline.knots.start();
    let period = spline.knots.period();
    let n = (period / COARSE_M).ceil() as usize;
    let h = period / n as f64;
    let closed = spline.knots.is_periodic();
    // n intervals: between n samples around a closed line, n + 1 along an open one
    let next = |k: usize| {
        if k + 1 < n || !closed {
            k + 1
        } else {
            0
        }
    };
    let mut min_cl = f64::INFINITY;
    let mut coarse: Vec<Sample> = Vec::with_capacity(n + 1);
    let mut prev = None;
    let mut tracked = [0usize; 2];
    let mut resync = [true; 2];
    // per side: coarse samples before this index are known clear without evaluation, and
    // how many were skipped since the side was last evaluated
    let mut clear_until = [0usize; 2];
    let mut skipped = [0usize; 2];
    // the knot span of the last evaluation (samples walk along the curve)
    let mut cursor = spline.knots.spans().start;
    let dead = |u: f64| !on_live_span(live, &spline.knots, u);
    let far = Coarse {
        clearance: f64::INFINITY,
        seg: 0,
        at_vertex: false,
    };
    for k in 0..n + usize::from(!closed) {
        clock.check_every(k)?;
        let u = t0 + k as f64 * h;
        // a sample whose intervals lie in spans that cannot move: never flagged
        if dead(u) && dead(u - h) && dead(u + h) {
            coarse.push([far; 2]);
            resync = [true; 2];
            continue;
        }
        let q = poly.eval_from(u, &mut cursor).p;
        if hints == Hints::Follow {
            // follow at every sample, skipped or not: a hint left behind by a run of skips
            // longer than the search window loses the line for good
            prev = Some(geo.locate(q, prev));
        }
        let mut both = [far; 2];
        let mut centre = None;
        for side in 0..2 {
            if k < clear_until[side] {
                skipped[side] += 1;
                continue;
            }
            // a full-window search every RESYNC samples, tracking the nearest segment in
            // between (over a window grown by the samples skipped)
            let (start, window) = if resync[side] || k % RESYNC == 0 {
                let hint = *centre.get_or_insert_with(|| match hints {
                    Hints::Parameter => geo.hint(u),
                    Hints::Follow => prev.unwrap_or(0),
                });
                (hint, geo.window)
            } else {
                (
                    tracked[side],
                    ((COARSE_TRACK_WINDOW + skipped[side]) * geo.segs_per_m + geo.loop_segs)
                        .min(geo.window),
                )
            };
            resync[side] = false;
            skipped[side] = 0;
            let sm = side_sample(geo, side, u, q, start, window);
            tracked[side] = sm.seg;
            min_cl = min_cl.min(sm.clearance);
            // skip ahead on this side: clearance is 1-Lipschitz in position, so the line
            // stays at least c − max|T'|·δ from this edge δ of parameter away; the coarse
            // samples whose intervals stay above m + CUT_BAND_M (and above the smallest
            // clearance found so far, which therefore comes out as with every sample)
            // need no evaluation
            let floor = (m + CUT_BAND_M).max(min_cl);
            let ahead = ((sm.clearance - floor) / (d1_max * h)).floor() - 1.0;
            if ahead >= 1.0 {
                clear_until[side] = k + 1 + (ahead as usize).min(MAX_SKIP);
            }
            both[side] = Coarse {
                clearance: sm.clearance,
                seg: sm.seg as u32,
                at_vertex: sm.at_vertex,
            };
        }
        coarse.push(both);
    }
    // interval k runs from coarse sample k to k+1 (wrapping)
    let smooth_drop = d2_max * h * h / 8.0;
    let flagged = |k: usize, side: usize| {
        let (a, b) = (&coarse[k][side], &coarse[next(k)][side]);
        let (ca, cb) = (a.clearance, b.clearance);
        if !(ca.is_finite() && cb.is_finite()) {
            // skipped or dead at either end: clear over the interval
            return false;
        }
        let bound = if a.seg == b.seg && !a.at_vertex && !b.at_vertex {
            ca.min(cb) - smooth_drop
        } else {
            // any feature, a vertex included: d'' ≤ |T'|²/d + |T''| for the distance to a
            // point, with d bounded below on the interval by the Lipschitz bound
            let lipschitz = 0.5 * (ca + cb - d1_max * h);
            let curv = d1_max * d1_max / lipschitz.max(1e-3) + d2_max;
            lipschitz.max(ca.min(cb) - curv * h * h / 8.0)
        };
        bound < m + CUT_BAND_M
    };
    let mut cuts = Vec::new();
    let mid_sub = (h / MID_M).ceil() as usize;
    let fine_sub = (MID_M / FINE_M).ceil() as usize;
    let hm = h / mid_sub as f64;
    // segments the nearest edge point can pass between two resamples: the point moves at
    // most max|T'|·hm, and the nearest point on an outside edge moves faster than it (by
    // (r + w)/r in a corner of radius r), so twice that many, at the centre line's density
    // beyond the fixed TRACK_WINDOW (on a 1 m circle of 200 points, 0.25 m is 8 segments:
    // the fixed window alone lost the edge; on a full-size circuit this adds nothing)
    let run_window = (TRACK_WINDOW
        + (2.0 * d1_max * hm * geo.segs_per_m as f64).floor() as usize
        + geo.loop_segs)
        .min(geo.window);
    let mut run: Vec<SideSample> = Vec::new();
    let mut near = vec![false; n];
    // each edge on its own: its runs of flagged intervals, resampled
    for side in 0..2 {
        let flags: Vec<bool> = (0..n).map(|k| flagged(k, side)).collect();
        near.iter_mut().zip(&flags).for_each(|(a, &f)| *a |= f);
        let start = if closed {
            (0..n).find(|&k| !flags[k]).unwrap_or(0)
        } else {
            0
        };
        let mut i = 0;
        while i < n {
            if !flags[(start + i) % n] {
                i += 1;
                continue;
            }
            clock.check()?;
            // a run of flagged intervals from coarse sample `first` to `start + i`; the
            // first was evaluated on this side (a flagged interval's ends were), so its
            // nearest segment starts the tracking
            let first = start + i;
            while i < n && flags[(start + i) % n] {
                i += 1;
            }
            let steps = (start + i - first) * mid_sub;
            let u_start = t0 + first as f64 * h;
            run.clear();
            let mut hint = coarse[first % n][side].seg as usize;
            let mut sample = |u: f64, hint: &mut usize, run: &mut Vec<SideSample>| {
                let q = poly.eval_from(u, &mut cursor).p;
                let sm = side_sample(geo, side, u, q, *hint, run_window);
                *hint = sm.seg;
                run.push(sm);
            };
            for f in 0..=steps {
                clock.check_every(f)?;
                let u = u_start + f as f64 * hm;
                sample(u, &mut hint, &mut run);
                let len = run.len();
                if len >= 2 && (run[len - 1].at_vertex || run[len - 2].at_vertex) {
                    // refine the last mid interval where a vertex is nearest
                    let last = run.pop().unwrap();
                    let mut h2 = hint;
                    for g in 1..fine_sub {
                        sample(u - hm + g as f64 * hm / fine_sub as f64, &mut h2, &mut run);
                    }
                    run.push(last);
                }
            }
            for j in 0..run.len() {
                let v = run[j].clearance;
                min_cl = min_cl.min(v);
                let lo = j == 0 || run[j - 1].clearance >= v;
                let hi = j + 1 == run.len() || run[j + 1].clearance > v;
                if lo && hi && v < m + CUT_BAND_M {
                    let sm = &run[j];
                    let u = spline.knots.wrap(sm.u);
                    let (span, b) = spline.knots.basis(u);
                    cuts.extend(limit_row(
                        u,
                        span,
                        b[0],
                        sm.q,
                        sm.edge,
                        m,
                        v > 0.0,
                        side == 0,
                    ));
                }
            }
        }
    }
    Ok(DenseCheck {
        min_clearance_m: min_cl,
        cuts,
        near: NearEdges {
            t0,
            h,
            closed,
            flagged: near,
        },
    })
}
