//! Building the QP (pure: no solver here).
//!
//! **Curvature residual.** At cost station j (parameter `u_j`, weight `Δu_j`) the cost
//! `∫κ² ds ≈ Σ_j κ_j² |T'(u_j)| Δu_j = Σ_j r_j²` with
//! `r_j = √Δu_j · (x'y'' − y'x'') · d^{−5/4}`, `d = x'² + y'²`.
//!
//! **Full linearization (Gauss–Newton).** With `N = x'y'' − y'x''`,
//! `∂r/∂x'' = −√Δu y' d^{−5/4}`, `∂r/∂y'' = √Δu x' d^{−5/4}`,
//! `∂r/∂x' = √Δu (y'' d^{−5/4} − 5/2 N x' d^{−9/4})`,
//! `∂r/∂y' = √Δu (−x'' d^{−5/4} − 5/2 N y' d^{−9/4})`, and by the chain rule through
//! `T' = Σ B_i' c_i`, `T'' = Σ B_i'' c_i` the Jacobian row `G_j` has four non-zeros per
//! degree of freedom of a control point. This is the full Jacobian of FORMULATION.md §4 with
//! the arc-length weight's derivative included.
//!
//! **Frozen linearization (the paper's).** First derivatives and the weight `w_j = |T'|Δu_j`
//! are frozen at the iterate: `r_j = √w_j (x'y'' − y'x'') / d^{3/2}`, differentiated only
//! through the second derivatives.
//!
//! Either way `P = 2 GᵀG + 2εI` (symmetric, PSD, banded; only its upper triangle is built)
//! and `q = 2 Gᵀ r`. The objective is scaled so the mean of P's diagonal is 1 (the argmin is
//! unchanged, the solver's tolerances see a well-scaled problem).

use crate::clock::Clock;
use crate::error::Result;
use crate::options::{Linearization, Parameterization};
use crate::spline::{BasisDerivs, Knots};

/// A cost station: fixed parameter, quadrature weight, and the basis there.
#[derive(Debug, Clone)]
pub struct Station {
    /// Parameter on the reference spline.
    pub u: f64,
    /// Quadrature weight in parameter, `(u_{j+1} − u_{j−1}) / 2`.
    pub du: f64,
    /// Knot span of `u`.
    pub span: usize,
    /// Basis values and derivatives at `u`.
    pub b: BasisDerivs,
}

/// One half-plane track-limit row: `g · T(u) ≥ bound` for the spline point at parameter `u`.
#[derive(Debug, Clone)]
pub struct LimitRow {
    /// Parameter of the constrained spline point.
    pub u: f64,
    /// Knot span of `u`.
    pub span: usize,
    /// Basis values at `u`.
    pub b0: [f64; 4],
    /// Unit normal of the half-plane, pointing into the track.
    pub g: [f64; 2],
    /// Right-hand side: `g · e + m` for the edge point `e` and clearance m.
    pub bound: f64,
    /// Which edge the row keeps away from (false: right edge).
    pub left: bool,
}

/// The degrees of freedom: how control points depend on the decision variables.
#[derive(Debug, Clone)]
pub struct Dof {
    kind: Parameterization,
    /// Fixed unit directions per control point (normal-only form), else empty.
    normals: Vec<[f64; 2]>,
    s: usize,
    /// Control points that may move (section optimization); all by default.
    free: Vec<bool>,
    /// The compact index of each free control point among the free ones (variables exist
    /// only for free points, so a section's QP has only the section's variables).
    slot: Vec<usize>,
    n_free: usize,
}

impl Dof {
    fn with_kind(kind: Parameterization, normals: Vec<[f64; 2]>, s: usize) -> Dof {
        Dof {
            kind,
            normals,
            s,
            free: vec![true; s],
            slot: (0..s).collect(),
            n_free: s,
        }
    }

    /// Normal-only: control point i moves along `normals[i]`.
    pub fn normal(normals: Vec<[f64; 2]>) -> Dof {
        let s = normals.len();
        Dof::with_kind(Parameterization::Normal, normals, s)
    }

    /// Free x/y for `s` control points.
    pub fn free_xy(s: usize) -> Dof {
        Dof::with_kind(Parameterization::FreeXy, Vec::new(), s)
    }

    /// Restrict which control points may move.
    pub fn with_free(mut self, free: Vec<bool>) -> Dof {
        assert_eq!(free.len(), self.s);
        let mut next = 0;
        self.slot = free
            .iter()
            .map(|&f| {
                let k = next;
                next += usize::from(f);
                k
            })
            .collect();
        self.n_free = next;
        self.free = free;
        self
    }

    /// Number of decision variables (of the free control points only).
    pub fn n_vars(&self) -> usize {
        match self.kind {
            Parameterization::Normal => self.n_free,
            Parameterization::FreeXy => 2 * self.n_free,
        }
    }

    /// Whether control point i may move.
    pub fn is_free(&self, i: usize) -> bool {
        self.free[i]
    }

    /// The variables of free control point i and the direction each moves it in.
    #[inline]
    pub fn cols(&self, i: usize) -> ([(usize, [f64; 2]); 2], usize) {
        let k = self.slot[i];
        match self.kind {
            Parameterization::Normal => ([(k, self.normals[i]), (0, [0.0; 2])], 1),
            Parameterization::FreeXy => ([(2 * k, [1.0, 0.0]), (2 * k + 1, [0.0, 1.0])], 2),
        }
    }

    /// Control points `c_i = c0_i + Σ dir · z_col`; fixed points are `c0_i` exactly.
    pub fn apply(&self, c0: &[[f64; 2]], z: &[f64]) -> Vec<[f64; 2]> {
        (0..self.s)
            .map(|i| {
                let mut c = c0[i];
                if !self.free[i] {
                    return c;
                }
                let (cols, k) = self.cols(i);
                for &(col, dir) in &cols[..k] {
                    c[0] += dir[0] * z[col];
                    c[1] += dir[1] * z[col];
                }
                c
            })
            .collect()
    }
}

/// Residuals and Jacobian of `√w κ` at the stations.
#[derive(Debug, Clone)]
pub struct Linearized {
    /// `r_j`.
    pub r: Vec<f64>,
    /// Sparse Jacobian rows: up to 8 `(column, value)` entries, `len` used.
    pub g: Vec<([(usize, f64); 8], usize)>,
}

/// Exact `Σ κ_j² |T'(u_j)| Δu_j` at the stations for control points `ctrl`.
pub fn exact_cost(stations: &[Station], knots: &Knots, ctrl: &[[f64; 2]]) -> f64 {
    stations
        .iter()
        .map(|st| {
            let (d1, d2) = derivs(knots, ctrl, st);
            let d = d1[0] * d1[0] + d1[1] * d1[1];
            let n = d1[0] * d2[1] - d1[1] * d2[0];
            n * n / (d * d) * d.sqrt().recip() * st.du
        })
        .sum()
}

/// `(T'(u), T''(u))` at a station.
#[inline]
pub(crate) fn derivs(knots: &Knots, ctrl: &[[f64; 2]], st: &Station) -> ([f64; 2], [f64; 2]) {
    let (mut d1, mut d2) = ([0.0; 2], [0.0; 2]);
    for r in 0..4 {
        let c = ctrl[knots.ctrl_index(st.span, r)];
        for k in 0..2 {
            d1[k] += st.b[1][r] * c[k];
            d2[k] += st.b[2][r] * c[k];
        }
    }
    (d1, d2)
}

/// Linearize the residuals at `ctrl`. `frozen_w` holds the frozen weights `w_j` for the
/// frozen linearization (ignored by the full one). [`crate::Error::DeadlineExceeded`] once
/// `clock`'s deadline has passed.
pub fn linearize(
    stations: &[Station],
    knots: &Knots,
    ctrl: &[[f64; 2]],
    dof: &Dof,
    lin: Linearization,
    frozen_w: &[f64],
    clock: &Clock,
) -> Result<Linearized> {
    let mut r = Vec::with_capacity(stations.len());
    let mut g = Vec::with_capacity(stations.len());
    for (j, st) in stations.iter().enumerate() {
        // a pass over every station: several ms at 174 000
        clock.check_every(j)?;
        let (d1, d2) = derivs(knots, ctrl, st);
        let (x1, y1, x2, y2) = (d1[0], d1[1], d2[0], d2[1]);
        let d = x1 * x1 + y1 * y1;
        let n = x1 * y2 - y1 * x2;
        // (∂r/∂x', ∂r/∂y', ∂r/∂x'', ∂r/∂y'') and r
        let (rx1, ry1, rx2, ry2, rj) = match lin {
            Linearization::Full => {
                let sq = st.du.sqrt();
                // d^(−5/4) = 1 / (d · d^(1/4)): two square roots instead of a pow call
                let d54 = (d * d.sqrt().sqrt()).recip();
                let d94 = d54 / d;
                (
                    sq * (y2 * d54 - 2.5 * n * x1 * d94),
                    sq * (-x2 * d54 - 2.5 * n * y1 * d94),
                    -sq * y1 * d54,
                    sq * x1 * d54,
                    sq * n * d54,
                )
            }
            Linearization::Frozen => {
                let sw = frozen_w[j].sqrt();
                let d32 = (d * d.sqrt()).recip();
                (0.0, 0.0, -sw * y1 * d32, sw * x1 * d32, sw * n * d32)
            }
        };
        r.push(rj);
        let mut row = [(0usize, 0.0f64); 8];
        let mut len = 0;
        for k in 0..4 {
            let i = knots.ctrl_index(st.span, k);
            if !dof.is_free(i) {
                continue;
            }
            let (cols, nc) = dof.cols(i);
            for &(col, dir) in &cols[..nc] {
                let v = (rx1 * dir[0] + ry1 * dir[1]) * st.b[1][k]
                    + (rx2 * dir[0] + ry2 * dir[1]) * st.b[2][k];
                row[len] = (col, v);
                len += 1;
            }
        }
        g.push((row, len));
    }
    Ok(Linearized { r, g })
}

/// An upper triangle in compressed sparse columns: the entries of column `j` are
/// `rowval[colptr[j]..colptr[j + 1]]` (increasing, all `≤ j`) with values `nzval`.
#[derive(Debug, Clone, PartialEq)]
pub struct UpperCsc {
    /// Column starts, `n + 1` of them.
    pub colptr: Vec<usize>,
    /// Row index of each entry.
    pub rowval: Vec<usize>,
    /// Value of each entry.
    pub nzval: Vec<f64>,
}

impl UpperCsc {
    /// From per-column `(row, value)` lists whose rows are distinct and `≤` the column.
    fn from_columns(mut cols: Vec<Vec<(usize, f64)>>) -> UpperCsc {
        let nnz = cols.iter().map(Vec::len).sum();
        let mut out = UpperCsc {
            colptr: Vec::with_capacity(cols.len() + 1),
            rowval: Vec::with_capacity(nnz),
            nzval: Vec::with_capacity(nnz),
        };
        out.colptr.push(0);
        for col in cols.iter_mut() {
            col.sort_unstable_by_key(|e| e.0);
            for &(i, v) in col.iter() {
                out.rowval.push(i);
                out.nzval.push(v);
            }
            out.colptr.push(out.rowval.len());
        }
        out
    }

    /// `P x` for the symmetric P whose upper triangle this is.
    pub fn sym_times(&self, x: &[f64]) -> Vec<f64> {
        let mut y = vec![0.0; x.len()];
        for (r, c, v) in self.triplets() {
            y[r] += v * x[c];
            if r != c {
                y[c] += v * x[r];
            }
        }
        y
    }

    /// The entries as `(row, column, value)`.
    pub fn triplets(&self) -> impl Iterator<Item = (usize, usize, f64)> + '_ {
        (0..self.colptr.len() - 1).flat_map(move |j| {
            (self.colptr[j]..self.colptr[j + 1]).map(move |k| (self.rowval[k], j, self.nzval[k]))
        })
    }
}

/// A QP in the step: `min ½ xᵀPx + qᵀx  s.t.  A x ≤ b`, P as its upper triangle,
/// A as sparse rows.
#[derive(Debug, Clone)]
pub struct Qp {
    /// Number of variables.
    pub n: usize,
    /// The upper triangle of P.
    pub p: UpperCsc,
    /// Linear term.
    pub q: Vec<f64>,
    /// Constraint rows `a · x ≤ b`: sparse coefficients.
    pub a: Vec<Vec<(usize, f64)>>,
    /// Right-hand sides.
    pub b: Vec<f64>,
    /// A low-rank part of the objective's matrix, `Σ σ_k u_k u_kᵀ` with `σ_k = ±1`, added to
    /// P (the lap-time steps' quasi-Newton correction); empty for most QPs. `P` with it must
    /// be positive definite.
    pub low_rank: Vec<(f64, Vec<f64>)>,
}

impl Qp {
    /// The objective from a linearization: `P = σ(2GᵀG + 2εI)`, `q = σ 2Gᵀr`, with σ making
    /// the mean diagonal of P one, and ε = `damping` times the mean diagonal of 2GᵀG.
    pub fn objective(lin: &Linearized, n: usize, damping: f64) -> Qp {
        // P accumulates column by column: a Jacobian row touches at most 8 variables, so a
        // column holds a handful of distinct rows and a linear search finds an entry (a
        // triplet list would hold every station's products, ~10× as many, to be sorted)
        let mut cols: Vec<Vec<(usize, f64)>> = vec![Vec::new(); n];
        let mut q = vec![0.0; n];
        let mut diag = vec![0.0; n];
        for ((row, len), &rj) in lin.g.iter().zip(&lin.r) {
            let row = &row[..*len];
            for &(a, va) in row {
                q[a] += 2.0 * va * rj;
                diag[a] += 2.0 * va * va;
                for &(b, vb) in row {
                    if a <= b {
                        let v = 2.0 * va * vb;
                        let col = &mut cols[b];
                        match col.iter_mut().find(|e| e.0 == a) {
                            Some(e) => e.1 += v,
                            None => col.push((a, v)),
                        }
                    }
                }
            }
        }
        let active: Vec<f64> = diag.iter().cloned().filter(|&d| d > 0.0).collect();
        let mean = if active.is_empty() {
            1.0
        } else {
            active.iter().sum::<f64>() / active.len() as f64
        };
        let sigma = 1.0 / mean;
        for v in q.iter_mut() {
            *v *= sigma;
        }
        // damping, and a unit diagonal for variables that nothing touches (fixed points)
        for (i, col) in cols.iter_mut().enumerate() {
            for e in col.iter_mut() {
                e.1 *= sigma;
            }
            let extra = if diag[i] > 0.0 { 2.0 * damping } else { 1.0 };
            match col.iter_mut().find(|e| e.0 == i) {
                Some(e) => e.1 += extra,
                None => col.push((i, extra)),
            }
        }
        Qp {
            n,
            p: UpperCsc::from_columns(cols),
            q,
            a: Vec::new(),
            b: Vec::new(),
            low_rank: Vec::new(),
        }
    }

    /// Add a track-limit row in the step form: `g·T(u; z^k + Δz) ≥ bound` becomes
    /// `−Σ B_r (g·dir) Δz ≤ g·T(u; z^k) − bound`, with `value_now = g·T(u; z^k)`. A row that
    /// touches no free control point is left out (it returns false): nothing can change it.
    pub fn push_limit(&mut self, row: &LimitRow, knots: &Knots, dof: &Dof, value_now: f64) -> bool {
        let coef = directional_coefs(row.span, &row.b0, [-row.g[0], -row.g[1]], knots, dof);
        if coef.is_empty() {
            return false;
        }
        self.a.push(coef);
        self.b.push(value_now - row.bound);
        true
    }

    /// Add the trust region `|Δz_i| ≤ half_width` on every variable.
    pub fn push_box(&mut self, half_width: f64) {
        for i in 0..self.n {
            self.a.push(vec![(i, 1.0)]);
            self.b.push(half_width);
            self.a.push(vec![(i, -1.0)]);
            self.b.push(half_width);
        }
    }

    /// P with [`Qp::low_rank`] added, as an upper triangle: P itself when there is none,
    /// otherwise dense (for a solver that takes P only as a matrix).
    pub fn p_with_low_rank(&self) -> UpperCsc {
        if self.low_rank.is_empty() {
            return self.p.clone();
        }
        let n = self.n;
        let mut dense = vec![0.0; n * n];
        for (r, c, v) in self.p.triplets() {
            dense[r.min(c) * n + r.max(c)] += v;
        }
        for (sign, u) in &self.low_rank {
            for c in 0..n {
                for r in 0..=c {
                    dense[r * n + c] += sign * u[r] * u[c];
                }
            }
        }
        UpperCsc::from_columns(
            (0..n)
                .map(|c| (0..=c).map(|r| (r, dense[r * n + c])).collect())
                .collect(),
        )
    }

    /// The objective's value `½ xᵀPx + qᵀx` at `x`, [`Qp::low_rank`] included.
    pub fn model(&self, x: &[f64]) -> f64 {
        let low: f64 = self
            .low_rank
            .iter()
            .map(|(sign, u)| 0.5 * sign * dot(u, x).powi(2))
            .sum();
        let quad: f64 = low
            + self
                .p
                .triplets()
                .map(|(i, j, v)| {
                    if i == j {
                        0.5 * v * x[i] * x[i]
                    } else {
                        v * x[i] * x[j]
                    }
                })
                .sum::<f64>();
        quad + self.q.iter().zip(x).map(|(a, b)| a * b).sum::<f64>()
    }

    /// Add `|Σ B_r (t·dir) Δz| ≤ half_width` at a station for a direction t: the tangential
    /// trust region `|τ_j · (T(u_j) − T^k(u_j))| ≤ δ` of the free x/y form.
    pub fn push_band(
        &mut self,
        st: &Station,
        t: [f64; 2],
        half_width: f64,
        knots: &Knots,
        dof: &Dof,
    ) {
        let coef = directional_coefs(st.span, &st.b[0], t, knots, dof);
        if coef.is_empty() {
            return;
        }
        let neg: Vec<(usize, f64)> = coef.iter().map(|&(c, v)| (c, -v)).collect();
        self.a.push(coef);
        self.b.push(half_width);
        self.a.push(neg);
        self.b.push(half_width);
    }
}

/// The coefficients of `v · T(u)` in the decision variables: `B_r(u) (v · dir)` for each
/// variable of each free control point of the span.
fn directional_coefs(
    span: usize,
    b0: &[f64; 4],
    v: [f64; 2],
    knots: &Knots,
    dof: &Dof,
) -> Vec<(usize, f64)> {
    let mut coef = Vec::with_capacity(8);
    for k in 0..4 {
        let i = knots.ctrl_index(span, k);
        if !dof.is_free(i) {
            continue;
        }
        let (cols, nc) = dof.cols(i);
        for &(col, dir) in &cols[..nc] {
            coef.push((col, b0[k] * (v[0] * dir[0] + v[1] * dir[1])));
        }
    }
    coef
}

/// `g · T(u)` for a limit row and control points.
pub fn row_value(row: &LimitRow, knots: &Knots, ctrl: &[[f64; 2]]) -> f64 {
    let mut p = [0.0; 2];
    for k in 0..4 {
        let c = ctrl[knots.ctrl_index(row.span, k)];
        p[0] += row.b0[k] * c[0];
        p[1] += row.b0[k] * c[1];
    }
    row.g[0] * p[0] + row.g[1] * p[1]
}

/// `a · b`.
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// `y += Σ σ_k u_k (u_kᵀ x)`: a low-rank part `(σ_k, u_k)` ([`Qp::low_rank`]) times `x`.
pub fn low_rank_times_add(terms: &[(f64, Vec<f64>)], x: &[f64], y: &mut [f64]) {
    for (sign, u) in terms {
        let f = sign * dot(u, x);
        y.iter_mut().zip(u).for_each(|(yi, ui)| *yi += f * ui);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spline::fit::uniform_knots;

    fn setup() -> (Knots, Vec<[f64; 2]>, Vec<Station>) {
        let knots = uniform_knots(16, 160.0);
        let ctrl: Vec<[f64; 2]> = (0..16)
            .map(|i| {
                let a = std::f64::consts::TAU * i as f64 / 16.0;
                [30.0 * a.cos() + (3 * i % 5) as f64, 20.0 * a.sin()]
            })
            .collect();
        let stations = (0..80)
            .map(|j| {
                let u = j as f64 * 2.0 + 0.3;
                let (span, b) = knots.basis(u);
                Station {
                    u,
                    du: 2.0,
                    span,
                    b,
                }
            })
            .collect();
        (knots, ctrl, stations)
    }

    /// A linearization is a pass over every station (several ms at the 174 000 of Monza 15x
    /// at 0.5 m); it ran unchecked, so a deadline that passed in it was seen only after it.
    #[test]
    fn linearizing_stops_at_an_expired_deadline() {
        let (knots, c0, st) = setup();
        let dof = Dof::free_xy(16);
        let expired = Clock::new(Some(std::time::Instant::now()));
        for lin in [Linearization::Full, Linearization::Frozen] {
            let w = vec![1.0; st.len()];
            assert!(matches!(
                linearize(&st, &knots, &c0, &dof, lin, &w, &expired),
                Err(crate::Error::DeadlineExceeded { .. })
            ));
            let done = linearize(&st, &knots, &c0, &dof, lin, &w, &Clock::new(None)).unwrap();
            assert_eq!(done.r.len(), st.len());
        }
    }

    #[test]
    fn full_jacobian_matches_finite_differences_of_the_exact_residual() {
        let (knots, c0, st) = setup();
        let normals: Vec<[f64; 2]> = (0..16)
            .map(|i| [(i as f64).cos(), (i as f64).sin()])
            .collect();
        for dof in [Dof::normal(normals), Dof::free_xy(16)] {
            let n = dof.n_vars();
            let z: Vec<f64> = (0..n).map(|i| 0.1 * (i as f64 * 0.37).sin()).collect();
            let lin = linearize(
                &st,
                &knots,
                &dof.apply(&c0, &z),
                &dof,
                Linearization::Full,
                &[],
                &Clock::new(None),
            )
            .unwrap();
            let h = 1e-6;
            for col in [0, 3, n - 1] {
                let mut zp = z.clone();
                zp[col] += h;
                let lp = linearize(
                    &st,
                    &knots,
                    &dof.apply(&c0, &zp),
                    &dof,
                    Linearization::Full,
                    &[],
                    &Clock::new(None),
                )
                .unwrap();
                for j in 0..st.len() {
                    let fd = (lp.r[j] - lin.r[j]) / h;
                    let (row, len) = &lin.g[j];
                    let an: f64 = row[..*len].iter().filter(|e| e.0 == col).map(|e| e.1).sum();
                    assert!(
                        (fd - an).abs() < 1e-5 * (1.0 + an.abs()),
                        "col {col} station {j}: {fd} vs {an}"
                    );
                }
            }
            // Σ r² is the exact cost
            let c = exact_cost(&st, &knots, &dof.apply(&c0, &z));
            let rr: f64 = lin.r.iter().map(|r| r * r).sum();
            assert!((c - rr).abs() < 1e-12 * (1.0 + c));
        }
    }

    #[test]
    fn objective_is_upper_triangular_and_symmetric_in_value() {
        let (knots, c0, st) = setup();
        let dof = Dof::free_xy(16);
        let lin = linearize(
            &st,
            &knots,
            &c0,
            &dof,
            Linearization::Full,
            &[],
            &Clock::new(None),
        )
        .unwrap();
        let qp = Qp::objective(&lin, dof.n_vars(), 1e-6);
        assert!(qp.p.triplets().all(|(i, j, _)| i <= j));
        // P = σ(2GᵀG + 2εI): compare with the dense product
        let n = dof.n_vars();
        let mut dense = vec![vec![0.0; n]; n];
        for (row, len) in &lin.g {
            for &(a, va) in &row[..*len] {
                for &(b, vb) in &row[..*len] {
                    dense[a][b] += 2.0 * va * vb;
                }
            }
        }
        let mean = (0..n).map(|i| dense[i][i]).sum::<f64>() / n as f64;
        let mut seen = vec![vec![false; n]; n];
        for (i, j, v) in qp.p.triplets() {
            assert!(!seen[i][j], "duplicate entry ({i}, {j})");
            seen[i][j] = true;
            let want = dense[i][j] / mean + if i == j { 2e-6 } else { 0.0 };
            assert!(
                (v - want).abs() < 1e-12 * (1.0 + want.abs()),
                "({i}, {j}): {v} vs {want}"
            );
        }
        for i in 0..n {
            for j in i..n {
                assert!(seen[i][j] || dense[i][j] == 0.0, "missing ({i}, {j})");
            }
        }
    }
}
