//! Cubic B-splines on non-uniform knots, periodic (closed lines) or clamped (open lines):
//! evaluation of the position and its first two derivatives, a piecewise power form for
//! dense sampling, the least-squares fit of §2 of FORMULATION.md, the curvature-adaptive knot
//! placement, and arc length (§3).
//!
//! A periodic cubic B-spline with S control points `c_i` on knots `t_0 < … < t_S`
//! (`t_S = t_0 + P`, P the period) is `T(u) = Σ_i c_i B_i(u)`, where `B_i` is the cubic
//! basis on the periodically extended knots `t_{k+S} = t_k + P`, supported on
//! `[t_i, t_{i+4}]`. On the span `[t_k, t_{k+1})` exactly `B_{k−3} … B_k` (indices mod S)
//! are non-zero, so every evaluation touches four control points.

pub mod arclength;
pub mod fit;

/// Spline degree (cubic).
pub const DEGREE: usize = 3;

/// Values of the four non-zero basis functions on a span and their first two derivatives:
/// `d[order][r]` is `d^order B_{span−3+r} / du^order`.
pub type BasisDerivs = [[f64; 4]; 3];

/// Why a knot vector is not valid ([`Knots::check`], [`Knots::check_clamped`]): the data, for
/// a caller to read; `Display` gives the message an adapter puts in front of the user.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum KnotError {
    /// A periodic vector with fewer than 5 knots (4 control points).
    #[error("needs at least 5 knots (4 control points), got {got}")]
    TooFewPeriodic {
        /// How many knots were given.
        got: usize,
    },
    /// Of periodic knots `index` (`knot`) and `index + 1` (`next`), one is not finite or
    /// `next` does not exceed `knot`.
    #[error(
        "knots must be finite and strictly increasing, but knot {index} = {knot} and knot {} = {next}",
        .index + 1
    )]
    NotIncreasing {
        /// The first knot of the offending pair.
        index: usize,
        /// Its value.
        knot: f64,
        /// The value of knot `index + 1`.
        next: f64,
    },
    /// A clamped vector with fewer than 8 knots (4 control points).
    #[error("a clamped cubic needs at least 8 knots (4 control points), got {got}")]
    TooFewClamped {
        /// How many knots were given.
        got: usize,
    },
    /// A clamped vector with a knot that is not finite.
    #[error("knots must be finite")]
    NotFinite,
    /// A clamped vector whose first four or last four knots are not all equal.
    #[error("a clamped knot vector repeats its first and last knot four times")]
    EndsNotRepeated,
    /// Clamped knot `index + 1` (`next`) does not exceed knot `index` (`knot`), for `index`
    /// from 3 (the start) to S − 1 (the last interior knot).
    #[error(
        "interior knots must increase strictly, but knot {index} = {knot} and knot {} = {next}",
        .index + 1
    )]
    InteriorNotIncreasing {
        /// The first knot of the offending pair.
        index: usize,
        /// Its value.
        knot: f64,
        /// The value of knot `index + 1`.
        next: f64,
    },
}

/// A knot vector for cubic B-splines with S control points, either
/// - **periodic** (closed lines): S+1 increasing knots `t_0..t_S`, the last one period past the
///   first, extended periodically (`t_{k+S} = t_k + P`); spans 0..S; or
/// - **clamped** (open lines): S+4 knots, the first four equal (the start), the last four equal
///   (the end), strictly increasing in between; spans 3..S, and the curve starts at the first
///   control point tangent to the second, and ends likewise.
#[derive(Debug, Clone, PartialEq)]
pub struct Knots {
    knots: Vec<f64>,
    periodic: bool,
}

impl Knots {
    /// Periodic knots `t_0..t_S` (S ≥ 4, strictly increasing). Panics on a malformed vector:
    /// callers build knots themselves or check them first ([`Knots::check`]).
    pub fn new(knots: Vec<f64>) -> Knots {
        Self::check(&knots).expect("valid periodic knots");
        Knots {
            knots,
            periodic: true,
        }
    }

    /// Clamped knots from the breakpoints `b_0 < … < b_m` (m ≥ 1 spans): the ends repeated to
    /// multiplicity four, S = m + 3 control points.
    pub fn clamped(breaks: &[f64]) -> Knots {
        let mut knots = vec![breaks[0]; 3];
        knots.extend_from_slice(breaks);
        knots.extend(std::iter::repeat_n(*breaks.last().unwrap(), 3));
        Self::check_clamped(&knots).expect("valid clamped knots");
        Knots {
            knots,
            periodic: false,
        }
    }

    /// Clamped knots from a full knot vector (as in a spline document).
    pub fn clamped_from_vector(knots: Vec<f64>) -> Knots {
        Self::check_clamped(&knots).expect("valid clamped knots");
        Knots {
            knots,
            periodic: false,
        }
    }

    /// Why `knots` is not a valid periodic knot vector, if it is not.
    pub fn check(knots: &[f64]) -> Result<(), KnotError> {
        if knots.len() < 5 {
            return Err(KnotError::TooFewPeriodic { got: knots.len() });
        }
        for (i, w) in knots.windows(2).enumerate() {
            if !(w[0].is_finite() && w[1].is_finite() && w[1] > w[0]) {
                return Err(KnotError::NotIncreasing {
                    index: i,
                    knot: w[0],
                    next: w[1],
                });
            }
        }
        Ok(())
    }

    /// Why `knots` is not a valid clamped knot vector, if it is not.
    pub fn check_clamped(knots: &[f64]) -> Result<(), KnotError> {
        let n = knots.len();
        if n < 8 {
            return Err(KnotError::TooFewClamped { got: n });
        }
        if knots.iter().any(|k| !k.is_finite()) {
            return Err(KnotError::NotFinite);
        }
        if knots[..4].iter().any(|&k| k != knots[0])
            || knots[n - 4..].iter().any(|&k| k != knots[n - 1])
        {
            return Err(KnotError::EndsNotRepeated);
        }
        for i in 3..n - 4 {
            if knots[i + 1] <= knots[i] {
                return Err(KnotError::InteriorNotIncreasing {
                    index: i,
                    knot: knots[i],
                    next: knots[i + 1],
                });
            }
        }
        Ok(())
    }

    /// Whether the knots are periodic.
    pub fn is_periodic(&self) -> bool {
        self.periodic
    }

    /// Number of control points S.
    pub fn len(&self) -> usize {
        if self.periodic {
            self.knots.len() - 1
        } else {
            self.knots.len() - 4
        }
    }

    /// Always false: a knot vector has at least four control points.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// The raw knots.
    pub fn as_slice(&self) -> &[f64] {
        &self.knots
    }

    /// The spans with non-zero length, by index: `0..S` periodic, `3..S` clamped.
    pub fn spans(&self) -> std::ops::Range<usize> {
        if self.periodic {
            0..self.len()
        } else {
            3..self.len()
        }
    }

    /// Start of the parameter domain.
    pub fn start(&self) -> f64 {
        if self.periodic {
            self.knots[0]
        } else {
            self.knots[3]
        }
    }

    /// Length of the parameter domain (the period of a periodic spline).
    pub fn period(&self) -> f64 {
        if self.periodic {
            self.knots[self.len()] - self.knots[0]
        } else {
            self.knots[self.len()] - self.knots[3]
        }
    }

    /// Knot `k`: of the periodic extension for any integer `k`, or of the clamped vector
    /// (indices outside it clamp to its ends).
    #[inline]
    pub fn knot(&self, k: isize) -> f64 {
        if !self.periodic {
            return self.knots[k.clamp(0, self.knots.len() as isize - 1) as usize];
        }
        let s = self.len() as isize;
        // the common cases without a division: within one period of the stored knots
        if (0..s).contains(&k) {
            return self.knots[k as usize];
        }
        if (s..2 * s).contains(&k) {
            return self.knots[(k - s) as usize] + self.period();
        }
        if (-s..0).contains(&k) {
            return self.knots[(k + s) as usize] - self.period();
        }
        let q = k.div_euclid(s);
        let r = k.rem_euclid(s) as usize;
        self.knots[r] + q as f64 * self.period()
    }

    /// Wrap `u` into `[t_0, t_0 + P)` (periodic) or clamp it to the domain (clamped).
    #[inline]
    pub fn wrap(&self, u: f64) -> f64 {
        let (t0, p) = (self.start(), self.period());
        if !self.periodic {
            return u.clamp(t0, t0 + p);
        }
        // already inside, or one period off: no division (a floating remainder is a
        // library call costing more than the evaluation it precedes)
        if u >= t0 && u < t0 + p {
            return u;
        }
        let mut w = if u < t0 && u >= t0 - p {
            u + p
        } else if u >= t0 + p && u < t0 + 2.0 * p {
            u - p
        } else {
            far_wrap(u, t0, p)
        };
        if w >= t0 + p {
            w -= p;
        }
        if w < t0 {
            w = t0;
        }
        w
    }

    /// The span `k` with `t_k ≤ u < t_{k+1}` for `u` already wrapped (the last span for the
    /// end of a clamped domain).
    #[inline]
    pub fn span(&self, u: f64) -> usize {
        let s = self.len();
        if self.periodic {
            let k = self.knots[1..s].partition_point(|&t| t <= u);
            k.min(s - 1)
        } else {
            (3 + self.knots[4..s].partition_point(|&t| t <= u)).min(s - 1)
        }
    }

    /// Index of control point `r` (0..4) of `span`: `(span − 3 + r) mod S` periodic,
    /// `span − 3 + r` clamped.
    #[inline]
    pub fn ctrl_index(&self, span: usize, r: usize) -> usize {
        if self.periodic {
            let s = self.len();
            let i = span + s + r - DEGREE;
            // no division in the usual case (span < s, r < 4): i < 2s
            if i < s {
                i
            } else if i < 2 * s {
                i - s
            } else {
                i % s
            }
        } else {
            span + r - DEGREE
        }
    }

    /// Greville abscissa of basis i, `(t_{i+1} + t_{i+2} + t_{i+3}) / 3`, wrapped: where
    /// control point i has the most influence (for clamped knots, the first and last are the
    /// ends of the domain).
    pub fn greville(&self, i: usize) -> f64 {
        let i = i as isize;
        self.wrap((self.knot(i + 1) + self.knot(i + 2) + self.knot(i + 3)) / 3.0)
    }

    /// Non-zero basis values and derivatives at `u` (wrapped first); returns the span.
    /// This is algorithm A2.3 of Piegl & Tiller, *The NURBS Book*, for degree 3, two
    /// derivatives, on the periodically extended knots.
    pub fn basis(&self, u: f64) -> (usize, BasisDerivs) {
        let u = self.wrap(u);
        let k = self.span(u);
        (k, self.basis_on_span(k, u))
    }

    /// As [`Knots::basis`] with the span given (u may lie just outside it).
    ///
    /// Cox–de Boor for the values, keeping the degree-1 and degree-2 functions, whose
    /// scaled differences are the derivatives: `N'_{k,3} = 3 (N_{k,2}/(t_{k+3} − t_k) −
    /// N_{k+1,2}/(t_{k+4} − t_{k+1}))`, and `N''` likewise from `N'_{k,2}`. Every
    /// denominator spans the (non-empty) span, so none is zero, clamped ends included.
    #[inline]
    pub fn basis_on_span(&self, span: usize, u: f64) -> BasisDerivs {
        let i = span as isize;
        // t[j] = t_{i − 2 + j}, j = 0..6
        let t = [
            self.knot(i - 2),
            self.knot(i - 1),
            self.knot(i),
            self.knot(i + 1),
            self.knot(i + 2),
            self.knot(i + 3),
        ];
        // degree 1: N_{i−1,1}, N_{i,1}
        let h1 = [t[3] - t[1], t[4] - t[2]];
        let w0 = t[3] - t[2];
        let n1 = [(t[3] - u) / w0, (u - t[2]) / w0];
        // degree 2: N_{i−2,2}, N_{i−1,2}, N_{i,2}
        let a = [n1[0] / h1[0], n1[1] / h1[1]];
        let n2 = [
            (t[3] - u) * a[0],
            (u - t[1]) * a[0] + (t[4] - u) * a[1],
            (u - t[2]) * a[1],
        ];
        // degree 3 from the degree-2 functions over t_{k+3} − t_k
        let h2 = [t[3] - t[0], t[4] - t[1], t[5] - t[2]];
        let d2 = [n2[0] / h2[0], n2[1] / h2[1], n2[2] / h2[2]];
        let n3 = [
            (t[3] - u) * d2[0],
            (u - t[0]) * d2[0] + (t[4] - u) * d2[1],
            (u - t[1]) * d2[1] + (t[5] - u) * d2[2],
            (u - t[2]) * d2[2],
        ];
        // N'_{k,2} = 2 (N_{k,1}/(t_{k+2} − t_k) − N_{k+1,1}/(t_{k+3} − t_{k+1}))
        let dn2 = [-2.0 * a[0], 2.0 * (a[0] - a[1]), 2.0 * a[1]];
        let e2 = [dn2[0] / h2[0], dn2[1] / h2[1], dn2[2] / h2[2]];
        [
            n3,
            [
                -3.0 * d2[0],
                3.0 * (d2[0] - d2[1]),
                3.0 * (d2[1] - d2[2]),
                3.0 * d2[2],
            ],
            [
                -3.0 * e2[0],
                3.0 * (e2[0] - e2[1]),
                3.0 * (e2[1] - e2[2]),
                3.0 * e2[2],
            ],
        ]
    }

    /// The general algorithm (A2.3 of Piegl & Tiller), the reference of the unrolled one.
    #[cfg(test)]
    fn basis_on_span_general(&self, span: usize, u: f64) -> BasisDerivs {
        const P: usize = DEGREE;
        let i = span as isize;
        let mut left = [0.0; P + 1];
        let mut right = [0.0; P + 1];
        let mut ndu = [[0.0f64; P + 1]; P + 1];
        ndu[0][0] = 1.0;
        for j in 1..=P {
            left[j] = u - self.knot(i + 1 - j as isize);
            right[j] = self.knot(i + j as isize) - u;
            let mut saved = 0.0;
            for r in 0..j {
                ndu[j][r] = right[r + 1] + left[j - r];
                let temp = ndu[r][j - 1] / ndu[j][r];
                ndu[r][j] = saved + right[r + 1] * temp;
                saved = left[j - r] * temp;
            }
            ndu[j][j] = saved;
        }
        let mut ders = [[0.0f64; P + 1]; 3];
        for j in 0..=P {
            ders[0][j] = ndu[j][P];
        }
        let p = P as isize;
        for r in 0..=p {
            let mut a = [[0.0f64; P + 1]; 2];
            let (mut s1, mut s2) = (0usize, 1usize);
            a[0][0] = 1.0;
            for kk in 1..=2isize {
                let mut d = 0.0;
                let rk = r - kk;
                let pk = p - kk;
                if r >= kk {
                    a[s2][0] = a[s1][0] / ndu[(pk + 1) as usize][rk as usize];
                    d = a[s2][0] * ndu[rk as usize][pk as usize];
                }
                let j1 = if rk >= -1 { 1 } else { -rk };
                let j2 = if r - 1 <= pk { kk - 1 } else { p - r };
                for j in j1..=j2 {
                    let (ju, rkj) = (j as usize, (rk + j) as usize);
                    a[s2][ju] = (a[s1][ju] - a[s1][ju - 1]) / ndu[(pk + 1) as usize][rkj];
                    d += a[s2][ju] * ndu[rkj][pk as usize];
                }
                if r <= pk {
                    a[s2][kk as usize] =
                        -a[s1][(kk - 1) as usize] / ndu[(pk + 1) as usize][r as usize];
                    d += a[s2][kk as usize] * ndu[r as usize][pk as usize];
                }
                ders[kk as usize][r as usize] = d;
                std::mem::swap(&mut s1, &mut s2);
            }
        }
        // multiply by p!/(p−k)!
        for j in 0..=P {
            ders[1][j] *= 3.0;
            ders[2][j] *= 6.0;
        }
        ders
    }
}

/// Position and first two derivatives of a planar curve at one parameter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CurvePoint {
    /// T(u).
    pub p: [f64; 2],
    /// T'(u).
    pub d1: [f64; 2],
    /// T''(u).
    pub d2: [f64; 2],
}

impl CurvePoint {
    /// Signed curvature `κ = (x'y'' − y'x'') / (x'² + y'²)^{3/2}`, positive in left turns.
    pub fn curvature(&self) -> f64 {
        let d = self.d1[0] * self.d1[0] + self.d1[1] * self.d1[1];
        (self.d1[0] * self.d2[1] - self.d1[1] * self.d2[0]) / (d * d.sqrt())
    }

    /// Speed `|T'(u)|`.
    pub fn speed(&self) -> f64 {
        (self.d1[0] * self.d1[0] + self.d1[1] * self.d1[1]).sqrt()
    }

    /// Unit tangent.
    pub fn tangent(&self) -> [f64; 2] {
        let v = self.speed();
        [self.d1[0] / v, self.d1[1] / v]
    }

    /// Unit left normal `(−τ_y, τ_x)`.
    pub fn normal(&self) -> [f64; 2] {
        let t = self.tangent();
        [-t[1], t[0]]
    }
}

/// A cubic B-spline curve in the plane, periodic or clamped as its [`Knots`] are.
#[derive(Debug, Clone, PartialEq)]
pub struct Spline {
    /// The knots.
    pub knots: Knots,
    /// Control points, [`Knots::len`] of them (one per span of a periodic spline; S = spans
    /// + 3 for a clamped one).
    pub ctrl: Vec<[f64; 2]>,
}

impl Spline {
    /// A spline from knots and their [`Knots::len`] control points.
    pub fn new(knots: Knots, ctrl: Vec<[f64; 2]>) -> Spline {
        assert_eq!(knots.len(), ctrl.len(), "one control point per span");
        Spline { knots, ctrl }
    }

    /// A spline from a knot vector that is periodic or clamped (as in a spline document,
    /// checked by the caller) and its control points.
    pub fn from_parts(knots: Vec<f64>, periodic: bool, ctrl: Vec<[f64; 2]>) -> Spline {
        let knots = if periodic {
            Knots::new(knots)
        } else {
            Knots::clamped_from_vector(knots)
        };
        Spline::new(knots, ctrl)
    }

    /// Evaluate with precomputed basis (`span`, `b`).
    #[inline]
    pub fn eval_basis(&self, span: usize, b: &BasisDerivs) -> CurvePoint {
        let mut out = CurvePoint {
            p: [0.0; 2],
            d1: [0.0; 2],
            d2: [0.0; 2],
        };
        for r in 0..4 {
            let c = self.ctrl[self.knots.ctrl_index(span, r)];
            for (dim, cv) in c.iter().enumerate() {
                out.p[dim] += b[0][r] * cv;
                out.d1[dim] += b[1][r] * cv;
                out.d2[dim] += b[2][r] * cv;
            }
        }
        out
    }

    /// Evaluate at `u` (wrapped into the period).
    pub fn eval(&self, u: f64) -> CurvePoint {
        let (span, b) = self.knots.basis(u);
        self.eval_basis(span, &b)
    }

    /// The same curve with a knot at the middle of every span (Boehm's knot insertion): twice
    /// the spans and control points (periodic; a clamped spline gains one per span), so a
    /// loop that starts from it has finer control of the line it already has.
    pub fn with_halved_spans(&self) -> Spline {
        let periodic = self.knots.is_periodic();
        let mut t = self.knots.as_slice().to_vec();
        let mut ctrl = self.ctrl.clone();
        let (first, last) = if periodic {
            (0, t.len() - 1)
        } else {
            (3, t.len() - 4)
        };
        let mids: Vec<f64> = (first..last).map(|k| 0.5 * (t[k] + t[k + 1])).collect();
        for x in mids {
            (t, ctrl) = insert_knot(&t, &ctrl, periodic, x);
        }
        Spline::from_parts(t, periodic, ctrl)
    }
}

/// Insert the knot `x` (inside the domain, not at a knot) into the cubic B-spline of knot
/// vector `t` and control points `p` (periodic: `t_0..t_S` with one control point per span;
/// clamped: the full vector): the same curve, one knot and one control point more. With
/// `x` in span `k`, control points `k − 2..=k` become `(1 − a_i) p_{i−1} + a_i p_i`,
/// `a_i = (x − t_i) / (t_{i+3} − t_i)`, indices of a periodic spline taken around the lap.
fn insert_knot(t: &[f64], p: &[[f64; 2]], periodic: bool, x: f64) -> (Vec<f64>, Vec<[f64; 2]>) {
    let n = p.len();
    let k = t.partition_point(|&v| v <= x) - 1;
    let knots = if periodic {
        Knots::new(t.to_vec())
    } else {
        Knots::clamped_from_vector(t.to_vec())
    };
    let at = |i: isize| p[i.rem_euclid(n as isize) as usize];
    let new: Vec<[f64; 2]> = (k as isize - 2..=k as isize)
        .map(|i| {
            let a = (x - knots.knot(i)) / (knots.knot(i + 3) - knots.knot(i));
            let (pm, pi) = (at(i - 1), at(i));
            [(1.0 - a) * pm[0] + a * pi[0], (1.0 - a) * pm[1] + a * pi[1]]
        })
        .collect();
    let mut q: Vec<[f64; 2]> = (0..=n)
        .map(|j| if j + 3 <= k { p[j] } else { p[(j + n - 1) % n] })
        .collect();
    for (r, i) in (k as isize - 2..=k as isize).enumerate() {
        q[i.rem_euclid(n as isize + 1) as usize] = new[r];
    }
    let mut t2 = t.to_vec();
    t2.insert(k + 1, x);
    (t2, q)
}

/// `u` wrapped into `[t0, t0 + p)` by a floating remainder: out of line, or the compiler
/// computes the remainder (a library call) on every wrap and selects it away.
#[cold]
#[inline(never)]
fn far_wrap(u: f64, t0: f64, p: f64) -> f64 {
    (u - t0).rem_euclid(p) + t0
}

/// Intervals per span at which [`PolySpline::derivative_bounds`] samples `|T'|`.
pub const BOUND_SAMPLES: usize = 8;

/// A spline (periodic or clamped) in piecewise power form, `T(u) = Σ_k a_k (u − t_span)^k`
/// per span:
/// the same curve as a [`Spline`], evaluated by Horner's rule (for dense sampling).
#[derive(Debug, Clone)]
pub struct PolySpline {
    knots: Knots,
    coef: Vec<[[f64; 2]; 4]>,
}

impl PolySpline {
    /// Convert: on each span take T, T', T''/2 at the span's start and the (constant) third
    /// derivative from the change of T'' over the span.
    pub fn new(spline: &Spline) -> PolySpline {
        let k = &spline.knots;
        let coef = k
            .spans()
            .map(|span| {
                let (a, b) = (k.knot(span as isize), k.knot(span as isize + 1));
                let c0 = spline.eval_basis(span, &k.basis_on_span(span, a));
                let c1 = spline.eval_basis(span, &k.basis_on_span(span, b));
                let mut out = [[0.0; 2]; 4];
                for d in 0..2 {
                    out[0][d] = c0.p[d];
                    out[1][d] = c0.d1[d];
                    out[2][d] = 0.5 * c0.d2[d];
                    out[3][d] = (c1.d2[d] - c0.d2[d]) / (6.0 * (b - a));
                }
                out
            })
            .collect();
        PolySpline {
            knots: k.clone(),
            coef,
        }
    }

    /// Upper bounds of `|T'|` and `|T''|` over the whole curve. On a span `T''` is linear,
    /// so `|T''|` peaks at an end (exact); `|T'|` is bounded by its largest value at
    /// [`BOUND_SAMPLES`] + 1 equally spaced points plus `max|T''|` times the distance to the
    /// nearest of them (within a few per cent of the true maximum on fitted tracks, where
    /// the triangle inequality on the coefficients was about twice it).
    pub fn derivative_bounds(&self) -> (f64, f64) {
        let norm = |v: [f64; 2]| (v[0] * v[0] + v[1] * v[1]).sqrt();
        let (mut b1, mut b2) = (0.0f64, 0.0f64);
        for (c, span) in self.coef.iter().zip(self.knots.spans()) {
            let len = self.knots.knot(span as isize + 1) - self.knots.knot(span as isize);
            let d2 = |x: f64| {
                norm([
                    2.0 * c[2][0] + 6.0 * c[3][0] * x,
                    2.0 * c[2][1] + 6.0 * c[3][1] * x,
                ])
            };
            let span_b2 = d2(0.0).max(d2(len));
            let d1 = |x: f64| {
                norm([
                    c[1][0] + x * (2.0 * c[2][0] + 3.0 * c[3][0] * x),
                    c[1][1] + x * (2.0 * c[2][1] + 3.0 * c[3][1] * x),
                ])
            };
            let sampled = (0..=BOUND_SAMPLES)
                .map(|i| d1(len * i as f64 / BOUND_SAMPLES as f64))
                .fold(0.0f64, f64::max);
            b1 = b1.max(sampled + span_b2 * len / (2 * BOUND_SAMPLES) as f64);
            b2 = b2.max(span_b2);
        }
        (b1, b2)
    }

    /// The knots.
    pub fn knots(&self) -> &Knots {
        &self.knots
    }

    /// Evaluate at `u` (wrapped).
    #[inline]
    pub fn eval(&self, u: f64) -> CurvePoint {
        let u = self.knots.wrap(u);
        let span = self.knots.span(u);
        self.eval_on_span(span, u)
    }

    /// Evaluate at `u` (wrapped), looking for its span first at `*span` and the next one
    /// (where a caller walking along the curve will find it) before searching; `*span`
    /// becomes the span of `u`.
    #[inline]
    pub fn eval_from(&self, u: f64, span: &mut usize) -> CurvePoint {
        let u = self.knots.wrap(u);
        let t = self.knots.as_slice();
        let spans = self.knots.spans();
        let within = |k: usize| spans.contains(&k) && t[k] <= u && u < t[k + 1];
        let k = if within(*span) {
            *span
        } else if within(*span + 1) {
            *span + 1
        } else {
            self.knots.span(u)
        };
        *span = k;
        self.eval_on_span(k, u)
    }

    /// Evaluate on a given span.
    #[inline]
    pub fn eval_on_span(&self, span: usize, u: f64) -> CurvePoint {
        let c = &self.coef[span - self.knots.spans().start];
        // a span's own start: a stored knot (spans are 0..S periodic, 3..S clamped)
        let x = u - self.knots.as_slice()[span];
        let mut out = CurvePoint {
            p: [0.0; 2],
            d1: [0.0; 2],
            d2: [0.0; 2],
        };
        for d in 0..2 {
            out.p[d] = c[0][d] + x * (c[1][d] + x * (c[2][d] + x * c[3][d]));
            out.d1[d] = c[1][d] + x * (2.0 * c[2][d] + x * 3.0 * c[3][d]);
            out.d2[d] = 2.0 * c[2][d] + x * 6.0 * c[3][d];
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Halving every span keeps the curve: a periodic spline of uneven knots (and a
    /// clamped one) evaluates to the same points, with its knots and twice (or one per span
    /// more) control points.
    #[test]
    fn halving_the_spans_keeps_the_curve() {
        let knots = vec![0.0, 7.0, 11.0, 20.0, 26.0, 37.0, 41.0, 50.0];
        let ctrl: Vec<[f64; 2]> = (0..7)
            .map(|i| {
                let a = i as f64 * 0.9;
                [10.0 * a.cos() + i as f64, 6.0 * a.sin() - 0.5 * i as f64]
            })
            .collect();
        let clamped = [0.0, 0.0, 0.0, 0.0, 3.0, 8.0, 9.5, 14.0, 14.0, 14.0, 14.0];
        for (spline, spans) in [
            (Spline::from_parts(knots.clone(), true, ctrl.clone()), 7),
            (Spline::from_parts(clamped.to_vec(), false, ctrl.clone()), 4),
        ] {
            let fine = spline.with_halved_spans();
            assert_eq!(fine.ctrl.len(), spline.ctrl.len() + spans);
            let (t0, p) = (spline.knots.start(), spline.knots.period());
            for j in 0..=500 {
                let u = t0 + p * j as f64 / 500.0 * 0.999_999;
                let (a, b) = (spline.eval(u), fine.eval(u));
                for d in 0..2 {
                    assert!((a.p[d] - b.p[d]).abs() < 1e-9, "u = {u}: {a:?} {b:?}");
                    assert!((a.d2[d] - b.d2[d]).abs() < 1e-9, "u = {u}");
                }
            }
        }
    }

    #[test]
    fn periodic_check_reports_how_many_knots_were_too_few() {
        match Knots::check(&[0.0, 1.0, 2.0, 3.0]) {
            Err(KnotError::TooFewPeriodic { got }) => assert_eq!(got, 4),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn periodic_check_names_the_first_pair_that_does_not_increase() {
        match Knots::check(&[0.0, 1.0, 2.0, 2.0, 1.5, 4.0]) {
            Err(KnotError::NotIncreasing { index, knot, next }) => {
                assert_eq!((index, knot, next), (2, 2.0, 2.0));
            }
            other => panic!("{other:?}"),
        }
        match Knots::check(&[0.0, 1.0, f64::NAN, 3.0, 4.0]) {
            Err(KnotError::NotIncreasing { index, knot, next }) => {
                assert_eq!((index, knot), (1, 1.0));
                assert!(next.is_nan());
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn clamped_check_reports_how_many_knots_were_too_few() {
        match Knots::check_clamped(&[0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0]) {
            Err(KnotError::TooFewClamped { got }) => assert_eq!(got, 7),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn clamped_check_refuses_a_knot_that_is_not_finite() {
        let knots = [0.0, 0.0, 0.0, 0.0, f64::INFINITY, 2.0, 2.0, 2.0, 2.0];
        assert_eq!(Knots::check_clamped(&knots), Err(KnotError::NotFinite));
    }

    #[test]
    fn clamped_check_requires_both_ends_repeated_four_times() {
        let first = [0.0, 0.0, 0.0, 0.5, 1.0, 1.0, 1.0, 1.0];
        let last = [0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.5];
        assert_eq!(
            Knots::check_clamped(&first),
            Err(KnotError::EndsNotRepeated)
        );
        assert_eq!(Knots::check_clamped(&last), Err(KnotError::EndsNotRepeated));
    }

    #[test]
    fn clamped_check_names_the_first_interior_pair_that_does_not_increase() {
        let knots = [0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.5, 2.0, 2.0, 2.0, 2.0];
        match Knots::check_clamped(&knots) {
            Err(KnotError::InteriorNotIncreasing { index, knot, next }) => {
                assert_eq!((index, knot, next), (4, 1.0, 1.0));
            }
            other => panic!("{other:?}"),
        }
    }

    /// The wording users and clients see is the one the string errors had (issue 9).
    #[test]
    fn knot_errors_keep_the_wording_of_the_string_errors() {
        let cases = [
            (
                KnotError::TooFewPeriodic { got: 4 },
                "needs at least 5 knots (4 control points), got 4",
            ),
            (
                KnotError::NotIncreasing {
                    index: 2,
                    knot: 2.0,
                    next: f64::NAN,
                },
                "knots must be finite and strictly increasing, but knot 2 = 2 and knot 3 = NaN",
            ),
            (
                KnotError::TooFewClamped { got: 7 },
                "a clamped cubic needs at least 8 knots (4 control points), got 7",
            ),
            (KnotError::NotFinite, "knots must be finite"),
            (
                KnotError::EndsNotRepeated,
                "a clamped knot vector repeats its first and last knot four times",
            ),
            (
                KnotError::InteriorNotIncreasing {
                    index: 4,
                    knot: 1.5,
                    next: 1.0,
                },
                "interior knots must increase strictly, but knot 4 = 1.5 and knot 5 = 1",
            ),
        ];
        for (error, message) in cases {
            assert_eq!(error.to_string(), message);
        }
    }

    #[test]
    fn power_form_matches_the_b_spline() {
        let k = knots();
        let ctrl: Vec<[f64; 2]> = (0..k.len())
            .map(|i| [(i as f64 * 1.7).sin() * 3.0, (i as f64).cos()])
            .collect();
        let s = Spline::new(k, ctrl);
        let p = PolySpline::new(&s);
        for i in 0..300 {
            let u = -2.0 + i as f64 * 0.041;
            let (a, b) = (s.eval(u), p.eval(u));
            for d in 0..2 {
                assert!((a.p[d] - b.p[d]).abs() < 1e-10);
                assert!((a.d1[d] - b.d1[d]).abs() < 1e-9);
                assert!((a.d2[d] - b.d2[d]).abs() < 1e-9);
            }
        }
    }

    fn knots() -> Knots {
        Knots::new(vec![0.0, 1.0, 2.5, 3.0, 5.0, 6.5, 7.0, 9.0])
    }

    /// A wiggly curve on [`knots`], in power form.
    fn wiggly() -> PolySpline {
        let k = knots();
        let ctrl: Vec<[f64; 2]> = (0..k.len())
            .map(|i| [(i as f64 * 1.7).sin() * 3.0, (i as f64).cos()])
            .collect();
        PolySpline::new(&Spline::new(k, ctrl))
    }

    #[test]
    fn unrolled_cubic_basis_matches_the_general_algorithm() {
        let clamped = Knots::clamped(&[0.0, 1.5, 2.0, 4.5, 5.0, 7.0]);
        for k in [knots(), clamped] {
            for j in 0..400 {
                let u = k.start() + k.period() * j as f64 / 400.0;
                let span = k.span(k.wrap(u));
                let (a, b) = (k.basis_on_span(span, u), k.basis_on_span_general(span, u));
                for d in 0..3 {
                    for r in 0..4 {
                        assert!(
                            (a[d][r] - b[d][r]).abs() < 1e-12 * (1.0 + b[d][r].abs()),
                            "u {u} derivative {d} basis {r}: {} vs {}",
                            a[d][r],
                            b[d][r]
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn eval_from_finds_the_span_of_any_parameter() {
        let p = wiggly();
        let mut span = 0;
        // forwards, backwards, jumps and wraps
        for &u in &[0.3, 0.9, 1.2, 2.6, 2.4, 8.9, 9.4, -0.5, 4.0, 4.0, 6.9, 0.0] {
            let (a, b) = (p.eval(u), p.eval_from(u, &mut span));
            assert_eq!(a.p, b.p, "u = {u}");
            assert_eq!(span, p.knots().span(p.knots().wrap(u)));
        }
    }

    #[test]
    fn derivative_bounds_hold_and_are_tight() {
        let p = wiggly();
        let (b1, b2) = p.derivative_bounds();
        let (mut m1, mut m2) = (0.0f64, 0.0f64);
        for i in 0..=90_000 {
            let c = p.eval(i as f64 * 1e-4);
            m1 = m1.max(c.d1[0].hypot(c.d1[1]));
            m2 = m2.max(c.d2[0].hypot(c.d2[1]));
        }
        assert!(b1 >= m1 && b1 < 1.1 * m1, "|T'| ≤ {b1}, sampled {m1}");
        assert!(
            b2 >= m2 - 1e-12 && b2 < m2 + 1e-9,
            "|T''| ≤ {b2}, sampled {m2}"
        );
    }

    #[test]
    fn basis_is_a_partition_of_unity_with_zero_derivative_sums() {
        let k = knots();
        for i in 0..200 {
            let u = -3.0 + i as f64 * 0.077;
            let (_, b) = k.basis(u);
            let s0: f64 = b[0].iter().sum();
            let s1: f64 = b[1].iter().sum();
            let s2: f64 = b[2].iter().sum();
            assert!((s0 - 1.0).abs() < 1e-12, "sum {s0} at {u}");
            assert!(s1.abs() < 1e-10 && s2.abs() < 1e-9, "{s1} {s2}");
            assert!(b[0].iter().all(|&v| v >= -1e-15));
        }
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let k = knots();
        let ctrl: Vec<[f64; 2]> = (0..k.len())
            .map(|i| [(i as f64).sin() * 3.0, (i as f64 * 0.7).cos()])
            .collect();
        let s = Spline::new(k, ctrl);
        let h = 1e-5;
        for i in 0..100 {
            let u = 0.013 + i as f64 * 0.09;
            let c = s.eval(u);
            let (a, b) = (s.eval(u - h), s.eval(u + h));
            for d in 0..2 {
                assert!((c.d1[d] - (b.p[d] - a.p[d]) / (2.0 * h)).abs() < 1e-6);
                assert!((c.d2[d] - (b.d1[d] - a.d1[d]) / (2.0 * h)).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn spline_is_c2_across_knots_and_the_period() {
        let k = knots();
        let ctrl: Vec<[f64; 2]> = (0..k.len())
            .map(|i| [i as f64 * 1.3 % 4.0, (i * i) as f64 % 5.0])
            .collect();
        let s = Spline::new(k.clone(), ctrl);
        for j in 0..=k.len() {
            let t = k.knot(j as isize);
            let (a, b) = (s.eval(t - 1e-9), s.eval(t + 1e-9));
            for d in 0..2 {
                assert!((a.p[d] - b.p[d]).abs() < 1e-7);
                assert!((a.d1[d] - b.d1[d]).abs() < 1e-6);
                assert!((a.d2[d] - b.d2[d]).abs() < 1e-5, "knot {j}");
            }
        }
    }
}
