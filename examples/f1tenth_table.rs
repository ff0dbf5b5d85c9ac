//! Prints the F1TENTH copies of the circuits (`extra/f1tenth_racetracks` under
//! `RACELINE_TRACKS`, default `../shared/tracks`) optimized on the defaults for a 0.3 m car,
//! as a Markdown table: the length scale, the control points and step it chose, our lap
//! against the centre line's, the dense-check violation, and the F1TENTH repository's own
//! minimum-curvature raceline through the same evaluation (same QSS, same car).
//! `cargo run --release --example f1tenth_table`

use std::path::PathBuf;

use raceline::{evaluate, optimize, Line, Options, Problem, Track, Vehicle, VehicleParams};

fn main() {
    let dir = std::env::var_os("RACELINE_TRACKS")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/tracks"))
        .join("extra/f1tenth_racetracks");
    let vehicle = Vehicle::new(VehicleParams {
        vehicle_width_m: 0.3,
        ..Default::default()
    })
    .expect("valid vehicle");
    let mut names: Vec<String> = std::fs::read_dir(&dir)
        .expect("the f1tenth directory")
        .filter_map(|e| {
            let name = e.ok()?.file_name().to_string_lossy().into_owned();
            Some(name.strip_suffix("_centerline.csv")?.to_string())
        })
        .collect();
    names.sort();
    println!("| copy | σ | S | step (m) | lap ours (s) | centre line (s) | Δ | ∫κ² ours | violation (m) | F1TENTH line lap (s) | its ∫κ² | its min edge distance (m) |");
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for name in names {
        let read = |f: String| std::fs::read_to_string(dir.join(f)).expect("readable");
        let track = Track::from_csv(&read(format!("{name}_centerline.csv"))).expect("a track");
        let sol = optimize(&Problem {
            track: track.clone(),
            vehicle: vehicle.clone(),
            options: Options::default(),
        })
        .unwrap_or_else(|e| panic!("{name}: {e}"));
        let theirs = if dir.join(format!("{name}_raceline.csv")).is_file() {
            let line = Line::from_csv(&read(format!("{name}_raceline.csv"))).expect("a line");
            let ev = evaluate(&line, Some(&track), &vehicle, sol.path.s_m[1]).expect("evaluated");
            format!(
                "{:.3} | {:.3} | {:.3}",
                ev.metrics.lap_time_s,
                ev.metrics.kappa_sq_integral,
                ev.min_edge_distance_m.unwrap_or(f64::NAN)
            )
        } else {
            "– | – | –".into()
        };
        let (lap, refl) = (sol.metrics.lap_time_s, sol.reference.metrics.lap_time_s);
        println!(
            "| {name} | {:.2} | {} | {:.2} | {lap:.3} | {refl:.3} | {:+.1}% | {:.3} | {:.3} | {theirs} |",
            track.length_scale(),
            sol.spline.control_points.len(),
            sol.path.s_m[1],
            100.0 * (lap / refl - 1.0),
            sol.metrics.kappa_sq_integral,
            sol.max_track_limit_violation_m,
        );
    }
}
