//! The lap-time objective (issue 10): its gradient against finite differences of the true
//! QSS lap time, and every feature of the curvature objective under it (sections, custom
//! limits, an initial spline, open tracks, both traction models, asymmetric lateral limits).

use raceline::clock::Clock;
use raceline::demo::demo_track;
use raceline::laptime::{self, Ends};
use raceline::options::{LimitOverride, Objective, Section};
use raceline::qp::Dof;
use raceline::reference;
use raceline::solution::{Solution, SolverStatus};
use raceline::vehicle::{Traction, VehicleParams};
use raceline::{optimize, Options, OptionsParams, Problem, Track, Vehicle};

use super::data_dirs::{f1tenth_copy, f1tenth_raceline};

fn lap_time_options(f: impl FnOnce(&mut OptionsParams)) -> OptionsParams {
    let mut o = OptionsParams {
        objective: Objective::LapTime,
        ..Default::default()
    };
    f(&mut o);
    o
}

fn solve(track: &Track, vehicle: &Vehicle, options: OptionsParams) -> Solution {
    optimize(&Problem {
        track: track.clone(),
        vehicle: vehicle.clone(),
        options: Options::new(options).unwrap(),
    })
    .unwrap()
}

/// Both objectives on `track`: (curvature, lap time).
fn both(track: &Track, vehicle: &Vehicle, f: impl Fn(&mut OptionsParams)) -> (Solution, Solution) {
    let mut curvature = OptionsParams::default();
    f(&mut curvature);
    (
        solve(track, vehicle, curvature),
        solve(track, vehicle, lap_time_options(f)),
    )
}

/// A finished lap-time line: faster than the curvature line, inside the limits on the dense
/// check (1 cm), its report naming the objective with a lap-time history that ends below its
/// start (a repair step may lengthen the lap on the way).
fn assert_faster_and_inside(label: &str, curvature: &Solution, lap: &Solution) {
    assert!(
        lap.metrics.lap_time_s < curvature.metrics.lap_time_s,
        "{label}: lap time {} s against the curvature line's {} s",
        lap.metrics.lap_time_s,
        curvature.metrics.lap_time_s
    );
    assert!(
        lap.max_track_limit_violation_m <= 0.01,
        "{label}: {} m outside",
        lap.max_track_limit_violation_m
    );
    assert_eq!(lap.solver.objective, Objective::LapTime);
    assert_eq!(curvature.solver.objective, Objective::Curvature);
    assert!(curvature.solver.lap_time_history_s.is_empty());
    let h = &lap.solver.lap_time_history_s;
    assert!(
        h.len() >= 2 && h.last() < h.first(),
        "{label}: history {h:?}"
    );
    assert!(
        lap.solver.qp_count > curvature.solver.qp_count,
        "{label}: the lap-time QPs come after the curvature ones"
    );
}

fn vehicle(f: impl FnOnce(&mut VehicleParams)) -> Vehicle {
    let mut p = VehicleParams::default();
    f(&mut p);
    Vehicle::new(p).unwrap()
}

/// Central differences of the true QSS lap time in every `stride`-th decision variable (a
/// control point moved along its normal) against the adjoint gradient; a variable whose
/// central differences at `h` and `h/2` disagree has a branch switch within ±h and is
/// skipped. Returns how many were compared.
fn check_gradient(track: &Track, vehicle: &Vehicle, stride: usize) -> usize {
    let options = Options::default();
    let base = reference::build(track, &options, &Clock::new(None)).unwrap();
    let (knots, c0) = (&base.spline.knots, &base.spline.ctrl);
    let dof = Dof::normal(
        (0..c0.len())
            .map(|i| base.spline.eval(knots.greville(i)).normal())
            .collect(),
    );
    let grad = laptime::gradient(&base.stations, knots, c0, &dof, Ends::Closed, vehicle);
    let t_at = |i: usize, h: f64| {
        let mut z = vec![0.0; dof.n_vars()];
        z[i] = h;
        laptime::lap_time(
            &base.stations,
            knots,
            &dof.apply(c0, &z),
            Ends::Closed,
            vehicle,
        )
    };
    let mut compared = 0;
    for i in (0..dof.n_vars()).step_by(stride) {
        let central = |h: f64| (t_at(i, h) - t_at(i, -h)) / (2.0 * h);
        let (fd, fd_half) = (central(1e-4), central(5e-5));
        if (fd - fd_half).abs() > 1e-3 * fd.abs() + 1e-7 {
            continue;
        }
        assert!(
            (grad.g[i] - fd).abs() <= 2e-3 * fd.abs() + 1e-6,
            "variable {i}: adjoint {}, finite difference {fd}",
            grad.g[i]
        );
        compared += 1;
    }
    assert!(
        (grad.lap_time_s - t_at(0, 0.0)).abs() < 1e-12,
        "the gradient's lap time is the lap time"
    );
    compared
}

#[test]
fn the_lap_time_gradient_matches_finite_differences_on_a_constructed_track() {
    let track = super::fixtures::rounded_square(400.0, 40.0, 6.0, 6.0, 5.0);
    let n = check_gradient(&track, &Vehicle::default(), 1);
    assert!(n >= 20, "only {n} variables away from branch switches");
    let n = check_gradient(&demo_track(), &Vehicle::default(), 3);
    assert!(n >= 20, "only {n} variables away from branch switches");
}

#[test]
fn the_lap_time_gradient_matches_finite_differences_on_a_real_circuit() {
    let Some(dir) = super::fixtures::tracks_dir() else {
        return;
    };
    let monza = super::fixtures::load(&dir.join("Monza.csv"));
    let n = check_gradient(&monza, &Vehicle::default(), 5);
    assert!(n >= 20, "only {n} variables away from branch switches");
    let diamond = vehicle(|p| p.traction = Traction::Diamond);
    let n = check_gradient(&monza, &diamond, 7);
    assert!(n >= 15, "only {n} variables away from branch switches");
}

#[test]
fn the_lap_time_line_is_faster_than_the_curvature_line_and_inside() {
    let (curvature, lap) = both(&demo_track(), &Vehicle::default(), |_| {});
    assert_faster_and_inside("demo", &curvature, &lap);
    assert!(matches!(
        lap.solver.status,
        SolverStatus::Converged | SolverStatus::NoDescent | SolverStatus::MaxIterations
    ));
    // it gives up curvature for lap time
    assert!(lap.metrics.kappa_sq_integral > curvature.metrics.kappa_sq_integral);
}

#[test]
fn the_lap_time_line_is_faster_under_both_traction_models_and_asymmetric_limits() {
    for (label, car) in [
        ("diamond", vehicle(|p| p.traction = Traction::Diamond)),
        (
            "asymmetric",
            vehicle(|p| {
                p.lat_left_mps2 = 18.0;
                p.lat_right_mps2 = 11.0;
            }),
        ),
    ] {
        let (curvature, lap) = both(&demo_track(), &car, |_| {});
        assert_faster_and_inside(label, &curvature, &lap);
    }
}

const SECTION: Section = Section {
    s_start_m: 2300.0,
    s_end_m: 2800.0,
};

#[test]
fn a_lap_time_section_run_moves_only_its_control_points() {
    let track = demo_track();
    let options = lap_time_options(|o| o.section = Some(SECTION));
    let base = reference::build(
        &track,
        &Options::new(options.clone()).unwrap(),
        &Clock::new(None),
    )
    .unwrap();
    let free = base.free_in(&SECTION);
    let (curvature, lap) = both(&track, &Vehicle::default(), |o| o.section = Some(SECTION));
    assert_faster_and_inside("section", &curvature, &lap);
    super::fixtures::assert_fixed_points_stay(&lap.spline.control_points, &base.spline.ctrl, &free);
}

#[test]
fn a_lap_time_line_keeps_custom_limits_and_starts_from_an_initial_spline() {
    let track = demo_track();
    let limit = LimitOverride {
        s_start_m: 2300.0,
        s_end_m: 2800.0,
        left_m: 1.0,
        right_m: -1.0,
    };
    let (curvature, lap) = both(&track, &Vehicle::default(), |o| o.limits = vec![limit]);
    assert_faster_and_inside("limits", &curvature, &lap);
    assert!(lap.max_custom_limit_violation_m.unwrap() <= 0.01);

    // from yesterday's curvature line, as the initial spline
    let (_, again) = both(&track, &Vehicle::default(), |o| {
        o.initial_spline = Some(curvature.spline.clone())
    });
    assert!(again.metrics.lap_time_s < curvature.metrics.lap_time_s);
    assert!(again.max_track_limit_violation_m <= 0.01);
}

#[test]
fn an_open_segment_under_lap_time_keeps_its_ends_and_speeds() {
    let demo = demo_track();
    let cut = Track::new_open(demo.points()[150..450].to_vec()).unwrap();
    let (curvature, lap) = both(&cut, &Vehicle::default(), |o| {
        o.start_speed_mps = Some(40.0);
        o.end_speed_mps = Some(30.0);
    });
    assert_faster_and_inside("open", &curvature, &lap);
    let n = lap.path.x_m.len() - 1;
    let (first, last) = (cut.points()[0], *cut.points().last().unwrap());
    assert!(
        (lap.path.x_m[0] - first.x_m).abs() < 1e-9 && (lap.path.y_m[0] - first.y_m).abs() < 1e-9
    );
    assert!((lap.path.x_m[n] - last.x_m).abs() < 1e-9 && (lap.path.y_m[n] - last.y_m).abs() < 1e-9);
    assert!((lap.path.vx_mps[0] - 40.0).abs() < 1e-9 && lap.path.vx_mps[n] <= 30.0 + 1e-9);
}

#[test]
fn on_real_circuits_the_lap_time_line_beats_the_curvature_line() {
    let Some(dir) = super::fixtures::tracks_dir() else {
        return;
    };
    for name in ["Norisring", "Spielberg"] {
        let track = super::fixtures::load(&dir.join(format!("{name}.csv")));
        let (curvature, lap) = both(&track, &Vehicle::default(), |_| {});
        assert_faster_and_inside(name, &curvature, &lap);
        // by a margin a racer sees: at least 0.2% of the lap (measured: Norisring 3.1%,
        // Spielberg 0.29%, the smallest gain of the 20 circuits)
        assert!(
            lap.metrics.lap_time_s < curvature.metrics.lap_time_s * (1.0 - 2e-3),
            "{name}: {} → {}",
            curvature.metrics.lap_time_s,
            lap.metrics.lap_time_s
        );
    }
}

/// A line's lap through the same QSS at 0.1 m stations: fine enough to resolve the
/// tightest hairpins of the lap-time lines on the F1TENTH copies.
fn lap_at_fine_stations(what: raceline::Evaluand, track: &Track, car: &Vehicle) -> f64 {
    raceline::evaluate_any(&what, Some(track), car, 0.1)
        .unwrap()
        .metrics
        .lap_time_s
}

/// On F1TENTH copies (a 0.3 m car, the length-scaled defaults) the lap-time line beats our
/// curvature line and, by at least 1%, the F1TENTH repository's own minimum-curvature
/// raceline, both scored at 0.1 m stations: measured 1.6% on Spielberg and 2.2% on Sepang,
/// the two smallest gains of the 17 copies with a raceline (docs/lap-time.md). The curvature
/// line alone is within 0.8% of that raceline on both, so the bar fails without the lap-time
/// loop.
#[test]
fn on_f1tenth_copies_the_lap_time_line_beats_the_f1tenth_raceline() {
    let Some(dir) = super::fixtures::tracks_dir() else {
        return;
    };
    let car = vehicle(|p| p.vehicle_width_m = 0.3);
    for name in ["Spielberg", "Sepang"] {
        let track = super::fixtures::load(&f1tenth_copy(&dir, name));
        let (curvature, lap) = both(&track, &car, |_| {});
        assert_faster_and_inside(name, &curvature, &lap);
        let text = std::fs::read_to_string(f1tenth_raceline(&dir, name)).unwrap();
        let theirs = lap_at_fine_stations(
            raceline::Evaluand::Points(raceline::Line::from_csv(&text).unwrap()),
            &track,
            &car,
        );
        let ours = lap_at_fine_stations(raceline::Evaluand::Spline(lap.spline), &track, &car);
        assert!(
            ours < theirs * (1.0 - 1e-2),
            "{name}: {ours} s against the F1TENTH raceline's {theirs} s"
        );
    }
}

/// That `lap`'s lap at its own stations is within the fraction `within` of its lap at 0.1 m
/// stations.
fn assert_lap_resolved(lap: Solution, track: &Track, car: &Vehicle, within: f64) {
    let own = lap.metrics.lap_time_s;
    let fine = lap_at_fine_stations(raceline::Evaluand::Spline(lap.spline), track, car);
    assert!(
        (fine / own - 1.0).abs() < within,
        "{own} s at its stations, {fine} s at 0.1 m"
    );
}

/// The F1TENTH copy of the circuit `name`, a 0.3 m car and its lap-time answer on the
/// defaults (None without the real tracks).
fn f1tenth_copy_lap_time(name: &str) -> Option<(Track, Vehicle, Solution)> {
    let dir = super::fixtures::tracks_dir()?;
    let track = super::fixtures::load(&f1tenth_copy(&dir, name));
    let car = vehicle(|p| p.vehicle_width_m = 0.3);
    let lap = solve(&track, &car, lap_time_options(|_| {}));
    Some((track, car, lap))
}

/// The starts are ranked by their laps at stations a quarter of the step apart, where a
/// hairpin tighter between the loop's stations than they say shows. On the F1TENTH copy of
/// Hockenheim the start fastest at its own stations (23.747 s) takes 23.937 s at 0.1 m;
/// another start's line (23.820 s) takes 23.837 s, and answers. So the answer's lap at its
/// own stations is within 0.2% of its lap at 0.1 m (measured 0.07%; 0.80% when the starts
/// were ranked at their own stations), and, resolved, at the default step. The loop once
/// took that hairpin through a cusp between two stations (21.884 s at its stations, 24.180 s
/// at 0.1 m); with the loop's turn check off, a start takes it again, and this fails: that
/// start is then refined at half the step, so the answer is not at the default step.
#[test]
fn the_lap_time_answer_is_the_start_fastest_at_finer_stations() {
    let Some((track, car, lap)) = f1tenth_copy_lap_time("Hockenheim") else {
        return;
    };
    let starts = &lap.solver.lap_time_starts;
    assert!(starts.len() > 1, "{starts:?}");
    let chosen = starts.iter().find(|s| s.chosen).unwrap();
    for s in starts {
        assert!(chosen.fine_lap_time_s <= s.fine_lap_time_s, "{starts:?}");
    }
    assert_path_step(&lap, Options::default().step_m(&track));
    assert_lap_resolved(lap, &track, &car, 2e-3);
}

/// A start whose line its stations do not resolve (its lap at four times finer stations
/// more than 0.25% above its own) is refined at half the step. On the F1TENTH copy of Yas
/// Marina every start's line is 0.7–1.3% slower at finer stations; refined at half the
/// step, the answer's path is at that step and its lap within 0.5% of its lap at 0.1 m
/// (measured 0.27%; 1.32% refined at the default step).
#[test]
fn an_unresolved_start_is_refined_at_half_the_step() {
    let Some((track, car, lap)) = f1tenth_copy_lap_time("YasMarina") else {
        return;
    };
    assert!(lap.solver.lap_time_refine.as_ref().unwrap().chosen);
    assert_path_step(&lap, 0.5 * Options::default().step_m(&track));
    assert_lap_resolved(lap, &track, &car, 5e-3);
}

/// That `s`'s path has its stations `step_m` apart (within 2%).
fn assert_path_step(s: &Solution, step_m: f64) {
    let s_m = &s.path.s_m;
    let spacing = (s_m[s_m.len() - 1] - s_m[0]) / (s_m.len() - 1) as f64;
    assert!(
        (spacing / step_m - 1.0).abs() < 0.02,
        "stations {spacing} m apart, not {step_m} m"
    );
}

/// The lap-time line hardly depends on where the track's points start: six cyclic
/// rotations of São Paulo (the same circuit, other rounding) end within 0.25 s of each
/// other (measured 0.115 s). When a small decrease from any step, also one shortened after
/// a rejected try, ended the iterations, they spread over 0.451 s: this fails then.
#[test]
fn rotating_the_points_moves_the_lap_time_line_little() {
    let Some(dir) = super::fixtures::tracks_dir() else {
        return;
    };
    let track = super::fixtures::load(&dir.join("SaoPaulo.csv"));
    let pts = track.points();
    let laps: Vec<f64> = (0..6)
        .map(|r| {
            let shift = (r * 37) % pts.len();
            let rotated = Track::new([&pts[shift..], &pts[..shift]].concat()).unwrap();
            let options = lap_time_options(|_| {});
            solve(&rotated, &Vehicle::default(), options)
                .metrics
                .lap_time_s
        })
        .collect();
    let spread = laps.iter().cloned().fold(f64::MIN, f64::max)
        - laps.iter().cloned().fold(f64::MAX, f64::min);
    assert!(spread < 0.25, "laps {laps:?}: spread {spread:.3} s");
}
