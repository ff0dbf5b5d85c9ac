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
    let fit =
        |k| fit_spline(k, &u, &pts, FIT_LAMBDA).map_err(|e| Error::invalid("track", e.to_string()));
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

/// Stations on `spline` every ~`step_m` of arc length, with midpoint quadrature weights;
/// [`Error::DeadlineExceeded`] once `clock`'s deadline has passed (a 100 km lap at 0.5 m is
/// 200 000 stations, some 16 ms).
pub fn stations(
    spline: &Spline,
    arc: &ArcTable,
    step_m: f64,
    clock: &Clock,
) -> Result<Vec<Station>> {
    let m = ((arc.length() / step_m).round() as usize).max(8);
    if !spline.knots.is_periodic() {
        let (u, _) = arc.uniform_open(m);
        clock.check()?;
        return (0..=m)
            .map(|j| {
                clock.check_every(j)?;
                let prev = u[j.saturating_sub(1)];
                let next = u[(j + 1).min(m)];
                let (span, b) = spline.knots.basis(u[j]);
                Ok(Station {
                    u: u[j],
                    du: 0.5 * (next - prev),
                    span,
                    b,
                })
            })
            .collect();
    }
    let (u, _) = arc.uniform(m);
    clock.check()?;
    let period = spline.knots.period();
    (0..m)
        .map(|j| {
            clock.check_every(j)?;
            let prev = if j == 0 { u[m - 1] - period } else { u[j - 1] };
            let next = if j + 1 == m { u[0] + period } else { u[j + 1] };
            let (span, b) = spline.knots.basis(u[j]);
            Ok(Station {
                u: u[j],
                du: 0.5 * (next - prev),
                span,
                b,
            })
        })
        .collect()
}

/// The base line of a problem: the given initial spline, or else the centre-line fit.
pub fn build(track: &Track, options: &Options, clock: &Clock) -> Result<Reference> {
    if let Some(doc) = &options.params().initial_spline {
        let spline =
            Spline::from_parts(doc.knots.clone(), doc.periodic, doc.control_points.clone());
        let arc = ArcTable::new(&spline);
        clock.check()?;
        let stations = stations(&spline, &arc, options.step_m(track), clock)?;
        return Ok(Reference {
            spline,
            arc,
            stations,
            fit_residual_max_m: 0.0,
        });
    }
    // the count `Problem::control_point_count` gives, which the checks and the lap-time
    // starts use: the centre line's length is the chord sum the fit parameterizes by
    let count = options.control_point_count(track.centre_length_m(), track.length_scale());
    let (spline, resid) = fit_centre_line(track, count, options.params().knots, clock)?;
    check_fit(track, &resid, count, options)?;
    let fit_residual_max_m = resid.iter().copied().fold(0.0, f64::max);
    clock.check()?;
    let arc = ArcTable::new(&spline);
    clock.check()?;
    let stations = stations(&spline, &arc, options.step_m(track), clock)?;
    Ok(Reference {
        spline,
        arc,
        stations,
        fit_residual_max_m,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::options::OptionsParams;
    use crate::track::TrackPoint;

    fn circle_track(r: f64, n: usize) -> Track {
        Track::new(
            (0..n)
                .map(|i| {
                    let a = std::f64::consts::TAU * i as f64 / n as f64;
                    TrackPoint {
                        x_m: r * a.cos(),
                        y_m: r * a.sin(),
                        w_tr_right_m: 5.0,
                        w_tr_left_m: 5.0,
                    }
                })
                .collect(),
        )
        .unwrap()
    }

    fn demo_reference() -> Reference {
        build(
            &crate::demo::demo_track(),
            &Options::default(),
            &Clock::new(None),
        )
        .unwrap()
    }

    #[test]
    fn placing_stations_stops_at_an_expired_deadline() {
        // a pass over every station (16 ms at the 200 000 a budget allows) ran unchecked
        let refl = demo_reference();
        let expired = Clock::new(Some(std::time::Instant::now()));
        assert!(matches!(
            stations(&refl.spline, &refl.arc, 0.5, &expired),
            Err(Error::DeadlineExceeded { .. })
        ));
        let unbounded = stations(&refl.spline, &refl.arc, 0.5, &Clock::new(None)).unwrap();
        assert_eq!(unbounded.len(), (refl.arc.length() / 0.5).round() as usize);
    }

    #[test]
    fn the_stations_of_a_closed_line_are_evenly_spaced_and_their_weights_sum_to_the_period() {
        let refl = demo_reference();
        let (length, period) = (refl.arc.length(), refl.spline.knots.period());
        assert_eq!(refl.stations.len(), (length / 3.0).round() as usize);
        let total: f64 = refl.stations.iter().map(|s| s.du).sum();
        assert!(
            (total - period).abs() < 1e-9 * period,
            "{total} vs {period}"
        );
        let s: Vec<f64> = refl.stations.iter().map(|st| refl.arc.s_at(st.u)).collect();
        let ds = length / s.len() as f64;
        assert!(
            s.windows(2).all(|w| (w[1] - w[0] - ds).abs() < 1e-6),
            "{ds}"
        );
        for st in &refl.stations {
            assert_eq!((st.span, st.b), refl.spline.knots.basis(st.u));
        }
    }

    #[test]
    fn the_stations_of_an_open_line_run_from_its_start_to_its_end() {
        let points = crate::demo::demo_track().points()[..200].to_vec();
        let track = Track::new_open(points).unwrap();
        let refl = build(&track, &Options::default(), &Clock::new(None)).unwrap();
        let k = &refl.spline.knots;
        let (first, last) = (&refl.stations[0], refl.stations.last().unwrap());
        assert_eq!(first.u, k.start());
        assert!((last.u - (k.start() + k.period())).abs() < 1e-9);
        // trapezoid weights: half a step at each end
        let total: f64 = refl.stations.iter().map(|s| s.du).sum();
        assert!((total - k.period()).abs() < 1e-9 * k.period());
        // a clamped fit is pinned to the track's ends
        let p = track.points();
        assert_eq!(refl.spline.ctrl[0], [p[0].x_m, p[0].y_m]);
        let end = p.last().unwrap();
        assert_eq!(*refl.spline.ctrl.last().unwrap(), [end.x_m, end.y_m]);
    }

    #[test]
    fn a_sections_free_control_points_are_those_whose_support_meets_it() {
        let refl = demo_reference();
        let k = &refl.spline.knots;
        let length = refl.arc.length();
        for section in [
            Section {
                s_start_m: 800.0,
                s_end_m: 1300.0,
            },
            // across the start line
            Section {
                s_start_m: length - 200.0,
                s_end_m: 150.0,
            },
        ] {
            let free = refl.free_in(&section);
            let (ua, ub) = refl.u_range(&section);
            assert!(ub > ua && ub - ua < k.period());
            // the control points a point of the section depends on (non-zero basis)
            let mut touched = vec![false; k.len()];
            let n = ((ub - ua) / 0.01) as usize;
            for j in 0..=n {
                let (span, b) = k.basis(ua + (ub - ua) * j as f64 / n as f64);
                for r in 0..4 {
                    if b[0][r] > 0.0 {
                        touched[k.ctrl_index(span, r)] = true;
                    }
                }
            }
            assert_eq!(free, touched, "{section:?}");
            assert!(
                free.iter().any(|&f| !f),
                "a section leaves some points fixed"
            );
        }
    }

    #[test]
    fn a_polyline_with_too_few_points_is_split_evenly_keeping_its_vertices() {
        let pts = [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]];
        let u = [0.0, 10.0, 20.0, 30.0];
        let (du, dp) = densify(&u, &pts, 40.0, true, 10);
        assert_eq!(dp.len(), 12, "three per segment");
        for i in 0..4 {
            assert_eq!((du[3 * i], dp[3 * i]), (u[i], pts[i]));
        }
        assert!((dp[1][0] - 10.0 / 3.0).abs() < 1e-12 && dp[1][1] == 0.0);
        assert!(du.windows(2).all(|w| w[1] > w[0]));
        // open: the last vertex closes the list, no segment back to the first
        let (du, dp) = densify(&u, &pts, 30.0, false, 10);
        assert_eq!((dp.len(), *du.last().unwrap()), (13, 30.0));
        // enough points: unchanged
        assert_eq!(densify(&u, &pts, 40.0, true, 4), (u.to_vec(), pts.to_vec()));
    }

    #[test]
    fn a_fit_that_leaves_the_track_is_refused_naming_the_option_to_change() {
        let track = circle_track(100.0, 60);
        let mut resid = vec![0.1; 60];
        check_fit(&track, &resid, 8, &Options::default()).unwrap();
        resid[17] = 10.5;
        let cases = [
            (
                OptionsParams::default(),
                "options.control_points",
                "the default 8",
            ),
            (
                OptionsParams {
                    control_points: Some(8),
                    ..Default::default()
                },
                "options.control_points",
                "with 8 control points",
            ),
            (
                OptionsParams {
                    control_spacing_m: Some(80.0),
                    ..Default::default()
                },
                "options.control_spacing_m",
                "a spacing of 80 m",
            ),
        ];
        for (params, want_field, want_text) in cases {
            let options = Options::new(params).unwrap();
            match check_fit(&track, &resid, 8, &options) {
                Err(Error::InvalidInput { field, reason }) => {
                    let message = reason.to_string();
                    assert_eq!(field.as_str(), want_field);
                    assert!(message.contains(want_text), "{message}");
                    assert!(message.contains("track.points[17]"), "{message}");
                }
                other => panic!("{other:?}"),
            }
        }
    }

    #[test]
    fn the_centre_line_fit_of_a_circle_follows_it() {
        let track = circle_track(100.0, 126);
        let (spline, resid) =
            fit_centre_line(&track, 24, KnotPlacement::Uniform, &Clock::new(None)).unwrap();
        assert_eq!(spline.ctrl.len(), 24);
        assert!(resid.iter().all(|&r| r < 0.05), "{resid:?}");
        for i in 0..100 {
            let c = spline.eval(spline.knots.period() * i as f64 / 100.0);
            assert!((c.curvature() - 0.01).abs() < 2e-4, "{}", c.curvature());
        }
    }

    #[test]
    fn an_initial_spline_is_the_base_line_as_given() {
        let fitted = demo_reference();
        let doc = crate::solution::SplineDoc {
            degree: 3,
            periodic: true,
            knots: fitted.spline.knots.as_slice().to_vec(),
            control_points: fitted.spline.ctrl.clone(),
        };
        let options = Options::new(OptionsParams {
            initial_spline: Some(doc),
            ..Default::default()
        })
        .unwrap();
        let given = build(&crate::demo::demo_track(), &options, &Clock::new(None)).unwrap();
        assert_eq!(given.spline, fitted.spline);
        assert_eq!(given.fit_residual_max_m, 0.0);
        assert_eq!(given.stations.len(), fitted.stations.len());
    }
}
