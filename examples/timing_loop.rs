//! Run the whole pipeline many times on one circuit (or on every circuit) and print the
//! median wall time, the median time of each QP solve, and what the solver did: the numbers
//! behind the README's "Each QP" line, and a steady loop to profile (`perf record`,
//! `valgrind --tool=callgrind --toggle-collect='*optimize_until*'`).
//!
//! `cargo run --release --example timing_loop -- [TRACK|all] [RUNS]` (default Monza, 300);
//! tracks come from `RACELINE_TRACKS` (default `../shared/tracks`).

use std::time::Instant;

use raceline::{optimize, Options, Problem, Track, Vehicle};

// where the shared real-track data lives, as the tests find it
#[path = "../tests/it/data_dirs.rs"]
mod data_dirs;

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median total ms and the largest per-QP median, printing a line for the track.
fn run(dir: &std::path::Path, name: &str, runs: usize) -> (f64, f64, usize) {
    let path = dir.join(format!("{name}.csv"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let problem = Problem {
        track: Track::from_csv(&text).expect("valid track"),
        vehicle: Vehicle::default(),
        options: Options::default(),
    };
    let mut total = Vec::with_capacity(runs);
    let mut per_qp: Vec<Vec<f64>> = Vec::new();
    let mut last = None;
    for _ in 0..runs {
        let start = Instant::now();
        let sol = optimize(&problem).expect("optimizes");
        total.push(start.elapsed().as_secs_f64() * 1e3);
        for (i, &ms) in sol.solver.qp_solve_ms.iter().enumerate() {
            if per_qp.len() <= i {
                per_qp.push(Vec::new());
            }
            per_qp[i].push(ms);
        }
        last = Some(sol);
    }
    let sol = last.expect("at least one run");
    let qp: Vec<f64> = per_qp.iter_mut().map(|v| median(v)).collect();
    let worst_qp = qp.iter().cloned().fold(0.0, f64::max);
    let qp_list: Vec<String> = qp.iter().map(|ms| format!("{ms:.2}")).collect();
    let t = median(&mut total);
    println!(
        "{name:14} median {t:6.2} ms  {} QPs, {} iterations  QP medians [{}] ms  lap {:.3} s  ∫κ² {:.4}  violation {:.3} m",
        sol.solver.qp_count,
        sol.solver.iterations,
        qp_list.join(", "),
        sol.metrics.lap_time_s,
        sol.metrics.kappa_sq_integral,
        sol.max_track_limit_violation_m
    );
    (t, worst_qp, sol.solver.qp_count)
}

fn main() {
    let mut args = std::env::args().skip(1);
    let which = args.next().unwrap_or_else(|| "Monza".to_string());
    let runs: usize = args
        .next()
        .map(|s| s.parse().expect("RUNS is a count"))
        .unwrap_or(300)
        .max(1);
    let dir = data_dirs::tracks();
    if which != "all" {
        run(&dir, &which, runs);
        return;
    }
    let mut names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(|e| {
            let p = e.ok()?.path();
            (p.extension()? == "csv").then(|| p.file_stem().unwrap().to_string_lossy().into_owned())
        })
        .collect();
    names.sort();
    let (mut worst_qp, mut qps) = (0.0f64, 0);
    for name in &names {
        let (_, w, q) = run(&dir, name, runs);
        worst_qp = worst_qp.max(w);
        qps += q;
    }
    println!(
        "{} circuits: {qps} QPs in all; the slowest QP's median {worst_qp:.2} ms",
        names.len()
    );
}
