//! Tracks at other scales than a full-size circuit: defaults that follow the track's length
//! scale, and edges that fold over themselves inside corners tighter than the width.

use raceline::demo::demo_track;
use raceline::{evaluate, optimize, Line, Options, Problem, Track, Vehicle, VehicleParams};

use super::data_dirs::{F1TENTH_CENTRE_LINE, F1TENTH_COPIES};
use super::fixtures::{
    assert_inside_and_faster, rel, rounded_square, scaled, tracks_dir, tracks_in,
};

fn car(width: f64) -> Vehicle {
    Vehicle::new(VehicleParams {
        vehicle_width_m: width,
        ..Default::default()
    })
    .unwrap()
}

fn run(track: Track, width: f64) -> raceline::Solution {
    optimize(&Problem {
        track,
        vehicle: car(width),
        options: Options::default(),
    })
    .unwrap()
}

/// The optimized path's points as a line from another tool, evaluated against the track
/// (the dense check follows the line along the track instead of using the fit's parameter):
/// its edge distance within `tol` of the one `optimize` reported.
fn assert_reevaluated_within(sol: &raceline::Solution, track: &Track, width: f64, tol: f64) {
    let again = reevaluated(sol, track, width);
    assert!(
        (again - sol.min_edge_distance_m).abs() < tol,
        "re-evaluated {again} vs {}",
        sol.min_edge_distance_m
    );
}

/// The optimized path's points as a line from another tool, evaluated against the track:
/// its smallest edge distance.
fn reevaluated(sol: &raceline::Solution, track: &Track, width: f64) -> f64 {
    let pts: Vec<[f64; 2]> = sol
        .path
        .x_m
        .iter()
        .zip(&sol.path.y_m)
        .map(|(&x, &y)| [x, y])
        .collect();
    let ev = evaluate(&Line::new(pts).unwrap(), Some(track), &car(width), 1.0).unwrap();
    ev.min_edge_distance_m.unwrap()
}

/// The demo circuit at 1:10, car included: the same line in shape. Without scaled defaults a
/// 390 m loop got 13 control points and 3 m stations for its 2.5 m hairpin.
#[test]
fn a_tenth_scale_copy_gives_the_same_line_scaled() {
    let full = run(demo_track(), 2.0);
    let small_track = scaled(&demo_track(), 0.1);
    assert_eq!(demo_track().length_scale(), 1.0);
    assert!(
        small_track.length_scale() < 0.5,
        "{}",
        small_track.length_scale()
    );
    let small = run(small_track.clone(), 0.2);
    assert_inside_and_faster("1:10 demo", &small, 0.01);
    // ∫κ² ds scales as 1/length. The copy's tightest corner (2.5 m) gives it a length scale
    // of 0.31, not 0.1 (the full-size demo's 25 m hairpin is clipped to 1), so its control
    // points are about 3x sparser relative to the corners: measured +11%
    let k2 = small.metrics.kappa_sq_integral * 0.1;
    assert!(
        rel(k2, full.metrics.kappa_sq_integral) < 0.15
            && rel(k2, full.metrics.kappa_sq_integral) > -0.05,
        "{k2} vs {}",
        full.metrics.kappa_sq_integral
    );
    assert!(rel(small.metrics.length_m * 10.0, full.metrics.length_m).abs() < 0.01);
    // the default step followed the scale: stations well under the hairpin's radius
    let step = small.path.s_m[1] - small.path.s_m[0];
    assert!(step < 1.0, "{step}");
    // the line from another tool's point of view: the same clearance
    assert_reevaluated_within(&small, &small_track, 0.2, 0.005);
}

/// Inside a turn tighter than the inside width the offset edge forms a swallowtail; the
/// edge with its loops cut is the real one, and the line keeps its clearance from it.
#[test]
fn a_corner_tighter_than_the_width_folds_the_inside_edge_and_still_solves() {
    let track = rounded_square(80.0, 5.0, 8.0, 4.0, 1.0);
    let sol = run(track.clone(), 2.0);
    assert_inside_and_faster("rounded square", &sol, 0.01);
    assert_reevaluated_within(&sol, &track, 2.0, 0.01);
}

/// The 18 F1TENTH copies of the TUM circuits (scaled 0.065–0.092, a constant 1.1 m half
/// width that exceeds the radius of several corners) with an F1TENTH car 0.3 m wide, on the
/// defaults: every one inside its limits and faster than its centre line. Before the scaled
/// defaults and the edge trimming, every one failed.
#[test]
fn the_f1tenth_copies_solve_on_the_defaults() {
    let Some(dir) = tracks_dir() else { return };
    let all = tracks_in(&dir.join(F1TENTH_COPIES), F1TENTH_CENTRE_LINE);
    assert_eq!(all.len(), 18);
    for (name, track) in all {
        assert!(
            track.length_scale() < 0.35,
            "{name}: {}",
            track.length_scale()
        );
        let sol = run(track.clone(), 0.3);
        assert_inside_and_faster(&name, &sol, 0.01);
        let again = reevaluated(&sol, &track, 0.3);
        assert!(again > 0.13, "{name}: re-evaluated edge distance {again}");
    }
}

/// Full-size circuits keep the documented defaults exactly: their length scale is 1.
#[test]
fn full_size_circuits_have_length_scale_one() {
    let Some(dir) = tracks_dir() else { return };
    let all = tracks_in(&dir, ".csv");
    assert!(all.len() >= 20, "{}", all.len());
    for (name, track) in all {
        assert_eq!(track.length_scale(), 1.0, "{name}");
    }
}
