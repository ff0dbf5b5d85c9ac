//! Prints the F1TENTH copies of the circuits (`extra/f1tenth_racetracks` under
//! `RACELINE_TRACKS`, default `../shared/tracks`) optimized on the defaults for a 0.3 m car,
//! as a Markdown table: the length scale, the control points and step it chose, our lap
//! against the centre line's, the dense-check violation, and the F1TENTH repository's own
//! minimum-curvature raceline through the same evaluation (same QSS, same car).
//! `cargo run --release --example f1tenth_table`
//!
//! With `--lap-time`: the lap-time objective on the same copies and car, at the default step
//! and at 0.2 m, against our curvature line and the F1TENTH raceline, every line also scored
//! at 0.1 m stations (docs/lap-time.md).

use raceline::options::Objective;
use raceline::{
    evaluate, evaluate_any, optimize, Evaluand, Line, Options, OptionsParams, Problem, Track,
    Vehicle, VehicleParams,
};

// where the shared real-track data lives, as the tests find it
#[path = "../tests/it/data_dirs.rs"]
mod data_dirs;

fn main() {
    let dir = data_dirs::tracks().join(data_dirs::F1TENTH_COPIES);
    let vehicle = Vehicle::new(VehicleParams {
        vehicle_width_m: 0.3,
        ..Default::default()
    })
    .expect("valid vehicle");
    let mut names: Vec<String> = std::fs::read_dir(&dir)
        .expect("the f1tenth directory")
        .filter_map(|e| {
            let name = e.ok()?.file_name().to_string_lossy().into_owned();
            Some(
                name.strip_suffix(data_dirs::F1TENTH_CENTRE_LINE)?
                    .to_string(),
            )
        })
        .collect();
    names.sort();
    if std::env::args().any(|a| a == "--lap-time") {
        lap_time_table(&names, &vehicle);
        return;
    }
    println!("| copy | σ | S | step (m) | lap ours (s) | centre line (s) | Δ | ∫κ² ours | violation (m) | F1TENTH line lap (s) | its ∫κ² | its min edge distance (m) |");
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for name in names {
        let (track, raceline) = copy(&name);
        let sol = optimize(&Problem {
            track: track.clone(),
            vehicle: vehicle.clone(),
            options: Options::default(),
        })
        .unwrap_or_else(|e| panic!("{name}: {e}"));
        let theirs = if let Some(line) = raceline {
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

/// The copy `name`: its track and the F1TENTH repository's raceline on it, where it has one.
fn copy(name: &str) -> (Track, Option<Line>) {
    let tracks = data_dirs::tracks();
    let read = |f: std::path::PathBuf| std::fs::read_to_string(f).expect("readable");
    let track = Track::from_csv(&read(data_dirs::f1tenth_copy(&tracks, name))).expect("a track");
    let raceline = data_dirs::f1tenth_raceline(&tracks, name);
    let raceline = raceline
        .is_file()
        .then(|| Line::from_csv(&read(raceline)).expect("a line"));
    (track, raceline)
}

/// The station step every line of the lap-time table is scored at as well, m: fine enough to
/// resolve the tightest hairpins the lap-time lines take on these copies.
const FINE_STEP_M: f64 = 0.1;
/// The station step of the lap-time runs besides the default one, m.
const LAP_TIME_STEP_M: f64 = 0.2;

/// The lap-time objective on each copy, at the default station step and at
/// [`LAP_TIME_STEP_M`], against our curvature line and the F1TENTH raceline (where the copy
/// has one). Every lap is also scored at [`FINE_STEP_M`] through the same QSS; a lap-time line
/// whose lap at its own stations is faster than at the fine step turns tighter than those
/// stations resolve.
fn lap_time_table(names: &[String], vehicle: &Vehicle) {
    println!("| copy | curvature lap (s) | lap-time, default step: lap (s) | its lap at {FINE_STEP_M} m (s) | lap-time, {LAP_TIME_STEP_M} m step: lap at {FINE_STEP_M} m (s) | Δ against the curvature line | F1TENTH line lap (s) | Δ against it | violation (m) | QPs | status |");
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|");
    let lap_time = |step_m: Option<f64>| {
        Options::new(OptionsParams {
            objective: Objective::LapTime,
            step_m,
            ..Default::default()
        })
        .expect("valid options")
    };
    for name in names {
        let (track, raceline) = copy(name);
        let solve = |options: &Options| {
            optimize(&Problem {
                track: track.clone(),
                vehicle: vehicle.clone(),
                options: options.clone(),
            })
            .unwrap_or_else(|e| panic!("{name}: {e}"))
        };
        let fine = |what: Evaluand| {
            evaluate_any(&what, Some(&track), vehicle, FINE_STEP_M)
                .expect("evaluated")
                .metrics
                .lap_time_s
        };
        let curvature = solve(&Options::default());
        let (coarse, fast) = (
            solve(&lap_time(None)),
            solve(&lap_time(Some(LAP_TIME_STEP_M))),
        );
        let base = fine(Evaluand::Spline(curvature.spline.clone()));
        let coarse_fine = fine(Evaluand::Spline(coarse.spline.clone()));
        let lap = fine(Evaluand::Spline(fast.spline.clone()));
        let theirs = if let Some(line) = raceline {
            let t = fine(Evaluand::Points(line));
            format!("{t:.3} | {:+.1}%", 100.0 * (lap / t - 1.0))
        } else {
            "– | –".into()
        };
        println!(
            "| {name} | {base:.3} | {:.3} | {coarse_fine:.3} | {lap:.3} | {:+.1}% | {theirs} | {:.4} | {} | {} |",
            coarse.metrics.lap_time_s,
            100.0 * (lap / base - 1.0),
            fast.max_track_limit_violation_m,
            fast.solver.qp_count,
            fast.solver.status.as_str(),
        );
    }
}
