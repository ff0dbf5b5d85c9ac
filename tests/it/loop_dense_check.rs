//! The dense check (`limits::dense_check`, `dense_check_spans`) against a naive reference that
//! evaluates the clearance to both edges at every 1 cm of parameter with a full-window
//! search: on random splines around a synthetic annulus and real tracks (a self-crossing one,
//! a hairpin, a scaled F1TENTH copy), with both kinds of hints and with live spans.
//!
//! What the dense check promises, and what is checked here:
//! - its smallest clearance is a clearance the line really has (never below the naive one);
//! - wherever the line comes within `m + CUT_BAND_M` of an edge, its smallest clearance is the
//!   naive one to within the resampling error;
//! - every stretch where the line is closer than `m` to an edge gets a cut on that side, and
//!   every cut is where the line is within `m + CUT_BAND_M` of that edge;
//! - wherever it says the line is not near an edge (`DenseCheck::near`), the line is at
//!   least `m + CUT_BAND_M` from both.
//!
//! Splines are random (a fixed seed, splitmix64): the reference fit with its control points
//! moved along their normals by a few random waves and per-point noise, so they cross the
//! edges, graze them and wiggle between samples.

use raceline::clock::Clock;
use raceline::geometry::TrackGeometry;
use raceline::limits::{
    dense_check, dense_check_spans, DenseCheck, Hints, COARSE_M, CUT_BAND_M, MID_M,
};
use raceline::spline::{PolySpline, Spline};
use raceline::{Options, Track};

use super::data_dirs::f1tenth_copy;
use super::fixtures::{annulus, load, scaled, tracks_dir};

/// Spacing of the naive reference, m of parameter.
const NAIVE_M: f64 = 0.01;

/// What is near a minimum of clearance, for its error bound.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Near {
    /// The inside of one edge segment.
    Segment,
    /// An edge vertex is nearest close by.
    Vertex,
    /// Outside the track, where the nearest segment switches: the clearance (minus the
    /// distance) has a kink there, a minimum the resampling only brackets.
    Kink,
}

/// How far the dense check's resampled minimum may lie above the true one at a minimum of
/// clearance `d`: second order in the resampling step, `k MID_M²/8`, where `k` bounds the
/// second derivative of the clearance along the line: `max|T''|` for the distance to an edge
/// segment's line, `max|T'|²/|d| + max|T''|` for the distance to a vertex (the resampling
/// can step over the few centimetres a vertex is nearest); at a kink only the Lipschitz bound
/// `max|T'| MID_M/2`, which also caps the others. Below a millimetre on a segment, a few near
/// a vertex; a missed interval costs centimetres to metres.
fn resample_tol_m(d1: f64, d2: f64, d: f64, near: Near) -> f64 {
    let lipschitz = 0.5 * d1 * MID_M;
    let k = match near {
        Near::Segment => d2,
        Near::Vertex => d1 * d1 / d.abs().max(1e-3) + d2,
        Near::Kink => return lipschitz + 1e-4,
    };
    (k * MID_M * MID_M / 8.0).min(lipschitz) + 1e-4
}

/// splitmix64: a small deterministic generator.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[lo, hi)`.
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// The base line's control points moved along their normals: three random waves of up to
/// `amplitude` and per-point noise of a fifth of it.
fn random_spline(base: &Spline, amplitude: f64, rng: &mut Rng) -> Spline {
    let s = base.ctrl.len();
    let waves: Vec<(f64, f64, f64)> = (0..3)
        .map(|_| {
            (
                rng.uniform(0.2, 1.0) * amplitude,
                rng.uniform(1.0, 40.0).round(),
                rng.uniform(0.0, std::f64::consts::TAU),
            )
        })
        .collect();
    let ctrl = (0..s)
        .map(|i| {
            let n = base.eval(base.knots.greville(i)).normal();
            let x = i as f64 / s as f64;
            let a = waves
                .iter()
                .map(|(a, f, phase)| a * (std::f64::consts::TAU * f * x + phase).sin())
                .sum::<f64>()
                + rng.uniform(-0.2, 0.2) * amplitude;
            [base.ctrl[i][0] + a * n[0], base.ctrl[i][1] + a * n[1]]
        })
        .collect();
    Spline::new(base.knots.clone(), ctrl)
}

/// The clearance to each edge (0: left, 1: right) every [`NAIVE_M`] of parameter, each from
/// a full-window search around the parameter's hint, and whether the nearest edge point is a
/// vertex.
struct Naive {
    u: Vec<f64>,
    clearance: [Vec<f64>; 2],
    at_vertex: [Vec<bool>; 2],
    seg: [Vec<usize>; 2],
}

fn naive(spline: &Spline, geo: &TrackGeometry) -> Naive {
    let (t0, period) = (spline.knots.start(), spline.knots.period());
    let n = (period / NAIVE_M).ceil() as usize;
    let closed = spline.knots.is_periodic();
    let u: Vec<f64> = (0..n + usize::from(!closed))
        .map(|k| t0 + period * k as f64 / n as f64)
        .collect();
    let mut clearance = [Vec::with_capacity(u.len()), Vec::with_capacity(u.len())];
    let mut at_vertex = [Vec::with_capacity(u.len()), Vec::with_capacity(u.len())];
    let mut seg = [Vec::with_capacity(u.len()), Vec::with_capacity(u.len())];
    for &uk in &u {
        let (q, hint) = (spline.eval(uk).p, geo.hint(uk));
        for (side, edge, sign) in [(0, &geo.left, -1.0), (1, &geo.right, 1.0)] {
            let near = edge.nearest(q, hint, geo.window);
            clearance[side].push(sign * near.signed_left);
            at_vertex[side].push(near.t <= 0.0 || near.t >= 1.0);
            seg[side].push(near.seg);
        }
    }
    Naive {
        u,
        clearance,
        at_vertex,
        seg,
    }
}

/// Whether `u` lies within `[lo, hi]` on a loop of `period` (or on a line, when `period` is
/// infinite).
fn within(u: f64, lo: f64, hi: f64, period: f64) -> bool {
    if period.is_finite() {
        (u - lo).rem_euclid(period) <= hi - lo
    } else {
        (lo..=hi).contains(&u)
    }
}

/// Checks one dense check of `spline` at clearance `m` against the naive reference; only the
/// samples `counts` says are on live spans are held to the promises (all of them without a
/// section).
fn assert_agrees(
    label: &str,
    spline: &Spline,
    check: &DenseCheck,
    reference: &Naive,
    m: f64,
    counts: &dyn Fn(f64) -> bool,
) {
    let period = if spline.knots.is_periodic() {
        spline.knots.period()
    } else {
        f64::INFINITY
    };
    let all_min = reference
        .clearance
        .iter()
        .flatten()
        .copied()
        .fold(f64::INFINITY, f64::min);
    // a clearance the line really has: at most a hair above the naive minimum
    assert!(
        check.min_clearance_m >= all_min - 1e-4,
        "{label}: the dense check found {} where the line is never closer than {all_min}",
        check.min_clearance_m
    );
    let (d1, d2) = PolySpline::new(spline).derivative_bounds();
    // where the check says the line is not near an edge, it is not: no sample there is
    // within m + CUT_BAND_M of either edge (what the excursions rely on to skip a station)
    for (k, &u) in reference.u.iter().enumerate() {
        let lowest = reference.clearance[0][k].min(reference.clearance[1][k]);
        assert!(
            !counts(u) || lowest >= m + CUT_BAND_M - 1e-9 || check.near.may_be_near(u),
            "{label}: at u = {u} the line is {lowest} from an edge, where the dense check \
             found it clear of {}",
            m + CUT_BAND_M
        );
    }
    for side in 0..2 {
        let v = &reference.clearance[side];
        let Some(k_min) = (0..v.len())
            .filter(|&k| counts(reference.u[k]))
            .min_by(|&a, &b| v[a].total_cmp(&v[b]))
        else {
            continue;
        };
        let live_min = v[k_min];
        // what is nearest within a resampling step of the minimum
        let reach = (MID_M / NAIVE_M).ceil() as usize;
        let around = k_min.saturating_sub(reach)..(k_min + reach + 1).min(v.len());
        let segs = &reference.seg[side][around.clone()];
        let near = if live_min < 0.0 && segs.iter().any(|&g| g != segs[0]) {
            Near::Kink
        } else if around.clone().any(|k| reference.at_vertex[side][k]) {
            Near::Vertex
        } else {
            Near::Segment
        };
        let tol = resample_tol_m(d1, d2, live_min, near);
        if live_min < m + CUT_BAND_M - tol {
            let d = check.min_clearance_m - live_min;
            assert!(
                d <= tol,
                "{label}, side {side}: the line comes to {live_min} of the edge at u = {}, \
                 the dense check saw only {} (tolerance {tol}, {near:?})",
                reference.u[k_min],
                check.min_clearance_m
            );
        }
        // every stretch closer than m has a cut on its side near it (on a loop, stretches
        // are read from a sample outside any, so one across the start stays whole)
        let len = v.len();
        let close = |k: usize| v[k] < m - 2e-3 && counts(reference.u[k]);
        let start = if period.is_finite() {
            (0..len).find(|&k| !close(k)).unwrap_or(0)
        } else {
            0
        };
        // the parameter of the j-th sample from `start`, unwrapped
        let u_at = |j: usize| {
            let k = (start + j) % len;
            reference.u[k] + if start + j >= len { period } else { 0.0 }
        };
        let mut j = 0;
        while j < len {
            if !close((start + j) % len) {
                j += 1;
                continue;
            }
            let first = j;
            let mut lowest = f64::INFINITY;
            while j < len && close((start + j) % len) {
                lowest = lowest.min(v[(start + j) % len]);
                j += 1;
            }
            // a stretch that runs on into dead spans may have its cut there, within the coarse
            // interval across the boundary
            let beyond = |j: usize| {
                let k = (start + j) % len;
                if v[k] < m - 2e-3 && !counts(reference.u[k]) {
                    COARSE_M
                } else {
                    0.0
                }
            };
            let (before, after) = (beyond(first + len - 1), beyond(j));
            let (lo, hi) = (
                u_at(first) - MID_M - NAIVE_M - before,
                u_at(j - 1) + MID_M + NAIVE_M + after,
            );
            assert!(
                check
                    .cuts
                    .iter()
                    .any(|c| c.left == (side == 0) && within(c.u, lo, hi, period)),
                "{label}, side {side}: no cut for the excursion over u = {lo:.2}..{hi:.2} m \
                 (down to {lowest:.3} m)"
            );
        }
    }
    // every cut is where the line is within m + CUT_BAND_M of its edge
    let naive_near = |c: &raceline::qp::LimitRow| {
        let k = reference
            .u
            .partition_point(|&u| u < c.u)
            .min(reference.u.len() - 1);
        let side = if c.left { 0 } else { 1 };
        // the nearest naive samples on either side of the cut
        let prev = k.saturating_sub(1);
        reference.clearance[side][prev].min(reference.clearance[side][k])
    };
    for c in &check.cuts {
        let near = naive_near(c);
        assert!(
            near < m + CUT_BAND_M + NAIVE_M,
            "{label}: a cut at u = {} where the line is {near} from the edge",
            c.u
        );
    }
}

/// Random splines around `track`'s reference fit, their control points moved by up to
/// `reach` of the half width, checked at three clearances with the given hints.
///
/// The check assumes what holds of the lines it is given (the optimizer's, and foreign lines
/// near the track): the nearest edge point moves continuously along the line, but for the
/// jumps at concave vertices. A line far outside the inside edge of a hairpin crosses that
/// edge's medial axis, where the nearest point jumps to the other leg, and the tracking loses
/// it (measured: Shanghai's hairpin, a line 5.7 m outside, reported 23 m). So on real tracks
/// the splines stay within about the track, closer than `m` to an edge in many places.
fn random_splines_agree(
    label: &str,
    track: &Track,
    count: usize,
    seed: u64,
    hints: Hints,
    reach: f64,
) {
    let clock = Clock::new(None);
    let base = raceline::reference::build(track, &Options::default(), &clock)
        .unwrap()
        .spline;
    let geo = TrackGeometry::new(track, &clock).unwrap();
    let half_width = track
        .points()
        .iter()
        .map(|p| 0.5 * (p.w_tr_left_m + p.w_tr_right_m))
        .sum::<f64>()
        / track.points().len() as f64;
    let mut rng = Rng(seed);
    for i in 0..count {
        let spline = random_spline(&base, rng.uniform(0.3, 1.0) * reach * half_width, &mut rng);
        let reference = naive(&spline, &geo);
        for f in [0.2, 0.5, 0.8] {
            let m = f * half_width;
            let check = dense_check(&spline, &geo, m, hints, &clock).unwrap();
            let what = format!("{label} spline {i}, m = {m:.2}, {hints:?}");
            assert_agrees(&what, &spline, &check, &reference, m, &|_| true);
        }
    }
}

#[test]
fn the_dense_check_agrees_with_every_sample_on_random_splines_around_an_annulus() {
    let track = annulus(60.0, 6.0, 6.0, 4.0, 0.3);
    // no tight corner: the splines may leave the track by metres
    random_splines_agree("annulus", &track, 6, 1, Hints::Parameter, 1.2);
    random_splines_agree("annulus", &track, 3, 2, Hints::Follow, 1.2);
}

#[test]
fn the_dense_check_agrees_with_every_sample_on_random_splines_around_real_tracks() {
    let Some(dir) = tracks_dir() else { return };
    // Monza (long straights and chicanes), Shanghai (a 7 m hairpin), Suzuka (crosses itself:
    // the parameter's hints keep each branch apart), a 1:13 F1TENTH copy (folded inside
    // edges, half-metre segments)
    for (name, path, seed) in [
        ("Monza", dir.join("Monza.csv"), 11),
        ("Shanghai", dir.join("Shanghai.csv"), 12),
        ("Suzuka", dir.join("Suzuka.csv"), 13),
        ("F1TENTH Monza", f1tenth_copy(&dir, "Monza"), 14),
    ] {
        let track = load(&path);
        random_splines_agree(name, &track, 4, seed, Hints::Parameter, 0.75);
    }
    // following a foreign line along the track (no self-crossing: following is local)
    let monza = load(&dir.join("Monza.csv"));
    random_splines_agree("Monza", &monza, 2, 15, Hints::Follow, 0.75);
}

#[test]
fn a_dense_check_of_live_spans_agrees_with_every_sample_on_them() {
    let track = match tracks_dir() {
        Some(dir) => load(&dir.join("Spa.csv")),
        None => scaled(&annulus(60.0, 6.0, 6.0, 4.0, 0.0), 3.0),
    };
    let clock = Clock::new(None);
    let base = raceline::reference::build(&track, &Options::default(), &clock)
        .unwrap()
        .spline;
    let geo = TrackGeometry::new(&track, &clock).unwrap();
    let mut rng = Rng(21);
    let spans = base.knots.spans();
    for i in 0..4 {
        // a random stretch of spans is live, as in a section (wrapping past the start)
        let n = spans.len();
        let (first, len) = (
            rng.uniform(0.0, n as f64) as usize,
            rng.uniform(3.0, n as f64 / 3.0) as usize,
        );
        let mut live = vec![false; base.knots.as_slice().len()];
        for k in 0..len {
            live[spans.start + (first + k) % n] = true;
        }
        let spline = random_spline(&base, rng.uniform(2.0, 5.0), &mut rng);
        let reference = naive(&spline, &geo);
        let knots = &spline.knots;
        let is_live = |u: f64| live[knots.span(knots.wrap(u))];
        for m in [1.0, 2.5] {
            let check =
                dense_check_spans(&spline, &geo, m, Hints::Parameter, Some(&live), &clock).unwrap();
            let label = format!("live spans {i}, m = {m}");
            assert_agrees(&label, &spline, &check, &reference, m, &is_live);
            // no cut beyond a coarse interval from the live spans
            for c in &check.cuts {
                assert!(
                    is_live(c.u) || is_live(c.u - 1.0) || is_live(c.u + 1.0),
                    "{label}: a cut at u = {} on a dead span",
                    c.u
                );
            }
        }
    }
}
