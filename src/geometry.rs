//! The track's raw edges and distances to them (FORMULATION.md §3).
//!
//! The input centre polyline `p_i` with left normals `ν_i` (from the central difference
//! `p_{i+1} − p_{i−1}`) gives the left edge `p_i + w_left,i ν_i` and the right edge
//! `p_i − w_right,i ν_i` (an edge's loops inside corners tighter than the width are cut off,
//! [`trim_loops`]). The queries are *local*: they look only at segments within a window of
//! the index a caller hints at (from the reference parameter, which is the centre line's
//! chord length), so a self-crossing track (Suzuka's bridge) never sees the other branch;
//! only [`TrackGeometry::locate`] without a previous index searches the whole track.

use crate::clock::Clock;
use crate::error::Result;
use crate::track::Track;

type V2 = [f64; 2];

#[inline]
fn sub(a: V2, b: V2) -> V2 {
    [a[0] - b[0], a[1] - b[1]]
}
#[inline]
fn dot(a: V2, b: V2) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}
#[inline]
fn cross(a: V2, b: V2) -> f64 {
    a[0] * b[1] - a[1] * b[0]
}
#[inline]
fn left_normal(d: V2) -> V2 {
    let l = d[0].hypot(d[1]);
    [-d[1] / l, d[0] / l]
}

/// The nearest point of a polyline to a query point.
#[derive(Debug, Clone, Copy)]
pub struct Nearest {
    /// Signed distance, positive when the query point is left of the polyline's direction.
    pub signed_left: f64,
    /// The nearest point on the polyline.
    pub point: V2,
    /// Segment index (from vertex `seg` to `seg + 1`).
    pub seg: usize,
    /// Position along the segment in [0, 1].
    pub t: f64,
}

/// Where a ray first comes within a distance of a polyline.
#[derive(Debug, Clone, Copy)]
pub enum RayHit {
    /// At `t` along the ray; `edge` is the polyline point at that distance.
    At {
        /// Distance along the ray.
        t: f64,
        /// Nearest polyline point to the hit.
        edge: V2,
    },
    /// The ray's origin is already within the distance.
    StartsInside,
    /// No segment in the window is reached.
    Miss,
}

/// A polyline, closed (the segment from the last vertex back to the first included) or open.
#[derive(Debug, Clone)]
pub struct Polyline {
    /// Vertices.
    pub pts: Vec<V2>,
    /// Whether the last vertex joins the first.
    pub closed: bool,
    /// Per segment: its start `p_k`, its vector `p_{k+1} − p_k`, `1 / |p_{k+1} − p_k|²`, its
    /// length and the length's inverse (one record, read in one go by the loops).
    segs: Vec<[f64; 7]>,
}

impl Polyline {
    /// A closed polyline through `pts` (no repeated closing point; consecutive points distinct).
    pub fn new(pts: Vec<V2>) -> Polyline {
        Polyline::with_closed(pts, true)
    }

    /// A closed or open polyline through `pts`.
    pub fn with_closed(pts: Vec<V2>, closed: bool) -> Polyline {
        let n = pts.len();
        let segs = (0..n)
            .map(|k| {
                let d = sub(pts[(k + 1) % n], pts[k]);
                let len = dot(d, d).sqrt();
                [
                    pts[k][0],
                    pts[k][1],
                    d[0],
                    d[1],
                    1.0 / dot(d, d),
                    len,
                    1.0 / len,
                ]
            })
            .collect();
        Polyline { pts, closed, segs }
    }

    /// Segments `hint − window ..= hint + window`: wrapping when closed, clipped to the
    /// polyline when open.
    fn window(&self, hint: usize, window: usize) -> impl Iterator<Item = usize> {
        let n = self.pts.len();
        let (first, count) = self.window_range(hint, window);
        (0..count).scan(first, move |k, _| {
            let cur = *k;
            *k = if cur + 1 == n { 0 } else { cur + 1 };
            Some(cur)
        })
    }

    /// The first segment and the number of segments of a window.
    fn window_range(&self, hint: usize, window: usize) -> (usize, usize) {
        let n = self.pts.len();
        if self.closed {
            // the start without a division when the hint is in range (the usual case), then
            // a wrapping increment (a division per segment cost more than the distance)
            let count = (2 * window + 1).min(n);
            let first = if hint < n && window < n {
                if hint >= window {
                    hint - window
                } else {
                    hint + n - window
                }
            } else {
                (hint % n + n - window % n) % n
            };
            (first, count)
        } else {
            let lo = hint.saturating_sub(window).min(n - 2);
            (lo, (hint + window).clamp(lo, n - 2) - lo + 1)
        }
    }

    /// Whether a segment ends at vertex `k` (always when closed; not at the first vertex of
    /// an open polyline).
    fn has_prev(&self, k: usize) -> bool {
        self.closed || k > 0
    }

    /// Whether a segment follows segment `k` (not after the last one of an open polyline).
    fn has_next(&self, k: usize) -> bool {
        self.closed || k + 2 < self.pts.len()
    }

    fn seg(&self, k: usize) -> (V2, V2) {
        let n = self.pts.len();
        let k = if k < n { k } else { k % n };
        (self.pts[k], self.pts[if k + 1 == n { 0 } else { k + 1 }])
    }

    /// Nearest point among segments `hint − window ..= hint + window`.
    pub fn nearest(&self, q: V2, hint: usize, window: usize) -> Nearest {
        let n = self.pts.len();
        let (first, count) = self.window_range(hint, window);
        // the window as at most two contiguous runs of segments (it may wrap)
        let head = count.min(n - first);
        let (mut d2, mut k, mut t) = (f64::INFINITY, 0usize, 0.0f64);
        for (lo, len) in [(first, head), (0, count - head)] {
            let segs = &self.segs[lo..lo + len];
            for (i, sg) in segs.iter().enumerate() {
                let (ax, ay, dx, dy, inv) = (sg[0], sg[1], sg[2], sg[3], sg[4]);
                let ti = (((q[0] - ax) * dx + (q[1] - ay) * dy) * inv).clamp(0.0, 1.0);
                let (ex, ey) = (q[0] - ax - ti * dx, q[1] - ay - ti * dy);
                let di = ex * ex + ey * ey;
                // selects, not a branch: which segment is nearer is not predictable
                let better = di < d2;
                d2 = if better { di } else { d2 };
                k = if better { lo + i } else { k };
                t = if better { ti } else { t };
            }
        }
        let sg = &self.segs[k];
        let p = [sg[0] + t * sg[2], sg[1] + t * sg[3]];
        let (a, b) = self.seg(k);
        // the sign from the segment, or at a vertex from the pseudo-normal of both segments
        let side = if t <= 0.0 && self.has_prev(k) {
            let (pa, _) = self.seg(if k == 0 { n - 1 } else { k - 1 });
            let nrm = left_normal(sub(a, pa));
            let nrm2 = left_normal(sub(b, a));
            dot(sub(q, a), [nrm[0] + nrm2[0], nrm[1] + nrm2[1]])
        } else if t >= 1.0 && self.has_next(k) {
            let (_, nb) = self.seg(k + 1);
            let nrm = left_normal(sub(b, a));
            let nrm2 = left_normal(sub(nb, b));
            dot(sub(q, b), [nrm[0] + nrm2[0], nrm[1] + nrm2[1]])
        } else {
            cross(sub(b, a), sub(q, a))
        };
        let d = d2.sqrt();
        Nearest {
            signed_left: if side < 0.0 { -d } else { d },
            point: p,
            seg: k,
            t,
        }
    }

    /// First point along `origin + t·dir` (`dir` a unit vector, `t ≥ 0`) whose distance to
    /// a segment in the window falls to `dist`: the entry into the union of capsules of
    /// radius `dist` around the segments.
    pub fn ray_within(&self, origin: V2, dir: V2, dist: f64, hint: usize, window: usize) -> RayHit {
        let mut best: Option<(f64, V2)> = None;
        let mut consider = |t: f64, e: V2| {
            if best.is_none_or(|(bt, _)| t < bt) {
                best = Some((t, e));
            }
        };
        for k in self.window(hint, window) {
            let (a, b) = self.seg(k);
            let (fa, fb) = (sub(origin, a), sub(origin, b));
            // a segment wholly on one side of the ray's line, farther than `dist` (with a
            // margin far above rounding), has a capsule the line never enters, so neither
            // the ray nor its origin: nothing to consider (most of a window's segments run
            // beside the ray, not across it)
            let (ca, cb) = (cross(dir, fa), cross(dir, fb));
            if ca * cb > 0.0 && ca.abs().min(cb.abs()) > dist + RAY_MARGIN_M {
                continue;
            }
            let sg = &self.segs[k];
            let (len, inv_len) = (sg[5], sg[6]);
            let e = [sg[2] * inv_len, sg[3] * inv_len];
            let nrm = [-e[1], e[0]];
            // inside the capsule already?
            let along = dot(fa, e);
            let h0 = dot(fa, nrm);
            let inside_slab = (0.0..=len).contains(&along) && h0.abs() < dist;
            let inside_caps = dot(fa, fa) < dist * dist || dot(fb, fb) < dist * dist;
            if inside_slab || inside_caps {
                return RayHit::StartsInside;
            }
            for c in [a, b] {
                let f = sub(origin, c);
                let bb = dot(dir, f);
                let disc = bb * bb - (dot(f, f) - dist * dist);
                if disc >= 0.0 {
                    let t = -bb - disc.sqrt();
                    if t >= 0.0 {
                        consider(t, c);
                    }
                }
            }
            let side = if h0 >= 0.0 { 1.0 } else { -1.0 };
            let rate = dot(nrm, dir);
            if side * rate < 0.0 {
                let t = (side * dist - h0) / rate;
                let hit = [origin[0] + t * dir[0], origin[1] + t * dir[1]];
                let s = dot(sub(hit, a), e);
                if t >= 0.0 && (0.0..=len).contains(&s) {
                    consider(t, [a[0] + s * e[0], a[1] + s * e[1]]);
                }
            }
        }
        match best {
            Some((t, edge)) => RayHit::At { t, edge },
            None => RayHit::Miss,
        }
    }
}

/// Clearance of a point to both raw edges.
#[derive(Debug, Clone, Copy)]
pub struct Clearance {
    /// Distance to the left edge, positive inside the track.
    pub left: f64,
    /// Distance to the right edge, positive inside the track.
    pub right: f64,
}

impl Clearance {
    /// The smaller of the two.
    pub fn min(&self) -> f64 {
        self.left.min(self.right)
    }
}

/// The input centre polyline, its widths and both raw edges, with chord-length stations.
#[derive(Debug, Clone)]
pub struct TrackGeometry {
    /// Centre polyline.
    pub centre: Polyline,
    /// Left edge polyline.
    pub left: Polyline,
    /// Right edge polyline.
    pub right: Polyline,
    /// Width to the left edge at each vertex.
    pub w_left: Vec<f64>,
    /// Width to the right edge at each vertex.
    pub w_right: Vec<f64>,
    /// Chord length at each vertex (`chord[0] = 0`).
    pub chord: Vec<f64>,
    /// Closed chord length.
    pub period: f64,
    /// Segments searched on each side of a hinted index.
    pub window: usize,
    /// Segments a point moving 1 m along the line can pass (1 where they are 1 m or longer).
    pub segs_per_m: usize,
    /// Segments of the longest loop cut from an edge (0 if none): the cut vertices sit close
    /// together, so tracking along an edge must be able to step over that many at once.
    pub loop_segs: usize,
}

/// `u` modulo `period`, out of line: inlined, the compiler computes the floating remainder
/// (a library call) on every query and selects it away.
#[cold]
#[inline(never)]
fn rem_period(u: f64, period: f64) -> f64 {
    u.rem_euclid(period)
}

/// Where segment `p → p + r` crosses segment `q → q + v` (inside both, or the first's end on
/// the second's start).
fn crossing(p: V2, r: V2, q: V2, v: V2) -> Option<V2> {
    let den = cross(r, v);
    if den.abs() <= 1e-12 * (dot(r, r) * dot(v, v)).sqrt() {
        return None;
    }
    let d = sub(q, p);
    let (s, t) = (cross(d, v) / den, cross(d, r) / den);
    // the first segment's end may touch the second's start (a crossing exactly at vertices)
    let (e, f) = (1e-9, 1.0 + 1e-9);
    (s > e && s < f && t > -e && t < 1.0 - e).then(|| [p[0] + s * r[0], p[1] + s * r[1]])
}

/// Whether some segment of `edge` points against the matching centre-line segment (where
/// the edge folds over itself inside a corner tighter than the width).
fn runs_backwards(edge: &[V2], centre: &[V2], closed: bool) -> bool {
    let n = edge.len();
    let segs = if closed { n } else { n.saturating_sub(1) };
    (0..segs).any(|k| {
        let j = (k + 1) % n;
        dot(sub(edge[j], edge[k]), sub(centre[j], centre[k])) <= 0.0
    })
}

/// Cut the loops out of an edge polyline where it crosses itself within `reach` segments.
///
/// On the inside of a corner tighter than the width (a radius below `w`, as on the 1:13
/// F1TENTH copies of the TUM circuits with their 1.1 m half widths), the offset points run
/// backwards and the edge forms a swallowtail; the drivable region's edge is the polyline
/// with the loop cut off at the crossing. Indices stay those of the centre line: the loop's
/// vertices move onto the trimmed path, the first to the crossing point and the others evenly
/// along the rest of the segment the crossing lies on. Repeats until no local crossing is
/// left (at most a few passes). Returns the segment count of the longest loop cut (0: none),
/// or the deadline error once `clock`'s deadline has passed.
///
/// Each segment `p → p1` looks for its farthest crossing among the `reach` after it, from
/// the farthest down, but steps over the segments that cannot reach it: a segment whose
/// path along the polyline to vertex `q` is shorter than `|q − p| − |p1 − p|` lies wholly
/// farther than `|p1 − p|` from `p`. On an edge without loops that leaves a few tests a
/// segment instead of `reach`, which grows with the point density (100 000 points on Monza
/// made it 760, and the search 1.8 s long).
pub fn trim_loops(pts: &mut [V2], closed: bool, reach: usize, clock: &Clock) -> Result<usize> {
    trim_loops_by(pts, closed, reach, clock, farthest_crossing)
}

/// [`trim_loops`] with `search` finding segment `i`'s farthest crossing among the segments
/// `i + 2 ..= last` (indices past the end wrap), given the path lengths `along` from vertex 0
/// to each vertex (twice around a closed polyline).
fn trim_loops_by(
    pts: &mut [V2],
    closed: bool,
    reach: usize,
    clock: &Clock,
    search: impl Fn(&[V2], &[f64], bool, usize, usize) -> Option<(usize, V2)>,
) -> Result<usize> {
    let n = pts.len();
    let segs = if closed { n } else { n.saturating_sub(1) };
    let mut cuts = 0;
    let mut longest = 0;
    // a cut only shortens the path, so lengths measured before it overstate the path after
    // it, which only makes the step-over skip less
    let mut along: Vec<f64> = Vec::new();
    for _pass in 0..4 {
        let before = cuts;
        along.clear();
        along.push(0.0);
        let vertices = if closed { 2 * n } else { n.saturating_sub(1) };
        for k in 0..vertices {
            let d = sub(pts[(k + 1) % n], pts[k % n]);
            along.push(along[k] + dot(d, d).sqrt());
        }
        let mut i = 0;
        while i < segs {
            // a segment tests up to `reach` others: the deadline is checked every
            // CHECK_EVERY segments, not only once a pass
            clock.check_every(i)?;
            // the farthest crossing within reach cuts the largest loop
            let last = if closed {
                i + reach
            } else {
                (i + reach).min(segs - 1)
            };
            match search(pts, &along, closed, i, last) {
                Some((j, x)) => {
                    cut_loop(pts, i, j, x);
                    cuts += 1;
                    longest = longest.max(j - i);
                    i = j;
                }
                None => i += 1,
            }
        }
        if cuts == before {
            break;
        }
    }
    Ok(longest)
}

/// Segment `i`'s farthest crossing among segments `i + 2 ..= last`, from the farthest down,
/// stepping over the segments too far from it to cross (see [`trim_loops`]).
fn farthest_crossing(
    pts: &[V2],
    along: &[f64],
    closed: bool,
    i: usize,
    last: usize,
) -> Option<(usize, V2)> {
    let n = pts.len();
    let (p, p1) = (pts[i], pts[(i + 1) % n]);
    let r = sub(p1, p);
    let len = dot(r, r).sqrt();
    let mut j = last;
    while j >= i + 2 {
        if closed && j + 1 >= i + n {
            j -= 1;
            continue;
        }
        let (q, q1) = (pts[j % n], pts[(j + 1) % n]);
        if let Some(x) = crossing(p, r, q, sub(q1, q)) {
            return Some((j, x));
        }
        // the segments before j whose path to q is shorter than `gap` stay farther than
        // `len` from p: the next one that may cross is the last beyond it
        let d = sub(q, p);
        let dist = dot(d, d).sqrt();
        let gap = dist - len - TRIM_MARGIN * (1.0 + dist + len);
        if gap > 0.0 {
            let limit = along[j] - gap;
            let k = along[i + 2..j].partition_point(|&a| a <= limit);
            if k == 0 {
                return None;
            }
            j = i + 1 + k;
        } else {
            j -= 1;
        }
    }
    None
}

/// Cut the loop from segment `i` to segment `j > i` (indices wrap) that cross at `x`: the
/// loop's vertices `i + 1 ..= j` move onto the trimmed path, the first to `x` and the others
/// evenly along `x → p_{j+1}`.
fn cut_loop(pts: &mut [V2], i: usize, j: usize, x: V2) {
    let n = pts.len();
    let end = pts[(j + 1) % n];
    let c = j - i;
    for k in 0..c {
        let f = k as f64 / c as f64;
        pts[(i + 1 + k) % n] = [x[0] + f * (end[0] - x[0]), x[1] + f * (end[1] - x[1])];
    }
}

/// The slack of [`trim_loops`]' step-over bound, as a fraction of 1 m plus the distances it
/// compares: far above their rounding and [`crossing`]'s tolerances (1e-9 of a segment),
/// far below a segment.
const TRIM_MARGIN: f64 = 1e-7;

/// How much farther than the capsule radius from a ray's line a segment must lie for
/// [`Polyline::ray_within`] to pass over it without solving for the entry, m: far above the
/// rounding of the distances (1e-9 m at UTM-sized coordinates), far below any clearance.
const RAY_MARGIN_M: f64 = 1e-6;

/// Half-width of the local search window, m of centre line on a full-size track (times the
/// track's length scale).
const WINDOW_M: f64 = 20.0;

impl TrackGeometry {
    /// Build from a checked track, or the deadline error once `clock`'s deadline has passed
    /// (cutting an edge's loops costs up to `n · reach` segment tests).
    pub fn new(track: &Track, clock: &Clock) -> Result<TrackGeometry> {
        let pts: Vec<V2> = track.points().iter().map(|p| [p.x_m, p.y_m]).collect();
        let n = pts.len();
        let mut left = Vec::with_capacity(n);
        let mut right = Vec::with_capacity(n);
        let closed = track.is_closed();
        for i in 0..n {
            // central differences; one-sided at the ends of an open track
            let (a, b) = match (closed, i) {
                (false, 0) => (pts[0], pts[1]),
                (false, i) if i == n - 1 => (pts[n - 2], pts[n - 1]),
                _ => (pts[(i + n - 1) % n], pts[(i + 1) % n]),
            };
            let nrm = left_normal(sub(b, a));
            let p = &track.points()[i];
            left.push([
                pts[i][0] + p.w_tr_left_m * nrm[0],
                pts[i][1] + p.w_tr_left_m * nrm[1],
            ]);
            right.push([
                pts[i][0] - p.w_tr_right_m * nrm[0],
                pts[i][1] - p.w_tr_right_m * nrm[1],
            ]);
        }
        let (chord, period) = if closed {
            crate::spline::fit::chord_params(&pts)
        } else {
            crate::spline::fit::chord_params_open(&pts)
        };
        let mean = period / n as f64;
        let base = ((WINDOW_M * track.length_scale() / mean).ceil() as usize + 2)
            .min(n / 2 - 1)
            .max(1);
        // a loop spans about the corner's length plus twice the width
        let w_max = track
            .points()
            .iter()
            .map(|p| p.w_tr_left_m.max(p.w_tr_right_m))
            .fold(0.0, f64::max);
        let reach = (base + (4.0 * w_max / mean).ceil() as usize).min(n / 4);
        // a loop needs a stretch of edge that runs against the centre line: the O(n) test
        // spares the O(n · reach) search on the (usual) tracks without one
        let trim = |edge: &mut Vec<V2>| {
            if runs_backwards(edge, &pts, closed) {
                trim_loops(edge, closed, reach, clock)
            } else {
                Ok(0)
            }
        };
        let loop_segs = trim(&mut left)?.max(trim(&mut right)?);
        let window = (base + loop_segs).min(n / 2 - 1).max(1);
        let segs_per_m = (1.0 / mean).ceil().max(1.0) as usize;
        Ok(TrackGeometry {
            w_left: track.points().iter().map(|p| p.w_tr_left_m).collect(),
            w_right: track.points().iter().map(|p| p.w_tr_right_m).collect(),
            centre: Polyline::with_closed(pts, closed),
            left: Polyline::with_closed(left, closed),
            right: Polyline::with_closed(right, closed),
            chord,
            period,
            window,
            segs_per_m,
            loop_segs,
        })
    }

    /// The vertex index whose chord station precedes `u` (wrapped into the period).
    pub fn hint(&self, u: f64) -> usize {
        let u = if self.centre.closed {
            if (0.0..self.period).contains(&u) {
                u
            } else {
                rem_period(u, self.period)
            }
        } else {
            u.clamp(0.0, self.period)
        };
        (self.chord.partition_point(|&c| c <= u).max(1) - 1).min(self.chord.len() - 1)
    }

    /// Clearance of `q` to both edges near `hint`.
    pub fn clearance(&self, q: V2, hint: usize) -> Clearance {
        Clearance {
            left: -self.left.nearest(q, hint, self.window).signed_left,
            right: self.right.nearest(q, hint, self.window).signed_left,
        }
    }

    /// Signed offset of `q` from the centre polyline (positive left) and the interpolated
    /// widths `(w_left, w_right)` there.
    pub fn offset(&self, q: V2, hint: usize) -> (f64, f64, f64) {
        let c = self.centre.nearest(q, hint, self.window);
        let n = self.w_left.len();
        let (i, j) = (c.seg, (c.seg + 1) % n);
        let wl = self.w_left[i] * (1.0 - c.t) + self.w_left[j] * c.t;
        let wr = self.w_right[i] * (1.0 - c.t) + self.w_right[j] * c.t;
        (c.signed_left, wl, wr)
    }

    /// The centre vertex nearest `q`: over the whole track when `prev` is `None`, else
    /// within the window around `prev` (for following a foreign line along the track).
    pub fn locate(&self, q: V2, prev: Option<usize>) -> usize {
        let pts = &self.centre.pts;
        let n = pts.len();
        // the candidates as at most two contiguous runs, in the order p − window, …,
        // p + window (around a closed centre line), without a division per vertex
        let (first, count) = match prev {
            None => (0, n),
            Some(p) if self.centre.closed && n > 0 => (
                (p % n + n - self.window % n) % n,
                (2 * self.window + 1).min(n),
            ),
            Some(p) => {
                let lo = p.saturating_sub(self.window);
                (lo, (p + self.window + 1).min(n).saturating_sub(lo))
            }
        };
        let head = count.min(n.saturating_sub(first));
        let runs = [first..first + head, 0..count - head];
        // the first nearest, as `min_by` gives it
        let mut best: Option<(usize, f64)> = None;
        for i in runs.into_iter().flatten() {
            let d = sub(q, pts[i]);
            let d2 = dot(d, d);
            if best.is_none_or(|(_, b)| d2.total_cmp(&b).is_lt()) {
                best = Some((i, d2));
            }
        }
        best.map_or(0, |(i, _)| i)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square() -> Polyline {
        Polyline::new(vec![[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    }

    #[test]
    fn nearest_is_signed_left_positive() {
        let p = square(); // counter-clockwise: inside is left
        let a = p.nearest([5.0, 2.0], 0, 1);
        assert!((a.signed_left - 2.0).abs() < 1e-12);
        let b = p.nearest([5.0, -3.0], 0, 1);
        assert!((b.signed_left + 3.0).abs() < 1e-12);
        let c = p.nearest([-1.0, -1.0], 0, 1); // outside a convex corner
        assert!((c.signed_left + 2f64.sqrt()).abs() < 1e-12);
    }

    /// The search [`trim_loops`] made before it stepped over segments: every segment within
    /// reach is tested, from the farthest down.
    fn every_segment_crossing(
        pts: &[V2],
        _along: &[f64],
        closed: bool,
        i: usize,
        last: usize,
    ) -> Option<(usize, V2)> {
        let n = pts.len();
        let (p, p1) = (pts[i], pts[(i + 1) % n]);
        let r = sub(p1, p);
        (i + 2..=last)
            .rev()
            .filter(|&j| !(closed && j + 1 >= i + n))
            .find_map(|j| {
                let (q, q1) = (pts[j % n], pts[(j + 1) % n]);
                crossing(p, r, q, sub(q1, q)).map(|x| (j, x))
            })
    }

    #[test]
    fn stepping_over_far_segments_cuts_the_loops_testing_every_segment_cuts() {
        // the left edge of a wavy closed track whose corners are tighter than its width
        // (swallowtails of every size) and of an open stretch of it, at several densities
        // and reaches, against the search that tests every segment: the same points
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut rand = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut loops = 0;
        for case in 0..24 {
            let n = 60 + 40 * (case % 6);
            let (a, k, w) = (3.0 + 4.0 * rand(), 3 + case % 5, 4.0 + 6.0 * rand());
            let centre: Vec<V2> = (0..n)
                .map(|i| {
                    let t = std::f64::consts::TAU * i as f64 / n as f64;
                    let rad = 40.0 + a * (k as f64 * t).sin() + 0.3 * rand();
                    [rad * t.cos(), rad * t.sin()]
                })
                .collect();
            let edge: Vec<V2> = (0..n)
                .map(|i| {
                    let (pa, pb) = (centre[(i + n - 1) % n], centre[(i + 1) % n]);
                    let nrm = left_normal(sub(pb, pa));
                    [centre[i][0] + w * nrm[0], centre[i][1] + w * nrm[1]]
                })
                .collect();
            for closed in [true, false] {
                for reach in [n / 8, n / 4] {
                    let (mut ours, mut theirs) = (edge.clone(), edge.clone());
                    let got = trim_loops(&mut ours, closed, reach, &Clock::new(None)).unwrap();
                    let want = trim_loops_by(
                        &mut theirs,
                        closed,
                        reach,
                        &Clock::new(None),
                        every_segment_crossing,
                    )
                    .unwrap();
                    assert_eq!(got, want, "case {case} closed {closed} reach {reach}");
                    assert_eq!(ours, theirs, "case {case} closed {closed} reach {reach}");
                    loops += usize::from(want > 0);
                }
            }
        }
        // the cases do have loops to cut
        assert!(loops > 20, "{loops}");
    }

    #[test]
    fn a_local_loop_is_cut_at_its_crossing_and_the_vertex_count_kept() {
        // along +x, up, back left and down across the first segment, then on to the right
        let mut pts = vec![
            [0.0, 0.0],
            [1.0, 0.0],
            [2.0, 0.0],
            [2.0, 1.0],
            [1.5, 1.0],
            [1.5, -1.0],
            [3.0, -1.0],
            [4.0, -1.0],
        ];
        assert_eq!(
            trim_loops(&mut pts, false, 5, &Clock::new(None)).unwrap(),
            3
        );
        assert_eq!(pts.len(), 8);
        let close = |a: V2, b: V2| (a[0] - b[0]).abs() < 1e-12 && (a[1] - b[1]).abs() < 1e-12;
        // segment 1 crosses segment 4 at (1.5, 0): vertices 2..=4 move onto (1.5, 0) → (1.5, −1)
        assert!(close(pts[2], [1.5, 0.0]));
        assert!(close(pts[3], [1.5, -1.0 / 3.0]));
        assert!(close(pts[4], [1.5, -2.0 / 3.0]));
        assert!(close(pts[5], [1.5, -1.0]) && close(pts[1], [1.0, 0.0]));
        // nothing left to cut; a simple polyline is untouched
        assert_eq!(
            trim_loops(&mut pts, false, 5, &Clock::new(None)).unwrap(),
            0
        );
        let mut sq = square().pts;
        let before = sq.clone();
        assert_eq!(trim_loops(&mut sq, true, 2, &Clock::new(None)).unwrap(), 0);
        assert_eq!(sq, before);
    }

    #[test]
    fn ray_enters_the_capsule_at_the_offset_distance() {
        let p = square();
        match p.ray_within([5.0, 5.0], [0.0, -1.0], 1.0, 0, 1) {
            RayHit::At { t, edge } => {
                assert!((t - 4.0).abs() < 1e-12);
                assert!((edge[0] - 5.0).abs() < 1e-12 && edge[1].abs() < 1e-12);
            }
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            p.ray_within([5.0, 0.5], [0.0, 1.0], 1.0, 0, 1),
            RayHit::StartsInside
        ));
    }

    /// The distance from `q` to the nearest segment of open polyline `pts`.
    fn distance_to(pts: &[V2], q: V2) -> f64 {
        pts.windows(2)
            .map(|w| {
                let (a, d) = (w[0], sub(w[1], w[0]));
                let t = (dot(sub(q, a), d) / dot(d, d)).clamp(0.0, 1.0);
                let e = sub(q, [a[0] + t * d[0], a[1] + t * d[1]]);
                dot(e, e).sqrt()
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// Random rays at a zig-zag edge, against a reference that marches along the ray in 1 cm
    /// steps and bisects the first step that comes within the radius: the entry is the first
    /// one into any capsule, including those of the segments the search passes over as lying
    /// beside the ray (too lax a test there fails this: checked with `dist − 0.3`).
    #[test]
    fn a_ray_enters_the_nearest_capsule_of_a_zig_zag_edge_as_marching_finds() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut uniform = |lo: f64, hi: f64| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            lo + (hi - lo) * (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let r = 1.0;
        let (mut hits, mut inside) = (0, 0);
        for _ in 0..300 {
            let pts: Vec<V2> = (0..13)
                .map(|i| [5.0 * i as f64, uniform(-3.0, 3.0)])
                .collect();
            let edge = Polyline::with_closed(pts.clone(), false);
            let origin = [uniform(5.0, 55.0), uniform(-1.0, 12.0)];
            let angle = uniform(-std::f64::consts::PI, 0.3);
            let dir = [angle.cos(), angle.sin()];
            let at = |t: f64| [origin[0] + t * dir[0], origin[1] + t * dir[1]];
            let got = edge.ray_within(origin, dir, r, 6, 6);
            if distance_to(&pts, origin) < r {
                assert!(matches!(got, RayHit::StartsInside), "{origin:?}: {got:?}");
                inside += 1;
                continue;
            }
            let first = (1..=8000)
                .map(|k| 0.01 * k as f64)
                .find(|&t| distance_to(&pts, at(t)) <= r);
            match (first, got) {
                (Some(t1), RayHit::At { t, edge: e }) => {
                    let (mut lo, mut hi) = (t1 - 0.01, t1);
                    for _ in 0..60 {
                        let mid = 0.5 * (lo + hi);
                        if distance_to(&pts, at(mid)) <= r {
                            hi = mid;
                        } else {
                            lo = mid;
                        }
                    }
                    assert!(
                        (t - hi).abs() < 1e-6,
                        "{origin:?} {dir:?}: {t} against {hi}"
                    );
                    let q = at(t);
                    assert!((dot(sub(q, e), sub(q, e)).sqrt() - r).abs() < 1e-9);
                    hits += 1;
                }
                // a graze between two marching steps is the one thing marching can miss
                (None, RayHit::At { t, .. }) => {
                    assert!(distance_to(&pts, at(t)) > r - 1e-3, "{origin:?} {dir:?}")
                }
                (None, RayHit::Miss) => {}
                (first, got) => panic!("{origin:?} {dir:?}: {first:?} against {got:?}"),
            }
        }
        assert!(hits > 150 && inside > 10, "{hits} hits, {inside} inside");
    }
}
