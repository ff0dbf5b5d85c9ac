//! Prints the track-by-track comparison with TUM's iterative minimum-curvature line (the
//! peer) as a Markdown table: both lines through our own evaluation (same QSS, same
//! curvature method), the 2.0 m car, our dense-check violation and TUM's closest approach to
//! an edge. `cargo run --release --example peer_table [-- --control-points N | --control-spacing-m M]`
//!
//! Reads `RACELINE_TRACKS` (default `../shared/tracks`) and `RACELINE_PEER` (default
//! `../shared/peer`).

use std::path::PathBuf;

use raceline::{evaluate, optimize, Line, Options, OptionsParams, Problem, Track, Vehicle};

fn dir(var: &str, sub: &str) -> PathBuf {
    std::env::var_os(var).map(PathBuf::from).unwrap_or_else(|| {
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../shared")
            .join(sub)
    })
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut options = OptionsParams::default();
    let mut i = 0;
    while i < args.len() {
        match args[i].as_str() {
            "--control-points" => {
                options.control_points = Some(args[i + 1].parse().expect("a count"))
            }
            "--control-spacing-m" => {
                options.control_spacing_m = Some(args[i + 1].parse().expect("metres"))
            }
            other => panic!("unknown argument {other}"),
        }
        i += 2;
    }
    let options = Options::new(options).expect("valid options");
    let (tracks, peer) = (
        dir("RACELINE_TRACKS", "tracks"),
        dir("RACELINE_PEER", "peer"),
    );
    let mut names: Vec<String> = std::fs::read_dir(&peer)
        .expect("peer directory")
        .filter_map(|e| {
            let p = e.ok()?.path();
            p.join("iqp.csv")
                .is_file()
                .then(|| p.file_name().unwrap().to_string_lossy().into_owned())
        })
        .collect();
    names.sort();
    println!("| track | S | lap ours (s) | lap TUM (s) | Δ lap | ∫κ² ours | ∫κ² TUM | Δ ∫κ² | our max violation (m) | TUM min edge distance (m) |");
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    let (mut worst_lap, mut worst_k2) = (f64::NEG_INFINITY, f64::NEG_INFINITY);
    for name in names {
        let track =
            Track::from_csv(&std::fs::read_to_string(tracks.join(format!("{name}.csv"))).unwrap())
                .unwrap();
        let p = Problem {
            track: track.clone(),
            vehicle: Vehicle::default(),
            options: options.clone(),
        };
        let ours = match optimize(&p) {
            Ok(s) => s,
            Err(e) => {
                println!("| {name} | | error: {e} | | | | | | | |");
                continue;
            }
        };
        let line =
            Line::from_csv(&std::fs::read_to_string(peer.join(&name).join("iqp.csv")).unwrap())
                .unwrap();
        let theirs = evaluate(&line, Some(&track), &Vehicle::default(), 3.0).unwrap();
        let dl = ours.metrics.lap_time_s / theirs.metrics.lap_time_s - 1.0;
        let dk = ours.metrics.kappa_sq_integral / theirs.metrics.kappa_sq_integral - 1.0;
        worst_lap = worst_lap.max(dl);
        worst_k2 = worst_k2.max(dk);
        println!(
            "| {name} | {} | {:.3} | {:.3} | {:+.2}% | {:.4} | {:.4} | {:+.2}% | {:.3} | {:.3} |",
            ours.spline.control_points.len(),
            ours.metrics.lap_time_s,
            theirs.metrics.lap_time_s,
            dl * 100.0,
            ours.metrics.kappa_sq_integral,
            theirs.metrics.kappa_sq_integral,
            dk * 100.0,
            ours.max_track_limit_violation_m,
            theirs.min_edge_distance_m.unwrap_or(f64::NAN),
        );
    }
    println!(
        "\nworst: lap {:+.2}%, ∫κ² {:+.2}%",
        worst_lap * 100.0,
        worst_k2 * 100.0
    );
}
