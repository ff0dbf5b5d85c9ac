use raceline::*;
use std::time::Instant;
fn main() {
    let path = std::env::args().nth(1).unwrap();
    let cp: Option<usize> = std::env::args().nth(2).map(|s| s.parse().unwrap());
    let text = std::fs::read_to_string(&path).unwrap();
    let pts: Vec<TrackPoint> = text.lines().filter(|l| !l.starts_with('#') && !l.trim().is_empty()).map(|l| {
        let v: Vec<f64> = l.split(',').map(|x| x.trim().parse().unwrap()).collect();
        TrackPoint { x_m: v[0], y_m: v[1], w_tr_right_m: v[2], w_tr_left_m: v[3] }
    }).collect();
    let track = Track::new(pts).unwrap();
    let mut op = OptionsParams::default();
    op.control_points = cp;
    if let Ok(k) = std::env::var("KNOTS") { op.knots = k.parse().unwrap(); }
    if let Ok(k) = std::env::var("PARAM") { op.parameterization = k.parse().unwrap(); }
    if let Ok(k) = std::env::var("LIN") { op.linearization = k.parse().unwrap(); }
    if let Ok(k) = std::env::var("ITERS") { op.iterations = k.parse().unwrap(); }
    let problem = Problem { track, vehicle: Vehicle::default(), options: Options::new(op).unwrap() };
    let t = Instant::now();
    let mut r = None;
    for _ in 0..5 { r = Some(raceline::pipeline::optimize_line_until(&problem, None)); }
    let dt = t.elapsed().as_secs_f64() * 1e3 / 5.0;
    match r.unwrap() {
        Ok(l) => println!("{path}: {dt:.2} ms fit {:.2} qp {:.2} resid {:.2} minclr {:.3} hist {:?} qps {} it {} rows {}/{} {}",
            l.fit_ms, l.qp_ms, l.fit_residual_max_m, l.min_clearance_m, l.report.objective_history.iter().map(|v| (v*1e4).round()/1e4).collect::<Vec<_>>(), l.report.qp_count, l.report.iterations, l.report.constraints, l.report.candidate_constraints, l.report.status),
        Err(e) => println!("{path}: error {e}"),
    }
}
