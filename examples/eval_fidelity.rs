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

use raceline::{evaluate, velocity, Line, Vehicle};

// the curves and their sampling, as the fidelity tests score them
#[path = "../tests/it/curves.rs"]
mod curves;
use curves::{ellipse, fourier, kappa, sample, table, true_lap_time, Curve};

// where the shared real-track data lives, as the tests find it
#[path = "../tests/it/data_dirs.rs"]
mod data_dirs;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let step = args
        .iter()
        .position(|a| a == "--step-m")
        .map(|i| args[i + 1].parse::<f64>().expect("metres"))
        .unwrap_or(3.0);
    let vehicle = Vehicle::default();
    let peer = data_dirs::peer();
    let names = data_dirs::peer_circuits(&peer);
    println!("TUM's iterative line, evaluate at {step} m against peer.json's lap time");
    println!("| track | ours (s) | TUM (s) | Δ |");
    println!("|---|---:|---:|---:|");
    for name in names {
        let d = peer.join(&name);
        let line =
            Line::from_csv(&std::fs::read_to_string(data_dirs::peer_line(&peer, &name)).unwrap())
                .unwrap();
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
        let f = table(curve, 100_000);
        let truth = true_lap_time(curve, &vehicle);
        let ff = table(curve, (f.length / 0.01) as usize);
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
