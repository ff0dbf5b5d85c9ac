//! The reference line: the centre-line fit with curvature-adaptive knots (FORMULATION.md §2)
//! and the stations at constant arc length (§3).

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

/// Fit a periodic cubic B-spline with `count` control points to the track's centre line.
pub fn fit_centre_line(track: &Track, count: usize, knots: KnotPlacement) -> Result<(Spline, f64)> {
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
    if count * 2 > pts.len() {
        return Err(Error::invalid(
            "options.control_points",
            format!(
                "{count} control points need at least {} track points, the track has {}; use fewer control points",
                2 * count,
                pts.len()
            ),
        ));
    }
    let fit = |k| fit_spline(k, &u, &pts, FIT_LAMBDA).map_err(|e| Error::invalid("track", e.0));
    let knots = match knots {
        KnotPlacement::Uniform => uniform(count),
        KnotPlacement::Adaptive => {
            let set = AdaptiveKnotSettings::scaled(track.length_scale());
            let prelim_count =
                ((period / set.prelim_spacing_m).round() as usize).clamp(8, pts.len() / 2);
            let prelim = fit(uniform(prelim_count))?;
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
    let resid = u
        .iter()
        .zip(&pts)
        .map(|(&ui, p)| {
            let c = spline.eval(ui).p;
            (c[0] - p[0]).hypot(c[1] - p[1])
        })
        .fold(0.0, f64::max);
    Ok((spline, resid))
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
pub fn build(track: &Track, options: &Options) -> Result<Reference> {
    if let Some(doc) = &options.params().initial_spline {
        let spline =
            Spline::from_parts(doc.knots.clone(), doc.periodic, doc.control_points.clone());
        let arc = ArcTable::new(&spline);
        let stations = stations(&spline, &arc, options.step_m(track.length_scale()));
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
    let (spline, fit_residual_max_m) = fit_centre_line(track, count, options.params().knots)?;
    let arc = ArcTable::new(&spline);
    let stations = stations(&spline, &arc, options.step_m(scale));
    Ok(Reference {
        spline,
        arc,
        stations,
        fit_residual_max_m,
    })
}
