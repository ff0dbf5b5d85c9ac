//! Least-squares fit of a cubic B-spline, periodic or clamped (FORMULATION.md §2), and
//! curvature-adaptive knot placement.
//!
//! The fit minimizes `Σ_j |T(u_j) − p_j|² + λ Σ_i |c_{i−1} − 2c_i + c_{i+1}|²` over the control
//! points (the second differences wrap on a periodic spline). Its normal equations
//! `(AᵀA + λDᵀD) c = Aᵀp` are symmetric positive definite and banded, *cyclically* so when
//! periodic (half-bandwidth 3: the wrap couples the first and last rows); they are solved by
//! an envelope (skyline) Cholesky factorization in `O(S)`, not a dense `O(S³)` one.

use super::{Knots, Spline};

/// Envelope Cholesky of a symmetric positive definite matrix: row i keeps columns
/// `first[i]..=i` of the lower triangle. Cholesky creates no fill outside the envelope.
#[derive(Debug, Clone)]
pub struct SkylineCholesky {
    first: Vec<usize>,
    rows: Vec<Vec<f64>>,
}

impl SkylineCholesky {
    /// An all-zero matrix of size `n` whose lower triangle is cyclic-banded with half-width
    /// `band` (entries with `|i − j| ≤ band` or `|i − j| ≥ n − band`).
    pub fn cyclic_band(n: usize, band: usize) -> SkylineCholesky {
        let first: Vec<usize> = (0..n)
            .map(|i| {
                if i + band >= n {
                    0
                } else {
                    i.saturating_sub(band)
                }
            })
            .collect();
        let rows = (0..n).map(|i| vec![0.0; i - first[i] + 1]).collect();
        SkylineCholesky { first, rows }
    }

    /// Add `v` at (i, j) and (j, i) of the symmetric matrix.
    #[inline]
    pub fn add(&mut self, i: usize, j: usize, v: f64) {
        let (r, c) = if i >= j { (i, j) } else { (j, i) };
        debug_assert!(c >= self.first[r], "({r},{c}) outside the envelope");
        self.rows[r][c - self.first[r]] += v;
    }

    /// Factor in place; `Err(i)` if the pivot of row i is not positive.
    pub fn factor(&mut self) -> Result<(), usize> {
        let n = self.rows.len();
        for i in 0..n {
            let fi = self.first[i];
            for j in fi..=i {
                let fj = self.first[j];
                let k0 = fi.max(fj);
                let mut sum = self.rows[i][j - fi];
                for k in k0..j {
                    sum -= self.rows[i][k - fi] * self.rows[j][k - fj];
                }
                if j < i {
                    sum /= self.rows[j][j - fj];
                } else if sum.is_finite() && sum > 0.0 {
                    sum = sum.sqrt();
                } else {
                    return Err(i);
                }
                self.rows[i][j - fi] = sum;
            }
        }
        Ok(())
    }

    /// Solve `L Lᵀ x = b` in place after [`SkylineCholesky::factor`].
    pub fn solve(&self, b: &mut [f64]) {
        let n = self.rows.len();
        for i in 0..n {
            let fi = self.first[i];
            let mut s = b[i];
            for k in fi..i {
                s -= self.rows[i][k - fi] * b[k];
            }
            b[i] = s / self.rows[i][i - fi];
        }
        for i in (0..n).rev() {
            let fi = self.first[i];
            b[i] /= self.rows[i][i - fi];
            let xi = b[i];
            for k in fi..i {
                b[k] -= self.rows[i][k - fi] * xi;
            }
        }
    }
}

/// Why a fit failed: the data, for a caller to read; `Display` gives the message an adapter
/// puts in front of the user.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    /// The normal equations have no positive pivot at control point `row` of `of`: the
    /// points (and the smoothing) do not pin that control point down.
    #[error(
        "the fit's normal equations are singular at control point {row} of {of}: too few points per knot span"
    )]
    Singular {
        /// The control point (row of the normal equations) whose pivot failed.
        row: usize,
        /// How many control points the fit has.
        of: usize,
    },
}

/// Fit control points on `knots` to `points` at parameters `params` (any real values; they
/// are wrapped into the period) with second-difference smoothing weight `lambda`.
pub fn fit_spline(
    knots: Knots,
    params: &[f64],
    points: &[[f64; 2]],
    lambda: f64,
) -> Result<Spline, FitError> {
    let s = knots.len();
    let mut m = SkylineCholesky::cyclic_band(s, 3);
    let mut rhs = [vec![0.0; s], vec![0.0; s]];
    for (&u, p) in params.iter().zip(points) {
        let (span, b) = knots.basis(u);
        for r in 0..4 {
            let i = knots.ctrl_index(span, r);
            for (dim, v) in p.iter().enumerate() {
                rhs[dim][i] += b[0][r] * v;
            }
            for c in 0..=r {
                let j = knots.ctrl_index(span, c);
                m.add(i, j, b[0][r] * b[0][c]);
            }
        }
    }
    if lambda > 0.0 {
        // Σ_i |c_{i−1} − 2c_i + c_{i+1}|²: each term adds w wᵀ with w = (1, −2, 1).
        let w = [1.0, -2.0, 1.0];
        let inner = if knots.is_periodic() { 0..s } else { 1..s - 1 };
        for i in inner {
            let idx = [(i + s - 1) % s, i, (i + 1) % s];
            for a in 0..3 {
                for b in 0..=a {
                    m.add(idx[a], idx[b], lambda * w[a] * w[b]);
                }
            }
        }
    }
    m.factor()
        .map_err(|row| FitError::Singular { row, of: s })?;
    for r in rhs.iter_mut() {
        m.solve(r);
    }
    let ctrl = (0..s).map(|i| [rhs[0][i], rhs[1][i]]).collect();
    Ok(Spline::new(knots, ctrl))
}

/// Chord-length parameters of a closed polyline: `u_0 = 0`, `u_{i+1} = u_i + |p_{i+1} − p_i|`,
/// and the closing length (period) last.
pub fn chord_params(points: &[[f64; 2]]) -> (Vec<f64>, f64) {
    let n = points.len();
    let mut u = Vec::with_capacity(n);
    let mut acc = 0.0;
    for i in 0..n {
        u.push(acc);
        let (a, b) = (points[i], points[(i + 1) % n]);
        acc += (b[0] - a[0]).hypot(b[1] - a[1]);
    }
    (u, acc)
}

/// The periodic interpolating cubic spline of a closed line's points, as `evaluate` scores a
/// foreign line: knots at the chord-length parameters of the points *and* of a midpoint
/// between each pair, placed by the degree-5 Lagrange interpolant through the six nearest
/// points (in the same parameter).
///
/// A cubic spline with knots at its data has second derivatives `f″ − h²/12 f⁗` at the
/// knots (and `+ h²/24 f⁗` mid-span), so through points every 3 m it overshoots the peak
/// curvature of a hairpin by ~1–2%, and stations that fall on the points (a 3 m step on a
/// 3 m line) see all of it. The midpoints halve `h`, quartering that error; their own
/// error, `O(h⁶)`, is far below it.
pub fn interpolating_spline(points: &[[f64; 2]]) -> Result<Spline, FitError> {
    let n = points.len();
    let (u, period) = chord_params(points);
    let (mut params, mut pts) = (Vec::with_capacity(2 * n), Vec::with_capacity(2 * n));
    for i in 0..n {
        params.push(u[i]);
        pts.push(points[i]);
        if n < 6 {
            continue;
        }
        let next = if i + 1 < n { u[i + 1] } else { period };
        let at = 0.5 * (u[i] + next);
        // nodes i−2 ..= i+3, their parameters unwrapped around `at`
        let nodes: Vec<(f64, [f64; 2])> = (0..6)
            .map(|k| {
                let j = (i + n + k) as isize - 2;
                let wraps = j.div_euclid(n as isize) - 1;
                let j = j.rem_euclid(n as isize) as usize;
                (u[j] + wraps as f64 * period, points[j])
            })
            .collect();
        let mut p = [0.0; 2];
        for (a, &(ua, pa)) in nodes.iter().enumerate() {
            let w: f64 = nodes
                .iter()
                .enumerate()
                .filter(|&(b, _)| b != a)
                .map(|(_, &(ub, _))| (at - ub) / (ua - ub))
                .product();
            p[0] += w * pa[0];
            p[1] += w * pa[1];
        }
        params.push(at);
        pts.push(p);
    }
    let mut knots = params.clone();
    knots.push(period);
    fit_spline(Knots::new(knots), &params, &pts, 0.0)
}

/// `count` uniform knots over `[0, period]`.
pub fn uniform_knots(count: usize, period: f64) -> Knots {
    Knots::new(
        (0..=count)
            .map(|i| period * i as f64 / count as f64)
            .collect(),
    )
}

/// Settings of the curvature-adaptive knot placement (FORMULATION.md §2).
#[derive(Debug, Clone, Copy)]
pub struct AdaptiveKnotSettings {
    /// Knot spacing of the preliminary fine fit, m.
    pub prelim_spacing_m: f64,
    /// Window of the moving max and of the moving mean applied to |κ|, m.
    pub smooth_window_m: f64,
    /// Largest knot spacing (on straights), m.
    pub h_max_m: f64,
    /// Smallest knot spacing (in the tightest corners), m.
    pub h_min_m: f64,
    /// Spacing of the grid on which the curvature is sampled and smoothed, m.
    pub grid_m: f64,
}

impl Default for AdaptiveKnotSettings {
    fn default() -> Self {
        AdaptiveKnotSettings::scaled(1.0)
    }
}

impl AdaptiveKnotSettings {
    /// FORMULATION.md §2's settings for a full-size track (10, 40, 150 and 12 m; a 2 m grid) times the
    /// track's length scale.
    pub fn scaled(scale: f64) -> Self {
        AdaptiveKnotSettings {
            prelim_spacing_m: 10.0 * scale,
            smooth_window_m: 40.0 * scale,
            h_max_m: 150.0 * scale,
            h_min_m: 12.0 * scale,
            grid_m: 2.0 * scale,
        }
    }
}

/// Place `count` knots over `[0, period)` with density `ρ(u) = min(1/h_min, 1/h_max + |κ̃(u)|/θ)`,
/// where κ̃ is the curvature of `prelim` smoothed by a moving max and then a moving mean,
/// at equal quantiles of `∫ρ`, with θ found by bracketed regula falsi so that `∫ρ du = count`. Falls back
/// to uniform knots when `count` is outside what the density can express.
pub fn adaptive_knots(prelim: &Spline, count: usize, set: &AdaptiveKnotSettings) -> Knots {
    let period = prelim.knots.period();
    if prelim.knots.is_periodic() {
        adaptive_breaks(prelim, count, set).map_or_else(|| uniform_knots(count, period), Knots::new)
    } else {
        let spans = count - 3;
        adaptive_breaks(prelim, spans, set)
            .map_or_else(|| uniform_clamped(count, period), |b| Knots::clamped(&b))
    }
}

/// `count` control points of a clamped cubic over `[0, length]`: uniform interior knots.
pub fn uniform_clamped(count: usize, length: f64) -> Knots {
    let spans = count - 3;
    let breaks: Vec<f64> = (0..=spans)
        .map(|i| length * i as f64 / spans as f64)
        .collect();
    Knots::clamped(&breaks)
}

/// Breakpoints `b_0 < … < b_spans` over the prelim spline's domain with the density above;
/// `None` where the count is outside what the density can express.
fn adaptive_breaks(prelim: &Spline, count: usize, set: &AdaptiveKnotSettings) -> Option<Vec<f64>> {
    let periodic = prelim.knots.is_periodic();
    let period = prelim.knots.period();
    let t0 = prelim.knots.start();
    let n = ((period / set.grid_m).ceil() as usize).max(8);
    let g = period / n as f64;
    let poly = super::PolySpline::new(prelim);
    let mut cursor = prelim.knots.spans().start;
    let kappa: Vec<f64> = (0..n)
        .map(|i| {
            poly.eval_from(t0 + (i as f64 + 0.5) * g, &mut cursor)
                .curvature()
                .abs()
        })
        .collect();
    let half = ((0.5 * set.smooth_window_m / g).round() as usize).max(1);
    let kmax = moving(&kappa, half, periodic, |w| {
        w.iter().cloned().fold(0.0, f64::max)
    });
    let ksm = moving(&kmax, half, periodic, |w| {
        w.iter().sum::<f64>() / w.len() as f64
    });
    let (lo, hi) = (period / set.h_max_m, period / set.h_min_m);
    let target = count as f64;
    if target <= lo * 1.0001 || target >= hi * 0.9999 {
        return None;
    }
    let density = |theta: f64| -> Vec<f64> {
        ksm.iter()
            .map(|k| (1.0 / set.h_max_m + k / theta).min(1.0 / set.h_min_m))
            .collect()
    };
    let total = |theta: f64| {
        ksm.iter()
            .map(|k| (1.0 / set.h_max_m + k / theta).min(1.0 / set.h_min_m))
            .sum::<f64>()
            * g
    };
    // ∫ρ falls as θ grows: regula falsi (Illinois) on log θ, bracketed; ∫ρ is smooth in
    // log θ but for where ρ meets its caps, so this needs ~10 evaluations where bisection
    // to the same precision took 60
    let (mut a, mut b) = (1e-9f64.ln(), 1e3f64.ln());
    let (mut fa, mut fb) = (total(a.exp()) - target, total(b.exp()) - target);
    if fb > 0.0 || fa < 0.0 {
        return None;
    }
    let mut side = 0i8;
    for _ in 0..100 {
        let c = if fa == fb {
            0.5 * (a + b)
        } else {
            (a * fb - b * fa) / (fb - fa)
        };
        // keep the new point strictly inside the bracket
        let c = if c > a.min(b) && c < a.max(b) {
            c
        } else {
            0.5 * (a + b)
        };
        let fc = total(c.exp()) - target;
        if fc.abs() <= 1e-12 * target || (b - a).abs() < 1e-13 {
            a = c;
            b = c;
            break;
        }
        if fc > 0.0 {
            // the root is above c
            a = c;
            fa = fc;
            if side == 1 {
                fb *= 0.5;
            }
            side = 1;
        } else {
            b = c;
            fb = fc;
            if side == -1 {
                fa *= 0.5;
            }
            side = -1;
        }
    }
    let rho = density((0.5 * (a + b)).exp());
    let mut cum = Vec::with_capacity(n + 1);
    cum.push(0.0);
    for r in &rho {
        cum.push(cum.last().unwrap() + r * g);
    }
    let ftot = cum[n];
    let mut knots = Vec::with_capacity(count + 1);
    let mut cell = 0;
    for i in 0..count {
        let f = ftot * i as f64 / count as f64;
        while cell + 1 < n && cum[cell + 1] <= f {
            cell += 1;
        }
        let frac = (f - cum[cell]) / (cum[cell + 1] - cum[cell]);
        knots.push(t0 + (cell as f64 + frac) * g);
    }
    knots.push(t0 + period);
    Some(knots)
}

/// Moving-window reduction with half-width `half` samples: wrapping around (periodic) or
/// truncated at the ends (open).
fn moving(v: &[f64], half: usize, periodic: bool, f: impl Fn(&[f64]) -> f64) -> Vec<f64> {
    let n = v.len();
    if periodic {
        // pad by `half` on each side, wrapping, so that every window is one slice
        let ext: Vec<f64> = (0..n + 2 * half)
            .map(|j| v[(j + n * (1 + half / n) - half) % n])
            .collect();
        (0..n).map(|i| f(&ext[i..=i + 2 * half])).collect()
    } else {
        (0..n)
            .map(|i| f(&v[i.saturating_sub(half)..(i + half + 1).min(n)]))
            .collect()
    }
}

/// Chord-length parameters of an open polyline: `u_0 = 0`, and its length last.
pub fn chord_params_open(points: &[[f64; 2]]) -> (Vec<f64>, f64) {
    let mut u = Vec::with_capacity(points.len());
    let mut acc = 0.0;
    for (i, p) in points.iter().enumerate() {
        if i > 0 {
            acc += (p[0] - points[i - 1][0]).hypot(p[1] - points[i - 1][1]);
        }
        u.push(acc);
    }
    (u, acc)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// `n` points on a circle of radius `r` about the origin, counter-clockwise.
    pub(crate) fn circle(n: usize, r: f64) -> Vec<[f64; 2]> {
        (0..n)
            .map(|i| {
                let a = std::f64::consts::TAU * i as f64 / n as f64;
                [r * a.cos(), r * a.sin()]
            })
            .collect()
    }

    #[test]
    fn skyline_cholesky_solves_a_cyclic_banded_system() {
        let n = 12;
        let mut m = SkylineCholesky::cyclic_band(n, 3);
        let mut dense = vec![vec![0.0; n]; n];
        for i in 0..n {
            for d in 0..=3usize {
                let j = (i + d) % n;
                let v = if d == 0 {
                    10.0
                } else {
                    1.0 / (d as f64 + i as f64 * 0.1)
                };
                m.add(i, j, v);
                dense[i][j] += v;
                if i != j {
                    dense[j][i] += v;
                }
            }
        }
        let x: Vec<f64> = (0..n).map(|i| (i as f64).sin()).collect();
        let mut b: Vec<f64> = (0..n)
            .map(|i| (0..n).map(|j| dense[i][j] * x[j]).sum())
            .collect();
        m.factor().unwrap();
        m.solve(&mut b);
        for i in 0..n {
            assert!((b[i] - x[i]).abs() < 1e-12);
        }
    }

    /// Points on span 3 only of 8 uniform periodic spans pin down control points 0..=3; the
    /// Cholesky factor of the normal equations first fails at control point 4.
    #[test]
    fn a_fit_with_points_on_one_span_is_singular_at_the_first_free_control_point() {
        let u: Vec<f64> = (0..10).map(|i| 3.05 + 0.09 * i as f64).collect();
        let pts: Vec<[f64; 2]> = u.iter().map(|&t| [t, t * t]).collect();
        match fit_spline(uniform_knots(8, 8.0), &u, &pts, 0.0) {
            Err(FitError::Singular { row, of }) => assert_eq!((row, of), (4, 8)),
            other => panic!("{:?}", other.map(|_| "a spline")),
        }
    }

    /// The wording users and clients see is the one the string error had (issue 9).
    #[test]
    fn the_fit_error_keeps_the_wording_of_the_string_error() {
        assert_eq!(
            FitError::Singular { row: 4, of: 8 }.to_string(),
            "the fit's normal equations are singular at control point 4 of 8: too few points per knot span"
        );
    }

    #[test]
    fn fit_of_a_circle_has_radius_and_curvature_of_the_circle() {
        let pts = circle(200, 100.0);
        let (u, period) = chord_params(&pts);
        let s = fit_spline(uniform_knots(40, period), &u, &pts, 0.0).unwrap();
        for i in 0..100 {
            let c = s.eval(i as f64 * period / 100.0);
            assert!((c.p[0].hypot(c.p[1]) - 100.0).abs() < 1e-3);
            assert!((c.curvature() - 0.01).abs() < 5e-5, "{}", c.curvature());
        }
    }

    #[test]
    fn adaptive_knots_are_denser_where_the_line_curves() {
        // a stadium: two 300 m straights and two 60 m-radius half circles
        let mut pts = Vec::new();
        let r = 60.0;
        for i in 0..60 {
            pts.push([i as f64 * 5.0, -r]);
        }
        for i in 0..38 {
            let a = -std::f64::consts::FRAC_PI_2 + std::f64::consts::PI * i as f64 / 38.0;
            pts.push([300.0 + r * a.cos(), r * a.sin()]);
        }
        for i in 0..60 {
            pts.push([300.0 - i as f64 * 5.0, r]);
        }
        for i in 0..38 {
            let a = std::f64::consts::FRAC_PI_2 + std::f64::consts::PI * i as f64 / 38.0;
            pts.push([r * a.cos(), r * a.sin()]);
        }
        let (u, period) = chord_params(&pts);
        let prelim = fit_spline(
            uniform_knots((period / 10.0) as usize, period),
            &u,
            &pts,
            1e-3,
        )
        .unwrap();
        let k = adaptive_knots(&prelim, 20, &AdaptiveKnotSettings::default());
        assert_eq!(k.len(), 20);
        let spans: Vec<f64> = k.as_slice().windows(2).map(|w| w[1] - w[0]).collect();
        // the straight from u≈0..300 gets the longest spans
        let straight = spans[..3].iter().cloned().fold(0.0, f64::max);
        let corner = spans.iter().cloned().fold(f64::INFINITY, f64::min);
        assert!(straight > 2.0 * corner, "{spans:?}");
    }
}
