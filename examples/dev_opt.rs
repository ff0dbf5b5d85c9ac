//! Developer tool: run the pipeline on one track repeatedly and print the solver report
//! (for profiling: `perf record ./target/release/examples/dev_opt TRACK.csv 20`).
use raceline::*;
use std::time::Instant;
fn main() {
    let path = std::env::args().nth(1).expect("track csv");
    let reps: usize = std::env::args()
        .nth(2)
        .map(|s| s.parse().unwrap())
        .unwrap_or(5);
    let track = Track::from_csv(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let mut op = OptionsParams::default();
    if let Ok(k) = std::env::var("CP") {
        op.control_points = Some(k.parse().unwrap());
    }
    if let Ok(k) = std::env::var("SPACING") {
        op.control_spacing_m = Some(k.parse().unwrap());
    }
    let problem = Problem {
        track,
        vehicle: Vehicle::default(),
        options: Options::new(op).unwrap(),
    };
    let mut times = Vec::new();
    let mut last = None;
    for _ in 0..reps {
        let t = Instant::now();
        last = Some(optimize(&problem));
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    match last.unwrap() {
        Ok(s) => println!("{path}: median {:.2} ms; last: {:?}; qps {} it {} rows {}/{} lap {:.3} k2 {:.4} viol {:.3}",
            times[times.len() / 2], s.timings_ms, s.solver.qp_count, s.solver.iterations, s.solver.constraints, s.solver.candidate_constraints,
            s.metrics.lap_time_s, s.metrics.kappa_sq_integral, s.max_track_limit_violation_m),
        Err(e) => println!("{path}: error {e}"),
    }
}
