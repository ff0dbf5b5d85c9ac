//! Arc length of a spline (periodic or clamped), `L(a, b) = ∫_a^b |T'(u)| du` (FORMULATION.md §3; the
//! paper forgot the square root), by 3-point Gauss–Legendre on pieces of at most
//! [`PIECE_M`] of parameter, and its inversion for sampling at constant arc length.

use super::{PolySpline, Spline};

/// Longest parameter piece integrated by one 3-point Gauss–Legendre rule, m.
pub const PIECE_M: f64 = 4.0;

const GL3_X: [f64; 3] = [-0.774_596_669_241_483_4, 0.0, 0.774_596_669_241_483_4];
const GL3_W: [f64; 3] = [5.0 / 9.0, 8.0 / 9.0, 5.0 / 9.0];

/// Arc length of `spline` from `a` to `b` (`a ≤ b`, one rule) within knot span `span`.
fn gl3(spline: &PolySpline, span: usize, a: f64, b: f64) -> f64 {
    let (m, h) = (0.5 * (a + b), 0.5 * (b - a));
    GL3_X
        .iter()
        .zip(GL3_W)
        .map(|(x, w)| w * spline.eval_on_span(span, m + h * x).speed())
        .sum::<f64>()
        * h
}

/// Cumulative arc length at piece boundaries over one period (of the power form of the
/// spline it was built from, which it keeps for the inversions).
#[derive(Debug, Clone)]
pub struct ArcTable {
    poly: PolySpline,
    /// Piece boundaries in parameter, from `t_0` to `t_0 + P`.
    pub u: Vec<f64>,
    /// Arc length at each boundary; the last entry is the length of the closed curve.
    pub s: Vec<f64>,
    /// The knot span of each piece (piece i runs from `u[i]` to `u[i + 1]`).
    span: Vec<usize>,
}

impl ArcTable {
    /// Build the table: each knot span is split into pieces of at most [`PIECE_M`].
    pub fn new(spline: &Spline) -> ArcTable {
        let poly = PolySpline::new(spline);
        let spline = &poly;
        let k = spline.knots();
        let mut u = vec![k.start()];
        let mut s = vec![0.0];
        let mut spans = Vec::new();
        for span in k.spans() {
            let w = [k.knot(span as isize), k.knot(span as isize + 1)];
            let pieces = ((w[1] - w[0]) / PIECE_M).ceil().max(1.0) as usize;
            for p in 0..pieces {
                let a = w[0] + (w[1] - w[0]) * p as f64 / pieces as f64;
                let b = w[0] + (w[1] - w[0]) * (p + 1) as f64 / pieces as f64;
                u.push(b);
                s.push(s.last().unwrap() + gl3(spline, span, a, b));
                spans.push(span);
            }
        }
        ArcTable {
            poly,
            u,
            s,
            span: spans,
        }
    }

    /// Length of the closed curve.
    pub fn length(&self) -> f64 {
        *self.s.last().unwrap()
    }

    /// Arc length at parameter `u` within `[t_0, t_0 + P]`.
    pub fn s_at(&self, u: f64) -> f64 {
        let spline = &self.poly;
        let i = self
            .u
            .partition_point(|&x| x <= u)
            .clamp(1, self.u.len() - 1)
            - 1;
        self.s[i] + gl3(spline, self.span[i], self.u[i], u)
    }

    /// The parameter at arc length `s` in `[0, length]`: linear guess within the piece (≤ 4 m,
    /// where `|T'|` varies by well under a percent), then one Newton step on `L(t_i, u) − s`.
    pub fn u_at(&self, s: f64) -> f64 {
        let i = self
            .s
            .partition_point(|&x| x <= s)
            .clamp(1, self.s.len() - 1)
            - 1;
        self.u_in_piece(i, s)
    }

    /// [`ArcTable::u_at`] for an `s` in piece `i` (or beyond the ends, for the first and
    /// last piece).
    fn u_in_piece(&self, i: usize, s: f64) -> f64 {
        let spline = &self.poly;
        let (u0, u1, s0, s1) = (self.u[i], self.u[i + 1], self.s[i], self.s[i + 1]);
        let u = u0 + (u1 - u0) * (s - s0) / (s1 - s0);
        let err = s0 + gl3(spline, self.span[i], u0, u) - s;
        u - err / spline.eval_on_span(self.span[i], u).speed()
    }

    /// [`ArcTable::u_at`] of increasing arc lengths, walking the pieces instead of
    /// searching them.
    fn u_at_increasing(&self, s: &[f64]) -> Vec<f64> {
        let last = self.s.len() - 2;
        let mut i = 0;
        s.iter()
            .map(|&sj| {
                while i < last && self.s[i + 1] <= sj {
                    i += 1;
                }
                self.u_in_piece(i, sj)
            })
            .collect()
    }

    /// Parameters of `n + 1` samples at equal arc length `length / n` from the start to the
    /// end (an open line's stations), with their arc lengths.
    pub fn uniform_open(&self, n: usize) -> (Vec<f64>, Vec<f64>) {
        let ds = self.length() / n as f64;
        let s: Vec<f64> = (0..=n).map(|j| j as f64 * ds).collect();
        let mut u = self.u_at_increasing(&s);
        u[n] = self.u[self.u.len() - 1];
        (u, s)
    }

    /// Parameters of `n` samples at equal arc length `length / n` from the start, with their
    /// arc lengths.
    pub fn uniform(&self, n: usize) -> (Vec<f64>, Vec<f64>) {
        let ds = self.length() / n as f64;
        let s: Vec<f64> = (0..n).map(|j| j as f64 * ds).collect();
        let u = self.u_at_increasing(&s);
        (u, s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spline::fit::{chord_params, fit_spline, uniform_knots};

    #[test]
    fn circle_length_and_equal_spacing() {
        let pts: Vec<[f64; 2]> = (0..300)
            .map(|i| {
                let a = std::f64::consts::TAU * i as f64 / 300.0;
                [50.0 * a.cos(), 30.0 * a.sin()]
            })
            .collect();
        let (u, p) = chord_params(&pts);
        let sp = fit_spline(uniform_knots(60, p), &u, &pts, 0.0).unwrap();
        let t = ArcTable::new(&sp);
        // ellipse perimeter (Ramanujan II)
        let (a, b) = (50.0f64, 30.0f64);
        let h = ((a - b) / (a + b)).powi(2);
        let exact =
            std::f64::consts::PI * (a + b) * (1.0 + 3.0 * h / (10.0 + (4.0 - 3.0 * h).sqrt()));
        assert!(
            (t.length() - exact).abs() < 1e-3,
            "{} vs {exact}",
            t.length()
        );
        let (us, ss) = t.uniform(97);
        for (uj, sj) in us.iter().zip(&ss) {
            assert!((t.s_at(*uj) - sj).abs() < 1e-6);
            assert_eq!(*uj, t.u_at(*sj));
        }
    }
}
