//! The reference line: the centre-line fit with curvature-adaptive knots (FORMULATION.md §2)
//! and the stations at constant arc length (§3).

use crate::clock::Clock;
use crate::error::{Error, Result};
use crate::options::{KnotPlacement, Options, Section};
use crate::qp::Station;
use crate::spline::arclength::ArcTable;
use crate::spline::fit::{
    adaptive_knots, chord_params, chord_params_open, fit_spline, uniform_clamped, uniform_knots,
    AdaptiveKnotSettings,
};
use crate::spline::Spline;
use crate::track::Track;

/// Second-difference smoothing weight of the fits (m² per m² of control-point second
/// difference): small, for robustness against noisy input.
pub const FIT_LAMBDA: f64 = 1e-3;

/// The fitted reference spline and its stations.
#[derive(Debug, Clone)]
pub struct Reference {
    /// The fitted centre line.
    pub spline: Spline,
    /// Its arc-length table.
    pub arc: ArcTable,
    /// Cost stations at (nearly) constant arc length.
    pub stations: Vec<Station>,
    /// Largest distance from an input point to the fit, m (0 for a given initial spline).
    pub fit_residual_max_m: f64,
}

impl Reference {
    /// The parameter interval `[u_a, u_b]` (with `u_b > u_a`, possibly past the period) of a
    /// section given in stations along this line.
    pub fn u_range(&self, section: &Section) -> (f64, f64) {
        let ua = self.arc.u_at(section.s_start_m);
        let mut ub = self.arc.u_at(section.s_end_m);
        if ub <= ua {
            ub += self.spline.knots.period();
        }
        (ua, ub)
    }

    /// Which control points have a basis function whose support `[t_i, t_{i+4}]` meets the
    /// section: the free ones of a section optimization (FORMULATION.md §6).
    pub fn free_in(&self, section: &Section) -> Vec<bool> {
        let (ua, ub) = self.u_range(section);
        let k = &self.spline.knots;
        let p = k.period();
        (0..k.len())
            .map(|i| {
                let (a, b) = (k.knot(i as isize), k.knot(i as isize + 4));
                // circular intervals [a, b] and [ua, ub] meet if some shift by the period does
                let shifts = if k.is_periodic() { -1..=1 } else { 0..=0 };
                shifts.into_iter().any(|q: i32| {
                    let sh = q as f64 * p;
                    a + sh < ub && b + sh > ua
                })
            })
            .collect()
    }
}

/// Fit a cubic B-spline (periodic, or clamped on an open track) with `count` control points
/// to the track's centre line; also its distance from each track point, m.
pub fn fit_centre_line(
    track: &Track,
    count: usize,
    knots: KnotPlacement,
    clock: &Clock,
) -> Result<(Spline, Vec<f64>)> {
    let pts: Vec<[f64; 2]> = track.points().iter().map(|p| [p.x_m, p.y_m]).collect();
    let closed = track.is_closed();
    let (u, period) = if closed {
        chord_params(&pts)
    } else {
        chord_params_open(&pts)
    };
    let uniform = |count| {
        if closed {
            uniform_knots(count, period)
        } else {
            uniform_clamped(count, period)
        }
    };
    // the fit needs about two points per control point: where the track has fewer, the
    // polyline is subdivided evenly (its chord-length parameters stay those of its vertices)
    let (dense_u, dense_pts) = densify(&u, &pts, period, closed, 2 * count);
    let (u_in, pts_in) = (u, pts);
    let (u, pts) = (dense_u, dense_pts);
    let fit = |k| fit_spline(k, &u, &pts, FIT_LAMBDA).map_err(|e| Error::invalid("track", e.0));
    let knots = match knots {
        KnotPlacement::Uniform => uniform(count),
        KnotPlacement::Adaptive => {
            let set = AdaptiveKnotSettings::scaled(track.length_scale());
            let prelim_count =
                ((period / set.prelim_spacing_m).round() as usize).clamp(8, pts.len() / 2);
            let prelim = fit(uniform(prelim_count))?;
            clock.check()?;
            adaptive_knots(&prelim, count, &set)
        }
    };
    let mut spline = fit(knots)?;
    if !closed {
        // a clamped cubic passes through its end control points: pin them to the track's ends
        let s = spline.ctrl.len();
        spline.ctrl[0] = pts[0];
        spline.ctrl[s - 1] = pts[pts.len() - 1];
    }
    let resid: Vec<f64> = u_in
        .iter()
        .zip(&pts_in)
        .map(|(&ui, p)| {
            let c = spline.eval(ui).p;
            (c[0] - p[0]).hypot(c[1] - p[1])
        })
        .collect();
    Ok((spline, resid))
}

/// `pts` (at chord parameters `u`, closed or open, of chord length `period`) with every
/// segment split evenly so that there are at least `at_least` points; the same points when
/// there are enough.
fn densify(
    u: &[f64],
    pts: &[[f64; 2]],
    period: f64,
    closed: bool,
    at_least: usize,
) -> (Vec<f64>, Vec<[f64; 2]>) {
    let n = pts.len();
    if n >= at_least {
        return (u.to_vec(), pts.to_vec());
    }
    let segs = if closed { n } else { n - 1 };
    let split = at_least.div_ceil(segs).max(1);
    let mut out_u = Vec::with_capacity(segs * split + 1);
    let mut out_p = Vec::with_capacity(segs * split + 1);
    for i in 0..segs {
        let j = (i + 1) % n;
        let (ua, ub) = (u[i], if j == 0 { period } else { u[j] });
        for k in 0..split {
            let f = k as f64 / split as f64;
            out_u.push(ua + f * (ub - ua));
            out_p.push([
                pts[i][0] + f * (pts[j][0] - pts[i][0]),
                pts[i][1] + f * (pts[j][1] - pts[i][1]),
            ]);
        }
    }
    if !closed {
        out_u.push(u[n - 1]);
        out_p.push(pts[n - 1]);
    }
    (out_u, out_p)
}

/// The largest distance of the centre-line fit from an input point, as a fraction of the
/// track's full width there, beyond which the fit is refused: a reference line that far off
/// has its stations' rows built against the wrong part of the edges, and the optimization
/// would blame the width (a 1:10 copy of the demo circuit fits within 0.56 of its width).
pub const MAX_FIT_EXCURSION: f64 = 1.0;

/// Refuse a centre-line fit (`resid[i]`: its distance from track point i) that leaves the
/// track somewhere: too few control points for the track's corners. The error names the
/// option the client can change.
fn check_fit(track: &Track, resid: &[f64], count: usize, options: &Options) -> Result<()> {
    let worst = resid
        .iter()
        .zip(track.points())
        .enumerate()
        .map(|(i, (r, p))| (i, r / (p.w_tr_left_m + p.w_tr_right_m)))
        .max_by(|a, b| a.1.total_cmp(&b.1));
    let Some((i, ratio)) = worst else {
        return Ok(());
    };
    if ratio <= MAX_FIT_EXCURSION {
        return Ok(());
    }
    let p = &track.points()[i];
    let params = options.params();
    let (field, given) = match (params.control_points, params.control_spacing_m) {
        (_, Some(h)) => (
            "options.control_spacing_m",
            format!("a spacing of {h} m ({count} control points)"),
        ),
        (Some(_), None) => ("options.control_points", format!("{count} control points")),
        (None, None) => (
            "options.control_points",
            format!("the default {count} control points"),
        ),
    };
    Err(Error::invalid(
        field,
        format!(
            "with {given} the centre-line fit passes {:.2} m from track.points[{i}], farther \
             than the track is wide there ({:.2} m to the left edge, {:.2} m to the right): use \
             more control points (or a smaller control_spacing_m), or adaptive knots",
            resid[i], p.w_tr_left_m, p.w_tr_right_m
        ),
    ))
}

/// Stations on `spline` every ~`step_m` of arc length, with midpoint quadrature weights.
pub fn stations(spline: &Spline, arc: &ArcTable, step_m: f64) -> Vec<Station> {
    let m = ((arc.length() / step_m).round() as usize).max(8);
    if !spline.knots.is_periodic() {
        let (u, _) = arc.uniform_open(m);
        return (0..=m)
            .map(|j| {
                let prev = u[j.saturating_sub(1)];
                let next = u[(j + 1).min(m)];
                let (span, b) = spline.knots.basis(u[j]);
                Station {
                    u: u[j],
                    du: 0.5 * (next - prev),
                    span,
                    b,
                }
            })
            .collect();
    }
    let (u, _) = arc.uniform(m);
    let period = spline.knots.period();
    (0..m)
        .map(|j| {
            let prev = if j == 0 { u[m - 1] - period } else { u[j - 1] };
            let next = if j + 1 == m { u[0] + period } else { u[j + 1] };
            let (span, b) = spline.knots.basis(u[j]);
            Station {
                u: u[j],
                du: 0.5 * (next - prev),
                span,
                b,
            }
        })
        .collect()
}

/// The base line of a problem: the given initial spline, or else the centre-line fit.
pub fn build(track: &Track, options: &Options, clock: &Clock) -> Result<Reference> {
    if let Some(doc) = &options.params().initial_spline {
        let spline =
            Spline::from_parts(doc.knots.clone(), doc.periodic, doc.control_points.clone());
        let arc = ArcTable::new(&spline);
        let stations = stations(&spline, &arc, options.step_m(track));
        return Ok(Reference {
            spline,
            arc,
            stations,
            fit_residual_max_m: 0.0,
        });
    }
    let pts: Vec<[f64; 2]> = track.points().iter().map(|p| [p.x_m, p.y_m]).collect();
    let period = if track.is_closed() {
        chord_params(&pts).1
    } else {
        chord_params_open(&pts).1
    };
    let scale = track.length_scale();
    let count = options.control_point_count(period, scale);
    let (spline, resid) = fit_centre_line(track, count, options.params().knots, clock)?;
    check_fit(track, &resid, count, options)?;
    let fit_residual_max_m = resid.iter().copied().fold(0.0, f64::max);
    clock.check()?;
    let arc = ArcTable::new(&spline);
    let stations = stations(&spline, &arc, options.step_m(track));
    Ok(Reference {
        spline,
        arc,
        stations,
        fit_residual_max_m,
    })
}
