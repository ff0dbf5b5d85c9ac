//! Closed curves with analytic curvature, and their sampling: what issue 10's fidelity tests
//! (`tests/it/fidelity.rs`) and `examples/eval_fidelity.rs` score `evaluate` against.

use std::f64::consts::TAU;

use raceline::{velocity, Vehicle};

/// A closed curve over `t ∈ [0, 2π)`: position and its first and second derivatives.
pub type Curve = fn(f64) -> ([f64; 2], [f64; 2], [f64; 2]);

/// An ellipse 500 × 110 m: hairpins of radius 12.1 m at the ends of near-straights.
pub fn ellipse(t: f64) -> ([f64; 2], [f64; 2], [f64; 2]) {
    let (a, b) = (250.0, 55.0);
    let (s, c) = t.sin_cos();
    ([a * c, b * s], [-a * s, b * c], [-a * c, -b * s])
}

/// `r(θ) = 220 + Σ a_k cos(kθ + φ_k)`: corners down to a 29 m radius and chicanes (κ changes
/// sign six times).
pub fn fourier(t: f64) -> ([f64; 2], [f64; 2], [f64; 2]) {
    const MODES: [(f64, f64, f64); 4] = [
        (3.0, 45.0, 0.0),
        (5.0, 12.0, 1.0),
        (7.0, 6.0, 2.0),
        (11.0, 2.5, 0.5),
    ];
    let (mut r, mut r1, mut r2) = (220.0, 0.0, 0.0);
    for (k, a, ph) in MODES {
        let (s, c) = (k * t + ph).sin_cos();
        r += a * c;
        r1 -= a * k * s;
        r2 -= a * k * k * c;
    }
    let (s, c) = t.sin_cos();
    (
        [r * c, r * s],
        [r1 * c - r * s, r1 * s + r * c],
        [r2 * c - 2.0 * r1 * s - r * c, r2 * s + 2.0 * r1 * c - r * s],
    )
}

pub fn kappa(d1: [f64; 2], d2: [f64; 2]) -> f64 {
    (d1[0] * d2[1] - d1[1] * d2[0]) / d1[0].hypot(d1[1]).powi(3)
}

/// The curve tabulated at `n` equal steps of `t`: parameter, arc length (Simpson), curvature.
pub struct Table {
    pub t: Vec<f64>,
    pub s: Vec<f64>,
    pub k: Vec<f64>,
    pub length: f64,
}

pub fn table(curve: Curve, n: usize) -> Table {
    let dt = TAU / n as f64;
    let speed = |t: f64| {
        let d = curve(t).1;
        d[0].hypot(d[1])
    };
    let (mut t, mut s, mut k) = (Vec::new(), Vec::new(), Vec::new());
    let mut acc = 0.0;
    for i in 0..n {
        let ti = i as f64 * dt;
        let (_, d1, d2) = curve(ti);
        t.push(ti);
        s.push(acc);
        k.push(kappa(d1, d2));
        acc += dt / 6.0 * (speed(ti) + 4.0 * speed(ti + 0.5 * dt) + speed(ti + dt));
    }
    Table {
        t,
        s,
        k,
        length: acc,
    }
}

impl Table {
    pub fn t_at(&self, s: f64) -> f64 {
        let i = self.s.partition_point(|&x| x <= s).clamp(1, self.s.len()) - 1;
        let (s1, t1) = match self.s.get(i + 1) {
            Some(&s1) => (s1, self.t[i + 1]),
            None => (self.length, TAU),
        };
        self.t[i] + (t1 - self.t[i]) * (s - self.s[i]) / (s1 - self.s[i])
    }
}

/// Points every ~`h` m of arc length, each moved along the curve by up to ±`jitter`·h/2 (a
/// fixed pseudo-random sequence).
pub fn sample(curve: Curve, tab: &Table, h: f64, jitter: f64) -> Vec<[f64; 2]> {
    let n = (tab.length / h).round() as usize;
    let h = tab.length / n as f64;
    let mut state = 0x2545_f491_4f6c_dd1du64;
    (0..n)
        .map(|i| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let r = (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
            let s = (i as f64 + jitter * r) * h;
            curve(tab.t_at(s.rem_euclid(tab.length))).0
        })
        .collect()
}

/// The curve's lap time: the QSS of its true curvature on a 1 cm sampling.
pub fn true_lap_time(curve: Curve, vehicle: &Vehicle) -> f64 {
    let coarse = table(curve, 100_000);
    let fine = table(curve, (coarse.length / 0.01) as usize);
    velocity::closed_profile(&fine.s, &fine.k, fine.length, vehicle).lap_time_s
}
