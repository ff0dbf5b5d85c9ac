//! A primal–dual interior-point method for the step QP that uses its shape.
//!
//! Every row of the step QP touches the variables of the four control points of one knot span,
//! and so does every curvature residual behind P: in the variables' order, `P` and each row's
//! outer product `aᵀa` sit in a narrow band that wraps around (a closed spline's last span
//! reaches its first control points). The normal equations of an interior-point step,
//! `(P + Aᵀ W A) Δx = r` with `W = diag(z/s)`, have the same band. Taking the variables in
//! the *folded* order `0, n−1, 1, n−2, …` makes the wrapping band a plain one of twice the
//! half-width (6 for the normal-only form), and a band Cholesky factorisation has no fill
//! outside the band: `O(n w²)` per factorisation, where a general sparse LDL of the
//! `(n + m)`-square KKT system with a fresh ordering per QP cost the bulk of a Clarabel solve.
//!
//! The method is Mehrotra's predictor–corrector on `min ½xᵀPx + qᵀx  s.t.  Ax + s = b, s ≥ 0`
//! from CVXOPT's starting point, stopped on the tolerances Clarabel uses (relative
//! feasibility and duality gap 1e-8, or [`COARSE_TOL`]). It returns [`Handoff`] instead of an
//! answer whenever it cannot certify one (a non-positive pivot, no convergence within
//! [`MAX_ITER`], iterates running off, a band too wide): the caller then asks Clarabel,
//! which also decides infeasibility, so this method never has to.

use std::time::Instant;

use super::formulate::{dot, low_rank_times_add, Qp};
use super::solve::{Accuracy, QpMethod, QpOutcome, QpStatus, COARSE_TOL};

/// Interior-point iterations before the QP is handed on (Clarabel's own limit is 200; these
/// QPs converge in 8–15).
pub const MAX_ITER: u32 = 60;

/// Fraction of the step to the boundary of the positive orthant taken (Clarabel's 0.99).
const STEP_FRACTION: f64 = 0.99;

/// Relative tolerance of an [`Accuracy::Full`] solve (Clarabel's `tol_feas`, `tol_gap_abs`,
/// `tol_gap_rel`).
const FULL_TOL: f64 = 1e-8;

/// A pivot below this fraction of its diagonal entry counts as a breakdown.
pub const PIVOT_FLOOR: f64 = 1e-14;

/// Iterates beyond this size mean the QP is infeasible or unbounded: Clarabel decides it.
const RUNAWAY: f64 = 1e12;

/// Why the method handed a QP on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Handoff {
    /// The normal equations lost positive definiteness in the factorisation.
    Breakdown,
    /// [`MAX_ITER`] iterations without meeting the tolerances.
    NoConvergence,
    /// The iterates grew without bound or stopped being finite.
    Runaway,
    /// The QP's band is wider than the widest of [`WIDTHS`].
    TooWide,
}

/// Half-widths the band is stored at: a QP's band is padded with zeros to the next of these,
/// so the factorisation's loops have a length known at compile time. A QP whose band is
/// wider than the last is handed on ([`Handoff::TooWide`]).
pub const WIDTHS: [usize; 5] = [3, 6, 8, 16, 32];

/// A symmetric band matrix's lower triangle by columns: column `j` holds rows `j ..= j + w`
/// at `val[j (w + 1)..]`, and after [`Band::factor`] the Cholesky factor in the same places
/// (a band's factor has no entries outside it). `w` columns of zeros after the last are
/// padding, so every column's update has the same length.
#[derive(Debug, Clone)]
pub struct Band {
    n: usize,
    w: usize,
    val: Vec<f64>,
    /// The diagonal before factorisation (the pivots' scale).
    diag: Vec<f64>,
    /// [`Band::solve`]'s right-hand side, padded.
    work: Vec<f64>,
}

impl Band {
    /// The zero matrix of size `n` and half-width `w` (padded to one of [`WIDTHS`]).
    pub fn new(n: usize, w: usize) -> Result<Band, Handoff> {
        let w = *WIDTHS.iter().find(|&&k| k >= w).ok_or(Handoff::TooWide)?;
        Ok(Band {
            n,
            w,
            val: vec![0.0; (n + w) * (w + 1)],
            diag: vec![0.0; n],
            work: Vec::with_capacity(n + w),
        })
    }

    /// Position of entry `(i, j)`, `j ≤ i ≤ j + w`.
    #[inline]
    fn at(&self, i: usize, j: usize) -> usize {
        j * (self.w + 1) + i - j
    }

    /// Factor in place (`M = LLᵀ`); a pivot at or below [`PIVOT_FLOOR`] of its diagonal entry
    /// is a breakdown.
    pub fn factor(&mut self) -> Result<(), Handoff> {
        match self.w {
            3 => self.factor_w::<3, 4>(),
            6 => self.factor_w::<6, 7>(),
            8 => self.factor_w::<8, 9>(),
            16 => self.factor_w::<16, 17>(),
            _ => self.factor_w::<32, 33>(),
        }
    }

    /// [`Band::factor`] at half-width `W` (`S = W + 1` entries a column), column by column:
    /// each column is scaled by its pivot and updates the `W` columns after it. Every length
    /// is a constant, so the loops unroll without bounds checks.
    fn factor_w<const W: usize, const S: usize>(&mut self) -> Result<(), Handoff> {
        debug_assert!(self.w == W && S == W + 1);
        let n = self.n;
        for (j, d) in self.diag.iter_mut().enumerate() {
            *d = self.val[j * S];
        }
        for j in 0..n {
            // `val` holds `W` columns of padding after the last: never short
            let Some((col, rest)) = self.val[j * S..].split_first_chunk_mut::<S>() else {
                return Err(Handoff::Breakdown);
            };
            let pivot = col[0];
            // a NaN pivot fails the comparison too
            let healthy = pivot > PIVOT_FLOOR * self.diag[j].abs() && pivot.is_finite();
            if !healthy {
                return Err(Handoff::Breakdown);
            }
            let ljj = pivot.sqrt();
            col[0] = ljj;
            let inv = ljj.recip();
            for v in &mut col[1..] {
                *v *= inv;
            }
            // column j + 1 + t loses L[j + 1 + t, j] · L[j + 1 + t ..= j + W, j]
            for (t, c) in rest[..W * S].chunks_exact_mut(S).enumerate() {
                let l = col[t + 1];
                for i in 0..W - t {
                    c[i] -= l * col[t + 1 + i];
                }
            }
        }
        Ok(())
    }

    /// Solve `LLᵀ x = b` in place after [`Band::factor`].
    pub fn solve(&mut self, b: &mut [f64]) {
        self.sweep(b, true, true);
    }

    /// `L⁻¹ b` in place after [`Band::factor`].
    fn forward(&mut self, b: &mut [f64]) {
        self.sweep(b, true, false);
    }

    /// `L⁻ᵀ b` in place after [`Band::factor`].
    fn backward(&mut self, b: &mut [f64]) {
        self.sweep(b, false, true);
    }

    fn sweep(&mut self, b: &mut [f64], forward: bool, backward: bool) {
        match self.w {
            3 => self.sweep_w::<3>(b, forward, backward),
            6 => self.sweep_w::<6>(b, forward, backward),
            8 => self.sweep_w::<8>(b, forward, backward),
            16 => self.sweep_w::<16>(b, forward, backward),
            _ => self.sweep_w::<32>(b, forward, backward),
        }
    }

    /// The forward (`L⁻¹`) and backward (`L⁻ᵀ`) substitutions at half-width `W`, either or
    /// both, on a copy of `b` padded with `W` zeros, so that every column's loop has the
    /// length `W` (the factor is zero in the padding rows).
    fn sweep_w<const W: usize>(&mut self, b: &mut [f64], forward: bool, backward: bool) {
        debug_assert_eq!(self.w, W);
        let (n, stride) = (self.n, W + 1);
        let work = &mut self.work;
        work.clear();
        work.extend_from_slice(&b[..n]);
        work.resize(n + W, 0.0);
        if forward {
            for (j, col) in self.val.chunks_exact(stride).take(n).enumerate() {
                let (head, tail) = work.split_at_mut(j + 1);
                let yj = head[j] / col[0];
                head[j] = yj;
                for (v, l) in tail[..W].iter_mut().zip(&col[1..]) {
                    *v -= l * yj;
                }
            }
        }
        if backward {
            for (j, col) in self.val.chunks_exact(stride).take(n).enumerate().rev() {
                let (head, tail) = work.split_at_mut(j + 1);
                let dot: f64 = tail[..W].iter().zip(&col[1..]).map(|(v, l)| v * l).sum();
                head[j] = (head[j] - dot) / col[0];
            }
        }
        b[..n].copy_from_slice(&work[..n]);
    }

    /// `L⁻¹` applied in place to the `r` columns of `v`, row-major with `n + w` rows (the
    /// last `w` zero), after [`Band::factor`]: each factor column updates the rows below it
    /// `r` entries at a time.
    fn forward_many(&self, v: &mut [f64], r: usize) {
        let stride = self.w + 1;
        for (j, col) in self.val.chunks_exact(stride).take(self.n).enumerate() {
            let (head, tail) = v.split_at_mut((j + 1) * r);
            let y = &mut head[j * r..];
            y.iter_mut().for_each(|e| *e /= col[0]);
            for (row, l) in tail.chunks_exact_mut(r).zip(&col[1..]) {
                row.iter_mut()
                    .zip(y.iter())
                    .for_each(|(e, yk)| *e -= l * yk);
            }
        }
    }
}

/// The variables' order for the band: as they are, or *folded* (`0, n−1, 1, n−2, …`), which
/// turns a band that wraps around (a closed spline) into a plain band of twice the width;
/// whichever is narrower for the coupled groups. Returns the new index of each variable and
/// the half-width.
fn band_order<'a>(
    n: usize,
    groups: impl Iterator<Item = &'a [usize]> + Clone,
) -> (Vec<usize>, usize) {
    let width = |order: &[usize]| {
        groups
            .clone()
            .map(|g| {
                let (lo, hi) = g.iter().fold((usize::MAX, 0), |(lo, hi), &c| {
                    (lo.min(order[c]), hi.max(order[c]))
                });
                hi.saturating_sub(lo)
            })
            .max()
            .unwrap_or(0)
    };
    let natural: Vec<usize> = (0..n).collect();
    let folded: Vec<usize> = (0..n)
        .map(|v| {
            if 2 * v < n {
                2 * v
            } else {
                2 * (n - 1 - v) + 1
            }
        })
        .collect();
    let (wn, wf) = (width(&natural), width(&folded));
    if wf < wn {
        (folded, wf)
    } else {
        (natural, wn)
    }
}

/// The QP in flat arrays in the band's order, and its normal matrix `P + Aᵀ W A`: where each
/// of P's entries and each row's products land in the band, computed once, so an
/// iteration's assembly is one pass.
struct Shape {
    /// The band's index of each of the QP's variables ([`band_order`]); every vector below
    /// is in the band's order.
    order: Vec<usize>,
    /// The linear term.
    q: Vec<f64>,
    /// P's upper-triangle entries `(row, column, value)`.
    p: Vec<(usize, usize, f64)>,
    /// A's rows: row `k` is `col[ptr[k]..ptr[k + 1]]` with values `val[..]`.
    ptr: Vec<usize>,
    col: Vec<usize>,
    val: Vec<f64>,
    band: Band,
    /// Band position of each of P's entries.
    p_at: Vec<usize>,
    /// `(position, a_i a_j)` of row `k`'s products `j ≤ i` at `pairs[start[k]..start[k + 1]]`.
    pairs: Vec<(usize, f64)>,
    start: Vec<usize>,
    /// [`Qp::low_rank`] in the band's order, `(σ_k, u_k)`: the normal matrix is the band plus
    /// `U diag(σ) Uᵀ`, solved by Woodbury's identity.
    low: Vec<(f64, Vec<f64>)>,
    /// After [`Shape::factor`], with a low-rank part: `V = L⁻¹ U` (`LLᵀ` the band's factor),
    /// row-major, `n + w` rows of one entry a term.
    low_v: Vec<f64>,
    /// … and the LU factors (row-major, unit lower) of the capacitance `diag(σ) + Uᵀ B⁻¹ U`,
    /// with its row permutation.
    cap: Vec<f64>,
    cap_perm: Vec<usize>,
}

impl Shape {
    fn new(qp: &Qp) -> Result<Shape, Handoff> {
        let mut ptr = Vec::with_capacity(qp.a.len() + 1);
        let mut col = Vec::new();
        ptr.push(0);
        for row in &qp.a {
            col.extend(row.iter().map(|e| e.0));
            ptr.push(col.len());
        }
        let pp: Vec<[usize; 2]> = qp.p.triplets().map(|(r, c, _)| [r, c]).collect();
        let (order, w) = band_order(
            qp.n,
            ptr.windows(2)
                .map(|k| &col[k[0]..k[1]])
                .chain(pp.iter().map(|e| &e[..])),
        );
        col.iter_mut().for_each(|c| *c = order[*c]);
        let val: Vec<f64> =
            qp.a.iter()
                .flat_map(|row| row.iter().map(|e| e.1))
                .collect();
        let p: Vec<(usize, usize, f64)> =
            qp.p.triplets()
                .map(|(r, c, v)| {
                    let (r, c) = (order[r], order[c]);
                    (r.min(c), r.max(c), v)
                })
                .collect();
        let band = Band::new(qp.n, w)?;
        let p_at = p.iter().map(|&(r, c, _)| band.at(c, r)).collect();
        let mut pairs = Vec::new();
        let mut start = Vec::with_capacity(qp.a.len() + 1);
        for k in ptr.windows(2) {
            start.push(pairs.len());
            for a in k[0]..k[1] {
                for b in k[0]..k[1] {
                    if col[b] <= col[a] {
                        pairs.push((band.at(col[a], col[b]), val[a] * val[b]));
                    }
                }
            }
        }
        start.push(pairs.len());
        let mut q = vec![0.0; qp.n];
        for (i, &v) in qp.q.iter().enumerate() {
            q[order[i]] = v;
        }
        let low: Vec<(f64, Vec<f64>)> = qp
            .low_rank
            .iter()
            .map(|(sign, u)| {
                let mut ub = vec![0.0; qp.n];
                for (i, &v) in u.iter().enumerate() {
                    ub[order[i]] = v;
                }
                (*sign, ub)
            })
            .collect();
        Ok(Shape {
            order,
            q,
            p,
            ptr,
            col,
            val,
            band,
            p_at,
            pairs,
            start,
            low,
            low_v: Vec::new(),
            cap: Vec::new(),
            cap_perm: Vec::new(),
        })
    }

    /// A vector in the band's order back in the QP's.
    fn unorder(&self, x: &[f64]) -> Vec<f64> {
        self.order.iter().map(|&k| x[k]).collect()
    }

    /// Assemble `P + Aᵀ diag(w) A` and factor it (its band by Cholesky, a low-rank part by
    /// the capacitance matrix of Woodbury's identity).
    fn factor(&mut self, w: &[f64]) -> Result<(), Handoff> {
        let band = &mut self.band.val;
        band.iter_mut().for_each(|v| *v = 0.0);
        for (&p, &(_, _, v)) in self.p_at.iter().zip(&self.p) {
            band[p] += v;
        }
        for (k, &wk) in w.iter().enumerate() {
            for &(p, v) in &self.pairs[self.start[k]..self.start[k + 1]] {
                band[p] += wk * v;
            }
        }
        self.band.factor()?;
        if self.low.is_empty() {
            return Ok(());
        }
        let (n, r) = (self.order.len(), self.low.len());
        self.low_v.clear();
        self.low_v.resize((n + self.band.w) * r, 0.0);
        for (k, (_, u)) in self.low.iter().enumerate() {
            for (i, &v) in u.iter().enumerate() {
                self.low_v[i * r + k] = v;
            }
        }
        self.band.forward_many(&mut self.low_v, r);
        // the capacitance `diag(σ) + VᵀV`: its upper triangle, then mirrored
        self.cap.clear();
        self.cap.resize(r * r, 0.0);
        gram_upper(&self.low_v[..n * r], r, &mut self.cap);
        for (i, (sign, _)) in self.low.iter().enumerate() {
            self.cap[i * r + i] += sign;
            for j in i + 1..r {
                self.cap[j * r + i] = self.cap[i * r + j];
            }
        }
        self.cap_perm = lu_in_place(&mut self.cap, r).ok_or(Handoff::Breakdown)?;
        Ok(())
    }

    /// Solve the factored normal equations for `b`, in place: with a low-rank part by
    /// Woodbury's identity, `L⁻ᵀ (c − V S⁻¹ Vᵀ c)` for `c = L⁻¹ b` and `S` the capacitance.
    fn solve(&mut self, b: &mut [f64]) {
        if self.low.is_empty() {
            self.band.solve(b);
            return;
        }
        let (n, r) = (self.order.len(), self.low.len());
        self.band.forward(b);
        let mut t = vec![0.0; r];
        for (row, &c) in self.low_v.chunks_exact(r).take(n).zip(b.iter()) {
            t.iter_mut().zip(row).for_each(|(tk, v)| *tk += c * v);
        }
        let t: Vec<f64> = self.cap_perm.iter().map(|&i| t[i]).collect();
        let t = lu_solve(&self.cap, r, t);
        for (row, c) in self.low_v.chunks_exact(r).take(n).zip(b.iter_mut()) {
            *c -= dot(row, &t);
        }
        self.band.backward(b);
    }

    /// `y = Px`, the low-rank part included.
    fn p_times(&self, x: &[f64], y: &mut [f64]) {
        y.iter_mut().for_each(|v| *v = 0.0);
        for &(r, c, v) in &self.p {
            y[r] += v * x[c];
            if r != c {
                y[c] += v * x[r];
            }
        }
        low_rank_times_add(&self.low, x, y);
    }

    /// `y_k = (Ax)_k + add_k`.
    fn a_times(&self, x: &[f64], add: impl Fn(usize) -> f64, y: &mut [f64]) {
        for (k, w) in self.ptr.windows(2).enumerate() {
            let dot: f64 = self.col[w[0]..w[1]]
                .iter()
                .zip(&self.val[w[0]..w[1]])
                .map(|(&j, &v)| v * x[j])
                .sum();
            y[k] = dot + add(k);
        }
    }

    /// `y += Aᵀ v`.
    fn at_times_add(&self, v: &[f64], y: &mut [f64]) {
        for (w, &vk) in self.ptr.windows(2).zip(v) {
            for (&j, &a) in self.col[w[0]..w[1]].iter().zip(&self.val[w[0]..w[1]]) {
                y[j] += a * vk;
            }
        }
    }
}

/// The upper triangle of `VᵀV` into `out` (`r × r`, row-major), for `v` row-major with `r`
/// columns. Each entry is summed over the rows in their order, as a row-at-a-time update
/// sums it, so the matrix is the same to the bit; four entries of a row of `out` at a time
/// share the pass over `v`.
fn gram_upper(v: &[f64], r: usize, out: &mut [f64]) {
    for i in 0..r {
        let mut j = i;
        while j < r {
            match r - j {
                1 => gram_tile::<1>(v, r, i, j, out),
                2 => gram_tile::<2>(v, r, i, j, out),
                3 => gram_tile::<3>(v, r, i, j, out),
                _ => gram_tile::<4>(v, r, i, j, out),
            }
            j += 4;
        }
    }
}

/// `out[i][j..j + W] = Σ_rows v[row][i] v[row][j..j + W]`, summed in row order.
fn gram_tile<const W: usize>(v: &[f64], r: usize, i: usize, j: usize, out: &mut [f64]) {
    let mut acc = [0.0; W];
    for row in v.chunks_exact(r) {
        let vi = row[i];
        for (a, &b) in acc.iter_mut().zip(&row[j..j + W]) {
            *a += vi * b;
        }
    }
    out[i * r + j..i * r + j + W].copy_from_slice(&acc);
}

/// LU factorisation with partial pivoting of the row-major `r × r` matrix `a`, in place
/// (unit lower factor below the diagonal); the rows' order, or `None` for a pivot below
/// [`PIVOT_FLOOR`] of the matrix's largest entry.
fn lu_in_place(a: &mut [f64], r: usize) -> Option<Vec<usize>> {
    let scale = inf_norm(a);
    let mut perm: Vec<usize> = (0..r).collect();
    for k in 0..r {
        let p = (k..r).max_by(|&i, &j| a[i * r + k].abs().total_cmp(&a[j * r + k].abs()))?;
        let pivot = a[p * r + k].abs();
        if pivot.is_nan() || pivot <= PIVOT_FLOOR * scale {
            return None;
        }
        if p != k {
            for c in 0..r {
                a.swap(k * r + c, p * r + c);
            }
            perm.swap(k, p);
        }
        for i in k + 1..r {
            let f = a[i * r + k] / a[k * r + k];
            a[i * r + k] = f;
            for c in k + 1..r {
                a[i * r + c] -= f * a[k * r + c];
            }
        }
    }
    Some(perm)
}

/// Solve `LU x = t` for the factors of [`lu_in_place`] (`t` already in its rows' order).
fn lu_solve(lu: &[f64], r: usize, mut t: Vec<f64>) -> Vec<f64> {
    for i in 0..r {
        let s: f64 = (0..i).map(|c| lu[i * r + c] * t[c]).sum();
        t[i] -= s;
    }
    for i in (0..r).rev() {
        let s: f64 = (i + 1..r).map(|c| lu[i * r + c] * t[c]).sum();
        t[i] = (t[i] - s) / lu[i * r + i];
    }
    t
}

fn inf_norm(v: &[f64]) -> f64 {
    v.iter().fold(0.0f64, |m, x| m.max(x.abs()))
}

/// The largest `α ≤ 1` keeping `v + α dv ≥ 0` (for `v > 0`).
fn step_to_boundary(v: &[f64], dv: &[f64]) -> f64 {
    v.iter()
        .zip(dv)
        .filter(|(_, &d)| d < 0.0)
        .fold(1.0f64, |a, (&x, &d)| a.min(-x / d))
}

/// The iterate and the work vectors of one solve.
struct Iterate {
    x: Vec<f64>,
    s: Vec<f64>,
    z: Vec<f64>,
    rd: Vec<f64>,
    rp: Vec<f64>,
    t: Vec<f64>,
    dx: Vec<f64>,
    ds: Vec<f64>,
    dz: Vec<f64>,
}

impl Iterate {
    /// The Newton direction for complementarity target `rc` (`s∘z` for the predictor) into
    /// `dx, ds, dz`, after the normal matrix was factored with `w = z/s`.
    fn direction(&mut self, shape: &mut Shape, rc: &[f64]) {
        let Iterate {
            s,
            z,
            rd,
            rp,
            t,
            dx,
            ds,
            dz,
            ..
        } = self;
        for k in 0..s.len() {
            t[k] = (rc[k] - z[k] * rp[k]) / s[k];
        }
        dx.iter_mut().zip(rd.iter()).for_each(|(d, r)| *d = -r);
        shape.at_times_add(t, dx);
        shape.solve(dx);
        shape.a_times(dx, |k| rp[k], ds);
        for k in 0..s.len() {
            ds[k] = -ds[k];
            dz[k] = (-rc[k] - z[k] * ds[k]) / s[k];
        }
    }
}

/// Solve `qp` to `accuracy`, or hand it on. A `deadline` that passes ends the solve with
/// [`QpStatus::TimeLimit`].
pub fn solve(qp: &Qp, deadline: Option<Instant>, accuracy: Accuracy) -> Result<QpOutcome, Handoff> {
    let (n, m) = (qp.n, qp.a.len());
    let tol = match accuracy {
        Accuracy::Full => FULL_TOL,
        Accuracy::Coarse => COARSE_TOL,
    };
    let mut shape = Shape::new(qp)?;
    let outcome = |shape: &Shape, status, x: &[f64], z: Vec<f64>, iterations| QpOutcome {
        status,
        raw_status: format!("{status:?}"),
        x: shape.unorder(x),
        iterations,
        z,
        method: QpMethod::Banded,
    };

    // CVXOPT's start: x minimises ½xᵀPx + qᵀx + ½‖Ax − b‖², s = b − Ax and z = −s, each
    // shifted into the positive orthant
    shape.factor(&vec![1.0; m])?;
    let mut x: Vec<f64> = shape.q.iter().map(|v| -v).collect();
    shape.at_times_add(&qp.b, &mut x);
    shape.solve(&mut x);
    if m == 0 {
        return Ok(outcome(&shape, QpStatus::Solved, &x, Vec::new(), 0));
    }
    let mut s = vec![0.0; m];
    shape.a_times(&x, |k| -qp.b[k], &mut s);
    let mut z = s.clone();
    s.iter_mut().for_each(|v| *v = -*v);
    for v in [&mut s, &mut z] {
        let lowest = v.iter().cloned().fold(f64::INFINITY, f64::min);
        if lowest <= 0.0 {
            v.iter_mut().for_each(|e| *e += 1.0 - lowest);
        }
    }
    let mut it = Iterate {
        x,
        s,
        z,
        rd: vec![0.0; n],
        rp: vec![0.0; m],
        t: vec![0.0; m],
        dx: vec![0.0; n],
        ds: vec![0.0; m],
        dz: vec![0.0; m],
    };

    let (b_norm, q_norm) = (inf_norm(&qp.b), inf_norm(&shape.q));
    let (mut px, mut w, mut rc) = (vec![0.0; n], vec![0.0; m], vec![0.0; m]);
    for iteration in 0..=MAX_ITER {
        // residuals and the stopping test
        shape.p_times(&it.x, &mut px);
        for i in 0..n {
            it.rd[i] = px[i] + shape.q[i];
        }
        shape.at_times_add(&it.z, &mut it.rd);
        shape.a_times(&it.x, |k| it.s[k] - qp.b[k], &mut it.rp);
        let gap: f64 = it.s.iter().zip(&it.z).map(|(a, b)| a * b).sum();
        let pobj =
            it.x.iter()
                .zip(&px)
                .zip(&shape.q)
                .map(|((x, px), q)| x * (0.5 * px + q))
                .sum::<f64>();
        if !(gap.is_finite() && pobj.is_finite()) || inf_norm(&it.x).max(inf_norm(&it.z)) > RUNAWAY
        {
            return Err(Handoff::Runaway);
        }
        if inf_norm(&it.rp) <= tol * (1.0 + b_norm)
            && inf_norm(&it.rd) <= tol * (1.0 + q_norm)
            && (gap <= tol || gap <= tol * pobj.abs())
        {
            return Ok(outcome(&shape, QpStatus::Solved, &it.x, it.z, iteration));
        }
        if iteration == MAX_ITER {
            break;
        }
        if deadline.is_some_and(|d| Instant::now() >= d) {
            return Ok(outcome(&shape, QpStatus::TimeLimit, &it.x, it.z, iteration));
        }

        for k in 0..m {
            w[k] = it.z[k] / it.s[k];
        }
        shape.factor(&w)?;
        // predictor (affine scaling)
        for k in 0..m {
            rc[k] = it.s[k] * it.z[k];
        }
        it.direction(&mut shape, &rc);
        let alpha = step_to_boundary(&it.s, &it.ds).min(step_to_boundary(&it.z, &it.dz));
        let mu = gap / m as f64;
        let mu_aff = (0..m)
            .map(|k| (it.s[k] + alpha * it.ds[k]) * (it.z[k] + alpha * it.dz[k]))
            .sum::<f64>()
            / m as f64;
        let sigma = (mu_aff / mu).clamp(0.0, 1.0).powi(3);
        // corrector: centring and the second-order term
        for k in 0..m {
            rc[k] = it.s[k] * it.z[k] + it.ds[k] * it.dz[k] - sigma * mu;
        }
        it.direction(&mut shape, &rc);
        let alpha = (STEP_FRACTION
            * step_to_boundary(&it.s, &it.ds).min(step_to_boundary(&it.z, &it.dz)))
        .min(1.0);
        for i in 0..n {
            it.x[i] += alpha * it.dx[i];
        }
        for k in 0..m {
            it.s[k] += alpha * it.ds[k];
            it.z[k] += alpha * it.dz[k];
        }
    }
    Err(Handoff::NoConvergence)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::qp::formulate::UpperCsc;

    /// A closed-spline-like QP: `n` variables, P with half-bandwidth 3 wrapping around, and
    /// rows on four consecutive (cyclic) variables with bounds some of which bind.
    fn cyclic_qp(n: usize, seed: u64) -> Qp {
        let mut state = seed;
        let mut rand = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        // P = GᵀG + εI with G's rows on 4 cyclic neighbours
        let mut dense = vec![vec![0.0; n]; n];
        for j in 0..n {
            let g: Vec<(usize, f64)> = (0..4).map(|k| ((j + k) % n, rand() - 0.5)).collect();
            for &(a, va) in &g {
                for &(b, vb) in &g {
                    dense[a][b] += va * vb;
                }
            }
        }
        let mut cols = Vec::new();
        for c in 0..n {
            dense[c][c] += 1e-3;
            let mut col = Vec::new();
            for (r, row) in dense.iter().enumerate().take(c + 1) {
                if row[c] != 0.0 {
                    col.push((r, row[c]));
                }
            }
            cols.push(col);
        }
        let mut colptr = vec![0];
        let (mut rowval, mut nzval) = (Vec::new(), Vec::new());
        for col in cols {
            for (r, v) in col {
                rowval.push(r);
                nzval.push(v);
            }
            colptr.push(rowval.len());
        }
        let q: Vec<f64> = (0..n).map(|_| 2.0 * (rand() - 0.5)).collect();
        let mut a = Vec::new();
        let mut b = Vec::new();
        for j in 0..2 * n {
            let sign = if j % 2 == 0 { 1.0 } else { -1.0 };
            a.push(
                (0..4)
                    .map(|k| ((j / 2 + k) % n, sign * (0.2 + rand())))
                    .collect(),
            );
            b.push(0.05 + 0.5 * rand());
        }
        Qp {
            n,
            p: UpperCsc {
                colptr,
                rowval,
                nzval,
            },
            q,
            a,
            b,
            low_rank: Vec::new(),
        }
    }

    #[test]
    fn the_band_factor_of_the_folded_order_solves_a_wrapping_band_like_a_dense_solve() {
        let qp = cyclic_qp(30, 7);
        let mut normal = Shape::new(&qp).unwrap();
        let w: Vec<f64> = (0..qp.a.len()).map(|k| 0.1 + k as f64).collect();
        normal.factor(&w).unwrap();
        // the dense matrix and M x for a known x
        let n = qp.n;
        let mut dense = vec![vec![0.0; n]; n];
        for (r, c, v) in qp.p.triplets() {
            dense[r][c] += v;
            if r != c {
                dense[c][r] += v;
            }
        }
        for (row, wk) in qp.a.iter().zip(&w) {
            for &(i, vi) in row {
                for &(j, vj) in row {
                    dense[i][j] += wk * vi * vj;
                }
            }
        }
        let x: Vec<f64> = (0..n).map(|i| (i as f64 * 0.7).sin()).collect();
        let b: Vec<f64> = dense
            .iter()
            .map(|row| row.iter().zip(&x).map(|(a, b)| a * b).sum())
            .collect();
        // in the band's order, and back
        let mut ordered = vec![0.0; n];
        for (i, &v) in b.iter().enumerate() {
            ordered[normal.order[i]] = v;
        }
        normal.band.solve(&mut ordered);
        for (got, want) in normal.unorder(&ordered).iter().zip(&x) {
            assert!((got - want).abs() < 1e-9, "{got} vs {want}");
        }
        // folded, the wrap-around band of half-width 3 is a plain band of half-width 6
        assert_eq!(normal.band.w, 6);
    }

    #[test]
    fn an_indefinite_matrix_is_a_breakdown_not_an_answer() {
        let mut band = Band::new(2, 1).unwrap();
        // [[1, 2], [2, 1]] is indefinite (stored at half-width 3, with padding)
        band.val[0] = 1.0;
        band.val[1] = 2.0;
        band.val[4] = 1.0;
        assert_eq!(band.factor(), Err(Handoff::Breakdown));
    }

    /// The capacitance's Gram matrix, four entries at a time, is the row-at-a-time update it
    /// replaced, bit for bit, for every remainder of the tiles.
    #[test]
    fn the_tiled_gram_matrix_is_the_row_at_a_time_sum_bit_for_bit() {
        let mut x = 0.37_f64;
        let mut next = || {
            x = (x * 3.9 * (1.0 - x)).clamp(1e-6, 1.0 - 1e-6);
            x - 0.5
        };
        for r in 1..=11 {
            let n = 37;
            let v: Vec<f64> = (0..n * r).map(|_| next() * 1e3).collect();
            let mut rows = vec![0.0; r * r];
            for row in v.chunks_exact(r) {
                for (i, &vi) in row.iter().enumerate() {
                    for (j, &vj) in row.iter().enumerate().skip(i) {
                        rows[i * r + j] += vi * vj;
                    }
                }
            }
            let mut tiled = vec![0.0; r * r];
            gram_upper(&v, r, &mut tiled);
            let bits = |m: &[f64]| m.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&tiled), bits(&rows), "r = {r}");
        }
    }

    #[test]
    fn a_low_rank_part_is_solved_as_clarabel_solves_it_on_the_dense_matrix() {
        for seed in 0..4 {
            let n = 30 + 9 * seed as usize;
            let mut qp = cyclic_qp(n, seed);
            let plain = solve(&qp, None, Accuracy::Full).unwrap();
            // dense terms, one of them negative (kept positive definite: it takes back a
            // quarter of a positive one)
            let u = |k: usize| -> Vec<f64> {
                (0..n)
                    .map(|i| (((i + 3 * k) * 37 % 17) as f64 / 17.0 - 0.4) * 0.8)
                    .collect()
            };
            qp.low_rank = vec![
                (1.0, u(0)),
                (1.0, u(1)),
                (-1.0, u(0).iter().map(|v| 0.5 * v).collect()),
                (1.0, u(2)),
            ];
            let ours = solve(&qp, None, Accuracy::Full).unwrap();
            let theirs = crate::qp::solve::clarabel(&qp, None, Accuracy::Full);
            assert_eq!(ours.status, QpStatus::Solved);
            assert_eq!(theirs.status, QpStatus::Solved);
            let dx = |a: &[f64], b: &[f64]| {
                a.iter()
                    .zip(b)
                    .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()))
            };
            let d = dx(&ours.x, &theirs.x);
            assert!(d < 1e-3, "seed {seed}: steps differ by {d}");
            let (fo, ft) = (qp.model(&ours.x), qp.model(&theirs.x));
            assert!(
                (fo - ft).abs() <= 1e-7 * (1.0 + ft.abs()),
                "seed {seed}: {fo} vs {ft}"
            );
            // the part matters: without it the step is another
            assert!(dx(&plain.x, &ours.x) > 1e-2, "seed {seed}");
        }
    }

    #[test]
    fn banded_solves_agree_with_clarabel_on_wrapping_band_qps() {
        for seed in 0..6 {
            let qp = cyclic_qp(40 + 7 * seed as usize, seed);
            for accuracy in [Accuracy::Full, Accuracy::Coarse] {
                let ours = solve(&qp, None, accuracy).unwrap();
                let theirs = crate::qp::solve::clarabel(&qp, None, accuracy);
                assert_eq!(ours.status, QpStatus::Solved);
                assert_eq!(theirs.status, QpStatus::Solved);
                let (fo, ft) = (qp.model(&ours.x), qp.model(&theirs.x));
                let tol = if accuracy == Accuracy::Full {
                    1e-7
                } else {
                    1e-2
                };
                assert!(
                    (fo - ft).abs() <= tol * (1.0 + ft.abs()),
                    "seed {seed} {accuracy:?}: {fo} vs {ft}"
                );
                if accuracy == Accuracy::Full {
                    let dx = ours
                        .x
                        .iter()
                        .zip(&theirs.x)
                        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
                    assert!(dx < 1e-3, "seed {seed}: step differs by {dx}");
                    // the same duals: the same rows bind
                    let z_max = inf_norm(&theirs.z);
                    assert!(z_max > 1e-2, "seed {seed}: no row binds");
                    for (k, (zo, zt)) in ours.z.iter().zip(&theirs.z).enumerate() {
                        assert!(
                            (zo - zt).abs() < 1e-3 * z_max,
                            "seed {seed} row {k}: {zo} vs {zt}"
                        );
                    }
                    // and no row is violated
                    for (row, b) in qp.a.iter().zip(&qp.b) {
                        let ax: f64 = row.iter().map(|&(j, v)| v * ours.x[j]).sum();
                        assert!(ax <= b + 1e-7);
                    }
                }
            }
        }
    }

    #[test]
    fn a_passed_deadline_ends_the_solve_as_a_time_limit() {
        let qp = cyclic_qp(40, 3);
        let out = solve(&qp, Some(Instant::now()), Accuracy::Full).unwrap();
        assert_eq!(out.status, QpStatus::TimeLimit);
    }
}
