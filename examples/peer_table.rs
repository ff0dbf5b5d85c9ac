//! Prints the track-by-track comparison with TUM's iterative minimum-curvature line (the
//! peer) as a Markdown table: both lines through our own evaluation (same QSS, same
//! curvature method), the 2.0 m car, our dense-check violation and TUM's closest approach to
//! an edge. `cargo run --release --example peer_table [-- --control-points N | --control-spacing-m M]`
//!
//! With `--lap-time`, the lap-time objective's table instead: our curvature line, our
//! lap-time line and TUM's line through the same evaluation, the gains, which of the
//! lap-time starts answered (`options.lap_time_starts`), whether its refinement at twice
//! the control points answered (`options.lap_time_refine_iterations`; every start is
//! refined), the answer's control points, the QPs of all starts and their refinements, and
//! the lap-time run's milliseconds (the median of `--repeat N` runs, default 1).
//!
//! Reads `RACELINE_TRACKS` (default `../shared/tracks`) and `RACELINE_PEER` (default
//! `../shared/peer`).

use raceline::{evaluate, optimize, Line, Options, OptionsParams, Problem, Track, Vehicle};

// where the shared real-track data lives, as the tests find it
#[path = "../tests/it/data_dirs.rs"]
mod data_dirs;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut options = OptionsParams::default();
    let (mut lap_time, mut repeat) = (false, 1usize);
    let mut i = 0;
    while i < args.len() {
        match args[i].as_str() {
            "--lap-time" => {
                lap_time = true;
                i += 1;
                continue;
            }
            "--repeat" => repeat = args[i + 1].parse().expect("a count"),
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
    let (tracks, peer) = (data_dirs::tracks(), data_dirs::peer());
    let names = data_dirs::peer_circuits(&peer);
    assert!(!names.is_empty(), "no circuit in {}", peer.display());
    if lap_time {
        lap_time_table(&names, &tracks, &peer, &options, repeat);
        return;
    }
    println!("| track | S | lap ours (s) | lap TUM (s) | Δ lap | ∫κ² ours | ∫κ² TUM | Δ ∫κ² | our max violation (m) | TUM min edge distance (m) | our status |");
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|");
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
                println!("| {name} | | error: {e} | | | | | | | | |");
                continue;
            }
        };
        let line =
            Line::from_csv(&std::fs::read_to_string(data_dirs::peer_line(&peer, &name)).unwrap())
                .unwrap();
        let theirs = evaluate(&line, Some(&track), &Vehicle::default(), 3.0).unwrap();
        let dl = ours.metrics.lap_time_s / theirs.metrics.lap_time_s - 1.0;
        let dk = ours.metrics.kappa_sq_integral / theirs.metrics.kappa_sq_integral - 1.0;
        worst_lap = worst_lap.max(dl);
        worst_k2 = worst_k2.max(dk);
        println!(
            "| {name} | {} | {:.3} | {:.3} | {:+.2}% | {:.4} | {:.4} | {:+.2}% | {:.3} | {:.3} | {} |",
            ours.spline.control_points.len(),
            ours.metrics.lap_time_s,
            theirs.metrics.lap_time_s,
            dl * 100.0,
            ours.metrics.kappa_sq_integral,
            theirs.metrics.kappa_sq_integral,
            dk * 100.0,
            ours.max_track_limit_violation_m,
            theirs.min_edge_distance_m.unwrap_or(f64::NAN),
            ours.solver.status,
        );
    }
    println!(
        "\nworst: lap {:+.2}%, ∫κ² {:+.2}%",
        worst_lap * 100.0,
        worst_k2 * 100.0
    );
}

/// The lap-time objective against our curvature line and TUM's, per track.
fn lap_time_table(
    names: &[String],
    tracks: &std::path::Path,
    peer: &std::path::Path,
    options: &Options,
    repeat: usize,
) {
    println!("| track | curvature (s) | lap_time (s) | TUM (s) | gain vs curvature | gain vs TUM | chosen start | refined | control points | QPs, all runs | lap_time ms | curvature ms | max violation (m) |");
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    let (mut gains, mut worst) = (Vec::new(), f64::INFINITY);
    let mut lap_params = options.params().clone();
    lap_params.objective = raceline::options::Objective::LapTime;
    let lap_options = Options::new(lap_params).expect("valid options");
    for name in names {
        let track =
            Track::from_csv(&std::fs::read_to_string(tracks.join(format!("{name}.csv"))).unwrap())
                .unwrap();
        let run = |options: &Options| {
            let p = Problem {
                track: track.clone(),
                vehicle: Vehicle::default(),
                options: options.clone(),
            };
            let mut ms = Vec::new();
            let mut last = None;
            for _ in 0..repeat.max(1) {
                let sol = optimize(&p).expect("an optimized line");
                ms.push(sol.timings_ms.total);
                last = Some(sol);
            }
            ms.sort_by(f64::total_cmp);
            (last.unwrap(), ms[ms.len() / 2])
        };
        let (curv, curv_ms) = run(options);
        let (lap, lap_ms) = run(&lap_options);
        let line =
            Line::from_csv(&std::fs::read_to_string(data_dirs::peer_line(peer, name)).unwrap())
                .unwrap();
        let tum = evaluate(&line, Some(&track), &Vehicle::default(), 3.0)
            .unwrap()
            .metrics
            .lap_time_s;
        let (t_c, t_l) = (curv.metrics.lap_time_s, lap.metrics.lap_time_s);
        let (g_c, g_t) = (1.0 - t_l / t_c, 1.0 - t_l / tum);
        gains.push(g_t);
        worst = worst.min(g_t.min(g_c));
        let starts = &lap.solver.lap_time_starts;
        // each start's QPs count its refinement's
        let (chosen, qps): (String, usize) = match starts.iter().position(|s| s.chosen) {
            Some(k) => (
                format!("{} of {}", k + 1, starts.len()),
                starts.iter().map(|s| s.qp_count).sum(),
            ),
            None => ("1 of 1".to_string(), lap.solver.qp_count),
        };
        // the chosen start's refinement: whether its line answers
        let refined = match &lap.solver.lap_time_refine {
            Some(r) if r.chosen => "yes",
            Some(_) => "no (slower)",
            None => "–",
        };
        let points = lap.spline.control_points.len();
        println!(
            "| {name} | {t_c:.3} | {t_l:.3} | {tum:.3} | {:.2}% | {:.2}% | {chosen} | {refined} | {points} | {qps} | {lap_ms:.0} | {curv_ms:.0} | {:.3} |",
            g_c * 100.0,
            g_t * 100.0,
            lap.max_track_limit_violation_m,
        );
    }
    let mean = gains.iter().sum::<f64>() / gains.len().max(1) as f64;
    println!(
        "\nmean gain vs TUM {:.2}%, worst gain (vs either) {:.2}%",
        mean * 100.0,
        worst * 100.0
    );
}
