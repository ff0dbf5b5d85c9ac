//! How faithfully `evaluate` scores a foreign line (issue 10, docs/evaluate-fidelity.md).
//!
//! 1. TUM's iterative line on each shared circuit (`../shared/peer/<Track>/iqp.csv`) through
//!    our `evaluate` at 3 m against TUM's own QSS of it (`peer.json`,
//!    `standard.iqp.lap_time_s`).
//! 2. Closed curves with analytic curvature, sampled every ~1.5 m and ~3 m (and irregularly),
//!    through `evaluate` against the QSS of the true curvature on a 1 cm sampling.
//!
//! `cargo run --release --example eval_fidelity [-- --step-m M]`; reads `RACELINE_PEER`
//! (default `../shared/peer`).

use std::path::PathBuf;

use raceline::{evaluate, velocity, Line, Vehicle};

fn dir(var: &str, sub: &str) -> PathBuf {
    std::env::var_os(var).map(PathBuf::from).unwrap_or_else(|| {
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../shared")
            .join(sub)
    })
}

/// A closed parametric curve over `t ∈ [0, 2π)`: position, first and second derivative.
type Curve = fn(f64) -> ([f64; 2], [f64; 2], [f64; 2]);

fn ellipse(t: f64) -> ([f64; 2], [f64; 2], [f64; 2]) {
    let (a, b) = (250.0, 55.0);
    let (s, c) = t.sin_cos();
    ([a * c, b * s], [-a * s, b * c], [-a * c, -b * s])
}

/// r(θ) = 220 + Σ a_k cos(kθ + φ_k): tight corners and chicanes (κ changes sign).
fn fourier(t: f64) -> ([f64; 2], [f64; 2], [f64; 2]) {
    const M: [(f64, f64, f64); 4] = [
        (3.0, 45.0, 0.0),
        (5.0, 12.0, 1.0),
        (7.0, 6.0, 2.0),
        (11.0, 2.5, 0.5),
    ];
    let (mut r, mut r1, mut r2) = (220.0, 0.0, 0.0);
    for (k, a, ph) in M {
        let (s, c) = (k * t + ph).sin_cos();
        r += a * c;
        r1 -= a * k * s;
        r2 -= a * k * k * c;
    }
    let (s, c) = t.sin_cos();
    let p = [r * c, r * s];
    let d1 = [r1 * c - r * s, r1 * s + r * c];
    let d2 = [r2 * c - 2.0 * r1 * s - r * c, r2 * s + 2.0 * r1 * c - r * s];
    (p, d1, d2)
}

fn kappa(d1: [f64; 2], d2: [f64; 2]) -> f64 {
    (d1[0] * d2[1] - d1[1] * d2[0]) / d1[0].hypot(d1[1]).powi(3)
}

/// A fine table of the curve: parameters, arc length at each, curvature at each, length.
struct Fine {
    t: Vec<f64>,
    s: Vec<f64>,
    k: Vec<f64>,
    length: f64,
}

fn fine(curve: Curve, n: usize) -> Fine {
    let dt = std::f64::consts::TAU / n as f64;
    let speed = |t: f64| {
        let d = curve(t).1;
        d[0].hypot(d[1])
    };
    let (mut t, mut s, mut k) = (Vec::new(), Vec::new(), Vec::new());
    let mut acc = 0.0;
    for i in 0..n {
        let ti = i as f64 * dt;
        t.push(ti);
        s.push(acc);
        let (_, d1, d2) = curve(ti);
        k.push(kappa(d1, d2));
        // Simpson on [ti, ti + dt]
        acc += dt / 6.0 * (speed(ti) + 4.0 * speed(ti + 0.5 * dt) + speed(ti + dt));
    }
    Fine {
        t,
        s,
        k,
        length: acc,
    }
}

impl Fine {
    fn t_at(&self, s: f64) -> f64 {
        let i = self.s.partition_point(|&x| x <= s).clamp(1, self.s.len()) - 1;
        let (s1, t1) = if i + 1 < self.s.len() {
            (self.s[i + 1], self.t[i + 1])
        } else {
            (self.length, std::f64::consts::TAU)
        };
        self.t[i] + (t1 - self.t[i]) * (s - self.s[i]) / (s1 - self.s[i])
    }
}

/// Points every ~`h` m of arc length; `jitter` ∈ [0, 1) moves each by up to ± jitter·h/2
/// (a fixed pseudo-random sequence).
fn sample(curve: Curve, f: &Fine, h: f64, jitter: f64) -> Vec<[f64; 2]> {
    let n = (f.length / h).round() as usize;
    let h = f.length / n as f64;
    let mut state = 0x2545_f491_4f6c_dd1du64;
    (0..n)
        .map(|i| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let r = (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
            let s = (i as f64 + jitter * r) * h;
            curve(f.t_at(s.rem_euclid(f.length))).0
        })
        .collect()
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let step = args
        .iter()
        .position(|a| a == "--step-m")
        .map(|i| args[i + 1].parse::<f64>().expect("metres"))
        .unwrap_or(3.0);
    let vehicle = Vehicle::default();
    let peer = dir("RACELINE_PEER", "peer");
    let mut names: Vec<String> = std::fs::read_dir(&peer)
        .map(|d| {
            d.filter_map(|e| {
                let p = e.ok()?.path();
                p.join("iqp.csv")
                    .is_file()
                    .then(|| p.file_name().unwrap().to_string_lossy().into_owned())
            })
            .collect()
        })
        .unwrap_or_default();
    names.sort();
    println!("TUM's iterative line, evaluate at {step} m against peer.json's lap time");
    println!("| track | ours (s) | TUM (s) | Δ |");
    println!("|---|---:|---:|---:|");
    for name in names {
        let d = peer.join(&name);
        let line = Line::from_csv(&std::fs::read_to_string(d.join("iqp.csv")).unwrap()).unwrap();
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d.join("peer.json")).unwrap()).unwrap();
        let theirs = json["standard"]["iqp"]["lap_time_s"].as_f64().unwrap();
        let ours = evaluate(&line, None, &vehicle, step)
            .unwrap()
            .metrics
            .lap_time_s;
        println!(
            "| {name} | {ours:.3} | {theirs:.3} | {:+.3}% |",
            100.0 * (ours / theirs - 1.0)
        );
    }
    println!();
    println!("Analytic curves: evaluate at {step} m against the QSS of the true κ at 1 cm");
    println!("| curve | sampling | true lap (s) | evaluate (s) | Δ | true κ at the {step} m stations | Δ |");
    println!("|---|---|---:|---:|---:|---:|---:|");
    for (cname, curve) in [("ellipse", ellipse as Curve), ("fourier", fourier as Curve)] {
        let f = fine(curve, 200_000);
        let n_fine = (f.length / 0.01) as usize;
        let ff = fine(curve, n_fine);
        let truth = velocity::closed_profile(&ff.s, &ff.k, ff.length, &vehicle).lap_time_s;
        // the true κ at stations every `step` m: the QSS discretization alone
        let m = (f.length / step).round() as usize;
        let s_st: Vec<f64> = (0..m).map(|j| j as f64 * f.length / m as f64).collect();
        let k_st: Vec<f64> = s_st
            .iter()
            .map(|&s| {
                let (_, d1, d2) = curve(f.t_at(s));
                kappa(d1, d2)
            })
            .collect();
        let coarse = velocity::closed_profile(&s_st, &k_st, f.length, &vehicle).lap_time_s;
        let kmax = ff.k.iter().fold(0.0f64, |a, &b| a.max(b.abs()));
        let kmin = ff.k.iter().cloned().fold(f64::INFINITY, f64::min);
        for (label, h, jitter) in [
            ("1.5 m", 1.5, 0.0),
            ("3 m", 3.0, 0.0),
            ("1.5 m ±40%", 1.5, 0.8),
            ("3 m ±40%", 3.0, 0.8),
        ] {
            let pts = sample(curve, &f, h, jitter);
            let ev = evaluate(&Line::new(pts).unwrap(), None, &vehicle, step).unwrap();
            let lap = ev.metrics.lap_time_s;
            println!(
                "| {cname} (L {:.0} m, max|κ| {kmax:.4}, min κ {kmin:.4}) | {label} | {truth:.3} | {lap:.3} | {:+.3}% | {coarse:.3} | {:+.3}% |",
                f.length,
                100.0 * (lap / truth - 1.0),
                100.0 * (coarse / truth - 1.0)
            );
        }
    }
}
