//! FORMULATION.md §8: oracles for the whole pipeline.

use raceline::demo::demo_track;
use raceline::{evaluate, optimize, Line, Options, Problem, Track, Vehicle, VehicleParams};

use super::fixtures::{annulus, moved, rel, reversed, shifted};

fn problem(track: Track) -> Problem {
    Problem {
        track,
        vehicle: Vehicle::default(),
        options: Options::default(),
    }
}

#[test]
fn circle_qss_speed_and_lap_time_match_the_closed_form() {
    let r = 100.0;
    let pts: Vec<[f64; 2]> = (0..126)
        .map(|i| {
            let a = std::f64::consts::TAU * i as f64 / 126.0;
            [r * a.cos(), r * a.sin()]
        })
        .collect();
    let line = Line::new(pts).unwrap();
    for (lat, vmax) in [(15.0, 100.0), (15.0, 30.0)] {
        let vehicle = Vehicle::new(VehicleParams {
            lat_left_mps2: lat,
            v_max_mps: vmax,
            ..Default::default()
        })
        .unwrap();
        let ev = evaluate(&line, None, &vehicle, 3.0).unwrap();
        let v = (lat * r).sqrt().min(vmax);
        let lap = std::f64::consts::TAU * r / v;
        assert!(
            rel(ev.metrics.lap_time_s, lap).abs() < 1e-3,
            "{} vs {lap}",
            ev.metrics.lap_time_s
        );
        assert!(rel(ev.metrics.min_speed_mps, v).abs() < 1e-3);
        assert!(ev
            .path
            .kappa_radpm
            .iter()
            .all(|k| (k - 1.0 / r).abs() < 1e-4));
    }
}

#[test]
fn annulus_optimum_is_the_outer_edge_shrunk_by_the_clearance() {
    // centre radius 100, 5 m each side: the outer edge polygon (126 vertices) has an
    // inscribed radius of 105·cos(π/126); the car's centre keeps 1 m from it.
    let track = annulus(100.0, 5.0, 5.0, 5.0, 0.0);
    let sol = optimize(&problem(track.clone())).unwrap();
    let n = track.points().len();
    let expected = 105.0 * (std::f64::consts::PI / n as f64).cos() - 1.0;
    let radii: Vec<f64> = sol
        .path
        .x_m
        .iter()
        .zip(&sol.path.y_m)
        .map(|(x, y)| x.hypot(*y))
        .collect();
    let mean = radii.iter().sum::<f64>() / radii.len() as f64;
    assert!(
        (mean - expected).abs() < 0.05,
        "mean radius {mean}, expected {expected}"
    );
    assert!(radii.iter().all(|r| (r - expected).abs() < 0.1));
    let k2 = std::f64::consts::TAU / expected;
    assert!(
        rel(sol.metrics.kappa_sq_integral, k2).abs() < 2e-3,
        "{}",
        sol.metrics.kappa_sq_integral
    );
    assert!(sol.max_track_limit_violation_m < 0.01);
    // ∫κ² = 2π/r falls with r: the optimized line beats the centre line
    assert!(sol.metrics.kappa_sq_integral < sol.reference.metrics.kappa_sq_integral);
}

#[test]
fn rigid_motion_leaves_lap_time_and_curvature_unchanged() {
    let base = optimize(&problem(demo_track())).unwrap();
    let moved = optimize(&problem(moved(&demo_track(), 0.7, 1234.5, -987.0))).unwrap();
    assert!(rel(moved.metrics.lap_time_s, base.metrics.lap_time_s).abs() < 1e-6);
    assert!(
        rel(
            moved.metrics.kappa_sq_integral,
            base.metrics.kappa_sq_integral
        )
        .abs()
            < 1e-6
    );
}

#[test]
fn cyclic_shift_of_the_start_leaves_lap_time_and_curvature_unchanged() {
    let base = optimize(&problem(demo_track())).unwrap();
    for k in [137, 401] {
        let s = optimize(&problem(shifted(&demo_track(), k))).unwrap();
        assert!(
            rel(s.metrics.lap_time_s, base.metrics.lap_time_s).abs() < 3e-3,
            "shift {k}: {} vs {}",
            s.metrics.lap_time_s,
            base.metrics.lap_time_s
        );
        assert!(rel(s.metrics.kappa_sq_integral, base.metrics.kappa_sq_integral).abs() < 1e-2);
        assert!(s.max_track_limit_violation_m < 0.05);
    }
}

#[test]
fn reversing_the_track_and_swapping_widths_drives_the_same_line() {
    let base = optimize(&problem(demo_track())).unwrap();
    let r = optimize(&problem(reversed(&demo_track()))).unwrap();
    assert!(rel(r.metrics.kappa_sq_integral, base.metrics.kappa_sq_integral).abs() < 1e-2);
    assert!(rel(r.metrics.length_m, base.metrics.length_m).abs() < 1e-3);
    // the same geometry: points of one line lie on the other (the optimum is flat along
    // some straights, where the two solves may settle up to a couple of metres apart)
    let gaps: Vec<f64> = r
        .path
        .x_m
        .iter()
        .zip(&r.path.y_m)
        .map(|(x, y)| distance_to_polyline([*x, *y], &base.path.x_m, &base.path.y_m))
        .collect();
    let mean = gaps.iter().sum::<f64>() / gaps.len() as f64;
    let far = gaps.iter().cloned().fold(0.0, f64::max);
    eprintln!("reversal: mean gap {mean:.3} m, max {far:.3} m");
    assert!(
        mean < 0.25 && far < 2.5,
        "lines differ: mean {mean} m, max {far} m"
    );
}

fn distance_to_polyline(q: [f64; 2], xs: &[f64], ys: &[f64]) -> f64 {
    let n = xs.len();
    (0..n)
        .map(|i| {
            let (a, b) = ([xs[i], ys[i]], [xs[(i + 1) % n], ys[(i + 1) % n]]);
            let ab = [b[0] - a[0], b[1] - a[1]];
            let t = (((q[0] - a[0]) * ab[0] + (q[1] - a[1]) * ab[1])
                / (ab[0] * ab[0] + ab[1] * ab[1]))
                .clamp(0.0, 1.0);
            (a[0] + t * ab[0] - q[0]).hypot(a[1] + t * ab[1] - q[1])
        })
        .fold(f64::INFINITY, f64::min)
}

#[test]
fn the_line_holds_the_limits_on_a_dense_check_and_the_offsets_agree() {
    let sol = optimize(&problem(demo_track())).unwrap();
    assert!(
        sol.max_track_limit_violation_m < 0.05,
        "{}",
        sol.max_track_limit_violation_m
    );
    assert!(sol.min_edge_distance_m > 0.95);
    assert!(sol.metrics.lap_time_s < sol.reference.metrics.lap_time_s);
    // n_m stays within the widths minus the clearance (to the dense check's tolerance)
    let widest = demo_track()
        .points()
        .iter()
        .map(|p| p.w_tr_left_m.max(p.w_tr_right_m))
        .fold(0.0, f64::max);
    assert!(sol.path.n_m.iter().all(|n| n.abs() < widest - 0.95));
    assert_eq!(sol.path.s_m.len(), sol.path.vx_mps.len());
    assert_eq!(sol.spline.knots.len(), sol.spline.control_points.len() + 1);
}

#[test]
fn a_track_narrower_than_the_car_is_infeasible_not_a_panic() {
    let track = annulus(100.0, 0.8, 0.8, 5.0, 0.0);
    match optimize(&problem(track)) {
        Err(raceline::Error::Infeasible { message }) => {
            assert!(message.contains("wide"), "{message}")
        }
        other => panic!("expected infeasible, got {other:?}"),
    }
}
